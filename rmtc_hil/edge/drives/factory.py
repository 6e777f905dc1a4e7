"""Build the transport and the drive objects from a ``drives:`` config section.

The daemon does::

    group = build_drive_group(cfg)          # opens the bus
    group.configure(); group.enable()
    loop: group.begin_cycle(now)            # CiA 402: master heartbeat if due + SYNC
          group.transport.receive_until(deadline, group.all_fresh(seqs))
          fb = [d.read() for d in group.drives]; ...; d.write(u, now); group.supervise(now)
    group.disable(); group.close()
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rmtc_hil.config.drives import DriveProtocol, DrivesConfig
from rmtc_hil.edge.drives.base import Drive, DriveState
from rmtc_hil.edge.drives.cia402 import DEFAULT_EDS, Cia402Drive, Cia402Master, Cia402Options
from rmtc_hil.edge.drives.odrive import ODriveDrive, ODriveOptions
from rmtc_hil.edge.transport import CanTransport


@dataclass
class DriveGroup:
    """The drives on one bus, their transport and (CiA 402) the master role."""

    config: DrivesConfig
    transport: CanTransport
    drives: tuple[Drive, ...]
    master: Cia402Master | None = None
    _names: dict[str, Drive] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._names = {d.name: d for d in self.drives}

    def __getitem__(self, name: str) -> Drive:
        return self._names[name]

    def configure(self, clear_faults: bool = False) -> None:
        """Configure every drive; ``clear_faults``: a fault one reports already is cleared (the
        operator's decision, recorded per drive in ``cleared_at_start``), not refused."""
        if self.master is not None:
            with self.master.sdo_session():  # one canopen session for all nodes
                for d in self.drives:
                    d.configure(clear_faults=clear_faults)
        else:
            for d in self.drives:
                d.configure(clear_faults=clear_faults)

    def enable(self, timeout_s: float | None = None, clear_faults: bool = False) -> None:
        """Enable the drives in order, each with ``timeout_s`` (default ``enable_timeout_s`` of the
        config); blocks. The first failure raises and leaves the drives before it enabled: disable()."""
        t = self.config.enable_timeout_s if timeout_s is None else timeout_s
        for d in self.drives:
            d.enable(t, clear_faults=clear_faults)

    def begin_cycle(self, now_ns: int) -> None:
        """Start a control cycle: the master's heartbeat if due and SYNC (CiA 402), then each drive's."""
        if self.master is not None:
            self.master.begin_cycle(now_ns)
        for d in self.drives:
            d.begin_cycle(now_ns)

    def sequences(self) -> list[int]:
        """Each drive's current feedback sequence number, in ``drives`` order (for :meth:`all_fresh`)."""
        return [d.sequence for d in self.drives]

    def all_fresh(self, previous: Sequence[int]) -> Callable[[], bool]:
        """A ``done`` predicate for receive_until: every drive has a newer sample than ``previous``
        (read when called: a list updated in place keeps one predicate valid for every cycle)."""
        drives = self.drives
        if len(previous) != len(drives):
            raise ValueError(f"all_fresh: {len(previous)} sequence numbers for {len(drives)} drives")

        def done() -> bool:
            # a plain loop, not all(genexpr): the cycle calls this at least twice, and it is half the cost
            for d, s in zip(drives, previous, strict=True):  # noqa: SIM110
                if d.sequence == s:
                    return False
            return True

        return done

    def supervise(self, now_ns: int) -> None:
        """Run every drive's heartbeat/watchdog check for this cycle; may latch FAULT. Never blocks."""
        for d in self.drives:
            d.supervise(now_ns)

    @property
    def any_fault(self) -> bool:
        """True if any drive has latched FAULT."""
        return any(d.state is DriveState.FAULT for d in self.drives)

    def quick_stop(self) -> None:
        """Quick-stop every drive (zero torque). Never raises."""
        for d in self.drives:
            d.quick_stop()

    def disable(self) -> None:
        """Disable every drive (zero torque, power stage off). Never raises; idempotent."""
        for d in self.drives:
            d.disable()

    def close(self) -> None:
        """Shut the bus down (after disable()); idempotent."""
        self.transport.close()


def build_transport(cfg: DrivesConfig, *, now_ns: Callable[[], int] = time.monotonic_ns) -> CanTransport:
    """Open the ``bus:`` of ``cfg`` as a :class:`CanTransport` that stamps frames with ``now_ns``; BusError
    if it cannot."""
    bus = cfg.bus
    return CanTransport.open(
        bus.interface, bus.channel, bus.bitrate, now_ns=now_ns, max_consecutive_tx_drops=cfg.max_consecutive_tx_drops
    )


def build_drives(cfg: DrivesConfig, transport: CanTransport) -> DriveGroup:
    """Drive objects for every axis of ``cfg`` on ``transport`` (registered for their frames)."""
    drives: list[Drive] = []
    master: Cia402Master | None = None
    if cfg.protocol is DriveProtocol.CIA402:
        master = Cia402Master(
            transport,
            node_id=cfg.master_node_id,
            heartbeat_period_s=cfg.master_heartbeat_period_s,
            sync_counter=cfg.sync_counter,
        )
        eds = Path(cfg.eds_file) if cfg.eds_file else DEFAULT_EDS
        for a in cfg.axes:
            opts = Cia402Options(
                cycle_period_s=cfg.cycle_period_s,
                heartbeat_period_s=cfg.heartbeat_period_s,
                heartbeat_timeout_s=cfg.heartbeat_timeout_s,
                master_heartbeat_timeout_s=cfg.master_heartbeat_timeout_s,
                sdo_timeout_s=cfg.sdo_timeout_s,
                configure_timeout_s=cfg.configure_timeout_s,
                software_limits_m=a.software_limits_m,
                eds_path=eds,
            )
            drives.append(Cia402Drive(a.name, a.node_id, transport, cfg.axis_scaling(a), master, opts))
    else:
        oopts = ODriveOptions(  # the same for every axis: nothing in it is per axis
            heartbeat_timeout_s=cfg.heartbeat_timeout_s,
            configure_timeout_s=cfg.configure_timeout_s,
            cycle_period_s=cfg.cycle_period_s,
            firmware=cfg.odrive_firmware,
        )
        for a in cfg.axes:
            drives.append(ODriveDrive(a.name, a.node_id, transport, cfg.axis_scaling(a), oopts))
    return DriveGroup(cfg, transport, tuple(drives), master)


def build_drive_group(cfg: DrivesConfig, *, now_ns: Callable[[], int] = time.monotonic_ns) -> DriveGroup:
    """Open the bus and build the drives; the caller closes the group."""
    from rmtc_hil.edge.canopen_log import route_canopen_logging

    route_canopen_logging()
    transport = build_transport(cfg, now_ns=now_ns)
    try:
        return build_drives(cfg, transport)
    except BaseException:
        transport.close()
        raise

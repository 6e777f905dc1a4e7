"""edge/drives/factory.py without a bus: DriveGroup's fan-out over stub drives (order, arguments, the
master's SDO session and cycle), and build_drives passing every option of the config to the drive
objects (on a stub transport: building a drive only registers its identifiers)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import pytest

from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, DrivesConfig, Interface
from rmtc_hil.core.protocol.odrive import OdriveFirmware
from rmtc_hil.edge.drives import factory
from rmtc_hil.edge.drives.base import Drive, DriveState, Feedback
from rmtc_hil.edge.drives.cia402 import DEFAULT_EDS, Cia402Drive, Cia402Master
from rmtc_hil.edge.drives.odrive import ODriveDrive
from rmtc_hil.edge.transport import CanTransport, FakeClock
from rmtc_hil.errors import BusError


class _StubDrive:
    def __init__(self, name: str, log: list[tuple[Any, ...]]) -> None:
        self.name = name
        self.log = log
        self.seq = 0
        self.state = DriveState.CONFIGURED

    def configure(self, clear_faults: bool = False) -> None:
        self.log.append(("configure", self.name, clear_faults))

    def enable(self, timeout_s: float = 1.0, clear_faults: bool = False) -> None:
        self.log.append(("enable", self.name, timeout_s, clear_faults))

    def begin_cycle(self, now_ns: int) -> None:
        self.log.append(("begin_cycle", self.name, now_ns))

    def read(self) -> Feedback:
        return Feedback(0.0, None, 0, self.seq, False)

    @property
    def sequence(self) -> int:
        return self.seq

    def supervise(self, now_ns: int) -> None:
        self.log.append(("supervise", self.name, now_ns))

    def quick_stop(self) -> None:
        self.log.append(("quick_stop", self.name))

    def disable(self) -> None:
        self.log.append(("disable", self.name))


class _StubMaster:
    def __init__(self, log: list[tuple[Any, ...]]) -> None:
        self.log = log

    @contextlib.contextmanager
    def sdo_session(self) -> Iterator[None]:
        self.log.append(("session open",))
        yield
        self.log.append(("session closed",))

    def begin_cycle(self, now_ns: int) -> None:
        self.log.append(("master cycle", now_ns))


class _StubTransport:
    def __init__(self) -> None:
        self.registered: list[int] = []
        self.closed = 0
        self.now_ns = FakeClock(0)

    def register(self, arbitration_id: int, handler: Any, *, remote: bool = False) -> None:
        self.registered.append(arbitration_id)

    def close(self) -> None:
        self.closed += 1


AXES = (AxisDriveConfig(name="coarse", node_id=1), AxisDriveConfig(name="fine", node_id=2))


def _group(master: bool, **cfg: Any) -> tuple[factory.DriveGroup, list[tuple[Any, ...]], list[_StubDrive]]:
    log: list[tuple[Any, ...]] = []
    drives = [_StubDrive("coarse", log), _StubDrive("fine", log)]
    config = DrivesConfig(protocol=DriveProtocol.CIA402, axes=AXES, **cfg)
    g = factory.DriveGroup(config, cast(CanTransport, _StubTransport()), cast(tuple[Drive, ...], tuple(drives)),
                           cast(Cia402Master, _StubMaster(log)) if master else None)
    return g, log, drives


@pytest.mark.parametrize("clear", [False, True])
def test_configure_in_one_sdo_session(clear: bool) -> None:
    g, log, _ = _group(master=True)
    g.configure(clear_faults=clear)
    assert log == [("session open",), ("configure", "coarse", clear), ("configure", "fine", clear),
                   ("session closed",)]
    g, log, _ = _group(master=False)
    g.configure(clear_faults=clear)
    assert log == [("configure", "coarse", clear), ("configure", "fine", clear)]


def test_configure_refuses_faults_by_default() -> None:
    g, log, _ = _group(master=True)
    g.configure()
    assert log[1:3] == [("configure", "coarse", False), ("configure", "fine", False)]


def test_enable_uses_the_config_timeout_unless_given() -> None:
    g, log, _ = _group(master=False, enable_timeout_s=2.5)
    g.enable()
    g.enable(0.25, clear_faults=True)
    assert log == [("enable", "coarse", 2.5, False), ("enable", "fine", 2.5, False),
                   ("enable", "coarse", 0.25, True), ("enable", "fine", 0.25, True)]


def test_cycle_supervise_and_stopping_fan_out_in_order() -> None:
    g, log, _ = _group(master=True)
    g.begin_cycle(7)
    g.supervise(8)
    g.quick_stop()
    g.disable()
    assert log == [("master cycle", 7), ("begin_cycle", "coarse", 7), ("begin_cycle", "fine", 7),
                   ("supervise", "coarse", 8), ("supervise", "fine", 8), ("quick_stop", "coarse"),
                   ("quick_stop", "fine"), ("disable", "coarse"), ("disable", "fine")]
    g, log, _ = _group(master=False)
    g.begin_cycle(9)
    assert log == [("begin_cycle", "coarse", 9), ("begin_cycle", "fine", 9)]


def test_lookup_sequences_and_freshness() -> None:
    g, _, drives = _group(master=False)
    assert g["fine"] is drives[1]
    drives[0].seq, drives[1].seq = 4, 9
    assert g.sequences() == [4, 9]
    done = g.all_fresh([4, 9])
    assert not done()
    drives[0].seq = 5
    assert not done()  # every drive must have a new sample
    drives[1].seq = 10
    assert done()
    with pytest.raises(ValueError, match=r"^all_fresh: 1 sequence numbers for 2 drives$"):  # a bug: say so at once
        g.all_fresh([4])
    seen = [5, 10]  # the daemon's way: one predicate, the list it reads updated in place every cycle
    done = g.all_fresh(seen)
    assert not done()
    drives[0].seq, drives[1].seq = 6, 11
    assert done()
    seen[:] = [6, 11]
    assert not done()
    seen.append(0)  # a list that grew after the predicate was made is the same bug
    drives[0].seq, drives[1].seq = 7, 12
    with pytest.raises(ValueError, match="zip"):
        done()


def test_any_fault_and_close() -> None:
    g, _, drives = _group(master=False)
    assert not g.any_fault
    drives[1].state = DriveState.FAULT
    assert g.any_fault
    g.close()
    assert cast(_StubTransport, g.transport).closed == 1


def test_build_drives_passes_every_cia402_option(tmp_path: Path) -> None:
    cfg = DrivesConfig(
        protocol=DriveProtocol.CIA402,
        axes=(AxisDriveConfig(name="coarse", node_id=1, software_limits_m=(-0.01, 0.2)),
              AxisDriveConfig(name="fine", node_id=2)),
        cycle_period_s=0.002, heartbeat_period_s=0.04, heartbeat_timeout_s=0.3, master_node_id=0x70,
        master_heartbeat_period_s=0.03, master_heartbeat_timeout_s=0.25, sdo_timeout_s=0.7,
        configure_timeout_s=3.0, sync_counter=True, eds_file=str(tmp_path / "x.eds"),
    )
    t = _StubTransport()
    g = factory.build_drives(cfg, cast(CanTransport, t))
    assert g.config is cfg and g.transport is cast(CanTransport, t)
    m = g.master
    assert m is not None
    assert (m.node_id, m.heartbeat_period_ns, m.sync_counter) == (0x70, 30_000_000, True)
    assert [d.name for d in g.drives] == ["coarse", "fine"]
    for d, a in zip(g.drives, cfg.axes, strict=True):
        assert isinstance(d, Cia402Drive)
        assert (d.node_id, d.master, d.scaling) == (a.node_id, m, cfg.axis_scaling(a))
        o = d.options
        assert (o.cycle_period_s, o.heartbeat_period_s, o.heartbeat_timeout_s, o.master_heartbeat_timeout_s,
                o.sdo_timeout_s, o.configure_timeout_s) == (0.002, 0.04, 0.3, 0.25, 0.7, 3.0)
        assert o.software_limits_m == a.software_limits_m
        assert o.eds_path == tmp_path / "x.eds"
    assert cast(Cia402Drive, g.drives[0]).options.software_limits_m == (-0.01, 0.2)
    assert cast(Cia402Drive, g.drives[1]).options.software_limits_m is None
    assert 0x181 in t.registered and 0x182 in t.registered and 0x770 in t.registered
    default = factory.build_drives(DrivesConfig(protocol=DriveProtocol.CIA402, axes=AXES[:1]),
                                   cast(CanTransport, _StubTransport()))
    assert cast(Cia402Drive, default.drives[0]).options.eds_path == DEFAULT_EDS


def test_build_drives_passes_every_odrive_option() -> None:
    cfg = DrivesConfig(protocol=DriveProtocol.ODRIVE, axes=(AxisDriveConfig(name="coarse", node_id=0),
                                                            AxisDriveConfig(name="fine", node_id=5)),
                       heartbeat_timeout_s=0.3, configure_timeout_s=3.0, cycle_period_s=0.002,
                       odrive_firmware=OdriveFirmware.V0_5)
    g = factory.build_drives(cfg, cast(CanTransport, _StubTransport()))
    assert g.master is None
    assert [(d.name, d.node_id) for d in g.drives] == [("coarse", 0), ("fine", 5)]
    for d, a in zip(g.drives, cfg.axes, strict=True):
        assert isinstance(d, ODriveDrive)
        assert d.scaling == cfg.axis_scaling(a)
        o = d.options
        assert (o.heartbeat_timeout_s, o.configure_timeout_s, o.cycle_period_s, o.firmware) == (
            0.3, 3.0, 0.002, OdriveFirmware.V0_5)


def test_build_transport_opens_the_configured_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[Any, ...]] = []

    def fake_open(interface: Any, channel: Any, bitrate: Any, **kw: Any) -> str:
        calls.append((interface, channel, bitrate, kw))
        return "transport"

    monkeypatch.setattr(factory.CanTransport, "open", staticmethod(fake_open))
    cfg = DrivesConfig(protocol=DriveProtocol.ODRIVE, axes=AXES, interface=Interface.VIRTUAL, channel="rmtc-f",
                       max_consecutive_tx_drops=4)
    clock = FakeClock(3)
    assert factory.build_transport(cfg, now_ns=clock) == "transport"
    bus = cfg.bus
    assert calls == [(bus.interface, "rmtc-f", bus.bitrate, {"now_ns": clock, "max_consecutive_tx_drops": 4})]


def test_build_drive_group_closes_the_bus_when_building_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    t = _StubTransport()
    got: list[Any] = []

    def fake_transport(cfg: DrivesConfig, now_ns: Any) -> _StubTransport:
        got.append((cfg, now_ns))
        return t

    monkeypatch.setattr(factory, "build_transport", fake_transport)

    def broken(cfg: DrivesConfig, transport: CanTransport) -> factory.DriveGroup:
        raise BusError(f"no such node on {cfg.protocol.value}")

    monkeypatch.setattr(factory, "build_drives", broken)
    cfg = DrivesConfig(protocol=DriveProtocol.ODRIVE, axes=AXES)
    clock = FakeClock(0)
    with pytest.raises(BusError, match=r"^no such node on odrive$"):
        factory.build_drive_group(cfg, now_ns=clock)
    assert t.closed == 1 and got == [(cfg, clock)]
    monkeypatch.setattr(factory, "build_drives", lambda cfg, transport: (cfg, transport))
    assert factory.build_drive_group(cfg, now_ns=clock) == (cfg, t)
    assert t.closed == 1  # not closed on success

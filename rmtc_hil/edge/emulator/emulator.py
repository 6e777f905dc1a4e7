"""The plant emulator: emulated drives + simulated stages on a python-can bus.

Two ways to run it:

(a) **In the daemon's thread** (``demo``, ``bench``): the loop calls :meth:`Emulator.service` right
    after it has sent its SYNC / torque commands. ``service(now_ns)`` drains what has been received
    (``recv(timeout=0)``), reacts to it and does the work that is due; it never blocks. With
    ``cia402.sdo_thread`` (the default) SDO requests are answered by a canopen Notifier thread on a
    second bus handle, so a master that blocks in an SDO transfer still gets its answer.
(b) **Standalone**: :meth:`Emulator.run_forever` services the bus on absolute 1 ms deadlines (and
    as soon as a frame arrives) until a stop event; ``rmtc-hil emulate`` and the vcan tests use it.
    :meth:`start_background` runs the same loop in a thread.

Clocks (``config.clock``):

Drive timing (``config.resolved_timing``, :mod:`rmtc_hil.core.timing`; default the family's real
preset): each drive's set-point goes through the timing's pipeline (whole-period delay, fraction),
its current-loop lag and, for a drive clock, its own encoder instants, exactly as in the offline
simulator. ``ideal`` is the old zero-delay lockstep.

- **LOCKSTEP, CiA 402**: on SYNC k each drive takes the torque of the last RPDO it received (after
  SYNC k−1) into its pipeline and integrates its plant over the period that ended with this SYNC;
  the encoders are sampled at their instants (at the SYNC for ``cia402-sync``) and TPDO1 is sent.
  With ``ideal`` the master's u_k, computed from y(t_k), acts over [t_k, t_k+1]; with
  ``cia402-sync`` it acts from the next SYNC, over [t_k+1, t_k+2], through a 0.2 ms lag.
- **ODrive firmware** (``config.odrive.firmware``): every axis speaks CAN Simple of firmware 0.6.x
  (default) or 0.5.x (ODrive v3.x boards): heartbeat layout, error bits (watchdog, estop, drive fault),
  Clear_Errors, Get_* answers per :mod:`rmtc_hil.core.protocol.odrive`; the cycle below is the same.
- **LOCKSTEP, ODrive**: a command cycle closes per :class:`~rmtc_hil.config.emulator.OdriveCycle`
  (default: every axis has received its Set_Input_Torque); then the torques enter the pipelines,
  the plants integrate one period, and each axis that sampled its encoder in it sends
  Get_Encoder_Estimates (on a drive clock a period may have none), which the master reads at the
  start of its next cycle. At power-up each axis sends one estimate of y(t₀).
- **REALTIME**: the plants advance by elapsed monotonic time (``now_ns`` of each service call and
  of each received frame) through the lag; a torque applies when received (delay 0) or at the next
  SYNC (delay ≥ 1); CiA 402 samples and sends TPDO1 on each SYNC, ODrive sends estimates every
  ``odrive.encoder_period_s`` stretched by the timing's drift.

A *cycle* is a SYNC (CiA 402) or a closed command cycle / encoder period (ODrive). Emulator time
(fault schedule) is ``cycle · period_s`` in LOCKSTEP and wall time since the first service in
REALTIME.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from typing import Any

import can
import canopen
import numpy as np

from rmtc_hil.config.emulator import ClockMode, EmulatorConfig, FaultKind, FaultSpec, OdriveCycle
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol.scaling import AxisScaling, DriveFamily
from rmtc_hil.core.timing import DriveTimingModel, EncoderClock, advance_period
from rmtc_hil.edge.emulator.cia402_node import EmulatedCia402Drive
from rmtc_hil.edge.emulator.faults import FaultEvent, FaultInjector
from rmtc_hil.edge.emulator.odrive_axis import EmulatedOdriveAxis
from rmtc_hil.edge.emulator.plant_bank import PlantBank
from rmtc_hil.edge.transport import Frame
from rmtc_hil.errors import BusError

_MAX_FRAMES_PER_SERVICE = 1024
_NOTIFIER_CYCLE_S = 0.1


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """A python-can bus; failures become BusError naming interface and channel."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusError(f"cannot open CAN interface {interface!r} channel {channel!r}: {exc}") from None


def _take_due(delayed: list[tuple[int, int, bytes]], cycle: int) -> list[tuple[int, int, bytes]]:
    """The delayed frames (release cycle, id or stage, data) due by ``cycle``, in order, taken out of
    ``delayed`` (in place: frames delayed meanwhile join the ones kept)."""
    due = [e for e in delayed if e[0] <= cycle]
    if due:
        delayed[:] = [e for e in delayed if e[0] > cycle]
    return due


class Emulator:
    """Emulated drives of ``config`` on ``bus``. Not thread-safe except where documented."""

    def __init__(
        self,
        config: EmulatorConfig,
        scaling: Sequence[AxisScaling],
        bus: can.BusABC,
        *,
        sdo_bus: can.BusABC | None = None,
        owns_buses: bool = False,
    ) -> None:
        self.config = config
        self.scaling = tuple(scaling)
        self.bus = bus
        self.sdo_bus = sdo_bus
        self._owns_buses = owns_buses
        self.period_s = config.period_s
        self.period_ns = round(config.period_s * 1e9)
        self.lockstep = config.clock is ClockMode.LOCKSTEP
        self.bank = PlantBank(config, self.scaling)
        #: the drives' timing (config.resolved_timing): set-point pipeline, current-loop lag and encoder
        #: clock per axis; torque is quantised on the wire, not here
        self.timing = config.resolved_timing
        jitter = np.random.SeedSequence([config.seed, 0x71]).spawn(len(config.stages))
        self.timing_models = [DriveTimingModel(self.timing, config.period_s, quantise=False,
                                               rng=np.random.default_rng(j)) for j in jitter]
        self._sampled = [True] * len(config.stages)
        self.faults = FaultInjector(tuple(s.name for s in config.stages), config.seed, config.period_s)
        for spec in config.faults:
            self.faults.add(spec)
        self.stats: Counter[str] = Counter()
        self.last_bus_error: str | None = None
        self.cycle = 0
        self._tx_delayed: list[tuple[int, int, bytes]] = []  # (release cycle, id, data)
        self._rx_delayed: list[tuple[int, int, bytes]] = []  # (release cycle, stage, data) of cyclic commands
        self._started_ns: int | None = None
        self._last_now_ns = 0
        self._last_advance_ns = 0
        self._next_encoder_ns = 0
        self._pending_axes: set[int] = set()
        self._injections: deque[FaultSpec] = deque()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        #: called as ``on_sample(cycle, now_ns)`` right after every encoder sample of all stages
        #: (``emulate --rrd`` records the true plant state from it); must not block
        self.on_sample: Callable[[int, int], None] | None = None
        self.network: canopen.Network | None = None
        self.cia402: list[EmulatedCia402Drive] = []
        self.odrive: list[EmulatedOdriveAxis] = []
        if config.family is DriveFamily.CIA402:
            self.network = canopen.Network(sdo_bus if sdo_bus is not None else bus)
            for i, (s, sc) in enumerate(zip(config.stages, self.scaling, strict=True)):
                self.cia402.append(
                    EmulatedCia402Drive(self, i, s.name, s.node_id, sc, config.cia402, self.network,
                                        inline_sdo=sdo_bus is None)
                )
            if sdo_bus is not None:
                self.network.notifier = can.Notifier(sdo_bus, self.network.listeners, _NOTIFIER_CYCLE_S)
        else:
            for i, (s, sc) in enumerate(zip(config.stages, self.scaling, strict=True)):
                self.odrive.append(EmulatedOdriveAxis(self, i, s.name, s.node_id, sc, config.odrive))
        self.drives: tuple[EmulatedCia402Drive | EmulatedOdriveAxis, ...] = (*self.cia402, *self.odrive)

    @classmethod
    def open(
        cls,
        config: EmulatorConfig,
        scaling: Sequence[AxisScaling],
        interface: str | None = None,
        channel: str | None = None,
    ) -> Emulator:
        """Open the bus of the config (or ``interface``/``channel``); SDO on a second handle."""
        from rmtc_hil.edge.canopen_log import route_canopen_logging

        route_canopen_logging()
        iface = interface or config.bus.interface
        chan = channel or config.bus.channel
        bus = open_bus(iface, chan)
        sdo_bus = None
        try:
            if config.family is DriveFamily.CIA402 and config.cia402.sdo_thread:
                filters = [{"can_id": co.COB_SDO_RX_BASE + s.node_id, "can_mask": 0x7FF, "extended": False}
                           for s in config.stages]
                sdo_bus = open_bus(iface, chan, can_filters=filters)
            return cls(config, scaling, bus, sdo_bus=sdo_bus, owns_buses=True)
        except BaseException:
            bus.shutdown()
            if sdo_bus is not None:
                sdo_bus.shutdown()
            raise

    # ------------------------------------------------------------------------------------------
    # Host interface (used by the drives)
    # ------------------------------------------------------------------------------------------
    def send(self, arbitration_id: int, data: bytes | bytearray) -> None:
        """Send a standard-id frame now (no injection, ``timeout=0``); a CanError is counted, never raised."""
        self._send(Frame.standard(arbitration_id, data, len(data)))

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0)
            self.stats["tx_frames"] += 1
        except can.CanError as exc:  # TX buffer full, bus down: counted, never silent
            self.stats["tx_errors"] += 1
            self.last_bus_error = str(exc)

    def send_cyclic(self, stage: int, msg: can.Message) -> None:
        """A cyclic frame (TPDO1 / encoder estimates): subject to drop and delay injection."""
        f = self.faults
        p = f.drop_tx_p[stage]
        if p and f.drop(p):
            self.stats["tx_dropped"] += 1
            return
        d = f.delay_tx[stage]
        if d:
            self._tx_delayed.append((self.cycle + d, msg.arbitration_id, bytes(msg.data)))
            self.stats["tx_delayed"] += 1
            return
        self._send(msg)

    def torque_limit_nm(self, stage: int) -> float | None:
        """The tightest active injected torque limit [N·m] of stage ``stage`` (None: none active)."""
        return self.faults.torque_limit_nm[stage]

    def heartbeat_lost(self, stage: int) -> bool:
        """True while a LOST_HEARTBEAT fault is active on stage ``stage``."""
        return self.faults.heartbeat_lost[stage]

    def count(self, key: str, n: int = 1) -> None:
        """Add ``n`` to ``stats[key]``."""
        self.stats[key] += n

    # ------------------------------------------------------------------------------------------
    # time
    # ------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Emulator time: cycles × period (LOCKSTEP) or wall time since start (REALTIME)."""
        if self.lockstep:
            return self.cycle * self.period_s
        if self._started_ns is None:
            return 0.0
        return (self._last_now_ns - self._started_ns) * 1e-9

    def _encoder_period_ns(self) -> int:
        """Realtime ODrive: the drive's encoder period (the timing's, else odrive.encoder_period_s), with drift."""
        t = self.timing
        base = t.encoder_period_s or self.config.odrive.encoder_period_s
        if t.encoder_clock is EncoderClock.DRIVE:
            base *= 1.0 + t.encoder_drift_ppm * 1e-6
        return round(base * 1e9)

    def _start(self, now_ns: int) -> None:
        self._started_ns = now_ns
        self._last_now_ns = now_ns
        self._last_advance_ns = now_ns
        self._next_encoder_ns = now_ns + self._encoder_period_ns()
        self._update_faults()
        for d in self.drives:
            d.boot(now_ns)

    # ------------------------------------------------------------------------------------------
    # the service call
    # ------------------------------------------------------------------------------------------
    def service(self, now_ns: int) -> None:
        """Drain received frames, react, do the work that is due. Never blocks."""
        if self._started_ns is None:
            self._start(now_ns)
        self._last_now_ns = now_ns
        if self._injections:
            self._take_injections()
        recv = self.bus.recv
        for _ in range(_MAX_FRAMES_PER_SERVICE):
            msg = recv(timeout=0)
            if msg is None:
                break
            self._dispatch(msg, now_ns)
        if not self.lockstep:
            self._advance_realtime(now_ns)
            self._update_faults()
            if self.odrive and now_ns >= self._next_encoder_ns:
                enc_ns = self._encoder_period_ns()
                self._next_encoder_ns += enc_ns
                if self._next_encoder_ns <= now_ns:
                    self._next_encoder_ns = now_ns + enc_ns
                self._odrive_sample_and_send()
        for d in self.drives:
            d.service(now_ns)

    def _dispatch(self, msg: can.Message, now_ns: int) -> None:
        if msg.is_error_frame:
            self.stats["rx_error_frames"] += 1
            return
        if msg.is_extended_id:
            return
        arb = msg.arbitration_id
        self.stats["rx_frames"] += 1
        if not self.lockstep:
            self._advance_realtime(now_ns)
        if self.cia402:
            if arb == co.COB_SYNC:
                self._cia402_cycle(now_ns)
                return
            if arb == co.COB_NMT:
                for d in self.cia402:
                    d.handle(arb, msg.data, now_ns)
                return
            for d in self.cia402:
                if arb in d.rx_ids:
                    if arb == d.rpdo_id and self._rx_fault(d.index, msg.data):
                        continue
                    d.handle(arb, msg.data, now_ns)
            return
        for i, a in enumerate(self.odrive):
            if arb in a.rx_ids:
                if arb == a.torque_id and not msg.is_remote_frame:
                    self._odrive_torque(i, a, msg, now_ns)
                else:
                    a.handle(arb, msg.data, now_ns, msg.is_remote_frame, msg.dlc)

    def _rx_fault(self, stage: int, data: bytes | bytearray) -> bool:
        """True when an injected RX drop/delay takes this cyclic command frame away (for now)."""
        f = self.faults
        p = f.drop_rx_p[stage]
        if p and f.drop(p):
            self.stats["rx_dropped"] += 1
            return True
        d = f.delay_rx[stage]
        if d:
            self._rx_delayed.append((self.cycle + 1 + d, stage, bytes(data)))
            self.stats["rx_delayed"] += 1
            return True
        return False

    def _release_rx(self, now_ns: int) -> None:
        if not self._rx_delayed:
            return
        for _, stage, data in _take_due(self._rx_delayed, self.cycle):
            if self.cia402:
                d = self.cia402[stage]
                d.handle(d.rpdo_id, data, now_ns)
            else:
                a = self.odrive[stage]
                a.handle(a.torque_id, data, now_ns)

    def _release_tx(self) -> None:
        if not self._tx_delayed:
            return
        for _, arb, data in _take_due(self._tx_delayed, self.cycle):
            self.send(arb, data)

    def _update_faults(self) -> None:
        for ev in self.faults.update(self.time_s, self.cycle):
            self._apply_event(ev)

    def _apply_event(self, ev: FaultEvent) -> None:
        s = ev.spec
        if s.kind is FaultKind.ENCODER_GLITCH:
            self.bank.glitch_m[ev.stage] += s.glitch_m
            self.stats["glitches"] += 1
        elif s.kind is FaultKind.DRIVE_FAULT:
            if self.cia402:
                code = co.EMCY_DEVICE_HARDWARE if s.error_code is None else s.error_code & 0xFFFF
                self.cia402[ev.stage].fault(code, s.error_register)
            else:
                bits = self.config.odrive.fault_axis_error if s.error_code is None else s.error_code
                self.odrive[ev.stage].fault(bits)

    def _latch(self) -> None:
        """Every drive takes its set-point now (SYNC, a closed ODrive cycle, or reception at d = 0):
        it enters the drive's timing pipeline. A drive whose power stage is off has no torque at once,
        whatever is still in the pipeline."""
        limits = self.faults.torque_limit_nm
        for i, d in enumerate(self.drives):
            u = d.applied_u_v(limits[i])
            m = self.timing_models[i]
            if d.torque_enabled:
                m.push(u)
            else:
                m.reset(0.0)

    def _advance_period(self) -> None:
        """Lockstep: integrate one period through every break-point of the drives' timing; encoder
        samples at their instants (``self._sampled[i]``: axis i sampled in this period)."""
        sampled = self._sampled
        for i in range(len(sampled)):
            sampled[i] = False
        advance_period(self.timing_models, self._step_stages, self._sample_stage, self.period_s)

    def _step_stages(self, us: list[float], t0: float, dt: float) -> None:
        """advance_period's step: every stage over dt with the mean torques ``us`` held."""
        u = self.bank.u_v
        for i, ui in enumerate(us):
            u[i] = ui
        self.bank.step(dt)

    def _sample_stage(self, i: int) -> None:
        """advance_period's encoder instant of stage i."""
        self.bank.sample(i)
        self._sampled[i] = True

    def _advance_realtime(self, now_ns: int) -> None:
        dt_ns = now_ns - self._last_advance_ns
        models = self.timing_models
        for d, m in zip(self.drives, models, strict=True):
            if not d.torque_enabled:
                m.reset(0.0)
        if dt_ns > 0:
            dt = dt_ns * 1e-9
            u = self.bank.u_v
            for i, m in enumerate(models):
                u[i] = m.hold(dt)
            self.bank.step(dt)
            self._last_advance_ns = now_ns
        if self.timing.input_delay_samples == 0:
            self._latch()  # a torque received now applies from now on (through the lag)

    # ---- CiA 402: one SYNC ---------------------------------------------------------------------
    def _cia402_cycle(self, now_ns: int) -> None:
        self.cycle += 1
        self.stats["cycles"] += 1
        if self.lockstep:
            self._release_rx(now_ns)
            self._update_faults()
            self._latch()
            self._advance_period()
        else:
            self._update_faults()
            if self.timing.input_delay_samples > 0:
                self._latch()  # a synchronous RPDO takes effect at the SYNC after its reception
            self.bank.sample_all()
        drives = self.cia402
        for d in drives:
            d.after_step()
        if self.on_sample is not None:
            self.on_sample(self.cycle, now_ns)
        self._release_tx()
        for d in drives:
            d.on_sync()

    # ---- ODrive: one command cycle -----------------------------------------------------------
    def _odrive_torque(self, i: int, axis: EmulatedOdriveAxis, msg: can.Message, now_ns: int) -> None:
        """A Set_Input_Torque on the bus. The cycle clock counts every such frame seen on the bus;
        whether the axis gets it (now, later, never) is up to RX drop/delay injection."""
        if not self.lockstep:
            if not self._rx_fault(i, msg.data):
                axis.handle(msg.arbitration_id, msg.data, now_ns)
            if self.timing.input_delay_samples == 0:
                self._latch()
            return
        if self.config.odrive.cycle is OdriveCycle.PER_FRAME:
            if not self._rx_fault(i, msg.data):
                axis.handle(msg.arbitration_id, msg.data, now_ns)
            self._odrive_cycle(now_ns)
            return
        pending = self._pending_axes
        # A second command before the others (the master has moved on), or the first axis's command
        # while others are pending: the master writes the axes in stage order, so axis 0 starts a
        # new cycle. Without the second rule an odd command left over from start-up (enable feeds
        # each axis's watchdog separately) would pair axis 0's command k with axis 1's k-1 forever:
        # a one-sample delay on every axis but the first.
        if i in pending or (i == 0 and pending):
            self._odrive_cycle(now_ns)
        if not self._rx_fault(i, msg.data):
            axis.handle(msg.arbitration_id, msg.data, now_ns)
        pending.add(i)
        if len(pending) == len(self.odrive):
            self._odrive_cycle(now_ns)

    def _odrive_cycle(self, now_ns: int) -> None:
        self._pending_axes.clear()
        self.cycle += 1
        self.stats["cycles"] += 1
        self._release_rx(now_ns)
        self._update_faults()
        self._latch()
        self._advance_period()
        if self.on_sample is not None:
            self.on_sample(self.cycle, self._last_now_ns)
        self._release_tx()
        for a, fresh in zip(self.odrive, self._sampled, strict=True):
            if fresh:  # the drive's own encoder clock may leave a cycle without a new estimate
                a.send_estimates()
            else:
                self.stats["encoder_periods_without_sample"] += 1

    def _odrive_sample_and_send(self) -> None:
        """Realtime: the drive's encoder period elapsed: sample every axis and send the estimates."""
        self.cycle += 1
        self.stats["cycles"] += 1
        if self.timing.input_delay_samples > 0:
            self._latch()
        self.bank.sample_all()
        if self.on_sample is not None:
            self.on_sample(self.cycle, self._last_now_ns)
        self._release_tx()
        for a in self.odrive:
            a.send_estimates()

    # ------------------------------------------------------------------------------------------
    # run-time fault injection
    # ------------------------------------------------------------------------------------------
    def inject(self, kind: FaultKind, stage: str | None = None, **kwargs: Any) -> FaultSpec:
        """Start a fault at the next :meth:`service` call (thread-safe: may be called from any thread).

        Same fields as a FaultSpec of the schedule, without at_s/at_cycle; ValueError on bad fields.
        """
        spec = FaultSpec(kind=kind, at_s=0.0, stage=stage, **kwargs)
        if stage is not None and stage not in self.faults.stage_names:
            raise ValueError(f"stage: unknown stage {stage!r}; stages are {list(self.faults.stage_names)}")
        self._injections.append(spec)
        return spec

    def _take_injections(self) -> None:
        while self._injections:
            spec = self._injections.popleft()
            self.faults.add(dataclasses.replace(spec, at_s=None, at_cycle=self.cycle))
        self._update_faults()

    # ------------------------------------------------------------------------------------------
    # standalone loop
    # ------------------------------------------------------------------------------------------
    def run_forever(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Service on absolute deadlines k·period (and at once when a frame arrives) until ``stop``."""
        now = time.monotonic_ns()
        end = None if duration_s is None else now + int(duration_s * 1e9)
        deadline = now
        period = self.period_ns
        recv = self.bus.recv
        while not stop.is_set():
            now = time.monotonic_ns()
            if end is not None and now >= end:
                break
            if now >= deadline:
                self.service(now)
                deadline += period
                if deadline <= now:  # a stall: skip the missed deadlines
                    self.stats["overruns"] += 1
                    deadline = now + period
                continue
            msg = recv(timeout=(deadline - now) * 1e-9)
            if msg is not None:
                t = time.monotonic_ns()
                if self._started_ns is None:
                    self._start(t)
                self._last_now_ns = t
                self._dispatch(msg, t)
                self.service(t)

    def start_background(self) -> None:
        """Run :meth:`run_forever` in a daemon thread (until :meth:`stop_background`)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.run_forever, args=(self._stop,), name="rmtc-emulator",
                                        daemon=True)
        self._thread.start()

    def stop_background(self) -> None:
        """Stop the :meth:`start_background` thread and join it (blocks up to 5 s); no-op if not running."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._thread = None

    def close(self) -> None:
        """Stop the background thread and the SDO Notifier (if any); shut the buses down if it owns them
        (``owns_buses``, as :meth:`open` sets). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_background()
        if self.network is not None and self.network.notifier is not None:
            self.network.notifier.stop(1.0)
            self.network.notifier = None
        if self._owns_buses:
            self.bus.shutdown()
            if self.sdo_bus is not None:
                self.sdo_bus.shutdown()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict[str, Any]:
        """Counters and final positions, for the one-line summary of ``emulate``."""
        out: dict[str, Any] = {
            "family": self.config.family.value,
            "clock": self.config.clock.value,
            "cycles": self.cycle,
            "time_s": round(self.time_s, 6),
        }
        for k in ("rx_frames", "tx_frames", "tx_errors", "tx_dropped", "tx_delayed", "rx_dropped", "rx_delayed",
                  "sdo_requests", "faults", "heartbeat_timeouts", "watchdog_timeouts", "overruns"):
            out[k] = self.stats.get(k, 0)
        out["positions_m"] = {s.name: p.position_m for s, p in zip(self.config.stages, self.bank.plants, strict=True)}
        return out

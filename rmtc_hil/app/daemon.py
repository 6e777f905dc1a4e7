"""The control daemon's cycle: read both stages' encoders, supervise, run the dual-stage RMTC, write.

One :class:`Daemon` owns the drive group (transport, drives, the CiA 402 master role), the control
law, the move queue, the safety supervisor and a telemetry sink. :meth:`Daemon.cycle` is the body of
the 1 kHz :class:`~rmtc_hil.edge.loop.FixedRateLoop`; it never blocks beyond the bounded wait for this
cycle's encoder frames, never logs and never allocates beyond floats (telemetry is a copy into a
preallocated ring). Operator commands (ctl) arrive through :meth:`Daemon.submit` into a bounded
queue drained at most one per cycle; status is a snapshot republished for ctl every ``status_every``
cycles (not built without a ctl server: bench, demo).

Cycle k (t = k·T on the loop's grid) reads as read → supervise → control → write::

    _read        group.begin_cycle (CiA 402: SYNC + the master's heartbeat when due); the in-process
                 peer (emulator of demo, bench, tests; its time is recorded apart); this cycle's
                 encoder frames, bounded by frame_wait_s; the drives' feedback
    _supervise   the pure Supervisor sees the bus, the drives and the frames (trips latch; a HOLD
                 cycle keeps the last command); a trip quick-stops and disables; operator commands
                 and the script feed the move queue
    _control     the reference at t (and at t + L, t − age for a delay-aware law), the law, then the
                 supervisor's clamp (|u|, du/dt, fine ±R); the law's observers get what was clamped
    _write       drive_i.write(u_i), telemetry (the signal table's channels through a generated
                 writer, a non-blocking copy), the status snapshot for ctl

The law is a :class:`StageLaw`: the single stage is wrapped (:class:`SingleStageLaw`) so that the
cycle never asks which law it has.

Exit paths: :meth:`shutdown` disables every drive (idempotent, never raises); the composition root
calls it in ``finally`` and from signal handlers via a controlled stop.
"""

from __future__ import annotations

import collections
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from rmtc_hil.core.controllers import ControlOutput, ReferenceSample, TrackingController
from rmtc_hil.core.dual import DualStageController
from rmtc_hil.core.moves import MoveQueue
from rmtc_hil.core.protocol.can_errors import BusState
from rmtc_hil.core.safety import FrameStatus, Mode, Supervisor
from rmtc_hil.edge.ctl import CtlCommand, CtlRequest, CtlServer
from rmtc_hil.edge.drives.base import DriveState
from rmtc_hil.edge.drives.factory import DriveGroup
from rmtc_hil.edge.loop import LoopStats
from rmtc_hil.edge.telemetry import (
    EVENTS_BUS,
    EVENTS_FAULTS,
    Channels,
    CycleRecord,
    EventLevel,
    TelemetrySink,
    drive_event_path,
)
from rmtc_hil.edge.telemetry.signals import compile_row_writer, write_constants
from rmtc_hil.errors import MoveRejected, RmtcError, SafetyTrip

NS = 1_000_000_000

Law = DualStageController | TrackingController


def run_inline(fn: Callable[[], object]) -> None:
    """Run a blocking drive operation in the loop's thread (no in-process peer to keep serviced)."""
    fn()


class StageLaw(Protocol):
    """What the cycle needs of a control law, whatever its number of stages."""

    @property
    def reference_offsets_s(self) -> tuple[float, float]:
        """(L, −age): the reference is also read at t + L and t − age (0, 0 for a delay-unaware law)."""
        ...

    def step(self, k: int, y1: float, y2: float, ref: ReferenceSample) -> StageCommand:
        """One step at cycle ``k`` from the measured positions y1, y2 [m] (y2 = 0 without a fine stage) and
        the reference: the commands [V] before the supervisor's clamp, and each stage's output."""
        ...

    def record_sent(self, u: list[float]) -> None:
        """The commands as the supervisor clamped them, the ones the drives got (observers, predictor)."""
        ...

    def reset(self, y1: float, y2: float) -> None:
        """At rest at the measured positions y1, y2 [m] (a re-anchor after a recovery)."""
        ...

    def velocity_mps(self) -> float:
        """The coarse stage's velocity estimate (a re-anchored move starts from it)."""
        ...


class StageCommand(NamedTuple):
    """One step of a law: the commands it asks for and each stage's output (None: no such stage)."""

    u1_v: float
    u2_v: float
    coarse: ControlOutput
    fine: ControlOutput | None


class SingleStageLaw:
    """A :class:`TrackingController` seen as a :class:`StageLaw` (no fine stage: y2 = 0, u2 = 0)."""

    def __init__(self, law: TrackingController) -> None:
        self.law = law
        self.reference_offsets_s = law.reference_offsets_s

    def step(self, k: int, y1: float, y2: float, ref: ReferenceSample) -> StageCommand:
        """The tracking law on y1 [m]; y2 is ignored, u2 = 0 and ``fine`` is None. ``coarse`` is the law's
        own output object, overwritten by the next step."""
        out = self.law.step(k, y1, ref)
        return StageCommand(float(out.u_v), 0.0, out, None)

    def record_sent(self, u: list[float]) -> None:
        """Give ``u[0]``, the clamped command [V] the drive got, to the law's observers and predictor."""
        self.law.record_sent(u[0])

    def reset(self, y1: float, y2: float) -> None:
        """Reset the law at rest at y1 [m]; y2 is ignored."""
        self.law.reset(y1)

    def velocity_mps(self) -> float:
        """The law's last velocity estimate [m/s]."""
        return float(self.law.out.velocity_mps)


class DualStageLaw:
    """A :class:`DualStageController` seen as a :class:`StageLaw`."""

    def __init__(self, law: DualStageController) -> None:
        self.law = law
        self.reference_offsets_s = law.reference_offsets_s

    def step(self, k: int, y1: float, y2: float, ref: ReferenceSample) -> StageCommand:
        """The dual-stage law on y1, y2 [m]: u1, u2 [V] as it saturated them, and the coarse and fine
        outputs (the law's own objects, overwritten by the next step)."""
        out = self.law.step(k, y1, y2, ref)
        return StageCommand(float(out.u1_v), float(out.u2_v), out.coarse, out.fine)

    def record_sent(self, u: list[float]) -> None:
        """Give ``u[0]``, ``u[1]``, the clamped commands [V] the drives got, to each stage's observers."""
        self.law.record_sent(u[0], u[1])

    def reset(self, y1: float, y2: float) -> None:
        """Reset both stages at rest at y1, y2 [m]."""
        self.law.reset(y1, y2)

    def velocity_mps(self) -> float:
        """The coarse stage's last velocity estimate [m/s]."""
        return float(self.law.coarse.out.velocity_mps)


def stage_law(law: Law) -> StageLaw:
    """The :class:`StageLaw` of a single- or dual-stage law (the one place that asks which it is)."""
    return DualStageLaw(law) if isinstance(law, DualStageController) else SingleStageLaw(law)


@dataclass(frozen=True)
class Peer:
    """An in-process emulator driven from the loop's own thread (demo, bench, tests).

    ``service(now_ns)`` answers this cycle's SYNC/commands; ``lockstep`` says its plant advances one
    period per SYNC (so the reference counts executed cycles); ``blocking`` runs a blocking drive
    operation (enable, fault reset) while the emulator answers from a thread of its own."""

    service: Callable[[int], None]
    lockstep: bool = False
    blocking: Callable[[Callable[[], object]], None] = run_inline


class Daemon:
    """See the module docstring. Built in one step by the composition root, every collaborator given."""

    def __init__(
        self,
        group: DriveGroup,
        law: Law,
        moves: MoveQueue,
        supervisor: Supervisor,
        sink: TelemetrySink,
        stats: LoopStats,
        *,
        period_s: float,
        peer: Peer | None = None,
        ctl: CtlServer | None = None,
        reference_from_cycles: bool = False,
        frame_wait_s: float = 0.5e-3,
        status_every: int = 50,
        command_queue: int = 16,
    ) -> None:
        self.group = group
        self.law = stage_law(law)
        self.dual = isinstance(law, DualStageController)
        self.moves = moves
        self.supervisor = supervisor
        self.sink = sink
        self.stats = stats
        self.period_s = period_s
        self.peer = peer
        #: the local control socket (run), polled once per cycle
        self.ctl = ctl
        #: runs a blocking drive operation from the loop thread; with an in-process emulator, it is
        #: serviced from its own thread meanwhile
        self.blocking = peer.blocking if peer is not None else run_inline
        #: reference time from executed cycles, not the wall-clock grid: with a lockstep emulator, whose
        #: plant advances one period per SYNC even when the loop skipped deadlines (overruns)
        self.lockstep_time = reference_from_cycles or (peer is not None and peer.lockstep)
        self.frame_wait_ns = round(frame_wait_s * NS)
        self.status_every = status_every
        self.drives = group.drives
        self.n_axes = len(self.drives)
        self.ref = ReferenceSample()
        #: (L, −age) of a delay-aware law (0, 0 otherwise): the reference is also read at t + L, t − age
        self.reference_offsets_s: tuple[float, float] = self.law.reference_offsets_s
        self.u = [0.0] * self.n_axes
        self.positions = [0.0] * self.n_axes
        self._seq = group.sequences()  #: updated in place by _supervise
        self._all_fresh = group.all_fresh(self._seq)  #: receive_until's done: every drive past _seq
        self._rx_latest_ns = 0  #: this cycle's newest fresh encoder frame (latency: frame in → torque out)
        self._out: StageCommand | None = None  #: this cycle's law output (None: the law did not step)
        #: commands from this process (scripts, signals, tests): the same requests ctl sends
        self.commands: collections.deque[CtlRequest] = collections.deque()
        self.script: collections.deque[float] = collections.deque()  #: moves fed to the queue as it drains
        #: queued again whenever :attr:`script` runs dry (``demo --loop``); cleared by a controlled stop
        self.script_loop: tuple[float, ...] = ()
        self.script_loop_until_s: float | None = None  #: stop re-queueing at this time (the move in hand finishes)
        self.command_capacity = command_queue
        self.status: dict[str, Any] = {}
        self.k = 0
        self.cycles = 0
        #: end the run on a trip (demo, bench); the daemon (run) instead latches and waits for ctl
        self.stop_on_fault = False
        self.last_command_error: str | None = None  #: why the last in-process command was refused
        self.controlled_stop = False  #: end the run once the moves are done
        self.stop_requested = False  #: a controlled stop was asked for (signal): script cleared, motion stopped
        self.faults = 0
        self.max_following_error_m = 0.0
        self._shut = False
        self.on_stop: Callable[[str], None] | None = None
        # telemetry: the row is preallocated; each cycle _log refills one record and a writer
        # generated once from the signal table (telemetry/signals.py) stores every channel from it
        self.channels: Channels = sink.channels
        self.row = np.zeros(len(self.channels), dtype=np.float64)
        self._row_view = self.row.data  # a memoryview: stores through it cost less than numpy's __setitem__
        # the viewer draws the supervisor's limits: what it clamps with, whatever the law asks for
        self.record = CycleRecord(limits=supervisor.cfg)
        write_constants(self.row, self.channels, self.record)  # the limits: once
        self._write_row = compile_row_writer(self.channels)
        # drive state changes become events on events/drive/<name> (checked once per cycle)
        self._drive_paths = [drive_event_path(d.name) for d in self.drives]
        self._drive_states: list[DriveState | None] = [None] * self.n_axes

    # ------------------------------------------------------------------ operator interface (any thread)

    def submit(self, action: CtlCommand | str, value: float | None = None) -> None:
        """Queue an operator command for the loop (move/stop/enable/disable/clear). Never blocks."""
        cmd = CtlCommand(action)
        if len(self.commands) >= self.command_capacity:
            raise RmtcError(f"command queue full ({self.command_capacity}); try again")
        if cmd is CtlCommand.MOVE:
            if value is None:
                raise MoveRejected("move: a target position [m] is required")
            self.moves.check_target(value)  # refuse beyond the limits at once, with a clear error
        self.commands.append(CtlRequest(cmd, value))

    def _handle_ctl(self, req: CtlRequest, t_s: float) -> None:
        """Answer one ctl request in the loop thread (``ok``/``fail`` set an Event: never waits)."""
        try:
            cmd = req.cmd
            if cmd is CtlCommand.MOVE:
                if self.supervisor.mode is not Mode.ENABLED:
                    req.fail(f"not enabled (mode {self.supervisor.mode.value}); enable first")
                    return
                assert req.position_m is not None
                req.ok(move_id=self.moves.push(req.position_m))
            elif cmd is CtlCommand.STOP:
                self.moves.stop(t_s)
                req.ok()
            elif cmd is CtlCommand.ENABLE:
                if self.supervisor.tripped:
                    req.fail(f"fault latched ({self.supervisor.fault_text()}); clear it first")
                    return
                if any(d.state is not DriveState.ENABLED for d in self.drives):
                    # drives disabled by a trip or a disable: walk them to enabled again. This blocks
                    # the loop for the enable sequence; no stage is under control meanwhile.
                    self.blocking(self.group.enable)
                self.supervisor.enable()
                req.ok(mode=self.supervisor.mode.value)
            elif cmd is CtlCommand.DISABLE:
                self.supervisor.disable()
                req.ok(mode=self.supervisor.mode.value)
            elif cmd is CtlCommand.CLEAR:
                faulted = [d for d in self.drives if d.state is DriveState.FAULT]
                if faulted:

                    def reset_faults() -> None:
                        for d in faulted:
                            d.clear_fault()

                    self.blocking(reset_faults)
                cleared = self.supervisor.clear()
                req.ok(cleared=cleared, mode=self.supervisor.mode.value)
            else:
                req.fail(f"{cmd.value}: not handled by the loop")
        except RmtcError as exc:
            req.fail(str(exc))

    def _drain_command(self, t_s: float) -> None:
        """One in-process command per cycle, handled exactly like a ctl request."""
        if not self.commands:
            return
        req = self.commands.popleft()
        self._handle_ctl(req, t_s)
        if req.reply is not None and not req.reply["ok"]:  # refused: reported in the status
            self.last_command_error = str(req.reply["error"])
            self.status = {**self.status, "last_command_error": self.last_command_error}

    # ------------------------------------------------------------------ the cycle

    def cycle(self, k: int, now_ns: int) -> None:
        """One control period: read → supervise → control → write (see the module docstring)."""
        if self.lockstep_time:
            k = self.cycles  # the plant advanced one period per executed cycle, whatever the wall clock did
        self.cycles += 1
        self.k = k
        t_s = k * self.period_s
        self._read(now_ns)
        self._supervise(k, now_ns, t_s)
        self._control(k, t_s)
        self._write(k, now_ns)

    def _read(self, now_ns: int) -> None:
        """SYNC, the in-process peer, this cycle's frames (bounded wait)."""
        group = self.group
        group.begin_cycle(now_ns)
        peer = self.peer
        if peer is not None:
            t0 = time.monotonic_ns()
            peer.service(now_ns)
            self.stats.record_peer(time.monotonic_ns() - t0)
        group.transport.receive_until(now_ns + self.frame_wait_ns, self._all_fresh)

    def _supervise(self, k: int, now_ns: int, t_s: float) -> None:
        """Everything that may stop or redirect motion, in this order: the supervisor sees the bus,
        then the drives (heartbeats, faults), then each drive's feedback (fresh, stale, lost); a trip
        quick-stops and disables the drives; a recovery re-anchors the law and the move at the
        measured position; then one in-process command, one ctl request and the script's moves."""
        supervisor = self.supervisor
        group = self.group
        supervisor.begin_cycle(k, now_ns)
        bus_state = group.transport.bus_state
        supervisor.observe_bus(bus_state is BusState.BUS_OFF, bus_state is BusState.ERROR_PASSIVE)
        group.supervise(now_ns)
        rx_latest = 0
        seq = self._seq
        for i, d in enumerate(self.drives):
            supervisor.observe_drive(i, d.state is DriveState.FAULT, d.fault_reason)
            fb = d.read()
            status = supervisor.observe_feedback(i, fb.sequence, fb.rx_time_ns, fb.position_m)
            seq[i] = fb.sequence
            if status is FrameStatus.FRESH or status is FrameStatus.RECOVERED:
                self.positions[i] = fb.position_m
                if fb.rx_time_ns > rx_latest:
                    rx_latest = fb.rx_time_ns
        self._rx_latest_ns = rx_latest
        if supervisor.take_disable():
            if supervisor.mode is Mode.FAULT:
                self.faults += 1
                group.quick_stop()
                if self.stop_on_fault and self.on_stop is not None:
                    self.on_stop(f"fault: {supervisor.fault_text()}")
            group.disable()
        if supervisor.take_reanchor():
            self._reanchor(t_s)
        self._drain_command(t_s)
        if self.ctl is not None:
            req = self.ctl.poll()
            if req is not None:
                self._handle_ctl(req, t_s)
        self._feed_script(k, now_ns, t_s)

    def _feed_script(self, k: int, now_ns: int, t_s: float) -> None:
        script = self.script
        if self.script_loop and self.script_loop_until_s is not None and t_s >= self.script_loop_until_s:
            self.script_loop = ()
            script.clear()
        if not script and self.script_loop:
            script.extend(self.script_loop)
        while script and len(self.moves.pending) < 2 and self.supervisor.mode is Mode.ENABLED:
            try:
                self.moves.push(script.popleft())
            except MoveRejected as exc:
                self.sink.log_event(k, now_ns, EVENTS_FAULTS, f"scripted move refused: {exc}", EventLevel.WARN)

    def _control(self, k: int, t_s: float) -> None:
        """The reference, the law, the supervisor's clamp; the law's observers get the clamped command."""
        supervisor = self.supervisor
        u = self.u
        if not supervisor.step_controller:
            self._out = None
            for i in range(self.n_axes):
                u[i] = supervisor.command(i, 0.0)
            return
        y_end = self._endpoint()
        self._set_reference(t_s, y_end)
        # the measurement is the position at the sample instant (t − age on a drive's own encoder
        # clock): compare it with the reference there, not at t
        ref = self.ref
        supervisor.check_following(ref.y_obs, y_end)
        fe = abs(ref.y_obs - y_end)
        if fe > self.max_following_error_m and supervisor.mode is Mode.ENABLED:
            self.max_following_error_m = fe
        pos = self.positions
        out = self.law.step(k, pos[0], pos[1] if self.dual else 0.0, ref)
        self._out = out
        u[0] = supervisor.command(0, out.u1_v)
        if self.dual:
            u[1] = supervisor.command(1, out.u2_v)
        self.law.record_sent(u)  # observers/predictor: what the drives really got

    def _set_reference(self, t_s: float, y_end: float) -> None:
        moves = self.moves
        moves.update(t_s, y_end)
        yd, vd, ad = moves.reference(t_s)
        yn, vn, _ = moves.reference(t_s + self.period_s)
        self.ref.set(yd, vd, ad, yn, vn)
        lead, obs = self.reference_offsets_s
        if lead or obs:  # a delay-aware law: the reference where its command acts and where it measured
            yl, vl, _ = moves.reference(t_s + lead)
            yln, vln, _ = moves.reference(t_s + lead + self.period_s)
            if obs:  # a drive that samples its encoder before the cycle starts
                yo, vo, _ = moves.reference(max(t_s + obs, 0.0))
            else:  # sampled at t: the reference there is the one just evaluated
                yo, vo = yd, vd
            self.ref.set_shifted(yl, vl, yln, vln, yo, vo)

    def _write(self, k: int, now_ns: int) -> None:
        """The commands to the drives, then telemetry and the status snapshot."""
        for i, d in enumerate(self.drives):
            d.write(self.u[i], now_ns)
        if self._rx_latest_ns:
            self.stats.record_latency(time.monotonic_ns() - self._rx_latest_ns)
        out = self._out
        y1 = self.positions[0]
        y2 = self.positions[1] if self.dual else 0.0
        self._log(k, now_ns, y1, y2, out.coarse if out is not None else None, out.fine if out is not None else None)
        ctl = self.ctl
        if ctl is not None and k % self.status_every == 0:  # only ctl reads the snapshot: none without it
            self._publish(k)
            ctl.publish(self.status)
        if self.controlled_stop and self.moves.done and not self.commands and not self.script:
            self.stop_requested = True
            if self.on_stop is not None:
                self.on_stop("controlled stop complete")

    def _endpoint(self) -> float:
        return self.positions[0] + self.positions[1] if self.dual else self.positions[0]

    def _reanchor(self, t_s: float) -> None:
        """After a recovery: the law and the move start again from the measured position."""
        pos = self.positions
        self.law.reset(pos[0], pos[1] if self.dual else 0.0)
        self.moves.reanchor(self._endpoint(), t_s, velocity_mps=self.law.velocity_mps())

    def _log(self, k: int, now_ns: int, y1: float, y2: float, coarse: ControlOutput | None,
             fine: ControlOutput | None) -> None:
        """This cycle's record (what every signal of the table is read from), the telemetry row (a
        copy into the sink's ring), then the supervisor's and drives' events."""
        c = self.record
        c.y1_m = y1
        c.y2_m = y2
        c.y_m = y1 + y2
        c.ref_m = self.ref.y_obs  # the reference at the measurement's sample instant (= y_d(t) without age)
        c.u1_v = self.u[0]
        c.u2_v = self.u[1] if self.dual else 0.0
        c.coarse = coarse  # None while the law is not stepped: its signals keep their last values
        c.fine = fine
        st = self.stats
        c.lateness_s = st.current_late_ns * 1e-9  # this cycle's wake-up
        c.overruns = st.current_overruns
        c.compute_s = st.last_compute_ns * 1e-9  # the previous cycle's (this one is not over)
        lat = st.last_latency_ns
        c.latency_s = lat * 1e-9 if lat is not None else None
        self._write_row(self._row_view, c)
        self.sink.log_cycle(k, now_ns, self.row)
        events = self.supervisor.events
        while events:
            ev = events.popleft()
            level = EventLevel.ERROR if ev.kind == "trip" else EventLevel.INFO
            path = EVENTS_BUS if ev.kind == "error_passive" else EVENTS_FAULTS
            self.sink.log_event(k, now_ns, path, f"{ev.kind}: {ev.message}", level)
        self._log_drive_states(k, now_ns)

    def _log_drive_states(self, k: int, now_ns: int) -> None:
        states = self._drive_states
        for j, d in enumerate(self.drives):
            st = d.state
            if st is not states[j]:
                states[j] = st
                level = EventLevel.ERROR if st is DriveState.FAULT else EventLevel.INFO
                # the drive's name in the text: the events table reads on its own, whatever the column widths
                text = f"{d.name}: {st.value}" + (f": {d.fault_reason}" if st is DriveState.FAULT else "")
                self.sink.log_event(k, now_ns, self._drive_paths[j], text, level)

    def _publish(self, k: int) -> None:
        """Status snapshot for ctl (a new dict swapped in; readers never see a half-written one)."""
        self.status = {
            "cycle": k,
            "mode": self.supervisor.mode.value,
            "fault": self.supervisor.fault_text(),
            "positions_m": list(self.positions),
            "endpoint_m": sum(self.positions[:2]) if self.dual else self.positions[0],
            "target_m": self.moves.target_m,
            "moves_completed": self.moves.completed,
            "moves_settled": self.moves.settled,
            "moves_pending": len(self.moves.pending),
            "u_v": list(self.u),
            "drives": {d.name: d.state.value for d in self.drives},
            "overruns": self.stats.overruns,
            "faults": self.faults,
            "telemetry_dropped": getattr(self.sink, "dropped", 0),
            "last_command_error": self.last_command_error,
        }

    # ------------------------------------------------------------------ exit paths

    def begin_controlled_stop(self, reason: str = "stop") -> None:
        """SIGINT/SIGTERM: stop the motion (minimum-time stop), then the loop ends and drives disable."""
        # (the demo's finish_script() has already set controlled_stop: a stop request must still cut
        # the script and stop the motion, once)
        if not self.stop_requested:
            self.stop_requested = True
            self.controlled_stop = True
            self.script_loop = ()
            self.script.clear()
            self.commands.append(CtlRequest(CtlCommand.STOP))

    def finish_script(self) -> None:
        """End the run once the scripted moves are done (demo, bench)."""
        self.controlled_stop = True

    def shutdown(self) -> None:
        """Disable every drive; idempotent, never raises (every exit path calls it)."""
        if self._shut:
            return
        self._shut = True
        for d in self.drives:  # the bus may be gone: keep disabling the others whatever fails
            with contextlib.suppress(Exception):
                d.write(0.0, time.monotonic_ns())
        for d in self.drives:
            with contextlib.suppress(Exception):
                d.disable()
        if self.peer is not None:  # an in-process emulator only sees the disable when serviced
            for _ in range(3):
                with contextlib.suppress(Exception):
                    self.peer.service(time.monotonic_ns())
        with contextlib.suppress(Exception):  # the recording ends with the drives' final states
            self._log_drive_states(self.k, time.monotonic_ns())

    def summary(self) -> dict[str, Any]:
        """The run's outcome, a new dict: moves completed and settled, faults (at least 1 if the supervisor
        ends in FAULT), the latched fault's text or None, the largest following error [m] while enabled,
        and the drives' faults cleared at start-up (``--clear-faults``). Reads the loop's state unlocked:
        call it once the loop has stopped."""
        return {
            "moves_completed": self.moves.completed,
            "moves_settled": self.moves.settled,
            "faults": self.faults + (1 if self.supervisor.mode is Mode.FAULT and self.faults == 0 else 0),
            "fault": self.supervisor.fault_text() if self.supervisor.fault is not None else None,
            "max_following_error_m": self.max_following_error_m,
            #: faults the drives were in at start-up, cleared because the operator said so (--clear-faults)
            "faults_cleared_at_start": {d.name: d.cleared_at_start for d in self.drives
                                        if getattr(d, "cleared_at_start", None)},
        }


__all__ = ["Daemon", "DualStageLaw", "Peer", "SafetyTrip", "SingleStageLaw", "StageLaw", "run_inline", "stage_law"]

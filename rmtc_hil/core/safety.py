"""The safety supervisor: pure, evaluated once per cycle with plain floats (no I/O, no clock).

Modes: DISABLED (outputs zero, drives disabled), ENABLED (commands pass through the limits), FAULT
(a latched trip: outputs zero, drives disabled, until :meth:`Supervisor.clear`).

Per cycle, in this order (the daemon's cycle; axis 0 = coarse, 1 = fine)::

    supervisor.begin_cycle(k, now_ns)
    supervisor.observe_bus(bus_off, error_passive)                    # transport flags
    supervisor.observe_drive(i, drive.state is DriveState.FAULT, drive.fault_reason)  # after drive.supervise
    supervisor.observe_feedback(i, fb.sequence, fb.rx_time_ns, fb.position_m)  # each axis
    if supervisor.take_disable():  disable every drive          # once, after a trip or a disable
    if supervisor.take_reanchor(): controller.reset(measured); moves.reanchor(measured, t)
    if supervisor.step_controller:                              # ENABLED and every axis has a fresh frame
        ref = moves.reference(t); supervisor.check_following(ref_y, endpoint_y)
        out = controller.step(...)
        u_i = supervisor.command(i, out.u_i)                    # clamps (|u|, du/dt, fine ±R) or trip
    else:
        u_i = supervisor.command(i, 0.0)                        # the held command, or 0 when not ENABLED
    drive_i.write(u_i, now_ns)

Missing or late encoder frames. A frame is *fresh* when its sequence differs from the last one
seen and it was received at most ``frame_max_age_s`` before the cycle. A cycle in which any axis
has no fresh frame is a HOLD cycle: the controller is NOT stepped (its state, including the
applied input u(k−1) its observers use, stays as it was: the measurement is "held" at the last
estimate) and every axis keeps the LAST command it was sent (zero-order hold, what a drive does
with a late frame anyway). Up to ``missing_frames_hold`` consecutive missing cycles of an axis
are held; one more trips MISSING_FRAMES (0 = trip on the first missing frame).

No stale replay. (1) When frames come back (status RECOVERED) the held command is discarded:
that cycle's command is computed by the controller from the fresh measurement; the reference is
a function of time and kept running through the hold, so it is current. (2) A trip drops the held
commands (outputs zero) and :meth:`clear` and :meth:`enable` request a RE-ANCHOR: the daemon
resets the controller at the measured position and the move queue holds there, dropping every
move queued before the fault, so nothing computed or queued before a fault acts after it.

Trips latch the first :class:`FaultReason` and its message; later ones are only counted.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from typing import NamedTuple

from rmtc_hil.core.limits import CoarseLimits, FineLimits, RangeAction, SafetyConfig
from rmtc_hil.errors import SafetyTrip

COARSE, FINE = 0, 1
_REL_TOL = 1e-9  # a request this much (relative) beyond a limit is still "at" the limit


class FaultReason(enum.Enum):
    POSITION_LIMIT = "position_limit"
    FOLLOWING_ERROR = "following_error"
    TORQUE_LIMIT = "torque_limit"
    RATE_LIMIT = "rate_limit"
    FINE_RANGE = "fine_range"
    MISSING_FRAMES = "missing_frames"
    DRIVE_FAULT = "drive_fault"
    HEARTBEAT_LOST = "heartbeat_lost"
    BUS_OFF = "bus_off"
    ERROR_PASSIVE = "error_passive"
    NON_FINITE = "non_finite"  #: a NaN or infinite position or command
    OVERSPEED = "overspeed"  #: a stage moved faster than its max_velocity_mps
    EXCEPTION = "exception"  #: the daemon caught an exception in its cycle
    EXTERNAL = "external"  #: any other caller-reported reason


class Mode(enum.Enum):
    DISABLED = "disabled"
    ENABLED = "enabled"
    FAULT = "fault"


class FrameStatus(enum.Enum):
    FRESH = "fresh"
    HOLD = "hold"  #: no fresh frame this cycle, within the hold budget
    RECOVERED = "recovered"  #: fresh again after one or more HOLD cycles
    TRIPPED = "tripped"  #: the hold budget is exhausted (MISSING_FRAMES latched)


class SafetyEvent(NamedTuple):
    k: int
    t_ns: int
    kind: str  #: "trip", "recovered", "error_passive", "enable", "disable", "clear", "suppressed"
    message: str


class _Axis:
    """Per-axis limits and state (plain attributes; no allocation per cycle)."""

    __slots__ = (
        "du_max", "gap", "held_u", "hi", "last_seq", "lo", "max_step_m", "missing", "missing_total", "name",
        "position", "range_action", "range_reason", "recovered", "seen", "step_valid", "trip_rate", "trip_u", "u_max",
    )

    def __init__(self, name: str, lo: float, hi_or_r: float, limits: CoarseLimits | FineLimits,
                 action: RangeAction, reason: FaultReason, period_s: float) -> None:
        self.name = name
        self.lo = lo
        self.u_max = limits.u_max_v
        self.du_max = limits.du_max_v_per_s * period_s if limits.du_max_v_per_s is not None else None
        self.trip_u = limits.trip_on_u_limit
        self.trip_rate = limits.trip_on_rate_limit
        self.range_action = action
        self.range_reason = reason
        self.hi = hi_or_r
        self.last_seq = 0  #: Feedback.sequence before any frame is 0 (see drives.base)
        self.seen = False  #: a fresh frame in the current cycle
        self.recovered = False  #: this cycle's fresh frame ended a gap
        self.missing = 0  #: consecutive cycles without a fresh frame
        self.missing_total = 0
        self.gap = 0  #: length of the last completed gap (set at recovery)
        self.position = 0.0  #: last fresh position
        self.held_u = 0.0  #: the last command sent (held through missing frames)
        v_max = getattr(limits, "max_velocity_mps", None)
        #: the largest position change between samples one period apart (None: no velocity limit)
        self.max_step_m = v_max * period_s if v_max is not None else None
        self.step_valid = False  #: position holds the previous cycle's sample (no gap since)


class Supervisor:
    """See the module docstring. ``period_s`` converts du/dt limits to per-cycle steps."""

    def __init__(self, cfg: SafetyConfig, period_s: float, *, event_capacity: int = 256) -> None:
        self.cfg = cfg
        self.period_s = period_s
        c = cfg.coarse
        self.axes: list[_Axis] = [
            _Axis("coarse", c.min_position_m, c.max_position_m, c, RangeAction.TRIP, FaultReason.POSITION_LIMIT,
                  period_s)
        ]
        if cfg.fine is not None:
            f = cfg.fine
            self.axes.append(
                _Axis("fine", -f.range_m, f.range_m, f, f.range_action, FaultReason.FINE_RANGE, period_s)
            )
        self.max_age_ns = round(cfg.frame_max_age_s * 1e9)
        self.hold_budget = cfg.missing_frames_hold
        self.mode = Mode.DISABLED
        self.fault: FaultReason | None = None
        self.fault_message = ""
        self.fault_k: int | None = None
        self.events: deque[SafetyEvent] = deque(maxlen=event_capacity)
        self.k = 0
        self.now_ns = 0
        self.holding = False
        self.recovered = False
        # counters
        self.hold_cycles = 0
        self.recoveries = 0
        self.u_clamps = 0
        self.rate_clamps = 0
        self.range_clamps = 0
        self.error_passive_count = 0
        self.suppressed_trips = 0
        self._error_passive = False
        self._disable_pending = False
        self._reanchor_pending = False

    # ----------------------------------------------------------------- operator actions

    def enable(self) -> None:
        """DISABLED → ENABLED (requests a re-anchor). Refused with :class:`SafetyTrip` while a fault is latched."""
        if self.mode is Mode.FAULT:
            raise SafetyTrip(f"fault latched ({self.fault_text()}); clear it first")
        if self.mode is Mode.DISABLED:
            self.mode = Mode.ENABLED
            for ax in self.axes:
                ax.held_u = 0.0
                ax.missing = 0
            self._reanchor_pending = True
            self._event("enable", "enabled")

    def disable(self) -> None:
        """ENABLED → DISABLED (outputs zero, drives to be disabled). A latched fault stays latched."""
        if self.mode is Mode.ENABLED:
            self.mode = Mode.DISABLED
            self._event("disable", "disabled")
        self._zero_outputs()
        self._disable_pending = True

    def clear(self) -> bool:
        """FAULT → DISABLED; returns False when nothing was latched. Requests a re-anchor; enable separately."""
        if self.mode is not Mode.FAULT:
            return False
        self._event("clear", f"cleared {self.fault_text()}")
        self.mode = Mode.DISABLED
        self.fault = None
        self.fault_message = ""
        self.fault_k = None
        for ax in self.axes:
            ax.missing = 0
        self._zero_outputs()
        self._reanchor_pending = True
        return True

    def trip(self, reason: FaultReason, message: str) -> None:
        """Latch ``reason`` (the first trip wins; later ones are counted as suppressed)."""
        if self.mode is Mode.FAULT:
            self.suppressed_trips += 1
            return
        self.mode = Mode.FAULT
        self.fault = reason
        self.fault_message = message
        self.fault_k = self.k
        self._zero_outputs()
        self._disable_pending = True
        self._event("trip", f"{reason.value}: {message}")

    # ----------------------------------------------------------------- per cycle

    def begin_cycle(self, k: int, now_ns: int) -> None:
        self.k = k
        self.now_ns = now_ns
        for ax in self.axes:
            ax.seen = False
            ax.recovered = False
        self.recovered = False

    def observe_bus(self, bus_off: bool, error_passive: bool) -> None:
        if bus_off:
            self.trip(FaultReason.BUS_OFF, "CAN bus-off")
        if error_passive and not self._error_passive:
            self.error_passive_count += 1
            if self.cfg.trip_on_error_passive:
                self.trip(FaultReason.ERROR_PASSIVE, "CAN controller error passive")
            else:
                self._event("error_passive", "CAN controller error passive")
        self._error_passive = error_passive

    def observe_drive(self, i: int, faulted: bool, fault_reason: str | None) -> None:
        """A faulted drive (``drive.state is DriveState.FAULT``) trips DRIVE_FAULT, or HEARTBEAT_LOST
        when its reason mentions the heartbeat. Trips in any mode (a fault must be seen and cleared)."""
        if faulted:
            why = fault_reason or "no reason given"
            reason = FaultReason.HEARTBEAT_LOST if "heartbeat" in why.lower() else FaultReason.DRIVE_FAULT
            self.trip(reason, f"drive {self.axes[i].name}: {why}")

    def heartbeat_lost(self, i: int, message: str = "heartbeat lost") -> None:
        self.trip(FaultReason.HEARTBEAT_LOST, f"drive {self.axes[i].name}: {message}")

    def observe_feedback(self, i: int, sequence: int, rx_time_ns: int, position_m: float) -> FrameStatus:
        """Classify axis ``i``'s frame for this cycle; checks the position of fresh frames.

        Position limits and the hold budget are enforced while ENABLED only (a disabled drive may
        be silent, and a stage outside its limits must be movable by hand); missing frames are
        counted in every mode and the count restarts at :meth:`enable`."""
        ax = self.axes[i]
        enabled = self.mode is Mode.ENABLED
        fresh = sequence != ax.last_seq and self.now_ns - rx_time_ns <= self.max_age_ns
        ax.last_seq = sequence
        if fresh and not math.isfinite(position_m):
            # a NaN compares false with every limit: it would pass as a position inside them
            self.trip(FaultReason.NON_FINITE, f"{ax.name}: encoder position {position_m!r}")
            self._update_hold()
            return FrameStatus.TRIPPED
        if fresh:
            ax.seen = True
            step = position_m - ax.position
            consecutive = ax.step_valid and not ax.missing
            ax.position = position_m
            ax.step_valid = True
            if (enabled and consecutive and ax.max_step_m is not None and abs(step) > ax.max_step_m):
                self.trip(FaultReason.OVERSPEED, f"{ax.name} moved {step:.6g} m in one period: "
                                                 f"{abs(step) / self.period_s:.4g} m/s, above max_velocity_mps "
                                                 f"{ax.max_step_m / self.period_s:.4g}")
            if ax.missing:
                ax.gap = ax.missing
                ax.missing = 0
                ax.recovered = True
                self.recoveries += 1
                self._event("recovered", f"{ax.name}: fresh frames after {ax.gap} missing cycle(s)")
                status = FrameStatus.RECOVERED
            else:
                status = FrameStatus.FRESH
            if enabled and (position_m < ax.lo or position_m > ax.hi) and ax.range_action is RangeAction.TRIP:
                self.trip(ax.range_reason, f"{ax.name} at {position_m:.9g} m, outside [{ax.lo:.9g}, {ax.hi:.9g}] m")
            self._update_hold()
            return status
        ax.missing += 1
        ax.missing_total += 1
        if enabled and ax.missing > self.hold_budget:
            self.trip(FaultReason.MISSING_FRAMES,
                      f"{ax.name}: {ax.missing} consecutive cycles without a fresh encoder frame "
                      f"(hold budget {self.hold_budget})")
            self._update_hold()
            return FrameStatus.TRIPPED
        self._update_hold()
        return FrameStatus.HOLD

    def _update_hold(self) -> None:
        holding = False
        recovered = False
        for ax in self.axes:
            if ax.missing:
                holding = True
            elif ax.recovered:
                recovered = True
        self.holding = holding
        self.recovered = recovered and not holding  #: frames are back this cycle (see gap_cycles)

    @property
    def gap_cycles(self) -> int:
        """Length of the gap that ended this cycle (the longest over the axes), 0 when none did."""
        return max((ax.gap for ax in self.axes if ax.recovered), default=0)

    @property
    def step_controller(self) -> bool:
        """True when the controller should be stepped: ENABLED and every axis has a fresh frame."""
        return self.mode is Mode.ENABLED and not self.holding

    def check_following(self, reference_m: float, position_m: float) -> None:
        """Trip FOLLOWING_ERROR when |reference − position| exceeds the limit (call only when stepping)."""
        e = reference_m - position_m
        lim = self.cfg.following_error_m
        if (e > lim or e < -lim) and self.mode is Mode.ENABLED:
            self.trip(FaultReason.FOLLOWING_ERROR,
                      f"|reference − position| = {abs(e):.6g} m > {lim:.6g} m "
                      f"(reference {reference_m:.9g} m, position {position_m:.9g} m)")

    def command(self, i: int, u_requested_v: float) -> float:
        """The command to send axis ``i`` this cycle.

        Not ENABLED: 0. Holding: the last command sent (``u_requested_v`` ignored). Otherwise the
        request after the fine-stage range clamp, the |u| clamp and the du/dt clamp (each may trip
        instead, as configured); the result is remembered as the held command."""
        ax = self.axes[i]
        if self.mode is not Mode.ENABLED:
            return 0.0
        if self.holding:
            if i == 0:
                self.hold_cycles += 1
            return ax.held_u
        u = u_requested_v
        if not math.isfinite(u):  # NaN passes every clamp (all comparisons false): never send it
            self.trip(FaultReason.NON_FINITE, f"{ax.name}: command {u!r} V from the control law")
            return 0.0
        if ax.range_action is RangeAction.CLAMP and (
            (ax.position >= ax.hi and u > 0.0) or (ax.position <= ax.lo and u < 0.0)
        ):
            u = 0.0  # at the end of the range: never push further out
            self.range_clamps += 1
        um = ax.u_max
        if u > um or u < -um:
            if ax.trip_u and abs(u) > um * (1.0 + _REL_TOL):
                self.trip(FaultReason.TORQUE_LIMIT, f"{ax.name}: |u| = {abs(u):.6g} V > {um:.6g} V")
                return 0.0
            u = um if u > 0.0 else -um
            self.u_clamps += 1
        du_max = ax.du_max
        if du_max is not None:
            du = u - ax.held_u
            if du > du_max or du < -du_max:
                if ax.trip_rate and abs(du) > du_max * (1.0 + _REL_TOL):
                    self.trip(FaultReason.RATE_LIMIT,
                              f"{ax.name}: |du| = {abs(du):.6g} V in one cycle > {du_max:.6g} V "
                              f"({du_max / self.period_s:.6g} V/s)")
                    return 0.0
                u = ax.held_u + (du_max if du > 0.0 else -du_max)
                self.rate_clamps += 1
        ax.held_u = u
        return u

    # ----------------------------------------------------------------- daemon hand-shakes

    def take_disable(self) -> bool:
        """True once after a trip or :meth:`disable`: the daemon must disable every drive now."""
        if self._disable_pending:
            self._disable_pending = False
            return True
        return False

    def take_reanchor(self) -> bool:
        """True once after :meth:`enable` or :meth:`clear`: reset the controller and the move queue
        at the measured position before the next controller step."""
        if self._reanchor_pending:
            self._reanchor_pending = False
            return True
        return False

    # ----------------------------------------------------------------- reporting

    @property
    def tripped(self) -> bool:
        return self.mode is Mode.FAULT

    def fault_text(self) -> str:
        if self.fault is None:
            return "none"
        return f"{self.fault.value}: {self.fault_message}"

    def missing_frames(self, i: int) -> int:
        """Total cycles without a fresh frame on axis ``i``."""
        return self.axes[i].missing_total

    def status(self) -> dict[str, object]:
        """For ctl status / summaries (allocates; call every ~50 cycles, not every cycle)."""
        return {
            "mode": self.mode.value,
            "fault": self.fault.value if self.fault is not None else None,
            "fault_message": self.fault_message or None,
            "fault_cycle": self.fault_k,
            "holding": self.holding,
            "hold_cycles": self.hold_cycles,
            "recoveries": self.recoveries,
            "missing_frames": {ax.name: ax.missing_total for ax in self.axes},
            "u_clamps": self.u_clamps,
            "rate_clamps": self.rate_clamps,
            "range_clamps": self.range_clamps,
            "error_passive_count": self.error_passive_count,
            "suppressed_trips": self.suppressed_trips,
        }

    def _zero_outputs(self) -> None:
        for ax in self.axes:
            ax.held_u = 0.0

    def _event(self, kind: str, message: str) -> None:
        self.events.append(SafetyEvent(self.k, self.now_ns, kind, message))

"""A queue of point-to-point moves, each a minimum-time trajectory planned when it starts (pure).

Each move is an end-point target [m]. When the previous move has settled (or at once when idle),
the next one is planned with :func:`rmtc_hil.core.trajectory.plan` FROM THE MEASURED POSITION at
that cycle, on the plant ÿ + aẏ = b·u with |u| ≤ ``u_nominal_v``: the normalised plan uses
b·u_nominal and, when a Coulomb friction C_f [V] is configured, Remark 1 with
f_c = C_f/u_nominal. Targets outside ``[min_position_m, max_position_m]`` are refused with
:class:`~rmtc_hil.errors.MoveRejected` naming the target and the limits.

Per stepping cycle (times in seconds on the loop's grid, ``k·period``)::

    moves.update(t, measured_m)          # starts the next move / detects settling
    y_d, v_d, a_d = moves.reference(t)   # pure: may also be called at t + period (rmtc-ff)

Settling: after the move's final time t_f, the move is settled once |measured − target| ≤
``settle_band_m`` has held for ``settle_dwell_s``; if that has not happened ``settle_timeout_s``
after t_f, the move is completed unsettled and the queue goes on. :meth:`MoveQueue.stop` plans the
minimum-time stop (full deceleration from the reference velocity, then hold) and drops the queue;
:meth:`MoveQueue.reanchor` (after a fault is cleared or at enable) drops everything and holds at
the measured position. The reference is evaluated with scalar math (no numpy per cycle).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

from rmtc_hil.core.plant import check_plant_ab
from rmtc_hil.core.trajectory import MinimumTimeTrajectory, _log1p_over_x, _phi, plan
from rmtc_hil.errors import MoveRejected

_SERIES_X = 1e-3


def _g(x: float) -> float:
    """(1 − e^(−x))/x, → 1 at 0."""
    if abs(x) < _SERIES_X:
        return 1.0 - x / 2.0 + x * x / 6.0 - x**3 / 24.0
    return -math.expm1(-x) / x


def _psi(x: float) -> float:
    """(x − 1 + e^(−x))/x², → 1/2 at 0."""
    if abs(x) < _SERIES_X:
        return 0.5 - x / 6.0 + x * x / 24.0 - x**3 / 120.0
    return (x + math.expm1(-x)) / (x * x)


@dataclass(frozen=True)
class MovePlant:
    """The nominal plant the moves are planned on."""

    a: float  #: viscous pole c/H [1/s], >= 0
    b: float  #: input gain 1/H [m/s² per V], > 0
    u_nominal_v: float = 1.0  #: the |u| the plan uses (a margin below the controller's u_max)
    coulomb_v: float = 0.0  #: Coulomb friction C_f [V]; > 0 plans with Remark 1

    def __post_init__(self) -> None:
        check_plant_ab(self.a, self.b)
        if not (math.isfinite(self.u_nominal_v) and self.u_nominal_v > 0):
            raise ValueError(f"u_nominal_v: got {self.u_nominal_v!r}, expected a finite number > 0")
        if not (math.isfinite(self.coulomb_v) and 0 <= self.coulomb_v < self.u_nominal_v):
            raise ValueError(f"coulomb_v: got {self.coulomb_v!r}, expected a value in [0, u_nominal_v)")

    @property
    def b_plan(self) -> float:
        return self.b * self.u_nominal_v

    @property
    def coulomb_normalised(self) -> float:
        return self.coulomb_v / self.u_nominal_v

    def plan(self, start_m: float, target_m: float) -> MinimumTimeTrajectory:
        return plan(self.a, self.b_plan, target_m - start_m, start=start_m, coulomb=self.coulomb_normalised)


class _Profile:
    """Bang-bang profile in scalar form: accelerate (b1) to t_s, decelerate (b2) to rest at t_f.

    Times from the profile's start; a stop is the decelerating part alone (t_s = 0)."""

    __slots__ = ("a", "b1", "b2", "sign", "t_f", "t_s", "vs", "y0", "y_end", "ys")

    def __init__(self, y0: float, sign: float, a: float, b1: float, b2: float, vs: float, t_s: float,
                 t_f: float, y_end: float) -> None:
        self.y0, self.sign, self.a, self.b1, self.b2 = y0, sign, a, b1, b2
        self.vs, self.t_s, self.t_f, self.y_end = vs, t_s, t_f, y_end
        self.ys = b1 * t_s * t_s * _psi(a * t_s) if t_s > 0.0 else 0.0

    @classmethod
    def of(cls, traj: MinimumTimeTrajectory) -> _Profile:
        return cls(traj.start, traj.sign, traj.a, traj.b_accel, traj.b_decel, abs(traj.v_s), traj.t_s, traj.t_f,
                   traj.target)

    @classmethod
    def stop_from(cls, y0: float, v0: float, a: float, b2: float) -> _Profile:
        """Full deceleration from velocity v0 at y0 to rest."""
        vs = abs(v0)
        sign = 1.0 if v0 >= 0 else -1.0
        x = a * vs / b2
        t_f = vs / b2 * _log1p_over_x(x)
        dist = -vs * vs / b2 * _phi(x)
        return cls(y0, sign, a, b2, b2, vs, 0.0, t_f, y0 + sign * dist)

    def at(self, t: float) -> tuple[float, float, float]:
        if t <= 0.0:
            if self.t_s == 0.0 and self.t_f > 0.0:  # a stop starts at full speed
                return self.y0, self.sign * self.vs, -self.sign * (self.a * self.vs + self.b2)
            return self.y0, 0.0, 0.0
        if t >= self.t_f:
            return self.y_end, 0.0, 0.0
        s, a = self.sign, self.a
        if t < self.t_s:
            x = a * t
            b1 = self.b1
            return self.y0 + s * b1 * t * t * _psi(x), s * b1 * t * _g(x), s * b1 * math.exp(-x)
        tau = t - self.t_s
        x = a * tau
        g = _g(x)
        vs, b2 = self.vs, self.b2
        y = self.ys + vs * tau * g - b2 * tau * tau * _psi(x)
        v = vs * math.exp(-x) - b2 * tau * g
        return self.y0 + s * y, s * v, -s * (a * vs + b2) * math.exp(-x)


class MoveState(enum.Enum):
    IDLE = "idle"  #: holding position, nothing queued
    MOVING = "moving"  #: before t_f of the active move
    SETTLING = "settling"  #: after t_f, waiting for the settle band and dwell
    STOPPING = "stopping"  #: a planned stop


@dataclass(frozen=True)
class MoveRecord:
    """A finished move (for summaries)."""

    move_id: int
    start_m: float
    target_m: float
    t_start_s: float
    t_f: float  #: planned duration [s]
    settled: bool
    settle_time_s: float | None  #: from the start of the move to settled (incl. the dwell)


class MoveQueue:
    """See the module docstring."""

    def __init__(
        self,
        plant: MovePlant,
        min_position_m: float,
        max_position_m: float,
        *,
        settle_band_m: float = 10e-6,
        settle_dwell_s: float = 5e-3,
        settle_timeout_s: float = 1.0,
        capacity: int = 32,
        hold_m: float = 0.0,
        history: int = 256,
    ) -> None:
        if not min_position_m < max_position_m:
            raise ValueError(f"min_position_m ({min_position_m}) must be < max_position_m ({max_position_m})")
        self.plant = plant
        self.min_m = float(min_position_m)
        self.max_m = float(max_position_m)
        self.settle_band_m = settle_band_m
        self.settle_dwell_s = settle_dwell_s
        self.settle_timeout_s = settle_timeout_s
        self.capacity = capacity
        self.pending: deque[tuple[int, float]] = deque()
        self.history: deque[MoveRecord] = deque(maxlen=history)
        self.state = MoveState.IDLE
        self.completed = 0
        self.settled = 0
        self._next_id = 1
        self._hold = _Profile(hold_m, 1.0, plant.a, plant.b_plan, plant.b_plan, 0.0, 0.0, 0.0, hold_m)
        self._profile = self._hold
        self._t0 = 0.0
        self._active_id = 0
        self._active_start = hold_m
        self._in_band_since: float | None = None

    # ----------------------------------------------------------------- commands (ctl, scripts)

    def check_target(self, target_m: float) -> float:
        """The target as a float, or :class:`MoveRejected` (not finite, beyond the limits)."""
        try:
            t = float(target_m)
        except (TypeError, ValueError):
            raise MoveRejected(f"move target {target_m!r} is not a number") from None
        if not math.isfinite(t):
            raise MoveRejected(f"move target {target_m!r} is not a finite number")
        if not self.min_m <= t <= self.max_m:
            raise MoveRejected(
                f"move to {t:.9g} m refused: outside the software limits [{self.min_m:.9g}, {self.max_m:.9g}] m"
            )
        return t

    def push(self, target_m: float) -> int:
        """Queue a move to ``target_m``; returns its id. Raises :class:`MoveRejected`."""
        t = self.check_target(target_m)
        if len(self.pending) >= self.capacity:
            raise MoveRejected(f"move to {t:.9g} m refused: {self.capacity} moves already queued")
        mid = self._next_id
        self._next_id += 1
        self.pending.append((mid, t))
        return mid

    def stop(self, now_s: float) -> None:
        """Drop the queue and plan the minimum-time stop from the reference's current state."""
        self.pending.clear()
        if self.state in (MoveState.IDLE, MoveState.STOPPING):
            return
        if self.state in (MoveState.MOVING, MoveState.SETTLING):
            self._finish(now_s, settled=False)
        y, v, _ = self._profile.at(now_s - self._t0)
        p = self.plant
        b2 = p.b_plan * (1.0 + p.coulomb_normalised)
        self._profile = _Profile.stop_from(y, v, p.a, b2)
        self._t0 = now_s
        self.state = MoveState.STOPPING

    def reanchor(self, position_m: float, now_s: float, velocity_mps: float = 0.0) -> None:
        """Drop every queued and active move; the reference restarts at the MEASURED state (after a
        fault is cleared, at enable): it holds at ``position_m`` or, when the stage still moves,
        follows the minimum-time stop from (``position_m``, ``velocity_mps``) and holds there."""
        self.pending.clear()
        if self.state in (MoveState.MOVING, MoveState.SETTLING):
            self._finish(now_s, settled=False)
        self._hold_at(position_m)
        if velocity_mps != 0.0 and math.isfinite(velocity_mps):
            p = self.plant
            self._profile = _Profile.stop_from(position_m, velocity_mps, p.a, p.b_plan * (1.0 + p.coulomb_normalised))
            self._t0 = now_s
            self.state = MoveState.STOPPING

    # ----------------------------------------------------------------- per cycle

    def update(self, now_s: float, measured_m: float) -> None:
        """Advance: detect settling of the active move, start the next one from ``measured_m``."""
        st = self.state
        if st is MoveState.MOVING and now_s - self._t0 >= self._profile.t_f:
            st = self.state = MoveState.SETTLING
            self._in_band_since = None
        if st is MoveState.SETTLING:
            t_after = now_s - self._t0 - self._profile.t_f
            if abs(measured_m - self._profile.y_end) <= self.settle_band_m:
                if self._in_band_since is None:
                    self._in_band_since = now_s
                if now_s - self._in_band_since >= self.settle_dwell_s:
                    self._finish(now_s, settled=True)
                    self._hold_at(self._profile.y_end)
                    st = MoveState.IDLE
            else:
                self._in_band_since = None
                if t_after >= self.settle_timeout_s:
                    self._finish(now_s, settled=False)
                    self._hold_at(self._profile.y_end)
                    st = MoveState.IDLE
        elif st is MoveState.STOPPING and now_s - self._t0 >= self._profile.t_f:
            self._hold_at(self._profile.y_end)
            st = MoveState.IDLE
        if st is MoveState.IDLE and self.pending:
            mid, target = self.pending.popleft()
            self._profile = _Profile.of(self.plant.plan(measured_m, target))
            self._t0 = now_s
            self._active_id = mid
            self._active_start = measured_m
            self.state = MoveState.MOVING

    def reference(self, now_s: float) -> tuple[float, float, float]:
        """(y_d, ẏ_d, ÿ_d) at ``now_s`` (pure)."""
        return self._profile.at(now_s - self._t0)

    # ----------------------------------------------------------------- reporting

    @property
    def done(self) -> bool:
        """Nothing queued and nothing moving (every move finished, settled or not)."""
        return self.state is MoveState.IDLE and not self.pending

    @property
    def target_m(self) -> float:
        """Where the reference ends (the active move's target, or the hold position)."""
        return self._profile.y_end

    @property
    def active_move_id(self) -> int | None:
        return self._active_id if self.state in (MoveState.MOVING, MoveState.SETTLING) else None

    def _hold_at(self, y: float) -> None:
        self._hold.y0 = self._hold.y_end = y
        self._profile = self._hold
        self.state = MoveState.IDLE

    def _finish(self, now_s: float, *, settled: bool) -> None:
        self.completed += 1
        if settled:
            self.settled += 1
        self.history.append(MoveRecord(
            self._active_id, self._active_start, self._profile.y_end, self._t0, self._profile.t_f, settled,
            now_s - self._t0 if settled else None,
        ))
        self._active_id = 0

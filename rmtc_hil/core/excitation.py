"""Excitation for identification (pure; time is an argument).

The stage is held near the centre of its travel by a low-gain PD tracking a slow reference of
**constant-velocity sweeps** (trapezoidal velocity, several speeds, both directions: they separate
viscous from Coulomb friction, in each direction), and a **multisine** torque (Schroeder phases,
tones between the PD bandwidth and the fit filter's pass band: acceleration content for H) is added
on top — always: a plan without it (sweeps alone, fewer than 3 tones, a zero amplitude) is refused
(``ValueError``), since the PD's response to encoder noise would then be most of the acceleration
the fit sees. Every amplitude is bounded by the configured travel, torque (|u| ≤ u_max) and velocity limits
using a rough nominal model (the config's stage parameters; they need not be accurate — they only
scale the design, the fit does not use them):

- sweep span = the travel minus a margin; top sweep speed ≤ the velocity limit, the speed the
  torque budget can hold against nominal viscous + Coulomb friction, and a speed that keeps each
  pass long enough to be used by the fit;
- PD stiffness: a friction mismatch (the larger of the nominal level and 10 % of u_max, plus 30 % of
  the nominal viscous force) lags the reference by at most 40 % of the margin;
- multisine: peak torque ≤ 35 % of u_max, velocity peak ≤ 40 % of the current sweep speed (it is
  scaled by |ṙ|/v_top, so the velocity never reverses during a sweep and the friction sign is known
  there), position excursion ≤ 35 % of the margin (closed-loop response of the nominal model).

:class:`ExcitationController` is the per-sample law, ``step(t_s, y_m) -> u_v`` (saturated); it trips
(:class:`~rmtc_hil.errors.SafetyTrip`) when the measured position leaves the travel minus a guard
band or the velocity exceeds the limit. :func:`simulate_excitation` runs it against a
:class:`~rmtc_hil.core.plant.MassDamperPlant` and :class:`~rmtc_hil.core.plant.Encoder`; the bus
version runs the same controller against a drive.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmtc_hil.core.identify import StageRecording
from rmtc_hil.core.plant import Encoder, MassDamperPlant, StageParams
from rmtc_hil.core.timing import DriveTiming, DriveTimingModel, advance_period
from rmtc_hil.errors import SafetyTrip

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ExcitationLimits:
    """What the experiment must respect, for one stage."""

    travel_m: tuple[float, float]  #: the stage's allowed position range (absolute)
    u_max_v: float  #: |u| bound (the drive's torque limit in volts of the control law)
    v_max_mps: float  #: velocity bound
    margin_fraction: float = 0.3  #: of the half-travel kept free at each end by the sweeps

    def __post_init__(self) -> None:
        lo, hi = self.travel_m
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"travel_m: expected (low, high) with low < high, got {self.travel_m}")
        if not self.u_max_v > 0:
            raise ValueError(f"u_max_v: expected > 0, got {self.u_max_v}")
        if not self.v_max_mps > 0:
            raise ValueError(f"v_max_mps: expected > 0, got {self.v_max_mps}")
        if not 0.05 <= self.margin_fraction < 0.9:
            raise ValueError(f"margin_fraction: expected in [0.05, 0.9), got {self.margin_fraction}")

    @property
    def centre_m(self) -> float:
        return 0.5 * (self.travel_m[0] + self.travel_m[1])

    @property
    def half_travel_m(self) -> float:
        return 0.5 * (self.travel_m[1] - self.travel_m[0])


@dataclass(frozen=True)
class Segment:
    """One reference piece: from y0 (at t0) a trapezoidal move of signed distance over ``duration``."""

    t0: float
    y0: float
    distance: float
    speed: float
    accel: float
    duration: float

    def sample(self, t: float) -> tuple[float, float, float]:
        tau = min(max(t - self.t0, 0.0), self.duration)
        d = abs(self.distance)
        s = 1.0 if self.distance >= 0 else -1.0
        if d == 0.0:
            return self.y0, 0.0, 0.0
        t_acc = self.speed / self.accel
        if 2 * t_acc >= self.duration:  # triangular profile
            t_acc = 0.5 * self.duration
        v_peak = self.accel * t_acc
        t_dec = self.duration - t_acc
        if tau < t_acc:
            p, v, a = 0.5 * self.accel * tau * tau, self.accel * tau, self.accel
        elif tau < t_dec:
            p, v, a = 0.5 * self.accel * t_acc * t_acc + v_peak * (tau - t_acc), v_peak, 0.0
        else:
            r = self.duration - tau
            p, v, a = d - 0.5 * self.accel * r * r, self.accel * r, -self.accel
        if tau >= self.duration:
            v, a = 0.0, 0.0
        return self.y0 + s * p, s * v, s * a


def _move_duration(distance: float, speed: float, accel: float) -> float:
    d = abs(distance)
    if d == 0.0:
        return 0.0
    if speed * speed / accel >= d:  # never reaches the cruise speed
        return 2.0 * math.sqrt(d / accel)
    return d / speed + speed / accel


@dataclass(frozen=True)
class ExcitationPlan:
    """The designed experiment for one stage (all amplitudes already bounded)."""

    duration_s: float
    centre_m: float
    span_m: float  #: sweeps go centre ± span
    speeds_mps: tuple[float, ...]
    accel_mps2: float
    freqs_hz: tuple[float, ...]
    amps_v: tuple[float, ...]
    phases_rad: tuple[float, ...]
    kp_v_per_m: float
    kd_v_per_mps: float
    ff_h: float  #: nominal H, c, C used for feed-forward of the reference only
    ff_c: float
    ff_coulomb_v: float
    u_max_v: float
    v_max_mps: float
    travel_m: tuple[float, float]
    #: gain of the friction feed-forward learnt per direction [V/(m·s)] (0: none, the law as before): while
    #: the reference moves one way, that direction's level integrates the tracking error (module docstring)
    ki_friction_v_per_ms: float = 0.0
    friction_max_v: float = 0.0  #: the learnt levels are kept within [0, this]
    #: beyond this lag [m] the learnt level also ramps at ``friction_rate_v_per_s`` (breakaway search: a
    #: stage stuck on friction the PD cannot beat; as far ahead, it ramps down); 0: never
    friction_lag_m: float = 0.0
    friction_rate_v_per_s: float = 0.0
    segments: tuple[Segment, ...] = field(default=(), repr=False)
    _starts: tuple[float, ...] = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.freqs_hz or len(self.amps_v) != len(self.freqs_hz) or len(self.phases_rad) != len(self.freqs_hz):
            raise ValueError("an excitation plan needs multisine tones (freqs_hz, amps_v, phases_rad of one length)")
        if not all(math.isfinite(a) and a > 0.0 for a in self.amps_v):
            raise ValueError(
                f"amps_v: every multisine tone needs an amplitude > 0, got {self.amps_v}: sweeps alone carry almost "
                "no acceleration, so H would be poorly determined"
            )
        if not self.segments:
            object.__setattr__(self, "segments", self._build_segments())
        object.__setattr__(self, "_starts", tuple(s.t0 for s in self.segments))

    def _build_segments(self) -> tuple[Segment, ...]:
        segs: list[Segment] = []
        t, y = 0.0, self.centre_m
        rest = min(0.5, 0.05 * self.duration_s)
        segs.append(Segment(t, y, 0.0, 1.0, 1.0, rest))
        t += rest
        lo, hi = self.centre_m - self.span_m, self.centre_m + self.span_m
        v0 = self.speeds_mps[0]
        d = lo - y
        dur = _move_duration(d, v0, self.accel_mps2)
        segs.append(Segment(t, y, d, v0, self.accel_mps2, dur))
        t, y = t + dur, lo
        k = 0
        while True:
            v = self.speeds_mps[k % len(self.speeds_mps)]
            target = hi if y == lo else lo
            dur = _move_duration(target - y, v, self.accel_mps2)
            back = _move_duration(self.centre_m - target, self.speeds_mps[0], self.accel_mps2)
            if t + dur + back + rest > self.duration_s:
                break
            segs.append(Segment(t, y, target - y, v, self.accel_mps2, dur))
            t, y = t + dur, target
            k += 1
            if k > 100_000:
                break
        d = self.centre_m - y
        dur = _move_duration(d, self.speeds_mps[0], self.accel_mps2)
        segs.append(Segment(t, y, d, self.speeds_mps[0], self.accel_mps2, dur))
        t += dur
        segs.append(Segment(t, self.centre_m, 0.0, 1.0, 1.0, max(self.duration_s - t, 0.0)))
        return tuple(segs)

    @property
    def total_s(self) -> float:
        last = self.segments[-1]
        return last.t0 + last.duration

    def reference(self, t_s: float) -> tuple[float, float, float]:
        """Reference position, velocity and acceleration at ``t_s``."""
        i = max(bisect.bisect_right(self._starts, t_s) - 1, 0)
        return self.segments[i].sample(t_s)

    def multisine_v(self, t_s: float) -> float:
        """The multisine torque at ``t_s``: scaled by |ṙ(t)|/v_top, so it vanishes at the reversals."""
        if t_s <= 0.0 or t_s >= self.total_s:
            return 0.0
        _, rd, _ = self.reference(t_s)
        env = min(1.0, abs(rd) / self.speeds_mps[0])
        w = 2.0 * math.pi * t_s
        s = 0.0
        for f, a, p in zip(self.freqs_hz, self.amps_v, self.phases_rad, strict=True):
            s += a * math.sin(w * f + p)
        return env * s


def design_excitation(
    nominal: StageParams,
    limits: ExcitationLimits,
    duration_s: float = 20.0,
    *,
    pd_bandwidth_hz: float | None = None,
    filter_half_width_s: float = 0.05,
    n_tones: int = 10,
    multisine_velocity_ratio: float = 0.6,
    delay_s: float = 0.0,
    uncertainty: float = 1.0,
    friction_v: float | None = None,
    adapt_friction: bool = False,
    period_s: float = 1e-3,
) -> ExcitationPlan:
    """Bound every amplitude by the limits, using the rough ``nominal`` model for scaling.

    ``filter_half_width_s`` is the fit's kernel half-width W (:class:`~rmtc_hil.core.identify.FitOptions`):
    the tones stay below its pass band (≈ 0.5/W Hz) and each sweep lasts at least 5·W, so the fit
    keeps samples from every pass (it drops about 1.5·W at each reversal).

    For a stage whose drive and model are not well known (the bus experiment; all default to the
    design as it was):

    - ``delay_s``: the drive's input delay + current-loop lag [s]; with the velocity filter's own lag
      and the hold (``period_s``) it caps the PD's bandwidth so the delay costs at most ≈ 17° there;
    - ``uncertainty`` u ≥ 1: H and c may each be anywhere in [1/u, u] × the nominal: the sweep speeds
      and ramps are sized for the slowest and heaviest stage of that box, the PD's damping for the
      heaviest, its bandwidth cap for the lightest, the multisine's excursion for the worst;
    - ``friction_v``: the Coulomb level the PD must be able to overcome besides the nominal one
      (default: the larger of the nominal and 10 % of u_max, as before);
    - ``adapt_friction``: learn a Coulomb feed-forward per direction (:class:`ExcitationController`),
      so friction the stiffness cannot take (a stiff PD is not possible behind a delay) does not
      leave the stage lagging or stuck.
    """
    filter_band_hz = 0.5 / filter_half_width_s
    min_pass_s = 5.0 * filter_half_width_s
    if not duration_s > 2.0:
        raise ValueError(f"duration_s: expected > 2 s, got {duration_s}")
    if n_tones < 3:
        raise ValueError(f"n_tones: expected >= 3 (the multisine is the acceleration content for H), got {n_tones}")
    if not multisine_velocity_ratio > 0:
        raise ValueError(f"multisine_velocity_ratio: expected > 0 (never sweeps alone), got {multisine_velocity_ratio}")
    if not (math.isfinite(uncertainty) and uncertainty >= 1.0):
        raise ValueError(f"uncertainty: expected a factor >= 1, got {uncertainty}")
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ValueError(f"delay_s: expected >= 0, got {delay_s}")
    H0, c0 = nominal.h, nominal.c
    H_hi, c_hi = H0 * uncertainty, c0 * uncertainty  # the heaviest, most damped stage of the box
    H_lo, c_lo = H0 / uncertainty, c0 / uncertainty
    C0 = max(nominal.coulomb_pos_v, nominal.coulomb_neg_v, nominal.breakaway_pos_v, nominal.breakaway_neg_v)
    u_max = limits.u_max_v
    span = (1.0 - limits.margin_fraction) * limits.half_travel_m
    margin = limits.margin_fraction * limits.half_travel_m
    # Sweep speeds: velocity limit, torque budget (half of u_max against friction), pass length.
    budget = 0.45 * u_max - C0
    if budget <= 0:
        raise ValueError(f"u_max_v: {u_max} V cannot overcome the nominal friction {C0} V with margin")
    v_torque = budget / c_hi if c_hi > 0 else math.inf
    # Long travel, short run: shrink the span until two rounds of the three speeds fit.
    while True:
        v_pass = 2.0 * span / min_pass_s
        v_top = min(0.8 * limits.v_max_mps, v_torque, v_pass)
        speeds = (v_top, 0.55 * v_top, 0.3 * v_top)
        accel = min(0.2 * u_max / H_hi, v_top * v_top / (0.2 * span))  # ramps use ≤ 10 % of the span each
        accel = max(accel, v_top * v_top / span)
        needed = 2 * sum(_move_duration(2 * span, v, accel) for v in speeds) + 2 * _move_duration(span, v_top, accel)
        if needed <= 0.9 * duration_s or span < 1e-3 * limits.half_travel_m:
            break
        span *= 0.8
    margin = min(margin, span * limits.margin_fraction / (1.0 - limits.margin_fraction))  # the same proportion
    # PD: a few Hz, but stiff enough that a friction mismatch (up to the larger of the nominal
    # level and 10 % of u_max, plus 30 % of the nominal viscous force at the top speed) lags the
    # reference by at most 40 % of the margin.
    f_pd = pd_bandwidth_hz if pd_bandwidth_hz is not None else min(2.0, 0.15 * filter_band_hz)
    wn = 2 * math.pi * f_pd
    c_fric = max(C0, 0.1 * u_max) if friction_v is None else friction_v
    c_unc = c_fric + 0.3 * c_hi * v_top
    kp = max(H0 * wn * wn, c_unc / (0.4 * margin))
    w_filter = 0.3  # ExcitationController's velocity filter
    if delay_s > 0.0 or uncertainty > 1.0:
        # what the loop cannot see: the delay, the hold (T/2) and the velocity filter's lag
        lag = delay_s + period_s * (0.5 + w_filter / (1.0 - w_filter))
        w_cap = 0.3 / lag  # ≈ 17° of phase at the crossover
        kp = min(kp, H_lo * w_cap * w_cap)
        # damping ≥ 0.7 on the heaviest stage of the box, the D-loop's own crossover below the cap
        # on the lightest
        kd = min(max(2 * 0.7 * math.sqrt(kp * H_hi) - c_lo, 0.0), max(2.0 * H_lo * w_cap - c_lo, 0.0))
        wn = math.sqrt(kp / H0)
    else:
        wn = math.sqrt(kp / H0)
        kd = max(2 * 0.7 * wn * H0 - c0, 0.0)
    f_pd = wn / (2 * math.pi)
    # learnt friction: an integral action gated by the direction of the reference, well below the PD
    # (the slowest stage of the box: ω = √(kp/H_hi)); its level is kept within the torque budget
    ki = 0.2 * kp * math.sqrt(kp / H_hi) if adapt_friction else 0.0
    # Multisine: log-spaced tones from 2·f_pd to the filter band, Schroeder phases.
    f_hi = filter_band_hz
    f_lo = min(2.0 * f_pd, 0.4 * f_hi)
    freqs = np.geomspace(f_lo, f_hi, n_tones)
    freqs = np.round(freqs * duration_s) / duration_s  # whole periods over the run
    k = np.arange(1, n_tones + 1)
    phases = -np.pi * k * (k - 1) / n_tones
    omega = 2 * np.pi * freqs
    # Closed-loop response of the nominal stage to an input torque: y/u = 1/(kp − Hω² + j(c + kd)ω).
    box = [(H0, c0)] if uncertainty == 1.0 else [(h, c) for h in (H_lo, H0, H_hi) for c in (c_lo, c0, c_hi)]
    resps = [1.0 / (kp - h * omega**2 + 1j * (c + kd) * omega) for h, c in box]  # position per torque
    # Peaks of the actual sums (Schroeder phases keep the crest factor low), on a fine grid.
    tg = np.arange(0.0, min(duration_s, 10.0), 0.2 / f_hi)[:, None]

    def peak(gain: NDArray[Any]) -> float:
        return float(np.max(np.abs((np.abs(gain) * np.sin(2 * np.pi * freqs * tg + phases + np.angle(gain))).sum(1))))

    unit = np.ones(n_tones, dtype=np.complex128)
    u_peak = peak(unit)
    v_peak = max(peak(1j * omega * r) for r in resps)
    x_peak = max(peak(r) for r in resps)
    # The multisine is scaled by |ṙ|/v_top (see ExcitationPlan.multisine_v): its velocity stays below
    # a fraction of the sweep speed at every speed, so the velocity does not reverse during a sweep.
    amp = min(0.35 * u_max / u_peak, multisine_velocity_ratio * speeds[0] / v_peak, 0.35 * margin / x_peak)
    if not (math.isfinite(amp) and amp > 0.0):
        raise ValueError(f"the multisine amplitude comes out at {amp:.3g} V: no room for acceleration content "
                         "within the limits (travel, u_max, v_max)")
    amps = np.full(n_tones, amp)
    return ExcitationPlan(
        duration_s=float(duration_s),
        centre_m=limits.centre_m,
        span_m=span,
        speeds_mps=tuple(float(s) for s in speeds),
        accel_mps2=float(accel),
        freqs_hz=tuple(float(f) for f in freqs),
        amps_v=tuple(float(a) for a in amps),
        phases_rad=tuple(float(p) for p in phases),
        kp_v_per_m=float(kp),
        kd_v_per_mps=float(kd),
        ff_h=H_lo,  # the box's lightest, least damped stage: the feed-forward never leads the stage
        ff_c=c_lo,
        ff_coulomb_v=0.5 * (nominal.coulomb_pos_v + nominal.coulomb_neg_v),
        u_max_v=u_max,
        v_max_mps=limits.v_max_mps,
        travel_m=limits.travel_m,
        ki_friction_v_per_ms=float(ki),
        friction_max_v=float(0.45 * u_max) if adapt_friction else 0.0,
        friction_lag_m=float(0.3 * margin) if adapt_friction else 0.0,
        friction_rate_v_per_s=float(0.45 * u_max / (3.0 * min_pass_s)) if adapt_friction else 0.0,
    )


@dataclass
class ExcitationController:
    """The per-sample excitation law (explicit state): PD on the sweep reference + feed-forward + multisine.

    ``step`` returns the saturated command; that is the u the identification uses (record it, not the
    unsaturated value). The velocity estimate is the filtered difference of eq. (39), w = 0.3.
    """

    plan: ExcitationPlan
    period_s: float
    guard_fraction: float = 0.05  #: trip when within this fraction of the half-travel of a limit
    w: float = 0.3
    _prev_y: float | None = field(default=None, init=False)
    _v: float = field(default=0.0, init=False)
    _friction: list[float] = field(default_factory=lambda: [0.0, 0.0], init=False)  #: learnt (+, −) levels [V]

    def reset(self) -> None:
        self._prev_y, self._v, self._friction = None, 0.0, [0.0, 0.0]

    @property
    def learnt_friction_v(self) -> tuple[float, float]:
        """The friction feed-forward learnt so far, (moving +, moving −) [V] (0 without ``ki_friction``)."""
        return self._friction[0], self._friction[1]

    @property
    def velocity_estimate_mps(self) -> float:
        return self._v

    def step(self, t_s: float, y_m: float) -> float:
        p = self.plan
        if self._prev_y is not None:
            self._v = self.w * self._v + (1.0 - self.w) * (y_m - self._prev_y) / self.period_s
        self._prev_y = y_m
        lo, hi = p.travel_m
        guard = self.guard_fraction * 0.5 * (hi - lo)
        if not lo + guard <= y_m <= hi - guard:
            raise SafetyTrip(f"identification: position {y_m:.6g} m left the travel [{lo:.6g}, {hi:.6g}] m minus guard")
        if abs(self._v) > 1.25 * p.v_max_mps:
            raise SafetyTrip(f"identification: velocity {self._v:.4g} m/s exceeds the limit {p.v_max_mps:.4g} m/s")
        r, rd, rdd = p.reference(t_s)
        sgn = 1.0 if rd > 0 else (-1.0 if rd < 0 else 0.0)
        learnt = 0.0
        if p.ki_friction_v_per_ms > 0.0 and sgn != 0.0:
            i = 0 if sgn > 0 else 1
            lag = sgn * (r - y_m)
            level = self._friction[i] + p.ki_friction_v_per_ms * self.period_s * lag
            # behind and not catching up (slower than the reference), or as far ahead and not falling back
            behind = lag > 0.0 and sgn * self._v < 0.3 * abs(rd)
            ahead = lag < 0.0 and sgn * self._v > abs(rd)
            if p.friction_lag_m > 0.0 and abs(lag) > p.friction_lag_m and (behind or ahead):
                level += math.copysign(p.friction_rate_v_per_s * self.period_s, lag)
            self._friction[i] = learnt = min(max(level, 0.0), p.friction_max_v)
        u = (
            p.kp_v_per_m * (r - y_m)
            + p.kd_v_per_mps * (rd - self._v)
            + p.ff_h * rdd
            + p.ff_c * rd
            + (p.ff_coulomb_v + learnt) * sgn
            + p.multisine_v(t_s)
        )
        return max(-p.u_max_v, min(p.u_max_v, u))


def simulate_excitation(
    plan: ExcitationPlan,
    plant: MassDamperPlant,
    encoder: Encoder,
    period_s: float = 1e-3,
    *,
    input_delay_s: float = 0.0,
    timing: DriveTiming | None = None,
    name: str = "stage",
    progress: Callable[[float], None] | None = None,
) -> StageRecording:
    """Run the closed-loop experiment in simulation: y_k = encoder(plant at t_k), u_k acts from
    t_k + ``input_delay_s`` (< one period) to t_{k+1} + ``input_delay_s``.

    With ``timing`` (a drive's :class:`~rmtc_hil.core.timing.DriveTiming`, instead of
    ``input_delay_s``) u_k goes through that drive's set-point pipeline, current-loop lag and torque
    quantum, as on the bus; the recorded u is the quantised command, as the bus records it."""
    if not 0.0 <= input_delay_s < period_s:
        raise ValueError(f"input_delay_s: expected 0 <= d < period_s, got {input_delay_s}")
    if timing is not None and input_delay_s > 0.0:
        raise ValueError("give input_delay_s or timing, not both")
    ctrl = ExcitationController(plan, period_s)
    n = math.floor(plan.total_s / period_s + 1e-9)
    t = np.arange(n) * period_s
    u = np.empty(n)
    y = np.empty(n)
    every = max(n // 100, 1)
    u_prev = 0.0
    model = DriveTimingModel(timing, period_s) if timing is not None else None

    def step(inputs: list[Any], t0: float, dt: float) -> None:
        plant.step(float(inputs[0]), dt)

    for k in range(n):
        y[k] = encoder.measure(plant.position_m)
        u[k] = ctrl.step(float(t[k]), float(y[k]))
        if model is not None:
            u[k] = float(model.push(float(u[k])))
            advance_period([model], step, lambda i: None, period_s)
        elif input_delay_s > 0.0:
            plant.step(u_prev, input_delay_s)
            plant.step(float(u[k]), period_s - input_delay_s)
        else:
            plant.step(float(u[k]), period_s)
        u_prev = float(u[k])
        if progress is not None and k % every == 0:
            progress(k / n)
    if progress is not None:
        progress(1.0)
    return StageRecording.from_arrays(t, u, y, name)

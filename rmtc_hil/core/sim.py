"""Offline closed-loop simulation of single- and dual-stage moves, with the paper's metrics.

Timeline of one sample k (period T, t_k = k·T), through the drive timing of
:mod:`rmtc_hil.core.timing` (``settings.drive_timing`` / ``settings.timing``):
1. the controller reads the last encoder sample: x1(k) = y(t_s) + v(k), v ~ N(0, σ²) (seeded numpy
   Generator per run), then optional quantisation to the encoder resolution; t_s = t_k on the
   ``ideal`` and ``cia402-sync`` timings, the drive's own sample instant on ``odrive-async`` (a period
   without a new sample leaves the last one standing);
2. one controller step computes u(k) from x1(k) and the MTT reference (at t_k and t_{k+1}; a
   delay-aware law also at t_k + L and at the sample instant);
3. the plant integrates exactly (:mod:`rmtc_hil.core.plant`) over [t_k, t_{k+1}), split at every
   break-point of the timing: u(k) becomes the drive's set-point (d + f)·T later and reaches the
   stage through the current-loop lag. ``ideal`` (the paper's idealisation, the default) applies
   u(k) at once: one exact ZOH step, as before the timing model existed.
A time-varying disturbance d(t) (case 4: 0.2·sin(40t) V) is integrated with ``substeps`` ZOH
sub-steps per sample, each holding d at the sub-step's midpoint (midpoint rule: error O(h²); the
test suite checks 8 sub-steps against 64). Constant disturbances and friction need no sub-steps.

Two engines with one loop: :func:`run` steps one seed with plain floats (the controllers' scalar
path and :class:`~rmtc_hil.core.plant.MassDamperPlant`); :func:`run_batch` / :func:`run_seeds` step
n seeds together with numpy arrays of shape (n,) (the same controller code; the plant by
:class:`BatchStage`, the vectorised form of MassDamperPlant's exact step, tested equal to it).
Noise draws are identical in both (seed → ``SeedSequence(seed).spawn(n_sensors)``).

Metrics (all on the TRUE end-point position, not the noisy measurement):
``settle_time_s``: time of the last entry into |y − target| ≤ band, provided it then stays in the
band for at least ``settle_hold_s`` up to the end of the run, else None (never settled, or only
crossed the band at the end); ``settle_time_50um_s`` the same for ±50 µm; ``overshoot_m`` =
max(0, max over the run of sgn(D)·(y − target)); ``rms_tracking_error_m`` = RMS of y − y_d over the
samples 0 ≤ t_k ≤ t_f; ``final_error_m`` = |y − target| at the last sample; ``max_abs_u_v`` per
stage (coarse first); for dual stage ``fine_stroke_max_m`` = max |y2|, ``fine_stroke_rms_m``,
``fine_limit_hits`` (samples at which the fine stage sits at ±R).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from rmtc_hil.core.controllers import (
    Controller,
    ControllerGains,
    ControllerKind,
    NominalModel,
    PtosParams,
    ReferenceSample,
    make_controller,
)
from rmtc_hil.core.dual import DualStageController, FineStageGains, NmcGains
from rmtc_hil.core.params import check, finite
from rmtc_hil.core.plant import MassDamperPlant, Nominal, StageParams
from rmtc_hil.core.timing import DriveTiming, DriveTimingModel, TimingPreset, advance_period, resolve
from rmtc_hil.core.trajectory import MinimumTimeTrajectory, plan

FloatArray = NDArray[np.float64]
#: ``progress(k, n)``: sample k of n is next (for a progress bar; see :func:`run_batch`)
Progress = Callable[[int, int], None]


def _progress_stride(n: int) -> int:
    return max(1, n // 100)


# --------------------------------------------------------------------------- scenario


@dataclass(frozen=True)
class Disturbance:
    """d(t) = constant + amplitude·sin(ω·t + phase) + step·[t ≥ step_time], in volts at the input."""

    constant_v: float = 0.0
    sine_amplitude_v: float = 0.0
    sine_omega_rad_s: float = 0.0
    sine_phase_rad: float = 0.0
    step_v: float = 0.0
    step_time_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("constant_v", "sine_amplitude_v", "sine_omega_rad_s", "sine_phase_rad", "step_v",
                     "step_time_s"):
            check(finite(getattr(self, name)), name, f"must be a finite number, got {getattr(self, name)!r}")

    @property
    def time_varying(self) -> bool:
        return (self.sine_amplitude_v != 0.0 and self.sine_omega_rad_s != 0.0) or self.step_v != 0.0

    def value(self, t: float) -> float:
        d = self.constant_v
        if self.sine_amplitude_v != 0.0:
            d += self.sine_amplitude_v * math.sin(self.sine_omega_rad_s * t + self.sine_phase_rad)
        if self.step_v != 0.0 and t >= self.step_time_s:
            d += self.step_v
        return d

    @classmethod
    def paper_case4(cls) -> Disturbance:
        """The paper's case 4: d(t) = 0.2·sin(40t) V."""
        return cls(sine_amplitude_v=0.2, sine_omega_rad_s=40.0)


@dataclass(frozen=True)
class Sensor:
    """Position sensor: Gaussian noise σ, then quantisation to ``resolution_m`` (0 = none)."""

    noise_std_m: float = 1e-6
    resolution_m: float = 0.0

    def __post_init__(self) -> None:
        check(finite(self.noise_std_m) and self.noise_std_m >= 0.0, "noise_std_m",
              f"must be >= 0, got {self.noise_std_m!r}")
        check(finite(self.resolution_m) and self.resolution_m >= 0.0, "resolution_m",
              f"must be >= 0, got {self.resolution_m!r}")


@dataclass(frozen=True)
class SimSettings:
    """Run settings. The drive timing is the preset ``drive_timing`` (or the full ``timing``), with
    its whole-period delay replaced by ``input_delay_samples`` when that is given. The laws are
    designed for the same timing (without its drift, jitter and quantisation)."""

    period_s: float = 1e-3
    duration_s: float = 0.5
    settle_band_m: float = 10e-6
    settle_hold_s: float = 0.05  #: a settle must last this long before the end of the run
    #: whole periods between computing u_k and the drive applying it; None = the timing's own
    input_delay_samples: int | None = None
    substeps: int = 0  #: plant sub-steps per sample; 0 = auto (1, or 10 with a time-varying d(t))
    drive_timing: TimingPreset = TimingPreset.IDEAL  #: the drive's timing preset (ideal = the paper)
    timing: DriveTiming | None = None  #: a custom drive timing instead of the preset

    @property
    def resolved_timing(self) -> DriveTiming:
        return resolve(self.timing, self.drive_timing, TimingPreset.IDEAL, self.input_delay_samples)

    @property
    def delay_samples(self) -> int:
        return self.resolved_timing.input_delay_samples

    def __post_init__(self) -> None:
        check(finite(self.period_s) and self.period_s > 0.0, "period_s", f"must be > 0, got {self.period_s!r}")
        check(finite(self.duration_s) and self.duration_s >= self.period_s, "duration_s",
              f"must be >= period_s, got {self.duration_s!r}")
        check(finite(self.settle_band_m) and self.settle_band_m > 0.0, "settle_band_m",
              f"must be > 0, got {self.settle_band_m!r}")
        check(finite(self.settle_hold_s) and self.settle_hold_s >= 0.0, "settle_hold_s",
              f"must be >= 0, got {self.settle_hold_s!r}")
        check(self.input_delay_samples is None or (isinstance(self.input_delay_samples, int)
                                                   and 0 <= self.input_delay_samples <= 10),
              "input_delay_samples", f"must be an integer in [0, 10], got {self.input_delay_samples!r}")
        check(isinstance(self.drive_timing, TimingPreset), "drive_timing",
              f"must be one of {[p.value for p in TimingPreset]}")
        try:
            self.resolved_timing.validate_for(self.period_s)
        except ValueError as exc:
            raise ValueError(f"timing.{exc}") from None
        check(isinstance(self.substeps, int) and 0 <= self.substeps <= 1000, "substeps",
              f"must be an integer in [0, 1000], got {self.substeps!r}")

    @property
    def n_samples(self) -> int:
        return round(self.duration_s / self.period_s)

    def substeps_for(self, disturbances: Sequence[Disturbance]) -> int:
        if self.substeps:
            return self.substeps
        return 10 if any(d.time_varying for d in disturbances) else 1


@dataclass(frozen=True)
class SingleStageScenario:
    """One stage moving by ``distance_m``. ``plant`` is the REAL plant; ``nominal`` the model."""

    plant: StageParams = field(default_factory=lambda: StageParams(10.0, 5.0))
    nominal: Nominal = field(default_factory=Nominal)
    distance_m: float = 0.1
    start_m: float = 0.0
    controller: ControllerKind = ControllerKind.RMTC_FF
    gains: ControllerGains = field(default_factory=ControllerGains)
    ptos: PtosParams | None = None  #: None = the kind's set (printed, or derived by continuity)
    trajectory_coulomb: float = 0.0  #: normalised f_c for the MTT (Remark 1); 0 = (9)–(16)
    disturbance: Disturbance = Disturbance()
    sensor: Sensor = Sensor()
    settings: SimSettings = SimSettings()

    def __post_init__(self) -> None:
        check(finite(self.distance_m), "distance_m", f"must be a finite number, got {self.distance_m!r}")
        check(finite(self.start_m), "start_m", f"must be a finite number, got {self.start_m!r}")
        check(isinstance(self.controller, ControllerKind), "controller", "must be a ControllerKind")
        check(finite(self.trajectory_coulomb) and 0.0 <= self.trajectory_coulomb < 1.0, "trajectory_coulomb",
              f"must be a normalised friction in [0, 1), got {self.trajectory_coulomb!r}")

    def trajectory(self) -> MinimumTimeTrajectory:
        return plan(self.nominal.a, self.nominal.b, self.distance_m, self.start_m, self.trajectory_coulomb)


@dataclass(frozen=True)
class DualStageScenario:
    """Coarse stage tracking the MTT, fine stage (relative, ±R) correcting the end point."""

    coarse: StageParams = field(default_factory=lambda: StageParams(10.0, 5.0))
    fine: StageParams = field(default_factory=lambda: StageParams(10.0, 50.0))
    coarse_nominal: Nominal = field(default_factory=lambda: Nominal(10.0, 5.0))
    fine_nominal: Nominal = field(default_factory=lambda: Nominal(10.0, 50.0))
    fine_range_m: float = 0.5e-3
    coupled: bool = False  #: the coarse stage feels the fine actuator's reaction (24)
    distance_m: float = 0.1
    start_m: float = 0.0
    coarse_controller: ControllerKind = ControllerKind.RMTC  #: the paper's dual-stage runs
    coarse_gains: ControllerGains = field(default_factory=ControllerGains)
    fine_gains: FineStageGains = field(default_factory=FineStageGains)
    nmc: NmcGains = field(default_factory=NmcGains)
    trajectory_coulomb: float = 0.0
    disturbance: Disturbance = Disturbance()  #: on the coarse stage
    fine_disturbance: Disturbance = Disturbance()
    sensor: Sensor = Sensor()  #: both the coarse position and the fine (relative) position
    settings: SimSettings = SimSettings()

    def __post_init__(self) -> None:
        check(finite(self.fine_range_m) and self.fine_range_m > 0.0, "fine_range_m",
              f"must be > 0, got {self.fine_range_m!r}")
        check(finite(self.trajectory_coulomb) and 0.0 <= self.trajectory_coulomb < 1.0, "trajectory_coulomb",
              f"must be a normalised friction in [0, 1), got {self.trajectory_coulomb!r}")
        check(finite(self.distance_m), "distance_m", f"must be a finite number, got {self.distance_m!r}")
        check(finite(self.start_m), "start_m", f"must be a finite number, got {self.start_m!r}")
        check(isinstance(self.coarse_controller, ControllerKind) and not self.coarse_controller.is_ptos,
              "coarse_controller",
              f"must be a tracking law (rmtc, rmtc-ff, pd, pd-po), got {self.coarse_controller!r}")

    def trajectory(self) -> MinimumTimeTrajectory:
        return plan(self.coarse_nominal.a, self.coarse_nominal.b, self.distance_m, self.start_m,
                    self.trajectory_coulomb)


Scenario = SingleStageScenario | DualStageScenario


def paper_case(case: int, controller: ControllerKind = ControllerKind.RMTC_FF, **kw: Any) -> SingleStageScenario:
    """The paper's single-stage cases 1–4 (Section 4): nominal (10, 5), D = 0.1 m, σ = 1 µm."""
    base = StageParams(10.0, 5.0)
    plants = {1: base, 2: base.scaled(1.1, 1.1), 3: StageParams(10.0, 5.0, 0.1, 0.1), 4: base}
    check(case in plants, "case", f"must be 1, 2, 3 or 4, got {case!r}")
    dist = Disturbance.paper_case4() if case == 4 else Disturbance()
    return SingleStageScenario(plant=plants[case], controller=controller, disturbance=dist, **kw)


def paper_dual_case3(nmc: bool | NmcGains = False, **kw: Any) -> DualStageScenario:
    """The paper's dual-stage simulation: coarse (10, 5) with case-3 Coulomb friction, fine (10, 50),
    R = 0.5 mm. ``nmc``: on/off with the default NMC gains, or explicit :class:`NmcGains`."""
    gains = nmc if isinstance(nmc, NmcGains) else NmcGains(enabled=bool(nmc))
    return DualStageScenario(coarse=StageParams(10.0, 5.0, 0.1, 0.1), nmc=gains, **kw)


# --------------------------------------------------------------------------- batch plant


def _g(x: FloatArray) -> FloatArray:
    """(1 − e^(−x))/x elementwise (series below 1e-4, like plant.py)."""
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    out: FloatArray = np.where(small, 1.0 - x / 2.0 + x * x / 6.0, -np.expm1(-xs) / xs)
    return out


def _psi(x: FloatArray) -> FloatArray:
    """(x − 1 + e^(−x))/x² elementwise."""
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    out: FloatArray = np.where(small, 0.5 - x / 6.0 + x * x / 24.0, (xs + np.expm1(-xs)) / (xs * xs))
    return out


def _log1p_over_x(x: FloatArray) -> FloatArray:
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    out: FloatArray = np.where(small, 1.0 - x / 2.0 + x * x / 3.0, np.log1p(xs) / xs)
    return out


class BatchStage:
    """n independent copies of :class:`~rmtc_hil.core.plant.MassDamperPlant` stepped together.

    The same exact solution: at most a moving segment up to a zero-velocity event, then either
    static friction (rest) or a breakaway segment in the direction of the drive; inelastic hard
    stops. ``position_m``, ``velocity_mps``, ``at_limit`` are arrays of shape (n,)."""

    def __init__(self, params: StageParams, n: int, *, position_m: float = 0.0,
                 limits_m: tuple[float, float] | None = None) -> None:
        self.params = params
        self.limits_m = limits_m
        self.position_m: FloatArray = np.full(n, float(position_m))
        self.velocity_mps: FloatArray = np.zeros(n)
        self.at_limit: NDArray[np.bool_] = np.zeros(n, dtype=bool)
        self._frictionless = params.coulomb_pos_v == 0.0 and params.coulomb_neg_v == 0.0 and \
            params.breakaway_pos_v == 0.0 and params.breakaway_neg_v == 0.0

        self._consts: dict[float, tuple[float, float, float]] = {}

    def _const(self, t: float) -> tuple[float, float, float]:
        """(e^(−at), t·g(at), t²·ψ(at)) for a scalar duration t (cached)."""
        c = self._consts.get(t)
        if c is None:
            x = self.params.a * t
            g = _g(np.array([x]))[0]
            c = (math.exp(-x), t * float(g), t * t * float(_psi(np.array([x]))[0]))
            self._consts[t] = c
        return c

    def _advance(self, v0: FloatArray, w: FloatArray, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        a, b = self.params.a, self.params.b
        x = a * t
        gx = _g(x)
        dx = v0 * t * gx + b * w * t * t * _psi(x)
        v = v0 * np.exp(-x) + b * w * t * gx
        return dx, v

    def step(self, u_v: FloatArray, dt_s: float, disturbance_v: FloatArray | float = 0.0) -> None:
        p = self.params
        b = p.b
        drive = u_v + disturbance_v
        y, v = self.position_m, self.velocity_mps
        e, tg, t2psi = self._const(dt_s)
        if self._frictionless:
            y = y + v * tg + (b * t2psi) * drive
            v = v * e + (b * tg) * drive
        else:
            cp, cn = p.coulomb_pos_v, p.coulomb_neg_v
            moving = v != 0.0
            direction = np.sign(v)
            w = drive - np.where(direction > 0, cp, -cn)
            decel = moving & (w * direction < 0.0)
            fast = bool(moving.all())
            if fast and decel.any():
                aw = np.where(decel, np.abs(w), 1.0)
                r = p.a * np.abs(v) / (b * aw)
                t_zero = np.where(decel, np.abs(v) / (b * aw) * _log1p_over_x(r), np.inf)
                fast = not bool((t_zero < dt_s).any())
            if fast:  # every copy keeps moving the same way over the whole step
                y = y + v * tg + (b * t2psi) * w
                v = v * e + (b * tg) * w
            else:
                y, v = self._general(y, v, drive, moving, direction, w, decel, dt_s)
        if self.limits_m is not None:
            lo, hi = self.limits_m
            top, bottom = y >= hi, y <= lo
            self.at_limit = top | bottom
            v = np.where(top, np.minimum(v, 0.0), np.where(bottom, np.maximum(v, 0.0), v))
            y = np.clip(y, lo, hi)
        self.position_m, self.velocity_mps = y, v

    def add_state(self, dx: float, dv: float) -> None:
        self.position_m = self.position_m + dx
        self.velocity_mps = self.velocity_mps + dv


    def _general(self, y: FloatArray, v: FloatArray, drive: FloatArray, moving: NDArray[np.bool_],
                 direction: FloatArray, w: FloatArray, decel: NDArray[np.bool_], dt_s: float
                 ) -> tuple[FloatArray, FloatArray]:
        p = self.params
        a, b = p.a, p.b
        cp, cn = p.coulomb_pos_v, p.coulomb_neg_v
        aw = np.where(decel, np.abs(w), 1.0)
        r = a * np.abs(v) / (b * aw)
        t_zero = np.where(decel, np.abs(v) / (b * aw) * _log1p_over_x(r), np.inf)
        stops = t_zero < dt_s
        t1 = np.where(moving, np.minimum(t_zero, dt_s), 0.0)
        dx1, v1 = self._advance(v, w, t1)
        y = y + np.where(moving, dx1, 0.0)
        v = np.where(stops, 0.0, np.where(moving, v1, v))
        rem = dt_s - t1
        at_rest = ~moving | stops
        go = np.where(drive > p.breakaway_pos_v, 1.0, np.where(drive < -p.breakaway_neg_v, -1.0, 0.0))
        go = np.where(at_rest, go, 0.0)
        if np.any(go != 0.0):
            w2 = drive - np.where(go > 0, cp, -cn)
            dx2, v2 = self._advance(np.zeros_like(v), w2, np.where(go != 0.0, rem, 0.0))
            y = y + np.where(go != 0.0, dx2, 0.0)
            v = np.where(go != 0.0, v2, v)
        return y, v


class _ScalarStage(MassDamperPlant):
    """MassDamperPlant with the rest of the batch interface (floats): :meth:`add_state`."""

    def add_state(self, dx: float, dv: float) -> None:
        self.position_m += dx
        self.velocity_mps += dv


class _EncoderTap:
    """The position at a stage's last encoder instant, and whether the controller has read it."""

    __slots__ = ("fresh", "stage", "value")

    def __init__(self, stage: Any) -> None:
        self.stage = stage
        self.value: Any = stage.position_m
        self.fresh = True

    def sample(self) -> None:
        self.value = self.stage.position_m
        self.fresh = True

    def take(self) -> Any:
        self.fresh = False
        return self.value


class _ShiftedReference:
    """The reference where a delay-aware law needs it (t_k + L, t_k + L + T, t_k − age), precomputed."""

    def __init__(self, traj: MinimumTimeTrajectory, period_s: float, n: int, ctrl: Any) -> None:
        lead, obs = ctrl.reference_offsets_s
        self.active = lead != 0.0 or obs != 0.0
        if not self.active:
            return
        t = np.arange(n, dtype=np.float64) * period_s
        yl, vl, _ = traj.sample(t + lead)
        yn, vn, _ = traj.sample(t + lead + period_s)
        yo, vo, _ = traj.sample(np.maximum(t + obs, 0.0))
        self.rows = list(zip(yl.tolist(), vl.tolist(), yn.tolist(), vn.tolist(), yo.tolist(), vo.tolist(),
                             strict=True))

    def fill(self, k: int, ref: ReferenceSample) -> None:
        if self.active:
            ref.set_shifted(*self.rows[k])


class _StageDrive:
    """Steps one stage over a sample [t_k, t_k + T) under its disturbance d(t).

    Constant d: one exact step. Time-varying d: ``sub`` ZOH sub-steps holding d at their midpoints;
    for a linear stage (no friction, no hard stops) the d-part of that same sub-stepped solution is
    superposed instead (precomputed per sample: identical up to rounding, one plant step per sample).
    """

    def __init__(self, stage: Any, params: StageParams, dist: Disturbance, period_s: float, n: int,
                 sub: int, *, linear_ok: bool) -> None:
        self.stage = stage
        self.dist = dist
        self.T = period_s
        self.sub = sub
        self.h = period_s / sub
        self.const_d = dist.constant_v
        self.mode = "const"
        self.times: list[list[float]] = []
        self.dx: list[float] = []
        self.dv: list[float] = []
        if dist.time_varying:
            t = (np.arange(n)[:, None] * period_s + (np.arange(sub)[None, :] + 0.5) * self.h)
            if linear_ok:
                self.mode = "superpose"
                dvals = np.vectorize(dist.value)(t) if t.size else np.zeros((n, sub))
                a, b, h = params.a, params.b, self.h
                x = np.array([a * h])
                g_h, psi_h = float(_g(x)[0]), float(_psi(x)[0])
                dx = np.zeros(n)
                dv = np.zeros(n)
                for j in range(sub):  # the response to d_j over sub-step j, propagated to the end
                    dx = dx + dv * h * g_h
                    dv = dv * math.exp(-a * h)
                    dx = dx + b * dvals[:, j] * h * h * psi_h
                    dv = dv + b * dvals[:, j] * h * g_h
                self.dx, self.dv = dx.tolist(), dv.tolist()
            else:
                self.mode = "substeps"
                self.times = t.tolist()

    def advance(self, k: int, act: DriveTimingModel, on_sample: Callable[[], None]) -> None:
        """One sample with the drive timing ``act`` (its command already pushed): the stage steps
        through every break-point of the timing; ``on_sample`` at each encoder instant."""
        if act.timing.is_ideal:  # one step with u_k held, the encoder at t_k+1 (bit for bit the old path)
            self.step(k, act.take_input(0.0, self.T))
            act.end_period()
            on_sample()
            return
        st = self.stage
        t_k = k * self.T
        extra: list[float] = []
        if self.mode == "substeps":
            extra = [self.h * j for j in range(1, self.sub)]

        def step(us: list[Any], t0: float, dt: float) -> None:
            if self.mode == "substeps":
                st.step(us[0], dt, self.dist.value(t_k + t0 + 0.5 * dt))
            else:
                st.step(us[0], dt, self.const_d)

        advance_period((act,), step, lambda _i: on_sample(), self.T, extra)
        if self.mode == "superpose":
            st.add_state(self.dx[k], self.dv[k])

    def step(self, k: int, u: Any, extra_d: Any = 0.0) -> None:
        st = self.stage
        if self.mode == "const":
            st.step(u, self.T, self.const_d + extra_d)
        elif self.mode == "superpose":
            st.step(u, self.T, self.const_d + extra_d)
            st.add_state(self.dx[k], self.dv[k])
        else:
            dist = self.dist
            for tj in self.times[k]:
                st.step(u, self.h, dist.value(tj) + extra_d)


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class Metrics:
    settle_time_s: float | None
    settle_time_50um_s: float | None
    overshoot_m: float
    rms_tracking_error_m: float
    final_error_m: float
    max_abs_u_v: tuple[float, ...]  #: per stage, coarse first
    t_f: float
    fine_stroke_max_m: float | None = None
    fine_stroke_rms_m: float | None = None
    fine_limit_hits: int | None = None

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "settle_time_s": self.settle_time_s,
            "settle_time_50um_s": self.settle_time_50um_s,
            "overshoot_m": self.overshoot_m,
            "rms_tracking_error_m": self.rms_tracking_error_m,
            "final_error_m": self.final_error_m,
            "max_abs_u_v": list(self.max_abs_u_v),
            "t_f": self.t_f,
        }
        if self.fine_stroke_max_m is not None:
            d["fine_stroke_max_m"] = self.fine_stroke_max_m
            d["fine_stroke_rms_m"] = self.fine_stroke_rms_m
            d["fine_limit_hits"] = self.fine_limit_hits
        return d


@dataclass
class SimResult:
    """One run. ``series`` holds arrays of shape (N,), keyed:

    ``t`` sample times; ``y`` true end point; ``y_meas`` its measurement (single stage);
    ``y_d``, ``v_d`` the MTT; ``e`` = y_d − y (true tracking error); ``u`` applied coarse/single
    input as computed at k; ``u_feedback``, ``psi_hat``, ``u_ff``, ``u_nmc`` its parts;
    ``velocity_est`` the filter (39). Dual stage adds ``y1``, ``y2`` (fine, relative), ``u2``,
    ``u2_feedback``, ``psi_hat2``, ``u2_nmc``, ``e_star`` (clipped fine error), ``fine_at_limit``.
    ``modes`` names every option the run used (controller, error-rate mode, delay, sub-steps …).
    """

    scenario: Scenario
    seed: int
    trajectory: MinimumTimeTrajectory
    series: dict[str, FloatArray]
    metrics: Metrics
    modes: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- metrics


def _settle(dev: FloatArray, t: FloatArray, band: float, hold_s: float) -> list[float | None]:
    """dev: |y − target| of shape (N, n). Time of the last entry into the band, per column."""
    n_samples = dev.shape[0]
    out: list[float | None] = []
    outside = dev > band
    for j in range(dev.shape[1]):
        idx = np.flatnonzero(outside[:, j])
        first_in = 0 if idx.size == 0 else int(idx[-1]) + 1
        if first_in >= n_samples or (t[-1] - t[first_in]) < hold_s - 1e-12:
            out.append(None)
        else:
            out.append(float(t[first_in]))
    return out


def compute_metrics(t: FloatArray, y: FloatArray, y_d: FloatArray, target: float, direction: float,
                    t_f: float, u: Sequence[FloatArray], *, band_m: float = 10e-6, hold_s: float = 0.05,
                    y2: FloatArray | None = None, fine_at_limit: FloatArray | None = None) -> list[Metrics]:
    """Metrics of runs given as arrays of shape (N,) or (N, n) (n runs). Returns one per run."""
    def cols(x: FloatArray) -> FloatArray:
        x = np.asarray(x, dtype=float)
        return x[:, None] if x.ndim == 1 else x

    y2d = cols(y)
    n = y2d.shape[1]
    yd = cols(y_d)
    if yd.shape[1] == 1 and n > 1:
        yd = np.repeat(yd, n, axis=1)
    dev = np.abs(y2d - target)
    settle = _settle(dev, t, band_m, hold_s)
    settle50 = _settle(dev, t, 50e-6, hold_s)
    overshoot = np.maximum(0.0, np.max(direction * (y2d - target), axis=0))
    move = t <= t_f + 1e-12
    err = (y2d - yd)[move]
    rms = np.sqrt(np.mean(err * err, axis=0)) if err.size else np.zeros(n)
    final = dev[-1]
    umax = [np.max(np.abs(cols(ui)), axis=0) for ui in u]
    stroke_max = stroke_rms = hits = None
    if y2 is not None:
        y2c = cols(y2)
        stroke_max = np.max(np.abs(y2c), axis=0)
        stroke_rms = np.sqrt(np.mean(y2c * y2c, axis=0))
        hits = np.sum(cols(fine_at_limit) > 0.5, axis=0) if fine_at_limit is not None else np.zeros(n)
    res = []
    for j in range(n):
        res.append(Metrics(
            settle_time_s=settle[j],
            settle_time_50um_s=settle50[j],
            overshoot_m=float(overshoot[j]),
            rms_tracking_error_m=float(rms[j]),
            final_error_m=float(final[j]),
            max_abs_u_v=tuple(float(m[j]) for m in umax),
            t_f=float(t_f),
            fine_stroke_max_m=None if stroke_max is None else float(stroke_max[j]),
            fine_stroke_rms_m=None if stroke_rms is None else float(stroke_rms[j]),
            fine_limit_hits=None if hits is None else int(hits[j]),
        ))
    return res


@dataclass(frozen=True)
class Stat:
    mean: float | None
    std: float | None
    min: float | None
    max: float | None
    count: int  #: how many runs had a value (settle times are None when a run never settles)

    def as_dict(self) -> dict[str, float | int | None]:
        return {"mean": self.mean, "std": self.std, "min": self.min, "max": self.max, "count": self.count}


def _stat(values: Sequence[float | None]) -> Stat:
    v = np.array([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return Stat(None, None, None, None, 0)
    return Stat(float(v.mean()), float(v.std()), float(v.min()), float(v.max()), int(v.size))


@dataclass(frozen=True)
class SeedStats:
    """Statistics over seeds per metric key; ``max_abs_u_v`` holds one Stat per stage."""

    seeds: tuple[int, ...]
    stats: dict[str, Any]
    modes: dict[str, Any]
    results: tuple[SimResult, ...] = ()

    def __getitem__(self, key: str) -> Any:
        return self.stats[key]

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, s in self.stats.items():
            out[k] = [x.as_dict() for x in s] if isinstance(s, list) else s.as_dict()
        return out


def seed_stats(results: Sequence[SimResult]) -> SeedStats:
    ms = [r.metrics for r in results]
    stats: dict[str, Any] = {}
    for key in ("settle_time_s", "settle_time_50um_s", "overshoot_m", "rms_tracking_error_m", "final_error_m", "t_f"):
        stats[key] = _stat([getattr(m, key) for m in ms])
    stats["max_abs_u_v"] = [_stat([m.max_abs_u_v[i] for m in ms]) for i in range(len(ms[0].max_abs_u_v))]
    if ms[0].fine_stroke_max_m is not None:
        for key in ("fine_stroke_max_m", "fine_stroke_rms_m", "fine_limit_hits"):
            stats[key] = _stat([getattr(m, key) for m in ms])
    return SeedStats(tuple(r.seed for r in results), stats, results[0].modes, tuple(results))


# --------------------------------------------------------------------------- engine


def _noise(seeds: Sequence[int], n_sensors: int, n_samples: int, sensor: Sensor) -> list[FloatArray]:
    """Per sensor, an array (N, n_seeds) of noise: seed → SeedSequence(seed).spawn(n_sensors)."""
    out = [np.zeros((n_samples, len(seeds))) for _ in range(n_sensors)]
    if sensor.noise_std_m == 0.0:
        return out
    for j, s in enumerate(seeds):
        for i, ss in enumerate(np.random.SeedSequence(int(s)).spawn(n_sensors)):
            out[i][:, j] = sensor.noise_std_m * np.random.default_rng(ss).standard_normal(n_samples)
    return out


def _measure(y: Any, noise: Any, resolution: float) -> Any:
    m = y + noise
    if resolution > 0.0:
        m = np.round(m / resolution) * resolution if isinstance(m, np.ndarray) else round(m / resolution) * resolution
    return m


def _reference(traj: MinimumTimeTrajectory, period_s: float, n: int) -> tuple[FloatArray, ...]:
    t: FloatArray = np.arange(n + 1, dtype=np.float64) * period_s
    yd, vd, ad = traj.sample(t)
    return t, yd, vd, ad


class _Start(NamedTuple):
    """What a run of either scenario starts from: its settings, period T [s], sample count N, seed
    count, trajectory and the trajectory's reference (t, y_d, v_d, a_d at t = kT, k = 0..N)."""

    settings: SimSettings
    period_s: float
    n_samples: int
    n_seeds: int
    trajectory: MinimumTimeTrajectory
    reference: tuple[FloatArray, ...]


def _start(sc: Scenario, seeds: Sequence[int]) -> _Start:
    st = sc.settings
    traj = sc.trajectory()
    return _Start(st, st.period_s, st.n_samples, len(seeds), traj, _reference(traj, st.period_s, st.n_samples))


def _modes(sc: Scenario, substeps: int, engine: str) -> dict[str, Any]:
    st = sc.settings
    if isinstance(sc, SingleStageScenario):
        kind = sc.controller
        g = sc.gains
        m: dict[str, Any] = {"stages": 1, "controller": kind.value, "controller_label": kind.label}
        if kind.is_ptos:
            p = sc.ptos
            if p is None:
                p = PtosParams.continuous(sc.nominal.a, sc.nominal.b) if kind is ControllerKind.PTOS_CONTINUOUS \
                    else PtosParams()
            m.update(ptos_y_l_m=p.y_l_m, ptos_phi_m=p.phi_m, ptos_k1_s=p.k1_s, ptos_u_scale_v=p.u_scale_v)
        else:
            m["error_rate"] = g.error_rate.value
            if kind is ControllerKind.RMTC_FF:
                m["ff_keeps_rpc_feedforward"] = g.ff_keeps_rpc_feedforward
                m["ff_reference_aided_observer"] = g.ff_reference_aided_observer
    else:
        kind = sc.coarse_controller
        g = sc.coarse_gains
        m = {"stages": 2, "controller": kind.value, "controller_label": kind.label, "error_rate": g.error_rate.value,
             "nmc": sc.nmc.enabled, "fine_compensation": sc.fine_gains.compensation.value, "coupled": sc.coupled}
        if kind is ControllerKind.RMTC_FF:
            m["ff_keeps_rpc_feedforward"] = g.ff_keeps_rpc_feedforward
            m["ff_reference_aided_observer"] = g.ff_reference_aided_observer
    tm = st.resolved_timing
    m.update(drive_timing=tm.preset.value if tm.preset is not None else "custom",
             drive_timing_text=tm.describe(st.period_s), delay_aware=_delay_aware(sc))
    m.update(input_delay_samples=tm.input_delay_samples, substeps=substeps, period_s=st.period_s, engine=engine,
             noise_std_m=sc.sensor.noise_std_m, resolution_m=sc.sensor.resolution_m)
    return m


def _delay_aware(sc: Scenario) -> bool:
    """Whether the run's law predicts across the drive timing (False for ideal timing and for PTOS)."""
    if isinstance(sc, SingleStageScenario):
        if sc.controller.is_ptos:
            return False
        enabled = sc.gains.delay_compensation
    else:
        enabled = sc.coarse_gains.delay_compensation
    return enabled and not sc.settings.resolved_timing.for_control().is_ideal


def _is_linear(p: StageParams) -> bool:
    return p.breakaway_pos_v == 0.0 and p.breakaway_neg_v == 0.0 and p.coulomb_pos_v == 0.0 and p.coulomb_neg_v == 0.0


def _run_single(sc: SingleStageScenario, seeds: Sequence[int], batch: bool,
                progress: Progress | None = None) -> list[SimResult]:
    st, T, N, n, traj, (t, yd, vd, ad) = _start(sc, seeds)
    sub = st.substeps_for([sc.disturbance])
    (noise,) = _noise(seeds, 1, N, sc.sensor)
    res = sc.sensor.resolution_m
    timing = st.resolved_timing
    ctrl: Controller = make_controller(sc.controller, a=sc.nominal.a, b=sc.nominal.b, period_s=T, gains=sc.gains,
                                       ptos=sc.ptos, timing=timing)
    plant: Any
    if batch:
        plant = BatchStage(sc.plant, n, position_m=sc.start_m)
        ctrl.reset(np.full(n, sc.start_m), traj.target)
        zero: Any = np.zeros(n)
    else:
        plant = _ScalarStage(sc.plant, position_m=sc.start_m)
        ctrl.reset(float(sc.start_m), traj.target)
        zero = 0.0
    drive = _StageDrive(plant, sc.plant, sc.disturbance, T, N, sub, linear_ok=_is_linear(sc.plant))
    shape = (N, n)
    rec = {k: np.zeros(shape) for k in ("y", "y_meas", "u", "u_feedback", "psi_hat", "u_ff", "velocity_est")}
    act = DriveTimingModel(timing, T)
    act.reset(zero)
    enc = _EncoderTap(plant)
    shifted = _ShiftedReference(traj, T, N, ctrl)
    ref = ReferenceSample()
    ydl, vdl, adl = yd.tolist(), vd.tolist(), ad.tolist()
    x1: Any = None
    every = _progress_stride(N)
    for k in range(N):
        if progress is not None and k % every == 0:
            progress(k, N)
        y = plant.position_m
        if enc.fresh or x1 is None:  # a drive clock may leave a period without a new sample
            x1 = _measure(enc.take(), noise[k] if batch else float(noise[k, 0]), res)
        ref.set(ydl[k], vdl[k], adl[k], ydl[k + 1], vdl[k + 1])
        shifted.fill(k, ref)
        o = ctrl.step(k, x1, ref)
        u = o.u_v
        rec["y"][k] = y
        rec["y_meas"][k] = x1
        rec["u"][k] = u
        rec["u_feedback"][k] = o.u_feedback_v
        rec["psi_hat"][k] = o.psi_hat_v
        rec["u_ff"][k] = o.u_ff_v
        rec["velocity_est"][k] = o.velocity_mps
        act.push(u)
        drive.advance(k, act, enc.sample)
    tt = t[:N]
    metrics = compute_metrics(tt, rec["y"], yd[:N], traj.target, traj.sign, traj.t_f, [rec["u"]],
                              band_m=st.settle_band_m, hold_s=st.settle_hold_s)
    modes = _modes(sc, sub, "batch" if batch else "scalar")
    out = []
    for j, s in enumerate(seeds):
        series = {k: v[:, j].copy() for k, v in rec.items()}
        series.update(t=tt, y_d=yd[:N], v_d=vd[:N], e=yd[:N] - series["y"], u_nmc=np.zeros(N))
        out.append(SimResult(sc, int(s), traj, series, metrics[j], modes))
    return out


def _run_dual(sc: DualStageScenario, seeds: Sequence[int], batch: bool,
              progress: Progress | None = None) -> list[SimResult]:
    st, T, N, n, traj, (t, yd, vd, ad) = _start(sc, seeds)
    sub = st.substeps_for([sc.disturbance, sc.fine_disturbance])
    noise1, noise2 = _noise(seeds, 2, N, sc.sensor)
    res = sc.sensor.resolution_m
    ctrl = DualStageController.build(
        coarse_kind=sc.coarse_controller,
        coarse_model=NominalModel.of(sc.coarse_nominal.a, sc.coarse_nominal.b, T),
        fine_model=NominalModel.of(sc.fine_nominal.a, sc.fine_nominal.b, T),
        range_m=sc.fine_range_m, coarse_gains=sc.coarse_gains, fine_gains=sc.fine_gains, nmc=sc.nmc,
        timing=st.resolved_timing)
    R = sc.fine_range_m
    c2 = sc.fine.c
    coarse: Any
    fine: Any
    if batch:
        coarse = BatchStage(sc.coarse, n, position_m=sc.start_m)
        fine = BatchStage(sc.fine, n, limits_m=(-R, R))
        ctrl.reset(np.full(n, sc.start_m), np.zeros(n))
        zero: Any = np.zeros(n)
    else:
        coarse = _ScalarStage(sc.coarse, position_m=sc.start_m)
        fine = _ScalarStage(sc.fine, limits_m=(-R, R))
        ctrl.reset(float(sc.start_m), 0.0)
        zero = 0.0
    lin = not sc.coupled
    drive1 = _StageDrive(coarse, sc.coarse, sc.disturbance, T, N, sub, linear_ok=lin and _is_linear(sc.coarse))
    drive2 = _StageDrive(fine, sc.fine, sc.fine_disturbance, T, N, sub, linear_ok=False)
    if sc.coupled:  # the reaction c2·ẏ2 − u2 changes within the sample: both stages sub-step together
        drive1.mode = drive2.mode = "substeps"
        drive1.times = drive2.times = (np.arange(N)[:, None] * T + (np.arange(sub)[None, :] + 0.5) * (T / sub)).tolist()
    shape = (N, n)
    keys = ("y", "y1", "y2", "y_meas", "u", "u_feedback", "psi_hat", "u_ff", "u_nmc", "velocity_est",
            "u2", "u2_feedback", "psi_hat2", "u2_nmc", "e_star", "fine_at_limit")
    rec = {k: np.zeros(shape) for k in keys}
    timing = st.resolved_timing
    act1, act2 = DriveTimingModel(timing, T), DriveTimingModel(timing, T)
    act1.reset(zero)
    act2.reset(zero)
    enc1, enc2 = _EncoderTap(coarse), _EncoderTap(fine)
    shifted = _ShiftedReference(traj, T, N, ctrl)
    ref = ReferenceSample()
    ydl, vdl, adl = yd.tolist(), vd.tolist(), ad.tolist()
    m1: Any = None
    m2: Any = None
    every = _progress_stride(N)
    for k in range(N):
        if progress is not None and k % every == 0:
            progress(k, N)
        y1, y2 = coarse.position_m, fine.position_m
        if enc1.fresh or m1 is None:
            m1 = _measure(enc1.take(), noise1[k] if batch else float(noise1[k, 0]), res)
        if enc2.fresh or m2 is None:
            m2 = _measure(enc2.take(), noise2[k] if batch else float(noise2[k, 0]), res)
        ref.set(ydl[k], vdl[k], adl[k], ydl[k + 1], vdl[k + 1])
        shifted.fill(k, ref)
        o = ctrl.step(k, m1, m2, ref)
        u1, u2 = o.coarse.u_v, o.fine.u_v
        r = rec
        r["y"][k] = y1 + y2
        r["y1"][k] = y1
        r["y2"][k] = y2
        r["y_meas"][k] = m1 + m2
        r["u"][k] = u1
        r["u_feedback"][k] = o.coarse.u_feedback_v
        r["psi_hat"][k] = o.coarse.psi_hat_v
        r["u_ff"][k] = o.coarse.u_ff_v
        r["u_nmc"][k] = o.n1_v
        r["velocity_est"][k] = o.coarse.velocity_mps
        r["u2"][k] = u2
        r["u2_feedback"][k] = o.fine.u_feedback_v
        r["psi_hat2"][k] = o.fine.psi_hat_v
        r["u2_nmc"][k] = o.n2_v
        r["e_star"][k] = o.fine.error_m
        r["fine_at_limit"][k] = (np.abs(y2) >= R) if batch else float(abs(y2) >= R)
        act1.push(u1)
        act2.push(u2)
        if sc.coupled:  # (24): the coarse stage feels c2·ẏ2 − u2, held over each sub-step
            h = T / sub

            def step_both(us: list[Any], t0: float, dt: float, t_k: float = k * T) -> None:
                tj = t_k + t0 + 0.5 * dt
                coarse.step(us[0], dt, sc.disturbance.value(tj) + c2 * fine.velocity_mps - us[1])
                fine.step(us[1], dt, sc.fine_disturbance.value(tj))

            def on_sample(i: int, taps: tuple[_EncoderTap, _EncoderTap] = (enc1, enc2)) -> None:
                taps[i].sample()

            advance_period((act1, act2), step_both, on_sample, T, [h * j for j in range(1, sub)])
        else:
            drive1.advance(k, act1, enc1.sample)
            drive2.advance(k, act2, enc2.sample)
    tt = t[:N]
    metrics = compute_metrics(tt, rec["y"], yd[:N], traj.target, traj.sign, traj.t_f, [rec["u"], rec["u2"]],
                              band_m=st.settle_band_m, hold_s=st.settle_hold_s, y2=rec["y2"],
                              fine_at_limit=rec["fine_at_limit"])
    modes = _modes(sc, sub, "batch" if batch else "scalar")
    out = []
    for j, s in enumerate(seeds):
        series = {k: v[:, j].copy() for k, v in rec.items()}
        series.update(t=tt, y_d=yd[:N], v_d=vd[:N], e=yd[:N] - series["y"])
        out.append(SimResult(sc, int(s), traj, series, metrics[j], modes))
    return out


def run(scenario: Scenario, seed: int = 0) -> SimResult:
    """One run with plain floats (the scalar engine: plant.py's MassDamperPlant, scalar controllers)."""
    if isinstance(scenario, DualStageScenario):
        return _run_dual(scenario, [seed], batch=False)[0]
    return _run_single(scenario, [seed], batch=False)[0]


def run_batch(scenario: Scenario, seeds: Sequence[int], progress: Progress | None = None) -> list[SimResult]:
    """Runs for every seed, stepped together with numpy arrays (the vectorised engine).

    ``progress(k, n)``: called about every 1 % of the ``n`` samples, before sample ``k``, and once
    with ``(n, n)`` at the end (for a progress bar: the results do not depend on it)."""
    seeds = [int(s) for s in seeds]
    check(len(seeds) > 0, "seeds", "need at least one seed")
    if isinstance(scenario, DualStageScenario):
        out = _run_dual(scenario, seeds, batch=True, progress=progress)
    else:
        out = _run_single(scenario, seeds, batch=True, progress=progress)
    if progress is not None:
        progress(scenario.settings.n_samples, scenario.settings.n_samples)
    return out


def run_seeds(scenario: Scenario, seeds: Sequence[int] | int = 20) -> SeedStats:
    """Statistics (mean, std, min, max per metric) over noise seeds; an int n means seeds 0..n−1."""
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    return seed_stats(run_batch(scenario, seed_list))

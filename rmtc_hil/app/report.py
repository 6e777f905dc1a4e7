"""The reproduction report of the paper's simulation section, as data, checks and Markdown.

Pure: :func:`build_report` runs the simulations (numpy, no I/O), :func:`figures` builds the
matplotlib figures (not written), :func:`render_markdown` renders the report text that links the
figures by relative file name. ``rmtc-hil reproduce`` (:mod:`rmtc_hil.app.reproduce`) writes them.
Every number in the text is computed from the run's scenarios and results (tests/test_reproduce.py
compares the committed copy with a rerun); the one exception, the line naming the machine and the
library versions, comes from :func:`environment` (which reads them, and /proc/cpuinfo).

Scenarios come from the core (:func:`~rmtc_hil.core.sim.paper_case`,
:func:`~rmtc_hil.core.sim.paper_dual_case3`); the shipped configs in configs/paper/ are tested to
build the very same scenarios. The Fig. 13-like comparison needs a smooth reference that is not
an MTT, which :mod:`rmtc_hil.core.sim` does not offer: :func:`track_reference` closes that loop
here from the core's pieces (controllers, the vectorised exact plant :class:`BatchStage`, the
same noise convention and disturbance sub-stepping as the simulator).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from rmtc_hil import __version__
from rmtc_hil.app.delay_report import LAWS as DELAY_LAWS
from rmtc_hil.app.delay_report import DelayData, delay_data
from rmtc_hil.app.delay_report import render as render_delay
from rmtc_hil.app.delay_report import results as delay_results
from rmtc_hil.core.controllers import (
    ControllerGains,
    ControllerKind,
    ErrorRateMode,
    PtosParams,
    ReferenceSample,
    make_controller,
)
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.sim import (
    BatchStage,
    Disturbance,
    DualStageScenario,
    SeedStats,
    Sensor,
    SimResult,
    SimSettings,
    SingleStageScenario,
    Stat,
    paper_case,
    paper_dual_case3,
    run_batch,
    seed_stats,
)
from rmtc_hil.core.trajectory import MinimumTimeTrajectory, plan

FloatArray = NDArray[np.float64]

K = ControllerKind
CASES = (1, 2, 3, 4)


def _case_label(case: int) -> str:
    """The case's label, its numbers read from the scenario the report runs (core.sim.paper_case)."""
    sc = paper_case(case)
    if case == 2:
        return (f"case 2: a_r = {sc.plant.a / sc.nominal.a:g}a, b_r = {sc.plant.b / sc.nominal.b:g}b")
    if case == 3:
        return f"case 3: Coulomb friction ±{sc.plant.coulomb_pos_v:g} V"
    if case == 4:
        d = sc.disturbance
        return f"case 4: d(t) = {d.sine_amplitude_v:g}·sin({d.sine_omega_rad_s:g}t) V"
    return "case 1: no uncertainty"


CASE_LABELS = {c: _case_label(c) for c in CASES}
#: the paper's printed t_s and t_f of (9)–(16) for ÿ + 10ẏ = 5u, D = 100 mm (quoted, to compare with)
PAPER_T_S, PAPER_T_F = 0.2657, 0.3315
#: the simulator's second settle band (core.sim: ``settle_time_50um_s``)
SETTLE_WIDE_M = 50e-6
SINGLE_KINDS = (K.PTOS, K.PTOS_CONTINUOUS, K.RMTC, K.RMTC_FF)
TRACKING_KINDS = (K.PD, K.PD_PO, K.RMTC, K.RMTC_FF)
FULL_SEEDS = 20
QUICK_SEEDS = 3

#: the experiment's bottom stage (Section 5): H1 = 0.2020 V/(m/s²), c1 = 2.25 V/(m/s), C_f1 = 0.11/0.13 V
EXPERIMENT_COARSE = StageParams.from_h_c(0.2020, 2.25, 0.11, 0.13)
#: the experiment's top stage: H2 = 0.1665, c2 = 1.35, C_f2 = 0.09/0.29 V
EXPERIMENT_FINE = StageParams.from_h_c(0.1665, 1.35, 0.09, 0.29)


# --------------------------------------------------------------------------- MTT (Figs 3–4)


@dataclass(frozen=True)
class MttData:
    """§1: the damped and inertia MTTs, and the paper's printed equations beside the corrected ones."""
    damped: MinimumTimeTrajectory
    inertia: MinimumTimeTrajectory
    friction: MinimumTimeTrajectory  #: Remark 1 with f_c = 0.1 (normalised)
    printed_13_t_f: float  #: (13) as printed: t_f = t_s + ln(1 + a·ẏ(t_f)/b)/a with ẏ(t_f) = 0
    printed_14_end_m: float  #: (14) as printed, evaluated at the corrected t_f
    corrected_14_end_m: float  #: (14) as corrected, at t_f
    corrected_15_end_mps: float  #: (15) at t_f
    decel_t: FloatArray = field(repr=False)
    decel_printed_m: FloatArray = field(repr=False)
    decel_corrected_m: FloatArray = field(repr=False)


def _y14(a: float, b: float, ys: float, bracket: float, tau: FloatArray) -> FloatArray:
    """(14) with the bracket's first term given: y_s − (b/a)τ + (1/a)(bracket + b/a)(1 − e^(−aτ))."""
    out: FloatArray = ys - (b / a) * tau + (1.0 / a) * (bracket + b / a) * (-np.expm1(-a * tau))
    return out


def mtt_data(a: float = 10.0, b: float = 5.0, distance_m: float = 0.1) -> MttData:
    """§1's numbers for ÿ + aẏ = b·u over ``distance_m`` (the paper's (10, 5) and 0.1 m by default)."""
    damped = plan(a, b, distance_m)
    ts, tf, vs = damped.t_s, damped.t_f, damped.v_s
    ys = float(damped.sample(ts)[0])
    tau = np.linspace(0.0, tf - ts, 200)
    printed = _y14(a, b, ys, ys, tau)  # printed: the bracket holds y(t_s)
    corrected = _y14(a, b, ys, vs, tau)  # paper notes: ẏ(t_s)
    v_end = vs * math.exp(-a * (tf - ts)) - (b / a) * (-math.expm1(-a * (tf - ts)))
    return MttData(
        damped=damped,
        inertia=plan(0.0, b, distance_m),
        friction=plan(a, b, distance_m, coulomb=0.1),
        printed_13_t_f=ts + math.log1p(a * 0.0 / b) / a,
        printed_14_end_m=float(printed[-1]),
        corrected_14_end_m=float(corrected[-1]),
        corrected_15_end_mps=v_end,
        decel_t=ts + tau,
        decel_printed_m=printed,
        decel_corrected_m=corrected,
    )


# --------------------------------------------------------------------------- cases (Figs 8–10)


@dataclass(frozen=True)
class SensitivityKey:
    """A sensitivity run of §2: the case and the law."""
    case: int
    kind: ControllerKind
    error_rate: ErrorRateMode
    input_delay_samples: int


@dataclass
class CasesData:
    """§2: every law in each paper case (seed statistics), and the sensitivity runs."""
    stats: dict[tuple[int, ControllerKind], SeedStats]
    sensitivity: dict[SensitivityKey, SeedStats]
    ptos_continuous: tuple[float, float, float]  #: (y_l, Φ, k1) derived by continuity


def _with(sc: SingleStageScenario, rate: ErrorRateMode, delay: int) -> SingleStageScenario:
    """The law as printed (delay-unaware; section 6 has the delay-aware one) with ė mode and delay."""
    return dataclasses.replace(
        sc,
        gains=dataclasses.replace(sc.gains, error_rate=rate, delay_compensation=False),
        settings=dataclasses.replace(sc.settings, input_delay_samples=delay),
    )


def cases_data(seeds: Sequence[int]) -> CasesData:
    """Run every law in each paper case over ``seeds`` (the vectorised engine)."""
    stats = {(c, k): seed_stats(run_batch(paper_case(c, k), seeds)) for c in CASES for k in SINGLE_KINDS}
    sens: dict[SensitivityKey, SeedStats] = {}
    for c in (3, 4):
        for k in (K.RMTC, K.RMTC_FF):
            for rate in ErrorRateMode:
                for delay in (0, 1):
                    sc = _with(paper_case(c, k), rate, delay)
                    sens[SensitivityKey(c, k, rate, delay)] = seed_stats(run_batch(sc, seeds))
    base = paper_case(1)
    p = PtosParams.continuous(base.nominal.a, base.nominal.b)
    return CasesData(stats, sens, (p.y_l_m, p.phi_m, p.k1_s))


@dataclass(frozen=True)
class FrictionData:
    """Case 3: ψ̂ of the RMTC laws against the matched perturbation ψ = −F(ẏ) of the friction."""

    psi_true: dict[ControllerKind, FloatArray] = field(repr=False)
    cruise_mean_v: dict[ControllerKind, float]  #: mean ψ̂ while cruising forward (0.05 s … t_s − 0.02 s)
    decel_mean_v: dict[ControllerKind, float]  #: mean ψ̂ while decelerating forward
    rms_error_v: dict[ControllerKind, float]  #: RMS(ψ̂ − ψ) over the moving samples after 0.05 s


def true_friction_input(result: SimResult) -> FloatArray:
    """ψ(k) = −F over [t_k, t_k+1): the friction of the run's plant as a matched input perturbation.

    Moving (the true position changes over the sample): −C⁺ or +C⁻ by direction; at rest the
    friction balances the applied input up to the breakaway level."""
    sc = result.scenario
    assert isinstance(sc, SingleStageScenario)
    p = sc.plant
    y = result.series["y"]
    u = result.series["u"]
    dy = np.diff(y, append=y[-1])
    moving = np.abs(dy) > 1e-12
    f_moving = np.where(dy > 0, p.coulomb_pos_v, -p.coulomb_neg_v)
    f_rest = np.clip(u, -p.breakaway_neg_v, p.breakaway_pos_v)
    out: FloatArray = -np.where(moving, f_moving, f_rest)
    return out


def friction_data(cases: CasesData) -> FrictionData:
    """§2: how well ψ̂ reconstructs case 3's Coulomb friction while cruising, per RPC law."""
    psi_true: dict[ControllerKind, FloatArray] = {}
    cruise: dict[ControllerKind, float] = {}
    decel: dict[ControllerKind, float] = {}
    rms: dict[ControllerKind, float] = {}
    for k in (K.RMTC, K.RMTC_FF):
        r = cases.stats[(3, k)].results[0]
        psi = true_friction_input(r)
        psi_true[k] = psi
        t = r.series["t"]
        ph = r.series["psi_hat"]
        ts, tf = r.trajectory.t_s, r.trajectory.t_f
        cruise[k] = float(np.mean(ph[(t >= 0.05) & (t <= ts - 0.02)]))
        decel[k] = float(np.mean(ph[(t >= ts + 0.01) & (t <= tf - 0.01)]))
        dy = np.diff(r.series["y"], append=r.series["y"][-1])
        m = (t >= 0.05) & (np.abs(dy) > 1e-12)
        rms[k] = float(np.sqrt(np.mean((ph[m] - psi[m]) ** 2)))
    return FrictionData(psi_true, cruise, decel, rms)


# --------------------------------------------------------------------------- dual stage (Fig 11)


@dataclass
class DualData:
    """§3: the dual stage without and with NMC, and the coarse stage alone."""
    no_nmc: SeedStats
    nmc: SeedStats
    coarse_alone: SeedStats  #: case 3 single stage with the dual's coarse law

    @property
    def stroke_cut(self) -> float:
        """1 − (NMC peak stroke)/(no-NMC peak stroke), worst seed of each."""
        a = self.no_nmc["fine_stroke_max_m"].max
        b = self.nmc["fine_stroke_max_m"].max
        return 1.0 - b / a


def dual_data(seeds: Sequence[int]) -> DualData:
    """Run the paper's dual-stage case 3 with and without NMC, and its coarse law alone, over ``seeds``."""
    no = paper_dual_case3(False)
    alone = paper_case(3, no.coarse_controller, gains=no.coarse_gains)
    return DualData(
        no_nmc=seed_stats(run_batch(no, seeds)),
        nmc=seed_stats(run_batch(paper_dual_case3(True), seeds)),
        coarse_alone=seed_stats(run_batch(alone, seeds)),
    )


# --------------------------------------------------------------------------- RPC vs PO (Fig 13)


@dataclass(frozen=True)
class SmoothReference:
    """y_d(t) = start + A·(1 − cos ωt): starts at rest, smooth (C∞ after t = 0), not an MTT."""

    amplitude_m: float = 0.05
    omega_rad_s: float = math.pi
    start_m: float = 0.0

    def sample(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The reference (y, ẏ, ÿ) at the times ``t`` [s]."""
        w, a = self.omega_rad_s, self.amplitude_m
        y = self.start_m + a * (1.0 - np.cos(w * t))
        v = a * w * np.sin(w * t)
        acc = a * w * w * np.cos(w * t)
        return y, v, acc


@dataclass(frozen=True)
class TrackingSetup:
    """The Fig. 13-like loop: the experiment's bottom stage, one law, a smooth reference, ψ(t) on the input."""

    plant: StageParams = EXPERIMENT_COARSE
    nominal_a: float = EXPERIMENT_COARSE.a
    nominal_b: float = EXPERIMENT_COARSE.b
    gains: ControllerGains = field(default_factory=lambda: ControllerGains(u_max_v=10.0, q_gain=0.1, q_pole=0.9))
    reference: SmoothReference = field(default_factory=SmoothReference)
    disturbance: Disturbance = field(default_factory=lambda: Disturbance(sine_amplitude_v=3.0, sine_omega_rad_s=20.0))
    sensor: Sensor = field(default_factory=lambda: Sensor(noise_std_m=1e-6))
    period_s: float = 1e-3
    duration_s: float = 4.0
    substeps: int = 10
    transient_s: float = 0.5  #: metrics skip the first 0.5 s (start-up of the observers)


@dataclass
class TrackingRun:
    """§4: one law tracking the smooth reference over every seed, with its error statistics."""
    kind: ControllerKind
    t: FloatArray = field(repr=False)
    y_d: FloatArray = field(repr=False)
    y: FloatArray = field(repr=False)  #: (N, n_seeds) true positions
    u: FloatArray = field(repr=False)
    rms_m: Stat = field(default=Stat(None, None, None, None, 0))
    max_abs_m: Stat = field(default=Stat(None, None, None, None, 0))
    max_abs_u_v: Stat = field(default=Stat(None, None, None, None, 0))


def _stat(values: FloatArray) -> Stat:
    v = np.asarray(values, dtype=float)
    return Stat(float(v.mean()), float(v.std()), float(v.min()), float(v.max()), int(v.size))


def track_reference(kind: ControllerKind, setup: TrackingSetup, seeds: Sequence[int]) -> TrackingRun:
    """Closed loop of one tracking law on ``setup`` for every seed (stepped together).

    Sample k: x1 = y(t_k) + v(k) (noise: SeedSequence(seed).spawn(1), like the simulator), one
    controller step with x_d(k), x_d(k+1), then the exact plant over [t_k, t_k+1) with u held and
    the disturbance held at the midpoints of ``substeps`` sub-steps (the simulator's rule)."""
    if kind.is_ptos:
        raise ValueError(f"kind: {kind.value} is not a tracking law")
    if not setup.duration_s > setup.transient_s + setup.period_s:
        raise ValueError(f"duration_s: must exceed transient_s ({setup.transient_s}), got {setup.duration_s}")
    if not seeds:
        raise ValueError("seeds: need at least one seed")
    T = setup.period_s
    N = round(setup.duration_s / T)
    n = len(seeds)
    t: FloatArray = np.arange(N + 1, dtype=np.float64) * T
    yd, vd, ad = setup.reference.sample(t)
    noise = np.zeros((N, n))
    if setup.sensor.noise_std_m > 0.0:
        for j, s in enumerate(seeds):
            (ss,) = np.random.SeedSequence(int(s)).spawn(1)
            noise[:, j] = setup.sensor.noise_std_m * np.random.default_rng(ss).standard_normal(N)
    ctrl = make_controller(kind, a=setup.nominal_a, b=setup.nominal_b, period_s=T, gains=setup.gains)
    y0 = float(yd[0])
    ctrl.reset(np.full(n, y0), None)
    plant = BatchStage(setup.plant, n, position_m=y0)
    h = T / setup.substeps
    d_mid = np.array([[setup.disturbance.value(k * T + (j + 0.5) * h) for j in range(setup.substeps)]
                      for k in range(N)])
    ref = ReferenceSample()
    ys = np.zeros((N, n))
    us = np.zeros((N, n))
    for k in range(N):
        y = plant.position_m
        ys[k] = y
        ref.set(float(yd[k]), float(vd[k]), float(ad[k]), float(yd[k + 1]), float(vd[k + 1]))
        u = ctrl.step(k, y + noise[k], ref).u_v
        us[k] = u
        for j in range(setup.substeps):
            plant.step(u, h, float(d_mid[k, j]))
    tt = t[:N]
    e = yd[:N, None] - ys
    m = tt >= setup.transient_s
    return TrackingRun(
        kind=kind, t=tt, y_d=yd[:N], y=ys, u=us,
        rms_m=_stat(np.sqrt(np.mean(e[m] ** 2, axis=0))),
        max_abs_m=_stat(np.max(np.abs(e[m]), axis=0)),
        max_abs_u_v=_stat(np.max(np.abs(us), axis=0)),
    )


@dataclass
class TrackingData:
    """§4: the tracking setup and one run per law."""
    setup: TrackingSetup
    runs: dict[ControllerKind, TrackingRun]


def tracking_data(seeds: Sequence[int], setup: TrackingSetup | None = None) -> TrackingData:
    """Run every tracking law of §4 on ``setup`` (default: the experiment's) over ``seeds``."""
    s = setup or TrackingSetup()
    return TrackingData(s, {k: track_reference(k, s, seeds) for k in TRACKING_KINDS})


# --------------------------------------------------------------------------- checks (the issue's bar)


@dataclass(frozen=True)
class Check:
    """One verdict of §5: the claim, the measured value it is judged on, met or not, and the basis."""
    claim: str
    measured: str
    ok: bool
    basis: str = "every seed"  #: what the verdict is judged on


#: the MTT's input: |u_d| = 1 (the normalised law, (9)–(16)) on both arcs, so its RMS over the move is 1 V too
MTT_INPUT_V = 1.0
#: the paper's law (no feed-forward) tracks with e ≈ u_d/K_P; the check's band around that scale. Measured over
#: 20 seeds, cases 1–4: RMS 0.91–0.94 and overshoot 0.92–1.05 of it
PAPER_LAW_BAND = 0.15


def paper_law_error_scale_m(s: SeedStats) -> float:
    """u_d/K_P: the error with which the PD alone produces the MTT's whole input (the paper's law has no
    feed-forward; docs/paper-notes.md), from the run's own gains."""
    sc = s.results[0].scenario
    assert isinstance(sc, SingleStageScenario)
    return MTT_INPUT_V / sc.gains.k_p


def _settle_max(s: SeedStats) -> float | None:
    st = s["settle_time_s"]
    return None if st.count < len(s.seeds) else st.max


#: the targets of issue 2 (their text in the claims is printed from these)
FF_SETTLE_LIMIT = {1: 1.02, 2: 1.02, 3: 1.02, 4: 1.04}  #: rmtc-ff settles by this multiple of t_f
FF_RMS_LIMIT_M = 10e-6
PAPER_FINAL_LIMIT_M = 5e-6
PTOS_SLOWER_BY = 0.1  #: PTOS (printed set) settles at least this many t_f after rmtc-ff's worst seed
DUAL_SETTLE_LIMIT = 1.03
STROKE_CUT_MIN = 0.2


def checks(cases: CasesData, dual: DualData) -> list[Check]:
    """The issue-2 targets, each judged on a stated basis: every seed (the worst one) wherever the
    target is a guarantee, the mean over seeds where it characterises a behaviour."""
    out: list[Check] = []
    um = 1e6
    every = "every seed"
    sc = cases.stats[(1, K.RMTC_FF)].results[0].scenario
    assert isinstance(sc, SingleStageScenario)
    band = f"±{sc.settings.settle_band_m * um:g} µm"
    for c in CASES:
        s = cases.stats[(c, K.RMTC_FF)]
        lim = FF_SETTLE_LIMIT[c]
        tf = s["t_f"].mean
        worst = _settle_max(s)
        rms = s["rms_tracking_error_m"].max
        ok = worst is not None and worst <= lim * tf and rms <= FF_RMS_LIMIT_M
        meas = ("never settles in some run" if worst is None else f"worst settle {worst:.4f} s = {worst / tf:.3f}·t_f")
        out.append(Check(f"rmtc-ff, {CASE_LABELS[c]}: settles to {band} within {(lim - 1) * 100:.0f}% of t_f, "
                         f"RMS tracking ≤ {FF_RMS_LIMIT_M * um:g} µm", f"{meas}; worst RMS {rms * um:.2f} µm", ok,
                         every))
    for c in CASES:
        s = cases.stats[(c, K.RMTC)]
        rms, ov, fe = s["rms_tracking_error_m"], s["overshoot_m"], s["final_error_m"]
        scale = paper_law_error_scale_m(s)
        lo, hi = (1.0 - PAPER_LAW_BAND) * scale, (1.0 + PAPER_LAW_BAND) * scale
        ok = (lo <= rms.min and rms.max <= hi and lo <= ov.min and ov.max <= hi and fe.mean <= PAPER_FINAL_LIMIT_M)
        out.append(Check(f"rmtc (paper's law), {CASE_LABELS[c]}: RMS tracking error and overshoot within "
                         f"±{PAPER_LAW_BAND * 100:.0f}% of u_d/K_P = {scale * um:.1f} µm (no feed-forward), "
                         f"final error ≤ {PAPER_FINAL_LIMIT_M * um:g} µm",
                         f"RMS {rms.min * um:.1f}–{rms.max * um:.1f} µm, overshoot {ov.min * um:.1f}–"
                         f"{ov.max * um:.1f} µm (every seed); final error {fe.mean * um:.2f} µm (mean; worst seed "
                         f"{fe.max * um:.2f} µm)", ok, "every seed (RMS, overshoot); mean over seeds (final error)"))
    for c in CASES:
        p = cases.stats[(c, K.PTOS)]
        f = cases.stats[(c, K.RMTC_FF)]
        pm = p["settle_time_s"]
        fmax = _settle_max(f)
        if c in (3, 4):
            ok = pm.count == 0
            claim = f"ptos (printed set), {CASE_LABELS[c]}: never reaches {band}"
        else:
            tf = f["t_f"].mean
            ok = fmax is not None and (pm.count == 0 or (pm.min is not None and pm.min > fmax + PTOS_SLOWER_BY * tf))
            claim = f"ptos (printed set), {CASE_LABELS[c]}: clearly slower than rmtc-ff (by > {PTOS_SLOWER_BY:g}·t_f)"
        meas = (f"settled in {pm.count}/{len(p.seeds)} runs"
                + (f", fastest {pm.min:.4f} s" if pm.min is not None else "")
                + (f" (rmtc-ff worst {fmax:.4f} s)" if fmax is not None and c in (1, 2) else "")
                + f"; final error {p['final_error_m'].mean * um:.1f} µm (mean)")
        out.append(Check(claim, meas, ok, every))
    tf = dual.no_nmc["t_f"].mean
    alone = dual.coarse_alone["settle_time_s"]
    worst = _settle_max(dual.no_nmc)
    dual_pct = f"{(DUAL_SETTLE_LIMIT - 1) * 100:.0f}%"
    ok = worst is not None and worst <= DUAL_SETTLE_LIMIT * tf and alone.min is not None and worst < alone.min
    out.append(Check(f"dual stage case 3 (Fig. 11(a)): end point settles within {dual_pct} of t_f, clearly faster "
                     "than the coarse stage alone",
                     ("never settles in some run" if worst is None else f"worst {worst:.4f} s = {worst / tf:.3f}·t_f")
                     + "; coarse alone: " + (f"fastest {alone.min:.4f} s" if alone.min is not None else "never"),
                     ok, every))
    st = dual.nmc["settle_time_s"]
    worst_nmc = _settle_max(dual.nmc)
    ok = worst_nmc is not None and worst_nmc <= DUAL_SETTLE_LIMIT * tf
    out.append(Check("dual stage case 3 with NMC (Fig. 11(b)): the end point settles as without NMC, within "
                     f"{dual_pct} of t_f",
                     "never settles in some run" if worst_nmc is None or st.mean is None else
                     f"worst {worst_nmc:.4f} s = {worst_nmc / tf:.3f}·t_f (mean over seeds {st.mean / tf:.3f}·t_f)",
                     ok, every))
    cut = dual.stroke_cut
    mean_cut = 1.0 - dual.nmc["fine_stroke_max_m"].mean / dual.no_nmc["fine_stroke_max_m"].mean
    hits = dual.nmc["fine_limit_hits"].max
    out.append(Check(f"NMC cuts the fine stage's peak stroke by ≥ {STROKE_CUT_MIN * 100:.0f}% and never hits ±R",
                     f"peak stroke {dual.no_nmc['fine_stroke_max_m'].max * um:.1f} → "
                     f"{dual.nmc['fine_stroke_max_m'].max * um:.1f} µm (−{cut * 100:.1f}%; mean over seeds "
                     f"−{mean_cut * 100:.1f}%), samples at ±R: {hits:g}",
                     cut >= STROKE_CUT_MIN and mean_cut >= STROKE_CUT_MIN and hits == 0,
                     "peak over all seeds, and the mean"))
    return out


# --------------------------------------------------------------------------- the report


@dataclass
class Report:
    """Everything `reproduce` computes: each section's data and the checks, for rendering."""
    seeds: tuple[int, ...]
    quick: bool
    mtt: MttData
    cases: CasesData
    friction: FrictionData
    dual: DualData
    tracking: TrackingData
    checks: list[Check]
    delay: DelayData


#: the sections :func:`build_report` announces through ``progress`` (one call each, in order)
REPORT_SECTIONS = 5


def build_report(n_seeds: int = FULL_SEEDS, *, quick: bool = False,
                 progress: Callable[[str], None] | None = None,
                 tracking_setup: TrackingSetup | None = None) -> Report:
    """Run every simulation of the report with seeds 0 … n_seeds−1."""
    say = progress or (lambda _msg: None)
    seeds = tuple(range(n_seeds))
    say("MTT and the printed equations")
    mtt = mtt_data()
    say(f"cases 1-4 x {len(SINGLE_KINDS)} laws x {n_seeds} seeds (+ ė/delay sensitivity)")
    cases = cases_data(seeds)
    fr = friction_data(cases)
    say(f"dual stage case 3, with and without NMC, {n_seeds} seeds")
    dual = dual_data(seeds)
    say(f"RPC vs PO on a smooth reference, {n_seeds} seeds")
    tracking = tracking_data(seeds, tracking_setup)
    say(f"with drive delay: cases 1-4 x {len(DELAY_LAWS)} laws x 4 drive timings x {n_seeds} seeds")
    delay = delay_data(seeds)
    return Report(seeds, quick, mtt, cases, fr, dual, tracking, checks(cases, dual), delay)


# --------------------------------------------------------------------------- figures

FIGURES = {
    "mtt_phase": "fig03_mtt_phase_plane.png",
    "mtt_time": "fig04_mtt_position_velocity.png",
    "errata": "fig_errata_eq14.png",
    "ptos": "fig08_ptos_cases.png",
    "rmtc": "fig09_rmtc_cases.png",
    "friction": "fig10_case3_friction.png",
    "dual": "fig11_dual_stage_nmc.png",
    "tracking": "fig13_rpc_vs_po.png",
}


def figures(rep: Report) -> dict[str, Figure]:
    """The report's figures, keyed by file name of :data:`FIGURES`."""
    from rmtc_hil.app import plots

    m = rep.mtt
    out: dict[str, Figure] = {}
    t = np.linspace(0.0, max(m.damped.t_f, m.inertia.t_f) * 1.05, 600)
    curves = []
    for label, tr in ((_mtt_label(m.damped), m.damped), (_mtt_label(m.inertia) + " (pure inertia)", m.inertia),
                      (_mtt_label(m.friction) + " (Remark 1)", m.friction)):
        y, v, _ = tr.sample(t)
        curves.append((label, y, v))
    out[FIGURES["mtt_phase"]] = plots.mtt_phase_figure(
        curves, f"Fig. 3: minimum-time trajectories in the phase plane, D = {m.damped.distance * 1e3:g} mm")
    marks = [(f"t_s {m.damped.t_s:.4f}", m.damped.t_s), (f"t_f {m.damped.t_f:.4f}", m.damped.t_f)]
    out[FIGURES["mtt_time"]] = plots.mtt_time_figure(
        t, curves, marks, f"Fig. 4: position and velocity vs time (marks: t_s, t_f of {_mtt_label(m.damped)})")
    out[FIGURES["errata"]] = plots.errata_figure(
        m.decel_t, m.decel_printed_m, m.decel_corrected_m, m.damped.target,
        f"(14) as printed ends at {m.printed_14_end_m * 1e3:.2f} mm; corrected: "
        f"{m.corrected_14_end_m * 1e3:.2f} mm")
    labels = [CASE_LABELS[c] for c in CASES]
    st = rep.cases.stats
    out[FIGURES["ptos"]] = plots.cases_figure(
        [[st[(c, K.PTOS)].results[0] for c in CASES], [st[(c, K.PTOS_CONTINUOUS)].results[0] for c in CASES]],
        ["ptos (printed)", "ptos-continuous"], labels,
        f"Fig. 8: PTOS, four cases (seed {rep.seeds[0]}); dashed: ±{_BAND_UM} µm, dotted: t_f")
    out[FIGURES["rmtc"]] = plots.cases_figure(
        [[st[(c, K.RMTC)].results[0] for c in CASES], [st[(c, K.RMTC_FF)].results[0] for c in CASES]],
        ["rmtc (paper)", "rmtc-ff (ext.)"], labels,
        f"Fig. 9: RMTC, four cases (seed {rep.seeds[0]}); dashed: ±{_BAND_UM} µm, dotted: t_f")
    out[FIGURES["friction"]] = plots.friction_figure(
        st[(3, K.PTOS)].results[0],
        [("rmtc (paper)", st[(3, K.RMTC)].results[0]), ("rmtc-ff (ext.)", st[(3, K.RMTC_FF)].results[0])],
        rep.friction.psi_true[K.RMTC],
        "Fig. 10: case 3, PTOS vs RMTC, and ψ̂ reconstructing the Coulomb friction")
    d = rep.dual
    out[FIGURES["dual"]] = plots.dual_figure(
        [("(a) without NMC", d.no_nmc.results[0]), ("(b) with NMC", d.nmc.results[0])], d.coarse_alone.results[0],
        f"Fig. 11: dual stage, case 3, coarse law {d.no_nmc.modes['controller']} (seed {rep.seeds[0]})")
    trk = rep.tracking
    errs = [(_TRACK_LABELS[k], trk.runs[k].y_d - trk.runs[k].y[:, 0]) for k in TRACKING_KINDS if k is not K.PD]
    t13 = trk.runs[K.RMTC].t
    out[FIGURES["tracking"]] = plots.tracking_figure(
        t13, trk.runs[K.RMTC].y_d, errs, np.array([trk.setup.disturbance.value(x) for x in t13]),
        f"Fig. 13-like: RPC (21) vs PO (19), experiment's bottom stage, ψ(t) = {_psi_text(trk.setup.disturbance)} "
        f"(seed {rep.seeds[0]})")
    return out


#: how the report names a law: in the case tables (_KIND_LABELS) and in the tracking experiment (_TRACK_LABELS)
_KIND_LABELS = {
    K.PTOS: "ptos (printed set)",
    K.PTOS_CONTINUOUS: "ptos-continuous",
    K.RMTC: "rmtc (paper's law)",
    K.RMTC_FF: "rmtc-ff (our extension)",
}
_TRACK_LABELS = {
    K.PD: "pd (no compensation)",
    K.PD_PO: "pd-po: PO (19)",
    K.RMTC: "rmtc: RPC (21)",
    K.RMTC_FF: "rmtc-ff: RPC + feed-forward (ext.)",
}


# --------------------------------------------------------------------------- Markdown


def _psi_text(d: Disturbance) -> str:
    return f"{d.sine_amplitude_v:g}·sin({d.sine_omega_rad_s:g}t) V"


def _mtt_label(tr: MinimumTimeTrajectory) -> str:
    """The trajectory's plant as an equation: ÿ + aẏ = b(u − f_c sgn ẏ), from its own a, b, f_c."""
    lhs = "ÿ" if tr.a == 0.0 else f"ÿ + {tr.a:g}ẏ"
    u = f"(u − {tr.coulomb:g} sgn ẏ)" if tr.coulomb else "u"
    return f"{lhs} = {tr.b:g}{u}"


def _um(x: float | None, nd: int = 1) -> str:
    return "–" if x is None else f"{x * 1e6:.{nd}f}"


def _ratio(st: Stat, tf: float) -> str:
    if st.count == 0 or st.mean is None or st.max is None:
        return "never"
    return f"{st.mean / tf:.3f}·t_f (worst {st.max / tf:.3f}·t_f)"


def _sec(x: float | None) -> str:
    return "never" if x is None else f"{x:.4f}"


def _settle_cell(s: SeedStats, tf: float) -> tuple[str, str]:
    st = s["settle_time_s"]
    n = len(s.seeds)
    if st.count == 0:
        return f"never (0/{n})", "–"
    cnt = "" if st.count == n else f" ({st.count}/{n} settled)"
    return f"{st.mean:.4f} [{st.min:.4f}, {st.max:.4f}]{cnt}", f"{st.mean / tf:.3f} (worst {st.max / tf:.3f})"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _stats_row(label: str, s: SeedStats, *, dual: bool = False) -> list[str]:
    tf = s["t_f"].mean
    settle, ratio = _settle_cell(s, tf)
    s50 = s["settle_time_50um_s"]
    row = [
        label, settle, ratio,
        _sec(s50.mean) if s50.count else "never",
        f"{_um(s['overshoot_m'].mean)} (max {_um(s['overshoot_m'].max)})",
        f"{_um(s['rms_tracking_error_m'].mean, 2)} (max {_um(s['rms_tracking_error_m'].max, 2)})",
        f"{_um(s['final_error_m'].mean, 2)} (max {_um(s['final_error_m'].max, 2)})",
        " / ".join(f"{u.max:.2f}" for u in s["max_abs_u_v"]),
    ]
    if dual:
        fs = s.stats.get("fine_stroke_max_m")
        fr = s.stats.get("fine_stroke_rms_m")
        fh = s.stats.get("fine_limit_hits")
        row += ["–", "–", "–"] if fs is None or fr is None or fh is None else [
            f"{_um(fs.mean)} (max {_um(fs.max)})", _um(fr.mean), f"{fh.max:g}"]
    return row


_BAND_UM = f"{SimSettings().settle_band_m * 1e6:g}"  #: the settle band of every scenario here (the default)
_STATS_HEADER = ["law", f"settle ±{_BAND_UM} µm [s] mean [min, max]", "settle / t_f",
                 f"settle ±{SETTLE_WIDE_M * 1e6:g} µm [s]",
                 "overshoot [µm]", "RMS tracking [µm]", "final error [µm]", "max \\|u\\| [V]"]


def _q1(g: ControllerGains) -> str:
    return f"{g.q_gain:g}/(1 − {g.q_pole:g} z⁻¹)"


def environment() -> dict[str, str]:
    """Where the run was made: the numbers are seeded (the same on any machine up to floating-point
    rounding); this says which machine and library versions produced the committed copy."""
    import os
    import platform

    import matplotlib
    import scipy

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "matplotlib": matplotlib.__version__, "system": f"{platform.system()} {platform.machine()}",
            "cpu": f"{cpu}, {os.cpu_count()} CPUs"}


#: the line of the report that names the machine and library versions (the one line that is not a
#: function of the seeds; tests/test_reproduce.py compares everything else with the committed copy)
ENVIRONMENT_PREFIX = "Environment of this run: "


def render_markdown(rep: Report, env: dict[str, str] | None = None) -> str:
    """The report's Markdown, every number taken from ``rep`` (``env``: the machine line)."""
    n = len(rep.seeds)
    lines: list[str] = []
    add = lines.append
    sc1 = rep.cases.stats[(1, K.RMTC)].results[0].scenario
    sc4 = rep.cases.stats[(4, K.RMTC)].results[0].scenario
    assert isinstance(sc1, SingleStageScenario) and isinstance(sc4, SingleStageScenario)
    g, cfg1 = sc1.gains, sc1.settings
    sigma_um = sc1.sensor.noise_std_m * 1e6
    rate = g.error_rate.value
    delay0 = cfg1.delay_samples
    band_um = cfg1.settle_band_m * 1e6
    omega_p = math.sqrt(g.k_p)
    env = env if env is not None else environment()
    add("# Reproduction of the paper's simulation section")
    add("")
    add(f"Generated by `rmtc-hil reproduce{' --quick' if rep.quick else ''}` (rmtc-hil {__version__}). "
      f"Every number below is measured by this run: {n} noise seeds ({rep.seeds[0]}…{rep.seeds[-1]}) per table "
      "row, statistics over the seeds; figures show the first seed. Paper: \"Robust Minimum-Time Control with "
      "Coarse/Fine Dual-Stage Mechanism\", read with the corrections of its garbled equations in "
      "`docs/paper-notes.md`. The numbers are a function of the seeds alone (no wall-clock time, no real-time "
      "run): a rerun on the machine below gives this text again (tests/test_reproduce.py checks it); another "
      "machine or other library versions may differ in the last digit printed.")
    add("")
    add(ENVIRONMENT_PREFIX + "; ".join(f"{k} {v}" for k, v in env.items()) + ".")
    if rep.quick:
        add("")
        add(f"> **Quick run** (`--quick`, {n} seeds): a fast check, not the reference figures. "
          f"The committed copy in `docs/reproduce/` is the full {FULL_SEEDS}-seed run.")
    add("")
    add("## Common set-up and assumptions")
    add("")
    add(f"- Sample period T = {cfg1.period_s * 1e3:g} ms; the plant is integrated exactly over each sample with the "
      "input held (ZOH), Coulomb friction and zero-velocity events in closed form; a time-varying disturbance is "
      f"held at the midpoints of {sc4.settings.substeps_for([sc4.disturbance])} sub-steps per sample.")
    add(f"- Position sensor: x1(k) = y(t_k) + v(k), v ~ N(0, ({sigma_um:g} µm)²), one seeded generator per run, "
      f"no quantisation. Velocity: the filter (39), w = {g.velocity_filter_w:g}.")
    add(f"- Input delay: **{delay0} samples** (u(k) acts at once, the paper's idealisation) unless a row says "
      "otherwise; the daemon's one-sample delay is shown in the sensitivity table.")
    add(f"- ė (the paper does not say how it is formed): **{rate}** — the filter (39) applied to "
      "e = y_d − x1 — unless a row says otherwise; `reference-minus-estimate` = ẏ_d − x2 is the alternative.")
    add(f"- RMTC gains (paper): K_P = {omega_p:g}² = {g.k_p:g} V/m, K_D = 2·{g.k_d / (2 * omega_p):g}·{omega_p:g} = "
      f"{g.k_d:g} V/(m/s), Q(z) = {_q1(g)}, |u| ≤ {g.u_max_v:g} V. MTT from the nominal model (a, b) = "
      f"({sc1.nominal.a:g}, {sc1.nominal.b:g}), D = {sc1.distance_m * 1e3:g} mm, eqs. (9)–(16) as corrected.")
    add(f"- Metrics on the **true** position: settle = the last entry into ±{band_um:g} µm (or "
      f"±{SETTLE_WIDE_M * 1e6:g} µm) of the target that then holds for ≥ {cfg1.settle_hold_s * 1e3:g} ms up to "
      f"the end of the {cfg1.duration_s:g} s run ('never' otherwise); overshoot = the largest excursion past the "
      f"target; RMS tracking = RMS(y − y_d) over 0 ≤ t ≤ t_f; final error = |y − D| at t = {cfg1.duration_s:g} s.")
    add("- `rmtc` is the paper's law (MTT + PD + RPC (21), **no feed-forward**). `rmtc-ff` adds the model "
      "feed-forward u_d(k) = B⁺(x_d(k+1) − A·x_d(k)) from the MTT and a reference-aided observer velocity: "
      "**our extension, not in the paper**, labelled as such everywhere.")
    add("")

    # ---- MTT
    m = rep.mtt
    add("## 1. Minimum-time trajectory (Figs. 3–4) and the printed (13), (14)")
    add("")
    add("Mode: closed form (9)–(16) as corrected (docs/paper-notes.md); Remark 1 by a scalar root find. No "
      "simulation, no noise.")
    add("")
    rows = []
    dist_mm = f"D = {m.damped.distance * 1e3:g} mm"
    for label, tr, paper in ((_mtt_label(m.damped), m.damped, f"t_s = {PAPER_T_S}, t_f = {PAPER_T_F}"),
                             (_mtt_label(m.inertia) + " (pure inertia)", m.inertia, "–"),
                             (_mtt_label(m.friction) + ", Remark 1", m.friction, "–")):
        rows.append([label, f"{tr.t_s:.4f}", f"{tr.t_f:.4f}", f"{tr.v_s * 1e3:.1f}", paper])
    lines += _table([f"plant ({dist_mm})", "t_s [s]", "t_f [s]", "ẏ(t_s) [mm/s]", "paper"], rows)
    add("")
    add(f"![Fig. 3]({FIGURES['mtt_phase']})")
    add("")
    add(f"![Fig. 4]({FIGURES['mtt_time']})")
    add("")
    add("The viscous term makes the profile asymmetric (friction resists the acceleration and helps the "
      "deceleration: the deceleration arc is short, t_f − t_s = "
      f"{(m.damped.t_f - m.damped.t_s) * 1e3:.1f} ms against t_s = {m.damped.t_s * 1e3:.1f} ms) and the move "
      f"slower than for the pure inertia ({m.damped.t_f:.4f} s vs {m.inertia.t_f:.4f} s). t_s and t_f "
      + ("match" if (round(m.damped.t_s, 4), round(m.damped.t_f, 4)) == (PAPER_T_S, PAPER_T_F) else
         "**do not match**") + " the paper's printed values.")
    add("")
    add(f"**The printed equations fail** (paper's plant, {dist_mm}):")
    add("")
    lines += _table(["", "as printed", "corrected (docs/paper-notes.md)"], [
        ["(13) t_f = t_s + (1/a)·ln(1 + (a/b)·ẏ(t_f)): with ẏ(t_f) = 0",
         f"t_f = t_s = {m.printed_13_t_f:.4f} s", f"ẏ(t_s) instead of ẏ(t_f): t_f = {m.damped.t_f:.4f} s"],
        ["(14) y(t_f), the bracket holds y(t_s)", f"{m.printed_14_end_m * 1e3:.2f} mm",
         f"ẏ(t_s) in the bracket: {m.corrected_14_end_m * 1e3:.2f} mm"],
        ["(15) ẏ(t_f)", "(right as printed)", f"{m.corrected_15_end_mps:.1e} m/s"],
    ])
    add("")
    add(f"![(14) printed vs corrected]({FIGURES['errata']})")
    add("")

    # ---- cases
    add("## 2. PTOS vs RMTC, four cases (Figs. 8–10)")
    add("")
    yl, phi, k1 = rep.cases.ptos_continuous
    pp = PtosParams()
    add(f"Mode: single stage, {n} seeds, ė {rate}, input delay {delay0}, σ = {sigma_um:g} µm. PTOS (35)–(36) with "
      "h1 as corrected (docs/paper-notes.md), output u = −sat(h*/Φ) (the normalised law, "
      f"|u| ≤ {pp.u_scale_v:g}), measured position and the filtered velocity (39); a regulator to D (it does not "
      "follow the MTT, so its 'RMS tracking' is only the distance to the MTT). `ptos` = the printed set "
      f"(y_l, Φ, k1) = ({pp.y_l_m * 1e3:g} mm, {pp.phi_m * 1e3:g} mm, {pp.k1_s:g} s), which is not "
      f"self-consistent; `ptos-continuous` = Φ and k1 from y_l = {yl * 1e3:.1f} mm by continuity: "
      f"Φ = {phi * 1e3:.4f} mm, k1 = {k1:.5f} s.")
    add("")
    for c in CASES:
        add(f"### {CASE_LABELS[c][0].upper()}{CASE_LABELS[c][1:]}")
        add("")
        tf = rep.cases.stats[(c, K.RMTC)]["t_f"].mean
        add(f"t_f = {tf:.4f} s.")
        add("")
        lines += _table(_STATS_HEADER, [_stats_row(_KIND_LABELS[k], rep.cases.stats[(c, k)]) for k in SINGLE_KINDS])
        add("")
    add(f"![Fig. 8]({FIGURES['ptos']})")
    add("")
    add(f"![Fig. 9]({FIGURES['rmtc']})")
    add("")
    fr = rep.friction
    sc3 = rep.cases.stats[(3, K.RMTC)].results[0].scenario
    assert isinstance(sc3, SingleStageScenario)
    f3 = f"−{sc3.plant.coulomb_pos_v:g} V"
    add(f"![Fig. 10]({FIGURES['friction']})")
    add("")
    add(f"ψ̂ reconstructing the Coulomb friction (case 3, seed {rep.seeds[0]}). The friction acts on the input as "
      f"ψ = −F(ẏ) = {f3} while the stage moves forward:")
    add("")
    lines += _table(["law", "mean ψ̂ accelerating/cruising [V]", "mean ψ̂ decelerating [V]", "RMS(ψ̂ − ψ) moving [V]"],
                [[_KIND_LABELS[k], f"{fr.cruise_mean_v[k]:+.3f}", f"{fr.decel_mean_v[k]:+.3f}",
                  f"{fr.rms_error_v[k]:.3f}"] for k in (K.RMTC, K.RMTC_FF)])
    add("")
    add("**How this differs from the paper, and why.**")
    add("")
    st = rep.cases.stats
    paper_s = [st[(c, K.RMTC)] for c in CASES]
    ours_s = [st[(c, K.RMTC_FF)] for c in CASES]

    def span(vals: Sequence[float], scale: float, nd: int) -> str:
        lo, hi = min(vals) * scale, max(vals) * scale
        return f"{lo:.{nd}f}" if round(lo, nd) == round(hi, nd) else f"{lo:.{nd}f}–{hi:.{nd}f}"

    r_rms = span([s["rms_tracking_error_m"].mean for s in paper_s], 1e6, 0)
    r_ov = span([s["overshoot_m"].mean for s in paper_s], 1e6, 0)
    r_settle = ("never settles in some case" if any(s["settle_time_s"].count == 0 for s in paper_s) else
                span([s["settle_time_s"].mean / s["t_f"].mean for s in paper_s], 1.0, 2) + "·t_f")
    scale_um = paper_law_error_scale_m(paper_s[0]) * 1e6
    ff_rms = max(s["rms_tracking_error_m"].max for s in ours_s) * 1e6
    ff_worst = [_settle_max(s) for s in ours_s]
    ff_settle = ("does not settle in every run" if any(w is None for w in ff_worst) else
                 "settles by " + f"{max(w / s['t_f'].mean for w, s in zip(ff_worst, ours_s, strict=True) if w):.3f}"
                 + "·t_f on the worst seed")
    add(f"- `rmtc`, the paper's law, tracks the MTT with an error of {r_rms} µm RMS (mean over seeds, cases 1–4) and "
      f"overshoots the target by about as much ({r_ov} µm), settling well after t_f. This is what the law must do: "
      f"it has no feed-forward, so during the move the PD has to produce the whole input u_d = ±{MTT_INPUT_V:g} V "
      f"from the error, e ≈ u_d/K_P = {MTT_INPUT_V:g} V / {g.k_p:g} V/m ≈ {scale_um:.0f} µm "
      f"({g.u_max_v / g.k_p * 1e6:.0f} µm at the {g.u_max_v:g} V saturation; docs/paper-notes.md). The RPC cannot "
      "remove it: the motion itself is not a perturbation of the nominal model. The paper only says that RMTC "
      "'maintains relatively small settling time around the target' (its figures are not recoverable from the "
      f"text); the law as written settles at {r_settle} (mean over seeds) after that overshoot. With "
      f"the feed-forward (`rmtc-ff`, our extension) the tracking error is at most {ff_rms:.1f} µm RMS and the end "
      f"point {ff_settle} (cases 1–4).")
    p1 = st[(1, K.PTOS)]["settle_time_s"]
    p2 = st[(2, K.PTOS)]
    p34 = [st[(c, K.PTOS)]["settle_time_s"].count for c in (3, 4)]
    add(f"- `ptos` with the printed set is clearly slower than the MTT: case 1 settles at "
      f"{_ratio(p1, st[(1, K.PTOS)]['t_f'].mean)}; in case 2 it settles in {p2['settle_time_s'].count}/{n} runs "
      f"within the {cfg1.duration_s:g} s run (it creeps in from below, final error "
      f"{_um(p2['final_error_m'].mean)} µm); with friction (case 3) or the disturbance (case 4) it settles to "
      f"±{band_um:g} µm in {p34[0]}/{n} and {p34[1]}/{n} runs: it has no integral or "
      "compensating action, so friction leaves a static error inside the linear region and the disturbance a "
      "residual oscillation. This "
      "agrees with the paper's message (PTOS depends on the uncertainty). The printed (Φ, k1) do not meet "
      "the continuity conditions of (36); the continuity-derived `ptos-continuous` is shown for comparison.")
    add(f"- ψ̂ of both RMTC laws converges to the friction's {f3} while the stage moves forward (Fig. 10(b)); "
      "the short excursions at t = 0, t_s and t_f are the observer's one-sample delay and the velocity "
      "filter's lag at the acceleration jumps; after t_f the stage dithers around the target, the friction "
      "flips sign with every micro-motion and the Q-filtered ψ̂ follows only its mean. Sign convention "
      "(docs/paper-notes.md): u = μ − ψ̂, so ψ̂ estimates the matched input perturbation (a constant input disturbance p "
      "gives ψ̂ → p), which for friction is −F; the paper's Fig. 10 is not recoverable from the text, so its "
      "sign convention cannot be compared. ψ in the figure is that of the `rmtc` run.")
    add("")
    add("**Sensitivity to the named options** (how ė is formed, and a one-sample input delay like the daemon):")
    add("")
    rows = []
    for key, s in rep.cases.sensitivity.items():
        tf = s["t_f"].mean
        settle, ratio = _settle_cell(s, tf)
        rows.append([f"case {key.case}", key.kind.value, key.error_rate.value, str(key.input_delay_samples),
                     settle, ratio, _um(s["overshoot_m"].mean), _um(s["rms_tracking_error_m"].mean, 2),
                     _um(s["final_error_m"].mean, 2)])
    lines += _table(["case", "law", "ė", "input delay", f"settle ±{_BAND_UM} µm [s]", "settle / t_f", "overshoot [µm]",
                 "RMS tracking [µm]", "final error [µm]"], rows)
    add("")
    sens = rep.cases.sensitivity
    fd = ErrorRateMode.FILTERED_DIFFERENCE
    d1 = sens[SensitivityKey(3, K.RMTC_FF, fd, 1)]
    d1_4 = sens[SensitivityKey(4, K.RMTC_FF, fd, 1)]
    add("The two ė readings differ measurably, as docs/paper-notes.md notes, and in opposite directions for the "
      "two laws: "
      "`reference-minus-estimate` cuts the paper law's overshoot but costs `rmtc-ff` tracking accuracy (its "
      "feed-forward already supplies the reference motion, and ẏ_d − x2 then carries the filter's lag as an "
      "error). A one-sample input delay, which the daemon has (it writes u(k) at the next tick) and the paper's "
      f"simulation does not, degrades every law at the paper's gains: `rmtc-ff` settles to ±{band_um:g} µm in "
      f"{d1['settle_time_s'].count}/{n} runs in case 3 and {d1_4['settle_time_s'].count}/{n} in case 4. The "
      "paper's gains and Q were chosen for no computation delay; the delay-aware observers only keep the "
      "compensation consistent, they do not retune the loop. Section 6 has the delay-aware law and the "
      "drive timings of real drives.")
    add("")

    # ---- dual
    d = rep.dual
    sc = d.no_nmc.results[0].scenario
    sc_nmc = d.nmc.results[0].scenario
    assert isinstance(sc, DualStageScenario) and isinstance(sc_nmc, DualStageScenario)
    cg, fg = sc.coarse_gains, sc.fine_gains
    # the fine PD's closed loop on its nominal model: ÿ2 + a2·ẏ2 = b2·(−K_P2·y2 − K_D2·ẏ2)
    wn = math.sqrt(sc.fine_nominal.b * fg.k_p)
    zeta2 = (sc.fine_nominal.a + sc.fine_nominal.b * fg.k_d) / (2.0 * wn)
    # the coarse loop's dominant pole: the paper's law with the paper's gains at zero delay (section 6's analysis)
    coarse_an = rep.delay.analysis[(0, 0)]
    pole = (f", ≈ {wn / (-math.log(coarse_an.spectral_radius) / sc.settings.period_s):.1f}× the coarse loop's "
            f"dominant pole (max |z| = {coarse_an.spectral_radius:.4f})"
            if coarse_an is not None and coarse_an.stable else "")
    add("## 3. Dual stage, case 3, with and without null-motion control (Fig. 11)")
    add("")
    add(f"Mode: coarse (a1, b1) = ({sc.coarse.a:g}, {sc.coarse.b:g}) with the case-3 friction "
      f"±{sc.coarse.coulomb_pos_v:g} V, coarse law `{d.no_nmc.modes['controller']}` (the paper's), "
      f"K_P = {cg.k_p:g}, K_D = {cg.k_d:g}, Q = {_q1(cg)}; fine "
      f"(a2, b2) = ({sc.fine.a:g}, {sc.fine.b:g}), decoupled model (26)–(27), hard stops at ±R = "
      f"{sc.fine_range_m * 1e3:g} mm, fine PD K_P2 = {fg.k_p:g} V/m, K_D2 = {fg.k_d:g} V/(m/s) "
      f"(ω_n = {wn:.0f} rad/s, ζ = {zeta2:.2f}{pole}; the paper gives no fine gains), "
      "no fine compensator, the clip (28)–(29) on the end-point error; NMC (33)–(34) as corrected "
      "(docs/paper-notes.md: "
      f"n1 = −H1/(H1+H2)·τ_o, n2 = H2/(H1+H2)·τ_o) with τ_o = −{sc_nmc.nmc.k_p:g}·y2 − "
      f"{sc_nmc.nmc.k_d:g}·ẏ2. Both positions are measured with σ = {sc.sensor.noise_std_m * 1e6:g} µm; {n} seeds, "
      f"ė {cg.error_rate.value}, input delay {sc.settings.delay_samples}. 'coarse stage alone' = the single-stage "
      "case 3 with the same coarse law.")
    add("")
    hdr = [*_STATS_HEADER, "fine stroke max [µm]", "fine stroke RMS [µm]", "samples at ±R (worst)"]
    hdr[-4] = "max \\|u\\| coarse / fine [V]"
    lines += _table(hdr, [
        _stats_row("coarse stage alone", d.coarse_alone, dual=True),
        _stats_row("dual, without NMC", d.no_nmc, dual=True),
        _stats_row("dual, with NMC", d.nmc, dual=True),
    ])
    add("")
    add(f"NMC cuts the fine stage's peak stroke (worst seed) by **{d.stroke_cut * 100:.1f}%**.")
    add("")
    add(f"![Fig. 11]({FIGURES['dual']})")
    add("")
    e_alone = d.coarse_alone["rms_tracking_error_m"].mean * 1e6
    e0 = d.no_nmc["rms_tracking_error_m"].mean * 1e6
    e1 = d.nmc["rms_tracking_error_m"].mean * 1e6
    w0, w1 = _settle_max(d.no_nmc), _settle_max(d.nmc)
    tf_d = d.no_nmc["t_f"].mean
    worse = ("" if w0 is None or w1 is None else
             f", and its worst seed settles at {w1 / tf_d:.3f}·t_f against {w0 / tf_d:.3f}·t_f without it")
    add("**How this differs from the paper, and why.** The fine stage removes almost all of the coarse stage's "
      f"{e_alone:.0f} µm RMS tracking error (the paper's law has no feed-forward), so the end point settles near "
      "t_f while the coarse stage alone overshoots and settles much later, as in the paper. The NMC pulls the fine "
      "stage home and cuts its stroke, but, unlike the paper's claim that the end point is 'almost not "
      f"changed', it costs end-point error during the move (RMS tracking {e0:.2f} → {e1:.2f} µm, mean over "
      f"seeds){worse}: dynamic consistency removes the "
      "end-point *acceleration* of (n1, n2), not the reaction of the two feedback loops to the null motion "
      "(the fine PD must hold y2 against n2, an error ≈ n2/K_P2).")
    add("")

    # ---- tracking
    trk = rep.tracking
    setup = trk.setup
    add("## 4. RPC (21) vs the perturbation observer (19) on a smooth reference (Fig. 13-like)")
    add("")
    psi = _psi_text(setup.disturbance)
    add(f"Mode: the experiment's bottom stage H1 = {1.0 / setup.plant.b:.4f} V/(m/s²), "
      f"c1 = {setup.plant.a / setup.plant.b:.2f} V/(m/s), Coulomb friction "
      f"C_f1 = {setup.plant.coulomb_pos_v:g} V (+) / {setup.plant.coulomb_neg_v:g} V (−), as plant and "
      f"(without friction) as nominal model; reference y_d(t) = {setup.reference.amplitude_m * 1e3:g} mm·"
      f"(1 − cos({setup.reference.omega_rad_s:.4g}·t)) "
      f"over {setup.duration_s:g} s (not an MTT); disturbance ψ(t) = {psi} added to the input; the same PD for "
      f"every law, K_P = {setup.gains.k_p:g} V/m, K_D = {setup.gains.k_d:g} V/(m/s), the same Q(z) = "
      f"{_q1(setup.gains)}; |u| ≤ {setup.gains.u_max_v:g} V; σ = {setup.sensor.noise_std_m * 1e6:g} µm, "
      f"ė {setup.gains.error_rate.value}, "
      f"no input delay, {n} seeds; metrics from t = {setup.transient_s:g} s on. Assumptions (not in the paper): the "
      f"reference (Fig. 13(b) is not recoverable from the text), the PD gains and the ±{setup.gains.u_max_v:g} V "
      "input range. This loop "
      "is closed in `rmtc_hil/app/report.py` (`track_reference`) from the core's controllers and exact plant, "
      "because the simulator's reference is the MTT.")
    add("")
    rows = []
    for k in TRACKING_KINDS:
        r = trk.runs[k]
        rows.append([_TRACK_LABELS[k], f"{_um(r.rms_m.mean)} [{_um(r.rms_m.min)}, {_um(r.rms_m.max)}]",
                     f"{_um(r.max_abs_m.mean)}", f"{r.max_abs_u_v.max:.2f}"])
    lines += _table(["law", "RMS tracking error [µm] mean [min, max]", "max \\|e\\| [µm] (mean)", "max \\|u\\| [V]"],
                    rows)
    rpc = trk.runs[K.RMTC].rms_m.mean
    po = trk.runs[K.PD_PO].rms_m.mean
    add("")
    add(f"![Fig. 13-like]({FIGURES['tracking']})")
    add("")
    pd_max = trk.runs[K.PD].max_abs_m.mean
    add(f"(`pd` is left out of the figure: its ±{_um(pd_max, 0)} µm would hide the others; it is in the table.)")
    add("")
    gain = (1.0 - rpc / po) * 100 if rpc is not None and po else float("nan")
    add(f"**How this differs from the paper, and why.** The RPC tracks better than the PO, as in the paper, but "
      f"by only {gain:.1f}% in RMS here. With (21) as corrected, ψ̂ = ψ̂_B + ψ̂_F(k) − ψ̂_F(k−1): the "
      "feed-forward observer enters only through its sample-to-sample difference, a high-pass of "
      "B⁺(x_d(k) − A·x_d(k−1)) − u(k−1), which is small on a smooth reference. What is left for both laws is "
      "the PD's error from the reference dynamics (≈ u_d/K_P; the motion is not a perturbation of the nominal "
      f"model) and the part of ψ(t) at {setup.disturbance.sine_omega_rad_s:g} rad/s that Q's lag lets through. "
      "The paper's larger gap may come from "
      "a different reference, gains or sample rate, none of which is given. Feeding the model input forward "
      "(`rmtc-ff`, our extension) removes the reference part, leaving the disturbance residual.")
    add("")

    # ---- checks
    add("## 5. Checks against the targets of issue 2")
    add("")
    add("Each target is judged on the stated basis ('every seed' = the worst seed must meet it); 'met' is computed "
      "by this run, not written by hand.")
    add("")
    lines += _table(["target", f"measured ({n} seeds)", "judged on", "met"],
                [[c.claim, c.measured, c.basis, "yes" if c.ok else "**NO**"] for c in rep.checks])
    add("")
    lines += render_delay(rep.delay)
    return "\n".join(lines) + "\n"


def results_json(rep: Report) -> dict[str, Any]:
    """Every table's numbers, machine-readable (``results.json`` beside the report)."""
    def ss(s: SeedStats) -> dict[str, Any]:
        return {"stats": s.as_dict(), "modes": dict(s.modes), "seeds": list(s.seeds)}

    m = rep.mtt
    return {
        "seeds": list(rep.seeds),
        "quick": rep.quick,
        "mtt": {
            "damped": m.damped.to_dict(), "inertia": m.inertia.to_dict(), "remark1_fc_0.1": m.friction.to_dict(),
            "printed_13_t_f": m.printed_13_t_f, "printed_14_end_m": m.printed_14_end_m,
            "corrected_14_end_m": m.corrected_14_end_m, "corrected_15_end_mps": m.corrected_15_end_mps,
        },
        "cases": {f"case{c}/{k.value}": ss(rep.cases.stats[(c, k)]) for c in CASES for k in SINGLE_KINDS},
        "sensitivity": {
            f"case{key.case}/{key.kind.value}/{key.error_rate.value}/delay{key.input_delay_samples}": ss(s)
            for key, s in rep.cases.sensitivity.items()
        },
        "friction_psi_hat": {k.value: {"cruise_mean_v": rep.friction.cruise_mean_v[k],
                                       "decel_mean_v": rep.friction.decel_mean_v[k],
                                       "rms_error_v": rep.friction.rms_error_v[k]} for k in (K.RMTC, K.RMTC_FF)},
        "dual": {"no_nmc": ss(rep.dual.no_nmc), "nmc": ss(rep.dual.nmc), "coarse_alone": ss(rep.dual.coarse_alone),
                 "stroke_cut": rep.dual.stroke_cut},
        "rpc_vs_po": {k.value: {"rms_m": dataclasses.asdict(r.rms_m), "max_abs_m": dataclasses.asdict(r.max_abs_m),
                                "max_abs_u_v": dataclasses.asdict(r.max_abs_u_v)}
                      for k, r in rep.tracking.runs.items()},
        "checks": [dataclasses.asdict(c) for c in rep.checks],
        "drive_delay": delay_results(rep.delay),
        "environment": environment(),  #: where this run was made (the one part that is not a function of the seeds)
    }

"""Tuning: gains for an identified plant, chosen by margins and checked by a Monte-Carlo sweep (pure).

What ``rmtc-hil tune`` computes (:mod:`rmtc_hil.app.tune` does the I/O and runs the chunks):

1. **Candidates** (:func:`candidates`): the design rule's own grid (:mod:`rmtc_hil.core.design`:
   ω = (0.3/T)·0.92^j, the first- and second-order Q, the D-term noise budget), highest bandwidth
   first. Each is analysed on the delay-augmented nominal loop (discrete closed-loop poles, gain,
   phase and delay margins, :mod:`rmtc_hil.core.analysis`); those that meet the rule's margins
   (PM ≥ 20°, GM ≥ 4 dB) are kept, the first ``count`` of them: the rule's choice is the first.
   For the dual stage each coarse candidate gets the highest fine bandwidth (of the top six) whose
   whole dual loop, NMC included, meets the margins, as :func:`~rmtc_hil.core.design.design_dual`
   does. Each kept candidate is also analysed on the four (a, b) corners of the uncertainty box
   (the law's nominal model against the perturbed plant): the worst spectral radius is reported.
2. **Sweep** (:func:`sweep_chunks`): plant perturbations (nominal, the 8 corners of
   a·(1 ± δ_ab), b·(1 ± δ_ab), friction·(1 ± δ_f), and ``random`` uniform draws in the box, per
   stage) × noise seeds. One :class:`Chunk` is one candidate on one perturbed plant with all its
   seeds: a whole scenario, as data, that :func:`evaluate_chunk` runs on the seed-vectorised engine
   (:func:`rmtc_hil.core.sim.run_batch`). The seeds and the random perturbations are derived from
   one seed only (``numpy.random.SeedSequence``), and every candidate sees the same seeds and
   plants, so the result does not depend on where or in which order the chunks run.
3. **Choice** (:func:`choose`): per candidate the worst settle time over the sweep, how many runs
   settle late (after 1.05·t_f) or never, on the identified plant and on the plants whose plan the
   input can follow (:func:`plan_demand_v`: a plant that needs more than u_max for the plan is
   slower than the plan whatever the gains; its runs are reported apart). The best has the fewest
   late runs on the identified plant, then in the box, then the fewest that never settle, then the
   shortest worst settle; the choice is the highest-bandwidth candidate as good as the best, within
   ``tolerance``·t_f in the worst settle. For the dual stage the rule's choice is also swept with a
   fine perturbation observer and with NMC off (which settles best depends on the friction).

Everything here is deterministic and free of I/O and processes.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rmtc_hil.core.analysis import LoopAnalysis, _linearise, analyse
from rmtc_hil.core.controllers import ControllerGains, ControllerKind, NominalModel, TrackingController
from rmtc_hil.core.design import (
    FINE_TRIES,
    NOISE_FRACTION,
    StageDesign,
    _acceptable,
    _coarse_candidates,
    _grid,
    _stage,
)
from rmtc_hil.core.dual import DualStageController, FineCompensation, FineStageGains, NmcGains
from rmtc_hil.core.params import check, finite
from rmtc_hil.core.plant import Nominal, StageParams
from rmtc_hil.core.sim import (
    DualStageScenario,
    Scenario,
    Sensor,
    SimSettings,
    SingleStageScenario,
    run_batch,
)
from rmtc_hil.core.timing import DriveTiming
from rmtc_hil.core.trajectory import MinimumTimeTrajectory, plan

#: the |u| the minimum-time plan uses (the simulator's normalised plan; the daemon's u_plan_v)
PLAN_U_V = 1.0
#: a run that settles later than this many t_f is late (the project's settle target)
LATE_RATIO = 1.05
#: NMC of the paper, (k_P, k_D) = (2000 V/m, 40 V·s/m) on H1 + H2 = 1/5 + 1/50: ω ≈ 95 rad/s, ζ ≈ 0.96
PAPER_NMC = NmcGains(enabled=True)
PAPER_NMC_INERTIA = 1.0 / 5.0 + 1.0 / 50.0


class CandidateSource(enum.Enum):
    """Where a candidate's gains come from."""

    RULE = "rule"  #: the design rule's grid (the first acceptable one is the rule's own choice)
    GIVEN = "given"  #: a set given for comparison (e.g. the paper's): swept, never chosen


@dataclass(frozen=True)
class Uncertainty:
    """The plant uncertainty to be robust to: a and b by ±``ab_fraction``, friction ±``friction_fraction``."""

    ab_fraction: float = 0.2
    friction_fraction: float = 0.5

    def __post_init__(self) -> None:
        check(finite(self.ab_fraction) and 0.0 <= self.ab_fraction <= 0.8, "ab_fraction",
              f"must be in [0, 0.8], got {self.ab_fraction!r}")
        check(finite(self.friction_fraction) and 0.0 <= self.friction_fraction <= 1.0, "friction_fraction",
              f"must be in [0, 1], got {self.friction_fraction!r}")


@dataclass(frozen=True)
class SweepSize:
    """How large the Monte-Carlo sweep is."""

    candidates: int = 3  #: rule candidates swept (those meeting the margins, highest bandwidth first)
    random_perturbations: int = 4  #: random plants besides the nominal one and the 8 corners
    seeds: int = 8  #: noise seeds per plant
    corners: bool = True  #: include the 8 corners of the uncertainty box

    def __post_init__(self) -> None:
        for name, lo, hi in (("candidates", 1, 64), ("random_perturbations", 0, 10_000), ("seeds", 1, 10_000)):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi, name,
                  f"must be an integer in [{lo}, {hi}], got {v!r}")


@dataclass(frozen=True)
class TuneProblem:
    """An identified plant (one or two stages) and what the tuned loop must live with."""

    coarse: StageParams  #: the identified coarse (or single) stage, friction included
    fine: StageParams | None = None  #: the identified fine stage (None: single stage)
    period_s: float = 1e-3
    timing: DriveTiming = field(default_factory=DriveTiming)  #: the drives' timing (ideal by default)
    noise_std_m: float = 1e-6  #: encoder noise σ (both encoders)
    distance_m: float = 0.1  #: the representative move
    fine_range_m: float = 0.5e-3  #: R: the fine stage's travel ±R
    kind: ControllerKind = ControllerKind.RMTC_FF
    u_max_v: float = 1.3  #: the laws' saturation (both stages)
    settle_band_m: float = 10e-6
    uncertainty: Uncertainty = Uncertainty()
    nmc: bool = True  #: dual stage: null-motion control on

    def __post_init__(self) -> None:
        check(finite(self.period_s) and 1e-5 <= self.period_s <= 0.1, "period_s",
              f"must be in [1e-5, 0.1] s, got {self.period_s!r}")
        check(finite(self.noise_std_m) and 0.0 <= self.noise_std_m <= 1e-3, "noise_std_m",
              f"must be in [0, 1e-3] m, got {self.noise_std_m!r}")
        check(finite(self.distance_m) and 1e-6 <= abs(self.distance_m) <= 10.0, "distance_m",
              f"must be a move of 1 µm to 10 m, got {self.distance_m!r}")
        check(finite(self.fine_range_m) and self.fine_range_m > 0.0, "fine_range_m",
              f"must be > 0, got {self.fine_range_m!r}")
        check(finite(self.u_max_v) and self.u_max_v > PLAN_U_V, "u_max_v",
              f"must be above the plan's {PLAN_U_V} V (the feedback's margin), got {self.u_max_v!r}")
        check(finite(self.settle_band_m) and self.settle_band_m > 0.0, "settle_band_m",
              f"must be > 0, got {self.settle_band_m!r}")
        check(not self.kind.is_ptos, "kind", f"must be a tracking law, got {self.kind.value}")
        worst = self.plan_coulomb_v * (1.0 + self.uncertainty.friction_fraction)
        check(worst < self.u_max_v, "coarse",
              f"friction {self.plan_coulomb_v:g} V (+{self.uncertainty.friction_fraction:.0%}: {worst:.3g} V) "
              f"leaves no margin below u_max {self.u_max_v:g} V")
        check(self.plan_coulomb_v < 0.8 * PLAN_U_V, "coarse",
              f"friction {self.plan_coulomb_v:g} V is too close to the plan's |u| = {PLAN_U_V:g} V")

    @property
    def dual(self) -> bool:
        return self.fine is not None

    @property
    def plan_coulomb_v(self) -> float:
        """The friction the minimum-time plan allows for (Remark 1): the larger identified level."""
        return max(self.coarse.coulomb_pos_v, self.coarse.coulomb_neg_v)

    @property
    def trajectory_coulomb(self) -> float:
        return self.plan_coulomb_v / PLAN_U_V

    def trajectory(self) -> MinimumTimeTrajectory:
        return plan(self.coarse.a, self.coarse.b, self.distance_m, 0.0, self.trajectory_coulomb)

    @property
    def duration_s(self) -> float:
        """Simulated time of one move: 1.5·t_f + 0.2 s (room to see a late settle and the hold)."""
        t = 1.5 * self.trajectory().t_f + 0.2
        return math.ceil(t / self.period_s) * self.period_s

    def nmc_gains(self) -> NmcGains:
        """The paper's NMC with its (ω, ζ) kept on these inertias: gains × (H1 + H2)/(1/5 + 1/50)."""
        if self.fine is None:
            return NmcGains()
        scale = (self.coarse.h + self.fine.h) / PAPER_NMC_INERTIA
        return NmcGains(enabled=self.nmc, k_p=PAPER_NMC.k_p * scale, k_d=PAPER_NMC.k_d * scale)


# --------------------------------------------------------------------------- candidates


@dataclass(frozen=True)
class Candidate:
    """One gain set with the analysis of its loop."""

    index: int
    label: str
    source: CandidateSource
    coarse: StageDesign | None  #: the rule's stage design (None for a given set)
    coarse_gains: ControllerGains
    analysis: LoopAnalysis
    fine: StageDesign | None = None
    fine_gains: FineStageGains | None = None
    nmc: NmcGains = field(default_factory=NmcGains)
    margins_ok: bool = True  #: meets the rule's PM/GM thresholds
    corner_radius: float | None = None  #: worst |z|max over the (a, b) corners of the uncertainty

    @property
    def omega_rad_s(self) -> float | None:
        return None if self.coarse is None else self.coarse.omega_rad_s

    @property
    def fine_omega_rad_s(self) -> float | None:
        return None if self.fine is None else self.fine.omega_rad_s

    @property
    def robust(self) -> bool:
        return self.corner_radius is not None and self.corner_radius < 1.0 - 1e-9


def _single_law(kind: ControllerKind, nominal: Nominal, period_s: float, gains: ControllerGains,
                timing: DriveTiming) -> TrackingController:
    return TrackingController(kind, NominalModel.of(nominal.a, nominal.b, period_s), gains, timing=timing)


def _dual_law(p: TuneProblem, cg: ControllerGains, fg: FineStageGains, nmc: NmcGains) -> DualStageController:
    assert p.fine is not None
    return DualStageController.build(
        coarse_kind=p.kind, coarse_model=NominalModel.of(p.coarse.a, p.coarse.b, p.period_s),
        fine_model=NominalModel.of(p.fine.a, p.fine.b, p.period_s), range_m=p.fine_range_m,
        coarse_gains=cg, fine_gains=fg, nmc=nmc, timing=p.timing)


def _analyse(p: TuneProblem, cg: ControllerGains, fg: FineStageGains | None, nmc: NmcGains,
             stages: Sequence[StageParams] | None = None) -> LoopAnalysis:
    """The law (designed on the identified nominal model) on ``stages`` (default: that model)."""
    if p.fine is None:
        plants = list(stages) if stages is not None else [StageParams(p.coarse.a, p.coarse.b)]
        nom = Nominal(p.coarse.a, p.coarse.b)
        return analyse(lambda: _single_law(p.kind, nom, p.period_s, cg, p.timing), plants, p.timing)
    assert fg is not None
    plants = list(stages) if stages is not None else [StageParams(p.coarse.a, p.coarse.b),
                                                       StageParams(p.fine.a, p.fine.b)]
    return analyse(lambda: _dual_law(p, cg, fg, nmc), plants, p.timing)


def _corners(p: TuneProblem) -> list[list[StageParams]]:
    d = p.uncertainty.ab_fraction
    out = []
    for sa in (1.0 - d, 1.0 + d):
        for sb in (1.0 - d, 1.0 + d):
            st = [StageParams(p.coarse.a * sa, p.coarse.b * sb)]
            if p.fine is not None:
                st.append(StageParams(p.fine.a * sa, p.fine.b * sb))
            out.append(st)
    return out


def _corner_radius(p: TuneProblem, cg: ControllerGains, fg: FineStageGains | None, nmc: NmcGains) -> float:
    return max(_analyse(p, cg, fg, nmc, stages).spectral_radius for stages in _corners(p))


def fine_base(p: TuneProblem) -> FineStageGains:
    """The fine law's settings the rule does not choose: u_max, and no observer of its own (the
    paper's fine PD). Measured on H, c, friction ×4 of the paper's dual stage (0.4 V of friction on
    both stages, one period): a fine perturbation observer turns the fine stage's stiction into a
    hunting limit cycle (1.16–1.35 t_f over 8 seeds); the plain PD settles at 0.998 t_f on every seed,
    the coarse stage's RPC removing the end point's offset."""
    return FineStageGains(u_max_v=p.u_max_v, compensation=FineCompensation.NONE)


def candidates(p: TuneProblem, count: int = 4, *, rejected_shown: int = 3) -> list[Candidate]:
    """The rule's candidates in its order (highest bandwidth first): up to ``rejected_shown`` above the
    first acceptable one that fail the margins (for the table: ``margins_ok`` False), then up to
    ``count`` that meet them, each with its corner radius. Empty of acceptable ones: ValueError."""
    g0 = ControllerGains(u_max_v=p.u_max_v)
    out: list[Candidate] = []
    rejected: list[Candidate] = []
    kept = 0
    nmc = p.nmc_gains()
    fine_cands: list[tuple[StageDesign, FineStageGains]] = []
    if p.fine is not None:
        f0 = fine_base(p)
        for om in _grid(p.period_s):
            st = _stage(om, p.fine.a, p.fine.b, p.period_s, f0.velocity_filter_w, p.noise_std_m)
            if st.noise_u_v <= NOISE_FRACTION * f0.u_max_v:
                fine_cands.append((st, dataclasses.replace(f0, k_p=st.k_p, k_d=st.k_d, q_gain=st.q_gain,
                                                           q_pole=st.q_pole)))
            if len(fine_cands) >= FINE_TRIES:
                break
        if not fine_cands:
            raise ValueError("fine: no fine-stage bandwidth meets the encoder-noise budget")
    for cst, cg in _coarse_candidates(p.kind, p.coarse.a, p.coarse.b, p.period_s, p.timing, p.noise_std_m, g0):
        label = f"ω {cst.omega_rad_s:.0f}, Q{cg.q_order}"
        cand: Candidate | None = None
        if p.fine is None:
            an = _analyse(p, cg, None, nmc)
            ok = _acceptable(an)
            cand = Candidate(0, label, CandidateSource.RULE, cst, cg, an, margins_ok=ok)
        else:
            first_an: LoopAnalysis | None = None
            for fst, fg in fine_cands:
                an = _analyse(p, cg, fg, nmc)
                first_an = first_an or an
                if _acceptable(an):
                    cand = Candidate(0, f"{label}; fine ω {fst.omega_rad_s:.0f}", CandidateSource.RULE, cst, cg, an,
                                     fst, fg, nmc, margins_ok=True)
                    break
            if cand is None:
                fst, fg = fine_cands[0]
                assert first_an is not None
                cand = Candidate(0, f"{label}; fine ω {fst.omega_rad_s:.0f}", CandidateSource.RULE, cst, cg,
                                 first_an, fst, fg, nmc, margins_ok=False)
        assert cand is not None
        if not cand.margins_ok:
            if kept == 0:
                rejected.append(cand)
            continue
        cand = dataclasses.replace(cand, corner_radius=_corner_radius(p, cand.coarse_gains, cand.fine_gains, nmc))
        out.append(cand)
        kept += 1
        if kept >= count:
            break
    if out and p.fine is not None:
        out[1:1] = _dual_variants(p, out[0])
    if not out:
        raise ValueError(f"no bandwidth of the rule's grid meets the margins (PM ≥ 20°, GM ≥ 4 dB) for a = "
                         f"{p.coarse.a:g}, b = {p.coarse.b:g}, {p.timing.describe(p.period_s)}")
    shown = rejected[-rejected_shown:] if rejected_shown > 0 else []
    return [dataclasses.replace(c, index=i) for i, c in enumerate([*shown, *out])]


def _dual_variants(p: TuneProblem, top: Candidate) -> list[Candidate]:
    """The rule's dual-stage choice with a fine perturbation observer, and with NMC off: which one
    settles best depends on the stages' friction (a fine observer turns 0.4 V of fine stiction into
    hunting; on ×3 H, ×0.4 c, 0.2 V it removes a late seed), so the sweep decides. Those that meet the
    margins, at the same bandwidth (after the rule's own, which wins a tie)."""
    assert top.fine_gains is not None
    out = []
    for label, fg, nmc in ((f"{top.label}; fine PO", dataclasses.replace(top.fine_gains,
                                                                         compensation=FineCompensation.PO), top.nmc),
                           (f"{top.label}; NMC off", top.fine_gains, dataclasses.replace(top.nmc, enabled=False))):
        if fg == top.fine_gains and nmc == top.nmc:
            continue
        an = _analyse(p, top.coarse_gains, fg, nmc)
        if _acceptable(an):
            out.append(dataclasses.replace(top, label=label, fine_gains=fg, nmc=nmc, analysis=an,
                                           corner_radius=_corner_radius(p, top.coarse_gains, fg, nmc)))
    return out


def given_candidate(p: TuneProblem, index: int, label: str, gains: ControllerGains,
                    fine_gains: FineStageGains | None = None, nmc: NmcGains | None = None) -> Candidate:
    """A given gain set (e.g. the paper's) as a candidate for comparison: analysed and swept like the
    rule's, never chosen."""
    if p.fine is not None and fine_gains is None:
        fine_gains = FineStageGains()
    n = nmc if nmc is not None else (PAPER_NMC if p.dual else NmcGains())
    an = _analyse(p, gains, fine_gains, n)
    radius = _corner_radius(p, gains, fine_gains, n) if an.stable else None
    return Candidate(index, label, CandidateSource.GIVEN, None, gains, an, None, fine_gains if p.dual else None, n,
                     margins_ok=_acceptable(an), corner_radius=radius)


# --------------------------------------------------------------------------- the sweep as data


@dataclass(frozen=True)
class Perturbation:
    """Scale factors (a, b, friction) of the identified plant, per stage."""

    index: int
    label: str
    coarse: tuple[float, float, float]
    fine: tuple[float, float, float] | None = None


def _scaled(st: StageParams, s: tuple[float, float, float]) -> StageParams:
    return StageParams(st.a * s[0], st.b * s[1], st.coulomb_pos_v * s[2], st.coulomb_neg_v * s[2])


def perturbations(p: TuneProblem, size: SweepSize, seed: int) -> list[Perturbation]:
    """The nominal plant, the 8 corners of the box (both stages alike), then ``size.random_perturbations``
    uniform draws in the box (each stage and parameter independent), drawn from ``seed``."""
    d, f = p.uncertainty.ab_fraction, p.uncertainty.friction_fraction
    out = [Perturbation(0, "nominal", (1.0, 1.0, 1.0), (1.0, 1.0, 1.0) if p.dual else None)]
    if size.corners:
        for sa in (-1, 1):
            for sb in (-1, 1):
                for sf in (-1, 1):
                    s = (1.0 + sa * d, 1.0 + sb * d, 1.0 + sf * f)
                    label = f"a{'+-'[sa < 0]} b{'+-'[sb < 0]} C{'+-'[sf < 0]}"
                    out.append(Perturbation(len(out), label, s, s if p.dual else None))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7E5E]))
    for i in range(size.random_perturbations):
        u = rng.uniform(-1.0, 1.0, 6)
        c = (1.0 + d * u[0], 1.0 + d * u[1], 1.0 + f * u[2])
        fn = (1.0 + d * u[3], 1.0 + d * u[4], 1.0 + f * u[5]) if p.dual else None
        out.append(Perturbation(len(out), f"random {i + 1}", c, fn))
    return out


def plan_demand_v(p: TuneProblem, pert: Perturbation) -> float:
    """The largest |u| the coarse stage of the perturbed plant needs to follow the plan exactly:
    max over the move of |(ÿ_d + a'·ẏ_d)/b' + C'·sgn(ẏ_d)|. Above u_max no law can track it (the
    perturbed plant is slower than the plan), so its settle time says nothing about the gains."""
    st = _scaled(p.coarse, pert.coarse)
    tr = p.trajectory()
    t = np.linspace(0.0, tr.t_f, 2001)
    _, v, acc = tr.sample(t)
    fric = np.where(v > 0.0, st.coulomb_pos_v, np.where(v < 0.0, -st.coulomb_neg_v, 0.0))
    return float(np.max(np.abs((acc + st.a * v) / st.b + fric)))


def noise_seeds(seed: int, perturbation: int, n: int) -> tuple[int, ...]:
    """The noise seeds of one plant: the same for every candidate (a paired comparison)."""
    return tuple(int(x) for x in np.random.SeedSequence([seed, perturbation]).generate_state(n))


def scenario(p: TuneProblem, cand: Candidate, pert: Perturbation | None = None) -> Scenario:
    """The representative move of ``cand`` on the plant ``pert`` (None: the identified plant)."""
    settings = SimSettings(period_s=p.period_s, duration_s=p.duration_s, settle_band_m=p.settle_band_m,
                           timing=p.timing)
    sensor = Sensor(p.noise_std_m)
    coarse = p.coarse if pert is None else _scaled(p.coarse, pert.coarse)
    if p.fine is None:
        return SingleStageScenario(plant=coarse, nominal=Nominal(p.coarse.a, p.coarse.b), distance_m=p.distance_m,
                                   controller=p.kind, gains=cand.coarse_gains,
                                   trajectory_coulomb=p.trajectory_coulomb, sensor=sensor, settings=settings)
    assert cand.fine_gains is not None
    fine = p.fine if pert is None or pert.fine is None else _scaled(p.fine, pert.fine)
    return DualStageScenario(coarse=coarse, fine=fine, coarse_nominal=Nominal(p.coarse.a, p.coarse.b),
                             fine_nominal=Nominal(p.fine.a, p.fine.b), fine_range_m=p.fine_range_m,
                             distance_m=p.distance_m, coarse_controller=p.kind, coarse_gains=cand.coarse_gains,
                             fine_gains=cand.fine_gains, nmc=cand.nmc, trajectory_coulomb=p.trajectory_coulomb,
                             sensor=sensor, settings=settings)


@dataclass(frozen=True)
class Chunk:
    """One unit of the sweep: a candidate's move on one perturbed plant, every noise seed at once."""

    candidate: int
    perturbation: int
    scenario: Scenario
    seeds: tuple[int, ...]
    feasible: bool = True  #: the perturbed plant can follow the plan within u_max (:func:`plan_demand_v`)


def sweep_chunks(p: TuneProblem, cands: Sequence[Candidate], size: SweepSize, seed: int) -> list[Chunk]:
    """Every (swept candidate, perturbation) pair, candidate-major; only candidates that meet the
    margins (or are given for comparison) are swept."""
    perts = perturbations(p, size, seed)
    out = []
    feasible = {pt.index: plan_demand_v(p, pt) <= p.u_max_v for pt in perts}
    for c in cands:
        if not (c.margins_ok or c.source is CandidateSource.GIVEN):
            continue
        for pt in perts:
            out.append(Chunk(c.index, pt.index, scenario(p, c, pt), noise_seeds(seed, pt.index, size.seeds),
                             feasible[pt.index]))
    return out


@dataclass(frozen=True)
class ChunkResult:
    """What one chunk measured, per seed."""

    candidate: int
    perturbation: int
    seeds: tuple[int, ...]
    t_f: float
    settle_time_s: tuple[float | None, ...]
    final_error_m: tuple[float, ...]
    max_abs_u_v: tuple[float, ...]  #: the largest |u| of any stage
    fine_stroke_max_m: tuple[float, ...] | None = None
    fine_limit_hits: tuple[int, ...] | None = None
    feasible: bool = True


def evaluate_chunk(chunk: Chunk) -> ChunkResult:
    """Run one chunk on the vectorised engine (pure, deterministic: picklable in and out)."""
    res = run_batch(chunk.scenario, chunk.seeds)
    ms = [r.metrics for r in res]
    stroke = hits = None
    if ms[0].fine_stroke_max_m is not None:
        stroke = tuple(float(m.fine_stroke_max_m or 0.0) for m in ms)
        hits = tuple(int(m.fine_limit_hits or 0) for m in ms)
    return ChunkResult(chunk.candidate, chunk.perturbation, chunk.seeds, float(ms[0].t_f),
                       tuple(m.settle_time_s for m in ms), tuple(float(m.final_error_m) for m in ms),
                       tuple(float(max(m.max_abs_u_v)) for m in ms), stroke, hits, chunk.feasible)


# --------------------------------------------------------------------------- the choice


@dataclass(frozen=True)
class SettleSummary:
    """Settle times over a set of runs."""

    runs: int
    unsettled: int
    worst_settle_s: float | None  #: over the runs that settled
    worst_perturbation: int | None  #: the first never-settled run's plant, else the worst settle's
    late: int = 0  #: runs that settle after LATE_RATIO·t_f or never


def _summary(rs: Sequence[ChunkResult]) -> SettleSummary:
    worst: float | None = None
    where: int | None = None
    unsettled = late = 0
    first_unsettled: int | None = None
    for r in rs:
        for s in r.settle_time_s:
            if s is None:
                unsettled += 1
                if first_unsettled is None:
                    first_unsettled = r.perturbation
            elif worst is None or s > worst:
                worst, where = s, r.perturbation
            if s is None or s > LATE_RATIO * r.t_f:
                late += 1
    return SettleSummary(sum(len(r.seeds) for r in rs), unsettled, worst,
                         first_unsettled if unsettled else where, late)


@dataclass(frozen=True)
class CandidateScore:
    """A candidate's sweep, summarised: on the plants that can follow the plan (``feasible``, what
    the choice is made on), on every plant (``all``), and on the identified plant (``nominal``)."""

    candidate: int
    feasible: SettleSummary
    all: SettleSummary
    nominal: SettleSummary
    worst_final_error_m: float  #: over the feasible plants
    max_abs_u_v: float
    fine_stroke_max_m: float | None
    fine_limit_hits: int | None
    t_f: float

    @property
    def worst_ratio(self) -> float | None:
        """The choice's measure: worst settle on the feasible plants / t_f."""
        w = self.feasible.worst_settle_s
        return None if w is None else w / self.t_f

    @property
    def key(self) -> tuple[int, int, int, float]:
        """What the choice minimises: late runs on the identified plant (what the rig is), late runs
        on the plants that can follow the plan, runs that never settle there, their worst settle."""
        f = self.feasible
        return (self.nominal.late, f.late, f.unsettled, math.inf if f.worst_settle_s is None else f.worst_settle_s)


def score(cand: int, results: Sequence[ChunkResult]) -> CandidateScore:
    rs = sorted((r for r in results if r.candidate == cand), key=lambda r: r.perturbation)
    if not rs:
        raise ValueError(f"candidate {cand}: no sweep results")
    feas = [r for r in rs if r.feasible]
    strokes = [x for r in feas if r.fine_stroke_max_m is not None for x in r.fine_stroke_max_m]
    hits = [x for r in feas if r.fine_limit_hits is not None for x in r.fine_limit_hits]
    return CandidateScore(
        cand, _summary(feas), _summary(rs), _summary([r for r in rs if r.perturbation == 0]),
        max((x for r in feas for x in r.final_error_m), default=0.0),
        max(x for r in rs for x in r.max_abs_u_v), max(strokes) if strokes else None,
        sum(hits) if hits else None, rs[0].t_f)


@dataclass(frozen=True)
class Choice:
    chosen: int  #: index of the chosen candidate
    scores: dict[int, CandidateScore]
    tolerance: float


def choose(cands: Sequence[Candidate], results: Sequence[ChunkResult], tolerance: float = 0.005) -> Choice:
    """The highest-bandwidth rule candidate whose sweep is as good as the best one's
    (:attr:`CandidateScore.key`): as few late runs on the identified plant and on the plants that can
    follow the plan, as few that never settle, and a worst settle within ``tolerance``·t_f of the
    best one's."""
    swept = sorted({r.candidate for r in results})
    scores = {c: score(c, results) for c in swept}
    rule = [c for c in cands if c.source is CandidateSource.RULE and c.index in scores]
    if not rule:
        raise ValueError("no rule candidate was swept")
    best = min((scores[c.index] for c in rule), key=lambda s: s.key)
    for c in rule:  # in the rule's order: highest bandwidth first
        s = scores[c.index]
        f, bf = s.feasible, best.feasible
        if s.key[:3] == best.key[:3] and (
                bf.worst_settle_s is None or
                (f.worst_settle_s is not None and f.worst_settle_s <= bf.worst_settle_s + tolerance * s.t_f)):
            return Choice(c.index, scores, tolerance)
    raise AssertionError("the best candidate always qualifies")  # pragma: no cover


# --------------------------------------------------------------------------- the margin plot


def loop_response(p: TuneProblem, cand: Candidate, stage: int = 0, n: int = 600
                  ) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """(ω [rad/s], L(e^{jωT})) of the loop broken at ``stage``'s drive input, the other closed
    (the frequency response the margins are read from)."""
    if p.fine is None:
        nom = Nominal(p.coarse.a, p.coarse.b)
        stages = [StageParams(p.coarse.a, p.coarse.b)]

        def make() -> TrackingController | DualStageController:
            return _single_law(p.kind, nom, p.period_s, cand.coarse_gains, p.timing)
    else:
        stages = [StageParams(p.coarse.a, p.coarse.b), StageParams(p.fine.a, p.fine.b)]
        fg = cand.fine_gains
        assert fg is not None

        def make() -> TrackingController | DualStageController:
            return _dual_law(p, cand.coarse_gains, fg, cand.nmc)

    a, b, c = _linearise(make, stages, p.timing)
    others = [i for i in range(b.shape[1]) if i != stage]
    a_j = a + b[:, others] @ c[others, :] if others else a
    w = np.geomspace(1.0, math.pi / p.period_s * 0.999, n)
    z = np.exp(1j * w * p.period_s)
    eye = np.eye(a_j.shape[0])
    g = np.array([c[stage] @ np.linalg.solve(zi * eye - a_j, b[:, stage]) for zi in z])
    return w, -g


# --------------------------------------------------------------------------- the drive timing


def timing_with(base: DriveTiming, period_s: float, *, delay_s: float | None = None,
                lag_s: float | None = None, total_delay_s: float | None = None) -> DriveTiming:
    """``base`` with its input delay (d + f)·T set to ``delay_s`` and its torque lag to ``lag_s``
    (None: keep base's). ``total_delay_s``: a delay as identification reports it, input delay + lag
    (its first-order equivalent), split keeping the lag (an explicit ``delay_s`` wins)."""
    lag = base.torque_lag_s if lag_s is None else lag_s
    if delay_s is None and total_delay_s is not None:
        if total_delay_s < lag:
            lag = total_delay_s
        delay_s = max(total_delay_s - lag, 0.0)
    delay = base.input_delay_s(period_s) if delay_s is None else delay_s
    check(finite(delay) and 0.0 <= delay <= 10.0 * period_s, "delay_s",
          f"must be in [0, 10 periods] = [0, {10 * period_s:g}] s, got {delay!r}")
    x = delay / period_s
    d = math.floor(x + 1e-9)
    f = max(round(x - d, 9), 0.0)  # to a nanosecond of a 1 ms period: 1.2 ms − 1 ms is 0.2 periods, not 0.1999…
    lag = round(lag, 12)
    d = min(d, 10)
    if (d, f, lag) == (base.input_delay_samples, base.input_delay_fraction, round(base.torque_lag_s, 12)):
        return base
    return dataclasses.replace(base, input_delay_samples=d, input_delay_fraction=f, torque_lag_s=lag, preset=None)

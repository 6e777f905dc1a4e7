"""Gains by a stated design rule, for any plant (a, b), period T, drive timing and encoder noise.

The paper's gains are tuned for its plant (10, 5) at zero delay, where they leave a phase margin of
only 10–20° (:mod:`rmtc_hil.core.analysis`); a real drive's delay uses that up. The rule:

1. **PD**: a critically damped pair at ω: K_P = ω²/b, K_D = (2ζω − a)/b, ζ = 1.
2. **Observer**: the paper's first-order Q(z) = (1 − p)/(1 − p·z⁻¹) (unity DC gain), p = e^(−ω_q·T),
   ω_q = 0.75·ω; or the second-order pair of :attr:`ControllerGains.q_order` = 2 with ω_q = 0.3·ω
   (ψ̂_B with a zero that cancels its poles' lag, the RPC's ψ̂_F with two poles).
3. **Bandwidth**: ω is the largest value of ω_max·0.92^j, ω_max = 0.3/T, for which, with either Q
   (the first-order one at equal ω),
   (a) the delay-augmented loop of the law on the nominal plant and the drive timing
   (:func:`rmtc_hil.core.analysis.analyse`, the delay-aware law) is stable with a phase margin
   ≥ 20° and a gain margin ≥ 4 dB, and
   (b) the encoder noise σ puts at most 10 % of u_max (RMS) into u through the D-term:
   K_D·σ·√2·(1 − w)/T ≤ 0.1·u_max (the filter (39)'s noise gain, w its pole).
4. **Dual stage**: the same rule on (a2, b2) for the fine PD (no observer by default), judged on the
   whole dual loop (NMC included; each stage's loop broken in turn): for each coarse ω, highest
   first, the highest of the six highest fine ω that passes.

On the paper's plant at one period of delay (``cia402-sync``) this gives ω = 300 rad/s for rmtc-ff,
K_P = 18 000 V/m, K_D = 118 V·s/m, Q = 0.20/(1 − 0.80 z⁻¹). The paper's law rmtc reaches only 215 rad/s
with the first-order Q (its ψ̂_F feeds the command back through a high pass, which costs gain
margin), and leaves 10–12 µm of case 4's 0.2·sin(40t) V disturbance; with the second-order Q it
reaches 300 rad/s and 3 µm. See docs/drive-timing.md for the closed-loop poles, margins and settle
times, and for the sweeps the rule's constants came from.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import Any

from rmtc_hil.core.analysis import LoopAnalysis, analyse
from rmtc_hil.core.controllers import ControllerGains, ControllerKind, NominalModel, TrackingController, q_text
from rmtc_hil.core.dual import DualStageController, FineStageGains, NmcGains
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.sim import Scenario, SingleStageScenario
from rmtc_hil.core.timing import DriveTiming

ZETA = 1.0
Q_RATIO = 0.75
Q2_RATIO = 0.3  #: ω_q/ω of the second-order Q
OMEGA_MAX_T = 0.3
OMEGA_STEP = 0.92
OMEGA_MIN = 5.0  #: rad/s: below this the rule gives up (ValueError)
MIN_PHASE_MARGIN_DEG = 20.0
MIN_GAIN_MARGIN_DB = 4.0
NOISE_FRACTION = 0.1

RULE_TEXT = (
    "K_P = ω²/b, K_D = (2ζω − a)/b with ζ = 1; Q = (1 − p)/(1 − p z⁻¹), p = exp(−0.75·ω·T), or the "
    "second-order Q (q_order 2) with p = exp(−0.3·ω·T); ω the largest of (0.3/T)·0.92^j whose "
    "delay-augmented loop, with either Q (first-order at equal ω), has PM ≥ 20°, GM ≥ 4 dB and whose D-term "
    "puts at most 10 % of u_max of encoder noise into u"
)


@dataclass(frozen=True)
class StageDesign:
    """One stage's result of the rule."""

    omega_rad_s: float
    k_p: float
    k_d: float
    q_gain: float
    q_pole: float
    noise_u_v: float  #: RMS of u from the encoder noise through the D-term (the budget's measure)
    q_order: int = 1  #: the observers' Q (:attr:`ControllerGains.q_order`)

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Design:
    """The rule's gains for a law, with the analysis of the chosen loop."""

    coarse: StageDesign
    coarse_gains: ControllerGains
    analysis: LoopAnalysis
    fine: StageDesign | None = None
    fine_gains: FineStageGains | None = None
    rule: str = RULE_TEXT

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rule": self.rule, "coarse": self.coarse.as_dict(), "analysis": self.analysis.as_dict()}
        if self.fine is not None:
            out["fine"] = self.fine.as_dict()
        return out

    def summary(self) -> str:
        c = self.coarse
        txt = (f"design rule: coarse ω = {c.omega_rad_s:.0f} rad/s → K_P = {c.k_p:.0f} V/m, K_D = {c.k_d:.1f} "
               f"V·s/m, {q_text(c.q_gain, c.q_pole, c.q_order)}")
        if self.fine is not None:
            f = self.fine
            txt += f"; fine ω = {f.omega_rad_s:.0f} rad/s → K_P2 = {f.k_p:.0f}, K_D2 = {f.k_d:.2f}"
        return txt + f"; {self.analysis.summary()}"


def _stage(omega: float, a: float, b: float, period_s: float, w: float, sigma: float,
           q_order: int = 1) -> StageDesign:
    k_p = omega * omega / b
    k_d = max(0.0, (2.0 * ZETA * omega - a) / b)
    p = math.exp(-(Q_RATIO if q_order == 1 else Q2_RATIO) * omega * period_s)
    noise = k_d * sigma * math.sqrt(2.0) * (1.0 - w) / period_s
    return StageDesign(omega, k_p, k_d, 1.0 - p, p, noise, q_order)


def _grid(period_s: float) -> list[float]:
    out = []
    om = OMEGA_MAX_T / period_s
    while om >= OMEGA_MIN:
        out.append(om)
        om *= OMEGA_STEP
    return out


def _acceptable(an: LoopAnalysis) -> bool:
    if not an.stable:
        return False
    for m in an.margins:
        if m.phase_margin_deg is not None and m.phase_margin_deg < MIN_PHASE_MARGIN_DEG:
            return False
        if m.gain_margin_db is not None and m.gain_margin_db < MIN_GAIN_MARGIN_DB:
            return False
    return True


def _coarse_candidates(kind: ControllerKind, a: float, b: float, period_s: float, timing: DriveTiming,
                       noise_std_m: float, g0: ControllerGains) -> list[tuple[StageDesign, ControllerGains]]:
    out = []
    observed = kind in (ControllerKind.PD_PO, ControllerKind.RMTC, ControllerKind.RMTC_FF)
    for om in _grid(period_s):
        for order in (1, 2) if observed else (1,):
            st = _stage(om, a, b, period_s, g0.velocity_filter_w, noise_std_m, order)
            if st.noise_u_v > NOISE_FRACTION * g0.u_max_v:
                continue
            out.append((st, dataclasses.replace(g0, k_p=st.k_p, k_d=st.k_d, q_gain=st.q_gain, q_pole=st.q_pole,
                                                q_order=order, delay_compensation=True)))
    return out


def design_single(kind: ControllerKind, a: float, b: float, period_s: float, timing: DriveTiming, *,
                  noise_std_m: float = 1e-6, base: ControllerGains | None = None) -> Design:
    """The rule's coarse (or single-stage) gains for ``kind`` (a tracking law); ``base`` supplies the
    settings the rule does not choose (u_max_v, the velocity filter w, ė mode, rmtc-ff options)."""
    if kind.is_ptos:
        raise ValueError(f"kind: the design rule is for the tracking laws, not {kind.value}")
    g0 = base if base is not None else ControllerGains()
    model = NominalModel.of(a, b, period_s)
    plant = [StageParams(a, b)]
    for st, g in _coarse_candidates(kind, a, b, period_s, timing, noise_std_m, g0):

        def make(g: ControllerGains = g) -> TrackingController:
            return TrackingController(kind, model, g, timing=timing)

        an = analyse(make, plant, timing)
        if _acceptable(an):
            return Design(st, g, an)
    raise ValueError(f"no bandwidth down to {OMEGA_MIN} rad/s meets the margins for a = {a}, b = {b}, "
                     f"T = {period_s}, {timing.describe(period_s)}")


#: fine-stage bandwidths tried per coarse candidate (the top of the grid, descending)
FINE_TRIES = 6


def design_dual(kind: ControllerKind, coarse: tuple[float, float], fine: tuple[float, float], period_s: float,
                timing: DriveTiming, range_m: float, *, noise_std_m: float = 1e-6,
                base: ControllerGains | None = None, fine_base: FineStageGains | None = None,
                nmc: NmcGains | None = None) -> Design:
    """The rule for the dual stage on the whole dual loop (NMC included, both loops broken in turn):
    for each coarse bandwidth, highest first, the highest of the top fine bandwidths that passes."""
    if kind.is_ptos:
        raise ValueError(f"kind: the design rule is for the tracking laws, not {kind.value}")
    g0 = base if base is not None else ControllerGains()
    f0 = fine_base if fine_base is not None else FineStageGains()
    cm = NominalModel.of(coarse[0], coarse[1], period_s)
    fm = NominalModel.of(fine[0], fine[1], period_s)
    stages = [StageParams(*coarse), StageParams(*fine)]
    nm = nmc if nmc is not None else NmcGains()
    fine_cands = []
    for om in _grid(period_s):
        st = _stage(om, fine[0], fine[1], period_s, f0.velocity_filter_w, noise_std_m)
        if st.noise_u_v <= NOISE_FRACTION * f0.u_max_v:
            fine_cands.append((st, dataclasses.replace(f0, k_p=st.k_p, k_d=st.k_d, q_gain=st.q_gain,
                                                       q_pole=st.q_pole)))
        if len(fine_cands) >= FINE_TRIES:
            break
    for cst, cg in _coarse_candidates(kind, coarse[0], coarse[1], period_s, timing, noise_std_m, g0):
        for fst, fg in fine_cands:

            def make(cg: ControllerGains = cg, fg: FineStageGains = fg) -> DualStageController:
                return DualStageController.build(coarse_kind=kind, coarse_model=cm, fine_model=fm, range_m=range_m,
                                                 coarse_gains=cg, fine_gains=fg, nmc=nm, timing=timing)

            an = analyse(make, stages, timing)
            if _acceptable(an):
                return Design(cst, cg, an, fst, fg)
    raise ValueError(f"no dual-stage bandwidths meet the margins for a2 = {fine[0]}, b2 = {fine[1]}")


# --------------------------------------------------------------------------- scenarios


class GainDesign(enum.Enum):
    """Where a law's gains come from."""

    GIVEN = "given"  #: as written (default: the paper's)
    RULE = "rule"  #: this module's rule, for the nominal model, the drive timing and the noise


def design_scenario(sc: Scenario) -> tuple[Scenario, Design]:
    """The scenario with the rule's gains for its nominal model(s), drive timing and sensor noise."""
    st = sc.settings
    tm = st.resolved_timing
    if isinstance(sc, SingleStageScenario):
        d = design_single(sc.controller, sc.nominal.a, sc.nominal.b, st.period_s, tm,
                          noise_std_m=sc.sensor.noise_std_m, base=sc.gains)
        return dataclasses.replace(sc, gains=d.coarse_gains), d
    d = design_dual(sc.coarse_controller, (sc.coarse_nominal.a, sc.coarse_nominal.b),
                    (sc.fine_nominal.a, sc.fine_nominal.b), st.period_s, tm, sc.fine_range_m,
                    noise_std_m=sc.sensor.noise_std_m, base=sc.coarse_gains, fine_base=sc.fine_gains, nmc=sc.nmc)
    assert d.fine_gains is not None
    return dataclasses.replace(sc, coarse_gains=d.coarse_gains, fine_gains=d.fine_gains), d


def analyse_scenario(sc: Scenario) -> LoopAnalysis | None:
    """Poles and margins of the scenario's law on its nominal model(s) and drive timing (None: PTOS,
    which is a nonlinear regulator)."""
    st = sc.settings
    tm = st.resolved_timing
    if isinstance(sc, SingleStageScenario):
        if sc.controller.is_ptos:
            return None
        model = NominalModel.of(sc.nominal.a, sc.nominal.b, st.period_s)
        return analyse(lambda: TrackingController(sc.controller, model, sc.gains, timing=tm),
                       [StageParams(sc.nominal.a, sc.nominal.b)], tm)
    cm = NominalModel.of(sc.coarse_nominal.a, sc.coarse_nominal.b, st.period_s)
    fm = NominalModel.of(sc.fine_nominal.a, sc.fine_nominal.b, st.period_s)

    def make() -> DualStageController:
        return DualStageController.build(coarse_kind=sc.coarse_controller, coarse_model=cm, fine_model=fm,
                                         range_m=sc.fine_range_m, coarse_gains=sc.coarse_gains,
                                         fine_gains=sc.fine_gains, nmc=sc.nmc, timing=tm)

    return analyse(make, [StageParams(sc.coarse_nominal.a, sc.coarse_nominal.b),
                          StageParams(sc.fine_nominal.a, sc.fine_nominal.b)], tm)

"""Dual stage: range limit (28)–(29), NMC dynamic consistency, and the paper's dual-stage bar."""

from __future__ import annotations

import math

import numpy as np
import pytest
from error_texts import assert_raises_exactly

from rmtc_hil.core.controllers import (
    ControllerGains,
    ControllerKind,
    ErrorRateMode,
    NominalModel,
    PtosController,
    ReferenceSample,
    TrackingController,
    make_predictor,
)
from rmtc_hil.core.dual import (
    DualStageController,
    FineCompensation,
    FineController,
    FineStageGains,
    NmcGains,
    NullMotionController,
    clip_fine_error,
    movable_range,
    nmc_projection,
)
from rmtc_hil.core.plant import DualStagePlant, StageParams
from rmtc_hil.core.predictor import DelayPredictor
from rmtc_hil.core.sim import paper_case, paper_dual_case3, run_seeds
from rmtc_hil.core.timing import DriveTiming

R = 0.5e-3
T_F = 0.3315


@pytest.mark.parametrize(
    ("e", "y2", "expected"),
    [
        (1e-4, 0.0, 1e-4),  # inside
        (1e-3, 0.0, R),  # beyond S_max = R
        (-1e-3, 0.0, -R),  # beyond S_min = −R
        (3e-4, 3e-4, 2e-4),  # S_max = R − y2
        (-9e-4, 3e-4, -8e-4),  # S_min = −R − y2
        (-1e-4, -4e-4, -1e-4),  # inside, S_min = −1e-4, S_max = 9e-4 → boundary value kept
        (-2e-4, -4e-4, -1e-4),
        (R - 1e-4, 1e-4, R - 1e-4),  # exactly S_max
    ],
)
def test_range_limit_cases(e: float, y2: float, expected: float) -> None:
    s_min, s_max = movable_range(y2, R)
    assert s_min == pytest.approx(-R - y2)
    assert s_max == pytest.approx(R - y2)
    got = clip_fine_error(e, y2, R)
    assert got == pytest.approx(expected, abs=1e-18)
    assert abs(y2 + got) <= R + 1e-18


def test_nmc_projection_is_dynamically_consistent() -> None:
    h1, h2 = 0.2, 0.02
    for tau in (-3.0, -0.1, 0.0, 0.7, 5.0):
        n1, n2 = nmc_projection(tau, h1, h2)
        assert n1 / h1 + n2 / h2 == pytest.approx(0.0, abs=1e-14)
        assert n2 - n1 == pytest.approx(tau)  # τ_o acts on the fine joint (relative coordinate)


def test_nmc_does_not_move_the_end_point_open_loop() -> None:
    """Same inputs with and without the NMC inputs on the decoupled linear dual plant: the end point
    is identical (to rounding) while the fine stage is pulled towards 0."""
    rng = np.random.default_rng(7)
    u1 = rng.normal(0, 0.5, 600)
    u2 = rng.normal(0, 0.02, 600)
    nmc = NullMotionController(NmcGains(True, 2000.0, 40.0), 1 / 5.0, 1 / 50.0)
    a2 = DualStagePlant.build(StageParams(10, 5), StageParams(10, 50), 1.0)  # wide stops: linear
    b2 = DualStagePlant.build(StageParams(10, 5), StageParams(10, 50), 1.0)
    max_dev = 0.0
    for k in range(600):
        a2.step(u1[k], u2[k], 1e-3)
        n1, n2 = nmc.step(b2.fine.position_m, b2.fine.velocity_mps)
        b2.step(u1[k] + n1, u2[k] + n2, 1e-3)
        max_dev = max(max_dev, abs(b2.endpoint_m - a2.endpoint_m))
    assert max_dev < 1e-13
    # and the null motion did act: the fine stroke is smaller with it
    assert abs(b2.fine.position_m - a2.fine.position_m) > 1e-6


@pytest.fixture(scope="module")
def dual_stats() -> dict[str, object]:
    return {
        "coarse_alone": run_seeds(paper_case(3, ControllerKind.RMTC), 20),
        "dual": run_seeds(paper_dual_case3(False), 20),
        "dual_nmc": run_seeds(paper_dual_case3(True), 20),
    }


def test_dual_stage_bar(dual_stats: dict[str, object]) -> None:
    """Case 3, 20 seeds: without NMC the end point settles within 3 % of t_f on every seed, clearly faster
    than the coarse stage alone; with NMC within 3 % on the mean but not on every seed (the worst seed is
    1.053·t_f: NMC costs up to ≈ 5 % of t_f, which the report shows as a target not met); NMC cuts the fine
    stage's peak stroke by ≥ 20 % and never hits ±R."""
    coarse = dual_stats["coarse_alone"]
    dual = dual_stats["dual"]
    nmc = dual_stats["dual_nmc"]
    for s in (dual, nmc):
        st = s["settle_time_s"]  # type: ignore[index]
        assert st.count == 20
        assert st.mean <= 1.03 * T_F
        assert s["fine_limit_hits"].max == 0  # type: ignore[index]
        assert s["fine_stroke_max_m"].max < R  # type: ignore[index]
    assert dual["settle_time_s"].max <= 1.03 * T_F  # type: ignore[index]
    worst_nmc = nmc["settle_time_s"].max / T_F  # type: ignore[index]
    assert worst_nmc == pytest.approx(1.053, abs=0.01)  # the worst seed, not the mean: 1.053·t_f measured
    assert coarse["settle_time_s"].mean > dual["settle_time_s"].mean + 0.1 * T_F  # type: ignore[index]
    cut = 1.0 - nmc["fine_stroke_max_m"].mean / dual["fine_stroke_max_m"].mean  # type: ignore[index]
    assert cut >= 0.20


# ------------------------------------------------------------------ step by step, parameters
# (what tools/mutation.sh found unchecked: the fine law and the composition were checked through
# 20-seed statistics only; docs/testing.md, "Mutation score")

T = 1e-3


class _RefFine:
    """The fine law from the module docstring: PD on e* = clip(e, −R − y2, R − y2) (+ PO (19) on
    (y2, ẏ2) with a whole-period delay of ``delay`` samples), ZOH model in closed form."""

    def __init__(self, g: FineStageGains, a: float, b: float, r: float, rate: ErrorRateMode, delay: int,
                 y0: float, pred: DelayPredictor | None = None) -> None:
        self.g, self.r, self.rate, self.delay, self.pred = g, r, rate, delay, pred
        self.y_hat = y0
        if pred is not None:
            pred.reset(0.0)
        e = math.exp(-a * T)
        a12 = (1.0 - e) / a
        b1, b2 = b * (T - a12) / a, b * a12
        nb = b1 * b1 + b2 * b2
        self.m = (a12, e, b1 / nb, b2 / nb)
        self.y_prev, self.v, self.e_prev, self.edot, self.q = y0, 0.0, 0.0, 0.0, 0.0
        self.x1p, self.x2p = y0, 0.0
        self.hist = [0.0] * (delay + 1)
        self.psi = 0.0

    def observe(self, y2: float) -> tuple[float, float]:
        w = self.g.velocity_filter_w
        self.v = w * self.v + (1 - w) * (y2 - self.y_prev) / T
        self.y_prev = y2
        u_prev = self.hist[self.delay] if self.pred is None else self.pred.begin()
        if self.g.compensation is FineCompensation.PO:
            a12, a22, bp1, bp2 = self.m
            eq = bp1 * (y2 - self.x1p - a12 * self.x2p) + bp2 * (self.v - a22 * self.x2p)
            self.q = self.g.q_pole * self.q + self.g.q_gain * (eq - u_prev)
            self.psi = self.q
            self.x1p, self.x2p = y2, self.v
        if self.pred is None:
            self.y_hat, v_hat = y2, self.v
        else:  # the predictor (core.predictor, tested on its own) as the law uses it
            self.y_hat, v_hat = self.pred.predict(y2, self.v, self.psi, u_prev)
        return self.y_hat, v_hat

    def step(self, e_end: float, e_rate_ref: float, extra: float) -> dict[str, float]:
        g, w, y2 = self.g, self.g.velocity_filter_w, self.y_hat
        e_star = min(max(e_end, -self.r - y2), self.r - y2)
        if self.rate is ErrorRateMode.FILTERED_DIFFERENCE and self.pred is None:
            self.edot = w * self.edot + (1 - w) * (e_star - self.e_prev) / T
            self.e_prev = e_star
            edot = self.edot
        else:
            edot = e_rate_ref
        mu = g.k_p * e_star + g.k_d * edot
        u = min(max(mu + extra - self.psi, -g.u_max_v), g.u_max_v)
        self.hist = [u, *self.hist[:-1]]
        if self.pred is not None:
            self.pred.record(u)
        return {"u_v": u, "u_feedback_v": mu, "u_nmc_v": extra, "error_m": e_star, "error_rate_mps": edot,
                "psi_hat_v": self.psi, "velocity_mps": self.v}


@pytest.mark.parametrize(("delay", "predicted"), [(0, False), (2, False), (1, True)])
@pytest.mark.parametrize("rate", list(ErrorRateMode))
@pytest.mark.parametrize("comp", list(FineCompensation))
def test_dual_stage_step_by_step(comp: FineCompensation, rate: ErrorRateMode, delay: int, predicted: bool) -> None:
    """Fig. 6 composed as the docstring says, every output of every step against the fine reference
    above and a separate coarse law fed the same n1 (1e-12 of each term's scale: rounding); with a
    whole-period delay either delay-unaware or predicted (delay_compensation)."""
    a1, b1, a2, b2, r = 10.0, 5.0, 8.0, 40.0, 2e-5
    cg = ControllerGains(error_rate=rate, delay_compensation=predicted, velocity_filter_w=0.25)
    fg = FineStageGains(k_p=1500.0, k_d=5.0, u_max_v=0.4, compensation=comp, q_gain=0.2, q_pole=0.8,
                        velocity_filter_w=0.35)
    nmc = NmcGains(True, 3000.0, 30.0)
    cm, fm = NominalModel.of(a1, b1, T), NominalModel.of(a2, b2, T)
    dual = DualStageController.build(coarse_kind=ControllerKind.RMTC, coarse_model=cm, fine_model=fm, range_m=r,
                                     coarse_gains=cg, fine_gains=fg, nmc=nmc, input_delay_samples=delay)
    assert dual.fine.timing.input_delay_samples == delay and (dual.fine.predictor is not None) is predicted
    y1_0, y2_0 = 0.01, 5e-6
    dual.reset(y1_0, y2_0)
    assert (dual.out.n1_v, dual.out.n2_v, dual.out.e_end_m) == (0.0, 0.0, 0.0)
    coarse = TrackingController(ControllerKind.RMTC, cm, cg, input_delay_samples=delay)
    coarse.reset(y1_0)
    tm = DriveTiming(input_delay_samples=delay)
    fine = _RefFine(fg, a2, b2, r, rate, delay, y2_0, make_predictor(fm, tm, True, fg.velocity_filter_w) if predicted
                    else None)
    h1, h2 = 1 / b1, 1 / b2
    rng = np.random.default_rng(2)
    ref = ReferenceSample()
    clipped = 0
    for k in range(80):
        y1 = y1_0 + 3e-5 * math.sin(0.1 * k) + float(rng.normal(0.0, 2e-6))
        y2 = y2_0 + 1.5e-5 * math.sin(0.17 * k) + float(rng.normal(0.0, 1e-6))
        ry = y1_0 + 4e-5 * math.sin(0.12 * k)
        ry1 = y1_0 + 4e-5 * math.sin(0.12 * (k + 1))
        ref.set(ry, 4e-3 * math.cos(0.12 * k), 0.0, ry1, 4e-3 * math.cos(0.12 * (k + 1)))
        o = dual.step(k, y1, y2, ref)
        y2h, v2 = fine.observe(y2)
        tau = -nmc.k_p * y2h - nmc.k_d * v2
        n1, n2 = -h1 / (h1 + h2) * tau, h2 / (h1 + h2) * tau
        c = coarse.step(k, y1, ref, n1)
        e_end = c.error_m - y2h
        want = fine.step(e_end, c.error_rate_mps - v2, n2)
        assert (o.n1_v, o.n2_v, o.e_end_m) == pytest.approx((n1, n2, e_end), rel=1e-12, abs=1e-17), k
        assert (o.u1_v, o.coarse.u_nmc_v) == pytest.approx((c.u_v, n1), rel=1e-12, abs=1e-12), k
        for name, value in want.items():
            scale = 1e-12 if name.endswith("_v") else 1e-17 if name == "error_m" else 1e-14
            assert getattr(o.fine, name) == pytest.approx(value, rel=1e-12, abs=scale), (k, name)
        assert o.u2_v == o.fine.u_v and dual.fine.e_star == o.fine.error_m
        clipped += abs(o.fine.error_m) < abs(e_end)
        if k % 9 == 4:  # the supervisor sent other commands
            dual.record_sent(0.5 * o.u1_v, 0.5 * o.u2_v)
            coarse.record_sent(0.5 * c.u_v)
            fine.hist[0] = 0.5 * want["u_v"]
            if fine.pred is not None:
                fine.pred.replace_last(0.5 * want["u_v"])
    assert clipped > 0


def test_fine_controller_defaults_and_reset() -> None:
    fm = NominalModel.of(10.0, 50.0, T)
    f = FineController(fm, FineStageGains(), 1e-4)
    assert (f.y_hat, f.velocity.step(0.0)) == (0.0, 0.0)  # at rest at 0 without a reset
    assert f.model is fm and f.rate_mode is ErrorRateMode.FILTERED_DIFFERENCE
    assert f.timing.input_delay_samples == 0 and f.predictor is None and f.compensator is None
    tm = DriveTiming(input_delay_samples=1)
    fd = FineController(fm, FineStageGains(compensation=FineCompensation.PO, velocity_filter_w=0.5), 1e-4, timing=tm)
    assert fd.timing is tm and fd.predictor is not None and fd.compensator is not None
    assert fd.predictor.velocity_lag_s == T * (0.5 + 0.5 / 0.5) and fd.compensator.delay == 1
    assert fd.compensator.model is fm and (fd.compensator.q_b.g, fd.compensator.q_b.p) == (0.15, 0.85)
    assert FineController(fm, FineStageGains(), 1e-4, timing=tm, delay_compensation=False).predictor is None
    assert FineController(fm, FineStageGains(), 1e-4, input_delay_samples=2).timing.input_delay_samples == 2
    f.reset(3e-5)
    assert (f.y_hat, f.v_hat, f.e_star, f.out.u_v) == (3e-5, 0.0, 0.0, 0.0)
    assert f.observe(3e-5) == (3e-5, 0.0)  # at rest where it was reset
    f.reset()
    assert f.y_hat == 0.0 and f.step(0.0, 1e-6, 0.0).u_nmc_v == 0.0  # no extra input by default


def test_build_defaults() -> None:
    cm, fm = NominalModel.of(10.0, 5.0, T), NominalModel.of(10.0, 50.0, T)
    tm = DriveTiming(input_delay_samples=1)
    d = DualStageController.build(coarse_kind=ControllerKind.RMTC_FF, coarse_model=cm, fine_model=fm, range_m=1e-4,
                                  coarse_gains="not gains", timing=tm)
    assert d.coarse.gains == ControllerGains() and d.fine.gains == FineStageGains() and d.nmc.gains == NmcGains()
    assert d.coarse.timing is tm and d.fine.timing is tm and d.fine.range_m == 1e-4
    assert d.coarse.kind is ControllerKind.RMTC_FF and d.fine.model is fm
    assert (d.nmc.c1, d.nmc.c2) == pytest.approx((-0.2 / 0.22, 0.02 / 0.22), rel=1e-15, abs=0.0)
    assert d.reference_offsets_s == d.coarse.reference_offsets_s != (0.0, 0.0)
    assert NullMotionController(NmcGains(), 0.2, 0.02).step(1e-4, 0.01) == (0.0, 0.0)  # disabled
    assert NullMotionController(NmcGains(), 0.2, 0.02).step(0.0, 0.0) == (0.0, 0.0)
    d0 = DualStageController.build(coarse_kind=ControllerKind.RMTC, coarse_model=cm, fine_model=fm, range_m=1e-4)
    assert d0.coarse.timing.input_delay_samples == 0 and d0.fine.timing.input_delay_samples == 0
    d0.reset(0.01)
    assert d0.fine.y_hat == 0.0  # the fine stage at home by default
    d1 = DualStageController.build(coarse_kind=ControllerKind.RMTC, coarse_model=cm, fine_model=fm, range_m=1e-4,
                                   timing=tm)
    assert d1.fine.predictor is not None  # the coarse gains' delay_compensation (default on) switches both
    with pytest.raises(ValueError) as info:
        DualStageController(PtosController(ControllerKind.PTOS, 10.0, 5.0, T), d0.fine, d0.nmc)  # type: ignore[arg-type]
    assert str(info.value) == "coarse: the coarse stage needs a tracking law (not PTOS)"


_BAD = [
    (lambda: FineStageGains(compensation="po"), "compensation: must be a FineCompensation"),
    (lambda: NmcGains(enabled=1), "enabled: must be true or false, got 1"),
    (lambda: NmcGains(k_p=-1.0), "k_p: must be a finite number >= 0, got -1.0"),
    (lambda: NmcGains(k_d=math.inf), "k_d: must be a finite number >= 0, got inf"),
    (lambda: NullMotionController(NmcGains(), 0.0, 0.02), "inertia_coarse: must be > 0, got 0.0"),
    (lambda: NullMotionController(NmcGains(), -1.0, 0.02), "inertia_coarse: must be > 0, got -1.0"),
    (lambda: NullMotionController(NmcGains(), math.inf, 0.02), "inertia_coarse: must be > 0, got inf"),
    (lambda: NullMotionController(NmcGains(), 0.2, 0.0), "inertia_fine: must be > 0, got 0.0"),
    (lambda: NullMotionController(NmcGains(), 0.2, -1.0), "inertia_fine: must be > 0, got -1.0"),
    (lambda: NullMotionController(NmcGains(), 0.2, math.inf), "inertia_fine: must be > 0, got inf"),
    (lambda: FineController(NominalModel.of(10.0, 50.0, T), FineStageGains(), 0.0), "range_m: must be > 0, got 0.0"),
    (lambda: FineController(NominalModel.of(10.0, 50.0, T), FineStageGains(), -1.0), "range_m: must be > 0, got -1.0"),
    (lambda: FineController(NominalModel.of(10.0, 50.0, T), FineStageGains(), math.inf),
     "range_m: must be > 0, got inf"),
]


@pytest.mark.parametrize(("make", "message"), _BAD, ids=[m for _, m in _BAD])
def test_invalid_parameters_are_named(make: object, message: str) -> None:
    assert_raises_exactly(ValueError, message, make)  # type: ignore[arg-type]


def test_boundary_parameters_are_accepted() -> None:
    NmcGains(True, 0.0, 0.5)
    NmcGains(True, 0.5, 0.0)
    NullMotionController(NmcGains(), 0.5, 0.5)
    FineController(NominalModel.of(10.0, 50.0, T), FineStageGains(), 0.5)

"""Dual stage: range limit (28)–(29), NMC dynamic consistency, and the paper's dual-stage bar."""

from __future__ import annotations

import numpy as np
import pytest

from rmtc_hil.core.controllers import ControllerKind
from rmtc_hil.core.dual import NmcGains, NullMotionController, clip_fine_error, movable_range, nmc_projection
from rmtc_hil.core.plant import DualStagePlant, StageParams
from rmtc_hil.core.sim import paper_case, paper_dual_case3, run_seeds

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

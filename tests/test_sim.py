"""Simulator: metrics, scalar vs vectorised engine, sub-steps, and the paper's single-stage bar."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rmtc_hil.core.controllers import ControllerGains, ControllerKind, ErrorRateMode
from rmtc_hil.core.plant import MassDamperPlant, StageParams
from rmtc_hil.core.sim import (
    BatchStage,
    Sensor,
    SimSettings,
    compute_metrics,
    paper_case,
    paper_dual_case3,
    run,
    run_batch,
    run_seeds,
)

T_F = 0.3315
UM = 1e-6


def test_metrics_on_hand_built_series() -> None:
    t = np.arange(100) * 0.01  # 0 … 0.99 s
    target = 1.0
    y = np.full(100, target)
    y[:30] = np.linspace(0.0, 0.9, 30)  # approach
    y[30] = target + 40 * UM  # overshoot, then back into ±10 µm
    y[31:45] = target + 20 * UM  # inside ±50 µm, outside ±10 µm until index 44
    y_d = y.copy()
    y_d[:10] += 3 * UM  # tracking error 3 µm over the first 10 samples only
    u = np.zeros(100)
    u[5] = -1.2
    m = compute_metrics(t, y, y_d, target, 1.0, t_f=0.195, u=[u], band_m=10 * UM, hold_s=0.05)[0]
    assert m.settle_time_s == pytest.approx(t[45])
    assert m.settle_time_50um_s == pytest.approx(t[30])
    assert m.overshoot_m == pytest.approx(40 * UM)
    assert m.rms_tracking_error_m == pytest.approx(3 * UM * np.sqrt(10 / 20))  # t ≤ 0.195: 20 samples
    assert m.final_error_m == pytest.approx(0.0)
    assert m.max_abs_u_v == (pytest.approx(1.2),)
    # never settles / only at the very end (shorter than the hold) → None
    y2 = y.copy()
    y2[-3] = target + 1e-3
    m2 = compute_metrics(t, y2, y_d, target, 1.0, t_f=0.195, u=[u], band_m=10 * UM, hold_s=0.05)[0]
    assert m2.settle_time_s is None
    # a move in the negative direction: overshoot is below the target
    m3 = compute_metrics(t, -y, -y_d, -target, -1.0, t_f=0.195, u=[u])[0]
    assert m3.overshoot_m == pytest.approx(40 * UM)


def test_batch_stage_equals_mass_damper_plant() -> None:
    """Random inputs through stick/slip, reversals and hard stops: the vectorised stage equals n
    independent MassDamperPlant runs."""
    params = StageParams(10.0, 5.0, 0.1, 0.13, 0.15, 0.2)
    rng = np.random.default_rng(11)
    n = 6
    batch = BatchStage(params, n, limits_m=(-2e-3, 2e-3))
    plants = [MassDamperPlant(params, limits_m=(-2e-3, 2e-3)) for _ in range(n)]
    for _ in range(3000):
        u = rng.normal(0.0, 0.4, n)
        d = rng.normal(0.0, 0.05, n)
        batch.step(u, 1e-3, d)
        for j, p in enumerate(plants):
            p.step(float(u[j]), 1e-3, float(d[j]))
        assert np.allclose(batch.position_m, [p.position_m for p in plants], rtol=0, atol=1e-15)
        assert np.allclose(batch.velocity_mps, [p.velocity_mps for p in plants], rtol=0, atol=1e-13)
        assert list(batch.at_limit) == [p.at_limit for p in plants]


@pytest.mark.parametrize("case", [1, 2, 3, 4])
@pytest.mark.parametrize("kind", [ControllerKind.RMTC_FF, ControllerKind.RMTC, ControllerKind.PTOS])
def test_vectorised_engine_equals_scalar(case: int, kind: ControllerKind) -> None:
    sc = paper_case(case, kind, settings=SimSettings(duration_s=0.4))
    batch = run_batch(sc, [0, 5, 9])
    for r in batch:
        s = run(sc, r.seed)
        # rounding only (the batch stage evaluates the same closed form in another order):
        # 1e-12 m on positions, 1e-9 V on inputs (K_P·e amplifies position rounding ~10⁴×)
        for key, tol in (("y", 1e-12), ("y_meas", 1e-12), ("u", 1e-9), ("psi_hat", 1e-9)):
            assert np.max(np.abs(s.series[key] - r.series[key])) < tol, key
        assert s.metrics.settle_time_s == r.metrics.settle_time_s


@pytest.mark.parametrize("nmc", [False, True])
def test_vectorised_dual_engine_equals_scalar(nmc: bool) -> None:
    sc = paper_dual_case3(nmc, settings=SimSettings(duration_s=0.4))
    for r in run_batch(sc, [1, 2]):
        s = run(sc, r.seed)
        for key, tol in (("y", 1e-12), ("y2", 1e-12), ("u", 1e-9), ("u2", 1e-9), ("u_nmc", 1e-9)):
            assert np.max(np.abs(s.series[key] - r.series[key])) < tol, key


def test_substeps_converge_for_case4() -> None:
    """Midpoint-ZOH sub-steps of d(t): 8 sub-steps agree with 64 to well under the noise."""
    base = paper_case(4, sensor=Sensor(noise_std_m=0.0))
    y8 = run(dataclasses.replace(base, settings=SimSettings(substeps=8))).series["y"]
    y64 = run(dataclasses.replace(base, settings=SimSettings(substeps=64))).series["y"]
    assert np.max(np.abs(y8 - y64)) < 1e-9


def test_quantisation_is_applied() -> None:
    sc = paper_case(1, sensor=Sensor(noise_std_m=0.0, resolution_m=1e-6))
    y = run(sc).series["y_meas"]
    assert np.allclose(y / 1e-6, np.round(y / 1e-6), atol=1e-6)


def test_saturation_in_closed_loop() -> None:
    for case in (1, 2, 3, 4):
        for kind in ControllerKind:
            for r in run_batch(paper_case(case, kind), [0, 1]):
                assert np.max(np.abs(r.series["u"])) <= 1.3 + 1e-15
    r = run(paper_dual_case3(True))
    assert np.max(np.abs(r.series["u2"])) <= 1.3 + 1e-15


def test_modes_are_reported() -> None:
    r = run(paper_case(1, ControllerKind.RMTC))
    assert r.modes["error_rate"] == "filtered-difference"
    assert r.modes["input_delay_samples"] == 0
    assert r.modes["controller"] == "rmtc"


# ----------------------------------------------------------------- the bar (issue 2), 20 seeds


@pytest.fixture(scope="module")
def paper_stats() -> dict[tuple[str, int], object]:
    out = {}
    for kind in (ControllerKind.RMTC_FF, ControllerKind.RMTC, ControllerKind.PTOS):
        for case in (1, 2, 3, 4):
            out[(kind.value, case)] = run_seeds(paper_case(case, kind), 20)
    return out


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_bar_rmtc_ff(paper_stats: dict, case: int) -> None:
    s = paper_stats[("rmtc-ff", case)]
    limit = 1.04 if case == 4 else 1.02
    assert s["settle_time_s"].count == 20
    assert s["settle_time_s"].max <= limit * T_F  # every seed, not only the mean
    assert s["rms_tracking_error_m"].max <= 10 * UM


#: the paper's law has no feed-forward: the PD produces the MTT's whole input |u_d| = 1 V from the error,
#: e ≈ u_d/K_P with the paper's K_P = 90² V/m: 123.5 µm (docs/paper-notes.md)
PAPER_LAW_SCALE_M = 1.0 / 90.0**2


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_bar_rmtc_paper_law(paper_stats: dict, case: int) -> None:
    """Every seed's RMS tracking error and overshoot within ±15 % of u_d/K_P (measured over 20 seeds and
    the four cases: RMS 112.6–116.5 µm = 0.91–0.94 of it, overshoot 113.7–129.4 µm = 0.92–1.05), the seed
    spread of each well below the band (std ≤ 0.6 µm and ≤ 2.7 µm); the end point within 5 µm on the mean."""
    s = paper_stats[("rmtc", case)]
    lo, hi = 0.85 * PAPER_LAW_SCALE_M, 1.15 * PAPER_LAW_SCALE_M
    for key in ("rms_tracking_error_m", "overshoot_m"):
        st = s[key]
        assert lo <= st.min and st.max <= hi, (key, st)
        assert st.std < 0.03 * PAPER_LAW_SCALE_M, (key, st)  # the noise moves it by a few µm, not tens
    assert s["rms_tracking_error_m"].mean == pytest.approx(0.925 * PAPER_LAW_SCALE_M, rel=0.03)
    assert s["final_error_m"].mean <= 5 * UM


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_bar_ptos_printed(paper_stats: dict, case: int) -> None:
    s = paper_stats[("ptos", case)]
    ff = paper_stats[("rmtc-ff", case)]
    st = s["settle_time_s"]
    if case in (3, 4):
        assert st.count == 0  # never reaches ±10 µm (friction, disturbance)
    else:
        assert st.count == 0 or st.min > ff["settle_time_s"].max + 0.1 * T_F  # clearly slower


def test_error_rate_mode_changes_the_paper_law() -> None:
    a = run_seeds(paper_case(1, ControllerKind.RMTC), 4)
    b = run_seeds(paper_case(1, ControllerKind.RMTC, gains=ControllerGains(
        error_rate=ErrorRateMode.REFERENCE_MINUS_ESTIMATE)), 4)
    assert a.modes["error_rate"] != b.modes["error_rate"]
    assert abs(a["overshoot_m"].mean - b["overshoot_m"].mean) > 10 * UM

"""Identification core (rmtc_hil.core.identify) and excitation (rmtc_hil.core.excitation)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from rmtc_hil.core.excitation import (
    ExcitationController,
    ExcitationLimits,
    ExcitationPlan,
    design_excitation,
    simulate_excitation,
)
from rmtc_hil.core.identify import (
    FitOptions,
    IdentificationWarning,
    Kernel,
    StageRecording,
    ZohMode,
    filter_signals,
    fit_percent,
    fit_stage,
    identify,
    validate,
)
from rmtc_hil.core.plant import Encoder, MassDamperPlant, StageParams
from rmtc_hil.errors import IdentificationError, SafetyTrip

T = 1e-3
# Not the paper's values: a coarse-like and a fine-like stage, and rough nominal models for the design.
COARSE = StageParams.from_h_c(0.35, 3.1, 0.17, 0.21)
COARSE_NOMINAL = StageParams.from_h_c(0.3, 2.5, 0.1, 0.1)
COARSE_LIMITS = ExcitationLimits((-0.05, 0.05), u_max_v=5.0, v_max_mps=0.5)
FINE = StageParams.from_h_c(0.025, 0.3, 0.02, 0.035)
FINE_NOMINAL = StageParams.from_h_c(0.02, 0.2, 0.03, 0.03)
FINE_LIMITS = ExcitationLimits((-1e-3, 1e-3), u_max_v=1.0, v_max_mps=0.05)
# The paper's experimental values (Section 5, docs/paper-notes.md): H, c, C_f+ / C_f-.
PAPER_COARSE = StageParams.from_h_c(0.2020, 2.25, 0.11, 0.13)
PAPER_FINE = StageParams.from_h_c(0.1665, 1.35, 0.09, 0.29)


def _truth(p: StageParams) -> np.ndarray:
    return np.array([p.h, p.c, p.coulomb_pos_v, p.coulomb_neg_v])


def _estimate(f: object) -> np.ndarray:
    return np.array([f.h, f.c, f.coulomb_pos_v, f.coulomb_neg_v])  # type: ignore[attr-defined]


def _experiment(
    true: StageParams,
    nominal: StageParams,
    limits: ExcitationLimits,
    seed: int = 0,
    *,
    noise_m: float = 1e-6,
    count_m: float = 1e-7,
    seconds: float = 20.0,
    delay_s: float = 0.0,
) -> StageRecording:
    plan = design_excitation(nominal, limits, seconds)
    plant = MassDamperPlant(true, position_m=limits.centre_m)
    enc = Encoder(noise_m, count_m, np.random.default_rng(seed))
    return simulate_excitation(plan, plant, enc, T, input_delay_s=delay_s)


# ---------------------------------------------------------------------------------------- kernel
def test_kernel_unit_area_and_analytic_derivatives() -> None:
    k = Kernel.build(0.05, 3)
    s = np.linspace(-0.06, 0.06, 24001)
    h = k.value(s)
    ds = s[1] - s[0]
    assert np.trapezoid(h, s) == pytest.approx(1.0, rel=1e-9)
    d1 = (h[2:] - h[:-2]) / (2 * ds)
    np.testing.assert_allclose(k.value(s, 1)[1:-1], d1, atol=1e-4 * np.abs(k.value(s, 1)).max())
    d2 = (h[2:] - 2 * h[1:-1] + h[:-2]) / ds**2
    np.testing.assert_allclose(k.value(s, 2)[1:-1], d2, atol=1e-4 * np.abs(k.value(s, 2)).max())
    np.testing.assert_allclose(k.integral(s)[::100], np.concatenate([[0], np.cumsum((h[1:] + h[:-1]) / 2 * ds)])[::100],
                               atol=1e-8)
    assert k.value(np.array([-0.05, 0.05, 0.07])).max() == pytest.approx(0.0, abs=1e-12)


def test_filtered_derivatives_equal_filter_of_true_derivatives() -> None:
    """h′∗y = h∗ẏ and h″∗y = h∗ÿ from samples (the identity the fit rests on)."""
    t = np.arange(4000) * T
    w = 2 * np.pi * 3.0
    y = 0.01 * np.sin(w * t) + 0.002 * t
    rec = StageRecording.from_arrays(t, np.zeros_like(t), y)
    sig = filter_signals(rec)
    k = Kernel.build(FitOptions().filter_half_width_s, 3)
    s = np.linspace(-0.05, 0.05, 20001)
    gain = np.trapezoid(k.value(s) * np.cos(w * s), s)  # the kernel is even: a real gain at ω
    v_true = gain * 0.01 * w * np.cos(w * t) + 0.002
    a_true = -gain * 0.01 * w * w * np.sin(w * t)
    np.testing.assert_allclose(sig.v_mps[sig.valid], v_true[sig.valid], atol=1e-9)
    np.testing.assert_allclose(sig.acc_mps2[sig.valid], a_true[sig.valid], atol=1e-7)


def test_hold_taps_integrate_the_held_input_exactly() -> None:
    k = Kernel.build(0.02, 3)
    for delay in (0.0, 0.3e-3, 1.2e-3):
        taps, m0 = k.hold_taps(T, delay)
        assert taps.sum() == pytest.approx(1.0, abs=1e-12)
        # A fine-grid integral of h(s)·u(t_i − s) for a held random u agrees.
        rng = np.random.default_rng(1)
        u = rng.standard_normal(200)
        i = 100
        s = np.linspace(-0.02, 0.02, 400001)
        k_idx = np.floor((i * T - s - delay) / T + 1e-12).astype(int)
        ref = np.trapezoid(k.value(s) * u[k_idx], s)
        got = sum(taps[j] * u[i - (m0 + j)] for j in range(len(taps)))
        assert got == pytest.approx(ref, abs=2e-5)


# -------------------------------------------------------------------------- exactness, ZOH, delay
def test_noise_free_fit_is_exact_and_naive_zoh_is_biased() -> None:
    rec = _experiment(COARSE, COARSE_NOMINAL, COARSE_LIMITS, noise_m=0.0, count_m=0.0)
    exact = fit_stage(rec)
    naive = fit_stage(rec, FitOptions(zoh=ZohMode.NAIVE))
    err_exact = np.abs(_estimate(exact) / _truth(COARSE) - 1)
    err_naive = np.abs(_estimate(naive) / _truth(COARSE) - 1)
    assert err_exact.max() < 1e-5
    # Half a sample of misalignment: H ≈ +cT/2/H (0.44 %) and c by ≈ −H·ω²·T/2 (1–2 %).
    assert err_naive[0] > 3e-3
    assert err_naive[1] > 1e-2


def test_input_delay_is_accounted_for() -> None:
    rec = _experiment(COARSE, COARSE_NOMINAL, COARSE_LIMITS, noise_m=0.0, count_m=0.0, delay_s=0.4e-3, seconds=10)
    ok = fit_stage(rec, FitOptions(input_delay_s=0.4e-3))
    # a wrong delay leaves structure behind: the residual is not white, and stretches the model no
    # longer follows are dropped; both are said, and nothing else is
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ignored = fit_stage(rec, FitOptions(input_delay_s=0.0))
    texts = [str(w.message) for w in caught]
    assert all(w.category is IdentificationWarning for w in caught), texts
    assert any("not white" in t for t in texts), texts
    assert any("one-way stretches dropped" in t for t in texts), texts
    estimated = fit_stage(rec)  # the default: the delay is estimated with the parameters
    assert np.abs(_estimate(ok) / _truth(COARSE) - 1).max() < 1e-5
    assert np.abs(_estimate(ignored) / _truth(COARSE) - 1).max() > 2e-3
    assert estimated.input_delay_estimated and not ok.input_delay_estimated
    assert estimated.input_delay_s == pytest.approx(0.4e-3, abs=1e-3 * T)
    assert np.abs(_estimate(estimated) / _truth(COARSE) - 1).max() < 1e-5


# ------------------------------------------------------------------------ accuracy with noise
@pytest.mark.parametrize(
    ("true", "nominal", "limits", "count_m"),
    [
        (COARSE, COARSE_NOMINAL, COARSE_LIMITS, 1e-7),
        (COARSE, COARSE_NOMINAL, COARSE_LIMITS, 1e-6),
        (FINE, FINE_NOMINAL, FINE_LIMITS, 1e-7),
        (FINE, FINE_NOMINAL, FINE_LIMITS, 1e-6),
    ],
    ids=["coarse-0.1um", "coarse-1um", "fine-0.1um", "fine-1um"],
)
def test_noisy_quantised_closed_loop_within_half_percent(
    true: StageParams, nominal: StageParams, limits: ExcitationLimits, count_m: float
) -> None:
    """σ = 1 µm, counts of 0.1 or 1 µm, 20 s at 1 kHz, 4 seeds (tools/bench_identify.py runs 10)."""
    errs = []
    for seed in range(4):
        rec = _experiment(true, nominal, limits, seed, count_m=count_m)
        assert rec.duration_s <= 20.0 + 1e-9
        res = identify(rec)
        est = _estimate(res.fit)
        errs.append(est / _truth(true) - 1)
        assert res.fit.warnings == ()
        assert res.validation.fit_percent > 95.0
        half = np.array([res.fit.ci95[k] for k in ("h", "c", "coulomb_pos_v", "coulomb_neg_v")])
        assert np.all(half > 0)
        assert np.all(np.abs(est - _truth(true)) < 3 * half)  # the intervals are honest
    assert np.abs(errs).max() < 5e-3


@pytest.mark.parametrize(
    ("true", "nominal", "limits"),
    [
        (PAPER_COARSE, StageParams.from_h_c(0.25, 2.0, 0.1, 0.1), COARSE_LIMITS),
        (PAPER_FINE, StageParams.from_h_c(0.15, 1.5, 0.2, 0.2), ExcitationLimits((-1e-3, 1e-3), 3.0, 0.05)),
    ],
    ids=["paper-bottom", "paper-top"],
)
def test_paper_experimental_values_recovered(true: StageParams, nominal: StageParams, limits: ExcitationLimits) -> None:
    for seed in range(2):
        fit = fit_stage(_experiment(true, nominal, limits, seed))
        assert np.abs(_estimate(fit) / _truth(true) - 1).max() < 5e-3
        assert fit.params.a == pytest.approx(true.a, rel=5e-3)
        assert fit.params.b == pytest.approx(true.b, rel=5e-3)


def test_validation_fit_percent_detects_a_wrong_model() -> None:
    rec = _experiment(COARSE, COARSE_NOMINAL, COARSE_LIMITS, seconds=10)
    fit = fit_stage(rec)
    good = validate(rec, fit)
    wrong = validate(rec, dataclasses.replace(fit, h=fit.h * 1.1, coulomb_pos_v=fit.coulomb_pos_v * 1.3))
    assert good.fit_percent > 99.0
    assert good.fit_percent_velocity > 99.0
    assert wrong.fit_percent < good.fit_percent - 3.0
    assert fit_percent(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(100.0)


# ------------------------------------------------------------------------------ excitation bounds
@pytest.mark.parametrize(
    ("true", "nominal", "limits"),
    [
        (COARSE, COARSE_NOMINAL, COARSE_LIMITS),
        (FINE, FINE_NOMINAL, FINE_LIMITS),
        # nominal model off by a factor of 2 in H and friction: still inside every limit
        (FINE, StageParams.from_h_c(0.05, 0.3, 0.01, 0.01), FINE_LIMITS),
    ],
)
def test_excitation_respects_travel_torque_velocity(
    true: StageParams, nominal: StageParams, limits: ExcitationLimits
) -> None:
    plan = design_excitation(nominal, limits, 20.0)
    plant = MassDamperPlant(true, position_m=limits.centre_m)
    y, v, u = [], [], []
    ctrl = ExcitationController(plan, T)
    for k in range(int(plan.total_s / T)):
        y.append(plant.position_m)
        v.append(plant.velocity_mps)
        u.append(ctrl.step(k * T, plant.position_m))
        plant.step(u[-1], T)
    lo, hi = limits.travel_m
    assert lo < min(y) and max(y) < hi
    assert max(abs(x) for x in u) <= limits.u_max_v
    assert max(abs(x) for x in v) <= limits.v_max_mps
    assert abs(y[-1] - limits.centre_m) < 0.1 * limits.half_travel_m  # ends near the centre
    assert all(f < 0.55 / 0.05 for f in plan.freqs_hz)  # tones inside the fit filter's band


def test_excitation_controller_trips_outside_travel() -> None:
    plan = design_excitation(COARSE_NOMINAL, COARSE_LIMITS, 5.0)
    ctrl = ExcitationController(plan, T)
    ctrl.step(0.0, 0.0)
    with pytest.raises(SafetyTrip):
        ctrl.step(T, 0.049)


def test_plan_reference_is_continuous_and_bounded() -> None:
    plan = design_excitation(COARSE_NOMINAL, COARSE_LIMITS, 20.0)
    t = np.arange(0, plan.total_s, 1e-3)
    ref = np.array([plan.reference(x) for x in t])
    assert np.abs(np.diff(ref[:, 0])).max() <= plan.speeds_mps[0] * 1e-3 * 1.0001
    assert np.abs(ref[:, 0]).max() <= plan.span_m + 1e-12
    assert np.abs(ref[:, 1]).max() <= plan.speeds_mps[0] + 1e-12
    assert plan.total_s == pytest.approx(20.0)
    assert isinstance(plan, ExcitationPlan)


# --------------------------------------------------------------------------------- bad data
def _open_loop(u: np.ndarray, params: StageParams = COARSE, noise_m: float = 1e-6) -> StageRecording:
    plant = MassDamperPlant(params)
    enc = Encoder(noise_m, 1e-7, np.random.default_rng(3))
    y = []
    for uk in u:
        y.append(enc.measure(plant.position_m))
        plant.step(float(uk), T)
    return StageRecording.from_arrays(np.arange(len(u)) * T, u, y)


def test_error_too_short() -> None:
    rec = _experiment(COARSE, COARSE_NOMINAL, COARSE_LIMITS, seconds=5)
    short = StageRecording.from_arrays(rec.t_s[:1500], rec.u_v[:1500], rec.y_m[:1500])
    with pytest.raises(IdentificationError, match="too short"):
        fit_stage(short)


def test_error_no_motion() -> None:
    t = np.arange(5000) * T
    u = 0.1 * np.sin(2 * np.pi * 2 * t)  # below the 0.17/0.21 V friction: the stage never breaks away
    with pytest.raises(IdentificationError, match="no motion"):
        fit_stage(_open_loop(u))


def test_error_saturated() -> None:
    t = np.arange(6000) * T
    u = 5.0 * np.sign(np.sin(2 * np.pi * 1.0 * t) + 1e-9)  # bang-bang at ±u_max
    with pytest.raises(IdentificationError, match="saturated"):
        fit_stage(_open_loop(u))
    with pytest.raises(IdentificationError, match="saturated"):
        fit_stage(_open_loop(u), FitOptions(u_limit_v=5.0))


def test_error_velocity_never_reverses() -> None:
    t = np.arange(6000) * T
    u = 0.8 + 0.3 * np.sin(2 * np.pi * 3 * t)  # always pushes forward: never moves in −
    with pytest.raises(IdentificationError, match=r"never reverses.*negative"):
        fit_stage(_open_loop(u))


def test_error_non_finite_and_non_uniform() -> None:
    t = np.arange(10) * T
    with pytest.raises(IdentificationError, match="not finite"):
        StageRecording.from_arrays(t, np.full(10, math.nan), np.zeros(10))
    t2 = t.copy()
    t2[5] += 0.5e-3
    with pytest.raises(IdentificationError, match="not uniform"):
        StageRecording.from_arrays(t2, np.zeros(10), np.zeros(10))
    with pytest.raises(IdentificationError, match="different lengths"):
        StageRecording.from_arrays(t, np.zeros(9), np.zeros(10))


def test_warning_when_friction_poorly_conditioned() -> None:
    """One sweep speed, a negligible multisine: c·ẏ is nearly collinear with the friction columns."""
    plan = design_excitation(COARSE_NOMINAL, COARSE_LIMITS, 10.0)
    tiny = tuple(1e-4 * a for a in plan.amps_v)
    plan = dataclasses.replace(plan, speeds_mps=(plan.speeds_mps[1],), amps_v=tiny, segments=())
    rec = simulate_excitation(plan, MassDamperPlant(COARSE), Encoder(1e-6, 1e-7, np.random.default_rng(0)))
    with pytest.warns(IdentificationWarning, match="poorly conditioned"):
        fit = fit_stage(rec)
    assert any("coulomb_pos_v" in w for w in fit.warnings)
    assert any("coulomb_neg_v" in w for w in fit.warnings)


def test_no_warning_on_good_data() -> None:
    rec = _experiment(COARSE, COARSE_NOMINAL, COARSE_LIMITS, seconds=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentificationWarning)
        fit = fit_stage(rec)
    assert fit.warnings == ()

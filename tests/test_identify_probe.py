"""Identification of a stage known only roughly, behind a real drive's delay (issue 12).

The bus experiment first runs a short probe designed for any H, c within ×[1/4, 4] of the config's
nominal (rmtc_hil.app.identify.probe_plan), fits it for the scale, then the excitation designed from
that estimate (main_plan). Here both run in simulation with the ``cia402-sync`` timing (one period
+ the 0.2 ms current loop) on stages ×0.3 … ×4 off the nominal, and on the paper's fine stage whose
stiff undelayed design used to leave the travel."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from rmtc_hil.app.identify import estimate_from_probe, main_plan, probe_plan, probe_seconds
from rmtc_hil.core.excitation import ExcitationController, ExcitationLimits, design_excitation, simulate_excitation
from rmtc_hil.core.identify import FitOptions, IdentificationWarning, identify
from rmtc_hil.core.plant import Encoder, MassDamperPlant, StageParams
from rmtc_hil.core.timing import preset

T = 1e-3
SYNC = preset("cia402-sync")
DELAY = SYNC.input_delay_s(T) + SYNC.torque_lag_s  # 1.2 ms
FINE_NOMINAL = StageParams(10.0, 50.0, 0.0, 0.0)  # the paper's fine stage, as a config gives it
FINE_LIMITS = ExcitationLimits((-5e-4, 5e-4), 1.3, 0.3 * 1.3 * 50.0 / 10.0)
COARSE_NOMINAL = StageParams(10.0, 5.0, 0.0, 0.0)
COARSE_LIMITS = ExcitationLimits((-0.2, 0.2), 1.3, 0.3 * 1.3 * 5.0 / 10.0)


def _run(plan_: object, truth: StageParams, seed: int = 0) -> object:
    enc = Encoder(1e-6, 9.5e-9, np.random.default_rng(seed))
    return simulate_excitation(plan_, MassDamperPlant(truth), enc, T, timing=SYNC)  # type: ignore[arg-type]


def _fit(rec: object) -> object:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify(rec, FitOptions(input_delay_s=DELAY, u_limit_v=1.3)).fit  # type: ignore[arg-type]


def test_the_undelayed_design_is_too_stiff_for_one_period_of_delay() -> None:
    """What `identify demo` hit: the design without the delay puts the paper's fine stage's PD at
    ≈ 330 rad/s, which one period + the lag + the velocity filter make hunt out of the ±0.5 mm travel;
    with ``delay_s`` the bandwidth is capped (kp ≤ H·(0.3/lag)²)."""
    truth = StageParams(10.0, 50.0, 0.0, 0.0)
    old = design_excitation(FINE_NOMINAL, FINE_LIMITS, 20.0)
    assert math.sqrt(old.kp_v_per_m / truth.h) > 300
    new = design_excitation(FINE_NOMINAL, FINE_LIMITS, 20.0, delay_s=DELAY)
    lag = DELAY + T * (0.5 + 0.3 / 0.7)
    assert new.kp_v_per_m <= truth.h * (0.3 / lag) ** 2 * (1 + 1e-12)
    rec = _run(new, truth)
    assert np.max(np.abs(rec.y_m)) < 0.8 * 5e-4  # type: ignore[attr-defined]
    f = _fit(rec)
    assert f.h == pytest.approx(truth.h, rel=0.02)  # type: ignore[attr-defined]


def test_learnt_friction_moves_a_stage_the_soft_pd_cannot() -> None:
    """A light fine stage with 0.08 V of friction: the probe's PD (capped for the lightest stage of the
    box) would need 0.8 mm of lag to push it; the friction feed-forward it learns per direction
    makes it follow the sweeps, and the levels it learns are the stage's friction."""
    truth = StageParams.from_h_c(0.006, 0.4, 0.08, 0.08)
    plan_ = probe_plan(FINE_NOMINAL, FINE_LIMITS, 4.0, DELAY, T)
    assert 0.08 / plan_.kp_v_per_m > 5e-4
    ctrl = ExcitationController(plan_, T)
    plant = MassDamperPlant(truth)
    enc = Encoder(1e-6, 0.0, np.random.default_rng(1))
    from rmtc_hil.core.timing import DriveTimingModel, advance_period

    model = DriveTimingModel(SYNC, T)
    span = 0.0
    for k in range(int(plan_.total_s / T)):
        u = ctrl.step(k * T, enc.measure(plant.position_m))
        model.push(u)
        advance_period([model], lambda i, t0, dt: plant.step(float(i[0]), dt), lambda i: None, T)
        span = max(span, abs(plant.position_m))
    assert span > 0.5 * plan_.span_m
    up, down = ctrl.learnt_friction_v
    assert up == pytest.approx(0.08, abs=0.03) and down == pytest.approx(0.08, abs=0.03)


HIDDEN = [  # (H, c, C) ×0.3 … ×4 off the paper's fine stage (0.02, 0.2) and coarse stage (0.2, 2.0)
    ("fine H×0.3 c×2 C 0.08", FINE_NOMINAL, FINE_LIMITS, StageParams.from_h_c(0.006, 0.4, 0.08, 0.08)),
    ("fine H×4 c×0.3 C 0.01", FINE_NOMINAL, FINE_LIMITS, StageParams.from_h_c(0.08, 0.06, 0.01, 0.01)),
    ("fine H×2 c×4 C 0.006", FINE_NOMINAL, FINE_LIMITS, StageParams.from_h_c(0.04, 0.8, 0.006, 0.006)),
    ("coarse H×4 c×0.3 C 0.05", COARSE_NOMINAL, COARSE_LIMITS, StageParams.from_h_c(0.8, 0.6, 0.05, 0.05)),
]


@pytest.mark.parametrize(("name", "nominal", "limits", "truth"), HIDDEN, ids=[h[0] for h in HIDDEN])
def test_probe_then_excitation_identifies_stages_far_from_the_nominal(
    name: str, nominal: StageParams, limits: ExcitationLimits, truth: StageParams
) -> None:
    """The probe stays inside the travel and gets the scale; the excitation designed from it stays
    inside too and identifies H within 2 %, c within 5 % (the heavy fine stage: c·v is tiny beside
    its inertia) and C± within 5 % (+ 2 mV)."""
    half = 0.5 * (limits.travel_m[1] - limits.travel_m[0])
    probe = _run(probe_plan(nominal, limits, probe_seconds(20.0), DELAY, T), truth)
    assert np.max(np.abs(probe.y_m)) < 0.8 * half  # type: ignore[attr-defined]
    est = estimate_from_probe(probe, FitOptions(input_delay_s=DELAY, u_limit_v=1.3))  # type: ignore[arg-type]
    assert est is not None
    assert 0.5 < est.h / truth.h < 2.0
    rec = _run(main_plan(est, limits, 20.0, DELAY, T), truth)
    assert np.max(np.abs(rec.y_m)) < 0.9 * half  # type: ignore[attr-defined]
    f = _fit(rec)
    assert f.h == pytest.approx(truth.h, rel=0.02)  # type: ignore[attr-defined]
    assert f.c == pytest.approx(truth.c, rel=0.05)  # type: ignore[attr-defined]
    for got, want in ((f.coulomb_pos_v, truth.coulomb_pos_v), (f.coulomb_neg_v, truth.coulomb_neg_v)):  # type: ignore[attr-defined]
        assert abs(got - want) <= 0.05 * want + 2e-3


def test_a_probe_that_cannot_be_fitted_falls_back_to_the_nominal() -> None:
    """A record with no motion: no estimate (the excitation is then designed from the nominal)."""
    from rmtc_hil.core.identify import StageRecording

    t = np.arange(3000) * T
    rec = StageRecording.from_arrays(t, np.zeros_like(t), np.random.default_rng(0).normal(0, 1e-6, t.size), "fine")
    assert estimate_from_probe(rec, FitOptions(input_delay_s=DELAY)) is None

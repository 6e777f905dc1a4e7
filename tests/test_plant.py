"""Plant models: exactness against the ZOH model (37) and a high-accuracy ODE solve, friction, stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from rmtc_hil.core.plant import DualStagePlant, Encoder, MassDamperPlant, StageParams, zoh_model


def test_zoh_model_matches_printed_37() -> None:
    a, b, T = 10.0, 5.0, 1e-3
    A, B = zoh_model(a, b, T)
    e = math.exp(-a * T)
    np.testing.assert_allclose(A, [[1, (1 - e) / a], [0, e]], rtol=1e-12)
    np.testing.assert_allclose(B, [b / a * (T + (e - 1) / a), b / a * (1 - e)], rtol=1e-9)


def test_zoh_model_pure_inertia() -> None:
    A, B = zoh_model(0.0, 2.0, 0.01)
    np.testing.assert_allclose(A, [[1, 0.01], [0, 1]])
    np.testing.assert_allclose(B, [2.0 * 0.01**2 / 2, 2.0 * 0.01])


@settings(max_examples=50, deadline=None)
@given(
    a=st.floats(0.0, 50.0),
    b=st.floats(0.1, 100.0),
    u=st.lists(st.floats(-1.5, 1.5), min_size=1, max_size=30),
)
def test_frictionless_plant_equals_zoh_model(a: float, b: float, u: list[float]) -> None:
    T = 1e-3
    A, B = zoh_model(a, b, T)
    plant = MassDamperPlant(StageParams(a, b), position_m=0.01, velocity_mps=-0.02)
    x = np.array([0.01, -0.02])
    for uk in u:
        plant.step(uk, T)
        x = A @ x + B * uk
        assert plant.position_m == pytest.approx(x[0], abs=1e-13)
        assert plant.velocity_mps == pytest.approx(x[1], abs=1e-12)


def _reference(params: StageParams, y0: float, v0: float, u: float, t_end: float) -> tuple[float, float]:
    """High-accuracy ODE solve with a zero-velocity event and the stiction rule, independent code."""
    t, y, v = 0.0, y0, v0
    while t < t_end:
        if v == 0.0:
            if u > params.breakaway_pos_v:
                s = 1.0
            elif u < -params.breakaway_neg_v:
                s = -1.0
            else:
                return y, 0.0
        else:
            s = math.copysign(1.0, v)
        f = params.coulomb_pos_v if s > 0 else -params.coulomb_neg_v

        def rhs(_t: float, x: np.ndarray, f: float = f) -> list[float]:
            return [x[1], -params.a * x[1] + params.b * (u - f)]

        def stop(_t: float, x: np.ndarray) -> float:
            return float(x[1])

        stop.terminal = True  # type: ignore[attr-defined]
        stop.direction = -s  # type: ignore[attr-defined]
        sol = solve_ivp(rhs, [t, t_end], [y, v], events=stop, rtol=1e-12, atol=1e-15)
        y, v = float(sol.y[0, -1]), float(sol.y[1, -1])
        if sol.status == 1:
            t, v = float(sol.t_events[0][0]), 0.0
            y = float(sol.y_events[0][0][0])
        else:
            t = t_end
    return y, v


@pytest.mark.parametrize(
    ("y0", "v0", "u"),
    [
        (0.0, 0.05, -0.5),  # decelerates through zero within the step and reverses
        (0.0, 0.002, 0.05),  # friction stops it, then stiction holds it
        (0.0, 0.0, 0.3),  # breakaway from rest
        (0.0, 0.0, 0.1),  # held by stiction
        (0.0, -0.01, 0.4),  # reverses against asymmetric friction
    ],
)
def test_friction_step_matches_ode_reference(y0: float, v0: float, u: float) -> None:
    params = StageParams(10.0, 5.0, coulomb_pos_v=0.1, coulomb_neg_v=0.13, stiction_pos_v=0.15, stiction_neg_v=0.2)
    plant = MassDamperPlant(params, position_m=y0, velocity_mps=v0)
    plant.step(u, 0.02)
    y_ref, v_ref = _reference(params, y0, v0, u, 0.02)
    assert plant.position_m == pytest.approx(y_ref, abs=1e-11)
    assert plant.velocity_mps == pytest.approx(v_ref, abs=1e-9)


def test_stiction_holds_and_reports_static_friction() -> None:
    plant = MassDamperPlant(StageParams(10, 5, 0.1, 0.1, 0.2, 0.2))
    for _ in range(100):
        plant.step(0.19, 1e-3)
    assert plant.position_m == 0.0 and plant.velocity_mps == 0.0 and plant.friction_v == pytest.approx(0.19)
    plant.step(0.21, 1e-3)
    assert plant.velocity_mps > 0


def test_coulomb_terminal_velocity() -> None:
    # steady state ẏ = b(u − C)/a
    plant = MassDamperPlant(StageParams(10, 5, 0.1, 0.1))
    for _ in range(3000):
        plant.step(1.0, 1e-3)
    assert plant.velocity_mps == pytest.approx(5 * 0.9 / 10, rel=1e-9)


def test_hard_stop_is_inelastic() -> None:
    plant = MassDamperPlant(StageParams(10, 50), limits_m=(-5e-4, 5e-4))
    for _ in range(200):
        plant.step(1.0, 1e-3)
    assert plant.position_m == 5e-4 and plant.velocity_mps == 0.0 and plant.at_limit
    plant.step(-1.0, 1e-3)
    assert plant.position_m < 5e-4 and not plant.at_limit


def test_dual_stage_endpoint_and_coupling() -> None:
    dual = DualStagePlant.build(StageParams(10, 5), StageParams(10, 50), 5e-4)
    dual.step(1.0, 0.5, 1e-3)
    assert dual.endpoint_m == dual.coarse.position_m + dual.fine.position_m
    coupled = DualStagePlant.build(StageParams(10, 5), StageParams(10, 50), 5e-4, coupled=True)
    coupled.step(1.0, 0.5, 1e-3)
    # the fine actuator pushes back on the coarse stage (reaction −u₂)
    assert coupled.coarse.position_m < dual.coarse.position_m
    assert coupled.fine.position_m == dual.fine.position_m


def test_encoder_noise_and_quantisation() -> None:
    enc = Encoder(noise_std_m=1e-6, resolution_m=0.5e-6, rng=np.random.default_rng(1))
    xs = np.array([enc.measure(1e-3) for _ in range(20000)])
    assert abs(xs.mean() - 1e-3) < 5e-8
    assert xs.std() == pytest.approx(1e-6 * math.sqrt(1 + 0.5**2 / 12), rel=0.05)
    np.testing.assert_allclose(np.round(xs / 0.5e-6) * 0.5e-6, xs, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs",
    [{"a": -1.0, "b": 1.0}, {"a": 1.0, "b": 0.0}, {"a": 1.0, "b": 1.0, "coulomb_pos_v": -0.1},
     {"a": 1.0, "b": 1.0, "coulomb_pos_v": 0.2, "stiction_pos_v": 0.1}, {"a": math.nan, "b": 1.0}],
)
def test_bad_params(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        StageParams(**kwargs)


def test_from_h_c_experiment_values() -> None:
    p = StageParams.from_h_c(0.2020, 2.25, 0.11, 0.13)
    assert p.a == pytest.approx(2.25 / 0.2020) and p.b == pytest.approx(1 / 0.2020)
    assert p.h == pytest.approx(0.2020) and p.c == pytest.approx(2.25)


def test_negative_friction_names_its_key() -> None:
    with pytest.raises(ValueError, match="coulomb_neg_v"):
        StageParams(10, 5, 0.1, -0.1)


@pytest.mark.parametrize(("a", "b", "key"), [
    (-1.0, 5.0, "a"), (math.nan, 5.0, "a"), (math.inf, 5.0, "a"), (True, 5.0, "a"), (1e11, 5.0, "a"),
    (10.0, 0.0, "b"), (10.0, -5.0, "b"), (10.0, math.nan, "b"), (10.0, 1e-300, "b"), (10.0, 1e11, "b"),
])
def test_every_ab_type_has_the_one_validation(a: float, b: float, key: str) -> None:
    """Nominal, StageParams, MovePlant and NominalModel validate (a, b) with check_plant_ab alone:
    the same bad pair gives the same message, keyed by the field."""
    from rmtc_hil.core.controllers import NominalModel
    from rmtc_hil.core.moves import MovePlant
    from rmtc_hil.core.plant import Nominal, check_plant_ab

    with pytest.raises(ValueError) as ref:
        check_plant_ab(a, b)
    message = str(ref.value)
    assert message.startswith(f"{key}: ")
    builders = (lambda: Nominal(a, b), lambda: StageParams(a, b), lambda: MovePlant(a, b),
                lambda: NominalModel.of(a, b, 1e-3))
    for build in builders:
        with pytest.raises(ValueError) as info:
            build()
        assert str(info.value) == message

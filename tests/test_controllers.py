"""Control laws: filters, RPC exactness, PTOS continuity, saturation, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rmtc_hil.core.controllers import (
    ControllerGains,
    ControllerKind,
    ErrorRateMode,
    NominalModel,
    PtosParams,
    ReferenceSample,
    make_controller,
    ptos_continuous_set,
    ptos_h1,
    ptos_h2,
    q_text,
)
from rmtc_hil.core.filters import FirstOrderFilter, SecondOrderFilter, VelocityFilter
from rmtc_hil.core.plant import MassDamperPlant, StageParams, zoh_model

T = 1e-3


def test_velocity_filter_matches_eq39() -> None:
    f = VelocityFilter(T, 0.3)
    f.reset(0.0, 0.0)
    xs = [0.0, 1e-3, 3e-3, 6e-3]
    v = 0.0
    prev = 0.0
    for x in xs:
        got = f.step(x)
        v = 0.3 * v + 0.7 * (x - prev) / T
        prev = x
        assert got == pytest.approx(v, rel=1e-15)
    # a ramp converges to its slope
    for k in range(5, 100):
        f.step(k * 1e-3 * 2.0)
    assert f.value == pytest.approx(2.0 / T * 1e-3, rel=1e-9)


def test_q_filter_step_response_and_dc_gain() -> None:
    q = FirstOrderFilter(0.15, 0.85)
    assert q.dc_gain == pytest.approx(1.0)
    for _ in range(400):
        q.step(1.0)
    assert q.value == pytest.approx(1.0, rel=1e-12)
    with pytest.raises(ValueError, match="p:"):
        FirstOrderFilter(0.1, 1.0)


def test_second_order_q_dc_gain_and_lag() -> None:
    """lead: unity DC gain and no DC lag (a ramp is followed with zero steady-state error, where the
    first-order Q lags it by p/(1−p) samples); plain: unity DC gain, twice the first-order lag."""
    p = 0.9
    lead, plain, first = SecondOrderFilter.lead(1.0, p), SecondOrderFilter.plain(1.0, p), FirstOrderFilter(1 - p, p)
    assert lead.dc_gain == pytest.approx(1.0) and plain.dc_gain == pytest.approx(1.0)
    assert (lead.n0, lead.n1) == pytest.approx(((1 - p) * (1 + p), -2 * p * (1 - p)))
    for k in range(2000):
        ramp = 0.01 * k
        yl, yp, yf = lead.step(ramp), plain.step(ramp), first.step(ramp)
    assert ramp - yl == pytest.approx(0.0, abs=1e-9)
    assert ramp - yf == pytest.approx(0.01 * p / (1 - p), rel=1e-9)
    assert ramp - yp == pytest.approx(0.01 * 2 * p / (1 - p), rel=1e-9)
    # reset to a value: at rest there (a constant input value/dc_gain keeps it)
    q = SecondOrderFilter.lead(2.0, 0.8)
    q.reset(0.6)
    assert q.step(0.3) == pytest.approx(0.6, rel=1e-12)
    with pytest.raises(ValueError, match="p:"):
        SecondOrderFilter.plain(1.0, 1.0)


def test_q_order_selects_the_observer_filters() -> None:
    g2 = ControllerGains(q_gain=0.1, q_pole=0.9, q_order=2)
    c = make_controller(ControllerKind.RMTC, a=10.0, b=5.0, period_s=T, gains=g2)
    comp = c.compensator  # type: ignore[union-attr]
    assert isinstance(comp.q_b, SecondOrderFilter) and comp.q_b.n1 < 0.0
    assert isinstance(comp.q_f, SecondOrderFilter) and comp.q_f.n1 == 0.0
    assert comp.q_b.dc_gain == pytest.approx(1.0) and comp.q_f.dc_gain == pytest.approx(1.0)
    c1 = make_controller(ControllerKind.RMTC, a=10.0, b=5.0, period_s=T)
    assert isinstance(c1.compensator.q_b, FirstOrderFilter)  # type: ignore[union-attr]
    assert q_text(0.15, 0.85) == "Q = 0.150/(1 − 0.850 z⁻¹)"
    assert q_text(0.1, 0.9, 2) == "Q_B = (0.190 − 0.180 z⁻¹)/(1 − 0.900 z⁻¹)², Q_F = 0.0100/(1 − 0.900 z⁻¹)²"
    for bad in (0, 3, True, 1.5):
        with pytest.raises(ValueError, match=r"^q_order: must be 1 or 2"):
            ControllerGains(q_order=bad)  # type: ignore[arg-type]


def test_gains_defaults_and_validation() -> None:
    g = ControllerGains()
    assert g.k_p == pytest.approx(8100.0)
    assert g.k_d == pytest.approx(153.0)
    assert g.u_max_v == 1.3
    with pytest.raises(ValueError, match=r"^u_max_v:"):
        ControllerGains(u_max_v=0.0)
    with pytest.raises(ValueError, match=r"^q_pole:"):
        ControllerGains(q_pole=1.2)
    with pytest.raises(ValueError, match=r"^k_p:"):
        ControllerGains(k_p=float("nan"))
    with pytest.raises(ValueError, match=r"^phi_m:"):
        PtosParams(phi_m=-1.0)


def test_nominal_model_pseudo_inverse() -> None:
    m = NominalModel.of(10.0, 5.0, T)
    A, B = zoh_model(10.0, 5.0, T)
    assert m.bp1 * B[0] + m.bp2 * B[1] == pytest.approx(1.0, rel=1e-14)
    # the nominal plant moved by u from x(k−1): the equivalent input recovers u
    x_prev = np.array([0.01, 0.2])
    x = A @ x_prev + B * 0.7
    assert m.equivalent_input(x[0], x[1], x_prev[0], x_prev[1]) == pytest.approx(0.7, rel=1e-9)


@pytest.mark.parametrize("q_order", [1, 2])
@pytest.mark.parametrize("kind", [ControllerKind.RMTC, ControllerKind.PD_PO, ControllerKind.RMTC_FF])
def test_matched_step_disturbance_cancelled_exactly(kind: ControllerKind, q_order: int) -> None:
    """Regulation at rest on the nominal plant with a constant matched input disturbance p and no
    noise: ψ̂ → p and the error → 0 (to rounding), with either Q."""
    a, b, p = 10.0, 5.0, 0.3
    ctrl = make_controller(kind, a=a, b=b, period_s=T, gains=ControllerGains(q_order=q_order))
    plant = MassDamperPlant(StageParams(a, b))
    ctrl.reset(0.0)
    ref = ReferenceSample(0.0, 0.0, 0.0, 0.0, 0.0)
    for k in range(3000):
        o = ctrl.step(k, plant.position_m, ref)
        plant.step(o.u_v, T, p)
    assert o.psi_hat_v == pytest.approx(p, abs=1e-11)
    assert abs(plant.position_m) < 1e-12
    assert abs(o.u_v + p) < 1e-11


def test_pd_alone_leaves_static_error() -> None:
    ctrl = make_controller(ControllerKind.PD, a=10.0, b=5.0, period_s=T)
    plant = MassDamperPlant(StageParams(10.0, 5.0))
    ctrl.reset(0.0)
    ref = ReferenceSample()
    for k in range(3000):
        o = ctrl.step(k, plant.position_m, ref)
        plant.step(o.u_v, T, 0.3)
    assert plant.position_m == pytest.approx(0.3 / 8100.0, rel=1e-6)


def test_feedforward_is_exact_for_nominal_plant() -> None:
    """B⁺(x_d(k+1) − A x_d(k)) reproduces the bang-bang input away from the switching sample."""
    from rmtc_hil.core.trajectory import plan

    tr = plan(10.0, 5.0, 0.1)
    m = NominalModel.of(10.0, 5.0, T)
    t = np.arange(400) * T
    y, v, _ = tr.sample(t)
    ud = [m.equivalent_input(y[k + 1], v[k + 1], y[k], v[k]) for k in range(399)]
    nominal = tr.nominal_input(t[:-1] + T / 2)
    ks = int(tr.t_s / T)
    for k in range(399):
        if k != ks and k != int(tr.t_f / T):
            assert ud[k] == pytest.approx(nominal[k], abs=1e-6)


def test_ptos_continuity_derived_set() -> None:
    a, b, yl = 10.0, 5.0, 0.1e-3
    v_l, k1, phi = ptos_continuous_set(a, b, yl)
    # closed form of the brief
    assert v_l == pytest.approx((a * yl + math.sqrt(a * a * yl * yl + 4 * b * yl)) / 2)
    assert k1 == pytest.approx(v_l / (b + a * v_l))
    assert phi == pytest.approx(yl - v_l / a + b / a**2 * math.log(1 + a * v_l / b), rel=1e-9)
    # h1 = h2 (= 0) at (e, x2) = (y_l, v_l) and equal slope in x2 (∂/∂e is −1 for both)
    assert ptos_h1(yl, v_l, a, b, phi) == pytest.approx(ptos_h2(yl, v_l, k1), abs=1e-15)
    assert ptos_h2(yl, v_l, k1) == pytest.approx(0.0, abs=1e-15)
    eps = 1e-9
    d1 = (ptos_h1(yl, v_l + eps, a, b, phi) - ptos_h1(yl, v_l - eps, a, b, phi)) / (2 * eps)
    assert d1 == pytest.approx(k1, rel=1e-5)
    p = PtosParams.continuous(a, b, yl)
    assert (p.phi_m, p.k1_s) == (phi, k1)


def test_ptos_printed_set_is_not_continuous() -> None:
    a, b = 10.0, 5.0
    p = PtosParams()
    # with the printed (Φ, k1) the two branches disagree at the boundary on the h2 = 0 line
    x2 = p.y_l_m / p.k1_s
    assert ptos_h2(p.y_l_m, x2, p.k1_s) == pytest.approx(0.0, abs=1e-18)
    assert abs(ptos_h1(p.y_l_m, x2, a, b, p.phi_m)) > 1e-4
    d1 = (ptos_h1(p.y_l_m, x2 + 1e-9, a, b, p.phi_m) - ptos_h1(p.y_l_m, x2 - 1e-9, a, b, p.phi_m)) / 2e-9
    assert abs(d1 - p.k1_s) > 0.01


def test_ptos_h1_is_zero_on_the_switching_curve() -> None:
    """h1 = h + sgn(x2)Φ: on the deceleration arc (h = 0) the law outputs exactly −1."""
    a, b, phi = 10.0, 5.0, 0.5e-3
    for v in (0.05, 0.2, 0.4):
        e = v / a - b / a**2 * math.log1p(a * v / b)  # h = 0 ⇔ e = x2/a − (b/a²)ln(1 + a x2/b)
        assert ptos_h1(e, v, a, b, phi) == pytest.approx(phi, rel=1e-9)


@pytest.mark.parametrize("kind", list(ControllerKind))
def test_output_always_saturated(kind: ControllerKind) -> None:
    ctrl = make_controller(kind, a=10.0, b=5.0, period_s=T)
    ctrl.reset(0.0, 0.1)
    rng = np.random.default_rng(1)
    ref = ReferenceSample()
    umax = 1.3
    for k in range(2000):
        y = float(rng.normal(0.0, 0.05))
        ref.set(float(rng.normal(0, 0.05)), float(rng.normal(0, 1)), 0.0, float(rng.normal(0, 0.05)), 0.0)
        o = ctrl.step(k, y, ref, float(rng.normal(0, 2)))
        assert abs(o.u_v) <= umax + 1e-15


def test_array_and_scalar_paths_agree() -> None:
    """The same controller code steps an array of runs; each column equals the scalar run."""
    rng = np.random.default_rng(3)
    meas = rng.normal(0, 1e-4, size=(200, 3))
    refs = rng.normal(0, 1e-4, size=(201,))
    for kind in ControllerKind:
        c_arr = make_controller(kind, a=10.0, b=5.0, period_s=T)
        c_arr.reset(np.zeros(3), 1e-4)
        outs = np.zeros((200, 3))
        ref = ReferenceSample()
        for k in range(200):
            ref.set(float(refs[k]), 0.01, 0.0, float(refs[k + 1]), 0.01)
            outs[k] = c_arr.step(k, meas[k], ref).u_v
        for j in range(3):
            c = make_controller(kind, a=10.0, b=5.0, period_s=T)
            c.reset(0.0, 1e-4)
            for k in range(200):
                ref.set(float(refs[k]), 0.01, 0.0, float(refs[k + 1]), 0.01)
                assert c.step(k, float(meas[k, j]), ref).u_v == pytest.approx(outs[k, j], abs=1e-13)


def test_error_rate_modes_differ_and_are_named() -> None:
    assert {m.value for m in ErrorRateMode} == {"filtered-difference", "reference-minus-estimate"}
    assert ControllerKind("rmtc-ff").label.startswith("RMTC-FF")


def test_input_delay_observer_uses_the_applied_input() -> None:
    """With a one-sample computation delay the PO must pair x(k) − A x(k−1) with the input that was
    applied over [k−1, k): the matched disturbance is still cancelled exactly. (Softer gains: with
    the paper's K_P = 90², K_D = 153 even plain PD limit-cycles under a one-sample delay.)"""
    a, b, p = 10.0, 5.0, -0.2
    ctrl = make_controller(ControllerKind.PD_PO, a=a, b=b, period_s=T, input_delay_samples=1,
                           gains=ControllerGains(k_p=2000.0, k_d=40.0))
    plant = MassDamperPlant(StageParams(a, b))
    ctrl.reset(0.0)
    ref = ReferenceSample()
    pending = 0.0
    for k in range(4000):
        o = ctrl.step(k, plant.position_m, ref)
        plant.step(pending, T, p)
        pending = o.u_v
    assert o.psi_hat_v == pytest.approx(p, abs=1e-10)
    assert abs(plant.position_m) < 1e-11

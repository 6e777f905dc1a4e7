"""Control laws: filters, RPC exactness, PTOS continuity, saturation, validation."""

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
    PerturbationCompensator,
    PtosController,
    PtosParams,
    ReferenceSample,
    TrackingController,
    make_controller,
    make_predictor,
    ptos_continuous_set,
    ptos_h1,
    ptos_h2,
    q_text,
    velocity_filter_lag_s,
)
from rmtc_hil.core.filters import FirstOrderFilter, SecondOrderFilter, VelocityFilter
from rmtc_hil.core.plant import MassDamperPlant, StageParams, zoh_model
from rmtc_hil.core.timing import DriveTiming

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


# ------------------------------------------------------------------ an independent implementation
# (what tools/mutation.sh found unchecked: the laws were checked by their properties, not step by
# step. The reference below is written from the module docstring's equations, with the ZOH model in
# closed form; docs/testing.md, "Mutation score")


def _zoh_closed_form(a: float, b: float, period: float) -> tuple[float, float, float, float]:
    """(a12, a22, b1, b2) of x(k+1) = A·x(k) + B·u(k) for ÿ + aẏ = b·u."""
    e = math.exp(-a * period)
    a12 = (1.0 - e) / a
    return a12, e, b * (period - a12) / a, b * a12


class _RefTracking:
    """pd, pd-po, rmtc, rmtc-ff with Q of order 1 and a whole-period delay of ``delay`` samples in
    the observers (the delay-unaware law)."""

    def __init__(self, kind: ControllerKind, g: ControllerGains, a: float, b: float, delay: int, y0: float) -> None:
        self.kind, self.g, self.delay = kind, g, delay
        a12, a22, b1, b2 = _zoh_closed_form(a, b, T)
        nb = b1 * b1 + b2 * b2
        self.m = (a12, a22, b1 / nb, b2 / nb)
        self.y_prev, self.v = y0, 0.0  # filter (39) of the measurement, reset at rest at y0
        self.e_prev, self.edot = 0.0, 0.0  # filter (39) of the error, reset at 0
        self.r_prev, self.r_v = y0, 0.0  # filter (39) of the reference (rmtc-ff's aided observer)
        self.q_b = self.q_f = self.psi_f_prev = 0.0
        self.x1p, self.x2p, self.xd1p, self.xd2p = y0, 0.0, y0, 0.0
        self.hist = [0.0] * (delay + 1)  # hist[i]: the command computed i + 1 steps ago

    def _eq(self, x1: float, x2: float, x1p: float, x2p: float) -> float:
        a12, a22, bp1, bp2 = self.m
        return bp1 * (x1 - x1p - a12 * x2p) + bp2 * (x2 - a22 * x2p)

    def step(self, y: float, ry: float, rv: float, ry1: float, rv1: float, extra: float) -> dict[str, float]:
        g, w, kind = self.g, self.g.velocity_filter_w, self.kind
        self.v = w * self.v + (1 - w) * (y - self.y_prev) / T
        self.y_prev = y
        e = ry - y
        if g.error_rate is ErrorRateMode.FILTERED_DIFFERENCE:
            self.edot = w * self.edot + (1 - w) * (e - self.e_prev) / T
            self.e_prev = e
            edot = self.edot
        else:
            edot = rv - self.v
        mu = g.k_p * e + g.k_d * edot
        u = mu + extra
        u_ff = psi = 0.0
        if kind is ControllerKind.RMTC_FF:
            u_ff = self._eq(ry1, rv1, ry, rv)
            u += u_ff
        if kind is not ControllerKind.PD:
            x2 = self.v
            if kind is ControllerKind.RMTC_FF and g.ff_reference_aided_observer:
                self.r_v = w * self.r_v + (1 - w) * (ry - self.r_prev) / T
                self.r_prev = ry
                x2 = self.v + (rv - self.r_v)
            u_prev = self.hist[self.delay]
            self.q_b = g.q_pole * self.q_b + g.q_gain * (self._eq(y, x2, self.x1p, self.x2p) - u_prev)
            psi = self.q_b
            if kind is ControllerKind.RMTC or (kind is ControllerKind.RMTC_FF and g.ff_keeps_rpc_feedforward):
                self.q_f = g.q_pole * self.q_f + g.q_gain * (self._eq(ry, rv, self.xd1p, self.xd2p) - u_prev)
                psi += self.q_f - self.psi_f_prev
                self.psi_f_prev = self.q_f
            self.x1p, self.x2p, self.xd1p, self.xd2p = y, x2, ry, rv
            u -= psi
        u_sat = min(max(u, -g.u_max_v), g.u_max_v)
        self.hist = [u_sat, *self.hist[:-1]]
        return {"u_v": u_sat, "u_feedback_v": mu, "psi_hat_v": psi, "u_ff_v": u_ff, "u_nmc_v": extra, "error_m": e,
                "error_rate_mps": edot, "velocity_mps": self.v}


_OUT_FIELDS = ("u_v", "u_feedback_v", "psi_hat_v", "u_ff_v", "u_nmc_v", "error_m", "error_rate_mps", "velocity_mps")
#: absolute tolerances: rounding of sums whose terms are ~1 V, ~1e-4 m, ~0.1 m/s (1e-12 of each)
_OUT_ABS = {"u_v": 1e-12, "u_feedback_v": 1e-12, "psi_hat_v": 1e-12, "u_ff_v": 1e-12, "u_nmc_v": 0.0, "error_m": 1e-16,
            "error_rate_mps": 1e-13, "velocity_mps": 1e-13}


@pytest.mark.parametrize("delay", [0, 1, 2])
@pytest.mark.parametrize("rate", list(ErrorRateMode))
@pytest.mark.parametrize(
    ("kind", "extra_gains"),
    [(ControllerKind.PD, {}), (ControllerKind.PD_PO, {}), (ControllerKind.RMTC, {}), (ControllerKind.RMTC_FF, {}),
     (ControllerKind.RMTC_FF, {"ff_keeps_rpc_feedforward": True, "ff_reference_aided_observer": False})],
)
def test_tracking_laws_step_by_step(kind: ControllerKind, extra_gains: dict[str, bool], rate: ErrorRateMode,
                                    delay: int) -> None:
    """Every output of every step equals the independent implementation (to 1e-12 of the terms' scale:
    rounding of the same sums in a different order), through saturation, an extra input and a reset away from
    0; the commands recorded as sent (``record_sent``) are the ones the observers use."""
    a, b, y0 = 8.0, 4.0, 0.02
    g = ControllerGains(k_p=3000.0, k_d=60.0, u_max_v=1.1, q_gain=0.2, q_pole=0.8, velocity_filter_w=0.4,
                        error_rate=rate, delay_compensation=False, **extra_gains)
    ctrl = TrackingController(kind, NominalModel.of(a, b, T), g, input_delay_samples=delay)
    assert ctrl.predictor is None and ctrl.kind is kind and ctrl.timing.input_delay_samples == delay
    ctrl.reset(y0)
    ref_law = _RefTracking(kind, g, a, b, delay, y0)
    rng = np.random.default_rng(11)
    ref = ReferenceSample()
    saturated = 0
    for k in range(60):
        y = y0 + 1e-4 * math.sin(0.3 * k) + float(rng.normal(0.0, 2e-5))
        ry, rv = y0 + 2e-4 * math.sin(0.2 * k), 0.04 * math.cos(0.2 * k)
        ry1, rv1 = y0 + 2e-4 * math.sin(0.2 * (k + 1)), 0.04 * math.cos(0.2 * (k + 1))
        extra = float(rng.normal(0.0, 0.3))
        o = ctrl.step(k, y, ref.set(ry, rv, 0.0, ry1, rv1), extra)
        want = ref_law.step(y, ry, rv, ry1, rv1, extra)
        for name in _OUT_FIELDS:
            assert getattr(o, name) == pytest.approx(want[name], rel=1e-12, abs=_OUT_ABS[name]), (k, name)
        saturated += abs(o.u_v) == g.u_max_v
        if k % 7 == 3 and kind is not ControllerKind.PD:  # the supervisor sent something else
            sent = 0.5 * o.u_v
            ctrl.record_sent(sent)
            ref_law.hist[0] = sent
    assert 0 < saturated < 60


def test_a_new_tracking_controller_starts_at_rest_at_zero() -> None:
    """Without reset: at rest at 0, no delay (the defaults of TrackingController and the compensator)."""
    g = ControllerGains(delay_compensation=False)
    ctrl = TrackingController(ControllerKind.RMTC, NominalModel.of(10.0, 5.0, T), g)
    assert ctrl.timing.input_delay_samples == 0
    ref_law = _RefTracking(ControllerKind.RMTC, g, 10.0, 5.0, 0, 0.0)
    for k, y in enumerate((1e-5, 3e-5, 2e-5)):
        o = ctrl.step(k, y, ReferenceSample(1e-4, 0.01, 0.0, 1.1e-4, 0.01))
        want = ref_law.step(y, 1e-4, 0.01, 1.1e-4, 0.01, 0.0)
        for n in _OUT_FIELDS:
            assert getattr(o, n) == pytest.approx(want[n], rel=1e-12, abs=_OUT_ABS[n]), (k, n)
    comp = PerturbationCompensator(NominalModel.of(10.0, 5.0, T), 0.15, 0.85, feedforward=False)
    assert comp.delay == 0 and isinstance(comp.q_b, FirstOrderFilter) and comp.value == 0.0
    psi = comp.estimate(1e-6, 0.0, 0.0, 0.0)  # from rest at 0: B⁺(x − A·0) − 0, through Q
    m = NominalModel.of(10.0, 5.0, T)
    assert psi == comp.value == pytest.approx(0.15 * m.bp1 * 1e-6, rel=1e-12, abs=0.0)


def test_reference_sample_defaults_and_shifts() -> None:
    r = ReferenceSample()
    assert [getattr(r, n) for n in ReferenceSample.__slots__] == [0.0] * len(ReferenceSample.__slots__)
    r.set(1.0, 2.0, 3.0, 4.0, 5.0)
    assert (r.y_lead, r.v_lead, r.y_lead_next, r.v_lead_next, r.y_obs, r.v_obs, r.a) == (1.0, 2.0, 4.0, 5.0, 1.0, 2.0,
                                                                                         3.0)
    r.set_shifted(6.0, 7.0, 8.0, 9.0, 10.0, 11.0)
    assert (r.y, r.v, r.y_next, r.v_next) == (1.0, 2.0, 4.0, 5.0)
    assert (r.y_lead, r.v_lead, r.y_lead_next, r.v_lead_next, r.y_obs, r.v_obs) == (6.0, 7.0, 8.0, 9.0, 10.0, 11.0)


def test_velocity_filter_lag_is_that_of_filter_39() -> None:
    """On a parabola y = t², (39) settles to ẏ(t − lag) exactly: the backward difference lags by T/2,
    the pole by T·w/(1 − w)."""
    for w in (0.0, 0.3, 0.6):
        f = VelocityFilter(T, w)
        f.reset(0.0, 0.0)
        for k in range(1, 400):
            v = f.step((k * T) ** 2)
        assert v == pytest.approx(2.0 * (399 * T - velocity_filter_lag_s(T, w)), rel=1e-9, abs=0.0)
        assert velocity_filter_lag_s(T, w) == pytest.approx(T * (0.5 + w / (1.0 - w)), rel=1e-15, abs=0.0)


def test_make_predictor_and_make_controller_pass_their_arguments() -> None:
    m = NominalModel.of(10.0, 5.0, T)
    tm = DriveTiming(input_delay_samples=1)
    assert make_predictor(m, tm, False) is None and make_predictor(m, DriveTiming(), True) is None
    p = make_predictor(m, tm, True)
    assert p is not None and (p._a, p._b, p.velocity_lag_s) == (10.0, 5.0, velocity_filter_lag_s(T, 0.3))
    p6 = make_predictor(m, tm, True, 0.6)
    assert p6 is not None and p6.velocity_lag_s == velocity_filter_lag_s(T, 0.6)
    c = make_controller(ControllerKind.RMTC, a=10.0, b=5.0, period_s=T, timing=tm)
    assert isinstance(c, TrackingController) and c.timing is tm and c.predictor is not None
    assert c.predictor.velocity_lag_s == velocity_filter_lag_s(T, 0.3)
    c2 = make_controller(ControllerKind.PD_PO, a=10.0, b=5.0, period_s=T, input_delay_samples=2,
                         gains=ControllerGains(velocity_filter_w=0.5))
    assert c2.timing.input_delay_samples == 2 and c2.predictor is not None
    assert c2.predictor.velocity_lag_s == velocity_filter_lag_s(T, 0.5)
    pp = PtosParams(y_l_m=2e-4)
    assert make_controller(ControllerKind.PTOS, a=10.0, b=5.0, period_s=T, ptos=pp).params is pp
    assert (m.b1, m.b2) == pytest.approx(_zoh_closed_form(10.0, 5.0, T)[2:], rel=1e-9, abs=0.0)  # T − a12: cancellation


def test_record_sent_reaches_the_predictor() -> None:
    """With a delaying timing the sent command goes to the predictor's history: recording the command
    the law computed changes nothing, recording another changes the next step."""
    def run(scale: float | None) -> list[float]:
        c = make_controller(ControllerKind.RMTC, a=10.0, b=5.0, period_s=T, timing=DriveTiming(input_delay_samples=1))
        c.reset(0.0)
        out = []
        for k in range(20):
            o = c.step(k, 1e-5 * k, ReferenceSample(2e-5 * k, 0.02, 0.0, 2e-5 * (k + 1), 0.02))
            out.append(o.u_v)
            if scale is not None:
                c.record_sent(o.u_v * scale)
        return out
    assert run(None) == run(1.0)
    assert run(0.5)[2:] != pytest.approx(run(1.0)[2:], rel=1e-6, abs=0.0)


def test_predicted_law_reports_its_parts() -> None:
    """The delay-aware law: u = clip(μ + u_ff − ψ̂ + extra) with μ = K_P·e + K_D·ė, every part reported."""
    g = ControllerGains()
    for kind in (ControllerKind.RMTC, ControllerKind.RMTC_FF, ControllerKind.PD):
        c = make_controller(kind, a=10.0, b=5.0, period_s=T, timing=DriveTiming(input_delay_samples=1), gains=g)
        c.reset(0.0)
        for k in range(30):
            o = c.step(k, 1e-5 * k, ReferenceSample(2e-5 * k, 0.02, 0.0, 2e-5 * (k + 1), 0.02), 0.01 * (k % 3))
            assert o.u_feedback_v == pytest.approx(g.k_p * o.error_m + g.k_d * o.error_rate_mps, rel=1e-12, abs=0.0)
            total = o.u_feedback_v + o.u_ff_v - o.psi_hat_v + o.u_nmc_v
            assert o.u_nmc_v == 0.01 * (k % 3)
            assert o.u_v == pytest.approx(min(max(total, -1.3), 1.3), rel=1e-12, abs=0.0)
            assert o.velocity_mps == pytest.approx(c.velocity.value, rel=1e-15, abs=0.0)
            if kind is ControllerKind.RMTC_FF:
                m = c.model  # type: ignore[union-attr]
                u_d = m.equivalent_input(2e-5 * (k + 1), 0.02, 2e-5 * k, 0.02)
                assert o.u_ff_v == pytest.approx(u_d, rel=1e-9, abs=0.0)


# ------------------------------------------------------------------ the delay-aware law, step by step
# (what tools/mutation.sh found unchecked: the predictor path of the tracking law was checked through
# its parts only; docs/testing.md, "Mutation score"). The reference is written from the docstrings of
# this module and of core.predictor, for a drive without a torque lag: the plant's exact discretisation
# over any interval h in closed form, the commands' set-point changes as break-points.


def _phi_gamma(a: float, b: float, h: float) -> tuple[float, float, float, float]:
    """(Φ12, Φ22, Γ1, Γ2) of the plant ÿ + aẏ = b·u over h with u held: x(h) = Φ·x(0) + Γ·u."""
    x = a * h
    assert 0.0 <= x < 0.1
    # 1 − e^{−x} and x − 1 + e^{−x} by their series (no cancellation)
    s1 = s2 = 0.0
    term = -1.0
    for n in range(1, 12):
        term *= -x / n  # (−1)^(n+1) x^n / n!
        s1 += term
        if n >= 2:
            s2 -= term
    return s1 / a, 1.0 - s1, b * s2 / (a * a), b * s1 / a


class _RefPredictedTracking:
    """pd, pd-po, rmtc, rmtc-ff with Q of order 1, delay-aware for a drive that applies u(k) from
    t_k + (d + f)·T (no lag) and samples the position ``age`` before t_k:

    - velocity (39) of the sample, moved forward by δ = T(1/2 + w/(1−w)) along the model:
      x2 + δ·(b·(ū + ψ̂) − a·x2), ū the observers' u(k−1);
    - ū = B⁺Δ(k−1), Δ(k−1) the state increment the commands in force over [t_k − T − age, t_k − age)
      cause from rest (B the ZOH input of (37) over T, B⁺ = Bᵀ/(BᵀB));
    - ŷ, v̂ = the state at t_k + L, L = (d + f)·T, from the sample at t_k − age under the commands in
      force and a constant input disturbance ψ̂ (ψ̂ = 0 for pd);
    - ψ̂_B(k) = Q[B⁺(x(k) − A·x(k−1)) − ū] (x2 the observer's velocity: reference-aided for rmtc-ff);
      the RPC's ψ̂_F(k) = Q[B⁺(x_d(t_k + L) − A·x_d(t_{k−1} + L)) − u(k−1) as sent];
    - e = y_d(t_k + L) − ŷ, ė = ẏ_d(t_k + L) − v̂, u = clip(K_P·e + K_D·ė + u_ff − ψ̂ + extra, ±u_max),
      u_ff = B⁺(x_d(t_k + L + T) − A·x_d(t_k + L))."""

    def __init__(self, kind: ControllerKind, g: ControllerGains, a: float, b: float, d: int, f: float, age: float,
                 y0: float) -> None:
        self.kind, self.g, self.a, self.b, self.d, self.f, self.age = kind, g, a, b, d, f, age
        self.lead = (d + f) * T
        w = g.velocity_filter_w
        self.delta = T * (0.5 + w / (1.0 - w))
        a12, a22, b1, b2 = _phi_gamma(a, b, T)
        nb = b1 * b1 + b2 * b2
        self.m = (a12, a22, b1 / nb, b2 / nb)
        self.u: list[float] = []  # every command so far, as sent: u[j] = u(j)
        self.k = 0
        self.y_prev, self.v = y0, 0.0  # filter (39) of the measurement, at rest at y0
        self.r_prev, self.r_v = y0, 0.0  # filter (39) of the reference at the sample instant
        self.q_b = self.q_f = self.psi_f_prev = 0.0
        self.x1p, self.x2p, self.xd1p, self.xd2p = y0, 0.0, y0, 0.0

    def _eq(self, x1: float, x2: float, x1p: float, x2p: float) -> float:
        a12, a22, bp1, bp2 = self.m
        return bp1 * (x1 - x1p - a12 * x2p) + bp2 * (x2 - a22 * x2p)

    def _cmd(self, j: int) -> float:
        """u(k + j): 0 before the first step; never one not yet computed."""
        n = self.k + j
        assert n < self.k
        return self.u[n] if n >= 0 else 0.0

    def _propagate(self, r0: float, r1: float, y: float, v: float) -> tuple[float, float]:
        """The state at t_k + r1 from (y, v) at t_k + r0 under the commands in force (u(k + j) from
        t_k + (j + d)·T + f·T)."""
        t0 = r0
        while t0 < r1 - 1e-15:
            j = math.floor((t0 - self.lead) / T + 1e-9)
            t1 = min(r1, (j + 1) * T + self.lead)
            p12, p22, g1, g2 = _phi_gamma(self.a, self.b, t1 - t0)
            u = self._cmd(j)
            y, v = y + p12 * v + g1 * u, p22 * v + g2 * u
            t0 = t1
        return y, v

    def step(self, y: float, r: dict[str, tuple[float, float]], extra: float) -> dict[str, float]:
        g, w, kind = self.g, self.g.velocity_filter_w, self.kind
        self.v = w * self.v + (1 - w) * (y - self.y_prev) / T
        self.y_prev = y
        dy, dv = self._propagate(-T - self.age, -self.age, 0.0, 0.0)
        _, _, bp1, bp2 = self.m
        u_bar = bp1 * dy + bp2 * dv
        psi = 0.0
        if kind is not ControllerKind.PD:
            x2 = self.v
            if kind is ControllerKind.RMTC_FF and g.ff_reference_aided_observer:
                ry_o, rv_o = r["obs"]
                self.r_v = w * self.r_v + (1 - w) * (ry_o - self.r_prev) / T
                self.r_prev = ry_o
                x2 = self.v + (rv_o - self.r_v)
            self.q_b = g.q_pole * self.q_b + g.q_gain * (self._eq(y, x2, self.x1p, self.x2p) - u_bar)
            psi = self.q_b
            self.x1p, self.x2p = y, x2
            if kind is ControllerKind.RMTC or (kind is ControllerKind.RMTC_FF and g.ff_keeps_rpc_feedforward):
                ry_l, rv_l = r["lead"]
                self.q_f = g.q_pole * self.q_f + g.q_gain * (self._eq(ry_l, rv_l, self.xd1p, self.xd2p)
                                                             - self._cmd(-1))
                psi += self.q_f - self.psi_f_prev
                self.psi_f_prev = self.q_f
                self.xd1p, self.xd2p = ry_l, rv_l
        v0 = self.v + self.delta * (self.b * (u_bar + psi) - self.a * self.v)
        y_hat, v_hat = self._propagate(-self.age, self.lead, y, v0)
        _, _, g1, g2 = _phi_gamma(self.a, self.b, self.age + self.lead)  # the constant ψ̂ over the horizon
        y_hat, v_hat = y_hat + g1 * psi, v_hat + g2 * psi
        ry, rv = r["lead"]
        e, edot = ry - y_hat, rv - v_hat
        mu = g.k_p * e + g.k_d * edot
        u_ff = self._eq(*r["lead_next"], ry, rv) if kind is ControllerKind.RMTC_FF else 0.0
        u = min(max(mu + u_ff - psi + extra, -g.u_max_v), g.u_max_v)
        self.u.append(u)
        self.k += 1
        return {"u_v": u, "u_feedback_v": mu, "psi_hat_v": psi, "u_ff_v": u_ff, "u_nmc_v": extra, "error_m": e,
                "error_rate_mps": edot, "velocity_mps": self.v}


@pytest.mark.parametrize(
    ("d", "f", "offset_of_t"), [(1, 0.0, 0.0), (2, 0.0, 0.0), (1, 0.35, 0.6), (0, 0.7, 0.45)],
)
@pytest.mark.parametrize("rate", list(ErrorRateMode))
@pytest.mark.parametrize(
    ("kind", "extra_gains"),
    [(ControllerKind.PD, {}), (ControllerKind.PD_PO, {}), (ControllerKind.RMTC, {}), (ControllerKind.RMTC_FF, {}),
     (ControllerKind.RMTC_FF, {"ff_keeps_rpc_feedforward": True, "ff_reference_aided_observer": False}),
     (ControllerKind.RMTC_FF, {"ff_keeps_rpc_feedforward": True})],
)
def test_predicted_tracking_laws_step_by_step(kind: ControllerKind, extra_gains: dict[str, bool],
                                              rate: ErrorRateMode, d: int, f: float, offset_of_t: float) -> None:
    """The delay-aware law (delay_compensation, a delaying timing): every output of every step of a move
    equals the independent implementation above (1e-12 of the terms' scale: rounding), through
    saturation, an extra input and a reset away from 0, with the supervisor sending a clamped command
    on some steps (``record_sent``: the observers' u(k−1) as applied and as sent, and the prediction,
    then use the clamped one)."""
    a, b, y0, dist = 8.0, 4.0, 0.02, 3e-3
    g = ControllerGains(k_p=3000.0, k_d=60.0, u_max_v=1.1, q_gain=0.2, q_pole=0.8, velocity_filter_w=0.4,
                        error_rate=rate, **extra_gains)
    tm = DriveTiming(input_delay_samples=d, input_delay_fraction=f, encoder_offset_s=offset_of_t * T)
    ctrl = TrackingController(kind, NominalModel.of(a, b, T), g, timing=tm)
    assert ctrl.predictor is not None and ctrl.timing is tm
    lead, age = (d + f) * T, offset_of_t * T
    assert ctrl.reference_offsets_s == pytest.approx((lead, -age), rel=1e-15, abs=1e-18)
    ctrl.reset(y0)
    ref_law = _RefPredictedTracking(kind, g, a, b, d, f, age, y0)
    t_f = 0.05

    def xd(t: float) -> tuple[float, float]:
        """The move: y0 → y0 + dist along 1 − cos over t_f, at rest outside."""
        s = min(max(t, 0.0), t_f)
        return y0 + 0.5 * dist * (1.0 - math.cos(math.pi * s / t_f)), 0.5 * dist * math.pi / t_f * (
            math.sin(math.pi * s / t_f))

    rng = np.random.default_rng(5)
    ref = ReferenceSample()
    saturated = clamped = 0
    n = 80
    for k in range(n):
        t = k * T
        y = xd(t - 3e-3)[0] + float(rng.normal(0.0, 2e-6))
        r = {"now": xd(t), "next": xd(t + T), "lead": xd(t + lead), "lead_next": xd(t + lead + T), "obs": xd(t - age)}
        ref.set(*r["now"], 0.0, *r["next"]).set_shifted(*r["lead"], *r["lead_next"], *r["obs"])
        extra = float(rng.normal(0.0, 0.2))
        o = ctrl.step(k, y, ref, extra)
        want = ref_law.step(y, r, extra)
        for name in _OUT_FIELDS:
            assert getattr(o, name) == pytest.approx(want[name], rel=1e-12, abs=_OUT_ABS[name]), (k, name)
        saturated += abs(o.u_v) == g.u_max_v
        sent = min(max(o.u_v, -0.6), 0.6)  # the supervisor's clamp
        if k % 3 != 0 and sent != o.u_v:
            ctrl.record_sent(sent)
            ref_law.u[-1] = sent
            clamped += 1
    assert 0 < saturated < n and clamped >= 5


@pytest.mark.parametrize("kind", [ControllerKind.PTOS, ControllerKind.PTOS_CONTINUOUS])
def test_ptos_step_by_step(kind: ControllerKind) -> None:
    """PTOS (35)–(36) against the equations: h* = h1 where |e| > y_l (with sgn(0) = 0), h2 inside,
    u = clip(−u_scale·sat(h*/Φ) + extra, ±u_max); every output; both branches, both saturations."""
    a, b, target, y0 = 8.0, 4.0, 1.5e-3, 0.0
    p = PtosParams(y_l_m=2e-4, phi_m=4e-4, k1_s=0.03, u_scale_v=1.1, u_max_v=1.25, velocity_filter_w=0.2)
    ctrl = PtosController(kind, a, b, T, p)
    assert ctrl.kind is kind and ctrl.params is p
    ctrl.reset(y0, target)
    rng = np.random.default_rng(5)
    y_prev, v = y0, 0.0
    seen = set()
    for k in range(120):
        y = target - 1.5e-3 * math.cos(0.05 * k) * math.exp(-0.02 * k) if k else y0
        extra = float(rng.normal(0.0, 0.2))
        o = ctrl.step(k, y, None, extra)
        v = 0.2 * v + 0.8 * (y - y_prev) / T
        y_prev = y
        e = target - y
        if abs(e) > p.y_l_m:
            s = (v > 0) - (v < 0)
            h = -e - s * ((b / a**2) * math.log1p(a * abs(v) / b) - p.phi_m) + v / a
        else:
            h = -e + p.k1_s * v
        u_fb = -p.u_scale_v * min(max(h / p.phi_m, -1.0), 1.0)
        u = min(max(u_fb + extra, -p.u_max_v), p.u_max_v)
        assert (o.u_v, o.u_feedback_v, o.u_nmc_v, o.error_m, o.error_rate_mps, o.velocity_mps) == pytest.approx(
            (u, u_fb, extra, e, -v, v), rel=1e-9, abs=1e-15), k
        seen.add(("curve" if abs(e) > p.y_l_m else "linear", abs(u_fb) == p.u_scale_v, abs(u) == p.u_max_v))
    assert {s[0] for s in seen} == {"curve", "linear"} and {s[1] for s in seen} == {True, False}
    assert {s[2] for s in seen} == {True, False}


def test_ptos_defaults_reset_and_parameter_sets() -> None:
    a, b = 10.0, 5.0
    assert PtosController(ControllerKind.PTOS, a, b, T).params == PtosParams()
    assert PtosController(ControllerKind.PTOS_CONTINUOUS, a, b, T).params == PtosParams.continuous(a, b)
    c = PtosParams.continuous(a, b)
    assert c.y_l_m == 1e-4
    assert (c.phi_m, c.k1_s) == pytest.approx(ptos_continuous_set(a, b, 1e-4)[2:0:-1], rel=1e-15, abs=0.0)
    c2 = PtosParams.continuous(a, b, 2e-4, u_max_v=1.0)
    assert c2.y_l_m == 2e-4 and c2.u_max_v == 1.0 and c2.phi_m == ptos_continuous_set(a, b, 2e-4)[2]
    ctrl = PtosController(ControllerKind.PTOS, a, b, T)  # no reset: at rest at 0, target 0
    o = ctrl.step(0, 0.0)
    assert (ctrl.target, o.u_v, o.velocity_mps) == (0.0, 0.0, 0.0)
    ctrl.reset(0.01)  # no target: the position itself
    assert ctrl.target == 0.01 and ctrl.step(0, 0.01).u_v == 0.0
    ctrl.reset(0.01, 0.02)
    assert ctrl.target == 0.02
    # at rest 0.1 mm short of a target inside y_l: h2 = −e, u = −u_scale·sat(−e/Φ) = +0.2 (Φ 0.5 mm)
    ctrl.reset(0.0, 0.0001)
    assert ctrl.step(0, 0.0).u_v == pytest.approx(0.2, rel=1e-12, abs=0.0)


@pytest.mark.parametrize("x2", [-0.3, 0.0, 0.2])
def test_ptos_h1_sign_of_the_velocity(x2: float) -> None:
    a, b, phi, e = 10.0, 5.0, 5e-4, 2e-3
    s = 0.0 if x2 == 0.0 else math.copysign(1.0, x2)
    want = -e - s * ((b / a**2) * math.log1p(a * abs(x2) / b) - phi) + x2 / a
    assert ptos_h1(e, x2, a, b, phi) == pytest.approx(want, rel=1e-14, abs=0.0)


def test_ptos_continuous_set_for_a_slow_plant() -> None:
    """x = a·v_l/b below 1e-3 (the series branch of Φ): Φ = y_l − [v_l/a − (b/a²)ln(1 + a·v_l/b)] in
    50-digit decimals; the series drops x⁵/5 of a bracket ~x²/2: 0.4·x³ = 4e-12 of it here."""
    from decimal import Decimal, getcontext

    getcontext().prec = 50
    a, b, y_l = 0.05, 5.0, 1e-4
    v_l, k1, phi = ptos_continuous_set(a, b, y_l)
    A, B, V = Decimal(a), Decimal(b), Decimal(v_l)
    bracket = V / A - B / (A * A) * (1 + A * V / B).ln()
    assert a * v_l / b < 1e-3
    assert phi == pytest.approx(float(Decimal(y_l) - bracket), rel=2e-11, abs=0.0)  # 0.4·x³ = 4.4e-12 dropped
    assert k1 == pytest.approx(v_l / (b + a * v_l), rel=1e-15, abs=0.0)
    assert v_l * v_l - a * y_l * v_l - b * y_l == pytest.approx(0.0, abs=1e-18)


_BAD = [
    (lambda: ControllerGains(k_p=math.nan), "k_p: must be a finite number, got nan"),
    (lambda: ControllerGains(k_p=-1.0), "k_p: must be >= 0, got -1.0"),
    (lambda: ControllerGains(k_d=-1.0), "k_d: must be >= 0, got -1.0"),
    (lambda: ControllerGains(u_max_v=0.0), "u_max_v: must be > 0, got 0.0"),
    (lambda: ControllerGains(q_gain=0.0), "q_gain: must be > 0, got 0.0"),
    (lambda: ControllerGains(q_pole=1.0), "q_pole: must be in [0, 1), got 1.0"),
    (lambda: ControllerGains(velocity_filter_w=1.0), "velocity_filter_w: must be in [0, 1), got 1.0"),
    (lambda: ControllerGains(velocity_filter_w=1.5), "velocity_filter_w: must be in [0, 1), got 1.5"),
    (lambda: ControllerGains(error_rate="x"), "error_rate: must be an ErrorRateMode"),  # type: ignore[arg-type]
    (lambda: ControllerGains(q_order=3), "q_order: must be 1 or 2, got 3"),
    (lambda: PtosParams(y_l_m=math.inf), "y_l_m: must be a finite number, got inf"),
    (lambda: PtosParams(y_l_m=0.0), "y_l_m: must be > 0, got 0.0"),
    (lambda: PtosParams(phi_m=0.0), "phi_m: must be > 0, got 0.0"),
    (lambda: PtosParams(k1_s=-1.0), "k1_s: must be >= 0, got -1.0"),
    (lambda: PtosParams(u_scale_v=0.0), "u_scale_v: must be > 0, got 0.0"),
    (lambda: PtosParams(u_max_v=0.0), "u_max_v: must be > 0, got 0.0"),
    (lambda: PtosParams(velocity_filter_w=1.0), "velocity_filter_w: must be in [0, 1), got 1.0"),
    (lambda: PtosParams(velocity_filter_w=1.5), "velocity_filter_w: must be in [0, 1), got 1.5"),
    (lambda: ptos_continuous_set(-1.0, 5.0, 1e-4), "a: must be > 0, got -1.0"),
    (lambda: ptos_continuous_set(math.inf, 5.0, 1e-4), "a: must be > 0, got inf"),
    (lambda: ptos_continuous_set(0.0, 5.0, 1e-4), "a: must be > 0, got 0.0"),
    (lambda: ptos_continuous_set(10.0, -1.0, 1e-4), "b: must be > 0, got -1.0"),
    (lambda: ptos_continuous_set(10.0, math.inf, 1e-4), "b: must be > 0, got inf"),
    (lambda: ptos_continuous_set(10.0, 0.0, 1e-4), "b: must be > 0, got 0.0"),
    (lambda: ptos_continuous_set(10.0, 5.0, -1.0), "y_l_m: must be > 0, got -1.0"),
    (lambda: ptos_continuous_set(10.0, 5.0, math.inf), "y_l_m: must be > 0, got inf"),
    (lambda: ptos_continuous_set(10.0, 5.0, 0.0), "y_l_m: must be > 0, got 0.0"),
    (lambda: NominalModel.of(10.0, 5.0, 0.0), "period_s: must be > 0, got 0.0"),
    (lambda: NominalModel.of(10.0, 5.0, -1e-3), "period_s: must be > 0, got -0.001"),
    (lambda: NominalModel.of(10.0, 5.0, math.inf), "period_s: must be > 0, got inf"),
    (lambda: TrackingController(ControllerKind.PTOS, NominalModel.of(10.0, 5.0, T)),
     "kind: ptos is not a tracking law; use PtosController"),
    (lambda: TrackingController(ControllerKind.PD, NominalModel.of(10.0, 5.0, T), input_delay_samples=-1),
     "input_delay_samples: must be >= 0, got -1"),
    (lambda: PtosController(ControllerKind.RMTC, 10.0, 5.0, T), "kind: rmtc is not a PTOS law"),
    (lambda: PtosController(ControllerKind.PTOS, -1.0, 5.0, T), "a: must be > 0, got -1.0"),
    (lambda: PtosController(ControllerKind.PTOS, math.inf, 5.0, T), "a: must be > 0, got inf"),
    (lambda: PtosController(ControllerKind.PTOS, 0.0, 5.0, T), "a: must be > 0, got 0.0"),
    (lambda: PtosController(ControllerKind.PTOS, 10.0, -1.0, T), "b: must be > 0, got -1.0"),
    (lambda: PtosController(ControllerKind.PTOS, 10.0, math.inf, T), "b: must be > 0, got inf"),
    (lambda: PtosController(ControllerKind.PTOS, 10.0, 0.0, T), "b: must be > 0, got 0.0"),
]


@pytest.mark.parametrize(("make", "message"), _BAD, ids=[m for _, m in _BAD])
def test_invalid_parameters_are_named(make: object, message: str) -> None:
    assert_raises_exactly(ValueError, message, make)  # type: ignore[arg-type]


def test_boundary_parameters_are_accepted() -> None:
    """The closed ends of the ranges (and values below 1, which a wrong constant would reject)."""
    ControllerGains(k_p=0.0, k_d=0.0, q_pole=0.0, velocity_filter_w=0.0)
    ControllerGains(k_p=0.5, k_d=0.5, u_max_v=0.5, q_gain=0.5)
    PtosParams(k1_s=0.0, velocity_filter_w=0.0, u_max_v=0.5)
    ptos_continuous_set(0.5, 0.5, 1e-4)
    PtosController(ControllerKind.PTOS, 0.5, 0.5, T)


def test_ptos_branches_at_rest_and_at_the_linear_edge() -> None:
    """sgn(0) = 0 in h1: at rest 0.3 mm short of the target (outside y_l = 0.1 mm) h* = −e, so
    u = −sat(−e/Φ) = 0.6 (Φ = 0.5 mm). At |e| = y_l exactly the linear h2 = −e + k1·x2 applies."""
    ctrl = PtosController(ControllerKind.PTOS, 10.0, 5.0, T)
    ctrl.reset(0.0, 3e-4)
    assert ctrl.step(0, 0.0).u_v == pytest.approx(0.6, rel=1e-12, abs=0.0)
    ctrl.reset(-1e-6, 1e-4)  # one step of 1 µm: x2 = 0.7·1e-6/T = 7e-4 m/s, e = y_l
    p = ctrl.params
    x2 = 0.7 * 1e-6 / T
    assert ctrl.step(0, 0.0).u_v == pytest.approx(-(-1e-4 + p.k1_s * x2) / p.phi_m, rel=1e-9, abs=0.0)


def test_q_text_of_the_second_order_pair() -> None:
    """k = g/(1 − p) = 1.5 (the defaults have k = 1, where k and 1/k agree)."""
    assert q_text(0.3, 0.8, 2) == "Q_B = (0.540 − 0.480 z⁻¹)/(1 − 0.800 z⁻¹)², Q_F = 0.0600/(1 − 0.800 z⁻¹)²"
    assert q_text(0.3, 0.8) == "Q = 0.300/(1 − 0.800 z⁻¹)"

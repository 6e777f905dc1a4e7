"""Minimum-time trajectory: golden values, the corrected closed form, Remark 1, properties."""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from rmtc_hil.core import trajectory
from rmtc_hil.core.trajectory import plan
from rmtc_hil.errors import TrajectoryError


def closed_form(a: float, b: float, d: float) -> tuple[float, float, float]:
    """The corrected (9) and (13) of docs/paper-notes.md, written independently of the implementation."""
    x = a * a * abs(d) / b
    t_s = (x + math.log(1.0 + math.sqrt(-math.expm1(-x)))) / a
    v_s = -b / a * math.expm1(-a * t_s)  # (11)
    t_f = t_s + math.log(1.0 + a * v_s / b) / a  # corrected (13)
    return t_s, t_f, v_s


def test_paper_plant_golden() -> None:
    # Paper, Fig. 4 caption / docs/paper-notes.md: (a, b, D) = (10, 5, 0.1 m) -> t_s = 0.2657 s, t_f = 0.3315 s.
    traj = plan(10.0, 5.0, 0.1)
    assert traj.t_s == pytest.approx(0.2657, abs=5e-5)
    assert traj.t_f == pytest.approx(0.3315, abs=5e-5)
    # digits from the closed form: t_s = (2 + ln(1 + sqrt(1 - e^-2)))/10
    assert traj.t_s == pytest.approx((2.0 + math.log(1.0 + math.sqrt(1.0 - math.exp(-2.0)))) / 10.0, rel=1e-14)


def test_printed_eq14_fails_and_corrected_one_ends_at_d() -> None:
    # paper notes: (14) as printed (y(t_s) in the bracket instead of ẏ(t_s)) ends at 81.76 mm.
    a, b = 10.0, 5.0
    traj = plan(a, b, 0.1)
    y_s, v_s, _ = traj.sample(traj.t_s)
    tau = traj.t_f - traj.t_s
    printed = y_s - b / a * tau + (1 / a) * (y_s + b / a) * (1 - math.exp(-a * tau))
    assert printed == pytest.approx(0.08176, abs=2e-5)
    corrected = y_s - b / a * tau + (1 / a) * (v_s + b / a) * (1 - math.exp(-a * tau))
    assert corrected == pytest.approx(0.1, abs=1e-12)
    # printed (13) gives t_f = t_s because ẏ(t_f) = 0
    assert traj.t_s + math.log(1 + a / b * 0.0) / a == traj.t_s != traj.t_f


@settings(max_examples=200, deadline=None)
@given(
    a=st.floats(0.05, 200.0),
    b=st.floats(0.05, 500.0),
    d=st.floats(1e-6, 1.0) | st.floats(-1.0, -1e-6),
)
def test_matches_corrected_closed_form(a: float, b: float, d: float) -> None:
    x = a * a * abs(d) / b
    if x > 700:  # exp underflow in the reference formula, not in the implementation
        return
    t_s, t_f, v_s = closed_form(a, b, d)
    traj = plan(a, b, d)
    assert abs(traj.t_s - t_s) < 1e-6
    assert abs(traj.t_f - t_f) < 1e-6
    assert traj.v_s == pytest.approx(math.copysign(v_s, d), rel=1e-9, abs=1e-12)


def _integrate(a: float, b: float, fc: float, traj_t_s: float, traj_t_f: float, d: float) -> np.ndarray:
    """Independent check: integrate the plant with u = +1 then −1 (friction opposing motion)."""
    s = math.copysign(1.0, d)
    b1, b2 = b * (1 - fc), b * (1 + fc)
    p1 = solve_ivp(lambda t, x: [x[1], -a * x[1] + s * b1], [0, traj_t_s], [0.0, 0.0], rtol=1e-12, atol=1e-15)
    p2 = solve_ivp(
        lambda t, x: [x[1], -a * x[1] - s * b2], [traj_t_s, traj_t_f], p1.y[:, -1], rtol=1e-12, atol=1e-15
    )
    out: np.ndarray = p2.y[:, -1]
    return out


@pytest.mark.parametrize("fc", [0.0, 0.05, 0.1, 0.3, 0.9])
@pytest.mark.parametrize("d", [0.1, -0.05, 1e-4])
def test_remark1_coulomb_reaches_target_at_rest(fc: float, d: float) -> None:
    traj = plan(10.0, 5.0, d, coulomb=fc)
    y, v = _integrate(10.0, 5.0, fc, traj.t_s, traj.t_f, d)
    assert y == pytest.approx(d, abs=1e-9 * max(1.0, abs(d)) + 1e-12)
    assert abs(v) < 1e-9
    # the implementation samples the same end
    yt, _vt, _at = traj.sample(traj.t_f - 1e-12)
    assert float(yt) == pytest.approx(d, abs=1e-9)


def test_remark1_friction_slows_the_move() -> None:
    assert plan(10, 5, 0.1, coulomb=0.1).t_f > plan(10, 5, 0.1).t_f
    # with friction the acceleration phase is longer (b1 < b) and the deceleration shorter (b2 > b)
    tr = plan(10, 5, 0.1, coulomb=0.1)
    t0 = plan(10, 5, 0.1)
    assert tr.t_s > t0.t_s and (tr.t_f - tr.t_s) < (t0.t_f - t0.t_s)


def test_pure_inertia_limit_is_continuous() -> None:
    # a = 0: the double integrator, t_s = sqrt(D/b), t_f = 2 t_s
    t0 = plan(0.0, 5.0, 0.1)
    assert t0.t_s == pytest.approx(math.sqrt(0.1 / 5.0), rel=1e-14)
    assert t0.t_f == pytest.approx(2 * t0.t_s, rel=1e-14)
    for a in (1e-12, 1e-8, 1e-5):
        assert plan(a, 5.0, 0.1).t_f == pytest.approx(t0.t_f, rel=1e-4)
    tc = plan(0.0, 5.0, 0.1, coulomb=0.2)
    assert plan(1e-9, 5.0, 0.1, coulomb=0.2).t_f == pytest.approx(tc.t_f, rel=1e-6)


def test_start_offset_and_mirror() -> None:
    t = np.linspace(-0.1, 0.5, 601)
    up = plan(10, 5, 0.1, coulomb=0.1)
    down = plan(10, 5, -0.1, start=0.25, coulomb=0.1)
    yu, vu, au = up.sample(t)
    yd, vd, ad = down.sample(t)
    np.testing.assert_allclose(yd, 0.25 - yu, atol=1e-15)
    np.testing.assert_allclose(vd, -vu, atol=1e-15)
    np.testing.assert_allclose(ad, -au, atol=1e-15)
    assert float(down.sample(-1.0)[0]) == 0.25 and float(down.sample(10.0)[0]) == pytest.approx(0.15)


def test_zero_distance() -> None:
    traj = plan(10, 5, 0.0, start=0.3)
    assert traj.t_s == traj.t_f == 0.0
    y, v, _acc = traj.sample([0.0, 1.0])
    assert list(y) == [0.3, 0.3] and list(v) == [0.0, 0.0]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"a": -1.0, "b": 5.0, "distance": 0.1},
        {"a": 10.0, "b": 0.0, "distance": 0.1},
        {"a": 10.0, "b": 5.0, "distance": math.nan},
        {"a": 10.0, "b": 5.0, "distance": 0.1, "coulomb": 1.0},
        {"a": 10.0, "b": 5.0, "distance": 0.1, "coulomb": -0.1},
        {"a": math.inf, "b": 5.0, "distance": 0.1},
    ],
)
def test_bad_plants_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(TrajectoryError):
        plan(**kwargs)


@settings(max_examples=150, deadline=None)
@given(
    a=st.floats(0.0, 100.0),
    b=st.floats(0.1, 200.0),
    d=st.floats(1e-5, 0.5) | st.floats(-0.5, -1e-5),
    fc=st.floats(0.0, 0.8),
    y0=st.floats(-1.0, 1.0),
)
def test_properties(a: float, b: float, d: float, fc: float, y0: float) -> None:
    """Ends at D at rest; the implied input stays within |u| <= 1; continuous at t_s."""
    traj = plan(a, b, d, start=y0, coulomb=fc)
    assert traj.t_f >= traj.t_s > 0
    y_end, v_end, a_end = traj.sample(traj.t_f)
    assert float(y_end) == y0 + d and float(v_end) == 0.0 and float(a_end) == 0.0
    scale = max(abs(d), 1e-6)
    y_lim, v_lim, _ = traj.sample(np.nextafter(traj.t_f, 0.0))
    assert abs(float(y_lim) - (y0 + d)) < 1e-7 * scale + 1e-12
    assert abs(float(v_lim)) < 1e-6 * max(abs(traj.v_s), 1e-9) + 1e-9
    # continuity at the switch
    eps = traj.t_s * 1e-9
    ym, vm, _ = traj.sample(traj.t_s - eps)
    yp, vp, _ = traj.sample(traj.t_s)
    assert abs(float(yp) - float(ym)) < 1e-7 * scale + 1e-12
    assert abs(float(vp) - float(vm)) < 1e-6 * abs(traj.v_s) + 1e-12
    # implied input u = (ÿ + aẏ)/b + f_c·sgn(ẏ) is the bang-bang ±1 (within rounding)
    t = np.linspace(0.0, traj.t_f, 257)[1:-1]
    y, v, acc = traj.sample(t)
    u = (acc + a * v) / b + fc * np.sign(v)
    assert np.all(np.abs(u) <= 1.0 + 1e-9)
    np.testing.assert_allclose(np.abs(u[np.abs(v) > 0]), 1.0, atol=1e-6)
    # velocity keeps the sign of the move (no overshoot of the target)
    assert np.all(np.sign(d) * v >= -1e-12)
    assert np.all(np.sign(d) * (y - y0) <= abs(d) * (1 + 1e-12))


def test_nominal_input() -> None:
    traj = plan(10, 5, -0.1)
    u = traj.nominal_input([-0.1, 0.1, 0.3, 0.4])
    assert list(u) == [0.0, -1.0, 1.0, 0.0]


# ------------------------------------------------------------------ helpers, conventions, messages
# (what tools/mutation.sh found unchecked; docs/testing.md, "Mutation score")


def _ln1p_decimal(x: float) -> Decimal:
    return (Decimal(1) + Decimal(x)).ln()


@pytest.mark.parametrize("x", [9.9e-4, -9.9e-4, 5e-4, -3e-4, 1e-6])
def test_series_branches_match_the_functions(x: float) -> None:
    """Below |x| = 1e-3 the helpers use truncated series. Reference: the function itself in 50-digit
    decimal arithmetic. Tolerance: the first dropped term (x⁴/5 for ln(1+x)/x, x⁴/6 for φ, x⁴/120
    and x⁴/720 for the exponential ones) plus a few ulps; a wrong cubic coefficient is ≥ 10× that."""
    getcontext().prec = 50
    xd = Decimal(x)
    ln1p = _ln1p_decimal(x)
    x4 = x**4
    assert trajectory._log1p_over_x(x) == pytest.approx(float(ln1p / xd), rel=0.25 * x4 + 4e-16, abs=0.0)
    assert trajectory._phi(x) == pytest.approx(float((ln1p - xd) / (xd * xd)), rel=0.4 * x4 + 4e-16, abs=0.0)
    e = (-xd).exp()
    xs = np.array([x])
    assert float(trajectory._one_minus_exp_over_x(xs)[0]) == pytest.approx(float((1 - e) / xd),
                                                                          rel=x4 / 100 + 4e-16, abs=0.0)
    assert float(trajectory._psi(xs)[0]) == pytest.approx(float((xd - 1 + e) / (xd * xd)),
                                                          rel=x4 / 300 + 4e-16, abs=0.0)


def _remark1_root(a: float, b1: float, b2: float, d: float) -> float:
    """v_s of Remark 1 by bisection in 50-digit decimals: b₁ln(1 − av/b₁) + b₂ln(1 + av/b₂) = −a²D."""
    getcontext().prec = 50
    A, B1, B2, D = Decimal(a), Decimal(b1), Decimal(b2), Decimal(d)
    lo, hi = Decimal(0), B1 / A
    for _ in range(170):
        mid = (lo + hi) / 2
        g = B1 * (1 - A * mid / B1).ln() + B2 * (1 + A * mid / B2).ln() + A * A * D
        lo, hi = (mid, hi) if g > 0 else (lo, mid)
    return float((lo + hi) / 2)


@pytest.mark.parametrize(("a", "b", "fc", "d"),
                         [(10.0, 5.0, 0.1, 1e-6), (10.0, 5.0, 0.3, 0.1), (50.0, 2.0, 0.05, 2e-5)])
def test_switching_velocity_with_friction_to_rounding(a: float, b: float, fc: float, d: float) -> None:
    """The Remark 1 root is solved to a few ulps, also for a short move (v_s ≈ 2 mm/s): an absolute
    tolerance of the root finder (its default 2e-12 m/s) would leave 1e-9 of it."""
    traj = plan(a, b, d, coulomb=fc)
    assert traj.v_s == pytest.approx(_remark1_root(a, b * (1 - fc), b * (1 + fc), d), rel=1e-13, abs=0.0)


def test_a_long_move_cruises_at_the_velocity_limit() -> None:
    """a²D/b₁ ≫ 1: v_s is the velocity limit b₁/a to rounding, and then (Remark 1)
    t_s = (a²D + b₂ln(1 + b₁/b₂))/(a·b₁), t_f − t_s = ln(1 + b₁/b₂)/a."""
    a, b, fc, d = 100.0, 5.0, 0.1, 1.0
    b1, b2 = b * (1 - fc), b * (1 + fc)
    traj = plan(a, b, -d, start=0.2, coulomb=fc)
    assert traj.v_s == pytest.approx(-b1 / a, rel=1e-15, abs=0.0)
    assert traj.t_s == pytest.approx((a * a * d + b2 * math.log1p(b1 / b2)) / (a * b1), rel=1e-13, abs=0.0)
    assert traj.t_f - traj.t_s == pytest.approx(math.log1p(b1 / b2) / a, rel=1e-9, abs=0.0)
    y, v, _ = traj.sample([traj.t_s / 2, traj.t_f])  # a·t = 1100 at t_s/2: at the limit to rounding
    assert float(v[0]) == pytest.approx(-b1 / a, rel=1e-12, abs=0.0) and float(y[1]) == 0.2 - d


def test_sample_accepts_integer_times() -> None:
    traj = plan(10.0, 5.0, 0.1, start=0.3)
    y, v, acc = traj.sample([0, 1])
    assert list(y) == [0.3, pytest.approx(0.4, abs=1e-15)] and list(v) == [0.0, 0.0] and list(acc) == [0.0, 0.0]
    assert float(traj.sample(1)[0]) == pytest.approx(0.4, abs=1e-15)


def test_the_switching_instants_belong_to_the_phase_they_start() -> None:
    """Right-continuous at t_s and t_f (the input over [t, t + T) is the one that starts at t), and at
    rest at the start instant itself: sample(0) = (y₀, 0, 0), nominal_input(0) = ±1."""
    a, b, fc = 10.0, 5.0, 0.1
    traj = plan(a, b, -0.1, start=0.05, coulomb=fc)
    y, v, acc = traj.sample([0.0, traj.t_s, traj.t_f])
    assert (float(y[0]), float(v[0]), float(acc[0])) == (0.05, 0.0, 0.0)
    vs = abs(traj.v_s)
    assert float(acc[1]) == pytest.approx(a * vs + b * (1 + fc), rel=1e-12, abs=0.0)  # decelerating a move down
    assert (float(y[2]), float(v[2]), float(acc[2])) == (pytest.approx(-0.05, abs=1e-15), 0.0, 0.0)
    assert list(traj.nominal_input([0.0, traj.t_s, traj.t_f])) == [-1.0, 1.0, 0.0]


def test_to_dict_is_the_plan() -> None:
    traj = plan(10.0, 5.0, 0.1, start=0.02, coulomb=0.1)
    assert traj.to_dict() == {"t_s": traj.t_s, "t_f": traj.t_f, "v_s": traj.v_s, "distance": 0.1, "start": 0.02,
                              "a": 10.0, "b": 5.0, "coulomb": 0.1}
    zero = plan(10.0, 5.0, 0.0, start=0.3)
    assert zero.to_dict() == {"t_s": 0.0, "t_f": 0.0, "v_s": 0.0, "distance": 0.0, "start": 0.3, "a": 10.0, "b": 5.0,
                              "coulomb": 0.0}


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"a": -1.0, "b": 5.0, "distance": 0.1}, r"^a must be >= 0 \(a = c/H, viscous damping\), got -1.0$"),
        ({"a": 10.0, "b": 0.0, "distance": 0.1}, r"^b must be > 0 \(b = 1/H\), got 0.0$"),
        ({"a": 10.0, "b": 5.0, "distance": 0.1, "coulomb": 1.0},
         r"^coulomb must be in \[0, 1\) \(friction below the input limit\), got 1.0$"),
        ({"a": math.inf, "b": 5.0, "distance": 0.1}, r"^a must be a finite number, got inf$"),
        ({"a": 10.0, "b": math.nan, "distance": 0.1}, r"^b must be a finite number, got nan$"),
        ({"a": 10.0, "b": 5.0, "distance": math.nan}, r"^distance must be a finite number, got nan$"),
        ({"a": 10.0, "b": 5.0, "distance": 0.1, "start": -math.inf}, r"^start must be a finite number, got -inf$"),
        ({"a": 10.0, "b": 5.0, "distance": 0.1, "coulomb": math.nan}, r"^coulomb must be a finite number, got nan$"),
    ],
)
def test_bad_plants_name_the_parameter(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(TrajectoryError, match=message):
        plan(**kwargs)

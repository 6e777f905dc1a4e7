"""Minimum-time trajectory (MTT) of the mass-damper plant ÿ + aẏ = b·(u − f_c·sgn ẏ), |u| ≤ 1.

Section 2.1 of the paper, eqs (9)–(16), as corrected in docs/paper-notes.md, and Remark 1 (Coulomb friction):
the move accelerates with u = +1 up to the switching time t_s, then decelerates with u = −1 and
arrives at rest at D at t_f. With a normalised Coulomb friction f_c the acceleration phase sees
b₁ = b(1 − f_c) and the deceleration phase b₂ = b(1 + f_c); the switching velocity v_s solves

    b₁·ln(1 − a·v/b₁) + b₂·ln(1 + a·v/b₂) = −a²·D                           (paper notes, Remark 1)

and t_s = −ln(1 − a·v_s/b₁)/a, t_f = t_s + ln(1 + a·v_s/b₂)/a. Without friction this is the closed
form t_s = [a²D/b + ln(1 + √(1 − e^(−a²D/b)))]/a (the cancellation-free (9)).

Everything is written with ``log1p``/``expm1`` and series so that it stays accurate down to a = 0
(the pure-inertia plant ÿ = b·u), with no special case at the call site. Negative distances are the
mirror image; a move from any start y₀ is the same trajectory shifted by y₀. Times are relative to
the start of the move (t = 0); before it the trajectory rests at y₀, after t_f at y₀ + D.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmtc_hil.errors import TrajectoryError

FloatArray = NDArray[np.float64]

# below this |x| the series are used: their truncation error is at most 3.4e-13 relative (φ's dropped
# x⁴/6 at |x| = 1e-3; 2e-13 for ln(1 + x)/x, < 1e-14 for the exponential ones), about what the exact
# forms lose to cancellation there
_SERIES_X = 1e-3


def _log1p_over_x(x: float) -> float:
    """ln(1 + x)/x, continuous at x = 0 (→ 1)."""
    if abs(x) < _SERIES_X:
        return 1.0 - x / 2.0 + x * x / 3.0 - x**3 / 4.0
    return math.log1p(x) / x


def _phi(x: float) -> float:
    """(ln(1 + x) − x)/x², continuous at x = 0 (→ −1/2)."""
    if abs(x) < _SERIES_X:
        return -0.5 + x / 3.0 - x * x / 4.0 + x**3 / 5.0
    return (math.log1p(x) - x) / (x * x)


def _elementwise(x: FloatArray, series: Callable[[FloatArray], FloatArray],
                 exact: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """``series`` where |x| < _SERIES_X, ``exact`` elsewhere (each sees only its own elements)."""
    out = np.empty_like(x)
    small = np.abs(x) < _SERIES_X
    out[small] = series(x[small])
    out[~small] = exact(x[~small])
    return out


def _one_minus_exp_over_x(x: FloatArray) -> FloatArray:
    """(1 − e^(−x))/x elementwise, → 1 at x = 0."""
    return _elementwise(x, lambda xs: 1.0 - xs / 2.0 + xs * xs / 6.0 - xs**3 / 24.0,
                        lambda xl: -np.expm1(-xl) / xl)


def _psi(x: FloatArray) -> FloatArray:
    """(x − 1 + e^(−x))/x² elementwise, → 1/2 at x = 0."""
    return _elementwise(x, lambda xs: 0.5 - xs / 6.0 + xs * xs / 24.0 - xs**3 / 120.0,
                        lambda xl: (xl + np.expm1(-xl)) / (xl * xl))


def _switching_velocity(a: float, b1: float, b2: float, d: float) -> float:
    """v_s > 0 of a move of length d > 0 (Remark 1 root; closed form when b1 == b2)."""
    guess = math.sqrt(2.0 * d * b1 * b2 / (b1 + b2))  # pure-inertia switching velocity
    if a * guess < b1 * 1e-12:
        return guess  # a·v/b ≲ 1e-12: the pure-inertia value is exact to rounding
    if b1 == b2:
        # z = a·v_s/b = √(1 − e^(−a²D/b)); -expm1 keeps it accurate for small a²D/b.
        return b1 / a * math.sqrt(-math.expm1(-a * a * d / b1))

    # Divided by a², the root equation is v²·[φ(−a v/b₁)/b₁ + φ(a v/b₂)/b₂] + D = 0, which has no
    # 1/a cancellation. It is decreasing in v on (0, b₁/a); bracket and bisect/secant (Brent).
    def f(v: float) -> float:
        if a * v >= b1:
            return -math.inf
        return v * v * (_phi(-a * v / b1) / b1 + _phi(a * v / b2) / b2) + d

    vmax = b1 / a  # f → −∞ as v → b₁/a (the velocity limit of the acceleration phase)
    # f(0) = D > 0. The root lies above the inertia guess when f(guess) > 0; approach vmax
    # geometrically until f changes sign, then Brent.
    lo, hi = 0.0, min(guess, vmax * (1.0 - 2.0**-52))
    if f(hi) > 0.0:
        lo = hi
        for k in range(1, 53):
            hi = vmax - (vmax - lo) * 0.5**k
            if f(hi) < 0.0:
                break
        else:
            return vmax * (1.0 - 2.0**-53)  # the move cruises at the velocity limit to within rounding
    from scipy.optimize import brentq

    v: float = brentq(f, lo, hi, xtol=guess * 1e-16, rtol=4 * np.finfo(float).eps, maxiter=200)
    return v


@dataclass(frozen=True)
class MinimumTimeTrajectory:
    """A planned minimum-time move. Build it with :func:`plan`."""

    a: float
    b: float
    distance: float
    start: float
    coulomb: float
    t_s: float
    t_f: float
    v_s: float  #: velocity at switching, signed like the distance

    @property
    def sign(self) -> float:
        return 1.0 if self.distance >= 0 else -1.0

    @property
    def b_accel(self) -> float:
        return self.b * (1.0 - self.coulomb)

    @property
    def b_decel(self) -> float:
        return self.b * (1.0 + self.coulomb)

    @property
    def target(self) -> float:
        return self.start + self.distance

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity and acceleration at times ``t`` (seconds from the start of the move)."""
        tt = np.asarray(t, dtype=np.float64)
        scalar = tt.ndim == 0
        tt = np.atleast_1d(tt)
        a, b1, b2 = self.a, self.b_accel, self.b_decel
        vs = abs(self.v_s)
        y = np.zeros_like(tt)
        v = np.zeros_like(tt)
        acc = np.zeros_like(tt)

        acc_phase = (tt > 0.0) & (tt < self.t_s)
        ta = tt[acc_phase]
        xa = a * ta
        y[acc_phase] = b1 * ta * ta * _psi(xa)
        v[acc_phase] = b1 * ta * _one_minus_exp_over_x(xa)
        acc[acc_phase] = b1 * np.exp(-xa)

        dec_phase = (tt >= self.t_s) & (tt < self.t_f)
        tau = tt[dec_phase] - self.t_s
        xd = a * tau
        ys = abs(self.distance) - self._decel_distance()
        y[dec_phase] = ys + vs * tau * _one_minus_exp_over_x(xd) - b2 * tau * tau * _psi(xd)
        v[dec_phase] = vs * np.exp(-xd) - b2 * tau * _one_minus_exp_over_x(xd)
        acc[dec_phase] = -(a * vs + b2) * np.exp(-xd)

        done = tt >= self.t_f
        y[done] = abs(self.distance)

        s = self.sign
        y = self.start + s * y
        v = s * v
        acc = s * acc
        if scalar:
            return y.reshape(()), v.reshape(()), acc.reshape(())
        return y, v, acc

    def _decel_distance(self) -> float:
        """Length of the deceleration arc: v_s/a − (b₂/a²)·ln(1 + a·v_s/b₂), stable at a → 0."""
        vs, a, b2 = abs(self.v_s), self.a, self.b_decel
        return -vs * vs / b2 * _phi(a * vs / b2)

    def nominal_input(self, t: ArrayLike) -> FloatArray:
        """The bang-bang input u(t) (±1, signed like the move; 0 before 0 and after t_f)."""
        tt = np.asarray(t, dtype=np.float64)
        u = np.where((tt >= 0) & (tt < self.t_s), 1.0, 0.0) - np.where(
            (tt >= self.t_s) & (tt < self.t_f), 1.0, 0.0
        )
        out: FloatArray = self.sign * u
        return out

    #: the JSON keys of ``rmtc-hil trajectory --json``, in their order: attributes of the same names
    JSON_KEYS = ("t_s", "t_f", "v_s", "distance", "start", "a", "b", "coulomb")

    def to_dict(self) -> dict[str, float]:
        """The object of ``rmtc-hil trajectory --json``: :attr:`JSON_KEYS` and their values."""
        return {k: getattr(self, k) for k in self.JSON_KEYS}


def _check(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise TrajectoryError(f"{name} must be a finite number, got {value!r}")
    return v


def plan(a: float, b: float, distance: float, start: float = 0.0, coulomb: float = 0.0) -> MinimumTimeTrajectory:
    """Plan the minimum-time move of length ``distance`` from ``start`` for ÿ + aẏ = b(u − f_c sgn ẏ).

    ``a`` ≥ 0 [1/s], ``b`` > 0 [m/s² per unit u], ``coulomb`` f_c ∈ [0, 1) normalised to |u| ≤ 1.
    """
    a = _check("a", a)
    b = _check("b", b)
    d = _check("distance", distance)
    y0 = _check("start", start)
    fc = _check("coulomb", coulomb)
    if a < 0:
        raise TrajectoryError(f"a must be >= 0 (a = c/H, viscous damping), got {a}")
    if b <= 0:
        raise TrajectoryError(f"b must be > 0 (b = 1/H), got {b}")
    if not 0.0 <= fc < 1.0:
        raise TrajectoryError(f"coulomb must be in [0, 1) (friction below the input limit), got {fc}")
    b1, b2 = b * (1.0 - fc), b * (1.0 + fc)
    dist = abs(d)
    if dist == 0.0:
        return MinimumTimeTrajectory(a, b, d, y0, fc, 0.0, 0.0, 0.0)
    vs = _switching_velocity(a, b1, b2, dist)
    # t_s = −ln(1 − a·v_s/b₁)/a rewritten with the root equation as (a·D + b₂·ln(1 + a·v_s/b₂)/a)/b₁:
    # both terms positive (no cancellation for long moves) and finite at a = 0.
    decel_time = vs / b2 * _log1p_over_x(a * vs / b2)
    t_s = (a * dist + vs * _log1p_over_x(a * vs / b2)) / b1
    t_f = t_s + decel_time
    sign = 1.0 if d >= 0 else -1.0
    return MinimumTimeTrajectory(a, b, d, y0, fc, t_s, t_f, sign * vs)

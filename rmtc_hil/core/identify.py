"""Identification of one stage: H·ÿ + c·ẏ = u − F(ẏ), F = +C⁺ moving in +, −C⁻ moving in − (pure).

Method (docs/identification.md):

1. **One smooth, compactly supported low-pass kernel** h (a normalised cos²ᵐ window of half-width W)
   is applied to both sides of the equation. Because h vanishes with its derivatives at ±W,
   integration by parts moves the derivatives onto the kernel: h∗ẏ = h′∗y and h∗ÿ = h″∗y, so the
   filtered velocity and acceleration come from the *sampled position* convolved with the analytic
   h′ and h″ — no numerical differentiation, and exactly the same filter as on the other side.
2. **The ZOH of u is exact**: u is piecewise constant (u_k held over [t_k + d, t_{k+1} + d), d the
   input delay), so h∗u is a sum of u_k times the integral of h over each hold interval
   (differences of the antiderivative). :attr:`ZohMode.NAIVE` instead treats u_k as a sample at t_k
   (the usual mistake: u lags by half a sample); it is kept to show the bias it causes.
3. **Friction** enters as two regressors s⁺ = [ẏ > 0] and −s⁻ = −[ẏ < 0], used only on samples whose
   whole kernel support moves in one direction with |ẏ| clearly above the noise (the sign of ẏ is
   then known and constant there, so h∗F = F exactly; stick phases and reversals are excluded).
4. Ordinary least squares for θ = [H, c, C⁺, C⁻] on z = h∗u, Φ = [h″∗y, h′∗y, s⁺, −s⁻]. This
   *equation-error* fit is only the starting point: in closed loop the PD feeds encoder noise into u,
   so the noise in the filtered regressors is correlated with z, and with little planned acceleration
   (sweeps alone, a stiff loop on a short stroke) the noise-driven acceleration dominates: H came out
   biased by +15 % on the paper's top stage against an independent simulator, at any noise level.
5. **Output error on one-way stretches** (:func:`_refine`). On each stretch where the stage moves one
   way throughout (``moving`` runs, faster than ``stick_margin`` × the estimated fast velocity
   fluctuation, at least ``min_segment_s`` long), the sampled position is exactly
   y = b·(R_d u − C⁺·R[+] + C⁻·R[−]) + y₀ + v₀·φ(t − t₀), R_d the ZOH response of ÿ + aẏ = w with the
   input delay d (a closed-form discretisation, :func:`_zoh_response`), y₀, v₀ per stretch (projected
   out). For fixed (a, d) this is linear in (b, b·C⁺, b·C⁻); (a, d) are found by Levenberg–Marquardt
   on the projected residual (variable projection). The regressors depend on u only, strictly before
   the sample, and the residual is the encoder noise: no regressor noise, and in closed loop only a
   small bias from projecting each stretch's free response out (it uses the whole stretch, whose
   later u responds to the noise; seen as ≈ −0.03 % in H on 0.1 s stretches of the paper's top
   stage, halved at the default 5·W = 0.25 s). The delay d is estimated (−0.5 … 2 periods) unless
   :attr:`FitOptions.input_delay_s` gives it. Stretches whose residual is far above the others' are
   dropped (a warning says how many).
6. **Intervals**: the covariance of (b, b·C⁺, b·C⁻, a, d) is the larger (per parameter) of a
   Newey–West sandwich and a block bootstrap over whole stretches (the blocks: which stretches the
   noise let through, their differences); mapped to θ by the delta method; the 95 % half-width uses
   Student's t with, per output, the effective number of stretches its variance rests on (Kish, from
   each stretch's influence) less the parameters — few when a handful of stretches carry it (H from
   sweeps alone).
7. **Diagnostics** (:class:`Diagnostics`): the fit is repeated with a spring column (−y) and a
   low-speed friction column (−sgn ẏ·e^{−|ẏ|/v₁}); a term with |t| > ``diagnostic_t`` that is at least
   ``diagnostic_share`` of the rms input is a warning (position dependence: a spring; velocity
   dependence: Stribeck). The residual's Ljung–Box Q and its ratio to the encoder noise (≈ 1 for a
   model that explains the data) flag any other mismatch; the u the stage stays at rest under is
   compared with the sliding friction (above it: stiction/Stribeck, which the fit's stretches never see).
8. :func:`validate` simulates the fitted model with :class:`~rmtc_hil.core.plant.MassDamperPlant`
   driven by the recorded u from the measured initial state and reports MATLAB-compare-style fit
   percentages, 100·(1 − ‖y − ŷ‖/‖y − ȳ‖), for position and velocity; :meth:`Identification.refusal`
   says why a fit below :attr:`FitOptions.min_fit_percent` must not be used.

Before any of this :func:`check_units` refuses t not in seconds (a period above 0.1 s) and y not in
metres (a span above 2 m, or an encoder noise above 0.1 mm), and the kernel fit's direction check
tells "velocity never reverses" from "no one-way stretch is long enough". When no stretch of 5·W is
fast enough for step 5 (high noise on a stiff, short-stroke loop) stretches down to 2·W are used,
with a warning; when none is left the kernel fit's values are returned with a warning that says they
may be off by several %.

A constant offset in u (gravity, amplifier offset) cannot be told apart from asymmetric friction
(s⁺ + s⁻ = 1 on every sample used): it shows up as C⁺ − C⁻.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmtc_hil.core.plant import MassDamperPlant, Nominal, StageParams
from rmtc_hil.errors import IdentificationError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

PARAM_NAMES: tuple[str, ...] = ("h", "c", "coulomb_pos_v", "coulomb_neg_v")
Z95 = 1.959963984540054
#: the fewest degrees of freedom the intervals' t quantile takes (the Kish count is itself noisy)
MIN_T_DOF = 8.0


class IdentificationWarning(UserWarning):
    """The fit ran but an estimate is poorly conditioned (see :attr:`FitResult.warnings`)."""


class ZohMode(enum.Enum):
    """How the held input is filtered."""

    EXACT = "exact"  #: u_k held over the sample interval: integrate the kernel over it
    NAIVE = "naive"  #: u_k treated as a point sample at t_k (biased; for comparison only)


@dataclass(frozen=True)
class FitOptions:
    filter_half_width_s: float = 0.05  #: kernel half-width W (−3 dB near 0.55/W Hz for order 3)
    filter_order: int = 3  #: m of the cos²ᵐ kernel (h and its first 2m−1 derivatives vanish at ±W)
    velocity_threshold_mps: float | None = None  #: |ẏ| below this is "not clearly moving" (None: auto)
    zoh: ZohMode = ZohMode.EXACT
    input_delay_s: float | None = None  #: u_k acts over [t_k + d, t_{k+1} + d); 0 <= d < 2 periods; None: estimate d
    u_limit_v: float | None = None  #: the saturation level of u, if known (else inferred from the data)
    min_duration_s: float = 2.0
    max_saturated_fraction: float = 0.5  #: more samples than this at ±u_limit: "saturated"
    min_direction_fraction: float = 0.02  #: fewer usable samples than this in a direction: error
    warn_relative_ci: float = 0.05  #: warn when a friction 95 % half-width exceeds this fraction ...
    warn_absolute_ci_v: float = 0.005  #: ... and this many volts
    warn_vif: float = 50.0  #: warn when a friction column's variance inflation factor exceeds this
    warn_relative_ci_dynamics: float = 0.02  #: warn when the 95 % half-width of H or c exceeds this fraction
    min_segment_s: float | None = None  #: shortest one-way stretch the output-error fit uses (None: 5·W)
    stick_margin: float = 4.0  #: the output-error fit uses stretches faster than this many velocity fluctuations
    min_fit_percent: float = 50.0  #: the better validation fit (position, velocity) below this: refused
    max_period_s: float = 0.1  #: a sample period above this: t is not in seconds (ms?)
    max_span_m: float = 2.0  #: a position span above this: y is not in metres (µm, mm?)
    max_noise_m: float = 1e-4  #: an encoder noise above this: y is not in metres, or not a position
    diagnostic_t: float = 6.0  #: |t| of a residual-diagnostic term above this: flagged
    diagnostic_share: float = 0.005  #: ... when the term also explains this fraction of the input's rms

    def __post_init__(self) -> None:
        if not self.filter_half_width_s > 0:
            raise ValueError(f"filter_half_width_s: expected > 0, got {self.filter_half_width_s}")
        if not 1 <= self.filter_order <= 8:
            raise ValueError(f"filter_order: expected 1..8, got {self.filter_order}")
        if self.velocity_threshold_mps is not None and not self.velocity_threshold_mps > 0:
            raise ValueError(f"velocity_threshold_mps: expected > 0, got {self.velocity_threshold_mps}")
        if self.input_delay_s is not None and not self.input_delay_s >= 0:
            raise ValueError(f"input_delay_s: expected >= 0, got {self.input_delay_s}")
        if self.u_limit_v is not None and not self.u_limit_v > 0:
            raise ValueError(f"u_limit_v: expected > 0, got {self.u_limit_v}")


@dataclass(frozen=True)
class StageRecording:
    """One stage's record: u_k (applied, after saturation) held from t_k; y_k measured at t_k."""

    t_s: FloatArray
    u_v: FloatArray
    y_m: FloatArray
    name: str = "stage"

    @classmethod
    def from_arrays(cls, t_s: ArrayLike, u_v: ArrayLike, y_m: ArrayLike, name: str = "stage") -> StageRecording:
        t = np.asarray(t_s, dtype=np.float64).ravel()
        u = np.asarray(u_v, dtype=np.float64).ravel()
        y = np.asarray(y_m, dtype=np.float64).ravel()
        if not (len(t) == len(u) == len(y)):
            raise IdentificationError(f"{name}: t, u, y have different lengths ({len(t)}, {len(u)}, {len(y)})")
        if len(t) < 3:
            raise IdentificationError(f"{name}: too short: {len(t)} samples")
        for label, arr in (("t", t), ("u", u), ("y", y)):
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise IdentificationError(f"{name}: {label} is not finite at sample {int(bad[0])}")
        dt = np.diff(t)
        if np.any(dt <= 0):
            raise IdentificationError(f"{name}: time is not increasing at sample {int(np.flatnonzero(dt <= 0)[0]) + 1}")
        period = float(np.median(dt))
        worst = float(np.max(np.abs(dt - period)))
        if worst > 0.05 * period:
            raise IdentificationError(
                f"{name}: sample times are not uniform (period {period:.6g} s, a step deviates by {worst:.3g} s); "
                "resample or use the cycle index"
            )
        return cls(t, u, y, name)

    @property
    def period_s(self) -> float:
        return float(np.median(np.diff(self.t_s)))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) + self.period_s

    def __len__(self) -> int:
        return len(self.t_s)


# ------------------------------------------------------------------------------------------------
# The kernel: h(s) = Σ_j α_j cos(jπs/W) on |s| <= W (a normalised cos²ᵐ(πs/2W)), 0 outside.
@dataclass(frozen=True)
class Kernel:
    half_width_s: float
    order: int
    alpha: FloatArray = field(repr=False)

    @classmethod
    def build(cls, half_width_s: float, order: int) -> Kernel:
        m = order
        alpha = np.array([math.comb(2 * m, m - j) * (1.0 if j == 0 else 2.0) / 4.0**m for j in range(m + 1)])
        alpha /= 2.0 * half_width_s * alpha[0]  # unit area
        return cls(half_width_s, order, alpha)

    def _terms(self, s: FloatArray) -> tuple[FloatArray, FloatArray, BoolArray]:
        w = np.pi * np.arange(self.order + 1, dtype=np.float64)[:, None] / self.half_width_s
        inside = np.abs(s) <= self.half_width_s
        return w, w * np.clip(s, -self.half_width_s, self.half_width_s)[None, :], inside

    def value(self, s: FloatArray, derivative: int = 0) -> FloatArray:
        """h, h′ or h″ at ``s`` (0 outside the support)."""
        w, x, inside = self._terms(s)
        a = self.alpha[:, None]
        if derivative == 0:
            out = (a * np.cos(x)).sum(0)
        elif derivative == 1:
            out = -(a * w * np.sin(x)).sum(0)
        elif derivative == 2:
            out = -(a * w * w * np.cos(x)).sum(0)
        else:
            raise ValueError(f"derivative: expected 0, 1 or 2, got {derivative}")
        return np.where(inside, out, 0.0)

    def integral(self, s: FloatArray) -> FloatArray:
        """∫_{−W}^{s} h (0 below the support, 1 above)."""
        W = self.half_width_s
        sc = np.clip(s, -W, W)
        w = np.pi * np.arange(1, self.order + 1)[:, None] / W
        out = self.alpha[0] * (sc + W) + (self.alpha[1:, None] / w * np.sin(w * sc[None, :])).sum(0)
        return out

    def taps(self, period_s: float, derivative: int = 0) -> FloatArray:
        """Discrete taps T·h⁽ᵈ⁾(jT), j = −n..n: (h⁽ᵈ⁾∗y)(t_i) ≈ Σ_j taps[j]·y_{i−j}."""
        n = self.half_samples(period_s)
        s = np.arange(-n, n + 1, dtype=np.float64) * period_s
        return period_s * self.value(s, derivative)

    def hold_taps(self, period_s: float, delay_s: float) -> tuple[FloatArray, int]:
        """Weights w_m for (h∗u)(t_i) = Σ_m w_m·u_{i−m} with u_k held over [t_k + d, t_{k+1} + d).

        Returns the taps for m = m0 .. m0 + len − 1 and m0."""
        n = self.half_samples(period_s)
        shift = math.floor(delay_s / period_s)
        m0 = -n + shift
        m = np.arange(m0, n + 2 + shift, dtype=np.float64)
        hi = self.integral(m * period_s - delay_s)
        lo = self.integral((m - 1) * period_s - delay_s)
        return hi - lo, m0

    def half_samples(self, period_s: float) -> int:
        return math.ceil(self.half_width_s / period_s - 1e-9)


def _apply(taps: FloatArray, x: FloatArray, m0: int) -> FloatArray:
    """out[i] = Σ_j taps[j]·x[i − (m0 + j)], zero-padded at the ends (edge samples are masked later)."""
    full = np.convolve(x, taps)  # full[k] = Σ_j taps[j] x[k − j]
    # out[i] = full[i − m0]
    n = len(x)
    idx = np.arange(n) - m0
    out = np.zeros(n)
    ok = (idx >= 0) & (idx < len(full))
    out[ok] = full[idx[ok]]
    return out


@dataclass(frozen=True)
class FilteredSignals:
    """The consistently filtered signals on the recording's time grid (``valid`` marks full support)."""

    y_m: FloatArray  #: h∗y
    v_mps: FloatArray  #: h′∗y = h∗ẏ
    acc_mps2: FloatArray  #: h″∗y = h∗ÿ
    u_v: FloatArray  #: h∗u (held input)
    valid: BoolArray  #: the kernel support lies inside the record


def filter_signals(
    rec: StageRecording, options: FitOptions | None = None, delay_s: float | None = None
) -> FilteredSignals:
    """The kernel-filtered signals; u is held from t_k + ``delay_s`` (default: the options' delay, else 0)."""
    opt = options or FitOptions()
    if delay_s is None:
        delay_s = opt.input_delay_s or 0.0
    T = rec.period_s
    ker = Kernel.build(opt.filter_half_width_s, opt.filter_order)
    n = ker.half_samples(T)
    y0 = float(rec.y_m[0])
    y = rec.y_m - y0  # the derivative taps sum to ~0 but not exactly: work on small numbers
    ys = _apply(ker.taps(T, 0), y, -n) + y0
    v = _apply(ker.taps(T, 1), y, -n)
    acc = _apply(ker.taps(T, 2), y, -n)
    if opt.zoh is ZohMode.EXACT:
        wu, m0 = ker.hold_taps(T, delay_s)
    else:
        wu, m0 = ker.taps(T, 0), -n
    us = _apply(wu, rec.u_v, m0)
    N = len(rec)
    lo = max(n, m0 + len(wu) - 1)
    hi = N - 1 - max(n, -m0)
    valid = np.zeros(N, dtype=bool)
    if hi >= lo:
        valid[lo : hi + 1] = True
    return FilteredSignals(ys, v, acc, us, valid)


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitResult:
    """The identified stage. ``ci95`` holds 95 % half-widths keyed by :data:`PARAM_NAMES`."""

    name: str
    h: float
    c: float
    coulomb_pos_v: float
    coulomb_neg_v: float
    ci95: Mapping[str, float]
    residual_rms_v: float
    samples_used: int
    samples_pos: int
    samples_neg: int
    noise_std_m: float  #: encoder noise estimated from the data
    velocity_threshold_mps: float
    period_s: float
    duration_s: float
    options: FitOptions
    warnings: tuple[str, ...] = ()
    input_delay_s: float = 0.0  #: the input delay used (estimated unless the options give it)
    input_delay_ci95_s: float = 0.0  #: its 95 % half-width (0 when given)
    input_delay_estimated: bool = False
    diagnostics: Diagnostics | None = None

    @property
    def a(self) -> float:
        return self.c / self.h

    @property
    def b(self) -> float:
        return 1.0 / self.h

    @property
    def params(self) -> StageParams:
        return StageParams.from_h_c(self.h, self.c, self.coulomb_pos_v, self.coulomb_neg_v)

    def value(self, name: str) -> float:
        return float(getattr(self, name))

    def to_dict(self) -> dict[str, Any]:
        return {
            "h": self.h,
            "c": self.c,
            "coulomb_pos_v": self.coulomb_pos_v,
            "coulomb_neg_v": self.coulomb_neg_v,
            "a": self.a,
            "b": self.b,
            "ci95": dict(self.ci95),
            "residual_rms_v": self.residual_rms_v,
            "samples_used": self.samples_used,
            "samples_pos": self.samples_pos,
            "samples_neg": self.samples_neg,
            "noise_std_m": self.noise_std_m,
            "velocity_threshold_mps": self.velocity_threshold_mps,
            "period_s": self.period_s,
            "duration_s": self.duration_s,
            "zoh": self.options.zoh.value,
            "input_delay_s": self.input_delay_s,
            "input_delay_ci95_s": self.input_delay_ci95_s,
            "input_delay_estimated": self.input_delay_estimated,
            "diagnostics": self.diagnostics.to_dict() if self.diagnostics is not None else {},
            "warnings": list(self.warnings),
        }


def estimate_noise_std(y_m: FloatArray) -> float:
    """Encoder noise σ from the third difference (white noise: var Δ³ = 20σ²), robust (MAD)."""
    d3 = np.diff(y_m, 3)
    if d3.size == 0:
        return 0.0
    mad = float(np.median(np.abs(d3 - np.median(d3))))
    sigma = 1.4826 * mad / math.sqrt(20.0)
    if sigma == 0.0:  # quantised and barely moving: use the rms instead of the median
        sigma = float(np.sqrt(np.mean(d3 * d3)) / math.sqrt(20.0))
    return sigma


def _eroded(mask: BoolArray, radius: int) -> BoolArray:
    """True where ``mask`` holds on the whole window [i − radius, i + radius]."""
    n = len(mask)
    if radius <= 0:
        return mask.copy()
    c = np.concatenate([[0], np.cumsum(~mask)])
    i = np.arange(n)
    lo = np.clip(i - radius, 0, n)
    hi = np.clip(i + radius + 1, 0, n)
    full = (i - radius >= 0) & (i + radius < n)
    return full & (c[hi] - c[lo] == 0)


def _hac_covariance(X: FloatArray, r: FloatArray, lags: int) -> FloatArray:
    """Newey–West covariance of the OLS estimate (rows of X and r outside the fit are zero)."""
    xtx_inv = np.linalg.inv(X.T @ X)
    g = X * r[:, None]
    S = g.T @ g
    for lag in range(1, lags + 1):
        w = 1.0 - lag / (lags + 1.0)
        G = g[lag:].T @ g[:-lag]
        S += w * (G + G.T)
    cov: FloatArray = xtx_inv @ S @ xtx_inv
    return cov


def _vif(X: FloatArray, col: int) -> float:
    """Variance inflation factor of column ``col`` (1 = orthogonal to the others)."""
    others = np.delete(X, col, axis=1)
    y = X[:, col]
    beta, *_ = np.linalg.lstsq(others, y, rcond=None)
    res = y - others @ beta
    ss_res = float(res @ res)
    ss_tot = float(((y - y.mean()) ** 2).sum()) if np.ptp(y) > 0 else float(y @ y)
    if ss_res <= 0.0:
        return math.inf
    return max(1.0, ss_tot / ss_res)


def _runs(mask: BoolArray) -> tuple[IntArray, IntArray]:
    """Start and stop (exclusive) indices of the runs of True in ``mask``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def check_units(rec: StageRecording, options: FitOptions | None = None) -> float:
    """Refuse a recording whose time is not in seconds or whose position is not in metres (one line
    each, naming the likely unit); returns the encoder noise σ [m] estimated from the data."""
    opt = options or FitOptions()
    name = rec.name
    T = rec.period_s
    if opt.max_period_s < T:
        hint = " (ms?)" if 0.1 <= T <= 100 else ""
        raise IdentificationError(
            f"{name}: t: the sample period is {T:.6g} s, above {opt.max_period_s:g} s for a servo recording: "
            f"is t in seconds{hint}? give t_s in seconds"
        )
    span = float(np.ptp(rec.y_m))
    if span > opt.max_span_m:
        raise IdentificationError(
            f"{name}: y: the position spans {span:.6g} m, more than a positioner's travel ({opt.max_span_m:g} m): "
            "is y in metres (µm? mm?)? give y_m in metres"
        )
    sigma = estimate_noise_std(rec.y_m)
    if sigma > opt.max_noise_m:
        raise IdentificationError(
            f"{name}: y: the encoder noise comes out at {sigma:.3g} m (third difference), above {opt.max_noise_m:g} m: "
            "is y in metres (µm? mm?)? give y_m in metres"
        )
    return sigma


class _NoStretches(Exception):
    """The output-error fit has no one-way stretch to work on (internal: the kernel fit stands in)."""


@dataclass(frozen=True)
class _EquationError:
    """The kernel (equation-error) fit: the starting point of the output-error fit, and its masks."""

    theta: FloatArray  #: H, c, C⁺, C⁻
    ci95: FloatArray
    resid_rms_v: float
    pos: BoolArray  #: usable samples moving in + (whole kernel support)
    neg: BoolArray
    v_sign: FloatArray  #: velocity from the short kernel (direction of motion)
    v_thr: float
    moving: BoolArray
    sigma_n: float
    vif: tuple[float, float]  #: of the two friction columns


def _equation_error(rec: StageRecording, opt: FitOptions, delay_s: float) -> _EquationError:
    """Least squares on the kernel-filtered equation (steps 1–4 of the module docstring)."""
    name = rec.name
    T = rec.period_s
    N = len(rec)
    ker = Kernel.build(opt.filter_half_width_s, opt.filter_order)
    n = ker.half_samples(T)
    sig = filter_signals(rec, opt, delay_s)
    sigma_n = estimate_noise_std(rec.y_m)

    # Direction of motion, from a shorter kernel (its support is added to the erosion below).
    ker_s = Kernel.build(opt.filter_half_width_s / 2.0, opt.filter_order)
    ns = ker_s.half_samples(T)
    taps_s = ker_s.taps(T, 1)
    v_sign = _apply(taps_s, rec.y_m - rec.y_m[0], -ns)
    sigma_v = max(sigma_n, 1e-12) * float(np.sqrt(np.sum(taps_s**2)))
    v_thr = opt.velocity_threshold_mps if opt.velocity_threshold_mps is not None else 8.0 * sigma_v
    inner = np.zeros(N, dtype=bool)
    inner[ns : N - ns] = True
    moving = inner & (np.abs(v_sign) > v_thr)
    if np.mean(moving) < 0.01 or np.ptp(sig.y_m[sig.valid]) < 20.0 * max(sigma_n, 1e-12):
        raise IdentificationError(
            f"{name}: no motion: |ẏ| exceeds {v_thr:.3g} m/s on {100 * np.mean(moving):.2f}% of the samples "
            f"(position span {np.ptp(rec.y_m):.3g} m, noise {sigma_n:.3g} m); increase the excitation"
        )
    radius = n + ns + 1
    pos = _eroded(moving & (v_sign > 0), radius) & sig.valid
    neg = _eroded(moving & (v_sign < 0), radius) & sig.valid
    n_pos, n_neg = int(pos.sum()), int(neg.sum())
    min_dir = max(2 * n + 1, int(opt.min_direction_fraction * N))
    for label, count, raw in (("positive", n_pos, moving & (v_sign > 0)), ("negative", n_neg, moving & (v_sign < 0))):
        if count >= min_dir:
            continue
        starts, stops = _runs(raw)
        longest = float((stops - starts).max()) * T if starts.size else 0.0
        if raw.sum() >= min_dir:  # it does move that way, but never for long enough at a time
            raise IdentificationError(
                f"{name}: no one-way stretch is long enough: the longest moving in the {label} direction lasts "
                f"{longest:.3g} s ({int(raw.sum())} samples in that direction in all), the fit needs stretches of "
                f"at least {(2 * radius + 1) * T:.3g} s (the filter width plus the direction check) adding up to "
                f"{min_dir * T:.3g} s; lengthen the sweeps or slow the reversals"
            )
        raise IdentificationError(
            f"{name}: velocity never reverses: only {count} usable samples moving in the {label} direction "
            f"(need {min_dir}); Coulomb friction in that direction is unidentifiable — the excitation must "
            "move both ways"
        )
    use = pos | neg

    # Regression (columns scaled to unit rms for conditioning).
    X = np.zeros((N, 4))
    X[:, 0] = sig.acc_mps2
    X[:, 1] = sig.v_mps
    X[:, 2] = pos
    X[:, 3] = -neg.astype(np.float64)
    X[~use] = 0.0
    z = np.where(use, sig.u_v, 0.0)
    scale = np.sqrt((X[use] ** 2).mean(axis=0))
    if np.any(scale == 0):
        raise IdentificationError(f"{name}: no motion: a regressor is identically zero")
    Xs = X / scale
    theta_s, *_ = np.linalg.lstsq(Xs[use], z[use], rcond=None)
    resid = np.where(use, z - Xs @ theta_s, 0.0)
    cov_s = _hac_covariance(Xs, resid, lags=2 * (n + ns) + 2)
    theta = theta_s / scale
    ci = Z95 * np.sqrt(np.diag(cov_s)) / scale
    if theta[0] <= 0.0:
        raise IdentificationError(
            f"{name}: fitted H = {theta[0]:.4g} <= 0: no usable acceleration content in the data "
            "(sweeps alone? add a multisine)"
        )
    vif = (_vif(Xs[use], 2), _vif(Xs[use], 3))
    return _EquationError(
        theta=theta, ci95=ci, resid_rms_v=float(np.sqrt(np.mean(resid[use] ** 2))), pos=pos, neg=neg,
        v_sign=v_sign, v_thr=float(v_thr), moving=moving, sigma_n=sigma_n, vif=vif,
    )


# ------------------------------------------------------------------------------------------------
# Output error on one-way stretches (step 6 of the module docstring)
def _phi(a: float, s: FloatArray | float) -> FloatArray:
    """(1 − e^{−a·s})/a (→ s as a → 0): the position a unit velocity leaves after s."""
    s_arr = np.asarray(s, dtype=np.float64)
    if a * float(np.max(s_arr, initial=0.0)) < 1e-8:
        return s_arr - 0.5 * a * s_arr**2
    out: FloatArray = -np.expm1(-a * s_arr) / a
    return out


def _psi(a: float, s: float) -> float:
    """∫₀ˢ φ: the position a unit acceleration input leaves after s (→ s²/2 as a → 0)."""
    x = a * s
    if x < 1e-4:
        return s * s * (0.5 - x / 6.0 + x * x / 24.0)
    return (s - float(_phi(a, s))) / a


def _zoh_response(a: float, T: float, delay_s: float) -> tuple[FloatArray, FloatArray]:
    """(num, den) in z⁻¹ of the sampled position of ÿ + a·ẏ = w, w_k held over [t_k + d, t_{k+1} + d)."""
    whole = math.floor(delay_s / T + 1e-12)
    tau = delay_s - whole * T
    e_t = math.exp(-a * T)
    phi_t = float(_phi(a, T))

    def num_of(g0: float, g1: float) -> FloatArray:
        return np.array([0.0, g0, phi_t * g1 - e_t * g0])

    late = num_of(_psi(a, T - tau), float(_phi(a, T - tau)))  # u_{k−whole} over [t_k + τ, t_{k+1})
    if tau > 0.0:
        rest = T - tau
        early_g = (_psi(a, tau) + float(_phi(a, rest)) * float(_phi(a, tau)), math.exp(-a * rest) * float(_phi(a, tau)))
        early = num_of(*early_g)  # u_{k−whole−1} over [t_k, t_k + τ)
    else:
        early = np.zeros(3)
    num = np.zeros(whole + 4)
    num[whole : whole + 3] += late
    num[whole + 1 : whole + 4] += early
    return num, np.array([1.0, -(1.0 + e_t), e_t])


@dataclass
class _OutputError:
    """y on one-way stretches = b·(response to u − C⁺·[moving +] + C⁻·[moving −]) + a free response per
    stretch (y₀ + v₀·φ(t − t₀), two nuisance parameters each, projected out)."""

    u: FloatArray
    y: FloatArray
    T: float
    idx: IntArray  #: the samples used (sorted)
    seg: IntArray  #: their stretch number
    tau: FloatArray  #: their time since the stretch's first sample
    ind_pos: FloatArray  #: 1 on the periods of the stretches moving +
    ind_neg: FloatArray
    n_seg: int
    starts: IntArray  #: the position in idx where each stretch begins

    def response(self, w: FloatArray, a: float, delay_s: float) -> FloatArray:
        from scipy.signal import lfilter

        if delay_s < 0.0:  # u_k acts before t_k (recorded late): u_{k+1} acts from t_k + d + T
            w = np.append(w[1:], w[-1])
            delay_s += self.T
        num, den = _zoh_response(a, self.T, delay_s)
        out: FloatArray = lfilter(num, den, w)
        return out

    def project(self, cols: FloatArray, a: float) -> FloatArray:
        """Remove each stretch's free response (least squares on 1, φ(τ)) from the columns (on idx)."""
        ph = _phi(a, self.tau)
        starts = self.starts
        g11 = np.diff(np.append(starts, len(ph))).astype(np.float64)
        g12 = np.add.reduceat(ph, starts)
        g22 = np.add.reduceat(ph * ph, starts)
        det = g11 * g22 - g12 * g12
        s0 = np.add.reduceat(cols, starts, axis=0)
        s1 = np.add.reduceat(cols * ph[:, None], starts, axis=0)
        alpha = (g22[:, None] * s0 - g12[:, None] * s1) / det[:, None]
        beta = (g11[:, None] * s1 - g12[:, None] * s0) / det[:, None]
        out: FloatArray = cols - alpha[self.seg] - beta[self.seg] * ph[:, None]
        return out

    def columns(self, a: float, delay_s: float, extra: FloatArray | None = None) -> FloatArray:
        """Projected [y, response to u, −response to [moving +], response to [moving −], extra ...]."""
        c = [
            self.y,
            self.response(self.u, a, delay_s),
            -self.response(self.ind_pos, a, 0.0),
            self.response(self.ind_neg, a, 0.0),
        ]
        if extra is not None:
            c += [self.response(extra[:, j], a, 0.0) for j in range(extra.shape[1])]
        full = np.column_stack(c)[self.idx]
        y0 = full[:, :1].mean()
        full[:, 0] -= y0
        return self.project(full, a)

    def solve(self, a: float, delay_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Linear parameters [b, b·C⁺, b·C⁻], their projected columns and the residual, at (a, d)."""
        cols = self.columns(a, delay_s)
        A = cols[:, 1:]
        p = np.asarray(np.linalg.lstsq(A, cols[:, 0], rcond=None)[0], dtype=np.float64)
        return p, A, cols[:, 0] - A @ p


def _one_way_stretches(
    ee: _EquationError, margin: int, min_len: int, v_thr: float
) -> tuple[list[tuple[int, int, int]], int]:
    """(start, stop, direction) of the stretches with one sign of velocity throughout (``margin``
    samples inside the runs where |v| > ``v_thr``), at least ``min_len`` samples long."""
    out: list[tuple[int, int, int]] = []
    longest = 0
    fast = ee.moving & (np.abs(ee.v_sign) > v_thr)
    for direction, raw in ((1, fast & (ee.v_sign > 0)), (-1, fast & (ee.v_sign < 0))):
        starts, stops = _runs(raw)
        for a0, b0 in zip(starts, stops, strict=True):
            lo, hi = int(a0) + margin, int(b0) - margin
            longest = max(longest, hi - lo)
            if hi - lo >= min_len:
                out.append((lo, hi, direction))
    out.sort()
    return out, longest


def velocity_fluctuation(rec: StageRecording, ee_moving: BoolArray, sigma_n: float, options: FitOptions) -> float:
    """The rms of the true velocity's fast fluctuation (the loop feeding encoder noise back, ripple):
    var(v_fast − v_dir) on the moving samples less what the encoder noise alone gives, v_fast from a
    kernel of W/10 and v_dir the direction kernel (W/2). A sweep slower than a few times this sticks
    now and then where the fit cannot see it."""
    T = rec.period_s
    kf = Kernel.build(options.filter_half_width_s / 10.0, options.filter_order)
    ks = Kernel.build(options.filter_half_width_s / 2.0, options.filter_order)
    nf, ns = kf.half_samples(T), ks.half_samples(T)
    tf, ts = kf.taps(T, 1), ks.taps(T, 1)
    diff = ts.copy()
    diff[ns - nf : ns + nf + 1] -= tf
    y = rec.y_m - rec.y_m[0]
    d = _apply(tf, y, -nf) - _apply(ts, y, -ns)
    m = ee_moving.copy()
    m[: ns + 1] = False
    m[len(m) - ns - 1 :] = False
    if m.sum() < 10:
        return 0.0
    var = float(np.mean(d[m] ** 2)) - sigma_n**2 * float(diff @ diff)
    return math.sqrt(max(var, 0.0))


def _sandwich(J: FloatArray, r: FloatArray, lags: int) -> FloatArray:
    """Newey–West covariance of a least-squares estimate with Jacobian J and residual r."""
    scale = np.sqrt((J**2).mean(axis=0))
    scale[scale == 0] = 1.0
    Js = J / scale
    cov = _hac_covariance(Js, r, lags)
    out: FloatArray = cov / np.outer(scale, scale)
    return out


@dataclass(frozen=True)
class Diagnostics:
    """Residual checks of the output-error fit (terms the model lacks, whiteness)."""

    spring_v_per_m: float  #: a force k·y the residual asks for (u volts per metre)
    spring_t: float  #: its t statistic (HAC)
    spring_share: float  #: |k|·rms(y − ȳ) / rms(u)
    stribeck_v: float  #: extra friction at low speed, ΔC·e^{−|ẏ|/v₁} (volts at rest)
    stribeck_speed_mps: float  #: v₁
    stribeck_t: float
    stribeck_share: float
    residual_rms_m: float  #: position residual of the output-error fit
    noise_ratio: float  #: residual rms / encoder noise (≈ 1 when the model explains everything)
    whiteness_q: float  #: Ljung–Box Q of the residual over ``whiteness_lags`` lags
    whiteness_lags: int
    whiteness_p: float  #: its p-value (χ²)
    breakaway_pos_v: float = math.nan  #: the u the stage stays at rest under, pushing + (95th percentile)
    breakaway_neg_v: float = math.nan  #: ... pushing − (as a positive level)
    rest_samples: int = 0  #: samples clearly at rest (the breakaway levels come from these)

    def to_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def _ljung_box(r: FloatArray, lags: int) -> tuple[float, float]:
    from scipy.stats import chi2

    x = r - r.mean()
    den = float(x @ x)
    n = len(x)
    if den == 0.0 or n <= lags + 1:
        return 0.0, 1.0
    rho = np.array([float(x[:-k] @ x[k:]) / den for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(rho**2 / (n - np.arange(1, lags + 1))))
    return q, float(chi2.sf(q, lags))


def _diagnose(
    oe: _OutputError, a: float, delay_s: float, p: FloatArray, r: FloatArray, v_sign: FloatArray,
    sigma_n: float, lags: int,
) -> Diagnostics:
    """Refit with a spring column (−y) and a low-speed friction column (−sgn·e^{−|v|/v₁}); their t
    statistics and sizes say whether the residual depends on position or velocity."""
    used_v = np.abs(v_sign[oe.idx])
    v1 = max(float(np.percentile(used_v, 10)) / 2.0, 1e-12)
    sgn = np.sign(v_sign)
    y_c = oe.y - float(oe.y[oe.idx].mean())
    extra = np.column_stack([-y_c, -sgn * np.exp(-np.abs(v_sign) / v1)])
    cols = oe.columns(a, delay_s, extra)
    A = cols[:, 1:]
    q, *_ = np.linalg.lstsq(A, cols[:, 0], rcond=None)
    res = cols[:, 0] - A @ q
    cov = _sandwich(A, res, lags)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    b = q[0] if q[0] != 0 else p[0]
    k_v = float(q[3] / b)
    dc_v = float(q[4] / b)
    u_rms = float(np.sqrt(np.mean(oe.u[oe.idx] ** 2))) or 1.0
    spring_share = abs(k_v) * float(np.sqrt(np.mean(y_c[oe.idx] ** 2))) / u_rms
    stribeck_share = abs(dc_v) * float(np.sqrt(np.mean(np.exp(-2 * used_v / v1)))) / u_rms
    wl = 20
    qlb, pval = _ljung_box(r, wl)
    rms = float(np.sqrt(np.mean(r**2)))
    return Diagnostics(
        spring_v_per_m=k_v,
        spring_t=float(q[3] / se[3]) if se[3] > 0 else 0.0,
        spring_share=spring_share,
        stribeck_v=dc_v,
        stribeck_speed_mps=v1,
        stribeck_t=float(q[4] / se[4]) if se[4] > 0 else 0.0,
        stribeck_share=stribeck_share,
        residual_rms_m=rms,
        noise_ratio=rms / sigma_n if sigma_n > 0 else math.inf,
        whiteness_q=qlb,
        whiteness_lags=wl,
        whiteness_p=pval,
    )


def _breakaway(rec: StageRecording, ee: _EquationError, opt: FitOptions) -> tuple[float, float, float, int]:
    """u while the stage is clearly at rest (the direction kernel's |ẏ| < 3σ over its own width):
    the 95th percentile pushing + and pushing −, the noise of u there, and the number of samples."""
    T = rec.period_s
    ks = Kernel.build(opt.filter_half_width_s / 2.0, opt.filter_order)
    ns = ks.half_samples(T)
    sigma_v = max(ee.sigma_n, 1e-12) * float(np.sqrt(np.sum(ks.taps(T, 1) ** 2)))
    rest = _eroded(np.abs(ee.v_sign) < 3.0 * sigma_v, ns)
    rest[: 2 * ns + 1] = False
    rest[len(rest) - 2 * ns - 1 :] = False
    n_rest = int(rest.sum())
    if n_rest < 20:
        return math.nan, math.nan, 0.0, n_rest
    u = rec.u_v
    du = np.diff(u)
    both = rest[1:] & rest[:-1]
    sigma_u = float(1.4826 * np.median(np.abs(du[both])) / math.sqrt(2.0)) if both.any() else 0.0
    up, down = u[rest & (u > 0)], -u[rest & (u < 0)]
    bp = float(np.percentile(up, 95)) if up.size >= 10 else math.nan
    bn = float(np.percentile(down, 95)) if down.size >= 10 else math.nan
    return bp, bn, sigma_u, n_rest


def fit_stage(rec: StageRecording, options: FitOptions | None = None) -> FitResult:
    """Least-squares fit of H, c, C⁺, C⁻ and the input delay (raises :class:`IdentificationError`
    for unusable data): the kernel fit, then output error on the one-way stretches."""
    opt = options or FitOptions()
    name = rec.name
    T = rec.period_s
    ker = Kernel.build(opt.filter_half_width_s, opt.filter_order)
    n = ker.half_samples(T)
    check_units(rec, opt)
    if opt.input_delay_s is not None and opt.input_delay_s >= 2 * T:
        raise IdentificationError(f"{name}: input delay {opt.input_delay_s} s: expected < 2 sample periods")
    need = max(opt.min_duration_s, 10 * (2 * n + 1) * T)
    if rec.duration_s < need:
        raise IdentificationError(
            f"{name}: too short: {rec.duration_s:.3g} s of data, need at least {need:.3g} s "
            f"(≥ {opt.min_duration_s:g} s and 10 kernel widths)"
        )

    # Saturation: most of the samples at the limit carry no information about the plant.
    u_abs = np.abs(rec.u_v)
    u_lim = opt.u_limit_v if opt.u_limit_v is not None else float(u_abs.max())
    if u_lim > 0.0:
        sat = float(np.mean(u_abs >= u_lim * (1.0 - 1e-6)))
        if sat > opt.max_saturated_fraction:
            raise IdentificationError(
                f"{name}: saturated: u is at its limit ±{u_lim:.4g} V on {100 * sat:.0f}% of the samples "
                f"(at most {100 * opt.max_saturated_fraction:.0f}% allowed); reduce the excitation"
            )

    ee = _equation_error(rec, opt, opt.input_delay_s or 0.0)
    notes: list[str] = []
    if opt.zoh is ZohMode.NAIVE:  # the comparison mode: the kernel fit with u as point samples, nothing else
        theta, ci = ee.theta.copy(), ee.ci95.copy()
        delay, delay_ci, diag = opt.input_delay_s or 0.0, 0.0, None
        n_used, resid_v = int((ee.pos | ee.neg).sum()), ee.resid_rms_v
    else:
        try:
            theta, ci, delay, delay_ci, diag, n_used, resid_v = _refine(rec, opt, ee, notes)
        except _NoStretches as exc:
            notes.append(
                f"the output-error fit is not possible: {exc}; these are the kernel fit's values, which closed-loop "
                "noise biases (H and c can be off by several %, even tens of %, beyond their intervals): excite "
                "with faster sweeps, or reduce the noise"
            )
            theta, ci = ee.theta.copy(), ee.ci95.copy()
            delay, delay_ci, diag = opt.input_delay_s or 0.0, 0.0, None
            n_used, resid_v = int((ee.pos | ee.neg).sum()), ee.resid_rms_v

    h, c, cp, cn = (float(v) for v in theta)
    ci95 = dict(zip(PARAM_NAMES, (float(v) for v in ci), strict=True))
    if h <= 0.0:
        raise IdentificationError(f"{name}: fitted H = {h:.4g} <= 0: no usable acceleration content in the data")
    if c < 0.0:
        if -c <= max(ci95["c"], 1e-9):
            notes.append(f"c = {c:.3g} < 0 within its uncertainty (±{ci95['c']:.2g}): set to 0")
            c = 0.0
        else:
            raise IdentificationError(f"{name}: fitted c = {c:.4g} < 0: the data do not fit a mass-damper model")
    u_rms = float(np.sqrt(np.mean(rec.u_v**2)))
    fric = {"coulomb_pos_v": cp, "coulomb_neg_v": cn}
    for key in ("coulomb_pos_v", "coulomb_neg_v"):
        val = fric[key]
        if val < 0.0:
            if -val <= max(ci95[key], 1e-3 * u_rms):
                notes.append(f"{key} = {val:.3g} < 0 within its uncertainty (±{ci95[key]:.2g}): set to 0")
                fric[key] = 0.0
            else:
                notes.append(
                    f"{key} = {val:.3g} V < 0 (±{ci95[key]:.2g}): a negative friction level; an offset in u "
                    "(gravity, amplifier offset) or a model mismatch? set to 0"
                )
                fric[key] = 0.0
    for key, vif in (("coulomb_pos_v", ee.vif[0]), ("coulomb_neg_v", ee.vif[1])):
        half = ci95[key]
        rel_bad = half > opt.warn_relative_ci * abs(fric[key])
        if rel_bad and half > opt.warn_absolute_ci_v:
            notes.append(
                f"{key} is poorly conditioned: {fric[key]:.4g} ± {half:.2g} V (95%); excite longer or with more "
                "speeds in that direction"
            )
        if vif > opt.warn_vif:
            notes.append(
                f"{key} is poorly conditioned: its regressor is nearly collinear with the others (VIF {vif:.0f}); "
                "the sweeps need more different speeds"
            )
    for key in ("h", "c"):
        val = h if key == "h" else c
        if val > 0 and ci95[key] > opt.warn_relative_ci_dynamics * val:
            notes.append(
                f"{key} is poorly determined: {val:.4g} ± {ci95[key]:.2g} (95%, {100 * ci95[key] / val:.1f}% > "
                f"{100 * opt.warn_relative_ci_dynamics:g}%); excite with more acceleration (multisine) or longer"
            )
    if diag is not None:
        bp, bn, sigma_u, n_rest = _breakaway(rec, ee, opt)
        diag = dataclasses.replace(diag, breakaway_pos_v=bp, breakaway_neg_v=bn, rest_samples=n_rest)
        for label, level, slide in (("+", bp, fric["coulomb_pos_v"]), ("−", bn, fric["coulomb_neg_v"])):
            if math.isfinite(level) and level - slide > max(0.1 * slide, 6.0 * sigma_u, opt.warn_absolute_ci_v):
                notes.append(
                    f"the stage stays at rest pushed {label} with u up to {level:.3g} V, above its sliding friction "
                    f"{slide:.3g} V: stiction or Stribeck friction, which the model lacks (it breaks away too early)"
                )
    for note in notes:
        warnings.warn(f"{name}: {note}", IdentificationWarning, stacklevel=2)

    return FitResult(
        name=name,
        h=h,
        c=c,
        coulomb_pos_v=fric["coulomb_pos_v"],
        coulomb_neg_v=fric["coulomb_neg_v"],
        ci95=ci95,
        residual_rms_v=resid_v,
        samples_used=n_used,
        samples_pos=int(ee.pos.sum()),
        samples_neg=int(ee.neg.sum()),
        noise_std_m=ee.sigma_n,
        velocity_threshold_mps=ee.v_thr,
        period_s=T,
        duration_s=rec.duration_s,
        options=opt,
        warnings=tuple(notes),
        input_delay_s=delay,
        input_delay_ci95_s=delay_ci,
        input_delay_estimated=opt.input_delay_s is None and diag is not None,
        diagnostics=diag,
    )


def _levenberg_marquardt(
    fun: Callable[[FloatArray], FloatArray], x0: FloatArray, upper: FloatArray, max_iter: int = 40
) -> FloatArray:
    """Minimise ‖fun(x)‖² over 0 <= x <= upper (a few parameters of order 1; forward-difference Jacobian)."""
    x = np.clip(x0.astype(np.float64), 0.0, upper)
    r = fun(x)
    cost = float(r @ r)
    lam = 1e-3
    steps = np.full(len(x), 1e-4)
    for _ in range(max_iter):
        J = np.empty((len(r), len(x)))
        for j in range(len(x)):
            e = np.zeros(len(x))
            h = steps[j] if x[j] + steps[j] <= upper[j] else -steps[j]
            e[j] = h
            J[:, j] = (fun(x + e) - r) / h
        g = J.T @ r
        JtJ = J.T @ J
        improved = False
        for _ in range(12):
            A = JtJ + lam * np.diag(np.diag(JtJ) + 1e-300)
            try:
                dx = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            xn = np.clip(x + dx, 0.0, upper)
            rn = fun(xn)
            cn = float(rn @ rn)
            if cn < cost:
                done = cost - cn <= 1e-13 * cost or float(np.max(np.abs(xn - x))) < 1e-10
                x, r, cost = xn, rn, cn
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved or done:
            break
    return x


def _effective_blocks(J: FloatArray, r: FloatArray, starts: IntArray, D: FloatArray) -> FloatArray:
    """Per output (rows of D), the effective number of stretches its variance rests on: with φ_s the
    stretch's influence D·(JᵀJ)⁻¹·J_sᵀr_s, (Σ φ_s²)² / Σ φ_s⁴ (Kish): the number of stretches when
    all contribute alike, fewer when a few carry the information (sweeps alone: H)."""
    scale = np.sqrt((J**2).mean(axis=0))
    scale[scale == 0] = 1.0
    Js = J / scale
    jtr = np.add.reduceat(Js * r[:, None], starts, axis=0)  # (stretches, m)
    infl = (np.linalg.pinv(Js.T @ Js) @ jtr.T).T / scale  # (stretches, m), unscaled parameters
    phi2 = (infl @ D.T) ** 2
    den = (phi2**2).sum(axis=0)
    out: FloatArray = np.where(den > 0, phi2.sum(axis=0) ** 2 / np.where(den > 0, den, 1.0), float(len(starts)))
    return out


def _stretch_bootstrap(
    J: FloatArray, r: FloatArray, starts: IntArray, positive: BoolArray, draws: int = 400
) -> FloatArray:
    """Block bootstrap with the one-way stretches as blocks, on the linearised estimate: the covariance
    of (Σ_b JᵀJ)⁻¹ Σ_b Jᵀr over resamples b of the stretches, drawn within each direction (every
    resample keeps both friction levels identifiable; deterministic: a fixed seed)."""
    k = len(starts)
    m = J.shape[1]
    n_pos = int(positive.sum())
    if n_pos < 2 or k - n_pos < 2:
        return np.zeros((m, m))
    scale = np.sqrt((J**2).mean(axis=0))
    scale[scale == 0] = 1.0
    Js = J / scale
    jtj = np.add.reduceat(Js[:, :, None] * Js[:, None, :], starts, axis=0).reshape(k, m * m)
    jtr = np.add.reduceat(Js * r[:, None], starts, axis=0)
    rng = np.random.default_rng(12345)
    counts = np.zeros((draws, k))
    for group in (np.flatnonzero(positive), np.flatnonzero(~positive)):
        counts[:, group] = rng.multinomial(len(group), np.full(len(group), 1.0 / len(group)), size=draws)
    A = (counts @ jtj).reshape(draws, m, m)
    g = counts @ jtr
    try:
        d = np.linalg.solve(A, g[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        return np.zeros((m, m))
    cov: FloatArray = np.cov(d, rowvar=False) / np.outer(scale, scale)
    return cov


def _fit_output_error(
    rec: StageRecording, stretches: list[tuple[int, int, int]], a0: float, fixed: float | None,
    d_range: tuple[float, float], d_start: float | None = None,
) -> tuple[_OutputError, float, float, FloatArray, FloatArray, FloatArray]:
    """Output error on the given stretches: (model, a, delay, [b, b·C⁺, b·C⁻], columns, residual)."""
    T = rec.period_s
    N = len(rec)
    idx = np.concatenate([np.arange(lo, hi) for lo, hi, _ in stretches])
    seg = np.concatenate([np.full(hi - lo, i) for i, (lo, hi, _) in enumerate(stretches)])
    tau = np.concatenate([np.arange(hi - lo) * T for lo, hi, _ in stretches])
    ind_pos = np.zeros(N)
    ind_neg = np.zeros(N)
    for lo, hi, d in stretches:
        (ind_pos if d > 0 else ind_neg)[lo:hi] = 1.0
    starts = np.cumsum([0] + [hi - lo for lo, hi, _ in stretches[:-1]]).astype(np.intp)
    oe = _OutputError(rec.u_v, rec.y_m, T, idx, seg, tau, ind_pos, ind_neg, len(stretches), starts)
    d_min, d_max = d_range
    if fixed is not None:
        d0 = fixed / T
    elif d_start is not None:
        d0 = d_start / T
    else:
        grid = np.arange(0.0, d_max, 0.5)
        costs = [float(np.sum(oe.solve(a0, g * T)[2] ** 2)) for g in grid]
        d0 = float(grid[int(np.argmin(costs))])
    a_scale = max(a0, 1.0)

    def resid(q: FloatArray) -> FloatArray:
        a = float(q[0]) * a_scale
        d = (float(q[1]) + d_min) * T if fixed is None else fixed
        return oe.solve(a, d)[2]

    x0 = np.array([a0 / a_scale] + ([d0 - d_min] if fixed is None else []))
    hi_b = np.array([np.inf] + ([d_max - d_min] if fixed is None else []))
    q = _levenberg_marquardt(resid, x0, hi_b)
    a = float(q[0]) * a_scale
    delay = (float(q[1]) + d_min) * T if fixed is None else float(fixed)
    p, A, r = oe.solve(a, delay)
    return oe, a, delay, p, A, r


def _refine(
    rec: StageRecording, opt: FitOptions, ee: _EquationError, notes: list[str]
) -> tuple[FloatArray, FloatArray, float, float, Diagnostics, int, float]:
    """Output error on the one-way stretches, from the kernel fit; the input delay when not given."""
    T = rec.period_s
    ker_s = Kernel.build(opt.filter_half_width_s / 2.0, opt.filter_order)
    margin = ker_s.half_samples(T) + 1
    min_len = max(10, round((opt.min_segment_s if opt.min_segment_s is not None else 5 * opt.filter_half_width_s) / T))
    v_fluct = velocity_fluctuation(rec, ee.moving, ee.sigma_n, opt)
    v_thr = max(ee.v_thr, opt.stick_margin * v_fluct)
    stretches, longest = _one_way_stretches(ee, margin, min_len, v_thr)

    def both_ways(st: list[tuple[int, int, int]]) -> bool:
        return any(d > 0 for *_, d in st) and any(d < 0 for *_, d in st)

    if not both_ways(stretches) and opt.min_segment_s is None:
        # shorter stretches (2·W) rather than none: a little more of the projection's bias
        short = max(10, round(2 * opt.filter_half_width_s / T))
        shorter, _ = _one_way_stretches(ee, margin, short, v_thr)
        if both_ways(shorter):
            notes.append(
                f"only one-way stretches shorter than {min_len * T:.3g} s (down to {short * T:.3g} s) are fast enough "
                "to use: the estimates may carry a small extra bias"
            )
            stretches, min_len = shorter, short
    if not both_ways(stretches):
        why = (
            f"faster than {opt.stick_margin:g}× the velocity fluctuation ({v_fluct:.3g} m/s rms: the loop feeding "
            "encoder noise back; the stage may stick unseen during slower sweeps)"
            if v_thr > ee.v_thr else f"clearly moving (|ẏ| > {v_thr:.3g} m/s)"
        )
        raise _NoStretches(
            f"no one-way stretch of at least {min_len * T:.3g} s in both directions {why} (the longest: "
            f"{longest * T:.3g} s)"
        )
    a0 = max(float(ee.theta[1] / ee.theta[0]), 0.0)
    fixed = opt.input_delay_s
    d_min, d_max = -0.5, 1.99  # periods: a delay a little below 0 (u recorded late) keeps 0 inside the range
    oe, a, delay, p, A, r = _fit_output_error(rec, stretches, a0, fixed, (d_min, d_max))
    # Stretches the model cannot follow (true velocity reversals hidden in the noise, a bump): their
    # residual is far above the encoder noise while the others' is not; drop them and fit again.
    dropped = 0
    for _ in range(2):
        rms_seg = np.sqrt(np.add.reduceat(r * r, oe.starts) / np.diff(np.append(oe.starts, len(r))))
        good = rms_seg <= max(2.0 * float(np.median(rms_seg)), 1.5 * ee.sigma_n)
        keep = [st for st, g in zip(stretches, good, strict=True) if g]
        if good.all() or not any(d > 0 for *_, d in keep) or not any(d < 0 for *_, d in keep):
            break
        dropped += int((~good).sum())
        stretches = keep
        oe, a, delay, p, A, r = _fit_output_error(rec, stretches, a, fixed, (d_min, d_max), delay)
    if dropped:
        notes.append(
            f"{dropped} of {dropped + len(stretches)} one-way stretches dropped: the model does not follow them "
            "(residual far above the encoder noise; velocity reversals hidden in the noise, or a disturbance)"
        )

    # Jacobian for the covariance: the linear columns and −∂r/∂(a, D) at fixed p.
    def r_at(a_: float, d_: float) -> FloatArray:
        cols = oe.columns(a_, d_)
        out: FloatArray = cols[:, 0] - cols[:, 1:] @ p
        return out

    ea = 1e-4 * max(a, 1.0)
    jq = [-(r_at(a + ea, delay) - r_at(max(a - ea, 0.0), delay)) / (a + ea - max(a - ea, 0.0))]
    if fixed is None:
        ed = 1e-3
        d_hi, d_lo = min(delay / T + ed, d_max), max(delay / T - ed, d_min)
        jq.append(-(r_at(a, d_hi * T) - r_at(a, d_lo * T)) / (d_hi - d_lo))
    J = np.column_stack([A, *jq])
    lags = 20
    cov_hac = _sandwich(J, r, lags)
    cov_boot = _stretch_bootstrap(J, r, oe.starts, oe.ind_pos[oe.idx[oe.starts]] > 0)
    # the larger of the two per parameter (correlations from the HAC one): the bootstrap over whole
    # stretches also sees what differs between stretches (which ones the noise let through, drift)
    sd = np.sqrt(np.maximum(np.maximum(np.diag(cov_hac), np.diag(cov_boot)), 0.0))
    sd_hac = np.sqrt(np.maximum(np.diag(cov_hac), 1e-300))
    cov = cov_hac * np.outer(sd / sd_hac, sd / sd_hac)
    b, P, Q = (float(v) for v in p)
    D = np.zeros((4, J.shape[1]))
    D[0, 0] = -1.0 / b**2
    D[1, 0], D[1, 3] = -a / b**2, 1.0 / b
    D[2, 0], D[2, 1] = -P / b**2, 1.0 / b
    D[3, 0], D[3, 2] = -Q / b**2, 1.0 / b
    cov_t = D @ cov @ D.T
    theta = np.array([1.0 / b, a / b, P / b, Q / b])
    # the variances rest on a few dozen stretches: Student's t with (stretches − parameters) degrees of freedom
    # and some rest on fewer (sweeps alone: H on the few with acceleration): per output, the effective
    # number of stretches (Kish, from each stretch's influence) less the parameters sets the degrees.
    from scipy.stats import t as student_t

    rows = np.vstack([D, np.eye(J.shape[1])[4:5]]) if fixed is None else D
    n_eff = _effective_blocks(J, r, oe.starts, rows)
    q95 = student_t.ppf(0.975, np.clip(n_eff - J.shape[1], MIN_T_DOF, max(oe.n_seg - J.shape[1], MIN_T_DOF)))
    ci = q95[:4] * np.sqrt(np.maximum(np.diag(cov_t), 0.0))
    delay_ci = float(q95[4]) * T * math.sqrt(max(float(cov[4, 4]), 0.0)) if fixed is None else 0.0
    if fixed is None and delay / T > d_max - 0.02:
        notes.append(
            f"the input delay comes out at the end of the searched range ({delay / T:.2f} periods): a longer "
            "delay, or a model mismatch; give --input-delay if it is known"
        )
    diag = _diagnose(oe, a, delay, p, r, ee.v_sign, ee.sigma_n, lags)
    if abs(diag.spring_t) > opt.diagnostic_t and diag.spring_share > opt.diagnostic_share:
        notes.append(
            f"the residual depends on position: a spring-like force of {diag.spring_v_per_m:.3g} V/m "
            f"(t = {diag.spring_t:.0f}, {100 * diag.spring_share:.1f}% of the rms input) that the model lacks; "
            "H, c and the friction are not trustworthy"
        )
    if abs(diag.stribeck_t) > opt.diagnostic_t and diag.stribeck_share > opt.diagnostic_share:
        notes.append(
            f"the residual depends on velocity: {diag.stribeck_v:+.3g} V of extra friction near rest "
            f"(decaying over {diag.stribeck_speed_mps:.3g} m/s, t = {diag.stribeck_t:.0f}; Stribeck friction?) "
            "that the model lacks; the fitted friction is an average"
        )
    if diag.whiteness_p < 1e-6 and diag.noise_ratio > 1.5:
        notes.append(
            f"the residual is not white (Ljung–Box Q = {diag.whiteness_q:.0f} over {diag.whiteness_lags} lags) and "
            f"{diag.noise_ratio:.1f}× the encoder noise: the model misses part of the dynamics"
        )
    return theta, ci, delay, delay_ci, diag, len(oe.idx), float(np.sqrt(np.mean(r**2)))


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Validation:
    """The fitted model simulated against the measurement (from ``start`` on)."""

    t_s: FloatArray
    y_measured_m: FloatArray
    y_model_m: FloatArray
    v_measured_mps: FloatArray  #: h′∗y of the measured positions
    v_model_mps: FloatArray  #: h′∗y of the simulated positions
    u_v: FloatArray
    fit_percent: float  #: position, 100·(1 − ‖y − ŷ‖/‖y − ȳ‖)
    fit_percent_velocity: float

    def to_dict(self) -> dict[str, float]:
        return {"fit_percent": self.fit_percent, "fit_percent_velocity": self.fit_percent_velocity}


def fit_percent(measured: FloatArray, model: FloatArray) -> float:
    """MATLAB compare's NRMSE fit: 100·(1 − ‖y − ŷ‖/‖y − mean(y)‖)."""
    den = float(np.linalg.norm(measured - measured.mean()))
    if den == 0.0:
        return -math.inf
    return 100.0 * (1.0 - float(np.linalg.norm(measured - model)) / den)


def simulate_response(
    params: StageParams, u_v: FloatArray, period_s: float, y0_m: float, v0_mps: float, delay_s: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Positions/velocities at t_k of the plant driven by held u_k (acting from t_k + delay_s)."""
    plant = MassDamperPlant(params, position_m=y0_m, velocity_mps=v0_mps)
    n = len(u_v)
    ys = np.empty(n)
    vs = np.empty(n)
    if delay_s < 0.0:  # u_k acts before t_k: u_{k+1} from t_k + d + T
        u_v = np.append(u_v[1:], u_v[-1])
        delay_s += period_s
    frac = delay_s / period_s
    whole = math.floor(frac)
    part = (frac - whole) * period_s
    for k in range(n):
        ys[k] = plant.position_m
        vs[k] = plant.velocity_mps
        i_new, i_old = k - whole, k - whole - 1
        u_new = float(u_v[i_new]) if i_new >= 0 else float(u_v[0])
        u_old = float(u_v[i_old]) if i_old >= 0 else float(u_v[0])
        if part > 0.0:
            plant.step(u_old, part)
            plant.step(u_new, period_s - part)
        else:
            plant.step(u_new, period_s)
    return ys, vs


def validate(rec: StageRecording, result: FitResult) -> Validation:
    """Simulate the fitted model with the recorded u from the measured (filtered) initial state.

    Position is compared sample by sample; velocity as the same filtered derivative h′∗y of the
    measured and of the simulated positions (like with like)."""
    opt = result.options
    sig = filter_signals(rec, opt, result.input_delay_s)
    idx = np.flatnonzero(sig.valid)
    start, stop = int(idx[0]), int(idx[-1]) + 1
    u = rec.u_v[start:]
    y_model, _ = simulate_response(
        result.params, u, rec.period_s, float(sig.y_m[start]), float(sig.v_mps[start]), result.input_delay_s
    )
    ker = Kernel.build(opt.filter_half_width_s, opt.filter_order)
    n = ker.half_samples(rec.period_s)
    v_model_f = _apply(ker.taps(rec.period_s, 1), y_model - y_model[0], -n)
    keep = slice(n, stop - start)  # the model's own filtered velocity needs n samples of history
    y_meas = rec.y_m[start:stop][keep]
    y_mod = y_model[: stop - start][keep]
    v_meas = sig.v_mps[start:stop][keep]
    v_mod = v_model_f[: stop - start][keep]
    return Validation(
        t_s=rec.t_s[start:stop][keep],
        y_measured_m=y_meas,
        y_model_m=y_mod,
        v_measured_mps=v_meas,
        v_model_mps=v_mod,
        u_v=rec.u_v[start:stop][keep],
        fit_percent=fit_percent(y_meas, y_mod),
        fit_percent_velocity=fit_percent(v_meas, v_mod),
    )


@dataclass(frozen=True)
class Identification:
    fit: FitResult
    validation: Validation

    @property
    def validation_ok(self) -> bool:
        """The simulated model follows the measurement: the better of the position and the velocity fit
        reaches ``FitOptions.min_fit_percent`` (the velocity one, because a frictionless stage's
        simulated position drifts away even with the right parameters)."""
        best = max(self.validation.fit_percent, self.validation.fit_percent_velocity)
        return bool(best >= self.fit.options.min_fit_percent)

    def refusal(self) -> str | None:
        """Why this identification should not be used (None: nothing against it)."""
        if self.validation_ok:
            return None
        return (
            f"{self.fit.name}: the identified model does not describe the data: simulated with the recorded u it "
            f"fits the measured position to {self.validation.fit_percent:.1f} % and the velocity to "
            f"{self.validation.fit_percent_velocity:.1f} % (threshold {self.fit.options.min_fit_percent:g} % for the "
            "better one); unmodelled forces (a spring, Stribeck friction, a bump), a wrong delay or bad data"
        )

    def to_dict(self) -> dict[str, Any]:
        return {**self.fit.to_dict(), **self.validation.to_dict(), "validation_ok": self.validation_ok}


def identify(rec: StageRecording, options: FitOptions | None = None) -> Identification:
    """:func:`fit_stage` then :func:`validate`."""
    fit = fit_stage(rec, options)
    return Identification(fit, validate(rec, fit))


def stage_mapping(fit: FitResult, digits: int = 6) -> dict[str, float]:
    """The StageParams mapping (config key names) of a fit."""

    def r(x: float) -> float:
        return float(f"{x:.{digits}g}")

    return {
        "a": r(fit.a),
        "b": r(fit.b),
        "coulomb_pos_v": r(fit.coulomb_pos_v),
        "coulomb_neg_v": r(fit.coulomb_neg_v),
    }


# ------------------------------------------------------------------------------------------------
# The output file's schema (validated by rmtc_hil.config.loader.build like every config)
STAGE_NAMES: tuple[str, ...] = ("coarse", "fine")


@dataclass(frozen=True)
class Ci95:
    """95 % confidence half-widths."""

    h: float
    c: float
    coulomb_pos_v: float
    coulomb_neg_v: float


@dataclass(frozen=True)
class StageDiagnostics:
    """The residual checks of :class:`Diagnostics`, as written (see app/identify.py's docstring)."""

    spring_v_per_m: float
    spring_t: float
    stribeck_v: float
    stribeck_speed_mps: float
    stribeck_t: float
    residual_rms_m: float
    noise_ratio: float
    whiteness_q: float
    whiteness_p: float
    breakaway_pos_v: float = 0.0  #: 0: not measured (no rest phase)
    breakaway_neg_v: float = 0.0
    rest_samples: int = 0


@dataclass(frozen=True)
class IdentifiedStage:
    """One identified stage as written by ``rmtc-hil identify``.

    ``plant`` is a :class:`StageParams` mapping (the emulator's ``stages[].plant``, the simulator's
    scenario), ``nominal`` the :class:`~rmtc_hil.core.plant.Nominal` ``{a, b}`` of the daemon's
    ``control.nominal`` / ``control.fine.nominal``; the rest documents the fit.
    """

    plant: StageParams
    nominal: Nominal
    h: float
    c: float
    ci95: Ci95
    fit_percent: float
    fit_percent_velocity: float
    samples_used: int
    duration_s: float
    period_s: float
    noise_std_m: float
    input_delay_s: float = 0.0
    warnings: tuple[str, ...] = ()
    input_delay_ci95_s: float = 0.0
    input_delay_estimated: bool = False
    validation_ok: bool = True
    diagnostics: StageDiagnostics | None = None

    def __post_init__(self) -> None:
        if not self.h > 0:
            raise ValueError(f"h: expected H > 0, got {self.h}")
        if not self.c >= 0:
            raise ValueError(f"c: expected c >= 0, got {self.c}")
        if not math.isclose(self.plant.b, 1.0 / self.h, rel_tol=1e-4):
            raise ValueError(f"h: H = {self.h} does not match plant.b = {self.plant.b} (b = 1/H)")


@dataclass(frozen=True)
class IdentificationReport:
    coarse: IdentifiedStage | None = None
    fine: IdentifiedStage | None = None
    source: str = ""


def identified_stage(ident: Identification, digits: int = 6) -> IdentifiedStage:
    f, v = ident.fit, ident.validation

    def r(x: float) -> float:
        return float(f"{x:.{digits}g}")

    plant = StageParams(**stage_mapping(f, digits))
    return IdentifiedStage(
        plant=plant,
        nominal=Nominal(plant.a, plant.b),
        h=r(f.h),
        c=r(f.c),
        ci95=Ci95(**{k: float(f"{f.ci95[k]:.3g}") for k in PARAM_NAMES}),
        fit_percent=round(v.fit_percent, 3),
        fit_percent_velocity=round(v.fit_percent_velocity, 3),
        samples_used=f.samples_used,
        duration_s=round(f.duration_s, 6),
        period_s=float(f"{f.period_s:.9g}"),
        noise_std_m=float(f"{f.noise_std_m:.3g}"),
        input_delay_s=float(f"{f.input_delay_s:.6g}"),
        warnings=f.warnings,
        input_delay_ci95_s=float(f"{f.input_delay_ci95_s:.3g}"),
        input_delay_estimated=f.input_delay_estimated,
        validation_ok=ident.validation_ok,
        diagnostics=_stage_diagnostics(f.diagnostics),
    )


def _stage_diagnostics(d: Diagnostics | None) -> StageDiagnostics | None:
    if d is None:
        return None
    vals: dict[str, Any] = {
        k: float(f"{getattr(d, k):.4g}") if math.isfinite(getattr(d, k)) else 0.0
        for k in StageDiagnostics.__dataclass_fields__ if k != "rest_samples"
    }
    return StageDiagnostics(**vals, rest_samples=int(d.rest_samples))


def report_dict(results: Mapping[str, Identification], source: str = "") -> dict[str, Any]:
    """The YAML-ready mapping of :class:`IdentificationReport` (stage names: :data:`STAGE_NAMES`)."""
    out: dict[str, Any] = {}
    for name, ident in results.items():
        if name not in STAGE_NAMES:
            raise IdentificationError(f"stage name {name!r}: expected one of {', '.join(STAGE_NAMES)}")
        st = identified_stage(ident)
        out[name] = {
            "plant": {k: getattr(st.plant, k) for k in ("a", "b", "coulomb_pos_v", "coulomb_neg_v")},
            "nominal": {"a": st.nominal.a, "b": st.nominal.b},
            "h": st.h,
            "c": st.c,
            "ci95": {k: getattr(st.ci95, k) for k in PARAM_NAMES},
            "fit_percent": st.fit_percent,
            "fit_percent_velocity": st.fit_percent_velocity,
            "samples_used": st.samples_used,
            "duration_s": st.duration_s,
            "period_s": st.period_s,
            "noise_std_m": st.noise_std_m,
            "input_delay_s": st.input_delay_s,
            "warnings": list(st.warnings),
            "input_delay_ci95_s": st.input_delay_ci95_s,
            "input_delay_estimated": st.input_delay_estimated,
            "validation_ok": st.validation_ok,
        }
        if st.diagnostics is not None:
            out[name]["diagnostics"] = {k: getattr(st.diagnostics, k) for k in StageDiagnostics.__dataclass_fields__}
    out["source"] = source
    return out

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
4. Ordinary least squares for θ = [H, c, C⁺, C⁻] on z = h∗u, Φ = [h″∗y, h′∗y, s⁺, −s⁻]; confidence
   intervals from a heteroscedasticity-and-autocorrelation-consistent (Newey–West) covariance of
   the residuals (the filtered residuals are correlated over the 2W kernel support, so the naive
   s²(ΦᵀΦ)⁻¹ would be far too optimistic).
5. :func:`validate` simulates the fitted model with :class:`~rmtc_hil.core.plant.MassDamperPlant`
   driven by the recorded u from the measured initial state and reports MATLAB-compare-style fit
   percentages, 100·(1 − ‖y − ŷ‖/‖y − ȳ‖), for position and velocity.

A constant offset in u (gravity, amplifier offset) cannot be told apart from asymmetric friction
(s⁺ + s⁻ = 1 on every sample used): it shows up as C⁺ − C⁻.
"""

from __future__ import annotations

import enum
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmtc_hil.core.plant import MassDamperPlant, Nominal, StageParams
from rmtc_hil.errors import IdentificationError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

PARAM_NAMES: tuple[str, ...] = ("h", "c", "coulomb_pos_v", "coulomb_neg_v")
Z95 = 1.959963984540054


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
    input_delay_s: float = 0.0  #: u_k acts over [t_k + d, t_{k+1} + d); 0 <= d < 2 periods
    u_limit_v: float | None = None  #: the saturation level of u, if known (else inferred from the data)
    min_duration_s: float = 2.0
    max_saturated_fraction: float = 0.5  #: more samples than this at ±u_limit: "saturated"
    min_direction_fraction: float = 0.02  #: fewer usable samples than this in a direction: error
    warn_relative_ci: float = 0.05  #: warn when a friction 95 % half-width exceeds this fraction ...
    warn_absolute_ci_v: float = 0.005  #: ... and this many volts
    warn_vif: float = 50.0  #: warn when a friction column's variance inflation factor exceeds this

    def __post_init__(self) -> None:
        if not self.filter_half_width_s > 0:
            raise ValueError(f"filter_half_width_s: expected > 0, got {self.filter_half_width_s}")
        if not 1 <= self.filter_order <= 8:
            raise ValueError(f"filter_order: expected 1..8, got {self.filter_order}")
        if self.velocity_threshold_mps is not None and not self.velocity_threshold_mps > 0:
            raise ValueError(f"velocity_threshold_mps: expected > 0, got {self.velocity_threshold_mps}")
        if not self.input_delay_s >= 0:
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


def filter_signals(rec: StageRecording, options: FitOptions | None = None) -> FilteredSignals:
    opt = options or FitOptions()
    T = rec.period_s
    ker = Kernel.build(opt.filter_half_width_s, opt.filter_order)
    n = ker.half_samples(T)
    y0 = float(rec.y_m[0])
    y = rec.y_m - y0  # the derivative taps sum to ~0 but not exactly: work on small numbers
    ys = _apply(ker.taps(T, 0), y, -n) + y0
    v = _apply(ker.taps(T, 1), y, -n)
    acc = _apply(ker.taps(T, 2), y, -n)
    if opt.zoh is ZohMode.EXACT:
        wu, m0 = ker.hold_taps(T, opt.input_delay_s)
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
            "input_delay_s": self.options.input_delay_s,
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


def fit_stage(rec: StageRecording, options: FitOptions | None = None) -> FitResult:
    """Least-squares fit of H, c, C⁺, C⁻ (raises :class:`IdentificationError` for unusable data)."""
    opt = options or FitOptions()
    name = rec.name
    T = rec.period_s
    N = len(rec)
    ker = Kernel.build(opt.filter_half_width_s, opt.filter_order)
    n = ker.half_samples(T)
    if opt.input_delay_s >= 2 * T:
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

    sig = filter_signals(rec, opt)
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
    for label, count in (("positive", n_pos), ("negative", n_neg)):
        if count < min_dir:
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
    h, c, cp, cn = (float(v) for v in theta)
    ci95 = dict(zip(PARAM_NAMES, (float(v) for v in ci), strict=True))

    notes: list[str] = []
    if h <= 0.0:
        raise IdentificationError(f"{name}: fitted H = {h:.4g} <= 0: no usable acceleration content in the data")
    if c < 0.0:
        if -c <= ci95["c"]:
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
    for key, col in (("coulomb_pos_v", 2), ("coulomb_neg_v", 3)):
        half = ci95[key]
        rel_bad = half > opt.warn_relative_ci * abs(fric[key])
        if rel_bad and half > opt.warn_absolute_ci_v:
            notes.append(
                f"{key} is poorly conditioned: {fric[key]:.4g} ± {half:.2g} V (95%); excite longer or with more "
                "speeds in that direction"
            )
        vif = _vif(Xs[use], col)
        if vif > opt.warn_vif:
            notes.append(
                f"{key} is poorly conditioned: its regressor is nearly collinear with the others (VIF {vif:.0f}); "
                "the sweeps need more different speeds"
            )
    for key in ("h", "c"):
        val = h if key == "h" else c
        if val > 0 and ci95[key] > 0.1 * val:
            notes.append(f"{key} is poorly determined: {val:.4g} ± {ci95[key]:.2g} (95%)")
    for note in notes:
        warnings.warn(f"{name}: {note}", IdentificationWarning, stacklevel=2)

    return FitResult(
        name=name,
        h=h,
        c=c,
        coulomb_pos_v=fric["coulomb_pos_v"],
        coulomb_neg_v=fric["coulomb_neg_v"],
        ci95=ci95,
        residual_rms_v=float(np.sqrt(np.mean(resid[use] ** 2))),
        samples_used=int(use.sum()),
        samples_pos=n_pos,
        samples_neg=n_neg,
        noise_std_m=sigma_n,
        velocity_threshold_mps=float(v_thr),
        period_s=T,
        duration_s=rec.duration_s,
        options=opt,
        warnings=tuple(notes),
    )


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
    sig = filter_signals(rec, opt)
    idx = np.flatnonzero(sig.valid)
    start, stop = int(idx[0]), int(idx[-1]) + 1
    u = rec.u_v[start:]
    y_model, _ = simulate_response(
        result.params, u, rec.period_s, float(sig.y_m[start]), float(sig.v_mps[start]), opt.input_delay_s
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

    def to_dict(self) -> dict[str, Any]:
        return {**self.fit.to_dict(), **self.validation.to_dict()}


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
        input_delay_s=f.options.input_delay_s,
        warnings=f.warnings,
    )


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
        }
    out["source"] = source
    return out

"""Discrete-time control laws of the paper (Section 2.2, 4), one ``step`` per sample.

Plant ÿ + aẏ = b·u (u in volts), sample period T, nominal ZOH model (37)
``x(k+1) = A·x(k) + B·u(k)`` with x = (y, ẏ). Every law saturates its output to ±u_max.

=================  ============================================================================
kind               law
=================  ============================================================================
``pd``             u = K_P·e + K_D·ė                         (tracks the MTT reference)
``pd-po``          PD − ψ̂_B, the standard perturbation observer (19)
``rmtc``           PD − ψ̂, the robust perturbation compensator (21) as corrected in docs/paper-notes.md:
                   ψ̂(k) = ψ̂_B(k) + ψ̂_F(k) − ψ̂_F(k−1),
                   ψ̂_B(k) = Q[B⁺(x(k) − A·x(k−1)) − u(k−1)],
                   ψ̂_F(k) = Q[B⁺(x_d(k) − A·x_d(k−1)) − u(k−1)]           — the paper's law
``rmtc-ff``        PD + u_d − ψ̂ with model feed-forward u_d(k) = B⁺(x_d(k+1) − A·x_d(k))
                   — OUR EXTENSION (not in the paper), exact for the nominal plant; by default
                   the observer uses a reference-aided velocity and drops ψ̂_F (see
                   :class:`ControllerGains` ``ff_*``: both measured better)
``ptos``           PTOS (35)–(36), h1 corrected (docs/paper-notes.md), printed (y_l, Φ, k1); a regulator to D
``ptos-continuous`` the same with Φ, k1 derived from y_l by continuity
=================  ============================================================================

Conventions
- e = y_d − x1 (reference minus measured position); x1 is the measurement, x2 the velocity filter
  (39) of it. How ė is formed is :class:`ErrorRateMode`, reported with every result.
- u(k−1) in the compensators is the input that was APPLIED over the last sample: after
  saturation, total, including feed-forward and any extra (null-motion) input. With an input
  delay of d samples (the daemon computes during one period and writes at the next tick) the
  input applied over [k−1, k) is the one computed at k−1−d, and the observers use that one.
- PTOS output scaling: u = u_scale·(−sat(h*/Φ)) with ``PtosParams.u_scale_v`` default 1.0 V —
  the normalised law (35) exactly as printed (the switching curve (8) is the u = ±1 curve, so a
  larger scale would decelerate harder than the curve assumes); it is then clipped to ±u_max.

Performance: ``step`` works on plain floats without allocating (it returns the controller's own
mutable :class:`ControlOutput`, valid until the next step). The very same code steps n noise seeds
together when ``reset`` is given numpy arrays of shape (n,) (the simulator's sweeps).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rmtc_hil.core.filters import FirstOrderFilter, SecondOrderFilter, Signal, VelocityFilter
from rmtc_hil.core.params import check, finite
from rmtc_hil.core.plant import check_plant_ab, zoh_model
from rmtc_hil.core.predictor import AugmentedModel, DelayPredictor
from rmtc_hil.core.timing import DriveTiming


class ControllerKind(enum.Enum):
    RMTC = "rmtc"
    RMTC_FF = "rmtc-ff"
    PD = "pd"
    PD_PO = "pd-po"
    PTOS = "ptos"
    PTOS_CONTINUOUS = "ptos-continuous"

    @property
    def is_ptos(self) -> bool:
        return self in (ControllerKind.PTOS, ControllerKind.PTOS_CONTINUOUS)

    @property
    def label(self) -> str:
        return _LABELS[self]


_LABELS = {
    ControllerKind.RMTC: "RMTC: MTT + PD + RPC (21), the paper's law",
    ControllerKind.RMTC_FF: "RMTC-FF: RMTC + model feed-forward from the MTT (our extension, not in the paper)",
    ControllerKind.PD: "PD tracking the MTT, no compensation",
    ControllerKind.PD_PO: "PD + standard perturbation observer (19)",
    ControllerKind.PTOS: "PTOS (35)-(36), printed parameter set",
    ControllerKind.PTOS_CONTINUOUS: "PTOS (35)-(36), Φ and k1 derived from y_l by continuity",
}


class ErrorRateMode(enum.Enum):
    """How the PD's ė is formed (the paper does not say; our reading: make it a named option)."""

    #: ė = filter (39) applied to e(k) = y_d(k) − x1(k) (same lag on reference and measurement)
    FILTERED_DIFFERENCE = "filtered-difference"
    #: ė = ẏ_d(k) − x2(k), exact reference velocity minus the filtered velocity estimate
    REFERENCE_MINUS_ESTIMATE = "reference-minus-estimate"


# --------------------------------------------------------------------------- parameters


def check_loop_gains(g: Any) -> None:
    """The checks every PD + Q-filter + (39) gain set shares (coarse and fine stage):
    k_p, k_d >= 0, u_max_v > 0, q_gain > 0, q_pole and velocity_filter_w in [0, 1), all finite."""
    for name in ("k_p", "k_d", "u_max_v", "q_gain", "q_pole", "velocity_filter_w"):
        check(finite(getattr(g, name)), name, f"must be a finite number, got {getattr(g, name)!r}")
    check(g.k_p >= 0.0, "k_p", f"must be >= 0, got {g.k_p}")
    check(g.k_d >= 0.0, "k_d", f"must be >= 0, got {g.k_d}")
    check(g.u_max_v > 0.0, "u_max_v", f"must be > 0, got {g.u_max_v}")
    check(g.q_gain > 0.0, "q_gain", f"must be > 0, got {g.q_gain}")
    check(0.0 <= g.q_pole < 1.0, "q_pole", f"must be in [0, 1), got {g.q_pole}")
    check(0.0 <= g.velocity_filter_w < 1.0, "velocity_filter_w", f"must be in [0, 1), got {g.velocity_filter_w}")


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the tracking laws (pd, pd-po, rmtc, rmtc-ff). Defaults: the paper's simulation."""

    k_p: float = 90.0**2  #: V/m
    k_d: float = 2.0 * 0.85 * 90.0  #: V/(m/s) = 153
    u_max_v: float = 1.3  #: saturation |u| ≤ u_max
    q_gain: float = 0.15  #: Q(z) = g/(1 − p z⁻¹): g
    q_pole: float = 0.85  #: p
    velocity_filter_w: float = 0.3  #: w of (39)
    error_rate: ErrorRateMode = ErrorRateMode.FILTERED_DIFFERENCE
    #: rmtc-ff only: keep the RPC's feed-forward observer difference ψ̂_F(k) − ψ̂_F(k−1). With u_d
    #: applied, B⁺(x_d(k) − A·x_d(k−1)) ≡ u_d(k−1), so ψ̂_F's input is only the feedback effort
    #: −(μ − ψ̂)(k−1): it adds noise and no information (measured: more tracking error). Off.
    ff_keeps_rpc_feedforward: bool = False
    #: rmtc-ff only: the observer's velocity is x2 + (ẏ_d − F39[y_d]) (F39 = the filter (39)): the
    #: filter's known lag along the reference is removed, so on the nominal plant ψ_eq ≡ 0 exactly
    #: instead of a spurious kick at every acceleration jump (t = 0, t_s, t_f). Our extension.
    ff_reference_aided_observer: bool = True
    #: with a delaying drive timing: predict the state to where the command takes effect, lead the
    #: feed-forward by the same time, observe against the applied input (:mod:`rmtc_hil.core.predictor`).
    #: False = the delay-unaware law (only the observers' u(k−1) shifted by whole periods).
    delay_compensation: bool = True
    #: the order of the observers' Q filters. 1: the paper's Q(z) = g/(1 − p z⁻¹). 2 (our extension,
    #: chosen by the design rule where it reaches a higher bandwidth): ψ̂_B through
    #: k(1 − p)(1 + p − 2p z⁻¹)/(1 − p z⁻¹)² (a zero cancels the poles' lag at low frequency, so
    #: 1 − Q = O(ω²)), the RPC's ψ̂_F through k(1 − p)²/(1 − p z⁻¹)² (rolls its command feedback off
    #: twice as fast); k = g/(1 − p), the same DC gain as order 1.
    q_order: int = 1

    def __post_init__(self) -> None:
        check_loop_gains(self)
        check(isinstance(self.error_rate, ErrorRateMode), "error_rate", "must be an ErrorRateMode")
        check(self.q_order in (1, 2) and not isinstance(self.q_order, bool), "q_order",
              f"must be 1 or 2, got {self.q_order!r}")


def q_text(q_gain: float, q_pole: float, q_order: int = 1) -> str:
    """The Q filter of a gain set as one line (the order-1 form of the paper, or the order-2 pair)."""
    if q_order == 1:
        return f"Q = {q_gain:.3f}/(1 − {q_pole:.3f} z⁻¹)"
    k = q_gain / (1.0 - q_pole)
    n0 = k * (1.0 - q_pole) * (1.0 + q_pole)
    n1 = 2.0 * k * q_pole * (1.0 - q_pole)
    return (f"Q_B = ({n0:.3f} − {n1:.3f} z⁻¹)/(1 − {q_pole:.3f} z⁻¹)², "
            f"Q_F = {k * (1.0 - q_pole) ** 2:.4f}/(1 − {q_pole:.3f} z⁻¹)²")


@dataclass(frozen=True)
class PtosParams:
    """PTOS parameters. Defaults: the printed set (y_l = 0.1 mm, Φ = 0.5 mm, k1 = 0.052 s)."""

    y_l_m: float = 0.1e-3  #: width of the linear region
    phi_m: float = 0.5e-3  #: boundary layer Φ
    k1_s: float = 0.052  #: velocity weight of h2
    u_scale_v: float = 1.0  #: output scale: u = u_scale·(−sat(h*/Φ)); 1.0 = the normalised law
    u_max_v: float = 1.3  #: final clip
    velocity_filter_w: float = 0.3

    def __post_init__(self) -> None:
        for name in ("y_l_m", "phi_m", "k1_s", "u_scale_v", "u_max_v", "velocity_filter_w"):
            check(finite(getattr(self, name)), name, f"must be a finite number, got {getattr(self, name)!r}")
        check(self.y_l_m > 0.0, "y_l_m", f"must be > 0, got {self.y_l_m}")
        check(self.phi_m > 0.0, "phi_m", f"must be > 0, got {self.phi_m}")
        check(self.k1_s >= 0.0, "k1_s", f"must be >= 0, got {self.k1_s}")
        check(self.u_scale_v > 0.0, "u_scale_v", f"must be > 0, got {self.u_scale_v}")
        check(self.u_max_v > 0.0, "u_max_v", f"must be > 0, got {self.u_max_v}")
        check(
            0.0 <= self.velocity_filter_w < 1.0,
            "velocity_filter_w",
            f"must be in [0, 1), got {self.velocity_filter_w}",
        )

    @classmethod
    def continuous(cls, a: float, b: float, y_l_m: float = 0.1e-3, **kw: float) -> PtosParams:
        """Φ and k1 from y_l by continuity: the curves h1 = 0 and h2 = 0 meet at |e| = y_l with
        equal slope. On h1 = 0, e(v) = Φ + v/a − (b/a²)ln(1 + a·v/b), de/dv = v/(b + a·v); on
        h2 = 0, e = k1·v. Hence k1 = v_l/(b + a·v_l), y_l = k1·v_l, i.e. v_l² − a·y_l·v_l − b·y_l = 0:
        v_l = (a·y_l + √(a²y_l² + 4b·y_l))/2 and Φ = y_l − v_l/a + (b/a²)·ln(1 + a·v_l/b)."""
        _v_l, k1, phi = ptos_continuous_set(a, b, y_l_m)
        return cls(y_l_m=y_l_m, phi_m=phi, k1_s=k1, **kw)


def ptos_continuous_set(a: float, b: float, y_l_m: float) -> tuple[float, float, float]:
    """(v_l, k1, Φ) of the continuity-derived PTOS for plant (a, b) and linear width y_l."""
    check(finite(a) and a > 0.0, "a", f"must be > 0, got {a}")
    check(finite(b) and b > 0.0, "b", f"must be > 0, got {b}")
    check(finite(y_l_m) and y_l_m > 0.0, "y_l_m", f"must be > 0, got {y_l_m}")
    v_l = 0.5 * (a * y_l_m + math.sqrt(a * a * y_l_m * y_l_m + 4.0 * b * y_l_m))
    k1 = v_l / (b + a * v_l)
    # Φ = y_l − [v_l/a − (b/a²)ln(1 + a v_l/b)], the bracket written without cancellation
    x = a * v_l / b
    bracket = (b / (a * a)) * (x - math.log1p(x)) if x > 1e-3 else (b / (a * a)) * (x * x / 2 - x**3 / 3 + x**4 / 4)
    return v_l, k1, y_l_m - bracket


def ptos_h1(e: float, x2: float, a: float, b: float, phi: float) -> float:
    """h1 of (36) as corrected: −e − sgn(x2)·[(b/a²)·ln(1 + a|x2|/b) − Φ] + x2/a."""
    s = (x2 > 0) - (x2 < 0)
    return -e - s * ((b / (a * a)) * math.log1p(a * abs(x2) / b) - phi) + x2 / a


def ptos_h2(e: float, x2: float, k1: float) -> float:
    """h2 of (36): −e + k1·x2."""
    return -e + k1 * x2


# --------------------------------------------------------------------------- nominal model


@dataclass(frozen=True)
class NominalModel:
    """ZOH model (37) of the nominal plant, with B⁺ = Bᵀ/(BᵀB), as plain floats."""

    a: float
    b: float
    period_s: float
    a12: float
    a22: float
    b1: float
    b2: float
    bp1: float
    bp2: float

    @classmethod
    def of(cls, a: float, b: float, period_s: float) -> NominalModel:
        check_plant_ab(a, b)
        check(finite(period_s) and period_s > 0.0, "period_s", f"must be > 0, got {period_s}")
        am, bm = zoh_model(a, b, period_s)  # the one definition of (37)
        b1, b2 = float(bm[0]), float(bm[1])
        nb = b1 * b1 + b2 * b2
        return cls(a, b, period_s, float(am[0, 1]), float(am[1, 1]), b1, b2, b1 / nb, b2 / nb)

    def equivalent_input(self, x1: Signal, x2: Signal, x1_prev: Signal, x2_prev: Signal) -> Signal:
        """B⁺(x(k) − A·x(k−1)): the input that moves the nominal plant from x(k−1) to x(k)."""
        return self.bp1 * (x1 - x1_prev - self.a12 * x2_prev) + self.bp2 * (x2 - self.a22 * x2_prev)


# --------------------------------------------------------------------------- step I/O


class ReferenceSample:
    """Reference at sample k (filled by the caller; mutable, no allocation per step).

    ``y``, ``v``, ``a`` are x_d(t_k); ``y_next``/``v_next`` are x_d(t_k + T) (rmtc-ff's feed-forward).
    A delay-aware law also reads the reference where it acts and where it measures
    (:attr:`TrackingController.reference_offsets_s`): ``y_lead``/``v_lead`` at t_k + L,
    ``y_lead_next``/``v_lead_next`` at t_k + L + T and ``y_obs``/``v_obs`` at the sample instant
    t_k − age. :meth:`set` makes them equal to the undelayed ones (L = age = 0)."""

    __slots__ = ("a", "v", "v_lead", "v_lead_next", "v_next", "v_obs", "y", "y_lead", "y_lead_next", "y_next",
                 "y_obs")

    def __init__(self, y: float = 0.0, v: float = 0.0, a: float = 0.0, y_next: float = 0.0, v_next: float = 0.0):
        self.set(y, v, a, y_next, v_next)

    def set(self, y: float, v: float, a: float, y_next: float, v_next: float) -> ReferenceSample:
        self.y, self.v, self.a, self.y_next, self.v_next = y, v, a, y_next, v_next
        self.y_lead, self.v_lead, self.y_lead_next, self.v_lead_next = y, v, y_next, v_next
        self.y_obs, self.v_obs = y, v
        return self

    def set_shifted(self, y_lead: float, v_lead: float, y_lead_next: float, v_lead_next: float, y_obs: float,
                    v_obs: float) -> ReferenceSample:
        """The reference at t_k + L, t_k + L + T and t_k − age (after :meth:`set`)."""
        self.y_lead, self.v_lead, self.y_lead_next, self.v_lead_next = y_lead, v_lead, y_lead_next, v_lead_next
        self.y_obs, self.v_obs = y_obs, v_obs
        return self


class ControlOutput:
    """One step's output: the applied (saturated) input and its parts (telemetry, tests).

    u_v = clip(u_feedback_v + u_ff_v − psi_hat_v + u_nmc_v, ±u_max). ``u_nmc_v`` is the null-motion
    control input (33)–(34) added on this stage, NMC: n1 on the coarse stage and n2 on the fine stage
    of a dual-stage law (:class:`rmtc_hil.core.dual.NullMotionController`), 0 on a single stage."""

    __slots__ = ("error_m", "error_rate_mps", "psi_hat_v", "u_feedback_v", "u_ff_v", "u_nmc_v", "u_v", "velocity_mps")

    def __init__(self) -> None:
        self.u_v: Signal = 0.0
        self.u_feedback_v: Signal = 0.0
        self.psi_hat_v: Signal = 0.0
        self.u_ff_v: Signal = 0.0
        self.u_nmc_v: Signal = 0.0
        self.error_m: Signal = 0.0
        self.error_rate_mps: Signal = 0.0
        self.velocity_mps: Signal = 0.0

    def finish(self, u_v: Signal, u_feedback_v: Signal, u_nmc_v: Signal, error_m: Signal,
               error_rate_mps: Signal) -> None:
        """Record one step's applied input and its parts (ψ̂ and u_ff are set where computed)."""
        self.u_v = u_v
        self.u_feedback_v = u_feedback_v
        self.u_nmc_v = u_nmc_v
        self.error_m = error_m
        self.error_rate_mps = error_rate_mps


# --------------------------------------------------------------------------- float/array ops


def _clip_scalar(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


def _clip_array(x: Any, lo: Any, hi: Any) -> Any:
    return np.minimum(np.maximum(x, lo), hi)


def _sign_scalar(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _where_scalar(c: bool, x: Any, y: Any) -> Any:
    return x if c else y


@dataclass(frozen=True, slots=True)
class _Ops:
    """The element-wise operations a law uses, for floats (:data:`SCALAR_OPS`) or arrays (:data:`ARRAY_OPS`)."""

    clip: Any
    sign: Any
    abs: Any
    log1p: Any
    where: Any


SCALAR_OPS = _Ops(_clip_scalar, _sign_scalar, abs, math.log1p, _where_scalar)
ARRAY_OPS = _Ops(_clip_array, np.sign, np.abs, np.log1p, np.where)


def ops_for(x: Signal) -> _Ops:
    return ARRAY_OPS if isinstance(x, np.ndarray) else SCALAR_OPS


def zeros_like(x: Signal) -> Signal:
    return np.zeros_like(x, dtype=float) if isinstance(x, np.ndarray) else 0.0


# --------------------------------------------------------------------------- compensator


def saturate(ops: _Ops, u: Signal, u_max: float, comp: PerturbationCompensator | None,
             pred: DelayPredictor | None = None) -> Signal:
    """Clip to ±u_max and record the saturated total as this step's command: in the delay predictor
    when the law has one (it feeds the observers then), else in the compensator's own history."""
    u = ops.clip(u, -u_max, u_max)
    if pred is not None:
        pred.record(u)
    elif comp is not None:
        comp.record_applied(u)
    return u


def record_sent(pred: DelayPredictor | None, comp: PerturbationCompensator | None, u_sent: Signal) -> None:
    """The supervisor sent ``u_sent`` instead of this step's command: correct the history that
    :func:`saturate` wrote (the predictor's, else the compensator's)."""
    if pred is not None:
        pred.replace_last(u_sent)
    elif comp is not None:
        comp.replace_last_applied(u_sent)


class PerturbationCompensator:
    """ψ̂ of (19) (``feedforward=False``: the standard perturbation observer) or (21) (the RPC).

    Call :meth:`estimate` once per sample with x(k) and x_d(k), then :meth:`record_applied` with the
    input actually applied over [k, k+1) (after saturation, total)."""

    __slots__ = ("_u_hist", "_x1p", "_x2p", "_xd1p", "_xd2p", "delay", "feedforward", "model", "psi_b",
                 "psi_f_prev", "q_b", "q_f", "value")

    def __init__(self, model: NominalModel, q_gain: float, q_pole: float, *, feedforward: bool,
                 input_delay_samples: int = 0, q_order: int = 1) -> None:
        self.model = model
        self.feedforward = feedforward
        self.delay = int(input_delay_samples)
        self.q_b: FirstOrderFilter | SecondOrderFilter
        self.q_f: FirstOrderFilter | SecondOrderFilter
        if q_order == 1:
            self.q_b = FirstOrderFilter(q_gain, q_pole)
            self.q_f = FirstOrderFilter(q_gain, q_pole)
        else:  # see ControllerGains.q_order
            k = q_gain / (1.0 - q_pole)
            self.q_b = SecondOrderFilter.lead(k, q_pole)
            self.q_f = SecondOrderFilter.plain(k, q_pole)
        self.reset(0.0)

    def reset(self, position: Signal) -> None:
        z = zeros_like(position)
        self.q_b.reset(z)
        self.q_f.reset(z)
        self.value: Signal = z
        self.psi_b: Signal = z
        self.psi_f_prev: Signal = z
        self._x1p: Signal = position * 1.0
        self._x2p: Signal = z
        self._xd1p: Signal = position * 1.0
        self._xd2p: Signal = z
        # inputs applied over the last (delay + 1) periods; index 0 = the one applied over [k−1, k)
        self._u_hist: list[Signal] = [z] * (self.delay + 1)

    @property
    def applied_last(self) -> Signal:
        """The input applied over [k−1, k) as the plant saw it."""
        return self._u_hist[self.delay]

    def estimate(self, x1: Signal, x2: Signal, xd1: Signal, xd2: Signal, u_prev: Signal | None = None,
                 u_prev_f: Signal | None = None) -> Signal:
        """ψ̂(k) from x(k), x_d(k) and the input applied over [k−1, k) (``u_prev``; None = the one
        recorded ``delay`` steps ago). ``u_prev_f``: the input the RPC's feed-forward observer compares
        with the reference's (None = ``u_prev``; the delay-aware law passes the commanded u(k−1) and
        the reference where that command acts)."""
        m = self.model
        if u_prev is None:
            u_prev = self._u_hist[self.delay]
        self.psi_b = self.q_b.step(m.equivalent_input(x1, x2, self._x1p, self._x2p) - u_prev)
        psi = self.psi_b
        if self.feedforward:
            uf = u_prev if u_prev_f is None else u_prev_f
            psi_f = self.q_f.step(m.equivalent_input(xd1, xd2, self._xd1p, self._xd2p) - uf)
            psi = psi + psi_f - self.psi_f_prev
            self.psi_f_prev = psi_f
        self._x1p, self._x2p, self._xd1p, self._xd2p = x1, x2, xd1, xd2
        self.value = psi
        return psi

    def record_applied(self, u_applied: Signal) -> None:
        """The input computed this step (saturated, total), applied ``delay`` samples later."""
        h = self._u_hist
        if self.delay == 0:
            h[0] = u_applied
        else:  # shift: h[i] is the input computed i+1 steps ago... newest at the front
            h.insert(0, u_applied)
            h.pop()

    def replace_last_applied(self, u_sent: Signal) -> None:
        """The supervisor sent ``u_sent`` instead of the input recorded this step."""
        self._u_hist[0] = u_sent


# --------------------------------------------------------------------------- tracking laws


class TrackingController:
    """pd, pd-po, rmtc, rmtc-ff: a PD on e = y_d − x1 plus optional compensation/feed-forward.

    ``timing`` is the drive timing the law is designed for (:mod:`rmtc_hil.core.timing`; None = a
    whole-period delay of ``input_delay_samples`` and nothing else). With ``gains.delay_compensation``
    (the default) and a non-ideal timing, the law is delay-aware (:mod:`rmtc_hil.core.predictor`):
    the PD acts on the state predicted to where its command takes effect, the feed-forward leads by
    the same time and the observers compare against the input actually applied. Without it, only
    the observers' u(k−1) is shifted by the whole-period delay (the law as it was before)."""

    def __init__(self, kind: ControllerKind, model: NominalModel, gains: ControllerGains | None = None, *,
                 input_delay_samples: int = 0, timing: DriveTiming | None = None) -> None:
        check(not kind.is_ptos, "kind", f"{kind.value} is not a tracking law; use PtosController")
        check(input_delay_samples >= 0, "input_delay_samples", f"must be >= 0, got {input_delay_samples}")
        self.kind = kind
        self.model = model
        self.gains = gains if gains is not None else ControllerGains()
        self.period_s = model.period_s
        self.timing = (timing if timing is not None else DriveTiming(input_delay_samples=input_delay_samples))
        g = self.gains
        self.k_p = g.k_p
        self.k_d = g.k_d
        self.u_max = g.u_max_v
        self.rate_mode = g.error_rate
        self.use_ff = kind is ControllerKind.RMTC_FF
        self.reference_aided = self.use_ff and g.ff_reference_aided_observer
        compensate = kind in (ControllerKind.PD_PO, ControllerKind.RMTC, ControllerKind.RMTC_FF)
        rpc_ff = kind is ControllerKind.RMTC or (kind is ControllerKind.RMTC_FF and g.ff_keeps_rpc_feedforward)
        self.predictor = make_predictor(model, self.timing, g.delay_compensation, g.velocity_filter_w)
        self.compensator: PerturbationCompensator | None = (
            PerturbationCompensator(model, g.q_gain, g.q_pole, feedforward=rpc_ff,
                                    input_delay_samples=self.timing.input_delay_samples,
                                    q_order=g.q_order) if compensate else None
        )
        self.velocity = VelocityFilter(self.period_s, g.velocity_filter_w)
        self.error_filter = VelocityFilter(self.period_s, g.velocity_filter_w)
        self.reference_filter = VelocityFilter(self.period_s, g.velocity_filter_w)
        self.out = ControlOutput()
        self.ops = SCALAR_OPS
        self.reset(0.0)

    @property
    def reference_offsets_s(self) -> tuple[float, float]:
        """(L, −age): where the law needs the reference besides t_k and t_k + T (0, 0 = nowhere else)."""
        p = self.predictor
        return (0.0, 0.0) if p is None else (p.model.lead_s, -p.model.age_s)

    def reset(self, position_m: Signal, target_m: float | None = None) -> None:
        """At rest at ``position_m`` (float, or an array of shape (n,) to step n runs together)."""
        self.ops = ops_for(position_m)
        z = zeros_like(position_m)
        self.velocity.reset(position_m * 1.0, z)
        self.reference_filter.reset(position_m * 1.0, z)
        if self.compensator is not None:
            self.compensator.reset(position_m)
        if self.predictor is not None:
            self.predictor.reset(z)
        self.error_filter.reset(z, z)
        o = self.out
        o.u_v = o.u_feedback_v = o.psi_hat_v = o.u_ff_v = o.u_nmc_v = z
        o.error_m = o.error_rate_mps = o.velocity_mps = z

    def step(self, k: int, measured_position_m: Signal, ref: ReferenceSample, extra_v: Signal = 0.0) -> ControlOutput:
        """Sample k: measurement x1(k), reference x_d(k) (and x_d(k+1) for rmtc-ff), an extra input
        (the null-motion input of the dual stage) added before saturation."""
        if self.predictor is not None:
            return self._step_predicted(measured_position_m, ref, extra_v)
        x1 = measured_position_m
        x2 = self.velocity.step(x1)
        e = ref.y - x1
        filtered = self.rate_mode is ErrorRateMode.FILTERED_DIFFERENCE
        edot = self.error_filter.step(e) if filtered else ref.v - x2
        o = self.out
        u, mu = self._pd_ff(e, edot, extra_v, ref.y, ref.v, ref.y_next, ref.v_next)
        comp = self.compensator
        if comp is not None:
            # reference-aided velocity x2 + (ẏ_d − F39[y_d]): the filter's lag along the reference removed
            x2_obs = x2 + (ref.v - self.reference_filter.step(ref.y)) if self.reference_aided else x2
            psi = comp.estimate(x1, x2_obs, ref.y, ref.v)
            u = u - psi
            o.psi_hat_v = psi
        o.finish(saturate(self.ops, u, self.u_max, comp), mu, extra_v, e, edot)
        o.velocity_mps = x2
        return o

    def observe(self, measured_position_m: Signal, ref: ReferenceSample) -> tuple[Signal, Signal]:
        """Delay-aware path, first half: velocity, observer and prediction; returns (ŷ, v̂) at t_k + L."""
        pred = self.predictor
        assert pred is not None
        x1 = measured_position_m
        x2 = self.velocity.step(x1)
        u_prev = pred.begin()
        comp = self.compensator
        psi: Signal = 0.0
        if comp is not None:
            x2_obs = x2 + (ref.v_obs - self.reference_filter.step(ref.y_obs)) if self.reference_aided else x2
            if comp.feedforward:
                # the RPC's ψ̂_F in the frame the predictor makes undelayed: the reference where the last
                # command acts (t + L) against that command, u(k−1) as sent
                psi = comp.estimate(x1, x2_obs, ref.y_lead, ref.v_lead, u_prev, pred.hist[0])
            else:
                psi = comp.estimate(x1, x2_obs, ref.y_obs, ref.v_obs, u_prev)
            self.out.psi_hat_v = psi
        self.out.velocity_mps = x2
        return pred.predict(x1, x2, psi, u_prev)

    def _pd_ff(self, e: Signal, edot: Signal, extra_v: Signal, y0: Signal, v0: Signal, y1: Signal,
               v1: Signal) -> tuple[Signal, Signal]:
        """(u before compensation and saturation, μ): the PD, the extra input and, for rmtc-ff, the
        feed-forward that moves the reference from (y0, v0) to (y1, v1) over one period."""
        mu = self.k_p * e + self.k_d * edot
        u = mu + extra_v
        if self.use_ff:
            u_ff = self.model.equivalent_input(y1, v1, y0, v0)
            u = u + u_ff
            self.out.u_ff_v = u_ff
        return u, mu

    def _step_predicted(self, x1: Signal, ref: ReferenceSample, extra_v: Signal) -> ControlOutput:
        y_hat, v_hat = self.observe(x1, ref)
        e = ref.y_lead - y_hat
        # predicted, ė = ẏ_d(t+L) − v̂ in both modes: v̂ is the velocity itself (the filter's lag is
        # compensated in the prediction), so filtering the reference or the predicted error again would
        # bring back the very lag that was removed
        edot = ref.v_lead - v_hat
        o = self.out
        u, mu = self._pd_ff(e, edot, extra_v, ref.y_lead, ref.v_lead, ref.y_lead_next, ref.v_lead_next)
        if self.compensator is not None:
            u = u - o.psi_hat_v
        o.finish(saturate(self.ops, u, self.u_max, self.compensator, self.predictor), mu, extra_v, e, edot)
        return o

    def record_sent(self, u_sent: Signal) -> None:
        """The command that actually went to the drive this step (after the supervisor's clamps):
        the observers and the predictor take it in place of the one the law computed."""
        record_sent(self.predictor, self.compensator, u_sent)


def velocity_filter_lag_s(period_s: float, w: float) -> float:
    """The low-frequency lag of the filter (39): T/2 (backward difference) + T·w/(1−w) (the pole)."""
    return period_s * (0.5 + w / (1.0 - w))


def make_predictor(model: NominalModel, timing: DriveTiming, enabled: bool,
                   velocity_filter_w: float = 0.3) -> DelayPredictor | None:
    """The delay predictor of a law designed for ``timing`` (None: ideal timing, or switched off)."""
    if not enabled:
        return None
    t = timing.for_control()
    if t.is_ideal:
        return None
    return DelayPredictor(AugmentedModel.build(model.a, model.b, model.period_s, t), model.a, model.b,
                          velocity_filter_lag_s(model.period_s, velocity_filter_w))


class PtosController:
    """PTOS (35)–(36), h1 as corrected in docs/paper-notes.md: a regulator of the measured position to the target."""

    def __init__(self, kind: ControllerKind, a: float, b: float, period_s: float,
                 params: PtosParams | None = None) -> None:
        check(kind.is_ptos, "kind", f"{kind.value} is not a PTOS law")
        check(finite(a) and a > 0.0, "a", f"must be > 0, got {a}")
        check(finite(b) and b > 0.0, "b", f"must be > 0, got {b}")
        if params is None:
            params = PtosParams.continuous(a, b) if kind is ControllerKind.PTOS_CONTINUOUS else PtosParams()
        self.kind = kind
        self.params = params
        self.a = float(a)
        self.b = float(b)
        self.period_s = float(period_s)
        self.c_log = b / (a * a)
        self.a_over_b = a / b
        self.velocity = VelocityFilter(period_s, params.velocity_filter_w)
        self.out = ControlOutput()
        self.ops = SCALAR_OPS
        self.target: Signal = 0.0
        self.reset(0.0, 0.0)

    def reset(self, position_m: Signal, target_m: float | None = None) -> None:
        self.ops = ops_for(position_m)
        z = zeros_like(position_m)
        self.velocity.reset(position_m * 1.0, z)
        self.target = position_m * 1.0 if target_m is None else target_m
        o = self.out
        o.u_v = o.u_feedback_v = o.psi_hat_v = o.u_ff_v = o.u_nmc_v = z
        o.error_m = o.error_rate_mps = o.velocity_mps = z

    @property
    def reference_offsets_s(self) -> tuple[float, float]:
        """PTOS regulates to its target: it reads no reference."""
        return (0.0, 0.0)

    def record_sent(self, u_sent: Signal) -> None:
        """PTOS keeps no record of its past inputs: nothing to correct."""

    def h_star(self, e: Signal, x2: Signal) -> Signal:
        """h* of (36): the switching-curve function h1 where |e| > y_l, the linear h2 = −e + k1·x2 inside."""
        p = self.params
        ops = self.ops
        # (36): h1 (the switching-curve branch, outside the linear region) and h2 (the linear branch)
        h_curve = -e - ops.sign(x2) * (self.c_log * ops.log1p(self.a_over_b * ops.abs(x2)) - p.phi_m) + x2 / self.a
        h_linear = -e + p.k1_s * x2
        return ops.where(ops.abs(e) > p.y_l_m, h_curve, h_linear)

    def step(self, k: int, measured_position_m: Signal, ref: ReferenceSample | None = None,
             extra_v: Signal = 0.0) -> ControlOutput:
        """``ref`` is ignored (PTOS regulates to the target given at reset)."""
        p = self.params
        x1 = measured_position_m
        x2 = self.velocity.step(x1)
        e = self.target - x1
        ops = self.ops
        u_fb = -p.u_scale_v * ops.clip(self.h_star(e, x2) / p.phi_m, -1.0, 1.0)
        u = ops.clip(u_fb + extra_v, -p.u_max_v, p.u_max_v)
        o = self.out
        o.u_v = u
        o.u_feedback_v = u_fb
        o.u_nmc_v = extra_v
        o.error_m = e
        o.error_rate_mps = -x2
        o.velocity_mps = x2
        return o


Controller = TrackingController | PtosController


def make_controller(kind: ControllerKind, *, a: float, b: float, period_s: float,
                    gains: ControllerGains | None = None, ptos: PtosParams | None = None,
                    input_delay_samples: int = 0, timing: DriveTiming | None = None) -> Controller:
    """The controller of ``kind`` designed for the NOMINAL plant (a, b) at period T and the drive
    ``timing`` (None: a whole-period delay of ``input_delay_samples``). PTOS, the baseline, is
    delay-unaware whatever the timing."""
    if kind.is_ptos:
        return PtosController(kind, a, b, period_s, ptos)
    return TrackingController(kind, NominalModel.of(a, b, period_s), gains, input_delay_samples=input_delay_samples,
                              timing=timing)

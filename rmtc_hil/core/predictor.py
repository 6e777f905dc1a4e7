"""Delay-aware control: the nominal plant augmented with the drive's timing, and a state predictor.

A drive applies u_k only at t_k + (d + f)·T, through a current loop with lag τ, and the position the
law reads at t_k is ``age`` old (:mod:`rmtc_hil.core.timing`). A law that feeds back the measured
state then acts on a state that is (age + (d + f)·T + τ) out of date and, with the paper's gains,
limit-cycles at one period of delay. The remedy is the finite-spectrum-assignment / state-predictor
idea (Manitius & Olbrot 1979; Kwon & Pearson 1980; for sampled systems Åström & Wittenmark,
*Computer-Controlled Systems*, §7): everything the delay hides is known to the law (the commands it
has sent but the drive has not yet applied, and the drive's lag state), so it predicts the state at
the instant its new command takes effect and feeds that back. On the nominal plant the predicted
state is the true one, the loop's poles are those of the undelayed design (plus poles at the origin
for the delay), and the delay only shifts the response. Every law of the project uses it:

- the PD acts on ŷ, v̂ predicted to t_k + L, L = (d + f)·T + τ, against the reference at t_k + L;
- the feed-forward (rmtc-ff) leads by L: u_ff(k) = B⁺(x_d(t_k + L + T) − A·x_d(t_k + L));
- the observers (PO (19), RPC (21)) compare x(k) − A·x(k−1) with the increment the APPLIED commands
  cause over the same interval (delay, fraction and lag included): ψ_eq = B⁺(x(k) − A·x(k−1) − Δ(k−1));
- the fine stage and the null-motion control act on the predicted fine state.

The prediction is linear in (x1, x2, ζ, u(k−1) … u(k−M), ψ̂), ζ being the drive's lag state at the
sample instant, so :class:`AugmentedModel` computes the coefficients once (matrix exponentials of
the continuous plant + lag) and :class:`DelayPredictor` applies them per step on floats or arrays.
With ideal timing the predictor is bypassed: the laws are bit for bit the undelayed ones.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from rmtc_hil.core.filters import Signal
from rmtc_hil.core.timing import DriveTiming

FloatArray = NDArray[np.float64]


def _continuous(a: float, b: float, lag_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(Ac, Bc_setpoint, Bc_disturbance) of the state [y, v, z] (z: torque after the lag) or [y, v]."""
    if lag_s > 0.0:
        ac = np.array([[0.0, 1.0, 0.0], [0.0, -a, b], [0.0, 0.0, -1.0 / lag_s]])
        bc = np.array([0.0, 0.0, 1.0 / lag_s])
        bd = np.array([0.0, b, 0.0])
    else:
        ac = np.array([[0.0, 1.0], [0.0, -a]])
        bc = np.array([0.0, b])
        bd = bc.copy()
    return ac, bc, bd


def _expm_pair(ac: FloatArray, bc: FloatArray, h: float) -> tuple[FloatArray, FloatArray]:
    """(e^{Ac h}, ∫_0^h e^{Ac s} ds · Bc)."""
    n = ac.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = ac
    m[:n, n] = bc
    e = expm(m * h)
    return e[:n, :n], e[:n, n]


@dataclass(frozen=True)
class AugmentedModel:
    """Coefficients of the delay-augmented nominal model for one timing (module docstring).

    Commands are indexed relative to the current cycle: column i of the command blocks multiplies
    u(k−1−i), i = 0 … n_hist−1. ``pred_*`` map the sample-instant state to the state at t_k + L;
    ``obs_*`` give the increment Δ(k−1) over the last sample interval from zero state; ``zeta_*``
    update the lag state ζ between sample instants; ``ad`` is the 2×2 plant matrix over one period."""

    lead_s: float  #: L = (d + f)·T + τ: where the new command takes effect
    age_s: float  #: the nominal sample age
    n_hist: int
    has_lag: bool
    ad: FloatArray  #: (2, 2)
    bd: FloatArray  #: (2,) ZOH input matrix of (37) (a disturbance at the plant input)
    pred_x: FloatArray  #: (2, 2) on [x1, x2]
    pred_zeta: FloatArray  #: (2,)
    pred_u: FloatArray  #: (2, n_hist)
    pred_psi: FloatArray  #: (2,) a constant input disturbance ψ over the horizon
    obs_zeta: FloatArray  #: (2,)
    obs_u: FloatArray  #: (2, n_hist)
    zeta_zeta: float
    zeta_u: FloatArray  #: (n_hist,)

    @classmethod
    def build(cls, a: float, b: float, period_s: float, timing: DriveTiming) -> AugmentedModel:
        """The coefficients for plant (a, b), period T and ``timing`` (cached: they are immutable)."""
        return _build_cached(float(a), float(b), float(period_s), timing)

    @classmethod
    def _build(cls, a: float, b: float, period_s: float, timing: DriveTiming) -> AugmentedModel:
        T = float(period_s)
        d = timing.input_delay_samples
        f = timing.input_delay_fraction * T
        lag = timing.torque_lag_s
        age = timing.nominal_sample_age_s(T)
        lead = d * T + f + lag
        has_lag = lag > 0.0
        ac, bc, bdc = _continuous(a, b, lag)
        nx = ac.shape[0]
        n_hist = d + 3 + math.ceil(age / T + 1e-9)
        n_cols = nx + n_hist + 1  # state, u(k−1 … k−n_hist), u(k) (then held at u(k−1))

        def cmd_col(r: float) -> int:
            """Column of the command in force at relative time r (command k+j from (j + d)T + f)."""
            j = math.floor((r - d * T - f) / T + 1e-9)
            if j >= 0:
                return nx + n_hist  # u(k) itself: unknown, held at u(k−1) below
            i = -j - 1
            if i >= n_hist:
                raise AssertionError("history too short")  # pragma: no cover - n_hist covers the windows
            return nx + i

        def propagate(r0: float, r1: float) -> FloatArray:
            """Coefficients (nx, n_cols) of the state at r1, from the state at r0 and the commands."""
            s = np.zeros((nx, n_cols))
            s[:, :nx] = np.eye(nx)
            # break at every set-point change in (r0, r1)
            pts = [r0]
            j0 = math.floor((r0 - d * T - f) / T) + 1
            while True:
                t = (j0 + d) * T + f
                if t >= r1 - 1e-12:
                    break
                if t > r0 + 1e-12:
                    pts.append(t)
                j0 += 1
            pts.append(r1)
            for t0, t1 in itertools.pairwise(pts):
                e, g = _expm_pair(ac, bc, t1 - t0)
                col = cmd_col(0.5 * (t0 + t1))
                s = e @ s
                s[:, col] += g
            return s

        def hold_current(s: FloatArray) -> FloatArray:
            s = s.copy()
            s[:, nx] += s[:, nx + n_hist]
            s[:, nx + n_hist] = 0.0
            return s

        e_t, _ = _expm_pair(ac, bc, T)
        ad = e_t[:2, :2]
        _, bd2 = _expm_pair(ac[:2, :2] if has_lag else ac, np.array([0.0, b]), T)
        # prediction from the sample instant (−age) to +lead, the new command held at u(k−1)
        p = hold_current(propagate(-age, lead))
        horizon = age + lead
        _, p_psi = _expm_pair(ac, bdc, horizon) if horizon > 0.0 else (None, np.zeros(nx))
        # the last sample interval [−T − age, −age): increment from zero plant state
        w = propagate(-T - age, -age)
        if np.any(w[:, nx + n_hist] != 0.0):
            raise AssertionError("u(k) acts before it is computed")  # pragma: no cover
        zi = 2 if has_lag else None
        return cls(
            lead_s=lead, age_s=age, n_hist=n_hist, has_lag=has_lag, ad=ad, bd=np.asarray(bd2),
            pred_x=p[:2, :2].copy(),
            pred_zeta=p[:2, zi].copy() if zi is not None else np.zeros(2),
            pred_u=p[:2, nx:nx + n_hist].copy(),
            pred_psi=np.asarray(p_psi[:2]).copy(),
            obs_zeta=w[:2, zi].copy() if zi is not None else np.zeros(2),
            obs_u=w[:2, nx:nx + n_hist].copy(),
            zeta_zeta=float(w[zi, zi]) if zi is not None else 0.0,
            zeta_u=w[zi, nx:nx + n_hist].copy() if zi is not None else np.zeros(n_hist),
        )


@functools.lru_cache(maxsize=256)
def _build_cached(a: float, b: float, period_s: float, timing: DriveTiming) -> AugmentedModel:
    return AugmentedModel._build(a, b, period_s, timing)


class DelayPredictor:
    """Per-step state of the prediction: the command history and the lag state ζ.

    Per step k: :meth:`begin` (ζ advanced to the sample instant of k, Δ(k−1) formed), then
    :meth:`predict`, the law, :meth:`record` of the command it outputs; :meth:`replace_last` when
    the supervisor sent something else."""

    __slots__ = ("_a", "_b", "_bp", "_pu", "_pv", "_py", "hist", "model", "u_equivalent", "velocity_lag_s", "zeta")

    def __init__(self, model: AugmentedModel, a: float = 0.0, b: float = 0.0, velocity_lag_s: float = 0.0) -> None:
        self.model = model
        self._a, self._b = float(a), float(b)
        #: δ, the lag of the velocity filter the law reads (0 = take x2 as the velocity at the sample)
        self.velocity_lag_s = float(velocity_lag_s)
        m = model
        # plain-float coefficient rows (no numpy in the per-step path for floats)
        self._py = (float(m.pred_x[0, 0]), float(m.pred_x[0, 1]), float(m.pred_zeta[0]), float(m.pred_psi[0]))
        self._pv = (float(m.pred_x[1, 0]), float(m.pred_x[1, 1]), float(m.pred_zeta[1]), float(m.pred_psi[1]))
        nb = float(m.bd @ m.bd)
        self._bp = (float(m.bd[0]) / nb, float(m.bd[1]) / nb)
        bp = np.array(self._bp)
        #: u(k−1−i) weights of: ŷ, v̂, the equivalent applied input B⁺Δ, ζ
        self._pu = (
            [float(x) for x in m.pred_u[0]],
            [float(x) for x in m.pred_u[1]],
            [float(x) for x in bp @ m.obs_u],
            [float(x) for x in m.zeta_u],
            float(bp @ m.obs_zeta),
        )
        self.reset(0.0)

    def reset(self, like: Signal = 0.0) -> None:
        z = like * 0.0
        self.hist: list[Signal] = [z] * self.model.n_hist  # hist[i] = u(k−1−i) at step k
        self.zeta: Signal = z
        self.u_equivalent: Signal = z

    def begin(self) -> Signal:
        """Start step k: returns B⁺Δ(k−1), the input the applied commands were equivalent to over the
        last sample interval (the observers' u(k−1)); advances ζ to this step's sample instant."""
        w_obs, w_zeta, z_obs = self._pu[2], self._pu[3], self._pu[4]
        h = self.hist
        ue = z_obs * self.zeta
        zn = self.model.zeta_zeta * self.zeta
        has_lag = self.model.has_lag
        for i, u in enumerate(h):
            ue = ue + w_obs[i] * u
            if has_lag:
                zn = zn + w_zeta[i] * u
        self.zeta = zn
        self.u_equivalent = ue
        return ue

    def predict(self, x1: Signal, x2: Signal, psi: Signal, u_prev: Signal = 0.0) -> tuple[Signal, Signal]:
        """(ŷ, v̂) at t_k + L from the sample (x1, x2), the lag state, the commands and ψ̂.

        x2, the filter (39), lags the velocity by δ = T·(1/2 + w/(1−w)); it is first advanced by δ
        along the model, x2 + δ·(b·(ū + ψ̂) − a·x2), ū = ``u_prev`` the input applied over the last
        interval, so that the prediction starts from the velocity at the sample instant."""
        d = self.velocity_lag_s
        if d > 0.0:
            x2 = x2 + d * (self._b * (u_prev + psi) - self._a * x2)
        cy, cv = self._py, self._pv
        wy, wv = self._pu[0], self._pu[1]
        y = cy[0] * x1 + cy[1] * x2 + cy[2] * self.zeta + cy[3] * psi
        v = cv[0] * x1 + cv[1] * x2 + cv[2] * self.zeta + cv[3] * psi
        for i, u in enumerate(self.hist):
            y = y + wy[i] * u
            v = v + wv[i] * u
        return y, v

    def record(self, u: Signal) -> None:
        h = self.hist
        h.insert(0, u)
        h.pop()

    def replace_last(self, u: Signal) -> None:
        self.hist[0] = u

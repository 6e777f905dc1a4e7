"""An independent stage simulator for the identification tests (not rmtc_hil.core.plant).

H·ÿ + c·ẏ + k·y = u(t − d) − F(ẏ), integrated with the exact matrix exponential of the linear
part (scipy.linalg.expm) over ``substeps`` sub-intervals of each period, the friction held over
each sub-interval (exact for Coulomb friction while the direction is constant), with a stick
check when the velocity crosses zero. F: Coulomb C⁺/C⁻, optionally Stribeck
(sgn(ẏ)·(C + (C_s − C)·exp(−(ẏ/v_s)²))). The input is held (ZOH) and acts ``delay_periods``
periods late. The excitation law is a vectorised re-implementation of
:class:`rmtc_hil.core.excitation.ExcitationController` (PD on the plan's sweep reference,
feed-forward, multisine), optionally without the multisine (sweeps only). Position is measured
with Gaussian noise σ and quantised to ``count_m``. All seeds are simulated at once (arrays over
seeds), so a 20-seed sweep costs about one simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from rmtc_hil.core.excitation import ExcitationPlan
from rmtc_hil.core.identify import StageRecording


@dataclass(frozen=True)
class Stage:
    h: float
    c: float
    coulomb_pos_v: float
    coulomb_neg_v: float
    spring_v_per_m: float = 0.0  #: k (u volts per metre of displacement from the centre)
    stribeck_v: float = 0.0  #: C_s − C (extra friction at rest, both directions); 0: plain Coulomb
    stribeck_speed_mps: float = 1e-3  #: v_s

    @property
    def truth(self) -> np.ndarray:
        return np.array([self.h, self.c, self.coulomb_pos_v, self.coulomb_neg_v])


def simulate_open_loop(stage: Stage, u_v: np.ndarray, seed: int = 3, noise_m: float = 1e-6,
                       count_m: float = 1e-7, period_s: float = 1e-3) -> StageRecording:
    """The stage driven by a given u (no controller), from rest at 0."""
    return simulate(stage, None, [seed], noise_m=noise_m, count_m=count_m, period_s=period_s, u_open=u_v)[0]


def simulate(
    stage: Stage,
    plan: ExcitationPlan | None,
    seeds: list[int] | range,
    *,
    noise_m: float = 1e-6,
    count_m: float = 1e-7,
    period_s: float = 1e-3,
    delay_periods: float = 0.0,
    sweep_only: bool = False,
    substeps: int = 4,
    noise: np.ndarray | None = None,
    u_open: np.ndarray | None = None,
) -> list[StageRecording]:
    """One closed-loop recording per seed (the plan's excitation law against ``stage``), or, with
    ``u_open`` (and no plan), the stage driven by that u."""
    T = period_s
    hs = T / substeps
    S = len(seeds)
    if plan is None:
        if u_open is None:
            raise ValueError("simulate: give a plan or u_open")
        n = len(u_open)
        centre = 0.0
    else:
        n = math.floor(plan.total_s / T + 1e-9)
        centre = plan.centre_m
    t = np.arange(n) * T
    if plan is not None:
        ref = np.array([plan.reference(float(x)) for x in t])
        ms = np.zeros(n) if sweep_only else np.array([plan.multisine_v(float(x)) for x in t])
        ff = plan.ff_h * ref[:, 2] + plan.ff_c * ref[:, 1] + plan.ff_coulomb_v * np.sign(ref[:, 1]) + ms
    if noise is None:
        noise = np.stack([np.random.default_rng(s).standard_normal(n) for s in seeds], axis=1) * noise_m

    M = np.array([[0.0, 1.0], [-stage.spring_v_per_m / stage.h, -stage.c / stage.h]])
    aug = np.zeros((3, 3))
    aug[:2, :2] = M
    aug[1, 2] = 1.0 / stage.h
    E = expm(aug * hs)
    a11, a12, b1 = E[0, 0], E[0, 1], E[0, 2]
    a21, a22, b2 = E[1, 0], E[1, 1], E[1, 2]
    cs_pos = stage.coulomb_pos_v + stage.stribeck_v
    cs_neg = stage.coulomb_neg_v + stage.stribeck_v
    vs2 = stage.stribeck_speed_mps**2

    y = np.full(S, centre)
    v = np.zeros(S)
    y_meas = np.empty((n, S))
    u_rec = np.empty((n, S))
    v_hat = np.zeros(S)
    y_prev = np.zeros(S)
    # delay: the u acting at time t is u_{floor((t − d)/T)} (u before the start: 0)
    d_sub = round(delay_periods * substeps)
    if abs(d_sub - delay_periods * substeps) > 1e-9:
        raise ValueError("delay_periods must be a multiple of 1/substeps")
    u_hist = np.zeros((n + 2, S))
    for k in range(n):
        ym = y + noise[k]
        if count_m > 0:
            ym = np.round(ym / count_m) * count_m
        y_meas[k] = ym
        if k > 0:
            v_hat = 0.3 * v_hat + 0.7 * (ym - y_prev) / T
        y_prev = ym
        if plan is None:
            u = np.full(S, float(u_open[k]))  # type: ignore[index]
        else:
            u = plan.kp_v_per_m * (ref[k, 0] - ym) + plan.kd_v_per_mps * (ref[k, 1] - v_hat) + ff[k]
            u = np.clip(u, -plan.u_max_v, plan.u_max_v)
        u_rec[k] = u
        u_hist[k] = u
        for j in range(substeps):
            idx = (k * substeps + j - d_sub) // substeps
            ua = u_hist[idx] if idx >= 0 else 0.0
            net = ua - stage.spring_v_per_m * (y - centre)
            if stage.stribeck_v > 0.0:
                ex = stage.stribeck_v * np.exp(-(v * v) / vs2)
                f_pos, f_neg = stage.coulomb_pos_v + ex, stage.coulomb_neg_v + ex
            else:
                f_pos, f_neg = stage.coulomb_pos_v, stage.coulomb_neg_v
            stuck = v == 0.0
            fr = np.where(v > 0, f_pos, np.where(v < 0, -f_neg, 0.0))
            # at rest: breaks away above C_s, else friction cancels the net force
            fr = np.where(stuck, np.where(net > cs_pos, f_pos, np.where(net < -cs_neg, -f_neg, net)), fr)
            drive = ua - fr
            yc = y - centre
            y_new = a11 * yc + a12 * v + b1 * drive + centre
            v_new = a21 * yc + a22 * v + b2 * drive
            hold = stuck & (np.abs(net) <= np.where(net > 0, cs_pos, cs_neg))
            crossed = (v * v_new < 0.0) | hold
            v = np.where(crossed, 0.0, v_new)
            y = np.where(hold, y, y_new)
    return [StageRecording.from_arrays(t, u_rec[:, i], y_meas[:, i], "coarse") for i in range(S)]

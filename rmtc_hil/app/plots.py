"""Matplotlib figures of simulated runs (``simulate --plot``, ``reproduce``).

Uses :class:`matplotlib.figure.Figure` directly (the Agg canvas, no pyplot state, no display).
Positions in mm, errors in µm, inputs in V, times in s.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from rmtc_hil.core.controllers import PtosParams
from rmtc_hil.core.sim import DualStageScenario, SimResult
from rmtc_hil.errors import UsageError

MM = 1e3
UM = 1e6
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def u_limits(result: SimResult) -> list[float]:
    """|u| limits per stage (coarse first) of the run's scenario."""
    sc = result.scenario
    if isinstance(sc, DualStageScenario):
        return [sc.coarse_gains.u_max_v, sc.fine_gains.u_max_v]
    if sc.controller.is_ptos:
        return [(sc.ptos or PtosParams()).u_max_v]
    return [sc.gains.u_max_v]


def save(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG (UsageError naming the path when it cannot be written)."""
    p = Path(path)
    try:
        fig.savefig(p, dpi=110, format="png")
    except OSError as exc:
        raise UsageError(f"cannot write the plot {p}: {exc.strerror or exc}") from None
    return p


def _band(ax: Axes, band_um: float) -> None:
    ax.axhline(band_um, color="0.5", lw=0.8, ls="--")
    ax.axhline(-band_um, color="0.5", lw=0.8, ls="--")


def _tf(ax: Axes, t_f: float) -> None:
    ax.axvline(t_f, color="0.6", lw=0.8, ls=":")


def _finish(fig: Figure, ax: Axes, xlabel: str, ylabel: str, title: str) -> Figure:
    """The axis labels, grid and legend of a one-axes figure, and its title."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def run_figure(result: SimResult, title: str = "") -> Figure:
    """One run: end point vs MTT, tracking error, distance to target, u with ±u_max (and the fine
    stroke with ±R for the dual stage)."""
    s = result.series
    t = s["t"]
    sc = result.scenario
    dual = isinstance(sc, DualStageScenario)
    traj = result.trajectory
    band_um = sc.settings.settle_band_m * UM
    n_rows = 5 if dual else 4
    fig = Figure(figsize=(8.0, 2.0 * n_rows + 0.6), layout="constrained")
    axs = fig.subplots(n_rows, 1, sharex=True)
    ax = axs[0]
    ax.plot(t, s["y_d"] * MM, color="0.3", ls="--", lw=1.0, label="MTT y_d")
    ax.plot(t, s["y"] * MM, color=COLORS[0], lw=1.2, label="end point y" if dual else "y")
    if dual:
        ax.plot(t, s["y1"] * MM, color=COLORS[1], lw=1.0, label="coarse y1")
    ax.set_ylabel("position [mm]")
    ax.legend(loc="lower right", fontsize=8)
    _tf(ax, traj.t_f)

    ax = axs[1]
    ax.plot(t, s["e"] * UM, color=COLORS[0], lw=1.0, label="y_d − y")
    if dual:
        ax.plot(t, (s["y_d"] - s["y1"]) * UM, color=COLORS[1], lw=0.8, label="coarse y_d − y1")
    ax.set_ylabel("tracking error [µm]")
    ax.legend(loc="upper right", fontsize=8)
    _tf(ax, traj.t_f)

    ax = axs[2]
    ax.plot(t, (s["y"] - traj.target) * UM, color=COLORS[0], lw=1.0)
    ax.set_yscale("symlog", linthresh=band_um)
    _band(ax, band_um)
    ax.set_ylabel("y − D [µm]\n(symlog)")
    _tf(ax, traj.t_f)

    ax = axs[3]
    limits = u_limits(result)
    ax.plot(t, s["u"], color=COLORS[0], lw=1.0, label="u1 (coarse)" if dual else "u")
    if dual:
        ax.plot(t, s["u2"], color=COLORS[2], lw=0.8, label="u2 (fine)")
    for i, lim in enumerate(limits):
        c = COLORS[0] if i == 0 else COLORS[2]
        ax.axhline(lim, color=c, lw=0.7, ls="--")
        ax.axhline(-lim, color=c, lw=0.7, ls="--")
    ax.set_ylabel("input [V]")
    ax.legend(loc="upper right", fontsize=8)
    _tf(ax, traj.t_f)

    if dual:
        assert isinstance(sc, DualStageScenario)
        ax = axs[4]
        r_um = sc.fine_range_m * UM
        ax.plot(t, s["y2"] * UM, color=COLORS[2], lw=1.0, label="fine stroke y2")
        ax.axhline(r_um, color="tab:red", lw=0.8, ls="--", label="±R")
        ax.axhline(-r_um, color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel("fine stroke [µm]")
        ax.legend(loc="upper right", fontsize=8)
        _tf(ax, traj.t_f)
    axs[-1].set_xlabel("t [s]  (dotted: t_f of the MTT)")
    fig.suptitle(title or _default_title(result), fontsize=10)
    return fig


def _default_title(result: SimResult) -> str:
    m = result.modes
    sc = result.scenario
    stage = "dual stage" if isinstance(sc, DualStageScenario) else "single stage"
    rate = f", ė {m['error_rate']}" if "error_rate" in m else ""
    delay = m.get("input_delay_samples", 0)
    return f"{stage}, {m.get('controller', '?')}{rate}, input delay {delay}, seed {result.seed}"


# --------------------------------------------------------------------------- reproduce figures


def mtt_phase_figure(curves: Sequence[tuple[str, Any, Any]], title: str) -> Figure:
    """Phase plane (velocity vs position) of several trajectories: (label, y [m], v [m/s])."""
    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for i, (label, y, v) in enumerate(curves):
        ax.plot(np.asarray(y) * MM, np.asarray(v) * MM, color=COLORS[i % len(COLORS)], lw=1.3, label=label)
    return _finish(fig, ax, "position y [mm]", "velocity ẏ [mm/s]", title)


def mtt_time_figure(t: Any, curves: Sequence[tuple[str, Any, Any]], marks: Sequence[tuple[str, float]],
                    title: str) -> Figure:
    """Position and velocity vs time of several trajectories, with vertical marks (t_s, t_f)."""
    fig = Figure(figsize=(7.5, 5.5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for i, (label, y, v) in enumerate(curves):
        c = COLORS[i % len(COLORS)]
        ax1.plot(t, np.asarray(y) * MM, color=c, lw=1.3, label=label)
        ax2.plot(t, np.asarray(v) * MM, color=c, lw=1.3, label=label)
    for label, x in marks:
        for ax in (ax1, ax2):
            ax.axvline(x, color="0.6", lw=0.8, ls=":")
        ax1.annotate(label, (x, 0.0), xytext=(3, 4), textcoords="offset points", fontsize=7, color="0.35")
    ax1.set_ylabel("(a) position [mm]")
    ax2.set_ylabel("(b) velocity [mm/s]")
    ax2.set_xlabel("t [s]")
    for ax in (ax1, ax2):
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def errata_figure(t: Any, printed: Any, corrected: Any, target_m: float, title: str) -> Figure:
    """Deceleration arc: the printed (14) against the corrected one."""
    fig = Figure(figsize=(7.0, 3.8), layout="constrained")
    ax = fig.subplots()
    ax.plot(t, np.asarray(corrected) * MM, color=COLORS[0], lw=1.4, label="(14) corrected (docs/paper-notes.md)")
    ax.plot(t, np.asarray(printed) * MM, color=COLORS[3], lw=1.4, ls="--", label="(14) as printed")
    ax.axhline(target_m * MM, color="0.5", lw=0.8, ls=":", label="target D")
    return _finish(fig, ax, "t [s] (deceleration phase t_s ≤ t ≤ t_f)", "position [mm]", title)


def cases_figure(runs: Sequence[Sequence[SimResult]], row_labels: Sequence[str], case_labels: Sequence[str],
                 title: str) -> Figure:
    """Grid: one column per case; per controller (``runs[i]`` = one result per case) two rows:
    the distance to the target y − D (symlog, ±band) and the tracking error y_d − y."""
    n_ctrl = len(runs)
    n_case = len(case_labels)
    fig = Figure(figsize=(3.2 * n_case, 2.3 * 2 * n_ctrl + 0.6), layout="constrained")
    axs = np.atleast_2d(fig.subplots(2 * n_ctrl, n_case, sharex=True, squeeze=False))
    for i, per_case in enumerate(runs):
        for j, r in enumerate(per_case):
            s = r.series
            band_um = r.scenario.settings.settle_band_m * UM
            ax = axs[2 * i, j]
            ax.plot(s["t"], (s["y"] - r.trajectory.target) * UM, color=COLORS[i % len(COLORS)], lw=1.0)
            ax.set_yscale("symlog", linthresh=band_um)
            _band(ax, band_um)
            _tf(ax, r.trajectory.t_f)
            ax.set_xlim(0.2, float(s["t"][-1]))
            if i == 0:
                ax.set_title(case_labels[j], fontsize=9)
            ax = axs[2 * i + 1, j]
            ax.plot(s["t"], s["e"] * UM, color=COLORS[i % len(COLORS)], lw=1.0)
            _tf(ax, r.trajectory.t_f)
            if j == 0:
                axs[2 * i, j].set_ylabel(f"{row_labels[i]}\ny − D [µm]")
                ax.set_ylabel(f"{row_labels[i]}\ny_d − y [µm]")
    for j in range(n_case):
        axs[-1, j].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    return fig


def friction_figure(ptos: SimResult, rmtc: Sequence[tuple[str, SimResult]], psi_true: Any, title: str) -> Figure:
    """Fig. 10-like: case 3, distance to target of PTOS vs RMTC, and ψ̂ of the RMTC laws against the
    matched perturbation ψ = −F(ẏ) the friction puts on the input."""
    fig = Figure(figsize=(8.0, 6.5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    band_um = ptos.scenario.settings.settle_band_m * UM
    s = ptos.series
    ax1.plot(s["t"], (s["y"] - ptos.trajectory.target) * UM, color=COLORS[3], lw=1.0, label="PTOS (printed set)")
    for i, (label, r) in enumerate(rmtc):
        ax1.plot(r.series["t"], (r.series["y"] - r.trajectory.target) * UM, color=COLORS[i], lw=1.0, label=label)
    ax1.set_yscale("symlog", linthresh=band_um)
    _band(ax1, band_um)
    _tf(ax1, ptos.trajectory.t_f)
    ax1.set_ylabel("(a) y − D [µm] (symlog)")
    ax1.legend(fontsize=8)
    ax2.plot(s["t"], psi_true, color="k", lw=1.2, label="ψ = −F(ẏ) (friction on the input)")
    for i, (label, r) in enumerate(rmtc):
        ax2.plot(r.series["t"], r.series["psi_hat"], color=COLORS[i], lw=0.9, label=f"ψ̂ {label}")
    ax2.set_ylabel("(b) perturbation [V]")
    ax2.set_xlabel("t [s]")
    ax2.set_ylim(-0.4, 0.4)
    ax2.legend(fontsize=8, loc="lower right")
    _tf(ax2, ptos.trajectory.t_f)
    fig.suptitle(title, fontsize=10)
    return fig


def dual_figure(runs: Sequence[tuple[str, SimResult]], coarse_alone: SimResult | None, title: str) -> Figure:
    """Fig. 11-like: per run (column) end point vs MTT error, coarse error, fine stroke vs ±R,
    distance to the target (with the coarse stage alone for comparison)."""
    n = len(runs)
    fig = Figure(figsize=(5.0 * n, 9.0), layout="constrained")
    axs = np.atleast_2d(fig.subplots(4, n, sharex=True, squeeze=False))
    for j, (label, r) in enumerate(runs):
        s = r.series
        sc = r.scenario
        assert isinstance(sc, DualStageScenario)
        band_um = sc.settings.settle_band_m * UM
        ax = axs[0, j]
        ax.plot(s["t"], s["y_d"] * MM, color="0.3", ls="--", lw=1.0, label="MTT")
        ax.plot(s["t"], s["y"] * MM, color=COLORS[0], lw=1.2, label="end point y1 + y2")
        ax.plot(s["t"], s["y1"] * MM, color=COLORS[1], lw=0.9, label="coarse y1")
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
        ax = axs[1, j]
        ax.plot(s["t"], (s["y_d"] - s["y1"]) * UM, color=COLORS[1], lw=0.9, label="coarse y_d − y1")
        ax.plot(s["t"], s["e"] * UM, color=COLORS[0], lw=1.0, label="end point y_d − y")
        ax.legend(fontsize=7)
        ax = axs[2, j]
        r_um = sc.fine_range_m * UM
        ax.plot(s["t"], s["y2"] * UM, color=COLORS[2], lw=1.0, label="fine stroke y2")
        ax.axhline(r_um, color="tab:red", lw=0.8, ls="--", label="±R")
        ax.axhline(-r_um, color="tab:red", lw=0.8, ls="--")
        ax.legend(fontsize=7)
        ax = axs[3, j]
        ax.plot(s["t"], (s["y"] - r.trajectory.target) * UM, color=COLORS[0], lw=1.0, label="dual end point")
        if coarse_alone is not None:
            c = coarse_alone.series
            ax.plot(c["t"], (c["y"] - coarse_alone.trajectory.target) * UM, color=COLORS[1], lw=0.9,
                    label="coarse stage alone")
        ax.set_yscale("symlog", linthresh=band_um)
        _band(ax, band_um)
        ax.legend(fontsize=7)
        ax.set_xlabel("t [s]")
        for a in axs[:, j]:
            _tf(a, r.trajectory.t_f)
    axs[0, 0].set_ylabel("position [mm]")
    axs[1, 0].set_ylabel("tracking error [µm]")
    axs[2, 0].set_ylabel("fine stroke [µm]")
    axs[3, 0].set_ylabel("y − D [µm] (symlog)")
    fig.suptitle(title, fontsize=10)
    return fig


def tracking_figure(t: Any, reference_m: Any, errors: Sequence[tuple[str, Any]], disturbance_v: Any,
                    title: str) -> Figure:
    """Fig. 13-like: (a) tracking error per law, (b) the reference and the input disturbance."""
    fig = Figure(figsize=(8.0, 6.0), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for i, (label, e) in enumerate(errors):
        ax1.plot(t, np.asarray(e) * UM, color=COLORS[i % len(COLORS)], lw=0.9, label=label)
    ax1.set_ylabel("(a) tracking error y_d − y [µm]")
    ax1.grid(True, lw=0.3)
    ax1.legend(fontsize=8, loc="upper right")
    ax2.plot(t, np.asarray(reference_m) * MM, color="k", lw=1.2, label="reference y_d [mm]")
    ax2.set_ylabel("(b) reference [mm]")
    ax2.set_xlabel("t [s]")
    ax3 = ax2.twinx()
    ax3.plot(t, disturbance_v, color="0.6", lw=0.8, ls="--", label="ψ(t) [V]")
    ax3.set_ylabel("disturbance [V]", color="0.4")
    ax2.legend(fontsize=8, loc="upper left")
    ax3.legend(fontsize=8, loc="upper right")
    fig.suptitle(title, fontsize=10)
    return fig


__all__ = [
    "cases_figure",
    "dual_figure",
    "errata_figure",
    "friction_figure",
    "mtt_phase_figure",
    "mtt_time_figure",
    "run_figure",
    "save",
    "tracking_figure",
    "u_limits",
]

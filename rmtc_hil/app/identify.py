"""``rmtc-hil identify``: identify H, c and Coulomb friction (+/−) of each stage.

Two ways (docs/identification.md):

- ``rmtc-hil identify --recording FILE [--stage S] --out FILE.yaml``: fit offline from a recording,
  a CSV (columns ``t_s,u_v,y_m`` for one stage, or ``t_s,<stage>_u_v,<stage>_y_m`` per stage) or a
  telemetry ``.rrd`` (channels ``<stage>/u_v`` and ``<stage>/position_m``).
- ``rmtc-hil identify CONFIG [--stage coarse|fine] [--out FILE.yaml]``: a closed-loop excitation
  experiment on the bus of a daemon config (its drives, its in-process emulator when it has an
  ``emulator:`` section), one stage after the other (the other stages are held by a PD), then the
  same fit. Ctrl-C (SIGINT) or SIGTERM aborts; the drives are disabled on every exit path.

The output YAML (schema :class:`~rmtc_hil.core.identify.IdentificationReport`) holds per stage a
``plant`` mapping (StageParams: a, b, coulomb_pos_v, coulomb_neg_v), a ``nominal`` mapping (a, b) and
H, c with 95 % intervals and the validation fit. On a terminal, a progress bar per stage on the
bus (advanced by a helper thread from the experiment's cycle count, never from the cycle itself).

Keys per stage (those before ``input_delay_ci95_s`` keep their earlier meaning):

- ``plant``, ``nominal``, ``h``, ``c``, ``ci95`` (95 % half-widths of h, c, coulomb_pos_v,
  coulomb_neg_v), ``fit_percent``, ``fit_percent_velocity``, ``samples_used``, ``duration_s``,
  ``period_s``, ``noise_std_m``, ``warnings``;
- ``input_delay_s``: the input delay the fit used [s] (u_k acts from t_k + d); offline it is now
  *estimated* with the parameters unless ``--input-delay`` gives it (on the bus: the configured drive
  timing, as before); it may come out slightly negative (u recorded late);
- ``input_delay_ci95_s``: its 95 % half-width (0 when given); ``input_delay_estimated``: whether it was;
- ``validation_ok``: the better of the validation fits (position, velocity) reached the threshold
  (50 %); below it identify exits 2 and writes nothing, unless ``--force`` (then false here, and a
  warning says so);
- ``diagnostics`` (when the output-error fit ran): ``spring_v_per_m`` and ``spring_t`` (a force
  k·y the residual asks for, its t statistic), ``stribeck_v``, ``stribeck_speed_mps``, ``stribeck_t``
  (extra friction near rest, ΔC·e^{−|ẏ|/v₁}), ``residual_rms_m`` (output-error position residual),
  ``noise_ratio`` (that residual over the encoder noise; ≈ 1 when the model explains the data),
  ``whiteness_q``, ``whiteness_p`` (Ljung–Box over 20 lags). A term is flagged in ``warnings`` when
  |t| > 6 and it is at least 0.5 % of the rms input.

Bad input (t not in seconds, y not in metres, a non-UTF-8 CSV, an image format matplotlib cannot
write) is refused with one line and exit status 2 before any fitting or writing.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import datetime
import logging
import math
import sys
import threading
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import yaml

from rmtc_hil.app import progress
from rmtc_hil.app.output import print_json
from rmtc_hil.core.excitation import (
    ExcitationController,
    ExcitationLimits,
    ExcitationPlan,
    design_excitation,
)
from rmtc_hil.core.identify import (
    STAGE_NAMES,
    FitOptions,
    Identification,
    IdentificationWarning,
    StageRecording,
    identify,
    report_dict,
)
from rmtc_hil.core.plant import StageParams
from rmtc_hil.errors import IdentificationError, RmtcError, SafetyTrip, UsageError

NS = 1_000_000_000
DEFAULT_SECONDS = 20.0

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------- recordings
_T_NAMES = ("t_s", "t", "time_s")
_U_NAMES = ("u_v", "u")
_Y_NAMES = ("y_m", "y", "position_m")


def read_csv(path: str | Path, stage: str | None = None) -> dict[str, StageRecording]:
    """A CSV with a header: ``t_s,u_v,y_m`` (one stage, named ``stage`` or coarse) or
    ``t_s,<stage>_u_v,<stage>_y_m`` for each stage (aliases: t, u, y, position_m)."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:  # -sig: a byte-order mark is not a header
            rows = list(csv.reader(row for row in fh if not row.lstrip().startswith("#")))
    except UnicodeDecodeError as exc:
        raise IdentificationError(f"{p}: not a UTF-8 text CSV (byte 0x{exc.object[exc.start]:02X} at offset "
                                  f"{exc.start}); expected t_s,u_v,y_m rows or a .rrd recording") from None
    except csv.Error as exc:
        raise IdentificationError(f"{p}: not a CSV ({exc})") from None
    except OSError as exc:
        raise UsageError(f"--recording: cannot read {p}: {exc.strerror}") from None
    if len(rows) < 2:
        raise IdentificationError(f"{p}: expected a header line and data rows")
    header = [h.strip() for h in rows[0]]
    try:
        data = np.array([[float(x) for x in r] for r in rows[1:] if r], dtype=np.float64)
    except ValueError as exc:
        raise IdentificationError(f"{p}: a value is not a number ({exc})") from None
    if data.ndim != 2 or data.shape[1] != len(header):
        raise IdentificationError(f"{p}: every row needs {len(header)} values (the header's columns)")

    def col(names: Sequence[str]) -> int | None:
        for n in names:
            if n in header:
                return header.index(n)
        return None

    it = col(_T_NAMES)
    if it is None:
        raise IdentificationError(f"{p}: no time column (expected one of {', '.join(_T_NAMES)}), got {header}")
    t = data[:, it]
    out: dict[str, StageRecording] = {}
    iu, iy = col(_U_NAMES), col(_Y_NAMES)
    if iu is not None and iy is not None:
        name = stage or "coarse"
        out[name] = StageRecording.from_arrays(t, data[:, iu], data[:, iy], name)
        return out
    for name in STAGE_NAMES:
        iu = col([f"{name}_{n}" for n in _U_NAMES])
        iy = col([f"{name}_{n}" for n in _Y_NAMES])
        if iu is not None and iy is not None and (stage is None or stage == name):
            out[name] = StageRecording.from_arrays(t, data[:, iu], data[:, iy], name)
    if not out:
        raise IdentificationError(
            f"{p}: no u/y columns: expected t_s,u_v,y_m or t_s,<stage>_u_v,<stage>_y_m "
            f"(stage in {', '.join(STAGE_NAMES)}), got {header}"
        )
    return out


def write_csv(path: str | Path, recordings: Mapping[str, StageRecording]) -> None:
    """The inverse of :func:`read_csv` (per-stage columns on the first stage's time base)."""
    names = list(recordings)
    n = min(len(r) for r in recordings.values())
    t = recordings[names[0]].t_s[:n]
    cols = [t]
    header = ["t_s"]
    for name in names:
        header += [f"{name}_u_v", f"{name}_y_m"]
        cols += [recordings[name].u_v[:n], recordings[name].y_m[:n]]
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, np.column_stack(cols), delimiter=",", fmt="%.12g")


def read_rrd_recording(path: str | Path, stage: str | None = None) -> dict[str, StageRecording]:
    """Stages with ``<stage>/u_v`` and ``<stage>/position_m`` in a telemetry recording.

    Time is the cycle index times the period (the loop's grid; the period is the median spacing
    of the monotonic timeline per cycle)."""
    try:
        from rmtc_hil.edge.telemetry import read_rrd
    except ImportError as exc:  # pragma: no cover - the telemetry layer ships with the package
        raise IdentificationError(f"{path}: cannot read .rrd files ({exc})") from None
    contents = read_rrd(path)
    out: dict[str, StageRecording] = {}
    for name in STAGE_NAMES:
        if stage is not None and stage != name:
            continue
        us = contents.scalars.get(f"{name}/u_v")
        ys = contents.scalars.get(f"{name}/position_m")
        if us is None or ys is None:
            continue
        cyc, iu, iy = np.intersect1d(us.cycle, ys.cycle, return_indices=True)
        if len(cyc) < 3:
            continue
        dc = np.diff(cyc).astype(np.float64)
        dm = np.diff(ys.monotonic_ns[iy]).astype(np.float64)
        period = float(np.median(dm / dc)) * 1e-9 if np.any(dm > 0) else 1e-3
        if not period > 0:
            period = 1e-3
        t = (cyc - cyc[0]).astype(np.float64) * period
        out[name] = StageRecording.from_arrays(t, us.values[iu], ys.values[iy], name)
    if not out:
        want = f"{stage}/u_v and {stage}/position_m" if stage else "<stage>/u_v and <stage>/position_m"
        raise IdentificationError(f"{path}: no stage with {want} in the recording")
    return out


#: a recording to fit is at most this large (a 20 s CSV at 1 kHz is ~1 MB; an hour's .rrd ~2 GB)
MAX_RECORDING_BYTES = 4 << 30


def read_recording(path: str | Path, stage: str | None = None) -> dict[str, StageRecording]:
    """A CSV or .rrd recording: a regular file (not a device or a FIFO, which would never end), of
    bounded size; every failure is one line."""
    import stat

    p = Path(path)
    shown = str(p) if len(str(p)) <= 120 else str(p)[:119] + "…"
    try:
        st = p.stat()
    except FileNotFoundError:
        raise UsageError(f"--recording: {shown}: no such file") from None
    except OSError as exc:
        raise UsageError(f"--recording: {shown}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise UsageError(f"--recording: {shown}: not a regular file (a CSV or .rrd recording)")
    if st.st_size > MAX_RECORDING_BYTES:
        raise UsageError(f"--recording: {shown}: {st.st_size} bytes, larger than a recording to fit")
    if p.suffix.lower() == ".rrd":
        return read_rrd_recording(p, stage)
    return read_csv(p, stage)


# ----------------------------------------------------------------------------------- outputs
def fit_all(
    recordings: Mapping[str, StageRecording], options: FitOptions | None = None
) -> dict[str, Identification]:
    """Fit every stage of ``recordings`` (name -> its Identification); the fits' warnings go to the log."""
    out: dict[str, Identification] = {}
    for name, rec in recordings.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", IdentificationWarning)
            out[name] = identify(rec, options)
        for w in caught:
            log.warning("%s", w.message)
    return out


def render_yaml(results: Mapping[str, Identification], source: str) -> str:
    """The YAML `identify --out` writes and `tune` reads: per stage the plant, (a, b), H, c, C±,
    their intervals, the delay, the fits and the diagnostics."""
    lines = [
        f"# rmtc-hil identify ({datetime.datetime.now(datetime.UTC).isoformat(timespec='seconds')}), from {source}",
        "# Model H·ÿ + c·ẏ = u − C_f·sgn(ẏ) (u in volts of the control law); a = c/H, b = 1/H.",
        "# <stage>.plant is a StageParams mapping (emulator stages[].plant); <stage>.nominal goes to the",
        "# daemon's control.nominal (coarse) / control.fine.nominal (fine). ci95: 95 % half-widths.",
    ]
    for name, ident in results.items():
        f, v = ident.fit, ident.validation
        lines.append(
            f"# {name}: H = {f.h:.6g} ± {f.ci95['h']:.2g}, c = {f.c:.6g} ± {f.ci95['c']:.2g}, "
            f"C_f+ = {f.coulomb_pos_v:.5g} ± {f.ci95['coulomb_pos_v']:.2g} V, "
            f"C_f- = {f.coulomb_neg_v:.5g} ± {f.ci95['coulomb_neg_v']:.2g} V; fit {v.fit_percent:.2f} %"
        )
    body = yaml.safe_dump(report_dict(results, source), sort_keys=False, default_flow_style=None, width=110)
    return "\n".join(lines) + "\n" + body


def write_plot(
    path: str | Path, recordings: Mapping[str, StageRecording], results: Mapping[str, Identification],
    source: str = "",
) -> None:
    """One column per stage: position measured vs model, the residual y − ŷ in µm (at a 99 % fit the
    two curves lie on top of each other; the residual shows what is left), velocity, and u; the
    fitted values with their 95 % intervals and the source file on the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(4, len(names), figsize=(7 * len(names), 10.5), sharex="col", squeeze=False,
                             gridspec_kw={"height_ratios": [1.2, 1.0, 1.0, 0.7]})
    for j, name in enumerate(names):
        v = results[name].validation
        f = results[name].fit
        t = v.t_s
        ax = axes[0][j]
        ax.plot(t, v.y_measured_m * 1e3, lw=0.8, label="measured")
        ax.plot(t, v.y_model_m * 1e3, lw=0.8, ls="--", label=f"model (fit {v.fit_percent:.2f} %)")
        ax.set_ylabel("position [mm]")
        ax.set_title(f"{name}: measured vs identified model")
        ax.legend(loc="upper right", fontsize=8)
        values = (f"H = {f.h:.6g} ± {f.ci95['h']:.2g}\nc = {f.c:.6g} ± {f.ci95['c']:.2g} V·s/m\n"
                  f"C_f+ = {f.coulomb_pos_v:.4g} ± {f.ci95['coulomb_pos_v']:.2g} V\n"
                  f"C_f− = {f.coulomb_neg_v:.4g} ± {f.ci95['coulomb_neg_v']:.2g} V  (95 %)")
        ax.text(0.01, 0.97, values, transform=ax.transAxes, va="top", ha="left", fontsize=8, family="monospace",
                bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"})
        ax = axes[1][j]
        resid_um = (v.y_measured_m - v.y_model_m) * 1e6
        ax.plot(t, resid_um, lw=0.6, color="tab:red")
        ax.axhline(0.0, color="0.5", lw=0.6)
        rms = float((resid_um**2).mean() ** 0.5) if len(resid_um) else 0.0
        ax.set_ylabel("residual y − ŷ [µm]")
        ax.set_title(f"residual: RMS {rms:.3g} µm, max |·| {float(abs(resid_um).max()) if len(resid_um) else 0:.3g} µm",
                     fontsize=9)
        ax = axes[2][j]
        ax.plot(t, v.v_measured_mps * 1e3, lw=0.8, label="measured (filtered)")
        ax.plot(t, v.v_model_mps * 1e3, lw=0.8, ls="--", label=f"model (fit {v.fit_percent_velocity:.1f} %)")
        ax.set_ylabel("velocity [mm/s]")
        ax.legend(loc="upper right", fontsize=8)
        ax = axes[3][j]
        ax.plot(t, v.u_v, lw=0.6, color="tab:gray")
        ax.set_ylabel("u [V] (applied)")
        ax.set_xlabel("t [s]")
    if source:
        fig.suptitle(f"rmtc-hil identify: {source}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def refuse_or_force(results: Mapping[str, Identification], force: bool) -> dict[str, Identification]:
    """Raise :class:`IdentificationError` (one line) when a stage's validation fit is below the
    threshold, unless ``force``: then the stage keeps a warning that says so."""
    out: dict[str, Identification] = {}
    refusals: list[str] = []
    for name, ident in results.items():
        why = ident.refusal()
        if why is None:
            out[name] = ident
        elif force:
            note = f"{why}; written anyway (--force): do not use it for control"
            log.warning("%s", note)
            fit = dataclasses.replace(ident.fit, warnings=(*ident.fit.warnings, note))
            out[name] = dataclasses.replace(ident, fit=fit)
        else:
            refusals.append(why)
    if refusals:
        raise IdentificationError("; ".join(refusals) + "; nothing written (--force writes it anyway)")
    return out


def check_plot_format(path: str | None) -> None:
    """``--plot`` must name an image format matplotlib writes (checked before the fit)."""
    if not path:
        return
    suffix = Path(path).suffix.lower().lstrip(".")
    if not suffix:
        return  # matplotlib writes PNG
    from matplotlib.figure import Figure

    formats = sorted(Figure().canvas.get_supported_filetypes())
    if suffix not in formats:
        raise UsageError(
            f"--plot: {path}: .{suffix} is not an image format matplotlib writes (one of {', '.join(formats)})"
        )


def _emit(args: argparse.Namespace, results: Mapping[str, Identification],
          recordings: Mapping[str, StageRecording], source: str, extra: Mapping[str, Any] | None = None) -> int:
    results = refuse_or_force(results, bool(getattr(args, "force", False)))
    text = render_yaml(results, source)
    if args.out:
        try:
            Path(args.out).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"--out: cannot write {args.out}: {exc.strerror}") from None
    if args.plot:
        try:
            write_plot(args.plot, recordings, results, source)
        except OSError as exc:
            raise UsageError(f"--plot: cannot write {args.plot}: {exc.strerror}") from None
        except ValueError as exc:  # a format matplotlib refuses after all
            raise UsageError(f"--plot: cannot write {args.plot}: {str(exc).splitlines()[0]}") from None
    if args.json:
        obj: dict[str, Any] = {name: r.to_dict() for name, r in results.items()}
        obj["out"] = args.out
        obj["plot"] = args.plot
        if extra:
            obj.update(extra)
        print_json(obj)
    elif args.out:
        for name, r in results.items():
            f = r.fit
            print(
                f"{name}: H = {f.h:.6g}, c = {f.c:.6g}, C_f+ = {f.coulomb_pos_v:.5g} V, C_f- = {f.coulomb_neg_v:.5g} V "
                f"(a = {f.a:.6g}, b = {f.b:.6g}); fit {r.validation.fit_percent:.2f} % -> {args.out}"
            )
    else:
        sys.stdout.write(text)
    return 0


def _options(
    args: argparse.Namespace, u_limit_v: float | None = None, default_delay_s: float | None = None
) -> FitOptions:
    """Offline the delay is estimated unless --input-delay gives it; on the bus the configured one is used."""
    given = getattr(args, "input_delay", None)
    delay = default_delay_s if given is None else given
    try:
        return FitOptions(input_delay_s=delay, u_limit_v=u_limit_v)
    except ValueError as exc:
        raise UsageError(f"--input-delay: {exc}") from None


def run_offline(args: argparse.Namespace) -> int:
    """`identify --recording FILE`: fit a CSV or .rrd recording; exit 0, 2 on bad input or a refused fit."""
    recordings = read_recording(args.recording, args.stage)
    results = fit_all(recordings, _options(args))
    return _emit(args, results, recordings, str(args.recording))


# ------------------------------------------------------------------------------------ on the bus
def applied_u(drive: Any, u_v: float) -> float:
    """The u the drive actually applies (CiA 402: the torque per mille it sent; else the command)."""
    permille = getattr(drive, "command_permille", None)
    scaling = getattr(drive, "scaling", None)
    if permille is not None and scaling is not None and hasattr(scaling, "u_v_from_torque_permille"):
        return float(scaling.u_v_from_torque_permille(int(permille)))
    return u_v


class HoldPd:
    """Holds a stage that is not being identified at its start position (PD on (39)'s velocity)."""

    def __init__(self, nominal: StageParams, u_max_v: float, period_s: float, bandwidth_hz: float = 5.0) -> None:
        wn = 2 * math.pi * bandwidth_hz
        self.kp = nominal.h * wn * wn
        self.kd = max(2 * 0.7 * wn * nominal.h - nominal.c, 0.0)
        self.u_max = u_max_v
        self.period_s = period_s
        self.target: float | None = None
        self._prev = 0.0
        self._v = 0.0

    def step(self, y_m: float) -> float:
        """The holding effort [V] for the measured position ``y_m`` [m] (a PD about the first position seen)."""
        if self.target is None:
            self.target, self._prev = y_m, y_m
        self._v = 0.3 * self._v + 0.7 * (y_m - self._prev) / self.period_s
        self._prev = y_m
        u = self.kp * (self.target - y_m) - self.kd * self._v
        return max(-self.u_max, min(self.u_max, u))


class StageLaw(Protocol):
    """What :class:`BusExperiment` runs on the excited stage: ``step(t_s, y_m) -> u_v``."""

    def step(self, t_s: float, y_m: float) -> float:
        """The command [V] for the position ``y_m`` [m] (relative to the origin) at ``t_s`` [s]."""
        ...


class BusExperiment:
    """One stage's excitation on a :class:`~rmtc_hil.edge.drives.factory.DriveGroup` (cycle by cycle).

    ``cycle(k, now_ns)`` is the loop body: SYNC, the peer (in-process emulator), this cycle's frames,
    then the excitation law on the identified stage and a hold PD on the others, and the record of
    (t, applied u, y). Raises :class:`SafetyTrip` on a drive fault or a lost frame."""

    def __init__(
        self,
        group: Any,
        stage: str,
        controller: StageLaw,
        holds: Mapping[str, HoldPd],
        n_cycles: int,
        period_s: float,
        *,
        peer: Callable[[int], None] | None = None,
        frame_wait_s: float = 0.5e-3,
        lockstep: bool = False,
        origin_m: float = 0.0,
        stop: Callable[[], None] | None = None,
    ) -> None:
        self.group = group
        self.stage = stage
        self.ctrl = controller
        self.holds = dict(holds)
        self.n = n_cycles
        self.period_s = period_s
        self.peer = peer
        self.frame_wait_ns = round(frame_wait_s * NS)
        self.lockstep = lockstep
        self.origin_m = origin_m
        self.stop = stop
        self.t = np.zeros(n_cycles)
        self.u = np.zeros(n_cycles)
        self.y = np.zeros(n_cycles)
        self.count = 0
        self._k0: int | None = None
        self._seq = group.sequences()

    def cycle(self, k: int, now_ns: int) -> None:
        """One cycle of the experiment: SYNC, the in-process peer, the frames, each drive's effort, the record."""
        g = self.group
        g.begin_cycle(now_ns)
        if self.peer is not None:
            self.peer(now_ns)
        fresh = g.transport.receive_until(now_ns + self.frame_wait_ns, g.all_fresh(self._seq))
        g.supervise(now_ns)
        for d in g.drives:
            if d.state.value == "fault":
                raise SafetyTrip(f"identification: drive {d.name} faulted: {d.fault_reason}")
        if not fresh:
            raise SafetyTrip("identification: no fresh encoder frame this cycle")
        self._seq = g.sequences()
        if self._k0 is None:
            self._k0 = k
        i = self.count
        t_s = (i if self.lockstep else k - self._k0) * self.period_s
        for d in g.drives:
            y = d.read().position_m
            if d.name == self.stage:
                u = self.ctrl.step(t_s, y - self.origin_m)
                d.write(u, now_ns)
                if i < self.n:
                    self.t[i], self.u[i], self.y[i] = t_s, applied_u(d, u), y - self.origin_m
            else:
                d.write(self.holds[d.name].step(y), now_ns)
        self.count += 1
        if self.count >= self.n and self.stop is not None:
            self.stop()

    def recording(self) -> StageRecording:
        """What was recorded of the excited stage so far (t, u, y)."""
        n = min(self.count, self.n)
        return StageRecording.from_arrays(self.t[:n], self.u[:n], self.y[:n], self.stage)


def _stage_setup(
    cfg: Any, stage: str, position_m: float, travel: float | None
) -> tuple[StageParams, ExcitationLimits, float]:
    """Nominal model, limits (relative to the start position ``origin``) and the origin of a stage."""
    c = cfg.control
    fric = c.plan_coulomb_v
    if stage == "coarse":
        nominal = StageParams(c.nominal.a, c.nominal.b, fric, fric)
        lim = cfg.safety.coarse
        u_max = min(lim.u_max_v, c.gains.u_max_v) if hasattr(c.gains, "u_max_v") else lim.u_max_v
        half = min(position_m - lim.min_position_m, lim.max_position_m - position_m)
        if travel is not None:
            half = min(half, travel)
        origin = position_m
    else:
        if c.fine is None or cfg.safety.fine is None:
            raise UsageError("--stage fine: this config has no fine stage")
        nominal = StageParams(c.fine.nominal.a, c.fine.nominal.b, 0.0, 0.0)
        u_max = cfg.safety.fine.u_max_v
        half = cfg.safety.fine.range_m
        if travel is not None:
            half = min(half, travel)
        origin = 0.0  # the fine stroke is relative, ±R around 0
    if not half > 0:
        raise UsageError(f"{stage}: the start position {position_m} m leaves no travel inside the safety limits")
    v_max = _v_max(nominal, u_max)
    return nominal, ExcitationLimits((-half, half), u_max, v_max), origin


def _v_max(nominal: StageParams, u_max: float) -> float:
    """The excitation's velocity limit for a model: 30 % of the steady speed at u_max."""
    return 0.3 * u_max * nominal.b / nominal.a if nominal.a > 0 else 0.3 * u_max * nominal.b


#: the probe's box: H and c anywhere within [1/u, u] × the config's nominal
PROBE_UNCERTAINTY = 4.0
#: the main experiment's box around the probe's estimate
MAIN_UNCERTAINTY = 1.5


def probe_seconds(seconds: float) -> float:
    """The probe before a ``seconds`` excitation: 20 % of it, within [2.5, 4] s."""
    return min(4.0, max(2.5, 0.2 * seconds))


def probe_plan(nominal: StageParams, limits: ExcitationLimits, seconds: float, delay_s: float, period_s: float,
               v_cap_mps: float | None = None) -> ExcitationPlan:
    """The short, gentle first experiment on a stage known only by the config's rough ``nominal``.

    Designed for any H, c within ×[1/4, 4] of it and Coulomb friction up to 45 % of u_max: the PD's
    bandwidth capped for the drive's ``delay_s`` on the lightest stage of that box, sweeps sized for the
    heaviest and most damped, twice the usual end margin (60 % of the half-travel), a velocity trip 4×
    the nominal's (within ``v_cap_mps``), and the friction feed-forward learnt per direction."""
    v_max = 4.0 * limits.v_max_mps if v_cap_mps is None else min(4.0 * limits.v_max_mps, v_cap_mps)
    lim = ExcitationLimits(limits.travel_m, limits.u_max_v, v_max, margin_fraction=0.6)
    width = FitOptions().filter_half_width_s
    return design_excitation(nominal, lim, seconds, filter_half_width_s=width, delay_s=delay_s,
                             uncertainty=PROBE_UNCERTAINTY, friction_v=0.45 * limits.u_max_v, adapt_friction=True,
                             period_s=period_s)


def main_plan(estimate: StageParams, limits: ExcitationLimits, seconds: float, delay_s: float, period_s: float,
              v_cap_mps: float | None = None) -> ExcitationPlan:
    """The excitation designed from the probe's ``estimate`` (H, c, C±): the usual bounds, for the drive's
    delay, H and c within ×1.5 of it, friction 30 % off it (+ 3 % of u_max) and learnt per direction."""
    v_max = _v_max(estimate, limits.u_max_v)
    if v_cap_mps is not None:
        v_max = min(v_max, v_cap_mps)
    lim = ExcitationLimits(limits.travel_m, limits.u_max_v, v_max, limits.margin_fraction)
    width = FitOptions().filter_half_width_s
    c_est = max(estimate.coulomb_pos_v, estimate.coulomb_neg_v)
    return design_excitation(estimate, lim, seconds, filter_half_width_s=width, delay_s=delay_s,
                             uncertainty=MAIN_UNCERTAINTY, friction_v=0.3 * c_est + 0.03 * limits.u_max_v,
                             adapt_friction=True, period_s=period_s)


def estimate_from_probe(rec: StageRecording, options: FitOptions) -> StageParams | None:
    """H, c, C± from the probe's record (its warnings and refusals are not the user's concern: it only
    scales the next experiment); None when the fit fails or comes out implausible."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentificationWarning)
            fit = identify(rec, options).fit
    except (IdentificationError, ValueError) as exc:
        log.warning("%s: the probe's fit failed (%s); the excitation is designed from the config's nominal",
                    rec.name, exc)
        return None
    if not (fit.h > 0 and fit.c >= 0 and math.isfinite(fit.h + fit.c)):
        return None
    return StageParams.from_h_c(fit.h, max(fit.c, 1e-9), max(fit.coulomb_pos_v, 0.0), max(fit.coulomb_neg_v, 0.0))


def run_on_bus(args: argparse.Namespace) -> int:
    """`identify CONFIG`: excite each stage on the config's bus (the others held), fit, emit; drives disabled."""
    from rmtc_hil.app.compose import bus_override
    from rmtc_hil.config.system import load_system, refuse_virtual_without_emulator

    cfg = load_system(args.config, bus=bus_override(args))
    refuse_virtual_without_emulator(cfg, "identify")
    names = [a.name for a in cfg.drives.axes]
    stages = [args.stage] if args.stage else names
    for s in stages:
        if s not in names:
            raise UsageError(f"--stage {s}: the config's axes are {names}")
    seconds = args.seconds if args.seconds is not None else DEFAULT_SECONDS
    recordings: dict[str, StageRecording] = {}
    u_limits: dict[str, float] = {}
    with bus_session(cfg) as (group, peer, lockstep):
        for s in stages:
            rec, u_lim = excite_stage(cfg, group, peer, lockstep, s, seconds, getattr(args, "travel", None))
            recordings[s] = rec
            u_limits[s] = u_lim
    # the drives apply u_k (d + f)·T after it is sent, through their current loop: the fit's input delay
    # defaults to that (the lag taken as a delay of τ, its first-order equivalent); --input-delay wins
    from rmtc_hil.app.compose import control_timing

    tm = control_timing(cfg)
    delay_s = tm.input_delay_s(cfg.loop.period_s) + tm.torque_lag_s
    results = {s: identify_with_warnings(recordings[s], _options(args, u_limits[s], delay_s)) for s in stages}
    if getattr(args, "save_recording", None):
        write_csv(args.save_recording, recordings)
    return _emit(args, results, recordings, f"{args.config} (bus experiment, {seconds:g} s per stage)")


def identify_with_warnings(rec: StageRecording, options: FitOptions) -> Identification:
    """Fit one recording; its warnings go to the log."""
    return fit_all({rec.name: rec}, options)[rec.name]


@contextlib.contextmanager
def bus_session(cfg: Any) -> Any:
    """Open the bus (+ the config's in-process emulator), configure and enable the drives; on exit
    (normal, exception, Ctrl-C) disable every drive and close everything."""
    from rmtc_hil.app.compose import hand_over, start_drives

    closers: list[Callable[[], None]] = []
    try:
        group, emulator = start_drives(cfg, closers)
        peer = hand_over(emulator)
        yield group, (peer.service if peer is not None else None), (peer is not None and peer.lockstep)
    finally:
        for closer in reversed(closers):
            with contextlib.suppress(Exception):
                closer()


def excite_stage(
    cfg: Any, group: Any, peer: Callable[[int], None] | None, lockstep: bool, stage: str, seconds: float,
    travel: float | None = None,
) -> tuple[StageRecording, float]:
    """Run one stage's experiment on an enabled drive group; returns the record and its u limit.

    Two experiments: a short, gentle probe designed for a stage anywhere within ×[1/4, 4] of the
    config's nominal H and c (:func:`probe_plan`), fitted (while every stage is held) for the scale of
    this stage, then the ``seconds`` excitation designed from that estimate (:func:`main_plan`); the
    record returned is the second's."""
    from rmtc_hil.app.compose import control_timing

    period = cfg.loop.period_s
    # Where is the stage now? Take a few cycles holding everything with zero torque.
    seq = group.sequences()
    now = time.monotonic_ns()
    group.begin_cycle(now)
    if peer is not None:
        peer(now)
    group.transport.receive_until(now + NS // 10, group.all_fresh(seq))
    for d in group.drives:
        d.write(0.0, now)
    position = group[stage].read().position_m
    nominal, limits, origin = _stage_setup(cfg, stage, position, travel)
    holds = {}
    for d in group.drives:
        if d.name != stage:
            n, lim, _ = _stage_setup(cfg, d.name, d.read().position_m, None)
            holds[d.name] = HoldPd(n, lim.u_max_v, period)
    tm = control_timing(cfg)
    delay_s = tm.input_delay_s(period) + tm.torque_lag_s
    v_cap = getattr(cfg.safety.coarse, "max_velocity_mps", None) if stage == "coarse" else None
    options = FitOptions(input_delay_s=delay_s, u_limit_v=limits.u_max_v)

    probe = probe_plan(nominal, limits, probe_seconds(seconds), delay_s, period, v_cap)
    log.info("%s: a %.1f s probe, |u| <= %.3g V, within ±%.3g m of %.6g m", stage, probe.total_s,
             limits.u_max_v, (limits.travel_m[1] - limits.travel_m[0]) / 2, position)
    probe_rec = _run_plan(cfg, group, peer, lockstep, stage, probe, origin, holds, f"probe {stage}")
    result: list[StageParams | None] = []
    worker = threading.Thread(target=lambda: result.append(estimate_from_probe(probe_rec, options)),
                              name="rmtc-identify-probe-fit", daemon=True)
    worker.start()
    _hold_until(cfg, group, peer, lockstep, stage, origin, nominal, limits.u_max_v, holds,
                lambda: not worker.is_alive())
    worker.join()
    estimate = result[0] if result else None
    if estimate is not None:
        log.info("%s: probe: H ≈ %.4g, c ≈ %.4g, C± ≈ %.3g/%.3g V", stage, estimate.h, estimate.c,
                 estimate.coulomb_pos_v, estimate.coulomb_neg_v)
        plan = main_plan(estimate, limits, seconds, delay_s, period, v_cap)
    else:
        width = FitOptions().filter_half_width_s
        plan = design_excitation(nominal, limits, seconds, filter_half_width_s=width)
    log.info("%s: %.1f s of excitation, |u| <= %.3g V, within ±%.3g m of %.6g m", stage, plan.total_s,
             limits.u_max_v, (limits.travel_m[1] - limits.travel_m[0]) / 2, position)
    rec = _run_plan(cfg, group, peer, lockstep, stage, plan, origin, holds, f"identify {stage}")
    return rec, limits.u_max_v


class _HoldLaw:
    """The excited stage held at its origin by a PD (between the probe and the excitation)."""

    def __init__(self, pd: HoldPd, origin_m: float, done: Callable[[], bool], stop: Callable[[], None]) -> None:
        self.pd, self.origin_m, self.done, self.stop = pd, origin_m, done, stop

    def step(self, t_s: float, y_m: float) -> float:
        """The hold effort for the stage at ``y_m`` (relative to the origin); stops the loop once done."""
        if self.done():
            self.stop()
        return self.pd.step(y_m)


def _hold_until(cfg: Any, group: Any, peer: Callable[[int], None] | None, lockstep: bool, stage: str,
                origin: float, nominal: StageParams, u_max: float, holds: Mapping[str, HoldPd],
                done: Callable[[], bool]) -> None:
    """Keep the loop (SYNC, the drives' set-points and watchdogs) running, every stage held, until ``done()``."""
    from rmtc_hil.edge.loop import FixedRateLoop

    period = cfg.loop.period_s
    loop = FixedRateLoop.from_config(lambda k, t: None, cfg.loop)
    law = _HoldLaw(HoldPd(nominal, u_max, period), origin, done, lambda: loop.stop("done"))
    limit = 600_000  # 10 min at 1 kHz: a fit never takes that long
    exp = BusExperiment(group, stage, law, holds, limit, period, peer=peer, lockstep=lockstep, origin_m=origin)
    loop.cycle = exp.cycle
    loop.run(max_cycles=limit)


def _run_plan(cfg: Any, group: Any, peer: Callable[[int], None] | None, lockstep: bool, stage: str,
              plan: ExcitationPlan, origin: float, holds: Mapping[str, HoldPd], label: str) -> StageRecording:
    """One excitation plan on the bus, the other stages held; its record (t, applied u, y)."""
    from rmtc_hil.edge.loop import FixedRateLoop
    from rmtc_hil.edge.signals import stop_on_signals

    period = cfg.loop.period_s
    ctrl = ExcitationController(plan, period)
    n_cycles = math.floor(plan.total_s / period + 1e-9)
    loop = FixedRateLoop.from_config(lambda k, t: None, cfg.loop)
    exp = BusExperiment(
        group, stage, ctrl, holds, n_cycles, period, peer=peer, lockstep=lockstep, origin_m=origin,
        stop=lambda: loop.stop("done"),
    )
    loop.cycle = exp.cycle
    aborted: list[str] = []

    def on_signal(name: str) -> None:
        aborted.append(name)
        loop.stop(name)

    restore = stop_on_signals(on_signal, signals=_term_signals())
    try:
        total_s = n_cycles * period
        with (
            progress.bar(label, total=total_s, unit="s", bar_format=progress.SECONDS_FORMAT) as bar,
            progress.Ticker(lambda: progress.set_to(bar, min(exp.count, n_cycles) * period), active=not bar.disable,
                            avoid_cpus=None),
        ):
            loop.run(max_cycles=n_cycles)
    finally:
        restore()
        for d in group.drives:
            with contextlib.suppress(Exception):
                d.write(0.0, time.monotonic_ns())
    if aborted:
        raise KeyboardInterrupt(aborted[0])
    return exp.recording()


def _term_signals() -> tuple[Any, ...]:
    import signal

    return (signal.SIGTERM,)  # SIGINT stays KeyboardInterrupt: it unwinds through every finally


# ------------------------------------------------------------------------------------------ run
def run(args: argparse.Namespace) -> int:
    """`rmtc-hil identify`: offline from a recording, or on the bus from CONFIG (exit 0, 2 on bad input)."""
    check_plot_format(getattr(args, "plot", None))
    if args.recording and args.config:
        raise UsageError("give either CONFIG (bus experiment) or --recording FILE (offline fit), not both")
    if args.recording:
        return run_offline(args)
    if not args.config:
        raise UsageError("expected CONFIG (bus experiment) or --recording FILE (offline fit)")
    try:
        return run_on_bus(args)
    except RmtcError:
        raise
    except ValueError as exc:  # a design bound that cannot be met (e.g. u_max below the friction)
        raise IdentificationError(str(exc)) from None

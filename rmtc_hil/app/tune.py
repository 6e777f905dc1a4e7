"""``rmtc-hil tune PLANT.yaml [--out DIR]``: gains for an identified plant (:mod:`rmtc_hil.core.tuning`).

Reads the YAML that ``rmtc-hil identify --out`` writes (one or both stages), designs the law's gains
by the design rule's grid and margins, checks the candidates by a Monte-Carlo sweep over plant
perturbations × noise seeds on the seed-vectorised simulator, and chooses the highest bandwidth
whose worst settle is as good as the best. The sweep runs in independent chunks: on a local process
pool (``--jobs``, default: every CPU), or with ``--scheduler ADDR`` on an existing Dask distributed
cluster; the same ``--seed`` gives the same result either way.

Prints the table of candidates with their margins and sweep (``--json``: one object instead).
With ``--out DIR`` (created; refused when it holds anything but a previous tune output) it writes:

- ``DIR/daemon.yaml``: a ``run`` config with the tuned gains and an ``emulator:`` section holding
  the identified plant (``rmtc-hil run DIR/daemon.yaml`` moves it at once);
- ``DIR/simulate.yaml``: a ``simulate`` config of the representative move with the tuned gains;
- ``DIR/tune.png``: the chosen design's move and the frequency response its margins are read from.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime
import enum
import logging
import math
import os
import signal
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from rmtc_hil.app import progress
from rmtc_hil.app.output import claim_out_dir, print_json
from rmtc_hil.config.loader import build, read_yaml
from rmtc_hil.core import tuning as tu
from rmtc_hil.core.analysis import LoopAnalysis, Margins
from rmtc_hil.core.controllers import ControllerGains, ControllerKind
from rmtc_hil.core.dual import FineStageGains, NmcGains
from rmtc_hil.core.identify import STAGE_NAMES, IdentifiedStage
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.timing import DriveTiming, TimingPreset, preset
from rmtc_hil.errors import ConfigError, RmtcError, UsageError

log = logging.getLogger(__name__)

HEADER = "# rmtc-hil tune"  #: the first line of every file tune writes (how a previous output is known)
OUT_FILES = ("daemon.yaml", "simulate.yaml", "tune.png")

#: keys of an identify stage that may hold the input delay identification found (newer writers);
#: ``input_delay_s`` is the delay the fit used (on the bus: the configured drives' delay + lag)
_FOUND_DELAY_KEYS = ("estimated_input_delay_s", "input_delay_estimate_s", "identified_input_delay_s")


#: an identified delay this close to the family preset's (or within its 95 % interval) means the preset
DELAY_SNAP_PERIODS = 0.1


class Family(enum.Enum):
    """The drives of the rig: the daemon's protocol and the default timing preset."""

    CIA402 = "cia402"
    ODRIVE = "odrive"

    @property
    def timing(self) -> TimingPreset:
        """The family's real timing preset (cia402-sync, odrive-async)."""
        return TimingPreset.CIA402_SYNC if self is Family.CIA402 else TimingPreset.ODRIVE_ASYNC


# --------------------------------------------------------------------------- reading PLANT.yaml


@dataclasses.dataclass(frozen=True)
class PlantFile:
    """The stages of an identify output (coarse, optionally fine) and what else it said."""

    path: str
    coarse: IdentifiedStage
    fine: IdentifiedStage | None
    source: str
    found_delay_s: float | None  #: input delay + lag identification found or used (None: not stated, 0)
    found_delay_ci95_s: float = 0.0  #: its 95 % half-width, when the file states one


def _not_identify(path: str, why: str) -> ConfigError:
    return ConfigError(f"not an `rmtc-hil identify --out` file ({why}); expected coarse: (and optionally fine:) "
                       "mappings with plant:, nominal:, h:, c:, ci95:, ...", file=path)


def read_plant(path: str) -> PlantFile:
    """Read an identify output; extra keys a newer identify writes are accepted (and ignored unless
    known); every error is one line naming the file and the key."""
    data = read_yaml(path)
    if not isinstance(data, Mapping):
        raise _not_identify(path, "the top level is not a mapping")
    unknown = [k for k in data if k not in (*STAGE_NAMES, "source")]
    if "coarse" not in data:
        raise _not_identify(path, "no coarse: stage" + (f"; it has {', '.join(map(str, unknown[:4]))}"
                                                         if unknown else ""))
    fields = {f.name for f in dataclasses.fields(IdentifiedStage)}
    stages: dict[str, IdentifiedStage] = {}
    delays: list[tuple[float, float]] = []
    for name in STAGE_NAMES:
        raw = data.get(name)
        if raw is None:
            continue
        if not isinstance(raw, Mapping) or "plant" not in raw:
            raise _not_identify(path, f"{name}: has no plant:")
        known = {k: v for k, v in raw.items() if k in fields}
        st = build(IdentifiedStage, known, file=path, prefix=name)
        stages[name] = st
        found = next((raw[k] for k in _FOUND_DELAY_KEYS if isinstance(raw.get(k), int | float)), None)
        delay = float(found) if found is not None else st.input_delay_s
        ci = raw.get("input_delay_ci95_s", 0.0)
        ci = float(ci) if isinstance(ci, int | float) and not isinstance(ci, bool) and math.isfinite(ci) else 0.0
        if math.isfinite(delay) and delay > 0.0:
            delays.append((delay, abs(ci)))
    src = data.get("source", "")
    worst = max(delays) if delays else None
    return PlantFile(path, stages["coarse"], stages.get("fine"), str(src) if src is not None else "",
                     worst[0] if worst else None, worst[1] if worst else 0.0)


# --------------------------------------------------------------------------- the problem


def _problem(args: argparse.Namespace, plant: PlantFile) -> tu.TuneProblem:
    c, f = plant.coarse, plant.fine
    period = c.period_s if c.period_s > 0 else 1e-3
    if f is not None and not math.isclose(f.period_s, period, rel_tol=1e-3):
        raise UsageError(f"{plant.path}: the stages were sampled at different periods ({period:g} s, "
                         f"{f.period_s:g} s); the control loop has one")
    family = Family(args.family)
    explicit = args.drive_timing is not None
    try:
        base = preset(args.drive_timing if explicit else family.timing)
    except ValueError as exc:
        raise UsageError(f"--drive-timing: {exc}") from None
    found = None if explicit else plant.found_delay_s
    # as identification states a delay: input delay + lag (the lag as given, else the preset's)
    preset_delay = base.input_delay_s(period) + (base.torque_lag_s if args.lag is None else args.lag)
    if found is not None and abs(found - preset_delay) <= max(plant.found_delay_ci95_s, DELAY_SNAP_PERIODS * period):
        found = None  # identification agrees with the family's preset: keep the preset (its structure, its name)
    delay = args.delay
    if getattr(args, "delay_samples", None) is not None:
        if delay is not None:
            raise UsageError("give --delay or --delay-samples, not both")
        delay = args.delay_samples * period
    try:
        timing = tu.timing_with(base, period, delay_s=delay, lag_s=args.lag, total_delay_s=found)
        timing.validate_for(period)
    except ValueError as exc:
        raise UsageError(f"--delay/--lag: {str(exc).partition(': ')[2] or exc}") from None
    noise = args.noise if args.noise is not None else max(c.noise_std_m, f.noise_std_m if f else 0.0)
    try:
        unc = tu.Uncertainty(args.ab_uncertainty, args.friction_uncertainty)
        return tu.TuneProblem(coarse=c.plant, fine=f.plant if f else None, period_s=period, timing=timing,
                              noise_std_m=noise, distance_m=args.distance, fine_range_m=args.fine_range,
                              kind=ControllerKind(args.controller), u_max_v=args.u_max, uncertainty=unc)
    except ValueError as exc:
        key, _, msg = str(exc).partition(": ")
        raise ConfigError(msg or str(exc), file=plant.path, key=key if msg else None) from None


# --------------------------------------------------------------------------- running the chunks


def _ignore_sigint() -> None:  # pool workers: the parent handles Ctrl-C and cancels the pool
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_chunks(chunks: Sequence[tu.Chunk], *, jobs: int | None = None, scheduler: Any = None,
               progress: Callable[[int, int], None] | None = None) -> list[tu.ChunkResult]:
    """Evaluate every chunk: in-process (``jobs`` 1), on a local process pool, or on a Dask cluster
    (``scheduler``: a connected ``dask.distributed.Client``, or its address). Returned in chunk order
    whatever order they finished in."""
    n = len(chunks)
    done = 0
    out: dict[int, tu.ChunkResult] = {}

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, n)

    if scheduler is not None:
        for i, r in _on_dask(chunks, scheduler):
            out[i] = r
            tick()
    elif jobs == 1 or n <= 1:
        for i, ch in enumerate(chunks):
            out[i] = tu.evaluate_chunk(ch)
            tick()
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        workers = min(jobs or os.cpu_count() or 1, n)
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                                    initializer=_ignore_sigint) as pool:
            futs = {pool.submit(tu.evaluate_chunk, ch): i for i, ch in enumerate(chunks)}
            try:
                for fut in concurrent.futures.as_completed(futs):
                    out[futs[fut]] = fut.result()
                    tick()
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
    return [out[i] for i in range(n)]


def connect(address: str) -> Any:
    """A ``dask.distributed.Client`` of the scheduler at ``address`` (UsageError, one line, if not)."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise UsageError("--scheduler needs dask.distributed: pip install 'rmtc-hil[dask]'") from None
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"--scheduler: cannot connect to the Dask scheduler at {address[:80]!r}: "
                         f"{str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__}") from None


def _on_dask(chunks: Sequence[tu.Chunk], scheduler: Any) -> Iterable[tuple[int, tu.ChunkResult]]:
    from dask.distributed import as_completed

    client = connect(scheduler) if isinstance(scheduler, str) else scheduler
    try:
        futs = client.map(tu.evaluate_chunk, list(chunks), pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        for fut in as_completed(futs):
            yield index[fut.key], fut.result()
    finally:
        if isinstance(scheduler, str):
            client.close()


# --------------------------------------------------------------------------- text


def _m(m: Margins) -> tuple[str, str, str]:
    gm = "inf" if m.gain_margin_db is None else f"{m.gain_margin_db:.1f}"
    pm = "—" if m.phase_margin_deg is None else f"{m.phase_margin_deg:.0f}"
    dm = "—" if m.delay_margin_s is None else f"{m.delay_margin_s * 1e3:.2f}"
    return gm, pm, dm


def _ratio(x: float | None, t_f: float) -> str:
    return "never" if x is None else f"{x / t_f:.3f}"


def table(p: tu.TuneProblem, cands: Sequence[tu.Candidate], choice: tu.Choice) -> str:
    """The candidates, their margins and sweeps, one line each (the chosen one marked *): worst
    settle / t_f and late runs (after 1.05·t_f or never) on the plants that can follow the plan, the
    same on the identified plant, and the worst settle on every plant (+: some never settle)."""
    dual = p.dual
    head = (f"{'':2}{'#':>2}  {'candidate':<34}{'K_P':>9}{'K_D':>8}{'|z|max':>8}{'GM dB':>7}{'PM °':>6}{'DM ms':>7}"
            + (f"{'fine PM':>8}" if dual else "") + f"{'|z| corners':>12}{'worst/t_f':>11}{'late':>8}"
            f"{'nominal':>9}{'late':>6}{'all plants':>11}")
    lines = [head]
    for c in cands:
        an = c.analysis
        gm, pm, dm = _m(an.margins[0]) if an.stable else ("—", "—", "—")
        s = choice.scores.get(c.index)
        mark = "* " if c.index == choice.chosen else "  "
        label = c.label + ("" if c.margins_ok or c.source is tu.CandidateSource.GIVEN else " (margins)")
        row = (f"{mark}{c.index:>2}  {label[:33]:<34}{c.coarse_gains.k_p:>9.0f}{c.coarse_gains.k_d:>8.1f}"
               f"{an.spectral_radius:>8.4f}{gm:>7}{pm:>6}{dm:>7}")
        if dual:
            row += f"{_m(an.margins[1])[1] if an.stable and len(an.margins) > 1 else '—':>8}"
        row += f"{'—' if c.corner_radius is None else f'{c.corner_radius:.4f}':>12}"
        if s is None:
            row += f"{'not swept':>11}"
        else:
            f = s.feasible
            nom = s.nominal
            row += (f"{_ratio(f.worst_settle_s, s.t_f) if not f.unsettled else 'never':>11}"
                    f"{f'{f.late}/{f.runs}':>8}"
                    f"{_ratio(nom.worst_settle_s, s.t_f) if not nom.unsettled else 'never':>9}"
                    f"{f'{nom.late}/{nom.runs}':>6}"
                    f"{_ratio(s.all.worst_settle_s, s.t_f) + ('' if not s.all.unsettled else '+'):>11}")
        lines.append(row)
    return "\n".join(lines)


def _stage_dict(st: StageParams) -> dict[str, float]:
    return {"a": st.a, "b": st.b, "coulomb_pos_v": st.coulomb_pos_v, "coulomb_neg_v": st.coulomb_neg_v}


def _plain(obj: Any) -> Any:
    """Dataclass -> mapping with enum values, recursively (for YAML and JSON)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    return obj  # floats as they are: YAML's repr round-trips, so the configs run exactly what was swept


def _gains(g: ControllerGains | FineStageGains) -> dict[str, Any]:
    out: dict[str, Any] = _plain(g)
    return out


def _timing_keys(tm: DriveTiming) -> dict[str, Any]:
    """``drive_timing: NAME`` for a preset, else ``timing: {...}`` (the config keys)."""
    if tm.preset is not None:
        return {"drive_timing": tm.preset.value}
    d = _plain(tm)
    d.pop("preset", None)
    if d.get("encoder_period_s") is None:
        d.pop("encoder_period_s", None)
    return {"timing": d}


def analysis_json(an: LoopAnalysis) -> dict[str, Any]:
    """A loop's poles and margins as JSON (:meth:`LoopAnalysis.as_dict`)."""
    return an.as_dict()


def candidate_json(p: tu.TuneProblem, c: tu.Candidate, s: tu.CandidateScore | None) -> dict[str, Any]:
    """One candidate for ``--json``: its gains, poles and margins, and its sweep when it was swept."""
    out: dict[str, Any] = {
        "index": c.index, "label": c.label, "source": c.source.value, "margins_ok": c.margins_ok,
        "omega_rad_s": c.omega_rad_s, "gains": _gains(c.coarse_gains), "analysis": analysis_json(c.analysis),
        "corner_spectral_radius": c.corner_radius,
    }
    if p.dual:
        out["fine_omega_rad_s"] = c.fine_omega_rad_s
        out["fine_gains"] = _gains(c.fine_gains) if c.fine_gains is not None else None
        out["nmc"] = _plain(c.nmc)
    if s is not None:
        out["sweep"] = {
            "t_f": s.t_f,
            "worst_settle_s": s.feasible.worst_settle_s,
            "worst_settle_ratio": s.worst_ratio,
            "runs": s.feasible.runs,
            "unsettled": s.feasible.unsettled,
            "late": s.feasible.late,
            "nominal_late": s.nominal.late,
            "worst_perturbation": s.feasible.worst_perturbation,
            "nominal_worst_settle_s": s.nominal.worst_settle_s,
            "nominal_unsettled": s.nominal.unsettled,
            "all_plants_worst_settle_s": s.all.worst_settle_s,
            "all_plants_runs": s.all.runs,
            "all_plants_unsettled": s.all.unsettled,
            "worst_final_error_m": s.worst_final_error_m,
            "max_abs_u_v": s.max_abs_u_v,
            "fine_stroke_max_m": s.fine_stroke_max_m,
            "fine_limit_hits": s.fine_limit_hits,
        }
    return out


# --------------------------------------------------------------------------- the files


def _check_out(out: Path) -> None:
    """Create ``out``, or accept it empty or holding only a previous tune output (like reproduce)."""
    claim_out_dir(out, "daemon.yaml", HEADER, "tune output")


def _header(plant: PlantFile, what: str) -> str:
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return (f"{HEADER} ({stamp}) from {plant.path}: {what}\n"
            f"# identified: {plant.source or 'unknown source'}\n")


def daemon_config(p: tu.TuneProblem, c: tu.Candidate, plant: PlantFile, family: Family) -> dict[str, Any]:
    """The ``run`` config: the tuned law, limits around the representative moves, and an in-process
    emulator of the identified plant on a virtual bus."""
    dual = p.dual
    d = abs(p.distance_m)
    s = 1.0 if p.distance_m > 0 else -1.0
    lim = round(1.5 * d, 9)
    ids = (1, 2) if family is Family.CIA402 else (0, 1)
    axes = [{"name": "coarse", "node_id": ids[0]}] + ([{"name": "fine", "node_id": ids[1]}] if dual else [])
    control: dict[str, Any] = {
        "kind": p.kind.value,
        "nominal": {"a": p.coarse.a, "b": p.coarse.b},
        "gains": _gains(c.coarse_gains),
        "u_plan_v": tu.PLAN_U_V,
        "plan_coulomb_v": p.plan_coulomb_v,
        **_timing_keys(p.timing),
        "design": "given",
        "noise_std_m": p.noise_std_m,
        "settle_band_m": p.settle_band_m,
    }
    if dual:
        assert p.fine is not None and c.fine_gains is not None
        control["fine"] = {"nominal": {"a": p.fine.a, "b": p.fine.b}, "gains": _gains(c.fine_gains),
                           "range_m": p.fine_range_m}
        control["nmc"] = _plain(c.nmc)
    # an overspeed trip well above the plan's peak speed and the encoder noise's apparent speed
    v_trip = round(max(2.0 * abs(p.trajectory().v_s), 50.0 * p.noise_std_m / p.period_s), 6)
    safety: dict[str, Any] = {"coarse": {"min_position_m": -lim, "max_position_m": lim, "u_max_v": p.u_max_v,
                                         "max_velocity_mps": v_trip}}
    if dual:
        safety["fine"] = {"range_m": p.fine_range_m, "u_max_v": p.u_max_v}
    safety["following_error_m"] = 0.005
    stages = [{"name": "coarse", "node_id": ids[0], "plant": _stage_dict(p.coarse),
               "noise_std_m": plant.coarse.noise_std_m}]
    if dual:
        assert p.fine is not None and plant.fine is not None
        stages.append({"name": "fine", "node_id": ids[1], "plant": _stage_dict(p.fine),
                       "noise_std_m": plant.fine.noise_std_m, "travel_limits_m": [-p.fine_range_m, p.fine_range_m]})
    emulator: dict[str, Any] = {"family": family.value, "clock": "lockstep", "seed": 0, "stages": stages,
                                **_timing_keys(p.timing)}
    if family is Family.CIA402:
        emulator["cia402"] = {"master_node_id": 127, "sdo_thread": False}
    return {
        "name": "tuned",
        "drives": {"protocol": family.value, "interface": "virtual", "channel": "rmtc-tune", "axes": axes},
        "control": control,
        "loop": {"period_s": p.period_s, "pacing": "spin"},
        "safety": safety,
        "script": {"moves_m": [round(s * d, 9), 0.0, round(-s * d / 2, 9), 0.0]},
        "emulator": emulator,
    }


def simulate_config(p: tu.TuneProblem, c: tu.Candidate, seeds: int) -> dict[str, Any]:
    """The ``simulate`` config: the representative move on the identified plant with ``c``'s gains."""
    settings = {"period_s": p.period_s, "duration_s": p.duration_s, "settle_band_m": p.settle_band_m,
                **_timing_keys(p.timing)}
    sensor = {"noise_std_m": p.noise_std_m}
    body: dict[str, Any]
    if p.fine is None:
        body = {"plant": _stage_dict(p.coarse), "nominal": {"a": p.coarse.a, "b": p.coarse.b},
                "distance_m": p.distance_m, "gains": _gains(c.coarse_gains),
                "trajectory_coulomb": p.trajectory_coulomb, "sensor": sensor, "settings": settings}
    else:
        assert c.fine_gains is not None
        body = {"coarse": _stage_dict(p.coarse), "fine": _stage_dict(p.fine),
                "coarse_nominal": {"a": p.coarse.a, "b": p.coarse.b}, "fine_nominal": {"a": p.fine.a, "b": p.fine.b},
                "fine_range_m": p.fine_range_m, "distance_m": p.distance_m, "coarse_gains": _gains(c.coarse_gains),
                "fine_gains": _gains(c.fine_gains), "nmc": _plain(c.nmc),
                "trajectory_coulomb": p.trajectory_coulomb, "sensor": sensor, "settings": settings}
    return {"name": "tuned", "description": f"the representative move with the tuned gains ({c.label})",
            "kind": "dual" if p.dual else "single", "controller": p.kind.value, "seeds": seeds, "seed": 0,
            "design": "given", "scenario": body}


def _dump(obj: Mapping[str, Any]) -> str:
    return yaml.safe_dump(dict(obj), sort_keys=False, default_flow_style=None, width=110, allow_unicode=True)


def figure(p: tu.TuneProblem, c: tu.Candidate, title: str) -> Any:
    """The chosen design's move on the identified plant (seed 0) and its loop's frequency response."""
    import numpy as np
    from matplotlib.figure import Figure

    from rmtc_hil.core.sim import run

    r = run(tu.scenario(p, c), 0)
    s = r.series
    t = s["t"]
    fig = Figure(figsize=(12.0, 8.0), layout="constrained")
    grid = fig.add_gridspec(3, 2)
    ax = fig.add_subplot(grid[0, 0])
    ax.plot(t, s["y_d"] * 1e3, color="0.3", ls="--", lw=1.0, label="MTT y_d")
    ax.plot(t, s["y"] * 1e3, lw=1.2, label="end point y")
    ax.axvline(r.trajectory.t_f, color="0.6", lw=0.8, ls=":")
    ax.set_ylabel("position [mm]")
    ax.legend(loc="lower right", fontsize=8)
    ax = fig.add_subplot(grid[1, 0], sharex=ax)
    band = p.settle_band_m * 1e6
    ax.plot(t, (s["y"] - r.trajectory.target) * 1e6, lw=1.0)
    ax.set_yscale("symlog", linthresh=band)
    ax.axhline(band, color="0.5", lw=0.8, ls="--")
    ax.axhline(-band, color="0.5", lw=0.8, ls="--")
    ax.axvline(r.trajectory.t_f, color="0.6", lw=0.8, ls=":")
    st = r.metrics.settle_time_s
    ax.set_ylabel("y − D [µm] (symlog)")
    ax.set_title(f"settle (±{band:g} µm): {'never' if st is None else f'{st:.4f} s = {st / r.trajectory.t_f:.3f}·t_f'}",
                 fontsize=9)
    ax = fig.add_subplot(grid[2, 0], sharex=ax)
    ax.plot(t, s["u"], lw=1.0, label="u coarse")
    if p.dual:
        ax.plot(t, s["u2"], lw=0.8, label="u fine")
    ax.axhline(p.u_max_v, color="0.5", lw=0.7, ls="--")
    ax.axhline(-p.u_max_v, color="0.5", lw=0.7, ls="--")
    ax.set_ylabel("u [V]")
    ax.set_xlabel("t [s]  (dotted: t_f)")
    ax.legend(loc="upper right", fontsize=8)
    mag_ax = fig.add_subplot(grid[0:2, 1])
    ph_ax = fig.add_subplot(grid[2, 1], sharex=mag_ax)
    for j, name in enumerate(("coarse", "fine")[: 2 if p.dual else 1]):
        w, loop = tu.loop_response(p, c, j)
        m = c.analysis.margins[j]
        gm, pm, dm = _m(m)
        mag_ax.semilogx(w, 20 * np.log10(np.abs(loop)), label=f"{name}: GM {gm} dB, PM {pm}°, DM {dm} ms")
        ph = np.degrees(np.unwrap(np.angle(loop)))
        ph -= 360.0 * math.ceil(ph[0] / 360.0)  # the low-frequency phase in (−360°, 0°]
        ph_ax.semilogx(w, ph, label=name)
        if m.crossover_rad_s is not None:
            mag_ax.axvline(m.crossover_rad_s, color="0.7", lw=0.7, ls=":")
    mag_ax.axhline(0.0, color="0.4", lw=0.8)
    mag_ax.set_ylabel("|L(e^{jωT})| [dB]")
    name = p.timing.preset.value if p.timing.preset is not None else "custom timing"
    mag_ax.set_title(f"L: the loop broken at each drive input ({name}, delay "
                     f"{p.timing.effective_delay_s(p.period_s) * 1e3:.2g} ms)", fontsize=9)
    mag_ax.legend(loc="lower left", fontsize=8)
    ph_ax.axhline(-180.0, color="0.4", lw=0.8)
    ph_ax.set_ylabel("∠L [°]")
    ph_ax.set_xlabel("ω [rad/s]")
    fig.suptitle(title, fontsize=10)
    return fig


def write_outputs(out: Path, p: tu.TuneProblem, c: tu.Candidate, s: tu.CandidateScore, plant: PlantFile,
                  family: Family, seeds: int) -> list[Path]:
    """Write DIR/daemon.yaml, DIR/simulate.yaml and DIR/tune.png (``out`` already checked); their paths."""
    from rmtc_hil.app.plots import save

    worst = _ratio(s.feasible.worst_settle_s, s.t_f) if not s.feasible.unsettled else "never (some runs)"
    what = f"{c.label}; worst settle {worst}·t_f over {s.feasible.runs} runs"
    daemon = (_header(plant, what) +
              "# A ready `rmtc-hil run` config: the tuned law on the in-process emulator of the identified plant.\n"
              "# For the real rig: set drives.interface/channel (socketcan, can0), delete the emulator: section,\n"
              "# and set safety.coarse.min/max_position_m to the rig's travel.\n" + _dump(daemon_config(p, c, plant,
                                                                                                       family)))
    simulate = (_header(plant, what) + "# `rmtc-hil simulate` this file: the representative move, tuned gains.\n"
                + _dump(simulate_config(p, c, seeds)))
    paths = [out / "daemon.yaml", out / "simulate.yaml", out / "tune.png"]
    try:
        paths[0].write_text(daemon, encoding="utf-8")
        paths[1].write_text(simulate, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"--out: cannot write into {out}: {exc.strerror or exc}") from None
    save(figure(p, c, f"rmtc-hil tune: {c.label} ({plant.path})"), paths[2])
    return paths


# --------------------------------------------------------------------------- the command


def tune(args: argparse.Namespace) -> dict[str, Any]:
    """Everything ``run`` prints or writes, as one result (also for tests)."""
    plant = read_plant(args.plant)
    p = _problem(args, plant)
    out = Path(args.out) if args.out else None
    if out is not None:
        _check_out(out)
    size = tu.SweepSize(candidates=args.candidates, random_perturbations=args.perturbations, seeds=args.seeds,
                        corners=not args.no_corners)
    client = connect(args.scheduler) if args.scheduler else None  # before the work: a bad address fails at once
    try:
        return _tune(args, plant, p, out, size, client)
    finally:
        if client is not None:
            client.close()


def _tune(args: argparse.Namespace, plant: PlantFile, p: tu.TuneProblem, out: Path | None, size: tu.SweepSize,
          client: Any) -> dict[str, Any]:
    quiet = args.json
    if not quiet:
        log.info(f"{'dual' if p.dual else 'single'} stage, {p.kind.value}, {p.timing.describe(p.period_s)}, "
             f"σ = {p.noise_std_m * 1e6:.3g} µm, uncertainty ±{p.uncertainty.ab_fraction:.0%} a, b, "
             f"±{p.uncertainty.friction_fraction:.0%} friction")
    try:
        cands = tu.candidates(p, size.candidates)
    except ValueError as exc:
        raise ConfigError(str(exc), file=plant.path) from None
    if args.baseline == "paper":
        g = ControllerGains(u_max_v=p.u_max_v, delay_compensation=False)
        cands.append(tu.given_candidate(p, len(cands), "paper's gains", g,
                                        FineStageGains(u_max_v=p.u_max_v) if p.dual else None,
                                        NmcGains(enabled=True) if p.dual else None))
    chunks = tu.sweep_chunks(p, cands, size, args.seed)
    workers = min(args.jobs or os.cpu_count() or 1, len(chunks))
    where = f"Dask scheduler {args.scheduler}" if args.scheduler else (
        "this process" if args.jobs == 1 else f"a pool of {workers} processes")
    if not quiet:
        n_rule = sum(c.margins_ok and c.source is tu.CandidateSource.RULE for c in cands)
        log.info(f"{n_rule} candidates meet the margins; sweeping {len(chunks)} chunks "
             f"({len({ch.perturbation for ch in chunks})} plants × {size.seeds} seeds each) on {where}")
    with progress.bar("tune: sweep", total=len(chunks), unit="chunk", show=not quiet) as b:
        def tick(done: int, total: int) -> None:
            progress.set_to(b, done)

        results = run_chunks(chunks, jobs=args.jobs, scheduler=client, progress=tick)
    choice = tu.choose(cands, results)
    chosen = next(c for c in cands if c.index == choice.chosen)
    score = choice.scores[choice.chosen]
    paths: list[Path] = []
    if out is not None:
        paths = write_outputs(out, p, chosen, score, plant, Family(args.family), size.seeds)
    perts = tu.perturbations(p, size, args.seed)
    return {"problem": p, "candidates": cands, "choice": choice, "chosen": chosen, "score": score,
            "paths": paths, "perturbations": perts, "plant": plant, "size": size}


def result_json(res: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """The ``--json`` object: the problem, the chosen candidate and every candidate with its sweep."""
    p: tu.TuneProblem = res["problem"]
    choice: tu.Choice = res["choice"]
    chosen: tu.Candidate = res["chosen"]
    return {
        "plant": res["plant"].path,
        "stages": 2 if p.dual else 1,
        "controller": p.kind.value,
        "period_s": p.period_s,
        "timing": p.timing.describe(p.period_s),
        "timing_keys": _timing_keys(p.timing),
        "noise_std_m": p.noise_std_m,
        "uncertainty": _plain(p.uncertainty),
        "distance_m": p.distance_m,
        "t_f": res["score"].t_f,
        "plan_coulomb_v": p.plan_coulomb_v,
        "seed": seed,
        "sweep": {**_plain(res["size"]), "perturbations": [_plain(x) for x in res["perturbations"]]},
        "chosen": candidate_json(p, chosen, choice.scores.get(chosen.index)),
        "candidates": [candidate_json(p, c, choice.scores.get(c.index)) for c in res["candidates"]],
        "out": [str(x) for x in res["paths"]],
    }


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil tune``: the table (or ``--json``) on stdout, the files with ``--out``; exit 0, or a
    one-line error (exit 2) for a bad plant file, option or output directory."""
    try:
        res = tune(args)
    except RmtcError:
        raise
    except ValueError as exc:  # a bound of the core's types not caught above: still one line
        raise UsageError(str(exc)) from None
    if args.json:
        print_json(result_json(res, args.seed))
        return 0
    p: tu.TuneProblem = res["problem"]
    choice: tu.Choice = res["choice"]
    chosen: tu.Candidate = res["chosen"]
    s: tu.CandidateScore = res["score"]
    perts = {x.index: x.label for x in res["perturbations"]}
    print(table(p, res["candidates"], choice))
    f = s.feasible
    worst = "never (some runs)" if f.unsettled else f"{f.worst_settle_s:.4f} s = {s.worst_ratio:.3f}·t_f"
    print(f"chosen: #{chosen.index} {chosen.label}: worst settle {worst} over {f.runs} runs on the plants that can "
          f"follow the plan (worst at {perts.get(f.worst_perturbation or 0, '?')}), {f.late} after "
          f"{tu.LATE_RATIO:g}·t_f; on the identified plant {_ratio(s.nominal.worst_settle_s, s.t_f)}·t_f; "
          f"t_f = {s.t_f:.4f} s")
    infeasible = s.all.runs - f.runs
    if infeasible:
        a = s.all
        print(f"  plus {infeasible} runs on plants whose plan needs more than u_max = {p.u_max_v:g} V: worst "
              f"{_ratio(a.worst_settle_s, s.t_f)}·t_f, {a.unsettled} never settle")
    print(f"  {chosen.analysis.summary()}")
    for path in res["paths"]:
        print(f"  wrote {path}")
    return 0

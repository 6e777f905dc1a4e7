"""``rmtc-hil simulate CONFIG``: offline closed-loop simulation of the move a config describes.

- one run (seed ``--seed K``, default the config's ``seed``), or ``--seeds N`` runs (seeds K … K+N−1)
  reported as statistics: each metric key then holds ``{mean, std, min, max, count}``
  (``count`` = runs with a value; a settle time is null for a run that never settles);
- ``--controller`` replaces the config's law (single stage) or coarse law (dual stage);
- ``--drive-timing NAME`` / ``--delay-samples N`` replace the drive timing (``ideal``,
  ``cia402-sync``, ``odrive-async``) and its whole-period delay; ``--design rule`` derives the gains
  by the design rule (:mod:`rmtc_hil.core.design`) for the nominal model, the timing and the noise;
- the closed-loop poles and margins of the law on its nominal plant and timing are printed (stderr)
  and, with ``--json``, reported under ``loop_analysis``;
- ``--json``: one object with the interface's metric keys plus ``controller``, ``error_rate``,
  ``input_delay_samples``, ``seed``/``seeds`` and ``modes`` (every option the run used);
- ``--plot FILE.png``: the run (the first seed) as a figure; ``--rrd FILE`` / ``--viewer`` /
  ``--connect ADDR``: the run (the first seed) through the telemetry layer's ``log_simulation``;
- with ``--seeds N`` on a terminal, a progress bar of the samples simulated (all seeds step together).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from typing import Any

import numpy as np

from rmtc_hil.app import progress
from rmtc_hil.app.output import print_json
from rmtc_hil.config.sim import SimConfig, load_sim_config, with_design
from rmtc_hil.core.analysis import LoopAnalysis
from rmtc_hil.core.controllers import ControllerKind
from rmtc_hil.core.design import RULE_TEXT, GainDesign, analyse_scenario
from rmtc_hil.core.limits import CoarseLimits, FineLimits, SafetyConfig
from rmtc_hil.core.sim import DualStageScenario, SeedStats, SimResult, run_batch, seed_stats
from rmtc_hil.core.sim import run as run_one
from rmtc_hil.core.timing import TimingPreset
from rmtc_hil.errors import ConfigError, UsageError

FloatArray = Any

METRIC_KEYS = ("settle_time_s", "settle_time_50um_s", "overshoot_m", "rms_tracking_error_m", "final_error_m",
               "max_abs_u_v", "t_f")
DUAL_KEYS = ("fine_stroke_max_m", "fine_stroke_rms_m", "fine_limit_hits")

log = logging.getLogger(__name__)


def parse_controller(text: str) -> ControllerKind:
    """The :class:`ControllerKind` whose value is ``text`` (``rmtc``, ``rmtc-ff``, ``pd``, …); UsageError,
    listing the allowed values, otherwise."""
    for k in ControllerKind:
        if text == k.value:
            return k
    allowed = ", ".join(k.value for k in ControllerKind)
    raise UsageError(f"--controller: expected one of {allowed}, got {text!r}")


def apply_controller(cfg: SimConfig, text: str | None) -> SimConfig:
    """``--controller``: the config with ``text``'s law (the coarse law of a dual stage); unchanged when
    None. UsageError for an unknown name or a PTOS law on the dual stage."""
    if text is None:
        return cfg
    kind = parse_controller(text)
    try:
        return cfg.with_controller(kind)
    except ValueError as exc:
        raise UsageError(f"--controller: {str(exc).partition(': ')[2] or exc}") from None


def apply_timing(cfg: SimConfig, timing: str | None, delay_samples: int | None, design: str | None) -> SimConfig:
    """--drive-timing / --delay-samples / --design over the config's (the rule is re-run afterwards)."""
    sc = cfg.scenario
    st = sc.settings
    if timing is not None:
        try:
            st = dataclasses.replace(st, drive_timing=TimingPreset(timing), timing=None)
        except ValueError:
            raise UsageError(f"--drive-timing: expected one of {[p.value for p in TimingPreset]}, "
                             f"got {timing!r}") from None
    if delay_samples is not None:
        try:
            st = dataclasses.replace(st, input_delay_samples=delay_samples)
        except ValueError as exc:
            raise UsageError(f"--delay-samples: {str(exc).partition(': ')[2] or exc}") from None
    if st is not sc.settings:
        cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(sc, settings=st))
    want = cfg.design
    if design is not None:
        try:
            want = GainDesign(design)
        except ValueError:
            raise UsageError(f"--design: expected given or rule, got {design!r}") from None
    if want is GainDesign.RULE or want is not cfg.design:
        try:
            cfg = with_design(cfg, want)
        except ConfigError as exc:
            raise UsageError(f"--design: {exc}") from None
    return cfg


def choose_seeds(cfg: SimConfig, seed: int | None, seeds: int | None) -> tuple[list[int], bool]:
    """(seeds to run, statistics?) from --seed/--seeds and the config's defaults."""
    first = cfg.seed if seed is None else seed
    if seeds is not None:
        return list(range(first, first + seeds)), True
    if seed is None and cfg.seeds > 1:
        return list(range(first, first + cfg.seeds)), True
    return [first], False


def mode_labels(modes: dict[str, Any]) -> dict[str, Any]:
    """The ``controller``, ``error_rate`` and ``input_delay_samples`` entries of a run's ``modes``
    (None where absent), as the JSON output's top-level keys."""
    return {
        "controller": modes.get("controller"),
        "error_rate": modes.get("error_rate"),
        "input_delay_samples": modes.get("input_delay_samples"),
    }


def result_json(result: SimResult, analysis: LoopAnalysis | None = None) -> dict[str, Any]:
    """The ``--json`` object of one run: its metrics, :func:`mode_labels`, ``seed``, ``modes`` and
    ``loop_analysis`` (None without an analysis)."""
    out: dict[str, Any] = result.metrics.as_dict()
    out.update(mode_labels(result.modes))
    out["seed"] = result.seed
    out["modes"] = dict(result.modes)
    out["loop_analysis"] = analysis.as_dict() if analysis is not None else None
    return out


def stats_json(stats: SeedStats, analysis: LoopAnalysis | None = None) -> dict[str, Any]:
    """The ``--json`` object of ``--seeds N``: each metric's statistics, :func:`mode_labels`, ``seeds``,
    ``modes`` and ``loop_analysis`` (None without an analysis)."""
    out: dict[str, Any] = stats.as_dict()
    out.update(mode_labels(stats.modes))
    out["seeds"] = list(stats.seeds)
    out["modes"] = dict(stats.modes)
    out["loop_analysis"] = analysis.as_dict() if analysis is not None else None
    return out


# --------------------------------------------------------------------------- human-readable


def _fmt(key: str, v: float | None) -> str:
    if v is None:
        return "never"
    if key.endswith("_m"):
        return f"{v * 1e6:.2f} µm"
    if key.endswith("_s") or key == "t_f":
        return f"{v:.4f} s"
    if key.endswith("_v"):
        return f"{v:.3f} V"
    return f"{v:g}"


_LABELS = {
    "t_f": "t_f (MTT)",
    "settle_time_s": "settle (±band)",
    "settle_time_50um_s": "settle (±50 µm)",
    "overshoot_m": "overshoot",
    "rms_tracking_error_m": "RMS tracking error",
    "final_error_m": "final error",
    "fine_stroke_max_m": "fine stroke max",
    "fine_stroke_rms_m": "fine stroke RMS",
    "fine_limit_hits": "fine samples at ±R",
}


def _header(cfg: SimConfig, modes: dict[str, Any], seeds: list[int]) -> str:
    stage = "dual stage" if isinstance(cfg.scenario, DualStageScenario) else "single stage"
    name = f" ({cfg.name})" if cfg.name else ""
    rate = f", ė {modes['error_rate']}" if modes.get("error_rate") else ""
    nmc = f", NMC {'on' if modes.get('nmc') else 'off'}" if "nmc" in modes else ""
    seed_txt = f"seed {seeds[0]}" if len(seeds) == 1 else f"{len(seeds)} seeds {seeds[0]}…{seeds[-1]}"
    aware = "delay-aware" if modes.get("delay_aware") else "delay-unaware"
    return (f"{cfg.file}{name}: {stage}, {modes.get('controller_label', modes.get('controller'))}{rate}{nmc}, "
            f"{seed_txt}\n  drive timing {modes.get('drive_timing_text')} ({aware} law)")


def print_result(cfg: SimConfig, result: SimResult) -> None:
    """Print one run on stdout: the header, then t_f, the settle times (also as multiples of t_f), the
    errors, the fine stroke and samples at ±R (dual stage), and max |u| per stage, in µm, s and V."""
    m = result.metrics
    print(_header(cfg, result.modes, [result.seed]))
    d = m.as_dict()
    for key in ("t_f", "settle_time_s", "settle_time_50um_s", "overshoot_m", "rms_tracking_error_m",
                "final_error_m", *DUAL_KEYS):
        if key not in d:
            continue
        extra = ""
        if key.startswith("settle") and d[key] is not None:
            extra = f"  ({d[key] / m.t_f:.3f}·t_f)"
        print(f"  {_LABELS[key]:<22}{_fmt(key, d[key])}{extra}")
    names = ("coarse", "fine") if len(m.max_abs_u_v) == 2 else ("",)
    us = ", ".join(f"{u:.3f} V{(' ' + n) if n else ''}" for u, n in zip(m.max_abs_u_v, names, strict=False))
    print(f"  {'max |u|':<22}{us}")


def print_stats(cfg: SimConfig, stats: SeedStats) -> None:
    """Print the statistics of ``--seeds N`` on stdout: mean, std, min and max of each metric and of max
    |u| per stage (µm, s, V) and, for the settle times, how many runs settled."""
    print(_header(cfg, stats.modes, list(stats.seeds)))
    print(f"  {'':<22}{'mean':>12}{'std':>12}{'min':>12}{'max':>12}  settled/runs")
    d = stats.stats
    n = len(stats.seeds)
    for key in ("t_f", "settle_time_s", "settle_time_50um_s", "overshoot_m", "rms_tracking_error_m",
                "final_error_m", *DUAL_KEYS):
        if key not in d:
            continue
        s = d[key]
        cells = "".join(f"{_fmt(key, getattr(s, f)):>12}" for f in ("mean", "std", "min", "max"))
        tail = f"  {s.count}/{n}" if key.startswith("settle") else ""
        print(f"  {_LABELS[key]:<22}{cells}{tail}")
    for i, s in enumerate(d["max_abs_u_v"]):
        name = ("max |u| coarse", "max |u| fine")[i] if len(d["max_abs_u_v"]) == 2 else "max |u|"
        cells = "".join(f"{_fmt('u_v', getattr(s, f)):>12}" for f in ("mean", "std", "min", "max"))
        print(f"  {name:<22}{cells}")


# --------------------------------------------------------------------------- telemetry


def telemetry_table(result: SimResult) -> tuple[Any, FloatArray, FloatArray, dict[str, Any]]:
    """(channels, t [s], table (n, channels), metadata) of a run in the standard telemetry layout.

    The run's series fill one record of whole-run arrays and the signal table's (offline)
    expressions give every channel (telemetry/signals.py). Positions are the simulator's TRUE
    positions; ``fine/velocity_mps`` and the ``loop/*`` timing channels do not exist offline and are NaN."""
    from rmtc_hil.app.plots import u_limits
    from rmtc_hil.edge.telemetry import CycleRecord, standard_channels
    from rmtc_hil.edge.telemetry.signals import law_values, offline_table

    s = result.series
    sc = result.scenario
    dual = isinstance(sc, DualStageScenario)
    ch = standard_channels(dual)
    n = len(s["t"])
    lim = u_limits(result)
    zero = np.zeros(n)
    rec = CycleRecord(
        y1_m=s["y1"] if dual else s["y"], y_m=s["y"], ref_m=s["y_d"], u1_v=s["u"],
        limits=SafetyConfig(coarse=CoarseLimits(u_max_v=lim[0]), fine=(
            FineLimits(range_m=sc.fine_range_m, u_max_v=lim[1]) if isinstance(sc, DualStageScenario) else None)),
        coarse=law_values(velocity_mps=s["velocity_est"], u_feedback_v=s["u_feedback"], psi_hat_v=s["psi_hat"],
                          u_ff_v=s["u_ff"], u_nmc_v=s.get("u_nmc", zero)),
    )
    if dual:
        assert isinstance(sc, DualStageScenario)
        rec.y2_m = s["y2"]
        rec.u2_v = s["u2"]
        # no velocity estimate of the fine stage is recorded; e* is the fine law's (clipped) error
        rec.fine = law_values(u_feedback_v=s["u2_feedback"], psi_hat_v=s["psi_hat2"], u_ff_v=zero,
                              u_nmc_v=s["u2_nmc"], error_m=s["e_star"])
    table = offline_table(ch, rec, n)
    meta: dict[str, Any] = {
        "source": "rmtc-hil simulate (offline; positions are the true simulated positions)",
        "seed": result.seed,
        "modes": dict(result.modes),
        "metrics": {k: v for k, v in result.metrics.as_dict().items() if not isinstance(v, list)},
    }
    return ch, np.asarray(s["t"], dtype=float), table, meta


def write_telemetry(result: SimResult, *, rrd: str | None, viewer: bool, connect: str | None,
                    name: str = "") -> None:
    """Log the run through the telemetry layer: with only ``rrd``, a complete .rrd written offline;
    with ``viewer`` and/or ``connect`` (and ``rrd`` when given), a RerunSink, closed at the end.
    ``name`` becomes the recording's name. A non-loopback ``connect`` raises TelemetryError."""
    from rmtc_hil.edge.telemetry import RecordingTarget, SinkKind, log_simulation, open_sink

    ch, t, table, meta = telemetry_table(result)
    if name:
        meta["name"] = name
    if rrd is not None and not viewer and connect is None:
        log_simulation(rrd, ch, t, table, meta=meta)
        return
    sink = open_sink(SinkKind.RERUN, ch, RecordingTarget(rrd, viewer, connect, app_id="rmtc-hil-sim"))
    try:
        log_simulation(sink, ch, t, table, meta=meta)
    finally:
        sink.close()


# --------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil simulate``: load the config, apply the options, run the seed(s), write the plot and the
    recording (both of the first seed) if asked, then print the result (``--json``: one object on
    stdout; the loop analysis and design rule otherwise go to the log). Returns 0; a bad option raises
    UsageError, a bad config ConfigError."""
    cfg = load_sim_config(args.config)
    cfg = apply_controller(cfg, args.controller)
    cfg = apply_timing(cfg, getattr(args, "drive_timing", None), getattr(args, "delay_samples", None),
                       getattr(args, "design", None))
    analysis = analyse_scenario(cfg.scenario)
    seeds, statistics = choose_seeds(cfg, args.seed, args.seeds)
    log.debug("%s: %s, seeds %d…%d", args.config, cfg.scenario.__class__.__name__, seeds[0], seeds[-1])
    if statistics:
        with progress.bar(f"simulate {len(seeds)} seeds", total=cfg.scenario.settings.n_samples,
                          unit="sample") as bar:
            results = run_batch(cfg.scenario, seeds,
                                progress=None if bar.disable else lambda k, n: progress.set_to(bar, k))
        stats = seed_stats(results)
        first = results[0]
    else:
        first = run_one(cfg.scenario, seeds[0])
    if args.plot:
        from rmtc_hil.app.plots import run_figure, save

        save(run_figure(first), args.plot)
        log.info("plot (seed %d) written to %s", first.seed, args.plot)
    if args.rrd or args.viewer or args.connect:
        write_telemetry(first, rrd=args.rrd, viewer=args.viewer, connect=args.connect, name=cfg.name)
        if args.rrd:
            log.info("recording (seed %d) written to %s", first.seed, args.rrd)
    if not args.json:  # after every output succeeded: an error above stays one line
        if cfg.design_summary is not None:
            log.info("%s", cfg.design_summary.split("; ")[0])
            log.info("rule: %s", RULE_TEXT)
        if analysis is not None:
            log.info("closed loop on the nominal plant: %s", analysis.summary())
    if args.json:
        out = stats_json(stats, analysis) if statistics else result_json(first, analysis)
        out["design"] = cfg.design.value
        out["design_summary"] = cfg.design_summary
        print_json(out)
    elif statistics:
        print_stats(cfg, stats)
    else:
        print_result(cfg, first)
    return 0

"""``rmtc-hil demo``: daemon + emulated drives in one process on the in-process bus, scripted moves.

On a terminal, a progress bar of the moves completed (updated by a helper thread off the loop's CPU)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time

from rmtc_hil.app import progress
from rmtc_hil.app.compose import build_system
from rmtc_hil.app.output import print_json
from rmtc_hil.config.system import load_system, packaged_config

log = logging.getLogger(__name__)

#: with --loop --duration D: the run may go on for up to this long after D, for the last move to settle
LOOP_GRACE_S = 10.0


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil demo``: the scripted moves against the in-process emulator, then a summary line (or
    ``--json``); exit status 0, 1 if a drive faulted, 2 for a config without an emulator section."""
    path = args.config if args.config is not None else str(packaged_config("demo.yaml"))
    cfg = load_system(path)
    if cfg.emulator is None:
        log.error("%s has no emulator section; demo needs one", path)
        return 2
    if args.duration is not None:
        cfg = dataclasses.replace(cfg, script=dataclasses.replace(cfg.script, duration_s=args.duration))
    if args.loop:
        cfg = dataclasses.replace(cfg, script=dataclasses.replace(cfg.script, loop=True))
    n_moves = len(cfg.script.moves_m) * cfg.script.repeat + cfg.script.random_moves
    s = cfg.script
    plan = (f"{n_moves} moves" if not s.loop else
            f"{n_moves} moves over and over, " + (f"for {s.duration_s:g} s" if s.duration_s else "until Ctrl-C"))
    log.debug("config %s", path)
    log.info("%s dual stage on virtual bus %r, %s", cfg.drives.protocol.value, cfg.drives.bus.channel, plan)
    t0 = time.monotonic()
    with build_system(cfg, rrd=args.rrd, viewer=args.viewer, connect=args.connect, source="demo",
                      clear_faults=args.clear_faults) as system:
        log.info("%s", system.control_line())
        d = system.daemon
        d.finish_script()  # end when the scripted moves are done
        d.stop_on_fault = True
        limit: float | None = cfg.script.duration_s if cfg.script.duration_s is not None else 120.0
        if cfg.script.loop:
            # moves are queued until the duration (or Ctrl-C); the move in hand then finishes and settles
            d.script_loop_until_s = cfg.script.duration_s
            limit = None if cfg.script.duration_s is None else cfg.script.duration_s + LOOP_GRACE_S
        cpus = system.rt_report.cpus if system.rt_report is not None else None
        with (
            progress.bar("demo", total=None if cfg.script.loop else n_moves, unit="move") as bar,
            progress.Ticker(lambda: progress.set_to(bar, d.moves.completed), active=not bar.disable, avoid_cpus=cpus),
        ):
            result = system.run(duration_s=limit)
        summary = d.summary()
        timing = system.loop.stats.summary()
        loop_analysis = system.analysis.as_dict() if system.analysis is not None else None
    wall = time.monotonic() - t0
    out = {
        "moves_completed": summary["moves_completed"],
        "moves_settled": summary["moves_settled"],
        "faults": summary["faults"],
        "overruns": timing["overruns"],
        "lateness_p99_s": timing.get("lateness_p99_s"),
        "max_following_error_m": summary["max_following_error_m"],
        "recording": args.rrd,
        "fault": summary["fault"],
        "cycles": result.cycles,
        "stop_reason": result.stop_reason,
        "wall_s": round(wall, 3),
        "loop_analysis": loop_analysis,
        "faults_cleared_at_start": summary["faults_cleared_at_start"],
    }
    if args.json:
        print_json(out)
    else:
        print(
            f"demo: {out['moves_completed']} moves, {out['moves_settled']} settled, {out['faults']} faults, "
            f"{out['overruns']} overruns, lateness p99 {1e6 * (out['lateness_p99_s'] or 0):.0f} µs, "
            f"max following error {1e6 * out['max_following_error_m']:.1f} µm"
            + (f", recording {args.rrd}" if args.rrd else "")
        )
    return 0 if summary["faults"] == 0 else 1

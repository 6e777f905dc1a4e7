"""``rmtc-hil bench``: the control loop's timing against the in-process emulator, as one JSON object.

Runs the daemon (dual stage, the demo config by default) for ``--seconds`` of random moves at 1 kHz
on the virtual bus, with the configured pacing and real-time settings, and reports lateness,
overruns, compute time (read → compute → write), encoder-frame → torque-frame latency, bus load and
CPU use. ``host_speed`` tells a slow host from slow code: the run in 1 s windows, a window slow when
the emulator (the same work every cycle) ran more than 1.5× slower there than in its fastest one, and
the daemon side's compute outside the slow windows beside the whole run's. ``--floor`` also
measures this machine's floor in the same invocation, right after: the daemon's own loop
(:func:`rmtc_hil.edge.loop.measure_floor`, same period, pacing and real-time settings, in the same
thread) with an empty body, and reports both side by side with the ratios.
On a terminal, a progress bar of the seconds elapsed (updated by a helper thread off the loop's CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from rmtc_hil.app import progress
from rmtc_hil.app.compose import build_system, control_timing
from rmtc_hil.app.output import print_json
from rmtc_hil.config.drives import DriveProtocol
from rmtc_hil.config.system import load_system, packaged_config
from rmtc_hil.core.protocol.busload import Stuffing, bus_load, cia402_cycle_frames, odrive_cycle_frames
from rmtc_hil.core.stats import SLOW_WINDOW_FACTOR
from rmtc_hil.edge.loop import measure_floor
from rmtc_hil.edge.telemetry import RecordingTarget, standard_channels
from rmtc_hil.edge.telemetry.process_sink import ProcessRerunSink
from rmtc_hil.errors import UsageError

log = logging.getLogger(__name__)

_SPEED_WINDOW_S = 1.0  #: the windows ``host_speed`` cuts the run into


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil bench``: run the daemon against the emulator for ``--seconds``, print the timing (and
    ``--floor``); exit status 0, or 1 if a drive faulted. UsageError for a config without an emulator."""
    path = args.config if args.config is not None else str(packaged_config("demo.yaml"))
    cfg = load_system(path)
    if cfg.emulator is None:
        raise UsageError(f"--config: {path} has no emulator section; bench runs against the emulator")
    seconds = float(args.seconds)
    # random moves for the whole run (the queue is fed as it drains)
    script = dataclasses.replace(cfg.script, moves_m=(), random_moves=max(1, int(seconds * 4)), duration_s=seconds)
    cfg = dataclasses.replace(cfg, script=script)
    sink = None
    rrd_tmp = None
    if args.sink == "rerun":
        with tempfile.NamedTemporaryFile(suffix=".rrd", delete=False) as fh:
            rrd_tmp = fh
        sink = ProcessRerunSink(standard_channels(cfg.dual), RecordingTarget(rrd_path=rrd_tmp.name))
    log.debug("config %s", path)
    log.info("%g s, %s, %d axes, pacing %s, sink %s", seconds, cfg.drives.protocol.value, len(cfg.drives.axes),
             cfg.loop.pacing.value, args.sink)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    with build_system(cfg, sink=sink, source="bench") as system:
        d = system.daemon
        d.stop_on_fault = True
        t0 = time.perf_counter()
        c0 = time.process_time()
        with progress.timed("bench", seconds, avoid_cpus=_loop_cpus(system.rt_report)):
            result = system.run(duration_s=seconds)
        elapsed = time.perf_counter() - t0
        cpu = time.process_time() - c0
        timing = system.loop.stats.summary()
        speed = system.loop.stats.speed_windows(max(1, round(_SPEED_WINDOW_S / cfg.loop.period_s)))
        tstats = system.group.transport.stats
        summary = d.summary()
        rt = system.rt_report.to_dict() if system.rt_report is not None else None
        drive_timing = control_timing(system.cfg).describe(cfg.loop.period_s)
        emu_timing = system.emulator.timing.describe(cfg.loop.period_s) if system.emulator is not None else None
    n_axes = len(cfg.drives.axes)
    frames = cia402_cycle_frames(n_axes) if cfg.drives.protocol is DriveProtocol.CIA402 else odrive_cycle_frames(n_axes)
    rate = result.cycles / elapsed if elapsed > 0 else 0.0
    out: dict[str, Any] = {
        "cycles": result.cycles,
        "overruns": timing["overruns"],
        "lateness_p50_s": timing.get("lateness_p50_s"),
        "lateness_p99_s": timing.get("lateness_p99_s"),
        "lateness_p999_s": timing.get("lateness_p999_s"),
        "lateness_max_s": timing.get("lateness_max_s"),
        "compute_p99_s": timing.get("compute_p99_s"),
        "compute_p50_s": timing.get("compute_p50_s"),
        # the cycle's time minus the in-process emulator's (its plant, its SDO/PDO answers): the daemon's
        # own work per cycle, as on a real bus where the drives compute on their own hardware
        "daemon_compute_p50_s": timing.get("daemon_compute_p50_s"),
        "daemon_compute_p99_s": timing.get("daemon_compute_p99_s"),
        "daemon_compute_max_s": timing.get("daemon_compute_max_s"),
        "emulator_compute_p50_s": timing.get("peer_p50_s"),
        "emulator_compute_p99_s": timing.get("peer_p99_s"),
        "host_speed": _host_speed(speed),
        "latency_p99_s": timing.get("latency_p99_s"),
        "latency_p50_s": timing.get("latency_p50_s"),
        "bus_load": bus_load(frames, rate, cfg.drives.bus.bitrate, Stuffing.NONE),
        "bus_load_worst_stuffing": bus_load(frames, rate, cfg.drives.bus.bitrate, Stuffing.WORST),
        "cpu_fraction": cpu / elapsed if elapsed > 0 else None,
        "interface": cfg.drives.bus.interface.value,
        "protocol": cfg.drives.protocol.value,
        "axes": n_axes,
        "sink": args.sink,
        "pacing": cfg.loop.pacing.value,
        "rt": rt,
        "drive_timing": drive_timing,
        "emulator_timing": emu_timing,
        "frames_per_cycle": (tstats.frames_rx + tstats.frames_tx) / max(1, result.cycles),
        "moves_completed": summary["moves_completed"],
        "faults": summary["faults"],
        "fault": summary["fault"],
        "seconds": round(elapsed, 3),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "process_cpu_s": round(time.process_time() - cpu0, 3),
        "wall_s": round(time.perf_counter() - wall0, 3),
    }
    if rrd_tmp is not None:
        out["rrd_bytes"] = Path(rrd_tmp.name).stat().st_size
        os.unlink(rrd_tmp.name)
    if args.floor:
        log.info("measuring the loop floor (%g s, pacing %s, empty cycle body)", seconds, cfg.loop.pacing.value)
        with progress.timed("bench floor", seconds, avoid_cpus=_loop_cpus(rt)):
            floor = measure_floor(seconds, cfg.loop)
        out["floor"] = floor
        fp99 = floor.get("lateness_p99_s")
        if fp99 is not None and out["lateness_p99_s"] is not None:
            out["p99_ratio_to_floor"] = out["lateness_p99_s"] / max(float(fp99), 1e-9)
            out["overruns_ratio_to_floor"] = out["overruns"] / max(int(floor["overruns"] or 0), 1)
    if args.json:
        print_json(out)
    else:
        print(
            f"bench: {out['cycles']} cycles, {out['overruns']} overruns, lateness p50/p99/p99.9/max "
            + "/".join(f"{1e6 * (out[k] or 0):.0f}" for k in
                       ("lateness_p50_s", "lateness_p99_s", "lateness_p999_s", "lateness_max_s"))
            + f" µs, compute p99 {1e6 * (out['compute_p99_s'] or 0):.0f} µs, CPU {out['cpu_fraction']:.2f}"
            + _speed_text(out["host_speed"])
        )
    return 0 if summary["faults"] == 0 else 1


def _host_speed(speed: dict[str, float | int | None] | None) -> dict[str, Any] | None:
    """The run in 1 s windows, the emulator's time per cycle as the host's speed (its work is the same
    every cycle): how many windows ran slow (a shared host's spells), and the daemon side's compute
    outside them. None without an in-process emulator."""
    if speed is None:
        return None
    return {
        "window_s": _SPEED_WINDOW_S,
        "slow_factor": SLOW_WINDOW_FACTOR,
        "windows": speed["windows"],
        "slow_windows": speed["slow_windows"],
        "emulator_p50_fastest_window_s": speed["reference_p50_fastest_s"],
        "emulator_p50_slowest_window_s": speed["reference_p50_slowest_s"],
        "daemon_compute_p50_outside_slow_s": speed["work_p50_steady_s"],
        "daemon_compute_p99_outside_slow_s": speed["work_p99_steady_s"],
    }


def _speed_text(hs: dict[str, Any] | None) -> str:
    if hs is None or not hs["windows"]:
        return ""
    return (f"; host slow in {hs['slow_windows']} of {hs['windows']} s (daemon side p99 "
            f"{1e6 * hs['daemon_compute_p99_outside_slow_s']:.0f} µs outside them)")


def _loop_cpus(rt: Any) -> tuple[int, ...] | None:
    """The CPUs the loop was pinned to (an RtReport or its dict), for the progress thread to avoid."""
    cpus = rt.get("cpus") if isinstance(rt, dict) else getattr(rt, "cpus", None)
    return tuple(cpus) if cpus else None

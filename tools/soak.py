#!/usr/bin/env python3
"""Soak: the daemon against the in-process emulator, in lockstep, for N cycles, on a simulated or the wall clock.

    .venv/bin/python tools/soak.py [--cycles 3600000] [--config configs/demo.yaml] [--sink null|memory]
                                   [--seed 1] [--range -0.05 0.05] [--tracemalloc] [--progress]
                                   [--clock sim|wall] [--max-rss-growth-mib 1.0] [--max-drift-ms 10]

The composition root builds the system exactly as ``rmtc-hil demo`` does (``build_system(cfg,
clock=SimClock(...), realtime=False, sink=...)``: CiA 402 dual stage, rmtc-ff + NMC, emulator in the
loop's thread), then the loop runs N cycles (default 3.6 M = one hour of loop time at 1 kHz) while
a feeder keeps the move queue supplied with seeded random point-to-point moves (uniform in
``--range``; the next one is queued whenever the script runs dry). Prints one JSON object:
cycles, moves completed/settled, settle-time statistics, faults, max following error, RSS at
start / every 10 % / end, Python heap (tracemalloc, optional), and ``ok`` with the list of the
checks that failed (``failed``):

* memory: RSS growth over the second half of the run (the 50 % checkpoint to the end) at most
  ``--max-rss-growth-mib`` (default 1 MiB: about 700 B per cycle over a 3000-cycle run, 0.6 B per cycle
  or 100 B per move over the hour; smaller leaks show in the reported series, not in the verdict). The
  first half is warm-up: the move history (256 records) fills after about 43 000 cycles at the default
  range, and three 60 000-cycle runs grew 0.7–1.0 MiB from their 10 % point, 0.2–0.5 MiB over their second half;
* drift, measured against the wall clock (``time.time_ns``, CLOCK_REALTIME, a clock the loop does not
  use): the wall time between the first and the last cycle minus the loop's grid time between them
  (k_last − k_first)·T, at most ``--max-drift-ms``. Only ``--clock wall`` runs the loop on real time,
  so only there can it measure drift (a loop that scheduled "now + period", or lost count of skipped
  deadlines, fails it); on the simulated clock the figure is reported and not judged (wall time
  has nothing to do with simulated time there);
* counts: the daemon and the emulator each ran exactly N cycles, the loop's grid advanced N + overruns
  periods; on the simulated clock also elapsed simulated time = N·T exactly and zero overruns
  (consistency of the lockstep, not drift: a SimClock cannot drift). On the wall clock overruns are
  reported (they depend on the machine's load: docs/testing.md) and judged only with ``--max-overruns``.

The clock: the SimClock starts at the real monotonic time after start-up, and the transport stamps
frames with the same SimClock, so the drives' heartbeat supervision and the supervisor's frame ages
compare one time base (``build_system`` alone stamps frames with ``time.monotonic_ns`` while the
loop runs on the SimClock; see docs/soak.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import resource
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from rmtc_hil.app.compose import build_system  # noqa: E402
from rmtc_hil.config.system import SystemConfig, load_system, packaged_config  # noqa: E402
from rmtc_hil.core.safety import Mode  # noqa: E402
from rmtc_hil.edge.drives.base import DriveState  # noqa: E402
from rmtc_hil.edge.loop import SimClock  # noqa: E402
from rmtc_hil.edge.telemetry import MemorySink, NullSink, TelemetrySink, standard_channels  # noqa: E402

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    """Current resident set size (/proc/self/statm, field 2)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def machine() -> dict[str, Any]:
    """Where the run was made: a real-time run's lateness and overruns depend on it and on the load."""
    import platform

    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cpus": os.cpu_count(), "system": f"{platform.system()} {platform.release()}",
            "python": platform.python_version(), "loadavg_1min": round(os.getloadavg()[0], 2)}


def max_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _cfg(path: Path, channel: str) -> SystemConfig:
    cfg = load_system(path)
    if cfg.emulator is None:
        raise SystemExit(f"{path}: the soak needs a config with an emulator section")
    em = dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus, channel=channel))
    return dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=channel), emulator=em,
                               script=dataclasses.replace(cfg.script, moves_m=(), random_moves=0, repeat=1))


class Soak:
    """The loop body wrapper: feeds random moves, takes the 10 % checkpoints."""

    def __init__(self, system: Any, cycles: int, rng: np.random.Generator, lo: float, hi: float,
                 trace: bool, progress: bool) -> None:
        self.system = system
        self.daemon = system.daemon
        self.body = system.loop.cycle
        self.cycles = cycles
        self.rng = rng
        self.lo, self.hi = lo, hi
        self.trace = trace
        self.progress = progress
        self.n = 0
        self.emulator = system.emulator
        self.emu_cycle = 0  #: the emulator's cycle count after the last loop cycle (shutdown SYNCs excluded)
        self.every = max(1, cycles // 10)
        self.moves_fed = 0
        self.checkpoints: list[dict[str, Any]] = []
        self.snapshots: list[tracemalloc.Snapshot] = []
        #: settle times of settled moves, as running count/sum/min/max (a list would grow by 32 B per move)
        self.settle_n = 0
        self.settle_sum = 0.0
        self.settle_min = float("inf")
        self.settle_max = 0.0
        self._seen_completed = 0
        self.t_wall0 = time.perf_counter()
        #: (k, CLOCK_REALTIME ns) of the first and the latest cycle: the drift measurement
        self.first_k: int | None = None
        self.first_wall_ns = 0
        self.last_k = 0
        self.last_wall_ns = 0

    def feed(self) -> None:
        d = self.daemon
        if not d.script:
            d.script.append(float(self.rng.uniform(self.lo, self.hi)))
            self.moves_fed += 1
        mq = d.moves
        if mq.completed != self._seen_completed:
            self._seen_completed = mq.completed
            rec = mq.history[-1]
            ts = rec.settle_time_s
            if ts is not None:
                self.settle_n += 1
                self.settle_sum += ts
                self.settle_min = min(self.settle_min, ts)
                self.settle_max = max(self.settle_max, ts)

    def __call__(self, k: int, now_ns: int) -> None:
        wall = time.time_ns()
        if self.first_k is None:
            self.first_k, self.first_wall_ns = k, wall
        self.last_k, self.last_wall_ns = k, wall
        self.feed()
        self.body(k, now_ns)
        self.emu_cycle = self.emulator.cycle
        self.n += 1
        if self.n % self.every == 0:
            self.checkpoint()

    def checkpoint(self) -> None:
        gc.collect()
        d = self.daemon
        cp: dict[str, Any] = {
            "cycle": self.n,
            "rss_mib": round(rss_bytes() / 2**20, 2),
            "wall_s": round(time.perf_counter() - self.t_wall0, 1),
            "moves_completed": d.moves.completed,
            "faults": d.faults,
            "gc_objects": len(gc.get_objects()),
        }
        if self.trace:
            cur, _peak = tracemalloc.get_traced_memory()
            cp["py_heap_mib"] = round(cur / 2**20, 3)
            if len(self.snapshots) >= 3:  # keep loop start, first checkpoint, latest (they are large)
                self.snapshots.pop()
            self.snapshots.append(tracemalloc.take_snapshot())
        self.checkpoints.append(cp)
        if self.progress:
            print(json.dumps(cp), file=sys.stderr, flush=True)


def _top_growth(a: tracemalloc.Snapshot, b: tracemalloc.Snapshot, n: int = 8) -> list[str]:
    stats = b.compare_to(a, "lineno")
    return [str(s) for s in stats[:n]]


def run(args: argparse.Namespace) -> dict[str, Any]:
    channel = f"rmtc-soak-{os.getpid()}"
    cfg = _cfg(Path(args.config), channel)
    period_ns = round(cfg.loop.period_s * 1e9)
    channels = standard_channels(cfg.dual)
    sink: TelemetrySink = NullSink(channels) if args.sink == "null" else MemorySink(channels, max_cycles=args.ring)
    if args.tracemalloc:
        tracemalloc.start(args.trace_frames)
    gc.collect()
    rss_start = rss_bytes()
    machine_start = machine()
    clock = SimClock(start_ns=time.monotonic_ns()) if args.clock == "sim" else None  # None: the config's pacing
    t_build = time.perf_counter()
    with build_system(cfg, clock=clock, sink=sink, realtime=False, source="soak") as system:
        build_s = time.perf_counter() - t_build
        d = system.daemon
        d.stop_on_fault = True
        emu = system.emulator
        assert emu is not None
        emu_cycle0 = emu.cycle
        plant_t0 = emu.bank.time_s
        soak = Soak(system, args.cycles, np.random.default_rng(args.seed), args.range[0], args.range[1],
                    args.tracemalloc, args.progress)
        system.loop.cycle = soak
        gc.collect()
        rss_loop0 = rss_bytes()
        if args.tracemalloc:
            soak.snapshots.append(tracemalloc.take_snapshot())
        t_clock0 = system.loop.clock.now_ns()
        t0 = time.perf_counter()
        result = system.run(max_cycles=args.cycles, handle_signals=True)
        wall_s = time.perf_counter() - t0
        t_clock1 = system.loop.clock.now_ns()
        timing = system.loop.stats.summary()
        summary = d.summary()
        supervisor = d.supervisor
        emu_cycles = soak.emu_cycle - emu_cycle0
        plant_dt = emu.bank.time_s - plant_t0 - (emu.cycle - soak.emu_cycle) * emu.period_s
        states = [dr.state.value for dr in system.group.drives]
        drive_faults = [dr.fault_reason for dr in system.group.drives if dr.state is DriveState.FAULT]
        emu_summary = emu.summary()
        stats = result.stats
        mode = supervisor.mode
    gc.collect()
    rss_end = rss_bytes()
    n = result.cycles
    elapsed_ns = t_clock1 - t_clock0
    cps = soak.checkpoints
    rss_series = [round(rss_start / 2**20, 2), round(rss_loop0 / 2**20, 2)] + [c["rss_mib"] for c in cps]
    loop_rss = [c["rss_mib"] for c in cps]
    growth = round(loop_rss[-1] - loop_rss[0], 2) if loop_rss else None
    half = len(loop_rss) // 2 - 1  # the 50 % checkpoint (index 4 of 10)
    growth_half = round(loop_rss[-1] - loop_rss[half], 2) if len(loop_rss) >= 2 else None
    sim = args.clock == "sim"
    if soak.first_k is not None and soak.last_k > soak.first_k:
        drift_ns: int | None = (soak.last_wall_ns - soak.first_wall_ns) - (soak.last_k - soak.first_k) * period_ns
    else:
        drift_ns = None
    out: dict[str, Any] = {
        "config": str(args.config),
        "seed": args.seed,
        "range_m": list(args.range),
        "machine": {**machine_start, "loadavg_1min_end": round(os.getloadavg()[0], 2)},
        "cycles": n,
        "loop_time_s": n * cfg.loop.period_s,
        "wall_s": round(wall_s, 1),
        "cycles_per_s": round(n / wall_s, 1) if wall_s > 0 else None,
        "build_s": round(build_s, 2),
        "stop_reason": result.stop_reason,
        "moves_fed": soak.moves_fed,
        "moves_completed": summary["moves_completed"],
        "moves_settled": summary["moves_settled"],
        "settle_time_s": {"mean": soak.settle_sum / soak.settle_n if soak.settle_n else None,
                          "max": soak.settle_max if soak.settle_n else None,
                          "min": soak.settle_min if soak.settle_n else None, "count": soak.settle_n},
        "faults": summary["faults"],
        "fault": summary["fault"],
        "supervisor_mode": mode.value,
        "drive_faults": drive_faults,
        "drive_states_after": states,
        "max_following_error_m": summary["max_following_error_m"],
        "emulator": {k: emu_summary[k] for k in ("rx_frames", "tx_frames", "tx_errors", "faults",
                                                   "heartbeat_timeouts")},
        "clock": args.clock,
        "drift": {
            "period_ns": period_ns,
            "wall_minus_grid_ms": None if drift_ns is None else round(drift_ns / 1e6, 3),
            "judged": not sim,
            "max_ms": args.max_drift_ms,
            "elapsed_sim_ns" if sim else "elapsed_clock_ns": elapsed_ns,
            "expected_ns": n * period_ns,
            "exact": elapsed_ns == n * period_ns,
            "last_k": result.last_k,
            "overruns": result.overruns,
            "daemon_cycles": d.cycles,
            "emulator_cycles": emu_cycles,
            "plant_time_error_s": plant_dt - n * cfg.loop.period_s,
        },
        "rss_mib": {
            "start": rss_series[0],
            "loop_start": rss_series[1],
            "every_10pct": loop_rss,
            "end": round(rss_end / 2**20, 2),
            "growth_10pct_to_end_mib": growth,
            "growth_50pct_to_end_mib": growth_half,
            "max_growth_mib": args.max_rss_growth_mib,  #: judged on the second half
            "max_rss_mib": round(max_rss_bytes() / 2**20, 2),
        },
        "gc_objects": [c["gc_objects"] for c in cps],
        "telemetry": {"sink": args.sink, "dropped": getattr(sink, "dropped", None),
                      "cycles_logged": getattr(sink, "cycles", None)},
        "loop_max_late_s": stats.max_late_s,
        "lateness_p99_s": timing.get("lateness_p99_s"),
        "overrun_episodes": stats.overrun_episodes,
    }
    if args.tracemalloc and len(soak.snapshots) >= 3:
        out["py_heap_mib"] = [c.get("py_heap_mib") for c in cps]
        out["tracemalloc_growth_10pct_to_end"] = _top_growth(soak.snapshots[1], soak.snapshots[-1])
    checks = {
        "cycles run": n == args.cycles and d.cycles == n and emu_cycles == n,
        "grid advanced cycles + overruns": result.last_k == n - 1 + result.overruns,
        "no fault": summary["faults"] == 0 and mode is Mode.ENABLED,
        "moves settled": summary["moves_settled"] == summary["moves_completed"] and summary["moves_completed"] > 0,
        "rss growth": growth_half is not None and growth_half <= args.max_rss_growth_mib,
    }
    if sim:
        checks["simulated time exact"] = elapsed_ns == n * period_ns and result.overruns == 0
    else:
        checks["drift vs wall clock"] = drift_ns is not None and abs(drift_ns) <= args.max_drift_ms * 1e6
        if args.max_overruns is not None:
            checks["overruns"] = result.overruns <= args.max_overruns
    out["failed"] = [name for name, ok in checks.items() if not ok]
    out["ok"] = not out["failed"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--cycles", type=int, default=3_600_000, help="loop cycles (default 3.6 M = 1 h at 1 kHz)")
    p.add_argument("--config", default=str(packaged_config("demo.yaml")), help="daemon config with an emulator")
    p.add_argument("--sink", choices=("null", "memory"), default="null", help="telemetry sink")
    p.add_argument("--ring", type=int, default=4096, help="memory sink: cycles kept (bounded)")
    p.add_argument("--seed", type=int, default=1, help="random move targets")
    p.add_argument("--range", type=float, nargs=2, default=(-0.05, 0.05), metavar=("LO", "HI"),
                   help="random move targets uniform in [LO, HI] m")
    p.add_argument("--tracemalloc", action="store_true", help="Python heap snapshots; top growth 10%% -> end")
    p.add_argument("--trace-frames", type=int, default=1, help="tracemalloc: frames per allocation traceback")
    p.add_argument("--progress", action="store_true", help="each 10%% checkpoint as a JSON line on stderr")
    p.add_argument("--clock", choices=("sim", "wall"), default="sim",
                   help="sim: lockstep on a simulated clock, as fast as the machine goes (default); wall: the "
                        "config's real-time pacing, N cycles take N periods")
    p.add_argument("--max-rss-growth-mib", type=float, default=1.0,
                   help="fail if RSS grows more than this over the second half of the run (default 1.0)")
    p.add_argument("--max-drift-ms", type=float, default=10.0,
                   help="--clock wall: fail if wall time minus grid time exceeds this (default 10 ms)")
    p.add_argument("--max-overruns", type=int, default=None,
                   help="--clock wall: fail on more skipped deadlines than this (default: report only)")
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args(argv)
    if args.cycles < 10:
        p.error("--cycles: at least 10")
    out = run(args)
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

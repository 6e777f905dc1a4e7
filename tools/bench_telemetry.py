#!/usr/bin/env python3
"""Cost of telemetry on a 1 kHz loop: the same absolute-deadline loop (sleep to deadline-200 µs,
then spin; deadlines k*1 ms from t0, no skipping) producing the standard dual-stage channels,
once with NullSink and once with RerunSink writing a temporary .rrd. Prints one JSON object.

Usage: .venv/bin/python tools/bench_telemetry.py [--seconds S] [--rt] [--keep-rrd PATH]
Lateness = monotonic_ns() at the end of the spin minus the deadline; overrun = lateness > 1 ms.
CPU fraction = process CPU time / wall time (includes the drain thread and Rerun's own threads).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_ANALYTICS", "0")

from rmtc_hil.edge.telemetry import (
    EVENTS_FAULTS,
    EventLevel,
    NullSink,
    RecordingTarget,
    RerunSink,
    TelemetrySink,
    standard_channels,
)

PERIOD_NS = 1_000_000
SPIN_MARGIN_NS = 200_000


def _rt_setup() -> dict[str, str]:
    info: dict[str, str] = {}
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        info["sched_fifo"] = "ok"
    except OSError as exc:
        info["sched_fifo"] = repr(exc)
    try:
        cpu = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        info["affinity"] = str(cpu)
    except OSError as exc:
        info["affinity"] = repr(exc)
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    info["mlockall"] = "ok" if libc.mlockall(3) == 0 else os.strerror(ctypes.get_errno())
    return info


def run_loop(sink: TelemetrySink, seconds: float) -> dict[str, Any]:
    ch = sink.channels
    n = int(seconds * 1000)
    late = np.empty(n, dtype=np.int64)
    log_ns = np.empty(n, dtype=np.int64)
    v = np.zeros(len(ch))
    i_pos, i_ref, i_err = ch.index("endpoint/position_m"), ch.index("endpoint/reference_m"), ch.index(
        "endpoint/error_m")
    i_late, i_comp, i_over = ch.index("loop/lateness_s"), ch.index("loop/compute_s"), ch.index("loop/overruns")
    mono = time.monotonic_ns
    sleep = time.sleep
    overruns = 0
    t0 = mono() + 5_000_000
    c0w, c0p = time.perf_counter(), time.process_time()
    for k in range(n):
        dl = t0 + k * PERIOD_NS
        rem = dl - SPIN_MARGIN_NS - mono()
        if rem > 0:
            sleep(rem / 1e9)
        now = mono()
        while now < dl:
            now = mono()
        lk = now - dl
        late[k] = lk
        if lk > PERIOD_NS:
            overruns += 1
        # synthetic "control law" output: a few lines of arithmetic filling the vector
        t = k * 1e-3
        ref = 1e-3 * math.sin(t)
        v[i_ref] = ref
        v[i_pos] = ref - 2e-6 * math.cos(3 * t)
        v[i_err] = v[i_ref] - v[i_pos]
        v[i_late] = lk * 1e-9
        v[i_over] = overruns
        a = mono()
        v[i_comp] = (a - now) * 1e-9
        sink.log_cycle(k, now, v)
        if k % 1000 == 999:
            sink.log_event(k, now, EVENTS_FAULTS, f"synthetic event at cycle {k}", EventLevel.INFO)
        log_ns[k] = mono() - a
    wall = time.perf_counter() - c0w
    cpu = time.process_time() - c0p
    t_close = time.perf_counter()
    sink.close()
    close_s = time.perf_counter() - t_close
    l_us = late / 1000.0
    g_us = log_ns / 1000.0
    return {
        "cycles": n,
        "lateness_p50_us": round(float(np.percentile(l_us, 50)), 1),
        "lateness_p99_us": round(float(np.percentile(l_us, 99)), 1),
        "lateness_p999_us": round(float(np.percentile(l_us, 99.9)), 1),
        "lateness_max_us": round(float(l_us.max()), 1),
        "overruns": int((l_us > 1000).sum()),
        "cpu_fraction": round(cpu / wall, 3),
        "log_cycle_p50_us": round(float(np.percentile(g_us, 50)), 2),
        "log_cycle_p99_us": round(float(np.percentile(g_us, 99)), 2),
        "log_cycle_max_us": round(float(g_us.max()), 1),
        "dropped": int(sink.dropped),
        "close_s": round(close_s, 3),
    }


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 2) if b > 0 else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO 50 + pin to the last CPU + mlockall")
    ap.add_argument("--drain-period-s", type=float, default=0.1)
    ap.add_argument("--keep-rrd", type=Path, default=None, help="write the RerunSink run here and keep it")
    args = ap.parse_args()
    info: dict[str, Any] = {"seconds": args.seconds, "python": sys.version.split()[0]}
    if args.rt:
        info["rt"] = _rt_setup()
    ch = standard_channels(dual=True)
    info["channels"] = len(ch.paths)
    null = run_loop(NullSink(ch), args.seconds)
    with tempfile.TemporaryDirectory() as td:
        rrd = args.keep_rrd or Path(td) / "bench.rrd"
        rerun = run_loop(RerunSink(ch, RecordingTarget(rrd_path=rrd), drain_period_s=args.drain_period_s), args.seconds)
        rerun["rrd_bytes"] = rrd.stat().st_size
    info["null"] = null
    info["rerun"] = rerun
    info["ratio_rerun_over_null"] = {
        key: _ratio(rerun[key], null[key])
        for key in ("lateness_p99_us", "lateness_p999_us", "lateness_max_us", "cpu_fraction")
    }
    info["extra_overruns"] = rerun["overruns"] - null["overruns"]
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``rmtc-hil bench --floor``: the daemon's loop against the emulator and the machine's floor measured
by the project's own loop in the same run (a subprocess: bench switches its thread to real time)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


def test_bench_reports_the_floor_from_its_own_loop() -> None:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.run([sys.executable, "-m", "rmtc_hil", "bench", "--seconds", "1", "--floor", "--json"],
                          capture_output=True, text=True, timeout=120, env=env, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    floor = out["floor"]
    assert "error" not in floor
    assert floor["cycles"] == out["cycles"] == 1000
    assert floor["lateness_p99_s"] is not None and floor["lateness_p99_s"] >= 0.0
    assert out["p99_ratio_to_floor"] == out["lateness_p99_s"] / max(floor["lateness_p99_s"], 1e-9)
    assert out["overruns_ratio_to_floor"] == out["overruns"] / max(floor["overruns"], 1)
    assert out["machine"]["cpus"] == os.cpu_count()
    hs = out["host_speed"]  # one 1 s window: the fastest, never slow, and the whole run
    assert hs["windows"] == 1 and hs["slow_windows"] == 0 and hs["window_s"] == 1.0
    assert hs["emulator_p50_fastest_window_s"] == hs["emulator_p50_slowest_window_s"] > 0.0
    assert hs["daemon_compute_p50_outside_slow_s"] == pytest.approx(out["daemon_compute_p50_s"])
    assert hs["daemon_compute_p99_outside_slow_s"] == pytest.approx(out["daemon_compute_p99_s"])

"""RerunSink end to end: record to .rrd, read it back with Rerun's own reader, drops, signals.

No viewer is ever spawned here (file sinks only)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rmtc_hil.edge.telemetry import (
    EVENTS_BUS,
    EVENTS_FAULTS,
    EventLevel,
    RecordingTarget,
    RerunSink,
    SinkKind,
    drive_event_path,
    log_simulation,
    logged_paths,
    open_sink,
    per_cycle_channels,
    read_rrd,
    standard_channels,
)

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONPATH": str(REPO)}
T0_NS = 7_000_000_000


def _wait_drained(sink: RerunSink) -> None:
    for _ in range(2000):  # bounded: at most ~20 s
        if sink.pending == 0:
            return
        time.sleep(0.01)
    raise AssertionError("drain thread never emptied the ring")


def _synthetic_row(ch_paths: tuple[str, ...], k: int) -> np.ndarray:
    # a distinct, reproducible value per (cycle, channel)
    return k + np.arange(len(ch_paths)) * 1e-3


def test_record_3000_cycles_and_read_back_every_sample(tmp_path: Path) -> None:
    ch = standard_channels(dual=True)
    rrd = tmp_path / "run.rrd"
    n = 3000
    sink = open_sink(SinkKind.RERUN, ch, RecordingTarget(rrd_path=rrd), drain_period_s=0.01)
    assert isinstance(sink, RerunSink)
    sink.set_metadata({"controller": "rmtc", "config": {"file": "configs/demo.yaml", "period_s": 0.001},
                       "versions": {"rmtc_hil": "0.1.0"}})
    v = np.empty(len(ch))
    expected = np.empty((n, len(ch)))
    events = [(10, drive_event_path("coarse"), "OPERATION_ENABLED", EventLevel.INFO),
              (1500, EVENTS_FAULTS, "following error 12 µm", EventLevel.ERROR),
              (2999, EVENTS_BUS, "error passive", EventLevel.WARN)]
    for k in range(n):
        v[:] = _synthetic_row(ch.paths, k)
        expected[k] = v
        sink.log_cycle(k, T0_NS + k * 1_000_000, v)  # simulated 1 kHz clock
        for ek, path, text, level in events:
            if ek == k:
                sink.log_event(k, T0_NS + k * 1_000_000, path, text, level)
        if k % 250 == 249:
            _wait_drained(sink)  # the drain thread, not close(), sends most batches
    sink.close()
    sink.close()  # idempotent
    assert sink.dropped == 0 and sink.events_dropped == 0 and sink.send_errors == 0

    rec = read_rrd(rrd)
    assert rec.application_id == "rmtc-hil"
    assert rec.n_blueprints >= 1  # the default blueprint travels with the recording
    assert "meta" in rec.static_paths and "__properties/rmtc" in rec.static_paths
    every = set(per_cycle_channels(ch))
    for path in ch.paths:
        ser = rec.scalars[path]
        if path in every:
            np.testing.assert_array_equal(ser.cycle, np.arange(n))  # exactly one sample per cycle index
            np.testing.assert_array_equal(ser.monotonic_ns, np.arange(n) * 1_000_000)
        else:  # a constant limit: the first and last cycle of each batch
            assert ser.cycle[0] == 0 and ser.cycle[-1] == n - 1 and 2 <= len(ser.cycle) < n // 10, path
        # SI back from the recorded mm / µm / µs to within an ulp
        np.testing.assert_allclose(ser.values, expected[ser.cycle, ch.index(path)], rtol=1e-15, err_msg=path)
    for path in logged_paths(ch):
        assert path in rec.entities, path
    for src in ("endpoint", "coarse", "fine"):
        np.testing.assert_allclose(rec.entities[f"{src}/error_um"].values[:, 0],
                                   expected[:, ch.index(f"{src}/error_m")] * 1e6)
    eff = rec.entities["coarse/effort_v"].values
    assert eff.shape == (n, 5)
    np.testing.assert_array_equal(eff[:, 2], expected[:, ch.index("coarse/psi_hat_v")])
    assert rec.scalars["telemetry/dropped"].values[-1] == 0
    for ek, path, text, level in events:
        (entry,) = rec.texts[path]
        assert (entry.cycle, entry.text, entry.level) == (ek, text, level.value)
    verify = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, env=ENV, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_full_buffer_drops_and_counts_without_blocking(tmp_path: Path) -> None:
    ch = standard_channels(dual=True)
    rrd = tmp_path / "drops.rrd"
    sink = RerunSink(ch, RecordingTarget(rrd_path=rrd), capacity=64, event_capacity=4, start_paused=True)
    v = np.zeros(len(ch))
    done = threading.Event()

    def produce() -> None:
        for k in range(200):
            v[0] = k
            sink.log_cycle(k, T0_NS + k * 1_000_000, v)
            sink.log_event(k, T0_NS + k * 1_000_000, EVENTS_BUS, f"e{k}", EventLevel.WARN)
        done.set()

    th = threading.Thread(target=produce, daemon=True)
    th.start()
    th.join(timeout=60)
    assert done.is_set(), "log_cycle blocked on a full buffer"
    assert sink.pending == 64
    assert sink.dropped == 200 - 64
    assert sink.events_dropped == 200 - 4
    sink.close()
    rec = read_rrd(rrd)
    np.testing.assert_array_equal(rec.scalars["coarse/position_m"].cycle, np.arange(64))
    np.testing.assert_array_equal(rec.scalars["coarse/position_m"].values, np.arange(64))
    assert rec.scalars["telemetry/dropped"].values[-1] == 136
    assert rec.scalars["telemetry/events_dropped"].values[-1] == 196
    assert [e.text for e in rec.texts[EVENTS_BUS]] == ["e0", "e1", "e2", "e3"]
    sink.log_cycle(999, 0, v)  # after close: counted, not raised
    assert sink.dropped == 137


def test_resume_after_pause_sends_everything(tmp_path: Path) -> None:
    ch = standard_channels(dual=False)
    rrd = tmp_path / "resume.rrd"
    sink = RerunSink(ch, RecordingTarget(rrd_path=rrd), capacity=512, drain_period_s=0.01, start_paused=True)
    v = np.zeros(len(ch))
    for k in range(300):
        sink.log_cycle(k, k * 1_000_000, v)
    assert sink.pending == 300
    sink.resume()
    _wait_drained(sink)
    sink.flush()
    for k in range(300, 400):
        sink.log_cycle(k, k * 1_000_000, v)
    sink.close()
    rec = read_rrd(rrd)
    np.testing.assert_array_equal(rec.scalars["loop/lateness_s"].cycle, np.arange(400))


def test_log_simulation_writes_a_whole_run(tmp_path: Path) -> None:
    ch = standard_channels(dual=True)
    n = 5000
    t = np.arange(n) * 1e-3
    table = np.random.default_rng(1).normal(size=(n, len(ch)))
    rrd = tmp_path / "sim.rrd"
    log_simulation(rrd, ch, t, table, meta={"controller": "rmtc-ff", "seed": 3})
    rec = read_rrd(rrd)
    assert rec.n_blueprints >= 1 and "meta" in rec.static_paths
    for path in per_cycle_channels(ch):
        np.testing.assert_array_equal(rec.scalars[path].cycle, np.arange(n))
        np.testing.assert_allclose(rec.scalars[path].values, table[:, ch.index(path)], rtol=1e-15, atol=1e-300)
    for path in set(ch.paths) - set(per_cycle_channels(ch)):  # one batch: the run's first and last cycle
        np.testing.assert_array_equal(rec.scalars[path].cycle, [0, n - 1])
    np.testing.assert_array_equal(rec.entities["fine/error_um"].values[:, 0], table[:, ch.index("fine/error_m")] * 1e6)


_HELPER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from rmtc_hil.edge.telemetry import RecordingTarget, RerunSink, install_close_on_signal, standard_channels

    rrd, last_file, mode = sys.argv[1], sys.argv[2], sys.argv[3]
    ch = standard_channels(dual=True)
    sink = RerunSink(ch, RecordingTarget(rrd_path=rrd))
    if mode == "signal":
        install_close_on_signal(sink)
    v = np.zeros(len(ch))
    last = -1
    period = 1_000_000
    t0 = time.monotonic_ns()
    try:
        for k in range(60_000 if mode == "signal" else 1500):
            dl = t0 + k * period
            rem = dl - time.monotonic_ns()
            if rem > 0:
                time.sleep(rem / 1e9)
            v[:] = k
            sink.log_cycle(k, time.monotonic_ns(), v)
            last = k
            if k == 300:
                print("running", flush=True)
    finally:
        with open(last_file, "w") as f:
            f.write(str(last))
    # mode == "atexit": no close() here; the sink's atexit hook must finalize the file
    """
)


def _run_helper(tmp_path: Path, mode: str) -> tuple[subprocess.Popen[str], Path, Path]:
    script = tmp_path / "producer.py"
    script.write_text(_HELPER)
    rrd, last = tmp_path / f"{mode}.rrd", tmp_path / f"{mode}.last"
    proc = subprocess.Popen([sys.executable, str(script), str(rrd), str(last), mode],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    return proc, rrd, last


def _assert_complete(rrd: Path, last: int) -> None:
    rec = read_rrd(rrd)
    for path in per_cycle_channels(standard_channels(dual=True)):
        cyc = rec.scalars[path].cycle
        # every cycle up to the last one the producer completed (the signal may land between
        # log_cycle returning and `last = k`, hence one more is allowed), no gaps, no duplicates
        assert len(cyc) in (last + 1, last + 2), (path, len(cyc), last)
        np.testing.assert_array_equal(cyc, np.arange(len(cyc)))
        np.testing.assert_array_equal(rec.scalars[path].values, np.arange(len(cyc)))


@pytest.mark.slow
def test_sigterm_mid_run_leaves_a_complete_rrd(tmp_path: Path) -> None:
    proc, rrd, last_file = _run_helper(tmp_path, "signal")
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "running"
        time.sleep(0.7)  # let a few drains happen and leave some cycles in the ring
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    last = int(last_file.read_text())
    assert 300 < last < 59_999
    _assert_complete(rrd, last)


@pytest.mark.slow
def test_normal_exit_without_close_is_finalized_by_atexit(tmp_path: Path) -> None:
    proc, rrd, last_file = _run_helper(tmp_path, "atexit")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    last = int(last_file.read_text())
    assert last == 1499
    _assert_complete(rrd, last)

"""The Rerun sink in a child process: complete recordings, drops counted, SIGKILL of the parent."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rmtc_hil.edge.telemetry import EventLevel, RecordingTarget, read_rrd, standard_channels
from rmtc_hil.edge.telemetry.process_sink import ProcessRerunSink

os.environ.setdefault("RERUN_ANALYTICS", "0")


def test_every_cycle_recorded_with_events_and_metadata(tmp_path: Path) -> None:
    ch = standard_channels(True)
    out = tmp_path / "p.rrd"
    sink = ProcessRerunSink(ch, RecordingTarget(rrd_path=out))
    sink.set_metadata({"source": "test", "controller": "rmtc-ff"})
    row = np.zeros(len(ch))
    i = ch.index("endpoint/position_m")
    for k in range(3000):
        row[i] = k * 1e-6
        sink.log_cycle(k, 1_000_000 * k, row)
        if k == 1500:
            sink.log_event(k, 1_000_000 * k, "events/faults", "trip: test", EventLevel.ERROR)
    sink.close()
    sink.close()  # idempotent
    assert sink.dropped == 0
    c = read_rrd(out)
    s = c.scalars["endpoint/position_m"]
    assert list(s.cycle) == list(range(3000))
    np.testing.assert_allclose(s.values, np.arange(3000) * 1e-6)
    assert any(e.text == "trip: test" for e in c.texts["events/faults"])
    assert c.properties["rmtc"]["controller"] == "rmtc-ff"


def test_full_ring_drops_without_blocking(tmp_path: Path) -> None:
    ch = standard_channels(False)
    sink = ProcessRerunSink(ch, RecordingTarget(rrd_path=tmp_path / "d.rrd"), capacity=16)
    row = np.zeros(len(ch))
    for k in range(5000):  # far faster than the child's 50 ms poll
        sink.log_cycle(k, k, row)
    dropped = sink.dropped
    sink.close()
    assert 0 < dropped < 5000
    c = read_rrd(tmp_path / "d.rrd")
    assert len(c.scalars["endpoint/position_m"].cycle) == 5000 - dropped


def test_sigkill_of_the_parent_leaves_a_valid_recording(tmp_path: Path) -> None:
    out = tmp_path / "k.rrd"
    script = textwrap.dedent(f"""
        import os, signal, time, numpy as np
        from rmtc_hil.edge.telemetry import RecordingTarget, standard_channels
        from rmtc_hil.edge.telemetry.process_sink import ProcessRerunSink
        ch = standard_channels(True)
        sink = ProcessRerunSink(ch, RecordingTarget(rrd_path={str(out)!r}))
        row = np.zeros(len(ch))
        for k in range(2000):
            sink.log_cycle(k, k * 1_000_000, row)
        time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    proc = subprocess.run([sys.executable, "-c", script], env=env, timeout=180, check=False)
    assert proc.returncode == -9
    # the child notices, drains and closes the file
    import time
    import warnings

    deadline = time.monotonic() + 60
    while True:
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                c = read_rrd(out)
            # complete AND finalised: a file still being written has no footer (Rerun warns)
            if len(c.scalars["endpoint/position_m"].cycle) == 2000 and not caught:
                break
        except Exception:  # still being written
            pass
        assert time.monotonic() < deadline, "the telemetry process did not finish the recording"
        time.sleep(0.2)
    assert list(c.scalars["endpoint/position_m"].cycle) == list(range(2000))


_RT_PARENT = """
import os, sys
from rmtc_hil.edge.telemetry import RecordingTarget, standard_channels
from rmtc_hil.edge.telemetry.process_sink import ProcessRerunSink
cpu = max(os.sched_getaffinity(0))
os.sched_setaffinity(0, {cpu})
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    fifo = 1
except OSError:
    fifo = 0
sink = ProcessRerunSink(standard_channels(True), RecordingTarget(rrd_path=sys.argv[1]))
pid = sink._proc.pid
policy = os.sched_getscheduler(pid)
affinity = sorted(os.sched_getaffinity(pid))
sink.close()
print(fifo, cpu, policy, ",".join(map(str, affinity)))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs to leave the loop's one")
def test_the_recording_process_leaves_the_loops_policy_and_cpu(tmp_path: Path) -> None:
    """A sink created after the loop went real time (demo --rrd, run --rrd) must not record from the
    loop's CPU at SCHED_FIFO: that cost 146 overruns in 20 s of `demo --loop --rrd` (0 without)."""
    proc = subprocess.run([sys.executable, "-c", _RT_PARENT, str(tmp_path / "x.rrd")], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "RERUN_ANALYTICS": "0"}, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    fifo, cpu, policy, affinity = proc.stdout.split()
    assert int(policy) == os.SCHED_OTHER
    assert str(cpu) not in affinity.split(","), (cpu, affinity)
    if not int(fifo):
        pytest.skip("SCHED_FIFO not permitted here: only the affinity part was checked")

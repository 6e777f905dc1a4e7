"""``rmtc-hil demo --loop``: moves go on until --duration (the move in hand then settles) or Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def _demo(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rmtc_hil", "demo", "--json", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def test_loop_with_a_duration_keeps_moving_and_settles_every_move() -> None:
    proc = _demo("--loop", "--duration", "3")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    s = json.loads(out)
    # the demo config has 4 moves of ≈ 0.3 s: 3 s is several passes over them
    assert s["moves_completed"] >= 8, s
    assert s["moves_settled"] == s["moves_completed"] and s["faults"] == 0, s
    assert s["stop_reason"] == "controlled stop complete", s
    assert 3000 <= s["cycles"] < 3000 + 10_000  # the last move finishes after the duration, within the grace
    assert "over and over, for 3 s" in err


def test_loop_until_ctrl_c_stops_cleanly() -> None:
    proc = _demo("--loop")
    try:
        assert proc.stderr is not None
        line = ""
        deadline = time.monotonic() + 60
        while "control:" not in line and time.monotonic() < deadline:  # the system is up
            line = proc.stderr.readline()
        assert "until Ctrl-C" in line or "control:" in line
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    s = json.loads(out)
    assert s["moves_completed"] >= 4 and s["faults"] == 0, s
    assert s["cycles"] > 1500

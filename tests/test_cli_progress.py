"""Progress bars: drawn on a terminal (a pty here), never in a pipe, never with -q; results unchanged."""

from __future__ import annotations

import fcntl
import io
import logging
import os
import select
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rmtc_hil.app import progress
from rmtc_hil.logs import Verbosity, configure

REPO = Path(__file__).resolve().parents[1]
DUAL = "configs/paper/dual_case3_nmc.yaml"
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
BAR_MARKS = ("\r", "%|", "█")


def _pipe(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rmtc_hil", *argv], capture_output=True, text=True, env=ENV,
                          cwd=REPO, timeout=120, check=False)


def _pty(*argv: str, timeout: float = 120.0) -> tuple[int, str, str]:
    """Run with stderr on a pseudo-terminal of 100 columns (stdout a pipe): (rc, stdout, terminal text)."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "rmtc_hil", *argv], stdout=subprocess.PIPE, stderr=slave,
                            stdin=subprocess.DEVNULL, env=ENV, cwd=REPO)
    os.close(slave)
    chunks: list[bytes] = []
    out: list[bytes] = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.read() if proc.stdout else b""))
    reader.start()
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the child closed its side
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
        reader.join(timeout=10)
    return rc, b"".join(out).decode(), b"".join(chunks).decode(errors="replace")


def test_simulate_seeds_draws_a_bar_on_a_terminal_and_none_in_a_pipe() -> None:
    rc, out_tty, term = _pty("simulate", DUAL, "--seeds", "3")
    assert rc == 0, term
    assert "simulate 3 seeds:" in term and "%|" in term and "sample" in term, term
    piped = _pipe("simulate", DUAL, "--seeds", "3")
    assert piped.returncode == 0, piped.stderr
    assert piped.stdout == out_tty  # the result does not depend on the terminal
    assert not any(mark in piped.stderr for mark in BAR_MARKS), piped.stderr
    assert piped.stderr.startswith("rmtc-hil simulate: closed loop on the nominal plant")
    assert "rmtc-hil simulate: closed loop on the nominal plant" in term  # the log line is not lost in the bar


def test_quiet_draws_no_bar_even_on_a_terminal() -> None:
    rc, out, term = _pty("-q", "simulate", DUAL, "--seeds", "3")
    assert rc == 0 and term == "" and "seeds 0" in out


def test_bench_bar_comes_from_the_helper_thread_on_a_terminal_only() -> None:
    rc, out, term = _pty("bench", "--seconds", "1.5")
    assert rc == 0, term
    assert out.startswith("bench: ") and "bench: " in term and " s [" in term and "%|" in term, term
    piped = _pipe("bench", "--seconds", "0.5")
    assert piped.returncode == 0 and piped.stdout.startswith("bench: "), piped.stderr
    assert not any(mark in piped.stderr for mark in BAR_MARKS), piped.stderr
    assert all(line.startswith("rmtc-hil bench: ") for line in piped.stderr.splitlines()), piped.stderr


def test_a_bar_on_something_that_is_not_a_terminal_writes_nothing() -> None:
    buf = io.StringIO()
    with progress.bar("x", total=10, stream=buf) as b:
        assert b.disable
        progress.set_to(b, 5)
        b.update(1)
    assert buf.getvalue() == "" and not progress.enabled(buf)


class _FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_bar_on_a_terminal_and_a_log_line_written_above_it(monkeypatch: pytest.MonkeyPatch) -> None:
    tty = _FakeTty()
    monkeypatch.setattr(sys, "stderr", tty)
    restore = configure(Verbosity.NORMAL, "reproduce")
    try:
        with progress.bar("reproduce", total=4, unit="section") as b:
            assert not b.disable
            b.update(1)
            logging.getLogger("rmtc_hil.app.reproduce").info("a section")
            b.update(1)
        quiet = configure(Verbosity.WARNINGS, "reproduce")
        assert not progress.enabled(tty)  # -q: no bar at all
        quiet()
    finally:
        restore()
    text = tty.getvalue()
    line = "rmtc-hil reproduce: a section\n"
    assert text.count(line) == 1
    before, after = text.split(line)
    assert before.startswith("\rreproduce:   0%|")  # the bar was up
    assert before.endswith("\r") and before[:-1].rsplit("\r", 1)[-1].strip() == ""  # and erased for the line
    assert after.startswith("\rreproduce:  25%|")  # then drawn again below it, where it was


def test_ticker_ticks_from_another_thread_only_when_active() -> None:
    calls: list[int] = []
    with progress.Ticker(lambda: calls.append(threading.get_ident()), active=False, period_s=0.01):
        time.sleep(0.05)
    assert calls == []
    with progress.Ticker(lambda: calls.append(threading.get_ident()), active=True, period_s=0.01) as t:
        deadline = time.monotonic() + 10.0
        while len(calls) < 3 and time.monotonic() < deadline:  # a loaded machine: give it time
            time.sleep(0.01)
        assert t._thread is not None and t._thread.name == "rmtc-hil-progress"
    assert len(calls) >= 3 and threading.get_ident() not in calls[:-1]
    assert calls[-1] == threading.get_ident()  # the last tick, at exit, from the main thread

    def broken() -> None:
        raise RuntimeError("a bar that fails")

    with progress.Ticker(broken, active=True, period_s=0.01) as t:  # never stops the run
        deadline = time.monotonic() + 10.0
        while t.active and time.monotonic() < deadline:
            time.sleep(0.01)
    assert t.active is False


def test_run_batch_reports_progress_and_its_results_do_not_depend_on_it() -> None:
    from rmtc_hil.config.sim import load_sim_config
    from rmtc_hil.core.sim import run_batch

    scenario = load_sim_config(REPO / "configs" / "paper" / "case3.yaml").scenario
    n = scenario.settings.n_samples
    seen: list[tuple[int, int]] = []
    with_bar = run_batch(scenario, [0, 1, 2], progress=lambda k, total: seen.append((k, total)))
    plain = run_batch(scenario, [0, 1, 2])
    ks = [k for k, _ in seen]
    assert seen[0] == (0, n) and seen[-1] == (n, n) and ks == sorted(ks) and 50 <= len(seen) <= 110
    for a, b in zip(with_bar, plain, strict=True):
        assert np.array_equal(a.series["y"], b.series["y"]) and a.metrics == b.metrics

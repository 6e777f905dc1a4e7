"""Every way a process ends: SIGINT, SIGTERM, SIGHUP and SIGQUIT at start-up and mid-move, for `demo`
and `run` (the daemon with its control socket). Each time the process exits by itself, the drives'
last recorded state is disabled, the recording verifies, and no socket file or shared memory is left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rmtc_hil.edge.signals import STOP_SIGNALS
from rmtc_hil.edge.telemetry import drive_event_path, read_rrd

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def _shm(pid: int | None = None) -> set[str]:
    """The telemetry segments in /dev/shm (``rmtc-hil-<pid>-<n>``), of process ``pid`` if given: the
    machine may run other processes' sinks meanwhile (a check of all of them would see those)."""
    from rmtc_hil.edge.telemetry.process_sink import SEGMENT_PREFIX

    prefix = SEGMENT_PREFIX + (f"{pid}-" if pid is not None else "")
    try:
        return {n for n in os.listdir("/dev/shm") if n.startswith(prefix)}
    except FileNotFoundError:
        return set()


def _start(argv: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rmtc_hil", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)


def _wait_for_control_line(proc: subprocess.Popen[str]) -> str:
    assert proc.stderr is not None
    seen = ""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen += line
        if line.startswith("rmtc-hil ") and ": control: " in line:  # `rmtc-hil run: control: ...`
            return seen
    raise AssertionError(f"no control line: {seen[-2000:]}")


def _check_recording(rrd: Path, started: bool) -> None:
    if not rrd.exists():
        assert not started, "the loop ran but no recording was written"
        return
    rec = read_rrd(rrd)  # a readable, finished file
    for name in ("coarse", "fine"):
        events = rec.texts.get(drive_event_path(name), [])
        if events:  # the drive was enabled: its last recorded state is disabled
            assert events[-1].text == f"{name}: disabled", (name, [e.text for e in events])
        else:
            assert not started, f"{name}: no drive events in a run that started"


@pytest.mark.parametrize("when", ["start-up", "mid-move"])
@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=[s.name for s in STOP_SIGNALS])
def test_demo_stops_cleanly_on_every_stop_signal(tmp_path: Path, sig: signal.Signals, when: str) -> None:
    rrd = tmp_path / "d.rrd"
    proc = _start(["demo", "--loop", "--json", "--rrd", str(rrd)])
    try:
        if when == "start-up":
            time.sleep(0.3)
        else:
            _wait_for_control_line(proc)
            time.sleep(1.0)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    started = bool(out.strip())
    if started:  # the loop ran: a controlled stop and the summary
        assert proc.returncode == 0, err[-2000:]
        summary = json.loads(out)
        assert summary["faults"] == 0 and summary["stop_reason"] == "controlled stop complete", summary
    elif proc.returncode == -sig and not err and not rrd.exists():
        pass  # the signal beat the interpreter to main's first line (a loaded host): nothing was opened
    else:  # start-up abandoned
        assert proc.returncode == 128 + sig, (proc.returncode, err[-2000:])
        assert f"stopped by {sig.name}" in err and "Traceback" not in err, err[-2000:]
    if when == "mid-move":
        assert started
    _check_recording(rrd, started)
    assert not _shm(proc.pid), "shared memory left behind"


@pytest.mark.parametrize("when", ["start-up", "mid-move"])
@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=[s.name for s in STOP_SIGNALS])
def test_run_stops_cleanly_and_removes_its_socket(tmp_path: Path, sig: signal.Signals, when: str) -> None:
    rrd, sock = tmp_path / "r.rrd", tmp_path / "ctl.sock"
    proc = _start(["run", str(REPO / "configs" / "demo.yaml"), "--socket", str(sock), "--rrd", str(rrd),
                   "--duration", "60"])
    try:
        if when == "start-up":
            time.sleep(0.3)
        else:
            _wait_for_control_line(proc)
            from rmtc_hil.edge.ctl import request

            assert request(str(sock), {"cmd": "move", "position_m": 0.05})["ok"] is True
            time.sleep(0.15)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in err, err[-2000:]
    started = "cycles" in err and "stopped (" in err
    before_main = proc.returncode == -sig and not err and not rrd.exists()  # the signal beat main: nothing opened
    assert before_main or proc.returncode in ((0,) if started else (128 + sig,)), (proc.returncode, err[-2000:])
    if when == "mid-move":
        assert started
    assert not sock.exists(), "socket file left behind"
    _check_recording(rrd, started)
    assert not _shm(proc.pid), "shared memory left behind"


def test_three_sigints_keep_the_summary_and_leave_nothing_behind(tmp_path: Path) -> None:
    """Three SIGINTs lost the JSON summary and leaked shared memory: now the first is a controlled
    stop, the second an immediate one, and later ones wait for the exit path to finish."""
    rrd = tmp_path / "d.rrd"
    proc = _start(["demo", "--loop", "--json", "--rrd", str(rrd)])
    try:
        _wait_for_control_line(proc)
        time.sleep(0.5)
        assert _shm(proc.pid), "the recording's shared memory is not named after its process"
        for _ in range(3):
            proc.send_signal(signal.SIGINT)
            time.sleep(0.02)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert json.loads(out)["faults"] == 0
    _check_recording(rrd, True)
    assert not _shm(proc.pid)


def test_a_second_run_on_the_same_socket_touches_no_drive(tmp_path: Path) -> None:
    """It configured and enabled the same drives before finding the socket taken (the first daemon
    then tripped): now it is refused before building anything, and the first one runs on."""
    from rmtc_hil.edge.ctl import request

    sock = tmp_path / "ctl.sock"
    first = _start(["run", str(REPO / "configs" / "demo.yaml"), "--socket", str(sock), "--duration", "60"])
    try:
        _wait_for_control_line(first)
        second = subprocess.run([sys.executable, "-m", "rmtc_hil", "run", str(REPO / "configs" / "demo.yaml"),
                                 "--socket", str(sock)], capture_output=True, text=True, env=ENV, timeout=60,
                                check=False, cwd=REPO)
        assert second.returncode == 2, second.stderr
        assert f"a daemon is already listening at {sock}" in second.stderr
        assert "control:" not in second.stderr and "Traceback" not in second.stderr  # no law, no drives built
        status = request(str(sock), {"cmd": "status"})
        assert status["ok"] is True and status["mode"] == "enabled" and status["faults"] == 0, status
        first.send_signal(signal.SIGTERM)
        _, err = first.communicate(timeout=60)
        assert first.returncode == 0 and "fault: none" in err, err[-2000:]
    finally:
        if first.poll() is None:
            first.kill()


def test_a_start_up_signal_whose_exception_is_swallowed_still_stops_before_the_loop() -> None:
    """Python drops an exception raised by a signal handler that runs inside a finalizer (seen: a
    SIGTERM 0.12 s after launch, during an import, let `run` start its loop and run on). The router
    remembers the signal, and the loop's start raises it: the loop never runs."""
    import contextlib

    from rmtc_hil.edge import signals as sg
    from rmtc_hil.errors import StopRequested

    restore = sg.install_stop_signals()
    try:
        with contextlib.suppress(Exception):  # what a finalizer's "Exception ignored in" amounts to
            sg._ROUTER.handler(signal.SIGTERM, None)
        started: list[str] = []
        with pytest.raises(StopRequested) as exc:
            sg.stop_on_signals(started.append)
        assert exc.value.exit_code == 128 + signal.SIGTERM and "SIGTERM" in str(exc.value)
        assert started == []
        # raised once: the next start (after an unwound start-up) is not stopped again
        leave = sg.stop_on_signals(started.append)
        leave()
    finally:
        restore()


def test_a_swallowed_start_up_stop_prints_no_traceback_and_other_exceptions_still_do(
        capsys: pytest.CaptureFixture[str]) -> None:
    """The exception Python swallows in a finalizer would be printed as "Exception ignored in" with a
    traceback (seen on a start-up SIGHUP during an import); the stop itself is reported when it is
    raised again before the loop, so the router's hook passes over it, and only over it."""
    from rmtc_hil.edge import signals as sg
    from rmtc_hil.errors import StopRequested

    class Finalizer:
        def __init__(self, exc: BaseException) -> None:
            self.exc = exc

        def __del__(self) -> None:
            raise self.exc

    seen: list[BaseException | None] = []
    before = sys.unraisablehook
    sys.unraisablehook = lambda u: seen.append(u.exc_value)
    try:
        restore = sg.install_stop_signals()
        try:
            Finalizer(StopRequested("SIGHUP", signal.SIGHUP))  # dropped at once: __del__ raises
            assert seen == [] and capsys.readouterr().err == ""
            Finalizer(ValueError("a real bug"))
            assert len(seen) == 1 and isinstance(seen[0], ValueError)
        finally:
            restore()
        Finalizer(StopRequested("SIGHUP", signal.SIGHUP))  # the previous hook is back: it sees the stop
        assert len(seen) == 2 and isinstance(seen[1], StopRequested)
    finally:
        sys.unraisablehook = before

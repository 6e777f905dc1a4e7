"""The control socket in-process: a server thread, a loop thread draining it, and the client."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import socket
import stat
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from rmtc_hil.app import ctl as app_ctl
from rmtc_hil.cli import main as cli_main
from rmtc_hil.config.daemon import CoarseLimits, Pacing, SafetyConfig, default_socket_path
from rmtc_hil.core.moves import MovePlant, MoveQueue
from rmtc_hil.core.safety import FaultReason, Supervisor
from rmtc_hil.edge.ctl import CtlCommand, CtlRequest, CtlServer, parse_request, request
from rmtc_hil.edge.loop import FixedRateLoop, MonotonicClock
from rmtc_hil.errors import CtlError, MoveRejected, SafetyTrip


@pytest.fixture
def sock_path() -> Iterator[str]:
    d = tempfile.mkdtemp(prefix="rmtc-ctl-", dir="/tmp")  # short: AF_UNIX paths are limited to ~107 bytes
    yield os.path.join(d, "ctl.sock")
    shutil.rmtree(d, ignore_errors=True)


class LoopDaemon:
    """A real FixedRateLoop (1 ms, sleep pacing) in a thread, draining ctl like the daemon does."""

    def __init__(self, path: str) -> None:
        self.sup = Supervisor(SafetyConfig(coarse=CoarseLimits(-0.01, 0.1)), 1e-3)
        self.moves = MoveQueue(MovePlant(a=10.0, b=5.0), -0.01, 0.1)
        self.loop = FixedRateLoop(self.cycle, 1_000_000, MonotonicClock(Pacing.SLEEP))
        self.server = CtlServer(path, status_extra=self.loop.stats.summary)
        self.n = 0
        self.taken: list[CtlCommand] = []

    def cycle(self, k: int, now_ns: int) -> None:
        req = self.server.poll()
        if req is not None:
            self.taken.append(req.cmd)
            try:
                if req.cmd is CtlCommand.MOVE:
                    assert req.position_m is not None
                    req.ok(move_id=self.moves.push(req.position_m))
                elif req.cmd is CtlCommand.ENABLE:
                    self.sup.enable()
                    req.ok(mode=self.sup.mode.value)
                elif req.cmd is CtlCommand.DISABLE:
                    self.sup.disable()
                    req.ok(mode=self.sup.mode.value)
                elif req.cmd is CtlCommand.CLEAR:
                    req.ok(cleared=self.sup.clear())
                elif req.cmd is CtlCommand.STOP:
                    self.moves.stop(k * 1e-3)
                    req.ok()
            except (MoveRejected, SafetyTrip) as exc:
                req.fail(str(exc))
        if self.n % 50 == 0:
            self.server.publish({"mode": self.sup.mode.value, "fault": None, "move_state": self.moves.state.value,
                                 "queued": len(self.moves.pending), "position_m": 0.0, "cycle": k})
        self.n += 1

    def __enter__(self) -> LoopDaemon:
        self.server.start()
        self.thread = threading.Thread(target=self.loop.run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.stop()
        self.thread.join(5)
        self.server.close()


def _raw(path: str, payload: bytes) -> dict[str, object]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(path)
        s.sendall(payload)
        buf = b""
        while b"\n" not in buf:
            buf += s.recv(4096)
    reply = json.loads(buf.split(b"\n")[0])
    assert isinstance(reply, dict)
    return reply


def _args(action: str, position: float | None, path: str, as_json: bool) -> argparse.Namespace:
    return argparse.Namespace(action=action, position=position, socket=path, json=as_json)


def test_round_trip_status_move_enable(sock_path: str, capsys: pytest.CaptureFixture[str]) -> None:
    with LoopDaemon(sock_path) as d:
        st = os.stat(sock_path)
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600
        r = request(sock_path, {"cmd": "enable"})
        assert r == {"ok": True, "cmd": "enable", "mode": "enabled"}
        r = request(sock_path, {"cmd": "move", "position_m": 0.05})
        assert r["ok"] is True and r["move_id"] == 1
        # status comes from the published snapshot + percentiles computed in the server thread
        for _ in range(500):  # published every 50 cycles
            r = request(sock_path, {"cmd": "status"})
            if r.get("queued") == 1 and r.get("mode") == "enabled":
                break
            time.sleep(0.005)
        assert r["ok"] is True and r["mode"] == "enabled" and r["queued"] == 1
        assert isinstance(r["cycles"], int) and r["cycles"] > 0 and "lateness_p99_s" in r
        # the CLI command, human and --json
        assert app_ctl.run(_args("status", None, sock_path, False)) == 0
        line = capsys.readouterr().out.strip()
        assert line.startswith("mode enabled") and "lateness p99" in line and "\n" not in line
        assert app_ctl.run(_args("move", 0.02, sock_path, True)) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["ok"] is True and out["move_id"] == 2
        assert app_ctl.run(_args("stop", None, sock_path, False)) == 0
        assert capsys.readouterr().out.strip() == "stop: ok"
        assert d.taken == [CtlCommand.ENABLE, CtlCommand.MOVE, CtlCommand.MOVE, CtlCommand.STOP]
    assert not os.path.exists(sock_path)  # removed on exit


def test_move_out_of_range_is_refused(sock_path: str, capsys: pytest.CaptureFixture[str]) -> None:
    with LoopDaemon(sock_path) as d:
        r = request(sock_path, {"cmd": "move", "position_m": 0.5})
        assert r["ok"] is False and "move to 0.5 m refused: outside the software limits [-0.01, 0.1] m" in r["error"]
        assert app_ctl.run(_args("move", -1.0, sock_path, False)) == 1
        cap = capsys.readouterr()
        assert cap.out == "" and cap.err.startswith("rmtc-hil ctl: move refused: move to -1 m refused")
        assert app_ctl.run(_args("move", -1.0, sock_path, True)) == 1
        assert json.loads(capsys.readouterr().out)["ok"] is False
        assert not d.moves.pending


def test_clear_and_enable_while_latched(sock_path: str) -> None:
    with LoopDaemon(sock_path) as d:
        d.sup.trip(FaultReason.BUS_OFF, "test")
        r = request(sock_path, {"cmd": "enable"})
        assert r["ok"] is False and "clear it first" in r["error"]
        assert request(sock_path, {"cmd": "clear"}) == {"ok": True, "cmd": "clear", "cleared": True}
        assert request(sock_path, {"cmd": "enable"})["ok"] is True


def test_malformed_and_unknown_requests(sock_path: str) -> None:
    with LoopDaemon(sock_path) as d:
        r = _raw(sock_path, b"{not json\n")
        assert r["ok"] is False and str(r["error"]).startswith("malformed JSON")
        r = _raw(sock_path, b'{"cmd": "explode"}\n')
        assert r["error"] == ("unknown command 'explode'; expected one of status, move, stop, enable, disable, clear")
        r = _raw(sock_path, b"[1, 2]\n")
        assert "expected a JSON object" in str(r["error"])
        r = _raw(sock_path, b'{"cmd": "move"}\n')
        assert r["error"] == "move needs position_m, a finite number in metres, got None"
        r = _raw(sock_path, b'{"cmd": "move", "position_m": true}\n')
        assert r["ok"] is False
        r = _raw(sock_path, b'{"cmd": "status", "position_m": 1}\n')
        assert r["error"] == "status takes no position_m"
        r = _raw(sock_path, b'{"cmd": "status", "force": 1}\n')
        assert "unknown field(s) ['force']" in str(r["error"])
        r = _raw(sock_path, b"x" * 5000)
        assert "longer than 4096 bytes" in str(r["error"])
        # two requests on one connection, and the server still serves afterwards
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(sock_path)
            s.sendall(b'{"cmd": "status"}\n{"cmd": "disable"}\n')
            buf = b""
            while buf.count(b"\n") < 2:
                buf += s.recv(4096)
        a, b = (json.loads(x) for x in buf.split(b"\n")[:2])
        assert a["cmd"] == "status" and b == {"ok": True, "cmd": "disable", "mode": "disabled"}
        assert d.taken == [CtlCommand.DISABLE]  # nothing malformed reached the loop
        assert d.server.errors == 8 and request(sock_path, {"cmd": "status"})["ok"] is True


def test_no_daemon(sock_path: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(CtlError, match=f"^no daemon at {sock_path}$"):
        request(sock_path, {"cmd": "status"})
    rc = cli_main(["ctl", "status", "--socket", sock_path])
    err = capsys.readouterr().err
    assert rc != 0 and err == f"rmtc-hil ctl: error: no daemon at {sock_path}\n"
    # a stale socket file (daemon killed): still "no daemon", and a new server replaces it
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(sock_path)
    s.close()
    with pytest.raises(CtlError, match="no daemon at"):
        request(sock_path, {"cmd": "status"})
    with CtlServer(sock_path):
        assert request(sock_path, {"cmd": "status"}) == {"ok": True, "cmd": "status", "starting": True}
        with pytest.raises(CtlError, match="already listening"):
            CtlServer(sock_path).start()
    assert not os.path.exists(sock_path)
    Path(sock_path).write_text("not a socket")
    with pytest.raises(CtlError, match="is not a socket"):
        CtlServer(sock_path).start()


def test_move_without_position_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli_main(["ctl", "move", "--socket", "/nonexistent/x.sock"])
    assert rc == 2 and "move needs POS" in capsys.readouterr().err


def test_a_command_not_taken_in_time_is_withdrawn(sock_path: str) -> None:
    """No loop draining: the client gets an error, and the loop never sees the command later."""
    with CtlServer(sock_path, reply_timeout_s=0.2, queue_size=1) as server:
        r = request(sock_path, {"cmd": "move", "position_m": 0.01})
        assert r["ok"] is False and "did not take the command within 0.2 s" in r["error"]
        assert server.poll() is None


def test_queue_full_is_refused_at_once(sock_path: str) -> None:
    """A loop that stopped draining: the first command times out (and stays withdrawn in the only
    slot), the next is refused at once instead of waiting."""
    with CtlServer(sock_path, reply_timeout_s=0.2, queue_size=1) as server:
        assert request(sock_path, {"cmd": "clear"})["ok"] is False
        r = request(sock_path, {"cmd": "enable"})
        assert r == {"ok": False, "cmd": "enable",
                     "error": "command queue full (the control loop is not taking commands); try again"}
        assert server.poll() is None  # the withdrawn one is skipped, the refused one never queued
        # stop and disable have their own queue: a full one never refuses them
        got, t = _request_in_thread(sock_path, {"cmd": "disable"})
        req = _poll_until_taken(server)
        assert req.cmd is CtlCommand.DISABLE
        req.ok(mode="disabled")
        t.join(5)
        assert got == [{"ok": True, "cmd": "disable", "mode": "disabled"}]


def _request_in_thread(path: str, obj: dict[str, object]) -> tuple[list[dict[str, object]], threading.Thread]:
    """Send ``obj`` from a client thread; its reply lands in the returned list."""
    replies: list[dict[str, object]] = []
    t = threading.Thread(target=lambda: replies.append(request(path, obj)))
    t.start()
    return replies, t


def _poll_until_taken(server: CtlServer) -> CtlRequest:
    """The loop's side: poll (as each cycle does) until a request arrives, at most ~2 s."""
    for _ in range(400):
        req = server.poll()
        if req is not None:
            return req
        threading.Event().wait(0.005)
    raise AssertionError("no request reached the loop")


def test_loop_answers_from_its_thread(sock_path: str) -> None:
    with CtlServer(sock_path, reply_timeout_s=2.0) as server:
        replies, t = _request_in_thread(sock_path, {"cmd": "stop"})
        req = _poll_until_taken(server)
        assert req.cmd is CtlCommand.STOP
        req.ok(note="taken")
        t.join(5)
        assert replies == [{"ok": True, "cmd": "stop", "note": "taken"}]


def test_parse_request_unit() -> None:
    assert parse_request('{"cmd": "move", "position_m": 1}').position_m == 1.0
    with pytest.raises(CtlError, match="finite"):
        parse_request('{"cmd": "move", "position_m": NaN}')
    assert parse_request(b'{"cmd": "clear"}').cmd is CtlCommand.CLEAR


def test_default_socket_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert default_socket_path() == str(tmp_path / "rmtc-hil.sock")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert default_socket_path() == f"/tmp/rmtc-hil-{os.getuid()}.sock"


# --------------------------------------------------------------------------- hostile and careless clients


def _timed(path: str, obj: dict[str, object]) -> tuple[dict[str, object], float]:
    t0 = time.monotonic()
    r = request(path, obj, timeout_s=5.0)
    return r, time.monotonic() - t0


@pytest.mark.parametrize("payload", [b"[" * 3000 + b"\n", b'{"cmd": "move", "position_m": ' + b"9" * 400 + b"}\n",
                                     b'{"cmd": "status", "x": ' + b'{"a": ' * 1000 + b"1" + b"}" * 1000 + b"}\n",
                                     b'{"cmd": ' + b"[" * 2000 + b"\n", b"\xff\xfe\x00garbage\n"],
                         ids=["deep-array", "huge-integer", "deep-field", "deep-cmd", "binary"])
def test_a_hostile_line_is_answered_and_the_server_goes_on(sock_path: str, payload: bytes) -> None:
    """Each of these killed the ctl thread for the rest of the run (RecursionError, OverflowError):
    now one ok:false line each, and stop still gets through."""
    with LoopDaemon(sock_path):
        r = _raw(sock_path, payload)
        assert r["ok"] is False and isinstance(r["error"], str) and "\n" not in r["error"]
        assert len(str(r["error"])) < 400  # the message never repr-s the whole payload
        for _ in range(3):
            reply, dt = _timed(sock_path, {"cmd": "stop"})
            assert reply["ok"] is True and dt < 1.0


def test_status_and_stop_answer_beside_three_hostile_clients(sock_path: str) -> None:
    """A trickler (one byte every 1.5 s), ten idle connections and a stream of bad lines, all at once:
    status and stop answer within 1 s, every time; the trickler and the idle ones are dropped."""
    with LoopDaemon(sock_path) as daemon:
        stop = threading.Event()

        def trickle() -> None:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.connect(sock_path)
                for ch in b'{"cmd": "status"':
                    if stop.wait(1.5):
                        return
                    try:
                        s.send(bytes([ch]))
                    except OSError:
                        return  # dropped by the server: its deadline

        def bad_lines() -> None:
            while not stop.is_set():
                with contextlib.suppress(OSError, ValueError):
                    _raw(sock_path, b"[" * 3000 + b"\n")

        idle = []
        for _ in range(10):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(sock_path)
            idle.append(s)
        threads = [threading.Thread(target=trickle, daemon=True), threading.Thread(target=bad_lines, daemon=True)]
        for t in threads:
            t.start()
        try:
            worst = 0.0
            for i in range(20):
                reply, dt = _timed(sock_path, {"cmd": "status" if i % 2 else "stop"})
                assert reply["ok"] is True, reply
                worst = max(worst, dt)
                time.sleep(0.1)
            assert worst < 1.0, worst
            assert CtlCommand.STOP in daemon.taken
        finally:
            stop.set()
            for s in idle:
                s.close()
            for t in threads:
                t.join(5)


def test_an_idle_connection_is_closed_after_its_first_line_deadline(sock_path: str) -> None:
    from rmtc_hil.edge.ctl import FIRST_LINE_S

    with CtlServer(sock_path), socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(sock_path)
        s.settimeout(FIRST_LINE_S + 3.0)
        t0 = time.monotonic()
        assert s.recv(10) == b""  # closed by the server
        assert FIRST_LINE_S - 0.2 <= time.monotonic() - t0 < FIRST_LINE_S + 2.0


def test_a_request_past_its_deadline_is_never_applied(sock_path: str) -> None:
    """The client's give-up time travels with the request: late on arrival, refused; queued but not
    taken in time, withdrawn and never seen by the loop."""
    with CtlServer(sock_path, reply_timeout_s=0.5) as server:
        r = _raw(sock_path, json.dumps({"cmd": "move", "position_m": 0.01,
                                        "deadline_unix_s": time.time() - 1.0}).encode() + b"\n")
        assert r["ok"] is False and str(r["error"]).startswith("expired")
        assert server.poll() is None
        # queued with a deadline 0.2 s ahead; the loop polls 0.3 s later: dropped, not applied
        got: list[dict[str, object]] = []
        t = threading.Thread(target=lambda: got.append(_raw(sock_path, json.dumps(
            {"cmd": "enable", "deadline_unix_s": time.time() + 0.2}).encode() + b"\n")))
        t.start()
        time.sleep(0.3)
        assert server.poll() is None
        t.join(5)
        assert got and got[0]["ok"] is False, got
    # and the client sends its own deadline with every request
    from rmtc_hil.edge.ctl import parse_request

    req = parse_request(json.dumps({"cmd": "stop", "deadline_unix_s": time.time() + 5}))
    assert req.deadline_unix_s is not None and not req.expired
    with pytest.raises(CtlError, match="deadline_unix_s must be a finite number"):
        parse_request('{"cmd": "stop", "deadline_unix_s": "soon"}')


def test_two_servers_racing_for_one_stale_path(sock_path: str) -> None:
    """Claiming is exclusive: of two servers started together on a stale path, exactly one wins
    (it was 18 of 300 tries with two winners)."""
    for _ in range(40):
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as stale:
            stale.bind(sock_path)  # a dead daemon's file
        servers = [CtlServer(sock_path), CtlServer(sock_path)]
        results: list[object] = [None, None]
        barrier = threading.Barrier(2)

        def go(i: int, servers: list[CtlServer] = servers, results: list[object] = results,
               barrier: threading.Barrier = barrier) -> None:
            barrier.wait()
            try:
                servers[i].start()
                results[i] = "ok"
            except CtlError as exc:
                results[i] = exc

        ts = [threading.Thread(target=go, args=(i,)) for i in range(2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join(10)
        assert sorted(type(r).__name__ for r in results) == ["CtlError", "str"], results
        assert request(sock_path, {"cmd": "status"})["ok"] is True
        for srv in servers:
            srv.close()
        assert not os.path.exists(sock_path)


def _server_sending(path: str, chunks: list[bytes], pause_s: float) -> threading.Thread:
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(1)

    def serve() -> None:
        with srv:
            conn, _ = srv.accept()
            with conn:
                conn.recv(65536)
                for c in chunks:
                    try:
                        conn.sendall(c)
                    except OSError:
                        return
                    time.sleep(pause_s)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return t


def test_the_client_has_an_overall_deadline_and_strict_replies(sock_path: str, capsys: pytest.CaptureFixture[str]
                                                               ) -> None:
    # a server that trickles its reply: the client gives up at its deadline, not after every byte
    _server_sending(sock_path, [b"{"] + [b" "] * 100, 0.2)
    t0 = time.monotonic()
    with pytest.raises(CtlError, match="did not answer within 1 s"):
        request(sock_path, {"cmd": "status"}, timeout_s=1.0)
    assert time.monotonic() - t0 < 2.0
    os.unlink(sock_path)
    # a huge reply: bounded
    from rmtc_hil.edge.ctl import MAX_REPLY

    _server_sending(sock_path, [b'{"ok": true, "x": "' + b"a" * (MAX_REPLY + 10)], 0.0)
    with pytest.raises(CtlError, match="larger than"):
        request(sock_path, {"cmd": "status"})
    os.unlink(sock_path)
    # "ok": "false" is not a success, and a nested reply is a clean error
    for body in (b'{"ok": "false", "cmd": "stop"}\n', b"[" * 5000 + b"\n"):
        _server_sending(sock_path, [body], 0.0)
        with pytest.raises(CtlError, match="bad reply"):
            request(sock_path, {"cmd": "stop"})
        os.unlink(sock_path)
    # an error text with newlines prints as one line
    _server_sending(sock_path, [b'{"ok": false, "cmd": "stop", "error": "line one\\nfake: ok\\r\\u001b[2J"}\n'], 0.0)
    assert cli_main(["ctl", "stop", "--socket", sock_path]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "line one fake: ok" in err and "\x1b" not in err, err

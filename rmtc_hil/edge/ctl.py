"""The local control socket: a Unix-domain JSON-lines server in a background thread, and its client.

Protocol: one JSON object per line each way. Requests ``{"cmd": "status"|"move"|"stop"|"enable"|
"disable"|"clear", "position_m": <float, move only>}``; replies ``{"ok": true, ...}`` or ``{"ok":
false, "error": "<one line>"}``. A connection may carry several requests.

The loop is never blocked:

- ``status`` is answered by the server thread alone, from the last dict the loop handed to
  :meth:`CtlServer.publish` (a reference swap, every ~50 cycles) merged with ``status_extra()``
  (e.g. ``loop.stats.summary``: the percentiles are computed here, in the server thread).
- every other command becomes a :class:`CtlRequest` in a bounded queue. The loop calls
  :meth:`CtlServer.poll` at most once per cycle (non-blocking) and answers with
  :meth:`CtlRequest.ok` / :meth:`CtlRequest.fail` (sets an Event; never waits). The server thread
  waits up to ``reply_timeout_s`` for that answer; a request not taken by then is withdrawn (the
  loop will never see it) and the client gets an error. A full queue is refused at once.

Daemon side::

    server = CtlServer(cfg.ctl.resolved_socket_path(), status_extra=loop.stats.summary).start()
    ...in the cycle:
    req = server.poll()
    if req is not None:
        if req.cmd is CtlCommand.MOVE:
            try: req.ok(move_id=moves.push(req.position_m))
            except MoveRejected as exc: req.fail(str(exc))
        ...
    if n % 50 == 0: server.publish({"mode": supervisor.mode.value, ...})
    ...at exit: server.close()          # removes the socket file

The socket file is created with permission 0600 (only its owner may connect); a stale file from a
dead daemon is replaced, a live one is an error. The path is claimed with an exclusive lock first
(an abstract-namespace socket named after the path's real location: held while the server lives,
released by the kernel if the process dies, no file), so two daemons started together cannot both
take it.

No client can break or block the server: each connection is served by its own thread (at most
:data:`MAX_CONNECTIONS` at once; one more is told so and closed), must send its first line within
:data:`FIRST_LINE_S` and has an overall deadline (:data:`CONNECTION_DEADLINE_S`, not a per-recv
timeout), lines are bounded (:data:`MAX_LINE`),
every exception becomes a one-line ``ok: false`` reply, and ``stop`` and ``disable`` go through a
queue of their own that is never full. A request may carry ``deadline_unix_s`` (the client sends
its own give-up time): one that arrives, or would be taken by the loop, after it is dropped, never
applied late.
"""

from __future__ import annotations

import contextlib
import enum
import json
import math
import os
import queue
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from rmtc_hil.edge.rt import demote_current_thread
from rmtc_hil.errors import CtlError
from rmtc_hil.errors import short_repr as _short

MAX_LINE = 4096  #: bytes per request line
MAX_CONNECTIONS = 32  #: connections served at once
CONNECTION_DEADLINE_S = 10.0  #: a connection's whole life, however it trickles
FIRST_LINE_S = 2.0  #: a connection that has not sent a whole request line by then is closed
MAX_REPLY = 1 << 20  #: bytes the client reads at most
_URGENT_MAX = 64


class CtlCommand(enum.Enum):
    """The commands of the control protocol; the value is the request's ``cmd`` string."""

    STATUS = "status"
    MOVE = "move"
    STOP = "stop"
    ENABLE = "enable"
    DISABLE = "disable"
    CLEAR = "clear"


_NAMES = ", ".join(c.value for c in CtlCommand)
_QUEUED, _TAKEN, _WITHDRAWN = 0, 1, 2


class CtlRequest:
    """A command for the loop. The loop answers exactly once with :meth:`ok` or :meth:`fail`."""

    __slots__ = ("_event", "_lock", "_state", "cmd", "deadline_unix_s", "position_m", "reply")

    def __init__(self, cmd: CtlCommand, position_m: float | None = None,
                 deadline_unix_s: float | None = None) -> None:
        self.cmd = cmd
        self.position_m = position_m
        self.deadline_unix_s = deadline_unix_s  #: the client gives up then: not to be applied after it
        self.reply: dict[str, Any] | None = None
        self._event = threading.Event()
        self._lock = threading.Lock()
        self._state = _QUEUED

    def ok(self, **fields: Any) -> None:
        """Answer success with ``fields`` in the reply and wake the waiting server thread. Never blocks."""
        self.reply = {"ok": True, "cmd": self.cmd.value, **fields}
        self._event.set()

    def fail(self, error: str, **fields: Any) -> None:
        """Answer failure with the one-line ``error`` (and ``fields``) and wake the server thread. Never blocks."""
        self.reply = {"ok": False, "cmd": self.cmd.value, "error": error, **fields}
        self._event.set()

    def _leave_queue(self, state: int) -> bool:
        """Queued -> ``state``; False if the loop took it or the client withdrew it already."""
        with self._lock:
            if self._state == _QUEUED:
                self._state = state
                return True
            return False

    def _take(self) -> bool:
        """The loop takes the request (True: it is the loop's to answer)."""
        return self._leave_queue(_TAKEN)

    @property
    def expired(self) -> bool:
        """True once the wall clock (``time.time()``) is past the client's ``deadline_unix_s``; never without one."""
        return self.deadline_unix_s is not None and time.time() > self.deadline_unix_s

    def _withdraw(self) -> bool:
        """The server withdraws the request (True: the loop will not apply it)."""
        return self._leave_queue(_WITHDRAWN)


def parse_request(line: bytes | str) -> CtlRequest:
    """One request line -> :class:`CtlRequest`; :class:`CtlError` with the reply's error text otherwise."""
    if len(line) > MAX_LINE:
        raise CtlError(f"request line longer than {MAX_LINE} bytes")
    try:
        obj = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        raise CtlError(f"malformed JSON: {exc}") from None
    except RecursionError:
        raise CtlError("malformed JSON: nested too deeply") from None
    if not isinstance(obj, dict):
        raise CtlError(f"expected a JSON object like {{\"cmd\": \"status\"}}, got {type(obj).__name__}")
    name = obj.get("cmd")
    try:
        cmd = CtlCommand(name) if isinstance(name, str) else None
    except ValueError:
        cmd = None
    if cmd is None:
        raise CtlError(f"unknown command {_short(name)}; expected one of {_NAMES}")
    extra = set(obj) - {"cmd", "position_m", "deadline_unix_s"}
    if extra:
        names = sorted(str(k)[:40] for k in extra)
        shown = repr(names[:5])[:-1] + (", …]" if len(names) > 5 else "]")
        raise CtlError(f"unknown field(s) {shown}; a request has cmd, (move) position_m and optionally "
                       "deadline_unix_s")
    deadline = obj.get("deadline_unix_s")
    if deadline is not None and (_number(deadline) is None):
        raise CtlError(f"deadline_unix_s must be a finite number (seconds since the epoch), got {_short(deadline)}")
    dl = _number(deadline) if deadline is not None else None
    pos = obj.get("position_m")
    if cmd is CtlCommand.MOVE:
        value = _number(pos)
        if value is None:
            raise CtlError(f"move needs position_m, a finite number in metres, got {_short(pos)}")
        return CtlRequest(cmd, value, dl)
    if pos is not None:
        raise CtlError(f"{cmd.value} takes no position_m")
    return CtlRequest(cmd, None, dl)


def _number(x: Any) -> float | None:
    """A finite float from a JSON number (not a bool; a 400-digit integer is not finite), else None."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    try:
        v = float(x)
    except OverflowError:
        return None
    return v if math.isfinite(v) else None


class CtlServer:
    """See the module docstring."""

    def __init__(
        self,
        path: str,
        *,
        queue_size: int = 16,
        reply_timeout_s: float = 1.0,
        status_extra: Callable[[], Mapping[str, Any]] | None = None,
        avoid_cpus: tuple[int, ...] | None = None,
        ready: bool = True,
    ) -> None:
        self.path = path
        #: False while the daemon starts (socket claimed, drives not enabled yet): commands other
        #: than status are refused at once with a clear reason instead of timing out
        self.ready = ready
        self.reply_timeout_s = reply_timeout_s
        self.status_extra = status_extra
        self.avoid_cpus = avoid_cpus
        self._queue: queue.Queue[CtlRequest] = queue.Queue(maxsize=queue_size)
        self._urgent: deque[CtlRequest] = deque()  # stop, disable: never refused for a full queue
        self._urgent_lock = threading.Lock()
        self._published: Mapping[str, Any] = {"starting": True}  # until the loop publishes
        self._sock: socket.socket | None = None
        self._lock_sock: socket.socket | None = None
        self._connections = threading.BoundedSemaphore(MAX_CONNECTIONS)
        self._inode: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.requests = 0  #: handled request lines (server thread)
        self.errors = 0  #: of which answered with ok: false

    # ----------------------------------------------------------------- life cycle

    def start(self) -> CtlServer:
        """Bind the socket (0600) and start the server thread. :class:`CtlError` if the path is in use."""
        if not self.path or "\0" in self.path:
            raise CtlError(f"control socket path {self.path!r}: expected a file path")
        self._lock_path()
        try:
            self._claim_path()
        except BaseException:
            self._release_lock()
            raise
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.bind(self.path)
            os.chmod(self.path, 0o600)
            s.listen(64)
            s.settimeout(0.1)
        except OSError as exc:
            s.close()
            self._release_lock()
            raise CtlError(f"cannot listen at {self.path}: {exc.strerror or exc}") from None
        self._inode = os.stat(self.path).st_ino
        self._sock = s
        self._thread = threading.Thread(target=self._serve, name="rmtc-ctl", daemon=True)
        self._thread.start()
        return self

    def _lock_path(self) -> None:
        """Exclusive claim on the path (see the module docstring); :class:`CtlError` if held."""
        real = os.path.realpath(self.path)
        name = "\0rmtc-hil-ctl:" + real
        if len(name.encode()) > 107:  # sun_path: hash a long path into the name
            import hashlib

            name = "\0rmtc-hil-ctl:" + hashlib.sha256(real.encode()).hexdigest()
        lock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            lock.bind(name)
        except OSError:
            lock.close()
            raise CtlError(f"a daemon is already listening at {self.path} (it holds the path's lock)") from None
        self._lock_sock = lock

    def _release_lock(self) -> None:
        if self._lock_sock is not None:
            self._lock_sock.close()
            self._lock_sock = None

    def _claim_path(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise CtlError(f"{self.path} exists and is not a socket; choose another --socket path")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.settimeout(0.5)
            probe.connect(self.path)
        except OSError:
            os.unlink(self.path)  # stale: nobody listens there
            return
        finally:
            probe.close()
        raise CtlError(f"a daemon is already listening at {self.path}")

    def close(self) -> None:
        """Stop the thread and remove the socket file (only if it is still ours). Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            with contextlib.suppress(OSError):
                if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                    os.unlink(self.path)
        self._release_lock()
        # anything still queued will never be answered by the loop
        pending: list[CtlRequest] = []
        with self._urgent_lock:
            pending.extend(self._urgent)
            self._urgent.clear()
        while True:
            try:
                pending.append(self._queue.get_nowait())
            except queue.Empty:
                break
        for req in pending:
            if req._withdraw():
                req.fail("daemon shutting down")

    def __enter__(self) -> CtlServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- the loop's side

    def poll(self) -> CtlRequest | None:
        """The next command for the loop, stop and disable first, or None; never blocks (withdrawn
        requests are skipped, and so are expired ones: their client has given up)."""
        while True:
            req: CtlRequest | None = None
            if self._urgent:
                with self._urgent_lock:
                    req = self._urgent.popleft() if self._urgent else None
            if req is None:
                try:
                    req = self._queue.get_nowait()
                except queue.Empty:
                    return None
            if req.expired:
                if req._withdraw():
                    req.fail("expired: the client's deadline passed before the loop took it")
                continue
            if req._take():
                return req

    def publish(self, status: Mapping[str, Any]) -> None:
        """Hand over the loop's latest status (the loop must not mutate it afterwards)."""
        self._published = status

    # ----------------------------------------------------------------- the server thread

    def _serve(self) -> None:
        demote_current_thread(self.avoid_cpus)
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            if not self._connections.acquire(blocking=False):
                self.errors += 1
                with contextlib.suppress(OSError), conn:
                    conn.settimeout(0.2)
                    conn.sendall(self._encode({"ok": False, "error": f"too many connections (at most "
                                                                      f"{MAX_CONNECTIONS}); try again"}) + b"\n")
                continue
            try:
                threading.Thread(target=self._connection, args=(conn,), name="rmtc-ctl-conn", daemon=True).start()
            except RuntimeError:  # cannot start a thread: answer here, briefly
                self._connections.release()
                conn.close()

    def _connection(self, conn: socket.socket) -> None:
        try:
            with conn:
                self._handle(conn)
        except Exception:  # never let a connection's failure reach the thread's top (nothing to answer to)
            pass
        finally:
            self._connections.release()

    def _handle(self, conn: socket.socket) -> None:
        t0 = time.monotonic()
        end = t0 + CONNECTION_DEADLINE_S
        first_by = t0 + FIRST_LINE_S
        answered = False
        buf = b""
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                left = (end if answered else min(end, first_by)) - now
                if left <= 0:
                    return  # the connection's deadline (idle, or trickling): however slowly it sent
                conn.settimeout(min(left, 0.5))
                try:
                    chunk = conn.recv(MAX_LINE + 1)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if line.strip():
                        answered = True
                        conn.settimeout(max(0.1, end - time.monotonic()))
                        conn.sendall(self._answer(line) + b"\n")
                if len(buf) > MAX_LINE:
                    self.errors += 1
                    conn.sendall(self._encode({"ok": False, "error": f"request line longer than {MAX_LINE} bytes"})
                                 + b"\n")
                    return
        except OSError:
            return  # the client went away or stalled

    def _answer(self, line: bytes) -> bytes:
        """One reply line for one request line; never raises (an unexpected error is the reply)."""
        self.requests += 1
        try:
            return self._answer_checked(line)
        except Exception as exc:
            self.errors += 1
            return self._encode({"ok": False, "error": f"internal error: {type(exc).__name__}: "
                                                       f"{_short(str(exc), 200)}"})

    def _answer_checked(self, line: bytes) -> bytes:
        try:
            req = parse_request(line)
        except CtlError as exc:
            self.errors += 1
            return self._encode({"ok": False, "error": str(exc)})
        if req.expired:
            self.errors += 1
            return self._encode({"ok": False, "cmd": req.cmd.value,
                                 "error": "expired: the request arrived after its deadline_unix_s; not applied"})
        if req.cmd is CtlCommand.STATUS:
            reply: dict[str, Any] = {"ok": True, "cmd": "status", **self._published}
            if self.status_extra is not None:
                try:
                    reply.update(self.status_extra())
                except Exception as exc:  # a status helper must not kill the server thread
                    reply["status_extra_error"] = _short(repr(exc), 200)
            return self._encode(reply)
        if not self.ready:
            self.errors += 1
            return self._encode({"ok": False, "cmd": req.cmd.value,
                                 "error": "the daemon is starting (drives not enabled yet); try again when "
                                          "`ctl status` shows a mode"})
        if req.cmd in (CtlCommand.STOP, CtlCommand.DISABLE):
            with self._urgent_lock:
                if len(self._urgent) >= _URGENT_MAX:  # a flood: the loop takes one per cycle
                    self._urgent.popleft()._withdraw()
                self._urgent.append(req)
        else:
            try:
                self._queue.put_nowait(req)
            except queue.Full:
                self.errors += 1
                return self._encode({"ok": False, "cmd": req.cmd.value, "error": "command queue full (the control "
                                                                                  "loop is not taking commands); "
                                                                                  "try again"})
        if not req._event.wait(self.reply_timeout_s) and req._withdraw():
            self.errors += 1
            return self._encode({"ok": False, "cmd": req.cmd.value,
                                 "error": f"the control loop did not take the command within {self.reply_timeout_s} s"})
        req._event.wait(self.reply_timeout_s)  # taken just now: the loop answers within a cycle
        answer = req.reply
        if answer is None:
            answer = {"ok": False, "cmd": req.cmd.value, "error": "the loop took the command but did not answer"}
        if not answer.get("ok"):
            self.errors += 1
        return self._encode(answer)

    @staticmethod
    def _encode(obj: Mapping[str, Any]) -> bytes:
        return json.dumps(_jsonable(obj), allow_nan=False).encode()


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.value
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# --------------------------------------------------------------------------- client


def request(path: str, obj: Mapping[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to the daemon at ``path`` and return its reply, within ``timeout_s`` overall.

    The request carries ``deadline_unix_s`` (now + ``timeout_s``): a daemon never applies it after
    this client has given up. :class:`CtlError` ``no daemon at <path>`` when nothing listens there;
    ``bad reply ...`` when the answer is not one JSON object with a boolean ``ok``, or is larger than
    :data:`MAX_REPLY`; ``did not answer within`` on the deadline."""
    end = time.monotonic() + timeout_s
    msg = dict(obj)
    msg.setdefault("deadline_unix_s", time.time() + timeout_s)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        try:
            s.connect(path)
        except (FileNotFoundError, ConnectionRefusedError, NotADirectoryError):
            raise CtlError(f"no daemon at {path}") from None
        except PermissionError:
            raise CtlError(f"no permission to talk to the daemon at {path}") from None
        except OSError as exc:
            raise CtlError(f"no daemon at {path} ({exc.strerror or exc})") from None
        try:
            s.sendall(json.dumps(msg).encode() + b"\n")
            buf = b""
            while b"\n" not in buf:
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                s.settimeout(left)
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
                if len(buf) > MAX_REPLY:
                    raise CtlError(f"bad reply from the daemon at {path}: larger than {MAX_REPLY} bytes")
        except TimeoutError:
            raise CtlError(f"the daemon at {path} did not answer within {timeout_s:g} s") from None
        except OSError as exc:
            raise CtlError(f"lost the connection to the daemon at {path} ({exc.strerror or exc})") from None
    finally:
        s.close()
    line = buf.split(b"\n", 1)[0]
    try:
        reply = json.loads(line)
    except (ValueError, RecursionError):
        raise CtlError(f"bad reply from the daemon at {path}: {line[:200]!r}") from None
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise CtlError(f"bad reply from the daemon at {path} (not an object with a boolean ok): {line[:200]!r}")
    return reply


def one_line(text: Any, n: int = 500) -> str:
    """Text from a daemon made safe to print as one line: control characters become spaces, cut to n."""
    t = "".join(ch if ch.isprintable() else " " for ch in str(text)[: n + 1])
    return t if len(t) <= n else t[: n - 1] + "…"

"""``rmtc-hil ctl status|move POS|stop|enable|disable|clear [--socket PATH] [--json]``.

Talks to a running daemon over its control socket (:mod:`rmtc_hil.edge.ctl`). ``--json`` prints
the daemon's reply as one JSON object; otherwise one short human line. Exit 0 when the daemon
answered ``ok``, 1 when it refused (the reason on stderr), 2 when there is no daemon at the path.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from typing import Any

from rmtc_hil.app.output import print_json
from rmtc_hil.config.daemon import default_socket_path
from rmtc_hil.edge.ctl import one_line, request
from rmtc_hil.errors import UsageError


def build_request(action: str, position: float | None) -> dict[str, Any]:
    """The request object for ``action`` (``move`` with ``position_m`` = ``position`` [m]); UsageError if
    ``move`` has no position or another action has one."""
    if action == "move":
        if position is None:
            raise UsageError("move needs POS, the end-point target in metres (e.g. `rmtc-hil ctl move 0.01`)")
        return {"cmd": "move", "position_m": position}
    if position is not None:
        raise UsageError(f"{action} takes no POS argument")
    return {"cmd": action}


def _fmt(v: Any, unit: str = "") -> str:
    if isinstance(v, float):
        return f"{v:.6g}{unit}"
    return f"{v}{unit}"


def human_line(reply: Mapping[str, Any]) -> str:
    """One short line for a successful reply."""
    cmd = reply.get("cmd", "?")
    if cmd != "status":
        rest = ", ".join(f"{k} {_fmt(v)}" for k, v in reply.items() if k not in ("ok", "cmd"))
        return f"{cmd}: ok" + (f" ({rest})" if rest else "")
    parts = []
    for key, label, unit in (  # the keys the daemon publishes (Daemon._publish)
        ("mode", "mode", ""), ("fault", "fault", ""), ("endpoint_m", "at", " m"), ("target_m", "target", " m"),
        ("moves_pending", "queued", ""), ("moves_completed", "moves done", ""), ("cycle", "cycle", ""),
        ("overruns", "overruns", ""),
    ):
        if key in reply and reply[key] is not None:
            parts.append(f"{label} {_fmt(reply[key], unit)}")
    p99 = reply.get("lateness_p99_s")
    if isinstance(p99, int | float):
        parts.append(f"lateness p99 {p99 * 1e6:.1f} µs")
    if reply.get("fault_message"):
        parts.append(f"({reply['fault_message']})")
    return ", ".join(parts) if parts else "status: ok (the daemon has not published a status yet)"


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil ctl ACTION``: send one request to the daemon's socket and print its reply; exit status 0
    when the daemon answered ok, 1 when it refused (reason on stderr); CtlError (exit 2) when none answers."""
    path = args.socket or default_socket_path()
    reply = request(path, build_request(args.action, args.position))
    ok = reply["ok"] is True
    if args.json:
        print_json(reply)
    elif ok:
        print(one_line(human_line(reply), 2000))
    if not ok:
        print(f"rmtc-hil ctl: {args.action} refused: {one_line(reply.get('error', 'no reason given'))}",
              file=sys.stderr)
        return 1
    return 0

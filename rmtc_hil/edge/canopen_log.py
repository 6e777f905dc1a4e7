"""canopen's log records as one line each on stderr, never a traceback.

canopen logs errors from its Notifier callbacks with ``logger.exception`` (a malformed SDO, a
callback that raised): through Python's last-resort handler those became multi-line tracebacks on
the daemon's and the emulator's stderr. :func:`route_canopen_logging` gives the ``canopen`` logger
one handler that prints ``rmtc-hil: canopen: <message> (<exception>)`` at WARNING and above."""

from __future__ import annotations

import logging
import sys

_HANDLER_NAME = "rmtc-hil-canopen"


class _OneLine(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage().replace("\n", " ")
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            msg += f" ({type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''})"
        return f"rmtc-hil: canopen: {record.levelname.lower()}: {msg[:500]}"


class _StderrHandler(logging.Handler):
    """Writes to the current ``sys.stderr`` (looked up per record, so a redirected stderr is honoured)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # logging must never raise into canopen's threads
            self.handleError(record)


def route_canopen_logging() -> None:
    """Idempotent: one handler on the ``canopen`` logger, no propagation to the root's."""
    log = logging.getLogger("canopen")
    if any(h.get_name() == _HANDLER_NAME for h in log.handlers):
        return
    h = _StderrHandler()
    h.set_name(_HANDLER_NAME)
    h.setLevel(logging.WARNING)
    h.setFormatter(_OneLine())
    log.addHandler(h)
    log.propagate = False

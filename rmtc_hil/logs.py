"""Diagnostics on stderr through stdlib :mod:`logging`: the one place that configures it.

A command's *result* (its summary line, ``--json``) goes to stdout with ``print``; everything else a
command says (start-up notes, progress notes, warnings) goes through ``logging.getLogger(__name__)``
loggers under ``rmtc_hil``. :func:`configure` (called by ``rmtc_hil.cli.main``) gives them one handler
writing one line per record to the *current* ``sys.stderr``:

``rmtc-hil <command>: <message>`` at INFO, ``rmtc-hil <command>: <level>: <message>`` otherwise, and
``rmtc-hil <command>: <logger>: <level>: <message>`` for a third-party logger (canopen). The same
shape as the CLI's error line (``rmtc-hil ctl: error: no daemon at …``).

Levels (:class:`Verbosity`): default INFO for ours and WARNING for canopen's chatter; ``-v`` DEBUG for
both; ``-q`` WARNING; ``-qq`` ERROR. The handler formats a record into one line (an exception is
appended as ``(Type: first line)``, never a traceback) and, while a progress bar is on the terminal,
writes through ``tqdm.write`` so that the bar is redrawn below the line.

Nothing in the 1 ms loop logs: the daemon and the loop report through their event queue and telemetry;
records come from start-up, shut-down and helper threads only.
"""

from __future__ import annotations

import enum
import logging
import sys
from collections.abc import Callable

#: the package's logger; every module logs to a child of it (``logging.getLogger(__name__)``)
PACKAGE_LOGGER = "rmtc_hil"
#: third-party loggers routed through the same handler (their own level: WARNING unless -v)
FOREIGN_LOGGERS = ("canopen",)
#: handler names start with this (so :func:`rmtc_hil.edge.canopen_log.route_canopen_logging` sees ours)
HANDLER_PREFIX = "rmtc-hil"
CLI_HANDLER_NAME = HANDLER_PREFIX + "-cli"
MAX_MESSAGE = 2000


class Verbosity(enum.IntEnum):
    """From ``-q``/``-v`` counts: errors only, warnings, the default, debug."""

    ERRORS = -2
    WARNINGS = -1
    NORMAL = 0
    DEBUG = 1

    @classmethod
    def from_counts(cls, verbose: int, quiet: int) -> Verbosity:
        return cls(max(int(cls.ERRORS), min(int(cls.DEBUG), verbose - quiet)))

    @property
    def level(self) -> int:
        """The level of the package's loggers."""
        return {Verbosity.ERRORS: logging.ERROR, Verbosity.WARNINGS: logging.WARNING,
                Verbosity.NORMAL: logging.INFO, Verbosity.DEBUG: logging.DEBUG}[self]

    @property
    def foreign_level(self) -> int:
        """The level of third-party loggers (canopen): its INFO is chatter, shown only with -v."""
        return logging.DEBUG if self is Verbosity.DEBUG else max(self.level, logging.WARNING)


_current = Verbosity.NORMAL


def current_verbosity() -> Verbosity:
    """The verbosity :func:`configure` last set (NORMAL outside the CLI)."""
    return _current


class OneLineFormatter(logging.Formatter):
    """``<prefix>: [<logger>: ][<level>: ]<message>[ (<exception>)]`` on one line."""

    def __init__(self, prefix: str = HANDLER_PREFIX) -> None:
        super().__init__()
        self.prefix = prefix

    def format(self, record: logging.LogRecord) -> str:
        try:
            msg = record.getMessage()
        except Exception as bad:  # a bad format string in a third-party call: say so, never raise
            msg = f"{record.msg!r} (unformattable: {type(bad).__name__})"
        msg = msg.replace("\r", " ").replace("\n", " ")
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            first = str(exc).splitlines()[0][:200] if str(exc) else ""
            msg += f" ({type(exc).__name__}: {first})"
        if len(msg) > MAX_MESSAGE:
            msg = msg[: MAX_MESSAGE - 1] + "…"
        root = record.name.partition(".")[0]
        source = "" if root == PACKAGE_LOGGER else f"{root}: "
        level = "" if record.levelno == logging.INFO and not source else f"{record.levelname.lower()}: "
        return f"{self.prefix}: {source}{level}{msg}"


class StderrHandler(logging.Handler):
    """Writes to the current ``sys.stderr`` (looked up per record, so a redirected stderr is honoured),
    through ``tqdm.write`` while a progress bar is displayed; never raises into the caller's thread."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            stream = sys.stderr
            tqdm_module = sys.modules.get("tqdm")
            bars = getattr(getattr(tqdm_module, "tqdm", None), "_instances", None)
            if tqdm_module is not None and bars:
                tqdm_module.tqdm.write(text, file=stream)
            else:
                stream.write(text + "\n")
                stream.flush()
        except Exception:  # logging must never raise into canopen's or the loop's threads
            self.handleError(record)


def make_handler(name: str, prefix: str = HANDLER_PREFIX, level: int = logging.NOTSET) -> StderrHandler:
    h = StderrHandler(level)
    h.set_name(name)
    h.setFormatter(OneLineFormatter(prefix))
    return h


def configure(verbosity: Verbosity = Verbosity.NORMAL, command: str | None = None) -> Callable[[], None]:
    """Route the package's and canopen's loggers to one stderr handler at ``verbosity``; returns a
    function that puts those loggers back as they were (for in-process callers such as tests).
    Idempotent: a second call replaces the first one's handler."""
    global _current
    prefix = f"{HANDLER_PREFIX} {command}" if command else HANDLER_PREFIX
    names = (PACKAGE_LOGGER, *FOREIGN_LOGGERS)
    saved = []
    for name in names:
        log = logging.getLogger(name)
        saved.append((log, list(log.handlers), log.level, log.propagate))
    previous = _current
    handler = make_handler(CLI_HANDLER_NAME, prefix)
    for name in names:
        log = logging.getLogger(name)
        for h in list(log.handlers):
            if (h.get_name() or "").startswith(HANDLER_PREFIX):
                log.removeHandler(h)
        log.addHandler(handler)
        foreign = name != PACKAGE_LOGGER
        log.setLevel(verbosity.foreign_level if foreign else verbosity.level)
        if foreign:
            log.propagate = False  # one line per record, not a second one through the root's handlers
    _current = verbosity

    def restore() -> None:
        global _current
        for log, handlers, level, propagate in saved:
            for h in list(log.handlers):
                log.removeHandler(h)
            for h in handlers:
                log.addHandler(h)
            log.setLevel(level)
            log.propagate = propagate
        _current = previous

    return restore


__all__ = ["PACKAGE_LOGGER", "OneLineFormatter", "StderrHandler", "Verbosity", "configure", "current_verbosity",
           "make_handler"]

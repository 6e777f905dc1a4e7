"""Stop signals: SIGINT, SIGTERM, SIGHUP and SIGQUIT each mean a controlled stop, a second one an
immediate one; before the loop runs, a signal abandons start-up through the exit path that disables
every drive. Standard library only: the CLI installs this on its first line, before any heavy import.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

from rmtc_hil.errors import StopRequested

#: the signals that mean "stop": each is a controlled stop, a second one an immediate one
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


class _SignalRouter:
    """Process-wide handlers for :data:`STOP_SIGNALS`, installed by the CLI on its first line.

    Phases: *starting* (no loop yet): a signal raises :class:`StopRequested` in the main thread,
    which unwinds start-up through every ``finally``/closer (drives disabled, recording closed); a
    second one raises again, an immediate stop that cuts even the unwinding short (the drives' own
    heartbeat consumer / watchdog then disables them); *running* (:func:`stop_on_signals` registered
    callbacks): the first signal calls ``on_first``, every later one ``on_second``; *closing* (after
    the loop): signals are counted and ignored, so the exit path (disable, summary, recording) is
    not cut short; a third one there raises anyway (a way out of a hung exit).

    Python can swallow an exception raised from a signal handler: when the handler runs inside a
    finalizer (a garbage collection during an import, say), the exception is "ignored" and start-up
    goes on. So the first signal is also remembered (:attr:`pending`), and :func:`stop_on_signals`
    raises it before the loop starts: a stop signal is never lost. Python would also print that
    swallowed exception with its traceback, so while the router is installed ``sys.unraisablehook``
    passes over a :class:`StopRequested` (and hands every other exception to the previous hook)."""

    def __init__(self) -> None:
        self.installed = False
        self.on_first: Callable[[str], None] | None = None
        self.on_second: Callable[[str], None] | None = None
        self.running_count = 0
        self.closing_count = 0
        self.closing = False
        #: the first start-up signal (name, number), until the loop is reached or start-up unwinds
        self.pending: tuple[str, int] | None = None

    def handler(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.on_first is not None:
            self.running_count += 1
            if self.running_count == 1 or self.on_second is None:
                self.on_first(name)
            else:
                self.on_second(name)
            return
        if self.closing:
            self.closing_count += 1
            if self.closing_count < 3:
                return
        # starting: every signal raises (a second one cuts a start-up that is stuck, in a lock wait
        # its first exception left behind, say); closing: the third one does
        if self.pending is None:
            self.pending = (name, signum)
        raise StopRequested(name, signum)


_ROUTER = _SignalRouter()


def _quiet_stop_hook(previous: Callable[[Any], object]) -> Callable[[Any], None]:
    """An unraisable hook that passes over StopRequested. At start-up the swallowed stop is in
    :attr:`_SignalRouter.pending`, raised again before the loop and reported then; while closing,
    every further signal raises again. Its traceback here would only say the same thing."""

    def hook(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, StopRequested):
            return
        previous(unraisable)

    return hook


def install_stop_signals() -> Callable[[], None]:
    """Route :data:`STOP_SIGNALS` through the process-wide router (main thread), with the quiet
    unraisable hook (see :class:`_SignalRouter`). Returns a function that puts the previous handlers
    and hook back (the CLI calls it when ``main`` returns, so an in-process caller such as a test
    keeps its own)."""
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("install_stop_signals must be called from the main thread")
    old = {s: signal.signal(s, _ROUTER.handler) for s in STOP_SIGNALS}
    old_hook = sys.unraisablehook
    sys.unraisablehook = _quiet_stop_hook(old_hook)
    was_installed = _ROUTER.installed
    _ROUTER.installed = True
    _ROUTER.closing = False
    _ROUTER.pending = None

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)
        sys.unraisablehook = old_hook
        _ROUTER.installed = was_installed
        _ROUTER.on_first = _ROUTER.on_second = None

    return restore


def stop_on_signals(
    on_first: Callable[[str], None],
    on_second: Callable[[str], None] | None = None,
    signals: tuple[signal.Signals, ...] = STOP_SIGNALS,
) -> Callable[[], None]:
    """While the loop runs: the first stop signal calls ``on_first(name)`` (e.g. begin a controlled
    stop), a second one ``on_second(name)`` (e.g. ``loop.stop``; default: ``on_first`` again).

    With the CLI's router installed (:func:`install_stop_signals`) the callbacks are registered
    there and the returned ``restore()`` moves it to its closing phase; otherwise handlers for
    ``signals`` are installed here and ``restore()`` puts the old ones back. Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("stop_on_signals must be called from the main thread")
    if _ROUTER.installed:
        if _ROUTER.pending is not None and not _ROUTER.closing:
            # a start-up signal whose exception Python swallowed: start-up got here, the loop must not run
            name, signum = _ROUTER.pending
            _ROUTER.pending = None
            raise StopRequested(name, signum)
        _ROUTER.on_first, _ROUTER.on_second = on_first, on_second
        _ROUTER.running_count = 0
        _ROUTER.closing = False

        def leave() -> None:
            _ROUTER.on_first = _ROUTER.on_second = None
            _ROUTER.closing = True

        return leave
    seen = [0]

    def handler(signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        seen[0] += 1
        if seen[0] == 1 or on_second is None:
            on_first(name)
        else:
            on_second(name)

    old = {s: signal.signal(s, handler) for s in signals}

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)

    return restore


__all__ = ["STOP_SIGNALS", "install_stop_signals", "stop_on_signals"]

"""Progress bars (tqdm) on stderr for the commands that run for more than a moment.

A bar is drawn only when stderr is a terminal and the CLI is not ``-q``: in a pipe, a file or a CI
log there is no bar at all (tqdm is given ``disable=True``, which writes nothing). Bars are updated
from the main thread between pieces of work, or, while the main thread is inside a control loop
(``bench``, ``demo``, ``identify``), by :class:`Ticker`: a helper thread at a few hertz, demoted to
SCHED_OTHER off the loop's CPUs, started only when a bar is shown. Nothing is ever updated from the
loop's cycle. Log records written while a bar is up go above it (:class:`rmtc_hil.logs.StderrHandler`).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import Any, TextIO

from tqdm import tqdm

from rmtc_hil.logs import Verbosity, current_verbosity

#: seconds between redraws
MIN_INTERVAL_S = 0.2

#: a bar of a quantity in seconds: ``bench: 42%|████      | 4.2/10 s [00:04<00:05]``
SECONDS_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]"


def enabled(stream: TextIO | None = None) -> bool:
    """A bar would be drawn on ``stream`` (default: the current stderr)."""
    if current_verbosity() < Verbosity.NORMAL:
        return False
    s = sys.stderr if stream is None else stream
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError, OSError):  # closed or replaced by something without isatty
        return False


def bar(desc: str, total: float | None = None, *, unit: str = "it", bar_format: str | None = None,
        stream: TextIO | None = None, show: bool = True) -> tqdm[Any]:
    """A tqdm bar on stderr; a silent one (``disable=True``) when :func:`enabled` is false or not ``show``.

    Use it as a context manager (closed, and erased from the terminal, on every exit path)."""
    s = sys.stderr if stream is None else stream
    tqdm.monitor_interval = 0  # no tqdm monitor thread (it would inherit the loop thread's SCHED_FIFO)
    return tqdm(total=total, desc=desc, unit=unit, file=s, disable=not (show and enabled(s)), leave=False,
                dynamic_ncols=True, mininterval=MIN_INTERVAL_S, bar_format=bar_format)


def set_to(b: tqdm[Any], value: float) -> None:
    """Move ``b`` to ``value`` (monotone; redrawn at most every :data:`MIN_INTERVAL_S`)."""
    if b.disable:
        return
    delta = value - b.n
    if delta > 0:
        b.update(delta)


class Ticker:
    """Calls ``tick()`` every ``period_s`` on a helper thread while the main thread is busy in a loop.

    The thread is started only when ``active`` (a bar is shown); it demotes itself to SCHED_OTHER
    off ``avoid_cpus`` (the loop's CPUs) first thing, and calls ``tick()`` once more at exit."""

    def __init__(self, tick: Callable[[], None], *, active: bool, period_s: float = 0.5,
                 avoid_cpus: tuple[int, ...] | None = None) -> None:
        self.tick = tick
        self.active = active
        self.period_s = period_s
        self.avoid_cpus = avoid_cpus
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        from rmtc_hil.edge.rt import demote_current_thread

        demote_current_thread(self.avoid_cpus)
        while not self._stop.wait(self.period_s):
            self._safe_tick()

    def _safe_tick(self) -> None:
        try:
            self.tick()
        except Exception:  # a progress bar never stops a run
            self.active = False
            self._stop.set()

    def __enter__(self) -> Ticker:
        if self.active:
            self._thread = threading.Thread(target=self._run, name="rmtc-hil-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if exc_type is None and self.active:
                self._safe_tick()


@contextmanager
def timed(desc: str, seconds: float, *, avoid_cpus: tuple[int, ...] | None = None) -> Iterator[None]:
    """A bar of the seconds elapsed of a ``seconds``-long run that blocks the main thread."""
    with bar(desc, total=seconds, unit="s", bar_format=SECONDS_FORMAT) as b:
        t0 = time.monotonic()
        with Ticker(lambda: set_to(b, min(seconds, time.monotonic() - t0)), active=not b.disable,
                    avoid_cpus=avoid_cpus):
            yield


__all__ = ["SECONDS_FORMAT", "Ticker", "bar", "enabled", "set_to", "timed"]

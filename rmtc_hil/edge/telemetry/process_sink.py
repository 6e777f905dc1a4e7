"""A Rerun sink whose Rerun side runs in a child process: the loop's only cost is a copy into shared memory.

Why a process: the in-process :class:`~rmtc_hil.edge.telemetry.rerun_sink.RerunSink` drains from a
background thread, and every batch it converts and sends holds the GIL for up to a switch interval,
which shows up as lateness of the 1 kHz loop (p99 ≈ 3× the null sink's, measured with
``tools/bench_telemetry_daemon.py``). Here the loop thread writes each cycle's row into a ring in
shared memory (single producer, single consumer: the producer publishes ``head`` after the row, the
consumer ``tail`` after reading it), and a child process — its own interpreter, its own GIL — reads
the ring and feeds a ``RerunSink`` with ``log_batch``. Events and metadata are rare and go through a
bounded queue (``put_nowait``; full = counted, never blocks).

Exit paths: :meth:`close` (idempotent; from ``finally``, atexit, after signals) marks the ring closed
and waits for the child to drain it and finish the .rrd. The child ignores SIGINT/SIGTERM (a terminal's
Ctrl-C reaches the whole process group: the parent decides when recording ends) and, if the parent
dies without closing (SIGKILL), notices within 50 ms, drains what was written and closes the file, so
the recording is valid up to the parent's last cycle.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import multiprocessing
import os
import queue
import signal
import time
from collections.abc import Mapping
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmtc_hil.edge.telemetry.channels import Channels, EventLevel
from rmtc_hil.edge.telemetry.sink import RecordingTarget
from rmtc_hil.errors import TelemetryError

_HEAD, _TAIL, _CLOSED, _READY = range(4)
_CTL = 4  # int64 control words before the ring
_POLL_S = 0.1  #: the child's batch period: rows per chunk (≈ 100 at 1 kHz) and the live view's latency


def _views(buf: Any, capacity: int, n: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    ctl = np.ndarray((_CTL,), dtype=np.int64, buffer=buf)
    kt = np.ndarray((capacity, 2), dtype=np.int64, buffer=buf, offset=_CTL * 8)
    vals = np.ndarray((capacity, n), dtype=np.float64, buffer=buf, offset=_CTL * 8 + capacity * 16)
    return ctl, kt, vals


SEGMENT_PREFIX = "rmtc-hil-"
_segments = itertools.count()


def _segment_name() -> str:
    """A shared-memory name unique in this process and naming it: ``rmtc-hil-<pid>-<n>``."""
    return f"{SEGMENT_PREFIX}{os.getpid()}-{next(_segments)}"


class ProcessRerunSink:
    """The :class:`~rmtc_hil.edge.telemetry.sink.TelemetrySink` interface, Rerun in a child process."""

    def __init__(
        self,
        channels: Channels,
        target: RecordingTarget,
        *,
        capacity: int = 1 << 14,
        event_capacity: int = 1024,
        start_timeout_s: float = 120.0,
    ) -> None:
        if capacity < 16:
            raise TelemetryError(f"capacity: expected >= 16 cycles, got {capacity}")
        if target.connect_addr is not None:
            from rmtc_hil.edge.telemetry.rerun_sink import viewer_url

            viewer_url(target.connect_addr)  # refuse a non-loopback address here, with the caller's traceback
        self.channels = channels
        self._n = len(channels)
        self._cap = capacity
        size = 8 * (_CTL + capacity * (2 + self._n))
        # named after this process (/dev/shm/rmtc-hil-<pid>-<n>): a leak is attributable, and a test can
        # look for its own child's segments only
        self._shm = shared_memory.SharedMemory(name=_segment_name(), create=True, size=size)
        self._ctl, self._kt, self._vals = _views(self._shm.buf, capacity, self._n)
        self._ctl[:] = 0
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that has threads
        self._events: Any = ctx.Queue(maxsize=event_capacity)
        self._proc = ctx.Process(
            target=_child_main,
            args=(self._shm.name, capacity, channels.paths, target, self._events, os.getpid()),
            name="rmtc-telemetry", daemon=True,
        )
        self._proc.start()
        self._head = 0
        self._dropped = 0
        self.events_dropped = 0
        self._closed = False
        deadline = time.monotonic() + start_timeout_s
        while self._ctl[_READY] == 0:
            if not self._proc.is_alive():
                self._release()
                raise TelemetryError(f"the telemetry process exited at start (code {self._proc.exitcode})")
            if time.monotonic() > deadline:
                self.close()
                raise TelemetryError(f"the telemetry process did not start within {start_timeout_s:g} s")
            time.sleep(0.01)
        atexit.register(self.close)

    # ------------------------------------------------------------------ loop side (never blocks)

    @property
    def dropped(self) -> int:
        """Cycles dropped because the shared-memory ring was full (the child fell behind, or died);
        events dropped are counted apart, in ``events_dropped``."""
        return self._dropped

    def log_cycle(self, k: int, t_ns: int, values: NDArray[np.float64]) -> None:
        """Copy cycle ``k`` (monotonic ``t_ns``, ``values`` laid out as ``channels.paths``) into the
        preallocated shared-memory ring and publish it. Never blocks, takes no lock, allocates only small
        temporaries; a full ring drops the cycle, counted in :attr:`dropped` (if the child has died, every
        cycle from then on). ``values`` is not checked beyond numpy's assignment. One producer thread only;
        not after :meth:`close`."""
        head = self._head
        if head - int(self._ctl[_TAIL]) >= self._cap:
            self._dropped += 1
            return
        i = head % self._cap
        kt = self._kt[i]
        kt[0] = k
        kt[1] = t_ns
        self._vals[i] = values
        self._head = head + 1
        self._ctl[_HEAD] = head + 1  # publish after the row is written

    def log_event(self, k: int, t_ns: int, path: str, text: str, level: EventLevel) -> None:
        """Queue an event for the child (``put_nowait``). Never waits for room: a full queue drops the
        event, counted in ``events_dropped``. Not after :meth:`close` (the queue is closed: ValueError)."""
        try:
            self._events.put_nowait(("event", (k, t_ns, path, text, level.value)))
        except queue.Full:
            self.events_dropped += 1

    def set_metadata(self, meta: Mapping[str, object]) -> None:
        """Send run metadata to the child (a shallow copy of ``meta``; its values must pickle). Waits up to
        5 s for room in the event queue, then raises :class:`queue.Full`: call it before the loop, not from it."""
        self._events.put(("meta", dict(meta)), timeout=5.0)

    def flush(self, timeout_s: float = 10.0) -> None:
        """Wait until the child has taken everything written so far."""
        deadline = time.monotonic() + timeout_s
        while int(self._ctl[_TAIL]) < self._head and self._proc.is_alive() and time.monotonic() < deadline:
            time.sleep(0.005)

    def close(self) -> None:
        """Mark the ring closed, let the child drain it and finish the recording. Idempotent."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            atexit.unregister(self.close)
        self._ctl[_CLOSED] = 1
        self._proc.join(timeout=60.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=5.0)
        self._release()

    def _release(self) -> None:
        with contextlib.suppress(Exception):
            self._events.close()
        with contextlib.suppress(Exception):
            del self._ctl, self._kt, self._vals
            self._shm.close()
            self._shm.unlink()


def _child_main(shm_name: str, capacity: int, paths: tuple[str, ...], target: RecordingTarget, events: Any,
                parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # A child started after the loop went real time inherits SCHED_FIFO and the loop's CPU: it would
    # then compete with the loop it records (measured: 146 overruns in 20 s of `demo --rrd` vs 0).
    _leave_the_loops_cpu()
    from rmtc_hil.edge.telemetry.rerun_sink import RerunSink

    shm = shared_memory.SharedMemory(name=shm_name)
    ctl, kt, vals = _views(shm.buf, capacity, len(paths))
    sink = RerunSink(Channels(paths), target)
    ctl[_READY] = 1
    try:
        while True:
            closing = bool(ctl[_CLOSED]) or os.getppid() != parent_pid
            _drain_events(sink, events)
            head, tail = int(ctl[_HEAD]), int(ctl[_TAIL])
            if head > tail:
                idx = np.arange(tail, head) % capacity
                sink.log_batch(kt[idx, 0].copy(), kt[idx, 1].copy(), vals[idx].copy())
                ctl[_TAIL] = head
            elif closing:
                break
            if not closing:  # one batch per period: chunks of ~100 rows at 1 kHz, latency ≤ _POLL_S + send
                time.sleep(_POLL_S)
        _drain_events(sink, events)
    finally:
        sink.close()
        orphaned = os.getppid() != parent_pid
        del ctl, kt, vals
        shm.close()
        if orphaned:  # the parent died without closing us: nobody else will free the ring
            with contextlib.suppress(Exception):
                shm.unlink()


def _leave_the_loops_cpu() -> None:
    """SCHED_OTHER, and off the CPUs this process was pinned to if that is not all of them."""
    from rmtc_hil.edge.rt import demote_current_thread

    try:
        pinned = os.sched_getaffinity(0)
    except (OSError, AttributeError):
        pinned = set()
    every = set(range(os.cpu_count() or 1))
    demote_current_thread(tuple(sorted(pinned)) if pinned and pinned != every else None)


def _drain_events(sink: Any, events: Any) -> None:
    while True:
        try:
            kind, payload = events.get_nowait()
        except (queue.Empty, OSError, ValueError):
            return
        if kind == "meta":
            sink.set_metadata(payload)
        else:
            k, t_ns, path, text, level = payload
            sink.log_event(k, t_ns, path, text, EventLevel(level))

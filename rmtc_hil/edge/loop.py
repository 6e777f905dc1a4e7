"""The fixed-rate loop: absolute deadlines on a monotonic clock, overrun policy, timing statistics.

Deadlines are ABSOLUTE: cycle k is due at ``t0 + k·period`` (integer nanoseconds), never "now +
period", so lateness never accumulates into drift.

Overrun policy (skip, never burst): when a cycle wakes ``late ≥ period`` after its deadline, the
``late // period`` deadlines it slept through are SKIPPED: each counts as one overrun, and the
cycle index ``k`` jumps by that number before the cycle runs, so ``k·period`` stays the real
elapsed time (the controller and the reference see real time; nothing is replayed in a burst of
catch-up cycles). The cycle then runs once, late, and the next deadline is the next grid point
in the future. An overrun counted this way is a deadline the loop slept through: a stall of L
periods gives ⌊L⌋ of them. :func:`measure_floor` runs this very loop with an empty body, the
machine's floor that ``bench --floor`` reports beside the daemon's figures.

The loop body is ``cycle(k, now_ns)``: ``k`` the cycle index on the grid, ``now_ns`` the
wake-up time (``t0 + k·period + lateness``). The loop records lateness and the body's duration
(compute time: read → compute → write) in :class:`LoopStats`; the body may record the
encoder-frame-to-torque-frame latency with :meth:`LoopStats.record_latency`. Nothing here
allocates beyond ints, prints, logs or blocks per cycle; overrun events go into a bounded deque
(:attr:`FixedRateLoop.events`) that another thread drains. Percentiles are computed from a copy
of the rings, outside the loop (:meth:`LoopStats.summary`).

Typical use (the daemon)::

    loop = FixedRateLoop(daemon.cycle, period_ns=1_000_000, clock=MonotonicClock(Pacing.SPIN))
    restore = stop_on_signals(daemon.begin_controlled_stop)   # its cycle calls loop.stop() when done
    try:
        result = loop.run()
    finally:
        restore(); daemon.disable_all()
"""

from __future__ import annotations

import array
import ctypes
import ctypes.util
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from rmtc_hil.config.daemon import LoopConfig, Pacing
from rmtc_hil.core.stats import speed_windows, summarize_ns

NS_PER_S = 1_000_000_000


class Clock(Protocol):
    """Monotonic time in integer nanoseconds and a way to wait for an absolute deadline."""

    def now_ns(self) -> int:
        """The current monotonic time [ns]."""
        ...

    def sleep_until(self, deadline_ns: int) -> int:
        """Return at or after ``deadline_ns`` (immediately if it has passed); returns ``now_ns()``."""
        ...


# --------------------------------------------------------------------------- clocks


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_EINTR = 4


class MonotonicClock:
    """``time.monotonic_ns`` with one of three pacing modes (:class:`~rmtc_hil.config.daemon.Pacing`).

    ABSNS needs ``clock_nanosleep`` from libc (Linux); without it, it falls back to SPIN and says so
    in :attr:`fallback`. CLOCK_MONOTONIC is the clock ``time.monotonic_ns`` reads on Linux."""

    def __init__(self, pacing: Pacing = Pacing.SPIN, spin_margin_ns: int = 200_000,
                 spin_sleep_ns: int | None = None) -> None:
        self.pacing = pacing
        self.spin_margin_ns = int(spin_margin_ns)
        #: SPIN: each wait sleeps at most this long, then busy-waits (None: sleeps up to the margin)
        self.spin_sleep_ns = int(spin_sleep_ns) if spin_sleep_ns is not None else None
        self.fallback: str | None = None
        self._now = time.monotonic_ns
        self._sleep = time.sleep
        self._ts = _Timespec()
        self._nanosleep: Any = None
        if pacing is Pacing.ABSNS:
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
                self._nanosleep = libc.clock_nanosleep
                self._ts_ref = ctypes.byref(self._ts)
            except (OSError, AttributeError) as exc:
                self.fallback = f"clock_nanosleep unavailable ({exc}); pacing falls back to spin"
                self.pacing = Pacing.SPIN

    def now_ns(self) -> int:
        """``time.monotonic_ns()``."""
        return self._now()

    def sleep_until(self, deadline_ns: int) -> int:
        """Block until ``deadline_ns`` as the pacing says (SPIN: sleep to ``spin_margin_ns`` before it, or
        for ``spin_sleep_ns`` if that is shorter, then busy-wait; SLEEP: ``time.sleep``, may wake late;
        ABSNS: absolute ``clock_nanosleep``, EINTR retried); returns the wake-up time [ns]."""
        now = self._now
        pacing = self.pacing
        if pacing is Pacing.SPIN:
            rem = deadline_ns - self.spin_margin_ns - now()
            cap = self.spin_sleep_ns
            if cap is not None and rem > cap:
                rem = cap
            if rem > 0:
                self._sleep(rem * 1e-9)
            t = now()
            while t < deadline_ns:
                t = now()
            return t
        if pacing is Pacing.SLEEP:
            rem = deadline_ns - now()
            if rem > 0:
                self._sleep(rem * 1e-9)
            return now()
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, NS_PER_S)
        while self._nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ref, None) == _EINTR:
            pass  # a signal: the deadline is absolute, simply wait again
        return now()


class SimClock:
    """A simulated clock: ``sleep_until`` returns at once, having advanced time to the deadline.

    Tests inject lateness: :meth:`stall_at` makes the n-th ``sleep_until`` call (0-based) wake
    ``extra_ns`` late, :meth:`advance` moves time on (e.g. the cycle body's compute time), and
    ``jitter`` (a callable returning ns) adds a wake-up delay to every sleep."""

    def __init__(self, start_ns: int = 0, jitter: Callable[[], int] | None = None) -> None:
        self.t_ns = int(start_ns)
        self.sleeps = 0
        self._stalls: dict[int, int] = {}
        self._jitter = jitter

    def now_ns(self) -> int:
        """The simulated time [ns]."""
        return self.t_ns

    def advance(self, dt_ns: int) -> None:
        """Move simulated time on by ``dt_ns`` nanoseconds."""
        self.t_ns += int(dt_ns)

    def stall_at(self, sleep_index: int, extra_ns: int) -> None:
        """Make the ``sleep_index``-th (0-based) :meth:`sleep_until` wake ``extra_ns`` late; stalls add up."""
        self._stalls[sleep_index] = self._stalls.get(sleep_index, 0) + int(extra_ns)

    def sleep_until(self, deadline_ns: int) -> int:
        """Jump to ``deadline_ns`` (if ahead) plus any stall and jitter; returns the new time. Never blocks."""
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns
        if self._stalls:
            self.t_ns += self._stalls.pop(self.sleeps, 0)
        if self._jitter is not None:
            self.t_ns += self._jitter()
        self.sleeps += 1
        return self.t_ns


class SimStamp:
    """Frame timestamps on the loop's SimClock: the cycle's simulated time plus the real time spent in
    the cycle so far (so a bounded wait for a missing frame still ends), never decreasing."""

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.sim = clock.t_ns
        self.real0 = time.monotonic_ns()
        self.last = clock.t_ns

    def __call__(self) -> int:
        t = self.clock.t_ns
        if t != self.sim:
            self.sim = t
            self.real0 = time.monotonic_ns()
        else:
            t += time.monotonic_ns() - self.real0
        if t < self.last:
            t = self.last
        self.last = t
        return t


# --------------------------------------------------------------------------- pacer


class Pacer:
    """Absolute-deadline pacing with the skip policy (module docstring), without a loop body.

    ``wait()`` sleeps until the next due cycle and returns its index; after it, :attr:`now_ns`,
    :attr:`late_ns` (wake-up minus that cycle's original deadline, before skipping) and
    :attr:`skipped` (deadlines skipped at this wake-up) describe the wake-up."""

    def __init__(self, period_ns: int, clock: Clock, start_ns: int | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = int(period_ns)
        self.clock = clock
        #: t0: the deadline of cycle 0 (default: one period from now, time to settle in)
        self.t0_ns = int(start_ns) if start_ns is not None else clock.now_ns() + self.period_ns
        self.k = 0  #: the index the next wait() will return (before any skip)
        self.now_ns = self.t0_ns
        self.late_ns = 0
        self.skipped = 0
        self.overruns = 0  #: total skipped deadlines

    def deadline_ns(self, k: int) -> int:
        """The absolute deadline of cycle ``k``: ``t0_ns + k·period_ns`` [ns]."""
        return self.t0_ns + k * self.period_ns

    def wait(self) -> int:
        """Sleep until the next cycle's deadline and return the index of the cycle due now, skipping (and
        counting in :attr:`overruns`) every deadline slept through. Blocks as the clock's ``sleep_until`` does."""
        k = self.k
        deadline = self.t0_ns + k * self.period_ns
        now = self.clock.sleep_until(deadline)
        late = now - deadline
        skipped = 0
        if late >= self.period_ns:
            skipped = late // self.period_ns
            k += skipped
            self.overruns += skipped
        self.now_ns = now
        self.late_ns = late
        self.skipped = skipped
        self.k = k + 1
        return k


# --------------------------------------------------------------------------- statistics


class StatsSnapshot(NamedTuple):
    """Counters and last values: cheap enough to build every ~50 cycles for a status reply."""

    cycles: int
    overruns: int
    overrun_episodes: int
    last_late_s: float
    last_compute_s: float
    max_late_s: float
    max_compute_s: float


class LoopStats:
    """Preallocated ring buffers (``capacity`` most recent cycles) of lateness, compute and latency.

    Written by the loop thread only; :meth:`summary` copies the rings (a torn read of an entry
    being written costs nothing for percentiles) and may run in any thread."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        # array.array, not numpy: the loop writes one element per ring per cycle, and an element store
        # into an ndarray costs several times a store into an array (summary reads them through numpy)
        zeros = bytes(8 * self.capacity)
        self.late_ns = array.array("q", zeros)
        self.compute_ns = array.array("q", zeros)
        self.latency_ns = array.array("q", zeros)
        #: time the cycle spent servicing an in-process peer (the emulator of demo/bench/tests): not the
        #: daemon's own work, so ``summary`` reports it apart and ``daemon_compute`` = compute − peer
        self.peer_ns = array.array("q", zeros)
        self.current_peer_ns = 0  #: this cycle's peer time so far (written to ``peer_ns`` by :meth:`record`)
        self.last_latency_ns: int | None = None  #: the latest latency recorded (None before the first)
        self.cycles = 0  #: cycles run (entries written to the lateness/compute rings)
        self.latencies = 0  #: latency entries written
        self.overruns = 0  #: skipped deadlines
        self.overrun_episodes = 0  #: wake-ups that skipped at least one deadline
        self.max_late_ns = 0
        self.max_compute_ns = 0
        self.last_late_ns = 0
        self.last_compute_ns = 0
        #: this cycle's wake-up lateness and the run's overruns so far, set by the loop before it calls
        #: the cycle body (``last_*`` are the previous cycle's: this one is not over)
        self.current_late_ns = 0
        self.current_overruns = 0

    def begin_cycle(self, late_ns: int, overruns: int) -> None:
        """Called by the loop right before the cycle body; clears this cycle's peer time."""
        self.current_late_ns = late_ns
        self.current_overruns = overruns
        self.current_peer_ns = 0

    def record_peer(self, peer_ns: int) -> None:
        """Time this cycle's body spent in an in-process peer (called by the cycle body)."""
        self.current_peer_ns += peer_ns

    def record(self, late_ns: int, compute_ns: int, skipped: int) -> None:
        """Record one finished cycle: wake-up lateness and body duration [ns], deadlines skipped before it.
        Called by the loop after the body; loop thread only."""
        i = self.cycles % self.capacity
        self.late_ns[i] = late_ns
        self.compute_ns[i] = compute_ns
        self.peer_ns[i] = self.current_peer_ns
        self.current_peer_ns = 0
        self.cycles += 1
        self.last_late_ns = late_ns
        self.last_compute_ns = compute_ns
        if late_ns > self.max_late_ns:
            self.max_late_ns = late_ns
        if compute_ns > self.max_compute_ns:
            self.max_compute_ns = compute_ns
        if skipped:
            self.overruns += skipped
            self.overrun_episodes += 1

    def record_latency(self, latency_ns: int) -> None:
        """Encoder frame received → torque frame sent, for this cycle (called by the cycle body)."""
        self.latency_ns[self.latencies % self.capacity] = latency_ns
        self.latencies += 1
        self.last_latency_ns = latency_ns

    def snapshot(self) -> StatsSnapshot:
        """The counters and last/max lateness and compute time [s], without touching the rings."""
        return StatsSnapshot(
            self.cycles, self.overruns, self.overrun_episodes, self.last_late_ns * 1e-9,
            self.last_compute_ns * 1e-9, self.max_late_ns * 1e-9, self.max_compute_ns * 1e-9,
        )

    def _recent(self, ring: array.array[int], n: int) -> np.ndarray:
        return np.frombuffer(ring, dtype=np.int64, count=min(n, self.capacity)).copy()

    def _in_order(self, ring: array.array[int]) -> np.ndarray:
        """The last ``capacity`` cycles of a per-cycle ring, oldest first."""
        a = self._recent(ring, self.cycles)
        return np.roll(a, -(self.cycles % self.capacity)) if self.cycles > self.capacity else a

    def speed_windows(self, window_cycles: int) -> dict[str, float | int | None] | None:
        """:func:`rmtc_hil.core.stats.speed_windows` over windows of ``window_cycles``, in cycle order:
        the work is the daemon's own compute time (the cycle minus the in-process peer's), the
        reference workload the peer's time. None when no peer ran in the cycles (nothing to tell
        the host's speed by). Not for the loop thread."""
        peer = self._in_order(self.peer_ns)
        if not peer.any():
            return None
        return speed_windows(self._in_order(self.compute_ns) - peer, peer, window_cycles)

    def summary(self) -> dict[str, float | int | None]:
        """Counters plus lateness/compute/latency p50/p99/p99.9/max [s] over the rings (not for the loop thread).

        Keys: ``cycles, overruns, overrun_episodes, lateness_*_s, compute_*_s, latency_*_s``; the
        percentiles cover the last ``capacity`` cycles, ``lateness_max_s``/``compute_max_s`` the whole run."""
        cycles, latencies = self.cycles, self.latencies
        out: dict[str, float | int | None] = {
            "cycles": cycles, "overruns": self.overruns, "overrun_episodes": self.overrun_episodes,
        }
        out.update(summarize_ns(self._recent(self.late_ns, cycles), "lateness"))
        out.update(summarize_ns(self._recent(self.compute_ns, cycles), "compute"))
        peer = self._recent(self.peer_ns, cycles)
        if peer.any():  # an in-process peer ran inside the cycle: the daemon's own share, and the peer's
            out.update(summarize_ns(self._recent(self.compute_ns, cycles) - peer, "daemon_compute"))
            out.update(summarize_ns(peer, "peer"))
        out.update(summarize_ns(self._recent(self.latency_ns, latencies), "latency"))
        if cycles:
            out["lateness_max_s"] = self.max_late_ns * 1e-9
            out["compute_max_s"] = self.max_compute_ns * 1e-9
        return out


# --------------------------------------------------------------------------- the loop


class LoopEvent(NamedTuple):
    """One event of the loop kept in :attr:`FixedRateLoop.events` (for now only overruns) at cycle ``k``."""

    k: int
    kind: str  #: "overrun"
    value: int  #: overrun: deadlines skipped


@dataclass(frozen=True)
class LoopResult:
    """What :meth:`FixedRateLoop.run` returns: cycles run, deadlines skipped, the last index, why it stopped."""

    cycles: int
    overruns: int
    last_k: int
    stop_reason: str
    stats: StatsSnapshot


class FixedRateLoop:
    """Calls ``cycle(k, now_ns)`` on the absolute grid ``t0 + k·period`` until stopped.

    Stops after the current cycle when :meth:`stop` was called (signal handler, ctl, the body
    itself), or after ``max_cycles`` cycles. An exception from the body propagates out of
    :meth:`run` (the caller's ``finally`` disables the drives); the cycle is not recorded."""

    def __init__(
        self,
        cycle: Callable[[int, int], None],
        period_ns: int,
        clock: Clock,
        *,
        stats: LoopStats | None = None,
        event_capacity: int = 1024,
    ) -> None:
        self.cycle = cycle
        self.period_ns = int(period_ns)
        self.clock = clock
        self.stats = stats if stats is not None else LoopStats()
        self.events: deque[LoopEvent] = deque(maxlen=event_capacity)
        self.pacer: Pacer | None = None
        self._stop = False
        self.stop_reason = ""

    @classmethod
    def from_config(
        cls, cycle: Callable[[int, int], None], cfg: LoopConfig, clock: Clock | None = None,
        stats: LoopStats | None = None,
    ) -> FixedRateLoop:
        """Build with the config's period, pacing and ring size (``clock`` overrides, e.g. a SimClock;
        ``stats`` shares the rings with the cycle body, which records latency and peer time in them)."""
        period_ns = round(cfg.period_s * NS_PER_S)
        if clock is None:
            clock = MonotonicClock(cfg.pacing, round(cfg.spin_margin_s * NS_PER_S),
                                   round(cfg.spin_sleep_s * NS_PER_S) if cfg.spin_sleep_s is not None else None)
        return cls(cycle, period_ns, clock, stats=stats if stats is not None else LoopStats(cfg.stats_capacity))

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to return after the current cycle (safe from signal handlers and other threads)."""
        if not self._stop:
            self.stop_reason = reason
        self._stop = True

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` has been called (the loop returns after the current cycle)."""
        return self._stop

    def run(self, max_cycles: int | None = None, start_ns: int | None = None) -> LoopResult:
        """Run until :meth:`stop` or ``max_cycles``; cycle 0 is due at ``start_ns`` (default now + period)."""
        pacer = Pacer(self.period_ns, self.clock, start_ns)
        self.pacer = pacer
        stats = self.stats
        events = self.events
        cycle = self.cycle
        now_ns = self.clock.now_ns
        limit = max_cycles if max_cycles is not None else -1
        n = 0
        k = -1
        while not self._stop and n != limit:
            k = pacer.wait()
            t_wake = pacer.now_ns
            skipped = pacer.skipped
            if skipped:
                events.append(LoopEvent(k, "overrun", skipped))
            stats.begin_cycle(pacer.late_ns, pacer.overruns)
            cycle(k, t_wake)
            stats.record(pacer.late_ns, now_ns() - t_wake, skipped)
            n += 1
        if not self._stop:
            self.stop_reason = f"{n} cycles done"
        return LoopResult(n, pacer.overruns, k, self.stop_reason, stats.snapshot())


# --------------------------------------------------------------------------- the machine's floor


def measure_floor(seconds: float, cfg: LoopConfig, clock: Clock | None = None) -> dict[str, float | int | None]:
    """The timing floor of this machine: :class:`FixedRateLoop` with ``cfg``'s period and pacing and
    a body that does nothing, for ``seconds`` (in the calling thread, with its scheduling policy).
    Returns :meth:`LoopStats.summary` plus ``seconds`` and ``cpu_fraction`` (process CPU / wall)."""
    if not (isinstance(seconds, int | float) and 0.0 < seconds <= 3600.0):
        raise ValueError(f"seconds: must be in (0, 3600], got {seconds!r}")

    def idle(_k: int, _now_ns: int) -> None:
        return None

    loop = FixedRateLoop.from_config(idle, cfg, clock)
    cycles = max(1, round(seconds / cfg.period_s))
    loop.stats = LoopStats(max(cfg.stats_capacity, cycles))
    wall0, cpu0 = time.perf_counter(), time.process_time()
    loop.run(max_cycles=cycles)
    wall = time.perf_counter() - wall0
    out = loop.stats.summary()
    out["seconds"] = round(wall, 3)
    try:
        out["sched_fifo"] = int(os.sched_getscheduler(0) == os.SCHED_FIFO)
    except (OSError, AttributeError):
        out["sched_fifo"] = None
    out["cpu_fraction"] = round((time.process_time() - cpu0) / wall, 3) if wall > 0 else None
    return out


# --------------------------------------------------------------------------- signals


def describe_clock(clock: Clock) -> str:
    """One line for logs: which clock and pacing."""
    if isinstance(clock, MonotonicClock):
        extra = ""
        if clock.pacing is Pacing.SPIN:
            extra = f", margin {clock.spin_margin_ns / 1000:.0f} µs"
            if clock.spin_sleep_ns is not None:
                extra += f", sleeps at most {clock.spin_sleep_ns / 1000:.0f} µs"
        fb = f" ({clock.fallback})" if clock.fallback else ""
        return f"monotonic, pacing {clock.pacing.value}{extra}{fb}"
    return type(clock).__name__


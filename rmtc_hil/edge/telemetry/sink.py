"""The telemetry sink protocol, the bounded cycle ring, and the sinks that need no Rerun.

The producer (the 1 kHz loop) calls :meth:`TelemetrySink.log_cycle` once per cycle with a
float64 vector laid out as ``sink.channels.paths``. Sinks never block the producer: a full
buffer drops the sample and counts it in ``dropped``.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from rmtc_hil.edge.telemetry.channels import Channels, EventLevel
from rmtc_hil.errors import TelemetryError

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

DEFAULT_CAPACITY = 4096
DEFAULT_EVENT_CAPACITY = 1024


@dataclass(frozen=True)
class RecordingTarget:
    """Where a Rerun sink sends its recording: an .rrd file, a viewer it spawns, a running viewer's
    address (any of them; at least one for a sink), and the application id the recording is filed under."""

    rrd_path: str | os.PathLike[str] | None = None
    spawn_viewer: bool = False
    connect_addr: str | None = None
    app_id: str = "rmtc-hil"


@runtime_checkable
class TelemetrySink(Protocol):
    """What the producer logs to. Implementations: NullSink, MemorySink, RerunSink."""

    channels: Channels

    @property
    def dropped(self) -> int:
        """Samples dropped because the buffer was full (a plain ``dropped: int`` attribute satisfies it)."""
        ...

    def log_cycle(self, k: int, t_ns: int, values: F64) -> None:
        """Record cycle ``k`` at monotonic time ``t_ns``; ``values`` laid out as ``channels.paths``.

        Never blocks; copies ``values`` (the caller may reuse its array)."""
        ...

    def log_event(self, k: int, t_ns: int, path: str, text: str, level: EventLevel) -> None:
        """A discrete event (drive state, fault, bus error) at cycle ``k``."""
        ...

    def set_metadata(self, meta: Mapping[str, object]) -> None:
        """Run metadata (config used, versions, controller mode, start time)."""
        ...

    def flush(self) -> None:
        """Hand on everything logged so far. May block for seconds (the Rerun sinks wait for their writer):
        never from the loop."""
        ...

    def close(self) -> None:
        """Idempotent; flushes everything."""
        ...


class Event(NamedTuple):
    """One logged event, as a sink queues or keeps it: the arguments of :meth:`TelemetrySink.log_event`."""

    k: int
    t_ns: int
    path: str
    text: str
    level: EventLevel


class CycleBatch(NamedTuple):
    """Cycles taken out of a :class:`CycleRing` (owned copies)."""

    k: I64
    t_ns: I64
    values: F64  # shape (n_cycles, n_channels)


class CycleRing:
    """A preallocated single-producer / single-consumer ring of cycles.

    The producer only advances ``_head`` and the consumer only advances ``_tail``; each is a
    Python int rebound atomically under the GIL, and a slot is written before ``_head`` publishes
    it, so no lock is needed. :meth:`push` does not allocate (beyond small ints) and never blocks.
    """

    def __init__(self, n_channels: int, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise TelemetryError(f"telemetry capacity {capacity}: expected >= 1")
        self.n_channels = n_channels
        self.capacity = capacity
        self._k = np.zeros(capacity, dtype=np.int64)
        self._t = np.zeros(capacity, dtype=np.int64)
        self._v = np.zeros((capacity, n_channels), dtype=np.float64)
        self._head = 0  # total pushed (producer-owned)
        self._tail = 0  # total popped (consumer-owned)
        self.dropped = 0  # producer-owned

    def __len__(self) -> int:
        return self._head - self._tail

    def push(self, k: int, t_ns: int, values: F64) -> bool:
        """Producer side: copy one cycle into the next free slot and publish it; False (and ``dropped``
        counted) when the ring is full. Never blocks, allocates nothing beyond small ints; the shape of
        ``values`` is not checked here. One producer thread only."""
        head = self._head
        if head - self._tail >= self.capacity:
            self.dropped += 1
            return False
        slot = head % self.capacity
        self._v[slot] = values
        self._k[slot] = k
        self._t[slot] = t_ns
        self._head = head + 1  # publish
        return True

    def pop_all(self, max_rows: int | None = None) -> CycleBatch | None:
        """Consumer side: the oldest queued cycles (at most ``max_rows``; all when None) as owned copies,
        their slots released; None when there is nothing. Allocates the batch. One consumer thread only."""
        tail = self._tail
        head = self._head
        n = head - tail
        if max_rows is not None:
            n = min(n, max_rows)
        if n <= 0:
            return None
        cap = self.capacity
        idx = (tail + np.arange(n)) % cap
        batch = CycleBatch(self._k[idx], self._t[idx], self._v[idx])  # fancy indexing copies
        self._tail = tail + n  # release the slots
        return batch


def _check_values(channels: Channels, values: F64) -> None:
    if values.shape != (len(channels.paths),):
        raise TelemetryError(
            f"log_cycle values: expected shape ({len(channels.paths)},), got {values.shape}"
        )


class NullSink:
    """Discards everything (counts cycles and events, so a loop can be benchmarked with it)."""

    def __init__(self, channels: Channels) -> None:
        self.channels = channels
        self.dropped = 0
        self.cycles = 0
        self.events = 0
        self.closed = False

    def log_cycle(self, k: int, t_ns: int, values: F64) -> None:
        """Count the cycle in ``cycles`` and discard it. Never blocks; checks nothing."""
        self.cycles += 1

    def log_event(self, k: int, t_ns: int, path: str, text: str, level: EventLevel) -> None:
        """Count the event in ``events`` and discard it. Never blocks."""
        self.events += 1

    def set_metadata(self, meta: Mapping[str, object]) -> None:
        """Discard the metadata."""
        pass

    def flush(self) -> None:
        """Nothing to flush."""
        pass

    def close(self) -> None:
        """Set ``closed``; later calls are still counted, nothing is refused."""
        self.closed = True


class MemorySink:
    """Keeps every cycle in numpy arrays (grows by doubling), every event in a list. For tests.

    With ``max_cycles`` set it behaves like a full ring instead: cycles past the limit are dropped
    and counted in ``dropped``.
    """

    def __init__(self, channels: Channels, *, max_cycles: int | None = None, initial: int = 1024) -> None:
        self.channels = channels
        self.dropped = 0
        self.max_cycles = max_cycles
        n = max(1, initial if max_cycles is None else min(initial, max_cycles))
        self._k = np.zeros(n, dtype=np.int64)
        self._t = np.zeros(n, dtype=np.int64)
        self._v = np.zeros((n, len(channels.paths)), dtype=np.float64)
        self._n = 0
        self.events: list[Event] = []
        self.metadata: dict[str, object] = {}
        self.closed = False

    def _grow(self, need: int) -> None:
        cap = self._k.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        if self.max_cycles is not None:
            new = min(new, self.max_cycles)
        k = np.zeros(new, dtype=np.int64)
        t = np.zeros(new, dtype=np.int64)
        v = np.zeros((new, self._v.shape[1]), dtype=np.float64)
        k[: self._n] = self._k[: self._n]
        t[: self._n] = self._t[: self._n]
        v[: self._n] = self._v[: self._n]
        self._k, self._t, self._v = k, t, v

    def log_cycle(self, k: int, t_ns: int, values: F64) -> None:
        """Append cycle ``k`` (a copy of ``values``). Never blocks, but allocates when the arrays double;
        past ``max_cycles`` or after :meth:`close` the cycle is dropped, counted in ``dropped``. Raises
        TelemetryError if ``values`` is not of shape (n_channels,)."""
        _check_values(self.channels, values)
        if self.closed or (self.max_cycles is not None and self._n >= self.max_cycles):
            self.dropped += 1
            return
        self._grow(self._n + 1)
        i = self._n
        self._v[i] = values
        self._k[i] = k
        self._t[i] = t_ns
        self._n = i + 1

    def log_batch(self, k: I64, t_ns: I64, table: F64) -> None:
        """Append many cycles at once (``table`` shape (n, n_channels))."""
        table = np.asarray(table, dtype=np.float64)
        if table.ndim != 2 or table.shape[1] != len(self.channels.paths):
            raise TelemetryError(f"log_batch table: expected shape (n, {len(self.channels.paths)}), got {table.shape}")
        n = table.shape[0]
        room = n if self.max_cycles is None else max(0, min(n, self.max_cycles - self._n))
        self.dropped += n - room
        self._grow(self._n + room)
        s = slice(self._n, self._n + room)
        self._k[s] = np.asarray(k, dtype=np.int64)[:room]
        self._t[s] = np.asarray(t_ns, dtype=np.int64)[:room]
        self._v[s] = table[:room]
        self._n += room

    def log_event(self, k: int, t_ns: int, path: str, text: str, level: EventLevel) -> None:
        """Append the event to ``events`` (unbounded, and kept even after :meth:`close`)."""
        self.events.append(Event(k, t_ns, path, text, level))

    def set_metadata(self, meta: Mapping[str, object]) -> None:
        """Merge ``meta`` into ``metadata`` (later keys win)."""
        self.metadata.update(meta)

    def flush(self) -> None:
        """Nothing to flush: everything is in memory already."""
        pass

    def close(self) -> None:
        """Set ``closed``: later cycles are dropped and counted; what was logged stays readable."""
        self.closed = True

    # --- read access -------------------------------------------------------------------------
    @property
    def n_cycles(self) -> int:
        """Cycles kept so far."""
        return self._n

    @property
    def k(self) -> I64:
        """Cycle indices of the kept cycles, shape (n_cycles,): a view, like :attr:`values`."""
        return self._k[: self._n]

    @property
    def t_ns(self) -> I64:
        """Monotonic times [ns] of the kept cycles, shape (n_cycles,): a view, like :attr:`values`."""
        return self._t[: self._n]

    @property
    def values(self) -> F64:
        """Shape (n_cycles, n_channels), a view (copy it to keep it past further logging)."""
        return self._v[: self._n]

    def column(self, path: str) -> F64:
        """One channel's values over the kept cycles, shape (n_cycles,): a view. TelemetryError if ``path``
        is not a channel."""
        return self._v[: self._n, self.channels.index(path)]


class EventQueue:
    """A bounded FIFO of events; full -> the new event is dropped and counted (never blocks)."""

    def __init__(self, capacity: int = DEFAULT_EVENT_CAPACITY) -> None:
        self.capacity = capacity
        self._q: deque[Event] = deque()
        self.dropped = 0

    def push(self, ev: Event) -> bool:
        """Append ``ev``; False (and counted in ``dropped``) when the queue is full. Never blocks; one
        producer and one consumer thread (deque's append and popleft are atomic)."""
        if len(self._q) >= self.capacity:
            self.dropped += 1
            return False
        self._q.append(ev)
        return True

    def pop_all(self) -> list[Event]:
        """Take every queued event, oldest first (a new list, empty when there is none)."""
        out: list[Event] = []
        q = self._q
        while q:
            out.append(q.popleft())
        return out

"""Rerun telemetry: a non-blocking sink with a drain thread, the default blueprint, offline
logging of a whole simulated run, and a reader for the recordings it writes.

Layout and usage: docs/telemetry.md. Rerun SDK 0.41 names are used throughout
(``rr.RecordingStream``, ``rr.send_columns``, ``rr.Scalars``, ``rr.TextLog``,
``rerun.blueprint``, ``rerun.chunk.RrdReader``).
"""

from __future__ import annotations

import atexit
import contextlib
import ipaddress
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import pyarrow as pa

# The SDK itself sends no usage data; a viewer we spawn inherits this environment.
os.environ.setdefault("RERUN_ANALYTICS", "0")

import rerun as rr
import rerun.blueprint as rrb

from rmtc_hil.edge.telemetry import signals as signal_table
from rmtc_hil.edge.telemetry.channels import DROPPED_PATH, META_PATH, Channels, EventLevel, SinkKind
from rmtc_hil.edge.telemetry.layout import LAYOUT_PATH, EntityLayout, parse_layout_json, rerun_layout
from rmtc_hil.edge.telemetry.sink import (
    DEFAULT_CAPACITY,
    DEFAULT_EVENT_CAPACITY,
    F64,
    I64,
    CycleBatch,
    CycleRing,
    Event,
    EventQueue,
    MemorySink,
    NullSink,
    RecordingTarget,
    TelemetrySink,
)
from rmtc_hil.errors import TelemetryError

log = logging.getLogger(__name__)

CYCLE_TIMELINE = "cycle"  # sequence: the cycle index k
MONOTONIC_TIMELINE = "monotonic"  # duration: t_ns minus the first t_ns seen by the sink
EVENTS_DROPPED_PATH = "telemetry/events_dropped"
PROPERTIES_PREFIX = "__properties/"  # where Rerun stores send_property(name, ...)
METADATA_PROPERTY = "rmtc"
DEFAULT_DRAIN_PERIOD_S = 0.1
DEFAULT_VIEWER_PORT = 9876
GIL_YIELD_S = 100e-6  # pause between sends when no periodic producer is running
# The drain thread takes the GIL only in the producer's idle windows: right after a log_cycle (the
# loop then sleeps until its next deadline), for at most WINDOW_BUDGET_NS of work per window.
WINDOW_BUDGET_NS = 150_000
_IDLE_PERIODS = 20  # no log_cycle for this many periods: the producer is idle, no windows to hit
_monotonic_ns = time.monotonic_ns
_SCALARS_DESCRIPTOR = next(iter(rr.Scalars.columns(scalars=[0.0]))).component_descriptor()

# --------------------------------------------------------------------------------------------
# Columns built straight from numpy (rr.Scalars.columns costs ~35 µs of validation per call;
# these satisfy send_columns' interfaces at the cost of one pyarrow wrap).
class _Index:
    def __init__(self, name: str, array: pa.Array) -> None:
        self._name = name
        self._array = array

    def timeline_name(self) -> str:
        return self._name

    def as_arrow_array(self) -> pa.Array:
        return self._array


class _ScalarColumn(rr.ComponentColumn):
    def __init__(self, offsets: pa.Array, values: F64) -> None:
        self.descriptor = _SCALARS_DESCRIPTOR
        self._array = pa.ListArray.from_arrays(offsets, pa.array(values, type=pa.float64()))

    def component_descriptor(self) -> Any:
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _indexes(k: I64, t_rel_ns: I64) -> list[_Index]:
    return [
        _Index(CYCLE_TIMELINE, pa.array(np.asarray(k, dtype=np.int64), type=pa.int64())),
        _Index(
            MONOTONIC_TIMELINE,
            pa.array(np.asarray(t_rel_ns, dtype=np.int64).view("timedelta64[ns]"), type=pa.duration("ns")),
        ),
    ]


def _offsets(n: int, per_row: int = 1) -> pa.Array:
    return pa.array(np.arange(n + 1, dtype=np.int32) * per_row, type=pa.int32())


# --------------------------------------------------------------------------------------------
# Blueprint
#: the sink's own counters: one entity, two series, sampled at the last cycle of each batch
DROPPED_LAYOUT = EntityLayout(DROPPED_PATH, (DROPPED_PATH, EVENTS_DROPPED_PATH), (),
                              ("samples dropped", "events dropped"), 1.0, False,
                              ((255, 110, 200, 255), (90, 140, 255, 255)), (1.2, 1.2))


def logged_paths(channels: Channels) -> list[str]:
    """Every scalar entity the Rerun sink writes for ``channels`` (:func:`rerun_layout` + the counters)."""
    return [e.entity for e in rerun_layout(channels)] + [DROPPED_PATH]


def default_blueprint(channels: Channels) -> rrb.Blueprint:
    """The signal table's views (:data:`~rmtc_hil.edge.telemetry.signals.VIEWS`) in three rows: end
    point in mm beside its error in µm and the fine stroke in µm against ±R; each stage's effort with
    its saturation limits and the loop timing in µs; counters, then the events and the metadata.
    Views only list entities that the layout has (a view with none is left out); the fine stage's
    error (the end point's, by definition) is not drawn twice."""
    have = logged_paths(channels)
    rows: list[list[rrb.View]] = [[], [], []]
    for view in signal_table.VIEWS:
        present = signal_table.view_contents(view, have)
        if present:
            rows[view.row].append(rrb.TimeSeriesView(
                name=view.title, origin="/", contents=["/" + c for c in present],
                plot_legend=rrb.PlotLegend(corner=getattr(rrb.Corner2D, view.legend), visible=True)))
    rows[2] += [
        rrb.TextLogView(name="Events", origin="/events", columns=rrb.TextLogColumns(
            timeline_columns=[rrb.components.TimelineColumn(timeline=CYCLE_TIMELINE, visible=True),
                              rrb.components.TimelineColumn(timeline=MONOTONIC_TIMELINE, visible=False)],
            text_log_columns=[rrb.components.TextLogColumn("loglevel", visible=True),
                              rrb.components.TextLogColumn("body", visible=True),
                              rrb.components.TextLogColumn("entitypath", visible=False)])),
        rrb.TextDocumentView(name="Run metadata", origin="/" + META_PATH),
    ]
    return rrb.Blueprint(
        rrb.Vertical(*[rrb.Horizontal(*row) for row in rows], row_shares=[1.0, 1.0, 0.9]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=MONOTONIC_TIMELINE, state="collapsed"),
    )


def _series_styles(layout: Sequence[EntityLayout]) -> list[tuple[str, rr.SeriesLines]]:
    """Static line styles and legend names of every entity, one entry per series."""
    out: list[tuple[str, rr.SeriesLines]] = []
    for e in (*layout, DROPPED_LAYOUT):
        colors = [c if c is not None else (200, 200, 200, 255) for c in e.colors]
        out.append((e.entity, rr.SeriesLines(colors=colors, widths=list(e.widths), names=list(e.names))))
    return out


# --------------------------------------------------------------------------------------------
# Sink targets
def viewer_url(addr: str) -> str:
    """A gRPC URL for a viewer at ``addr`` (``host:port`` or a ``rerun+http://…/proxy`` URL);
    raises TelemetryError unless the host is loopback (127.0.0.0/8, ::1, localhost)."""
    from urllib.parse import urlsplit

    text = addr.strip()
    if "://" not in text:
        text = "rerun+http://" + text
    try:
        parts = urlsplit(text)
        host = parts.hostname
        port = parts.port
    except ValueError as exc:
        raise TelemetryError(f"viewer address {addr!r}: {exc}") from None
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https"):
        raise TelemetryError(f"viewer address {addr!r}: expected scheme rerun+http:// (or host:port)")
    if not host:
        raise TelemetryError(f"viewer address {addr!r}: expected host:port")
    loopback = host == "localhost"
    if not loopback:
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
    if not loopback:
        raise TelemetryError(
            f"viewer address {addr!r}: only loopback addresses (127.0.0.1, ::1, localhost) are allowed"
        )
    hostport = f"[{host}]" if ":" in host else host
    if port is not None:
        hostport += f":{port}"
    path = parts.path or "/proxy"
    if path != "/proxy":
        raise TelemetryError(f"viewer address {addr!r}: the URL path must be /proxy")
    return f"{parts.scheme}://{hostport}/proxy"


def check_viewer_listening(addr: str, timeout_s: float = 1.0) -> None:
    """TelemetryError unless something accepts TCP connections at the (loopback) viewer ``addr``:
    checked before anything starts, instead of a gRPC traceback when the recording closes."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(viewer_url(addr))
    host, port = parts.hostname or "127.0.0.1", parts.port or DEFAULT_VIEWER_PORT
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise TelemetryError(f"--connect {addr}: no Rerun viewer is listening there ({exc.strerror or exc}); start "
                             f"one with `rerun --port {port}`, or use --viewer") from None


def _rerun_cli() -> list[str]:
    return [sys.executable, "-m", "rerun_cli"]


def disable_viewer_analytics() -> None:
    """Rerun's documented opt-out for the viewer (``rerun analytics disable``)."""
    subprocess.run([*_rerun_cli(), "analytics", "disable"], check=False, capture_output=True, timeout=30)


def _flat_meta(meta: Mapping[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, val in meta.items():
        name = f"{prefix}{key}"
        if isinstance(val, Mapping):
            out.update(_flat_meta(val, name + "."))
        elif isinstance(val, bool | int | float | str):
            out[name] = val
        elif hasattr(val, "value") and hasattr(val, "name"):  # an enum
            out[name] = str(val.value)
        else:
            out[name] = str(val)
    return out


def _meta_markdown(meta: Mapping[str, object]) -> str:
    flat = _flat_meta(meta)
    # a list, not a table: long values wrap instead of being cut at the column's edge
    lines = ["## Run metadata", ""]
    for key, val in flat.items():
        lines.append(f"- **{key}**: {str(val).replace('*', '∗')}")
    lines += ["", "```json", json.dumps(flat, indent=1, default=str), "```"]
    return "\n".join(lines)


def demote_current_thread() -> dict[str, str]:
    """Put the calling thread on SCHED_OTHER and off the CPUs the caller was pinned to (when other
    CPUs exist), so telemetry never competes with a SCHED_FIFO control loop on its own CPU.
    Linux applies both per thread; failures are reported, not raised."""
    info: dict[str, str] = {}
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            info["policy"] = "SCHED_OTHER"
    except (OSError, AttributeError) as exc:
        info["policy"] = repr(exc)
    try:
        mine = os.sched_getaffinity(0)
        every = set(range(os.cpu_count() or 1))
        others = every - mine
        target = others or every
        if target != mine:
            os.sched_setaffinity(0, target)
            info["affinity"] = ",".join(map(str, sorted(target)))
    except (OSError, AttributeError) as exc:
        info["affinity"] = repr(exc)
    return info


# --------------------------------------------------------------------------------------------
class RerunSink:
    """Telemetry to Rerun through its own RecordingStream (never the global one).

    ``log_cycle`` copies into a preallocated :class:`CycleRing`; a daemon thread drains it every
    ``drain_period_s`` and sends one ``send_columns`` per entity per batch, on the ``cycle``
    (sequence = k) and ``monotonic`` (duration since the first logged t_ns) timelines.
    """

    def __init__(
        self,
        channels: Channels,
        target: RecordingTarget,
        *,
        capacity: int = DEFAULT_CAPACITY,
        event_capacity: int = DEFAULT_EVENT_CAPACITY,
        drain_period_s: float = DEFAULT_DRAIN_PERIOD_S,
        viewer_port: int = DEFAULT_VIEWER_PORT,
        start_paused: bool = False,
        recording_name: str | None = None,
    ) -> None:
        rrd_path, spawn_viewer, connect_addr = target.rrd_path, target.spawn_viewer, target.connect_addr
        if rrd_path is None and not spawn_viewer and connect_addr is None:
            raise TelemetryError("RerunSink: give at least one of rrd_path, spawn_viewer, connect_addr")
        if not (drain_period_s > 0 and math.isfinite(drain_period_s)):
            raise TelemetryError(f"RerunSink drain_period_s {drain_period_s}: expected a positive number")
        self.channels = channels
        self._ring = CycleRing(len(channels.paths), capacity)
        self._events = EventQueue(event_capacity)
        self._t0_ns: int | None = None
        self._log_mono_ns = 0  # monotonic time of the last log_cycle call (the producer's idle window opens)
        self._period_ns = 1_000_000  # the producer's cycle period, estimated from the cycles' t_ns
        self.layout = rerun_layout(channels)
        self._closed = False
        self._close_lock = threading.RLock()
        self._send_lock = threading.Lock()  # drain thread vs flush()/close()/log_batch
        self._stop = threading.Event()
        self._running = threading.Event()
        if not start_paused:
            self._running.set()
        self._drain_period_s = drain_period_s
        self.send_errors = 0
        self.last_error: str | None = None
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None

        url = viewer_url(connect_addr) if connect_addr is not None else None
        self.blueprint = default_blueprint(channels)
        self._init_error: BaseException | None = None
        self._ready = threading.Event()
        # The drain thread opens the recording, so Rerun's own threads are spawned from a thread
        # that has already left any real-time policy/affinity inherited from the control loop.
        self._thread = threading.Thread(
            target=self._thread_main,
            args=(target.app_id, url, spawn_viewer, viewer_port, recording_name),
            name="telemetry-drain",
            daemon=True,
        )
        self._thread.start()
        self._ready.wait()
        if self._init_error is not None:
            self._thread.join()
            err = self._init_error
            raise TelemetryError(f"RerunSink: cannot open the recording ({type(err).__name__}: {err})") from err
        atexit.register(self.close)

    def _open_recording(
        self, app_id: str, url: str | None, spawn_viewer: bool, viewer_port: int, recording_name: str | None
    ) -> None:
        self.rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
        sinks: list[Any] = []
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self.rrd_path))
        if spawn_viewer:
            disable_viewer_analytics()
            rr.spawn(port=viewer_port, connect=False, hide_welcome_screen=True)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{viewer_port}/proxy"))
        if url is not None and not (spawn_viewer and url.endswith(f":{viewer_port}/proxy")):
            sinks.append(rr.GrpcSink(url))
        self.rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        if recording_name:
            self.rec.send_recording_name(recording_name)
        for path, style in _series_styles(self.layout):
            self.rec.log(path, style, static=True)
        stored = {**{e.entity: e.as_json() for e in self.layout}, DROPPED_PATH: DROPPED_LAYOUT.as_json()}
        self.rec.log(LAYOUT_PATH, rr.TextDocument(json.dumps(stored, ensure_ascii=False),
                                                  media_type="application/json"), static=True)

    def _thread_main(
        self, app_id: str, url: str | None, spawn_viewer: bool, viewer_port: int, recording_name: str | None
    ) -> None:
        demote_current_thread()
        try:
            self._open_recording(app_id, url, spawn_viewer, viewer_port, recording_name)
        except BaseException as exc:
            self._init_error = exc
            self._ready.set()
            return
        self._ready.set()
        self._drain_loop()

    # --- producer side (hot path) ------------------------------------------------------------
    @property
    def dropped(self) -> int:
        """Cycles dropped: the ring was full (the drain thread fell behind or is paused), or logged after
        :meth:`close`."""
        return self._ring.dropped

    @property
    def events_dropped(self) -> int:
        """Events dropped: the event queue was full, or logged after :meth:`close`."""
        return self._events.dropped

    @property
    def pending(self) -> int:
        """Cycles waiting in the ring."""
        return len(self._ring)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has been called (from then on, cycles and events are dropped and counted)."""
        return self._closed

    def log_cycle(self, k: int, t_ns: int, values: F64) -> None:
        """Copy cycle ``k`` (monotonic ``t_ns``, ``values`` laid out as ``channels.paths``) into the ring.

        Never blocks: no lock, only small temporaries allocated; the drain thread sends it later. A full
        ring or a closed sink drops the cycle, counted in :attr:`dropped`. Raises TelemetryError if
        ``values`` is not of shape (n_channels,). One producer thread only."""
        self._log_mono_ns = _monotonic_ns()
        if self._t0_ns is None:
            self._t0_ns = t_ns
        if values.shape != (self._ring.n_channels,):
            raise TelemetryError(f"log_cycle values: expected shape ({self._ring.n_channels},), got {values.shape}")
        if self._closed:
            self._ring.dropped += 1
            return
        self._ring.push(k, t_ns, values)

    def log_event(self, k: int, t_ns: int, path: str, text: str, level: EventLevel) -> None:
        """Queue an event for the drain thread (allocates one small tuple). Never blocks: a full queue or a
        closed sink drops it, counted in :attr:`events_dropped`."""
        if self._t0_ns is None:
            self._t0_ns = t_ns
        if self._closed:
            self._events.dropped += 1
            return
        self._events.push(Event(k, t_ns, path, text, level))

    def set_metadata(self, meta: Mapping[str, object]) -> None:
        """Send run metadata now: a markdown document at :data:`META_PATH` (static), the flattened values as the
        recording property ``rmtc`` (dots become underscores), ``recording_name``/``name`` as the recording's
        name; ``rerun_sdk`` is added when absent. Blocks: it takes the send lock (waits for a batch the drain
        thread is sending) and calls Rerun. Call it before the loop, not from it."""
        if "rerun_sdk" not in meta:
            meta = {**meta, "rerun_sdk": rr.__version__}
        flat = _flat_meta(meta)
        with self._send_lock:
            self.rec.log(META_PATH, rr.TextDocument(_meta_markdown(meta), media_type="text/markdown"), static=True)
            if flat:
                values = {k.replace(".", "_"): v for k, v in flat.items()}
                self.rec.send_property(METADATA_PROPERTY, rr.AnyValues(**values))  # type: ignore[arg-type]
            name = meta.get("recording_name") or meta.get("name")
            if isinstance(name, str) and name:
                self.rec.send_recording_name(name)

    # --- pausing (tests, diagnostics) --------------------------------------------------------
    def pause(self) -> None:
        """Stop draining (the ring fills and then drops); close() still drains everything."""
        self._running.clear()

    def resume(self) -> None:
        """Start draining again after :meth:`pause`."""
        self._running.set()

    # --- consumer side -----------------------------------------------------------------------
    def _drain_loop(self) -> None:
        period_ns = round(self._drain_period_s * 1e9)
        while not self._stop.wait(self._to_window(_monotonic_ns() + period_ns)):
            if self._running.is_set():
                self._drain_once(yield_gil=True)

    def _to_window(self, not_before_ns: int) -> float:
        """Seconds to sleep so that this thread wakes (and takes the GIL) at the start of the producer's
        first idle window at or after ``not_before_ns``. A Python thread needs the GIL the moment it
        wakes: waking while the loop holds it (computing, or spinning to its deadline) forces a switch
        that stalls the loop until this thread is scheduled; waking right after a ``log_cycle`` finds
        the loop asleep and the GIL free."""
        now = _monotonic_ns()
        last = self._log_mono_ns
        per = self._period_ns
        if last == 0 or now - last > _IDLE_PERIODS * per:  # no periodic producer to stay out of the way of
            return max(0.0, (not_before_ns - now) * 1e-9)
        n = -(-(not_before_ns - last) // per)  # ceil
        return max(0.0, (last + n * per - now) * 1e-9)

    def _pace(self, window_start_ns: int) -> int:
        """Between sends: within this window's budget carry on, else sleep to the next window.
        Returns the start of the (possibly new) window."""
        now = _monotonic_ns()
        if now - window_start_ns < WINDOW_BUDGET_NS:
            return window_start_ns
        dt = self._to_window(now + 1)
        time.sleep(dt if dt > 0 else GIL_YIELD_S)
        return _monotonic_ns()

    def _rel(self, t_ns: I64) -> I64:
        t0 = self._t0_ns if self._t0_ns is not None else int(t_ns[0]) if len(t_ns) else 0
        return (t_ns - np.int64(t0)).astype(np.int64)

    def _send_batch(self, batch: CycleBatch, *, yield_gil: bool) -> None:
        window = _monotonic_ns()
        n = len(batch.k)
        if n > 1:  # the producer's period, for _to_window
            per = int(np.median(np.diff(batch.t_ns)))
            if 10_000 <= per <= 1_000_000_000:
                self._period_ns = per
        idx = _indexes(batch.k, self._rel(batch.t_ns))
        ends = np.unique(np.array([0, n - 1]))  # a constant series: the batch's first and last cycle
        idx_ends = [_Index(i.timeline_name(), i.as_arrow_array().take(pa.array(ends))) for i in idx]
        rec = self.rec
        for e in self.layout:
            if yield_gil:
                window = self._pace(window)
            block = batch.values[:, e.indices] if e.per_cycle else batch.values[ends][:, e.indices]
            if e.scale != 1.0:
                block = block * e.scale
            col = _ScalarColumn(_offsets(block.shape[0], len(e.indices)), np.ascontiguousarray(block).ravel())
            rr.send_columns(e.entity, indexes=idx if e.per_cycle else idx_ends, columns=[col], recording=rec,
                            strict=True)
        if yield_gil:
            self._pace(window)
        last = [_Index(i.timeline_name(), i.as_arrow_array()[n - 1 : n]) for i in idx]
        rr.send_columns(
            DROPPED_PATH, indexes=last,
            columns=[_ScalarColumn(_offsets(1, 2), np.array([float(self._ring.dropped), float(self._events.dropped)]))],
            recording=rec, strict=True,
        )

    def _send_events(self, events: list[Event]) -> None:
        by_path: dict[str, list[Event]] = {}
        for ev in events:
            by_path.setdefault(ev.path, []).append(ev)
        for path, evs in by_path.items():
            k = np.array([e.k for e in evs], dtype=np.int64)
            t = np.array([e.t_ns for e in evs], dtype=np.int64)
            rr.send_columns(
                path,
                indexes=_indexes(k, self._rel(t)),
                columns=rr.TextLog.columns(text=[e.text for e in evs], level=[e.level.value for e in evs]),
                recording=self.rec,
                strict=True,
            )

    def _drain_once(self, *, yield_gil: bool = False) -> int:
        """Send everything queued; returns the number of cycles sent. Errors are counted, not raised."""
        with self._send_lock:
            sent = 0
            try:
                batch = self._ring.pop_all()
                if batch is not None:
                    self._send_batch(batch, yield_gil=yield_gil)
                    sent = len(batch.k)
                events = self._events.pop_all()
                if events:
                    self._send_events(events)
            except Exception as exc:  # keep the drain thread alive; surface via send_errors
                self.send_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            return sent

    def log_batch(self, k: I64, t_ns: I64, table: F64) -> None:
        """Send many cycles at once, bypassing the ring (offline use: the simulator)."""
        table = np.asarray(table, dtype=np.float64)
        if table.ndim != 2 or table.shape[1] != len(self.channels.paths):
            raise TelemetryError(f"log_batch table: expected shape (n, {len(self.channels.paths)}), got {table.shape}")
        k = np.asarray(k, dtype=np.int64)
        t_ns = np.asarray(t_ns, dtype=np.int64)
        if len(k) != table.shape[0] or len(t_ns) != table.shape[0]:
            raise TelemetryError("log_batch: k, t_ns and table must have the same number of rows")
        if table.shape[0] == 0:
            return
        if self._t0_ns is None:
            self._t0_ns = int(t_ns[0])
        with self._send_lock:
            self._send_batch(CycleBatch(k, t_ns, table), yield_gil=False)

    def flush(self) -> None:
        """Drain the ring now and wait for Rerun to write it out."""
        if self._closed:
            return
        self._drain_once()
        self.rec.flush(timeout_sec=30.0)

    def close(self) -> None:
        """Stop the drain thread, send everything left, flush and finalize the .rrd. Idempotent;
        safe from atexit and from a signal handler on the main thread."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            if self._thread.is_alive() and threading.current_thread() is not self._thread:
                self._thread.join(timeout=10.0)
            self._drain_once()
            with self._send_lock:
                try:
                    self.rec.flush(timeout_sec=30.0)
                except Exception as exc:  # e.g. a viewer that went away: one line, the file still closes
                    self.send_errors += 1
                    self.last_error = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
                    log.warning("telemetry: could not deliver everything: %s", self.last_error)
                finally:
                    self.rec.disconnect()  # closes the file sink, writes the footer
            with contextlib.suppress(Exception):  # interpreter shutting down
                atexit.unregister(self.close)

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
def open_sink(
    kind: SinkKind,
    channels: Channels,
    target: RecordingTarget | None = None,
    **options: Any,
) -> TelemetrySink:
    """Build a sink (a RerunSink records to ``target``). ``options`` go to RerunSink (capacity,
    drain_period_s, …) or MemorySink (max_cycles)."""
    if not isinstance(kind, SinkKind):
        raise TelemetryError(f"sink kind {kind!r}: expected one of {[k.value for k in SinkKind]}")
    if kind is SinkKind.NULL:
        return NullSink(channels)
    if kind is SinkKind.MEMORY:
        return MemorySink(channels, **options)
    return RerunSink(channels, target or RecordingTarget(), **options)


def log_simulation(
    sink_or_path: TelemetrySink | str | os.PathLike[str],
    channels: Channels,
    t_s: F64,
    table: F64,
    *,
    meta: Mapping[str, object] | None = None,
    events: Iterable[Event] = (),
    app_id: str = "rmtc-hil-sim",
) -> None:
    """Write a whole simulated run at once: ``table[i]`` is cycle ``i`` at time ``t_s[i]`` (s).

    With a path, writes a complete .rrd (with the default blueprint) and closes it. With a sink,
    logs into it (RerunSink/MemorySink in bulk, any other sink cycle by cycle) and leaves it open.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    table = np.asarray(table, dtype=np.float64)
    if t_s.ndim != 1 or table.ndim != 2 or table.shape != (len(t_s), len(channels.paths)):
        raise TelemetryError(
            f"log_simulation: expected t_s shape (n,) and table shape (n, {len(channels.paths)}), "
            f"got {t_s.shape} and {table.shape}"
        )
    if not np.all(np.isfinite(t_s)):
        raise TelemetryError("log_simulation: t_s must be finite")
    k = np.arange(len(t_s), dtype=np.int64)
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    own = isinstance(sink_or_path, str | os.PathLike)
    sink: TelemetrySink
    if isinstance(sink_or_path, str | os.PathLike):
        sink = RerunSink(channels, RecordingTarget(rrd_path=sink_or_path, app_id=app_id))
    else:
        sink = sink_or_path
    if sink.channels.paths != channels.paths:
        raise TelemetryError("log_simulation: the sink's channels differ from the given channels")
    try:
        if meta is not None:
            sink.set_metadata(meta)
        if isinstance(sink, RerunSink | MemorySink):
            sink.log_batch(k, t_ns, table)
        else:
            for i in range(len(k)):
                sink.log_cycle(int(k[i]), int(t_ns[i]), table[i])
        for ev in events:
            sink.log_event(ev.k, ev.t_ns, ev.path, ev.text, ev.level)
    finally:
        if own:
            sink.close()
        else:
            sink.flush()


def install_close_on_signal(
    sink: TelemetrySink,
    signals: Sequence[signal.Signals] = (signal.SIGTERM, signal.SIGINT),
    *,
    exit_after: bool = True,
) -> Callable[[int, FrameType | None], None]:
    """Install (main thread only) a handler that closes ``sink`` on the given signals, then
    chains to the previous Python handler, or raises SystemExit(128 + signum) if ``exit_after``."""
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum: int, frame: FrameType | None) -> None:
        sink.close()
        prev = previous.get(signal.Signals(signum))
        if callable(prev) and prev is not handler:
            prev(signum, frame)
        elif exit_after:
            raise SystemExit(128 + signum)

    for s in signals:
        signal.signal(s, handler)
    return handler


# --------------------------------------------------------------------------------------------
# Reading recordings back (tests, `identify --recording`)
@dataclass
class ScalarSeries:
    """One scalar entity read back from a recording, sorted by cycle.

    ``cycle``: the cycle index k; ``monotonic_ns``: ns since the sink's first logged t_ns (zeros without
    that timeline); ``values``: shape (n,) per channel (in :attr:`RrdContents.scalars`, SI units through
    the stored layout), or (n, series) per entity (in :attr:`RrdContents.entities`, as recorded, NaN
    where a row has fewer series)."""

    cycle: I64
    monotonic_ns: I64
    values: F64


@dataclass
class TextEntry:
    """One text-log row read back from a recording: its cycle, monotonic time [ns], text and level name
    (``""`` when the recording has no levels)."""

    cycle: int
    monotonic_ns: int
    text: str
    level: str


@dataclass
class RrdContents:
    """What :func:`read_rrd` found in a recording: scalars per channel and per entity, text logs per
    entity, static entities and documents, recording properties, the blueprint count, the application id."""

    #: per channel path, in SI units, mapped back through the stored layout (``coarse/u_v``,
    #: ``endpoint/error_m``, ``telemetry/dropped``); an entity without a layout entry as it is
    scalars: dict[str, ScalarSeries] = field(default_factory=dict)
    #: per recorded entity as written (``coarse/effort_v``: values of shape (n, series))
    entities: dict[str, ScalarSeries] = field(default_factory=dict)
    texts: dict[str, list[TextEntry]] = field(default_factory=dict)
    static_paths: set[str] = field(default_factory=set)
    #: static text documents by entity (the run metadata at ``meta``)
    static_texts: dict[str, str] = field(default_factory=dict)
    #: recording properties by name (``rmtc`` = the flattened run metadata), one value per key
    properties: dict[str, dict[str, Any]] = field(default_factory=dict)
    n_blueprints: int = 0
    application_id: str = ""


def _flat_values(col: pa.Array) -> list[Any]:
    """One value per row from a list<…> column (first element; None for an empty/null row)."""
    out: list[Any] = []
    for row in col.to_pylist():
        out.append(row[0] if row else None)
    return out


def read_rrd(path: str | os.PathLike[str]) -> RrdContents:
    """Load a recording with Rerun's own reader; scalars and text logs per entity, sorted by cycle."""
    from rerun.chunk import RrdReader

    try:
        reader = RrdReader(Path(path))
        recs = reader.recordings()
    except Exception as exc:
        raise TelemetryError(f"{path}: not a readable Rerun recording ({exc})") from None
    out = RrdContents(n_blueprints=len(reader.blueprints()))
    if not recs:
        raise TelemetryError(f"{path}: no recording in the file")
    out.application_id = str(getattr(recs[0], "application_id", ""))
    parts: dict[str, list[tuple[I64, I64, F64]]] = {}
    texts: dict[str, list[TextEntry]] = {}
    for chunk in reader.stream():
        ent = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            out.static_paths.add(ent)
            srb = chunk.to_record_batch()
            if "TextDocument:text" in srb.schema.names:
                doc = _flat_values(srb.column("TextDocument:text"))
                if doc and doc[-1] is not None:
                    out.static_texts[ent] = str(doc[-1])
            if ent.startswith(PROPERTIES_PREFIX):
                props = out.properties.setdefault(ent[len(PROPERTIES_PREFIX):], {})
                for name in srb.schema.names:
                    if not name.startswith("rerun."):
                        pv = _flat_values(srb.column(name))
                        if pv:
                            props[name] = pv[-1]
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if CYCLE_TIMELINE not in names:
            continue
        cyc = np.asarray(rb.column(CYCLE_TIMELINE).to_numpy(zero_copy_only=False), dtype=np.int64)
        mono = (
            np.asarray(rb.column(MONOTONIC_TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64)
            if MONOTONIC_TIMELINE in names
            else np.zeros_like(cyc)
        )
        if "Scalars:scalars" in names:
            rows = rb.column("Scalars:scalars").to_pylist()
            width = max((len(r) for r in rows if r), default=1)
            vals = np.full((len(rows), width), np.nan)
            for i, r in enumerate(rows):
                if r:
                    vals[i, : len(r)] = r
            parts.setdefault(ent, []).append((cyc, mono, vals))
        if "TextLog:text" in names:
            txt = _flat_values(rb.column("TextLog:text"))
            lvl = _flat_values(rb.column("TextLog:level")) if "TextLog:level" in names else [""] * len(txt)
            for i in range(len(txt)):
                texts.setdefault(ent, []).append(TextEntry(int(cyc[i]), int(mono[i]), str(txt[i]), str(lvl[i])))
    layout = parse_layout_json(out.static_texts[LAYOUT_PATH]) if LAYOUT_PATH in out.static_texts else {}
    for ent, ps in parts.items():
        c = np.concatenate([p[0] for p in ps])
        m = np.concatenate([p[1] for p in ps])
        width = max(p[2].shape[1] for p in ps)
        v = np.concatenate([np.pad(p[2], ((0, 0), (0, width - p[2].shape[1])), constant_values=np.nan) for p in ps])
        order = np.argsort(c, kind="stable")
        c, m, v = c[order], m[order], v[order]
        out.entities[ent] = ScalarSeries(c, m, v)
        spec = layout.get(ent)
        chans = spec.get("channels") if spec is not None else None
        if isinstance(chans, list) and len(chans) == width and all(isinstance(x, str) for x in chans):
            scale = spec.get("scale", 1.0) if spec is not None else 1.0
            scale = float(scale) if isinstance(scale, int | float) and scale else 1.0
            for j, ch in enumerate(chans):
                out.scalars[ch] = ScalarSeries(c, m, v[:, j] / scale if scale != 1.0 else v[:, j].copy())
        elif width == 1:
            out.scalars[ent] = ScalarSeries(c, m, v[:, 0].copy())
    for ent, es in texts.items():
        out.texts[ent] = sorted(es, key=lambda e: e.cycle)
    return out


__all__ = [
    "CYCLE_TIMELINE",
    "EVENTS_DROPPED_PATH",
    "MONOTONIC_TIMELINE",
    "RerunSink",
    "RrdContents",
    "check_viewer_listening",
    "default_blueprint",
    "demote_current_thread",
    "install_close_on_signal",
    "log_simulation",
    "logged_paths",
    "open_sink",
    "read_rrd",
    "viewer_url",
]

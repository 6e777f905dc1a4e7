"""Telemetry: the signal table and the per-cycle schema derived from it, non-blocking sinks (null,
memory, Rerun), the default Rerun blueprint and a reader for recordings. See docs/telemetry.md."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from rmtc_hil.edge.telemetry.channels import (
    DROPPED_PATH,
    EVENTS_BUS,
    EVENTS_FAULTS,
    META_PATH,
    Channels,
    EventLevel,
    SinkKind,
    drive_event_path,
)
from rmtc_hil.edge.telemetry.layout import EntityLayout, per_cycle_channels, rerun_layout
from rmtc_hil.edge.telemetry.signals import SIGNALS, CycleRecord, Signal, View, standard_channels
from rmtc_hil.edge.telemetry.sink import CycleRing, Event, MemorySink, NullSink, RecordingTarget, TelemetrySink

# Rerun is imported on first use only (0.3 s here, much more in the vcan VM): the daemon's cycle and
# the null/memory sinks do not need it. The names of __all__ not imported above are rerun_sink's.
if TYPE_CHECKING:
    from rmtc_hil.edge.telemetry.rerun_sink import (
        CYCLE_TIMELINE,
        EVENTS_DROPPED_PATH,
        MONOTONIC_TIMELINE,
        RerunSink,
        RrdContents,
        default_blueprint,
        install_close_on_signal,
        log_simulation,
        logged_paths,
        open_sink,
        read_rrd,
        viewer_url,
    )


def __getattr__(name: str) -> Any:
    if name in __all__:  # listed, yet not imported above: a name of rerun_sink
        return getattr(importlib.import_module("rmtc_hil.edge.telemetry.rerun_sink"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "CYCLE_TIMELINE",
    "DROPPED_PATH",
    "EVENTS_BUS",
    "EVENTS_DROPPED_PATH",
    "EVENTS_FAULTS",
    "META_PATH",
    "MONOTONIC_TIMELINE",
    "SIGNALS",
    "Channels",
    "CycleRecord",
    "CycleRing",
    "EntityLayout",
    "Event",
    "EventLevel",
    "MemorySink",
    "NullSink",
    "RecordingTarget",
    "RerunSink",
    "RrdContents",
    "Signal",
    "SinkKind",
    "TelemetrySink",
    "View",
    "default_blueprint",
    "drive_event_path",
    "install_close_on_signal",
    "log_simulation",
    "logged_paths",
    "open_sink",
    "per_cycle_channels",
    "read_rrd",
    "rerun_layout",
    "standard_channels",
    "viewer_url",
]

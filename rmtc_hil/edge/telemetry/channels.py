"""The per-cycle telemetry schema: entity paths, event levels, sink kinds.

A :class:`Channels` is built once at start-up by the producer (the control loop, the
simulator). Every cycle the producer fills one float64 per path, in the order of
``channels.paths``, and hands the vector to :meth:`TelemetrySink.log_cycle`. The standard
channels and what each one is are the table in :mod:`rmtc_hil.edge.telemetry.signals`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from rmtc_hil.errors import TelemetryError


class EventLevel(enum.Enum):
    """Severity of a logged event (maps onto Rerun's TextLog levels)."""

    DEBUG = "DEBUG"
    INFO = "INFO"
    WARN = "WARN"
    ERROR = "ERROR"
    CRITICAL = "CRITICAL"


class SinkKind(enum.Enum):
    """Which sink :func:`~rmtc_hil.edge.telemetry.open_sink` builds."""

    NULL = "null"
    MEMORY = "memory"
    RERUN = "rerun"


# Entities the sink itself writes (not part of the producer's vector).
DROPPED_PATH = "telemetry/dropped"
META_PATH = "meta"
EVENTS_FAULTS = "events/faults"
EVENTS_BUS = "events/bus"
EVENTS_DRIVE_PREFIX = "events/drive/"


def check_path(path: str) -> None:
    """TelemetryError unless ``path`` is a relative entity path (``coarse/position_m``)."""
    if not path or path.startswith("/") or path.endswith("/") or "//" in path or any(c.isspace() for c in path):
        raise TelemetryError(f"channel path {path!r}: expected a relative entity path like 'coarse/position_m'")


@dataclass(frozen=True)
class Channels:
    """The fixed per-cycle schema: one float64 per path per cycle."""

    paths: tuple[str, ...]
    _index: dict[str, int] = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        paths = tuple(self.paths)
        object.__setattr__(self, "paths", paths)
        if not paths:
            raise TelemetryError("channels: expected at least one path")
        seen: dict[str, int] = {}
        for i, p in enumerate(paths):
            if not isinstance(p, str):
                raise TelemetryError(f"channel path {p!r}: expected a string")
            check_path(p)
            if p in seen:
                raise TelemetryError(f"channel path {p!r}: duplicated (positions {seen[p]} and {i})")
            seen[p] = i
        object.__setattr__(self, "_index", seen)

    def __len__(self) -> int:
        return len(self.paths)

    def index(self, path: str) -> int:
        """Position of ``path`` in the per-cycle vector."""
        try:
            return self._index[path]
        except KeyError:
            raise TelemetryError(f"channel path {path!r}: not in this schema") from None


def drive_event_path(name: str) -> str:
    """Entity path of a drive's events: ``events/drive/<name>``."""
    check_path(name)
    return EVENTS_DRIVE_PREFIX + name

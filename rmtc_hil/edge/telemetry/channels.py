"""The per-cycle telemetry schema: entity paths, event levels, sink kinds.

A :class:`Channels` is built once at start-up by the producer (the control loop, the
simulator). Every cycle the producer fills one float64 per path, in the order of
``channels.paths``, and hands the vector to :meth:`TelemetrySink.log_cycle`.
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


# Stage-level channel names (appended to "coarse/" and "fine/").
STAGE_CHANNELS: tuple[str, ...] = (
    "position_m",  # measured stage position
    "reference_m",  # the stage's minimum-time trajectory (MTT) value
    "error_m",  # reference_m - position_m
    "velocity_mps",  # velocity estimate
    "u_v",  # total control effort (saturated, what is sent)
    "u_feedback_v",  # PD / feedback part
    "psi_hat_v",  # perturbation estimate (RPC / PO)
    "u_ff_v",  # model feed-forward from the MTT
    "u_nmc_v",  # null-motion control input (both stages)
    "u_limit_pos_v",  # +saturation limit (constant series; the producer writes the configured value)
    "u_limit_neg_v",  # -saturation limit
)
FINE_STROKE_CHANNELS: tuple[str, ...] = (
    "fine/stroke_m",  # fine-stage relative displacement
    "fine/stroke_limit_pos_m",  # +R (constant series)
    "fine/stroke_limit_neg_m",  # -R (constant series)
)
ENDPOINT_CHANNELS: tuple[str, ...] = (
    "endpoint/position_m",
    "endpoint/reference_m",
    "endpoint/error_m",
)
LOOP_CHANNELS: tuple[str, ...] = (
    "loop/lateness_s",  # wake-up time minus the cycle's absolute deadline
    "loop/compute_s",  # read -> compute -> write inside the cycle
    "loop/overruns",  # cumulative count of overrun cycles
    "loop/latency_s",  # encoder frame received -> torque frame sent
)

# Entities the sink itself writes (not part of the producer's vector).
DROPPED_PATH = "telemetry/dropped"
META_PATH = "meta"
EVENTS_FAULTS = "events/faults"
EVENTS_BUS = "events/bus"
EVENTS_DRIVE_PREFIX = "events/drive/"
def _check_path(path: str) -> None:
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
            _check_path(p)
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


def standard_channels(dual: bool) -> Channels:
    """The standard layout (docs/telemetry.md): coarse stage (+ fine stage and its stroke when
    ``dual``), end point, loop timing."""
    stages = ("coarse", "fine") if dual else ("coarse",)
    paths: list[str] = [f"{s}/{c}" for s in stages for c in STAGE_CHANNELS]
    if dual:
        paths.extend(FINE_STROKE_CHANNELS)
    paths.extend(ENDPOINT_CHANNELS)
    paths.extend(LOOP_CHANNELS)
    return Channels(tuple(paths))


def drive_event_path(name: str) -> str:
    """Entity path of a drive's events: ``events/drive/<name>``."""
    _check_path(name)
    return EVENTS_DRIVE_PREFIX + name

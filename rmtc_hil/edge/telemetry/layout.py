"""How the per-cycle channels are laid out in a Rerun recording: one entity per plotted quantity.

The producer's vector (:class:`~rmtc_hil.edge.telemetry.channels.Channels`) stays one float per
channel path in SI units. The recording groups the channels of one quantity into one entity with
one series per channel (``coarse/effort_v`` = u, PD, ψ̂, u_ff, NMC), in the unit a plot wants
(positions in mm, errors and the stroke in µm, loop timing in µs): each row then carries its
indexes (the cycle and monotonic timelines) once for the whole group instead of once per channel,
which is what keeps a recording near 0.5 kB per cycle. Constant series (the saturation limits, ±R)
are sampled twice per batch (its first and last cycle), not per cycle.

:func:`rerun_layout` is the one table the sink sends by, the blueprint plots by, the reader maps
back by (it is stored in the recording, :data:`LAYOUT_PATH`) and docs/telemetry.md lists.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from rmtc_hil.edge.telemetry.channels import Channels
from rmtc_hil.errors import TelemetryError

#: a static text entity holding the layout as JSON (the reader maps series back to channels with it)
LAYOUT_PATH = "telemetry/layout"

RGBA = tuple[int, int, int, int]

_RED: RGBA = (220, 40, 40, 255)
_GREY: RGBA = (160, 160, 160, 255)
_STAGE_COLORS: dict[str, RGBA] = {"endpoint": (0, 200, 255, 255), "coarse": (90, 140, 255, 255),
                                  "fine": (255, 110, 200, 255)}


@dataclass(frozen=True)
class _Group:
    leaves: tuple[str, ...]  #: channel leaf names, in series order
    entity: str  #: the entity's leaf name
    scale: float  #: recorded value = SI value × scale
    per_cycle: bool  #: False: constant series, sampled at each batch's first and last cycle
    names: tuple[str, ...]  #: legend names, one per leaf ("{stage}" is replaced by the prefix)
    colors: tuple[RGBA | None, ...]  #: None = the stage's colour
    widths: tuple[float, ...]


_EFFORT_COLORS: tuple[RGBA | None, ...] = ((235, 235, 235, 255), (90, 140, 255, 255), (255, 150, 40, 255),
                                           (80, 200, 120, 255), (180, 110, 255, 255))
_GROUPS: tuple[_Group, ...] = (
    _Group(("reference_m", "position_m"), "position_mm", 1e3, True, ("{stage} MTT", "{stage} measured"),
           (_GREY, None), (1.0, 1.5)),
    _Group(("error_m",), "error_um", 1e6, True, ("{stage} error",), (None,), (1.5,)),
    _Group(("velocity_mps",), "velocity_mps", 1.0, True, ("{stage} velocity",), (None,), (1.5,)),
    _Group(("u_v", "u_feedback_v", "psi_hat_v", "u_ff_v", "u_nmc_v"), "effort_v", 1.0, True,
           ("u (sent)", "PD", "ψ̂", "u_ff", "NMC"), _EFFORT_COLORS, (2.0, 1.2, 1.2, 1.2, 1.2)),
    _Group(("u_limit_pos_v", "u_limit_neg_v"), "u_limit_v", 1.0, False, ("+u_max", "−u_max"), (_RED, _RED),
           (1.0, 1.0)),
    _Group(("stroke_m",), "stroke_um", 1e6, True, ("stroke",), (None,), (1.5,)),
    _Group(("stroke_limit_pos_m", "stroke_limit_neg_m"), "stroke_limit_um", 1e6, False, ("+R", "−R"),
           (_RED, _RED), (1.0, 1.0)),
    _Group(("lateness_s", "compute_s", "latency_s"), "timing_us", 1e6, True, ("lateness", "compute", "latency"),
           ((240, 200, 40, 255), (80, 200, 120, 255), (90, 140, 255, 255)), (1.2, 1.2, 1.2)),
    _Group(("overruns",), "overruns", 1.0, True, ("overruns",), ((240, 200, 40, 255),), (1.2,)),
)


@dataclass(frozen=True)
class EntityLayout:
    """One recorded entity: the channels it holds (one series each), in which unit."""

    entity: str
    channels: tuple[str, ...]
    indices: tuple[int, ...]  #: the channels' positions in the producer's vector
    names: tuple[str, ...]
    scale: float
    per_cycle: bool
    colors: tuple[RGBA | None, ...]
    widths: tuple[float, ...]

    def as_json(self) -> dict[str, object]:
        return {"channels": list(self.channels), "names": list(self.names), "scale": self.scale,
                "per_cycle": self.per_cycle}


def rerun_layout(channels: Channels) -> tuple[EntityLayout, ...]:
    """The entities a recording of ``channels`` holds, in the channels' order of first appearance.

    Channels under one parent whose leaves belong to one group form one entity ``parent/<group>``;
    any other channel is an entity of its own, as it is, one series."""
    out: list[EntityLayout] = []
    taken: set[str] = set()
    have = set(channels.paths)
    for path in channels.paths:
        if path in taken:
            continue
        parent, _, leaf = path.rpartition("/")
        group = next((g for g in _GROUPS if leaf in g.leaves), None)
        if group is None:
            out.append(EntityLayout(path, (path,), (channels.index(path),), (path,), 1.0, True, (None,), (1.5,)))
            taken.add(path)
            continue
        members = [i for i, lf in enumerate(group.leaves) if f"{parent}/{lf}" in have]
        paths = tuple(f"{parent}/{group.leaves[i]}" for i in members)
        stage = parent.rsplit("/", 1)[-1]
        color = _STAGE_COLORS.get(stage.split("/", 1)[0])
        out.append(EntityLayout(
            entity=f"{parent}/{group.entity}" if parent else group.entity,
            channels=paths,
            indices=tuple(channels.index(p) for p in paths),
            names=tuple(group.names[i].replace("{stage}", "end point" if stage == "endpoint" else stage)
                        for i in members),
            scale=group.scale,
            per_cycle=group.per_cycle,
            colors=tuple(group.colors[i] if group.colors[i] is not None else color for i in members),
            widths=tuple(group.widths[i] for i in members),
        ))
        taken.update(paths)
    return tuple(out)


def per_cycle_channels(channels: Channels) -> list[str]:
    """The channels recorded at every cycle; the others (constant limits) at each batch's ends."""
    return [c for e in rerun_layout(channels) if e.per_cycle for c in e.channels]


def parse_layout_json(text: str) -> dict[str, dict[str, object]]:
    """The stored layout (a bounded, flat JSON object) or a :class:`TelemetryError`."""
    if len(text) > 1_000_000:
        raise TelemetryError(f"{LAYOUT_PATH}: {len(text)} characters, more than a layout has")
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise TelemetryError(f"{LAYOUT_PATH}: not JSON ({exc})") from None
    if not isinstance(obj, dict) or not all(isinstance(v, dict) for v in obj.values()):
        raise TelemetryError(f"{LAYOUT_PATH}: expected an object of entity → {{channels, names, scale}}")
    return obj

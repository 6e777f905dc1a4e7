"""How the per-cycle channels are laid out in a Rerun recording: one entity per plotted quantity.

The producer's vector (:class:`~rmtc_hil.edge.telemetry.channels.Channels`) stays one float per
channel path in SI units. The recording groups the channels of one quantity into one entity with
one series per channel (``coarse/effort_v`` = u, PD, ψ̂, u_ff, NMC), in the unit a plot wants
(positions in mm, errors and the stroke in µm, loop timing in µs): each row then carries its
indexes (the cycle and monotonic timelines) once for the whole group instead of once per channel,
which is what keeps a recording near 0.5 kB per cycle. Constant series (the saturation limits, ±R)
are sampled twice per batch (its first and last cycle), not per cycle.

Which entity a channel belongs to, its legend, unit, colour and width come from the signal table
(:mod:`rmtc_hil.edge.telemetry.signals`, :func:`~rmtc_hil.edge.telemetry.signals.series_spec`).
:func:`rerun_layout` is what the sink sends by, the blueprint plots by, and the reader maps back by
(it is stored in the recording, :data:`LAYOUT_PATH`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from rmtc_hil.edge.telemetry import signals
from rmtc_hil.edge.telemetry.channels import Channels
from rmtc_hil.errors import TelemetryError

#: a static text entity holding the layout as JSON (the reader maps series back to channels with it)
LAYOUT_PATH = "telemetry/layout"

RGBA = signals.RGBA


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
        """The entry stored in the recording's layout (:data:`LAYOUT_PATH`): channels, names, scale,
        per_cycle; what :func:`~rmtc_hil.edge.telemetry.rerun_sink.read_rrd` maps series back by (indices,
        colours and widths are left out)."""
        return {"channels": list(self.channels), "names": list(self.names), "scale": self.scale,
                "per_cycle": self.per_cycle}


def rerun_layout(channels: Channels) -> tuple[EntityLayout, ...]:
    """The entities a recording of ``channels`` holds, in the channels' order of first appearance.

    A channel of the signal table is a series of its entity; one outside it whose leaf is a table
    signal's joins that signal's entity under its own parent (``emulator/coarse/u_v`` →
    ``emulator/coarse/effort_v``); any other channel is an entity of its own, as it is, one series.
    Series within an entity: by the signals' plot order, then the table's."""
    grouped: dict[str, list[tuple[int, signals.SeriesSpec]]] = {}
    order: list[tuple[str, int | None]] = []  # (entity, the channel's position when it is its own entity)
    for j, path in enumerate(channels.paths):
        spec = signals.series_spec(path)
        if spec is None:
            order.append((path, j))
            continue
        if spec.entity not in grouped:
            grouped[spec.entity] = []
            order.append((spec.entity, None))
        grouped[spec.entity].append((j, spec))
    out: list[EntityLayout] = []
    for entity, own in order:
        if own is not None:
            out.append(EntityLayout(entity, (entity,), (own,), (entity,), 1.0, True, (None,), (1.5,)))
            continue
        members = sorted(grouped[entity], key=lambda m: m[1].rank)
        specs = [sp for _, sp in members]
        out.append(EntityLayout(
            entity=entity,
            channels=tuple(channels.paths[j] for j, _ in members),
            indices=tuple(j for j, _ in members),
            names=tuple(sp.name for sp in specs),
            scale=specs[0].scale,
            per_cycle=specs[0].per_cycle,
            colors=tuple(sp.color for sp in specs),
            widths=tuple(sp.width for sp in specs),
        ))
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

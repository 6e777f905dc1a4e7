"""The table of telemetry signals: one entry per recorded channel, and everything derived from it.

Each :class:`Signal` names its path (``coarse/position_m``), unit and meaning, the stages that have
it, how it is read from one cycle's control output (an expression over the fields of a
:class:`CycleRecord`), and how it is shown: the recorded entity it is a series of (one entity per
plotted quantity, in the plot's unit), its legend, colour and width, and the blueprint view
(:class:`View`) that plots that entity. Derived from :data:`SIGNALS`:

- the producers' schema, :func:`standard_channels` (the table's order);
- the daemon's row: :func:`compile_row_writer` turns the per-cycle signals into one generated
  function of straight-line stores (no lookups, no allocation), :func:`write_constants` writes the
  constant ones (limits) once;
- the simulator's table, :func:`offline_table` (the same expressions over whole-run arrays);
- the Rerun layout (:func:`rmtc_hil.edge.telemetry.layout.rerun_layout`) and the default blueprint
  (:func:`rmtc_hil.edge.telemetry.rerun_sink.default_blueprint`, through :func:`view_contents`);
- the tables of docs/telemetry.md, :func:`render_markdown` (``python tools/telemetry_docs.py``
  rewrites them; a test checks the file).

Adding a signal: one :class:`Signal` entry here (and, when its value is not in the record yet, the
value to the control output that fills it), then regenerate the docs. See docs/telemetry.md.

An expression is a small arithmetic one (``ref_m - y1_m``, ``coarse.psi_hat_v``,
``-limits.coarse.u_max_v``): record fields, the law outputs' fields (``coarse.<field>``,
``fine.<field>``), the supervisor's limits (``limits.coarse.<key>``, ``limits.fine.<key>``: the keys
of :class:`~rmtc_hil.core.limits.CoarseLimits` / ``FineLimits``; a key that may be null only in a
constant signal, ``limits.fine`` only in a dual-stage one), numbers,
``+ - * /`` and parentheses; anything else is refused when the table is checked (at import).
Adding a limit: its key in core/limits.py, the supervisor's use of it in core/safety.py, and its
line here (three files). A signal whose
expression reads a field that is None this cycle is not written: the daemon's row keeps its last
value (the law outputs while the law is not stepped, the latency before the first one), the
simulator's column is NaN (what it does not have: loop timing, the fine velocity estimate).
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import math
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import CodeType, SimpleNamespace
from typing import Any

import numpy as np

from rmtc_hil.core.limits import CoarseLimits, FineLimits
from rmtc_hil.edge.telemetry.channels import DROPPED_PATH, Channels, check_path
from rmtc_hil.errors import TelemetryError

RGBA = tuple[int, int, int, int]
#: a float (the daemon: one cycle) or an array of shape (n,) (the simulator: a whole run)
Value = Any

# --------------------------------------------------------------------------------------------
# What a signal is read from


def _doc(live: str, offline: str) -> dict[str, str]:
    return {"live": live, "offline": offline}


@dataclass(slots=True)
class CycleRecord:
    """One cycle's control output, what every signal is read from (its fields are the names an
    expression may use). The daemon keeps one and refills it every cycle with floats; the
    simulator fills one with whole-run arrays. None: not available (the signal is not written)."""

    y1_m: Value = field(default=0.0, metadata=_doc(
        "coarse position read this cycle", "true coarse position (single stage: the stage's)"))
    y2_m: Value = field(default=0.0, metadata=_doc(
        "fine position read this cycle (relative to the coarse stage; 0 single stage)", "true fine position"))
    y_m: Value = field(default=0.0, metadata=_doc("end point y1 + y2", "true end point"))
    ref_m: Value = field(default=0.0, metadata=_doc(
        "the reference (MTT) at the measurement's sample instant (y_d(t) when the drive reports no sample age)",
        "the MTT y_d(t)"))
    u1_v: Value = field(default=0.0, metadata=_doc(
        "coarse effort sent this cycle (after the supervisor)", "coarse effort computed"))
    u2_v: Value = field(default=0.0, metadata=_doc("fine effort sent this cycle", "fine effort computed"))
    coarse: Any = field(default=None, metadata=_doc(
        "the coarse law's output (`ControlOutput`); None while the law is not stepped",
        "the coarse law's recorded parts"))
    fine: Any = field(default=None, metadata=_doc(
        "the fine law's output; None while not stepped (and single stage)",
        "the fine law's recorded parts (no `velocity_mps`; `u_ff_v` = 0)"))
    lateness_s: Value = field(default=None, metadata=_doc(
        "this cycle's wake-up minus its deadline (the loop's pacer; else the previous cycle's)", "None (NaN)"))
    compute_s: Value = field(default=None, metadata=_doc(
        "the previous cycle's read → compute → write (this one is not over)", "None (NaN)"))
    overruns: Value = field(default=None, metadata=_doc("overrun cycles so far", "None (NaN)"))
    latency_s: Value = field(default=None, metadata=_doc(
        "the last encoder frame received → torque frame sent; None before the first", "None (NaN)"))
    limits: Any = field(default=None, metadata=_doc(
        "the supervisor's limits (`SafetyConfig`): read as `limits.coarse.<key>`, `limits.fine.<key>`",
        "the scenario's saturations and R as a `SafetyConfig`"))


RECORD_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(CycleRecord))
#: the record field holding the supervisor's limits (read as ``limits.<stage>.<key>``)
LIMITS = "limits"
#: the numeric keys of each stage's limits (:mod:`rmtc_hil.core.limits`), what ``limits.<stage>.<key>`` may read
LIMIT_KEYS: dict[str, tuple[str, ...]] = {
    stage: tuple(f.name for f in dataclasses.fields(cls) if f.type in ("float", "float | None", "int"))
    for stage, cls in (("coarse", CoarseLimits), ("fine", FineLimits))
}
#: the limit keys that may be None (no such limit): read only by constant signals
OPTIONAL_LIMIT_KEYS: frozenset[str] = frozenset(
    f.name for cls in (CoarseLimits, FineLimits) for f in dataclasses.fields(cls) if "None" in str(f.type))
#: record fields holding a law's output (read as ``coarse.<field>``)
LAW_OUTPUTS: tuple[str, ...] = ("coarse", "fine")
#: the fields of a law's output (:class:`rmtc_hil.core.controllers.ControlOutput`'s slots; a test
#: checks they agree: importing the controllers here would pull scipy into every sink process)
LAW_FIELDS: dict[str, str] = {
    "u_v": "applied (saturated) input",
    "u_feedback_v": "PD / feedback part",
    "psi_hat_v": "perturbation estimate ψ̂ (RPC / PO)",
    "u_ff_v": "model feed-forward from the MTT",
    "u_nmc_v": "null-motion control input",
    "error_m": "the error the law used (fine stage: e*, clipped to the stroke)",
    "error_rate_mps": "the error rate the law used",
    "velocity_mps": "velocity estimate",
}


def law_values(**values: Value) -> SimpleNamespace:
    """A law output made of the given fields (the simulator's recorded parts); the others are absent."""
    unknown = sorted(set(values) - set(LAW_FIELDS))
    if unknown:
        raise TelemetryError(f"law output fields {unknown}: expected some of {sorted(LAW_FIELDS)}")
    return SimpleNamespace(**values)


# --------------------------------------------------------------------------------------------
# The table


@dataclass(frozen=True)
class View:
    """One time-series panel of the default blueprint. Its entities are those of the signals that
    name it (see :func:`view_contents`), then ``also`` (entities the sink writes itself)."""

    key: str
    title: str
    row: int  #: 0 top, 1 middle, 2 bottom (beside the event log and the run metadata)
    legend: str = "RightBottom"  #: the legend's corner (``rerun.blueprint.Corner2D`` member name)
    also: tuple[str, ...] = ()


@dataclass(frozen=True)
class Signal:
    """One recorded channel: one float64 per cycle in SI units, and how it is read and shown."""

    path: str
    unit: str  #: SI unit of the channel ("1" for a count)
    description: str
    value: str  #: expression over :class:`CycleRecord` fields: what the daemon (and the simulator) records
    entity: str  #: the recorded entity this channel is one series of (one per plotted quantity)
    legend: str  #: series name; ``{stage}`` = the path's stage ("coarse", "fine", "end point")
    scale: float = 1.0  #: recorded value = SI value × scale (the entity's unit: mm 1e3, µm/µs 1e6)
    view: str | None = None  #: :attr:`View.key` of the panel plotting the entity; None: recorded, not plotted
    dual_only: bool = False  #: only the dual stage has it
    constant: bool = False  #: the same all run (a limit): written once, recorded at each batch's ends
    offline: str | None = None  #: the simulator's expression where it differs from ``value``
    color: RGBA | None = None  #: None: the stage's colour
    width: float = 1.5
    plot_order: int = 0  #: lower first in the entity's series (drawn underneath) and in the view; ties: table order

    @property
    def leaf(self) -> str:
        """The last component of :attr:`path` (``coarse/position_m`` → ``position_m``)."""
        return self.path.rpartition("/")[2]

    @property
    def legend_name(self) -> str:
        """The legend with ``{stage}`` filled in."""
        return self.legend.replace("{stage}", stage_label(self.path.rpartition("/")[0]))

    @property
    def offline_value(self) -> str:
        """The simulator's expression: :attr:`offline` if given, else :attr:`value`."""
        return self.offline if self.offline is not None else self.value


_RED: RGBA = (220, 40, 40, 255)
_GREY: RGBA = (160, 160, 160, 255)
_WHITE: RGBA = (235, 235, 235, 255)
_BLUE: RGBA = (90, 140, 255, 255)
_ORANGE: RGBA = (255, 150, 40, 255)
_GREEN: RGBA = (80, 200, 120, 255)
_PURPLE: RGBA = (180, 110, 255, 255)
_YELLOW: RGBA = (240, 200, 40, 255)
#: the colour of a series whose signal has none, by its stage (the last component of its parent)
STAGE_COLORS: dict[str, RGBA] = {"endpoint": (0, 200, 255, 255), "coarse": (90, 140, 255, 255),
                                 "fine": (255, 110, 200, 255)}

VIEWS: tuple[View, ...] = (
    View("endpoint", "End point (mm): MTT and measured", 0),
    View("error", "Tracking error (µm)", 0),
    View("stroke", "Fine stroke (µm) against ±R", 0, "RightTop"),
    View("coarse_effort", "Coarse control effort (V)", 1, "RightTop"),
    View("fine_effort", "Fine control effort (V)", 1, "RightTop"),
    View("timing", "Loop timing (µs)", 1, "RightTop"),
    View("velocity", "Coarse velocity (m/s) against its limit", 2, "RightTop"),
    View("counters", "Overruns, dropped samples", 2, "LeftTop", also=(DROPPED_PATH,)),
)


# Per stage: what the law sends and its parts ("coarse/effort_v"), the position against its
# reference ("…/position_mm", the MTT drawn thin under the measurement), the error in µm.
# fine/reference_m and fine/error_m are the daemon's end-point view (MTT − y1, MTT − y); the
# simulator records the fine law's own clipped error e* there (``offline``).
SIGNALS: tuple[Signal, ...] = (
    Signal("coarse/position_m", "m", "coarse stage position", "y1_m",
           "coarse/position_mm", "{stage} measured", 1e3),
    Signal("coarse/reference_m", "m", "the coarse stage's minimum-time trajectory (MTT) value", "ref_m",
           "coarse/position_mm", "{stage} MTT", 1e3, color=_GREY, width=1.0, plot_order=-1),
    Signal("coarse/error_m", "m", "reference_m − position_m", "ref_m - y1_m",
           "coarse/error_um", "{stage} error", 1e6, view="error"),
    Signal("coarse/velocity_mps", "m/s", "velocity estimate (the law's)", "coarse.velocity_mps",
           "coarse/velocity_mps", "{stage} velocity", view="velocity"),
    Signal("coarse/velocity_limit_pos_mps", "m/s", "+ velocity limit (overspeed trip)",
           "limits.coarse.max_velocity_mps",
           "coarse/velocity_limit_mps", "+v_max", view="velocity", constant=True, color=_RED, width=1.0),
    Signal("coarse/velocity_limit_neg_mps", "m/s", "− velocity limit (overspeed trip)",
           "-limits.coarse.max_velocity_mps",
           "coarse/velocity_limit_mps", "−v_max", view="velocity", constant=True, color=_RED, width=1.0),
    Signal("coarse/u_v", "V", "total control effort (saturated: what is sent)", "u1_v",
           "coarse/effort_v", "u (sent)", view="coarse_effort", color=_WHITE, width=2.0),
    Signal("coarse/u_feedback_v", "V", "PD / feedback part", "coarse.u_feedback_v",
           "coarse/effort_v", "PD", view="coarse_effort", color=_BLUE, width=1.2),
    Signal("coarse/psi_hat_v", "V", "perturbation estimate ψ̂ (RPC / PO)", "coarse.psi_hat_v",
           "coarse/effort_v", "ψ̂", view="coarse_effort", color=_ORANGE, width=1.2),
    Signal("coarse/u_ff_v", "V", "model feed-forward from the MTT", "coarse.u_ff_v",
           "coarse/effort_v", "u_ff", view="coarse_effort", color=_GREEN, width=1.2),
    Signal("coarse/u_nmc_v", "V", "null-motion control (NMC) input", "coarse.u_nmc_v",
           "coarse/effort_v", "NMC", view="coarse_effort", color=_PURPLE, width=1.2),
    Signal("coarse/u_limit_pos_v", "V", "+ saturation limit", "limits.coarse.u_max_v",
           "coarse/u_limit_v", "+u_max", view="coarse_effort", constant=True, color=_RED, width=1.0),
    Signal("coarse/u_limit_neg_v", "V", "− saturation limit", "-limits.coarse.u_max_v",
           "coarse/u_limit_v", "−u_max", view="coarse_effort", constant=True, color=_RED, width=1.0),
    Signal("fine/position_m", "m", "fine stage position (relative to the coarse stage)", "y2_m",
           "fine/position_mm", "{stage} measured", 1e3, dual_only=True),
    Signal("fine/reference_m", "m", "MTT − coarse position: what the fine stage must make up", "ref_m - y1_m",
           "fine/position_mm", "{stage} MTT", 1e3, dual_only=True, offline="y2_m + fine.error_m", color=_GREY,
           width=1.0, plot_order=-1),
    Signal("fine/error_m", "m", "reference_m − position_m (live: = endpoint/error_m; offline: the fine law's e*)",
           "ref_m - y_m", "fine/error_um", "{stage} error", 1e6, dual_only=True, offline="fine.error_m"),
    Signal("fine/velocity_mps", "m/s", "velocity estimate (the law's)", "fine.velocity_mps",
           "fine/velocity_mps", "{stage} velocity", dual_only=True),
    Signal("fine/u_v", "V", "total control effort (saturated: what is sent)", "u2_v",
           "fine/effort_v", "u (sent)", view="fine_effort", dual_only=True, color=_WHITE, width=2.0),
    Signal("fine/u_feedback_v", "V", "PD / feedback part", "fine.u_feedback_v",
           "fine/effort_v", "PD", view="fine_effort", dual_only=True, color=_BLUE, width=1.2),
    Signal("fine/psi_hat_v", "V", "perturbation estimate ψ̂ (RPC / PO)", "fine.psi_hat_v",
           "fine/effort_v", "ψ̂", view="fine_effort", dual_only=True, color=_ORANGE, width=1.2),
    Signal("fine/u_ff_v", "V", "model feed-forward", "fine.u_ff_v",
           "fine/effort_v", "u_ff", view="fine_effort", dual_only=True, color=_GREEN, width=1.2),
    Signal("fine/u_nmc_v", "V", "null-motion control (NMC) input", "fine.u_nmc_v",
           "fine/effort_v", "NMC", view="fine_effort", dual_only=True, color=_PURPLE, width=1.2),
    Signal("fine/u_limit_pos_v", "V", "+ saturation limit", "limits.fine.u_max_v",
           "fine/u_limit_v", "+u_max", view="fine_effort", dual_only=True, constant=True, color=_RED, width=1.0),
    Signal("fine/u_limit_neg_v", "V", "− saturation limit", "-limits.fine.u_max_v",
           "fine/u_limit_v", "−u_max", view="fine_effort", dual_only=True, constant=True, color=_RED, width=1.0),
    Signal("fine/stroke_m", "m", "fine stage relative displacement", "y2_m",
           "fine/stroke_um", "stroke", 1e6, view="stroke", dual_only=True),
    Signal("fine/stroke_limit_pos_m", "m", "+R", "limits.fine.range_m",
           "fine/stroke_limit_um", "+R", 1e6, view="stroke", dual_only=True, constant=True, color=_RED, width=1.0),
    Signal("fine/stroke_limit_neg_m", "m", "−R", "-limits.fine.range_m",
           "fine/stroke_limit_um", "−R", 1e6, view="stroke", dual_only=True, constant=True, color=_RED, width=1.0),
    Signal("endpoint/position_m", "m", "end point y1 + y2", "y_m",
           "endpoint/position_mm", "{stage} measured", 1e3, view="endpoint"),
    Signal("endpoint/reference_m", "m", "the MTT", "ref_m",
           "endpoint/position_mm", "{stage} MTT", 1e3, view="endpoint", color=_GREY, width=1.0, plot_order=-1),
    Signal("endpoint/error_m", "m", "reference_m − position_m", "ref_m - y_m",
           "endpoint/error_um", "{stage} error", 1e6, view="error", plot_order=-1),
    Signal("loop/lateness_s", "s", "wake-up time minus the cycle's absolute deadline", "lateness_s",
           "loop/timing_us", "lateness", 1e6, view="timing", color=_YELLOW, width=1.2),
    Signal("loop/compute_s", "s", "read → compute → write of the previous cycle", "compute_s",
           "loop/timing_us", "compute", 1e6, view="timing", color=_GREEN, width=1.2),
    Signal("loop/overruns", "count", "cumulative count of overrun cycles", "overruns",
           "loop/overruns", "overruns", view="counters", color=_YELLOW, width=1.2),
    Signal("loop/latency_s", "s", "encoder frame received → torque frame sent", "latency_s",
           "loop/timing_us", "latency", 1e6, view="timing", color=_BLUE, width=1.2),
)


# --------------------------------------------------------------------------------------------
# Expressions


@dataclass(frozen=True)
class _Expr:
    text: str  #: as written in the table
    source: str  #: normalised (``ast.unparse``): what the generated row writer contains
    code: CodeType
    names: tuple[str, ...]  #: record fields it reads
    attrs: tuple[tuple[str, str], ...]  #: (law output, field) it reads
    limits: tuple[tuple[str, str], ...] = ()  #: (stage, key) of the supervisor's limits it reads


_BINOPS = (ast.Add, ast.Sub, ast.Mult, ast.Div)
_UNARY = (ast.USub, ast.UAdd)


@functools.cache
def parse_expression(text: str) -> _Expr:
    """Check an expression against the record and compile it (TelemetryError naming what is wrong)."""
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise TelemetryError(f"signal expression {text!r}: {exc.msg}") from None
    names: list[str] = []
    attrs: list[tuple[str, str]] = []
    limits: list[tuple[str, str]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.BinOp) and isinstance(node.op, _BINOPS):
            visit(node.left)
            visit(node.right)
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, _UNARY):
            visit(node.operand)
        elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
            pass
        elif isinstance(node, ast.Name):
            if node.id not in RECORD_FIELDS or node.id in LAW_OUTPUTS:
                hint = f"a field of {'/'.join(LAW_OUTPUTS)}" if node.id in LAW_OUTPUTS else "a record field"
                raise TelemetryError(f"signal expression {text!r}: {node.id!r} is not {hint} "
                                     f"(record fields: {', '.join(f for f in RECORD_FIELDS if f not in LAW_OUTPUTS)})")
            if node.id not in names:
                names.append(node.id)
        elif (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute)
              and isinstance(node.value.value, ast.Name) and node.value.value.id == LIMITS):
            stage, key = node.value.attr, node.attr
            if key not in LIMIT_KEYS.get(stage, ()):
                raise TelemetryError(f"signal expression {text!r}: {LIMITS}.{stage}.{key} is not a limit "
                                     f"(limits.coarse.*: {', '.join(LIMIT_KEYS['coarse'])}; "
                                     f"limits.fine.*: {', '.join(LIMIT_KEYS['fine'])})")
            if LIMITS not in names:
                names.append(LIMITS)
            if (stage, key) not in limits:
                limits.append((stage, key))
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in LAW_OUTPUTS:
            if node.attr not in LAW_FIELDS:
                raise TelemetryError(f"signal expression {text!r}: {node.attr!r} is not a law output field "
                                     f"({', '.join(LAW_FIELDS)})")
            if node.value.id not in names:
                names.append(node.value.id)
            if (node.value.id, node.attr) not in attrs:
                attrs.append((node.value.id, node.attr))
        else:
            raise TelemetryError(f"signal expression {text!r}: only record fields, law output fields, numbers, "
                                 f"+ - * / and parentheses, not {ast.unparse(node)!r}")

    visit(tree.body)
    if not names:
        raise TelemetryError(f"signal expression {text!r}: reads nothing from the record")
    return _Expr(text, ast.unparse(tree.body), compile(tree, f"<signal {text}>", "eval"), tuple(names),
                 tuple(attrs), tuple(limits))


def _evaluate(expr: _Expr, rec: CycleRecord) -> Value | None:
    """The expression's value for ``rec``, or None when a field it reads is None (or absent)."""
    env: dict[str, Any] = {}
    for name in expr.names:
        v = getattr(rec, name)
        if v is None:
            return None
        env[name] = v
    for obj, attr in expr.attrs:
        if getattr(env[obj], attr, None) is None:
            return None
    for stage, key in expr.limits:  # a single stage has no limits.fine; a limit may be unset (None)
        if getattr(getattr(env[LIMITS], stage, None), key, None) is None:
            return None
    return eval(expr.code, {"__builtins__": {}}, env)


# --------------------------------------------------------------------------------------------
# Checking the table


def check_table(signals: Sequence[Signal], views: Sequence[View] | None = None) -> tuple[Signal, ...]:
    """``signals`` as a tuple, or a TelemetryError naming the first problem: paths, expressions,
    and the agreement of every entity's signals (scale, constancy, view, stages)."""
    views = VIEWS if views is None else views
    keys = {v.key for v in views}
    seen: set[str] = set()
    by_entity: dict[str, Signal] = {}
    for s in signals:
        check_path(s.path)
        check_path(s.entity)
        if s.path in seen:
            raise TelemetryError(f"signal {s.path}: listed twice")
        seen.add(s.path)
        for text in (s.value, s.offline):
            for stage, key in parse_expression(text).limits if text is not None else ():
                if stage == "fine" and not s.dual_only:
                    raise TelemetryError(f"signal {s.path}: reads limits.fine.{key}, so it must be dual_only=True "
                                         "(a single stage has no fine limits)")
                if not s.constant and key in OPTIONAL_LIMIT_KEYS:
                    raise TelemetryError(f"signal {s.path}: limits.{stage}.{key} may be null, so only a constant "
                                         "signal may read it (a per-cycle store cannot skip it)")
        if s.view is not None and s.view not in keys:
            raise TelemetryError(f"signal {s.path}: no view {s.view!r} (views: {', '.join(sorted(keys))})")
        if not (s.scale > 0 and math.isfinite(s.scale)):
            raise TelemetryError(f"signal {s.path}: scale {s.scale} is not a positive number")
        first = by_entity.setdefault(s.entity, s)
        for attr in ("scale", "constant", "view", "dual_only"):
            if getattr(first, attr) != getattr(s, attr):
                raise TelemetryError(f"signal {s.path}: {attr} {getattr(s, attr)!r} differs from "
                                     f"{first.path}'s {getattr(first, attr)!r} (both in entity {s.entity})")
        if s.entity.rpartition("/")[0] != s.path.rpartition("/")[0]:
            raise TelemetryError(f"signal {s.path}: entity {s.entity} is not beside it")
    return tuple(signals)


check_table(SIGNALS)


# --------------------------------------------------------------------------------------------
# Derived: schema, layout specs, blueprint views


def signals_for(dual: bool) -> tuple[Signal, ...]:
    """The signals a single- or dual-stage producer records, in the table's order."""
    return tuple(s for s in SIGNALS if dual or not s.dual_only)


def standard_channels(dual: bool) -> Channels:
    """The standard schema (the table's order): coarse stage (+ fine stage and its stroke when
    ``dual``), end point, loop timing."""
    return Channels(tuple(s.path for s in signals_for(dual)))


def stage_label(parent: str) -> str:
    """What ``{stage}`` stands for in a legend: the parent's last component (end point for endpoint)."""
    stage = parent.rpartition("/")[2]
    return "end point" if stage == "endpoint" else stage


@dataclass(frozen=True)
class SeriesSpec:
    """How one channel is recorded: as a series of ``entity`` (see :func:`series_spec`)."""

    entity: str
    rank: tuple[int, int]  #: order within the entity: (plot_order, table position)
    name: str
    scale: float
    per_cycle: bool
    color: RGBA | None
    width: float


def series_spec(path: str) -> SeriesSpec | None:
    """How ``path`` is recorded: the table's entry for it, else the first entry with the same leaf
    placed under the path's parent (``emulator/coarse/u_v`` → ``emulator/coarse/effort_v``), else
    None (an entity of its own)."""
    parent, _, leaf = path.rpartition("/")
    found = next(((i, s) for i, s in enumerate(SIGNALS) if s.path == path), None)
    if found is None:
        found = next(((i, s) for i, s in enumerate(SIGNALS) if s.leaf == leaf), None)
    if found is None:
        return None
    i, s = found
    entity_leaf = s.entity.rpartition("/")[2]
    color = s.color if s.color is not None else STAGE_COLORS.get(parent.rpartition("/")[2])
    return SeriesSpec(entity=f"{parent}/{entity_leaf}" if parent else entity_leaf, rank=(s.plot_order, i),
                      name=s.legend.replace("{stage}", stage_label(parent)), scale=s.scale, per_cycle=not s.constant,
                      color=color, width=s.width)


def view_contents(view: View, have: Iterable[str]) -> list[str]:
    """The entities ``view`` plots that are among ``have``: its signals' entities by (plot_order,
    table order), then :attr:`View.also`."""
    present = set(have)
    ranked: dict[str, tuple[int, int]] = {}
    for i, s in enumerate(SIGNALS):
        if s.view == view.key:
            r = (s.plot_order, i)
            ranked[s.entity] = min(ranked.get(s.entity, r), r)
    order = sorted(ranked, key=lambda e: ranked[e])
    return [e for e in (*order, *view.also) if e in present]


# --------------------------------------------------------------------------------------------
# Producers: the daemon's row, the simulator's table


RowWriter = Callable[[Any, CycleRecord], None]


def row_writer_source(channels: Channels) -> str:
    """The Python source of :func:`compile_row_writer`'s function for ``channels``."""
    by_path = {s.path: s for s in SIGNALS}
    blocks: dict[tuple[str, ...], list[str]] = {}
    used: list[str] = []
    for j, path in enumerate(channels.paths):
        s = by_path.get(path)
        if s is None or s.constant:
            continue
        e = parse_expression(s.value)
        guard = tuple(n for n in e.names if _may_be_none(n))
        blocks.setdefault(guard, []).append(f"m[{j}] = {e.source}")
        used.extend(n for n in e.names if n not in used)
    lines = ["def write_row(m, c):"]
    lines += [f"    {n} = c.{n}" for n in used]
    for guard, stores in blocks.items():
        if guard:
            lines.append("    if " + " and ".join(f"{n} is not None" for n in guard) + ":")
            lines += [f"        {st}" for st in stores]
        else:
            lines += [f"    {st}" for st in stores]
    if len(lines) == 1:
        lines.append("    pass")
    return "\n".join(lines) + "\n"


def _may_be_none(name: str) -> bool:
    f = next(f for f in dataclasses.fields(CycleRecord) if f.name == name)
    return f.default is None


def compile_row_writer(channels: Channels) -> RowWriter:
    """``write_row(m, rec)``: stores every per-cycle signal of ``channels`` from ``rec`` into ``m``
    (a float64 buffer laid out as ``channels``: the row, or a memoryview of it) — one generated
    function of straight-line stores, guarded where a field may be None. Constant signals are left
    to :func:`write_constants`; channels outside the table are not touched."""
    namespace: dict[str, Any] = {}
    exec(compile(row_writer_source(channels), "<telemetry row writer>", "exec"), {"__builtins__": {}}, namespace)
    writer: RowWriter = namespace["write_row"]
    return writer


def signal_values(channels: Channels, rec: CycleRecord, *, offline: bool = False,
                  constant: bool | None = None) -> Iterator[tuple[int, Value]]:
    """(position in ``channels``, value) of every table signal of ``channels`` that ``rec`` gives a
    value (``offline``: the simulator's expressions; ``constant``: only those that are / are not)."""
    by_path = {s.path: s for s in SIGNALS}
    for j, path in enumerate(channels.paths):
        s = by_path.get(path)
        if s is None or (constant is not None and s.constant is not constant):
            continue
        v = _evaluate(parse_expression(s.offline_value if offline else s.value), rec)
        if v is not None:
            yield j, v


def write_constants(row: Any, channels: Channels, rec: CycleRecord) -> None:
    """Store the constant signals (limits) once; one that ``rec`` has no value for (a limit that is
    not set) is NaN, a gap in the plot, never a line at 0."""
    constant = {s.path for s in SIGNALS if s.constant}
    for j, path in enumerate(channels.paths):
        if path in constant:
            row[j] = math.nan
    for j, v in signal_values(channels, rec, constant=True):
        row[j] = v


def offline_table(channels: Channels, rec: CycleRecord, n: int) -> np.ndarray:
    """(n, channels) float64: every signal of ``channels`` from a record of whole-run arrays (the
    simulator's expressions); NaN where the record has no value."""
    table = np.full((n, len(channels.paths)), np.nan)
    for j, v in signal_values(channels, rec, offline=True):
        table[:, j] = v
    return table


# --------------------------------------------------------------------------------------------
# docs/telemetry.md

BEGIN_MARK = ("<!-- signals: generated from rmtc_hil/edge/telemetry/signals.py by `python tools/telemetry_docs.py`; "
              "edit the table there, not here -->")
END_MARK = "<!-- signals: end -->"


def _md(text: str) -> str:
    return text.replace("|", "\\|")


_UNIT_OF_SCALE = {("m", 1e3): "mm", ("m", 1e6): "µm", ("s", 1e6): "µs"}


def plot_unit(s: Signal) -> str:
    """The unit of the recorded series (the SI unit × :attr:`Signal.scale`)."""
    if s.scale == 1.0:
        return s.unit
    return _UNIT_OF_SCALE.get((s.unit, s.scale), f"{s.unit} ×{s.scale:g}")


def render_markdown() -> str:
    """The generated part of docs/telemetry.md: the signals, the recorded entities, the views and
    the record's fields."""
    views = {v.key: v for v in VIEWS}
    out = [BEGIN_MARK, "", "### Signals (`SIGNALS`)", "",
           "One float64 per signal per cycle, in SI units, in this order (`standard_channels(dual)`; the "
           "single stage has the rows not marked dual). *live*: what the daemon records (an expression over "
           "the record below), *offline*: the simulator's, where it differs.", "",
           "| channel | unit | stages | meaning | live | offline | recorded as | rows |",
           "|---|---|---|---|---|---|---|---|"]
    for s in SIGNALS:
        rows = "first and last cycle of each batch" if s.constant else "every cycle"
        off = f"`{s.offline}`" if s.offline is not None else "same"
        out.append(f"| `{s.path}` | {s.unit} | {'dual' if s.dual_only else 'single, dual'} | "
                   f"{_md(s.description)} | `{_md(s.value)}` | {off} | `{s.entity}` ({plot_unit(s)}): "
                   f"{_md(s.legend_name)} | {rows} |")
    out += ["", "### Recorded entities", "",
            "One Rerun entity per plotted quantity, one series per channel, in the plot's unit (`rerun_layout`); "
            "`read_rrd` maps each series back to its channel in SI units through the stored layout.", "",
            "| entity | series (legend, in order) | unit | rows | view |", "|---|---|---|---|---|"]
    entities: dict[str, list[Signal]] = {}
    for s in SIGNALS:
        entities.setdefault(s.entity, []).append(s)
    for entity, sigs in entities.items():
        first = sigs[0]
        members = sorted(sigs, key=lambda s: (s.plot_order, SIGNALS.index(s)))
        names = ", ".join(f"{_md(s.legend_name)} (`{s.leaf}`)" for s in members)
        unit = plot_unit(first)
        rows = "first and last cycle of each batch" if first.constant else "every cycle"
        view = _md(views[first.view].title) if first.view is not None else "—"
        out.append(f"| `{entity}`{' (dual)' if first.dual_only else ''} | {names} | {unit} | {rows} | {view} |")
    out.append(f"| `{DROPPED_PATH}` (the sink's own) | samples dropped, events dropped | count | last cycle of "
               f"each batch | {_md(next(v.title for v in VIEWS if DROPPED_PATH in v.also))} |")
    out += ["", "### Default blueprint views", "",
            "Three rows; a view lists only the entities a recording has (none: the view is left out). The "
            "bottom row ends with the event log and the run metadata.", "",
            "| row | view | entities | legend |", "|---|---|---|---|"]
    every = [*entities, DROPPED_PATH]
    for v in VIEWS:
        contents = ", ".join(f"`{e}`" for e in view_contents(v, every))
        out.append(f"| {('top', 'middle', 'bottom')[v.row]} | {_md(v.title)} | {contents} | {v.legend} |")
    out += ["", "### The record (`CycleRecord`)", "",
            "What the expressions read. The daemon refills one every cycle (`Daemon._log`), the simulator "
            "builds one of whole-run arrays (`app/simulate.py`, `telemetry_table`). A field that is None "
            "leaves its signals unwritten: the daemon's row keeps the last value, the simulator's column is NaN.",
            "", "| field | live (daemon) | offline (simulator) |", "|---|---|---|"]
    for f in dataclasses.fields(CycleRecord):
        name = f"`{f.name}.<field>`" if f.name in LAW_OUTPUTS else f"`{f.name}`"
        out.append(f"| {name} | {_md(f.metadata['live'])} | {_md(f.metadata['offline'])} |")
    out += ["", "Law output fields (`ControlOutput`): " + "; ".join(f"`{k}` {v}" for k, v in LAW_FIELDS.items())
            + ".", "", END_MARK]
    return "\n".join(out) + "\n"


_BLOCK = re.compile(re.escape(BEGIN_MARK) + r".*?" + re.escape(END_MARK) + r"\n", re.S)


def generated_block(text: str) -> str | None:
    """The generated part of a document's text (None: it has none)."""
    m = _BLOCK.search(text)
    return m.group(0) if m else None


def update_document(path: Path) -> bool:
    """Replace the generated part of ``path`` with :func:`render_markdown`; True if it changed."""
    text = path.read_text(encoding="utf-8")
    if generated_block(text) is None:
        raise TelemetryError(f"{path}: no generated signal tables (between {BEGIN_MARK!r} and {END_MARK!r})")
    new = _BLOCK.sub(lambda _m: render_markdown(), text, count=1)
    if new != text:
        path.write_text(new, encoding="utf-8")
    return new != text

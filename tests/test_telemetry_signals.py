"""The signal table (rmtc_hil/edge/telemetry/signals.py): every producer, the layout, the blueprint
and docs/telemetry.md derive from it; adding a signal is one entry."""

from __future__ import annotations

import ast
import dataclasses
import os
import random
from pathlib import Path

os.environ["RERUN_ANALYTICS"] = "0"  # before rerun is imported (via the telemetry package)

import numpy as np
import pytest

from rmtc_hil.app.compose import build_system
from rmtc_hil.app.emulate import emulator_channels
from rmtc_hil.app.simulate import telemetry_table, write_telemetry
from rmtc_hil.config.sim import load_sim_config
from rmtc_hil.config.system import SystemConfig, load_system, packaged_config
from rmtc_hil.core.controllers import ControlOutput
from rmtc_hil.core.limits import CoarseLimits, FineLimits, SafetyConfig
from rmtc_hil.core.sim import run
from rmtc_hil.edge.loop import SimClock
from rmtc_hil.edge.telemetry import (
    Channels,
    CycleRecord,
    MemorySink,
    Signal,
    default_blueprint,
    read_rrd,
    rerun_layout,
    signals,
    standard_channels,
)
from rmtc_hil.errors import TelemetryError

REPO = Path(__file__).resolve().parents[1]
#: a supervisor's limits, as the daemon's record holds them
LIMITS = SafetyConfig(coarse=CoarseLimits(u_max_v=1.3), fine=FineLimits(range_m=5e-4, u_max_v=0.8))
DOC = REPO / "docs" / "telemetry.md"
CASE3 = str(REPO / "configs" / "paper" / "case3.yaml")
DUAL = str(REPO / "configs" / "paper" / "dual_case3.yaml")


def _views(container: object) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for part in getattr(container, "contents", None) or []:
        if hasattr(part, "kind"):
            out.update(_views(part))
        else:
            contents = part.contents
            out[str(part.name)] = [contents] if isinstance(contents, str) else list(contents)
    return out


def test_docs_hold_exactly_the_rendered_tables() -> None:
    block = signals.generated_block(DOC.read_text(encoding="utf-8"))
    assert block is not None, f"{DOC}: the generated signal tables are missing"
    assert block == signals.render_markdown(), f"{DOC} is out of date: run python tools/telemetry_docs.py"


def test_the_schema_is_the_table() -> None:
    assert standard_channels(True).paths == tuple(s.path for s in signals.SIGNALS)
    assert standard_channels(False).paths == tuple(s.path for s in signals.SIGNALS if not s.dual_only)
    assert signals.check_table(signals.SIGNALS) == signals.SIGNALS
    # every layout entity is one of the table's, and every table entity is recorded
    assert {e.entity for e in rerun_layout(standard_channels(True))} == {s.entity for s in signals.SIGNALS}


def test_law_fields_are_the_control_outputs_slots() -> None:
    assert set(signals.LAW_FIELDS) == set(ControlOutput.__slots__)


@pytest.mark.parametrize("text, why", [
    ("__import__('os')", "only record fields"),
    ("y1_m.real", "only record fields"),
    ("coarse", "a field of coarse/fine"),
    ("coarse.nope", "not a law output field"),
    ("nope_m - y1_m", "not a record field"),
    ("y1_m if y2_m else ref_m", "only record fields"),
    ("y1_m ** 2", "only record fields"),
    ("'a'", "only record fields"),
    ("1.0", "reads nothing"),
    ("y1_m -", "signal expression"),
])
def test_bad_expressions_are_refused(text: str, why: str) -> None:
    with pytest.raises(TelemetryError, match=why):
        signals.parse_expression(text)


def test_bad_tables_are_refused() -> None:
    base = signals.SIGNALS
    first = base[0]
    with pytest.raises(TelemetryError, match="listed twice"):
        signals.check_table((*base, first))
    with pytest.raises(TelemetryError, match="scale"):
        signals.check_table((*base, dataclasses.replace(first, path="coarse/x_m", scale=1.0)))
    with pytest.raises(TelemetryError, match="no view"):
        signals.check_table((*base, dataclasses.replace(first, path="coarse/x_m", entity="coarse/x", view="nope")))
    with pytest.raises(TelemetryError, match="not beside it"):
        signals.check_table((*base, dataclasses.replace(first, path="coarse/x_m", entity="fine/x")))
    with pytest.raises(TelemetryError):
        signals.check_table((*base, dataclasses.replace(first, path="coarse/x_m", entity="coarse/x", value="os.x")))


def _random_record(rng: random.Random) -> CycleRecord:
    def law() -> ControlOutput | None:
        if rng.random() < 0.3:
            return None
        o = ControlOutput()
        for f in ControlOutput.__slots__:
            setattr(o, f, rng.uniform(-2.0, 2.0))
        return o

    rec = CycleRecord(coarse=law(), fine=law(), limits=LIMITS,
                      overruns=rng.randrange(100))
    for name in ("y1_m", "y2_m", "y_m", "ref_m", "u1_v", "u2_v"):
        setattr(rec, name, rng.uniform(-1.0, 1.0))
    for name in ("lateness_s", "compute_s", "latency_s"):  # may be None (the latency before the first)
        setattr(rec, name, rng.uniform(0.0, 1e-3) if rng.random() < 0.8 else None)
    return rec


@pytest.mark.parametrize("dual", [True, False], ids=["dual", "single"])
def test_the_generated_row_writer_stores_what_the_expressions_give(dual: bool) -> None:
    ch = standard_channels(dual)
    write = signals.compile_row_writer(ch)
    # straight-line code: no loops, no calls, no lookups but the stores into the row
    tree = ast.parse(signals.row_writer_source(ch))
    assert not any(isinstance(n, ast.For | ast.While | ast.Call | ast.Dict | ast.List) for n in ast.walk(tree))
    assert all(isinstance(n.value, ast.Name) and n.value.id == "m" and isinstance(n.ctx, ast.Store)
               for n in ast.walk(tree) if isinstance(n, ast.Subscript))
    rng = random.Random(7)
    row = np.full(len(ch), 12.5)
    signals.write_constants(row, ch, CycleRecord(limits=LIMITS))
    view = memoryview(row)
    for _ in range(300):
        rec = _random_record(rng)
        expected = row.copy()
        for j, v in signals.signal_values(ch, rec, constant=False):
            expected[j] = v
        write(view, rec)
        assert row.tobytes() == expected.tobytes()
    # the constants: written once, by write_constants only
    for p, v in (("coarse/u_limit_pos_v", 1.3), ("coarse/u_limit_neg_v", -1.3)):
        assert row[ch.index(p)] == v
    if dual:
        assert row[ch.index("fine/stroke_limit_neg_m")] == -5e-4
    # a law output of None leaves its signals as they were (the daemon's HOLD cycles)
    before = row.copy()
    write(view, dataclasses.replace(_random_record(rng), coarse=None))
    for p in ("coarse/psi_hat_v", "coarse/u_feedback_v", "coarse/velocity_mps"):
        assert row[ch.index(p)] == before[ch.index(p)]


def test_channels_outside_the_table_keep_their_entities() -> None:
    """The emulator's channels take the entity, legend, unit and colour of the table's signal with
    the same leaf, under their own parent; other channels are entities of their own."""
    by = {e.entity: e for e in rerun_layout(emulator_channels(("coarse", "fine")))}
    pos = by["emulator/coarse/position_mm"]
    assert pos.channels == ("emulator/coarse/position_m",) and pos.scale == 1e3
    assert pos.names == ("coarse measured",) and pos.colors == (signals.STAGE_COLORS["coarse"],)
    assert by["emulator/fine/effort_v"].names == ("u (sent)",)
    assert by["emulator/fine/velocity_mps"].names == ("fine velocity",)
    assert by["emulator/coarse/friction_v"].channels == ("emulator/coarse/friction_v",)
    # a channel without a parent groups like any other (it used to make empty entities)
    top = rerun_layout(Channels(("position_m", "reference_m")))
    assert [(e.entity, e.channels) for e in top] == [("position_mm", ("reference_m", "position_m"))]


def _daemon_run(channel: str) -> MemorySink:
    cfg: SystemConfig = load_system(packaged_config("demo.yaml"))
    assert cfg.emulator is not None
    em = dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus, channel=channel))
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=channel), emulator=em,
                              script=dataclasses.replace(cfg.script, moves_m=(0.02,)))
    sink = MemorySink(standard_channels(cfg.dual))
    with build_system(cfg, clock=SimClock(), sink=sink, realtime=False, source="test") as system:
        system.daemon.finish_script()
        system.daemon.stop_on_fault = True
        system.run(duration_s=5.0, handle_signals=False)
    return sink


#: two signals a test adds, each by one table entry: one derived from record fields both producers
#: fill (plotted beside the coarse effort), one a law output field nothing recorded so far
HEADROOM = Signal("coarse/u_headroom_v", "V", "distance of the sent effort to +u_max", "limits.coarse.u_max_v - u1_v",
                  "coarse/u_headroom_v", "headroom", view="coarse_effort", color=(255, 255, 0, 255))
ERROR_RATE = Signal("coarse/error_rate_mps", "m/s", "the error rate the coarse law used", "coarse.error_rate_mps",
                    "coarse/error_rate_mps", "{stage} ė")


def test_adding_a_signal_is_one_table_entry(monkeypatch: pytest.MonkeyPatch, virtual_channel: str,
                                            tmp_path: Path) -> None:
    standard = _daemon_run(virtual_channel + "-standard")
    monkeypatch.setattr(signals, "SIGNALS", signals.check_table((*signals.SIGNALS, HEADROOM, ERROR_RATE)))

    # the schema, the layout, the blueprint, the docs
    ch = standard_channels(True)
    assert ch.paths[-2:] == (HEADROOM.path, ERROR_RATE.path) and standard_channels(False).paths[-1] == ERROR_RATE.path
    by = {e.entity: e for e in rerun_layout(ch)}
    assert by["coarse/u_headroom_v"].names == ("headroom",) and by["coarse/error_rate_mps"].names == ("coarse ė",)
    views = _views(default_blueprint(ch).root_container)
    assert views["Coarse control effort (V)"] == ["/coarse/effort_v", "/coarse/u_limit_v", "/coarse/u_headroom_v"]
    assert not any("/coarse/error_rate_mps" in v for v in views.values())  # view=None: recorded, not plotted
    doc = signals.render_markdown()
    assert "| `coarse/u_headroom_v` | V | single, dual | distance of the sent effort to +u_max |" in doc
    assert "`coarse/error_rate_mps` (m/s): coarse ė" in doc

    # the daemon records both, and every other channel exactly as without them
    mem = _daemon_run(virtual_channel + "-extended")
    assert mem.channels.paths == ch.paths and len(mem.k) == len(standard.k) > 100
    for p in standard.channels.paths:
        if not p.startswith("loop/"):  # measured timing
            assert mem.column(p).tobytes() == standard.column(p).tobytes(), p
    np.testing.assert_array_equal(mem.column(HEADROOM.path),
                                  mem.column("coarse/u_limit_pos_v") - mem.column("coarse/u_v"))
    rate = mem.column(ERROR_RATE.path)
    assert np.all(np.isfinite(rate)) and np.max(np.abs(rate)) > 0

    # the simulator: the derived one from its arrays, the law field NaN (it does not record ė)
    for path, dual in ((CASE3, False), (DUAL, True)):
        res = run(load_sim_config(path).scenario, 1)
        sch, _t, table, _meta = telemetry_table(res)
        assert sch.paths == standard_channels(dual).paths
        headroom = table[:, sch.index("coarse/u_limit_pos_v")] - res.series["u"]
        np.testing.assert_array_equal(table[:, sch.index(HEADROOM.path)], headroom)
        assert np.all(np.isnan(table[:, sch.index(ERROR_RATE.path)]))
    rrd = tmp_path / "sim.rrd"  # and through a recording (in-process sink: the layout of this table)
    write_telemetry(res, rrd=str(rrd), viewer=False, connect=None)
    c = read_rrd(rrd)
    assert "coarse/u_headroom_v" in c.entities
    np.testing.assert_array_equal(c.scalars[HEADROOM.path].values, headroom)

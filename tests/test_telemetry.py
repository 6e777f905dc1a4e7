"""Telemetry without Rerun I/O: schema, ring buffer, NullSink, MemorySink, addresses, blueprint."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from rmtc_hil.edge.telemetry import (
    Channels,
    CycleRing,
    EventLevel,
    MemorySink,
    NullSink,
    RecordingTarget,
    SinkKind,
    TelemetrySink,
    default_blueprint,
    drive_event_path,
    log_simulation,
    logged_paths,
    open_sink,
    per_cycle_channels,
    rerun_layout,
    standard_channels,
    viewer_url,
)
from rmtc_hil.errors import RmtcError, TelemetryError

SPEC_STAGE = ("position_m", "reference_m", "error_m", "velocity_mps", "u_v", "u_feedback_v", "psi_hat_v",
              "u_ff_v", "u_nmc_v")


def test_standard_channels_dual_has_the_documented_layout() -> None:
    ch = standard_channels(dual=True)
    for stage in ("coarse", "fine"):
        for name in SPEC_STAGE:
            assert f"{stage}/{name}" in ch.paths
    for p in ("fine/stroke_m", "fine/stroke_limit_pos_m", "fine/stroke_limit_neg_m",
              "endpoint/position_m", "endpoint/reference_m", "endpoint/error_m",
              "loop/lateness_s", "loop/compute_s", "loop/overruns", "loop/latency_s"):
        assert p in ch.paths
    assert len(set(ch.paths)) == len(ch.paths)
    assert [ch.index(p) for p in ch.paths] == list(range(len(ch.paths)))


def test_standard_channels_single_has_no_fine_stage() -> None:
    ch = standard_channels(dual=False)
    assert not any(p.startswith("fine/") for p in ch.paths)
    assert "coarse/u_v" in ch.paths and "endpoint/error_m" in ch.paths


def test_channels_reject_bad_schemas() -> None:
    with pytest.raises(TelemetryError, match="duplicated"):
        Channels(("a/x", "a/x"))
    with pytest.raises(TelemetryError):
        Channels(("/abs",))
    with pytest.raises(TelemetryError):
        Channels(())
    with pytest.raises(TelemetryError, match="not in this schema"):
        standard_channels(True).index("nope/x")
    assert issubclass(TelemetryError, RmtcError) and issubclass(TelemetryError, ValueError)


def test_rerun_layout_groups_each_quantity_into_one_entity() -> None:
    """Every channel in exactly one entity, in plot units; the limits are the only constant ones."""
    ch = standard_channels(True)
    layout = rerun_layout(ch)
    by = {e.entity: e for e in layout}
    assert sorted(c for e in layout for c in e.channels) == sorted(ch.paths)
    eff = by["coarse/effort_v"]
    assert eff.channels == tuple(f"coarse/{x}" for x in ("u_v", "u_feedback_v", "psi_hat_v", "u_ff_v", "u_nmc_v"))
    assert eff.names == ("u (sent)", "PD", "ψ̂", "u_ff", "NMC") and eff.scale == 1.0
    assert [ch.paths[i] for i in eff.indices] == list(eff.channels)
    assert by["endpoint/position_mm"].channels == ("endpoint/reference_m", "endpoint/position_m")
    assert by["endpoint/position_mm"].names == ("end point MTT", "end point measured")
    assert by["endpoint/position_mm"].scale == 1e3 and by["fine/stroke_um"].scale == 1e6
    assert by["loop/timing_us"].channels == ("loop/lateness_s", "loop/compute_s", "loop/latency_s")
    constant = {e.entity for e in layout if not e.per_cycle}
    assert constant == {"coarse/u_limit_v", "coarse/velocity_limit_mps", "fine/u_limit_v", "fine/stroke_limit_um"}
    assert set(per_cycle_channels(ch)) == set(ch.paths) - {c for e in layout if not e.per_cycle for c in e.channels}
    assert len(layout) == 17 and len(ch.paths) == 34  # 34 channels in 17 entities
    lp = logged_paths(ch)
    assert {"endpoint/error_um", "coarse/effort_v", "fine/stroke_um", "telemetry/dropped"} <= set(lp)
    # a channel outside every group is an entity of its own
    odd = rerun_layout(Channels(("x/custom", "coarse/u_v")))
    assert [(e.entity, e.channels) for e in odd] == [("x/custom", ("x/custom",)), ("coarse/effort_v", ("coarse/u_v",))]
    assert drive_event_path("coarse") == "events/drive/coarse"


def test_ring_drops_when_full_and_never_blocks() -> None:
    ring = CycleRing(3, capacity=4)
    v = np.array([1.0, 2.0, 3.0])
    assert all(ring.push(k, k * 10, v * k) for k in range(4))
    assert not ring.push(4, 40, v)
    assert not ring.push(5, 50, v)
    assert ring.dropped == 2 and len(ring) == 4
    b = ring.pop_all()
    assert b is not None
    assert b.k.tolist() == [0, 1, 2, 3] and b.t_ns.tolist() == [0, 10, 20, 30]
    np.testing.assert_array_equal(b.values, np.outer(np.arange(4), v))
    assert ring.pop_all() is None
    # wrap-around keeps order
    for k in range(6, 9):
        ring.push(k, k, v * k)
    b = ring.pop_all()
    assert b is not None and b.k.tolist() == [6, 7, 8]
    np.testing.assert_array_equal(b.values[:, 0], [6.0, 7.0, 8.0])


def test_ring_spsc_threads_lose_nothing_when_capacity_suffices() -> None:
    n = 20_000
    ring = CycleRing(2, capacity=n)
    got: list[np.ndarray] = []
    done = threading.Event()

    def consume() -> None:
        while not done.is_set() or len(ring):
            b = ring.pop_all()
            if b is not None:
                got.append(b.k)

    th = threading.Thread(target=consume)
    th.start()
    v = np.zeros(2)
    for k in range(n):
        v[0] = k
        ring.push(k, k, v)
    done.set()
    th.join()
    assert ring.dropped == 0
    np.testing.assert_array_equal(np.concatenate(got), np.arange(n))


def test_null_sink_counts_and_satisfies_the_protocol() -> None:
    ch = standard_channels(True)
    s = open_sink(SinkKind.NULL, ch)
    assert isinstance(s, NullSink) and isinstance(s, TelemetrySink)
    for k in range(10):
        s.log_cycle(k, k * 1_000_000, np.zeros(len(ch)))
    s.log_event(3, 3_000_000, "events/faults", "x", EventLevel.ERROR)
    s.set_metadata({"a": 1})
    s.flush()
    s.close()
    s.close()
    assert s.cycles == 10 and s.events == 1 and s.dropped == 0 and s.closed


def test_memory_sink_keeps_everything_and_copies_values() -> None:
    ch = standard_channels(True)
    s = open_sink(SinkKind.MEMORY, ch)
    assert isinstance(s, MemorySink) and isinstance(s, TelemetrySink)
    v = np.zeros(len(ch))
    j = ch.index("endpoint/error_m")
    for k in range(3000):  # crosses several growth steps
        v[j] = k * 1e-6
        s.log_cycle(k, 5 + k * 1_000_000, v)  # the same array reused: the sink must copy
    s.log_event(7, 7_000_005, drive_event_path("fine"), "OPERATION_ENABLED", EventLevel.INFO)
    s.set_metadata({"controller": "rmtc"})
    assert s.n_cycles == 3000 and s.dropped == 0
    np.testing.assert_array_equal(s.k, np.arange(3000))
    np.testing.assert_array_equal(s.t_ns, 5 + np.arange(3000) * 1_000_000)
    np.testing.assert_allclose(s.column("endpoint/error_m"), np.arange(3000) * 1e-6)
    assert s.events[0].path == "events/drive/fine" and s.events[0].level is EventLevel.INFO
    assert s.metadata == {"controller": "rmtc"}
    with pytest.raises(TelemetryError, match="shape"):
        s.log_cycle(0, 0, np.zeros(3))


def test_memory_sink_bounded_counts_drops() -> None:
    ch = Channels(("a/x",))
    s = MemorySink(ch, max_cycles=5)
    for k in range(8):
        s.log_cycle(k, k, np.array([float(k)]))
    assert s.n_cycles == 5 and s.dropped == 3
    np.testing.assert_array_equal(s.column("a/x"), [0, 1, 2, 3, 4])


def test_log_simulation_into_memory_sink() -> None:
    ch = standard_channels(False)
    t = np.arange(100) * 1e-3
    table = np.random.default_rng(0).normal(size=(100, len(ch)))
    s = MemorySink(ch)
    log_simulation(s, ch, t, table)
    np.testing.assert_array_equal(s.values, table)
    np.testing.assert_array_equal(s.t_ns, np.round(t * 1e9).astype(np.int64))
    with pytest.raises(TelemetryError, match="shape"):
        log_simulation(s, ch, t, table[:, :3])


@pytest.mark.parametrize(
    ("addr", "url"),
    [
        ("127.0.0.1:9876", "rerun+http://127.0.0.1:9876/proxy"),
        ("localhost:9000", "rerun+http://localhost:9000/proxy"),
        ("[::1]:9876", "rerun+http://[::1]:9876/proxy"),
        ("rerun+http://127.0.0.2:9876/proxy", "rerun+http://127.0.0.2:9876/proxy"),
    ],
)
def test_viewer_url_accepts_loopback(addr: str, url: str) -> None:
    assert viewer_url(addr) == url


@pytest.mark.parametrize(
    "addr", ["192.168.1.5:9876", "10.0.0.1:9876", "example.com:9876", "rerun+http://8.8.8.8:9876/proxy",
             "0.0.0.0:9876", "http://127.0.0.1:9876/proxy"],
)
def test_viewer_url_refuses_non_loopback(addr: str) -> None:
    with pytest.raises(TelemetryError):
        viewer_url(addr)


def test_open_sink_refuses_non_loopback_before_opening_anything(tmp_path: object) -> None:
    with pytest.raises(TelemetryError, match="loopback"):
        open_sink(SinkKind.RERUN, standard_channels(True), RecordingTarget(connect_addr="192.168.0.10:9876"))
    with pytest.raises(TelemetryError, match="at least one"):
        open_sink(SinkKind.RERUN, standard_channels(True))


def _views(container: object) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for part in getattr(container, "contents", None) or []:
        if hasattr(part, "kind"):  # a container
            out.update(_views(part))
        else:
            contents = part.contents
            out[str(part.name)] = [contents] if isinstance(contents, str) else list(contents)
    return out


def test_default_blueprint_shows_the_required_plots() -> None:
    views = _views(default_blueprint(standard_channels(True)).root_container)
    assert views["End point (mm): MTT and measured"] == ["/endpoint/position_mm"]
    # the fine stage's error is the end point's: drawn once
    assert views["Tracking error (µm)"] == ["/endpoint/error_um", "/coarse/error_um"]
    for stage in ("Coarse", "Fine"):
        s = stage.lower()
        assert views[f"{stage} control effort (V)"] == [f"/{s}/effort_v", f"/{s}/u_limit_v"]
    assert views["Fine stroke (µm) against ±R"] == ["/fine/stroke_um", "/fine/stroke_limit_um"]
    assert views["Loop timing (µs)"] == ["/loop/timing_us"]
    assert views["Overruns, dropped samples"] == ["/loop/overruns", "/telemetry/dropped"]
    assert "Events" in views and "Run metadata" in views
    # no series in two plots
    plotted = [c for name, cs in views.items() if name not in ("Events", "Run metadata") for c in cs]
    assert len(plotted) == len(set(plotted))
    single = _views(default_blueprint(standard_channels(False)).root_container)
    assert "Fine control effort (V)" not in single and "Fine stroke (µm) against ±R" not in single
    assert single["Tracking error (µm)"] == ["/endpoint/error_um", "/coarse/error_um"]

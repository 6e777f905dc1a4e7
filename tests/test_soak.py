"""tools/soak.py on a short run: the daemon against the lockstep emulator on a SimClock, random moves."""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]


def _soak() -> ModuleType:
    spec = importlib.util.spec_from_file_location("rmtc_soak", REPO / "tools" / "soak.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["rmtc_soak"] = mod
    spec.loader.exec_module(mod)
    return mod


def _args(**kw: object) -> argparse.Namespace:
    base: dict[str, object] = dict(
        cycles=3000, config=str(REPO / "configs" / "demo.yaml"), sink="memory", ring=512, seed=2,
        range=(-0.02, 0.02), tracemalloc=False, trace_frames=1, progress=False, out=None, clock="sim",
        max_rss_growth_mib=1.0, max_drift_ms=10.0, max_overruns=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_short_soak_is_exact_and_fault_free() -> None:
    soak = _soak()
    out = soak.run(_args())
    assert out["ok"] is True and out["failed"] == []
    assert out["clock"] == "sim" and out["drift"]["judged"] is False  # a simulated clock cannot drift
    growth = out["rss_mib"]["growth_50pct_to_end_mib"]
    assert growth is not None and growth <= 1.0  # judged on the second half of the run
    assert out["cycles"] == 3000 and out["stop_reason"] == "3000 cycles done"
    d = out["drift"]
    assert d["exact"] and d["elapsed_sim_ns"] == 3000 * 1_000_000 and d["overruns"] == 0
    assert d["daemon_cycles"] == d["emulator_cycles"] == 3000 and d["last_k"] == 2999
    assert abs(d["plant_time_error_s"]) < 1e-9
    assert out["moves_completed"] >= 5 and out["moves_settled"] == out["moves_completed"]
    assert out["faults"] == 0 and out["fault"] is None and out["drive_faults"] == []
    assert 0.0 < out["max_following_error_m"] < 50e-6
    assert len(out["rss_mib"]["every_10pct"]) == 10 and out["rss_mib"]["end"] > 0
    assert out["telemetry"]["dropped"] == 3000 - 512  # bounded memory sink: the ring keeps 512 cycles
    assert out["drive_states_after"] == ["disabled", "disabled"]


def test_sim_stamp_follows_the_sim_clock_and_never_decreases() -> None:
    from rmtc_hil.edge.loop import SimClock, SimStamp

    clock = SimClock(start_ns=5_000_000)
    stamp = SimStamp(clock)
    a = stamp()
    assert a >= 5_000_000
    clock.advance(1_000_000)
    b = stamp()
    assert b >= a and b >= 6_000_000
    assert stamp() >= b  # within a cycle: real time passes on top of the cycle's simulated time


def test_a_leak_fails_the_soak(monkeypatch: pytest.MonkeyPatch) -> None:
    """RSS growth is part of pass/fail: 4 KiB of fresh pages kept per cycle (about 6 MiB over the second
    half) fails it. The pages are anonymous mappings, written to: a leak the malloc arena cannot serve
    from memory that earlier tests of this process freed (a bytes() leak could, and then RSS is flat)."""
    import mmap

    soak = _soak()
    kept: list[mmap.mmap] = []
    feed = soak.Soak.feed

    def leaky_feed(self: object) -> None:
        page = mmap.mmap(-1, mmap.PAGESIZE)
        page[0] = 1  # touched: resident
        kept.append(page)
        feed(self)

    monkeypatch.setattr(soak.Soak, "feed", leaky_feed)
    try:
        out = soak.run(_args())
        assert out["ok"] is False and out["failed"] == ["rss growth"], out["failed"]
        # 1500 cycles × one page after the 50 % point ≈ 5.9 MiB with 4 KiB pages
        assert out["rss_mib"]["growth_50pct_to_end_mib"] > 1500 * mmap.PAGESIZE / 2**20 * 0.8
        assert len(kept) == 3000
    finally:
        for page in kept:
            page.close()


def test_wall_clock_soak_measures_drift() -> None:
    """On the wall clock the loop's grid is compared with CLOCK_REALTIME: absolute deadlines keep the
    difference within a period or two whatever the lateness of single cycles."""
    soak = _soak()
    out = soak.run(_args(clock="wall", cycles=1500))
    d = out["drift"]
    assert out["clock"] == "wall" and d["judged"] is True
    assert "drift vs wall clock" not in out["failed"], out
    assert abs(d["wall_minus_grid_ms"]) <= 10.0
    assert out["cycles"] == 1500 and d["daemon_cycles"] == d["emulator_cycles"] == 1500
    assert d["last_k"] == 1499 + d["overruns"]  # skipped deadlines advance the grid, not the count


def test_a_drifting_time_base_fails_the_wall_clock_soak(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop's clock running 2 % slow (a wrong period, a clock that is not real time): over 1500 periods the
    grid falls ≈ 30 ms behind the wall clock, and the soak fails on it."""
    from rmtc_hil.edge import loop as loop_mod

    soak = _soak()
    init = loop_mod.MonotonicClock.__init__

    def slow_init(self: loop_mod.MonotonicClock, *a: object, **kw: object) -> None:
        init(self, *a, **kw)  # type: ignore[arg-type]
        t0 = time.monotonic_ns()
        self._now = lambda: t0 + int((time.monotonic_ns() - t0) * 0.98)  # type: ignore[method-assign]

    monkeypatch.setattr(loop_mod.MonotonicClock, "__init__", slow_init)
    out = soak.run(_args(clock="wall", cycles=1500))
    assert "drift vs wall clock" in out["failed"], out["drift"]
    # 2 % of the grid time between the first and the last cycle: ≈ 30.6 ms for 1499 periods, more when a
    # loaded machine makes the loop skip deadlines (the grid then spans more periods than cycles ran)
    grid_ms = out["drift"]["last_k"] * 1.0
    assert out["drift"]["wall_minus_grid_ms"] == pytest.approx(0.02 / 0.98 * grid_ms, rel=0.25)

"""The fixed-rate loop on a simulated clock: absolute deadlines, skip policy, stats, stop, rt set-up."""

from __future__ import annotations

import logging
import os
import random
import signal
import threading
from collections.abc import Callable

import numpy as np
import pytest

from rmtc_hil.config.daemon import LoopConfig, Pacing, RtConfig
from rmtc_hil.config.loader import build
from rmtc_hil.core.stats import histogram_ns, speed_windows, summarize_ns
from rmtc_hil.edge.loop import (
    FixedRateLoop,
    LoopStats,
    MonotonicClock,
    Pacer,
    SimClock,
    describe_clock,
    measure_floor,
)
from rmtc_hil.edge.rt import RtReport, configure_from, configure_realtime, demote_current_thread
from rmtc_hil.edge.signals import stop_on_signals
from rmtc_hil.errors import ConfigError

P = 1_000_000  # 1 ms


def test_no_drift_over_an_hour_of_simulated_cycles() -> None:
    """3.6 M cycles with random wake-up jitter and compute time: every cycle k runs at exactly
    t0 + k·P + (its own jitter); nothing accumulates, none is skipped."""
    rng = random.Random(1)
    jit = [rng.randrange(0, 300_000) for _ in range(4096)]
    i = [0]

    def jitter() -> int:
        i[0] += 1
        return jit[i[0] & 4095]

    clock = SimClock(start_ns=123_456_789, jitter=jitter)
    t0 = clock.now_ns() + P
    worst = [0, 0]  # max |now - t0 - kP - jitter|, count of k mismatches
    expect_k = [0]

    def cycle(k: int, now_ns: int) -> None:
        err = now_ns - (t0 + k * P) - jit[i[0] & 4095]
        if err != 0 or k != expect_k[0]:
            worst[1] += 1
            worst[0] = max(worst[0], abs(err))
        expect_k[0] += 1
        clock.t_ns += 150_000  # the body's compute time

    n = 3_600_000
    loop = FixedRateLoop(cycle, P, clock)
    res = loop.run(max_cycles=n)
    assert res.cycles == n and res.last_k == n - 1
    assert res.overruns == 0
    assert worst == [0, 0]
    # the last cycle's wake-up is within its jitter of t0 + (n-1)·P: one hour of grid, no drift
    assert loop.pacer is not None
    assert 0 <= loop.pacer.now_ns - (t0 + (n - 1) * P) < 300_000
    assert loop.stats.max_compute_ns == 150_000 and loop.stats.max_late_ns < 300_000


def test_relative_sleep_would_drift_but_pacer_does_not() -> None:
    """The same jitter applied to 'now + period' scheduling drifts by the sum of the jitters."""
    clock = SimClock(jitter=lambda: 1000)
    pacer = Pacer(P, clock, start_ns=0)
    for _ in range(10_000):
        pacer.wait()
    assert pacer.now_ns == 9_999 * P + 1000  # absolute: one jitter
    rel = SimClock(jitter=lambda: 1000)
    t = 0
    for _ in range(10_000):
        t = rel.sleep_until(t + P)
    assert t == 10_000 * P + 10_000 * 1000  # relative: 10 000 jitters (what the pacer avoids)


def test_overrun_skips_missed_deadlines_and_k_tracks_real_time() -> None:
    clock = SimClock(start_ns=0)
    seen: list[tuple[int, int]] = []

    def cycle(k: int, now_ns: int) -> None:
        seen.append((k, now_ns))

    # sleep #5 wakes 3.5 periods late; sleep #9 wakes exactly one period late; #12 0.99 late
    clock.stall_at(5, 3_500_000)
    clock.stall_at(9, 1_000_000)
    clock.stall_at(12, 990_000)
    loop = FixedRateLoop(cycle, P, clock)
    res = loop.run(max_cycles=15, start_ns=P)
    ks = [k for k, _ in seen]
    # cycle 5 woke at 5 + 3.5 ms: deadlines 5, 6, 7 skipped, it runs as k = 8; next is 9 (on time)
    assert ks[:6] == [0, 1, 2, 3, 4, 8]
    assert seen[5][1] == P + 5 * P + 3_500_000
    # every cycle's now is within one period after its own grid time: k is real time
    for k, now in seen:
        assert 0 <= now - (P + k * P) < P
    # sleep #9 (k = 12) one period late: one deadline skipped; sleep #12 0.99 ms late: none
    assert ks[6:9] == [9, 10, 11] and ks[9] == 13
    assert res.overruns == 3 + 1
    assert loop.stats.overrun_episodes == 2
    assert [(e.kind, e.value) for e in loop.events] == [("overrun", 3), ("overrun", 1)]
    assert len(set(ks)) == len(ks) and ks == sorted(ks)  # no catch-up burst, no repeats
    # lateness recorded against the deadline the cycle was woken for (like loop_floor.py)
    assert loop.stats.max_late_ns == 3_500_000


def test_slow_cycle_body_counts_as_overrun_not_burst() -> None:
    clock = SimClock()
    ks: list[int] = []

    def cycle(k: int, now_ns: int) -> None:
        ks.append(k)
        if k == 3:
            clock.advance(2_600_000)  # the body itself took 2.6 periods

    loop = FixedRateLoop(cycle, P, clock)
    res = loop.run(max_cycles=8)
    # cycle 4 was due 1.6 periods before the body of cycle 3 returned: it is skipped, 5 runs late
    assert ks == [0, 1, 2, 3, 5, 6, 7, 8]
    assert res.overruns == 1
    assert loop.stats.max_compute_ns == 2_600_000


def test_stop_flag_from_the_body_and_result() -> None:
    clock = SimClock()
    loop: FixedRateLoop

    def cycle(k: int, now_ns: int) -> None:
        if k == 41:
            loop.stop("enough")

    loop = FixedRateLoop(cycle, P, clock)
    res = loop.run()
    assert res.cycles == 42 and res.stop_reason == "enough"
    assert loop.stopping


def test_exception_in_body_propagates() -> None:
    def cycle(k: int, now_ns: int) -> None:
        if k == 3:
            raise RuntimeError("boom")

    loop = FixedRateLoop(cycle, P, SimClock())
    with pytest.raises(RuntimeError, match="boom"):
        loop.run(max_cycles=10)
    assert loop.stats.cycles == 3


def test_stats_ring_percentiles_and_snapshot() -> None:
    st = LoopStats(capacity=1000)
    for i in range(2500):  # the ring keeps the last 1000: 1500..2499
        st.record(late_ns=i * 1000, compute_ns=10_000, skipped=0)
        st.record_latency(50_000 + i)
    s = st.summary()
    assert s["cycles"] == 2500
    assert s["lateness_p50_s"] == pytest.approx(np.percentile(np.arange(1500, 2500) * 1e-6, 50))
    assert s["lateness_max_s"] == pytest.approx(2499e-6)
    assert s["compute_p99_s"] == pytest.approx(10e-6)
    assert s["latency_p999_s"] is not None and s["latency_p999_s"] > 50e-6
    snap = st.snapshot()
    assert snap.cycles == 2500 and snap.last_late_s == pytest.approx(2499e-6)
    empty = LoopStats(16).summary()
    assert empty["lateness_p99_s"] is None and empty["latency_max_s"] is None


def test_stats_helpers() -> None:
    s = summarize_ns([1000, 2000, 3000], "x")
    assert s["x_p50_s"] == pytest.approx(2e-6) and s["x_max_s"] == pytest.approx(3e-6)
    assert histogram_ns([1000, 2000, 3000, 10_000], [0, 2.5e-6, 5e-6]) == [2, 1]


def test_speed_windows_tell_a_slow_host_from_slow_work() -> None:
    w = 100
    ref = np.full(5 * w, 100.0)
    ref[2 * w:3 * w] = 200.0  # a spell: the fixed reference workload ran twice as slow
    ref[3 * w:4 * w] = 149.0  # 1.49× the fastest window: not slow
    work = np.full(5 * w, 50.0)
    work[2 * w:3 * w] = 500.0  # the work, slow in the spell only
    work[:3] = 80.0  # and a tail of its own outside it
    tail = np.full(50, 1e6)  # a trailing partial window is left out
    out = speed_windows(np.concatenate([work, tail]), np.concatenate([ref, tail]), w)
    assert out["windows"] == 5 and out["slow_windows"] == 1
    assert out["reference_p50_fastest_s"] == pytest.approx(100e-9)
    assert out["reference_p50_slowest_s"] == pytest.approx(200e-9)
    steady = np.concatenate([work[:2 * w], work[3 * w:]])
    assert out["work_p50_steady_s"] == pytest.approx(50e-9)
    assert out["work_p99_steady_s"] == pytest.approx(np.percentile(steady, 99) * 1e-9)
    assert out["work_p99_steady_s"] < 100e-9  # the spell's 500 ns stay out; the whole run's p99 is 500
    assert speed_windows(work, ref, w, slow_factor=2.5)["slow_windows"] == 0
    assert speed_windows(work, ref, w, slow_factor=1.4)["slow_windows"] == 2


def test_speed_windows_edges() -> None:
    short = speed_windows([1, 2, 3], [1, 1, 1], 10)  # no whole window
    assert short["windows"] == 0 and short["slow_windows"] == 0 and short["work_p99_steady_s"] is None
    idle = speed_windows([5] * 4, [0, 0, 7, 7], 2)  # no reference in the fastest window: nothing judged
    assert idle["slow_windows"] == 0 and idle["work_p50_steady_s"] == pytest.approx(5e-9)
    for bad in ({"window": 0}, {"window": 1.5}, {"window": 2, "slow_factor": 1.0},
                {"window": 2, "slow_factor": float("nan")}):
        with pytest.raises(ValueError):
            speed_windows([1, 2], [1, 2], **bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shapes"):
        speed_windows([1, 2], [1, 2, 3], 1)


def test_loop_stats_speed_windows_in_cycle_order_after_the_ring_wraps() -> None:
    st = LoopStats(capacity=4)
    assert st.speed_windows(2) is None  # no peer: nothing to tell the speed by
    for c in range(5):  # the ring keeps cycles 1..4, stored as [4, 1, 2, 3]
        st.begin_cycle(0, 0)
        st.record_peer(300 if c in (1, 2) else 100)
        st.record(0, 1000 + 10 * c + (300 if c in (1, 2) else 100), 0)  # daemon share 1000 + 10·c
    out = st.speed_windows(2)
    assert out is not None
    # in cycle order the windows are {1, 2} (slow) and {3, 4}; in ring order they would be {4, 1}, {2, 3}
    assert out["windows"] == 2 and out["slow_windows"] == 1
    assert out["reference_p50_fastest_s"] == pytest.approx(100e-9)  # the peer's
    assert out["work_p50_steady_s"] == pytest.approx(1035e-9)  # the daemon's share, outside the slow window


def test_monotonic_clock_modes_wait_until_deadline() -> None:
    for pacing in Pacing:
        clock = MonotonicClock(pacing, spin_margin_ns=100_000)
        dl = clock.now_ns() + 2_000_000
        woke = clock.sleep_until(dl)
        assert woke >= dl, pacing
        past = clock.sleep_until(dl - 10_000_000)  # a deadline in the past returns at once
        assert past >= woke


class _ScriptedTime:
    """now() and sleep() for a MonotonicClock: sleep advances time exactly and records its length;
    every now() call advances time by ``tick_ns`` (so a busy-wait ends)."""

    def __init__(self, t_ns: int, tick_ns: int = 1_000) -> None:
        self.t_ns = t_ns
        self.tick_ns = tick_ns
        self.sleeps_ns: list[int] = []

    def now(self) -> int:
        self.t_ns += self.tick_ns
        return self.t_ns

    def sleep(self, s: float) -> None:
        self.sleeps_ns.append(round(s * 1e9))
        self.t_ns += round(s * 1e9)


@pytest.mark.parametrize(
    ("spin_sleep_ns", "start_ns", "expected_sleeps_ns"),
    [
        (None, 0, [799_000]),  # no cap: sleeps to the margin (deadline 1 ms, margin 0.2 ms; 1 µs per now())
        (150_000, 0, [150_000]),  # a cap shorter than that: sleeps only the cap, busy-waits the rest
        (150_000, 700_000, [99_000]),  # late in the period: the margin is nearer than the cap
        (150_000, 850_000, []),  # inside the margin already: no sleep at all
    ],
)
def test_spin_sleeps_at_most_spin_sleep_then_busy_waits_to_the_deadline(
    spin_sleep_ns: int | None, start_ns: int, expected_sleeps_ns: list[int]
) -> None:
    clock = MonotonicClock(Pacing.SPIN, spin_margin_ns=200_000, spin_sleep_ns=spin_sleep_ns)
    fake = _ScriptedTime(start_ns)
    clock._now, clock._sleep = fake.now, fake.sleep
    woke = clock.sleep_until(1_000_000)
    assert fake.sleeps_ns == expected_sleeps_ns
    assert 1_000_000 <= woke <= 1_000_000 + fake.tick_ns  # busy-waited to the deadline, not past it


def test_spin_sleep_from_config_and_in_the_clock_line() -> None:
    cfg = build(LoopConfig, {"period_s": 0.001, "pacing": "spin", "spin_sleep_s": 0.0002})
    loop = FixedRateLoop.from_config(lambda k, t: None, cfg)
    assert isinstance(loop.clock, MonotonicClock) and loop.clock.spin_sleep_ns == 200_000
    assert describe_clock(loop.clock) == "monotonic, pacing spin, margin 200 µs, sleeps at most 200 µs"
    default = FixedRateLoop.from_config(lambda k, t: None, build(LoopConfig, {}))
    assert isinstance(default.clock, MonotonicClock) and default.clock.spin_sleep_ns is None
    assert describe_clock(default.clock) == "monotonic, pacing spin, margin 200 µs"
    with pytest.raises(ConfigError, match=r"spin_sleep_s: got 0\.001, expected a value < period_s \(0\.001\)"):
        build(LoopConfig, {"period_s": 0.001, "spin_sleep_s": 0.001}, file="d.yaml")
    with pytest.raises(ConfigError, match="spin_sleep_s"):
        build(LoopConfig, {"spin_sleep_s": -1e-4}, file="d.yaml")


def test_real_loop_runs_with_monotonic_clock() -> None:
    loop = FixedRateLoop(lambda k, t: None, P, MonotonicClock(Pacing.SPIN, 200_000))
    res = loop.run(max_cycles=50)
    assert res.cycles == 50 and loop.stats.cycles == 50
    assert loop.stats.summary()["lateness_p50_s"] is not None


def test_from_config() -> None:
    cfg = build(LoopConfig, {"period_s": 0.002, "pacing": "absns", "stats_capacity": 64})
    loop = FixedRateLoop.from_config(lambda k, t: None, cfg)
    assert loop.period_ns == 2_000_000 and loop.stats.capacity == 64
    assert isinstance(loop.clock, MonotonicClock) and loop.clock.pacing in (Pacing.ABSNS, Pacing.SPIN)
    with pytest.raises(ConfigError, match="spin_margin_s"):
        build(LoopConfig, {"period_s": 0.001, "spin_margin_s": 0.002}, file="d.yaml")
    with pytest.raises(ConfigError, match="pacing"):
        build(LoopConfig, {"pacing": "busy"}, file="d.yaml")


def test_floor_is_the_daemon_loop_with_an_empty_body() -> None:
    """measure_floor on a simulated clock: a 3.5-period stall is 3 overruns, its lateness the max,
    every cycle counted (the run is 2 s of 1 ms cycles, more than the default ring)."""
    clock = SimClock()
    clock.stall_at(700, 3_500_000)
    cfg = LoopConfig(period_s=1e-3, stats_capacity=1024)
    out = measure_floor(2.0, cfg, clock)
    assert out["cycles"] == 2000 and out["overruns"] == 3 and out["overrun_episodes"] == 1
    assert out["lateness_max_s"] == pytest.approx(3.5e-3)
    assert out["lateness_p50_s"] == 0.0
    with pytest.raises(ValueError, match=r"^seconds: must be in \(0, 3600\]"):
        measure_floor(float("inf"), cfg, clock)


def test_stop_on_signals_first_then_second() -> None:
    calls: list[str] = []
    restore = stop_on_signals(lambda n: calls.append("first " + n), lambda n: calls.append("second " + n))
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
    finally:
        restore()
    assert calls == ["first SIGTERM", "second SIGINT"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_signal_stops_a_running_loop() -> None:
    loop: FixedRateLoop

    def cycle(k: int, now_ns: int) -> None:
        if k == 10:
            os.kill(os.getpid(), signal.SIGTERM)

    loop = FixedRateLoop(cycle, P, SimClock())
    restore = stop_on_signals(loop.stop)
    try:
        res = loop.run(max_cycles=1000)
    finally:
        restore()
    assert res.stop_reason == "SIGTERM" and res.cycles < 1000


def test_rt_failures_are_warnings_not_errors(caplog: pytest.LogCaptureFixture) -> None:
    """An impossible CPU and an impossible priority give warnings (logged); the process carries on."""
    old_aff = os.sched_getaffinity(0)
    old_pol = os.sched_getscheduler(0)
    old_param = os.sched_getparam(0)
    try:
        with caplog.at_level(logging.WARNING, logger="rmtc_hil.edge.rt"):
            rep = configure_realtime(priority=1000, cpu=10_000, lock_memory=False, gil_switch_interval_s=None)
        assert rep.requested and rep.sched_fifo_priority is None and rep.cpus is None
        assert len(rep.warnings) == 2
        logged = [(r.name, r.levelno, r.getMessage()) for r in caplog.records]
        assert logged == [("rmtc_hil.edge.rt", logging.WARNING, f"real-time: {w}") for w in rep.warnings]
        off = configure_from(RtConfig(enabled=False))
        assert not off.requested and off.line().endswith("(--no-rt)")
        assert off.to_dict()["warnings"] == []
    finally:
        os.sched_setaffinity(0, old_aff)
        os.sched_setscheduler(0, old_pol, old_param)


def _in_thread(fn: Callable[[], dict[str, object]]) -> dict[str, object]:
    """Run ``fn`` in a fresh thread (the scheduling policy and affinity are per thread on Linux, so the
    test process keeps its own) and return what it observed; an exception in it is re-raised here."""
    out: dict[str, object] = {}

    def body() -> None:
        try:
            out.update(fn())
        except BaseException as exc:  # re-raised in the test's thread
            out["error"] = exc

    th = threading.Thread(target=body)
    th.start()
    th.join(10)
    assert not th.is_alive()
    if isinstance(out.get("error"), BaseException):
        raise out["error"]  # type: ignore[misc]
    return out


def _fifo_permitted() -> bool:
    def probe() -> dict[str, object]:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (OSError, AttributeError) as exc:
            return {"ok": False, "why": str(exc)}
        return {"ok": True}

    return bool(_in_thread(probe)["ok"])


def test_demote_current_thread_restores_sched_other() -> None:
    """A helper thread started from the RT loop thread inherits SCHED_FIFO and its CPU: demote puts it
    back on SCHED_OTHER (priority 0) and off the loop's CPU. Observed in a thread of its own."""
    if not hasattr(os, "SCHED_FIFO") or not _fifo_permitted():
        pytest.skip("sched_setscheduler(SCHED_FIFO) is not permitted here (needs CAP_SYS_NICE or root)")
    main_policy = os.sched_getscheduler(0)
    main_aff = os.sched_getaffinity(0)
    loop_cpu = max(main_aff)

    def helper() -> dict[str, object]:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # as the loop thread's child inherits it
        os.sched_setaffinity(0, {loop_cpu})
        before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0))
        demote_current_thread(avoid_cpus=(loop_cpu,))
        after = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0))
        return {"before": before, "after": after}

    seen = _in_thread(helper)
    assert seen["before"] == (os.SCHED_FIFO, 10, {loop_cpu})
    policy, prio, aff = seen["after"]  # type: ignore[misc]
    assert (policy, prio) == (os.SCHED_OTHER, 0)
    every = set(range(os.cpu_count() or 1))
    assert aff == ((every - {loop_cpu}) or every)  # off the loop's CPU where there is another
    # the test process itself was never touched
    assert os.sched_getscheduler(0) == main_policy and os.sched_getaffinity(0) == main_aff


def test_configure_realtime_then_demote_in_a_thread() -> None:
    """configure_realtime really obtains SCHED_FIFO (observed, not only reported), and demote really
    leaves it: the policy after each call, read back from the kernel."""
    if not hasattr(os, "SCHED_FIFO") or not _fifo_permitted():
        pytest.skip("sched_setscheduler(SCHED_FIFO) is not permitted here (needs CAP_SYS_NICE or root)")

    def loop_thread() -> dict[str, object]:
        rep = configure_realtime(priority=20, cpu=None, lock_memory=False, gil_switch_interval_s=None, quiet=True)
        rt = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        demote_current_thread()
        return {"rep": rep, "rt": rt, "after": (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)}

    seen = _in_thread(loop_thread)
    rep = seen["rep"]
    assert isinstance(rep, RtReport) and rep.sched_fifo_priority == 20 and rep.warnings == ()
    assert seen["rt"] == (os.SCHED_FIFO, 20)
    assert seen["after"] == (os.SCHED_OTHER, 0)


def test_demote_current_thread_is_best_effort() -> None:
    old_aff = os.sched_getaffinity(0)
    try:
        demote_current_thread(avoid_cpus=(max(old_aff),))
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        os.sched_setaffinity(0, old_aff)


def test_daemon_config_sections_from_yaml() -> None:
    from rmtc_hil.config.daemon import CtlConfig, DaemonConfig

    cfg = build(DaemonConfig, {
        "loop": {"period_s": 0.001, "pacing": "spin", "spin_margin_s": 0.0002},
        "rt": {"enabled": False, "priority": 80, "cpu": 1},
        "safety": {"coarse": {"min_position_m": -0.05, "max_position_m": 0.15}, "fine": {"range_m": 1e-4}},
        "ctl": {"socket_path": "/tmp/x.sock"},
    }, file="run.yaml")
    assert cfg.loop.pacing is Pacing.SPIN and not cfg.rt.enabled and cfg.rt.cpu == 1
    assert cfg.ctl.resolved_socket_path() == "/tmp/x.sock"
    assert CtlConfig().resolved_socket_path().endswith(".sock")
    with pytest.raises(ConfigError, match=r"run.yaml: rt.priority: got 100, expected a value <= 99"):
        build(DaemonConfig, {"rt": {"priority": 100}}, file="run.yaml")
    with pytest.raises(ConfigError, match=r"run.yaml: loop.spin: unknown key 'spin'"):
        build(DaemonConfig, {"loop": {"spin": 1}}, file="run.yaml")

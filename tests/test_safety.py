"""The safety supervisor, cycle by cycle on a simulated clock: every trip reason latches until
clear(); missing frames are held then trip; nothing stale is replayed after a recovery."""

from __future__ import annotations

import math

import pytest

from rmtc_hil.config.daemon import CoarseLimits, FineLimits, RangeAction, SafetyConfig
from rmtc_hil.config.loader import build
from rmtc_hil.core.moves import MovePlant, MoveQueue
from rmtc_hil.core.safety import COARSE, FINE, FaultReason, FrameStatus, Mode, Supervisor
from rmtc_hil.edge.loop import FixedRateLoop, SimClock
from rmtc_hil.errors import ConfigError, SafetyTrip

P_NS = 1_000_000
T = 1e-3


def _cfg(**kw: object) -> SafetyConfig:
    base: dict[str, object] = {
        "coarse": CoarseLimits(min_position_m=-0.01, max_position_m=0.1, u_max_v=5.0),
        "fine": FineLimits(range_m=1e-4, u_max_v=2.0),
        "following_error_m": 1e-3,
        "missing_frames_hold": 3,
        "frame_max_age_s": 2e-3,
    }
    base.update(kw)
    return SafetyConfig(**base)  # type: ignore[arg-type]


class Harness:
    """Feeds the supervisor one cycle at a time, as the daemon would."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.k = 0
        self.seq = [0, 0]

    def cycle(self, pos: tuple[float, float] = (0.0, 0.0), fresh: tuple[bool, bool] = (True, True),
              u: tuple[float, float] = (0.0, 0.0), age_ns: int = 100_000) -> tuple[list[FrameStatus], list[float]]:
        sup = self.sup
        now = (self.k + 1) * P_NS
        sup.begin_cycle(self.k, now)
        sts = []
        for i in (COARSE, FINE):
            if fresh[i]:
                self.seq[i] += 1
            sts.append(sup.observe_feedback(i, self.seq[i], now - age_ns, pos[i]))
        out = [sup.command(i, u[i] if sup.step_controller else 0.0) for i in (COARSE, FINE)]
        self.k += 1
        return sts, out


def _enabled(**kw: object) -> tuple[Supervisor, Harness]:
    sup = Supervisor(_cfg(**kw), T)
    h = Harness(sup)
    h.cycle()
    sup.enable()
    assert sup.take_reanchor()
    return sup, h


def _assert_latched(sup: Supervisor, h: Harness, reason: FaultReason) -> None:
    assert sup.mode is Mode.FAULT and sup.fault is reason and sup.tripped
    assert sup.take_disable() and not sup.take_disable()  # the drives are disabled once
    for _ in range(5):  # latched: outputs zero whatever is asked
        _, out = h.cycle(u=(3.0, 1.0))
        assert out == [0.0, 0.0]
    assert sup.fault is reason
    with pytest.raises(SafetyTrip, match="clear it first"):
        sup.enable()
    assert sup.clear() and sup.mode is Mode.DISABLED and sup.fault is None
    assert sup.take_reanchor()
    assert not sup.clear()  # nothing latched any more
    sup.enable()
    _, out = h.cycle(u=(1.0, 0.5))
    assert out == [1.0, 0.5]


def test_disabled_outputs_zero_and_enable_disable() -> None:
    sup = Supervisor(_cfg(), T)
    h = Harness(sup)
    _, out = h.cycle(u=(1.0, 1.0))
    assert out == [0.0, 0.0] and sup.mode is Mode.DISABLED and not sup.step_controller
    sup.enable()
    _, out = h.cycle(u=(1.0, -1.0))
    assert out == [1.0, -1.0]
    sup.disable()
    assert sup.take_disable() and sup.mode is Mode.DISABLED
    _, out = h.cycle(u=(1.0, -1.0))
    assert out == [0.0, 0.0]


def test_position_limit_trips_and_latches() -> None:
    sup, h = _enabled()
    h.cycle(pos=(0.05, 0.0), u=(1.0, 0.0))
    assert sup.mode is Mode.ENABLED
    h.cycle(pos=(0.1001, 0.0), u=(1.0, 0.0))
    assert "coarse at 0.1001 m, outside [-0.01, 0.1] m" in sup.fault_message
    assert [e.kind for e in sup.events][-1] == "trip"
    _assert_latched(sup, h, FaultReason.POSITION_LIMIT)


def test_overspeed_trips_on_successive_samples_only() -> None:
    """safety.coarse.max_velocity_mps: a step between samples one period apart beyond v_max·T trips
    (a runaway: a reversed encoder, say); the same distance across a gap of missing frames does not."""
    v_max = 0.5
    sup, h = _enabled(coarse=CoarseLimits(min_position_m=-0.01, max_position_m=0.1, u_max_v=5.0,
                                          max_velocity_mps=v_max))
    y = 0.0
    for _ in range(20):  # 0.49 m/s: below the limit
        y += 0.49 * T
        h.cycle(pos=(y, 0.0))
    assert sup.mode is Mode.ENABLED
    h.cycle(pos=(y, 0.0), fresh=(False, True))  # one missing frame: the next step spans two periods
    y += 1.9 * v_max * T
    h.cycle(pos=(y, 0.0))
    assert sup.mode is Mode.ENABLED
    y += 1.02 * v_max * T
    h.cycle(pos=(y, 0.0))
    assert sup.fault is FaultReason.OVERSPEED
    assert "coarse moved" in sup.fault_message and "0.51 m/s, above max_velocity_mps 0.5" in sup.fault_message
    _assert_latched(sup, h, FaultReason.OVERSPEED)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_position_trips(bad: float) -> None:
    """A NaN compares false with every limit: it was accepted as fresh feedback inside them."""
    sup, h = _enabled()
    h.cycle(pos=(bad, 0.0), u=(1.0, 0.0))
    assert sup.fault is FaultReason.NON_FINITE and f"coarse: encoder position {bad!r}" in sup.fault_message
    _assert_latched(sup, h, FaultReason.NON_FINITE)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_command_is_never_sent(bad: float) -> None:
    """Supervisor.command(nan) returned NaN, even with a du/dt limit."""
    sup, h = _enabled()
    _, out = h.cycle(u=(bad, 0.0))
    assert out == [0.0, 0.0] and sup.fault is FaultReason.NON_FINITE
    assert "coarse: command" in sup.fault_message
    _assert_latched(sup, h, FaultReason.NON_FINITE)


def test_following_error_trips() -> None:
    sup, h = _enabled()
    sup.check_following(0.0105, 0.0100)
    assert sup.mode is Mode.ENABLED
    sup.check_following(0.0121, 0.0100)
    assert "reference 0.0121 m" in sup.fault_message
    _assert_latched(sup, h, FaultReason.FOLLOWING_ERROR)


def test_torque_limit_clamps_or_trips() -> None:
    sup, h = _enabled()
    _, out = h.cycle(u=(7.0, -9.0))
    assert out == [5.0, -2.0] and sup.u_clamps == 2
    sup2, h2 = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, trip_on_u_limit=True))
    _, out = h2.cycle(u=(5.0, 0.0))  # at the limit: fine
    assert out[0] == 5.0 and sup2.mode is Mode.ENABLED
    _, out = h2.cycle(u=(5.5, 0.0))
    assert out[0] == 0.0 and "|u| = 5.5 V > 5 V" in sup2.fault_message
    _assert_latched(sup2, h2, FaultReason.TORQUE_LIMIT)


def test_rate_limit_clamps_or_trips() -> None:
    sup, h = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, du_max_v_per_s=1000.0))  # 1 V per cycle
    outs = [h.cycle(u=(4.0, 0.0))[1][0] for _ in range(6)]
    assert outs == pytest.approx([1.0, 2.0, 3.0, 4.0, 4.0, 4.0]) and sup.rate_clamps == 3
    sup2, h2 = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, du_max_v_per_s=1000.0,
                                            trip_on_rate_limit=True))
    h2.cycle(u=(1.0, 0.0))
    h2.cycle(u=(3.0, 0.0))
    assert "|du| = 2 V in one cycle > 1 V (1000 V/s)" in sup2.fault_message
    _assert_latched(sup2, h2, FaultReason.RATE_LIMIT)


def test_fine_range_clamp_zeroes_outward_commands_only() -> None:
    sup, h = _enabled()
    _, out = h.cycle(pos=(0.0, 1e-4), u=(0.0, 1.5))  # at +R pushing out
    assert out[1] == 0.0 and sup.range_clamps == 1
    _, out = h.cycle(pos=(0.0, 1.2e-4), u=(0.0, -1.5))  # beyond +R pulling back in
    assert out[1] == -1.5 and sup.mode is Mode.ENABLED
    _, out = h.cycle(pos=(0.0, -1e-4), u=(0.0, -0.3))
    assert out[1] == 0.0


def test_fine_range_trip_mode() -> None:
    sup, h = _enabled(fine=FineLimits(range_m=1e-4, range_action=RangeAction.TRIP, u_max_v=2.0))
    h.cycle(pos=(0.0, 1e-4), u=(0.0, 1.0))  # at R: allowed
    assert sup.mode is Mode.ENABLED
    h.cycle(pos=(0.0, -1.01e-4))
    assert sup.fault_message.startswith("fine at -0.000101 m")
    _assert_latched(sup, h, FaultReason.FINE_RANGE)


@pytest.mark.parametrize(
    ("reason_text", "reason"),
    [("EMCY 0x2310 over-current", FaultReason.DRIVE_FAULT), ("heartbeat lost (300 ms)", FaultReason.HEARTBEAT_LOST),
     (None, FaultReason.DRIVE_FAULT)],
)
def test_drive_fault_and_heartbeat_trip(reason_text: str | None, reason: FaultReason) -> None:
    sup, h = _enabled()
    sup.observe_drive(FINE, False, None)
    assert sup.mode is Mode.ENABLED
    sup.observe_drive(FINE, True, reason_text)
    assert sup.fault_message.startswith("drive fine: ")
    _assert_latched(sup, h, reason)


def test_heartbeat_lost_call_and_bus_off() -> None:
    sup, h = _enabled()
    sup.heartbeat_lost(COARSE)
    _assert_latched(sup, h, FaultReason.HEARTBEAT_LOST)
    sup.observe_bus(bus_off=True, error_passive=False)
    assert sup.fault_message == "CAN bus-off"
    _assert_latched(sup, h, FaultReason.BUS_OFF)


def test_error_passive_counts_or_trips() -> None:
    sup, _ = _enabled()
    for _ in range(3):
        sup.observe_bus(False, True)  # one episode
    sup.observe_bus(False, False)
    sup.observe_bus(False, True)
    assert sup.mode is Mode.ENABLED and sup.error_passive_count == 2
    sup2, h2 = _enabled(trip_on_error_passive=True)
    sup2.observe_bus(False, True)
    _assert_latched(sup2, h2, FaultReason.ERROR_PASSIVE)


def test_first_trip_wins_and_later_ones_are_counted() -> None:
    sup, _ = _enabled()
    sup.observe_bus(True, False)
    sup.observe_drive(COARSE, True, "EMCY")
    sup.trip(FaultReason.EXCEPTION, "ZeroDivisionError")
    assert sup.fault is FaultReason.BUS_OFF and sup.suppressed_trips == 2
    assert sup.status()["fault"] == "bus_off"


def test_missing_frames_hold_then_trip() -> None:
    sup, h = _enabled()  # hold budget 3
    _, out = h.cycle(u=(2.0, 0.5))
    assert out == [2.0, 0.5]
    for n in range(3):  # coarse frame missing: held 3 cycles, controller not stepped
        sts, out = h.cycle(fresh=(False, True), u=(-4.0, -1.0))
        assert sts[COARSE] is FrameStatus.HOLD and sup.holding and not sup.step_controller
        assert out == [2.0, 0.5], n  # the last command, both axes
    sts, out = h.cycle(fresh=(False, True), u=(-4.0, -1.0))
    assert sts[COARSE] is FrameStatus.TRIPPED and sup.fault is FaultReason.MISSING_FRAMES
    assert "coarse: 4 consecutive cycles without a fresh encoder frame (hold budget 3)" in sup.fault_message
    assert out == [0.0, 0.0]
    assert sup.hold_cycles == 3 and sup.missing_frames(COARSE) == 4
    _assert_latched(sup, h, FaultReason.MISSING_FRAMES)


def test_late_frames_count_as_missing() -> None:
    _, h = _enabled()
    h.cycle(u=(1.0, 0.0))
    sts, out = h.cycle(age_ns=2_500_000, u=(3.0, 0.0))  # new sequence but received 2.5 ms ago
    assert sts == [FrameStatus.HOLD, FrameStatus.HOLD] and out[0] == 1.0
    sts, _ = h.cycle(u=(3.0, 0.0))
    assert sts == [FrameStatus.RECOVERED, FrameStatus.RECOVERED]


def test_recovery_within_budget_never_replays_the_held_command() -> None:
    sup, h = _enabled()
    h.cycle(u=(2.0, 0.0))
    h.cycle(fresh=(False, False))
    h.cycle(fresh=(False, False))
    sts, out = h.cycle(u=(-0.7, 0.1))  # fresh again: the controller's new command, not the held 2.0
    assert sts == [FrameStatus.RECOVERED, FrameStatus.RECOVERED]
    assert sup.recovered and sup.gap_cycles == 2 and sup.step_controller
    assert out == [-0.7, 0.1]
    sts, _ = h.cycle(u=(-0.7, 0.1))
    assert sts == [FrameStatus.FRESH, FrameStatus.FRESH] and not sup.recovered and sup.gap_cycles == 0
    assert sup.mode is Mode.ENABLED and sup.recoveries == 2
    assert any(e.kind == "recovered" and "after 2 missing" in e.message for e in sup.events)


def test_missing_frames_while_disabled_do_not_trip() -> None:
    sup = Supervisor(_cfg(), T)
    h = Harness(sup)
    for _ in range(20):
        h.cycle(fresh=(False, False))
    assert sup.mode is Mode.DISABLED and sup.missing_frames(COARSE) == 20
    sup.enable()  # the count restarts
    sts, _ = h.cycle()
    assert sts[COARSE] is FrameStatus.FRESH and sup.mode is Mode.ENABLED


def test_safety_config_from_yaml_mapping() -> None:
    cfg = build(SafetyConfig, {
        "coarse": {"min_position_m": -0.05, "max_position_m": 0.15, "u_max_v": 5, "du_max_v_per_s": 2e4},
        "fine": {"range_m": 1e-4, "range_action": "trip"},
        "missing_frames_hold": 25,
    }, file="run.yaml")
    assert cfg.fine is not None and cfg.fine.range_action is RangeAction.TRIP and cfg.coarse.u_max_v == 5.0
    with pytest.raises(ConfigError, match=r"run.yaml: safety.coarse.max_position_m: got -0.1"):
        build(SafetyConfig, {"coarse": {"min_position_m": 0.0, "max_position_m": -0.1}}, file="run.yaml",
              prefix="safety")
    with pytest.raises(ConfigError, match=r"missing_frames_hold: got -1, expected a value >= 0"):
        build(SafetyConfig, {"missing_frames_hold": -1}, file="run.yaml")
    # a bad value inside the optional section is reported at its own key
    with pytest.raises(ConfigError, match=r"run.yaml: fine.range_action: got 'bounce', expected one of 'clamp'"):
        build(SafetyConfig, {"fine": {"range_action": "bounce"}}, file="run.yaml")


# ------------------------------------------------------------------ reporting, boundaries, counters
# (these pin what tools/mutation.sh found unchecked: the exact status and event log, each limit's
# comparison at its boundary, and each clamp's direction; docs/testing.md, "Mutation score")

_FRESH_STATUS: dict[str, object] = {
    "mode": "disabled", "fault": None, "fault_message": None, "fault_cycle": None, "holding": False,
    "hold_cycles": 0, "recoveries": 0, "missing_frames": {"coarse": 0, "fine": 0}, "u_clamps": 0,
    "rate_clamps": 0, "range_clamps": 0, "error_passive_count": 0, "suppressed_trips": 0,
}


def test_a_new_supervisor_is_disabled_and_reports_nothing() -> None:
    sup = Supervisor(_cfg(), T)
    assert sup.status() == _FRESH_STATUS
    assert sup.fault is None and sup.fault_message == "" and sup.fault_k is None and sup.fault_text() == "none"
    assert sup.holding is False and sup.recovered is False and sup.gap_cycles == 0 and not sup.step_controller
    assert not sup.take_disable() and not sup.take_reanchor()  # nothing requested yet
    assert sup.events.maxlen == 256 and not sup.events
    sup.enable()  # before any cycle: the event is stamped cycle 0, time 0
    assert list(sup.events) == [(0, 0, "enable", "enabled")]


def test_status_counts_every_kind_of_event_under_its_name() -> None:
    sup, h = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, du_max_v_per_s=1000.0))
    h.cycle(u=(0.5, 3.0))  # fine |u| clamped to 2
    h.cycle(pos=(0.0, 1e-4), u=(0.5, 1.0))  # fine at +R pushing out: range clamp
    h.cycle(u=(4.0, 0.0))  # coarse du = 3.5 V > 1 V: rate clamp to 1.5 V
    h.cycle(fresh=(False, True))  # one held cycle (1.5 V)
    h.cycle()  # recovered; the request of 0 V is a second rate clamp (to 0.5 V)
    sup.observe_bus(False, True)
    sup.observe_bus(False, False)
    h.cycle(fresh=(False, False))
    assert sup.status() == {
        "mode": "enabled", "fault": None, "fault_message": None, "fault_cycle": None, "holding": True,
        "hold_cycles": 2, "recoveries": 1, "missing_frames": {"coarse": 2, "fine": 1}, "u_clamps": 1,
        "rate_clamps": 2, "range_clamps": 1, "error_passive_count": 1, "suppressed_trips": 0,
    }
    k_trip = h.k
    h.cycle(pos=(0.2, 0.0))  # fresh again, then beyond max_position_m: trips at this cycle
    sup.observe_drive(COARSE, True, "EMCY")  # suppressed
    st = sup.status()
    assert (st["mode"], st["fault"], st["fault_cycle"]) == ("fault", "position_limit", k_trip)
    assert st["suppressed_trips"] == 1
    assert st["fault_message"] == "coarse at 0.2 m, outside [-0.01, 0.1] m"


def test_the_event_log_records_each_action_with_its_cycle_and_time() -> None:
    sup = Supervisor(_cfg(), T)
    h = Harness(sup)
    h.cycle()  # k = 0 at 1 ms
    sup.enable()
    sup.observe_bus(False, True)  # counted, not tripped (trip_on_error_passive false)
    h.cycle(fresh=(False, True))  # k = 1 at 2 ms: held
    h.cycle()  # k = 2 at 3 ms: recovered
    sup.disable()
    sup.enable()
    h.cycle(pos=(0.0, 0.0))  # k = 3 at 4 ms
    sup.check_following(0.5, 0.0)
    sup.clear()
    assert [tuple(e) for e in sup.events] == [
        (0, 1 * P_NS, "enable", "enabled"),
        (0, 1 * P_NS, "error_passive", "CAN controller error passive"),
        (2, 3 * P_NS, "recovered", "coarse: fresh frames after 1 missing cycle(s)"),
        (2, 3 * P_NS, "disable", "disabled"),
        (2, 3 * P_NS, "enable", "enabled"),
        (3, 4 * P_NS, "trip", "following_error: |reference − position| = 0.5 m > 0.001 m "
                               "(reference 0.5 m, position 0 m)"),
        (3, 4 * P_NS, "clear", "cleared following_error: |reference − position| = 0.5 m > 0.001 m "
                                "(reference 0.5 m, position 0 m)"),
    ]


def test_the_event_log_keeps_the_last_event_capacity_events() -> None:
    sup = Supervisor(_cfg(), T, event_capacity=4)
    for k in range(5):
        sup.begin_cycle(k, k * P_NS)
        sup.enable()
        sup.disable()
    assert [(e.k, e.kind) for e in sup.events] == [(3, "enable"), (3, "disable"), (4, "enable"), (4, "disable")]


def test_trip_messages_name_the_cause() -> None:
    sup, _ = _enabled(trip_on_error_passive=True)
    sup.observe_bus(False, True)
    assert sup.fault_text() == "error_passive: CAN controller error passive"
    with pytest.raises(SafetyTrip, match=r"^fault latched \(error_passive: CAN controller error passive\); "
                                         r"clear it first$"):
        sup.enable()
    sup, _ = _enabled()
    sup.heartbeat_lost(COARSE)
    assert sup.fault_message == "drive coarse: heartbeat lost"
    sup, _ = _enabled()
    sup.observe_drive(FINE, True, None)
    assert (sup.fault, sup.fault_message) == (FaultReason.DRIVE_FAULT, "drive fine: no reason given")


def test_clear_forgets_the_fault_and_the_gap_before_it() -> None:
    """After a MISSING_FRAMES trip and clear, the next fresh frame is FRESH: the gap ended with the
    fault (no recovery is counted for it), and missing frames are counted from zero again."""
    sup, h = _enabled()
    for _ in range(4):
        h.cycle(fresh=(False, True))
    assert sup.fault is FaultReason.MISSING_FRAMES and sup.recoveries == 0
    assert sup.clear()
    assert (sup.fault, sup.fault_message, sup.fault_k) == (None, "", None)
    assert sup.status()["fault_cycle"] is None and sup.status()["fault_message"] is None
    sts, _ = h.cycle()
    assert sts == [FrameStatus.FRESH, FrameStatus.FRESH] and sup.recoveries == 0 and not sup.holding
    sts, _ = h.cycle(fresh=(False, True))
    assert sts[COARSE] is FrameStatus.HOLD and sup.missing_frames(COARSE) == 5


def test_a_frame_exactly_frame_max_age_old_is_fresh() -> None:
    sup, h = _enabled()  # frame_max_age_s 2 ms
    sts, _ = h.cycle(age_ns=2_000_000)
    assert sts == [FrameStatus.FRESH, FrameStatus.FRESH]
    assert sup.status()["holding"] is False and sup.recovered is False  # booleans (ctl status JSON), not None
    sts, _ = h.cycle(age_ns=2_000_001)
    assert sts == [FrameStatus.HOLD, FrameStatus.HOLD]


def test_limits_are_inclusive() -> None:
    """At a limit is allowed; beyond it trips (position, overspeed, following error)."""
    sup, h = _enabled()
    h.cycle(pos=(-0.01, 0.0))  # at min_position_m, then at max_position_m
    h.cycle(pos=(0.1, 0.0))
    sup.check_following(1e-3, 0.0)  # |e| exactly following_error_m, both signs
    sup.check_following(0.0, 1e-3)
    assert sup.mode is Mode.ENABLED, sup.fault_text()
    v_max = 0.5
    sup, h = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, max_velocity_mps=v_max))
    h.cycle(pos=(v_max * T, 0.0))  # from 0: exactly v_max·T in one period
    assert sup.mode is Mode.ENABLED, sup.fault_text()


def test_the_first_frame_after_enable_is_not_a_step() -> None:
    """Enabled before any frame, the first one (far from 0) is not judged as a move from 0."""
    sup = Supervisor(_cfg(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, max_velocity_mps=0.5)), T)
    sup.enable()
    h = Harness(sup)
    h.cycle(pos=(0.05, 0.0))
    assert sup.mode is Mode.ENABLED, sup.fault_text()


def test_fine_range_clamp_counts_and_directions() -> None:
    sup, h = _enabled()  # fine ±1e-4 m, clamp
    _, out = h.cycle(pos=(0.0, 1e-4), u=(0.0, 0.0))  # at +R, no command: nothing clamped
    assert out[1] == 0.0 and sup.range_clamps == 0
    _, out = h.cycle(pos=(0.0, 1e-4), u=(0.0, 0.5))  # at +R, outward
    assert out[1] == 0.0 and sup.range_clamps == 1
    _, out = h.cycle(pos=(0.0, 1e-4), u=(0.0, -0.5))  # at +R, inward: passes
    assert out[1] == -0.5
    _, out = h.cycle(pos=(0.0, -1e-4), u=(0.0, 0.0))
    assert out[1] == 0.0 and sup.range_clamps == 1
    _, out = h.cycle(pos=(0.0, -1e-4), u=(0.0, 0.5))  # at −R, inward: passes
    assert out[1] == 0.5
    _, out = h.cycle(pos=(0.0, -1e-4), u=(0.0, -0.5))  # at −R, outward
    assert out[1] == 0.0 and sup.range_clamps == 2


def test_u_clamp_at_and_within_the_tolerance() -> None:
    """|u| = u_max exactly is not a clamp; up to 1e-9 relative beyond it is clamped even when
    trip_on_u_limit is set (rounding); beyond that it trips."""
    sup, h = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, trip_on_u_limit=True))
    _, out = h.cycle(u=(5.0, -2.0))
    assert out == [5.0, -2.0] and sup.u_clamps == 0
    _, out = h.cycle(u=(-5.0, 2.0))
    assert out == [-5.0, 2.0] and sup.u_clamps == 0
    for u in (5.0 * (1.0 + 1e-9), 5.0 * (1.0 + 5e-10)):
        _, out = h.cycle(u=(u, 0.0))
        assert out[0] == 5.0 and sup.mode is Mode.ENABLED
    assert sup.u_clamps == 2
    _, out = h.cycle(u=(5.0 * (1.0 + 3e-9), 0.0))
    assert out[0] == 0.0 and sup.fault is FaultReason.TORQUE_LIMIT


def test_u_clamp_keeps_the_sign_below_one_volt() -> None:
    sup, h = _enabled(fine=FineLimits(range_m=1e-4, u_max_v=0.5))
    _, out = h.cycle(u=(0.0, 0.8))
    assert out[1] == 0.5
    _, out = h.cycle(u=(0.0, -0.8))
    assert out[1] == -0.5 and sup.u_clamps == 2


def test_rate_clamp_downwards_at_and_within_the_tolerance() -> None:
    sup, h = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, du_max_v_per_s=1000.0,
                                          trip_on_rate_limit=True))  # 1 V per cycle
    outs = [h.cycle(u=(u, 0.0))[1][0] for u in (1.0, 2.0, 1.0, 0.0, -1.0)]  # steps of exactly 1 V
    assert outs == [1.0, 2.0, 1.0, 0.0, -1.0] and sup.rate_clamps == 0
    _, out = h.cycle(u=(-2.0 - 1e-9, 0.0))  # 1 V (1 + 1e-9): within the tolerance, clamped
    assert out[0] == -2.0 and sup.rate_clamps == 1 and sup.mode is Mode.ENABLED
    _, out = h.cycle(u=(-3.0 - 5e-10, 0.0))
    assert out[0] == -3.0 and sup.rate_clamps == 2
    _, out = h.cycle(u=(-4.0 - 3e-9, 0.0))
    assert out[0] == 0.0 and sup.fault is FaultReason.RATE_LIMIT


def test_rate_clamp_directions_below_one_volt_per_cycle() -> None:
    sup, h = _enabled(coarse=CoarseLimits(-0.01, 0.1, u_max_v=5.0, du_max_v_per_s=500.0))  # 0.5 V per cycle
    outs = [h.cycle(u=(u, 0.0))[1][0] for u in (0.8, 0.8, -0.8, -0.8, -0.8)]
    assert outs == pytest.approx([0.5, 0.8, 0.3, -0.2, -0.7], abs=1e-12) and sup.rate_clamps == 4


def test_fine_rate_limit_uses_the_period() -> None:
    sup, h = _enabled(fine=FineLimits(range_m=1e-4, u_max_v=2.0, du_max_v_per_s=200.0))  # 0.2 V per 1 ms cycle
    outs = [h.cycle(u=(0.0, 1.0))[1][1] for _ in range(3)]
    assert outs == pytest.approx([0.2, 0.4, 0.6], abs=1e-12) and sup.rate_clamps == 3


# ------------------------------------------------------------------ closed loop on a simulated clock


class MiniDaemon:
    """A single-axis closed loop (double integrator ÿ = b·u, PD tracking the move queue) with the
    supervisor in the daemon's order, and frames that can be dropped."""

    A, B = 10.0, 5.0  # ÿ + aẏ = b·u, the paper's coarse stage
    KP, KD = 90.0**2 / 5.0, 2 * 0.9 * 90.0 / 5.0

    def __init__(self, hold: int) -> None:
        cfg = SafetyConfig(coarse=CoarseLimits(-0.01, 0.2, u_max_v=5.0), fine=None, following_error_m=5e-3,
                           missing_frames_hold=hold, frame_max_age_s=2e-3)
        self.sup = Supervisor(cfg, T)
        self.moves = MoveQueue(MovePlant(a=self.A, b=self.B, u_nominal_v=2.0), -0.01, 0.2, settle_band_m=20e-6)
        self.y = self.v = 0.0
        self.u = 0.0
        self.seq = 0
        self.rx_ns = 0
        self.drop: set[int] = set()
        self.y_meas_prev = 0.0
        self.y_last = 0.0  #: the previous cycle's measurement
        self.log: list[tuple[int, float, bool, bool]] = []  # k, u sent, stepped, reanchored
        self.disabled_at: list[int] = []
        self.script: dict[int, float] = {}  #: cycle -> move target pushed then (as ctl would)

    def cycle(self, k: int, now_ns: int) -> None:
        # plant over the last period with the command sent then (exact ZOH of ÿ + aẏ = b·u)
        vinf = self.B * self.u / self.A
        decay = math.exp(-self.A * T)
        self.y += vinf * T + (self.v - vinf) * (1.0 - decay) / self.A
        self.v = vinf + (self.v - vinf) * decay
        if k not in self.drop:
            self.seq += 1
            self.rx_ns = now_ns
        sup = self.sup
        sup.begin_cycle(k, now_ns)
        sup.observe_feedback(COARSE, self.seq, self.rx_ns, self.y)
        if sup.take_disable():
            self.disabled_at.append(k)
        t = k * T
        reanchored = sup.take_reanchor()
        if reanchored:  # at the measured state: position and a velocity from the last two frames
            self.moves.reanchor(self.y, t, (self.y - self.y_last) / T)
            self.y_meas_prev = self.y
        if k in self.script:
            self.moves.push(self.script[k])
        u_req = 0.0
        stepped = sup.step_controller
        if stepped:
            self.moves.update(t, self.y)
            yd, vd, _ = self.moves.reference(t)
            sup.check_following(yd, self.y)
            v_est = (self.y - self.y_meas_prev) / T
            u_req = self.KP * (yd - self.y) + self.KD * (vd - v_est)
            self.y_meas_prev = self.y
        self.u = sup.command(COARSE, u_req)
        self.y_last = self.y
        self.log.append((k, self.u, stepped, reanchored))


def test_closed_loop_rides_through_short_losses_and_settles() -> None:
    d = MiniDaemon(hold=5)
    d.sup.enable()
    d.script = {1: 0.05}
    d.drop = {k for k in range(100, 400, 37)} | {201, 202, 203}  # singles and a 4-cycle burst
    loop = FixedRateLoop(d.cycle, P_NS, SimClock())
    loop.run(max_cycles=1500)
    assert d.sup.mode is Mode.ENABLED and d.moves.settled == 1
    assert abs(d.y - 0.05) < 20e-6
    held = [row for row in d.log if not row[2]]
    assert len(held) == d.sup.hold_cycles > 0
    for k, u, _, _ in held:  # every held cycle sent the previous cycle's command
        assert u == d.log[k - 1][1]


def test_closed_loop_burst_beyond_budget_trips_and_nothing_stale_after_clear() -> None:
    d = MiniDaemon(hold=5)
    d.sup.enable()
    d.script = {1: 0.05, 2: 0.15}  # the second is queued behind: it must not run after the fault
    d.drop = set(range(60, 70))  # 10 cycles lost mid-move: > 5
    loop = FixedRateLoop(d.cycle, P_NS, SimClock())
    loop.run(max_cycles=300)
    sup = d.sup
    assert sup.fault is FaultReason.MISSING_FRAMES and sup.fault_k == 65
    assert d.disabled_at == [65]
    assert all(u == 0.0 for k, u, _, _ in d.log if k >= 65)
    # the operator clears and enables (via ctl) while the stage still coasts: the loop re-anchors
    # the reference at the measured state (a planned stop), the controller restarts from there
    sup.clear()
    sup.enable()
    d.drop = set()
    d.script = {}  # (the second loop counts k from 0 again)
    y_at_clear = d.y
    loop2 = FixedRateLoop(d.cycle, P_NS, SimClock(start_ns=loop.clock.now_ns()))
    loop2.run(max_cycles=1500, start_ns=loop.clock.now_ns() + P_NS)
    first = d.log[300]
    assert first[3] and first[2]  # re-anchored, then stepped from the fresh measurement
    assert sup.mode is Mode.ENABLED, sup.fault_text()
    # no move from before the fault (0.05, then 0.15) was replayed: it holds where the stop ended
    assert d.moves.completed == 1 and d.moves.settled == 0  # the interrupted move, recorded unsettled
    assert not d.moves.pending and d.moves.done
    y_hold = d.moves.target_m
    assert abs(y_hold - y_at_clear) < 0.02 and abs(d.y - y_hold) < 20e-6
    assert abs(y_hold - 0.15) > 0.05

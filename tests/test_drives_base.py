"""DriveBase (edge/drives/base.py) on its own, with a stub transport and a fake clock: the fault latch
and its first reason, the cached Feedback, the clamp of a command to the drive's limit, the heartbeat
check on its boundary, and stopping steps that count their failures instead of raising."""

from __future__ import annotations

import math
from typing import Any, cast

import can
import pytest

from rmtc_hil.config.scaling import DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.edge.drives.base import DriveBase, DriveOptions, DriveState, Feedback
from rmtc_hil.edge.transport import CanTransport, FakeClock
from rmtc_hil.errors import BusError

SCALING = load_scaling(default_scaling_path(DriveFamily.CIA402)).axis("coarse")


class _StubTransport:
    def __init__(self) -> None:
        self.clock = FakeClock(5_000_000_000)
        self.registered: list[tuple[int, Any]] = []

    def now_ns(self) -> int:
        return self.clock()

    def register(self, arbitration_id: int, handler: Any) -> None:
        self.registered.append((arbitration_id, handler))


class _Drive(DriveBase):
    def arbitration_ids(self) -> tuple[int, ...]:
        return (0x181, 0x701)

    def on_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
        pass


def _drive(timeout_s: float = 0.2) -> tuple[_Drive, _StubTransport]:
    t = _StubTransport()
    return _Drive("coarse", 3, cast(CanTransport, t), SCALING, DriveOptions(heartbeat_timeout_s=timeout_s)), t


def test_initial_state() -> None:
    d, t = _drive()
    assert (d.name, d.node_id, d.scaling, d.transport) == ("coarse", 3, SCALING, t)
    assert d.now_ns() == 5_000_000_000  # the transport's clock unless one is given
    assert d.heartbeat_timeout_ns == 0.2e9
    assert (d.state, d.fault_reason, d.cleared_at_start, d.last_heartbeat_ns) == (DriveState.UNCONFIGURED, None,
                                                                                   None, None)
    assert (d.commands_clamped, d.suppressed_errors, d.last_suppressed_error) == (0, 0, None)
    assert d.read() == Feedback(0.0, None, 0, 0, False)
    d2 = _Drive("x", 1, cast(CanTransport, t), SCALING, DriveOptions(heartbeat_timeout_s=1.0), now_ns=lambda: 42)
    assert d2.now_ns() == 42


def test_register_routes_every_id_to_on_frame() -> None:
    d, t = _drive()
    d._register()
    assert t.registered == [(0x181, d.on_frame), (0x701, d.on_frame)]


def test_the_base_leaves_frames_to_the_protocol() -> None:
    t = _StubTransport()
    base = DriveBase("b", 1, cast(CanTransport, t), SCALING, DriveOptions(heartbeat_timeout_s=0.1))
    with pytest.raises(NotImplementedError):
        base.arbitration_ids()
    with pytest.raises(NotImplementedError):
        base.on_frame(0x181, b"", 0)


def test_the_first_fault_reason_is_kept() -> None:
    d, _ = _drive()
    d._state = DriveState.ENABLED
    hooks: list[str | None] = []
    d._on_fault = lambda: hooks.append(d.fault_reason)  # type: ignore[method-assign]
    d._latch_fault("EMCY 0x8130")
    d._latch_fault("heartbeat lost")
    assert d.state is DriveState.FAULT
    assert d.fault_reason == "coarse (node 3): EMCY 0x8130"
    assert hooks == ["coarse (node 3): EMCY 0x8130"] * 2  # the hook runs on every latch


def test_read_allocates_one_feedback_per_sample() -> None:
    d, _ = _drive()
    fb0 = d.read()
    assert d.read() is fb0  # no new sample: the same object
    d._new_sample(0.25, -1.5, 1234)
    fb1 = d.read()
    assert fb1 == Feedback(0.25, -1.5, 1234, 1, False)
    assert d.read() is fb1
    d._latch_fault("x")
    fb2 = d.read()  # the same sample, now faulted: a new object
    assert fb2 == Feedback(0.25, -1.5, 1234, 1, True)
    assert d.read() is fb2
    d._new_sample(0.5, None, 2000)
    assert d.read() == Feedback(0.5, None, 2000, 2, True)


def test_clamp_keeps_the_limit_itself_and_counts_beyond_it() -> None:
    d, _ = _drive()
    assert d._clamp(2.0, 10.0, 30.0) == 20.0
    assert d._clamp(3.0, 10.0, 30.0) == 30.0  # exactly the limit: not clamped
    assert d._clamp(-3.0, 10.0, 30.0) == -30.0
    assert d.commands_clamped == 0
    assert d._clamp(3.5, 10.0, 30.0) == 30.0
    assert d._clamp(-4.0, 10.0, 30.0) == -30.0
    assert d._clamp(1e300, 1e10, 30.0) == 30.0  # x overflows to inf, u does not: clamped, not a fault
    assert d._clamp(0.08, 10.0, 0.5) == 0.5  # a limit below 1 unit
    assert d._clamp(-0.08, 10.0, 0.5) == -0.5
    assert d.commands_clamped == 5
    assert d.state is DriveState.UNCONFIGURED


@pytest.mark.parametrize("u", [math.nan, math.inf, -math.inf])
def test_clamp_latches_a_non_finite_command(u: float) -> None:
    d, _ = _drive()
    assert d._clamp(u, 10.0, 30.0) is None
    assert d.state is DriveState.FAULT
    assert d.fault_reason == f"coarse (node 3): non-finite command u = {u!r} V"
    assert d.commands_clamped == 0


def test_supervise_on_the_timeout_boundary() -> None:
    d, _ = _drive(timeout_s=0.2)
    d.supervise(10**12)  # UNCONFIGURED: never
    assert d.state is DriveState.UNCONFIGURED
    d._state = DriveState.CONFIGURED
    d.supervise(10**12)  # no reference time yet: nothing to judge
    assert d.state is DriveState.CONFIGURED
    d._supervise_from_ns = 1_000_000_000
    d.supervise(1_200_000_000)  # exactly the timeout: still fine
    assert d.state is DriveState.CONFIGURED
    d.last_heartbeat_ns = 1_100_000_000  # a heartbeat arrived: it is the reference now
    d.supervise(1_300_000_000)
    assert d.state is DriveState.CONFIGURED
    d.supervise(1_300_000_001)
    assert d.state is DriveState.FAULT
    assert d.fault_reason == "coarse (node 3): heartbeat lost: none for 200 ms (timeout 200 ms)"


def test_supervise_from_configure_until_the_first_heartbeat() -> None:
    d, _ = _drive(timeout_s=0.05)
    d._state = DriveState.ENABLED
    d._supervise_from_ns = 0
    d.supervise(75_000_000)
    assert d.fault_reason == "coarse (node 3): heartbeat lost: none for 75 ms (timeout 50 ms)"
    d.supervise(10**12)  # FAULT: the first reason stays
    assert d.fault_reason == "coarse (node 3): heartbeat lost: none for 75 ms (timeout 50 ms)"


@pytest.mark.parametrize("exc", [BusError("bus gone"), can.CanError("tx failed"), OSError("ENETDOWN")])
def test_suppressing_counts_and_keeps_the_last_error(exc: Exception) -> None:
    d, _ = _drive()
    ran: list[int] = []
    d._suppressing(lambda: ran.append(1))
    assert (ran, d.suppressed_errors) == ([1], 0)

    def fail() -> None:
        raise exc

    d._suppressing(fail)
    d._suppressing(fail)
    assert (d.suppressed_errors, d.last_suppressed_error) == (2, str(exc))


def test_suppressing_lets_a_bug_through() -> None:
    d, _ = _drive()

    def bug() -> None:
        raise ZeroDivisionError("a bug is not a bus failure")

    with pytest.raises(ZeroDivisionError):
        d._suppressing(bug)
    assert d.suppressed_errors == 0


def test_supervise_leaves_unconfigured_and_faulted_drives_alone() -> None:
    d, _ = _drive()
    d.last_heartbeat_ns = 0  # heartbeats seen before configure()
    d.supervise(10**12)
    assert d.state is DriveState.UNCONFIGURED
    d._state = DriveState.CONFIGURED
    hooks: list[int] = []
    d._on_fault = lambda: hooks.append(1)  # type: ignore[method-assign]
    d.supervise(10**12)
    d.supervise(2 * 10**12)  # FAULT already: not latched again
    assert hooks == [1]


def test_supervise_text_rounds_to_whole_milliseconds() -> None:
    d, _ = _drive(timeout_s=0.0015)  # 1.5 ms: rounds to 2
    d._state = DriveState.ENABLED
    d.last_heartbeat_ns = 0
    d.supervise(201_500_000)  # 201.5 ms: rounds (half to even) to 202
    assert d.fault_reason == "coarse (node 3): heartbeat lost: none for 202 ms (timeout 2 ms)"

"""ODriveDrive against a raw-frame fake axis on python-can's virtual bus, and without a bus (a stub transport
and a scripted axis) for the exact texts and frames."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, cast

import can
import pytest
from stub_transport import RecordingTransport
from test_drives_fakes import FakeODrive

from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, DrivesConfig, Interface
from rmtc_hil.config.scaling import DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.edge.drives.base import Drive, DriveState
from rmtc_hil.edge.drives.factory import build_drive_group
from rmtc_hil.edge.drives.odrive import ODriveDrive, ODriveOptions, odrive_error_text
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import BusError, DriveError, DriveFault, TimeoutError_, ValueRangeError

SCALING = load_scaling(default_scaling_path(DriveFamily.ODRIVE)).axis("coarse")


@dataclass
class Rig:
    transport: CanTransport
    drive: ODriveDrive
    axis: FakeODrive
    peer: can.BusABC


@pytest.fixture
def rig(virtual_channel: str) -> Iterator[Rig]:
    t = CanTransport.open("virtual", virtual_channel)
    drive = ODriveDrive("coarse", 4, t, SCALING, ODriveOptions(heartbeat_timeout_s=0.2, configure_timeout_s=1.0))
    axis = FakeODrive(can.Bus(interface="virtual", channel=virtual_channel), 4).start()
    peer = can.Bus(interface="virtual", channel=virtual_channel)
    yield Rig(t, drive, axis, peer)
    axis.stop()
    peer.shutdown()
    t.close()


def _wait(cond: object, rig: Rig, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rig.transport.poll()
        with rig.axis.lock:
            if cond():  # type: ignore[operator]
                return
        time.sleep(0.001)
    raise AssertionError("condition not met")


def test_is_a_drive(rig: Rig) -> None:
    d: Drive = rig.drive
    assert d.arbitration_ids() == (0x81, 0x89, 0x9C, 0x83)


def _settle(rig: Rig) -> None:
    """Let the fake axis send a heartbeat with its new state and drop the older ones (they raced the
    test's change: configure() would start from a healthy one and then wait for another)."""
    time.sleep(3 * rig.axis.heartbeat_s)
    rig.transport.poll(10_000)


def test_an_axis_error_at_start_up_is_refused_unless_cleared(rig: Rig) -> None:
    rig.axis.axis_error = 0x40  # left over from an earlier session
    _settle(rig)
    with pytest.raises(DriveFault, match=r"reports axis error 0x00000040 \(MISSING_INPUT\).* at start-up; not cleared"):
        rig.drive.configure()
    assert not any(isinstance(c, od.ClearErrors) for c in rig.axis.commands)
    assert rig.drive.cleared_at_start is None


def test_configure_and_enable(rig: Rig) -> None:
    rig.axis.axis_error = 0x40  # left over: the operator said to clear it
    _settle(rig)
    rig.drive.configure(clear_faults=True)
    assert rig.drive.cleared_at_start is not None and "MISSING_INPUT" in rig.drive.cleared_at_start
    kinds = [type(c) for c in rig.axis.commands]
    assert kinds[:2] == [od.ClearErrors, od.SetControllerMode]
    mode = rig.axis.commands[1]
    assert mode == od.SetControllerMode(od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH)
    assert rig.drive.state is DriveState.CONFIGURED
    rig.drive.enable(1.0)
    assert rig.drive.state is DriveState.ENABLED and rig.axis.axis_state is od.AxisState.CLOSED_LOOP_CONTROL
    _wait(lambda: rig.drive.read().sequence > 0, rig)
    fb = rig.drive.read()
    assert fb.position_m == pytest.approx(1.5 / SCALING.turns_per_m, rel=1e-6)
    assert fb.velocity_mps == pytest.approx(-0.25 / SCALING.turns_per_m, rel=1e-6)


def test_configure_without_axis_times_out(rig: Rig) -> None:
    # a node nobody answers for (silencing the running fake raced its first heartbeat: seen under load)
    absent = ODriveDrive("coarse", 5, rig.transport, SCALING, ODriveOptions(configure_timeout_s=0.3))
    with pytest.raises(TimeoutError_, match=r"ODrive node 5 not ready within 0\.3 s \(no heartbeat\)"):
        absent.configure()


def test_enable_timeout_names_the_state(rig: Rig) -> None:
    rig.drive.configure()
    rig.axis.refuse_closed_loop = True
    with pytest.raises(TimeoutError_, match="stuck in IDLE"):
        rig.drive.enable(0.2)
    torques = [c for c in rig.axis.commands if isinstance(c, od.SetInputTorque)]
    assert torques and all(t.torque_nm == 0.0 for t in torques)  # the watchdog was fed with zero torque


def test_enable_before_configure(rig: Rig) -> None:
    with pytest.raises(DriveError, match="before configure"):
        rig.drive.enable(0.1)


def test_write_scales_and_clamps(rig: Rig) -> None:
    rig.drive.configure()
    rig.drive.enable(1.0)
    n0 = len(rig.axis.torques)
    rig.drive.write(2.0, 0)
    rig.drive.write(100.0, 0)
    _wait(lambda: len(rig.axis.torques) >= n0 + 2, rig)
    assert rig.axis.torques[-2] == pytest.approx(0.36, rel=1e-6)
    assert rig.axis.torques[-1] == pytest.approx(1.8, rel=1e-6) and rig.drive.commands_clamped == 1


def test_axis_error_latches_fault_and_zero_torque(rig: Rig) -> None:
    rig.drive.configure()
    rig.drive.enable(1.0)
    with rig.axis.lock:
        rig.axis.axis_error = 0x1000
    _wait(lambda: rig.drive.state is DriveState.FAULT, rig)
    assert "CURRENT_LIMIT_VIOLATION" in (rig.drive.fault_reason or "")
    n0 = len(rig.axis.torques)
    rig.drive.write(3.0, 0)
    _wait(lambda: len(rig.axis.torques) > n0, rig)
    assert rig.axis.torques[-1] == 0.0 and rig.drive.read().fault


def test_watchdog_expiry_when_the_master_stops_writing(rig: Rig) -> None:
    rig.drive.configure()
    rig.drive.enable(1.0)
    # no write() for > watchdog (0.1 s): the axis disarms itself, we see it in the heartbeat
    _wait(lambda: rig.drive.state is DriveState.FAULT, rig, timeout=3.0)
    # named with the 0.6.x bits (ODrive.Error), the default firmware
    assert rig.drive.fault_reason == ("coarse (ODrive node 4, firmware 0.6.x): axis error 0x01000000 "
                                      "(WATCHDOG_TIMER_EXPIRED) in IDLE (procedure_result 0)")
    rig.drive.clear_fault(1.0)
    assert rig.drive.state is DriveState.DISABLED
    rig.drive.enable(1.0)
    assert rig.drive.state is DriveState.ENABLED


def test_enable_refused_with_error_is_a_drive_fault(rig: Rig) -> None:
    rig.drive.configure()
    with rig.axis.lock:
        rig.axis.axis_error = 0x10  # BAD_CONFIG appears after configure
    with pytest.raises(DriveFault, match="BAD_CONFIG"):
        rig.drive.enable(1.0)


def test_heartbeat_loss_latches_fault(rig: Rig) -> None:
    rig.drive.configure()
    rig.drive.enable(1.0)
    rig.axis.heartbeats = False
    rig.transport.poll(10_000)
    last = rig.drive.last_heartbeat_ns
    assert last is not None
    rig.drive.supervise(last + 100_000_000)
    assert rig.drive.state is DriveState.ENABLED
    rig.drive.supervise(last + 300_000_000)
    assert rig.drive.state is DriveState.FAULT and "heartbeat lost" in (rig.drive.fault_reason or "")


def test_garbage_frames_are_counted(rig: Rig) -> None:
    rig.drive.configure()
    rig.drive.enable(1.0)
    rig.axis.heartbeats = False  # quiet axis: only our garbage arrives
    rig.transport.poll(10_000)
    before = rig.drive.read()
    e0, u0 = rig.transport.stats.decode_errors, rig.transport.stats.unknown_ids
    nan = bytes.fromhex("0000c07f00000000")
    for arb, data in ((0x89, b"\x00" * 4), (0x89, nan), (0x81, b"\x00" * 3), (0x81, bytes([0, 0, 0, 0, 99, 0, 0, 0]))):
        rig.peer.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    rig.peer.send(can.Message(arbitration_id=0xA9, data=bytes(8), is_extended_id=False))  # node 5
    deadline = time.monotonic() + 2
    while rig.transport.stats.decode_errors < e0 + 4 and time.monotonic() < deadline:
        rig.transport.poll()
    rig.transport.poll()
    assert rig.transport.stats.decode_errors == e0 + 4 and rig.transport.stats.unknown_ids == u0 + 1
    assert rig.drive.read().position_m == before.position_m and rig.drive.state is DriveState.ENABLED


def test_quick_stop_disable_estop(rig: Rig) -> None:
    rig.drive.configure()
    rig.drive.enable(1.0)
    rig.drive.quick_stop()
    _wait(lambda: rig.axis.axis_state is od.AxisState.IDLE, rig)
    assert rig.axis.torques[-1] == 0.0 and rig.drive.state is DriveState.DISABLED
    rig.drive.disable()
    rig.drive.estop()
    _wait(lambda: rig.axis.axis_error & 0x02000000, rig)
    assert rig.drive.state is DriveState.FAULT and "estop" in (rig.drive.fault_reason or "")
    rig.transport.close()
    rig.drive.disable()
    rig.drive.quick_stop()
    assert rig.drive.suppressed_errors >= 2


def test_error_text() -> None:
    assert odrive_error_text(0x01000000) == "0x01000000 (WATCHDOG_TIMER_EXPIRED)"
    assert "unknown 0x80" in odrive_error_text(0x80)
    assert odrive_error_text(0) == "0x00000000 (none)"
    # firmware 0.5.x (ODrive.Axis.Error): the watchdog is 0x800, and 0x01000000 means nothing there
    assert odrive_error_text(0x800, od.OdriveFirmware.V0_5) == "0x00000800 (WATCHDOG_TIMER_EXPIRED)"
    assert odrive_error_text(0x01000000, od.OdriveFirmware.V0_5) == "0x01000000 (unknown 0x1000000)"


def test_the_driver_refuses_a_firmware_that_is_not_an_odrive_firmware(virtual_channel: str) -> None:
    t = CanTransport.open("virtual", virtual_channel)
    try:
        with pytest.raises(ValueRangeError, match=r"ODrive firmware '0\.5' is not one of '0\.5', '0\.6'"):
            ODriveDrive("coarse", 4, t, SCALING, ODriveOptions(firmware="0.5"))  # type: ignore[arg-type]
    finally:
        t.close()


def test_05_driver_decodes_05_frames_and_sends_its_clear_errors(virtual_channel: str) -> None:
    """A raw 0.5.x axis on the bus: a fault seen only as a heartbeat error flag latches too, Clear_Errors
    has no data, and the 0.5.x error reports are kept."""
    t = CanTransport.open("virtual", virtual_channel)
    axis = can.Bus(interface="virtual", channel=virtual_channel)
    v05 = od.OdriveFirmware.V0_5
    drive = ODriveDrive("fine", 2, t, SCALING, ODriveOptions(configure_timeout_s=1.0, firmware=v05))
    try:
        assert drive.arbitration_ids() == (0x41, 0x49, 0x43, 0x44, 0x5D)

        def beat(hb: od.Heartbeat05) -> None:
            axis.send(can.Message(arbitration_id=0x41, data=od.encode_payload(hb, firmware=v05), is_extended_id=False))

        def answer_configure() -> None:  # the axis answers every command with a heartbeat
            while (m := axis.recv(timeout=0.5)) is not None:
                beat(od.Heartbeat05(0, od.AxisState.IDLE))
                if m.arbitration_id == 0x4B:
                    return

        import threading

        th = threading.Thread(target=answer_configure)
        th.start()
        beat(od.Heartbeat05(0, od.AxisState.IDLE))
        drive.configure()
        th.join()
        assert drive.state is DriveState.CONFIGURED and drive.heartbeat == od.Heartbeat05(0, od.AxisState.IDLE)
        drive._state = DriveState.ENABLED  # as enable() would leave it (tested against the emulator)
        beat(od.Heartbeat05(0, od.AxisState.CLOSED_LOOP_CONTROL, False, False, True))  # controller flag only
        axis.send(can.Message(arbitration_id=0x5D, data=bytes.fromhex("0100000000000000"), is_extended_id=False))
        deadline = time.monotonic() + 2
        while drive.controller_error is None and time.monotonic() < deadline:
            t.poll()
        assert drive.state is DriveState.FAULT and drive.controller_error == od.ControllerErrorReport(1)
        assert drive.fault_reason == ("fine (ODrive node 2, firmware 0.5.x): axis error 0x00000000 (none) in "
                                      "CLOSED_LOOP_CONTROL (error flags motor 0, encoder 0, controller 1)")
        while axis.recv(timeout=0) is not None:
            pass
        th = threading.Thread(target=lambda: (axis.recv(timeout=1.0) and beat(od.Heartbeat05(0, od.AxisState.IDLE))))
        th.start()
        drive.clear_fault(1.0)
        th.join()
        assert drive.state is DriveState.DISABLED
    finally:
        axis.shutdown()
        t.close()


def test_factory_builds_an_odrive_group(virtual_channel: str) -> None:
    cfg = DrivesConfig(
        protocol=DriveProtocol.ODRIVE,
        axes=(AxisDriveConfig(name="coarse", node_id=0), AxisDriveConfig(name="fine", node_id=1)),
        interface=Interface.VIRTUAL,
        channel=virtual_channel,
    )
    axes = [FakeODrive(can.Bus(interface="virtual", channel=virtual_channel), n).start() for n in (0, 1)]
    group = build_drive_group(cfg)
    try:
        assert group.master is None
        group.configure()
        group.enable(1.0)
        seqs = group.sequences()
        assert group.transport.receive_until(time.monotonic_ns() + 10**9, group.all_fresh(seqs))
        for d in group.drives:
            d.write(0.5, 0)
        group.disable()
        assert [d.state for d in group.drives] == [DriveState.DISABLED] * 2
    finally:
        group.close()
        for a in axes:
            a.stop()


# ---- without a bus: a stub transport whose receive_until lets a scripted axis answer, and a fake clock
# that jumps to the deadline when nothing came; every fault reason and error text exactly ---------------


class _Transport(RecordingTransport):
    def __init__(self) -> None:
        super().__init__()
        self.answer: Callable[[], None] | None = None  #: called on every wait: the axis's frames
        self.deadlines: list[int] = []  #: each wait's deadline, from the time it began

    def receive_until(self, deadline_ns: int, done: Callable[[], bool]) -> bool:
        self.deadlines.append(deadline_ns - self.now_ns.t_ns)
        if self.answer is not None and self.now_ns.t_ns < deadline_ns:  # the axis answers within the wait
            self.answer()
        if done():  # an answer takes a millisecond
            self.now_ns.t_ns = min(max(self.now_ns.t_ns, deadline_ns), self.now_ns.t_ns + 1_000_000)
            return True
        self.now_ns.t_ns = max(self.now_ns.t_ns, deadline_ns)
        return False

    def messages(self, fw: od.OdriveFirmware = od.OdriveFirmware.V0_6) -> list[object]:
        return [od.decode(a, d, firmware=fw)[1] for a, d in self.sent]


_CL = od.AxisState.CLOSED_LOOP_CONTROL
_IDLE = od.AxisState.IDLE
_V05 = od.OdriveFirmware.V0_5
_R06 = "coarse (ODrive node 4, firmware 0.6.x): "


def _stub(fw: od.OdriveFirmware = od.OdriveFirmware.V0_6, **opts: Any) -> tuple[ODriveDrive, _Transport]:
    t = _Transport()
    return ODriveDrive("coarse", 4, cast(CanTransport, t), SCALING, ODriveOptions(firmware=fw, **opts)), t


def _hb(d: ODriveDrive, error: int = 0, state: od.AxisState = _CL, t_ns: int = 7, **flags: bool) -> None:
    msg: od.OdriveMessage = (od.Heartbeat05(error, state, **flags) if d.firmware is _V05
                             else od.Heartbeat(error, state, 0, False))
    arb, data = od.encode(d.node_id, msg, firmware=d.firmware)
    d.on_frame(arb, data, t_ns)


def _answering(d: ODriveDrive, t: _Transport, *beats: dict[str, Any]) -> None:
    """Each wait, the next heartbeat of ``beats`` (the last one repeats)."""
    queue = list(beats)

    def answer() -> None:
        _hb(d, **(queue.pop(0) if len(queue) > 1 else queue[0]))

    t.answer = answer


def test_stub_identifiers() -> None:
    d, t = _stub()
    assert d.arbitration_ids() == (0x81, 0x89, 0x9C, 0x83) and d.input_torque_id == 0x8E
    assert sorted(t.handlers) == sorted(d.arbitration_ids())
    d5, _ = _stub(_V05)
    assert d5.arbitration_ids() == (0x81, 0x89, 0x83, 0x84, 0x9D) and d5.firmware is _V05
    assert d.axis_state is None
    _hb(d, state=_IDLE)
    assert d.axis_state is _IDLE


def test_encoder_estimates_are_a_sample_in_metres() -> None:
    d, _ = _stub()
    arb, data = od.encode(4, od.EncoderEstimates(2.5, -1.0))
    d.on_frame(arb, data, 99)
    fb = d.read()
    assert (fb.position_m, fb.velocity_mps, fb.rx_time_ns, fb.sequence) == (0.025, -0.01, 99, 1)


def test_heartbeat_faults_by_state() -> None:
    d, _ = _stub()
    _hb(d, error=0x10, t_ns=5)  # before configure(): recorded only
    assert (d.state, d.heartbeat_seq, d.last_heartbeat_ns) == (DriveState.UNCONFIGURED, 1, 5)
    d._state = DriveState.CONFIGURED
    _hb(d, state=_IDLE)  # not closed loop, but not ENABLED: fine
    assert d.state is DriveState.CONFIGURED
    _hb(d, error=0x01000000, state=_IDLE)
    assert d.fault_reason == _R06 + "axis error 0x01000000 (WATCHDOG_TIMER_EXPIRED) in IDLE (procedure_result 0)"
    _hb(d, error=0x10)  # FAULT: the first reason stays
    assert d.heartbeat_seq == 4 and "WATCHDOG" in (d.fault_reason or "")


def test_leaving_closed_loop_while_enabled() -> None:
    d, _ = _stub()
    d._state = DriveState.ENABLED
    _hb(d)
    assert d.state is DriveState.ENABLED
    _hb(d, state=_IDLE)
    assert d.fault_reason == _R06 + "axis left CLOSED_LOOP_CONTROL: IDLE (procedure_result 0)"


@pytest.mark.parametrize("flag", ["motor_error_flag", "encoder_error_flag", "controller_error_flag"])
def test_05_error_flags_are_axis_errors(flag: str) -> None:
    d, _ = _stub(_V05)
    d._state = DriveState.ENABLED
    _hb(d)
    assert d.state is DriveState.ENABLED
    flags: dict[str, Any] = {flag: True}
    _hb(d, **flags)
    bits = {"motor_error_flag": (1, 0, 0), "encoder_error_flag": (0, 1, 0), "controller_error_flag": (0, 0, 1)}[flag]
    assert d.fault_reason == ("coarse (ODrive node 4, firmware 0.5.x): axis error 0x00000000 (none) in "
                              f"CLOSED_LOOP_CONTROL (error flags motor {bits[0]}, encoder {bits[1]}, "
                              f"controller {bits[2]})")


def test_reports_are_kept() -> None:
    d, _ = _stub()
    for msg in (od.Torques(0.5, 0.25), od.Error(0x10, 0x20)):
        arb, data = od.encode(4, msg)
        d.on_frame(arb, data, 1)
    assert (d.torques, d.error) == (od.Torques(0.5, 0.25), od.Error(0x10, 0x20))
    d5, _ = _stub(_V05)
    for msg5 in (od.MotorErrorReport(1 << 40), od.EncoderErrorReport(4), od.ControllerErrorReport(2)):
        arb, data = od.encode(4, msg5, firmware=_V05)
        d5.on_frame(arb, data, 1)
    assert (d5.motor_error, d5.encoder_error, d5.controller_error) == (
        od.MotorErrorReport(1 << 40), od.EncoderErrorReport(4), od.ControllerErrorReport(2))
    assert d5.state is DriveState.UNCONFIGURED and d5.heartbeat is None


def test_stub_write_sends_torque_only_when_enabled() -> None:
    d, t = _stub()
    d.write(1.0, 0)
    assert t.sent == []
    d._state = DriveState.ENABLED
    d.write(5.0, 0)  # 0.18 N·m/V
    d.write(-100.0, 0)
    assert t.sent == [(0x8E, struct.pack("<f", 0.9)), (0x8E, struct.pack("<f", -1.8))]
    assert d.command_torque_nm == -1.8 and d.commands_clamped == 1
    d.write(float("inf"), 0)
    assert t.sent[-1] == (0x8E, bytes(4)) and d.command_torque_nm == 0.0 and d.state is DriveState.FAULT
    d.write(1.0, 0)
    assert t.sent[-1] == (0x8E, bytes(4)) and d.command_torque_nm == 0.0


def test_stop_sends_zero_torque_then_idle() -> None:
    d, t = _stub()
    d.command_torque_nm = 1.0
    d.disable()  # UNCONFIGURED: nothing sent
    assert t.sent == [] and d.command_torque_nm == 0.0
    d._state = DriveState.ENABLED
    d.quick_stop()
    assert t.messages() == [od.SetInputTorque(0.0), od.SetAxisState(_IDLE)] and d.state is DriveState.DISABLED
    d._latch_fault("x")
    d.disable()
    assert d.state is DriveState.FAULT
    t.fail = BusError("bus down")
    d.disable()
    assert (d.suppressed_errors, d.last_suppressed_error) == (2, "bus down")


def test_estop() -> None:
    d, t = _stub()
    d.estop()  # UNCONFIGURED: sent, nothing latched
    assert t.sent == [(0x82, b"")] and d.state is DriveState.UNCONFIGURED
    d._state = DriveState.ENABLED
    d.estop()
    assert d.fault_reason == _R06 + "estop requested by the master"


def test_stub_configure() -> None:
    d, t = _stub()
    _answering(d, t, {"state": _IDLE})
    d.configure()
    assert t.messages() == [od.SetControllerMode(od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH)]
    assert (d.state, d.fault_reason, d.cleared_at_start) == (DriveState.CONFIGURED, None, None)
    assert d._supervise_from_ns == t.now_ns.t_ns
    assert t.deadlines[0] == 2_000_000_000  # configure_timeout_s, default 2 s


def test_stub_configure_refuses_or_clears_a_fault_at_start_up() -> None:
    d, t = _stub(configure_timeout_s=0.5)
    _answering(d, t, {"error": 0x10, "state": _IDLE})
    with pytest.raises(DriveFault) as e:
        d.configure()
    assert str(e.value) == ("coarse: ODrive node 4 (firmware 0.6.x) reports axis error 0x00000010 (BAD_CONFIG), "
                            "state IDLE, procedure_result 0 at start-up; not cleared: find the cause, then start "
                            "with --clear-faults")
    assert t.sent == [] and d.state is DriveState.UNCONFIGURED
    d, t = _stub(configure_timeout_s=0.5)
    _answering(d, t, {"error": 0x10, "state": _IDLE}, {"error": 0x10, "state": _IDLE}, {"state": _IDLE})
    d.configure(clear_faults=True)
    assert d.heartbeat_seq == 3  # waited past the second, still unhealthy, heartbeat
    assert t.messages() == [od.ClearErrors(), od.SetControllerMode(od.ControlMode.TORQUE_CONTROL,
                                                                   od.InputMode.PASSTHROUGH)]
    assert d.cleared_at_start == "axis error 0x00000010 (BAD_CONFIG), state IDLE, procedure_result 0"
    assert d.state is DriveState.CONFIGURED


def test_stub_configure_timeouts() -> None:
    d, t = _stub(configure_timeout_s=0.5)
    with pytest.raises(TimeoutError_) as e:
        d.configure()
    assert str(e.value) == "coarse: ODrive node 4 not ready within 0.5 s (no heartbeat)"
    d, t = _stub(configure_timeout_s=0.5)
    beats: list[dict[str, Any]] = [{"error": 0x10, "state": _IDLE}]

    def answer() -> None:  # one unhealthy heartbeat, then silence
        if beats:
            _hb(d, **beats.pop())

    t.answer = answer
    with pytest.raises(TimeoutError_) as e:
        d.configure(clear_faults=True)
    assert str(e.value) == ("coarse: ODrive node 4 not ready within 0.5 s (axis_error 0x00000010 (BAD_CONFIG), "
                            "procedure_result 0)")


def test_stub_enable() -> None:
    d, t = _stub()
    with pytest.raises(DriveError) as e:
        d.enable()
    assert str(e.value) == "coarse: enable() before configure()"
    d._state = DriveState.CONFIGURED
    _answering(d, t, {"state": _IDLE}, {"state": _CL})
    d.enable(1.0)
    assert t.messages() == [od.SetAxisState(_CL), od.SetInputTorque(0.0), od.SetInputTorque(0.0)]
    assert (d.state, d.fault_reason) == (DriveState.ENABLED, None)
    t.sent.clear()
    d.enable(1.0)  # ENABLED already: nothing sent
    assert t.sent == []


def test_stub_enable_refusals() -> None:
    d, t = _stub()
    d._state = DriveState.CONFIGURED
    _answering(d, t, {"error": 0x20, "state": _IDLE})
    with pytest.raises(DriveFault) as e:
        d.enable(1.0)
    assert str(e.value) == ("coarse: ODrive node 4 (firmware 0.6.x) refused CLOSED_LOOP_CONTROL: axis error "
                            "0x00000020 (DRV_FAULT), state IDLE, procedure_result 0")
    d, t = _stub()
    d._state = DriveState.CONFIGURED
    _answering(d, t, {"state": _IDLE})
    with pytest.raises(TimeoutError_) as e2:
        d.enable(0.05)
    assert str(e2.value) == ("coarse: ODrive node 4 not CLOSED_LOOP_CONTROL within 0.05 s: stuck in IDLE, "
                             "procedure_result 0")
    d, t = _stub()
    d._state = DriveState.CONFIGURED
    with pytest.raises(TimeoutError_) as e2:
        d.enable(0.05)
    assert str(e2.value) == ("coarse: ODrive node 4 not CLOSED_LOOP_CONTROL within 0.05 s: stuck in unknown "
                             "(no heartbeat)")


def test_stub_enable_of_a_latched_fault() -> None:
    d, t = _stub()
    d._state = DriveState.ENABLED
    d._latch_fault("estop requested by the master")
    with pytest.raises(DriveFault) as e:
        d.enable(1.0)
    assert str(e.value) == ("coarse: ODrive node 4 is faulted (" + _R06 + "estop requested by the master); not "
                            "cleared: `rmtc-hil ctl clear` first")
    assert t.sent == []
    _answering(d, t, {"state": _IDLE}, {"state": _CL})
    d.enable(1.0, clear_faults=True)
    assert t.messages()[:2] == [od.ClearErrors(), od.SetAxisState(_CL)] and d.state is DriveState.ENABLED


def test_stub_clear_fault() -> None:
    d, t = _stub()
    d.clear_fault()  # not faulted: nothing
    assert t.sent == []
    d._state = DriveState.ENABLED
    d._latch_fault("x")
    _answering(d, t, {"error": 0x10, "state": _IDLE}, {"state": _IDLE})
    d.clear_fault(1.0)
    assert t.messages() == [od.ClearErrors()] and (d.state, d.fault_reason) == (DriveState.DISABLED, None)
    d5, t5 = _stub(_V05)
    d5._state = DriveState.ENABLED
    d5._latch_fault("x")
    _answering(d5, t5, {"state": _IDLE, "encoder_error_flag": True})
    with pytest.raises(TimeoutError_) as e:
        d5.clear_fault(0.05)
    assert t5.sent == [(0x98, b"")]  # 0.5.x Clear_Errors: no data
    assert str(e.value) == ("coarse: ODrive node 4 (firmware 0.5.x) fault not cleared in 0.05 s (axis_error "
                            "0x00000000 (none), error flags motor 0, encoder 1, controller 0)")
    d6, _ = _stub()
    d6._state = DriveState.ENABLED
    d6._latch_fault("x")
    with pytest.raises(TimeoutError_) as e:
        d6.clear_fault(0.05)
    assert str(e.value) == "coarse: ODrive node 4 (firmware 0.6.x) fault not cleared in 0.05 s (no heartbeat)"


def test_stub_initial_values() -> None:
    t = _Transport()
    d = ODriveDrive("coarse", 4, cast(CanTransport, t), SCALING, now_ns=lambda: 42)
    assert d.now_ns() == 42 and d.scaling is SCALING
    assert (d.torques, d.error, d.motor_error, d.encoder_error, d.controller_error, d.heartbeat) == (None,) * 6
    assert d.command_torque_nm == 0.0
    assert d.read().velocity_mps == 0.0  # an ODrive reports a velocity: 0 before the first estimate


def test_stub_enable_waits_for_a_fresh_heartbeat() -> None:
    d, t = _stub()
    d._state = DriveState.CONFIGURED
    _hb(d, state=_CL)  # stale: from before the last disable()
    _answering(d, t, {"state": _IDLE}, {"state": _CL})
    d.enable(1.0)
    assert t.messages() == [od.SetAxisState(_CL), od.SetInputTorque(0.0), od.SetInputTorque(0.0)]


def test_stub_enable_wait_lengths() -> None:
    for cycle, first in ((0.001, 5_000_000), (0.01, 20_000_000), (1.0, 2_000_000_000)):
        d, t = _stub(cycle_period_s=cycle)
        d._state = DriveState.CONFIGURED
        _answering(d, t, {"state": _CL})
        d.enable(10.0)
        assert t.deadlines == [first]
    d, t = _stub(cycle_period_s=5.0)  # the step outlasts the timeout: the deadline rules
    d._state = DriveState.CONFIGURED
    with pytest.raises(TimeoutError_) as e:
        d.enable()
    assert t.deadlines[0] == 1_000_000_000 and "within 1.0 s" in str(e.value)  # default timeout 1 s


def test_stub_clear_fault_default_timeout() -> None:
    d, t = _stub()
    d._state = DriveState.ENABLED
    d._latch_fault("x")
    with pytest.raises(TimeoutError_) as e:
        d.clear_fault()
    assert t.deadlines == [1_000_000_000] and "in 1.0 s" in str(e.value)

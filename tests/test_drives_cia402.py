"""Cia402Drive / Cia402Master against a raw-frame fake node on python-can's virtual bus."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import can
import pytest
from test_drives_fakes import FakeCia402Node

from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, DrivesConfig, Interface
from rmtc_hil.config.scaling import DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.edge.drives.base import Drive, DriveState
from rmtc_hil.edge.drives.cia402 import Cia402Drive, Cia402Master, Cia402Options, emcy_text
from rmtc_hil.edge.drives.factory import build_drive_group
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import DriveError, DriveFault, TimeoutError_

SCALING = load_scaling(default_scaling_path(DriveFamily.CIA402)).axis("coarse")


@dataclass
class Rig:
    transport: CanTransport
    master: Cia402Master
    drive: Cia402Drive
    node: FakeCia402Node
    peer: can.BusABC  # a raw bus for injecting frames


@pytest.fixture
def rig(virtual_channel: str) -> Iterator[Rig]:
    t = CanTransport.open("virtual", virtual_channel)
    master = Cia402Master(t, node_id=0x7F, heartbeat_period_s=0.02)
    opts = Cia402Options(heartbeat_timeout_s=0.2, configure_timeout_s=2.0, software_limits_m=(-0.01, 0.2))
    drive = Cia402Drive("coarse", 3, t, SCALING, master, opts)
    node = FakeCia402Node(can.Bus(interface="virtual", channel=virtual_channel), 3, counts=131072)
    node.start()
    peer = can.Bus(interface="virtual", channel=virtual_channel)
    yield Rig(t, master, drive, node, peer)
    node.stop()
    peer.shutdown()
    t.close()


def _enabled(rig: Rig) -> Rig:
    rig.drive.configure()
    rig.drive.enable(2.0)
    return rig


def test_is_a_drive(rig: Rig) -> None:
    d: Drive = rig.drive
    assert d.arbitration_ids()[:3] == (0x183, 0x83, 0x703)


def test_configure_writes_the_objects_and_starts_the_node(rig: Rig) -> None:
    rig.drive.configure()
    n = rig.node
    assert rig.drive.state is DriveState.CONFIGURED
    assert n.nmt is co.NmtState.OPERATIONAL
    assert n.written(0x6060) == 10 and ("r", 0x6061, 0, 0) in n.sdo_log
    assert n.written(0x1017) == 50 and n.written(0x1005) == 0x80 and n.written(0x1006) == 1000
    assert n.written(0x1016, 1) == (0x7F << 16) | 200
    assert n.written(0x6072) == 3000
    assert n.written(0x607D, 1) == round(-0.01 * SCALING.counts_per_m)
    assert n.written(0x607D, 2) == round(0.2 * SCALING.counts_per_m)
    assert (n.written(0x1600, 1), n.written(0x1600, 2), n.written(0x1600, 0)) == (0x60400010, 0x60710010, 2)
    assert (n.written(0x1A00, 1), n.written(0x1A00, 2), n.written(0x1A00, 0)) == (0x60410010, 0x60640020, 2)
    # CiA 301 mapping procedure: COB-ID invalid first, valid last
    cob_writes = [v for op, i, s, v in n.sdo_log if op == "w" and (i, s) == (0x1400, 1)]
    assert cob_writes == [0x80000203, 0x203]
    # the master heartbeat came from canopen's periodic task during the session
    assert any(m.arbitration_id == 0x77F and bytes(m.data) == b"\x05" for m in n.received)
    assert rig.drive.sdo_frames_ignored > 0 and rig.transport.stats.unknown_ids == 0


def test_configure_rejects_wrong_rated_torque(rig: Rig) -> None:
    rig.node.od[(0x6076, 0)] = 500
    with pytest.raises(DriveError, match="rated torque 500"):
        rig.drive.configure()
    assert rig.drive.state is DriveState.UNCONFIGURED


def test_configure_sdo_abort_names_the_object(rig: Rig) -> None:
    del rig.node.od[(0x1000, 0)]
    with pytest.raises(DriveError, match=r"0x1000:0 \(Device type\) aborted"):
        rig.drive.configure()


def test_enable_walks_the_state_machine(rig: Rig) -> None:
    _enabled(rig)
    assert rig.drive.state is DriveState.ENABLED
    assert rig.node.state is co.Cia402State.OPERATION_ENABLED
    cws = [cw for cw, _ in rig.node.rpdos]
    assert 0x06 in cws and 0x07 in cws and cws[-1] == 0x0F
    fb = rig.drive.read()
    assert fb.position_m == pytest.approx(131072 / SCALING.counts_per_m) and fb.velocity_mps is None
    assert not fb.fault and fb.sequence > 0


def test_a_fault_at_start_up_is_refused_unless_the_operator_clears_it(rig: Rig) -> None:
    """A drive already in FAULT before we touch it: never reset implicitly (it was, with no event
    and no count)."""
    rig.node.state = co.Cia402State.FAULT
    rig.drive.configure()
    with pytest.raises(DriveFault,
                       match=r"in FAULT before start-up \(statusword 0x....\); not cleared: .*--clear-faults"):
        rig.drive.enable(2.0)
    assert 0x80 not in [cw for cw, _ in rig.node.rpdos]  # no fault reset was sent
    assert rig.drive.cleared_at_start is None and rig.drive.state is not DriveState.ENABLED


def test_a_fault_that_arises_during_our_start_up_is_reset(rig: Rig) -> None:
    """E.g. the drive's heartbeat consumer timing out between configure and enable on a loaded host:
    the start-up sequence's own doing, reset once as before (and not counted as an operator's clear)."""
    rig.drive.configure()
    rig.node.state = co.Cia402State.FAULT
    rig.drive.enable(2.0)
    assert rig.drive.state is DriveState.ENABLED and 0x80 in [cw for cw, _ in rig.node.rpdos]
    assert rig.drive.cleared_at_start is None


def test_enable_resets_a_fault_once_when_told_to(rig: Rig) -> None:
    rig.drive.configure()
    rig.node.state = co.Cia402State.FAULT
    rig.drive.enable(2.0, clear_faults=True)
    cws = [cw for cw, _ in rig.node.rpdos]
    assert 0x80 in cws and rig.drive.state is DriveState.ENABLED
    assert rig.drive.cleared_at_start is not None and rig.drive.cleared_at_start.startswith("statusword 0x")


def test_enable_fault_that_does_not_reset_is_a_drive_fault(rig: Rig) -> None:
    rig.drive.configure()
    rig.node.stuck_fault = True
    rig.node.state = co.Cia402State.FAULT
    with pytest.raises(DriveFault, match="still in FAULT after a fault reset"):
        rig.drive.enable(2.0, clear_faults=True)
    assert [cw for cw, _ in rig.node.rpdos].count(0x80) == 1  # exactly one reset attempt


def test_enable_timeout_names_the_state(rig: Rig) -> None:
    rig.drive.configure()
    rig.node.refuse_enable = True
    with pytest.raises(TimeoutError_, match="stuck in SWITCH_ON_DISABLED"):
        rig.drive.enable(0.2)


def test_enable_without_tpdo_times_out(rig: Rig) -> None:
    rig.drive.configure()
    rig.node.answer_sync = False
    with pytest.raises(TimeoutError_, match="no statusword yet"):
        rig.drive.enable(0.1)


def test_enable_before_configure_is_an_error(rig: Rig) -> None:
    with pytest.raises(DriveError, match="before configure"):
        rig.drive.enable(0.1)


def _cycle(rig: Rig, u_v: float) -> None:
    seq = rig.drive.read().sequence
    rig.master.begin_cycle(time.monotonic_ns())
    rig.transport.receive_until(time.monotonic_ns() + 500_000_000, lambda: rig.drive.read().sequence != seq)
    rig.drive.write(u_v, time.monotonic_ns())


def _last_rpdo(rig: Rig, count: int) -> tuple[int, int]:
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline:
        with rig.node.lock:
            if len(rig.node.rpdos) >= count:
                return rig.node.rpdos[-1]
        time.sleep(0.001)
    raise AssertionError("no RPDO")


def test_write_scales_and_clamps(rig: Rig) -> None:
    _enabled(rig)
    n0 = len(rig.node.rpdos)
    rig.drive.write(1.0, 0)  # 0.1911 N·m / 0.637 N·m = 300 ‰
    assert _last_rpdo(rig, n0 + 1) == (0x0F, 300)
    rig.drive.write(-1e6, 0)
    assert _last_rpdo(rig, n0 + 2) == (0x0F, -3000) and rig.drive.commands_clamped == 1
    rig.drive.write(float("nan"), 0)
    assert _last_rpdo(rig, n0 + 3) == (0x00, 0)
    assert rig.drive.state is DriveState.FAULT and "non-finite" in (rig.drive.fault_reason or "")


def test_emcy_mid_operation_latches_fault_and_zero_torque(rig: Rig) -> None:
    _enabled(rig)
    _cycle(rig, 2.0)
    rig.peer.send(can.Message(arbitration_id=0x83, data=co.encode_emcy(0x2310, 0x03), is_extended_id=False))
    deadline = time.monotonic() + 2
    while rig.drive.state is not DriveState.FAULT and time.monotonic() < deadline:
        rig.transport.poll()
    assert rig.drive.state is DriveState.FAULT
    assert "EMCY 0x2310 (continuous over-current)" in (rig.drive.fault_reason or "")
    n0 = len(rig.node.rpdos)
    rig.drive.write(5.0, 0)
    assert _last_rpdo(rig, n0 + 1) == (0x00, 0)
    assert rig.drive.read().fault


def _tpdo_enabled_again(rig: Rig, frames: int = 5) -> None:
    """TPDO1 frames saying OPERATION_ENABLED with no fault bit, as a drive that resets its own fault (or a
    glitch) would send them after a fault: the latch must outlive them."""
    sw = co.statusword_for_state(co.Cia402State.OPERATION_ENABLED)
    assert sw & co.SW_FAULT == 0 and co.state_from_statusword(sw) is co.Cia402State.OPERATION_ENABLED
    seq = rig.drive.read().sequence
    for _ in range(frames):
        rig.peer.send(can.Message(arbitration_id=0x183, data=co.encode_tpdo1(sw, 131072), is_extended_id=False))
    deadline = time.monotonic() + 2
    while rig.drive.read().sequence < seq + frames and time.monotonic() < deadline:
        rig.transport.poll()
    assert rig.drive.read().sequence == seq + frames  # the drive did read them
    assert rig.drive.statusword == sw


def _assert_still_latched(rig: Rig, reason: str) -> None:
    assert rig.drive.state is DriveState.FAULT
    assert reason in (rig.drive.fault_reason or ""), rig.drive.fault_reason
    assert rig.drive.read().fault
    n0 = len(rig.node.rpdos)
    rig.drive.write(5.0, 0)  # the law asks for torque: the drive holds the power stage off, zero torque
    assert _last_rpdo(rig, n0 + 1) == (int(co.Controlword.DISABLE_VOLTAGE), 0)
    assert rig.drive.command_permille == 0


def test_statusword_fault_bit_latches(rig: Rig) -> None:
    _enabled(rig)
    rig.node.state = co.Cia402State.FAULT
    _cycle(rig, 0.0)
    assert rig.drive.state is DriveState.FAULT and "statusword fault bit" in (rig.drive.fault_reason or "")
    reason = rig.drive.fault_reason
    # the status word comes back OPERATION_ENABLED, fault bit clear: still FAULT, same reason, zero torque
    _tpdo_enabled_again(rig)
    _assert_still_latched(rig, "statusword fault bit")
    assert rig.drive.fault_reason == reason
    # only clear_fault() (the operator's decision) ends it
    rig.drive.clear_fault(2.0)
    assert rig.drive.state is DriveState.DISABLED and rig.drive.fault_reason is None


def test_emcy_latch_outlives_an_enabled_statusword(rig: Rig) -> None:
    _enabled(rig)
    _cycle(rig, 1.0)
    rig.peer.send(can.Message(arbitration_id=0x83, data=co.encode_emcy(0x2310, 0x03), is_extended_id=False))
    deadline = time.monotonic() + 2
    while rig.drive.state is not DriveState.FAULT and time.monotonic() < deadline:
        rig.transport.poll()
    _tpdo_enabled_again(rig)
    _assert_still_latched(rig, "EMCY 0x2310 (continuous over-current)")


def test_heartbeat_loss_latches_fault(rig: Rig) -> None:
    _enabled(rig)
    rig.drive.supervise(time.monotonic_ns())
    assert rig.drive.state is DriveState.ENABLED
    rig.node.heartbeats = False
    rig.transport.poll(10_000)
    last = rig.drive.last_heartbeat_ns
    assert last is not None
    rig.drive.supervise(last + 300_000_000)  # a simulated clock: 300 ms later
    assert rig.drive.state is DriveState.FAULT and "heartbeat lost" in (rig.drive.fault_reason or "")


def test_garbage_frames_are_counted_and_not_misassigned(rig: Rig) -> None:
    _enabled(rig)
    _cycle(rig, 0.0)
    before = rig.drive.read()
    errors0 = rig.transport.stats.decode_errors
    for arb, data in ((0x183, b"\x27"), (0x183, bytes(8)), (0x703, b""), (0x83, b"\x00\x10"), (0x703, b"\x66")):
        rig.peer.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    rig.peer.send(can.Message(arbitration_id=0x184, data=bytes(6), is_extended_id=False))  # another node
    rig.peer.send(can.Message(arbitration_id=0x7E4, data=bytes(8), is_extended_id=False))  # LSS
    deadline = time.monotonic() + 2
    while rig.transport.stats.decode_errors < errors0 + 5 and time.monotonic() < deadline:
        rig.transport.poll()
    rig.transport.poll()
    assert rig.transport.stats.decode_errors == errors0 + 5
    assert rig.transport.stats.unknown_ids >= 2
    after = rig.drive.read()
    assert after.position_m == before.position_m and rig.drive.state is DriveState.ENABLED


def test_quick_stop_disable_idempotent_and_safe_when_bus_down(rig: Rig) -> None:
    _enabled(rig)
    n0 = len(rig.node.rpdos)
    rig.drive.quick_stop()
    assert _last_rpdo(rig, n0 + 1) == (0x02, 0) and rig.drive.state is DriveState.DISABLED
    rig.drive.disable()
    rig.drive.disable()
    assert _last_rpdo(rig, n0 + 3) == (0x06, 0)
    rig.transport.close()
    rig.drive.disable()  # bus gone: counted, never raised
    rig.drive.quick_stop()
    assert rig.drive.suppressed_errors >= 2 and rig.drive.state is DriveState.DISABLED


def test_clear_fault_then_enable_again(rig: Rig) -> None:
    _enabled(rig)
    rig.node.emcy(0x8130, 0x11)
    deadline = time.monotonic() + 2
    while rig.drive.state is not DriveState.FAULT and time.monotonic() < deadline:
        rig.transport.poll()
    assert "heartbeat error" in (rig.drive.fault_reason or "")
    rig.drive.clear_fault(2.0)
    assert rig.drive.state is DriveState.DISABLED and rig.drive.fault_reason is None
    rig.drive.enable(2.0)
    assert rig.drive.state is DriveState.ENABLED


def test_master_sync_counter_and_heartbeat_schedule(virtual_channel: str) -> None:
    with CanTransport.open("virtual", virtual_channel) as t, can.Bus(interface="virtual", channel=virtual_channel) as b:
        m = Cia402Master(t, node_id=0x70, heartbeat_period_s=0.01, sync_counter=True)
        for k in range(3):
            m.begin_cycle(k * 4_000_000)  # 4 ms cycles: heartbeat at 0 and 12 ms
        frames = [(x.arbitration_id, bytes(x.data)) for x in iter(lambda: b.recv(0.2), None)]
        assert frames == [(0x770, b"\x05"), (0x80, b"\x01"), (0x80, b"\x02"), (0x80, b"\x03")]
        m.begin_cycle(12_000_000)
        assert b.recv(1) is not None and m.heartbeats_sent == 2


def test_emcy_text() -> None:
    assert emcy_text(0x8130) == "life guard or heartbeat error"
    assert emcy_text(0x3333) == "voltage" and emcy_text(0xFF42) == "device specific"


def test_factory_builds_a_cia402_group(virtual_channel: str) -> None:
    cfg = DrivesConfig(
        protocol=DriveProtocol.CIA402,
        axes=(AxisDriveConfig(name="coarse", node_id=5), AxisDriveConfig(name="fine", node_id=6, max_torque_nm=1.0)),
        interface=Interface.VIRTUAL,
        channel=virtual_channel,
    )
    nodes = [FakeCia402Node(can.Bus(interface="virtual", channel=virtual_channel), n).start() for n in (5, 6)]
    group = build_drive_group(cfg)
    try:
        group.configure()
        group.enable(2.0)
        assert [d.state for d in group.drives] == [DriveState.ENABLED] * 2
        seqs = group.sequences()
        group.begin_cycle(time.monotonic_ns())
        assert group.transport.receive_until(time.monotonic_ns() + 10**9, group.all_fresh(seqs))
        fine = group["fine"]
        assert isinstance(fine, Cia402Drive) and fine.scaling.max_torque_permille == 1569
        group.disable()
        assert not group.any_fault
    finally:
        group.close()
        for n in nodes:
            n.stop()

"""Cia402Drive / Cia402Master against a raw-frame fake node on python-can's virtual bus, and without a bus
(frames handed to on_frame, a stub transport, a stub canopen node) for the exact texts and frames."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, cast

import can
import canopen
import pytest
from stub_transport import RecordingTransport
from test_drives_fakes import FakeCia402Node

from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, DrivesConfig, Interface
from rmtc_hil.config.scaling import DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.edge.drives import cia402 as drv
from rmtc_hil.edge.drives.base import Drive, DriveState
from rmtc_hil.edge.drives.cia402 import Cia402Drive, Cia402Master, Cia402Options, emcy_text
from rmtc_hil.edge.drives.factory import build_drive_group
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import BusError, DriveError, DriveFault, TimeoutError_, UnknownFrameError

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


# ---- without a bus: frames handed to on_frame, the frames write/stop send (recorded by a stub transport),
# the SDO helpers on a stub canopen node, each with its exact fault reason or error text ---------------
SW_ENABLED = co.statusword_for_state(co.Cia402State.OPERATION_ENABLED)  # 0x0237
SW_FAULT = co.statusword_for_state(co.Cia402State.FAULT)  # 0x0208


_Transport = RecordingTransport


def _rig(**opts: Any) -> tuple[Cia402Drive, _Transport, Cia402Master]:
    t = _Transport()
    tr = cast(CanTransport, t)
    master = Cia402Master(tr, node_id=0x7F, heartbeat_period_s=0.02)
    return Cia402Drive("coarse", 3, tr, SCALING, master, Cia402Options(**opts)), t, master


def _tpdo(d: Cia402Drive, sw: int, counts: int = 0, t_ns: int = 5) -> None:
    d.on_frame(0x183, co.encode_tpdo1(sw, counts), t_ns)


def test_identifiers_and_registration() -> None:
    d, t, m = _rig()
    assert d.arbitration_ids() == (0x183, 0x83, 0x703, 0x583, 0x603)
    assert (d.tpdo1_cob, d.rpdo1_cob, d.emcy_cob, d.heartbeat_cob, d.sdo_tx_cob, d.sdo_rx_cob) == (
        0x183, 0x203, 0x83, 0x703, 0x583, 0x603)
    for cob in d.arbitration_ids():
        assert t.handlers[cob] == d.on_frame
    for cob in (0x000, 0x080, 0x77F):  # the master's own frames, echoed by the SDO session's bus
        t.handlers[cob](cob, b"", 0)
    assert m.own_frames_seen == 3
    assert d.options == Cia402Options()
    assert (d.heartbeat_timeout_ns, d.state, d.cia402_state, d.statusword_fault) == (
        0.2e9, DriveState.UNCONFIGURED, None, False)


def test_tpdo1_is_a_sample_in_metres() -> None:
    d, _, _ = _rig()
    _tpdo(d, SW_ENABLED, 131072, t_ns=77)
    fb = d.read()
    assert (fb.position_m, fb.velocity_mps, fb.rx_time_ns, fb.sequence, fb.fault) == (
        131072 / SCALING.counts_per_m, None, 77, 1, False)
    assert d.statusword == SW_ENABLED and d.cia402_state is co.Cia402State.OPERATION_ENABLED
    _tpdo(d, 0x0201)  # matches no state
    assert d.cia402_state is None and d.state is DriveState.UNCONFIGURED


def test_statusword_fault_bit_latches_with_the_last_emcy() -> None:
    d, _, _ = _rig()
    d.on_frame(0x83, co.encode_emcy(0x2310, 0x03), 1)  # before configure(): latches, and is remembered
    assert d.fault_reason == "coarse (node 3): EMCY 0x2310 (continuous over-current), error register 0x03"
    d._state = DriveState.CONFIGURED  # as configure() leaves it
    _tpdo(d, SW_FAULT)
    assert d.state is DriveState.FAULT and d.statusword_fault
    assert d.fault_reason == ("coarse (node 3): statusword fault bit set (0x0208); "
                              "last EMCY 0x2310 (continuous over-current)")
    _tpdo(d, SW_FAULT | 0x8000)  # latched already: the first reason stays
    assert d.fault_reason is not None and "(0x0208)" in d.fault_reason


def test_statusword_fault_bit_without_emcy() -> None:
    d, _, _ = _rig()
    d._state = DriveState.DISABLED
    d.on_frame(0x83, co.encode_emcy(0, 0), 1)  # an error reset: recorded, no fault
    assert (d.state, d.emcy_count, d.last_emcy) == (DriveState.DISABLED, 1, co.Emcy(0, 0))
    _tpdo(d, SW_FAULT)
    assert d.fault_reason == "coarse (node 3): statusword fault bit set (0x0208)"


@pytest.mark.parametrize(("sw", "name"), [(0x0233, "SWITCHED_ON"), (0x0217, "QUICK_STOP_ACTIVE"),
                                          (0x0201, "invalid statusword 0x0201")])
def test_leaving_operation_enabled_while_enabled_latches(sw: int, name: str) -> None:
    d, _, _ = _rig()
    d._state = DriveState.ENABLED
    _tpdo(d, SW_ENABLED | 0x0400)  # target reached, still enabled
    assert d.state is DriveState.ENABLED
    _tpdo(d, sw)
    assert d.fault_reason == f"coarse (node 3): drive left OPERATION_ENABLED: {name} (statusword 0x{sw:04X})"


def test_leaving_operation_enabled_is_not_a_fault_unless_enabled() -> None:
    d, _, _ = _rig()
    for st in (DriveState.CONFIGURED, DriveState.DISABLED):
        d._state = st
        _tpdo(d, 0x0233)
        assert d.state is st


def test_heartbeats() -> None:
    d, _, _ = _rig()
    d.on_frame(0x703, b"\x00", 10)  # boot-up before configure(): just recorded
    assert (d.nmt_state, d.last_heartbeat_ns, d.state) == (co.NmtState.BOOTUP, 10, DriveState.UNCONFIGURED)
    d._state = DriveState.CONFIGURED
    d.on_frame(0x703, b"\x7f", 11)  # pre-operational while CONFIGURED: fine
    assert (d.nmt_state, d.last_heartbeat_ns, d.state) == (co.NmtState.PRE_OPERATIONAL, 11, DriveState.CONFIGURED)
    d.on_frame(0x703, b"\x00", 12)
    assert d.fault_reason == "coarse (node 3): drive rebooted (boot-up heartbeat)"
    d.on_frame(0x703, b"\x04", 13)  # FAULT already: recorded, reason kept
    assert (d.nmt_state, d.last_heartbeat_ns) == (co.NmtState.STOPPED, 13)
    assert d.fault_reason == "coarse (node 3): drive rebooted (boot-up heartbeat)"


@pytest.mark.parametrize("st", [DriveState.ENABLED, DriveState.DISABLED])
def test_leaving_nmt_operational_latches_unless_configured(st: DriveState) -> None:
    d, _, _ = _rig()
    d._state = st
    d.on_frame(0x703, b"\x05", 1)
    assert d.state is st
    d.on_frame(0x703, b"\x7f", 2)
    assert d.fault_reason == "coarse (node 3): drive left NMT OPERATIONAL: PRE_OPERATIONAL"


def test_emcy_and_sdo_and_strangers() -> None:
    d, _, _ = _rig()
    d._state = DriveState.ENABLED
    d.on_frame(0x83, co.encode_emcy(0x8130, 0x11), 1)
    d.on_frame(0x83, co.encode_emcy(0x5000, 0x01), 2)
    assert d.emcy_count == 2 and d.last_emcy == co.Emcy(0x5000, 0x01)
    assert d.fault_reason == "coarse (node 3): EMCY 0x8130 (life guard or heartbeat error), error register 0x11"
    d.on_frame(0x583, bytes(8), 3)
    d.on_frame(0x603, bytes(8), 4)
    assert d.sdo_frames_ignored == 2
    with pytest.raises(UnknownFrameError) as e:
        d.on_frame(0x184, bytes(6), 5)
    assert str(e.value) == "0x184 is not a frame of node 3"


def test_write_sends_torque_only_when_enabled() -> None:
    d, t, _ = _rig()
    d.write(1.0, 0)  # UNCONFIGURED: nothing on the wire
    assert t.sent == []
    d._state = DriveState.ENABLED
    d.write(1.0, 0)  # 0.1911 N·m / 0.637 N·m = 300 ‰
    d.write(-0.0049, 0)  # -1.47 ‰ -> -1
    d.write(100.0, 0)
    assert t.sent == [(0x203, co.encode_rpdo1(0x0F, 300)), (0x203, co.encode_rpdo1(0x0F, -1)),
                      (0x203, co.encode_rpdo1(0x0F, 3000))]
    assert d.command_permille == 3000 and d.commands_clamped == 1
    d.write(float("nan"), 0)
    assert t.sent[-1] == (0x203, co.encode_rpdo1(0x00, 0)) and d.command_permille == 0
    assert d.state is DriveState.FAULT
    d.write(2.0, 0)  # FAULT: zero torque, power stage held off
    assert t.sent[-1] == (0x203, co.encode_rpdo1(0x00, 0))


def test_write_when_disabled_holds_the_stop_controlword() -> None:
    d, t, _ = _rig()
    d._state = DriveState.ENABLED
    d.write(1.0, 0)
    d.quick_stop()
    assert d.state is DriveState.DISABLED and d.command_permille == 0
    d.write(1.0, 0)
    assert t.sent[-3:] == [(0x203, co.encode_rpdo1(0x02, 0)), (0x080, b""), (0x203, co.encode_rpdo1(0x02, 0))]
    d.disable()
    d.write(1.0, 0)
    assert t.sent[-3:] == [(0x203, co.encode_rpdo1(0x06, 0)), (0x080, b""), (0x203, co.encode_rpdo1(0x06, 0))]


def test_stopping_keeps_unconfigured_and_fault() -> None:
    d, t, _ = _rig()
    d.disable()  # UNCONFIGURED: nothing to send
    assert t.sent == [] and d.state is DriveState.UNCONFIGURED
    d.quick_stop()  # sent (the node may be powered), state unchanged
    assert t.sent == [(0x203, co.encode_rpdo1(0x02, 0)), (0x080, b"")] and d.state is DriveState.UNCONFIGURED
    d._state = DriveState.ENABLED
    d.command_permille = 5
    d._latch_fault("x")
    d.disable()
    assert d.state is DriveState.FAULT and d.command_permille == 0
    d.command_permille = 5
    d.quick_stop()
    assert d.state is DriveState.FAULT and d.command_permille == 0


def test_stopping_never_raises_when_the_bus_is_gone() -> None:
    d, t, _ = _rig()
    d._state = DriveState.ENABLED
    t.fail = BusError("bus down")
    d.quick_stop()
    d.disable()
    assert (d.suppressed_errors, d.last_suppressed_error, d.state) == (2, "bus down", DriveState.DISABLED)


def test_master_sync_and_heartbeat() -> None:
    t = _Transport()
    m = Cia402Master(cast(CanTransport, t), node_id=0x70, heartbeat_period_s=0.01)
    assert m.send_sync() and m.send_sync()
    assert t.sent == [(0x080, b""), (0x080, b"")] and m.syncs_sent == 2
    t.sent.clear()
    m.tick(100)
    m.tick(100 + 9_999_999)
    m.tick(100 + 10_000_000)  # due exactly one period later
    assert t.sent == [(0x770, b"\x05")] * 2 and m.heartbeats_sent == 2
    t.sent.clear()
    assert m.send_nmt(co.NmtCommand.START_REMOTE_NODE, 3)
    assert m.send_nmt(co.NmtCommand.RESET_NODE)
    assert t.sent == [(0x000, b"\x01\x03"), (0x000, b"\x81\x00")]


def test_master_sync_counter_wraps_at_240() -> None:
    t = _Transport()
    m = Cia402Master(cast(CanTransport, t), sync_counter=True)
    m._counter = 239
    for _ in range(3):
        m.send_sync()
    assert t.sent == [(0x080, b"\xf0"), (0x080, b"\x01"), (0x080, b"\x02")]
    assert m.heartbeat_cob == 0x77F and m.node_id == 0x7F and m.heartbeat_period_ns == 50_000_000


@pytest.mark.parametrize(("s", "ms"), [(0.05, 50), (0.2, 200), (0.0004, 1), (0.0016, 2), (1e-9, 1), (1.0, 1000),
                                       (2.5, 2500)])
def test_ms(s: float, ms: int) -> None:
    assert drv._ms(s) == ms


# ---- the SDO helpers on a stub canopen node ------------------------------------------------------


class _Sdo:
    def __init__(self) -> None:
        self.values: dict[tuple[int, int], bytes] = {}
        self.downloads: list[tuple[int, int, bytes]] = []
        self.fail: Exception | None = None

    def upload(self, index: int, sub: int) -> bytes:
        if self.fail is not None:
            raise self.fail
        return self.values[(index, sub)]

    def download(self, index: int, sub: int, data: bytes) -> None:
        if self.fail is not None:
            raise self.fail
        self.downloads.append((index, sub, bytes(data)))


class _Entry:
    def __init__(self, default: object) -> None:
        self.default = default


class _Node:
    def __init__(self, od: dict[int, dict[int, _Entry]] | None = None) -> None:
        self.sdo = _Sdo()
        self.object_dictionary = od or {}


def _node(od: dict[int, dict[int, _Entry]] | None = None) -> tuple[_Node, canopen.RemoteNode]:
    n = _Node(od)
    return n, cast(canopen.RemoteNode, n)


def test_sdo_read_decodes_the_entry_type_from_a_padded_answer() -> None:
    d, _, _ = _rig()
    n, node = _node()
    n.sdo.values[(0x6041, 0)] = bytes.fromhex("37020000")  # padded to 4 bytes by some servers
    n.sdo.values[(0x6061, 0)] = b"\xf6\x00"  # INTEGER8 -10
    assert d._sdo_read(node, co.OD_STATUSWORD) == 0x0237
    assert d._sdo_read(node, co.OD_MODES_OF_OPERATION_DISPLAY) == -10
    n.sdo.values[(0x1000, 0)] = b"\x01"  # too short for an UNSIGNED32
    with pytest.raises(DriveError) as e:
        d._sdo_read(node, co.OD_DEVICE_TYPE)
    assert str(e.value) == "coarse: SDO read 0x1000:0: UNSIGNED32 value: got 1 data bytes, expected 4"


def test_sdo_write_encodes_the_entry_type() -> None:
    d, _, _ = _rig()
    n, node = _node()
    d._sdo_write(node, co.OD_MODES_OF_OPERATION, 10)
    d._sdo_write(node, co.OD_SOFTWARE_POSITION_LIMIT_MIN, -5)
    assert n.sdo.downloads == [(0x6060, 0, b"\x0a"), (0x607D, 1, b"\xfb\xff\xff\xff")]


@pytest.mark.parametrize(
    ("exc", "kind", "text"),
    [
        (canopen.SdoAbortedError(0x06020000), DriveError,
         "coarse: SDO write 0x6060:0 (Modes of operation) = 10 aborted by node 3: Code 0x06020000, "
         "Object does not exist"),
        (canopen.SdoCommunicationError("No SDO response received"), TimeoutError_,
         "coarse: SDO write 0x6060:0 (Modes of operation) = 10: node 3 did not answer (No SDO response received)"),
        (can.CanError("tx failed"), BusError, "coarse: SDO write 0x6060:0 (Modes of operation) = 10: tx failed"),
        (OSError("ENETDOWN"), BusError, "coarse: SDO write 0x6060:0 (Modes of operation) = 10: ENETDOWN"),
    ],
)
def test_sdo_errors_name_the_object(exc: Exception, kind: type[Exception], text: str) -> None:
    d, _, _ = _rig()
    n, node = _node()
    n.sdo.fail = exc
    with pytest.raises(kind) as e:
        d._sdo_write(node, co.OD_MODES_OF_OPERATION, 10)
    assert str(e.value) == text


def test_sdo_read_errors_name_the_object_without_a_value() -> None:
    d, _, _ = _rig()
    n, node = _node()
    n.sdo.fail = canopen.SdoCommunicationError("timeout")
    with pytest.raises(TimeoutError_) as e:
        d._sdo_read(node, co.OD_STATUSWORD)
    assert str(e.value) == "coarse: SDO read 0x6041:0 (Statusword): node 3 did not answer (timeout)"
    with pytest.raises(TimeoutError_) as e:
        d._sdo_raw_write(node, 0x1A00, 0, co.DataType.UNSIGNED8, 0)
    assert str(e.value) == "coarse: SDO write 0x1A00:0 = 0: node 3 did not answer (timeout)"


def _mapping_od(index: int, values: list[int]) -> dict[int, dict[int, _Entry]]:
    return {index: {0: _Entry(len(values)), **{i + 1: _Entry(v) for i, v in enumerate(values)}}}


def test_map_pdo_follows_the_cia301_procedure() -> None:
    d, _, _ = _rig()
    n, node = _node(_mapping_od(0x1A00, [0x60410010, 0x60640020]))
    d._map_pdo(node, co.Obj.TPDO1_COMM, co.Obj.TPDO1_MAPPING, 0x183, co.TPDO1_MAPPING)
    u32 = co.DataType.UNSIGNED32
    assert n.sdo.downloads == [
        (0x1800, 1, co.encode_value(u32, 0x80000183)),  # invalid while mapping
        (0x1A00, 0, b"\x00"),
        (0x1A00, 1, co.encode_value(u32, 0x60410010)),
        (0x1A00, 2, co.encode_value(u32, 0x60640020)),
        (0x1A00, 0, b"\x02"),
        (0x1800, 2, b"\x01"),  # synchronous, every SYNC
        (0x1800, 1, co.encode_value(u32, 0x183)),  # valid again
    ]


def test_map_pdo_refuses_an_eds_that_is_not_the_codec_layout() -> None:
    d, _, _ = _rig()
    n, node = _node(_mapping_od(0x1600, [0x60400010]))
    with pytest.raises(DriveError) as e:
        d._map_pdo(node, co.Obj.RPDO1_COMM, co.Obj.RPDO1_MAPPING, 0x203, co.RPDO1_MAPPING)
    assert str(e.value) == (f"{d.options.eds_path}: 0x1600 maps ['0x60400010'], the codec's cyclic layout is "
                            "['0x60400010', '0x60710010']")
    assert n.sdo.downloads == []
    _, node2 = _node({})
    with pytest.raises(DriveError) as e:
        d._map_pdo(node2, co.Obj.RPDO1_COMM, co.Obj.RPDO1_MAPPING, 0x203, co.RPDO1_MAPPING)
    assert str(e.value).startswith(f"{d.options.eds_path}: PDO mapping 0x1600 unreadable: ")


class _Nmt:
    def __init__(self, answers: list[object]) -> None:
        self.answers = answers
        self.timeouts: list[float] = []

    def wait_for_heartbeat(self, timeout: float) -> str:
        self.timeouts.append(timeout)
        a = self.answers.pop(0) if self.answers else canopen.nmt.NmtError("no heartbeat")
        if isinstance(a, Exception):
            raise a
        return cast(str, a)


def test_wait_operational() -> None:
    d, _, _ = _rig()
    node = _Node()
    nmt = _Nmt([canopen.nmt.NmtError("none yet"), "PRE-OPERATIONAL", "OPERATIONAL", "STOPPED"])
    node.nmt = nmt  # type: ignore[attr-defined]
    d._wait_operational(cast(canopen.RemoteNode, node), 5.0)
    assert nmt.answers == ["STOPPED"]  # returned on the first OPERATIONAL
    assert all(0 < x <= 0.5 for x in nmt.timeouts)
    node.nmt = _Nmt(["PRE-OPERATIONAL"] * 1000)  # type: ignore[attr-defined]
    with pytest.raises(TimeoutError_) as e:
        d._wait_operational(cast(canopen.RemoteNode, node), 0.01)
    assert str(e.value) == "coarse: node 3 not NMT OPERATIONAL within 0.01 s (heartbeat says PRE-OPERATIONAL)"
    node.nmt = _Nmt([])  # type: ignore[attr-defined]
    with pytest.raises(TimeoutError_) as e:
        d._wait_operational(cast(canopen.RemoteNode, node), 0.01)
    assert str(e.value) == "coarse: node 3 not NMT OPERATIONAL within 0.01 s (no heartbeat)"


# ---- the 402 state machine walk, the fault reset and the start-up, against a scripted node ------------


class _Node402:
    """A CiA 402 node behind the stub transport: on each wait it applies the last RPDO1's controlword
    (CiA 402 drive-side transitions), then answers the SYNC with TPDO1 and (``heartbeat``) a heartbeat."""

    def __init__(self, state: co.Cia402State = co.Cia402State.SWITCH_ON_DISABLED) -> None:
        self.state = state
        self.prev_cw = 0
        self.refuse = False  #: ignore every command
        self.stuck_fault = False  #: a fault reset does not clear the fault
        self.tpdo = True
        self.heartbeat = True
        self.statusword: int | None = None  #: report this instead of the state's statusword
        self.heartbeat_age_ns = 0  #: stamp the heartbeat this long before the answer


class _Stub402(_Transport):
    def __init__(self, node: _Node402, answer_ns: int = 1_000_000) -> None:
        super().__init__()
        self.node = node
        self.drive: Cia402Drive | None = None
        self.answer_ns = answer_ns
        self.deadlines: list[int] = []
        self.now_ns.t_ns = 1_000_000_000

    def poll(self, max_frames: int = 64) -> int:
        return 0

    def rpdo_cws(self) -> list[int]:
        return [co.decode_rpdo1(d)[0] for a, d in self.sent if a == 0x203]

    def receive_until(self, deadline_ns: int, done: Any) -> bool:
        self.deadlines.append(deadline_ns - self.now_ns.t_ns)
        n, d = self.node, self.drive
        assert d is not None
        if self.now_ns.t_ns < deadline_ns:
            cws = self.rpdo_cws()
            if cws and not n.refuse:
                cw = cws[-1]
                if n.state is co.Cia402State.FAULT and n.stuck_fault:
                    pass
                else:
                    n.state, _ = co.drive_transition(n.state, cw, n.prev_cw)
                n.prev_cw = cw
            if n.tpdo:
                sw = n.statusword if n.statusword is not None else co.statusword_for_state(n.state)
                d.on_frame(0x183, co.encode_tpdo1(sw, 0), self.now_ns.t_ns)
            if n.heartbeat:
                d.on_frame(0x703, b"\x05", self.now_ns.t_ns - n.heartbeat_age_ns)
        if done():
            self.now_ns.t_ns = min(max(self.now_ns.t_ns, deadline_ns), self.now_ns.t_ns + self.answer_ns)
            return True
        self.now_ns.t_ns = max(self.now_ns.t_ns, deadline_ns)
        return False


def _rig402(state: co.Cia402State = co.Cia402State.SWITCH_ON_DISABLED, answer_ns: int = 1_000_000,
            **opts: Any) -> tuple[Cia402Drive, _Stub402, _Node402]:
    node = _Node402(state)
    t = _Stub402(node, answer_ns)
    tr = cast(CanTransport, t)
    d = Cia402Drive("coarse", 3, tr, SCALING, Cia402Master(tr), Cia402Options(**opts))
    t.drive = d
    d._state = DriveState.CONFIGURED
    return d, t, node


def test_enable_walks_from_switch_on_disabled() -> None:
    d, t, _ = _rig402()
    d.enable()
    assert t.rpdo_cws() == [0x00, 0x06, 0x07, 0x0F]  # the first step only fetches a fresh status word
    assert all(co.decode_rpdo1(data)[1] == 0 for a, data in t.sent if a == 0x203)  # zero torque throughout
    assert t.sent.count((0x080, b"")) == 4  # a SYNC after each RPDO
    assert (d.state, d.fault_reason, d.last_emcy, d._controlword) == (DriveState.ENABLED, None, None, 0x0F)


def test_enable_does_not_trust_a_stale_statusword() -> None:
    d, t, _ = _rig402()
    d.statusword = SW_ENABLED  # from before a disable(): the node is SWITCH_ON_DISABLED now
    d.enable()
    assert t.rpdo_cws() == [0x00, 0x06, 0x07, 0x0F]


def test_enable_step_waits_two_cycles_at_least_5_ms() -> None:
    d, t, _ = _rig402()
    d.enable(10.0)
    assert t.deadlines[0] == 5_000_000
    d, t, _ = _rig402(cycle_period_s=0.01)
    d.enable(10.0)
    assert t.deadlines[0] == 20_000_000
    d, t, _ = _rig402(cycle_period_s=1.0)
    d.enable(10.0)
    assert t.deadlines[0] == 2_000_000_000
    d, t, node = _rig402(cycle_period_s=5.0)  # the step outlasts the timeout: the deadline rules
    node.refuse = True
    with pytest.raises(TimeoutError_):
        d.enable()
    assert t.deadlines[0] == 1_000_000_000  # enable()'s default timeout: 1 s


def test_enable_resets_a_fault_that_arose_during_start_up() -> None:
    d, t, _ = _rig402(co.Cia402State.FAULT)
    d.enable(1.0)
    assert t.rpdo_cws() == [0x00, 0x80, 0x06, 0x07, 0x0F]
    assert d.cleared_at_start is None and d.state is DriveState.ENABLED


def test_enable_refuses_a_fault_found_at_configure() -> None:
    d, t, _ = _rig402(co.Cia402State.FAULT)
    d._fault_before_start = "statusword 0x0208"
    with pytest.raises(DriveFault) as e:
        d.enable(1.0)
    assert str(e.value) == ("coarse (node 3): in FAULT before start-up (statusword 0x0208); not cleared: find the "
                            "cause, then start with --clear-faults (or `rmtc-hil ctl clear` on a running daemon)")
    assert t.rpdo_cws() == [0x00]
    d.enable(1.0, clear_faults=True)
    assert d.cleared_at_start == "statusword 0x0208" and d.state is DriveState.ENABLED


def test_enable_clears_when_told_and_records_it() -> None:
    d, t, _ = _rig402(co.Cia402State.FAULT)
    d.enable(1.0, clear_faults=True)
    assert d.cleared_at_start == "statusword 0x0208" and t.rpdo_cws()[:2] == [0x00, 0x80]


def test_enable_gives_up_after_one_reset() -> None:
    d, t, node = _rig402(co.Cia402State.FAULT)
    node.stuck_fault = True
    with pytest.raises(DriveFault) as e:
        d.enable(1.0)
    assert str(e.value) == "coarse (node 3): still in FAULT after a fault reset (statusword 0x0208)"
    assert t.rpdo_cws() == [0x00, 0x80, 0x00]


@pytest.mark.parametrize(("setup", "text"), [
    ("refuse", "stuck in SWITCH_ON_DISABLED (NMT OPERATIONAL)"),
    ("silent", "stuck in no statusword yet (NMT unknown)"),
    ("refuse after reset", "stuck in SWITCH_ON_DISABLED (NMT OPERATIONAL, after a fault reset)"),
])
def test_enable_timeout_texts(setup: str, text: str) -> None:
    d, _, node = _rig402(co.Cia402State.FAULT if setup == "refuse after reset" else co.Cia402State.SWITCH_ON_DISABLED)
    if setup == "silent":
        node.tpdo = node.heartbeat = False
    if setup == "refuse after reset":
        orig = d._step  # the node leaves FAULT on the reset edge, then ignores everything

        def step(cw: int, deadline_ns: int) -> bool:
            ok = orig(cw, deadline_ns)
            if node.state is co.Cia402State.SWITCH_ON_DISABLED:
                node.refuse = True
            return ok

        d._step = step  # type: ignore[method-assign, assignment]
    else:
        node.refuse = True
    with pytest.raises(TimeoutError_) as e:
        d.enable(0.05)
    assert str(e.value) == f"coarse (node 3): not OPERATION_ENABLED within 0.05 s: {text}"


def test_enable_again_after_a_latched_fault() -> None:
    d, t, node = _rig402()
    d.enable()
    d.write(0.5, 0)
    node.state = co.Cia402State.FAULT
    d.on_frame(0x183, co.encode_tpdo1(SW_FAULT, 0), 0)
    assert d.state is DriveState.FAULT
    t.sent.clear()
    d.enable(1.0, clear_faults=True)
    assert t.rpdo_cws()[:2] == [0x0F, 0x80]  # the first step repeats the last controlword
    assert (d.state, d.fault_reason) == (DriveState.ENABLED, None)


def test_a_fresh_drive_holds_the_power_stage_off() -> None:
    d, t, _ = _rig402()
    assert d.command_permille == 0
    d.write(1.0, 0)  # CONFIGURED: zero torque, controlword 0
    assert t.rpdo_cws() == [0x00] and co.decode_rpdo1(t.sent[-1][1]) == (0, 0)
    d2 = Cia402Drive("x", 4, cast(CanTransport, _Transport()), SCALING, d.master, now_ns=lambda: 42)
    assert d2.now_ns() == 42


def test_write_rounds_the_per_mille() -> None:
    d, t, _ = _rig402()
    d.enable()
    d.write(5.0, 0)  # 5 V · 0.1911 N·m/V / 0.637 N·m = 1500 ‰
    assert co.decode_rpdo1(t.sent[-1][1]) == (0x0F, 1500) and d.command_permille == 1500


def test_clear_fault_resets_on_an_edge_and_waits_for_a_fresh_status() -> None:
    d, t, _ = _rig402(co.Cia402State.FAULT)
    d.clear_fault()  # not faulted: nothing
    assert t.sent == []
    d._state = DriveState.ENABLED
    d.on_frame(0x183, co.encode_tpdo1(SW_FAULT, 0), 0)  # latched, the cached status says FAULT
    d.last_emcy = co.Emcy(0x2310, 3)
    d.clear_fault()
    assert t.rpdo_cws() == [0x80]  # the cached FAULT: the reset edge at once
    assert (d.state, d.fault_reason, d.last_emcy, d._hold_controlword) == (DriveState.DISABLED, None, None, 0)
    d.write(1.0, 0)
    assert co.decode_rpdo1(t.sent[-1][1]) == (0x00, 0)


def test_clear_fault_of_a_latch_the_status_does_not_show() -> None:
    d, t, _ = _rig402(co.Cia402State.OPERATION_ENABLED)
    d._state = DriveState.ENABLED
    d.on_frame(0x183, co.encode_tpdo1(SW_ENABLED, 0), 0)
    d.on_frame(0x83, co.encode_emcy(0x2310, 3), 0)  # EMCY latched it; the status word is fine
    d.on_frame(0x703, b"\x05", t.now_ns.t_ns)
    d.clear_fault()
    assert t.rpdo_cws() == [0x00]  # one step for a status word sent after the clear began
    assert d.state is DriveState.DISABLED


def test_clear_fault_toggles_bit_7_while_the_fault_stays() -> None:
    d, t, node = _rig402(co.Cia402State.FAULT)
    node.stuck_fault = True
    d._state = DriveState.ENABLED
    d._latch_fault("x")
    d.on_frame(0x183, co.encode_tpdo1(SW_FAULT, 0), 0)
    with pytest.raises(TimeoutError_) as e:
        d.clear_fault(0.01)
    assert str(e.value) == "coarse (node 3): fault not cleared within 0.01 s: FAULT, heartbeat ok"
    cws = t.rpdo_cws()
    assert cws[:4] == [0x80, 0x00, 0x80, 0x00] and set(cws) == {0x00, 0x80}


def test_clear_fault_needs_a_heartbeat() -> None:
    d, t, node = _rig402(co.Cia402State.FAULT)
    node.heartbeat = False
    d._state = DriveState.ENABLED
    d._latch_fault("x")
    d.on_frame(0x183, co.encode_tpdo1(SW_FAULT, 0), 0)
    with pytest.raises(TimeoutError_) as e:
        d.clear_fault(0.01)
    assert str(e.value) == "coarse (node 3): fault not cleared within 0.01 s: SWITCH_ON_DISABLED, heartbeat missing"
    assert t.rpdo_cws()[0] == 0x80 and set(t.rpdo_cws()[1:]) == {0x00}  # out of FAULT: no more resets


def test_clear_fault_with_an_invalid_statusword_sends_no_reset() -> None:
    d, t, node = _rig402(co.Cia402State.FAULT)
    d._state = DriveState.ENABLED
    d._latch_fault("x")
    d.on_frame(0x183, co.encode_tpdo1(SW_FAULT, 0), 0)
    node.statusword = 0x0201
    with pytest.raises(TimeoutError_) as e:
        d.clear_fault(0.01)
    assert str(e.value) == ("coarse (node 3): fault not cleared within 0.01 s: invalid statusword 0x0201, "
                            "heartbeat ok")
    assert t.rpdo_cws()[0] == 0x80 and set(t.rpdo_cws()[1:]) == {0x00}


def test_clear_fault_heartbeat_age_on_its_boundary() -> None:
    """A heartbeat exactly heartbeat_timeout_s old is still fresh; one nanosecond older is not."""
    for answer_ns, cleared in ((0, True), (1, False)):  # the check runs answer_ns after the heartbeat's stamp
        d, _t, node = _rig402(co.Cia402State.FAULT, answer_ns=answer_ns, heartbeat_timeout_s=1.0)
        node.heartbeat_age_ns = 1_000_000_000
        d._state = DriveState.ENABLED
        d._latch_fault("x")
        d.on_frame(0x183, co.encode_tpdo1(SW_FAULT, 0), 0)
        if cleared:
            d.clear_fault(1.0)
            assert d.state is DriveState.DISABLED
        else:
            with pytest.raises(TimeoutError_, match="SWITCH_ON_DISABLED, heartbeat missing"):
                d.clear_fault(1e-6)


def test_clear_fault_deadline() -> None:
    d, t, node = _rig402(co.Cia402State.FAULT, cycle_period_s=5.0)
    node.stuck_fault = True
    d._state = DriveState.ENABLED
    d._latch_fault("x")
    with pytest.raises(TimeoutError_) as e:
        d.clear_fault()
    assert t.deadlines[0] == 1_000_000_000 and "within 1.0 s" in str(e.value)


class _Network:
    def __init__(self) -> None:
        self.periodic: list[tuple[int, bytes, float]] = []
        self.stopped = 0
        self.disconnected = 0
        self.nodes: dict[int, Any] = {}

    def send_periodic(self, cob: int, data: bytes, period: float) -> Any:
        self.periodic.append((cob, bytes(data), period))
        net = self

        class _Task:
            def stop(self) -> None:
                net.stopped += 1

        return _Task()

    def disconnect(self) -> None:
        self.disconnected += 1

    def add_node(self, node: Any) -> None:
        self.nodes[node.id] = node


def test_sdo_session_is_reentrant_and_produces_the_master_heartbeat() -> None:
    t = _Transport()
    net = _Network()
    opened: list[int] = []

    def factory() -> canopen.Network:
        opened.append(1)
        return cast(canopen.Network, net)

    m = Cia402Master(cast(CanTransport, t), node_id=0x70, heartbeat_period_s=0.5, network_factory=factory)
    m.tick(0)
    with m.sdo_session() as a:
        with m.sdo_session() as b:
            assert a is b and m._session_depth == 2
        assert m._session_depth == 1 and net.stopped == 0
    assert opened == [1] and net.periodic == [(0x770, b"\x05", 0.5)]
    assert (net.stopped, net.disconnected, m._session, m._session_depth, m._next_heartbeat_ns) == (1, 1, None, 0, None)


def test_sdo_session_that_cannot_open_is_a_bus_error() -> None:
    def factory() -> canopen.Network:
        raise OSError("no such device")

    m = Cia402Master(cast(CanTransport, _Transport()), network_factory=factory)
    with pytest.raises(BusError) as e, m.sdo_session():
        pass
    assert str(e.value) == "cannot open the CANopen SDO session: no such device"


def test_master_heartbeat_period_in_ns() -> None:
    assert Cia402Master(cast(CanTransport, _Transport()), heartbeat_period_s=1.0).heartbeat_period_ns == 10**9


def test_configure_drains_then_supervises_from_now(monkeypatch: pytest.MonkeyPatch) -> None:
    d, t, _ = _rig402()
    d._state = DriveState.UNCONFIGURED
    d.master._network_factory = lambda: cast(canopen.Network, _Network())
    polls = [3, 1, 0]
    monkeypatch.setattr(t, "poll", lambda n=64: polls.pop(0), raising=False)
    seen: list[Any] = []
    monkeypatch.setattr(d, "_configure", lambda network: seen.append(network))
    d._fault_reason = "old"
    t.now_ns.t_ns = 123
    d.configure()
    assert polls == [] and len(seen) == 1
    assert (d.state, d.fault_reason, d._supervise_from_ns) == (DriveState.CONFIGURED, None, 123)


# ---- _configure on a stub canopen node ----------------------------------------------------------------


class _CoNode:
    def __init__(self, node_id: int, eds: str) -> None:
        self.id = node_id
        self.eds = eds
        self.values: dict[tuple[int, int], bytes] = {
            (0x1000, 0): co.encode_value(co.DataType.UNSIGNED32, 0x00020192),
            (0x6041, 0): co.encode_value(co.DataType.UNSIGNED16, 0x0250),
            (0x6076, 0): co.encode_value(co.DataType.UNSIGNED32, 637),
            (0x6061, 0): co.encode_value(co.DataType.INTEGER8, 10),
        }
        self.downloads: list[tuple[int, int, bytes]] = []
        self.commands: list[int] = []
        node = self

        class _Sdo:
            RESPONSE_TIMEOUT = 0.3

            def upload(self, index: int, sub: int) -> bytes:
                return node.values[(index, sub)]

            def download(self, index: int, sub: int, data: bytes) -> None:
                node.downloads.append((index, sub, bytes(data)))

        class _Nmt:
            def send_command(self, cmd: int) -> None:
                node.commands.append(cmd)

            def wait_for_heartbeat(self, timeout: float) -> str:
                return "OPERATIONAL"

        self.sdo = _Sdo()
        self.nmt = _Nmt()
        self.object_dictionary = {**_mapping_od(0x1600, [0x60400010, 0x60710010]),
                                  **_mapping_od(0x1A00, [0x60410010, 0x60640020])}

    def written(self, index: int, sub: int = 0) -> bytes:
        return [data for i, s, data in self.downloads if (i, s) == (index, sub)][-1]


def _configure_rig(monkeypatch: pytest.MonkeyPatch, **opts: Any) -> tuple[Cia402Drive, _Network, list[_CoNode]]:
    made: list[_CoNode] = []

    def make(node_id: int, eds: str) -> _CoNode:
        made.append(_CoNode(node_id, eds))
        return made[-1]

    monkeypatch.setattr(canopen, "RemoteNode", make)
    d, _, _ = _rig402(**opts)
    return d, _Network(), made


def test_configure_sequence(monkeypatch: pytest.MonkeyPatch) -> None:
    d, net, made = _configure_rig(monkeypatch, sdo_timeout_s=0.7, cycle_period_s=1.0)
    d._configure(cast(canopen.Network, net))
    node = made[0]
    assert (node.id, node.eds, node.sdo.RESPONSE_TIMEOUT) == (3, str(d.options.eds_path), 0.7)
    assert node.commands == [0x80, 0x01]  # pre-operational first, start last
    assert node.written(0x1006) == co.encode_value(co.DataType.UNSIGNED32, 1_000_000)  # µs
    assert node.written(0x6060) == b"\x0a"
    assert net.nodes == {}  # the node is taken off the network again
    assert d._fault_before_start is None  # 0x0250: SWITCH_ON_DISABLED


def test_configure_notes_a_fault_it_finds(monkeypatch: pytest.MonkeyPatch) -> None:
    d, net, _made = _configure_rig(monkeypatch)
    d.last_emcy = co.Emcy(0x2310, 3)
    orig = _CoNode.__init__

    def faulted(self: _CoNode, node_id: int, eds: str) -> None:
        orig(self, node_id, eds)
        self.values[(0x6041, 0)] = co.encode_value(co.DataType.UNSIGNED16, 0x0208)

    monkeypatch.setattr(_CoNode, "__init__", faulted)
    d._configure(cast(canopen.Network, net))
    assert d._fault_before_start == "statusword 0x0208; last EMCY 0x2310 (continuous over-current)"


def test_configure_does_not_take_an_invalid_statusword_for_a_fault(monkeypatch: pytest.MonkeyPatch) -> None:
    d, net, _made = _configure_rig(monkeypatch)
    orig = _CoNode.__init__

    def invalid(self: _CoNode, node_id: int, eds: str) -> None:
        orig(self, node_id, eds)
        self.values[(0x6041, 0)] = co.encode_value(co.DataType.UNSIGNED16, 0x0001)

    monkeypatch.setattr(_CoNode, "__init__", invalid)
    d._configure(cast(canopen.Network, net))
    assert d._fault_before_start is None


@pytest.mark.parametrize(("key", "value", "text"), [
    ((0x1000, 0), co.encode_value(co.DataType.UNSIGNED32, 0x00000191),
     "coarse: node 3 device type 0x00000191 is not a CiA 402 drive"),
    ((0x6061, 0), co.encode_value(co.DataType.INTEGER8, 8),
     "coarse: node 3 0x6061 shows mode 8 after writing 10 (CST)"),
    ((0x6076, 0), co.encode_value(co.DataType.UNSIGNED32, 500),
     "coarse: node 3 0x6076 rated torque 500 mN·m, the scaling says 637 mN·m (fix drivers/cia402/scaling.yaml)"),
])
def test_configure_refusals(monkeypatch: pytest.MonkeyPatch, key: tuple[int, int], value: bytes, text: str) -> None:
    d, net, _made = _configure_rig(monkeypatch)
    orig = _CoNode.__init__

    def patched(self: _CoNode, node_id: int, eds: str) -> None:
        orig(self, node_id, eds)
        self.values[key] = value

    monkeypatch.setattr(_CoNode, "__init__", patched)
    with pytest.raises(DriveError) as e:
        d._configure(cast(canopen.Network, net))
    assert str(e.value) == text
    assert net.nodes == {}

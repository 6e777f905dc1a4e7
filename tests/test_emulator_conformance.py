"""The emulated CiA 402 node against CiA 301, checked with an unmodified canopen master and raw
frames: each case below was accepted (or left unanswered) before."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from rmtc_hil.config.emulator import load_emulator_config
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.edge.canopen_log import route_canopen_logging
from rmtc_hil.edge.emulator import Emulator
from rmtc_hil.edge.emulator.cia402_node import DEFAULT_EDS

ROOT = Path(__file__).resolve().parents[1]
NODE = 1


@pytest.fixture
def rig(virtual_channel: str) -> Iterator[tuple[Emulator, canopen.RemoteNode, can.BusABC]]:
    cfg, scaling = load_emulator_config(ROOT / "configs" / "emulator-cia402.yaml")
    cfg = dataclasses.replace(cfg, cia402=dataclasses.replace(cfg.cia402, sdo_thread=False))
    emu = Emulator.open(cfg, scaling, interface="virtual", channel=virtual_channel)
    emu.start_background()
    net = canopen.Network()
    net.connect(interface="virtual", channel=virtual_channel)
    node = canopen.RemoteNode(NODE, str(DEFAULT_EDS))
    net.add_node(node)
    raw = can.Bus(interface="virtual", channel=virtual_channel)
    try:
        node.nmt.wait_for_heartbeat(timeout=5.0)
        yield emu, node, raw
    finally:
        raw.shutdown()
        net.disconnect()
        emu.close()


def _frames(bus: can.BusABC, arbitration_id: int, seconds: float) -> list[bytes]:
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None and m.arbitration_id == arbitration_id:
            out.append(bytes(m.data))
    return out


def _abort(fn: object) -> int:
    with pytest.raises(SdoAbortedError) as info:
        fn()  # type: ignore[operator]
    return int(info.value.code)


def test_mapping_follows_cia301(rig) -> None:
    _, node, _ = rig
    cob = node.sdo[0x1800][1].raw
    # the PDO is valid: its mapping cannot change
    assert _abort(lambda: node.sdo[0x1A00][1].__setattr__("raw", 0x60410010)) == co.SDO_ABORT_UNSUPPORTED_ACCESS
    node.sdo[0x1800][1].raw = cob | 0x80000000  # invalid
    # sub-index 0 is not 0 yet
    assert _abort(lambda: node.sdo[0x1A00][1].__setattr__("raw", 0x60410010)) == co.SDO_ABORT_UNSUPPORTED_ACCESS
    node.sdo[0x1A00][0].raw = 0
    # 0x1018:01 (vendor id) is not mappable (PDOMapping=0 in the EDS)
    assert _abort(lambda: node.sdo[0x1A00][1].__setattr__("raw", 0x10180120)) == co.SDO_ABORT_NOT_MAPPABLE
    # transmission types the node does not produce: refused, not accepted and silent
    assert _abort(lambda: node.sdo[0x1800][2].__setattr__("raw", 255)) == co.SDO_ABORT_VALUE_RANGE
    assert _abort(lambda: node.sdo[0x1800][5].__setattr__("raw", 10)) == co.SDO_ABORT_VALUE_RANGE


def test_a_remapped_tpdo_sends_the_objects_value(rig) -> None:
    """0x6072 went out as 0 while SDO read 3000."""
    _emu, node, raw = rig
    node.tpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6072)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo.save()
    want = node.sdo[0x6072].raw
    assert want != 0
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for _ in range(3):
        raw.send(can.Message(arbitration_id=co.COB_SYNC, data=b"", is_extended_id=False))
    frames = _frames(raw, 0x180 + NODE, 0.5)
    assert frames, "no TPDO after SYNC"
    assert int.from_bytes(frames[-1][2:4], "little") == want


def test_rpdo_of_the_wrong_length_answers_with_emcy(rig) -> None:
    _emu, node, raw = rig
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    raw.send(can.Message(arbitration_id=0x200 + NODE, data=b"\x06\x00\x00", is_extended_id=False))
    short = _frames(raw, 0x80 + NODE, 0.3)
    raw.send(can.Message(arbitration_id=0x200 + NODE, data=b"\x06\x00\x00\x00\x00\x00\x00", is_extended_id=False))
    long = _frames(raw, 0x80 + NODE, 0.3)
    assert [int.from_bytes(f[:2], "little") for f in short] == [co.EMCY_PDO_LENGTH_ERROR]
    assert [int.from_bytes(f[:2], "little") for f in long] == [co.EMCY_PDO_LENGTH_EXCEEDED]


def test_no_emcy_while_stopped(rig) -> None:
    emu, node, raw = rig
    node.nmt.state = "STOPPED"
    time.sleep(0.05)
    emu.cia402[0].fault()
    assert _frames(raw, 0x80 + NODE, 0.3) == []
    assert emu.cia402[0].emcy_log[-1][0] == 0x5000  # latched all the same


def test_a_garbage_sdo_command_is_aborted_with_its_own_index(rig) -> None:
    _, _, raw = rig
    raw.send(can.Message(arbitration_id=0x600 + NODE, data=bytes([0xE0, 0x41, 0x60, 0x00, 0, 0, 0, 0]),
                         is_extended_id=False))
    (reply,) = _frames(raw, 0x580 + NODE, 0.3)
    assert reply == co.encode_sdo_abort(0x6041, 0, co.SDO_ABORT_COMMAND)


def test_an_empty_master_heartbeat_does_not_arm_the_consumer(rig) -> None:
    emu, node, raw = rig
    master = 0x7F
    node.sdo[0x1016][1].raw = (master << 16) | 50  # consume the master's heartbeat, 50 ms
    drive = emu.cia402[0]
    raw.send(can.Message(arbitration_id=0x700 + master, data=b"", is_extended_id=False))
    time.sleep(0.15)  # three consumer times: an armed consumer would have timed out and faulted
    assert drive._consumer_deadline_ns is None
    assert all(code != 0x8130 for code, _ in drive.emcy_log), drive.emcy_log  # no heartbeat error
    raw.send(can.Message(arbitration_id=0x700 + master, data=b"\x05", is_extended_id=False))
    time.sleep(0.01)
    assert drive._consumer_deadline_ns is not None  # a real heartbeat arms it


def test_canopen_log_records_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    route_canopen_logging()
    route_canopen_logging()  # idempotent
    try:
        raise ValueError("boom\nsecond line")
    except ValueError:
        logging.getLogger("canopen.sdo.server").exception("error in a callback")
    err = capsys.readouterr().err
    assert err == "rmtc-hil: canopen: error: error in a callback (ValueError: boom)\n"

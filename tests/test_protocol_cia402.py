"""CiA 301 / CiA 402 codec: golden bytes, state machine tables, fuzzing.

Golden frames are taken from the standards' examples and the byte layouts they define:
CiA 301 v4.2 §7.2.8.3.1 (NMT: COB-ID 0x000, [command specifier, node id], node id 0 = all),
§7.2.8.3.2 (heartbeat: COB-ID 0x700 + node, one byte state: 0x00 boot-up, 0x04 stopped,
0x05 operational, 0x7F pre-operational), §7.2.7 (EMCY: COB-ID 0x080 + node, error code u16 LE,
error register u8, 5 manufacturer bytes), §7.2.5 (SYNC: COB-ID 0x080, no data or a counter byte),
§7.2.4.3 (expedited SDO: 0x23/0x27/0x2B/0x2F download, 0x40 upload, 0x60 download response,
0x43/0x4B/0x4F upload response, 0x80 abort); CiA 402-2 (controlword 0x6040 commands, statusword
0x6041 state coding, modes 0x6060). All CANopen multibyte values are little endian.
"""

from __future__ import annotations

import contextlib
import struct

import pytest
from error_texts import assert_raises_exactly, assert_raises_with_prefix
from hypothesis import given, settings
from hypothesis import strategies as st

from rmtc_hil.core.protocol import cia402 as c
from rmtc_hil.core.protocol.cia402 import Cia402State as S
from rmtc_hil.core.protocol.cia402 import Controlword as CW
from rmtc_hil.errors import FrameLengthError, ProtocolError, UnknownFrameError, ValueRangeError

# ---- COB-IDs ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "node", "cob"),
    [
        (c.FrameKind.EMCY, 1, 0x081),
        (c.FrameKind.TPDO1, 1, 0x181),
        (c.FrameKind.RPDO1, 1, 0x201),
        (c.FrameKind.TPDO2, 5, 0x285),
        (c.FrameKind.RPDO2, 5, 0x305),
        (c.FrameKind.TPDO3, 5, 0x385),
        (c.FrameKind.RPDO3, 5, 0x405),
        (c.FrameKind.TPDO4, 5, 0x485),
        (c.FrameKind.RPDO4, 5, 0x505),
        (c.FrameKind.SDO_TX, 2, 0x582),
        (c.FrameKind.SDO_RX, 2, 0x602),
        (c.FrameKind.HEARTBEAT, 127, 0x77F),
    ],
)
def test_cob_id_predefined_connection_set(kind: c.FrameKind, node: int, cob: int) -> None:
    assert c.cob_id(kind, node) == cob
    assert c.classify(cob) == (kind, node)


def test_broadcast_cob_ids() -> None:
    assert c.cob_id(c.FrameKind.NMT) == 0x000
    assert c.cob_id(c.FrameKind.SYNC) == 0x080
    assert c.cob_id(c.FrameKind.TIME) == 0x100
    assert c.classify(0x000) == (c.FrameKind.NMT, 0)
    assert c.classify(0x080) == (c.FrameKind.SYNC, 0)
    with pytest.raises(ValueRangeError):
        c.cob_id(c.FrameKind.SYNC, 3)
    with pytest.raises(ValueRangeError):
        c.cob_id(c.FrameKind.TPDO1)


@pytest.mark.parametrize("node", [0, 128, -1, 255])
def test_node_id_range_checked(node: int) -> None:
    with pytest.raises(ValueRangeError):
        c.cob_id(c.FrameKind.RPDO1, node)


@pytest.mark.parametrize("cob", [0x001, 0x07F, 0x101, 0x17F, 0x180, 0x200, 0x700, 0x780, 0x7E4, 0x7E5, 0x800, -1])
def test_unknown_cob_ids(cob: int) -> None:
    with pytest.raises(UnknownFrameError):
        c.classify(cob)


# ---- NMT / SYNC / heartbeat / EMCY -------------------------------------------------------------


@pytest.mark.parametrize(
    ("command", "node", "data"),
    [
        (c.NmtCommand.START_REMOTE_NODE, 0, b"\x01\x00"),  # CiA 301: start all nodes = 0x000 [01 00]
        (c.NmtCommand.START_REMOTE_NODE, 5, b"\x01\x05"),
        (c.NmtCommand.STOP_REMOTE_NODE, 5, b"\x02\x05"),
        (c.NmtCommand.ENTER_PRE_OPERATIONAL, 0, b"\x80\x00"),
        (c.NmtCommand.RESET_NODE, 127, b"\x81\x7f"),
        (c.NmtCommand.RESET_COMMUNICATION, 1, b"\x82\x01"),
    ],
)
def test_nmt_golden(command: c.NmtCommand, node: int, data: bytes) -> None:
    assert c.encode_nmt(command, node) == data
    assert c.decode_nmt(data) == (command, node)
    assert c.decode_frame(0x000, data) == (c.FrameKind.NMT, 0, (command, node))


def test_nmt_errors() -> None:
    with pytest.raises(ValueRangeError):
        c.decode_nmt(b"\x03\x00")  # no such command specifier
    with pytest.raises(FrameLengthError):
        c.decode_nmt(b"\x01")
    with pytest.raises(ValueRangeError):
        c.encode_nmt(c.NmtCommand.START_REMOTE_NODE, 128)


@pytest.mark.parametrize(
    ("state", "byte"),
    [(c.NmtState.BOOTUP, 0x00), (c.NmtState.STOPPED, 0x04), (c.NmtState.OPERATIONAL, 0x05),
     (c.NmtState.PRE_OPERATIONAL, 0x7F)],
)
def test_heartbeat_golden(state: c.NmtState, byte: int) -> None:
    assert c.encode_heartbeat(state) == bytes((byte,))
    assert c.decode_heartbeat(bytes((byte,))) is state
    # CiA 301: node 1 operational heartbeat = 0x701 [05]
    if state is c.NmtState.OPERATIONAL:
        assert c.cob_id(c.FrameKind.HEARTBEAT, 1) == 0x701
        assert c.decode_frame(0x701, b"\x05") == (c.FrameKind.HEARTBEAT, 1, c.NmtState.OPERATIONAL)


def test_heartbeat_toggle_bit_ignored_and_errors() -> None:
    assert c.decode_heartbeat(b"\x85") is c.NmtState.OPERATIONAL  # node-guarding toggle bit 7
    with pytest.raises(ValueRangeError):
        c.decode_heartbeat(b"\x01")
    with pytest.raises(FrameLengthError):
        c.decode_heartbeat(b"\x05\x00")


def test_sync_golden() -> None:
    assert c.encode_sync() == b""
    assert c.decode_sync(b"") is None
    assert c.encode_sync(1) == b"\x01"
    assert c.decode_frame(0x080, b"\xf0") == (c.FrameKind.SYNC, 0, 240)
    for bad in (0, 241):
        with pytest.raises(ValueRangeError):
            c.encode_sync(bad)
    with pytest.raises(FrameLengthError):
        c.decode_sync(b"\x01\x02")


def test_emcy_golden() -> None:
    # CiA 301 EMCY: error code 0x8130 (life guard / heartbeat error), register 0x11 (generic +
    # communication), node 3 -> COB-ID 0x083, data [30 81 11 00 00 00 00 00]
    data = bytes.fromhex("3081110000000000")
    assert c.encode_emcy(0x8130, 0x11) == data
    e = c.decode_emcy(data)
    assert (e.error_code, e.error_register, e.manufacturer, e.is_error_reset) == (0x8130, 0x11, b"\0" * 5, False)
    assert c.decode_frame(0x083, data) == (c.FrameKind.EMCY, 3, e)
    # error reset (code 0x0000) with manufacturer bytes
    data = bytes.fromhex("0000000102030405")
    assert c.encode_emcy(0, 0, b"\x01\x02\x03\x04\x05") == data
    assert c.decode_emcy(data).is_error_reset
    with pytest.raises(FrameLengthError):
        c.decode_emcy(data[:7])
    with pytest.raises(ValueRangeError):
        c.encode_emcy(0x10000, 0)
    with pytest.raises(ValueRangeError):
        c.encode_emcy(0x1000, 0, b"123456")


# ---- controlword / statusword --------------------------------------------------------------


@pytest.mark.parametrize(
    ("command", "data"),
    [
        (CW.SHUTDOWN, b"\x06\x00"),
        (CW.SWITCH_ON, b"\x07\x00"),
        (CW.ENABLE_OPERATION, b"\x0f\x00"),  # controlword "enable operation" 0x000F LE = [0F 00]
        (CW.DISABLE_VOLTAGE, b"\x00\x00"),
        (CW.QUICK_STOP, b"\x02\x00"),
        (CW.FAULT_RESET, b"\x80\x00"),
    ],
)
def test_controlword_golden(command: CW, data: bytes) -> None:
    assert struct.pack("<H", command) == data
    assert c.command_from_controlword(int(command)) is command


def test_controlword_dont_care_bits() -> None:
    # CiA 402 command coding: shutdown 0xxx x110, disable voltage 0xxx xx0x, quick stop 0xxx x01x,
    # switch on / disable operation 0xxx 0111, enable operation 0xxx 1111, fault reset bit 7 edge.
    assert c.command_from_controlword(0x000E) is CW.SHUTDOWN
    assert c.command_from_controlword(0x0005) is CW.DISABLE_VOLTAGE
    assert c.command_from_controlword(0x000B) is CW.QUICK_STOP
    assert c.command_from_controlword(0x0107) is CW.DISABLE_OPERATION  # halt bit does not matter
    assert c.command_from_controlword(0x008F) is CW.FAULT_RESET
    assert CW.DISABLE_OPERATION is CW.SWITCH_ON
    assert c.is_fault_reset_edge(0x0000, 0x0080)
    assert not c.is_fault_reset_edge(0x0080, 0x0080)
    assert not c.is_fault_reset_edge(0x0000, 0x000F)


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        # typical statuswords of CiA 402 drives (bit 9 remote, bit 4 voltage enabled)
        (0x0000, S.NOT_READY_TO_SWITCH_ON),
        (0x0250, S.SWITCH_ON_DISABLED),
        (0x0240, S.SWITCH_ON_DISABLED),
        (0x0231, S.READY_TO_SWITCH_ON),
        (0x0233, S.SWITCHED_ON),
        (0x0237, S.OPERATION_ENABLED),
        (0x0637, S.OPERATION_ENABLED),  # + target reached
        (0x0217, S.QUICK_STOP_ACTIVE),
        (0x021F, S.FAULT_REACTION_ACTIVE),
        (0x0218, S.FAULT),
        (0x0208, S.FAULT),
    ],
)
def test_statusword_decode(statusword: int, state: S) -> None:
    assert c.state_from_statusword(statusword) is state


@pytest.mark.parametrize("statusword", [0x0001, 0x0003, 0x0041, 0x0061])
def test_statusword_invalid(statusword: int) -> None:
    with pytest.raises(ValueRangeError):
        c.state_from_statusword(statusword)


@pytest.mark.parametrize("state", list(S))
def test_statusword_encode_round_trip(state: S) -> None:
    sw = c.statusword_for_state(state)
    assert c.state_from_statusword(sw) is state
    assert sw & c.SW_REMOTE
    extra = c.SW_WARNING | c.SW_TARGET_REACHED
    assert c.state_from_statusword(c.statusword_for_state(state, extra_bits=extra)) is state
    with pytest.raises(ValueRangeError):
        c.statusword_for_state(state, extra_bits=c.SW_FAULT)


def test_statusword_encode_golden() -> None:
    assert c.statusword_for_state(S.OPERATION_ENABLED) == 0x0237
    assert c.statusword_for_state(S.SWITCH_ON_DISABLED) == 0x0240
    assert c.statusword_for_state(S.FAULT) == 0x0208


# CiA 402 state machine, numbered transitions triggered by a controlword
DRIVE_CASES = [
    (S.SWITCH_ON_DISABLED, CW.SHUTDOWN, S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, CW.SWITCH_ON, S.SWITCHED_ON, 3),
    (S.SWITCHED_ON, CW.ENABLE_OPERATION, S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, CW.DISABLE_OPERATION, S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, CW.SHUTDOWN, S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, CW.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, CW.QUICK_STOP, S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, CW.SHUTDOWN, S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, CW.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, CW.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, CW.QUICK_STOP, S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, CW.QUICK_STOP, S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, CW.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, CW.ENABLE_OPERATION, S.OPERATION_ENABLED, 16),
]


@pytest.mark.parametrize(("state", "command", "after", "number"), DRIVE_CASES)
def test_drive_transitions(state: S, command: CW, after: S, number: int) -> None:
    assert c.drive_transition(state, int(command)) == (after, number)


def test_fault_reset_transition_15_needs_edge() -> None:
    assert c.drive_transition(S.FAULT, 0x0080, previous_controlword=0x0000) == (S.SWITCH_ON_DISABLED, 15)
    assert c.drive_transition(S.FAULT, 0x0080, previous_controlword=0x0080) == (S.FAULT, None)
    assert c.drive_transition(S.FAULT, 0x000F) == (S.FAULT, None)


def test_commands_without_transition_keep_state() -> None:
    assert c.drive_transition(S.SWITCH_ON_DISABLED, int(CW.ENABLE_OPERATION)) == (S.SWITCH_ON_DISABLED, None)
    assert c.drive_transition(S.OPERATION_ENABLED, int(CW.ENABLE_OPERATION)) == (S.OPERATION_ENABLED, None)
    assert c.drive_transition(S.NOT_READY_TO_SWITCH_ON, int(CW.SHUTDOWN)) == (S.NOT_READY_TO_SWITCH_ON, None)


@pytest.mark.parametrize(
    ("state", "prev", "cw"),
    [
        (S.NOT_READY_TO_SWITCH_ON, 0, 0x0000),
        (S.SWITCH_ON_DISABLED, 0, 0x0006),
        (S.READY_TO_SWITCH_ON, 0x06, 0x0007),
        (S.SWITCHED_ON, 0x07, 0x000F),
        (S.OPERATION_ENABLED, 0x0F, 0x000F),
        (S.QUICK_STOP_ACTIVE, 0x02, 0x0000),
        (S.FAULT_REACTION_ACTIVE, 0x0F, 0x0000),
        (S.FAULT, 0x0000, 0x0080),
        (S.FAULT, 0x0080, 0x0000),  # re-arm the edge
    ],
)
def test_host_next_controlword_table(state: S, prev: int, cw: int) -> None:
    assert c.next_controlword(state, prev) == cw


@pytest.mark.parametrize(
    "start", [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.QUICK_STOP_ACTIVE, S.FAULT]
)
def test_host_and_drive_tables_reach_operation_enabled(start: S) -> None:
    state, prev = start, 0x0080 if start is S.FAULT else 0
    for _ in range(8):
        cw = c.next_controlword(state, prev)
        state, _n = c.drive_transition(state, cw, prev)
        prev = cw
        if state is S.OPERATION_ENABLED:
            break
    assert state is S.OPERATION_ENABLED


def test_modes_and_supported_mask() -> None:
    assert int(c.ModeOfOperation.CYCLIC_SYNC_TORQUE) == 10
    assert int(c.ModeOfOperation.CYCLIC_SYNC_POSITION) == 8
    assert int(c.ModeOfOperation.CYCLIC_SYNC_VELOCITY) == 9
    m = c.ModeOfOperation
    assert c.supported_modes_mask((m.CYCLIC_SYNC_TORQUE,)) == 0x200  # CiA 402 0x6502 bit 9 = cst
    assert c.supported_modes_mask((m.CYCLIC_SYNC_POSITION, m.CYCLIC_SYNC_VELOCITY, m.CYCLIC_SYNC_TORQUE)) == 0x380
    assert c.supported_modes_mask((m.PROFILE_POSITION,)) == 0x001


# ---- PDOs ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cw", "torque", "data"),
    [
        (0x000F, 0, b"\x0f\x00\x00\x00"),
        (0x000F, 1000, b"\x0f\x00\xe8\x03"),  # 100 % rated torque = 1000 ‰ = 0x03E8
        (0x000F, -1000, b"\x0f\x00\x18\xfc"),
        (0x0006, -1, b"\x06\x00\xff\xff"),
        (0x0080, 32767, b"\x80\x00\xff\x7f"),
        (0x0000, -32767, b"\x00\x00\x01\x80"),
    ],
)
def test_rpdo1_golden(cw: int, torque: int, data: bytes) -> None:
    assert c.encode_rpdo1(cw, torque) == data
    buf = bytearray(4)
    c.pack_rpdo1_into(buf, cw, torque)
    assert bytes(buf) == data
    assert c.decode_rpdo1(data) == (cw, torque)
    assert c.decode_frame(0x201, data) == (c.FrameKind.RPDO1, 1, (cw, torque))


@pytest.mark.parametrize("torque", [32768, -32769, 1.5, float("nan"), float("inf"), None, True])
def test_rpdo1_rejects_out_of_range_torque(torque: object) -> None:
    with pytest.raises(ValueRangeError):
        c.pack_rpdo1_into(bytearray(4), 0x0F, torque)  # type: ignore[arg-type]


def test_rpdo1_enforces_configured_max() -> None:
    # the torque limit is symmetric: -32768 is a valid i16 but beyond ±32767, so encode refuses it;
    # a drive (or emulator) still decodes it
    assert c.decode_rpdo1(b"\x00\x00\x00\x80") == (0, -32768)
    with pytest.raises(ValueRangeError):
        c.encode_rpdo1(0, -32768)
    buf = bytearray(4)
    c.pack_rpdo1_into(buf, 0x0F, 3000, max_permille=3000)
    with pytest.raises(ValueRangeError):
        c.pack_rpdo1_into(buf, 0x0F, 3001, max_permille=3000)
    with pytest.raises(ValueRangeError):
        c.pack_rpdo1_into(buf, 0x0F, -3001, max_permille=3000)
    with pytest.raises(ValueRangeError):
        c.pack_rpdo1_into(buf, 0x10000, 0)
    with pytest.raises(ValueRangeError):
        c.pack_rpdo1_into(bytearray(3), 0x0F, 0)  # buffer too short


@pytest.mark.parametrize(
    ("sw", "pos", "data"),
    [
        (0x0237, 0, b"\x37\x02\x00\x00\x00\x00"),
        (0x0237, 131072, b"\x37\x02\x00\x00\x02\x00"),  # one revolution of a 17-bit encoder
        (0x0637, -1, b"\x37\x06\xff\xff\xff\xff"),
        (0x0218, 2147483647, b"\x18\x02\xff\xff\xff\x7f"),
        (0x0250, -2147483648, b"\x50\x02\x00\x00\x00\x80"),
    ],
)
def test_tpdo1_golden(sw: int, pos: int, data: bytes) -> None:
    assert c.encode_tpdo1(sw, pos) == data
    buf = bytearray(6)
    c.pack_tpdo1_into(buf, sw, pos)
    assert bytes(buf) == data
    assert c.decode_tpdo1(data) == (sw, pos)
    assert c.decode_frame(0x181, data) == (c.FrameKind.TPDO1, 1, (sw, pos))


@pytest.mark.parametrize("n", [0, 4, 5, 7, 8])
def test_tpdo1_wrong_dlc(n: int) -> None:
    with pytest.raises(FrameLengthError):
        c.decode_tpdo1(bytes(n))


@pytest.mark.parametrize("n", [0, 2, 3, 5, 8])
def test_rpdo1_wrong_dlc(n: int) -> None:
    with pytest.raises(FrameLengthError):
        c.decode_rpdo1(bytes(n))


def test_tpdo1_rejects_out_of_range() -> None:
    for pos in (2**31, -(2**31) - 1, 1.0):
        with pytest.raises(ValueRangeError):
            c.pack_tpdo1_into(bytearray(6), 0x0237, pos)  # type: ignore[arg-type]
    with pytest.raises(ValueRangeError):
        c.pack_tpdo1_into(bytearray(6), -1, 0)


def test_pack_at_offset() -> None:
    buf = bytearray(10)
    c.pack_tpdo1_into(buf, 0x0237, 5, offset=4)
    assert bytes(buf[4:]) == b"\x37\x02\x05\x00\x00\x00"
    assert bytes(buf[:4]) == b"\0\0\0\0"


def test_pdo_mapping_values() -> None:
    # CiA 301 PDO mapping entry = index << 16 | subindex << 8 | bit length
    assert [o.mapping_value for o in c.RPDO1_MAPPING] == [0x60400010, 0x60710010]
    assert [o.mapping_value for o in c.TPDO1_MAPPING] == [0x60410010, 0x60640020]
    assert sum(o.bit_length for o in c.RPDO1_MAPPING) == 8 * c.RPDO1_DLC
    assert sum(o.bit_length for o in c.TPDO1_MAPPING) == 8 * c.TPDO1_DLC


def test_unmapped_pdos_are_unknown() -> None:
    with pytest.raises(UnknownFrameError):
        c.decode_frame(0x281, b"\0" * 6)


# ---- SDO (expedited) -------------------------------------------------------------------------


def test_sdo_golden() -> None:
    # write 0x6060:00 = 10 (CST, INTEGER8): 0x600+n [2F 60 60 00 0A 00 00 00]
    req = c.encode_sdo_download_request(0x6060, 0, c.encode_value(c.DataType.INTEGER8, 10))
    assert req == bytes.fromhex("2f6060000a000000")
    assert c.decode_sdo_request(req) == c.SdoMessage(c.SdoKind.DOWNLOAD_REQUEST, 0x6060, 0, b"\x0a")
    # write 0x1017:00 = 100 ms (UNSIGNED16): [2B 17 10 00 64 00 00 00]
    assert c.encode_sdo_download_request(0x1017, 0, c.encode_value(c.DataType.UNSIGNED16, 100)) == bytes.fromhex(
        "2b17100064000000"
    )
    # write 0x1006:00 = 1000 µs (UNSIGNED32): [23 06 10 00 E8 03 00 00]
    assert c.encode_sdo_download_request(0x1006, 0, c.encode_value(c.DataType.UNSIGNED32, 1000)) == bytes.fromhex(
        "23061000e8030000"
    )
    # read 0x6041:00: [40 41 60 00 00 00 00 00]; response [4B 41 60 00 37 02 00 00]
    assert c.encode_sdo_upload_request(0x6041, 0) == bytes.fromhex("4041600000000000")
    rsp = c.encode_sdo_upload_response(0x6041, 0, b"\x37\x02")
    assert rsp == bytes.fromhex("4b41600037020000")
    got = c.decode_sdo_response(rsp)
    assert got.kind is c.SdoKind.UPLOAD_RESPONSE
    assert c.decode_value(c.DataType.UNSIGNED16, got.data) == 0x0237
    # download response [60 60 60 00 00 00 00 00]
    assert c.encode_sdo_download_response(0x6060, 0) == bytes.fromhex("6060600000000000")
    assert c.decode_sdo_response(bytes.fromhex("6060600000000000")).kind is c.SdoKind.DOWNLOAD_RESPONSE
    # abort "object does not exist" 0x06020000: [80 00 20 00 00 00 02 06]
    ab = c.encode_sdo_abort(0x2000, 0, c.SDO_ABORT_NO_OBJECT)
    assert ab == bytes.fromhex("8000200000000206")
    assert c.decode_sdo_response(ab).abort_code == 0x06020000
    assert c.decode_frame(0x585, ab)[0] is c.FrameKind.SDO_TX


def test_sdo_segmented_not_supported() -> None:
    with pytest.raises(ProtocolError):
        c.decode_sdo_response(bytes.fromhex("4118100004000000"))  # upload response, segmented
    with pytest.raises(ValueRangeError):
        c.encode_sdo_download_request(0x1000, 0, b"12345")


def test_value_codec() -> None:
    assert c.encode_value(c.DataType.INTEGER16, -2) == b"\xfe\xff"
    assert c.decode_value(c.DataType.INTEGER32, b"\xff\xff\xff\xff") == -1
    with pytest.raises(ValueRangeError):
        c.encode_value(c.DataType.UNSIGNED8, 256)
    with pytest.raises(ValueRangeError):
        c.encode_value(c.DataType.REAL32, float("nan"))
    with pytest.raises(FrameLengthError):
        c.decode_value(c.DataType.UNSIGNED16, b"\x01")


# ---- fuzzing: only ProtocolError subclasses (or a valid result) come out --------------------


@settings(max_examples=2000, deadline=None)
@given(cob=st.integers(min_value=-10, max_value=0x900), data=st.binary(min_size=0, max_size=12))
def test_fuzz_decode_frame(cob: int, data: bytes) -> None:
    try:
        kind, node, _payload = c.decode_frame(cob, data)
    except ProtocolError:
        return
    assert isinstance(kind, c.FrameKind)
    assert 0 <= node <= 127


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=0, max_size=12))
def test_fuzz_every_decoder(data: bytes) -> None:
    for fn in (
        c.decode_nmt,
        c.decode_sync,
        c.decode_heartbeat,
        c.decode_emcy,
        c.decode_rpdo1,
        c.decode_tpdo1,
        c.decode_sdo_request,
        c.decode_sdo_response,
    ):
        with contextlib.suppress(ProtocolError):
            fn(data)


@settings(max_examples=500, deadline=None)
@given(sw=st.integers(min_value=0, max_value=0xFFFF))
def test_fuzz_statusword(sw: int) -> None:
    try:
        state = c.state_from_statusword(sw)
    except ValueRangeError:
        return
    assert c.state_from_statusword(c.statusword_for_state(state, extra_bits=sw & 0xFF80)) is state


@settings(max_examples=300, deadline=None)
@given(cw=st.integers(min_value=0, max_value=0xFFFF), torque=st.integers(min_value=-32767, max_value=32767))
def test_rpdo1_round_trip(cw: int, torque: int) -> None:
    assert c.decode_rpdo1(c.encode_rpdo1(cw, torque)) == (cw, torque)


# ---- fuzzing: what decodes re-encodes to the same bytes ---------------------------------------
# The codec keeps every bit the standard gives a meaning; the bits it drops are exactly those CiA 301
# calls reserved or don't-care, written out here from the standard (not from the codec): the heartbeat's
# bit 7 (the node-guarding toggle), an expedited SDO's bit 4 (reserved in an initiate download) and the
# bytes past its n data bytes, and the whole of an upload request's / download response's bytes 4..7
# (reserved) with their command byte's low 5 bits. Everything else must come back byte for byte.

#: the kinds that have both a decoder and an encoder (TIME is decoded only: its 6 bytes are passed up raw)
_ROUND_TRIP_KINDS = (c.FrameKind.NMT, c.FrameKind.SYNC, c.FrameKind.HEARTBEAT, c.FrameKind.EMCY, c.FrameKind.RPDO1,
                     c.FrameKind.TPDO1, c.FrameKind.SDO_RX, c.FrameKind.SDO_TX)
_LENGTHS = {c.FrameKind.NMT: (2,), c.FrameKind.SYNC: (0, 1), c.FrameKind.HEARTBEAT: (1,), c.FrameKind.EMCY: (8,),
            c.FrameKind.RPDO1: (4,), c.FrameKind.TPDO1: (6,), c.FrameKind.SDO_RX: (8,), c.FrameKind.SDO_TX: (8,)}
#: command bytes worth trying often: every expedited size and the reserved bit, both directions, abort
_SDO_CMDS = [0x20 | x for x in range(32)] + [0x40 | x for x in range(32)] + [0x60 | x for x in range(32)] + [0x80]


@st.composite
def _frames(draw: st.DrawFn) -> tuple[int, bytes]:
    kind = draw(st.sampled_from(_ROUND_TRIP_KINDS))
    n = draw(st.sampled_from(_LENGTHS[kind]))
    data = bytearray(draw(st.binary(min_size=n, max_size=n)))
    if kind in (c.FrameKind.SDO_RX, c.FrameKind.SDO_TX) and draw(st.booleans()):
        data[0] = draw(st.sampled_from(_SDO_CMDS))
    if kind is c.FrameKind.NMT and draw(st.booleans()):
        data[0] = draw(st.sampled_from([int(x) for x in c.NmtCommand]))
        data[1] = draw(st.integers(min_value=0, max_value=127))
    if kind is c.FrameKind.HEARTBEAT and draw(st.booleans()):
        data[0] = draw(st.sampled_from([int(x) for x in c.NmtState])) | draw(st.sampled_from([0, 0x80]))
    if kind in (c.FrameKind.NMT, c.FrameKind.SYNC):
        cob = c.cob_id(kind)
    else:
        cob = c.cob_id(kind, draw(st.integers(min_value=1, max_value=127)))
    return cob, bytes(data)


def _kept(kind: c.FrameKind, data: bytes) -> bytes:
    """``data`` with the reserved / don't-care bits of CiA 301 cleared (see above)."""
    if kind is c.FrameKind.HEARTBEAT:
        return bytes((data[0] & 0x7F,))
    if kind not in (c.FrameKind.SDO_RX, c.FrameKind.SDO_TX):
        return data
    cmd = data[0]
    if cmd == 0x80:  # abort: index, subindex, abort code, all kept
        return data
    carries_data = (cmd >> 5) == (1 if kind is c.FrameKind.SDO_RX else 2)  # download request / upload response
    if not carries_data:  # upload request / download response: the specifier alone, then address
        return bytes((cmd & 0xE0,)) + data[1:4] + bytes(4)
    n = (cmd >> 2) & 0x03  # bytes of the 4 that carry no data
    return bytes(((cmd & 0xE0) | (cmd & 0x0C) | 0x03,)) + data[1:4] + data[4:8 - n] + bytes(n)


def _encode(kind: c.FrameKind, node: int, payload: c.Cia402Payload) -> tuple[int, bytes]:
    """The frame that carries ``payload``, built with the codec's encoders only."""
    if kind is c.FrameKind.NMT:
        command, target = payload  # type: ignore[misc]
        return c.cob_id(kind), c.encode_nmt(command, target)
    if kind is c.FrameKind.SYNC:
        return c.cob_id(kind), c.encode_sync(payload)  # type: ignore[arg-type]
    cob = c.cob_id(kind, node)
    if kind is c.FrameKind.HEARTBEAT:
        return cob, c.encode_heartbeat(payload)  # type: ignore[arg-type]
    if kind is c.FrameKind.EMCY:
        assert isinstance(payload, c.Emcy)
        return cob, c.encode_emcy(payload.error_code, payload.error_register, payload.manufacturer)
    if kind is c.FrameKind.RPDO1:
        return cob, c.encode_rpdo1(*payload)  # type: ignore[misc]
    if kind is c.FrameKind.TPDO1:
        return cob, c.encode_tpdo1(*payload)  # type: ignore[misc]
    assert isinstance(payload, c.SdoMessage)
    m = payload
    encoders = {
        c.SdoKind.DOWNLOAD_REQUEST: lambda: c.encode_sdo_download_request(m.index, m.subindex, m.data),
        c.SdoKind.UPLOAD_REQUEST: lambda: c.encode_sdo_upload_request(m.index, m.subindex),
        c.SdoKind.DOWNLOAD_RESPONSE: lambda: c.encode_sdo_download_response(m.index, m.subindex),
        c.SdoKind.UPLOAD_RESPONSE: lambda: c.encode_sdo_upload_response(m.index, m.subindex, m.data),
        c.SdoKind.ABORT: lambda: c.encode_sdo_abort(m.index, m.subindex, m.abort_code),
    }
    both = {c.SdoKind.ABORT}  # the other kinds go one way only
    one_way = ({c.SdoKind.DOWNLOAD_REQUEST, c.SdoKind.UPLOAD_REQUEST} if kind is c.FrameKind.SDO_RX
               else {c.SdoKind.DOWNLOAD_RESPONSE, c.SdoKind.UPLOAD_RESPONSE})
    assert m.kind in both | one_way, (kind, m)
    return cob, encoders[m.kind]()


@settings(max_examples=3000, deadline=None)
@given(frame=_frames())
def test_fuzz_decode_then_encode_gives_the_same_bytes(frame: tuple[int, bytes]) -> None:
    cob, data = frame
    try:
        kind, node, payload = c.decode_frame(cob, data)
    except ProtocolError:
        return
    if kind is c.FrameKind.RPDO1 and payload[1] == -32768:  # type: ignore[index]
        # the one frame that decodes but has no encoding: encode_rpdo1 limits the torque to ±32767 ‰
        # (symmetric, 0x6072 at most I16_MAX), the decoder takes the whole i16
        with pytest.raises(ValueRangeError):
            _encode(kind, node, payload)
        return
    assert _encode(kind, node, payload) == (cob, _kept(kind, data))
    # and the kept form is a fixed point: it decodes to the same payload
    assert c.decode_frame(cob, _kept(kind, data)) == (kind, node, payload)


def test_round_trip_drops_only_the_reserved_bits() -> None:
    """The cases the fuzzing relies on, spelled out: toggle bit, SDO reserved bit and padding."""
    assert _encode(*c.decode_frame(0x703, b"\x85")) == (0x703, b"\x05")
    raw = bytes.fromhex("3f40600001020304")  # download 1 byte (n = 3) + reserved bit 4 set + 3 padding bytes
    assert c.decode_frame(0x603, raw)[2] == c.SdoMessage(c.SdoKind.DOWNLOAD_REQUEST, 0x6040, 0, b"\x01")
    assert _encode(*c.decode_frame(0x603, raw)) == (0x603, bytes.fromhex("2f40600001000000"))
    exact = bytes.fromhex("2b40600034120000")  # a canonical frame comes back byte for byte
    assert _encode(*c.decode_frame(0x603, exact)) == (0x603, exact)


def test_statusword_lookup_equals_standard_masks_for_every_word() -> None:
    # CiA 402 statusword state coding, written out independently of the codec's table
    table = [
        (0x4F, 0x00, S.NOT_READY_TO_SWITCH_ON),
        (0x4F, 0x40, S.SWITCH_ON_DISABLED),
        (0x6F, 0x21, S.READY_TO_SWITCH_ON),
        (0x6F, 0x23, S.SWITCHED_ON),
        (0x6F, 0x27, S.OPERATION_ENABLED),
        (0x6F, 0x07, S.QUICK_STOP_ACTIVE),
        (0x4F, 0x0F, S.FAULT_REACTION_ACTIVE),
        (0x4F, 0x08, S.FAULT),
    ]
    for sw in range(0x10000):
        want = [state for mask, value, state in table if sw & mask == value]
        assert len(want) <= 1
        if want:
            assert c.state_from_statusword(sw) is want[0]
        else:
            with pytest.raises(ValueRangeError):
                c.state_from_statusword(sw)


# ---- the named tables the drive and the emulator share (golden values from the standards) ------


def test_object_index_table_golden() -> None:
    # CiA 301 communication profile (0x1000..0x1FFF) and CiA 402 device profile objects
    assert {o.name: o.value for o in c.Obj} == {
        "DEVICE_TYPE": 0x1000, "ERROR_REGISTER": 0x1001, "COB_ID_SYNC": 0x1005, "COMM_CYCLE_PERIOD": 0x1006,
        "COB_ID_EMCY": 0x1014, "CONSUMER_HEARTBEAT_TIME": 0x1016, "PRODUCER_HEARTBEAT_TIME": 0x1017,
        "IDENTITY": 0x1018, "RPDO1_COMM": 0x1400, "RPDO1_MAPPING": 0x1600, "TPDO1_COMM": 0x1800,
        "TPDO1_MAPPING": 0x1A00, "CONTROLWORD": 0x6040, "STATUSWORD": 0x6041, "QUICK_STOP_OPTION_CODE": 0x605A,
        "MODES_OF_OPERATION": 0x6060, "MODES_OF_OPERATION_DISPLAY": 0x6061, "POSITION_ACTUAL": 0x6064,
        "VELOCITY_ACTUAL": 0x606C, "TARGET_TORQUE": 0x6071, "MAX_TORQUE": 0x6072, "MOTOR_RATED_TORQUE": 0x6076,
        "TORQUE_ACTUAL": 0x6077, "SOFTWARE_POSITION_LIMIT": 0x607D, "POLARITY": 0x607E,
        "POSITION_ENCODER_RESOLUTION": 0x608F,
        "GEAR_RATIO": 0x6091, "FEED_CONSTANT": 0x6092, "SUPPORTED_DRIVE_MODES": 0x6502,
    }
    # every OD_ entry is addressed through the table, and holds a plain int (as before the table)
    for entry in c.OBJECTS:
        assert type(entry.index) is int and entry.index in set(c.Obj), entry
    assert (c.OD_STATUSWORD.index, c.OD_STATUSWORD.subindex) == (0x6041, 0)
    assert (c.OD_RPDO1_COB_ID.index, c.OD_RPDO1_COB_ID.subindex) == (0x1400, 1)
    assert (c.OD_TPDO1_TRANSMISSION_TYPE.index, c.OD_TPDO1_TRANSMISSION_TYPE.subindex) == (0x1800, 2)
    assert (c.OD_TPDO1_MAPPING_COUNT.index, c.OD_TPDO1_MAPPING_COUNT.subindex) == (0x1A00, 0)
    assert (c.COMM_PROFILE_FIRST, c.COMM_PROFILE_LAST) == (0x1000, 0x1FFF)


def test_pdo_parameter_table_golden() -> None:
    # CiA 301 PDO communication parameter (0x1400 / 0x1800): sub 1 COB-ID (bit 31 = not valid, bits 0..10
    # the CAN-ID), sub 2 transmission type, sub 5 event timer; mapping parameter sub 0 = number of entries
    subs = (c.PDO_COMM_COB_ID, c.PDO_COMM_TRANSMISSION_TYPE, c.PDO_COMM_EVENT_TIMER, c.PDO_MAPPING_COUNT)
    assert subs == (1, 2, 5, 0)
    assert (c.PDO_COB_ID_NOT_VALID, c.PDO_COB_ID_MASK, c.PDO_MAX_BITS) == (0x80000000, 0x7FF, 64)
    # an invalidated RPDO1 COB-ID of node 1 as written over SDO: [23 00 14 01 01 02 00 80]
    req = c.encode_sdo_download_request(c.Obj.RPDO1_COMM, c.PDO_COMM_COB_ID,
                                        c.encode_value(c.DataType.UNSIGNED32, c.PDO_COB_ID_NOT_VALID | 0x201))
    assert req == bytes.fromhex("2300140101020080")
    assert c.mapping_fields(0x60410010) == (0x6041, 0, 16)
    assert c.mapping_fields(0x60640020) == (0x6064, 0, 32)
    for entry in c.OBJECTS:
        assert c.mapping_fields(entry.mapping_value) == (entry.index, entry.subindex, entry.bit_length)


def test_consumer_heartbeat_and_device_type_golden() -> None:
    # 0x1016:01 = node 0x7F, 200 ms -> 0x007F00C8; SDO write [23 16 10 01 C8 00 7F 00]
    value = c.consumer_heartbeat_value(0x7F, 200)
    assert value == 0x007F00C8
    assert c.encode_sdo_download_request(0x1016, 1, c.encode_value(c.DataType.UNSIGNED32, value)) == bytes.fromhex(
        "23161001c8007f00")
    assert c.consumer_heartbeat_fields(value) == (0x7F, 200)
    assert c.consumer_heartbeat_fields(0x00FF0001) == (0x7F, 1)  # the node id is 7 bits
    # 0x1000 device type: additional information in bits 16..31, the device profile (402) in bits 0..15
    assert c.DEVICE_PROFILE_402 == 402
    assert c.device_profile(0x00020192) == 402 and c.device_profile(0x00000191) == 401


def test_controlword_and_statusword_bits_golden() -> None:
    # CiA 402 controlword bits 0..3, 7, 8
    assert (c.CW_SWITCH_ON_BIT, c.CW_ENABLE_VOLTAGE_BIT, c.CW_QUICK_STOP_BIT, c.CW_ENABLE_OPERATION_BIT,
            c.CW_FAULT_RESET_BIT, c.CW_HALT_BIT) == (0x0001, 0x0002, 0x0004, 0x0008, 0x0080, 0x0100)
    assert (c.SW_READY_TO_SWITCH_ON, c.SW_SWITCHED_ON, c.SW_OPERATION_ENABLED, c.SW_FAULT, c.SW_VOLTAGE_ENABLED,
            c.SW_QUICK_STOP, c.SW_SWITCH_ON_DISABLED, c.SW_WARNING, c.SW_REMOTE, c.SW_TARGET_REACHED,
            c.SW_INTERNAL_LIMIT_ACTIVE) == (0x0001, 0x0002, 0x0004, 0x0008, 0x0010, 0x0020, 0x0040, 0x0080, 0x0200,
                                            0x0400, 0x0800)
    # statusword state coding: masks xxxx xxxx x0xx 0000 -> 0x4F and x0x0 0000 -> 0x6F; operation enabled
    # = xxxx xxxx x01x 0111 -> 0x27
    assert (c.SW_STATE_MASK, c.SW_STATE_MASK_QS, c.SW_STATE_OPERATION_ENABLED) == (0x004F, 0x006F, 0x0027)
    # the drive's running test on a TPDO1 [37 02 ...] (operation enabled, remote, voltage enabled)
    sw, _ = c.decode_tpdo1(bytes.fromhex("370200000000"))
    assert sw & c.SW_STATE_MASK_QS == c.SW_STATE_OPERATION_ENABLED
    assert c.TRANSITION_FAULT_RESET == 15 and c.QUICK_STOP_OPTIONS_DISABLE == (0, 1, 2, 3)


def test_emcy_code_and_error_register_tables_golden() -> None:
    # CiA 301 table 21 codes; error register 0x1001 bits
    assert (c.EMCY_ERROR_RESET, c.EMCY_GENERIC, c.EMCY_DEVICE_HARDWARE, c.EMCY_HEARTBEAT_ERROR,
            c.EMCY_PDO_LENGTH_ERROR, c.EMCY_PDO_LENGTH_EXCEEDED) == (0x0000, 0x1000, 0x5000, 0x8130, 0x8210, 0x8220)
    assert (c.ERR_REG_GENERIC, c.ERR_REG_CURRENT, c.ERR_REG_VOLTAGE, c.ERR_REG_TEMPERATURE, c.ERR_REG_COMMUNICATION,
            c.ERR_REG_DEVICE_PROFILE, c.ERR_REG_MANUFACTURER) == (0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x80)
    # the emulator's heartbeat-consumer fault on the wire: [30 81 11 00 00 00 00 00]
    assert c.encode_emcy(c.EMCY_HEARTBEAT_ERROR, c.ERR_REG_GENERIC | c.ERR_REG_COMMUNICATION) == bytes.fromhex(
        "3081110000000000")
    assert c.encode_emcy(c.EMCY_DEVICE_HARDWARE, c.ERR_REG_GENERIC) == bytes.fromhex("0050010000000000")


def test_emcy_text_table() -> None:
    exact = {0x0000: "error reset or no error", 0x1000: "generic error", 0x2310: "continuous over-current",
             0x3210: "DC link over-voltage", 0x3220: "DC link under-voltage", 0x4310: "drive over-temperature",
             0x5530: "EEPROM error", 0x6100: "internal software error", 0x7300: "sensor error",
             0x7305: "incremental sensor 1 fault", 0x8110: "CAN overrun", 0x8120: "CAN error passive",
             0x8130: "life guard or heartbeat error", 0x8140: "recovered from bus off", 0x8611: "following error",
             0x8612: "reference limit", 0xFF00: "device specific"}
    assert exact == c.EMCY_TEXT
    assert [c.emcy_text(code) for code in (0x2001, 0x3333, 0x4001, 0x5000, 0x6001, 0x7001, 0x8210, 0x9001, 0xF001,
                                           0xFF42, 0x0001, 0xA000)] == [
        "current", "voltage", "temperature", "device hardware", "device software", "additional modules",
        "monitoring", "external error", "additional functions", "device specific", "unknown error class",
        "unknown error class"]


def test_sdo_request_fields() -> None:
    # ccs 7 does not exist (CiA 301): [E0 41 60 00 ...] is answered with abort 0x05040001 at 0x6041:00
    frame = bytes.fromhex("e041600000000000")
    assert c.sdo_client_command(frame) == c.SDO_CCS_RESERVED == 7
    assert c.sdo_address(frame) == (0x6041, 0)
    assert c.sdo_client_command(bytes.fromhex("4041600000000000")) == 2  # upload request
    assert c.sdo_address(c.encode_sdo_download_request(0x1800, 2, b"\x01")) == (0x1800, 2)
    with pytest.raises(FrameLengthError):
        c.sdo_address(frame[:7])


# ---- every bound on its value, every error text (what the mutation run asked for; docs/testing.md) ----


_ERRORS: list[tuple[str, object, type[Exception], str]] = [
    ("node id 0", lambda: c.check_node_id(0), ValueRangeError, "CANopen node id 0 outside 1..127"),
    ("node id True", lambda: c.check_node_id(True), ValueRangeError, "CANopen node id True outside 1..127"),
    ("broadcast with node", lambda: c.cob_id(c.FrameKind.SYNC, 3), ValueRangeError,
     "SYNC is a broadcast object; it has no node id"),
    ("node object without node", lambda: c.cob_id(c.FrameKind.TPDO1), ValueRangeError, "TPDO1 needs a node id"),
    ("12-bit COB-ID", lambda: c.classify(0x800), UnknownFrameError, "COB-ID 2048 is not an 11-bit identifier"),
    ("COB-ID not an int", lambda: c.classify("0x80"),  # type: ignore[arg-type]
     UnknownFrameError, "COB-ID '0x80' is not an 11-bit identifier"),
    ("top COB-ID", lambda: c.classify(0x7FF), UnknownFrameError,
     "COB-ID 0x7FF is not in the CiA 301 predefined connection set"),
    ("unmapped PDO", lambda: c.decode_frame(0x281, bytes(6)), UnknownFrameError,
     "COB-ID 0x281 (TPDO2) has no mapping in this codec"),
    ("NMT length", lambda: c.decode_nmt(b"\x01"), FrameLengthError, "NMT: got 1 data bytes, expected 2"),
    ("NMT command", lambda: c.decode_nmt(b"\x03\x00"), ValueRangeError, "NMT command specifier 0x03 unknown"),
    ("NMT node", lambda: c.decode_nmt(b"\x01\x80"), ValueRangeError, "NMT node id 128 outside 0..127"),
    ("SYNC counter out", lambda: c.encode_sync(241), ValueRangeError, "SYNC counter 241 outside 1..240"),
    ("SYNC length", lambda: c.decode_sync(b"\x01\x02"), FrameLengthError, "SYNC: got 2 data bytes, expected 1"),
    ("SYNC counter in", lambda: c.decode_sync(b"\xf1"), ValueRangeError, "SYNC counter 241 outside 1..240"),
    ("heartbeat length", lambda: c.decode_heartbeat(b""), FrameLengthError,
     "heartbeat: got 0 data bytes, expected 1"),
    ("heartbeat state", lambda: c.decode_heartbeat(b"\x01"), ValueRangeError, "heartbeat state 0x01 unknown"),
    ("EMCY code", lambda: c.encode_emcy(0x10000, 0), ValueRangeError, "EMCY error code 65536 outside 0..0xFFFF"),
    ("EMCY register", lambda: c.encode_emcy(0, 0x100), ValueRangeError,
     "EMCY error register 256 outside 0..0xFF"),
    ("EMCY manufacturer", lambda: c.encode_emcy(0, 0, b"123456"), ValueRangeError,
     "EMCY manufacturer field has 6 bytes, at most 5"),
    ("EMCY length", lambda: c.decode_emcy(bytes(7)), FrameLengthError, "EMCY: got 7 data bytes, expected 8"),
    ("RPDO1 torque", lambda: c.encode_rpdo1(0, 3001, 3000), ValueRangeError,
     "target torque 3001 ‰ beyond ±3000 ‰ or not an int"),
    ("RPDO1 controlword", lambda: c.encode_rpdo1(0x10000, 0), ValueRangeError, "controlword 65536 is not a u16"),
    ("RPDO1 length", lambda: c.decode_rpdo1(bytes(3)), FrameLengthError, "RPDO1: got 3 data bytes, expected 4"),
    ("TPDO1 position", lambda: c.encode_tpdo1(0, 2**31), ValueRangeError, "position 2147483648 counts is not an i32"),
    ("TPDO1 float position", lambda: c.encode_tpdo1(0, 1.0),  # type: ignore[arg-type]
     ValueRangeError, "position 1.0 counts is not an i32"),
    ("TPDO1 statusword", lambda: c.encode_tpdo1(0x10000, 0), ValueRangeError, "statusword 65536 is not a u16"),
    ("TPDO1 length", lambda: c.decode_tpdo1(bytes(5)), FrameLengthError, "TPDO1: got 5 data bytes, expected 6"),
    ("SDO index", lambda: c.encode_sdo_upload_request(0x10000, 0), ValueRangeError,
     "SDO address 0x10000:0 out of range"),
    ("SDO subindex", lambda: c.encode_sdo_upload_request(0x1000, 256), ValueRangeError,
     "SDO address 0x1000:256 out of range"),
    ("SDO no data", lambda: c.encode_sdo_download_request(0x1000, 0, b""), ValueRangeError,
     "expedited SDO carries 1..4 bytes, got 0"),
    ("SDO abort code", lambda: c.encode_sdo_abort(0x1000, 0, 2**32), ValueRangeError,
     "SDO abort code 4294967296 is not a u32"),
    ("SDO segmented", lambda: c.decode_sdo_response(bytes.fromhex("4118100004000000")), ProtocolError,
     "SDO: only expedited transfers with size indicated are supported"),
    ("SDO address length", lambda: c.sdo_address(bytes(7)), FrameLengthError, "SDO: got 7 data bytes, expected 8"),
    ("SDO request length", lambda: c.decode_sdo_request(bytes(7)), FrameLengthError,
     "SDO request: got 7 data bytes, expected 8"),
    ("SDO response length", lambda: c.decode_sdo_response(bytes(9)), FrameLengthError,
     "SDO response: got 9 data bytes, expected 8"),
    ("SDO request command", lambda: c.decode_sdo_request(bytes.fromhex("a000100000000000")), ProtocolError,
     "SDO request command byte 0xA0 not supported (expedited only)"),
    ("SDO response command", lambda: c.decode_sdo_response(bytes.fromhex("2300100000000000")), ProtocolError,
     "SDO response command byte 0x23 not supported (expedited only)"),
    ("value type", lambda: c.encode_value(c.DataType.VISIBLE_STRING, 1), ValueRangeError,
     "data type <DataType.VISIBLE_STRING: 9> has no fixed-size encoding"),
    ("value type decode", lambda: c.decode_value(c.DataType.VISIBLE_STRING, b"x"), ValueRangeError,
     "data type <DataType.VISIBLE_STRING: 9> has no fixed-size encoding"),
    ("value not finite", lambda: c.encode_value(c.DataType.REAL32, float("inf")), ValueRangeError, "inf is not finite"),
    ("BOOLEAN 2", lambda: c.encode_value(c.DataType.BOOLEAN, 2), ValueRangeError, "BOOLEAN value 2 is not 0 or 1"),
    ("value length", lambda: c.decode_value(c.DataType.UNSIGNED16, b"\x01"), FrameLengthError,
     "UNSIGNED16 value: got 1 data bytes, expected 2"),
    ("TIME length", lambda: c.decode_frame(0x100, bytes(5)), FrameLengthError, "TIME: got 5 data bytes, expected 6"),
    ("statusword not int", lambda: c.state_from_statusword("x"), ValueRangeError,  # type: ignore[arg-type]
     "statusword 'x' is not an integer"),
    ("statusword no state", lambda: c.state_from_statusword(0x0001), ValueRangeError,
     "statusword 0x0001 matches no CiA 402 state"),
    ("extra state bits", lambda: c.statusword_for_state(S.FAULT, extra_bits=0x0001), ValueRangeError,
     "extra statusword bits 0x1 overlap the state bits 0..6"),
    ("mapping entry 9", lambda: c.pdo_mapping_entry(c.OD_TPDO1_MAPPING_COUNT, 9), ValueRangeError,
     "PDO mapping entry 9 of 0x1A00:0 does not exist"),
    ("consumer heartbeat", lambda: c.encode_consumer_heartbeat(128, 0), ValueRangeError,
     "consumer heartbeat node 128 / 0 ms out of range"),
]


@pytest.mark.parametrize(("fn", "exc", "text"), [e[1:] for e in _ERRORS], ids=[e[0] for e in _ERRORS])
def test_error_texts(fn: object, exc: type[Exception], text: str) -> None:
    assert_raises_exactly(exc, text, fn)  # type: ignore[arg-type]


@pytest.mark.parametrize(("fn", "prefix"), [
    (lambda: c.pack_rpdo1_into(bytearray(3), 0x0F, 0), "RPDO1 does not fit: "),
    (lambda: c.pack_tpdo1_into(bytearray(5), 0x0237, 0), "TPDO1 does not fit: "),
    (lambda: c.encode_value(c.DataType.UNSIGNED8, 256), "256 does not fit UNSIGNED8: "),
])
def test_error_texts_wrapping_struct(fn: object, prefix: str) -> None:
    assert_raises_with_prefix(ValueRangeError, prefix, fn)  # type: ignore[arg-type]


def test_the_od_entries_are_built_by_their_helper() -> None:
    for entry in c.OBJECTS:
        assert c._o(c.Obj(entry.index), entry.subindex, entry.data_type, entry.name) == entry
    assert c._o(c.Obj.STATUSWORD, 0, c.U16, "Statusword") == c.ObjectEntry(0x6041, 0, c.DataType.UNSIGNED16,
                                                                           "Statusword")


def test_pdo_mapping_entries() -> None:
    assert c.pdo_mapping_entry(c.OD_TPDO1_MAPPING_COUNT, 1) == c.ObjectEntry(
        0x1A00, 1, c.DataType.UNSIGNED32, "TPDO1 mapped object 1")
    assert c.pdo_mapping_entry(c.OD_RPDO1_MAPPING_COUNT, 8) == c.ObjectEntry(
        0x1600, 8, c.DataType.UNSIGNED32, "RPDO1 mapped object 8")
    own = c.ObjectEntry(0x1A01, 0, c.DataType.UNSIGNED8, "Drive TPDO 2 number of mapped objects")  # a vendor's name
    assert c.pdo_mapping_entry(own, 3).name == "Drive TPDO 2 mapped object 3"
    for count, i in ((c.OD_TPDO1_MAPPING_COUNT, 0), (c.OD_TPDO1_COB_ID, 1)):  # sub-index 0 / not a mapping count
        with pytest.raises(ValueRangeError):
            c.pdo_mapping_entry(count, i)


@pytest.mark.parametrize(("node", "ms", "value"), [(0, 0, 0), (127, 0xFFFF, 0x007FFFFF), (5, 200, 0x000500C8),
                                                   (1, 1, 0x00010001)])
def test_consumer_heartbeat_entry(node: int, ms: int, value: int) -> None:
    assert c.encode_consumer_heartbeat(node, ms) == value
    assert c.decode_consumer_heartbeat(value) == (node, ms)


def test_consumer_heartbeat_bounds() -> None:
    for node, ms in ((128, 5), (-1, 5), (5, 0x10000), (5, -1)):
        with pytest.raises(ValueRangeError):
            c.encode_consumer_heartbeat(node, ms)
    assert c.decode_consumer_heartbeat(0xFFFF_0001) == (0x7F, 1)  # 7-bit node, 16-bit time


def test_state_patterns_one_by_one() -> None:
    assert c._match_state(0x27) is S.OPERATION_ENABLED
    assert c._match_state(0x40) is S.SWITCH_ON_DISABLED
    assert c._match_state(0x01) is None
    assert [c._match_state(i) for i in range(128)] == list(c._STATE_BY_LOW7)


def test_no_mode_is_skipped_not_the_end() -> None:
    m = c.ModeOfOperation
    assert c.supported_modes_mask((m.NO_MODE, m.CYCLIC_SYNC_TORQUE)) == 0x200


def test_statusword_extra_bits_may_fill_bits_7_to_15() -> None:
    assert c.statusword_for_state(S.FAULT, extra_bits=0xFF80) == 0xFF88


def test_defaults_address_all_nodes() -> None:
    assert c.encode_nmt(c.NmtCommand.RESET_NODE) == b"\x81\x00"


def test_bounds_on_their_values() -> None:
    assert c.decode_sync(b"\x01") == 1
    assert c.encode_emcy(0xFFFF, 0xFF) == bytes.fromhex("ffffff0000000000")
    assert c.encode_emcy(0x1000, 0, b"\x01") == bytes.fromhex("0010000100000000")  # padded after, not before
    assert c.encode_tpdo1(0xFFFF, 0) == bytes.fromhex("ffff00000000")
    assert c.encode_rpdo1(0xFFFF, 0) == bytes.fromhex("ffff0000")
    assert c.encode_sdo_upload_request(0, 0) == bytes.fromhex("4000000000000000")
    assert c.encode_sdo_upload_request(0xFFFF, 0xFF) == bytes.fromhex("40ffffff00000000")
    assert c.encode_sdo_abort(0x1000, 0, 0) == bytes.fromhex("8000100000000000")
    assert c.encode_sdo_abort(0x1000, 0, 0xFFFFFFFF) == bytes.fromhex("80001000ffffffff")
    assert c.classify(0x7FF - 0x80) == (c.FrameKind.HEARTBEAT, 127)


def test_sdo_reserved_command_bits_are_ignored() -> None:
    # CiA 301: an upload request is ccs 2 in bits 5..7, bits 0..4 reserved; a download response likewise
    assert c.decode_sdo_request(bytes.fromhex("4141600000000000")) == c.SdoMessage(c.SdoKind.UPLOAD_REQUEST, 0x6041, 0)
    assert c.decode_sdo_response(bytes.fromhex("6140600000000000")).kind is c.SdoKind.DOWNLOAD_RESPONSE


def test_value_codec_golden() -> None:
    assert c.encode_value(c.DataType.REAL32, 1.5) == bytes.fromhex("0000c03f")
    assert c.decode_value(c.DataType.REAL32, bytes.fromhex("0000c03f")) == 1.5
    assert c.encode_value(c.DataType.BOOLEAN, 0) == b"\x00"
    assert c.encode_value(c.DataType.BOOLEAN, 1) == b"\x01"


def test_time_is_passed_up_raw() -> None:
    assert c.decode_frame(0x100, bytes(range(6))) == (c.FrameKind.TIME, 0, bytes(range(6)))


def test_emcy_text_of_every_exact_code() -> None:
    for code, text in c.EMCY_TEXT.items():
        assert c.emcy_text(code) == text
    assert c.emcy_text(0x1000) == "generic error"  # its class (0x1xxx) has no text of its own

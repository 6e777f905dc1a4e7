"""ODrive CAN Simple codec: golden bytes, RTR handling, fuzzing.

Sources for the golden frames:
- ODrive docs "CAN Protocol" (odriverobotics/ODrive docs/can-protocol.rst): can_id = axis_id << 5 | cmd_id,
  "an Axis ID of 0x01 with a command of 0x0C would result in 0x2C"; all multibyte values little endian;
  Set_Input_Torque = IEEE 754 float at byte 0 (docs/_static/can-protocol.csv), so 1.0 N·m = 00 00 80 3F.
- ODrive's CAN example (docs/can-example.py and ODrive's "minimal example", Set_Axis_State data
  struct.pack('<I', 8) for CLOSED_LOOP_CONTROL, heartbeat unpacked as '<IBBB' = error, state, result, traj_done).
- 0.6.x layouts: odriverobotics/ros_odrive odrive_base/include/can_simple_messages.hpp (generated from ODrive's
  DBC): Heartbeat Axis_Error 0|32, Axis_State 32|8, Procedure_Result 40|8, Trajectory_Done_Flag 48|1;
  Get_Error Active_Errors 0|32, Disarm_Reason 32|32; Get_Torques Torque_Target 0|32 f, Torque_Estimate 32|32 f.
- The odrive-can-protocol crate example (docs.rs): heartbeat bytes 01 00 00 80 08 00 01 00 on id 0x021,
  Set_Input_Vel -2.5 = 00 00 20 C0, 0.25 = 00 00 80 3E.
"""

from __future__ import annotations

import math
import struct

import pytest
from error_texts import assert_raises_exactly, assert_raises_with_prefix
from hypothesis import given, settings
from hypothesis import strategies as st

from rmtc_hil.core.protocol import odrive as o
from rmtc_hil.errors import FrameLengthError, ProtocolError, UnknownFrameError, ValueRangeError


def test_arbitration_id_doc_example() -> None:
    assert (0x01 << 5) | 0x0C == 0x2C  # the docs' example (Set_Input_Pos, not in our table)
    assert o.arbitration_id(1, o.CommandId.SET_INPUT_TORQUE) == 0x2E
    assert o.arbitration_id(0, o.CommandId.HEARTBEAT) == 0x001
    assert o.arbitration_id(63, o.CommandId.GET_TORQUES) == 0x7FC
    assert o.split_arbitration_id(0x2E) == (1, o.CommandId.SET_INPUT_TORQUE)
    assert o.split_arbitration_id(0x7FC) == (63, o.CommandId.GET_TORQUES)


@pytest.mark.parametrize("node", [-1, 64, 100])
def test_node_id_range(node: int) -> None:
    with pytest.raises(ValueRangeError):
        o.arbitration_id(node, o.CommandId.HEARTBEAT)


@pytest.mark.parametrize("arb", [0x000, 0x00C, 0x2C, 0x01F, 0x800, -1])
def test_unknown_ids(arb: int) -> None:
    with pytest.raises(UnknownFrameError):
        o.split_arbitration_id(arb)


def test_enums() -> None:
    assert int(o.AxisState.IDLE) == 1
    assert int(o.AxisState.CLOSED_LOOP_CONTROL) == 8
    assert int(o.ControlMode.TORQUE_CONTROL) == 1
    assert int(o.InputMode.PASSTHROUGH) == 1


GOLDEN: list[tuple[int, o.OdriveMessage, int, bytes]] = [
    # node, message, arbitration id, data
    (0, o.SetInputTorque(1.0), 0x00E, bytes.fromhex("0000803f")),
    (1, o.SetInputTorque(-2.5), 0x02E, bytes.fromhex("000020c0")),
    (0, o.SetAxisState(o.AxisState.CLOSED_LOOP_CONTROL), 0x007, bytes.fromhex("08000000")),
    (0, o.SetAxisState(o.AxisState.IDLE), 0x007, bytes.fromhex("01000000")),
    (
        1,
        o.SetControllerMode(o.ControlMode.TORQUE_CONTROL, o.InputMode.PASSTHROUGH),
        0x02B,
        bytes.fromhex("0100000001000000"),
    ),
    (0, o.EncoderEstimates(1.0, -2.5), 0x009, bytes.fromhex("0000803f000020c0")),
    (1, o.EncoderEstimates(0.0, 0.25), 0x029, bytes.fromhex("000000000000803e")),
    (1, o.Heartbeat(0x80000001, o.AxisState.CLOSED_LOOP_CONTROL, 0, True), 0x021, bytes.fromhex("0100008008000100")),
    (0, o.Heartbeat(1, o.AxisState.HOMING, 0, False), 0x001, bytes.fromhex("010000000b000000")),
    (0, o.Heartbeat(0, o.AxisState.IDLE, o.ProcedureResult.SUCCESS, False), 0x001, bytes.fromhex("0000000001000000")),
    (0, o.Estop(), 0x002, b""),
    (0, o.Error(0x00000020, 0x00000020), 0x003, bytes.fromhex("2000000020000000")),  # DRV_FAULT
    (0, o.ClearErrors(), 0x018, b"\x00"),
    (1, o.ClearErrors(identify=True), 0x038, b"\x01"),
    (0, o.Torques(0.5, 0.25), 0x01C, bytes.fromhex("0000003f0000803e")),
]


@pytest.mark.parametrize(("node", "msg", "arb", "data"), GOLDEN)
def test_golden(node: int, msg: o.OdriveMessage, arb: int, data: bytes) -> None:
    assert o.encode(node, msg) == (arb, data)
    assert o.decode(arb, data) == (node, msg)
    assert len(data) == o.MESSAGES[o.split_arbitration_id(arb)[1]].dlc


def test_fast_paths_match_generic() -> None:
    buf = bytearray(4)
    o.pack_set_input_torque_into(buf, 1.0)
    assert bytes(buf) == bytes.fromhex("0000803f")
    assert o.unpack_set_input_torque(buf) == 1.0
    buf8 = bytearray(8)
    o.pack_encoder_estimates_into(buf8, 1.0, -2.5)
    assert bytes(buf8) == bytes.fromhex("0000803f000020c0")
    assert o.unpack_encoder_estimates(buf8) == (1.0, -2.5)
    big = bytearray(12)
    o.pack_set_input_torque_into(big, -2.5, offset=8)
    assert bytes(big[8:]) == bytes.fromhex("000020c0")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 1e39, None, "1"])
def test_torque_rejects_non_finite(bad: object) -> None:
    with pytest.raises(ValueRangeError):
        o.pack_set_input_torque_into(bytearray(4), bad)  # type: ignore[arg-type]


def test_torque_configured_max() -> None:
    buf = bytearray(4)
    o.pack_set_input_torque_into(buf, 1.8, max_abs_torque_nm=1.8)
    with pytest.raises(ValueRangeError):
        o.pack_set_input_torque_into(buf, 1.81, max_abs_torque_nm=1.8)
    with pytest.raises(ValueRangeError):
        o.pack_set_input_torque_into(buf, -1.81, max_abs_torque_nm=1.8)
    with pytest.raises(ValueRangeError):
        o.pack_set_input_torque_into(bytearray(3), 0.0)


def test_encoder_estimates_rejects_non_finite() -> None:
    with pytest.raises(ValueRangeError):
        o.pack_encoder_estimates_into(bytearray(8), float("nan"), 0.0)
    nan = struct.pack("<ff", math.nan, 0.0)
    with pytest.raises(ValueRangeError):
        o.unpack_encoder_estimates(nan)
    with pytest.raises(ValueRangeError):
        o.decode(0x009, nan)


def test_lengths() -> None:
    # receivers accept padding up to 8 bytes (ODrive's DBC declares 8), refuse short frames
    assert o.decode(0x00E, bytes.fromhex("0000803f00000000")) == (0, o.SetInputTorque(1.0))
    assert o.decode(0x007, bytes.fromhex("0800000000000000")) == (0, o.SetAxisState(o.AxisState.CLOSED_LOOP_CONTROL))
    for arb, data in ((0x00E, b"\x00\x00\x80"), (0x009, bytes(7)), (0x001, bytes(7)), (0x018, b""), (0x00E, bytes(9))):
        with pytest.raises(FrameLengthError):
            o.decode(arb, data)
    with pytest.raises(FrameLengthError):
        o.unpack_encoder_estimates(bytes(9))


def test_unknown_enum_values() -> None:
    with pytest.raises(ValueRangeError):
        o.decode(0x007, struct.pack("<I", 99))
    with pytest.raises(ValueRangeError):
        o.decode(0x00B, struct.pack("<II", 1, 42))
    with pytest.raises(ValueRangeError):
        o.decode(0x001, bytes.fromhex("00000000ff000000"))


def test_encode_range_checks() -> None:
    with pytest.raises(ValueRangeError):
        o.encode(0, o.Heartbeat(2**32, o.AxisState.IDLE, 0, False))
    with pytest.raises(ValueRangeError):
        o.encode(0, o.Error(-1, 0))
    with pytest.raises(ValueRangeError):
        o.encode(0, o.Torques(float("inf"), 0.0))
    with pytest.raises(ValueRangeError):
        o.encode(0, o.RemoteRequest(o.CommandId.HEARTBEAT, 8))  # type: ignore[arg-type]


def test_remote_frames() -> None:
    # Get_* are call & response: the host sends an RTR frame with the same id (ODrive can-protocol note)
    assert o.encode_request(0, o.CommandId.GET_ENCODER_ESTIMATES) == (0x009, 8)
    assert o.encode_request(1, o.CommandId.GET_TORQUES) == (0x03C, 8)
    assert o.encode_request(1, o.CommandId.GET_ERROR) == (0x023, 8)
    assert o.decode(0x03C, b"", is_remote=True, dlc=8) == (1, o.RemoteRequest(o.CommandId.GET_TORQUES, 8))
    assert o.decode(0x009, b"", is_remote=True) == (0, o.RemoteRequest(o.CommandId.GET_ENCODER_ESTIMATES, 8))
    with pytest.raises(ValueRangeError):
        o.encode_request(0, o.CommandId.SET_INPUT_TORQUE)
    with pytest.raises(UnknownFrameError):
        o.decode(0x00E, b"", is_remote=True)
    with pytest.raises(FrameLengthError):
        o.decode(0x009, b"", is_remote=True, dlc=9)


# ---- fuzzing ---------------------------------------------------------------------------------


@settings(max_examples=3000, deadline=None)
@given(
    arb=st.integers(min_value=-5, max_value=0x900),
    data=st.binary(min_size=0, max_size=12),
    remote=st.booleans(),
    dlc=st.none() | st.integers(min_value=-2, max_value=16),
)
def test_fuzz_decode(arb: int, data: bytes, remote: bool, dlc: int | None) -> None:
    try:
        node, msg = o.decode(arb, data, is_remote=remote, dlc=dlc)
    except ProtocolError:
        return
    assert 0 <= node <= 63
    assert isinstance(msg, o.OdriveMessage)  # type: ignore[arg-type,misc]


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=0, max_size=12))
def test_fuzz_fast_decoders(data: bytes) -> None:
    for fn in (o.unpack_set_input_torque, o.unpack_encoder_estimates):
        try:
            fn(data)
        except ProtocolError:
            continue


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@settings(max_examples=500, deadline=None)
@given(node=st.integers(min_value=0, max_value=63), pos=f32, vel=f32, torque=f32)
def test_round_trip(node: int, pos: float, vel: float, torque: float) -> None:
    for msg in (o.EncoderEstimates(pos, vel), o.SetInputTorque(torque), o.Torques(torque, pos)):
        arb, data = o.encode(node, msg)
        assert o.decode(arb, data) == (node, msg)


# ---- fuzzing: what decodes re-encodes to the same bytes ---------------------------------------
# The bytes each signal occupies, from the vendor's DBCs (drivers/odrive/odrive-cansimple-0.6.10.dbc and
# -0.5.6.dbc), written here as masks independently of the codec: a bit no signal covers (a frame longer
# than the message's DLC, the 0.6.x heartbeat's byte 7 and the bits 1..7 of its Trajectory_Done_Flag byte,
# the 0.5.x heartbeat's flag bytes but bit 0 / bit 7, the upper half of the 0.5.x Get_Encoder_Error and
# Get_Controller_Error) is not kept; every other bit must come back. One field is kept as a flag, not
# as a byte: 0.6.x Clear_Errors Identify (0|8 in the DBC; the firmware only tests it against 0) is
# sent as 1 whatever non-zero value it arrived with.

_FF4, _FF8 = b"\xff" * 4, b"\xff" * 8
_MASKS: dict[o.OdriveFirmware, dict[o.CommandId, bytes]] = {
    o.OdriveFirmware.V0_6: {
        o.CommandId.HEARTBEAT: bytes.fromhex("ffffffffffff0100"),
        o.CommandId.GET_ERROR: _FF8,
        o.CommandId.SET_AXIS_STATE: _FF4,
        o.CommandId.GET_ENCODER_ESTIMATES: _FF8,
        o.CommandId.SET_CONTROLLER_MODE: _FF8,
        o.CommandId.SET_INPUT_TORQUE: _FF4,
        o.CommandId.CLEAR_ERRORS: b"\xff",  # then normalised to 0/1, see above
        o.CommandId.GET_TORQUES: _FF8,
        o.CommandId.ESTOP: b"",
    },
    o.OdriveFirmware.V0_5: {
        o.CommandId.HEARTBEAT: bytes.fromhex("ffffffffff010181"),
        o.CommandId.GET_MOTOR_ERROR: _FF8,  # 64 bits in the firmware (the DBC says 32)
        o.CommandId.GET_ENCODER_ERROR: _FF4 + bytes(4),
        o.CommandId.SET_AXIS_STATE: _FF4,
        o.CommandId.GET_ENCODER_ESTIMATES: _FF8,
        o.CommandId.SET_CONTROLLER_MODE: _FF8,
        o.CommandId.SET_INPUT_TORQUE: _FF4,
        o.CommandId.CLEAR_ERRORS: b"",
        o.CommandId.GET_CONTROLLER_ERROR: _FF4 + bytes(4),
        o.CommandId.ESTOP: b"",
    },
}


def _kept(fw: o.OdriveFirmware, cmd: o.CommandId, data: bytes) -> bytes:
    mask = _MASKS[fw][cmd]
    out = bytes(a & m for a, m in zip(data, mask, strict=False))
    if fw is o.OdriveFirmware.V0_6 and cmd is o.CommandId.CLEAR_ERRORS:
        out = bytes((1 if out[0] else 0,))
    return out


def test_masks_cover_every_message_of_both_tables() -> None:
    for fw, spec in o.FIRMWARE.items():
        assert set(_MASKS[fw]) == set(spec.messages), fw
        for cmd, m in spec.messages.items():
            assert len(_MASKS[fw][cmd]) == m.dlc, (fw, cmd)


@st.composite
def _data_frames(draw: st.DrawFn) -> tuple[o.OdriveFirmware, int, bytes]:
    fw = draw(st.sampled_from(list(o.OdriveFirmware)))
    spec = o.FIRMWARE[fw].messages
    cmd = draw(st.sampled_from(sorted(spec)))
    node = draw(st.integers(min_value=0, max_value=63))
    n = draw(st.sampled_from([spec[cmd].dlc, spec[cmd].dlc, 8]))  # mostly the DLC, sometimes padded to 8
    data = bytearray(draw(st.binary(min_size=n, max_size=n)))
    if cmd in (o.CommandId.HEARTBEAT, o.CommandId.SET_AXIS_STATE) and draw(st.booleans()):
        data[4 if cmd is o.CommandId.HEARTBEAT else 0] = draw(st.sampled_from([int(s) for s in o.AxisState]))
        if cmd is o.CommandId.SET_AXIS_STATE:
            data[1:4] = bytes(3)
    if cmd is o.CommandId.SET_CONTROLLER_MODE and draw(st.booleans()):
        data[0:8] = struct.pack("<II", draw(st.sampled_from([int(m) for m in o.ControlMode])),
                                draw(st.sampled_from([int(m) for m in o.InputMode])))
    return fw, o.arbitration_id(node, cmd), bytes(data)


@settings(max_examples=3000, deadline=None)
@given(frame=_data_frames())
def test_fuzz_decode_then_encode_gives_the_same_bytes(frame: tuple[o.OdriveFirmware, int, bytes]) -> None:
    fw, arb, data = frame
    try:
        node, msg = o.decode(arb, data, firmware=fw)
    except ProtocolError:
        return
    _, cmd = o.split_arbitration_id(arb, firmware=fw)
    if isinstance(msg, o.RemoteRequest):  # 0.5.x: an empty Get_* data frame is a request
        assert fw is o.OdriveFirmware.V0_5 and data == b"" and msg == o.RemoteRequest(cmd, 0)
        return
    assert o.encode(node, msg, firmware=fw) == (arb, _kept(fw, cmd, data))
    assert o.decode(arb, _kept(fw, cmd, data), firmware=fw) == (node, msg)  # the kept form: a fixed point


@settings(max_examples=300, deadline=None)
@given(fw=st.sampled_from(list(o.OdriveFirmware)), node=st.integers(min_value=0, max_value=63), data=st.data())
def test_remote_request_round_trip(fw: o.OdriveFirmware, node: int, data: st.DataObject) -> None:
    spec = o.FIRMWARE[fw].messages
    cmd = data.draw(st.sampled_from(sorted(c for c, m in spec.items() if m.rtr)))
    arb, dlc = o.encode_request(node, cmd, firmware=fw)
    assert (arb, dlc) == (o.arbitration_id(node, cmd), spec[cmd].dlc)
    assert o.decode(arb, b"", is_remote=True, dlc=dlc, firmware=fw) == (node, o.RemoteRequest(cmd, dlc))


def test_round_trip_drops_only_unmapped_bits() -> None:
    hb = bytes.fromhex("01000000080001ff")  # 0.6.x: byte 7 is no signal, byte 6 only bit 0
    assert o.encode(*o.decode(0x001, hb)) == (0x001, bytes.fromhex("0100000008000100"))
    assert o.encode(*o.decode(0x001, bytes.fromhex("0100000008000100"))) == (0x001, bytes.fromhex("0100000008000100"))
    assert o.encode(*o.decode(0x018, b"\x02")) == (0x018, b"\x01")  # Identify: a flag
    torque = bytes.fromhex("0000803f") + b"\xaa" * 4  # Set_Input_Torque padded to 8: the padding is dropped
    assert o.encode(*o.decode(0x00E, torque)) == (0x00E, bytes.fromhex("0000803f"))


# ---- firmware 0.5.x (ODrive v3.x boards): the same functions with firmware=V0_5 ----------------
# Golden frames from the 0.5.6 firmware (odriverobotics/ODrive fw-v0.5.6, can_simple.cpp send_heartbeat:
# error u32, state u8, then motor / encoder / controller flag bytes, trajectory_done << 7 in byte 7) and
# its DBC (drivers/odrive/odrive-cansimple-0.5.6.dbc; tests/test_odrive_05.py checks every layout with
# cantools against it).

V05 = o.OdriveFirmware.V0_5

GOLDEN_05: list[tuple[int, o.OdriveMessage, int, bytes]] = [
    (0, o.Heartbeat05(0, o.AxisState.IDLE), 0x001, bytes.fromhex("0000000001000080")),
    (1, o.Heartbeat05(0x800, o.AxisState.IDLE), 0x021, bytes.fromhex("0008000001000080")),  # watchdog
    (0, o.Heartbeat05(0x40, o.AxisState.IDLE, True, False, False, True), 0x001, bytes.fromhex("4000000001010080")),
    (0, o.Heartbeat05(0x300, o.AxisState.CLOSED_LOOP_CONTROL, False, True, True, False), 0x001,
     bytes.fromhex("0003000008000101")),
    (0, o.ClearErrors(), 0x018, b""),
    (0, o.MotorErrorReport(0x8), 0x003, bytes.fromhex("0800000000000000")),  # DRV_FAULT
    (1, o.EncoderErrorReport(0x4), 0x024, bytes.fromhex("0400000000000000")),  # NO_RESPONSE
    (0, o.ControllerErrorReport(0x1), 0x01D, bytes.fromhex("0100000000000000")),  # OVERSPEED
    (0, o.SetInputTorque(1.0), 0x00E, bytes.fromhex("0000803f")),
    (0, o.SetAxisState(o.AxisState.CLOSED_LOOP_CONTROL), 0x007, bytes.fromhex("08000000")),
    (0, o.EncoderEstimates(1.0, -2.5), 0x009, bytes.fromhex("0000803f000020c0")),
    (0, o.Estop(), 0x002, b""),
]


@pytest.mark.parametrize(("node", "msg", "arb", "data"), GOLDEN_05)
def test_golden_05(node: int, msg: o.OdriveMessage, arb: int, data: bytes) -> None:
    assert o.encode(node, msg, firmware=V05) == (arb, data)
    assert o.decode(arb, data, firmware=V05) == (node, msg)
    assert len(data) == o.MESSAGES_05[o.split_arbitration_id(arb, firmware=V05)[1]].dlc


def test_the_default_is_0_6() -> None:
    hb06 = o.Heartbeat(0, o.AxisState.IDLE, 0, True)
    assert o.encode(0, hb06) == o.encode(0, hb06, firmware=o.OdriveFirmware.V0_6) == (0x001, bytes.fromhex(
        "0000000001000100"))
    assert o.FIRMWARE[o.OdriveFirmware.V0_6].messages is o.MESSAGES
    assert o.odrive_error_text(0x01000000) == "0x01000000 (WATCHDOG_TIMER_EXPIRED)"


@settings(max_examples=1000, deadline=None)
@given(
    arb=st.integers(min_value=-5, max_value=0x900),
    data=st.binary(min_size=0, max_size=12),
    remote=st.booleans(),
    dlc=st.none() | st.integers(min_value=-2, max_value=16),
)
def test_fuzz_decode_05(arb: int, data: bytes, remote: bool, dlc: int | None) -> None:
    try:
        node, msg = o.decode(arb, data, is_remote=remote, dlc=dlc, firmware=V05)
    except ProtocolError:
        return
    assert 0 <= node <= 63
    assert isinstance(msg, o.OdriveMessage)  # type: ignore[arg-type,misc]
    if not remote and not isinstance(msg, o.RemoteRequest):
        assert o.decode(*o.encode(node, msg, firmware=V05), firmware=V05) == (node, msg)


# ---- every bound on its value, every error text (what the mutation run asked for; docs/testing.md) ----

_V05 = o.OdriveFirmware.V0_5
_IDLE = o.AxisState.IDLE
_ERRORS: list[tuple[str, object, type[Exception], str]] = [
    ("firmware", lambda: o.firmware_spec("0.6"), ValueRangeError,  # type: ignore[arg-type]
     "ODrive firmware '0.6' is not one of '0.5', '0.6' (an OdriveFirmware)"),
    ("node 64", lambda: o.check_node_id(64), ValueRangeError, "ODrive node id 64 outside 0..63"),
    ("node True", lambda: o.check_node_id(True), ValueRangeError, "ODrive node id True outside 0..63"),
    ("firmware unhashable", lambda: o.firmware_spec(["0.6"]), ValueRangeError,  # type: ignore[arg-type]
     "ODrive firmware ['0.6'] is not one of '0.5', '0.6' (an OdriveFirmware)"),
    ("12-bit id", lambda: o.split_arbitration_id(0x800), UnknownFrameError,
     "arbitration id 2048 is not an 11-bit identifier"),
    ("id 0", lambda: o.split_arbitration_id(0x000), UnknownFrameError,
     "arbitration id 0x000: command 0x00 not in the ODrive 0.6.x table"),
    ("id 0x7FF", lambda: o.split_arbitration_id(0x7FF), UnknownFrameError,
     "arbitration id 0x7FF: command 0x1F not in the ODrive 0.6.x table"),
    ("axis_state u8", lambda: o.encode_payload(o.Heartbeat(0, 256, 0, False)), ValueRangeError,  # type: ignore
     "axis_state 256 is not a u8"),
    ("0.5 axis_state u8", lambda: o.encode_payload(o.Heartbeat05(0, 256), firmware=_V05),  # type: ignore
     ValueRangeError, "axis_state 256 is not a u8"),
    ("command 0.6", lambda: o.split_arbitration_id(0x00C), UnknownFrameError,
     "arbitration id 0x00C: command 0x0C not in the ODrive 0.6.x table"),
    ("command 0.5", lambda: o.split_arbitration_id(0x01C, firmware=_V05), UnknownFrameError,
     "arbitration id 0x01C: command 0x1C not in the ODrive 0.5.x table"),
    ("torque target", lambda: o.encode_payload(o.Torques(math.inf, 0.0)), ValueRangeError,
     "torque_target inf is not a finite float32"),
    ("torque estimate", lambda: o.encode_payload(o.Torques(0.0, math.nan)), ValueRangeError,
     "torque_estimate nan is not a finite float32"),
    ("axis_error u32", lambda: o.encode_payload(o.Heartbeat(2**32, _IDLE, 0, False)), ValueRangeError,
     "axis_error 4294967296 is not a u32"),
    ("axis_error bool", lambda: o.encode_payload(o.Heartbeat(True, _IDLE, 0, False)), ValueRangeError,
     "axis_error True is not a u32"),
    ("procedure_result", lambda: o.encode_payload(o.Heartbeat(0, _IDLE, 256, False)), ValueRangeError,
     "procedure_result 256 is not a u8"),
    ("0.5 axis_error", lambda: o.encode_payload(o.Heartbeat05(-1, _IDLE), firmware=_V05), ValueRangeError,
     "axis_error -1 is not a u32"),
    ("active_errors", lambda: o.encode_payload(o.Error(-1, 0)), ValueRangeError, "active_errors -1 is not a u32"),
    ("disarm_reason", lambda: o.encode_payload(o.Error(0, 2**32)), ValueRangeError,
     "disarm_reason 4294967296 is not a u32"),
    ("motor_error", lambda: o.encode_payload(o.MotorErrorReport(2**64), firmware=_V05), ValueRangeError,
     "motor_error 18446744073709551616 is not a u64"),
    ("encoder_error", lambda: o.encode_payload(o.EncoderErrorReport(2**32), firmware=_V05), ValueRangeError,
     "encoder_error 4294967296 is not a u32"),
    ("controller_error", lambda: o.encode_payload(o.ControllerErrorReport(2**32), firmware=_V05), ValueRangeError,
     "controller_error 4294967296 is not a u32"),
    ("torque limit", lambda: o.pack_set_input_torque_into(bytearray(4), 2.0, 1.5), ValueRangeError,
     "torque 2.0 N·m beyond ±1.5 N·m or not finite"),
    ("torque length", lambda: o.unpack_set_input_torque(bytes(3)), FrameLengthError,
     "Set_Input_Torque: got 3 data bytes, expected 4..8"),
    ("torque NaN", lambda: o.unpack_set_input_torque(struct.pack("<f", math.nan)), ValueRangeError,
     "Set_Input_Torque carries a non-finite torque nan"),
    ("estimates NaN", lambda: o.pack_encoder_estimates_into(bytearray(8), math.nan, 0.0), ValueRangeError,
     "encoder estimates (nan, 0.0) not finite float32"),
    ("estimates length", lambda: o.unpack_encoder_estimates(bytes(7)), FrameLengthError,
     "Get_Encoder_Estimates: got 7 data bytes, expected 8"),
    ("estimates inf", lambda: o.unpack_encoder_estimates(struct.pack("<ff", 0.0, math.inf)), ValueRangeError,
     "Get_Encoder_Estimates carries non-finite values (0.0, inf)"),
    ("0.6 heartbeat on 0.5", lambda: o.encode_payload(o.Heartbeat(0, _IDLE, 0, False), firmware=_V05),
     ValueRangeError, "Heartbeat(axis_error=0, axis_state=<AxisState.IDLE: 1>, procedure_result=0, "
                      "trajectory_done=False) is not an ODrive 0.5.x data message"),
    ("0.5 identify", lambda: o.encode_payload(o.ClearErrors(True), firmware=_V05), ValueRangeError,
     "Clear_Errors: firmware 0.5.x has no Identify byte (it sends no data)"),
    ("encode a request", lambda: o.encode(1, o.RemoteRequest(o.CommandId.HEARTBEAT, 8)), ValueRangeError,
     "RemoteRequest(cmd=<CommandId.HEARTBEAT: 1>, dlc=8) is not an ODrive 0.6.x data message "
     "(use encode_request for RTR)"),
    ("request a command", lambda: o.encode_request(1, o.CommandId.SET_INPUT_TORQUE), ValueRangeError,
     "<CommandId.SET_INPUT_TORQUE: 14> cannot be requested by a remote frame on firmware 0.6.x"),
    ("request 0.5 heartbeat", lambda: o.encode_request(1, o.CommandId.HEARTBEAT, firmware=_V05), ValueRangeError,
     "<CommandId.HEARTBEAT: 1> cannot be requested by a remote frame on firmware 0.5.x"),
    ("heartbeat state", lambda: o.decode_payload(o.CommandId.HEARTBEAT, bytes([0, 0, 0, 0, 15, 0, 0, 0])),
     ValueRangeError, "axis_state 15 unknown"),
    ("0.5 heartbeat state", lambda: o.decode_payload(o.CommandId.HEARTBEAT, bytes([0, 0, 0, 0, 15, 0, 0, 0]),
                                                     firmware=_V05), ValueRangeError, "axis_state 15 unknown"),
    ("requested state", lambda: o.decode_payload(o.CommandId.SET_AXIS_STATE, bytes([99, 0, 0, 0])),
     ValueRangeError, "requested axis state 99 unknown"),
    ("control mode", lambda: o.decode_payload(o.CommandId.SET_CONTROLLER_MODE, bytes([9, 0, 0, 0, 1, 0, 0, 0])),
     ValueRangeError, "control_mode 9 unknown"),
    ("input mode", lambda: o.decode_payload(o.CommandId.SET_CONTROLLER_MODE, bytes([1, 0, 0, 0, 9, 0, 0, 0])),
     ValueRangeError, "input_mode 9 unknown"),
    ("0.6 command on 0.5", lambda: o.decode_payload(o.CommandId.GET_TORQUES, bytes(8), firmware=_V05),
     UnknownFrameError, "command <CommandId.GET_TORQUES: 28> not in the ODrive 0.5.x table"),
    ("short", lambda: o.decode_payload(o.CommandId.HEARTBEAT, bytes(7)), FrameLengthError,
     "Heartbeat: got 7 data bytes, expected 8..8"),
    ("long", lambda: o.decode_payload(o.CommandId.SET_INPUT_TORQUE, bytes(9)), FrameLengthError,
     "Set_Input_Torque: got 9 data bytes, expected 4..8"),
    ("torques NaN", lambda: o.decode_payload(o.CommandId.GET_TORQUES, struct.pack("<ff", math.nan, 0.0)),
     ValueRangeError, "Get_Torques carries non-finite values (nan, 0.0)"),
    ("remote command", lambda: o.decode(0x2E, b"", is_remote=True), UnknownFrameError,
     "remote frame for Set_Input_Torque (0x02E), which is not requestable"),
    ("remote DLC", lambda: o.decode(0x29, b"", is_remote=True, dlc=9), FrameLengthError,
     "remote frame DLC 9 outside 0..8"),
]


@pytest.mark.parametrize(("fn", "exc", "text"), [e[1:] for e in _ERRORS], ids=[e[0] for e in _ERRORS])
def test_error_texts(fn: object, exc: type[Exception], text: str) -> None:
    assert_raises_exactly(exc, text, fn)  # type: ignore[arg-type]


@pytest.mark.parametrize(("fn", "prefix"), [
    (lambda: o.pack_set_input_torque_into(bytearray(3), 1.0), "Set_Input_Torque does not fit: "),
    (lambda: o.pack_encoder_estimates_into(bytearray(7), 0.0, 0.0), "Get_Encoder_Estimates does not fit: "),
])
def test_error_texts_wrapping_struct(fn: object, prefix: str) -> None:
    assert_raises_with_prefix(ValueRangeError, prefix, fn)  # type: ignore[arg-type]


def test_error_text() -> None:
    assert o.error_text(0, o.OdriveError) == "0x00000000 (none)"
    assert o.error_text(0x01000080, o.OdriveError) == "0x01000080 (WATCHDOG_TIMER_EXPIRED, unknown 0x80)"
    assert o.error_text(0x800, o.AxisError05) == "0x00000800 (WATCHDOG_TIMER_EXPIRED)"
    assert o.error_text(1 << 35 | 1, o.MotorError05, 16) == (
        "0x0000000800000001 (PHASE_RESISTANCE_OUT_OF_RANGE, UNBALANCED_PHASES)")
    assert o.odrive_error_text(0x01000000) == "0x01000000 (WATCHDOG_TIMER_EXPIRED)"
    assert o.odrive_error_text(0x800, _V05) == "0x00000800 (WATCHDOG_TIMER_EXPIRED)"


def test_float32_bounds_are_inclusive() -> None:
    big = o.FLOAT32_MAX
    assert o.encode_payload(o.Torques(-big, big)) == struct.pack("<ff", -big, big)
    for pos, vel in ((big, -big), (-big, big)):
        buf = bytearray(8)
        o.pack_encoder_estimates_into(buf, pos, vel)
        assert bytes(buf) == struct.pack("<ff", pos, vel)
        assert o.unpack_encoder_estimates(bytes(buf)) == (pos, vel)
    buf = bytearray(4)
    o.pack_set_input_torque_into(buf, -1.5, 1.5)
    assert o.unpack_set_input_torque(bytes(buf)) == -1.5
    for x in (big, -big):
        assert o.unpack_set_input_torque(struct.pack("<f", x)) == x
        assert o.decode_payload(o.CommandId.GET_TORQUES, struct.pack("<ff", x, -x)) == o.Torques(x, -x)


def test_unsigned_bounds_are_inclusive() -> None:
    hb = o.Heartbeat(2**32 - 1, _IDLE, 255, True)
    assert o.encode_payload(hb) == bytes.fromhex("ffffffff01ff0100")
    assert o.encode_payload(o.MotorErrorReport(2**64 - 1), firmware=_V05) == b"\xff" * 8
    assert o.encode_payload(o.Error(0, 2**32 - 1)) == bytes.fromhex("00000000ffffffff")

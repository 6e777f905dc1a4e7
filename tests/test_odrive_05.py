"""ODrive firmware 0.5.x (ODrive v3.x boards) beside 0.6.x: codec, emulator, driver, config.

Golden reference: ODrive's own DBCs, vendored unmodified in drivers/odrive/ (provenance in
drivers/odrive/README.md): odrive-cansimple-0.5.6.dbc (odriverobotics/ODrive tools/, tag fw-v0.5.6) and
odrive-cansimple-0.6.10.dbc. cantools encodes with them and we compare our codec's bytes; cantools decodes
what our codec and our emulator send. Where the 0.5.6 DBC disagrees with the 0.5.6 firmware
(Get_Motor_Error is 64 bits in can_simple.cpp, 32 in the DBC) the test says so.

The bar: an emulated 0.5.x axis on python-can's virtual bus, on a simulated clock, decoded with the vendor's
0.5.6 DBC, reads a healthy heartbeat, then the watchdog error, and a 0-byte Clear_Errors (encoded by
cantools from that DBC) clears it. Then our driver against the 0.5.x emulator, and an independent
client (odrive-can 1.x, which speaks 0.5.6 with the same vendor DBC) against it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_emulator_support import MS, Rig, make_config, stage

from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, DrivesConfig, Interface
from rmtc_hil.config.emulator import EmulatorConfig, load_emulator_config
from rmtc_hil.config.loader import build
from rmtc_hil.config.system import SystemConfig
from rmtc_hil.core.protocol import odrive as o
from rmtc_hil.core.protocol.odrive import AxisError05, MotorError05, OdriveError, OdriveFirmware
from rmtc_hil.edge.drives.base import DriveState
from rmtc_hil.edge.drives.factory import DriveGroup, build_drive_group
from rmtc_hil.edge.emulator.emulator import Emulator
from rmtc_hil.errors import ConfigError, DriveFault, FrameLengthError, UnknownFrameError, ValueRangeError

ROOT = Path(__file__).resolve().parents[1]
DRIVERS = ROOT / "drivers" / "odrive"
DBC_05 = DRIVERS / "odrive-cansimple-0.5.6.dbc"
DBC_06 = DRIVERS / "odrive-cansimple-0.6.10.dbc"
V05, V06 = OdriveFirmware.V0_5, OdriveFirmware.V0_6

#: the SHA-256 recorded in drivers/odrive/README.md when the files were vendored
VENDORED = {
    DBC_05: "4db07a4cef0ee1a87cfbfc779cabd7db3176072c688a694e3b8842c2dd9bcb55",
    DBC_06: "b7fef5e257c1ce6e3095a57d9f999ed5d2004c9bb2b05aae4914378b2fbd4b5c",
}


@pytest.fixture(scope="module")
def db05() -> Any:
    return cantools.database.load_file(str(DBC_05))


@pytest.fixture(scope="module")
def db06() -> Any:
    return cantools.database.load_file(str(DBC_06))


# ---------------------------------------------------------------------------------------------
# the vendored files
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", list(VENDORED), ids=lambda p: p.name)
def test_vendored_dbc_is_unmodified_and_its_provenance_recorded(path: Path) -> None:
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert digest == VENDORED[path]
    readme = (DRIVERS / "README.md").read_text()
    assert f"## `{path.name}`" in readme and digest in readme


def test_vendored_dbc_versions(db05: Any, db06: Any) -> None:
    assert (db05.version, db06.version) == ("0.5.6", "0.6.10")
    assert o.FIRMWARE[V05].dbc == DBC_05.name and o.FIRMWARE[V06].dbc == DBC_06.name


# ---------------------------------------------------------------------------------------------
# the per-version tables against the vendor's DBC
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fw", [V05, V06])
def test_every_table_message_is_in_the_vendor_dbc(fw: OdriveFirmware, db05: Any, db06: Any) -> None:
    db = db05 if fw is V05 else db06
    names = {m.frame_id: m.name for m in db.messages}
    for cmd, spec in o.FIRMWARE[fw].messages.items():
        for node in (0, 1, 7):
            arb = o.arbitration_id(node, cmd)
            if fw is V05 and cmd is o.CommandId.ESTOP:
                assert arb not in names  # the 0.5.6 DBC lacks Estop; the firmware handles it (README)
                continue
            assert names[arb] == f"Axis{node}_{spec.name}"
            # we send at most the vendor's length (it declares 8 where we send the 4 bytes the signals use)
            assert spec.dlc <= db.get_message_by_frame_id(arb).length


def _choices(db: Any, message: str, signal: str) -> dict[int, str]:
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    return {int(k): str(v) for k, v in sig.choices.items() if int(k) != 0}


@pytest.mark.parametrize(
    ("fw", "message", "signal", "flags"),
    [
        (V05, "Axis0_Heartbeat", "Axis_Error", AxisError05),
        (V05, "Axis0_Get_Motor_Error", "Motor_Error", MotorError05),
        (V05, "Axis0_Get_Encoder_Error", "Encoder_Error", o.EncoderError05),
        (V05, "Axis0_Get_Controller_Error", "Controller_Error", o.ControllerError05),
        (V06, "Axis0_Heartbeat", "Axis_Error", OdriveError),
        (V06, "Axis0_Get_Error", "Active_Errors", OdriveError),
    ],
)
def test_error_bits_are_the_vendor_dbc_value_tables(
    fw: OdriveFirmware, message: str, signal: str, flags: Any, db05: Any, db06: Any
) -> None:
    db = db05 if fw is V05 else db06
    assert {int(e.value): e.name for e in flags} == _choices(db, message, signal)


def test_the_watchdog_error_per_version(db05: Any, db06: Any) -> None:
    assert o.FIRMWARE[V05].watchdog_error == 0x800 == AxisError05.WATCHDOG_TIMER_EXPIRED
    assert o.FIRMWARE[V06].watchdog_error == 0x01000000 == OdriveError.WATCHDOG_TIMER_EXPIRED
    assert _choices(db05, "Axis0_Heartbeat", "Axis_Error")[0x800] == "WATCHDOG_TIMER_EXPIRED"
    assert _choices(db06, "Axis0_Heartbeat", "Axis_Error")[0x01000000] == "WATCHDOG_TIMER_EXPIRED"
    assert _choices(db06, "Axis0_Heartbeat", "Axis_Error")[0x800] == "DC_BUS_OVER_REGEN_CURRENT"  # not the watchdog
    assert o.odrive_error_text(0x800, V05) == "0x00000800 (WATCHDOG_TIMER_EXPIRED)"
    assert o.odrive_error_text(0x800, V06) == "0x00000800 (DC_BUS_OVER_REGEN_CURRENT)"
    assert o.odrive_error_text(0x4040, V05) == "0x00004040 (MOTOR_FAILED, ESTOP_REQUESTED)"


# ---------------------------------------------------------------------------------------------
# golden bytes: cantools (vendor DBC) vs our codec
# ---------------------------------------------------------------------------------------------

HEALTHY_05 = bytes.fromhex("0000000001000080")  # IDLE, no error flag, Trajectory_Done_Flag 1 (byte 7 bit 7)


def test_healthy_05_heartbeat_golden(db05: Any) -> None:
    hb = o.Heartbeat05(0, o.AxisState.IDLE)
    signals = {"Axis_Error": 0, "Axis_State": 1, "Motor_Error_Flag": 0, "Encoder_Error_Flag": 0,
               "Controller_Error_Flag": 0, "Trajectory_Done_Flag": 1}
    assert db05.get_message_by_name("Axis0_Heartbeat").encode(signals) == HEALTHY_05
    assert o.encode(0, hb, firmware=V05) == (0x001, HEALTHY_05)
    assert o.decode(0x001, HEALTHY_05, firmware=V05) == (0, hb)


def test_a_06_heartbeat_read_as_05_shows_the_encoder_flag(db05: Any, db06: Any) -> None:
    """Why the version must be configured: 0.6.x's trajectory_done bit is 0.5.x's encoder error flag."""
    _, data = o.encode(0, o.Heartbeat(0, o.AxisState.IDLE, 0, True))
    assert data == db06.get_message_by_name("Axis0_Heartbeat").encode(
        {"Axis_Error": 0, "Axis_State": 1, "Procedure_Result": 0, "Trajectory_Done_Flag": 1})
    as05 = db05.decode_message(0x001, data, decode_choices=False)
    assert as05["Encoder_Error_Flag"] == 1 and as05["Trajectory_Done_Flag"] == 0
    assert o.decode(0x001, data, firmware=V05)[1] == o.Heartbeat05(0, o.AxisState.IDLE, False, True, False, False)


def _signals05(msg: o.OdriveMessage) -> dict[str, float | int]:
    if isinstance(msg, o.Heartbeat05):
        return {"Axis_Error": msg.axis_error, "Axis_State": int(msg.axis_state),
                "Motor_Error_Flag": int(msg.motor_error_flag), "Encoder_Error_Flag": int(msg.encoder_error_flag),
                "Controller_Error_Flag": int(msg.controller_error_flag),
                "Trajectory_Done_Flag": int(msg.trajectory_done)}
    if isinstance(msg, o.MotorErrorReport):
        return {"Motor_Error": msg.motor_error}
    if isinstance(msg, o.EncoderErrorReport):
        return {"Encoder_Error": msg.encoder_error}
    if isinstance(msg, o.ControllerErrorReport):
        return {"Controller_Error": msg.controller_error}
    return _signals_common(msg)


def _signals06(msg: o.OdriveMessage) -> dict[str, float | int]:
    if isinstance(msg, o.Heartbeat):
        return {"Axis_Error": msg.axis_error, "Axis_State": int(msg.axis_state),
                "Procedure_Result": msg.procedure_result, "Trajectory_Done_Flag": int(msg.trajectory_done)}
    if isinstance(msg, o.Error):
        return {"Active_Errors": msg.active_errors, "Disarm_Reason": msg.disarm_reason}
    if isinstance(msg, o.Torques):
        return {"Torque_Target": msg.torque_target_nm, "Torque_Estimate": msg.torque_estimate_nm}
    if isinstance(msg, o.ClearErrors):
        return {"Identify": int(msg.identify)}
    return _signals_common(msg)


def _signals_common(msg: o.OdriveMessage) -> dict[str, float | int]:
    if isinstance(msg, o.SetAxisState):
        return {"Axis_Requested_State": int(msg.requested_state)}
    if isinstance(msg, o.EncoderEstimates):
        return {"Pos_Estimate": msg.pos_turns, "Vel_Estimate": msg.vel_turns_s}
    if isinstance(msg, o.SetControllerMode):
        return {"Control_Mode": int(msg.control_mode), "Input_Mode": int(msg.input_mode)}
    if isinstance(msg, o.SetInputTorque):
        return {"Input_Torque": msg.torque_nm}
    if isinstance(msg, o.ClearErrors):
        return {}
    raise AssertionError(msg)


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(min_value=0, max_value=2**32 - 1)
states05 = st.sampled_from([s for s in o.AxisState if s not in (o.AxisState.SENSORLESS_CONTROL,
                                                                 o.AxisState.ANTICOGGING_CALIBRATION)])
COMMON = (
    st.builds(o.SetAxisState, st.sampled_from(o.AxisState)),
    st.builds(o.EncoderEstimates, f32, f32),
    st.builds(o.SetControllerMode, st.sampled_from(o.ControlMode), st.sampled_from(o.InputMode)),
    st.builds(o.SetInputTorque, f32),
)
MESSAGES_05 = st.one_of(
    st.builds(o.Heartbeat05, u32, states05, st.booleans(), st.booleans(), st.booleans(), st.booleans()),
    st.builds(o.MotorErrorReport, u32),  # the vendor DBC's 32 bits (the firmware's upper 32: a test below)
    st.builds(o.EncoderErrorReport, u32),
    st.builds(o.ControllerErrorReport, u32),
    st.just(o.ClearErrors()),
    *COMMON,
)
MESSAGES_06 = st.one_of(
    st.builds(o.Heartbeat, u32, st.sampled_from(o.AxisState), st.integers(0, 255), st.booleans()),
    st.builds(o.Error, u32, u32),
    st.builds(o.Torques, f32, f32),
    st.builds(o.ClearErrors, st.booleans()),
    *COMMON,
)


def _agree(db: Any, fw: OdriveFirmware, node: int, msg: o.OdriveMessage, signals: dict[str, float | int]) -> None:
    arb, data = o.encode(node, msg, firmware=fw)
    m = db.get_message_by_frame_id(arb)
    golden = m.encode(signals, scaling=False)  # the vendor's layout, padded to its length with zeros
    assert len(golden) == m.length and golden[: len(data)] == data and not any(golden[len(data):])
    assert m.decode(data.ljust(m.length, b"\x00"), decode_choices=False, scaling=False) == signals
    assert o.decode(arb, golden, firmware=fw) == (node, msg)  # our decoder reads the vendor-length frame


@settings(max_examples=400, deadline=None)
@given(node=st.sampled_from((0, 1, 7)), msg=MESSAGES_05)
def test_codec_05_agrees_with_the_vendor_0_5_6_dbc(db05: Any, node: int, msg: o.OdriveMessage) -> None:
    _agree(db05, V05, node, msg, _signals05(msg))


@settings(max_examples=400, deadline=None)
@given(node=st.sampled_from((0, 1, 7)), msg=MESSAGES_06)
def test_codec_06_agrees_with_the_vendor_0_6_10_dbc(db06: Any, node: int, msg: o.OdriveMessage) -> None:
    _agree(db06, V06, node, msg, _signals06(msg))


def test_clear_errors_per_version(db05: Any, db06: Any) -> None:
    # 0.5.6: no data (DLC 0), as cantools encodes it from the vendor DBC; 0.6.x: Identify byte
    assert db05.get_message_by_name("Axis1_Clear_Errors").encode({}) == b""
    assert o.encode(1, o.ClearErrors(), firmware=V05) == (0x038, b"")
    assert db06.get_message_by_name("Axis1_Clear_Errors").encode({"Identify": 0}) == b"\x00"
    assert o.encode(1, o.ClearErrors()) == (0x038, b"\x00")
    for n in range(9):  # the 0.5.x firmware ignores any data
        assert o.decode(0x018, bytes(range(1, n + 1)), firmware=V05) == (0, o.ClearErrors())
    with pytest.raises(FrameLengthError, match=r"Clear_Errors: got 0 data bytes, expected 1\.\.8"):
        o.decode(0x018, b"")  # 0.6.x
    with pytest.raises(ValueRangeError, match=r"0\.5\.x has no Identify"):
        o.encode(0, o.ClearErrors(identify=True), firmware=V05)


def test_motor_error_is_64_bits_as_the_firmware_sends(db05: Any) -> None:
    # can_simple.cpp (fw-v0.5.6): can_setSignal(txmsg, axis.motor_.error_, 0, 64, true); the DBC says 0|32
    bits = int(MotorError05.UNKNOWN_VOLTAGE_COMMAND | MotorError05.DRV_FAULT)  # 2**32 + 8
    arb, data = o.encode(0, o.MotorErrorReport(bits), firmware=V05)
    assert (arb, data) == (0x003, bytes.fromhex("0800000001000000"))
    assert o.decode(arb, data, firmware=V05) == (0, o.MotorErrorReport(bits))
    assert db05.decode_message(arb, data, decode_choices=False)["Motor_Error"] == 8  # the DBC's low 32 bits only
    with pytest.raises(ValueRangeError, match="u64"):
        o.encode(0, o.MotorErrorReport(2**64), firmware=V05)


def test_05_requests(db05: Any) -> None:
    # the 0.5.6 firmware answers a remote frame or a data frame with no data on a Get_* id
    req = o.RemoteRequest(o.CommandId.GET_MOTOR_ERROR, 8)
    assert o.decode(0x003, b"", is_remote=True, dlc=8, firmware=V05) == (0, req)
    assert o.decode(0x023, b"", firmware=V05) == (1, o.RemoteRequest(o.CommandId.GET_MOTOR_ERROR, 0))
    assert o.encode_request(0, o.CommandId.GET_ENCODER_ERROR, firmware=V05) == (0x004, 8)
    assert o.encode_request(0, o.CommandId.GET_CONTROLLER_ERROR, firmware=V05) == (0x01D, 8)
    with pytest.raises(UnknownFrameError, match="not requestable"):  # it does not answer a Heartbeat request
        o.decode(0x001, b"", is_remote=True, firmware=V05)
    with pytest.raises(ValueRangeError, match=r"firmware 0\.5\.x"):
        o.encode_request(0, o.CommandId.GET_TORQUES, firmware=V05)


@pytest.mark.parametrize(
    ("fw", "arb"),
    [(V05, 0x01C), (V05, 0x03C), (V06, 0x004), (V06, 0x01D), (V05, 0x00C)],
)
def test_commands_of_the_other_version_are_unknown(fw: OdriveFirmware, arb: int) -> None:
    with pytest.raises(UnknownFrameError, match=re.escape(f"not in the ODrive {fw.label} table")):
        o.decode(arb, bytes(8), firmware=fw)


def test_messages_of_the_other_version_are_refused() -> None:
    with pytest.raises(ValueRangeError, match=r"not an ODrive 0\.5\.x data message"):
        o.encode(0, o.Heartbeat(0, o.AxisState.IDLE, 0, True), firmware=V05)
    with pytest.raises(ValueRangeError, match=r"not an ODrive 0\.6\.x data message"):
        o.encode(0, o.Heartbeat05(0, o.AxisState.IDLE))
    with pytest.raises(ValueRangeError, match=r"not an ODrive 0\.5\.x data message"):
        o.encode_payload(o.Torques(0.0, 0.0), firmware=V05)
    with pytest.raises(ValueRangeError, match=r"not an ODrive 0\.6\.x data message"):
        o.encode(0, o.MotorErrorReport(0))


@pytest.mark.parametrize("bad", ["0.5", 0.5, None, DriveProtocol.ODRIVE])
def test_a_firmware_that_is_not_an_odrive_firmware_is_a_clear_error(bad: Any) -> None:
    with pytest.raises(ValueRangeError, match=r"ODrive firmware .* is not one of '0.5', '0.6'"):
        o.decode(0x001, HEALTHY_05, firmware=bad)
    with pytest.raises(ValueRangeError, match="is not one of"):
        o.odrive_error_text(0, bad)


def test_05_heartbeat_fields_and_bad_values() -> None:
    hb = o.Heartbeat05(0x4040, o.AxisState.CLOSED_LOOP_CONTROL, True, False, True, False)
    assert o.encode(3, hb, firmware=V05) == (0x061, bytes.fromhex("4040000008010001"))
    assert hb.detail == "error flags motor 1, encoder 0, controller 1"
    with pytest.raises(ValueRangeError, match="axis_state 99 unknown"):
        o.decode(0x001, bytes.fromhex("0000000063000080"), firmware=V05)
    with pytest.raises(FrameLengthError, match="Heartbeat: got 7"):
        o.decode(0x001, HEALTHY_05[:7], firmware=V05)
    with pytest.raises(ValueRangeError, match="axis_error"):
        o.encode(0, o.Heartbeat05(2**32, o.AxisState.IDLE), firmware=V05)


# ---------------------------------------------------------------------------------------------
# THE BAR: the emulator decoded with the vendor's 0.5.6 DBC
# ---------------------------------------------------------------------------------------------


def _cfg05(**odrive: Any) -> EmulatorConfig:
    return make_config(family="odrive", stages=[stage("coarse", 0)], odrive={"firmware": "0.5", **odrive})


@pytest.fixture
def rig05(virtual_channel: str) -> Iterator[Rig]:
    rig = Rig(_cfg05(watchdog_timeout_s=0.05), virtual_channel)
    yield rig
    rig.close()


def _vendor_decode(db: Any, frames: list[can.Message]) -> list[tuple[str, dict[str, Any]]]:
    """Every frame as the vendor DBC reads it: (message name, signals with value-table names)."""
    out = []
    for m in frames:
        msg = db.get_message_by_frame_id(m.arbitration_id)
        out.append((msg.name, msg.decode(bytes(m.data))))
    return out


def _send_vendor(rig: Rig, db: Any, name: str, signals: dict[str, Any]) -> None:
    m = db.get_message_by_name(name)
    rig.send(m.frame_id, m.encode(signals))


def _heartbeats(decoded: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    return [s for n, s in decoded if n == "Axis0_Heartbeat"]


def test_bar_emulated_05_axis_decoded_with_the_vendor_0_5_6_dbc(rig05: Rig, db05: Any) -> None:
    boot = _vendor_decode(db05, rig05.service(0))
    assert [n for n, _ in boot] == ["Axis0_Heartbeat", "Axis0_Get_Encoder_Estimates"]
    # a healthy heartbeat as the 0.5.6 firmware sends it: no error, no error flag, trajectory done
    assert boot[0][1] == {"Axis_Error": "NONE", "Axis_State": "IDLE", "Motor_Error_Flag": 0,
                          "Encoder_Error_Flag": 0, "Controller_Error_Flag": 0, "Trajectory_Done_Flag": 1}
    assert boot[1][1] == {"Pos_Estimate": 0.0, "Vel_Estimate": 0.0}

    # arm with frames cantools encodes from the vendor DBC (8 bytes each, as the DBC declares)
    _send_vendor(rig05, db05, "Axis0_Set_Controller_Mode",
                 {"Control_Mode": "TORQUE_CONTROL", "Input_Mode": "PASSTHROUGH"})
    _send_vendor(rig05, db05, "Axis0_Set_Axis_State", {"Axis_Requested_State": "CLOSED_LOOP_CONTROL"})
    for k in range(1, 31):  # fed every ms
        _send_vendor(rig05, db05, "Axis0_Set_Input_Torque", {"Input_Torque": 0.5})
        rig05.service(k * MS)
    assert rig05.emu.bank.plants[0].velocity_mps > 0.0  # the torque moved the stage
    rig05.service(80 * MS)  # 50 ms since the last frame: exactly the watchdog timeout, not yet expired
    assert rig05.emu.odrive[0].axis_state is o.AxisState.CLOSED_LOOP_CONTROL
    assert rig05.service(81 * MS) == []  # 51 ms: expired; the axis disarmed itself (no frame until its heartbeat)
    hb = _heartbeats(_vendor_decode(db05, rig05.service(100 * MS)))  # the 100 ms heartbeat shows it
    assert hb == [{"Axis_Error": "WATCHDOG_TIMER_EXPIRED", "Axis_State": "IDLE", "Motor_Error_Flag": 0,
                   "Encoder_Error_Flag": 0, "Controller_Error_Flag": 0, "Trajectory_Done_Flag": 1}]
    assert db05.decode_message(0x001, o.encode(0, o.Heartbeat05(0x800, o.AxisState.IDLE), firmware=V05)[1],
                               decode_choices=False)["Axis_Error"] == 0x800
    assert rig05.emu.odrive[0].axis_error == 0x800 and rig05.emu.stats["watchdog_timeouts"] == 1
    # the motor itself has no error (Get_Motor_Error by remote frame, as odrive-can / the docs request it)
    rig05.send(0x003, remote=True, dlc=8)
    assert _vendor_decode(db05, rig05.service()) == [("Axis0_Get_Motor_Error", {"Motor_Error": "NONE"})]
    # torque is refused while the error is active
    _send_vendor(rig05, db05, "Axis0_Set_Axis_State", {"Axis_Requested_State": "CLOSED_LOOP_CONTROL"})
    _send_vendor(rig05, db05, "Axis0_Set_Input_Torque", {"Input_Torque": 0.5})
    rig05.service(150 * MS)
    assert rig05.emu.bank.u_v[0] == 0.0

    # Clear_Errors as the vendor DBC encodes it: no data bytes at all
    clear = db05.get_message_by_name("Axis0_Clear_Errors")
    assert clear.length == 0 and clear.encode({}) == b""
    _send_vendor(rig05, db05, "Axis0_Clear_Errors", {})
    hb = _heartbeats(_vendor_decode(db05, rig05.service(200 * MS)))
    assert hb == [{"Axis_Error": "NONE", "Axis_State": "IDLE", "Motor_Error_Flag": 0,
                   "Encoder_Error_Flag": 0, "Controller_Error_Flag": 0, "Trajectory_Done_Flag": 1}]
    assert rig05.emu.stats["rx_malformed"] == 0
    # and the axis arms again
    _send_vendor(rig05, db05, "Axis0_Set_Axis_State", {"Axis_Requested_State": "CLOSED_LOOP_CONTROL"})
    hb = _heartbeats(_vendor_decode(db05, rig05.service(300 * MS)))
    assert [h["Axis_State"] for h in hb] == ["CLOSED_LOOP_CONTROL"] and hb[0]["Axis_Error"] == "NONE"


def test_emulated_05_drive_fault_estop_and_error_requests(virtual_channel: str, db05: Any) -> None:
    rig = Rig(make_config(family="odrive", stages=[stage("coarse", 0)], odrive={"firmware": "0.5"},
                          faults=[{"kind": "drive_fault", "at_cycle": 3}]), virtual_channel)
    try:
        rig.service(0)
        _send_vendor(rig, db05, "Axis0_Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1})
        _send_vendor(rig, db05, "Axis0_Set_Axis_State", {"Axis_Requested_State": 8})
        for _ in range(4):
            _send_vendor(rig, db05, "Axis0_Set_Input_Torque", {"Input_Torque": 0.1})
            rig.service()
        # a gate-driver fault as 0.5.6 reports it: axis MOTOR_FAILED, motor DRV_FAULT, Motor_Error_Flag 1
        hb = _heartbeats(_vendor_decode(db05, rig.service(100 * MS)))
        assert hb == [{"Axis_Error": "MOTOR_FAILED", "Axis_State": "IDLE", "Motor_Error_Flag": 1,
                       "Encoder_Error_Flag": 0, "Controller_Error_Flag": 0, "Trajectory_Done_Flag": 1}]
        rig.send(0x003)  # a data frame with no data is a request too on 0.5.x
        rig.send(0x004, remote=True, dlc=8)
        rig.send(0x01D, remote=True, dlc=8)
        assert _vendor_decode(db05, rig.service()) == [
            ("Axis0_Get_Motor_Error", {"Motor_Error": "DRV_FAULT"}),
            ("Axis0_Get_Encoder_Error", {"Encoder_Error": "NONE"}),
            ("Axis0_Get_Controller_Error", {"Controller_Error": "NONE"}),
        ]
        rig.send(0x018)  # Clear_Errors, no data
        rig.send(0x003, remote=True, dlc=8)
        assert _vendor_decode(db05, rig.service()) == [("Axis0_Get_Motor_Error", {"Motor_Error": "NONE"})]
        # Estop (in the firmware, not in its DBC): ESTOP_REQUESTED 0x4000
        rig.send(*o.encode(0, o.Estop(), firmware=V05))
        hb = _heartbeats(_vendor_decode(db05, rig.service(200 * MS)))
        assert [h["Axis_Error"] for h in hb] == ["ESTOP_REQUESTED"] and rig.emu.odrive[0].axis_error == 0x4000
        # a Heartbeat request is not answered by 0.5.x (the firmware ignores it)
        rig.send(0x001, remote=True, dlc=8)
        assert rig.service() == [] and rig.emu.stats["rx_malformed"] == 0
    finally:
        rig.close()


def test_default_06_emulator_is_unchanged(virtual_channel: str) -> None:
    cfg = make_config(family="odrive", stages=[stage("coarse", 0)], faults=[{"kind": "drive_fault", "at_cycle": 0}])
    rig = Rig(cfg, virtual_channel)
    try:
        assert rig.emu.config.odrive.firmware is V06 and rig.emu.config.odrive.fault_axis_error == 0x20
        frames = rig.service(0)
        # the 0.6.x heartbeat as before: DRV_FAULT 0x20 (the default drive fault), IDLE, trajectory_done
        assert (frames[0].arbitration_id, bytes(frames[0].data)) == (0x001, bytes.fromhex("2000000001000100"))
    finally:
        rig.close()


# ---------------------------------------------------------------------------------------------
# our driver (the master) against the 0.5.x emulator
# ---------------------------------------------------------------------------------------------


def _emulator05(channel: str) -> Emulator:
    cfg, scaling = load_emulator_config(ROOT / "configs" / "emulator-odrive.yaml")
    cfg = dataclasses.replace(cfg, odrive=dataclasses.replace(
        cfg.odrive, firmware=V05, watchdog_timeout_s=0.1, heartbeat_period_s=0.02))
    emu = Emulator.open(cfg, scaling, interface="virtual", channel=channel)
    emu.start_background()
    return emu


@pytest.fixture
def odrive05(virtual_channel: str) -> Iterator[tuple[Emulator, DriveGroup, can.BusABC]]:
    emu = _emulator05(virtual_channel)
    sniffer = can.Bus(interface="virtual", channel=virtual_channel)
    cfg = DrivesConfig(
        protocol=DriveProtocol.ODRIVE,
        axes=tuple(AxisDriveConfig(name=s.name, node_id=s.node_id) for s in emu.config.stages),
        interface=Interface.VIRTUAL,
        channel=virtual_channel,
        odrive_firmware=V05,
    )
    group = build_drive_group(cfg)
    yield emu, group, sniffer
    group.disable()
    group.close()
    sniffer.shutdown()
    emu.stop_background()
    emu.close()


def _wait_all(group: DriveGroup, state: DriveState, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(d.state is state for d in group.drives) and time.monotonic() < deadline:
        group.transport.poll()
    assert [d.state for d in group.drives] == [state] * len(group.drives), [d.fault_reason for d in group.drives]


def test_driver_against_the_05_emulator(odrive05: tuple[Emulator, DriveGroup, can.BusABC], db05: Any) -> None:
    emu, group, sniffer = odrive05
    group.configure()
    group.enable(3.0)
    assert [d.state for d in group.drives] == [DriveState.ENABLED] * 2
    hb = group.drives[0].heartbeat
    assert hb == o.Heartbeat05(0, o.AxisState.CLOSED_LOOP_CONTROL, False, False, False, True)
    y0 = [d.read().position_m for d in group.drives]
    for _ in range(200):
        now = time.monotonic_ns()
        seqs = group.sequences()
        for d in group.drives:
            d.write(1.0, now)
        group.transport.receive_until(now + 10**9, group.all_fresh(seqs))
        group.supervise(time.monotonic_ns())
    y1 = [d.read().position_m for d in group.drives]
    assert all(b - a > 1e-6 for a, b in zip(y0, y1, strict=True))  # positive torque moved both stages
    assert not group.any_fault and group.transport.stats.decode_errors == 0

    time.sleep(0.4)  # the master stops commanding: the 0.5.x watchdog disarms both axes
    _wait_all(group, DriveState.FAULT)
    for d in group.drives:
        assert d.fault_reason == (f"{d.name} (ODrive node {d.node_id}, firmware 0.5.x): axis error 0x00000800 "
                                  "(WATCHDOG_TIMER_EXPIRED) in IDLE (error flags motor 0, encoder 0, controller 0)")
    with pytest.raises(DriveFault, match=r"faulted .*0x00000800 \(WATCHDOG_TIMER_EXPIRED\).*not cleared"):
        group.drives[0].enable(1.0)

    while sniffer.recv(timeout=0) is not None:  # from here on: what the master sends to clear
        pass
    for d in group.drives:
        d.clear_fault(1.0)
    assert [d.state for d in group.drives] == [DriveState.DISABLED] * 2
    clears = []
    while (m := sniffer.recv(timeout=0)) is not None:
        if m.arbitration_id & o.CMD_MASK == o.CommandId.CLEAR_ERRORS:
            clears.append(m)
    assert [(m.arbitration_id, m.dlc, bytes(m.data)) for m in clears] == [(0x018, 0, b""), (0x038, 0, b"")]
    assert db05.decode_message(0x018, bytes(clears[0].data)) == {}  # the vendor's Clear_Errors
    assert all(a.axis_error == 0 for a in emu.odrive)
    group.enable(3.0)
    assert [d.state for d in group.drives] == [DriveState.ENABLED] * 2


# ---------------------------------------------------------------------------------------------
# an independent client: odrive-can 1.x (ROX Automation; speaks 0.5.6 with ODrive's DBC)
# ---------------------------------------------------------------------------------------------


def test_odrive_can_client_against_the_05_emulator(virtual_channel: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import odrive_can  # the `test` extra: odrive-can>=1.4,<2 (1.x speaks 0.5.6; 2.x is for 0.6.x boards)
    import odrive_can.odrive
    from odrive_can.odrive import DriveError as ClientDriveError

    def no_bus_of_its_own() -> None:  # without a bus (and with CI=true) it would open UDP multicast
        raise AssertionError("odrive-can tried to open a bus of its own")

    monkeypatch.setattr(odrive_can.odrive, "get_can_bus", no_bus_of_its_own)

    cfg = make_config(family="odrive", stages=[stage("coarse", 0)],
                      odrive={"firmware": "0.5", "watchdog_timeout_s": 0.3, "heartbeat_period_s": 0.02,
                              "encoder_period_s": 0.01})  # (odrive-can polls the state every 0.1 s)
    emu = Emulator.open(cfg, cfg.resolve_scaling(), interface="virtual", channel=virtual_channel)
    emu.start_background()
    client_bus = can.Bus(interface="virtual", channel=virtual_channel)

    async def session() -> dict[str, Any]:
        drv = odrive_can.ODriveCAN(axis_id=0, can_bus=client_bus)
        seen: dict[str, Any] = {}
        await drv.start()  # waits for the first heartbeat
        drv.check_errors()  # raises unless Axis_Error reads "NONE" with the vendor DBC
        seen["start"] = str(drv.axis_state)
        drv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
        await drv.set_axis_state("CLOSED_LOOP_CONTROL")  # waits for the heartbeat to show it
        for _ in range(50):
            drv.set_input_torque(0.5)
            await asyncio.sleep(0.002)
        seen["motor_error"] = str((await drv.get_motor_error())["Motor_Error"])
        seen["encoder_error"] = str((await drv.get_encoder_error())["Encoder_Error"])
        await asyncio.sleep(0.6)  # stop commanding: the watchdog expires
        await drv.wait_for_heartbeat()
        try:
            drv.check_errors()
        except ClientDriveError as exc:
            seen["fault"] = str(exc)
        seen["after_fault"] = str(drv.axis_state)
        drv.clear_errors()  # the client's Clear_Errors, from the same DBC: no data
        await asyncio.sleep(0.05)
        await drv.wait_for_heartbeat()
        drv.check_errors()
        seen["cleared"] = True
        drv.stop()
        return seen

    try:
        seen = asyncio.run(asyncio.wait_for(session(), 10.0))
    finally:
        emu.stop_background()
        emu.close()
        client_bus.shutdown()
    assert seen == {"start": "IDLE", "motor_error": "NONE", "encoder_error": "NONE",
                    "fault": "Axis Error: WATCHDOG_TIMER_EXPIRED", "after_fault": "IDLE", "cleared": True}
    assert emu.stats["watchdog_timeouts"] == 1 and emu.stats["rx_malformed"] == 0
    assert emu.bank.plants[0].position_m > 0.0  # the client's torque moved the stage


# ---------------------------------------------------------------------------------------------
# config keys
# ---------------------------------------------------------------------------------------------

AXES = [{"name": "coarse", "node_id": 0}]


@pytest.mark.parametrize(("value", "want"), [("0.5", V05), (0.5, V05), ("0.6", V06), (0.6, V06), ("v0_5", V05)])
def test_drives_odrive_firmware_key(value: Any, want: OdriveFirmware) -> None:
    cfg = build(DrivesConfig, {"protocol": "odrive", "axes": AXES, "odrive_firmware": value}, prefix="drives")
    assert cfg.odrive_firmware is want


def test_drives_odrive_firmware_default_and_bad_value() -> None:
    assert build(DrivesConfig, {"protocol": "odrive", "axes": AXES}).odrive_firmware is V06
    with pytest.raises(ConfigError, match=r"drives\.odrive_firmware: got '0\.7', expected one of '0\.5', '0\.6'"):
        build(DrivesConfig, {"protocol": "odrive", "axes": AXES, "odrive_firmware": "0.7"}, prefix="drives")
    with pytest.raises(ConfigError, match=r"drives\.odrive_firmware: got 5, expected one of"):
        build(DrivesConfig, {"protocol": "odrive", "axes": AXES, "odrive_firmware": 5}, prefix="drives")


def test_emulator_odrive_firmware_key() -> None:
    cfg = build(EmulatorConfig, {"family": "odrive", "stages": [stage("coarse", 0)], "odrive": {"firmware": "0.5"}})
    assert cfg.odrive.firmware is V05 and cfg.odrive.fault_axis_error == int(AxisError05.MOTOR_FAILED)
    assert build(EmulatorConfig, {"family": "odrive", "stages": [stage("coarse", 0)]}).odrive.firmware is V06
    with pytest.raises(ConfigError, match=r"odrive\.firmware: got '5\.0', expected one of '0\.5', '0\.6'"):
        build(EmulatorConfig, {"family": "odrive", "stages": [stage("coarse", 0)], "odrive": {"firmware": "5.0"}})
    with pytest.raises(ConfigError, match=r"odrive\.axis_error_on_fault: got 0"):
        build(EmulatorConfig, {"family": "odrive", "stages": [stage("coarse", 0)],
                               "odrive": {"axis_error_on_fault": 0}})


def test_daemon_config_refuses_an_emulator_of_another_firmware(tmp_path: Path) -> None:
    import yaml

    from rmtc_hil.config.system import load_system

    daemon = yaml.safe_load((ROOT / "configs" / "vcan-daemon-odrive.yaml").read_text())
    emulator = yaml.safe_load((ROOT / "configs" / "vcan-emulator-odrive.yaml").read_text())
    emulator.setdefault("odrive", {})["firmware"] = "0.5"
    emulator["scaling_table"] = str(DRIVERS / "scaling.yaml")
    for derived in ("period_s", "bus"):  # a daemon config's emulator takes these from loop/drives
        emulator.pop(derived, None)
    daemon["emulator"] = emulator
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(daemon))
    with pytest.raises(ConfigError, match=r"daemon\.yaml: emulator: odrive\.firmware '0\.5' differs from "
                                          r"drives\.odrive_firmware '0\.6'"):
        load_system(path)
    daemon["drives"]["odrive_firmware"] = "0.5"
    path.write_text(yaml.safe_dump(daemon))
    cfg = load_system(path)
    assert isinstance(cfg, SystemConfig) and cfg.drives.odrive_firmware is V05
    assert cfg.emulator is not None and cfg.emulator.odrive.firmware is V05


def test_emulated_06_axis_decoded_with_the_vendor_0_6_10_dbc(virtual_channel: str, db06: Any) -> None:
    """The default (0.6.x) emulator, read with ODrive's 0.6.10 DBC: the same story in 0.6.x terms."""
    rig = Rig(make_config(family="odrive", stages=[stage("coarse", 0)], odrive={"watchdog_timeout_s": 0.05}),
              virtual_channel)
    try:
        boot = _vendor_decode(db06, rig.service(0))
        assert boot[0] == ("Axis0_Heartbeat", {"Axis_Error": "NONE", "Axis_State": "IDLE",
                                               "Procedure_Result": "SUCCESS", "Trajectory_Done_Flag": 1})
        _send_vendor(rig, db06, "Axis0_Set_Controller_Mode", {"Control_Mode": "TORQUE_CONTROL", "Input_Mode": 1})
        _send_vendor(rig, db06, "Axis0_Set_Axis_State", {"Axis_Requested_State": "CLOSED_LOOP_CONTROL"})
        _send_vendor(rig, db06, "Axis0_Set_Input_Torque", {"Input_Torque": 0.5})
        rig.service(MS)
        rig.service(52 * MS)  # > 50 ms without a frame
        hb = _heartbeats(_vendor_decode(db06, rig.service(100 * MS)))
        assert hb == [{"Axis_Error": "WATCHDOG_TIMER_EXPIRED", "Axis_State": "IDLE", "Procedure_Result": "SUCCESS",
                       "Trajectory_Done_Flag": 1}]
        rig.send(0x003, remote=True, dlc=8)
        assert _vendor_decode(db06, rig.service()) == [
            ("Axis0_Get_Error", {"Active_Errors": "WATCHDOG_TIMER_EXPIRED", "Disarm_Reason": "WATCHDOG_TIMER_EXPIRED"})]
        _send_vendor(rig, db06, "Axis0_Clear_Errors", {"Identify": 0})  # one byte in 0.6.x
        hb = _heartbeats(_vendor_decode(db06, rig.service(200 * MS)))
        assert [h["Axis_Error"] for h in hb] == ["NONE"] and rig.emu.stats["rx_malformed"] == 0
        rig.send(0x018)  # a 0-byte Clear_Errors is malformed for 0.6.x
        rig.service()
        assert rig.emu.stats["rx_malformed"] == 1
    finally:
        rig.close()

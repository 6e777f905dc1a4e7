"""ODrive "CAN Simple" codec for firmware 0.5.x and 0.6.x: bytes in, values out.

Pure: no python-can. This module is the one place where ODrive command ids, payload layouts and error
bits live, one table per firmware version (:data:`FIRMWARE`) for what differs between them.

Firmware versions (:class:`OdriveFirmware`). ``V0_6`` (the default everywhere): ODrive Pro / S1 /
Micro. ``V0_5``: ODrive v3.x boards (v3.6), whose last firmware is 0.5.6. Every encode/decode function
takes ``firmware=`` (keyword; default 0.6, so 0.6 callers are unchanged, bit for bit).

Sources. 0.5.x: ODrive's DBC ``drivers/odrive/odrive-cansimple-0.5.6.dbc`` (odriverobotics/ODrive
``tools/odrive-cansimple.dbc`` at tag fw-v0.5.6) and, where it is wrong, the firmware at the same tag
(``Firmware/communication/can/can_simple.cpp``, ``Firmware/odrive-interface.yaml``); docs/can-protocol.rst
and docs/figures/can-protocol.csv of that tag. 0.6.x: ODrive's DBC ``drivers/odrive/odrive-cansimple-0.6.10.dbc``
and the message definitions generated from it (odriverobotics/ros_odrive
odrive_base/include/can_simple_messages.hpp). drivers/odrive/README.md records the provenance. Arbitration
id = node_id << 5 | cmd_id (11 bit, node id 0..63); all multibyte values little endian; float32 positions
in turns, velocities in turns/s, torques in N·m.

What differs (the per-version table, :class:`FirmwareSpec`), 0.5.x vs 0.6.x:

- Heartbeat (0x01) bytes 5..7. 0.5.x (:class:`Heartbeat05`): Motor_Error_Flag, Encoder_Error_Flag,
  Controller_Error_Flag (bit 0 of bytes 5, 6, 7), Trajectory_Done_Flag (byte 7 bit 7). 0.6.x
  (:class:`Heartbeat`): Procedure_Result u8 (byte 5), Trajectory_Done_Flag (byte 6 bit 0).
- Axis_Error bits: :class:`AxisError05` (ODrive.Axis.Error) vs :class:`OdriveError` (ODrive.Error); the
  watchdog error is AxisError05.WATCHDOG_TIMER_EXPIRED = 0x800 vs OdriveError.WATCHDOG_TIMER_EXPIRED =
  0x01000000 (:attr:`FirmwareSpec.watchdog_error`).
- 0x03: Get_Motor_Error, ``motor.error`` u64 (:class:`MotorErrorReport`) vs Get_Error, active_errors u32 +
  disarm_reason u32 (:class:`Error`). 0x04 Get_Encoder_Error and 0x1D Get_Controller_Error exist in 0.5.x
  only (0.6.x: RxSdo, Get_Powers, not in our table); 0x1C is Get_Torques in 0.6.x only (0.5.x:
  Get_ADC_Voltage, not in our table).
- 0x18 Clear_Errors: no data in 0.5.x (DLC 0; the firmware ignores any data), Identify u8 in 0.6.x (DLC 1).
- A Get_* request: a remote frame; 0.5.x also answers a data frame with no data.

The same in both: Estop 0x02, Set_Axis_State 0x07, Get_Encoder_Estimates 0x09, Set_Controller_Mode
0x0B, Set_Input_Torque 0x0E, and the AxisState / ControlMode / InputMode values (0.5.x has no states 5
and 14). Firmware 0.5.6 sends ``motor.error`` as 64 bits although its DBC declares 32: we follow the
firmware (drivers/odrive/README.md lists the DBC's issues). A healthy 0.5.6 axis sends every error flag 0
and Trajectory_Done_Flag 1 (byte 7 = 0x80); a 0.6.x heartbeat read with the 0.5.6 layout would show
Encoder_Error_Flag = 1 (0.6.x's trajectory_done bit): the reason the version must be configured.

Frame lengths. We send each command with the length its signals occupy (Set_Input_Torque and
Set_Axis_State 4 bytes, Clear_Errors 1 on 0.6.x and 0 on 0.5.x, Estop 0, the others 8); for 0.6.x this
matches drivers/odrive/odrive-cansimple.dbc (our subset). ODrive's own DBCs declare most messages 8
bytes long, so a decoder accepts any DLC from that minimum up to 8 and ignores the padding; shorter
frames (or > 8) raise FrameLengthError.

Remote frames (RTR). On ODrive the Get_* messages are call and response: the host sends a remote
frame with the message's arbitration id and no data, the axis answers with a data frame with the
same id. :func:`encode_request` returns (arbitration id, dlc) for such a request; the transport sends
it with ``is_remote_frame=True``. :func:`decode` with ``is_remote=True`` returns a
:class:`RemoteRequest` (what an emulated axis must answer). Heartbeat and Get_Encoder_Estimates are
also sent cyclically by the axis (``heartbeat_msg_rate_ms``, ``encoder_msg_rate_ms``; 0.5.x:
``heartbeat_rate_ms``, ``encoder_rate_ms``), which is how the 1 kHz loop reads them: the emulator sends
them on its cycle, no RTR on the cyclic path.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum, IntEnum, IntFlag

from rmtc_hil.errors import FrameLengthError, UnknownFrameError, ValueRangeError

# ---------------------------------------------------------------------------------------------
# Wire constants (the one table, per firmware version where they differ)
# ---------------------------------------------------------------------------------------------

NODE_ID_MIN = 0
NODE_ID_MAX = 0x3F
CMD_BITS = 5
CMD_MASK = 0x1F
MAX_ARBITRATION_ID = 0x7FF
FLOAT32_MAX = 3.4028234663852886e38


class OdriveFirmware(Enum):
    """Which CAN Simple an axis speaks: its firmware's minor version (YAML ``"0.5"`` / ``"0.6"``)."""

    V0_5 = "0.5"  #: ODrive v3.x boards (v3.6: last firmware 0.5.6)
    V0_6 = "0.6"  #: ODrive Pro / S1 / Micro

    @property
    def label(self) -> str:
        """'0.5.x' / '0.6.x', for messages."""
        return f"{self.value}.x"


class CommandId(IntEnum):
    """CAN Simple command ids (the low 5 bits of the arbitration id) that this codec handles.

    The union over the firmware versions; which of them a version has, and what they mean there, is
    its table (:attr:`FirmwareSpec.messages`). ``GET_MOTOR_ERROR`` is 0x03 under its 0.5.x name (an
    alias: ``CommandId(3)`` is ``GET_ERROR``).
    """

    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03  #: 0.6.x Get_Error
    GET_MOTOR_ERROR = 0x03  #: 0.5.x Get_Motor_Error (alias of GET_ERROR)
    GET_ENCODER_ERROR = 0x04  #: 0.5.x only
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_TORQUE = 0x0E
    CLEAR_ERRORS = 0x18
    GET_TORQUES = 0x1C  #: 0.6.x only (0.5.x: Get_ADC_Voltage)
    GET_CONTROLLER_ERROR = 0x1D  #: 0.5.x only


class AxisState(IntEnum):
    """ODrive.Axis.AxisState (0.5.x has neither 5 nor 14)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(IntEnum):
    """ODrive.Controller.ControlMode."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    """ODrive.Controller.InputMode."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class OdriveError(IntFlag):
    """ODrive.Error bits (firmware 0.6.x; heartbeat axis_error and Get_Error active_errors).

    The one table of these bits: the drive objects name them in fault reasons, the emulator raises them.
    """

    INITIALIZING = 0x00000001
    SYSTEM_LEVEL = 0x00000002
    TIMING_ERROR = 0x00000004
    MISSING_ESTIMATE = 0x00000008
    BAD_CONFIG = 0x00000010
    DRV_FAULT = 0x00000020
    MISSING_INPUT = 0x00000040
    DC_BUS_OVER_VOLTAGE = 0x00000100
    DC_BUS_UNDER_VOLTAGE = 0x00000200
    DC_BUS_OVER_CURRENT = 0x00000400
    DC_BUS_OVER_REGEN_CURRENT = 0x00000800
    CURRENT_LIMIT_VIOLATION = 0x00001000
    MOTOR_OVER_TEMP = 0x00002000
    INVERTER_OVER_TEMP = 0x00004000
    VELOCITY_LIMIT_VIOLATION = 0x00008000
    POSITION_LIMIT_VIOLATION = 0x00010000
    WATCHDOG_TIMER_EXPIRED = 0x01000000
    ESTOP_REQUESTED = 0x02000000
    SPINOUT_DETECTED = 0x04000000
    BRAKE_RESISTOR_DISARMED = 0x08000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class AxisError05(IntFlag):
    """ODrive.Axis.Error bits (firmware 0.5.x; heartbeat Axis_Error): odrive-interface.yaml at fw-v0.5.6,
    the same values as the Axis_Error value table of its DBC."""

    INVALID_STATE = 0x00000001
    MOTOR_FAILED = 0x00000040  #: see Get_Motor_Error
    SENSORLESS_ESTIMATOR_FAILED = 0x00000080
    ENCODER_FAILED = 0x00000100  #: see Get_Encoder_Error
    CONTROLLER_FAILED = 0x00000200  #: see Get_Controller_Error
    WATCHDOG_TIMER_EXPIRED = 0x00000800
    MIN_ENDSTOP_PRESSED = 0x00001000
    MAX_ENDSTOP_PRESSED = 0x00002000
    ESTOP_REQUESTED = 0x00004000
    HOMING_WITHOUT_ENDSTOP = 0x00020000
    OVER_TEMP = 0x00040000
    UNKNOWN_POSITION = 0x00080000


class MotorError05(IntFlag):
    """ODrive.Motor.Error bits (firmware 0.5.x; Get_Motor_Error, 64 bits on the wire)."""

    PHASE_RESISTANCE_OUT_OF_RANGE = 0x1
    PHASE_INDUCTANCE_OUT_OF_RANGE = 0x2
    DRV_FAULT = 0x8
    CONTROL_DEADLINE_MISSED = 0x10
    MODULATION_MAGNITUDE = 0x80
    CURRENT_SENSE_SATURATION = 0x400
    CURRENT_LIMIT_VIOLATION = 0x1000
    MODULATION_IS_NAN = 0x10000
    MOTOR_THERMISTOR_OVER_TEMP = 0x20000
    FET_THERMISTOR_OVER_TEMP = 0x40000
    TIMER_UPDATE_MISSED = 0x80000
    CURRENT_MEASUREMENT_UNAVAILABLE = 0x100000
    CONTROLLER_FAILED = 0x200000
    I_BUS_OUT_OF_RANGE = 0x400000
    BRAKE_RESISTOR_DISARMED = 0x800000
    SYSTEM_LEVEL = 0x1000000
    BAD_TIMING = 0x2000000
    UNKNOWN_PHASE_ESTIMATE = 0x4000000
    UNKNOWN_PHASE_VEL = 0x8000000
    UNKNOWN_TORQUE = 0x10000000
    UNKNOWN_CURRENT_COMMAND = 0x20000000
    UNKNOWN_CURRENT_MEASUREMENT = 0x40000000
    UNKNOWN_VBUS_VOLTAGE = 0x80000000
    UNKNOWN_VOLTAGE_COMMAND = 0x100000000
    UNKNOWN_GAINS = 0x200000000
    CONTROLLER_INITIALIZING = 0x400000000
    UNBALANCED_PHASES = 0x800000000


class EncoderError05(IntFlag):
    """ODrive.Encoder.Error bits (firmware 0.5.x; Get_Encoder_Error)."""

    UNSTABLE_GAIN = 0x1
    CPR_POLEPAIRS_MISMATCH = 0x2
    NO_RESPONSE = 0x4
    UNSUPPORTED_ENCODER_MODE = 0x8
    ILLEGAL_HALL_STATE = 0x10
    INDEX_NOT_FOUND_YET = 0x20
    ABS_SPI_TIMEOUT = 0x40
    ABS_SPI_COM_FAIL = 0x80
    ABS_SPI_NOT_READY = 0x100
    HALL_NOT_CALIBRATED_YET = 0x200


class ControllerError05(IntFlag):
    """ODrive.Controller.Error bits (firmware 0.5.x; Get_Controller_Error)."""

    OVERSPEED = 0x1
    INVALID_INPUT_MODE = 0x2
    UNSTABLE_GAIN = 0x4
    INVALID_MIRROR_AXIS = 0x8
    INVALID_LOAD_ENCODER = 0x10
    INVALID_ESTIMATE = 0x20
    INVALID_CIRCULAR_RANGE = 0x40
    SPINOUT_DETECTED = 0x80


def error_text(bits: int, flags: type[IntFlag], width: int = 8) -> str:
    """'0x00000800 (WATCHDOG_TIMER_EXPIRED)': a bit field named with ``flags`` (unknown bits shown)."""
    names = [e.name or "?" for e in flags if bits & e.value]
    unknown = bits & ~sum(e.value for e in flags)
    if unknown:
        names.append(f"unknown 0x{unknown:X}")
    return f"0x{bits:0{width}X} ({', '.join(names) or 'none'})"


class ProcedureResult(IntEnum):
    """ODrive.ProcedureResult (0.6.x heartbeat byte 5). Decoded heartbeats carry the raw int."""

    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    NO_RESPONSE = 4
    POLE_PAIR_CPR_MISMATCH = 5
    PHASE_RESISTANCE_OUT_OF_RANGE = 6
    PHASE_INDUCTANCE_OUT_OF_RANGE = 7
    UNBALANCED_PHASES = 8
    INVALID_MOTOR_TYPE = 9
    ILLEGAL_HALL_STATE = 10
    TIMEOUT = 11
    HOMING_WITHOUT_ENDSTOP = 12
    INVALID_STATE = 13
    NOT_CALIBRATED = 14
    NOT_CONVERGING = 15


_HEARTBEAT = struct.Struct("<IBBB")  # axis_error, axis_state, procedure_result, trajectory_done (+1 pad)
_HEARTBEAT05 = struct.Struct("<IBBBB")  # axis_error, axis_state, motor flag, encoder flag, controller|traj
_U32 = struct.Struct("<I")
_U32X2 = struct.Struct("<II")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F32X2 = struct.Struct("<ff")
_U8 = struct.Struct("<B")
_FLAG = 0x01  #: 0.5.x heartbeat: an error flag is bit 0 of its byte (the firmware writes 0 or 1)
_TRAJ_DONE_05 = 0x80  #: 0.5.x heartbeat byte 7 bit 7 (DBC start bit 63; firmware ``trajectory_done_ << 7``)


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One row of the table: command, DBC name, the DLC we send, who sends it, RTR-requestable."""

    cmd: CommandId
    name: str
    dlc: int
    sender: str  # "axis" or "host"
    rtr: bool  # Get_* messages the host may request by remote frame


def _table(*specs: MessageSpec) -> dict[CommandId, MessageSpec]:
    return {s.cmd: s for s in specs}


#: the same in both versions (and in the same place of both tables): the axis state, the controller
#: mode and the two cyclic messages
_COMMON_MESSAGES = (
    MessageSpec(CommandId.SET_AXIS_STATE, "Set_Axis_State", 4, "host", False),
    MessageSpec(CommandId.GET_ENCODER_ESTIMATES, "Get_Encoder_Estimates", 8, "axis", True),
    MessageSpec(CommandId.SET_CONTROLLER_MODE, "Set_Controller_Mode", 8, "host", False),
    MessageSpec(CommandId.SET_INPUT_TORQUE, "Set_Input_Torque", 4, "host", False),
)

#: firmware 0.6.x (drivers/odrive/odrive-cansimple-0.6.10.dbc; DLC = the bytes the signals occupy)
MESSAGES: dict[CommandId, MessageSpec] = _table(
    MessageSpec(CommandId.HEARTBEAT, "Heartbeat", 8, "axis", True),
    MessageSpec(CommandId.ESTOP, "Estop", 0, "host", False),
    MessageSpec(CommandId.GET_ERROR, "Get_Error", 8, "axis", True),
    *_COMMON_MESSAGES,
    MessageSpec(CommandId.CLEAR_ERRORS, "Clear_Errors", 1, "host", False),
    MessageSpec(CommandId.GET_TORQUES, "Get_Torques", 8, "axis", True),
)

#: firmware 0.5.x (drivers/odrive/odrive-cansimple-0.5.6.dbc, and the firmware where the DBC is silent:
#: Estop is handled by the firmware but not in its DBC; Get_Motor_Error is 64 bits there; the firmware
#: does not answer a Heartbeat request)
MESSAGES_05: dict[CommandId, MessageSpec] = _table(
    MessageSpec(CommandId.HEARTBEAT, "Heartbeat", 8, "axis", False),
    MessageSpec(CommandId.ESTOP, "Estop", 0, "host", False),
    MessageSpec(CommandId.GET_MOTOR_ERROR, "Get_Motor_Error", 8, "axis", True),
    MessageSpec(CommandId.GET_ENCODER_ERROR, "Get_Encoder_Error", 8, "axis", True),
    *_COMMON_MESSAGES,
    MessageSpec(CommandId.CLEAR_ERRORS, "Clear_Errors", 0, "host", False),
    MessageSpec(CommandId.GET_CONTROLLER_ERROR, "Get_Controller_Error", 8, "axis", True),
)
_DLC_MAX = 8


@dataclass(frozen=True, slots=True)
class FirmwareSpec:
    """What differs between firmware versions: one instance per version, in :data:`FIRMWARE`."""

    firmware: OdriveFirmware
    dbc: str  #: the vendor's DBC this table follows, in drivers/odrive/
    messages: Mapping[CommandId, MessageSpec]
    axis_error: type[IntFlag]  #: the bits of the heartbeat's Axis_Error
    axis_error_name: str  #: their name in the vendor's API
    watchdog_error: int  #: the Axis_Error bit of an expired watchdog
    estop_error: int  #: the Axis_Error bit an Estop message sets
    drive_fault_error: int  #: the Axis_Error bit of a power-stage (gate driver) fault
    empty_frame_requests: bool  #: a Get_* data frame with no data is a request, as a remote frame is

    @property
    def label(self) -> str:
        return self.firmware.label


FIRMWARE: dict[OdriveFirmware, FirmwareSpec] = {
    OdriveFirmware.V0_6: FirmwareSpec(
        OdriveFirmware.V0_6, "odrive-cansimple-0.6.10.dbc", MESSAGES, OdriveError, "ODrive.Error",
        int(OdriveError.WATCHDOG_TIMER_EXPIRED), int(OdriveError.ESTOP_REQUESTED), int(OdriveError.DRV_FAULT),
        False,
    ),
    OdriveFirmware.V0_5: FirmwareSpec(
        OdriveFirmware.V0_5, "odrive-cansimple-0.5.6.dbc", MESSAGES_05, AxisError05, "ODrive.Axis.Error",
        int(AxisError05.WATCHDOG_TIMER_EXPIRED), int(AxisError05.ESTOP_REQUESTED), int(AxisError05.MOTOR_FAILED),
        True,
    ),
}


def firmware_spec(firmware: OdriveFirmware) -> FirmwareSpec:
    """The table of ``firmware``; ValueRangeError naming the versions for anything else."""
    spec = FIRMWARE.get(firmware) if isinstance(firmware, OdriveFirmware) else None
    if spec is None:
        have = ", ".join(repr(f.value) for f in OdriveFirmware)
        raise ValueRangeError(f"ODrive firmware {firmware!r} is not one of {have} (an OdriveFirmware)")
    return spec


def odrive_error_text(bits: int, firmware: OdriveFirmware = OdriveFirmware.V0_6) -> str:
    """'0x01000000 (WATCHDOG_TIMER_EXPIRED)' for a heartbeat Axis_Error (0.6.x: also Get_Error
    active_errors), named with the bits of ``firmware`` (0.5.x: '0x00000800 (WATCHDOG_TIMER_EXPIRED)')."""
    return error_text(bits, firmware_spec(firmware).axis_error)


# ---------------------------------------------------------------------------------------------
# Arbitration ids
# ---------------------------------------------------------------------------------------------


def check_node_id(node_id: int) -> int:
    if not isinstance(node_id, int) or isinstance(node_id, bool) or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ValueRangeError(f"ODrive node id {node_id!r} outside {NODE_ID_MIN}..{NODE_ID_MAX}")
    return node_id


def arbitration_id(node_id: int, cmd: CommandId) -> int:
    """node_id << 5 | cmd (ODrive docs: axis 0x01, command 0x0C -> 0x2C)."""
    return (check_node_id(node_id) << CMD_BITS) | int(CommandId(cmd))


def split_arbitration_id(arb_id: int, *, firmware: OdriveFirmware = OdriveFirmware.V0_6) -> tuple[int, CommandId]:
    """(node id, command) of an 11-bit arbitration id; UnknownFrameError if not in the version's table."""
    if not isinstance(arb_id, int) or not 0 <= arb_id <= MAX_ARBITRATION_ID:
        raise UnknownFrameError(f"arbitration id {arb_id!r} is not an 11-bit identifier")
    table = _CMD_BY_INT[firmware_spec(firmware).firmware]
    cmd = table.get(arb_id & CMD_MASK)
    if cmd is None:
        raise UnknownFrameError(
            f"arbitration id 0x{arb_id:03X}: command 0x{arb_id & CMD_MASK:02X} not in the ODrive "
            f"{firmware.label} table"
        )
    return arb_id >> CMD_BITS, cmd


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Heartbeat (0x01) of firmware 0.6.x."""

    axis_error: int
    axis_state: AxisState
    procedure_result: int
    trajectory_done: bool

    @property
    def detail(self) -> str:
        """What the heartbeat says besides error and state, for messages."""
        return f"procedure_result {self.procedure_result}"


@dataclass(frozen=True, slots=True)
class Heartbeat05:
    """Heartbeat (0x01) of firmware 0.5.x: the error flags say ``motor.error``, ``encoder.error``,
    ``controller.error`` != 0 (read them with Get_Motor_Error / Get_Encoder_Error / Get_Controller_Error)."""

    axis_error: int
    axis_state: AxisState
    motor_error_flag: bool = False
    encoder_error_flag: bool = False
    controller_error_flag: bool = False
    trajectory_done: bool = True

    @property
    def detail(self) -> str:
        """What the heartbeat says besides error and state, for messages."""
        return (f"error flags motor {int(self.motor_error_flag)}, encoder {int(self.encoder_error_flag)}, "
                f"controller {int(self.controller_error_flag)}")


AnyHeartbeat = Heartbeat | Heartbeat05


@dataclass(frozen=True, slots=True)
class Estop:
    pass


@dataclass(frozen=True, slots=True)
class Error:
    """Get_Error (0x03, 0.6.x): active_errors and disarm_reason bit fields."""

    active_errors: int
    disarm_reason: int


@dataclass(frozen=True, slots=True)
class MotorErrorReport:
    """Get_Motor_Error (0x03, 0.5.x): ``motor.error`` (:class:`MotorError05` bits, u64)."""

    motor_error: int


@dataclass(frozen=True, slots=True)
class EncoderErrorReport:
    """Get_Encoder_Error (0x04, 0.5.x): ``encoder.error`` (:class:`EncoderError05` bits, u32)."""

    encoder_error: int


@dataclass(frozen=True, slots=True)
class ControllerErrorReport:
    """Get_Controller_Error (0x1D, 0.5.x): ``controller.error`` (:class:`ControllerError05` bits, u32)."""

    controller_error: int


@dataclass(frozen=True, slots=True)
class SetAxisState:
    requested_state: AxisState


@dataclass(frozen=True, slots=True)
class EncoderEstimates:
    pos_turns: float
    vel_turns_s: float


@dataclass(frozen=True, slots=True)
class SetControllerMode:
    control_mode: ControlMode
    input_mode: InputMode


@dataclass(frozen=True, slots=True)
class SetInputTorque:
    torque_nm: float


@dataclass(frozen=True, slots=True)
class ClearErrors:
    """Clear_Errors (0x18). ``identify`` (blink the LED) is 0.6.x only: 0.5.x sends no data."""

    identify: bool = False


@dataclass(frozen=True, slots=True)
class Torques:
    """Get_Torques (0x1C, 0.6.x)."""

    torque_target_nm: float
    torque_estimate_nm: float


@dataclass(frozen=True, slots=True)
class RemoteRequest:
    """A remote (RTR) frame: the host asks an axis for message ``cmd``."""

    cmd: CommandId
    dlc: int


OdriveMessage = (
    Heartbeat
    | Heartbeat05
    | Estop
    | Error
    | MotorErrorReport
    | EncoderErrorReport
    | ControllerErrorReport
    | SetAxisState
    | EncoderEstimates
    | SetControllerMode
    | SetInputTorque
    | ClearErrors
    | Torques
    | RemoteRequest
)

_COMMON_CMD_OF: dict[type, CommandId] = {
    Estop: CommandId.ESTOP,
    SetAxisState: CommandId.SET_AXIS_STATE,
    EncoderEstimates: CommandId.GET_ENCODER_ESTIMATES,
    SetControllerMode: CommandId.SET_CONTROLLER_MODE,
    SetInputTorque: CommandId.SET_INPUT_TORQUE,
    ClearErrors: CommandId.CLEAR_ERRORS,
}
#: the message classes of each version, and their command
_CMD_OF: dict[OdriveFirmware, dict[type, CommandId]] = {
    OdriveFirmware.V0_6: {
        **_COMMON_CMD_OF,
        Heartbeat: CommandId.HEARTBEAT,
        Error: CommandId.GET_ERROR,
        Torques: CommandId.GET_TORQUES,
    },
    OdriveFirmware.V0_5: {
        **_COMMON_CMD_OF,
        Heartbeat05: CommandId.HEARTBEAT,
        MotorErrorReport: CommandId.GET_MOTOR_ERROR,
        EncoderErrorReport: CommandId.GET_ENCODER_ERROR,
        ControllerErrorReport: CommandId.GET_CONTROLLER_ERROR,
    },
}
_CMD_BY_INT: dict[OdriveFirmware, dict[int, CommandId]] = {
    fw: {int(c): c for c in spec.messages} for fw, spec in FIRMWARE.items()
}


def _check_f32(x: float, what: str) -> None:
    if not -FLOAT32_MAX <= x <= FLOAT32_MAX:  # false for NaN too
        raise ValueRangeError(f"{what} {x!r} is not a finite float32")


def _check_uint(x: int, bits: int, what: str) -> None:
    if x.__class__ is bool or not isinstance(x, int) or not 0 <= x < 1 << bits:
        raise ValueRangeError(f"{what} {x!r} is not a u{bits}")


def _check_u32(x: int, what: str) -> None:
    _check_uint(x, 32, what)


def _check_u8(x: int, what: str) -> None:
    _check_uint(x, 8, what)


# ---- the cyclic path (the same in every version) ---------------------------------------------


def pack_set_input_torque_into(
    buf: bytearray, torque_nm: float, max_abs_torque_nm: float = FLOAT32_MAX, offset: int = 0
) -> None:
    """Write Set_Input_Torque (float32 N·m) into ``buf[offset:offset+4]``.

    ValueRangeError if non-finite or beyond ±``max_abs_torque_nm``.
    """
    try:
        if not -max_abs_torque_nm <= torque_nm <= max_abs_torque_nm:  # false for NaN
            raise ValueRangeError(f"torque {torque_nm!r} N·m beyond ±{max_abs_torque_nm} N·m or not finite")
        _F32.pack_into(buf, offset, torque_nm)
    except (struct.error, TypeError, OverflowError) as exc:
        raise ValueRangeError(f"Set_Input_Torque does not fit: {exc}") from None


def unpack_set_input_torque(data: bytes | bytearray | memoryview) -> float:
    """torque N·m of a Set_Input_Torque data frame (the emulator's side)."""
    if not 4 <= len(data) <= _DLC_MAX:
        raise FrameLengthError(f"Set_Input_Torque: got {len(data)} data bytes, expected 4..8")
    torque: float = _F32.unpack_from(data)[0]
    if not -FLOAT32_MAX <= torque <= FLOAT32_MAX:
        raise ValueRangeError(f"Set_Input_Torque carries a non-finite torque {torque!r}")
    return torque


def pack_encoder_estimates_into(buf: bytearray, pos_turns: float, vel_turns_s: float, offset: int = 0) -> None:
    """Write Get_Encoder_Estimates (pos float32 turns, vel float32 turns/s) into ``buf[offset:offset+8]``."""
    try:
        if not (-FLOAT32_MAX <= pos_turns <= FLOAT32_MAX and -FLOAT32_MAX <= vel_turns_s <= FLOAT32_MAX):
            raise ValueRangeError(f"encoder estimates ({pos_turns!r}, {vel_turns_s!r}) not finite float32")
        _F32X2.pack_into(buf, offset, pos_turns, vel_turns_s)
    except (struct.error, TypeError, OverflowError) as exc:
        raise ValueRangeError(f"Get_Encoder_Estimates does not fit: {exc}") from None


def unpack_encoder_estimates(data: bytes | bytearray | memoryview) -> tuple[float, float]:
    """(pos turns, vel turns/s) of a Get_Encoder_Estimates data frame (the daemon's cyclic read).

    Non-finite values (a NaN estimate) raise ValueRangeError: never feed them to the control law.
    """
    if len(data) != 8:
        raise FrameLengthError(f"Get_Encoder_Estimates: got {len(data)} data bytes, expected 8")
    pos, vel = _F32X2.unpack(data)
    if not (-FLOAT32_MAX <= pos <= FLOAT32_MAX and -FLOAT32_MAX <= vel <= FLOAT32_MAX):
        raise ValueRangeError(f"Get_Encoder_Estimates carries non-finite values ({pos!r}, {vel!r})")
    return pos, vel


# ---- every message ---------------------------------------------------------------------------


def encode_payload(msg: OdriveMessage, *, firmware: OdriveFirmware = OdriveFirmware.V0_6) -> bytes:
    """Data bytes of ``msg`` in the layout of ``firmware`` (DLC = the table's length).

    ValueRangeError for a message that ``firmware`` does not have (a :class:`Heartbeat` for 0.5.x, a
    :class:`Heartbeat05` for 0.6.x, ``ClearErrors(identify=True)`` for 0.5.x) or a value that does not fit.
    """
    fw = firmware_spec(firmware).firmware
    if type(msg) not in _CMD_OF[fw]:
        raise ValueRangeError(f"{msg!r} is not an ODrive {fw.label} data message")
    if isinstance(msg, SetInputTorque):
        buf = bytearray(4)
        pack_set_input_torque_into(buf, msg.torque_nm)
        return bytes(buf)
    if isinstance(msg, EncoderEstimates):
        buf = bytearray(8)
        pack_encoder_estimates_into(buf, msg.pos_turns, msg.vel_turns_s)
        return bytes(buf)
    if isinstance(msg, Heartbeat):
        _check_u32(msg.axis_error, "axis_error")
        _check_u8(int(msg.axis_state), "axis_state")
        _check_u8(msg.procedure_result, "procedure_result")
        done = 1 if msg.trajectory_done else 0
        return _HEARTBEAT.pack(msg.axis_error, msg.axis_state, msg.procedure_result, done) + b"\x00"
    if isinstance(msg, Heartbeat05):
        _check_u32(msg.axis_error, "axis_error")
        _check_u8(int(msg.axis_state), "axis_state")
        last = (_FLAG if msg.controller_error_flag else 0) | (_TRAJ_DONE_05 if msg.trajectory_done else 0)
        return _HEARTBEAT05.pack(msg.axis_error, msg.axis_state, _FLAG if msg.motor_error_flag else 0,
                                 _FLAG if msg.encoder_error_flag else 0, last)
    if isinstance(msg, Estop):
        return b""
    if isinstance(msg, Error):
        _check_u32(msg.active_errors, "active_errors")
        _check_u32(msg.disarm_reason, "disarm_reason")
        return _U32X2.pack(msg.active_errors, msg.disarm_reason)
    if isinstance(msg, MotorErrorReport):
        _check_uint(msg.motor_error, 64, "motor_error")
        return _U64.pack(msg.motor_error)
    if isinstance(msg, EncoderErrorReport):
        _check_u32(msg.encoder_error, "encoder_error")
        return _U32X2.pack(msg.encoder_error, 0)
    if isinstance(msg, ControllerErrorReport):
        _check_u32(msg.controller_error, "controller_error")
        return _U32X2.pack(msg.controller_error, 0)
    if isinstance(msg, SetAxisState):
        return _U32.pack(AxisState(msg.requested_state))
    if isinstance(msg, SetControllerMode):
        return _U32X2.pack(ControlMode(msg.control_mode), InputMode(msg.input_mode))
    if isinstance(msg, ClearErrors):
        if fw is OdriveFirmware.V0_5:
            if msg.identify:
                raise ValueRangeError("Clear_Errors: firmware 0.5.x has no Identify byte (it sends no data)")
            return b""
        return _U8.pack(1 if msg.identify else 0)
    if isinstance(msg, Torques):
        _check_f32(msg.torque_target_nm, "torque_target")
        _check_f32(msg.torque_estimate_nm, "torque_estimate")
        return _F32X2.pack(msg.torque_target_nm, msg.torque_estimate_nm)
    raise ValueRangeError(f"{msg!r} is not an ODrive data message")  # pragma: no cover - _CMD_OF has them all


def encode(node_id: int, msg: OdriveMessage, *, firmware: OdriveFirmware = OdriveFirmware.V0_6) -> tuple[int, bytes]:
    """(arbitration id, data) of a data frame carrying ``msg`` for ``node_id`` (``firmware``'s layout)."""
    fw = firmware_spec(firmware).firmware
    cmd = _CMD_OF[fw].get(type(msg))
    if cmd is None:
        raise ValueRangeError(f"{msg!r} is not an ODrive {fw.label} data message (use encode_request for RTR)")
    return arbitration_id(node_id, cmd), encode_payload(msg, firmware=fw)


def encode_request(
    node_id: int, cmd: CommandId, *, firmware: OdriveFirmware = OdriveFirmware.V0_6
) -> tuple[int, int]:
    """(arbitration id, dlc) of a remote frame requesting ``cmd`` (a Get_* message) from an axis."""
    spec = firmware_spec(firmware).messages.get(cmd)
    if spec is None or not spec.rtr:
        raise ValueRangeError(f"{cmd!r} cannot be requested by a remote frame on firmware {firmware.label}")
    return arbitration_id(node_id, cmd), spec.dlc


def _enum(cls: type[IntEnum], value: int, what: str) -> IntEnum:
    try:
        return cls(value)
    except ValueError:
        raise ValueRangeError(f"{what} {value} unknown") from None


def decode_payload(
    cmd: CommandId, data: bytes | bytearray | memoryview, *, firmware: OdriveFirmware = OdriveFirmware.V0_6
) -> OdriveMessage:
    """Decode the data bytes of a data frame with command ``cmd`` (``firmware``'s layout)."""
    fs = firmware_spec(firmware)
    spec = fs.messages.get(cmd)
    if spec is None:
        raise UnknownFrameError(f"command {cmd!r} not in the ODrive {fs.label} table")
    n = len(data)
    if not spec.dlc <= n <= _DLC_MAX:
        raise FrameLengthError(f"{spec.name}: got {n} data bytes, expected {spec.dlc}..8")
    return _DECODERS[fs.firmware][spec.cmd](data)


def _d_encoder(data: bytes | bytearray | memoryview) -> OdriveMessage:
    pos, vel = unpack_encoder_estimates(data)
    return EncoderEstimates(pos, vel)


def _d_torque(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return SetInputTorque(unpack_set_input_torque(data))


def _d_heartbeat(data: bytes | bytearray | memoryview) -> OdriveMessage:
    err, state, result, done = _HEARTBEAT.unpack_from(data)
    return Heartbeat(err, AxisState(_enum(AxisState, state, "axis_state")), result, bool(done & 0x01))


def _d_heartbeat05(data: bytes | bytearray | memoryview) -> OdriveMessage:
    err, state, motor, encoder, last = _HEARTBEAT05.unpack_from(data)
    return Heartbeat05(err, AxisState(_enum(AxisState, state, "axis_state")), bool(motor & _FLAG),
                       bool(encoder & _FLAG), bool(last & _FLAG), bool(last & _TRAJ_DONE_05))


def _d_estop(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return Estop()


def _d_error(data: bytes | bytearray | memoryview) -> OdriveMessage:
    active, disarm = _U32X2.unpack_from(data)
    return Error(active, disarm)


def _d_motor_error(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return MotorErrorReport(_U64.unpack_from(data)[0])


def _d_encoder_error(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return EncoderErrorReport(_U32.unpack_from(data)[0])


def _d_controller_error(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return ControllerErrorReport(_U32.unpack_from(data)[0])


def _d_axis_state(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return SetAxisState(AxisState(_enum(AxisState, _U32.unpack_from(data)[0], "requested axis state")))


def _d_controller_mode(data: bytes | bytearray | memoryview) -> OdriveMessage:
    cm, im = _U32X2.unpack_from(data)
    return SetControllerMode(
        ControlMode(_enum(ControlMode, cm, "control_mode")), InputMode(_enum(InputMode, im, "input_mode"))
    )


def _d_clear_errors(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return ClearErrors(bool(data[0]))


def _d_clear_errors05(data: bytes | bytearray | memoryview) -> OdriveMessage:
    return ClearErrors()  # 0.5.x: no data; the firmware ignores whatever a frame carries


def _d_torques(data: bytes | bytearray | memoryview) -> OdriveMessage:
    target, estimate = _F32X2.unpack_from(data)
    if not (-FLOAT32_MAX <= target <= FLOAT32_MAX and -FLOAT32_MAX <= estimate <= FLOAT32_MAX):
        raise ValueRangeError(f"Get_Torques carries non-finite values ({target!r}, {estimate!r})")
    return Torques(target, estimate)


_Decoder = Callable[[bytes | bytearray | memoryview], OdriveMessage]
_COMMON_DECODERS: dict[CommandId, _Decoder] = {
    CommandId.GET_ENCODER_ESTIMATES: _d_encoder,
    CommandId.SET_INPUT_TORQUE: _d_torque,
    CommandId.ESTOP: _d_estop,
    CommandId.SET_AXIS_STATE: _d_axis_state,
    CommandId.SET_CONTROLLER_MODE: _d_controller_mode,
}
_DECODERS: dict[OdriveFirmware, dict[CommandId, _Decoder]] = {
    OdriveFirmware.V0_6: {
        **_COMMON_DECODERS,
        CommandId.HEARTBEAT: _d_heartbeat,
        CommandId.GET_ERROR: _d_error,
        CommandId.CLEAR_ERRORS: _d_clear_errors,
        CommandId.GET_TORQUES: _d_torques,
    },
    OdriveFirmware.V0_5: {
        **_COMMON_DECODERS,
        CommandId.HEARTBEAT: _d_heartbeat05,
        CommandId.GET_MOTOR_ERROR: _d_motor_error,
        CommandId.GET_ENCODER_ERROR: _d_encoder_error,
        CommandId.CLEAR_ERRORS: _d_clear_errors05,
        CommandId.GET_CONTROLLER_ERROR: _d_controller_error,
    },
}


def decode(
    arb_id: int,
    data: bytes | bytearray | memoryview,
    is_remote: bool = False,
    dlc: int | None = None,
    *,
    firmware: OdriveFirmware = OdriveFirmware.V0_6,
) -> tuple[int, OdriveMessage]:
    """(node id, message) of any frame of ``firmware``'s table.

    A remote frame (``is_remote=True``; its data is ignored, ``dlc`` its DLC) decodes to
    RemoteRequest; only Get_* messages may be requested (others: UnknownFrameError). On 0.5.x a data
    frame with no data on a Get_* id is a request too (the firmware answers it like a remote frame).
    """
    fs = firmware_spec(firmware)
    node, cmd = split_arbitration_id(arb_id, firmware=fs.firmware)
    spec = fs.messages[cmd]
    if is_remote:
        if not spec.rtr:
            raise UnknownFrameError(f"remote frame for {spec.name} (0x{arb_id:03X}), which is not requestable")
        rdlc = spec.dlc if dlc is None else dlc
        if not 0 <= rdlc <= _DLC_MAX:
            raise FrameLengthError(f"remote frame DLC {rdlc} outside 0..8")
        return node, RemoteRequest(cmd, rdlc)
    if fs.empty_frame_requests and spec.rtr and len(data) == 0:
        return node, RemoteRequest(cmd, 0)
    return node, decode_payload(cmd, data, firmware=fs.firmware)

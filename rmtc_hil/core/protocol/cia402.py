"""CANopen (CiA 301) + CiA 402 drive profile codec: bytes in, values out.

Pure: no python-can, no clocks. This module is the one place where COB-IDs, NMT command
specifiers, object indices (:class:`Obj`), the PDO layouts, controlword and statusword bits, EMCY
error codes, error-register bits and their texts of the CiA 402 family live: the drive
(:mod:`rmtc_hil.edge.drives.cia402`) and the emulated drive (:mod:`rmtc_hil.edge.emulator.cia402_node`)
both name them from here.

Sources: CiA 301 v4.2 (COB-ID predefined connection set §7.3.5, NMT §7.2.8.3.1, heartbeat
§7.2.8.3.2, EMCY §7.2.7, SYNC §7.2.5, SDO expedited §7.2.4.3) and CiA 402-2 / IEC 61800-7-201
(controlword 0x6040 and statusword 0x6041 state machine, §§ "Device control").

Cyclic path (1 kHz): :func:`pack_rpdo1_into` / :func:`unpack_tpdo1` use precompiled
``struct.Struct`` objects on a caller-owned ``bytearray`` and do only the range checks that keep
a wrong value off the wire.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, IntEnum

from rmtc_hil.errors import FrameLengthError, ProtocolError, UnknownFrameError, ValueRangeError

# ---------------------------------------------------------------------------------------------
# Wire constants (the one table)
# ---------------------------------------------------------------------------------------------

NODE_ID_MIN = 1
NODE_ID_MAX = 127
MAX_COB_ID = 0x7FF

COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY_BASE = 0x080  #: + node id (1..127); 0x080 itself is SYNC
COB_TIME = 0x100
COB_TPDO_BASE = (0x180, 0x280, 0x380, 0x480)  #: TPDO1..4 (drive -> host) + node id
COB_RPDO_BASE = (0x200, 0x300, 0x400, 0x500)  #: RPDO1..4 (host -> drive) + node id
COB_SDO_TX_BASE = 0x580  #: server (drive) -> client + node id
COB_SDO_RX_BASE = 0x600  #: client -> server (drive) + node id
COB_HEARTBEAT_BASE = 0x700  #: + node id

NMT_DLC = 2
HEARTBEAT_DLC = 1
EMCY_DLC = 8
SDO_DLC = 8
RPDO1_DLC = 4
TPDO1_DLC = 6
SYNC_COUNTER_MAX = 240


class FrameKind(Enum):
    """What a COB-ID carries (CiA 301 predefined connection set)."""

    NMT = "nmt"
    SYNC = "sync"
    EMCY = "emcy"
    TIME = "time"
    TPDO1 = "tpdo1"
    TPDO2 = "tpdo2"
    TPDO3 = "tpdo3"
    TPDO4 = "tpdo4"
    RPDO1 = "rpdo1"
    RPDO2 = "rpdo2"
    RPDO3 = "rpdo3"
    RPDO4 = "rpdo4"
    SDO_TX = "sdo_tx"
    SDO_RX = "sdo_rx"
    HEARTBEAT = "heartbeat"


_TPDO_KINDS = (FrameKind.TPDO1, FrameKind.TPDO2, FrameKind.TPDO3, FrameKind.TPDO4)
_RPDO_KINDS = (FrameKind.RPDO1, FrameKind.RPDO2, FrameKind.RPDO3, FrameKind.RPDO4)

#: node-addressed function codes: base COB-ID -> kind
_BASES: dict[int, FrameKind] = {
    COB_EMCY_BASE: FrameKind.EMCY,
    **dict(zip(COB_TPDO_BASE, _TPDO_KINDS, strict=True)),
    **dict(zip(COB_RPDO_BASE, _RPDO_KINDS, strict=True)),
    COB_SDO_TX_BASE: FrameKind.SDO_TX,
    COB_SDO_RX_BASE: FrameKind.SDO_RX,
    COB_HEARTBEAT_BASE: FrameKind.HEARTBEAT,
}
_BASE_OF: dict[FrameKind, int] = {k: b for b, k in _BASES.items()}
_BROADCAST: dict[int, FrameKind] = {COB_NMT: FrameKind.NMT, COB_SYNC: FrameKind.SYNC, COB_TIME: FrameKind.TIME}


class NmtCommand(IntEnum):
    """NMT command specifier (CiA 301 §7.2.8.3.1)."""

    START_REMOTE_NODE = 0x01
    STOP_REMOTE_NODE = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT state in a heartbeat frame (CiA 301 §7.2.8.3.2)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class DataType(IntEnum):
    """CiA 301 static data types (object dictionary DataType codes)."""

    BOOLEAN = 0x01
    INTEGER8 = 0x02
    INTEGER16 = 0x03
    INTEGER32 = 0x04
    UNSIGNED8 = 0x05
    UNSIGNED16 = 0x06
    UNSIGNED32 = 0x07
    REAL32 = 0x08
    VISIBLE_STRING = 0x09

    @property
    def bits(self) -> int:
        """The bits of a value of this type (KeyError for VISIBLE_STRING, which has no fixed length)."""
        return _BITS[self]


_BITS: dict[DataType, int] = {
    DataType.BOOLEAN: 1,
    DataType.INTEGER8: 8,
    DataType.INTEGER16: 16,
    DataType.INTEGER32: 32,
    DataType.UNSIGNED8: 8,
    DataType.UNSIGNED16: 16,
    DataType.UNSIGNED32: 32,
    DataType.REAL32: 32,
}


class Obj(IntEnum):
    """Object dictionary indices (CiA 301 communication profile 0x1000..0x1FFF, CiA 402 device
    profile 0x6000..). The one table of indices: the ``OD_*`` entries below, the drive (master) and
    the emulated drive all name an object through it."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    COB_ID_SYNC = 0x1005
    COMM_CYCLE_PERIOD = 0x1006
    COB_ID_EMCY = 0x1014
    CONSUMER_HEARTBEAT_TIME = 0x1016
    PRODUCER_HEARTBEAT_TIME = 0x1017
    IDENTITY = 0x1018
    RPDO1_COMM = 0x1400  #: RPDO1 communication parameter (COB-ID, transmission type)
    RPDO1_MAPPING = 0x1600
    TPDO1_COMM = 0x1800  #: TPDO1 communication parameter (COB-ID, transmission type, event timer)
    TPDO1_MAPPING = 0x1A00
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    QUICK_STOP_OPTION_CODE = 0x605A
    MODES_OF_OPERATION = 0x6060
    MODES_OF_OPERATION_DISPLAY = 0x6061
    POSITION_ACTUAL = 0x6064
    VELOCITY_ACTUAL = 0x606C
    TARGET_TORQUE = 0x6071
    MAX_TORQUE = 0x6072
    MOTOR_RATED_TORQUE = 0x6076
    TORQUE_ACTUAL = 0x6077
    SOFTWARE_POSITION_LIMIT = 0x607D
    POLARITY = 0x607E
    POSITION_ENCODER_RESOLUTION = 0x608F
    GEAR_RATIO = 0x6091
    FEED_CONSTANT = 0x6092
    SUPPORTED_DRIVE_MODES = 0x6502


#: the communication profile area (CiA 301): what NMT reset communication restores
COMM_PROFILE_FIRST = 0x1000
COMM_PROFILE_LAST = 0x1FFF

#: sub-indices of a PDO communication parameter (0x1400 / 0x1800 + n) and of a PDO mapping (0x1600 / 0x1A00 + n)
PDO_COMM_COB_ID = 1
PDO_COMM_TRANSMISSION_TYPE = 2
PDO_COMM_EVENT_TIMER = 5
PDO_MAPPING_COUNT = 0  #: number of mapped objects; the entries follow at 1..count
PDO_COB_ID_NOT_VALID = 0x80000000  #: bit 31 of a PDO COB-ID: the PDO does not exist / is not valid
PDO_COB_ID_MASK = 0x7FF  #: bits 0..10 of a PDO COB-ID: the 11-bit CAN identifier
PDO_MAX_BITS = 64  #: a PDO maps at most the 8 data bytes of one CAN frame


@dataclass(frozen=True, slots=True)
class ObjectEntry:
    """One object dictionary entry (index, subindex, data type)."""

    index: int
    subindex: int
    data_type: DataType
    name: str

    @property
    def bit_length(self) -> int:
        return self.data_type.bits

    @property
    def mapping_value(self) -> int:
        """The UNSIGNED32 written into a PDO mapping object (index<<16 | sub<<8 | bits)."""
        return (self.index << 16) | (self.subindex << 8) | self.bit_length


def mapping_fields(value: int) -> tuple[int, int, int]:
    """(index, subindex, bit length) of a PDO mapping entry: the inverse of :attr:`ObjectEntry.mapping_value`."""
    return value >> 16, (value >> 8) & 0xFF, value & 0xFF


def consumer_heartbeat_value(node_id: int, time_ms: int) -> int:
    """The 0x1016 consumer heartbeat entry: the watched node in bits 16..23, its time [ms] in bits 0..15."""
    return (node_id << 16) | time_ms


def consumer_heartbeat_fields(value: int) -> tuple[int, int]:
    """(watched node id, time ms) of a 0x1016 consumer heartbeat entry."""
    return (value >> 16) & 0x7F, value & 0xFFFF


DEVICE_PROFILE_402 = 402  #: the device profile number in the low 16 bits of 0x1000 (device type)


def device_profile(device_type: int) -> int:
    """The device profile number of a 0x1000 device type value (its low 16 bits)."""
    return device_type & 0xFFFF


def _o(index: Obj, sub: int, dt: DataType, name: str) -> ObjectEntry:
    return ObjectEntry(int(index), sub, dt, name)


U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I8, I16, I32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32

OD_DEVICE_TYPE = _o(Obj.DEVICE_TYPE, 0, U32, "Device type")
OD_ERROR_REGISTER = _o(Obj.ERROR_REGISTER, 0, U8, "Error register")
OD_COB_ID_SYNC = _o(Obj.COB_ID_SYNC, 0, U32, "COB-ID SYNC")
OD_COMM_CYCLE_PERIOD = _o(Obj.COMM_CYCLE_PERIOD, 0, U32, "Communication cycle period")  # µs
OD_COB_ID_EMCY = _o(Obj.COB_ID_EMCY, 0, U32, "COB-ID EMCY")
OD_CONSUMER_HEARTBEAT_TIME_1 = _o(Obj.CONSUMER_HEARTBEAT_TIME, 1, U32, "Consumer heartbeat time 1")  # node<<16 | ms
OD_PRODUCER_HEARTBEAT_TIME = _o(Obj.PRODUCER_HEARTBEAT_TIME, 0, U16, "Producer heartbeat time")  # ms
OD_IDENTITY_VENDOR_ID = _o(Obj.IDENTITY, 1, U32, "Vendor-ID")
OD_IDENTITY_PRODUCT_CODE = _o(Obj.IDENTITY, 2, U32, "Product code")
OD_IDENTITY_REVISION = _o(Obj.IDENTITY, 3, U32, "Revision number")
OD_IDENTITY_SERIAL = _o(Obj.IDENTITY, 4, U32, "Serial number")
OD_RPDO1_COB_ID = _o(Obj.RPDO1_COMM, PDO_COMM_COB_ID, U32, "RPDO1 COB-ID")
OD_RPDO1_TRANSMISSION_TYPE = _o(Obj.RPDO1_COMM, PDO_COMM_TRANSMISSION_TYPE, U8, "RPDO1 transmission type")
OD_RPDO1_MAPPING_COUNT = _o(Obj.RPDO1_MAPPING, PDO_MAPPING_COUNT, U8, "RPDO1 number of mapped objects")
OD_TPDO1_COB_ID = _o(Obj.TPDO1_COMM, PDO_COMM_COB_ID, U32, "TPDO1 COB-ID")
OD_TPDO1_TRANSMISSION_TYPE = _o(Obj.TPDO1_COMM, PDO_COMM_TRANSMISSION_TYPE, U8, "TPDO1 transmission type")
OD_TPDO1_MAPPING_COUNT = _o(Obj.TPDO1_MAPPING, PDO_MAPPING_COUNT, U8, "TPDO1 number of mapped objects")
OD_CONTROLWORD = _o(Obj.CONTROLWORD, 0, U16, "Controlword")
OD_STATUSWORD = _o(Obj.STATUSWORD, 0, U16, "Statusword")
OD_QUICK_STOP_OPTION_CODE = _o(Obj.QUICK_STOP_OPTION_CODE, 0, I16, "Quick stop option code")
OD_MODES_OF_OPERATION = _o(Obj.MODES_OF_OPERATION, 0, I8, "Modes of operation")
OD_MODES_OF_OPERATION_DISPLAY = _o(Obj.MODES_OF_OPERATION_DISPLAY, 0, I8, "Modes of operation display")
OD_POSITION_ACTUAL = _o(Obj.POSITION_ACTUAL, 0, I32, "Position actual value")  # counts
OD_VELOCITY_ACTUAL = _o(Obj.VELOCITY_ACTUAL, 0, I32, "Velocity actual value")  # counts/s
OD_TARGET_TORQUE = _o(Obj.TARGET_TORQUE, 0, I16, "Target torque")  # per mille of 0x6076
OD_MAX_TORQUE = _o(Obj.MAX_TORQUE, 0, U16, "Max torque")  # per mille of 0x6076
OD_MOTOR_RATED_TORQUE = _o(Obj.MOTOR_RATED_TORQUE, 0, U32, "Motor rated torque")  # mN·m
OD_TORQUE_ACTUAL = _o(Obj.TORQUE_ACTUAL, 0, I16, "Torque actual value")  # per mille
OD_SOFTWARE_POSITION_LIMIT_MIN = _o(Obj.SOFTWARE_POSITION_LIMIT, 1, I32, "Min position limit")  # counts
OD_SOFTWARE_POSITION_LIMIT_MAX = _o(Obj.SOFTWARE_POSITION_LIMIT, 2, I32, "Max position limit")  # counts
OD_POLARITY = _o(Obj.POLARITY, 0, U8, "Polarity")  # bit 7 position, bit 6 velocity reversed
OD_POSITION_ENCODER_RESOLUTION_INCREMENTS = _o(Obj.POSITION_ENCODER_RESOLUTION, 1, U32, "Encoder increments")
OD_POSITION_ENCODER_RESOLUTION_REVOLUTIONS = _o(Obj.POSITION_ENCODER_RESOLUTION, 2, U32, "Motor revolutions")
OD_GEAR_RATIO_MOTOR_REVS = _o(Obj.GEAR_RATIO, 1, U32, "Motor revolutions")
OD_GEAR_RATIO_SHAFT_REVS = _o(Obj.GEAR_RATIO, 2, U32, "Shaft revolutions")
OD_FEED_CONSTANT_FEED = _o(Obj.FEED_CONSTANT, 1, U32, "Feed")
OD_FEED_CONSTANT_SHAFT_REVS = _o(Obj.FEED_CONSTANT, 2, U32, "Shaft revolutions")
OD_SUPPORTED_DRIVE_MODES = _o(Obj.SUPPORTED_DRIVE_MODES, 0, U32, "Supported drive modes")

#: every object the codec names, for the EDS cross-check
OBJECTS: tuple[ObjectEntry, ...] = tuple(v for k, v in dict(globals()).items() if k.startswith("OD_"))

#: default PDO layouts for cyclic synchronous torque (mode 10)
RPDO1_MAPPING: tuple[ObjectEntry, ...] = (OD_CONTROLWORD, OD_TARGET_TORQUE)
TPDO1_MAPPING: tuple[ObjectEntry, ...] = (OD_STATUSWORD, OD_POSITION_ACTUAL)
PDO_TRANSMISSION_SYNC_EVERY = 1  #: transmission type 1: synchronous, every SYNC
PDO_COB_ID_NOT_VALID = 0x80000000  #: PDO COB-ID bit 31: the PDO does not exist / is not valid (CiA 301)
PDO_COB_ID_MASK = 0x7FF  #: the 11-bit identifier in a PDO COB-ID entry
DEVICE_PROFILE_402 = 402  #: 0x1000 device type, low 16 bits: the device profile number of a drive
POLARITY_POSITION = 0x80  #: 0x607E bit 7: position demand and actual values multiplied by −1 (CiA 402-2)
POLARITY_VELOCITY = 0x40  #: 0x607E bit 6: velocity demand and actual values multiplied by −1
CONSUMER_HEARTBEAT_NODE_SHIFT = 16  #: 0x1016:n = node id << 16 | time in ms (CiA 301 §7.5.2.33)
CONSUMER_HEARTBEAT_TIME_MASK = 0xFFFF


def pdo_mapping_entry(count: ObjectEntry, i: int) -> ObjectEntry:
    """Sub-index ``i`` (1..8) of the PDO mapping object whose sub-index 0 is ``count``
    (e.g. ``pdo_mapping_entry(OD_TPDO1_MAPPING_COUNT, 2)`` is 0x1A00:2, UNSIGNED32)."""
    if count.subindex != 0 or not 1 <= i <= 8:
        raise ValueRangeError(f"PDO mapping entry {i} of 0x{count.index:04X}:{count.subindex} does not exist")
    return ObjectEntry(count.index, i, DataType.UNSIGNED32, f"{count.name.split(' number')[0]} mapped object {i}")


def encode_consumer_heartbeat(node_id: int, time_ms: int) -> int:
    """The UNSIGNED32 of a consumer heartbeat entry 0x1016:n: watch ``node_id`` with ``time_ms``."""
    if not 0 <= node_id <= NODE_ID_MAX or not 0 <= time_ms <= CONSUMER_HEARTBEAT_TIME_MASK:
        raise ValueRangeError(f"consumer heartbeat node {node_id!r} / {time_ms!r} ms out of range")
    return (node_id << CONSUMER_HEARTBEAT_NODE_SHIFT) | time_ms


def decode_consumer_heartbeat(value: int) -> tuple[int, int]:
    """(node id, time ms) of a consumer heartbeat entry; time 0 = not monitored."""
    return (value >> CONSUMER_HEARTBEAT_NODE_SHIFT) & NODE_ID_MAX, value & CONSUMER_HEARTBEAT_TIME_MASK

_RPDO1 = struct.Struct("<Hh")  # controlword u16, target torque i16
_TPDO1 = struct.Struct("<Hi")  # statusword u16, position actual i32
_NMT = struct.Struct("<BB")
_EMCY = struct.Struct("<HB5s")
_SDO_HEAD = struct.Struct("<BHB")
_SDO_U32 = struct.Struct("<I")

I16_MIN, I16_MAX = -0x8000, 0x7FFF
I32_MIN, I32_MAX = -0x80000000, 0x7FFFFFFF


class ModeOfOperation(IntEnum):
    """Modes of operation 0x6060 / 0x6061 (CiA 402)."""

    NO_MODE = 0
    PROFILE_POSITION = 1
    VELOCITY = 2
    PROFILE_VELOCITY = 3
    PROFILE_TORQUE = 4
    HOMING = 6
    INTERPOLATED_POSITION = 7
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


def supported_modes_mask(modes: tuple[ModeOfOperation, ...]) -> int:
    """0x6502 value: bit (mode − 1) set for each supported mode (CST -> bit 9)."""
    mask = 0
    for m in modes:
        if m is ModeOfOperation.NO_MODE:
            continue
        mask |= 1 << (int(m) - 1)
    return mask


# ---------------------------------------------------------------------------------------------
# Device control: controlword / statusword (CiA 402)
# ---------------------------------------------------------------------------------------------


class Controlword(IntEnum):
    """Controlword 0x6040 device-control commands (bits 0..3 and 7).

    ``DISABLE_OPERATION`` has the same wire value as ``SWITCH_ON`` (0x0007); it is an alias.
    A fault reset is the rising edge of bit 7: send something with bit 7 clear, then 0x0080.
    """

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_OPERATION = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


# controlword bits (CiA 402 device control)
CW_SWITCH_ON_BIT = 0x0001
CW_ENABLE_VOLTAGE_BIT = 0x0002
CW_QUICK_STOP_BIT = 0x0004  # active low: 0 = quick stop
CW_ENABLE_OPERATION_BIT = 0x0008
CW_FAULT_RESET_BIT = 0x0080
CW_HALT_BIT = 0x0100


class Cia402State(IntEnum):
    """Power drive system states (CiA 402 device control state machine)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# statusword bits
SW_READY_TO_SWITCH_ON = 0x0001
SW_SWITCHED_ON = 0x0002
SW_OPERATION_ENABLED = 0x0004
SW_FAULT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_QUICK_STOP = 0x0020  # active low: 0 = quick stop active
SW_SWITCH_ON_DISABLED = 0x0040
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT_ACTIVE = 0x0800

#: the two masks of the statusword state coding: bits 0..3 and 6, and the same with quick stop (bit 5)
SW_STATE_MASK = 0x004F
SW_STATE_MASK_QS = 0x006F
#: OPERATION_ENABLED's coding under SW_STATE_MASK_QS (the drive's "running" test on every TPDO)
SW_STATE_OPERATION_ENABLED = 0x0027

#: (mask, value, state), tried in order (CiA 402 statusword state coding)
_SW_PATTERNS: tuple[tuple[int, int, Cia402State], ...] = (
    (SW_STATE_MASK, 0x00, Cia402State.NOT_READY_TO_SWITCH_ON),
    (SW_STATE_MASK, 0x40, Cia402State.SWITCH_ON_DISABLED),
    (SW_STATE_MASK_QS, 0x21, Cia402State.READY_TO_SWITCH_ON),
    (SW_STATE_MASK_QS, 0x23, Cia402State.SWITCHED_ON),
    (SW_STATE_MASK_QS, SW_STATE_OPERATION_ENABLED, Cia402State.OPERATION_ENABLED),
    (SW_STATE_MASK_QS, 0x07, Cia402State.QUICK_STOP_ACTIVE),
    (SW_STATE_MASK, 0x0F, Cia402State.FAULT_REACTION_ACTIVE),
    (SW_STATE_MASK, 0x08, Cia402State.FAULT),
)

#: the bits an emulated drive sets for each state (pattern value; quick-stop bit 5 set where
#: the state allows it, voltage-enabled bit 4 where power is on)
_SW_ENCODE: dict[Cia402State, int] = {
    Cia402State.NOT_READY_TO_SWITCH_ON: 0x0000,
    Cia402State.SWITCH_ON_DISABLED: 0x0040,
    Cia402State.READY_TO_SWITCH_ON: 0x0021 | SW_VOLTAGE_ENABLED,
    Cia402State.SWITCHED_ON: 0x0023 | SW_VOLTAGE_ENABLED,
    Cia402State.OPERATION_ENABLED: SW_STATE_OPERATION_ENABLED | SW_VOLTAGE_ENABLED,
    Cia402State.QUICK_STOP_ACTIVE: 0x0007 | SW_VOLTAGE_ENABLED,
    Cia402State.FAULT_REACTION_ACTIVE: 0x000F | SW_VOLTAGE_ENABLED,
    Cia402State.FAULT: 0x0008,
}
_SW_STATE_BITS = 0x006F  # the bits _SW_ENCODE owns (plus bit 4 voltage enabled)


def _match_state(low7: int) -> Cia402State | None:
    for mask, value, state in _SW_PATTERNS:
        if low7 & mask == value:
            return state
    return None


#: the same coding as a lookup on bits 0..6 (the only bits the patterns test)
_STATE_BY_LOW7: tuple[Cia402State | None, ...] = tuple(_match_state(i) for i in range(128))


def state_from_statusword(statusword: int) -> Cia402State:
    """Decode the device-control state from a statusword (masks 0x4F / 0x6F)."""
    try:
        state = _STATE_BY_LOW7[statusword & 0x7F]
    except TypeError:
        raise ValueRangeError(f"statusword {statusword!r} is not an integer") from None
    if state is None:
        raise ValueRangeError(f"statusword 0x{statusword:04X} matches no CiA 402 state")
    return state


def statusword_for_state(state: Cia402State, *, extra_bits: int = SW_REMOTE) -> int:
    """The statusword an (emulated) drive reports in ``state``.

    ``extra_bits`` may add warning (0x80), remote (0x200), target reached (0x400), internal
    limit (0x800) and mode-specific bits 12..15; it may not touch the state bits 0..6.
    """
    if extra_bits & ~0xFF80 or not 0 <= extra_bits <= 0xFFFF:
        raise ValueRangeError(f"extra statusword bits 0x{extra_bits:X} overlap the state bits 0..6")
    return _SW_ENCODE[state] | extra_bits


def command_from_controlword(controlword: int) -> Controlword:
    """Which device-control command a controlword carries (CiA 402 command coding).

    Bit 7 set -> FAULT_RESET (the drive acts only on its rising edge, see
    :func:`is_fault_reset_edge`); else bit 1 clear -> DISABLE_VOLTAGE; bit 2 clear -> QUICK_STOP;
    bit 0 clear -> SHUTDOWN; bit 3 clear -> SWITCH_ON (= DISABLE_OPERATION); else ENABLE_OPERATION.
    """
    if controlword & CW_FAULT_RESET_BIT:
        return Controlword.FAULT_RESET
    if not controlword & CW_ENABLE_VOLTAGE_BIT:
        return Controlword.DISABLE_VOLTAGE
    if not controlword & CW_QUICK_STOP_BIT:
        return Controlword.QUICK_STOP
    if not controlword & CW_SWITCH_ON_BIT:
        return Controlword.SHUTDOWN
    if not controlword & CW_ENABLE_OPERATION_BIT:
        return Controlword.SWITCH_ON
    return Controlword.ENABLE_OPERATION


def is_fault_reset_edge(previous_controlword: int, controlword: int) -> bool:
    """True on the 0 -> 1 transition of controlword bit 7."""
    return not previous_controlword & CW_FAULT_RESET_BIT and bool(controlword & CW_FAULT_RESET_BIT)


def next_controlword(state: Cia402State, previous_controlword: int = 0) -> int:
    """The controlword that moves a drive in ``state`` one step toward OPERATION_ENABLED.

    Host-side table: SWITCH_ON_DISABLED -> shutdown, READY -> switch on, SWITCHED_ON and
    OPERATION_ENABLED -> enable operation, QUICK_STOP_ACTIVE -> disable voltage (back to
    SWITCH_ON_DISABLED, then up again), FAULT -> fault reset as an edge (0x0000 first when the
    previous controlword still had bit 7 set), NOT_READY / FAULT_REACTION_ACTIVE -> 0x0000 (wait;
    keeps bit 7 low so the later reset is an edge).
    """
    if state is Cia402State.FAULT:
        if previous_controlword & CW_FAULT_RESET_BIT:
            return int(Controlword.DISABLE_VOLTAGE)
        return int(Controlword.FAULT_RESET)
    return _HOST_TABLE[state]


_HOST_TABLE: dict[Cia402State, int] = {
    Cia402State.NOT_READY_TO_SWITCH_ON: int(Controlword.DISABLE_VOLTAGE),
    Cia402State.SWITCH_ON_DISABLED: int(Controlword.SHUTDOWN),
    Cia402State.READY_TO_SWITCH_ON: int(Controlword.SWITCH_ON),
    Cia402State.SWITCHED_ON: int(Controlword.ENABLE_OPERATION),
    Cia402State.OPERATION_ENABLED: int(Controlword.ENABLE_OPERATION),
    Cia402State.QUICK_STOP_ACTIVE: int(Controlword.DISABLE_VOLTAGE),
    Cia402State.FAULT_REACTION_ACTIVE: int(Controlword.DISABLE_VOLTAGE),
}

S = Cia402State
C = Controlword
#: drive-side transitions (CiA 402 numbering): (state, command) -> (next state, transition no.)
DRIVE_TRANSITIONS: dict[tuple[Cia402State, Controlword], tuple[Cia402State, int]] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): (S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): (S.SWITCHED_ON, 3),  # "switch on" has bit 3 = x
    (S.SWITCHED_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, C.DISABLE_OPERATION): (S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, C.QUICK_STOP): (S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 16),  # quick stop option 5..8
}
del S, C


TRANSITION_FAULT_RESET = 15  #: FAULT -> SWITCH_ON_DISABLED on a fault-reset edge


def drive_transition(
    state: Cia402State, controlword: int, previous_controlword: int = 0
) -> tuple[Cia402State, int | None]:
    """Drive-side reaction to a received controlword: (next state, CiA 402 transition number).

    For emulators. Transition 15 (FAULT -> SWITCH_ON_DISABLED) happens only on a fault-reset
    edge. Automatic transitions (0, 1, 13, 14 and 12 after a completed quick stop) are the
    emulator's to trigger with :data:`AUTOMATIC_TRANSITIONS`. A command that has no transition
    from ``state`` leaves it unchanged (number None).
    """
    if state is Cia402State.FAULT:
        if is_fault_reset_edge(previous_controlword, controlword):
            return Cia402State.SWITCH_ON_DISABLED, TRANSITION_FAULT_RESET
        return state, None
    command = command_from_controlword(controlword)
    hit = DRIVE_TRANSITIONS.get((state, command))
    if hit is None:
        return state, None
    return hit


#: quick stop option codes (0x605A) after which the drive passes from QUICK STOP ACTIVE to SWITCH ON
#: DISABLED by itself once stopped (transition 12); with 5..8 it stays in QUICK STOP ACTIVE
QUICK_STOP_OPTIONS_DISABLE = (0, 1, 2, 3)

#: internal-event transitions an emulator applies itself: number -> (from, to); 13 is from any state
AUTOMATIC_TRANSITIONS: dict[int, tuple[Cia402State | None, Cia402State]] = {
    1: (Cia402State.NOT_READY_TO_SWITCH_ON, Cia402State.SWITCH_ON_DISABLED),
    13: (None, Cia402State.FAULT_REACTION_ACTIVE),
    14: (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT),
    12: (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED),
}


# ---------------------------------------------------------------------------------------------
# COB-IDs
# ---------------------------------------------------------------------------------------------


def check_node_id(node_id: int) -> int:
    if not isinstance(node_id, int) or isinstance(node_id, bool) or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ValueRangeError(f"CANopen node id {node_id!r} outside {NODE_ID_MIN}..{NODE_ID_MAX}")
    return node_id


def cob_id(kind: FrameKind, node_id: int | None = None) -> int:
    """COB-ID of ``kind`` for ``node_id`` (None for the broadcast NMT/SYNC/TIME)."""
    if kind in (FrameKind.NMT, FrameKind.SYNC, FrameKind.TIME):
        if node_id is not None:
            raise ValueRangeError(f"{kind.name} is a broadcast object; it has no node id")
        return {FrameKind.NMT: COB_NMT, FrameKind.SYNC: COB_SYNC, FrameKind.TIME: COB_TIME}[kind]
    if node_id is None:
        raise ValueRangeError(f"{kind.name} needs a node id")
    return _BASE_OF[kind] + check_node_id(node_id)


def classify(cob: int) -> tuple[FrameKind, int]:
    """(kind, node id) of a received COB-ID; node id 0 for broadcast objects.

    Raises UnknownFrameError for COB-IDs outside the predefined connection set (e.g. LSS 0x7E4,
    reserved ranges, extended ids).
    """
    if not isinstance(cob, int) or not 0 <= cob <= MAX_COB_ID:
        raise UnknownFrameError(f"COB-ID {cob!r} is not an 11-bit identifier")
    kind = _BROADCAST.get(cob)
    if kind is not None:
        return kind, 0
    node = cob & 0x7F
    base = cob - node
    kind = _BASES.get(base)
    if kind is None or node == 0:
        raise UnknownFrameError(f"COB-ID 0x{cob:03X} is not in the CiA 301 predefined connection set")
    return kind, node


# ---------------------------------------------------------------------------------------------
# NMT, SYNC, heartbeat, EMCY
# ---------------------------------------------------------------------------------------------


def _need_len(data: bytes | bytearray | memoryview, n: int, what: str) -> None:
    if len(data) != n:
        raise FrameLengthError(f"{what}: got {len(data)} data bytes, expected {n}")


def encode_nmt(command: NmtCommand, node_id: int = 0) -> bytes:
    """NMT frame data (COB-ID 0x000): [command, node id]; node id 0 addresses all nodes."""
    if node_id != 0:
        check_node_id(node_id)
    return _NMT.pack(NmtCommand(command), node_id)


def decode_nmt(data: bytes | bytearray | memoryview) -> tuple[NmtCommand, int]:
    """(command, node id) of an NMT frame; node id 0 = all nodes."""
    _need_len(data, NMT_DLC, "NMT")
    cs, node = _NMT.unpack(data)
    try:
        command = NmtCommand(cs)
    except ValueError:
        raise ValueRangeError(f"NMT command specifier 0x{cs:02X} unknown") from None
    if node > NODE_ID_MAX:
        raise ValueRangeError(f"NMT node id {node} outside 0..{NODE_ID_MAX}")
    return command, node


def encode_sync(counter: int | None = None) -> bytes:
    """SYNC data: empty, or one counter byte 1..240 (CiA 301 §7.2.5)."""
    if counter is None:
        return b""
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise ValueRangeError(f"SYNC counter {counter} outside 1..{SYNC_COUNTER_MAX}")
    return bytes((counter,))


def decode_sync(data: bytes | bytearray | memoryview) -> int | None:
    if len(data) == 0:
        return None
    _need_len(data, 1, "SYNC")
    counter = data[0]
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise ValueRangeError(f"SYNC counter {counter} outside 1..{SYNC_COUNTER_MAX}")
    return counter


def encode_heartbeat(state: NmtState) -> bytes:
    """Heartbeat data (COB-ID 0x700 + node): one byte, the NMT state (boot-up = 0x00)."""
    return bytes((NmtState(state),))


def decode_heartbeat(data: bytes | bytearray | memoryview) -> NmtState:
    """NMT state of a heartbeat; bit 7 (the node-guarding toggle bit) is ignored."""
    _need_len(data, HEARTBEAT_DLC, "heartbeat")
    try:
        return NmtState(data[0] & 0x7F)
    except ValueError:
        raise ValueRangeError(f"heartbeat state 0x{data[0]:02X} unknown") from None


@dataclass(frozen=True, slots=True)
class Emcy:
    """An emergency message: error code (0x0000 = error reset), error register 0x1001, 5 bytes."""

    error_code: int
    error_register: int
    manufacturer: bytes = b"\x00" * 5

    @property
    def is_error_reset(self) -> bool:
        return self.error_code == 0


def encode_emcy(error_code: int, error_register: int, manufacturer: bytes = b"") -> bytes:
    """EMCY data (8 bytes): error code u16 LE, error register u8, 5 manufacturer bytes (0-padded)."""
    if not 0 <= error_code <= 0xFFFF:
        raise ValueRangeError(f"EMCY error code {error_code!r} outside 0..0xFFFF")
    if not 0 <= error_register <= 0xFF:
        raise ValueRangeError(f"EMCY error register {error_register!r} outside 0..0xFF")
    if len(manufacturer) > 5:
        raise ValueRangeError(f"EMCY manufacturer field has {len(manufacturer)} bytes, at most 5")
    return _EMCY.pack(error_code, error_register, bytes(manufacturer).ljust(5, b"\x00"))


def decode_emcy(data: bytes | bytearray | memoryview) -> Emcy:
    _need_len(data, EMCY_DLC, "EMCY")
    code, reg, mfr = _EMCY.unpack(data)
    return Emcy(code, reg, mfr)


#: EMCY error codes (CiA 301 §7.2.7.1 table 21, CiA 402) that the drives and the emulator send or expect
EMCY_ERROR_RESET = 0x0000  #: error reset or no error
EMCY_GENERIC = 0x1000
EMCY_DEVICE_HARDWARE = 0x5000
EMCY_HEARTBEAT_ERROR = 0x8130  #: "life guard error or heartbeat error"
EMCY_PDO_LENGTH_ERROR = 0x8210  #: PDO not processed due to length error (too short)
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  #: PDO length exceeded (too long)

#: error register 0x1001 bits (CiA 301); bit 6 is reserved
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10
ERR_REG_DEVICE_PROFILE = 0x20
ERR_REG_MANUFACTURER = 0x80

#: EMCY error code text: exact codes (CiA 301 table 21 and the CiA 402 codes we expect) ...
EMCY_TEXT: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4310: "drive over-temperature",
    0x5530: "EEPROM error",
    0x6100: "internal software error",
    0x7300: "sensor error",
    0x7305: "incremental sensor 1 fault",
    0x8110: "CAN overrun",
    0x8120: "CAN error passive",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "device specific",
}
#: ... and, for any other code, its class: (mask, value, text), tried in order
EMCY_CLASS_TEXT: tuple[tuple[int, int, str], ...] = (
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xF000, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xF000, 0x7000, "additional modules"),
    (0xF000, 0x8000, "monitoring"),
    (0xF000, 0x9000, "external error"),
    (0xFF00, 0xF000, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)


def emcy_text(error_code: int) -> str:
    """Human text of an EMCY error code (exact code, else its CiA 301 class)."""
    exact = EMCY_TEXT.get(error_code)
    if exact is not None:
        return exact
    for mask, value, text in EMCY_CLASS_TEXT:
        if error_code & mask == value:
            return text
    return "unknown error class"


# ---------------------------------------------------------------------------------------------
# PDOs (the cyclic path)
# ---------------------------------------------------------------------------------------------


def pack_rpdo1_into(
    buf: bytearray, controlword: int, torque_permille: int, max_permille: int = I16_MAX, offset: int = 0
) -> None:
    """Write RPDO1 (controlword u16, target torque i16 per mille) into ``buf[offset:offset+4]``.

    Raises ValueRangeError when the torque is beyond ±``max_permille`` (0x6072) or not an int,
    or the controlword is not a u16. ``buf`` must be a preallocated ``bytearray(4)`` (or longer).
    """
    try:
        if torque_permille.__class__ is not int or not -max_permille <= torque_permille <= max_permille:
            raise ValueRangeError(f"target torque {torque_permille!r} ‰ beyond ±{max_permille} ‰ or not an int")
        if not 0 <= controlword <= 0xFFFF:
            raise ValueRangeError(f"controlword {controlword!r} is not a u16")
        _RPDO1.pack_into(buf, offset, controlword, torque_permille)
    except (struct.error, TypeError) as exc:  # max_permille > i16, non-int controlword, short buf
        raise ValueRangeError(f"RPDO1 does not fit: {exc}") from None


def encode_rpdo1(controlword: int, torque_permille: int, max_permille: int = I16_MAX) -> bytes:
    buf = bytearray(RPDO1_DLC)
    pack_rpdo1_into(buf, controlword, torque_permille, max_permille)
    return bytes(buf)


def decode_rpdo1(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(controlword, target torque ‰) of an RPDO1 frame (the emulator's side)."""
    _need_len(data, RPDO1_DLC, "RPDO1")
    cw, torque = _RPDO1.unpack(data)
    return cw, torque


def pack_tpdo1_into(buf: bytearray, statusword: int, position_counts: int, offset: int = 0) -> None:
    """Write TPDO1 (statusword u16, position actual i32) into ``buf[offset:offset+6]``."""
    try:
        if position_counts.__class__ is not int or not I32_MIN <= position_counts <= I32_MAX:
            raise ValueRangeError(f"position {position_counts!r} counts is not an i32")
        if not 0 <= statusword <= 0xFFFF:
            raise ValueRangeError(f"statusword {statusword!r} is not a u16")
        _TPDO1.pack_into(buf, offset, statusword, position_counts)
    except (struct.error, TypeError) as exc:
        raise ValueRangeError(f"TPDO1 does not fit: {exc}") from None


def encode_tpdo1(statusword: int, position_counts: int) -> bytes:
    buf = bytearray(TPDO1_DLC)
    pack_tpdo1_into(buf, statusword, position_counts)
    return bytes(buf)


def decode_tpdo1(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(statusword, position actual counts) of a TPDO1 frame (the daemon's cyclic read)."""
    _need_len(data, TPDO1_DLC, "TPDO1")
    sw, pos = _TPDO1.unpack(data)
    return sw, pos


# ---------------------------------------------------------------------------------------------
# SDO, expedited only (CiA 301 §7.2.4.3.3 / .6 / .17)
# ---------------------------------------------------------------------------------------------


class SdoKind(Enum):
    DOWNLOAD_REQUEST = "download_request"  # client -> server: write
    UPLOAD_REQUEST = "upload_request"  # client -> server: read
    DOWNLOAD_RESPONSE = "download_response"  # server -> client: write acknowledged
    UPLOAD_RESPONSE = "upload_response"  # server -> client: value
    ABORT = "abort"  # either direction


SDO_CCS_DOWNLOAD = 0x20  # client command specifier 1 << 5
SDO_CCS_UPLOAD = 0x40  # ccs 2 << 5
SDO_SCS_UPLOAD = 0x40  # scs 2 << 5
SDO_SCS_DOWNLOAD = 0x60  # scs 3 << 5
SDO_ABORT = 0x80
SDO_ABORT_NO_OBJECT = 0x06020000
SDO_ABORT_NO_SUBINDEX = 0x06090011
SDO_ABORT_READ_ONLY = 0x06010002
SDO_ABORT_VALUE_RANGE = 0x06090030
SDO_ABORT_LENGTH = 0x06070010
SDO_ABORT_COMMAND = 0x05040001
SDO_ABORT_UNSUPPORTED_ACCESS = 0x06010000  #: e.g. a PDO mapping changed while the PDO is valid (CiA 301)
SDO_ABORT_NOT_MAPPABLE = 0x06040041  #: object cannot be mapped to the PDO
SDO_ABORT_PDO_LENGTH = 0x06040042  #: number and length of the objects to be mapped would exceed the PDO
SDO_CCS_RESERVED = 7  #: client command specifier 7 (byte 0 bits 5..7) does not exist: abort SDO_ABORT_COMMAND


@dataclass(frozen=True, slots=True)
class SdoMessage:
    """An expedited SDO frame: kind, index, subindex, 1..4 data bytes (or the abort code)."""

    kind: SdoKind
    index: int
    subindex: int
    data: bytes = b""
    abort_code: int = 0


def _sdo_frame(cmd: int, index: int, subindex: int, payload: bytes) -> bytes:
    if not 0 <= index <= 0xFFFF or not 0 <= subindex <= 0xFF:
        raise ValueRangeError(f"SDO address 0x{index:X}:{subindex} out of range")
    return _SDO_HEAD.pack(cmd, index, subindex) + payload.ljust(4, b"\x00")


def _expedited_cmd(base: int, data: bytes) -> int:
    n = len(data)
    if not 1 <= n <= 4:
        raise ValueRangeError(f"expedited SDO carries 1..4 bytes, got {n}")
    return base | ((4 - n) << 2) | 0x03  # n indicated, expedited, size indicated


def encode_sdo_download_request(index: int, subindex: int, data: bytes) -> bytes:
    return _sdo_frame(_expedited_cmd(SDO_CCS_DOWNLOAD, data), index, subindex, data)


def encode_sdo_upload_request(index: int, subindex: int) -> bytes:
    return _sdo_frame(SDO_CCS_UPLOAD, index, subindex, b"")


def encode_sdo_download_response(index: int, subindex: int) -> bytes:
    return _sdo_frame(SDO_SCS_DOWNLOAD, index, subindex, b"")


def encode_sdo_upload_response(index: int, subindex: int, data: bytes) -> bytes:
    return _sdo_frame(_expedited_cmd(SDO_SCS_UPLOAD, data), index, subindex, data)


def encode_sdo_abort(index: int, subindex: int, abort_code: int) -> bytes:
    if not 0 <= abort_code <= 0xFFFFFFFF:
        raise ValueRangeError(f"SDO abort code {abort_code!r} is not a u32")
    return _sdo_frame(SDO_ABORT, index, subindex, _SDO_U32.pack(abort_code))


def _expedited_payload(cmd: int, rest: bytes) -> bytes:
    if cmd & 0x03 != 0x03:
        raise ProtocolError("SDO: only expedited transfers with size indicated are supported")
    return rest[: 4 - ((cmd >> 2) & 0x03)]


def sdo_client_command(data: bytes | bytearray | memoryview) -> int:
    """The client command specifier of an SDO request (bits 5..7 of byte 0)."""
    return data[0] >> 5


def sdo_address(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(index, subindex) of an 8-byte SDO frame, whatever its command byte (to address an abort)."""
    _need_len(data, SDO_DLC, "SDO")
    _cmd, index, sub = _SDO_HEAD.unpack_from(data)
    return index, sub


def _decode_sdo(data: bytes | bytearray | memoryview, what: str, carrying: tuple[int, SdoKind],
                bare: tuple[int, SdoKind]) -> SdoMessage:
    """An expedited SDO frame: an abort, the command (``(specifier, kind)``) that carries a value, or
    the one that carries none; ``what`` ("request" / "response") names it in errors."""
    _need_len(data, SDO_DLC, f"SDO {what}")
    cmd, index, sub = _SDO_HEAD.unpack_from(data)
    rest = bytes(data[4:8])
    if cmd == SDO_ABORT:
        return SdoMessage(SdoKind.ABORT, index, sub, abort_code=_SDO_U32.unpack(rest)[0])
    if cmd & 0xE0 == carrying[0]:
        return SdoMessage(carrying[1], index, sub, _expedited_payload(cmd, rest))
    if cmd & 0xE0 == bare[0]:
        return SdoMessage(bare[1], index, sub)
    raise ProtocolError(f"SDO {what} command byte 0x{cmd:02X} not supported (expedited only)")


def decode_sdo_request(data: bytes | bytearray | memoryview) -> SdoMessage:
    """Decode a client -> server frame (COB-ID 0x600 + node): what an emulated drive receives."""
    return _decode_sdo(data, "request", (SDO_CCS_DOWNLOAD, SdoKind.DOWNLOAD_REQUEST),
                       (SDO_CCS_UPLOAD, SdoKind.UPLOAD_REQUEST))


def decode_sdo_response(data: bytes | bytearray | memoryview) -> SdoMessage:
    """Decode a server -> client frame (COB-ID 0x580 + node): what the host receives."""
    return _decode_sdo(data, "response", (SDO_SCS_UPLOAD, SdoKind.UPLOAD_RESPONSE),
                       (SDO_SCS_DOWNLOAD, SdoKind.DOWNLOAD_RESPONSE))


_VALUE_STRUCTS: dict[DataType, struct.Struct] = {
    DataType.BOOLEAN: struct.Struct("<B"),
    DataType.INTEGER8: struct.Struct("<b"),
    DataType.INTEGER16: struct.Struct("<h"),
    DataType.INTEGER32: struct.Struct("<i"),
    DataType.UNSIGNED8: struct.Struct("<B"),
    DataType.UNSIGNED16: struct.Struct("<H"),
    DataType.UNSIGNED32: struct.Struct("<I"),
    DataType.REAL32: struct.Struct("<f"),
}


def encode_value(data_type: DataType, value: int | float) -> bytes:
    """Little-endian bytes of ``value`` as ``data_type`` (for SDO payloads)."""
    st = _VALUE_STRUCTS.get(data_type)
    if st is None:
        raise ValueRangeError(f"data type {data_type!r} has no fixed-size encoding")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueRangeError(f"{value!r} is not finite")
    if data_type is DataType.BOOLEAN and value not in (0, 1):
        raise ValueRangeError(f"BOOLEAN value {value!r} is not 0 or 1")
    try:
        return st.pack(value)
    except (struct.error, OverflowError) as exc:
        raise ValueRangeError(f"{value!r} does not fit {data_type.name}: {exc}") from None


def decode_value(data_type: DataType, data: bytes | bytearray | memoryview) -> int | float:
    st = _VALUE_STRUCTS.get(data_type)
    if st is None:
        raise ValueRangeError(f"data type {data_type!r} has no fixed-size encoding")
    _need_len(data, st.size, f"{data_type.name} value")
    value: int | float = st.unpack(data)[0]
    return value


# ---------------------------------------------------------------------------------------------
# Generic decode (any frame of the table)
# ---------------------------------------------------------------------------------------------

Cia402Payload = (
    tuple[NmtCommand, int] | int | None | Emcy | NmtState | tuple[int, int] | SdoMessage | bytes
)


def _decode_time(data: bytes | bytearray | memoryview) -> bytes:
    _need_len(data, 6, "TIME")
    return bytes(data)


_FrameDecoder = Callable[[bytes | bytearray | memoryview], Cia402Payload]
#: the payload decoder of each kind of frame this codec maps (PDOs 2..4 have none)
_FRAME_DECODERS: dict[FrameKind, _FrameDecoder] = {
    FrameKind.TPDO1: decode_tpdo1,
    FrameKind.RPDO1: decode_rpdo1,
    FrameKind.SYNC: decode_sync,
    FrameKind.HEARTBEAT: decode_heartbeat,
    FrameKind.EMCY: decode_emcy,
    FrameKind.NMT: decode_nmt,
    FrameKind.SDO_RX: decode_sdo_request,
    FrameKind.SDO_TX: decode_sdo_response,
    FrameKind.TIME: _decode_time,
}


def decode_frame(cob: int, data: bytes | bytearray | memoryview) -> tuple[FrameKind, int, Cia402Payload]:
    """(kind, node id, payload) for any frame of the table.

    Payloads: NMT -> (command, target node); SYNC -> counter or None; TIME -> the 6 raw bytes;
    EMCY -> Emcy; HEARTBEAT -> NmtState; RPDO1 -> (controlword, torque ‰); TPDO1 ->
    (statusword, position counts); SDO_RX -> request, SDO_TX -> response (SdoMessage).
    PDOs 2..4 have no mapping here: UnknownFrameError.
    """
    kind, node = classify(cob)
    decoder = _FRAME_DECODERS.get(kind)
    if decoder is None:
        raise UnknownFrameError(f"COB-ID 0x{cob:03X} ({kind.name}) has no mapping in this codec")
    return kind, node, decoder(data)

"""An emulated CiA 402 servo drive in cyclic synchronous torque mode (one CANopen node per stage).

What it does, as a real drive would (CiA 301 v4.2, CiA 402-2):

- **NMT**: boot-up heartbeat ``0x700+n [00]`` then PRE-OPERATIONAL; start / stop / enter pre-op /
  reset node (object dictionary back to defaults, 402 state machine reset) / reset communication
  (0x1000..0x1FFF back to defaults), each reset followed by a new boot-up message. PDOs are
  processed only in OPERATIONAL; SDO is served except in STOPPED; heartbeats in every state.
  Leaving OPERATIONAL zeroes the latched target torque.
- **SDO server**: python-canopen's ``LocalNode`` with ``drivers/cia402/rmtc_cst_drive.eds``. Live
  objects (0x6041 statusword, 0x6064 position = the last encoder sample in counts, 0x606C velocity,
  0x6061 mode display, 0x6077 torque actual, 0x1001 error register, 0x6040 last controlword) are
  answered from the drive state. Writes act: 0x6040 controlword (the state machine), 0x6060 mode,
  0x6071 target torque, 0x6072 max torque, 0x6076 rated torque, 0x605A quick stop option,
  0x607D software position limits, 0x607E polarity (bit 7: 0x6064 and TPDO1 position × −1, bit 6:
  0x606C × −1; torque is not affected), 0x1016 consumer / 0x1017 producer heartbeat time, 0x1400/0x1600
  and 0x1800/0x1A00 (RPDO1/TPDO1 COB-ID incl. bit 31 "not valid", transmission type, mapping).
- **Modes** (0x6060): 10 (CST) is the only mode with motion. The other modes advertised in 0x6502
  (8 CSP, 9 CSV) and 0 (no mode) are accepted and displayed in 0x6061 but apply no torque; any
  other value is refused with SDO abort 0x06090030 (value range).
- **402 state machine** driven by the controlword (RPDO1 or SDO 0x6040), statusword in TPDO1 and
  0x6041; fault -> EMCY (error code, error register 0x1001) + statusword fault bit, fault reset on
  the rising edge of controlword bit 7 (EMCY "error reset" 0x0000 is sent); quick stop (transition
  11): zero torque, the stage coasts; with 0x605A in 0..3 the drive passes to SWITCH ON DISABLED
  (transition 12) once the stage is at rest (below one encoder count per period), with 5..8 it
  stays in QUICK STOP ACTIVE.
- **Torque** is applied only in OPERATION ENABLED with mode 10 and NMT OPERATIONAL: target torque
  (‰ of 0x6076) clamped to ±0x6072, then to an injected torque limit; torque towards a violated
  software position limit (0x607D) is cut and statusword bit 11 (internal limit active) set. The
  plant input is u = torque / torque_nm_per_v (volts of the control law). Otherwise u = 0.
- **Heartbeat consumer** (0x1016 sub 1 = master node << 16 | time ms): monitoring starts with the
  first heartbeat of that node (CiA 301 §7.2.8.3.2.2); if none follows within the time, the drive
  faults itself with EMCY 0x8130 (life guard / heartbeat error, error register 0x11) and disables
  torque, as a drive that loses its master must. The NMT state is kept (as 0x1029 = 1 would).
- **TPDO1** is sent on SYNC (transmission type 1..240: every n-th SYNC; 0 is treated as 1),
  only in OPERATIONAL and when its COB-ID is valid.

Timing is not this class's business: the :class:`~rmtc_hil.edge.emulator.emulator.Emulator` decides
when a SYNC integrates the plant (lockstep / real time) and then asks each drive for its TPDO.
"""

from __future__ import annotations

import contextlib
import struct
import threading
from pathlib import Path
from typing import Any, Protocol

import can
import canopen
from canopen.sdo import SdoAbortedError

from rmtc_hil.config.emulator import Cia402Options
from rmtc_hil.config.resources import default_eds_path
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.edge.emulator.plant_bank import PlantBank
from rmtc_hil.edge.transport import Frame
from rmtc_hil.errors import ProtocolError

DEFAULT_EDS = default_eds_path()

#: modes (0x6060) that produce motion
_MOTION_MODES = (int(co.ModeOfOperation.CYCLIC_SYNC_TORQUE),)
_Obj = co.Obj
#: objects written over SDO that change the application's settings / the heartbeat set-up
_APP_CONFIG_OBJECTS = (_Obj.MAX_TORQUE, _Obj.MOTOR_RATED_TORQUE, _Obj.SOFTWARE_POSITION_LIMIT,
                       _Obj.QUICK_STOP_OPTION_CODE, _Obj.POLARITY)
_HEARTBEAT_OBJECTS = (_Obj.CONSUMER_HEARTBEAT_TIME, _Obj.PRODUCER_HEARTBEAT_TIME)
_PDO_OBJECTS = (_Obj.RPDO1_COMM, _Obj.RPDO1_MAPPING, _Obj.TPDO1_COMM, _Obj.TPDO1_MAPPING)
#: live values the drive reports: an SDO write to them is refused (read only)
_READ_ONLY_OBJECTS = (_Obj.STATUSWORD, _Obj.POSITION_ACTUAL, _Obj.VELOCITY_ACTUAL, _Obj.MODES_OF_OPERATION_DISPLAY,
                      _Obj.TORQUE_ACTUAL)

#: objects answered from the drive state, not the object dictionary: the attribute that holds each
_LIVE_ATTRS: dict[int, str] = {
    _Obj.STATUSWORD: "statusword",
    _Obj.POSITION_ACTUAL: "position_counts",
    _Obj.VELOCITY_ACTUAL: "velocity_counts_s",
    _Obj.MODES_OF_OPERATION_DISPLAY: "mode",  # a mode is displayed as soon as it is accepted
    _Obj.TORQUE_ACTUAL: "torque_actual_permille",
    _Obj.ERROR_REGISTER: "error_register",
    _Obj.CONTROLWORD: "controlword",
    _Obj.TARGET_TORQUE: "target_permille",
    _Obj.MODES_OF_OPERATION: "mode",
}

_DEFAULT_TPDO = tuple((o.index, o.subindex, o.bit_length) for o in co.TPDO1_MAPPING)
_DEFAULT_RPDO = tuple((o.index, o.subindex, o.bit_length) for o in co.RPDO1_MAPPING)
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")


class Host(Protocol):
    """What a drive needs from the emulator that owns the bus."""

    bank: PlantBank
    period_s: float

    def send(self, arbitration_id: int, data: bytes | bytearray) -> None:
        """Send a standard-id frame now, bypassing fault injection; a bus error is counted, never raised."""
        ...

    def send_cyclic(self, stage: int, msg: can.Message) -> None:
        """Send stage ``stage``'s cyclic frame (TPDO1 / encoder estimates), subject to drop/delay injection."""
        ...

    def torque_limit_nm(self, stage: int) -> float | None:
        """The injected torque limit [N·m] of stage ``stage`` now (None: no limit injected)."""
        ...

    def heartbeat_lost(self, stage: int) -> bool:
        """True while an injected lost-heartbeat fault should suppress stage ``stage``'s heartbeats."""
        ...

    def count(self, key: str, n: int = 1) -> None:
        """Add ``n`` to the emulator's counter ``key`` (reported by its summary)."""
        ...


class EmulatedNode:
    """What every emulated drive is: the node of stage ``index`` on its host's bus, with the stage's
    scaling, a lock for the state its frames change, and whether it has booted. A protocol subclass
    checks ``node_id`` against its id range and adds its options, frames and state."""

    def __init__(self, host: Host, index: int, name: str, node_id: int, scaling: AxisScaling) -> None:
        self.host = host
        self.index = index
        self.name = name
        self.node_id = node_id
        self.scaling = scaling
        self._lock = threading.Lock()
        self.booted = False


def _pdo_map_struct(entries: tuple[tuple[int, int, int], ...], od: Any) -> tuple[list[Any], int]:
    """OD variables of a mapping and the total byte length."""
    variables = []
    nbits = 0
    for index, sub, bits in entries:
        try:
            obj = od[index]
            if not isinstance(obj, canopen.objectdictionary.ODVariable):
                obj = obj[sub]
        except KeyError:
            raise SdoAbortedError(co.SDO_ABORT_NO_OBJECT) from None
        if not getattr(obj, "pdo_mappable", False):
            raise SdoAbortedError(co.SDO_ABORT_NOT_MAPPABLE)  # the EDS says PDOMapping=0 (e.g. 0x1018:01)
        if len(obj) != bits:
            raise SdoAbortedError(co.SDO_ABORT_LENGTH)
        variables.append(obj)
        nbits += bits
    if nbits > co.PDO_MAX_BITS or nbits % 8:
        raise SdoAbortedError(co.SDO_ABORT_PDO_LENGTH)
    return variables, nbits // 8


class EmulatedCia402Drive(EmulatedNode):
    """One CiA 402 node. Feed it frames with :meth:`handle`; it sends through its host."""

    def __init__(
        self,
        host: Host,
        index: int,
        name: str,
        node_id: int,
        scaling: AxisScaling,
        options: Cia402Options,
        network: canopen.Network,
        *,
        inline_sdo: bool,
        eds: str | Path | None = None,
    ) -> None:
        super().__init__(host, index, name, co.check_node_id(node_id), scaling)
        self.options = options
        self.local = canopen.LocalNode(node_id, str(eds or options.eds or DEFAULT_EDS))
        # We produce heartbeats and follow NMT ourselves: keep LocalNode's NmtSlave (its own
        # send_periodic heartbeat thread, its NMT subscription) out of the picture.
        cbs = self.local._write_callbacks
        if self.local.nmt.on_write in cbs:
            cbs.remove(self.local.nmt.on_write)
        self.local.add_read_callback(self._on_sdo_read)
        self.local.add_write_callback(self._on_sdo_write)
        network.add_node(self.local)
        network.unsubscribe(co.COB_NMT, self.local.nmt.on_command)
        network.unsubscribe(self.local.sdo.rx_cobid, self.local.sdo.on_request)
        network.subscribe(self.local.sdo.rx_cobid, self.sdo_request)
        self.inline_sdo = inline_sdo
        #: "at rest" for the end of a quick stop: below one encoder count per plant period
        self._rest_velocity_mps = scaling.resolution_m / host.period_s

        self.sdo_rx_id = co.cob_id(co.FrameKind.SDO_RX, node_id)
        self.heartbeat_id = co.cob_id(co.FrameKind.HEARTBEAT, node_id)
        self.emcy_id = co.cob_id(co.FrameKind.EMCY, node_id)
        #: identifiers this drive consumes besides NMT and SYNC (mutated when PDO COB-IDs change)
        self.rx_ids: set[int] = set()
        self._tpdo_msg = Frame(arbitration_id=0, data=bytearray(co.TPDO1_DLC), is_extended_id=False)
        self.emcy_log: list[tuple[int, int]] = []  #: (error code, error register) of every EMCY sent
        self._reset_application()

    # ------------------------------------------------------------------------------------------
    # state
    # ------------------------------------------------------------------------------------------
    def _reset_application(self) -> None:
        self.local.data_store.clear()
        self._load_defaults()
        self.state = co.Cia402State.SWITCH_ON_DISABLED  # transitions 0 and 1 happen at power-up
        self.controlword = 0
        self.target_permille = 0
        self.mode = 0
        self.error_register = 0
        self._torque_off()
        self._reset_communication()

    def _reset_communication(self) -> None:
        for idx in [k for k in self.local.data_store if co.COMM_PROFILE_FIRST <= k <= co.COMM_PROFILE_LAST]:
            del self.local.data_store[idx]
        self._load_comm_defaults()
        self.nmt = co.NmtState.BOOTUP
        self._next_hb_ns: int | None = None
        self._consumer_deadline_ns: int | None = None
        self._sync_count = 0
        self._read_heartbeat_config()
        self._compile_pdos()
        self._read_app_config()

    def _store(self, entry: co.ObjectEntry, value: int) -> None:
        self.local.data_store.setdefault(entry.index, {})[entry.subindex] = co.encode_value(entry.data_type, value)

    def _load_defaults(self) -> None:
        sc = self.scaling
        self._store(co.OD_MOTOR_RATED_TORQUE, sc.rated_torque_mnm)
        self._store(co.OD_MAX_TORQUE, sc.max_torque_permille)
        self._store(co.OD_POSITION_ENCODER_RESOLUTION_INCREMENTS, sc.encoder_counts_per_rev)
        self._load_comm_defaults()

    def _load_comm_defaults(self) -> None:
        o = self.options
        if o.producer_heartbeat_ms is not None:
            self._store(co.OD_PRODUCER_HEARTBEAT_TIME, o.producer_heartbeat_ms)
        if o.consumer_heartbeat_ms:
            self._store(co.OD_CONSUMER_HEARTBEAT_TIME_1,
                        co.consumer_heartbeat_value(o.master_node_id, o.consumer_heartbeat_ms))

    def _od_var(self, index: int, sub: int) -> Any:
        obj = self.local.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        return obj

    def _od_int(self, index: int, sub: int, override: tuple[int, int, bytes] | None = None) -> int:
        if override is not None and override[0] == index and override[1] == sub:
            raw = override[2]
        else:
            raw = self.local.get_data(index, sub)
        return int(self._od_var(index, sub).decode_raw(raw))

    def _entry_int(self, entry: co.ObjectEntry, override: tuple[int, int, bytes] | None = None) -> int:
        return self._od_int(entry.index, entry.subindex, override)

    def _read_heartbeat_config(self, override: tuple[int, int, bytes] | None = None) -> None:
        self.producer_hb_ms = self._entry_int(co.OD_PRODUCER_HEARTBEAT_TIME, override)
        consumer = self._entry_int(co.OD_CONSUMER_HEARTBEAT_TIME_1, override)
        self.consumer_node, self.consumer_ms = co.consumer_heartbeat_fields(consumer)
        self.rx_ids.discard(getattr(self, "_consumer_hb_id", -1))
        self._consumer_hb_id = co.COB_HEARTBEAT_BASE + self.consumer_node
        if self.consumer_ms and self.consumer_node:
            self.rx_ids.add(self._consumer_hb_id)
        self._consumer_deadline_ns = None  # (re)start on the next heartbeat received

    def _read_app_config(self, override: tuple[int, int, bytes] | None = None) -> None:
        self.rated_mnm = self._entry_int(co.OD_MOTOR_RATED_TORQUE, override)
        self.max_permille = self._entry_int(co.OD_MAX_TORQUE, override)
        self.limit_min = self._entry_int(co.OD_SOFTWARE_POSITION_LIMIT_MIN, override)
        self.limit_max = self._entry_int(co.OD_SOFTWARE_POSITION_LIMIT_MAX, override)
        self.quick_stop_code = self._entry_int(co.OD_QUICK_STOP_OPTION_CODE, override)
        pol = co.OD_POLARITY
        has_polarity = pol.index in self.local.object_dictionary  # a custom EDS may lack 0x607E
        self.polarity = self._entry_int(pol, override) if has_polarity else 0

    def _mapping(self, map_index: int, override: tuple[int, int, bytes] | None) -> tuple[tuple[int, int, int], ...]:
        n = self._od_int(map_index, co.PDO_MAPPING_COUNT, override)
        return tuple(co.mapping_fields(self._od_int(map_index, sub, override)) for sub in range(1, n + 1))

    def _compile_pdos(self, override: tuple[int, int, bytes] | None = None) -> None:
        od = self.local.object_dictionary
        rcob = self._entry_int(co.OD_RPDO1_COB_ID, override)
        tcob = self._entry_int(co.OD_TPDO1_COB_ID, override)
        rmap = self._mapping(_Obj.RPDO1_MAPPING, override)
        tmap = self._mapping(_Obj.TPDO1_MAPPING, override)
        rvars, rlen = _pdo_map_struct(rmap, od)
        tvars, tlen = _pdo_map_struct(tmap, od)
        self.tpdo_trans = self._entry_int(co.OD_TPDO1_TRANSMISSION_TYPE, override)
        self.rx_ids.discard(getattr(self, "rpdo_id", -1))
        self.rpdo_id = rcob & co.PDO_COB_ID_MASK
        self.rpdo_valid = not rcob & co.PDO_COB_ID_NOT_VALID and bool(rmap)
        if self.rpdo_valid:
            self.rx_ids.add(self.rpdo_id)
        self.tpdo_id = tcob & co.PDO_COB_ID_MASK
        self.tpdo_valid = not tcob & co.PDO_COB_ID_NOT_VALID and bool(tmap)
        self._rpdo_default = rmap == _DEFAULT_RPDO
        self._tpdo_default = tmap == _DEFAULT_TPDO
        self._rpdo_vars, self._rpdo_len = rvars, rlen
        self._tpdo_vars = tvars
        self._tpdo_msg = Frame(arbitration_id=self.tpdo_id, data=bytearray(tlen), is_extended_id=False)
        if self.inline_sdo:
            self.rx_ids.add(self.sdo_rx_id)

    # ------------------------------------------------------------------------------------------
    # live values
    # ------------------------------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        """0x6041 (and TPDO1): the 402 state's bits, remote (bit 9) and, while a 0x607D software limit
        cuts torque, internal limit active (bit 11)."""
        extra = co.SW_REMOTE | (co.SW_INTERNAL_LIMIT_ACTIVE if self.internal_limit else 0)
        return co.statusword_for_state(self.state, extra_bits=extra)

    @property
    def position_counts(self) -> int:
        """0x6064 (and TPDO1): the encoder sample in counts, × −1 with 0x607E bit 7 (position polarity)."""
        c = self.scaling.counts_from_position_m(self.host.bank.sample_m[self.index])
        return -c if self.polarity & co.POLARITY_POSITION else c

    @property
    def velocity_counts_s(self) -> int:
        """0x606C, × −1 with 0x607E bit 6 (velocity polarity)."""
        c = self.scaling.counts_s_from_velocity_m_s(self.host.bank.plants[self.index].velocity_mps)
        return -c if self.polarity & co.POLARITY_VELOCITY else c

    def _live(self, index: int, sub: int) -> int | None:
        attr = _LIVE_ATTRS.get(index)
        if attr is None:
            return None
        value: int = getattr(self, attr)
        return value

    # ------------------------------------------------------------------------------------------
    # SDO (canopen LocalNode callbacks; may run on the Notifier thread)
    # ------------------------------------------------------------------------------------------
    def sdo_request(self, can_id: int, data: bytearray | bytes, timestamp: float) -> None:
        """Serve one SDO request frame (``timestamp`` in s) through the LocalNode; ignored in STOPPED
        and before boot-up, a reserved client command is aborted. May run on the Notifier thread."""
        if self.nmt in (co.NmtState.STOPPED, co.NmtState.BOOTUP):
            return  # no SDO in STOPPED (and before boot-up)
        self.host.count("sdo_requests")
        if len(data) == co.SDO_DLC and co.sdo_client_command(data) == co.SDO_CCS_RESERVED:
            index, sub = co.sdo_address(data)
            self.host.send(co.cob_id(co.FrameKind.SDO_TX, self.node_id), co.encode_sdo_abort(index, sub,
                                                                                            co.SDO_ABORT_COMMAND))
            return
        self.local.sdo.on_request(can_id, data, timestamp)

    def _on_sdo_read(self, index: int, subindex: int, od: Any) -> int | None:
        return self._live(index, subindex)

    def _on_sdo_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        raw = bytes(data)
        value = od.decode_raw(raw)
        ov = (index, subindex, raw)
        with self._lock:
            if index == _Obj.CONTROLWORD:
                self._apply_controlword(int(value))
            elif index == _Obj.MODES_OF_OPERATION:
                self._set_mode(int(value))
            elif index == _Obj.TARGET_TORQUE:
                self.target_permille = int(value)
            elif index in _APP_CONFIG_OBJECTS:
                self._read_app_config(ov)
            elif index in _HEARTBEAT_OBJECTS:
                self._read_heartbeat_config(ov)
                self._next_hb_ns = None  # restart the producer timer at the next service
            elif index in _PDO_OBJECTS:
                self._check_pdo_write(index, subindex, int(value))
                self._compile_pdos(ov)
            elif index in _READ_ONLY_OBJECTS:
                raise SdoAbortedError(co.SDO_ABORT_READ_ONLY)

    def _check_pdo_write(self, index: int, subindex: int, value: int) -> None:
        """CiA 301's order for changing a PDO: make it invalid (COB-ID bit 31), set the mapping's
        sub-index 0 to 0, write the entries, set sub-index 0, make it valid. Anything else is aborted,
        and so is a transmission type or event timer this emulator does not produce."""
        rpdo = index in (_Obj.RPDO1_COMM, _Obj.RPDO1_MAPPING)
        comm = _Obj.RPDO1_COMM if rpdo else _Obj.TPDO1_COMM
        valid = not self._od_int(comm, co.PDO_COMM_COB_ID) & co.PDO_COB_ID_NOT_VALID
        if index in (_Obj.RPDO1_MAPPING, _Obj.TPDO1_MAPPING):
            if valid:
                raise SdoAbortedError(co.SDO_ABORT_UNSUPPORTED_ACCESS)  # the PDO must be invalid first
            if subindex >= 1 and self._od_int(index, co.PDO_MAPPING_COUNT):
                raise SdoAbortedError(co.SDO_ABORT_UNSUPPORTED_ACCESS)  # sub-index 0 must be 0 first
            if subindex >= 1 and value:  # the entry itself: an object that exists, is mappable, of that length
                _pdo_map_struct((co.mapping_fields(value),), self.local.object_dictionary)
        if index == _Obj.TPDO1_COMM:
            if subindex == co.PDO_COMM_TRANSMISSION_TYPE and not 1 <= value <= co.SYNC_COUNTER_MAX:
                raise SdoAbortedError(co.SDO_ABORT_VALUE_RANGE)  # only synchronous TPDOs (1..240) are produced
            if subindex == co.PDO_COMM_EVENT_TIMER and value:
                raise SdoAbortedError(co.SDO_ABORT_VALUE_RANGE)  # no event timer: it would never fire

    def _set_mode(self, mode: int) -> None:
        supported = self._entry_int(co.OD_SUPPORTED_DRIVE_MODES)
        ok = mode == 0 or (mode > 0 and supported & (1 << (mode - 1)))
        if not ok:
            raise SdoAbortedError(co.SDO_ABORT_VALUE_RANGE)
        self.mode = mode

    # ------------------------------------------------------------------------------------------
    # frames
    # ------------------------------------------------------------------------------------------
    def handle(self, arbitration_id: int, data: bytes | bytearray, now_ns: int) -> None:
        """A received frame: NMT, RPDO1, the master's heartbeat, or (inline mode) an SDO request."""
        if arbitration_id == co.COB_NMT:
            self._on_nmt(data, now_ns)
        elif arbitration_id == self.rpdo_id and self.rpdo_valid:
            if self.nmt is co.NmtState.OPERATIONAL:
                with self._lock:
                    self._on_rpdo(data)
        elif arbitration_id == self._consumer_hb_id:
            if len(data) != 1:  # a heartbeat is one byte (the NMT state): anything else arms nothing
                self.host.count("rx_malformed")
            elif self.consumer_ms:
                self._consumer_deadline_ns = now_ns + self.consumer_ms * 1_000_000
        elif arbitration_id == self.sdo_rx_id and self.inline_sdo and len(data) == co.SDO_DLC:
            self.sdo_request(arbitration_id, bytearray(data), now_ns * 1e-9)

    def _on_rpdo(self, data: bytes | bytearray) -> None:
        want = co.RPDO1_DLC if self._rpdo_default else self._rpdo_len
        if len(data) != want:  # CiA 301: not processed, and said so
            self.host.count("rx_malformed")
            self._emcy(co.EMCY_PDO_LENGTH_ERROR if len(data) < want else co.EMCY_PDO_LENGTH_EXCEEDED,
                       co.ERR_REG_GENERIC | co.ERR_REG_COMMUNICATION)
            return
        if self._rpdo_default:
            cw, torque = co.decode_rpdo1(data)
            self.target_permille = torque
            # level-triggered, as in a real drive: an unchanged controlword still takes a transition
            # that became possible meanwhile (e.g. shutdown held through quick stop -> switch on disabled)
            self._apply_controlword(cw)
            return
        offset = 0
        for var in self._rpdo_vars:
            n = len(var) // 8
            value = int(var.decode_raw(bytes(data[offset : offset + n])))
            offset += n
            if var.index == _Obj.CONTROLWORD:
                self._apply_controlword(value)
            elif var.index == _Obj.TARGET_TORQUE:
                self.target_permille = value
            elif var.index == _Obj.MODES_OF_OPERATION:
                with contextlib.suppress(SdoAbortedError):
                    self._set_mode(value)
            elif var.index == _Obj.MAX_TORQUE:
                self.max_permille = value

    def _on_nmt(self, data: bytes | bytearray, now_ns: int) -> None:
        try:
            command, node = co.decode_nmt(data)
        except ProtocolError:
            self.host.count("rx_malformed")
            return
        if node not in (0, self.node_id):
            return
        with self._lock:
            if command is co.NmtCommand.START_REMOTE_NODE:
                self.nmt = co.NmtState.OPERATIONAL
            elif command is co.NmtCommand.STOP_REMOTE_NODE:
                self._leave_operational()
                self.nmt = co.NmtState.STOPPED
            elif command is co.NmtCommand.ENTER_PRE_OPERATIONAL:
                self._leave_operational()
                self.nmt = co.NmtState.PRE_OPERATIONAL
            elif command is co.NmtCommand.RESET_NODE:
                self._reset_application()
                self.boot(now_ns)
            elif command is co.NmtCommand.RESET_COMMUNICATION:
                self._leave_operational()
                self._reset_communication()
                self.boot(now_ns)

    def _leave_operational(self) -> None:
        self.target_permille = 0

    def boot(self, now_ns: int) -> None:
        """Power-up / end of a reset: send the boot-up message, enter PRE-OPERATIONAL."""
        self.host.send(self.heartbeat_id, co.encode_heartbeat(co.NmtState.BOOTUP))
        self.nmt = co.NmtState.PRE_OPERATIONAL
        self._next_hb_ns = None
        self.booted = True

    # ------------------------------------------------------------------------------------------
    # the 402 state machine
    # ------------------------------------------------------------------------------------------
    def _apply_controlword(self, cw: int) -> None:
        prev = self.controlword
        self.controlword = cw
        new_state, transition = co.drive_transition(self.state, cw, prev)
        if transition is None:
            return
        if transition == co.TRANSITION_FAULT_RESET:
            self.error_register = 0
            self._emcy(co.EMCY_ERROR_RESET, 0)
        if new_state is not co.Cia402State.OPERATION_ENABLED:
            self.target_permille = 0
        self.state = new_state

    def fault(self, error_code: int = co.EMCY_DEVICE_HARDWARE, error_register: int = co.ERR_REG_GENERIC) -> None:
        """Fault the drive (transitions 13 + 14): EMCY, error register, statusword fault, torque off."""
        with self._lock:
            self.error_register = (error_register | co.ERR_REG_GENERIC) & 0xFF
            self.state = co.Cia402State.FAULT
            self.target_permille = 0
            self.torque_actual_permille = 0
            self.host.count("faults")
            self._emcy(error_code & 0xFFFF, self.error_register)

    def _emcy(self, code: int, register: int) -> None:
        self.emcy_log.append((code, register))
        if self.nmt is co.NmtState.STOPPED:  # CiA 301: no EMCY in STOPPED (the error is still latched)
            self.host.count("emcy_suppressed_stopped")
            return
        self.host.send(self.emcy_id, co.encode_emcy(code, register))

    @property
    def torque_enabled(self) -> bool:
        """The power stage is on and follows the target torque (operation enabled, a motion mode)."""
        return (self.state is co.Cia402State.OPERATION_ENABLED and self.mode in _MOTION_MODES
                and self.nmt is co.NmtState.OPERATIONAL)

    def _torque_off(self) -> None:
        """What the drive reports while it applies no torque: 0x6077 torque actual 0, no internal limit."""
        self.torque_actual_permille = 0
        self.internal_limit = False

    def applied_u_v(self, torque_limit_nm: float | None) -> float:
        """The set-point the drive takes now (volts of u); records 0x6077 torque actual."""
        with self._lock:
            if not self.torque_enabled:
                self._torque_off()
                return 0.0
            p = self.target_permille
            m = self.max_permille
            if p > m:
                p = m
            elif p < -m:
                p = -m
            torque_nm = p * self.rated_mnm * 1e-3 * 1e-3
            if torque_limit_nm is not None:
                if torque_nm > torque_limit_nm:
                    torque_nm = torque_limit_nm
                elif torque_nm < -torque_limit_nm:
                    torque_nm = -torque_limit_nm
            pos = self.position_counts
            self.internal_limit = False
            if (pos >= self.limit_max and torque_nm > 0.0) or (pos <= self.limit_min and torque_nm < 0.0):
                torque_nm = 0.0
                self.internal_limit = True
            self.torque_actual_permille = round(torque_nm * 1e6 / self.rated_mnm) if self.rated_mnm else 0
            return torque_nm / self.scaling.torque_nm_per_v

    def after_step(self) -> None:
        """Automatic transitions that depend on the plant (quick stop completed)."""
        if (
            self.state is co.Cia402State.QUICK_STOP_ACTIVE
            and self.quick_stop_code in co.QUICK_STOP_OPTIONS_DISABLE
            and abs(self.host.bank.plants[self.index].velocity_mps) <= self._rest_velocity_mps
        ):
            with self._lock:
                self.state = co.Cia402State.SWITCH_ON_DISABLED
                self.target_permille = 0

    def on_sync(self) -> None:
        """After the SYNC's encoder sample: send TPDO1 if it is due."""
        if self.nmt is not co.NmtState.OPERATIONAL or not self.tpdo_valid:
            return
        trans = self.tpdo_trans
        if trans > co.SYNC_COUNTER_MAX:
            return  # event-driven types (254/255) are not produced on SYNC
        self._sync_count += 1
        if trans > 1 and self._sync_count % trans:
            return
        msg = self._tpdo_msg
        if self._tpdo_default:
            co.pack_tpdo1_into(msg.data, self.statusword, self.position_counts)
        else:
            offset = 0
            for var in self._tpdo_vars:
                live = self._live(var.index, var.subindex)
                raw = var.encode_raw(live if live is not None else self._od_int(var.index, var.subindex))
                msg.data[offset : offset + len(raw)] = raw
                offset += len(raw)
        self.host.send_cyclic(self.index, msg)

    def service(self, now_ns: int) -> None:
        """Heartbeat producer and consumer timers."""
        if self.producer_hb_ms:
            nxt = self._next_hb_ns
            if nxt is None:
                self._next_hb_ns = now_ns + self.producer_hb_ms * 1_000_000
            elif now_ns >= nxt:
                self._next_hb_ns = nxt + self.producer_hb_ms * 1_000_000
                if self._next_hb_ns <= now_ns:  # fell behind (a stall): do not burst
                    self._next_hb_ns = now_ns + self.producer_hb_ms * 1_000_000
                if not self.host.heartbeat_lost(self.index):
                    self.host.send(self.heartbeat_id, co.encode_heartbeat(self.nmt))
                else:
                    self.host.count("heartbeats_suppressed")
        deadline = self._consumer_deadline_ns
        if deadline is not None and now_ns > deadline:
            self._consumer_deadline_ns = None  # re-armed by the next heartbeat
            self.host.count("heartbeat_timeouts")
            self.fault(co.EMCY_HEARTBEAT_ERROR, co.ERR_REG_GENERIC | co.ERR_REG_COMMUNICATION)

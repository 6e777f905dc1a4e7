"""A CiA 402 servo drive in cyclic synchronous torque (CST, mode 10), and the CANopen master role.

Two objects:

* :class:`Cia402Master` -- what the bus owner (the daemon) does once per bus: SYNC every cycle
  (:meth:`Cia402Master.send_sync`), its own heartbeat (0x700 + ``master_node_id``, default 0x7F)
  so the drives' consumer heartbeat (0x1016) sees a dead master (kill -9) and disables, and the
  start-up SDO session (:meth:`Cia402Master.sdo_session`).
* :class:`Cia402Drive` -- one node, implementing :class:`rmtc_hil.edge.drives.base.Drive`.

Start-up (blocking, may take 10..100 ms per drive). ``configure()`` uses the **canopen** library on
a *separate* python-can bus on the same channel (``CanTransport.open_sibling_bus``), because canopen
needs its Notifier thread and the loop's transport is single-threaded. While that session is open the
master's heartbeat is produced by canopen's periodic task on the sibling bus. The session is
closed before cyclic operation: SDO is not kept for ctl-time use (``ctl`` talks to the daemon,
which would have to re-open a session while holding the loop -- not needed yet). The SDO frames
the loop's transport also sees during configure are routed to the drive and ignored (counted).

Sequence: NMT enter pre-operational; read 0x1000 (device profile 402) and 0x6076 (must match the
scaling's rated torque, else the per-mille scaling is wrong); 0x1017 producer heartbeat; 0x1005
SYNC COB-ID (consumer) and 0x1006 period; RPDO1/TPDO1 mapping from the EDS (checked against the
codec's fixed layout; programmed with the CiA 301 procedure: invalidate COB-ID, count 0, entries,
count, transmission type 1, valid COB-ID); 0x6060 = 10 read back from 0x6061; 0x6072 max torque;
0x607D software limits (if configured); 0x1016 consumer heartbeat on the master; NMT start, wait
for a heartbeat showing OPERATIONAL.

Cyclic: the daemon calls ``master.begin_cycle(now)`` (heartbeat if due + SYNC); each drive answers
SYNC with TPDO1 (statusword, position counts) and applies the RPDO1 (controlword, target torque ‰)
received before the next SYNC. ``enable()``, ``quick_stop()``, ``disable()`` and ``clear_fault()``
send their own SYNC after their RPDO (synchronous RPDOs take effect only on SYNC).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen

from rmtc_hil.config.resources import default_eds_path
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol.cia402 import DEVICE_PROFILE_402, emcy_text
from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.edge.drives.base import DriveBase, DriveOptions, DriveState
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import BusError, DriveError, DriveFault, ProtocolError, TimeoutError_

DEFAULT_EDS = default_eds_path()
_ENABLE_STEP_S = 0.005  #: enable/clear_fault: one SYNC + wait for the TPDO at most this long

@dataclass(frozen=True)
class Cia402Options(DriveOptions):
    """Times and limits of one CiA 402 drive (built from the ``drives:`` config by the factory)."""

    heartbeat_period_s: float = 0.05  #: drive producer heartbeat (0x1017)
    master_heartbeat_timeout_s: float = 0.2  #: drive-side consumer time (0x1016)
    sdo_timeout_s: float = 0.5
    software_limits_m: tuple[float, float] | None = None
    eds_path: Path = DEFAULT_EDS


class Cia402Master:
    """The CANopen master role of the bus owner: SYNC, its own heartbeat, the SDO session."""

    def __init__(
        self,
        transport: CanTransport,
        *,
        node_id: int = 0x7F,
        heartbeat_period_s: float = 0.05,
        sync_counter: bool = False,
        network_factory: Callable[[], canopen.Network] | None = None,
    ) -> None:
        self.transport = transport
        self.node_id = co.check_node_id(node_id)
        self.heartbeat_period_ns = int(heartbeat_period_s * 1e9)
        self.sync_counter = sync_counter
        self.heartbeat_cob = co.cob_id(co.FrameKind.HEARTBEAT, node_id)
        self._heartbeat_data = co.encode_heartbeat(co.NmtState.OPERATIONAL)
        self._next_heartbeat_ns: int | None = None
        self._counter = 0
        self._network_factory = network_factory
        self._session: canopen.Network | None = None
        self._session_depth = 0
        self.syncs_sent = 0
        self.heartbeats_sent = 0
        self.own_frames_seen = 0
        # our own frames echoed by the sibling (SDO-phase) bus: not "unknown ids"
        for cob in (co.COB_NMT, co.COB_SYNC, self.heartbeat_cob):
            transport.register(cob, self._on_own_frame)

    def _on_own_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
        self.own_frames_seen += 1

    # --- cyclic ----------------------------------------------------------------------------------
    def send_sync(self) -> bool:
        """Send one SYNC (with a counter cycling 1..240 if ``sync_counter``); False if the TX queue dropped it."""
        if self.sync_counter:
            self._counter = self._counter % co.SYNC_COUNTER_MAX + 1
            data = co.encode_sync(self._counter)
        else:
            data = b""
        self.syncs_sent += 1
        return self.transport.send(co.COB_SYNC, data)

    def tick(self, now_ns: int) -> None:
        """Send the master heartbeat when it is due (call every cycle)."""
        nxt = self._next_heartbeat_ns
        if nxt is None or now_ns >= nxt:
            self._next_heartbeat_ns = now_ns + self.heartbeat_period_ns
            self.heartbeats_sent += 1
            self.transport.send(self.heartbeat_cob, self._heartbeat_data)

    def begin_cycle(self, now_ns: int) -> None:
        """Start of a control cycle: heartbeat if due, then SYNC."""
        self.tick(now_ns)
        self.send_sync()

    def send_nmt(self, command: co.NmtCommand, node_id: int = 0) -> bool:
        """Send an NMT command to ``node_id`` (0: every node); False if the TX queue dropped it."""
        return self.transport.send(co.COB_NMT, co.encode_nmt(command, node_id))

    # --- start-up SDO session --------------------------------------------------------------------
    def _open_network(self) -> canopen.Network:
        if self._network_factory is not None:
            return self._network_factory()
        bus = self.transport.open_sibling_bus()
        network = canopen.Network(bus)
        network.connect()
        return network

    @contextlib.contextmanager
    def sdo_session(self) -> Iterator[canopen.Network]:
        """A canopen Network on a sibling bus, with the master heartbeat produced by canopen.

        Re-entrant: nested sessions share the network. Closed (notifier stopped, bus shut down)
        when the outermost ``with`` ends.
        """
        if self._session is not None:
            self._session_depth += 1
            try:
                yield self._session
            finally:
                self._session_depth -= 1
            return
        try:
            network = self._open_network()
        except (can.CanError, OSError) as exc:
            raise BusError(f"cannot open the CANopen SDO session: {exc}") from None
        task = network.send_periodic(self.heartbeat_cob, self._heartbeat_data, self.heartbeat_period_ns * 1e-9)
        self._session = network
        self._session_depth = 1
        try:
            yield network
        finally:
            self._session = None
            self._session_depth = 0
            with contextlib.suppress(Exception):
                task.stop()
            with contextlib.suppress(Exception):
                network.disconnect()
            self._next_heartbeat_ns = None  # the loop's transport takes over right away


class Cia402Drive(DriveBase):
    """One CiA 402 node in CST (see the module docstring). Implements ``base.Drive``."""

    def __init__(self, name: str, node_id: int, transport: CanTransport, scaling: AxisScaling,
                 master: Cia402Master, options: Cia402Options | None = None, *,
                 now_ns: Callable[[], int] | None = None) -> None:
        self.options = options or Cia402Options()
        super().__init__(name, co.check_node_id(node_id), transport, scaling, self.options, now_ns=now_ns)
        self.master = master
        self.tpdo1_cob = co.cob_id(co.FrameKind.TPDO1, node_id)
        self.rpdo1_cob = co.cob_id(co.FrameKind.RPDO1, node_id)
        self.emcy_cob = co.cob_id(co.FrameKind.EMCY, node_id)
        self.heartbeat_cob = co.cob_id(co.FrameKind.HEARTBEAT, node_id)
        self.sdo_tx_cob = co.cob_id(co.FrameKind.SDO_TX, node_id)
        self.sdo_rx_cob = co.cob_id(co.FrameKind.SDO_RX, node_id)
        self._m_per_count = 1.0 / scaling.counts_per_m
        self._permille_per_v = scaling.torque_nm_per_v * 1000.0 / scaling.rated_torque_nm
        self._max_permille = scaling.max_torque_permille
        self._rpdo_buf = bytearray(co.RPDO1_DLC)
        self._fault_before_start: str | None = None  #: set by configure(): the drive was faulted already
        # latest drive-side information
        self.statusword: int | None = None
        self.nmt_state: co.NmtState | None = None
        self.last_emcy: co.Emcy | None = None
        self._controlword = int(co.Controlword.DISABLE_VOLTAGE)
        self._hold_controlword = int(co.Controlword.DISABLE_VOLTAGE)
        # last command (for telemetry) and counters
        self.command_permille = 0
        self.sdo_frames_ignored = 0
        self.emcy_count = 0
        self._register()

    # --- Drive protocol: state -------------------------------------------------------------------
    @property
    def cia402_state(self) -> co.Cia402State | None:
        """The drive's device-control state from the latest statusword (None before the first TPDO)."""
        if self.statusword is None:
            return None
        try:
            return co.state_from_statusword(self.statusword)
        except ProtocolError:
            return None

    def arbitration_ids(self) -> tuple[int, ...]:
        """This node's TPDO1, EMCY, heartbeat and both SDO COB-IDs."""
        return (self.tpdo1_cob, self.emcy_cob, self.heartbeat_cob, self.sdo_tx_cob, self.sdo_rx_cob)

    def _on_fault(self) -> None:
        self._hold_controlword = int(co.Controlword.DISABLE_VOLTAGE)  # the power stage stays off

    # --- frames ----------------------------------------------------------------------------------
    def on_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
        """One received frame of this node (the transport calls it for :meth:`arbitration_ids`).

        TPDO1: the statusword and the position (a new feedback sequence); the fault bit latches FAULT,
        and so does leaving OPERATION_ENABLED while ENABLED. Heartbeat: the NMT state and its time; after
        configure(), a boot-up latches FAULT, and so does leaving NMT OPERATIONAL in any state but
        CONFIGURED. EMCY: recorded, and any code but the error reset latches FAULT with its text. SDO:
        the start-up session's traffic, counted and ignored. Any other identifier:
        :class:`~rmtc_hil.errors.UnknownFrameError`."""
        if arbitration_id == self.tpdo1_cob:
            sw, counts = co.decode_tpdo1(data)
            self.statusword = sw
            self._new_sample(counts * self._m_per_count, None, timestamp_ns)
            if sw & co.SW_FAULT:
                if self._state is not DriveState.FAULT:
                    self._latch_fault(f"statusword fault bit set (0x{sw:04X}){self._emcy_suffix()}")
            elif self._state is DriveState.ENABLED and sw & co.SW_STATE_MASK_QS != co.SW_STATE_OPERATION_ENABLED:
                self._latch_fault(f"drive left OPERATION_ENABLED: {self._sw_name(sw)} (statusword 0x{sw:04X})")
        elif arbitration_id == self.heartbeat_cob:
            nmt = co.decode_heartbeat(data)
            self.nmt_state = nmt
            self.last_heartbeat_ns = timestamp_ns
            st = self._state
            if st is DriveState.UNCONFIGURED or st is DriveState.FAULT:
                return
            if nmt is co.NmtState.BOOTUP:
                self._latch_fault("drive rebooted (boot-up heartbeat)")
            elif nmt is not co.NmtState.OPERATIONAL and st is not DriveState.CONFIGURED:
                self._latch_fault(f"drive left NMT OPERATIONAL: {nmt.name}")
        elif arbitration_id == self.emcy_cob:
            emcy = co.decode_emcy(data)
            self.last_emcy = emcy
            self.emcy_count += 1
            if not emcy.is_error_reset:
                self._latch_fault(
                    f"EMCY 0x{emcy.error_code:04X} ({emcy_text(emcy.error_code)}), "
                    f"error register 0x{emcy.error_register:02X}"
                )
        elif arbitration_id in (self.sdo_tx_cob, self.sdo_rx_cob):
            self.sdo_frames_ignored += 1  # the canopen session's traffic, seen by the loop's bus
        else:
            raise co.UnknownFrameError(f"0x{arbitration_id:03X} is not a frame of node {self.node_id}")

    def _emcy_suffix(self) -> str:
        e = self.last_emcy
        if e is None or e.is_error_reset:
            return ""
        return f"; last EMCY 0x{e.error_code:04X} ({emcy_text(e.error_code)})"

    @staticmethod
    def _sw_name(sw: int | None) -> str:
        if sw is None:
            return "no statusword yet"
        try:
            return co.state_from_statusword(sw).name
        except ProtocolError:
            return f"invalid statusword 0x{sw:04X}"

    # --- start-up ----------------------------------------------------------------------------------
    def configure(self, clear_faults: bool = False) -> None:
        """NMT + SDO set-up through canopen (see the module docstring); -> CONFIGURED. A fault the
        drive is in is seen (and refused or cleared, ``clear_faults``) by :meth:`enable`."""
        with self.master.sdo_session() as network:
            self._configure(network)
        # the loop's transport queued the configure-phase traffic (pre-op heartbeats, SDO):
        # dispatch it while still UNCONFIGURED so it cannot latch a fault later
        while self.transport.poll(1024):
            pass
        self._state = DriveState.CONFIGURED
        self._fault_reason = None
        self._supervise_from_ns = self.now_ns()

    def _configure(self, network: canopen.Network) -> None:
        o = self.options
        node = canopen.RemoteNode(self.node_id, str(o.eds_path))
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = o.sdo_timeout_s
        try:
            node.nmt.send_command(int(co.NmtCommand.ENTER_PRE_OPERATIONAL))
            device_type = int(self._sdo_read(node, co.OD_DEVICE_TYPE))
            if co.device_profile(device_type) != DEVICE_PROFILE_402:
                raise DriveError(
                    f"{self.name}: node {self.node_id} device type 0x{device_type:08X} is not a CiA 402 drive"
                )
            # a fault the drive is in before we touch it is the operator's to clear (enable() refuses it);
            # one that arises during our own start-up (e.g. its heartbeat consumer timing out between
            # configure and enable on a loaded host) is reset there, as the start-up sequence's own
            sw = int(self._sdo_read(node, co.OD_STATUSWORD))
            try:
                faulted = co.state_from_statusword(sw) in (co.Cia402State.FAULT, co.Cia402State.FAULT_REACTION_ACTIVE)
            except ProtocolError:
                faulted = False
            self._fault_before_start = f"statusword 0x{sw:04X}{self._emcy_suffix()}" if faulted else None
            rated = int(self._sdo_read(node, co.OD_MOTOR_RATED_TORQUE))
            if rated != self.scaling.rated_torque_mnm:
                raise DriveError(
                    f"{self.name}: node {self.node_id} 0x6076 rated torque {rated} mN·m, the scaling says "
                    f"{self.scaling.rated_torque_mnm} mN·m (fix drivers/cia402/scaling.yaml)"
                )
            self._sdo_write(node, co.OD_PRODUCER_HEARTBEAT_TIME, _ms(o.heartbeat_period_s))
            self._sdo_write(node, co.OD_COB_ID_SYNC, co.COB_SYNC)  # bit 30 clear: SYNC consumer
            self._sdo_write(node, co.OD_COMM_CYCLE_PERIOD, round(o.cycle_period_s * 1e6))
            self._map_pdo(node, co.Obj.RPDO1_COMM, co.Obj.RPDO1_MAPPING, self.rpdo1_cob, co.RPDO1_MAPPING)
            self._map_pdo(node, co.Obj.TPDO1_COMM, co.Obj.TPDO1_MAPPING, self.tpdo1_cob, co.TPDO1_MAPPING)
            self._sdo_write(node, co.OD_MODES_OF_OPERATION, int(co.ModeOfOperation.CYCLIC_SYNC_TORQUE))
            mode = int(self._sdo_read(node, co.OD_MODES_OF_OPERATION_DISPLAY))
            if mode != co.ModeOfOperation.CYCLIC_SYNC_TORQUE:
                raise DriveError(f"{self.name}: node {self.node_id} 0x6061 shows mode {mode} after writing 10 (CST)")
            self._sdo_write(node, co.OD_MAX_TORQUE, self._max_permille)
            if o.software_limits_m is not None:
                lo, hi = (self.scaling.counts_from_position_m(x) for x in o.software_limits_m)
                self._sdo_write(node, co.OD_SOFTWARE_POSITION_LIMIT_MIN, lo)
                self._sdo_write(node, co.OD_SOFTWARE_POSITION_LIMIT_MAX, hi)
            consumer = co.consumer_heartbeat_value(self.master.node_id, _ms(o.master_heartbeat_timeout_s))
            self._sdo_write(node, co.OD_CONSUMER_HEARTBEAT_TIME_1, consumer)
            node.nmt.send_command(int(co.NmtCommand.START_REMOTE_NODE))
            self._wait_operational(node, o.configure_timeout_s)
        finally:
            with contextlib.suppress(Exception):
                network.nodes.pop(self.node_id, None)

    def _wait_operational(self, node: canopen.RemoteNode, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        last = "no heartbeat"
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError_(
                    f"{self.name}: node {self.node_id} not NMT OPERATIONAL within {timeout_s} s ({last})"
                )
            try:
                state = node.nmt.wait_for_heartbeat(min(remaining, 0.5))
            except canopen.nmt.NmtError:
                continue
            last = f"heartbeat says {state}"
            if state == "OPERATIONAL":
                return

    def _map_pdo(
        self,
        node: canopen.RemoteNode,
        comm_index: co.Obj,
        map_index: co.Obj,
        cob: int,
        layout: tuple[co.ObjectEntry, ...],
    ) -> None:
        expected = [e.mapping_value for e in layout]
        od: Any = node.object_dictionary
        try:
            n_eds = int(od[map_index][co.PDO_MAPPING_COUNT].default)
            eds_map = [int(od[map_index][i + 1].default) for i in range(n_eds)]
        except (KeyError, TypeError, ValueError) as exc:
            raise DriveError(f"{self.options.eds_path}: PDO mapping 0x{map_index:04X} unreadable: {exc}") from None
        if eds_map != expected:
            raise DriveError(
                f"{self.options.eds_path}: 0x{map_index:04X} maps {[hex(v) for v in eds_map]}, the codec's cyclic "
                f"layout is {[hex(v) for v in expected]}"
            )
        u32, u8 = co.DataType.UNSIGNED32, co.DataType.UNSIGNED8
        cob_id, count = co.PDO_COMM_COB_ID, co.PDO_MAPPING_COUNT
        self._sdo_raw_write(node, comm_index, cob_id, u32, co.PDO_COB_ID_NOT_VALID | cob)  # invalidate while mapping
        self._sdo_raw_write(node, map_index, count, u8, 0)
        for i, value in enumerate(eds_map, start=1):
            self._sdo_raw_write(node, map_index, i, u32, value)
        self._sdo_raw_write(node, map_index, count, u8, len(eds_map))
        self._sdo_raw_write(node, comm_index, co.PDO_COMM_TRANSMISSION_TYPE, u8, co.PDO_TRANSMISSION_SYNC_EVERY)
        self._sdo_raw_write(node, comm_index, cob_id, u32, cob)

    def _sdo_write(self, node: canopen.RemoteNode, entry: co.ObjectEntry, value: int) -> None:
        self._sdo_raw_write(node, entry.index, entry.subindex, entry.data_type, value, entry.name)

    def _sdo_raw_write(
        self, node: canopen.RemoteNode, index: int, sub: int, dt: co.DataType, value: int, what: str = ""
    ) -> None:
        data = co.encode_value(dt, value)
        with self._sdo_errors("write", index, sub, what, value):
            node.sdo.download(index, sub, data)

    def _sdo_read(self, node: canopen.RemoteNode, entry: co.ObjectEntry) -> int | float:
        with self._sdo_errors("read", entry.index, entry.subindex, entry.name):
            data = node.sdo.upload(entry.index, entry.subindex)
        try:
            return co.decode_value(entry.data_type, data[: max(1, entry.bit_length // 8)])
        except ProtocolError as exc:
            raise DriveError(f"{self.name}: SDO read 0x{entry.index:04X}:{entry.subindex}: {exc}") from None

    @contextlib.contextmanager
    def _sdo_errors(self, op: str, index: int, sub: int, what: str, value: Any = None) -> Iterator[None]:
        where = f"{self.name}: SDO {op} 0x{index:04X}:{sub}" + (f" ({what})" if what else "")
        where += f" = {value}" if value is not None else ""
        try:
            yield
        except canopen.SdoAbortedError as exc:
            raise DriveError(f"{where} aborted by node {self.node_id}: {exc}") from None
        except canopen.SdoCommunicationError as exc:
            raise TimeoutError_(f"{where}: node {self.node_id} did not answer ({exc})") from None
        except (can.CanError, OSError) as exc:
            raise BusError(f"{where}: {exc}") from None

    # --- the 402 state machine ------------------------------------------------------------------
    def _step(self, controlword: int, deadline_ns: int) -> bool:
        """Send RPDO1(controlword, 0 ‰) + heartbeat if due + SYNC; wait for the next TPDO1."""
        self._controlword = controlword
        co.pack_rpdo1_into(self._rpdo_buf, controlword, 0, self._max_permille)
        seq0 = self._seq
        self.transport.send(self.rpdo1_cob, self._rpdo_buf)  # send copies it
        self.master.tick(self.now_ns())
        self.master.send_sync()
        step = self.now_ns() + int(max(_ENABLE_STEP_S, 2 * self.options.cycle_period_s) * 1e9)
        return self.transport.receive_until(min(deadline_ns, step), lambda: self._seq != seq0)

    def enable(self, timeout_s: float = 1.0, clear_faults: bool = False) -> None:
        """Walk the 402 state machine to OPERATION_ENABLED via RPDO1 (+ SYNC).

        A drive found in FAULT is a DriveFault unless ``clear_faults`` (the operator's decision: then
        one fault reset, recorded in :attr:`cleared_at_start`); DriveFault too if it stays in FAULT
        after that reset, TimeoutError_ naming the state it got stuck in, DriveError if not configured.
        """
        if self._state is DriveState.UNCONFIGURED:
            raise DriveError(f"{self.name}: enable() before configure()")
        if self._state is DriveState.ENABLED:
            return
        deadline = self.now_ns() + int(timeout_s * 1e9)
        resets = 0
        cw = self._controlword  # the first SYNC only fetches a fresh status word
        fresh = False
        while True:
            state = self.cia402_state if fresh else None
            if state is co.Cia402State.OPERATION_ENABLED:
                break
            if state is co.Cia402State.FAULT and not cw & co.CW_FAULT_RESET_BIT:
                what = f"statusword 0x{self.statusword or 0:04X}{self._emcy_suffix()}"
                if not clear_faults and resets == 0 and self._fault_before_start is not None:
                    raise DriveFault(
                        f"{self.name} (node {self.node_id}): in FAULT before start-up ({self._fault_before_start}); "
                        "not cleared: find the cause, then start with --clear-faults (or `rmtc-hil ctl clear` on "
                        "a running daemon)"
                    )
                if resets == 0 and (clear_faults or self._fault_before_start is not None):
                    self.cleared_at_start = what
                if resets >= 1:
                    raise DriveFault(
                        f"{self.name} (node {self.node_id}): still in FAULT after a fault reset "
                        f"(statusword 0x{self.statusword or 0:04X}){self._emcy_suffix()}"
                    )
                resets += 1
            if state is not None:
                cw = co.next_controlword(state, cw)
            if self.now_ns() >= deadline:
                raise TimeoutError_(
                    f"{self.name} (node {self.node_id}): not OPERATION_ENABLED within {timeout_s} s: stuck in "
                    f"{self._sw_name(self.statusword)} (NMT {self.nmt_state.name if self.nmt_state else 'unknown'}"
                    f"{', after a fault reset' if resets else ''})"
                )
            if self._step(cw, deadline):
                fresh = True
        self._controlword = int(co.Controlword.ENABLE_OPERATION)
        self._state = DriveState.ENABLED
        self._fault_reason = None
        self.last_emcy = None

    # --- cyclic -----------------------------------------------------------------------------------
    def begin_cycle(self, now_ns: int) -> None:
        """Nothing per drive: the bus owner sends SYNC through :class:`Cia402Master`."""

    def write(self, u_v: float, now_ns: int) -> None:
        """RPDO1: enable operation + torque ‰ of u (clamped to 0x6072); zero torque unless ENABLED."""
        st = self._state
        if st is DriveState.ENABLED:
            p = self._clamp(u_v, self._permille_per_v, self._max_permille)
            if p is None:  # non-finite: latched, never on the wire
                self.command_permille = 0
                self._send_rpdo(self._hold_controlword, 0)
                return
            pm = round(p)
            self.command_permille = pm
            self._send_rpdo(int(co.Controlword.ENABLE_OPERATION), pm)
        elif st is not DriveState.UNCONFIGURED:
            self.command_permille = 0
            self._send_rpdo(self._hold_controlword, 0)

    def _send_rpdo(self, controlword: int, permille: int) -> bool:
        self._controlword = controlword
        co.pack_rpdo1_into(self._rpdo_buf, controlword, permille, self._max_permille)
        return self.transport.send(self.rpdo1_cob, self._rpdo_buf)  # send copies it

    # (supervise: DriveBase's heartbeat check; the status-word fault bit and EMCY latch in on_frame)

    # --- stopping ---------------------------------------------------------------------------------
    def _safe_send(self, controlword: int) -> None:
        def send() -> None:
            self._send_rpdo(controlword, 0)
            self.master.send_sync()

        self._suppressing(send)

    def quick_stop(self) -> None:
        """Controlword quick stop (0x605A decides the ramp), zero torque. Never raises."""
        self._hold_controlword = int(co.Controlword.QUICK_STOP)
        self._safe_send(self._hold_controlword)
        if self._state is not DriveState.FAULT:
            self._state = DriveState.DISABLED if self._state is not DriveState.UNCONFIGURED else self._state
        self.command_permille = 0

    def disable(self) -> None:
        """Shutdown (power stage off, READY_TO_SWITCH_ON), zero torque. Never raises; idempotent.

        A latched FAULT stays latched (its reason is kept) until clear_fault() or enable().
        """
        self._hold_controlword = int(co.Controlword.SHUTDOWN)
        if self._state is DriveState.UNCONFIGURED:
            return
        self._safe_send(self._hold_controlword)
        if self._state is not DriveState.FAULT:
            self._state = DriveState.DISABLED
        self.command_permille = 0

    def clear_fault(self, timeout_s: float = 1.0) -> None:
        """Fault-reset edge via RPDO1 + SYNC; succeeds when the status word leaves FAULT and the
        heartbeat is fresh -> DISABLED (enable() again to run). DriveError otherwise."""
        if self._state is not DriveState.FAULT:
            return
        deadline = self.now_ns() + int(timeout_s * 1e9)
        cw = 0
        seq0 = self._seq  # judge by a status word sent after the clear began, not the cached one
        while True:
            state = self.cia402_state if self._seq != seq0 else None
            hb_ok = (
                self.last_heartbeat_ns is not None
                and self.now_ns() - self.last_heartbeat_ns <= self.options.heartbeat_timeout_s * 1e9
            )
            if state is not None and state is not co.Cia402State.FAULT and not self.statusword_fault and hb_ok:
                break
            if state is None and self._seq == seq0 and self.cia402_state is co.Cia402State.FAULT:
                state = co.Cia402State.FAULT
            if self.now_ns() >= deadline:
                raise TimeoutError_(
                    f"{self.name} (node {self.node_id}): fault not cleared within {timeout_s} s: "
                    f"{self._sw_name(self.statusword)}, heartbeat {'ok' if hb_ok else 'missing'}"
                )
            cw = co.next_controlword(co.Cia402State.FAULT, cw) if state is co.Cia402State.FAULT else 0
            self._step(cw, deadline)
        self._hold_controlword = int(co.Controlword.DISABLE_VOLTAGE)
        self._state = DriveState.DISABLED
        self._fault_reason = None
        self.last_emcy = None

    @property
    def statusword_fault(self) -> bool:
        """True if the latest statusword has the fault bit (bit 3) set; False before the first TPDO1."""
        return self.statusword is not None and bool(self.statusword & co.SW_FAULT)


def _ms(seconds: float) -> int:
    return max(1, round(seconds * 1e3))

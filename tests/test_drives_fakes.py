"""Minimal raw-frame drive fakes for the drive tests (no tests here; imported by test_drives_*.py).

They answer from a thread on their own python-can bus, frame by frame, with the codecs: enough
protocol to drive the host side (SDO expedited server, NMT, SYNC -> TPDO1, RPDO1 -> 402 state
machine, heartbeat, EMCY; ODrive heartbeat + encoder estimates + watchdog). The full emulator
(rmtc_hil.edge.emulator) is tested against the drives separately.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Self

import can

from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od

_TYPES: dict[tuple[int, int], co.DataType] = {(e.index, e.subindex): e.data_type for e in co.OBJECTS}
for _i in (0x1400, 0x1800):
    _TYPES[(_i, 1)] = co.DataType.UNSIGNED32
    _TYPES[(_i, 2)] = co.DataType.UNSIGNED8
for _i in (0x1600, 0x1A00):
    _TYPES[(_i, 0)] = co.DataType.UNSIGNED8
    for _s in range(1, 5):
        _TYPES[(_i, _s)] = co.DataType.UNSIGNED32


class _Threaded:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.received: list[can.Message] = []

    def start(self) -> Self:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.002)
            with self.lock:
                if msg is not None and not msg.is_error_frame:
                    self.received.append(msg)
                    self.handle(msg)
                self.tick(time.monotonic())

    def handle(self, msg: can.Message) -> None:
        raise NotImplementedError

    def tick(self, now: float) -> None:
        pass

    def send(self, arb: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))


class FakeCia402Node(_Threaded):
    """A CiA 402 node: SDO server over a dict, NMT, 402 state machine on RPDO1, TPDO1 on SYNC."""

    def __init__(self, bus: can.BusABC, node_id: int, *, counts: int = 0, heartbeat_s: float = 0.02) -> None:
        super().__init__(bus)
        self.node_id = node_id
        self.od: dict[tuple[int, int], int] = {
            (0x1000, 0): 0x00020192,
            (0x6076, 0): 637,
            (0x6060, 0): 0,
            (0x6061, 0): 0,
            (0x1017, 0): 100,
        }
        self.nmt = co.NmtState.PRE_OPERATIONAL
        self.state = co.Cia402State.SWITCH_ON_DISABLED
        self.prev_cw = 0
        self.cw = 0
        self.torque_permille = 0
        self.counts = counts
        self.heartbeat_s = heartbeat_s
        self.heartbeats = True
        self.answer_sync = True
        self.refuse_enable = False  # stays in SWITCH_ON_DISABLED
        self.stuck_fault = False  # a fault reset does not clear
        self.sdo_log: list[tuple[str, int, int, int]] = []
        self.rpdos: list[tuple[int, int]] = []
        self._next_hb = 0.0

    def handle(self, msg: can.Message) -> None:
        arb, data = msg.arbitration_id, bytes(msg.data)
        n = self.node_id
        if arb == co.COB_NMT:
            cmd, target = co.decode_nmt(data)
            if target in (0, n):
                self.nmt = {
                    co.NmtCommand.START_REMOTE_NODE: co.NmtState.OPERATIONAL,
                    co.NmtCommand.STOP_REMOTE_NODE: co.NmtState.STOPPED,
                    co.NmtCommand.ENTER_PRE_OPERATIONAL: co.NmtState.PRE_OPERATIONAL,
                }.get(cmd, co.NmtState.PRE_OPERATIONAL)
                self._next_hb = 0.0
        elif arb == co.COB_SDO_RX_BASE + n:
            self._sdo(co.decode_sdo_request(data))
        elif arb == co.COB_RPDO_BASE[0] + n and self.nmt is co.NmtState.OPERATIONAL:
            cw, torque = co.decode_rpdo1(data)
            self.rpdos.append((cw, torque))
            self.cw, self.torque_permille = cw, torque
        elif arb == co.COB_SYNC and self.nmt is co.NmtState.OPERATIONAL:
            new, _ = co.drive_transition(self.state, self.cw, self.prev_cw)
            self.prev_cw = self.cw
            if self.stuck_fault:
                new = co.Cia402State.FAULT
            if not (self.refuse_enable and new is not co.Cia402State.SWITCH_ON_DISABLED):
                self.state = new
            if self.answer_sync:
                sw = co.statusword_for_state(self.state)
                self.send(co.COB_TPDO_BASE[0] + n, co.encode_tpdo1(sw, self.counts))

    def _sdo(self, req: co.SdoMessage) -> None:
        key = (req.index, req.subindex)
        tx = co.COB_SDO_TX_BASE + self.node_id
        dt = _TYPES.get(key, co.DataType.UNSIGNED32)
        if req.kind is co.SdoKind.DOWNLOAD_REQUEST:
            value = int(co.decode_value(dt, req.data[: max(1, dt_bits(dt) // 8)]))
            self.sdo_log.append(("w", req.index, req.subindex, value))
            self.od[key] = value
            if key == (0x6060, 0):
                self.od[(0x6061, 0)] = value
            self.send(tx, co.encode_sdo_download_response(req.index, req.subindex))
        elif req.kind is co.SdoKind.UPLOAD_REQUEST:
            self.sdo_log.append(("r", req.index, req.subindex, 0))
            if key == (0x6041, 0):  # the live statusword
                self.od[key] = co.statusword_for_state(self.state)
            if key not in self.od:
                self.send(tx, co.encode_sdo_abort(req.index, req.subindex, co.SDO_ABORT_NO_OBJECT))
                return
            self.send(tx, co.encode_sdo_upload_response(req.index, req.subindex, co.encode_value(dt, self.od[key])))

    def tick(self, now: float) -> None:
        if self.heartbeats and now >= self._next_hb:
            self._next_hb = now + self.heartbeat_s
            self.send(co.COB_HEARTBEAT_BASE + self.node_id, co.encode_heartbeat(self.nmt))

    def emcy(self, code: int, register: int = 0x01) -> None:
        with self.lock:
            self.state = co.Cia402State.FAULT
            self.send(co.COB_EMCY_BASE + self.node_id, co.encode_emcy(code, register))

    def written(self, index: int, sub: int = 0) -> int | None:
        vals = [v for op, i, s, v in self.sdo_log if op == "w" and (i, s) == (index, sub)]
        return vals[-1] if vals else None


def dt_bits(dt: co.DataType) -> int:
    return {co.DataType.UNSIGNED8: 8, co.DataType.INTEGER8: 8, co.DataType.UNSIGNED16: 16,
            co.DataType.INTEGER16: 16}.get(dt, 32)


class FakeODrive(_Threaded):
    """An ODrive axis: heartbeat, encoder estimates every tick, Set_Axis_State, watchdog."""

    def __init__(
        self, bus: can.BusABC, node_id: int, *, heartbeat_s: float = 0.01, watchdog_s: float = 0.1
    ) -> None:
        super().__init__(bus)
        self.node_id = node_id
        self.axis_state = od.AxisState.IDLE
        self.axis_error = 0
        self.pos_turns = 1.5
        self.vel_turns_s = -0.25
        self.heartbeat_s = heartbeat_s
        self.watchdog_s = watchdog_s
        self.heartbeats = True
        self.refuse_closed_loop = False
        self.torques: list[float] = []
        self.commands: list[Any] = []
        self._next_hb = 0.0
        self._last_cmd = time.monotonic()
        self.on_command: Callable[[Any], None] | None = None

    def handle(self, msg: can.Message) -> None:
        try:
            node, m = od.decode(msg.arbitration_id, bytes(msg.data), msg.is_remote_frame, msg.dlc)
        except Exception:
            return
        if node != self.node_id:
            return
        self.commands.append(m)
        self._last_cmd = time.monotonic()
        if isinstance(m, od.SetInputTorque):
            self.torques.append(m.torque_nm)
        elif isinstance(m, od.SetAxisState):
            if m.requested_state is od.AxisState.CLOSED_LOOP_CONTROL and (self.refuse_closed_loop or self.axis_error):
                return
            self.axis_state = m.requested_state
        elif isinstance(m, od.ClearErrors):
            self.axis_error = 0
        elif isinstance(m, od.Estop):
            self.axis_error |= 0x02000000
            self.axis_state = od.AxisState.IDLE

    def tick(self, now: float) -> None:
        if self.axis_state is od.AxisState.CLOSED_LOOP_CONTROL and now - self._last_cmd > self.watchdog_s:
            self.axis_error |= 0x01000000
            self.axis_state = od.AxisState.IDLE
        if self.heartbeats and now >= self._next_hb:
            self._next_hb = now + self.heartbeat_s
            self.send(*od.encode(self.node_id, od.Heartbeat(self.axis_error, self.axis_state, 0, False)))
            self.send(*od.encode(self.node_id, od.EncoderEstimates(self.pos_turns, self.vel_turns_s)))

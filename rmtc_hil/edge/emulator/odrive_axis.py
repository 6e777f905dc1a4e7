"""An emulated ODrive axis speaking CAN Simple of firmware 0.6.x or 0.5.x (``odrive.firmware``; the
codec's table of that version, :mod:`rmtc_hil.core.protocol.odrive`).

Behaviour, as the firmware does it:

- **Heartbeat** (0x01) every ``heartbeat_period_s``: axis_error (0.6.x ODrive.Error bits, 0.5.x
  ODrive.Axis.Error bits), axis_state, then 0.6.x: procedure_result, trajectory_done (always 1: no
  trajectory in torque control); 0.5.x: the motor / encoder / controller error flags (``motor.error``
  etc. != 0: a healthy axis sends all 0) and trajectory_done (1, byte 7 bit 7). The first one at
  power-up, together with one Get_Encoder_Estimates so the master has y(t₀) before its first command.
- **Set_Axis_State** (0x07): CLOSED_LOOP_CONTROL arms the axis unless an error is active (then the
  axis stays IDLE and procedure_result = DISARMED); IDLE disarms; calibration-type requests complete
  at once (IDLE, SUCCESS). Entering closed loop zeroes the torque input and feeds the watchdog.
- **Set_Controller_Mode** (0x0B) stores control/input mode. **Set_Input_Torque** (0x0E) latches the
  torque; it is applied only in CLOSED_LOOP_CONTROL with TORQUE_CONTROL, clamped to the scaling's
  max_torque_nm and to an injected torque limit; u = torque / torque_nm_per_v.
- **Clear_Errors** (0x18; 0.6.x: 1 byte, 0.5.x: no data, any data ignored) clears axis_error,
  disarm_reason and (0.5.x) the motor / encoder / controller errors. **Estop** (0x02) sets
  ESTOP_REQUESTED (0.6.x 0x02000000, 0.5.x 0x4000) and disarms. Remote (RTR) requests of the version's
  Get_* messages are answered with a data frame of the same id (Get_Encoder_Estimates: the last sample):
  0.6.x Heartbeat, Get_Error, Get_Encoder_Estimates, Get_Torques; 0.5.x Get_Motor_Error,
  Get_Encoder_Error, Get_Controller_Error, Get_Encoder_Estimates (also on a data frame with no data, as
  the 0.5.x firmware does; it does not answer a Heartbeat request).
- **Watchdog** (``watchdog_timeout_s`` > 0, like ``axis.config.enable_watchdog``): active in closed
  loop, fed by every frame addressed to the axis (as the CAN Simple handler feeds it); when it
  expires the axis sets the version's WATCHDOG_TIMER_EXPIRED (0.6.x 0x01000000, 0.5.x 0x800) and goes
  IDLE, i.e. disables itself.
- **Drive fault** (:meth:`EmulatedOdriveAxis.fault`): the given Axis_Error bits; on 0.5.x MOTOR_FAILED
  comes with ``motor.error`` DRV_FAULT (Motor_Error_Flag 1), as the firmware reports a gate-driver fault.
- **Get_Encoder_Estimates** (0x09): position in motor turns (the encoder sample: noise, counts of
  the scaling), velocity in turns/s (the plant's). Sent by the emulator once per lockstep cycle or
  every ``encoder_period_s`` in real time.
"""

from __future__ import annotations

from rmtc_hil.config.emulator import OdriveOptions
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.core.protocol.odrive import AxisError05, MotorError05, OdriveFirmware
from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.edge.emulator.cia402_node import EmulatedNode, Host
from rmtc_hil.edge.transport import Frame
from rmtc_hil.errors import ProtocolError

_HOST_COMMANDS = (
    od.CommandId.ESTOP,
    od.CommandId.SET_AXIS_STATE,
    od.CommandId.SET_CONTROLLER_MODE,
    od.CommandId.SET_INPUT_TORQUE,
    od.CommandId.CLEAR_ERRORS,
)
_CALIBRATION_STATES = (
    od.AxisState.STARTUP_SEQUENCE,
    od.AxisState.FULL_CALIBRATION_SEQUENCE,
    od.AxisState.MOTOR_CALIBRATION,
    od.AxisState.ENCODER_INDEX_SEARCH,
    od.AxisState.ENCODER_OFFSET_CALIBRATION,
    od.AxisState.ENCODER_DIR_FIND,
    od.AxisState.HOMING,
    od.AxisState.ENCODER_HALL_POLARITY_CALIBRATION,
    od.AxisState.ENCODER_HALL_PHASE_CALIBRATION,
    od.AxisState.ANTICOGGING_CALIBRATION,
)


class EmulatedOdriveAxis(EmulatedNode):
    """One ODrive axis. Feed it frames with :meth:`handle`; it sends through its host."""

    def __init__(
        self, host: Host, index: int, name: str, node_id: int, scaling: AxisScaling, options: OdriveOptions
    ) -> None:
        super().__init__(host, index, name, od.check_node_id(node_id), scaling)
        self.options = options
        self.spec = od.firmware_spec(options.firmware)
        self.firmware = self.spec.firmware
        self.torque_id = od.arbitration_id(node_id, od.CommandId.SET_INPUT_TORQUE)
        self.heartbeat_id = od.arbitration_id(node_id, od.CommandId.HEARTBEAT)
        self.encoder_id = od.arbitration_id(node_id, od.CommandId.GET_ENCODER_ESTIMATES)
        requests = tuple(c for c, m in self.spec.messages.items() if m.rtr)
        self.rx_ids: set[int] = {od.arbitration_id(node_id, c) for c in (*_HOST_COMMANDS, *requests)}
        self._enc_msg = Frame(arbitration_id=self.encoder_id, data=bytearray(8), is_extended_id=False)
        self.axis_state = od.AxisState.IDLE
        self.control_mode = od.ControlMode.POSITION_CONTROL  # firmware default
        self.input_mode = od.InputMode.PASSTHROUGH
        self.axis_error = 0
        self.disarm_reason = 0
        #: 0.5.x: the sub-objects' errors behind the heartbeat's flags
        self.motor_error = 0
        self.encoder_error = 0
        self.controller_error = 0
        self.procedure_result = int(od.ProcedureResult.SUCCESS)
        self.input_torque_nm = 0.0
        self.applied_torque_nm = 0.0
        self._next_hb_ns: int | None = None
        self._last_feed_ns: int | None = None
        self._watchdog_ns = int(options.watchdog_timeout_s * 1e9)
        self._hb_ns = int(options.heartbeat_period_s * 1e9)

    # ------------------------------------------------------------------------------------------
    def boot(self, now_ns: int) -> None:
        """Power up at ``now_ns``: the first heartbeat and one encoder estimate (y(t₀)); next heartbeat a period on."""
        self.booted = True
        self._send_heartbeat()
        self.send_estimates()
        self._next_hb_ns = now_ns + self._hb_ns

    def handle(
        self, arbitration_id: int, data: bytes | bytearray, now_ns: int, is_remote: bool = False, dlc: int | None = None
    ) -> None:
        """One frame addressed to the axis (feeds the watchdog): torque, axis state, controller mode,
        Clear_Errors, Estop or a Get_* request; a malformed frame is counted (``rx_malformed``), never raised."""
        self._last_feed_ns = now_ns  # every frame addressed to the axis feeds the watchdog
        if arbitration_id == self.torque_id and not is_remote:
            try:
                self.input_torque_nm = od.unpack_set_input_torque(data)
            except ProtocolError:
                self.host.count("rx_malformed")
            return
        try:
            _, msg = od.decode(arbitration_id, data, is_remote=is_remote, dlc=dlc, firmware=self.firmware)
        except ProtocolError:
            self.host.count("rx_malformed")
            return
        with self._lock:
            if isinstance(msg, od.RemoteRequest):
                self._answer(msg.cmd)
            elif isinstance(msg, od.SetAxisState):
                self._request_state(msg.requested_state)
            elif isinstance(msg, od.SetControllerMode):
                self.control_mode, self.input_mode = msg.control_mode, msg.input_mode
            elif isinstance(msg, od.ClearErrors):
                self.axis_error = 0
                self.disarm_reason = 0
                self.motor_error = self.encoder_error = self.controller_error = 0
                self.procedure_result = int(od.ProcedureResult.SUCCESS)
            elif isinstance(msg, od.Estop):
                self._disarm(self.spec.estop_error)

    def _request_state(self, state: od.AxisState) -> None:
        if state is od.AxisState.CLOSED_LOOP_CONTROL:
            if self.axis_error:
                self.procedure_result = int(od.ProcedureResult.DISARMED)
                return
            self.axis_state = od.AxisState.CLOSED_LOOP_CONTROL
            self.input_torque_nm = 0.0
            self.procedure_result = int(od.ProcedureResult.SUCCESS)
        elif state is od.AxisState.IDLE:
            self.axis_state = od.AxisState.IDLE
        elif state in _CALIBRATION_STATES:
            self.axis_state = od.AxisState.IDLE
            self.procedure_result = int(od.ProcedureResult.SUCCESS)

    def _disarm(self, error: int) -> None:
        self.axis_error |= int(error)
        self.disarm_reason |= int(error)
        if self.firmware is OdriveFirmware.V0_5 and error & AxisError05.MOTOR_FAILED and not self.motor_error:
            self.motor_error = int(MotorError05.DRV_FAULT)
        self.axis_state = od.AxisState.IDLE
        self.input_torque_nm = 0.0
        self.applied_torque_nm = 0.0

    def fault(self, axis_error: int) -> None:
        """Raise an axis error (the version's Axis_Error bits; disarms: IDLE, zero torque)."""
        with self._lock:
            self._disarm(axis_error)
        self.host.count("faults")

    def _answer(self, cmd: od.CommandId) -> None:
        if cmd is od.CommandId.GET_ENCODER_ESTIMATES:
            self.send_estimates(cyclic=False)
            return
        if cmd is od.CommandId.HEARTBEAT:
            self._send_heartbeat()
            return
        msg: od.OdriveMessage
        if self.firmware is OdriveFirmware.V0_5:
            if cmd is od.CommandId.GET_MOTOR_ERROR:
                msg = od.MotorErrorReport(self.motor_error)
            elif cmd is od.CommandId.GET_ENCODER_ERROR:
                msg = od.EncoderErrorReport(self.encoder_error)
            elif cmd is od.CommandId.GET_CONTROLLER_ERROR:
                msg = od.ControllerErrorReport(self.controller_error)
            else:  # pragma: no cover - every rtr message of 0.5.x is handled here or above
                return
        elif cmd is od.CommandId.GET_ERROR:
            msg = od.Error(self.axis_error, self.disarm_reason)
        elif cmd is od.CommandId.GET_TORQUES:
            msg = od.Torques(self.input_torque_nm, self.applied_torque_nm)
        else:  # pragma: no cover - every rtr message is handled above
            return
        arb, payload = od.encode(self.node_id, msg, firmware=self.firmware)
        self.host.send(arb, payload)

    def heartbeat_message(self) -> od.AnyHeartbeat:
        """The heartbeat the axis sends now, in its firmware's layout."""
        if self.firmware is OdriveFirmware.V0_5:
            return od.Heartbeat05(self.axis_error, self.axis_state, self.motor_error != 0, self.encoder_error != 0,
                                  self.controller_error != 0, True)
        return od.Heartbeat(self.axis_error, self.axis_state, self.procedure_result, True)

    def _send_heartbeat(self) -> None:
        arb, payload = od.encode(self.node_id, self.heartbeat_message(), firmware=self.firmware)
        self.host.send(arb, payload)

    # ------------------------------------------------------------------------------------------
    @property
    def torque_enabled(self) -> bool:
        """Closed-loop control in torque mode: the axis follows Set_Input_Torque."""
        return (self.axis_state is od.AxisState.CLOSED_LOOP_CONTROL
                and self.control_mode is od.ControlMode.TORQUE_CONTROL)

    def applied_u_v(self, torque_limit_nm: float | None) -> float:
        """The set-point the axis takes now (volts of u), clamped to its and the injected torque limit."""
        with self._lock:
            if not self.torque_enabled:
                self.applied_torque_nm = 0.0
                return 0.0
            t = self.input_torque_nm
            m = self.scaling.max_torque_nm
            if torque_limit_nm is not None and torque_limit_nm < m:
                m = torque_limit_nm
            if t > m:
                t = m
            elif t < -m:
                t = -m
            self.applied_torque_nm = t
            return t / self.scaling.torque_nm_per_v

    def send_estimates(self, cyclic: bool = True) -> None:
        """Send Get_Encoder_Estimates of the last sample (turns, turns/s); ``cyclic``: through the host's
        drop/delay injection, else at once (an RTR answer)."""
        i = self.index
        bank = self.host.bank
        sc = self.scaling
        pos = sc.turns_from_position_m(bank.sample_m[i])
        vel = sc.turns_s_from_velocity_m_s(bank.plants[i].velocity_mps)
        msg = self._enc_msg
        od.pack_encoder_estimates_into(msg.data, pos, vel)
        if cyclic:
            self.host.send_cyclic(i, msg)
        else:
            self.host.send(msg.arbitration_id, msg.data)

    def service(self, now_ns: int) -> None:
        """Periodic work at ``now_ns``: the heartbeat when due (unless injected as lost) and the watchdog check."""
        nxt = self._next_hb_ns
        if nxt is not None and now_ns >= nxt:
            self._next_hb_ns = nxt + self._hb_ns
            if self._next_hb_ns <= now_ns:
                self._next_hb_ns = now_ns + self._hb_ns
            if not self.host.heartbeat_lost(self.index):
                self._send_heartbeat()
            else:
                self.host.count("heartbeats_suppressed")
        if (
            self._watchdog_ns
            and self.axis_state is od.AxisState.CLOSED_LOOP_CONTROL
            and self._last_feed_ns is not None
            and now_ns - self._last_feed_ns > self._watchdog_ns
        ):
            self.host.count("watchdog_timeouts")
            self.fault(self.spec.watchdog_error)

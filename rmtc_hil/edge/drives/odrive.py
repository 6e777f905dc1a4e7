"""An ODrive axis over CAN Simple (firmware 0.6.x, or 0.5.x on ODrive v3.x boards) in torque control.
Implements ``base.Drive``.

Firmware (``ODriveOptions.firmware``, from ``drives.odrive_firmware``): the codec's table of that version
(:mod:`rmtc_hil.core.protocol.odrive`) decodes the heartbeat (0.6.x: procedure_result; 0.5.x: the
motor / encoder / controller error flags), names the Axis_Error bits in fault reasons (0.6.x
``ODrive.Error``, e.g. WATCHDOG_TIMER_EXPIRED = 0x01000000; 0.5.x ``ODrive.Axis.Error``, the same name at
0x00000800) and encodes Clear_Errors (0.6.x: 1 byte, Identify 0; 0.5.x: no data). A 0.5.x heartbeat with
an error flag set counts as an axis error, as a non-zero Axis_Error does. Every fault reason names the
firmware (``coarse (ODrive node 4, firmware 0.5.x): ...``).

configure(): Clear_Errors, Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH), then wait for a
heartbeat (proves the axis is there) with axis_error == 0. Everything else (watchdog timeout,
heartbeat/encoder message rates, torque constant, current limits) is axis configuration that CAN
Simple cannot write: on 0.6 firmware it needs the CAN endpoint-access protocol (RxSdo/TxSdo,
0x04/0x05, with the firmware's endpoint JSON) or odrivetool; on 0.5 firmware odrivetool (USB). We require
it set beforehand: ``axis.config.enable_watchdog`` with a timeout of a few cycles,
``can.encoder_msg_rate_ms = 1`` (0.5.x: ``axis.config.can.encoder_rate_ms``; the 1 kHz feedback),
``can.heartbeat_msg_rate_ms`` (0.5.x: ``heartbeat_rate_ms``) = the configured heartbeat period. On 0.5.x a
Clear_Errors clears the errors of both axes of the board (``odrv.clear_errors()`` in the firmware).

enable(): Set_Axis_State(CLOSED_LOOP_CONTROL); until the heartbeat shows CLOSED_LOOP_CONTROL we
send Set_Input_Torque(0) every few ms (feeds the ODrive watchdog) and stop on a non-zero
axis_error (DriveFault with the decoded bits) or the timeout (TimeoutError_ naming the state).

Cyclic: the axis sends Get_Encoder_Estimates (turns, turns/s) and Heartbeat on its own; ``write``
sends Set_Input_Torque every cycle, which also feeds the ODrive watchdog (the drive disarms itself
with WATCHDOG_TIMER_EXPIRED when the master dies). ``quick_stop``/``disable``: torque 0, then
Set_Axis_State(IDLE) (in torque mode ODrive has no controlled ramp: the axis coasts).
:meth:`ODriveDrive.estop` sends Estop (latches ESTOP_REQUESTED on the axis).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.core.protocol.odrive import OdriveFirmware, odrive_error_text
from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.edge.drives.base import DriveBase, DriveOptions, DriveState
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import DriveError, DriveFault, TimeoutError_

_STEP_S = 0.005  #: enable/clear_fault: feed the watchdog and re-check this often


@dataclass(frozen=True)
class ODriveOptions(DriveOptions):
    """Times and the firmware of one ODrive axis (built from the ``drives:`` config by the factory)."""

    firmware: OdriveFirmware = OdriveFirmware.V0_6


def _healthy(hb: od.AnyHeartbeat) -> bool:
    """No Axis_Error bit and (0.5.x) no error flag."""
    if hb.axis_error:
        return False
    if isinstance(hb, od.Heartbeat05):
        return not (hb.motor_error_flag or hb.encoder_error_flag or hb.controller_error_flag)
    return True


class ODriveDrive(DriveBase):
    """One ODrive axis (see the module docstring)."""

    def __init__(self, name: str, node_id: int, transport: CanTransport, scaling: AxisScaling,
                 options: ODriveOptions | None = None, *, now_ns: Callable[[], int] | None = None) -> None:
        self.options = options or ODriveOptions()
        super().__init__(name, od.check_node_id(node_id), transport, scaling, self.options, now_ns=now_ns)
        self.firmware = od.firmware_spec(self.options.firmware).firmware
        fw = self.firmware
        aid = od.arbitration_id
        self.heartbeat_id = aid(node_id, od.CommandId.HEARTBEAT)
        self.encoder_id = aid(node_id, od.CommandId.GET_ENCODER_ESTIMATES)
        self.input_torque_id = aid(node_id, od.CommandId.SET_INPUT_TORQUE)
        #: the other frames the axis sends (Get_* answers, or cyclic if the axis is set up so)
        reports = ((od.CommandId.GET_TORQUES, od.CommandId.GET_ERROR) if fw is OdriveFirmware.V0_6 else
                   (od.CommandId.GET_MOTOR_ERROR, od.CommandId.GET_ENCODER_ERROR, od.CommandId.GET_CONTROLLER_ERROR))
        self._report_ids: tuple[int, ...] = tuple(aid(node_id, c) for c in reports)
        self._m_per_turn = 1.0 / scaling.turns_per_m
        self._nm_per_v = scaling.torque_nm_per_v
        self._max_nm = scaling.max_torque_nm
        self._torque_buf = bytearray(4)
        self.heartbeat: od.AnyHeartbeat | None = None
        self.heartbeat_seq = 0
        self.torques: od.Torques | None = None
        self.error: od.Error | None = None
        #: 0.5.x: the last Get_Motor_Error / Get_Encoder_Error / Get_Controller_Error answers
        self.motor_error: od.MotorErrorReport | None = None
        self.encoder_error: od.EncoderErrorReport | None = None
        self.controller_error: od.ControllerErrorReport | None = None
        self._velocity_mps = 0.0
        self.command_torque_nm = 0.0
        self._register()

    # --- state ---------------------------------------------------------------------------------
    @property
    def axis_state(self) -> od.AxisState | None:
        """The axis state from the latest heartbeat (None before the first one)."""
        return self.heartbeat.axis_state if self.heartbeat is not None else None

    def arbitration_ids(self) -> tuple[int, ...]:
        """This axis's heartbeat and encoder-estimate ids, plus its firmware's Get_* report ids."""
        return (self.heartbeat_id, self.encoder_id, *self._report_ids)

    def _error_text(self, bits: int) -> str:
        return odrive_error_text(bits, self.firmware)

    def _describe(self) -> str:
        return f"{self.name} (ODrive node {self.node_id}, firmware {self.firmware.label})"

    # --- frames ----------------------------------------------------------------------------------
    def on_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
        """One frame of this axis: encoder estimates (turns -> m) make a new sample; a heartbeat with an
        axis error, or leaving CLOSED_LOOP_CONTROL while ENABLED, latches FAULT (not before
        configure()); Get_* answers are kept. A frame the firmware's table cannot decode raises
        :class:`~rmtc_hil.errors.ProtocolError` (the transport counts it)."""
        if arbitration_id == self.encoder_id:
            pos, vel = od.unpack_encoder_estimates(data)
            self._new_sample(pos * self._m_per_turn, vel * self._m_per_turn, timestamp_ns)
            return
        _, msg = od.decode(arbitration_id, data, firmware=self.firmware)
        if isinstance(msg, od.Heartbeat | od.Heartbeat05):
            self.heartbeat = msg
            self.last_heartbeat_ns = timestamp_ns
            self.heartbeat_seq += 1
            if self._state is DriveState.UNCONFIGURED or self._state is DriveState.FAULT:
                return
            if not _healthy(msg):
                self._latch_fault(f"axis error {self._error_text(msg.axis_error)} in {msg.axis_state.name} "
                                  f"({msg.detail})")
            elif self._state is DriveState.ENABLED and msg.axis_state is not od.AxisState.CLOSED_LOOP_CONTROL:
                self._latch_fault(f"axis left CLOSED_LOOP_CONTROL: {msg.axis_state.name} ({msg.detail})")
        elif isinstance(msg, od.Torques):
            self.torques = msg
        elif isinstance(msg, od.Error):
            self.error = msg
        elif isinstance(msg, od.MotorErrorReport):
            self.motor_error = msg
        elif isinstance(msg, od.EncoderErrorReport):
            self.encoder_error = msg
        elif isinstance(msg, od.ControllerErrorReport):
            self.controller_error = msg

    # --- start-up ----------------------------------------------------------------------------------
    def _send(self, msg: od.OdriveMessage) -> bool:
        arb, data = od.encode(self.node_id, msg, firmware=self.firmware)
        return self.transport.send(arb, data)

    def _wait_heartbeat(self, deadline_ns: int) -> bool:
        seq0 = self.heartbeat_seq
        return self.transport.receive_until(deadline_ns, lambda: self.heartbeat_seq != seq0)

    def configure(self, clear_faults: bool = False) -> None:
        """First heartbeat: an axis error there is a DriveFault unless ``clear_faults`` (then
        Clear_Errors, recorded in :attr:`cleared_at_start`); Set_Controller_Mode(TORQUE_CONTROL,
        PASSTHROUGH); wait for a clean heartbeat."""
        timeout = self.options.configure_timeout_s
        deadline = self.now_ns() + int(timeout * 1e9)
        if not self._wait_heartbeat(deadline):
            raise TimeoutError_(f"{self.name}: ODrive node {self.node_id} not ready within {timeout} s (no heartbeat)")
        hb0 = self.heartbeat
        if hb0 is not None and not _healthy(hb0):
            what = f"axis error {self._error_text(hb0.axis_error)}, state {hb0.axis_state.name}, {hb0.detail}"
            if not clear_faults:
                raise DriveFault(f"{self.name}: ODrive node {self.node_id} (firmware {self.firmware.label}) reports "
                                 f"{what} at start-up; not cleared: find the cause, then start with --clear-faults")
            self.cleared_at_start = what
            self._send(od.ClearErrors())
        self._send(od.SetControllerMode(od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH))
        while True:
            if not self._wait_heartbeat(deadline):
                hb = self.heartbeat
                got = "no heartbeat" if hb is None else f"axis_error {self._error_text(hb.axis_error)}, {hb.detail}"
                raise TimeoutError_(f"{self.name}: ODrive node {self.node_id} not ready within {timeout} s ({got})")
            hb = self.heartbeat
            if hb is not None and _healthy(hb):
                break
        self._state = DriveState.CONFIGURED
        self._fault_reason = None
        self._supervise_from_ns = self.now_ns()

    def enable(self, timeout_s: float = 1.0, clear_faults: bool = False) -> None:
        """Set_Axis_State(CLOSED_LOOP_CONTROL) and wait for the heartbeat to show it. A latched fault
        is a DriveFault unless ``clear_faults`` (or an earlier :meth:`clear_fault`)."""
        if self._state is DriveState.UNCONFIGURED:
            raise DriveError(f"{self.name}: enable() before configure()")
        if self._state is DriveState.ENABLED:
            return
        if self._state is DriveState.FAULT:
            if not clear_faults:
                raise DriveFault(f"{self.name}: ODrive node {self.node_id} is faulted ({self._fault_reason}); not "
                                 "cleared: `rmtc-hil ctl clear` first")
            self.clear_fault(timeout_s)
        deadline = self.now_ns() + int(timeout_s * 1e9)
        self._send(od.SetAxisState(od.AxisState.CLOSED_LOOP_CONTROL))
        seq0 = self.heartbeat_seq
        step_ns = int(max(_STEP_S, 2 * self.options.cycle_period_s) * 1e9)
        while True:
            hb = self.heartbeat
            if hb is not None and self.heartbeat_seq != seq0:
                if not _healthy(hb):
                    raise DriveFault(
                        f"{self.name}: ODrive node {self.node_id} (firmware {self.firmware.label}) refused "
                        f"CLOSED_LOOP_CONTROL: axis error {self._error_text(hb.axis_error)}, state "
                        f"{hb.axis_state.name}, {hb.detail}"
                    )
                if hb.axis_state is od.AxisState.CLOSED_LOOP_CONTROL:
                    break
            now = self.now_ns()
            if now >= deadline:
                state = hb.axis_state.name if hb is not None else "unknown (no heartbeat)"
                extra = f", {hb.detail}" if hb is not None else ""
                raise TimeoutError_(
                    f"{self.name}: ODrive node {self.node_id} not CLOSED_LOOP_CONTROL within {timeout_s} s: "
                    f"stuck in {state}{extra}"
                )
            self._send_torque(0.0)  # feeds the watchdog while we wait
            self._wait_heartbeat(min(deadline, now + step_ns))
        self._state = DriveState.ENABLED
        self._fault_reason = None

    # --- cyclic -----------------------------------------------------------------------------------
    def begin_cycle(self, now_ns: int) -> None:
        """Nothing: the axis streams its encoder estimates on its own timer."""

    def _send_torque(self, torque_nm: float) -> bool:
        od.pack_set_input_torque_into(self._torque_buf, torque_nm, self._max_nm)
        return self.transport.send(self.input_torque_id, self._torque_buf)  # send copies it

    def write(self, u_v: float, now_ns: int) -> None:
        """Set_Input_Torque (N·m of u, clamped to max_torque_nm); 0 N·m unless ENABLED."""
        if self._state is DriveState.ENABLED:
            t = self._clamp(u_v, self._nm_per_v, self._max_nm)
            if t is None:  # non-finite: latched, never on the wire
                self.command_torque_nm = 0.0
                self._send_torque(0.0)
                return
            self.command_torque_nm = t
            self._send_torque(t)
        elif self._state is not DriveState.UNCONFIGURED:
            self.command_torque_nm = 0.0
            self._send_torque(0.0)

    # (supervise: DriveBase's heartbeat check; axis errors latch in on_frame)

    # --- stopping ---------------------------------------------------------------------------------

    def _stop(self) -> None:
        self.command_torque_nm = 0.0
        if self._state is DriveState.UNCONFIGURED:
            return
        self._suppressing(lambda: self._send_torque(0.0))
        self._suppressing(lambda: self._send(od.SetAxisState(od.AxisState.IDLE)))
        if self._state is not DriveState.FAULT:
            self._state = DriveState.DISABLED

    def quick_stop(self) -> None:
        """Torque 0 then IDLE (no controlled ramp in torque mode). Never raises."""
        self._stop()

    def disable(self) -> None:
        """Torque 0 then IDLE. Never raises; idempotent; a latched FAULT stays latched."""
        self._stop()

    def estop(self) -> None:
        """Estop frame: the axis disarms and latches ESTOP_REQUESTED; we latch FAULT. Never raises."""
        self._suppressing(lambda: self._send(od.Estop()))
        if self._state is not DriveState.UNCONFIGURED:
            self._latch_fault("estop requested by the master")

    def clear_fault(self, timeout_s: float = 1.0) -> None:
        """Clear_Errors (the firmware's frame: 0.6.x 1 byte, 0.5.x none), then a healthy heartbeat
        (axis_error == 0, 0.5.x: no error flag) -> DISABLED; TimeoutError_ otherwise."""
        if self._state is not DriveState.FAULT:
            return
        self._send(od.ClearErrors())
        deadline = self.now_ns() + int(timeout_s * 1e9)
        while True:
            if not self._wait_heartbeat(deadline):
                hb = self.heartbeat
                got = "no heartbeat" if hb is None else f"axis_error {self._error_text(hb.axis_error)}, {hb.detail}"
                raise TimeoutError_(
                    f"{self.name}: ODrive node {self.node_id} (firmware {self.firmware.label}) fault not cleared "
                    f"in {timeout_s} s ({got})"
                )
            hb = self.heartbeat
            if hb is not None and _healthy(hb):
                break
        self._state = DriveState.DISABLED
        self._fault_reason = None

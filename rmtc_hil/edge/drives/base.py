"""The contract between the control loop and a drive on the bus.

Lifecycle (start-up calls may block; cyclic calls never do):

    configure()  -> CONFIGURED   NMT/SDO set-up (CiA 402) or axis state/control mode (ODrive)
    enable()     -> ENABLED      the 402 state machine to OPERATION_ENABLED / CLOSED_LOOP_CONTROL
    cyclic:      begin_cycle(now_ns) ... read() -> Feedback ... write(u_v, now_ns)
    quick_stop() / disable()     -> DISABLED (always safe to call, any state, idempotent)

Frames arrive through :meth:`Drive.on_frame` (the transport dispatches by arbitration id, from the
loop thread). A drive latches faults (EMCY, status word fault bit, ODrive axis error, heartbeat
lost): once FAULT it ignores ``write`` and holds zero torque until :meth:`clear_fault` succeeds.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Protocol

import can

from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.errors import RmtcError

if TYPE_CHECKING:
    from rmtc_hil.edge.transport import CanTransport


class DriveState(enum.Enum):
    """Where a drive is in the configure -> enable -> disable lifecycle; FAULT is latched."""

    UNCONFIGURED = "unconfigured"
    CONFIGURED = "configured"
    ENABLED = "enabled"
    DISABLED = "disabled"
    FAULT = "fault"


class Feedback(NamedTuple):
    """The latest encoder sample of an axis, in SI units (a NamedTuple: immutable, and made every
    cycle for each axis at a fraction of a frozen dataclass's cost)."""

    position_m: float
    velocity_mps: float | None  #: from the drive, if it reports one
    rx_time_ns: int  #: monotonic receive time of the frame that carried it
    sequence: int  #: increments with each new sample; equal to the last read means "no new frame"
    fault: bool


class Drive(Protocol):
    """What the loop and the daemon need of one drive: lifecycle, frames, feedback, command, stopping."""

    name: str
    node_id: int
    #: the fault the drive was in at start-up and that ``clear_faults`` cleared (None: there was none)
    cleared_at_start: str | None

    @property
    def state(self) -> DriveState:
        """The lifecycle state; FAULT stays latched until a :meth:`clear_fault` or :meth:`enable` succeeds."""
        ...

    @property
    def fault_reason(self) -> str | None:
        """The first latched fault's text, naming the drive (None when not faulted)."""
        ...

    def arbitration_ids(self) -> tuple[int, ...]:
        """Identifiers this drive consumes (the transport routes them to on_frame)."""
        ...

    def configure(self, clear_faults: bool = False) -> None:
        """Bring the drive to a configured, disabled state. A fault it reports already is an error
        (DriveFault) unless ``clear_faults``: clearing it is the operator's decision, and recorded
        in :attr:`cleared_at_start`."""
        ...

    def enable(self, timeout_s: float = 1.0, clear_faults: bool = False) -> None:
        """Bring the configured drive to ENABLED (torque on); blocks up to ``timeout_s``.

        DriveError if not configured, DriveFault for a fault not to be cleared (``clear_faults``
        False), TimeoutError_ naming the state it got stuck in. No-op when ENABLED already.
        """
        ...

    def on_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
        """Handle one received frame (``timestamp_ns``: the transport's monotonic receive time); may latch FAULT."""
        ...

    def begin_cycle(self, now_ns: int) -> None:
        """Start of a control cycle (CiA 402: the master's SYNC is sent by the bus owner)."""
        ...

    def read(self) -> Feedback:
        """The latest encoder sample (its ``sequence`` tells whether it is new). Never blocks."""
        ...

    @property
    def sequence(self) -> int:
        """``read().sequence`` without building the sample: what a wait for fresh feedback polls."""
        ...

    def write(self, u_v: float, now_ns: int) -> None:
        """Command the control-law effort u [V] (converted with the drive's scaling to torque)."""
        ...

    def supervise(self, now_ns: int) -> None:
        """Heartbeat/watchdog checks; may latch FAULT. Cheap, called every cycle."""
        ...

    def quick_stop(self) -> None:
        """Zero torque through the drive's quick stop -> DISABLED (a latched FAULT stays). Never raises."""
        ...

    def disable(self) -> None:
        """Zero torque, power stage off -> DISABLED (FAULT stays). Never raises; idempotent; any state."""
        ...

    def clear_fault(self) -> None:
        """Reset a latched FAULT -> DISABLED (enable() again to run); blocks; TimeoutError_ if it stays."""
        ...


@dataclass(frozen=True)
class DriveOptions:
    """The times every drive has, whatever its protocol; a protocol's options extend them (built from
    the ``drives:`` config by the factory)."""

    cycle_period_s: float = 0.001
    heartbeat_timeout_s: float = 0.2  #: the master's check of the drive's heartbeat
    configure_timeout_s: float = 2.0


class DriveBase:
    """What every drive shares (the way python-can's ``BusABC`` carries what every bus shares): its
    identity and scaling, the state and its fault latch, the latest encoder sample and its cached
    :class:`Feedback`, the heartbeat-timeout check, the clamp of a command to the drive's limit,
    and stopping that never raises. A protocol subclass adds its frames, its start-up and its
    command frame; it calls :meth:`_register` at the end of its ``__init__`` and
    :meth:`_new_sample` for each encoder frame."""

    def __init__(self, name: str, node_id: int, transport: CanTransport, scaling: AxisScaling,
                 options: DriveOptions, *, now_ns: Callable[[], int] | None = None) -> None:
        self.name = name
        self.node_id = node_id
        self.transport = transport
        self.scaling = scaling
        self.now_ns = now_ns or transport.now_ns
        self.heartbeat_timeout_ns = options.heartbeat_timeout_s * 1e9
        self._state = DriveState.UNCONFIGURED
        self._fault_reason: str | None = None
        #: the fault the drive was in at start-up and that ``clear_faults`` cleared (None: there was none)
        self.cleared_at_start: str | None = None
        self.last_heartbeat_ns: int | None = None
        #: heartbeats are supervised from here until the first one arrives (set by configure())
        self._supervise_from_ns: int | None = None
        self._position_m = 0.0
        self._velocity_mps: float | None = None  #: None: the drive reports no velocity
        self._rx_ns = 0
        self._seq = 0
        self._feedback = Feedback(0.0, None, 0, 0, False)
        self._feedback_seq = -1
        self.commands_clamped = 0
        self.suppressed_errors = 0
        self.last_suppressed_error: str | None = None

    def _describe(self) -> str:
        """How :attr:`fault_reason` names the drive."""
        return f"{self.name} (node {self.node_id})"

    def arbitration_ids(self) -> tuple[int, ...]:
        """Identifiers this drive consumes; the subclass defines them (:meth:`_register` routes them)."""
        raise NotImplementedError

    def on_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
        """Handle one received frame of this drive; the subclass decodes its protocol."""
        raise NotImplementedError

    def _register(self) -> None:
        for arbitration_id in self.arbitration_ids():
            self.transport.register(arbitration_id, self.on_frame)

    # --- state -------------------------------------------------------------------------------------
    @property
    def state(self) -> DriveState:
        """The lifecycle state (FAULT stays latched until a successful clear_fault()/enable())."""
        return self._state

    @property
    def fault_reason(self) -> str | None:
        """The first reason FAULT latched, prefixed with the drive's name and node (None when not faulted)."""
        return self._fault_reason

    def _latch_fault(self, reason: str) -> None:
        """FAULT, keeping the first reason, until clear_fault()/enable() succeeds."""
        if self._state is not DriveState.FAULT:
            self._state = DriveState.FAULT
            self._fault_reason = f"{self._describe()}: {reason}"
        self._on_fault()

    def _on_fault(self) -> None:
        """Hook: what the protocol does when a fault latches (CiA 402: hold the power stage off)."""

    # --- feedback ----------------------------------------------------------------------------------
    def _new_sample(self, position_m: float, velocity_mps: float | None, rx_ns: int) -> None:
        self._position_m = position_m
        self._velocity_mps = velocity_mps
        self._rx_ns = rx_ns
        self._seq += 1

    @property
    def sequence(self) -> int:
        """The latest sample's sequence number (= ``read().sequence``)."""
        return self._seq

    def read(self) -> Feedback:
        """The latest sample (one Feedback object per sample: no allocation on a cycle without one)."""
        fault = self._state is DriveState.FAULT
        fb = self._feedback
        if self._feedback_seq != self._seq or fb.fault != fault:
            fb = Feedback(self._position_m, self._velocity_mps, self._rx_ns, self._seq, fault)
            self._feedback = fb
            self._feedback_seq = self._seq
        return fb

    # --- cyclic ------------------------------------------------------------------------------------
    def _clamp(self, u_v: float, per_v: float, limit: float) -> float | None:
        """u [V] in drive units (``per_v``), clamped to ±``limit`` (counted in
        :attr:`commands_clamped`); None for a non-finite u, which latches a fault and never reaches
        the wire."""
        x = u_v * per_v
        if -limit <= x <= limit:
            return x
        if x != x or math.isinf(u_v):  # NaN / inf: a control-law bug
            self._latch_fault(f"non-finite command u = {u_v!r} V")
            return None
        self.commands_clamped += 1
        return limit if x > 0 else -limit

    def supervise(self, now_ns: int) -> None:
        """Heartbeat lost -> FAULT (other faults latch as their frames arrive). Cheap, every cycle."""
        if self._state is DriveState.UNCONFIGURED or self._state is DriveState.FAULT:
            return
        ref = self.last_heartbeat_ns if self.last_heartbeat_ns is not None else self._supervise_from_ns
        if ref is not None and now_ns - ref > self.heartbeat_timeout_ns:
            self._latch_fault(f"heartbeat lost: none for {(now_ns - ref) / 1e6:.0f} ms "
                              f"(timeout {self.heartbeat_timeout_ns / 1e6:.0f} ms)")

    # --- stopping ----------------------------------------------------------------------------------
    def _suppressing(self, fn: Callable[[], object]) -> None:
        """Run a stopping step; a failure (the bus gone) is counted, never raised: every exit path
        must go on to disable the other drives."""
        try:
            fn()
        except (RmtcError, can.CanError, OSError) as exc:
            self.suppressed_errors += 1
            self.last_suppressed_error = str(exc)

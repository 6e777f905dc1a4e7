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
from dataclasses import dataclass
from typing import Protocol


class DriveState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    CONFIGURED = "configured"
    ENABLED = "enabled"
    DISABLED = "disabled"
    FAULT = "fault"


@dataclass(frozen=True)
class Feedback:
    """The latest encoder sample of an axis, in SI units."""

    position_m: float
    velocity_mps: float | None  #: from the drive, if it reports one
    rx_time_ns: int  #: monotonic receive time of the frame that carried it
    sequence: int  #: increments with each new sample; equal to the last read means "no new frame"
    fault: bool


class Drive(Protocol):
    name: str
    node_id: int
    #: the fault the drive was in at start-up and that ``clear_faults`` cleared (None: there was none)
    cleared_at_start: str | None

    @property
    def state(self) -> DriveState: ...

    @property
    def fault_reason(self) -> str | None: ...

    def arbitration_ids(self) -> tuple[int, ...]:
        """Identifiers this drive consumes (the transport routes them to on_frame)."""
        ...

    def configure(self, clear_faults: bool = False) -> None:
        """Bring the drive to a configured, disabled state. A fault it reports already is an error
        (DriveFault) unless ``clear_faults``: clearing it is the operator's decision, and recorded
        in :attr:`cleared_at_start`."""
        ...

    def enable(self, timeout_s: float = 1.0, clear_faults: bool = False) -> None: ...

    def on_frame(self, arbitration_id: int, data: bytes, timestamp_ns: int) -> None: ...

    def begin_cycle(self, now_ns: int) -> None:
        """Start of a control cycle (CiA 402: the master's SYNC is sent by the bus owner)."""
        ...

    def read(self) -> Feedback: ...

    def write(self, u_v: float, now_ns: int) -> None:
        """Command the control-law effort u [V] (converted with the drive's scaling to torque)."""
        ...

    def supervise(self, now_ns: int) -> None:
        """Heartbeat/watchdog checks; may latch FAULT. Cheap, called every cycle."""
        ...

    def quick_stop(self) -> None: ...

    def disable(self) -> None: ...

    def clear_fault(self) -> None: ...

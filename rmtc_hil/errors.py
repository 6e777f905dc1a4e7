"""The one exception hierarchy of rmtc-hil.

Every error the package raises on purpose derives from :class:`RmtcError`. The CLI turns any
``RmtcError`` into a one-line message and a non-zero exit status (never a traceback).
"""

from __future__ import annotations


def short_repr(x: object, n: int = 80, *, small_containers: bool = False) -> str:
    """``repr(x)`` for an error message, at most ``n`` characters, built without ever repr-ing a huge
    value whole: a string is cut first, an integer of more than 256 bits is named by its size, and a
    list, tuple, dict or set is named by its length (``small_containers``: one of at most 8 items,
    from a depth-bounded source such as a config file, is shown as it is)."""
    if isinstance(x, str):
        text = repr(x[: n + 1])
    elif isinstance(x, int) and not isinstance(x, bool) and x.bit_length() > 256:
        text = f"<an integer of {x.bit_length()} bits>"
    elif isinstance(x, list | tuple | dict | set):
        text = repr(x) if small_containers and len(x) <= 8 else f"<a {type(x).__name__} of {len(x)} items>"
    else:
        text = repr(x)
    return text if len(text) <= n else text[: n - 1] + "…"


class RmtcError(Exception):
    """Base of every error raised on purpose by rmtc-hil."""

    exit_code: int = 2


class UsageError(RmtcError):
    """A bad command-line argument."""


class ConfigError(RmtcError):
    """A configuration file is malformed or a value is out of range.

    The message names the file, the key (dotted path), the value and what was expected.
    """

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None) -> None:
        self.file = file
        self.key = key
        where = ""
        if file:
            where += f"{file if len(file) <= 200 else file[:199] + '…'}: "
        if key:
            where += f"{key if len(key) <= 120 else key[:119] + '…'}: "
        super().__init__(where + (message if len(message) <= 600 else message[:599] + "…"))


class TrajectoryError(RmtcError):
    """A trajectory cannot be planned (bad plant, unreachable, non-finite input)."""


class ProtocolError(RmtcError):
    """A CAN frame cannot be encoded or decoded."""


class UnknownFrameError(ProtocolError):
    """A frame whose identifier is not in the drive's table."""


class FrameLengthError(ProtocolError):
    """A frame with the wrong data length (DLC) for its identifier."""


class ValueRangeError(ProtocolError):
    """A value that does not fit the wire format (out of range, not finite)."""


class BusError(RmtcError):
    """The CAN transport failed (bus-off, error passive, TX buffer full, interface missing)."""


class DriveError(RmtcError):
    """A drive is faulted, did not respond, or did not reach the requested state."""


class DriveFault(DriveError):
    """A drive reported a fault (EMCY, status word fault bit, ODrive axis error)."""


class TimeoutError_(DriveError):  # trailing _: do not shadow the builtin
    """A drive did not answer in time (SDO, state transition, heartbeat)."""


class SafetyTrip(RmtcError):
    """The daemon's supervision tripped (limits, following error, lost frames, faults)."""


class IdentificationError(RmtcError):
    """The data cannot identify the plant (too short, no motion, saturated, no reversal)."""


class TelemetryError(RmtcError, ValueError):
    """Telemetry cannot be set up (bad channel schema, non-loopback viewer address, bad sink args)."""


class MoveRejected(RmtcError):
    """A requested move is refused (target beyond the software limits, queue full, not finite)."""


class CtlError(RmtcError):
    """The control socket cannot be used (no daemon at the path, path in use, bad reply)."""


class StopRequested(RmtcError):
    """A stop signal (SIGINT, SIGTERM, SIGHUP, SIGQUIT) arrived before the loop ran: start-up is
    abandoned, and the exit path disables every drive it had touched. Exit status 128 + the signal."""

    def __init__(self, signame: str, signum: int) -> None:
        self.signame = signame
        self.exit_code = 128 + signum
        super().__init__(f"stopped by {signame} before the control loop started; every drive disabled")

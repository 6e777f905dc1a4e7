"""What the kernel says about a SocketCAN interface: its kind, bitrate, state and error counters.

A SocketCAN bitrate is a property of the network interface, set by the administrator
(``ip link set can0 type can bitrate 1000000``) while the link is down; a program opening a raw CAN
socket cannot set it. So rmtc-hil does not apply ``drives.bitrate`` on socketcan: it reads the
interface's bitrate back and says, at start-up, whether it matches (:func:`bitrate_note`). The same
details (controller state, TX/RX error counters) serve ``rmtc-hil check``.

The details come from iproute2's ``ip -json -details -statistics link show dev <channel>``
(:func:`read_link`), parsed by the pure :func:`parse_link` so that tests feed it recorded output.
The call is bounded: two seconds, 1 MB of output. Without ``ip`` (or on a non-Linux host) the
result says so instead of guessing.
"""

from __future__ import annotations

import json
import logging
import subprocess
from dataclasses import dataclass
from enum import Enum
from typing import Any

log = logging.getLogger(__name__)

IP_TIMEOUT_S = 2.0
MAX_IP_OUTPUT_BYTES = 1 << 20


class LinkKind(Enum):
    """The kernel driver class of a CAN network interface."""

    CAN = "can"  #: a real controller (USB adapter, on-board CAN, ...): has a bitrate
    VCAN = "vcan"  #: a virtual CAN device: no bitrate, no errors
    VXCAN = "vxcan"
    OTHER = "other"
    UNKNOWN = "unknown"  #: could not be read (no ip, no such interface, ...)


@dataclass(frozen=True)
class LinkInfo:
    """One interface as ``ip -details -statistics`` shows it (None: not reported)."""

    channel: str
    kind: LinkKind
    up: bool | None = None
    bitrate: int | None = None
    state: str | None = None  #: controller state: ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, STOPPED
    tx_errors: int | None = None  #: the controller's transmit error counter (TEC)
    rx_errors: int | None = None  #: the controller's receive error counter (REC)
    bus_off_count: int | None = None
    restart_ms: int | None = None
    error: str | None = None  #: why the details could not be read


def parse_link(channel: str, text: str) -> LinkInfo:
    """``ip -json -details -statistics link show dev <channel>`` output -> :class:`LinkInfo`."""
    try:
        data = json.loads(text)
    except ValueError:
        return LinkInfo(channel, LinkKind.UNKNOWN, error="ip printed no JSON")
    if not isinstance(data, list) or not data or not isinstance(data[0], dict):
        return LinkInfo(channel, LinkKind.UNKNOWN, error=f"no interface {channel!r}")
    link: dict[str, Any] = data[0]
    info = _dict(link.get("linkinfo"))
    kind_text = str(info.get("info_kind", ""))
    try:
        kind = LinkKind(kind_text)
    except ValueError:
        kind = LinkKind.OTHER
    flags = link.get("flags")
    up = isinstance(flags, list) and "UP" in flags
    data_ = _dict(info.get("info_data"))
    timing = _dict(data_.get("bittiming"))
    berr = _dict(data_.get("berr_counter"))
    xstats = _dict(info.get("info_xstats"))
    return LinkInfo(
        channel,
        kind,
        up=up,
        bitrate=_int(timing.get("bitrate")),
        state=str(data_["state"]) if isinstance(data_.get("state"), str) else None,
        tx_errors=_int(berr.get("tx")),
        rx_errors=_int(berr.get("rx")),
        bus_off_count=_int(xstats.get("bus_off")),
        restart_ms=_int(data_.get("restart_ms")),
    )


def _dict(x: Any) -> dict[str, Any]:
    return x if isinstance(x, dict) else {}


def _int(x: Any) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) else None


def read_link(channel: str) -> LinkInfo:
    """Ask iproute2 about ``channel`` (bounded in time and size)."""
    try:
        proc = subprocess.run(
            ["ip", "-json", "-details", "-statistics", "link", "show", "dev", channel],
            capture_output=True, timeout=IP_TIMEOUT_S, check=False,
        )
    except FileNotFoundError:
        return LinkInfo(channel, LinkKind.UNKNOWN, error="iproute2's ip command is not installed")
    except (subprocess.TimeoutExpired, OSError) as exc:
        return LinkInfo(channel, LinkKind.UNKNOWN, error=f"ip did not answer ({type(exc).__name__})")
    if proc.returncode != 0:
        why = proc.stderr[:200].decode("utf-8", "replace").strip() or f"exit {proc.returncode}"
        return LinkInfo(channel, LinkKind.UNKNOWN, error=why)
    return parse_link(channel, proc.stdout[:MAX_IP_OUTPUT_BYTES].decode("utf-8", "replace"))


def bitrate_note(link: LinkInfo, expected_bps: int) -> tuple[int, str]:
    """(logging level, message) on whether ``link`` runs at ``expected_bps``. Never raises: a wrong
    bitrate shows up as silence or error frames on the bus, so it is said loudly at start-up, but the
    interface is the administrator's to set."""
    ch = link.channel
    fix = (f"sudo ip link set {ch} down && sudo ip link set {ch} type can bitrate {expected_bps} && "
           f"sudo ip link set {ch} up")
    if link.kind is LinkKind.CAN:
        if link.bitrate == expected_bps:
            return logging.INFO, f"{ch}: {link.bitrate} bit/s, as configured"
        if link.bitrate is None:
            return logging.WARNING, (f"{ch}: the kernel reports no bitrate (is it configured?); the config says "
                                     f"{expected_bps} bit/s. rmtc-hil does not set it: {fix}")
        return logging.WARNING, (f"{ch} runs at {link.bitrate} bit/s but the config says {expected_bps}; "
                                 f"rmtc-hil does not change it (every node on the bus must agree): {fix}")
    if link.kind in (LinkKind.VCAN, LinkKind.VXCAN):
        return logging.INFO, (f"{ch}: a virtual CAN device ({link.kind.value}); the bitrate {expected_bps} bit/s "
                              "is not applied, only used for bus-load figures")
    return logging.WARNING, (f"{ch}: cannot check its bitrate ({link.error or link.kind.value}); rmtc-hil does not "
                             f"set it. Make sure it runs at {expected_bps} bit/s: {fix}")

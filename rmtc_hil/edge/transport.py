"""CAN transport over python-can (``socketcan``, ``virtual``) for the 1 kHz loop.

One :class:`CanTransport` owns one python-can bus and is used from ONE thread (the loop): no
Notifier, no thread hand-offs. The loop calls

* :meth:`CanTransport.send` -- non-blocking; a full TX queue (``can.CanOperationError``, ENOBUFS on
  socketcan) is counted in ``stats.tx_dropped``, recorded as an event and reported by returning
  False; after ``max_consecutive_tx_drops`` drops in a row it raises :class:`BusError`.
* :meth:`CanTransport.poll` -- drains up to ``max_frames`` received frames with ``recv(timeout=0)``
  and dispatches them by arbitration id to the registered handlers
  ``handler(arbitration_id, data: bytes, timestamp_ns: int)``.
* :meth:`CanTransport.receive_until` -- waits (bounded by ``deadline_ns``) until ``done()`` is
  true, dispatching frames as they arrive; the loop uses it to wait for this cycle's encoder
  frames.

Timestamps. python-can's ``Message.timestamp`` is wall-clock (epoch) time on socketcan (kernel
SO_TIMESTAMPNS) and ``time.time()`` on the virtual bus, neither of which is comparable with the
loop's monotonic clock. Each frame is therefore stamped with ``now_ns()`` (default
``time.monotonic_ns``) at the moment this transport takes it off the socket. That is the time
the loop could first react to it, which is what latency and heartbeat supervision need; the
difference from the kernel stamp is the poll latency (bounded by the cycle). ``now_ns`` is
injectable so tests run on a :class:`FakeClock`.

Error frames (socketcan delivers them: python-can enables CAN_RAW_ERR_FILTER) are decoded by the
pure :mod:`rmtc_hil.core.protocol.can_errors`, counted, queued as :class:`BusEvent` and folded
into :attr:`CanTransport.bus_state`; the daemon trips on ``BusState.BUS_OFF``.

Frames whose id has no handler are counted (``stats.unknown_ids``); an exception a handler raises
(a protocol decode error on a garbage frame) is counted in ``stats.decode_errors`` and the frame is
dropped: one bad frame never stops the loop. Remote (RTR) frames are dispatched only to handlers
registered with ``remote=True``.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import can

from rmtc_hil.config.drives import Interface
from rmtc_hil.core.protocol.can_errors import BusCondition, BusState, ErrorFrame, decode_error_frame, next_bus_state
from rmtc_hil.edge.linkinfo import bitrate_note, read_link
from rmtc_hil.errors import BusError, ProtocolError

log = logging.getLogger(__name__)

SO_RCVBUFFORCE = 33  #: Linux <asm-generic/socket.h>; Python does not export it
DEFAULT_RCVBUF_BYTES = 4 << 20
DEFAULT_MAX_CONSECUTIVE_TX_DROPS = 10
_WAIT_SLICE_S = 0.0005  #: receive_until blocks in recv for at most this long at a time


class Frame(can.Message):
    """A ``can.Message`` that is cheap to make and to deep-copy.

    python-can's ``virtual`` bus deep-copies every frame once per receiving bus, and
    ``Message.__deepcopy__`` copies the payload through :func:`copy.deepcopy`'s generic reduce
    protocol: on this project's machines about 60 % of a virtual send, which the loop paid three
    times a cycle for nothing. The copy made here is the same frame, field for field, with its own
    ``bytearray``; every other interface never copies, so nothing changes there. :meth:`standard`
    makes the loop's frames without ``Message.__init__``'s keyword handling (0.4 µs instead of 1.1 µs here)."""

    __slots__ = ()

    @classmethod
    def standard(cls, arbitration_id: int, data: bytes | bytearray | None, dlc: int,
                 is_remote: bool = False) -> Frame:
        """A standard-id (11-bit) data frame, or a remote frame (``data`` None), as
        ``Message(arbitration_id=…, data=…, is_extended_id=False, is_remote_frame=…, dlc=…)`` makes it."""
        m = _new(cls)
        m.timestamp = 0.0
        m.arbitration_id = arbitration_id
        m.is_extended_id = False
        m.is_remote_frame = is_remote
        m.is_error_frame = False
        m.channel = None
        m.dlc = dlc
        m.data = bytearray() if data is None or is_remote else bytearray(data)
        m.is_fd = False
        m.is_rx = True
        m.bitrate_switch = False
        m.error_state_indicator = False
        return m

    def __deepcopy__(self, memo: dict[int, Any] | None) -> Frame:
        m = _new(Frame)
        m.timestamp = self.timestamp
        m.arbitration_id = self.arbitration_id
        m.is_extended_id = self.is_extended_id
        m.is_remote_frame = self.is_remote_frame
        m.is_error_frame = self.is_error_frame
        m.channel = self.channel  # a str, an int or None: immutable
        m.dlc = self.dlc
        m.data = bytearray(self.data)
        m.is_fd = self.is_fd
        m.is_rx = self.is_rx
        m.bitrate_switch = self.bitrate_switch
        m.error_state_indicator = self.error_state_indicator
        return m


_new = object.__new__

Handler = Callable[[int, bytes, int], None]


class FakeClock:
    """A monotonic nanosecond clock for tests: ``clock()`` returns the time, ``advance`` moves it.

    ``step_ns`` > 0 advances the clock by that much on every read (so code that polls a deadline
    terminates without real waiting).
    """

    def __init__(self, start_ns: int = 0, step_ns: int = 0) -> None:
        self.t_ns = start_ns
        self.step_ns = step_ns

    def __call__(self) -> int:
        t = self.t_ns
        self.t_ns += self.step_ns
        return t

    def advance(self, dt_ns: int) -> None:
        """Move the clock forward by ``dt_ns`` nanoseconds."""
        self.t_ns += dt_ns


@dataclass
class TransportStats:
    """Counters of one transport since it was built: frames received and sent, TX drops, unknown ids,
    handler decode errors, error frames, remote frames."""

    frames_rx: int = 0
    frames_tx: int = 0
    unknown_ids: int = 0
    decode_errors: int = 0
    error_frames: int = 0
    tx_dropped: int = 0
    remote_rx: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a new ``{name: count}`` dict."""
        return dict(self.__dict__)


class BusEventKind(Enum):
    """What a :class:`BusEvent` records."""

    ERROR_FRAME = "error_frame"
    TX_DROPPED = "tx_dropped"
    BUS_STATE = "bus_state"  #: bus_state changed
    RX_FAILED = "rx_failed"  #: recv raised (interface down)


@dataclass(frozen=True)
class BusEvent:
    """One bus incident kept in ``CanTransport.events``: its kind, monotonic time [ns] and one-line text."""

    kind: BusEventKind
    time_ns: int
    text: str
    error_frame: ErrorFrame | None = None
    bus_state: BusState | None = None


@dataclass
class _Route:
    handler: Handler
    remote: bool


@dataclass
class _Last:
    """Details of the most recent decode error (for logs)."""

    arbitration_id: int = -1
    text: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def raise_receive_buffer(bus: can.BusABC, nbytes: int = DEFAULT_RCVBUF_BYTES) -> int | None:
    """Raise a socketcan bus's socket receive buffer; returns the size the kernel reports.

    SO_RCVBUFFORCE (needs CAP_NET_ADMIN) ignores net.core.rmem_max; without the capability fall
    back to SO_RCVBUF (capped at rmem_max). None for buses without a socket (virtual).
    """
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def _interface(interface: Interface | str) -> Interface:
    try:
        return Interface(interface)
    except ValueError:
        allowed = ", ".join(i.value for i in Interface)
        raise BusError(f"CAN interface {interface!r} is not supported; use one of {allowed}") from None


def open_bus(
    interface: Interface | str,
    channel: str,
    bitrate: int | None = None,
    *,
    receive_own: bool = False,
    rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES,
) -> can.BusABC:
    """A python-can bus (socketcan: with a raised receive buffer). BusError if it cannot open."""
    iface = _interface(interface)
    kwargs: dict[str, Any] = {"receive_own_messages": receive_own}
    if bitrate is not None and iface is not Interface.SOCKETCAN:  # socketcan: the kernel's (edge/linkinfo.py)
        kwargs["bitrate"] = bitrate  # virtual: accepted and ignored
    try:
        bus = can.Bus(interface=iface.value, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise BusError(f"cannot open CAN interface {iface.value} channel {channel!r}: {exc}") from None
    if iface is Interface.SOCKETCAN:
        try:
            raise_receive_buffer(bus, rcvbuf_bytes)
        except OSError as exc:
            bus.shutdown()
            raise BusError(f"cannot raise the receive buffer on {channel!r}: {exc}") from None
    return bus


class CanTransport:
    """Single-threaded send/poll/dispatch over one python-can bus (see the module docstring)."""

    def __init__(
        self,
        bus: can.BusABC,
        *,
        now_ns: Callable[[], int] = time.monotonic_ns,
        max_consecutive_tx_drops: int = DEFAULT_MAX_CONSECUTIVE_TX_DROPS,
        open_sibling: Callable[[], can.BusABC] | None = None,
        max_events: int = 256,
    ) -> None:
        self.bus = bus
        self.now_ns = now_ns
        self.max_consecutive_tx_drops = max_consecutive_tx_drops
        #: opens another bus on the same interface/channel (None: built on a bare bus, which has no sibling)
        self._open_sibling = open_sibling
        self.stats = TransportStats()
        self.events: deque[BusEvent] = deque(maxlen=max_events)
        self.last_decode_error = _Last()
        self._routes: dict[int, _Route] = {}
        self._bus_state = BusState.ERROR_ACTIVE
        self._consecutive_drops = 0
        self._closed = False

    # --- construction --------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        interface: Interface | str,
        channel: str,
        bitrate: int | None = None,
        receive_own: bool = False,
        *,
        rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES,
        now_ns: Callable[[], int] = time.monotonic_ns,
        max_consecutive_tx_drops: int = DEFAULT_MAX_CONSECUTIVE_TX_DROPS,
    ) -> CanTransport:
        """Open a bus (:func:`open_bus`) and wrap it; socketcan: log how the kernel's bitrate compares
        with ``bitrate``. BusError if the interface is unsupported or cannot open."""
        iface = _interface(interface)
        bus = open_bus(iface, channel, bitrate, receive_own=receive_own, rcvbuf_bytes=rcvbuf_bytes)
        if iface is Interface.SOCKETCAN and bitrate is not None:
            level, note = bitrate_note(read_link(channel), bitrate)  # socketcan's bitrate is the kernel's
            log.log(level, note)
        return cls(
            bus,
            now_ns=now_ns,
            max_consecutive_tx_drops=max_consecutive_tx_drops,
            open_sibling=functools.partial(open_bus, iface, channel, bitrate),
        )

    def open_sibling_bus(self) -> can.BusABC:
        """Another python-can bus on the same interface/channel (for canopen's SDO phase)."""
        if self._open_sibling is None:
            raise BusError("this transport was built on a bare bus; it cannot open a sibling bus")
        return self._open_sibling()

    def close(self) -> None:
        """Shut the bus down; idempotent, never raises a CAN/OS error. send/poll raise BusError after it."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(can.CanError, OSError):
                self.bus.shutdown()

    def __enter__(self) -> CanTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- routing -------------------------------------------------------------------------------
    def register(self, arbitration_id: int, handler: Handler, *, remote: bool = False) -> None:
        """Route frames with ``arbitration_id`` to ``handler``; one handler per id."""
        old = self._routes.get(arbitration_id)
        if old is not None and old.handler != handler:
            raise BusError(f"arbitration id 0x{arbitration_id:03X} already has a handler")
        self._routes[arbitration_id] = _Route(handler, remote)

    def register_many(self, arbitration_ids: Iterable[int], handler: Handler) -> None:
        """:meth:`register` ``handler`` (data frames only) for each of ``arbitration_ids``."""
        for a in arbitration_ids:
            self.register(a, handler)

    def unregister(self, arbitration_id: int) -> None:
        """Drop the route of ``arbitration_id`` (its frames count as unknown ids again); no error if none."""
        self._routes.pop(arbitration_id, None)

    # --- state ---------------------------------------------------------------------------------
    @property
    def bus_state(self) -> BusState:
        """The controller state folded from the error frames seen (ERROR_ACTIVE until one says otherwise)."""
        return self._bus_state

    @property
    def bus_off(self) -> bool:
        """True while the controller is BUS_OFF (sticky until a restart error frame); the daemon trips on it."""
        return self._bus_state is BusState.BUS_OFF

    def _event(self, event: BusEvent) -> None:
        self.events.append(event)

    # --- TX --------------------------------------------------------------------------------------
    def send(
        self, arbitration_id: int, data: bytes | bytearray, *, is_remote: bool = False, dlc: int | None = None
    ) -> bool:
        """Queue one standard-id frame without blocking. True if queued, False if dropped.

        ``data`` is copied into the frame: the caller may reuse its buffer at once.

        Raises BusError after ``max_consecutive_tx_drops`` drops in a row, or when the bus is
        closed / the interface is gone (other errno than ENOBUFS/EAGAIN).
        """
        if self._closed:
            raise BusError(f"CAN send of 0x{arbitration_id:03X}: the transport is closed")
        msg = Frame.standard(arbitration_id, data, dlc if dlc is not None else (0 if is_remote else len(data)),
                             is_remote)
        try:
            self.bus.send(msg, timeout=None)
        except ValueError as exc:  # python-can 4.6 on a shut-down socket (fd -1)
            raise BusError(f"CAN send of 0x{arbitration_id:03X} failed: {exc}") from None
        except can.CanOperationError as exc:
            code = getattr(exc, "error_code", None)
            if code not in (None, errno.ENOBUFS, errno.EAGAIN) or self._closed:
                raise BusError(f"CAN send of 0x{arbitration_id:03X} failed: {exc}") from None
            return self._dropped(arbitration_id, str(exc))
        except can.CanError as exc:
            raise BusError(f"CAN send of 0x{arbitration_id:03X} failed: {exc}") from None
        self.stats.frames_tx += 1
        self._consecutive_drops = 0
        return True

    def _dropped(self, arbitration_id: int, why: str) -> bool:
        self.stats.tx_dropped += 1
        self._consecutive_drops += 1
        text = f"TX 0x{arbitration_id:03X} dropped ({why}); {self._consecutive_drops} in a row"
        self._event(BusEvent(BusEventKind.TX_DROPPED, self.now_ns(), text))
        if self._consecutive_drops >= self.max_consecutive_tx_drops:
            raise BusError(f"TX buffer full: {self._consecutive_drops} frames dropped in a row (last: {text})")
        return False

    # --- RX --------------------------------------------------------------------------------------
    def _recv(self, timeout: float) -> can.Message | None:
        if self._closed:
            raise BusError("CAN receive: the transport is closed")
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError) as exc:  # ValueError: python-can on a shut-down socket
            self._event(BusEvent(BusEventKind.RX_FAILED, self.now_ns(), str(exc)))
            raise BusError(f"CAN receive failed: {exc}") from None

    def _dispatch(self, msg: can.Message) -> None:
        t = self.now_ns()
        if msg.is_error_frame:
            self._on_error_frame(msg, t)
            return
        self.stats.frames_rx += 1
        if msg.is_extended_id:
            self.stats.unknown_ids += 1
            return
        arb = msg.arbitration_id
        route = self._routes.get(arb)
        if msg.is_remote_frame:
            self.stats.remote_rx += 1
            if route is None or not route.remote:
                self.stats.unknown_ids += 1
                return
        elif route is None:
            self.stats.unknown_ids += 1
            return
        data = bytes(msg.data) if not msg.is_remote_frame else bytes(msg.dlc)
        try:
            route.handler(arb, data, t)
        except ProtocolError as exc:
            self.stats.decode_errors += 1
            self.last_decode_error = _Last(arb, str(exc))

    def _on_error_frame(self, msg: can.Message, t: int) -> None:
        self.stats.error_frames += 1
        frame = decode_error_frame(msg.arbitration_id, bytes(msg.data))
        self._event(BusEvent(BusEventKind.ERROR_FRAME, t, frame.describe(), error_frame=frame))
        new = next_bus_state(self._bus_state, frame)
        if new is not self._bus_state:
            self._bus_state = new
            self._event(BusEvent(BusEventKind.BUS_STATE, t, f"bus state {new.value}", bus_state=new))

    def inject(self, msg: can.Message) -> None:
        """Dispatch ``msg`` as if received now (tests, replay)."""
        self._dispatch(msg)

    def poll(self, max_frames: int = 64) -> int:
        """Dispatch up to ``max_frames`` already-received frames; returns how many were taken."""
        n = 0
        recv = self._recv
        while n < max_frames:
            msg = recv(0.0)
            if msg is None:
                break
            n += 1
            self._dispatch(msg)
        return n

    def receive_until(self, deadline_ns: int, done: Callable[[], bool], max_frames: int = 1024) -> bool:
        """Dispatch frames until ``done()`` (True) or ``now_ns() >= deadline_ns`` (False).

        Blocks in ``recv`` in slices of at most 0.5 ms (real time), so a fake clock must be
        advanced by the caller or have ``step_ns``; at most ``max_frames`` frames are taken.
        Everything already received is dispatched first, so a frame queued behind an old
        ``done()``-satisfying one (a heartbeat behind a TPDO) is never left for a later cycle.
        """
        n = self.poll(max_frames)
        while True:
            if done():
                return True
            remaining_ns = deadline_ns - self.now_ns()
            if remaining_ns <= 0 or n >= max_frames:
                return False
            msg = self._recv(min(remaining_ns * 1e-9, _WAIT_SLICE_S))
            if msg is not None:
                n += 1
                self._dispatch(msg)

    def bus_conditions_seen(self) -> BusCondition:
        """Union of the conditions of the error frames still in ``events``."""
        c = BusCondition.NONE
        for e in self.events:
            if e.error_frame is not None:
                c |= e.error_frame.conditions
        return c

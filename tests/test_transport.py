"""CanTransport on python-can's virtual bus and on fake buses; the SocketCAN error-frame decoder."""

from __future__ import annotations

import copy
import errno
from collections.abc import Iterator

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rmtc_hil.core.protocol import can_errors as ce
from rmtc_hil.core.protocol.can_errors import BusCondition, BusState, decode_error_frame, next_bus_state
from rmtc_hil.edge.transport import BusEventKind, CanTransport, FakeClock, Frame, raise_receive_buffer
from rmtc_hil.errors import BusError, FrameLengthError


@pytest.fixture
def pair(virtual_channel: str) -> Iterator[tuple[CanTransport, can.BusABC]]:
    clock = FakeClock(1_000_000)
    t = CanTransport.open("virtual", virtual_channel, now_ns=clock)
    peer = can.Bus(interface="virtual", channel=virtual_channel)
    yield t, peer
    t.close()
    peer.shutdown()


def _msg(arb: int, data: bytes = b"", **kw: object) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False, **kw)  # type: ignore[arg-type]


def test_send_and_poll_dispatch_by_id_with_monotonic_stamp(pair: tuple[CanTransport, can.BusABC]) -> None:
    t, peer = pair
    got: list[tuple[int, bytes, int]] = []
    t.register(0x181, lambda a, d, ts: got.append((a, d, ts)))
    assert t.send(0x201, b"\x0f\x00\x10\x00") is True
    rx = peer.recv(1.0)
    assert rx is not None and rx.arbitration_id == 0x201 and bytes(rx.data) == b"\x0f\x00\x10\x00"
    peer.send(_msg(0x181, b"\x27\x02\x01\x00\x00\x00"))
    peer.send(_msg(0x182, b"\x00"))  # nobody registered
    assert t.poll() == 2
    assert got == [(0x181, b"\x27\x02\x01\x00\x00\x00", 1_000_000)]  # stamped by the injected clock
    assert t.stats.frames_tx == 1 and t.stats.frames_rx == 2 and t.stats.unknown_ids == 1


def test_poll_respects_max_frames(pair: tuple[CanTransport, can.BusABC]) -> None:
    t, peer = pair
    seen: list[int] = []
    t.register(0x10, lambda a, d, ts: seen.append(d[0]))
    for i in range(5):
        peer.send(_msg(0x10, bytes([i])))
    assert t.poll(3) == 3 and seen == [0, 1, 2]
    assert t.poll(3) == 2 and seen == [0, 1, 2, 3, 4]
    assert t.poll(3) == 0


def test_handler_protocol_error_is_counted_not_raised(pair: tuple[CanTransport, can.BusABC]) -> None:
    t, peer = pair

    def bad(a: int, d: bytes, ts: int) -> None:
        raise FrameLengthError("short")

    t.register(0x181, bad)
    peer.send(_msg(0x181, b"\x01"))
    peer.send(_msg(0x181, b"\x01\x02"))
    assert t.poll() == 2
    assert t.stats.decode_errors == 2 and t.last_decode_error.arbitration_id == 0x181


def test_extended_and_remote_frames_are_not_misrouted(pair: tuple[CanTransport, can.BusABC]) -> None:
    t, peer = pair
    got: list[int] = []
    t.register(0x21, lambda a, d, ts: got.append(a))
    peer.send(can.Message(arbitration_id=0x21, is_extended_id=True, data=b"\x00"))
    peer.send(can.Message(arbitration_id=0x21, is_extended_id=False, is_remote_frame=True, dlc=8))
    t.poll()
    assert got == [] and t.stats.unknown_ids == 2 and t.stats.remote_rx == 1


def test_receive_until_done_and_deadline(pair: tuple[CanTransport, can.BusABC]) -> None:
    t, peer = pair
    seen: list[int] = []
    t.register(0x181, lambda a, d, ts: seen.append(a))
    peer.send(_msg(0x181, b"\x00" * 6))
    clock = t.now_ns
    assert isinstance(clock, FakeClock)
    assert t.receive_until(clock.t_ns + 10**9, lambda: len(seen) == 1) is True
    clock.step_ns = 100_000  # every clock read moves 0.1 ms: the deadline passes without frames
    assert t.receive_until(clock.t_ns + 1_000_000, lambda: len(seen) == 2) is False


def test_register_conflict_raises(pair: tuple[CanTransport, can.BusABC]) -> None:
    t, _ = pair
    t.register(0x1, lambda a, d, ts: None)
    with pytest.raises(BusError):
        t.register(0x1, lambda a, d, ts: None)


class FullBus(can.BusABC):
    """A bus whose TX queue is always full (python-can raises CanOperationError, ENOBUFS)."""

    def __init__(self, errno_: int | None = errno.ENOBUFS) -> None:
        super().__init__(channel="full")
        self.errno_ = errno_
        self.rx: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Failed to transmit: No buffer space available", self.errno_)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.rx.pop(0) if self.rx else None), False


def test_tx_buffer_full_is_counted_then_raises() -> None:
    t = CanTransport(FullBus(), max_consecutive_tx_drops=3, now_ns=FakeClock())
    assert t.send(0x201, b"\x00\x00\x00\x00") is False
    assert t.send(0x201, b"\x00\x00\x00\x00") is False
    assert t.stats.tx_dropped == 2
    assert [e.kind for e in t.events] == [BusEventKind.TX_DROPPED] * 2
    with pytest.raises(BusError, match="3 frames dropped in a row"):
        t.send(0x201, b"\x00\x00\x00\x00")
    assert t.stats.tx_dropped == 3 and t.stats.frames_tx == 0


def test_tx_other_errno_is_a_bus_error() -> None:
    t = CanTransport(FullBus(errno.ENETDOWN), now_ns=FakeClock())
    with pytest.raises(BusError, match="failed"):
        t.send(0x201, b"")
    assert t.stats.tx_dropped == 0


def test_bus_off_error_frame_surfaces_then_restart() -> None:
    bus = FullBus()
    t = CanTransport(bus, now_ns=FakeClock(5))
    bus.rx.append(can.Message(arbitration_id=ce.CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
    t.poll()
    assert t.bus_state is BusState.BUS_OFF and t.bus_off and t.stats.error_frames == 1
    kinds = [e.kind for e in t.events]
    assert kinds == [BusEventKind.ERROR_FRAME, BusEventKind.BUS_STATE]
    assert t.events[1].bus_state is BusState.BUS_OFF
    passive = bytes([0, ce.CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0])
    bus.rx.append(can.Message(arbitration_id=ce.CAN_ERR_CRTL, is_error_frame=True, data=passive))
    t.poll()
    assert t.bus_state is BusState.BUS_OFF  # sticky until the controller restarts
    bus.rx.append(can.Message(arbitration_id=ce.CAN_ERR_RESTARTED, is_error_frame=True, data=bytes(8)))
    t.poll()
    assert t.bus_state is BusState.ERROR_ACTIVE and BusCondition.BUS_OFF in t.bus_conditions_seen()


def test_raise_receive_buffer_is_none_on_virtual(virtual_channel: str) -> None:
    with can.Bus(interface="virtual", channel=virtual_channel) as b:
        assert raise_receive_buffer(b) is None


def test_open_unknown_interface_is_bus_error() -> None:
    with pytest.raises(BusError, match="not supported"):
        CanTransport.open("udp_multicast", "x")
    with pytest.raises(BusError, match="cannot open"):
        CanTransport.open("socketcan", "rmtc-no-such-if0")


# ---- the pure decoder ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("class_bits", "data", "cond", "state"),
    [
        (ce.CAN_ERR_BUSOFF, bytes(8), BusCondition.BUS_OFF, BusState.BUS_OFF),
        (ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0]),
         BusCondition.CONTROLLER | BusCondition.ERROR_PASSIVE, BusState.ERROR_PASSIVE),
        (ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_TX_WARNING, 0, 0, 0, 0, 0, 0]),
         BusCondition.CONTROLLER | BusCondition.ERROR_WARNING, BusState.ERROR_WARNING),
        (ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_RX_OVERFLOW, 0, 0, 0, 0, 0, 0]),
         BusCondition.CONTROLLER | BusCondition.RX_OVERFLOW, BusState.ERROR_ACTIVE),
        (ce.CAN_ERR_RESTARTED, bytes(8), BusCondition.RESTARTED, BusState.ERROR_ACTIVE),
        (ce.CAN_ERR_ACK | ce.CAN_ERR_TX_TIMEOUT, bytes(8), BusCondition.NO_ACK | BusCondition.TX_TIMEOUT,
         BusState.ERROR_ACTIVE),
        (ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, bytes(8), BusCondition.PROTOCOL_VIOLATION | BusCondition.BUS_ERROR,
         BusState.ERROR_ACTIVE),
        (ce.CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 130, 4]), BusCondition.ERROR_PASSIVE, BusState.ERROR_PASSIVE),
        (ce.CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 100, 4]), BusCondition.ERROR_WARNING, BusState.ERROR_WARNING),
    ],
)
def test_error_frame_table(class_bits: int, data: bytes, cond: BusCondition, state: BusState) -> None:
    f = decode_error_frame(class_bits, data)
    assert f.conditions == cond
    assert next_bus_state(BusState.ERROR_ACTIVE, f) is state


def test_error_frame_details() -> None:
    f = decode_error_frame(ce.CAN_ERR_LOSTARB | ce.CAN_ERR_CNT, bytes([7, 0, 0, 0, 0, 0, 12, 34]))
    assert f.lost_arbitration_bit == 7 and (f.tx_error_count, f.rx_error_count) == (12, 34)
    assert "lost_arbitration" in f.describe() and "tec=12" in f.describe()
    assert decode_error_frame(0, b"").describe() == "unspecified"


@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.sampled_from(list(BusState)))
def test_error_decoder_never_raises(bits: int, data: bytes, state: BusState) -> None:
    f = decode_error_frame(bits, data)
    assert isinstance(next_bus_state(state, f), BusState)
    if bits & ce.CAN_ERR_BUSOFF:
        assert next_bus_state(state, f) is BusState.BUS_OFF


def test_io_after_close_raises_bus_error(virtual_channel: str) -> None:
    """python-can raises ValueError on a shut-down socket; the transport says BusError instead."""
    from rmtc_hil.edge.transport import CanTransport
    from rmtc_hil.errors import BusError

    tr = CanTransport.open("virtual", virtual_channel)
    tr.close()
    with pytest.raises(BusError, match="closed"):
        tr.send(0x123, b"\x01")
    with pytest.raises(BusError, match="closed"):
        tr.poll()


_MESSAGE_FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                   "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


@given(arb=st.integers(0, 0x7FF), data=st.binary(max_size=8), remote=st.booleans(), ts=st.floats(0, 1e9))
def test_frame_deepcopy_is_the_same_frame_with_its_own_payload(arb: int, data: bytes, remote: bool, ts: float) -> None:
    # the virtual bus deep-copies every frame per receiver: Frame's copy must be python-can's, field for field
    f = Frame(timestamp=ts, arbitration_id=arb, data=None if remote else data, is_extended_id=False,
              is_remote_frame=remote, dlc=len(data), channel="vc", check=False)
    ours, theirs = copy.deepcopy(f), can.Message.__deepcopy__(f, {})
    assert type(ours) is Frame
    for name in _MESSAGE_FIELDS:
        assert getattr(ours, name) == getattr(theirs, name) == getattr(f, name), name
    assert ours.data is not f.data
    if ours.data:
        ours.data[0] ^= 0xFF
        assert f.data[0] != ours.data[0]  # the copy is independent


@given(arb=st.integers(0, 0x7FF), data=st.binary(max_size=8), remote=st.booleans())
def test_frame_standard_is_the_frame_message_init_makes(arb: int, data: bytes, remote: bool) -> None:
    # Frame.standard skips Message.__init__: every field must still be the constructor's
    ours = Frame.standard(arb, None if remote else data, len(data), remote)
    theirs = can.Message(arbitration_id=arb, data=None if remote else data, is_extended_id=False,
                         is_remote_frame=remote, dlc=len(data), check=True)
    assert type(ours) is Frame
    for name in _MESSAGE_FIELDS:
        assert getattr(ours, name) == getattr(theirs, name), name
    assert isinstance(ours.data, bytearray)
    # a payload given as bytes on a remote frame is dropped, as python-can drops it
    assert Frame.standard(arb, b"\x01", 1, True).data == bytearray()


def test_transport_sends_frames_a_virtual_receiver_sees_unchanged() -> None:
    a = can.Bus(interface="virtual", channel="frame-copy", receive_own_messages=False)
    b = can.Bus(interface="virtual", channel="frame-copy")
    try:
        t = CanTransport(a)
        assert t.send(0x201, b"\x0f\x00\x10\x27")
        msg = b.recv(1.0)
        assert msg is not None and isinstance(msg, Frame)
        assert (msg.arbitration_id, bytes(msg.data), msg.dlc, msg.is_rx) == (0x201, b"\x0f\x00\x10\x27", 4, True)
        buf = bytearray(b"\x01\x02")  # the drives reuse one buffer per PDO: send must copy it
        assert t.send(0x202, buf)
        buf[0] = 0xFF
        msg = b.recv(1.0)
        assert msg is not None and bytes(msg.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()

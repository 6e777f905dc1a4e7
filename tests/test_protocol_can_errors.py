"""The SocketCAN error-frame decoder (core/protocol/can_errors.py), field by field: which data byte
each class bit of linux/can/error.h unlocks, the ISO 11898-1 counter thresholds on their values, and
the text of :meth:`ErrorFrame.describe`. The table of whole frames is in tests/test_transport.py."""

from __future__ import annotations

import pytest

from rmtc_hil.core.protocol import can_errors as ce
from rmtc_hil.core.protocol.can_errors import BusCondition, BusState, decode_error_frame, next_bus_state


def test_every_field_of_a_full_frame() -> None:
    bits = ce.CAN_ERR_LOSTARB | ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT
    f = decode_error_frame(bits, bytes([7, ce.CAN_ERR_CRTL_RX_OVERFLOW, 0, 0, 0, 0, 12, 34]))
    assert f == ce.ErrorFrame(bits, BusCondition.LOST_ARBITRATION | BusCondition.CONTROLLER | BusCondition.RX_OVERFLOW,
                              ce.CAN_ERR_CRTL_RX_OVERFLOW, 12, 34, 7)
    assert f.describe() == "lost_arbitration,controller,rx_overflow (tec=12, rec=34)"


def test_class_bits_are_kept_without_the_flag_bits() -> None:
    # bits above the 29-bit identifier (CAN_ERR_FLAG and friends) are dropped, unknown class bits kept
    f = decode_error_frame(0xE000_0000 | 0x400 | ce.CAN_ERR_ACK, b"")
    assert f.class_bits == 0x400 | ce.CAN_ERR_ACK
    assert f.conditions == BusCondition.NO_ACK
    assert (f.controller_status, f.tx_error_count, f.rx_error_count, f.lost_arbitration_bit) == (0, None, None, None)


def test_describe_joins_the_names_with_commas() -> None:
    assert decode_error_frame(ce.CAN_ERR_ACK | ce.CAN_ERR_BUSOFF, bytes(8)).describe() == "no_ack,bus_off"
    assert decode_error_frame(0, bytes(8)).describe() == "unspecified"


def test_controller_byte_needs_its_class_bit_and_two_bytes() -> None:
    passive = bytes([0, ce.CAN_ERR_CRTL_TX_PASSIVE])
    f = decode_error_frame(ce.CAN_ERR_CRTL, passive)  # exactly 2 bytes: data[1] is there
    assert f.controller_status == ce.CAN_ERR_CRTL_TX_PASSIVE
    assert f.conditions == BusCondition.CONTROLLER | BusCondition.ERROR_PASSIVE
    f = decode_error_frame(ce.CAN_ERR_CRTL, passive[:1])
    assert (f.controller_status, f.conditions) == (0, BusCondition.CONTROLLER)
    f = decode_error_frame(ce.CAN_ERR_PROT, passive + bytes(6))  # data[1] without CAN_ERR_CRTL: not read
    assert (f.controller_status, f.conditions) == (0, BusCondition.PROTOCOL_VIOLATION)
    active = decode_error_frame(ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_ACTIVE]))
    assert active.conditions == BusCondition.CONTROLLER | BusCondition.ERROR_ACTIVE


def test_counters_need_their_class_bit_and_eight_bytes() -> None:
    data = bytes([0, 0, 0, 0, 0, 0, 200, 0])
    f = decode_error_frame(ce.CAN_ERR_PROT, data)
    assert (f.tx_error_count, f.rx_error_count, f.conditions) == (None, None, BusCondition.PROTOCOL_VIOLATION)
    f = decode_error_frame(ce.CAN_ERR_CNT, data[:7])
    assert (f.tx_error_count, f.conditions) == (None, BusCondition.NONE)


@pytest.mark.parametrize(
    ("tec", "rec", "cond"),
    [
        (95, 0, BusCondition.NONE),
        (96, 0, BusCondition.ERROR_WARNING),  # ERROR_WARNING_LIMIT reached
        (0, 96, BusCondition.ERROR_WARNING),
        (127, 3, BusCondition.ERROR_WARNING),
        (128, 0, BusCondition.ERROR_PASSIVE),  # ERROR_PASSIVE_LIMIT reached
        (5, 128, BusCondition.ERROR_PASSIVE),
        (255, 255, BusCondition.ERROR_PASSIVE),
    ],
)
def test_counter_thresholds_are_inclusive(tec: int, rec: int, cond: BusCondition) -> None:
    f = decode_error_frame(ce.CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, tec, rec]))
    assert (f.tx_error_count, f.rx_error_count, f.conditions) == (tec, rec, cond)
    name = {BusCondition.NONE: "unspecified", BusCondition.ERROR_WARNING: "error_warning",
            BusCondition.ERROR_PASSIVE: "error_passive"}[cond]
    assert f.describe() == f"{name} (tec={tec}, rec={rec})"


def test_lost_arbitration_byte_needs_its_class_bit_and_one_byte() -> None:
    assert decode_error_frame(ce.CAN_ERR_LOSTARB, bytes([9])).lost_arbitration_bit == 9
    assert decode_error_frame(ce.CAN_ERR_LOSTARB, b"").lost_arbitration_bit is None
    assert decode_error_frame(ce.CAN_ERR_ACK, bytes([9])).lost_arbitration_bit is None


@pytest.mark.parametrize(
    ("state", "bits", "data", "after"),
    [
        (BusState.ERROR_PASSIVE, ce.CAN_ERR_RESTARTED, bytes(8), BusState.ERROR_ACTIVE),
        (BusState.BUS_OFF, ce.CAN_ERR_RESTARTED | ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_RX_PASSIVE]),
         BusState.ERROR_PASSIVE),
        (BusState.BUS_OFF, ce.CAN_ERR_RESTARTED | ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_RX_WARNING]),
         BusState.ERROR_WARNING),
        (BusState.BUS_OFF, ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_ACTIVE]), BusState.ERROR_ACTIVE),
        (BusState.BUS_OFF, ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_RX_WARNING]), BusState.BUS_OFF),
        (BusState.ERROR_PASSIVE, ce.CAN_ERR_CRTL, bytes([0, ce.CAN_ERR_CRTL_TX_WARNING]), BusState.ERROR_WARNING),
        (BusState.ERROR_WARNING, ce.CAN_ERR_PROT, bytes(8), BusState.ERROR_WARNING),
        (BusState.ERROR_PASSIVE, ce.CAN_ERR_BUSOFF | ce.CAN_ERR_RESTARTED, bytes(8), BusState.BUS_OFF),
    ],
)
def test_next_bus_state(state: BusState, bits: int, data: bytes, after: BusState) -> None:
    assert next_bus_state(state, decode_error_frame(bits, data)) is after

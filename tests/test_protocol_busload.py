"""Bus-load arithmetic (core/protocol/busload.py): frame lengths of ISO 11898-1 classic CAN with the
worst-case stuffing bound of Davis et al. (2007), "Controller Area Network (CAN) schedulability
analysis", eq. (3): 8n + g + 13 + floor((g + 8n - 1) / 4) bits, g = 34 standard, 54 extended; and the
argument checks with their exact messages. The bench figures are in tests/test_drivers_data.py."""

from __future__ import annotations

import math

import pytest

from rmtc_hil.core.protocol import busload as bl
from rmtc_hil.errors import ValueRangeError


@pytest.mark.parametrize(
    ("n", "stuffing", "extended", "bits"),
    [
        (0, bl.Stuffing.NONE, False, 47),
        (8, bl.Stuffing.NONE, False, 111),
        (0, bl.Stuffing.NONE, True, 67),
        (8, bl.Stuffing.NONE, True, 131),
        (0, bl.Stuffing.WORST, False, 55),  # 47 + floor(33 / 4)
        (8, bl.Stuffing.WORST, False, 135),  # 111 + floor(97 / 4)
        (0, bl.Stuffing.WORST, True, 80),  # 67 + floor(53 / 4)
        (8, bl.Stuffing.WORST, True, 160),  # 131 + floor(117 / 4): Davis et al.'s 160 bits
    ],
)
def test_frame_bits_table(n: int, stuffing: bl.Stuffing, extended: bool, bits: int) -> None:
    assert bl.frame_bits(n, stuffing, extended) == bits


@pytest.mark.parametrize("n", [-1, 9])
def test_frame_bits_range(n: int) -> None:
    with pytest.raises(ValueRangeError) as e:
        bl.frame_bits(n)
    assert str(e.value) == f"classic CAN carries 0..8 data bytes, got {n}"


def test_bus_load_passes_extended_and_stuffing_on() -> None:
    assert bl.bus_load([8], 1000, 1e6, extended=True) == pytest.approx(0.131)
    assert bl.bus_load([8], 1000, 1e6, bl.Stuffing.WORST, extended=True) == pytest.approx(0.160)
    # rates and bitrates below 1 are legal (the checks are "> 0")
    assert bl.bus_load([0], 0.5, 47.0) == pytest.approx(0.5)
    assert bl.bus_load([0], 47.0, 0.5) == pytest.approx(47.0 * 47.0 / 0.5)


@pytest.mark.parametrize(("rate", "bitrate"), [(0.0, 1e6), (-1.0, 1e6), (1000.0, 0.0), (1000.0, -1.0),
                                               (math.nan, 1e6), (1000.0, math.nan)])
def test_bus_load_rejects_each_bad_argument(rate: float, bitrate: float) -> None:
    with pytest.raises(ValueRangeError) as e:
        bl.bus_load([8], rate, bitrate)
    assert str(e.value) == f"rate {rate!r} Hz and bitrate {bitrate!r} bit/s must be > 0"


def test_cycle_frames() -> None:
    assert bl.cia402_cycle_frames(0) == (0,)
    assert bl.cia402_cycle_frames(1) == (0, 4, 6)
    assert bl.odrive_cycle_frames(1) == (4, 8)
    assert bl.odrive_cycle_frames(3) == (4, 4, 4, 8, 8, 8)


def test_periodic_load() -> None:
    assert bl.periodic_load([(8, 10.0)], 1e6) == pytest.approx(1110 / 1e6)
    assert bl.periodic_load([(8, 10.0)], 1e6, bl.Stuffing.WORST) == pytest.approx(1350 / 1e6)
    assert bl.periodic_load([(8, 0.0), (0, 0.5)], 1e6) == pytest.approx(23.5 / 1e6)  # 0 Hz is allowed
    assert bl.periodic_load([(0, 1.0)], 0.5) == pytest.approx(94.0)
    assert bl.periodic_load([], 1e6) == 0.0


@pytest.mark.parametrize("bitrate", [0.0, -5.0, math.nan])
def test_periodic_load_rejects_bitrate(bitrate: float) -> None:
    with pytest.raises(ValueRangeError) as e:
        bl.periodic_load([(8, 10.0)], bitrate)
    assert str(e.value) == f"bitrate {bitrate!r} bit/s must be > 0"


@pytest.mark.parametrize("hz", [-0.5, math.nan])
def test_periodic_load_rejects_a_negative_rate(hz: float) -> None:
    with pytest.raises(ValueRangeError) as e:
        bl.periodic_load([(8, 10.0), (4, hz)], 1e6)
    assert str(e.value) == f"frame rate {hz!r} Hz must be >= 0"

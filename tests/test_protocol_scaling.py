"""AxisScaling / ScalingTable arithmetic and range checks, on hand-made axes whose numbers are exact
in binary floating point, so that each bound is tested at its value and one step past it (the
mutation run of core/protocol/scaling.py asks for exactly that; docs/testing.md)."""

from __future__ import annotations

import math

import pytest

from rmtc_hil.core.protocol.scaling import I16_MAX, I32_MAX, I32_MIN, AxisScaling, DriveFamily, ScalingTable
from rmtc_hil.errors import ValueRangeError


def _axis(**kw: float) -> AxisScaling:
    base: dict[str, float] = {
        "encoder_counts_per_rev": 1024,
        "lead_m_per_rev": 0.5,
        "torque_nm_per_v": 0.25,
        "rated_torque_nm": 0.5,
        "max_torque_nm": 1.0,
        "gear_ratio": 2.0,
    }
    base.update(kw)
    return AxisScaling(**base)  # type: ignore[arg-type]


def test_derived_constants() -> None:
    a = _axis()
    assert a.counts_per_m == 4096.0  # 1024 counts/rev · 2 motor revs per screw rev / 0.5 m per screw rev
    assert a.turns_per_m == 4.0
    assert a.resolution_m == 1.0 / 4096.0
    assert a.max_torque_permille == 2000  # 1.0 N·m of 0.5 N·m rated
    assert a.rated_torque_mnm == 500
    assert a.u_max_v == 4.0  # 1.0 N·m / 0.25 N·m/V
    assert a.v_per_permille == 0.002  # 0.5 mN·m per ‰ / 0.25 N·m/V


def test_position_and_velocity_in_counts() -> None:
    a = _axis()
    assert a.counts_from_position_m(0.25) == 1024
    assert a.position_m_from_counts(1024) == 0.25
    assert a.counts_s_from_velocity_m_s(-0.5) == -2048
    assert a.velocity_m_s_from_counts_s(-2048) == -0.5
    assert a.counts_s_from_velocity_m_s(1.0 / 4096 * 2.6) == 3  # rounded to the nearest count


@pytest.mark.parametrize("method", ["counts_from_position_m", "counts_s_from_velocity_m_s"])
def test_i32_bounds_are_inclusive(method: str) -> None:
    a = _axis(gear_ratio=1.0, encoder_counts_per_rev=1024)  # 2048 counts/m: I32 bounds / 2048 are exact
    f = getattr(a, method)
    assert f(I32_MAX / 2048) == I32_MAX
    assert f(I32_MIN / 2048) == I32_MIN
    what, unit = ("position m", "counts") if method == "counts_from_position_m" else ("velocity m/s", "counts/s")
    for counts in (I32_MAX + 1, I32_MIN - 1):
        x = counts / 2048
        with pytest.raises(ValueRangeError) as e:
            f(x)
        quantity, si = what.split()
        assert str(e.value) == f"{quantity} {x!r} {si} is {float(counts)!r} {unit}, not an i32"
    with pytest.raises(ValueRangeError, match=r"^velocity nan m/s is nan counts/s, not an i32$"):
        a.counts_s_from_velocity_m_s(math.nan)


def test_turns() -> None:
    a = _axis()
    assert a.turns_from_position_m(0.25) == 1.0
    assert a.position_m_from_turns(1.0) == 0.25
    assert a.turns_s_from_velocity_m_s(-0.5) == -2.0
    assert a.velocity_m_s_from_turns_s(-2.0) == -0.5
    with pytest.raises(ValueRangeError) as e:
        a.turns_from_position_m(math.inf)
    assert str(e.value) == "position inf m is not finite"
    with pytest.raises(ValueRangeError) as e:
        a.turns_s_from_velocity_m_s(math.nan)
    assert str(e.value) == "velocity nan m/s is not finite"


def test_torque_nm_bounds_are_inclusive() -> None:
    a = _axis()
    assert a.torque_nm_from_u_v(4.0) == 1.0  # exactly max_torque_nm
    assert a.torque_nm_from_u_v(-4.0) == -1.0
    assert a.u_v_from_torque_nm(-1.0) == -4.0
    with pytest.raises(ValueRangeError) as e:
        a.torque_nm_from_u_v(4.5)
    assert str(e.value) == "u = 4.5 V is 1.125 N·m, beyond ±1.0 N·m"
    with pytest.raises(ValueRangeError):
        a.torque_nm_from_u_v(-4.5)
    with pytest.raises(ValueRangeError):
        a.torque_nm_from_u_v(math.nan)


def test_torque_permille_rounds_within_half_a_step_of_the_limit() -> None:
    # 1 N·m/V and 1000 N·m rated: p = u exactly, so the ±(m + 0.5) bounds are hit on the dot
    a = _axis(torque_nm_per_v=1.0, rated_torque_nm=1000.0, max_torque_nm=2000.0)
    assert a.max_torque_permille == 2000
    assert a.torque_permille_from_u_v(2000.25) == 2000
    assert a.torque_permille_from_u_v(-2000.25) == -2000
    assert a.torque_permille_from_u_v(1.75) == 2
    for u in (2000.5, -2000.5, math.nan):
        with pytest.raises(ValueRangeError):
            a.torque_permille_from_u_v(u)
    with pytest.raises(ValueRangeError) as e:
        a.torque_permille_from_u_v(2000.5)
    assert str(e.value) == "u = 2000.5 V is 2000.5 ‰ of rated torque, beyond ±2000 ‰"


def test_permille_conversions() -> None:
    a = _axis()
    assert a.u_v_from_torque_permille(1000) == 2.0  # 1000 ‰ of 0.5 N·m = 0.5 N·m = 2 V
    assert a.torque_nm_from_permille(1000) == 0.5
    assert a.torque_nm_from_permille(-250) == -0.125


def test_max_torque_at_most_i16_per_mille() -> None:
    _axis(rated_torque_nm=1000.0, max_torque_nm=float(I16_MAX))._validate()  # 32 767 ‰ exactly: allowed
    _axis(rated_torque_nm=2.0, max_torque_nm=60.0)._validate()  # 30 000 ‰
    with pytest.raises(ValueError) as e:
        _axis(rated_torque_nm=1000.0, max_torque_nm=float(I16_MAX + 1))._validate()
    assert str(e.value) == "max_torque_nm: exceeds 32.767 × rated_torque_nm (i16 per mille)"


def test_scaling_table() -> None:
    a = _axis()
    t = ScalingTable(DriveFamily.CIA402, {"fine": a, "coarse": _axis(gear_ratio=1.0)})
    t._validate()
    assert t.axis("fine") is a
    with pytest.raises(ValueRangeError) as e:
        t.axis("middle")
    assert str(e.value) == "no scaling for axis 'middle'; have coarse, fine"
    with pytest.raises(ValueError) as v:
        ScalingTable(DriveFamily.ODRIVE, {})._validate()
    assert str(v.value) == "axes: at least one axis is required"

"""Per-axis scaling between SI (metres, volts of the control law's u) and drive units.

CiA 402: position in encoder counts (0x6064, i32), velocity in counts/s (0x606C), torque in per mille
of the motor rated torque (0x6071 / 0x6076). ODrive: position in motor turns, velocity in turns/s,
torque in N·m (float32).

Chain: counts_per_m = encoder_counts_per_rev · gear_ratio / lead_m_per_rev, where gear_ratio is
motor revolutions per lead-screw revolution and lead_m_per_rev the travel per screw revolution;
turns_per_m = gear_ratio / lead_m_per_rev (motor turns). torque_nm = torque_nm_per_v · u_v.

The tables live in drivers/<family>/scaling.yaml; :func:`rmtc_hil.config.scaling.load_scaling` reads
one (this module is pure: no file I/O).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from rmtc_hil.core.params import field_
from rmtc_hil.errors import ValueRangeError

I32_MIN, I32_MAX = -0x80000000, 0x7FFFFFFF
I16_MAX = 0x7FFF



def _i32(c: float, what: str, x: float, unit: str, drive_unit: str) -> int:
    """``c`` (``x`` in ``unit`` converted to ``drive_unit``) rounded; ValueRangeError unless it fits an i32."""
    if not I32_MIN <= c <= I32_MAX:  # false for NaN
        raise ValueRangeError(f"{what} {x!r} {unit} is {c!r} {drive_unit}, not an i32")
    return round(c)


def _finite(x: float, what: str, unit: str) -> float:
    """``x``; ValueRangeError '<what> <x> <unit> is not finite' for a NaN or an infinity."""
    if not math.isfinite(x):
        raise ValueRangeError(f"{what} {x!r} {unit} is not finite")
    return x


class DriveFamily(Enum):
    CIA402 = "cia402"
    ODRIVE = "odrive"


@dataclass(frozen=True)
class AxisScaling:
    """Scaling of one axis. All methods are pure; out-of-range or non-finite input raises ValueRangeError."""

    encoder_counts_per_rev: int = field_(ge=1, doc="encoder increments per motor revolution")
    lead_m_per_rev: float = field_(gt=0, doc="travel per lead-screw revolution, m")
    torque_nm_per_v: float = field_(gt=0, doc="motor torque per volt of the control law's u, N·m/V")
    rated_torque_nm: float = field_(gt=0, doc="motor rated torque (CiA 402 0x6076), N·m")
    max_torque_nm: float = field_(gt=0, doc="torque limit the codec enforces (CiA 402 0x6072), N·m")
    gear_ratio: float = field_(1.0, gt=0, doc="motor revolutions per lead-screw revolution")

    def _validate(self) -> None:
        if self.max_torque_nm * 1000.0 / self.rated_torque_nm > I16_MAX:
            raise ValueError("max_torque_nm: exceeds 32.767 × rated_torque_nm (i16 per mille)")

    # --- derived constants -------------------------------------------------------------------
    @property
    def counts_per_m(self) -> float:
        return self.encoder_counts_per_rev * self.gear_ratio / self.lead_m_per_rev

    @property
    def turns_per_m(self) -> float:
        return self.gear_ratio / self.lead_m_per_rev

    @property
    def resolution_m(self) -> float:
        """One encoder count in metres."""
        return 1.0 / self.counts_per_m

    @property
    def max_torque_permille(self) -> int:
        """0x6072 value: max torque in per mille of rated torque (rounded down)."""
        return math.floor(self.max_torque_nm * 1000.0 / self.rated_torque_nm + 1e-9)

    @property
    def rated_torque_mnm(self) -> int:
        """0x6076 value: rated torque in mN·m."""
        return round(self.rated_torque_nm * 1000.0)

    @property
    def u_max_v(self) -> float:
        """The largest |u| (V) the torque limit allows."""
        return self.max_torque_nm / self.torque_nm_per_v

    @property
    def v_per_permille(self) -> float:
        """Volts of u per per-mille step of CiA 402 target torque (the command quantum)."""
        return self.rated_torque_nm / 1000.0 / self.torque_nm_per_v

    # --- position ------------------------------------------------------------------------------
    def position_m_from_counts(self, counts: int) -> float:
        return counts / self.counts_per_m

    def counts_from_position_m(self, position_m: float) -> int:
        return _i32(position_m * self.counts_per_m, "position", position_m, "m", "counts")

    def velocity_m_s_from_counts_s(self, counts_s: int) -> float:
        return counts_s / self.counts_per_m

    def counts_s_from_velocity_m_s(self, velocity_m_s: float) -> int:
        return _i32(velocity_m_s * self.counts_per_m, "velocity", velocity_m_s, "m/s", "counts/s")

    def position_m_from_turns(self, turns: float) -> float:
        return turns / self.turns_per_m

    def turns_from_position_m(self, position_m: float) -> float:
        return _finite(position_m, "position", "m") * self.turns_per_m

    def velocity_m_s_from_turns_s(self, turns_s: float) -> float:
        return turns_s / self.turns_per_m

    def turns_s_from_velocity_m_s(self, velocity_m_s: float) -> float:
        return _finite(velocity_m_s, "velocity", "m/s") * self.turns_per_m

    # --- torque --------------------------------------------------------------------------------
    def torque_nm_from_u_v(self, u_v: float) -> float:
        """N·m for the control law's u (V); ValueRangeError if non-finite or beyond max_torque_nm."""
        t = u_v * self.torque_nm_per_v
        if not -self.max_torque_nm <= t <= self.max_torque_nm:
            raise ValueRangeError(f"u = {u_v!r} V is {t!r} N·m, beyond ±{self.max_torque_nm} N·m")
        return t

    def u_v_from_torque_nm(self, torque_nm: float) -> float:
        return torque_nm / self.torque_nm_per_v

    def torque_permille_from_u_v(self, u_v: float) -> int:
        """CiA 402 target torque (‰ of rated, rounded) for u (V); ValueRangeError beyond 0x6072."""
        p = u_v * self.torque_nm_per_v * 1000.0 / self.rated_torque_nm
        m = self.max_torque_permille
        if not -m - 0.5 < p < m + 0.5:  # false for NaN
            raise ValueRangeError(f"u = {u_v!r} V is {p!r} ‰ of rated torque, beyond ±{m} ‰")
        return round(p)

    def u_v_from_torque_permille(self, permille: int) -> float:
        return permille * self.rated_torque_nm / 1000.0 / self.torque_nm_per_v

    def torque_nm_from_permille(self, permille: int) -> float:
        return permille * self.rated_torque_nm / 1000.0


@dataclass(frozen=True)
class ScalingTable:
    """drivers/<family>/scaling.yaml: the family and one AxisScaling per named axis."""

    family: DriveFamily
    axes: dict[str, AxisScaling]

    def _validate(self) -> None:
        if not self.axes:
            raise ValueError("axes: at least one axis is required")

    def axis(self, name: str) -> AxisScaling:
        try:
            return self.axes[name]
        except KeyError:
            raise ValueRangeError(f"no scaling for axis {name!r}; have {', '.join(sorted(self.axes))}") from None

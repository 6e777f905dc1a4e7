"""The safety supervisor's limits (:class:`SafetyConfig` and its parts): pure parameter types.

They live in the core because :class:`rmtc_hil.core.safety.Supervisor` is built on them; the
daemon's configuration (:mod:`rmtc_hil.config.daemon`) re-exports them and nests
:class:`SafetyConfig` as its ``safety`` section. Bounds are declared with
:func:`~rmtc_hil.core.params.field_` and enforced where a config is loaded.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from rmtc_hil.core.params import field_


class RangeAction(enum.Enum):
    """What the supervisor does when an axis reaches its position range."""

    CLAMP = "clamp"  #: at or beyond the range, a command pushing further out is zeroed (no trip)
    TRIP = "trip"  #: beyond the range, trip (latched fault)


@dataclass(frozen=True)
class CoarseLimits:
    """Software limits of the coarse stage (absolute position)."""

    min_position_m: float = -1.0
    max_position_m: float = 1.0
    u_max_v: float = field_(10.0, gt=0.0, doc="|u| clamp [V]")
    du_max_v_per_s: float | None = field_(None, gt=0.0, doc="|du/dt| clamp [V/s] (null = none)")
    max_velocity_mps: float | None = field_(
        None, gt=0.0, doc="|velocity| trip level [m/s] from successive encoder samples (null = none); set it well "
                          "above the noise, about 1.4·σ/period")
    trip_on_u_limit: bool = False  #: a request beyond u_max trips instead of clamping
    trip_on_rate_limit: bool = False  #: a request beyond the rate limit trips instead of clamping

    def __post_init__(self) -> None:
        if not self.min_position_m < self.max_position_m:
            raise ValueError(
                f"max_position_m: got {self.max_position_m}, expected a value > min_position_m ({self.min_position_m})"
            )


@dataclass(frozen=True)
class FineLimits:
    """Limits of the fine stage (its stroke relative to the coarse stage, ±R)."""

    range_m: float = field_(1e-4, gt=0.0, doc="R: the fine stroke is kept within ±R")
    range_action: RangeAction = RangeAction.CLAMP
    u_max_v: float = field_(10.0, gt=0.0)
    du_max_v_per_s: float | None = field_(None, gt=0.0)
    trip_on_u_limit: bool = False
    trip_on_rate_limit: bool = False


@dataclass(frozen=True)
class SafetyConfig:
    coarse: CoarseLimits = field(default_factory=CoarseLimits)
    fine: FineLimits | None = None  #: null = single stage
    following_error_m: float = field_(1e-3, gt=0.0, doc="|reference − end-point position| trip level")
    missing_frames_hold: int = field_(
        10, ge=0, doc="consecutive cycles without a fresh encoder frame that are held; one more trips"
    )
    frame_max_age_s: float = field_(
        2e-3, gt=0.0, doc="a frame received longer ago than this at the cycle counts as missing"
    )
    trip_on_error_passive: bool = False  #: error passive: trip (true) or only count + event (false)

"""Plant models of one stage and of the coarse/fine dual stage.

The stage is the paper's mass-damper with Coulomb friction and stiction, in volts of the control law:

    H·ÿ + c·ẏ = u − F(ẏ) + d      ⇔      ÿ + a·ẏ = b·(u − F(ẏ) + d),   a = c/H, b = 1/H

with F = +C⁺ while moving in +, −C⁻ while moving in −, and at rest the plant stays at rest while
|u + d| does not exceed the breakaway (stiction) level of the direction it would move in.

:class:`MassDamperPlant` integrates this **exactly** over a step with the input held (ZOH): between
velocity zero-crossings the equation is linear with a constant input and has the closed-form
solution used below; the zero-crossing time is solved in closed form, the friction regime switched
there, and the rest of the step continues from rest. Hard stops (the fine stage's ±R) are inelastic:
the position is clamped and the velocity zeroed. All formulas stay accurate down to a = 0.

:func:`zoh_model` is the discrete model (37) the controllers are designed on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rmtc_hil.core.params import check, finite

FloatArray = NDArray[np.float64]

_SERIES_X = 1e-4


def _g(x: float) -> float:
    """(1 − e^(−x))/x, → 1 at x = 0."""
    if abs(x) < _SERIES_X:
        return 1.0 - x / 2.0 + x * x / 6.0
    return -math.expm1(-x) / x


def _psi(x: float) -> float:
    """(x − 1 + e^(−x))/x², → 1/2 at x = 0."""
    if abs(x) < _SERIES_X:
        return 0.5 - x / 6.0 + x * x / 24.0
    return (x + math.expm1(-x)) / (x * x)


def _log1p_over_x(x: float) -> float:
    if abs(x) < _SERIES_X:
        return 1.0 - x / 2.0 + x * x / 3.0
    return math.log1p(x) / x


#: the stages this product is for, in the mass-damper form ÿ + aẏ = b·u: a = c/H in [0, A_MAX] 1/s and
#: b = 1/H in [B_MIN, B_MAX] m/s²/V. Outside them the arithmetic breaks down (1/b, exp(−a·T)) long
#: before a plant is physical: a b of 1e−300 divided by zero, one of 1e300 gave an absurd result.
A_MAX = 1e5
B_MIN = 1e-6
B_MAX = 1e6


def check_plant_ab(a: float, b: float) -> None:
    """The one validation of a plant's (a, b): ValueError ``"a: …"`` / ``"b: …"`` unless both are finite
    numbers (not bools) with 0 <= a <= A_MAX and B_MIN <= b <= B_MAX. Every (a, b) type calls it."""
    if not finite(a):
        raise ValueError(f"a: expected a finite number, got {a!r}")
    if a < 0:
        raise ValueError(f"a: expected a >= 0 (a = c/H), got {a!r}")
    if a > A_MAX:
        raise ValueError(f"a: expected a = c/H in [0, {A_MAX:g}] 1/s, got {a!r}")
    if not finite(b):
        raise ValueError(f"b: expected a finite number, got {b!r}")
    if b <= 0:
        raise ValueError(f"b: expected b > 0 (b = 1/H), got {b!r}")
    if not B_MIN <= b <= B_MAX:
        raise ValueError(f"b: expected b = 1/H in [{B_MIN:g}, {B_MAX:g}] m/s²/V, got {b!r}")


@dataclass(frozen=True)
class Nominal:
    """The (a, b) model of a stage, ÿ + aẏ = b·u: what a control law is designed on and a move is
    planned on (the configs' ``nominal``). The real plant, with friction, is :class:`StageParams`."""

    a: float = 10.0
    b: float = 5.0

    def __post_init__(self) -> None:
        check_plant_ab(self.a, self.b)


@dataclass(frozen=True)
class StageParams:
    """One stage: ÿ + a·ẏ = b·(u − F(ẏ) + d). Friction levels in volts of u (both ≥ 0).

    ``stiction_pos_v``/``stiction_neg_v`` are the breakaway levels at rest; ``None`` means equal to
    the Coulomb level of that direction (no separate stiction).
    """

    a: float
    b: float
    coulomb_pos_v: float = 0.0
    coulomb_neg_v: float = 0.0
    stiction_pos_v: float | None = None
    stiction_neg_v: float | None = None

    def __post_init__(self) -> None:
        check_plant_ab(self.a, self.b)
        for name in ("coulomb_pos_v", "coulomb_neg_v", "stiction_pos_v", "stiction_neg_v"):
            v = getattr(self, name)
            if v is None:
                continue
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        for name in ("coulomb_pos_v", "coulomb_neg_v"):
            level = getattr(self, name)
            if level < 0:
                raise ValueError(f"{name}: Coulomb friction levels are magnitudes, expected >= 0, got {level}")
        for d in ("pos", "neg"):
            stiction, coulomb = getattr(self, f"stiction_{d}_v"), getattr(self, f"coulomb_{d}_v")
            if stiction is not None and stiction < coulomb:
                raise ValueError(f"stiction_{d}_v: expected >= coulomb_{d}_v ({coulomb}), got {stiction}")

    @classmethod
    def from_h_c(
        cls,
        h: float,
        c: float,
        coulomb_pos_v: float = 0.0,
        coulomb_neg_v: float = 0.0,
        stiction_pos_v: float | None = None,
        stiction_neg_v: float | None = None,
    ) -> StageParams:
        """From the paper's Section 5 form H·ÿ + c·ẏ = u − C_f (H in V/(m/s²), c in V/(m/s))."""
        if h <= 0:
            raise ValueError(f"h: expected H > 0, got {h}")
        return cls(c / h, 1.0 / h, coulomb_pos_v, coulomb_neg_v, stiction_pos_v, stiction_neg_v)

    @property
    def h(self) -> float:
        """Effective inertia H = 1/b [V/(m/s²)]."""
        return 1.0 / self.b

    @property
    def c(self) -> float:
        """Viscous damping c = a/b [V/(m/s)]."""
        return self.a / self.b

    @property
    def breakaway_pos_v(self) -> float:
        return self.coulomb_pos_v if self.stiction_pos_v is None else self.stiction_pos_v

    @property
    def breakaway_neg_v(self) -> float:
        return self.coulomb_neg_v if self.stiction_neg_v is None else self.stiction_neg_v

    def scaled(self, a_factor: float = 1.0, b_factor: float = 1.0) -> StageParams:
        """The same stage with a and b scaled (the paper's case 2: a_r = 1.1a, b_r = 1.1b)."""
        return StageParams(
            self.a * a_factor,
            self.b * b_factor,
            self.coulomb_pos_v,
            self.coulomb_neg_v,
            self.stiction_pos_v,
            self.stiction_neg_v,
        )


def zoh_model(a: float, b: float, period_s: float) -> tuple[FloatArray, FloatArray]:
    """Eq. (37): the ZOH discretisation x(k+1) = A·x(k) + B·u(k) of ÿ + aẏ = b·u, x = [y, ẏ]."""
    if period_s <= 0:
        raise ValueError(f"period_s: expected > 0, got {period_s}")
    x = a * period_s
    e = math.exp(-x)
    g = _g(x)  # (1 − e^{−aT})/(aT)
    A = np.array([[1.0, period_s * g], [0.0, e]])
    B = np.array([b * period_s * period_s * _psi(x), b * period_s * g])
    return A, B


def _advance(a: float, b: float, v0: float, w: float, t: float) -> tuple[float, float]:
    """Displacement and final velocity after ``t`` of ÿ + aẏ = b·w (w constant), from velocity v0."""
    x = a * t
    gx = _g(x)
    dx = v0 * t * gx + b * w * t * t * _psi(x)
    v = v0 * math.exp(-x) + b * w * t * gx
    return dx, v


@dataclass
class MassDamperPlant:
    """One stage, integrated exactly under a held input. State is explicit and public."""

    params: StageParams
    position_m: float = 0.0
    velocity_mps: float = 0.0
    limits_m: tuple[float, float] | None = None
    at_limit: bool = field(default=False, init=False)
    friction_v: float = field(default=0.0, init=False)  #: friction acting at the end of the last step

    def __post_init__(self) -> None:
        if self.limits_m is not None:
            lo, hi = self.limits_m
            check(lo < hi, "limits_m", f"expected (low, high) with low < high, got {self.limits_m}")
            check(lo <= self.position_m <= hi, "position_m", f"{self.position_m} outside limits {self.limits_m}")

    def step(self, u_v: float, dt_s: float, disturbance_v: float = 0.0) -> None:
        """Advance by ``dt_s`` with ``u_v`` and ``disturbance_v`` held constant."""
        p = self.params
        a, b = p.a, p.b
        y, v = self.position_m, self.velocity_mps
        remaining = dt_s
        drive = u_v + disturbance_v
        friction = 0.0
        # At most three regimes in one step: moving -> stop -> breakaway the other way.
        for _ in range(4):
            if remaining <= 0.0:
                break
            if v == 0.0:
                if drive > p.breakaway_pos_v:
                    direction = 1.0
                elif drive < -p.breakaway_neg_v:
                    direction = -1.0
                else:
                    friction = drive  # static friction balances the drive: stays at rest
                    break
            else:
                direction = 1.0 if v > 0.0 else -1.0
            friction = p.coulomb_pos_v if direction > 0 else -p.coulomb_neg_v
            w = drive - friction
            # Decelerating towards zero velocity? Then find when it gets there.
            t_zero = math.inf
            bw = b * abs(w)  # 0 when w is so small that the product underflows: no deceleration at all
            if v != 0.0 and w * direction < 0.0 and bw > 0.0:
                r = a * abs(v) / bw
                t_zero = abs(v) / bw * _log1p_over_x(r)
            if t_zero < remaining:
                dx, _ = _advance(a, b, v, w, t_zero)
                y += dx
                v = 0.0
                remaining -= t_zero
                continue
            dx, v = _advance(a, b, v, w, remaining)
            y += dx
            remaining = 0.0
        self.at_limit = False
        if self.limits_m is not None:
            lo, hi = self.limits_m
            if y >= hi:
                y, self.at_limit = hi, True
                v = min(v, 0.0)
            elif y <= lo:
                y, self.at_limit = lo, True
                v = max(v, 0.0)
        self.position_m, self.velocity_mps, self.friction_v = y, v, friction

    def reset(self, position_m: float = 0.0, velocity_mps: float = 0.0) -> None:
        self.position_m, self.velocity_mps, self.at_limit, self.friction_v = position_m, velocity_mps, False, 0.0


@dataclass
class Encoder:
    """Position sensor: additive Gaussian noise (σ) then quantisation to ``resolution_m`` (0 = none)."""

    noise_std_m: float = 0.0
    resolution_m: float = 0.0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def __post_init__(self) -> None:
        if self.noise_std_m < 0 or not math.isfinite(self.noise_std_m):
            raise ValueError(f"noise_std_m: expected >= 0, got {self.noise_std_m}")
        if self.resolution_m < 0 or not math.isfinite(self.resolution_m):
            raise ValueError(f"resolution_m: expected >= 0, got {self.resolution_m}")

    def measure(self, position_m: float) -> float:
        y = position_m
        if self.noise_std_m > 0.0:
            y += self.noise_std_m * float(self.rng.standard_normal())
        if self.resolution_m > 0.0:
            y = round(y / self.resolution_m) * self.resolution_m
        return y


@dataclass
class DualStagePlant:
    """Coarse stage (absolute y₁) carrying a fine stage (y₂ relative to it, hard stops at ±R).

    The end point is y = y₁ + y₂. Decoupled (26)–(27) by default; with ``coupled`` the coarse stage
    feels the fine actuator's reaction of eq. (24): H₁ÿ₁ + c₁ẏ₁ = u₁ + c₂ẏ₂ − u₂ (held over the step).
    """

    coarse: MassDamperPlant
    fine: MassDamperPlant
    coupled: bool = False

    @classmethod
    def build(
        cls,
        coarse: StageParams,
        fine: StageParams,
        fine_range_m: float,
        *,
        coupled: bool = False,
        coarse_limits_m: tuple[float, float] | None = None,
    ) -> DualStagePlant:
        if fine_range_m <= 0:
            raise ValueError(f"fine_range_m: expected R > 0, got {fine_range_m}")
        return cls(
            MassDamperPlant(coarse, limits_m=coarse_limits_m),
            MassDamperPlant(fine, limits_m=(-fine_range_m, fine_range_m)),
            coupled,
        )

    @property
    def endpoint_m(self) -> float:
        return self.coarse.position_m + self.fine.position_m

    def step(self, u1_v: float, u2_v: float, dt_s: float, d1_v: float = 0.0, d2_v: float = 0.0) -> None:
        reaction = 0.0
        if self.coupled:
            reaction = self.fine.params.c * self.fine.velocity_mps - u2_v
        self.coarse.step(u1_v, dt_s, d1_v + reaction)
        self.fine.step(u2_v, dt_s, d2_v)

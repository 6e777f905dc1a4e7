"""Small stateful discrete-time filters of the paper, one ``step`` per sample.

Each filter works on plain floats (the daemon's 1 kHz path: no allocation) and, unchanged, on
numpy arrays of shape ``(n,)`` (the simulator steps ``n`` noise seeds together). ``reset`` sets
the state; its argument's type (float or array) decides which.

- :class:`VelocityFilter`: the filtered derivative of eq. (39),
  ``x2(k) = w·x2(k−1) + (1−w)·(x1(k) − x1(k−1))/T`` (paper: w = 0.3, T = 1 ms).
- :class:`FirstOrderFilter`: the Q filter of the perturbation compensators,
  ``q(k) = p·q(k−1) + g·in(k)``, i.e. ``Q(z) = g/(1 − p·z⁻¹)`` (paper: g = 0.15, p = 0.85 in the
  simulation, 0.1/0.9 in the experiment). Unity DC gain when ``g = 1 − p``.
- :class:`SecondOrderFilter`: ``Q(z) = (n0 + n1·z⁻¹)/(1 − p·z⁻¹)²``, the second-order Q of the
  delay-aware design (:func:`SecondOrderFilter.lead`: 1 − Q vanishes to second order at DC, so a
  ramp of the perturbation is followed without lag; :func:`SecondOrderFilter.plain`: two poles,
  no zero, a steeper roll-off).
"""

from __future__ import annotations

from typing import Any

Signal = Any  #: a float, or a numpy array of shape (n,) when n seeds step together


def _positive(name: str, x: float) -> float:
    if not x > 0.0:
        raise ValueError(f"{name}: must be > 0, got {x}")
    return float(x)


def _pole(name: str, x: float) -> float:
    """A pole (or forgetting factor): in [0, 1)."""
    if not 0.0 <= x < 1.0:
        raise ValueError(f"{name}: must be in [0, 1), got {x}")
    return float(x)


class VelocityFilter:
    """Filtered backward difference (39) of a sampled position."""

    __slots__ = ("_prev", "_primed", "period_s", "value", "w")

    def __init__(self, period_s: float, w: float = 0.3) -> None:
        self.period_s = _positive("period_s", period_s)
        self.w = _pole("w", w)
        self.value: Signal = 0.0
        self._prev: Signal = 0.0
        self._primed = False

    def reset(self, position: Signal = 0.0, velocity: Signal = 0.0) -> None:
        """Start from a known position and velocity (the first step then differences against it)."""
        self._prev = position * 1.0
        self.value = velocity * 1.0
        self._primed = True

    def step(self, position: Signal) -> Signal:
        """Feed the sample x1(k); returns the velocity estimate x2(k)."""
        if not self._primed:  # no history: first sample defines the origin, estimate stays put
            self._prev = position
            self._primed = True
            return self.value
        self.value = self.w * self.value + (1.0 - self.w) * (position - self._prev) / self.period_s
        self._prev = position
        return self.value


class FirstOrderFilter:
    """``q(k) = p·q(k−1) + g·in(k)``: the Q filter of (19)–(21)."""

    __slots__ = ("g", "p", "value")

    def __init__(self, g: float, p: float) -> None:
        self.g = _positive("g", g)
        self.p = _pole("p", p)
        self.value: Signal = 0.0

    @property
    def dc_gain(self) -> float:
        return self.g / (1.0 - self.p)

    def reset(self, value: Signal = 0.0) -> None:
        self.value = value * 1.0

    def step(self, x: Signal) -> Signal:
        self.value = self.p * self.value + self.g * x
        return self.value


class SecondOrderFilter:
    """``Q(z) = (n0 + n1·z⁻¹)/(1 − p·z⁻¹)²`` as two cascaded poles s1, s2 and a numerator on s2."""

    __slots__ = ("n0", "n1", "p", "s1", "s2", "value")

    def __init__(self, n0: float, n1: float, p: float) -> None:
        p = _pole("p", p)
        self.n0 = float(n0)
        self.n1 = float(n1)
        self.p = p
        self.reset(0.0)

    @classmethod
    def lead(cls, dc_gain: float, p: float) -> SecondOrderFilter:
        """DC gain ``dc_gain`` and zero DC group delay: n1 = −2p(1−p)·k, n0 = (1−p)(1+p)·k, so
        Q(e^{jωT}) = k·(1 + O(ω²)) in magnitude and phase (the zero cancels the poles' lag)."""
        return cls(dc_gain * (1.0 - p) * (1.0 + p), -dc_gain * 2.0 * p * (1.0 - p), p)

    @classmethod
    def plain(cls, dc_gain: float, p: float) -> SecondOrderFilter:
        """DC gain ``dc_gain``, two poles at p and no zero: (1 − p)²·k/(1 − p·z⁻¹)²."""
        return cls(dc_gain * (1.0 - p) ** 2, 0.0, p)

    @property
    def dc_gain(self) -> float:
        return (self.n0 + self.n1) / (1.0 - self.p) ** 2

    def reset(self, value: Signal = 0.0) -> None:
        """At rest with output ``value`` (a constant input of value/dc_gain)."""
        k = self.dc_gain
        x = value * (1.0 / k) if k != 0.0 else value * 0.0  # the constant input behind ``value``
        self.s1: Signal = x / (1.0 - self.p)
        self.s2: Signal = x / (1.0 - self.p) ** 2
        self.value: Signal = value * 1.0

    def step(self, x: Signal) -> Signal:
        s1 = self.p * self.s1 + x
        s2 = self.p * self.s2 + s1
        self.value = self.n0 * s2 + self.n1 * self.s2
        self.s1, self.s2 = s1, s2
        return self.value

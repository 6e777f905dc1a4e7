"""Drive timing: when a drive applies a torque command and when it samples its encoder.

One model, shared by the offline simulator (:mod:`rmtc_hil.core.sim`), the plant emulator
(:mod:`rmtc_hil.edge.emulator`) and the delay-aware laws (:mod:`rmtc_hil.core.predictor`), so that
all three agree on what a real drive does. Time runs on the master's cycle grid t_k = k·T.

Input path (a command u_k is computed from the sample read at t_k):

- **input delay** ``input_delay_samples`` d (whole periods) + ``input_delay_fraction`` f ∈ [0, 1):
  u_k becomes the drive's set-point at t_k + (d + f)·T. d = 0, f = 0 is the paper's idealisation
  (and the lockstep emulator's old behaviour); a CiA 402 drive applies a synchronous RPDO at the
  next SYNC (CiA 301 §7.2.4.2.4), d = 1; an ODrive applies Set_Input_Torque on reception, f = the
  master's compute + bus latency as a fraction of T.
- **torque lag**: the drive's current loop as a first-order lag, time constant ``torque_lag_s``:
  the torque acting on the stage, z, follows the set-point c as ż = (c − z)/τ.
- **torque quantisation** ``torque_resolution_v`` (0 = none): the set-point is rounded to it (the
  simulator's stand-in for the wire's per-mille torque; the emulator quantises on the wire).

Encoder path:

- ``encoder_clock`` SYNC: the drive latches the position ``encoder_offset_s`` before each cycle
  instant (CiA 402: at the SYNC, offset 0);
- DRIVE: the drive samples on its own clock, every ``encoder_period_s`` (default T) stretched by
  ``encoder_drift_ppm``, starting at ``encoder_phase_s``, each instant jittered by a Gaussian of
  σ = ``encoder_jitter_s``; the master reads the newest sample, 0 to T old, and over a long run the
  drift walks the age through the whole period (ODrive: encoder estimates at its own 1 kHz). A period
  with no new sample leaves the last one standing (a stale frame); one with two keeps the newer.

:class:`DriveTimingModel` is one axis's state (set-point pipeline, lag state, encoder clock) and
:func:`advance_period` integrates one period for a group of axes with every break-point (set-point
change, lag sub-step, encoder instant) honoured, so coupled stages step together. With the
``ideal`` preset one period is one plant step with u_k held, bit for bit the old behaviour.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from rmtc_hil.core.filters import Signal
from rmtc_hil.core.params import finite

#: lag sub-steps: at most this long relative to τ (each holds the exact mean of z over it; sub-steps of τ stay
#: within 8 nm of a 50x finer reference over a 24 mm move, a tenth of an encoder count)
_LAG_SUBSTEP_OF_TAU = 1.0
_MAX_LAG_SUBSTEPS = 16


class EncoderClock(enum.Enum):
    """What paces a drive's encoder samples."""

    SYNC = "sync"  #: latched at the master's cycle instant (minus ``encoder_offset_s``)
    DRIVE = "drive"  #: the drive's own clock (period, drift, phase, jitter)


class TimingPreset(enum.Enum):
    """Named drive timings (see :data:`PRESETS`)."""

    IDEAL = "ideal"  #: the paper's idealisation: u_k acts from t_k, encoder at t_k
    CIA402_SYNC = "cia402-sync"  #: RPDO applied at the next SYNC, encoder latched at SYNC, 0.2 ms lag
    ODRIVE_ASYNC = "odrive-async"  #: torque applied on reception, encoder on the drive's 1 kHz ± 50 ppm


@dataclass(frozen=True)
class DriveTiming:
    """One drive's timing (module docstring). All times in seconds."""

    input_delay_samples: int = 0
    input_delay_fraction: float = 0.0
    torque_lag_s: float = 0.0
    torque_resolution_v: float = 0.0
    encoder_clock: EncoderClock = EncoderClock.SYNC
    encoder_offset_s: float = 0.0  #: SYNC: sampled this long before the cycle instant
    encoder_period_s: float | None = None  #: DRIVE: the drive's sample period (None = the loop period)
    encoder_drift_ppm: float = 0.0  #: DRIVE: its clock runs slow by this much (negative = fast)
    encoder_phase_s: float = 0.0  #: DRIVE: first sample instant after t = 0 (sample age at t_k ≈ T − phase)
    encoder_jitter_s: float = 0.0  #: DRIVE: σ of each sample instant
    preset: TimingPreset | None = None  #: the preset this came from (for reports), None = custom

    def __post_init__(self) -> None:
        d = self.input_delay_samples
        if not (isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 10):
            raise ValueError(f"input_delay_samples: expected an integer in [0, 10], got {d!r}")
        checks = (
            ("input_delay_fraction", 0.0, 1.0, True),
            ("torque_lag_s", 0.0, 0.1, False),
            ("torque_resolution_v", 0.0, 1.0, False),
            ("encoder_offset_s", 0.0, 1.0, True),
            ("encoder_drift_ppm", -1e4, 1e4, False),
            ("encoder_phase_s", 0.0, 1.0, True),
            ("encoder_jitter_s", 0.0, 1e-3, False),
        )
        for name, lo, hi, open_hi in checks:
            v = getattr(self, name)
            ok = finite(v) and lo <= v and (v < hi if open_hi else v <= hi)
            if not ok:
                rng = f"[{lo:g}, {hi:g})" if open_hi else f"[{lo:g}, {hi:g}]"
                raise ValueError(f"{name}: expected a number in {rng}, got {v!r}")
        if self.encoder_period_s is not None and not (finite(self.encoder_period_s)
                                                      and 0.0 < self.encoder_period_s <= 1.0):
            raise ValueError(f"encoder_period_s: expected a number in (0, 1] or null, got {self.encoder_period_s!r}")
        if not isinstance(self.encoder_clock, EncoderClock):
            raise ValueError(f"encoder_clock: expected one of {[c.value for c in EncoderClock]}")

    # ---------------------------------------------------------------- derived

    @property
    def is_ideal(self) -> bool:
        """No delay, no lag, no quantisation, encoder at the cycle instant."""
        return (self.input_delay_samples == 0 and self.input_delay_fraction == 0.0 and self.torque_lag_s == 0.0
                and self.torque_resolution_v == 0.0 and self.encoder_clock is EncoderClock.SYNC
                and self.encoder_offset_s == 0.0)

    def input_delay_s(self, period_s: float) -> float:
        """(d + f)·T: from the cycle instant to the set-point change."""
        return (self.input_delay_samples + self.input_delay_fraction) * period_s

    def nominal_sample_age_s(self, period_s: float) -> float:
        """The sample age the laws design for: the SYNC offset, or half the drive's period (its phase
        against the master's clock is unknown and walks with the drift)."""
        if self.encoder_clock is EncoderClock.SYNC:
            return self.encoder_offset_s
        return 0.5 * (self.encoder_period_s or period_s)

    def effective_delay_s(self, period_s: float) -> float:
        """Sample age + input delay + lag: what the delay-aware laws predict across."""
        return self.nominal_sample_age_s(period_s) + self.input_delay_s(period_s) + self.torque_lag_s

    def with_delay_samples(self, d: int | None) -> DriveTiming:
        """The same timing with a whole-period delay of ``d`` (None: unchanged)."""
        return self if d is None or d == self.input_delay_samples else replace(self, input_delay_samples=d,
                                                                                 preset=None)

    def for_control(self) -> DriveTiming:
        """What a law can know of this drive: the deterministic part (no drift, no jitter; the DRIVE
        clock at its nominal age; no quantisation)."""
        return replace(self, encoder_drift_ppm=0.0, encoder_jitter_s=0.0, torque_resolution_v=0.0)

    def validate_for(self, period_s: float) -> None:
        """Checks that need the loop period (ValueError naming the key)."""
        if self.encoder_offset_s >= period_s:
            raise ValueError(f"encoder_offset_s: expected < the period ({period_s}), got {self.encoder_offset_s}")
        te = self.encoder_period_s or period_s
        if self.encoder_phase_s >= te:
            raise ValueError(f"encoder_phase_s: expected < the encoder period ({te}), got {self.encoder_phase_s}")
        if self.encoder_jitter_s > 0.25 * te:
            raise ValueError(f"encoder_jitter_s: expected <= a quarter of the encoder period, got "
                             f"{self.encoder_jitter_s}")

    def describe(self, period_s: float) -> str:
        """One line for logs and reports."""
        name = self.preset.value if self.preset is not None else "custom"
        enc = (f"encoder at SYNC{f' - {self.encoder_offset_s * 1e3:g} ms' if self.encoder_offset_s else ''}"
               if self.encoder_clock is EncoderClock.SYNC else
               f"encoder on the drive's clock ({(self.encoder_period_s or period_s) * 1e3:g} ms, "
               f"{self.encoder_drift_ppm:g} ppm)")
        return (f"{name}: input delay {self.input_delay_samples} + {self.input_delay_fraction:g} periods, "
                f"torque lag {self.torque_lag_s * 1e3:g} ms, {enc}")


#: The named presets. Values: CiA 402 as CiA 301/402 specify synchronous PDOs (the drive latches its
#: actual position at SYNC and applies the RPDO received in the cycle before at the next SYNC) with a
#: 0.2 ms current loop and per-mille torque (3.33 mV of u with the shipped scaling); ODrive as its
#: firmware works: Set_Input_Torque applied when received (0.2 ms into the master's cycle), encoder
#: estimates sent from the drive's own 1 kHz loop (crystal tolerance 50 ppm), current loop at its
#: default bandwidth of 1000 rad/s (τ = 1 ms), float32 torque (no quantisation worth modelling).
PRESETS: dict[TimingPreset, DriveTiming] = {
    TimingPreset.IDEAL: DriveTiming(preset=TimingPreset.IDEAL),
    TimingPreset.CIA402_SYNC: DriveTiming(input_delay_samples=1, torque_lag_s=0.2e-3,
                                          torque_resolution_v=1.0 / 300.0, preset=TimingPreset.CIA402_SYNC),
    TimingPreset.ODRIVE_ASYNC: DriveTiming(input_delay_fraction=0.2, torque_lag_s=1.0e-3,
                                           encoder_clock=EncoderClock.DRIVE, encoder_drift_ppm=50.0,
                                           encoder_phase_s=0.5e-3, preset=TimingPreset.ODRIVE_ASYNC),
}


def preset(name: TimingPreset | str) -> DriveTiming:
    """The preset of that name (ValueError listing the names)."""
    try:
        return PRESETS[TimingPreset(name)]
    except ValueError:
        raise ValueError(f"unknown drive timing {name!r}; expected one of "
                         f"{[p.value for p in TimingPreset]}") from None


def resolve(custom: DriveTiming | None, name: TimingPreset | None, default: TimingPreset,
            delay_samples: int | None = None) -> DriveTiming:
    """The timing a config means: ``custom`` if given, else the preset ``name`` (None: ``default``),
    with its whole-period delay replaced by ``delay_samples`` when that is given."""
    base = custom if custom is not None else preset(name if name is not None else default)
    return base.with_delay_samples(delay_samples)


# --------------------------------------------------------------------------- the per-axis model


def _quantise(u: Signal, step: float) -> Signal:
    if step <= 0.0:
        return u
    if isinstance(u, np.ndarray):
        return np.round(u / step) * step
    return round(u / step) * step


class DriveTimingModel:
    """One axis: the set-point pipeline, the current-loop lag state and the encoder clock.

    Per period: :meth:`push` the command computed (or received) this cycle, then
    :func:`advance_period` integrates [t_k, t_k+1). Works on floats and, unchanged, on numpy arrays
    of shape (n,) (n seeds stepped together; the timing itself is the same for all)."""

    __slots__ = ("_e_lag", "_lag_grid", "_mean_lag", "_next_sample", "_rng", "_sample_period", "f", "lag_s", "n",
                 "period_s", "pipe", "quantum", "samples", "timing", "z")

    def __init__(self, timing: DriveTiming, period_s: float, *, quantise: bool = True,
                 rng: np.random.Generator | None = None) -> None:
        if not (finite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s: expected > 0, got {period_s!r}")
        timing.validate_for(period_s)
        self.timing = timing
        self.period_s = float(period_s)
        self.n = timing.input_delay_samples
        self.f = timing.input_delay_fraction * self.period_s  #: set-point change, seconds into the period
        self.lag_s = timing.torque_lag_s
        self.quantum = timing.torque_resolution_v if quantise else 0.0
        self._rng = rng if rng is not None else np.random.default_rng(0)
        if timing.encoder_clock is EncoderClock.DRIVE:
            self._sample_period = (timing.encoder_period_s or self.period_s) * (1.0 + timing.encoder_drift_ppm * 1e-6)
        else:
            self._sample_period = self.period_s
        # lag sub-step grid of one period (relative times in (0, T))
        if self.lag_s > 0.0:
            n_sub = min(_MAX_LAG_SUBSTEPS, max(1, math.ceil(self.period_s / (_LAG_SUBSTEP_OF_TAU * self.lag_s))))
            self._lag_grid = [self.period_s * j / n_sub for j in range(1, n_sub)]
        else:
            self._lag_grid = []
        self._e_lag: dict[float, tuple[float, float]] = {}
        self.reset(0.0)

    def reset(self, u: Signal = 0.0) -> None:
        """Every set-point and the lag state at ``u`` (a drive just enabled or disabled: 0)."""
        self.pipe: list[Signal] = [u * 1.0] * (self.n + 2)  # oldest first; [-1] = newest command
        self.z: Signal = u * 1.0
        t = self.timing
        if t.encoder_clock is EncoderClock.DRIVE:
            self._next_sample = t.encoder_phase_s if t.encoder_phase_s > 0.0 else self._sample_period
        else:
            self._next_sample = self.period_s - t.encoder_offset_s
        self.samples = 0

    def push(self, u: Signal) -> Signal:
        """The command of this cycle enters the pipeline; returns it as the drive will apply it."""
        u = _quantise(u, self.quantum)
        pipe = self.pipe
        pipe.append(u)
        del pipe[0]
        return u

    @property
    def applied_setpoint(self) -> Signal:
        """The set-point in force at the end of the coming period (u_{k−d})."""
        return self.pipe[-(self.n + 1)]

    def breakpoints(self) -> list[float]:
        """Relative times in (0, T) where this axis's input changes or it samples, this period."""
        pts = list(self._lag_grid)
        if self.f > 0.0:
            pts.append(self.f)
        s = self._next_sample
        while s < self.period_s:
            pts.append(s)
            s += self._sample_period
        return pts

    def take_input(self, t0: float, t1: float) -> Signal:
        """The mean torque acting over [t0, t1) (relative times within the period); advances the lag."""
        c = self.pipe[-(self.n + 2)] if t0 < self.f else self.pipe[-(self.n + 1)]
        tau = self.lag_s
        if tau <= 0.0:
            self.z = c
            return c
        h = t1 - t0
        e = self._e_lag.get(h)
        if e is None:
            decay = math.exp(-h / tau)
            e = (decay, (1.0 - decay) * tau / h)
            self._e_lag[h] = e
        dz = self.z - c
        mean = c + dz * e[1]
        self.z = c + dz * e[0]
        return mean

    def sample_due(self, t1: float) -> bool:
        """True (once) when an encoder sample falls at t1; the next instant is then scheduled."""
        if self._next_sample > t1 + 1e-12:
            return False
        j = self.timing.encoder_jitter_s
        step = self._sample_period
        if j > 0.0 and self.timing.encoder_clock is EncoderClock.DRIVE:
            step += float(np.clip(self._rng.normal(0.0, j), -0.25 * step, 0.25 * step))
        self._next_sample += step
        self.samples += 1
        return True

    def end_period(self) -> None:
        self._next_sample -= self.period_s

    # realtime emulator: wall time instead of a period grid
    def hold(self, dt_s: float) -> Signal:
        """Realtime: the mean torque over the next ``dt_s``. Set-points are pushed on reception
        (d = 0: the newest is in force) or at each SYNC (d ≥ 1: the one pushed d − 1 SYNCs ago)."""
        c = self.pipe[-max(self.n, 1)]
        tau = self.lag_s
        if tau <= 0.0 or dt_s <= 0.0:
            self.z = c
            return c
        decay = math.exp(-dt_s / tau)
        dz = self.z - c
        mean = c + dz * (1.0 - decay) * tau / dt_s
        self.z = c + dz * decay
        return mean


def advance_period(models: Sequence[DriveTimingModel], step: Callable[[list[Signal], float, float], None],
                   on_sample: Callable[[int], None], period_s: float,
                   extra_breakpoints: Sequence[float] = ()) -> None:
    """Integrate one period [t_k, t_k+1) for axes that step together.

    ``step(inputs, t0, dt)`` advances every stage by dt from relative time t0 with ``inputs[i]`` (the
    mean torque of axis i) held; ``on_sample(i)`` is called when axis i's encoder samples (after the
    stages have reached that instant). ``extra_breakpoints`` are the caller's own (disturbance
    sub-steps). With ideal timing and none extra this is one ``step`` over the whole period."""
    pts: list[float] = list(extra_breakpoints)
    for m in models:
        pts.extend(m.breakpoints())
    if pts:
        grid = sorted({p for p in pts if 1e-12 < p < period_s - 1e-12})
        grid.append(period_s)
    else:
        grid = [period_s]
    t0 = 0.0
    for t1 in grid:
        step([m.take_input(t0, t1) for m in models], t0, t1 - t0)
        for i, m in enumerate(models):
            while m.sample_due(t1):
                on_sample(i)
        t0 = t1
    for m in models:
        m.end_period()

"""The simulated stages behind the emulated drives: plants, encoders, per-stage noise streams, one clock.

All stages advance together (so the coupled dual stage of eq. (24) can be integrated with both
inputs held over the same step) and are sampled in stage order (coarse, then fine). Stage i draws
its encoder noise from its own generator, ``SeedSequence(seed).spawn(n_stages)[i]``, exactly as
the offline simulator (:mod:`rmtc_hil.core.sim`) draws sensor i's; the core
:class:`~rmtc_hil.core.plant.Encoder` draws exactly one standard normal per sample of a stage with
σ > 0. So a run is reproducible sample for sample, and sample j of stage i carries the same noise
as sample j of an offline run seeded alike, counting from construction or from
:meth:`PlantBank.restart_noise` (the drives' start-up SYNCs sample too).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rmtc_hil.config.emulator import EmulatorConfig
from rmtc_hil.core.plant import DualStagePlant, Encoder, MassDamperPlant
from rmtc_hil.core.protocol.scaling import AxisScaling


def noise_generators(seed: int, n_stages: int) -> list[np.random.Generator]:
    """One generator per stage: ``SeedSequence(seed).spawn(n_stages)`` (the simulator's per-sensor streams)."""
    return [np.random.default_rng(ss) for ss in np.random.SeedSequence(seed).spawn(n_stages)]


class PlantBank:
    """Plants + encoders of every stage. ``u_v[i]`` is the input a drive applies to stage i."""

    def __init__(self, config: EmulatorConfig, scaling: Sequence[AxisScaling]) -> None:
        if len(scaling) != len(config.stages):
            raise ValueError("scaling: one AxisScaling per stage expected")
        self.seed = config.seed
        self.rngs: list[np.random.Generator] = noise_generators(config.seed, len(config.stages))
        self.plants: list[MassDamperPlant] = [
            MassDamperPlant(s.plant, position_m=s.initial_position_m, limits_m=s.travel_limits_m)
            for s in config.stages
        ]
        self.dual: DualStagePlant | None = None
        if config.coupled:
            self.dual = DualStagePlant(self.plants[0], self.plants[1], coupled=True)
        self.encoders: list[Encoder] = [
            Encoder(s.noise_std_m, sc.resolution_m if s.quantise else 0.0, rng)
            for s, sc, rng in zip(config.stages, scaling, self.rngs, strict=True)
        ]
        n = len(self.plants)
        self.u_v: list[float] = [0.0] * n
        #: −1 for a stage whose torque and encoder disagree in sign (``polarity_reversed``), else +1
        self.input_sign: list[float] = [-1.0 if s.polarity_reversed else 1.0 for s in config.stages]
        #: last encoder sample of each stage [m] (before any sample: the true position, quantised)
        self.sample_m: list[float] = [
            Encoder(0.0, e.resolution_m).measure(p.position_m) for e, p in zip(self.encoders, self.plants, strict=True)
        ]
        self.glitch_m: list[float] = [0.0] * n  #: offset added to the next sample only
        self.time_s = 0.0  #: plant time
        self.samples = 0

    def restart_noise(self, seed: int | None = None) -> None:
        """Restart every stage's noise stream (as at construction, with ``seed`` or the config's):
        the next sample of stage i uses draw 0 of ``SeedSequence(seed).spawn(n_stages)[i]``."""
        self.rngs = noise_generators(self.seed if seed is None else seed, len(self.plants))
        for enc, rng in zip(self.encoders, self.rngs, strict=True):
            enc.rng = rng

    def step(self, dt_s: float) -> None:
        """Advance every stage by ``dt_s`` with ``u_v`` held."""
        if dt_s <= 0.0:
            return
        u, sign = self.u_v, self.input_sign
        if self.dual is not None:
            self.dual.step(sign[0] * u[0], sign[1] * u[1], dt_s)
        else:
            for i, p in enumerate(self.plants):
                p.step(sign[i] * u[i], dt_s)
        self.time_s += dt_s

    def sample(self, i: int) -> float:
        """Measure stage i (noise, glitch, quantisation); remembered in ``sample_m[i]``."""
        g = self.glitch_m[i]
        if g != 0.0:
            self.glitch_m[i] = 0.0
        y = self.encoders[i].measure(self.plants[i].position_m + g)
        self.sample_m[i] = y
        self.samples += 1
        return y

    def sample_all(self) -> None:
        """:meth:`sample` every stage, in stage order (coarse, then fine)."""
        for i in range(len(self.plants)):
            self.sample(i)

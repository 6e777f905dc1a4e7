"""Fault injection: a schedule from the config plus faults added at run time.

Windowed faults (DROP, DELAY, LOST_HEARTBEAT, TORQUE_LIMIT) are active from their start until
``duration_s`` later (or the end of the run); one-shot faults (DRIVE_FAULT, ENCODER_GLITCH) fire
once at their start. :meth:`FaultInjector.update` evaluates the schedule at emulator time
(``t_s``, ``cycle``) and refreshes per-stage flags, so the per-frame checks are list lookups.
Random frame loss draws from its own seeded generator (never the encoder noise stream).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from rmtc_hil.config.emulator import FaultDirection, FaultKind, FaultSpec

_ONE_SHOT = (FaultKind.DRIVE_FAULT, FaultKind.ENCODER_GLITCH)
_EPS_S = 1e-12
_LOSS_SEED_SALT = 0x5EED_F00D


@dataclass
class _Entry:
    spec: FaultSpec
    stages: tuple[int, ...]
    started_at_s: float | None = None
    done: bool = False


@dataclass
class FaultEvent:
    """A one-shot fault that became due: the emulator applies it to ``stage``."""

    spec: FaultSpec
    stage: int


@dataclass
class FaultInjector:
    """The fault schedule of the stages ``stage_names`` and the per-stage flags :meth:`update` refreshes."""

    stage_names: tuple[str, ...]
    seed: int = 0
    period_s: float = 1e-3
    _entries: list[_Entry] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.stage_names)
        self.rng = random.Random(self.seed ^ _LOSS_SEED_SALT)
        self.drop_tx_p: list[float] = [0.0] * n
        self.drop_rx_p: list[float] = [0.0] * n
        self.delay_tx: list[int] = [0] * n
        self.delay_rx: list[int] = [0] * n
        self.heartbeat_lost: list[bool] = [False] * n
        self.torque_limit_nm: list[float | None] = [None] * n
        self.fired: list[FaultSpec] = []

    def add(self, spec: FaultSpec) -> None:
        """Schedule ``spec`` (on its stage, or every stage if it names none); ValueError for an unknown stage."""
        if spec.stage is None:
            stages = tuple(range(len(self.stage_names)))
        else:
            try:
                stages = (self.stage_names.index(spec.stage),)
            except ValueError:
                raise ValueError(f"stage: unknown stage {spec.stage!r}; stages are {list(self.stage_names)}") from None
        self._entries.append(_Entry(spec, stages))

    def update(self, t_s: float, cycle: int) -> list[FaultEvent]:
        """Evaluate the schedule at emulator time; returns the one-shot faults now due."""
        n = len(self.stage_names)
        drop_tx = [0.0] * n
        drop_rx = [0.0] * n
        delay_tx = [0] * n
        delay_rx = [0] * n
        hb_lost = [False] * n
        limit: list[float | None] = [None] * n
        events: list[FaultEvent] = []
        for e in self._entries:
            if e.done:
                continue
            s = e.spec
            if e.started_at_s is None:
                due = cycle >= s.at_cycle if s.at_cycle is not None else t_s >= (s.at_s or 0.0) - _EPS_S
                if not due:
                    continue
                e.started_at_s = t_s
                if s.kind in _ONE_SHOT:
                    events.extend(FaultEvent(s, i) for i in e.stages)
                    self.fired.append(s)
                    e.done = True
                    continue
                self.fired.append(s)
            if s.duration_s is not None and t_s >= e.started_at_s + s.duration_s - _EPS_S:
                e.done = True
                continue
            for i in e.stages:
                if s.kind is FaultKind.DROP:
                    if s.direction in (FaultDirection.TX, FaultDirection.BOTH):
                        drop_tx[i] = max(drop_tx[i], s.probability)
                    if s.direction in (FaultDirection.RX, FaultDirection.BOTH):
                        drop_rx[i] = max(drop_rx[i], s.probability)
                elif s.kind is FaultKind.DELAY:
                    if s.direction in (FaultDirection.TX, FaultDirection.BOTH):
                        delay_tx[i] = max(delay_tx[i], s.delay_cycles)
                    if s.direction in (FaultDirection.RX, FaultDirection.BOTH):
                        delay_rx[i] = max(delay_rx[i], s.delay_cycles)
                elif s.kind is FaultKind.LOST_HEARTBEAT:
                    hb_lost[i] = True
                elif s.kind is FaultKind.TORQUE_LIMIT:
                    old = limit[i]
                    limit[i] = s.torque_limit_nm if old is None else min(old, s.torque_limit_nm)
        self.drop_tx_p, self.drop_rx_p = drop_tx, drop_rx
        self.delay_tx, self.delay_rx = delay_tx, delay_rx
        self.heartbeat_lost, self.torque_limit_nm = hb_lost, limit
        return events

    def drop(self, p: float) -> bool:
        """One loss decision with probability ``p`` (no draw when p is 0 or 1)."""
        if p <= 0.0:
            return False
        if p >= 1.0:
            return True
        return self.rng.random() < p

    @property
    def pending(self) -> int:
        """How many scheduled faults have not finished yet (not started, or a window still open)."""
        return sum(1 for e in self._entries if not e.done)

"""Config sections of the control daemon: the loop, real-time set-up, safety limits, ctl socket.

Each section is a frozen dataclass validated by :func:`rmtc_hil.config.loader.build`; the
composition root nests them (``DaemonConfig``) in the top-level ``run``/``demo`` config. All
defaults are the values ``rmtc-hil run`` uses when a key is absent. YAML example::

    loop:   {period_s: 0.001, pacing: spin, spin_margin_s: 0.0002, frame_wait_s: 0.0005, reference_time: wall}
    rt:     {enabled: true, priority: 50, cpu: null, lock_memory: true}
    safety:
      coarse: {min_position_m: -0.05, max_position_m: 0.15, u_max_v: 5.0, du_max_v_per_s: 20000.0}
      fine:   {range_m: 1.0e-4, range_action: clamp, u_max_v: 2.0}
      following_error_m: 0.002
      missing_frames_hold: 10
    ctl:    {socket_path: null}
"""

from __future__ import annotations

import enum
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

from rmtc_hil.config.loader import field_
from rmtc_hil.core.limits import CoarseLimits, FineLimits, RangeAction, SafetyConfig

__all__ = ["CoarseLimits", "CtlConfig", "DaemonConfig", "FineLimits", "LoopConfig", "Pacing", "RangeAction",
           "ReferenceTime", "RtConfig", "SafetyConfig", "default_socket_path"]


class Pacing(enum.Enum):
    """How the loop waits for its next absolute deadline."""

    SLEEP = "sleep"  #: time.sleep() for the remaining time (cheap, ~100 µs late typically)
    SPIN = "spin"  #: sleep to deadline − spin_margin, then busy-wait (lowest jitter, more CPU)
    ABSNS = "absns"  #: clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) through ctypes


class ReferenceTime(enum.Enum):
    """Which time the move reference and the law see at cycle k."""

    WALL = "wall"  #: k·period on the loop's wall-clock grid: skipped deadlines (overruns) advance it
    #: executed cycles·period: for a LOCKSTEP emulator on the bus (another process), whose plant
    #: advances one period per SYNC / command cycle whatever the wall clock did
    CYCLES = "cycles"


@dataclass(frozen=True)
class LoopConfig:
    period_s: float = field_(1e-3, gt=0.0, le=1.0, doc="control period [s]")
    pacing: Pacing = Pacing.SPIN
    spin_margin_s: float = field_(200e-6, ge=0.0, le=0.01, doc="SPIN: sleep until deadline − margin")
    spin_sleep_s: float | None = field_(
        None, ge=0.0, le=0.01,
        doc="SPIN: sleep at most this long per wait, then busy-wait (null: until deadline − margin)",
    )
    stats_capacity: int = field_(1 << 16, ge=16, doc="cycles kept in the timing ring buffers")
    status_every_cycles: int = field_(50, ge=1, doc="publish a status snapshot every N cycles")
    frame_wait_s: float = field_(
        0.5e-3, gt=0.0, le=1.0, doc="how long a cycle waits for its encoder frames (returns when all arrived)"
    )
    reference_time: ReferenceTime = ReferenceTime.WALL

    def _validate(self) -> None:
        for key in ("spin_margin_s", "spin_sleep_s"):  # each a part of one period
            value = getattr(self, key)
            if value is not None and value >= self.period_s:
                raise ValueError(f"{key}: got {value}, expected a value < period_s ({self.period_s})")


@dataclass(frozen=True)
class RtConfig:
    """Real-time set-up (each step that is not permitted is a warning, never an error)."""

    enabled: bool = True  #: false = the ``--no-rt`` path: touch nothing
    priority: int = field_(50, ge=1, le=99, doc="SCHED_FIFO priority")
    cpu: int | None = field_(None, ge=0, doc="CPU to pin the loop to (null = the last allowed CPU)")
    lock_memory: bool = True  #: mlockall(MCL_CURRENT | MCL_FUTURE)
    gil_switch_interval_s: float | None = field_(
        0.0005, gt=0.0, doc="sys.setswitchinterval: how long another thread may keep the GIL from the loop"
    )


def default_socket_path() -> str:
    """``$XDG_RUNTIME_DIR/rmtc-hil.sock`` when that is a directory we own, else ``/tmp/rmtc-hil-<uid>.sock``."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        p = Path(runtime)
        try:
            st = p.stat()
            if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid():
                return str(p / "rmtc-hil.sock")
        except OSError:
            pass
    return f"/tmp/rmtc-hil-{os.getuid()}.sock"


@dataclass(frozen=True)
class CtlConfig:
    socket_path: str | None = None  #: null = :func:`default_socket_path`
    queue_size: int = field_(16, ge=1, doc="commands waiting for the loop; more are refused")
    reply_timeout_s: float = field_(1.0, gt=0.0, doc="how long a client waits for the loop to take a command")

    def resolved_socket_path(self) -> str:
        return self.socket_path if self.socket_path else default_socket_path()


@dataclass(frozen=True)
class DaemonConfig:
    """The daemon's sections, for nesting in the top-level config."""

    loop: LoopConfig = field(default_factory=LoopConfig)
    rt: RtConfig = field(default_factory=RtConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    ctl: CtlConfig = field(default_factory=CtlConfig)

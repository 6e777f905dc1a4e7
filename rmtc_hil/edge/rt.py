"""Real-time set-up of the loop thread: SCHED_FIFO, CPU affinity, mlockall, GIL switch interval.

Each step is tried independently; one that is not permitted (no CAP_SYS_NICE, no RLIMIT_MEMLOCK,
a CPU outside the allowed set, not Linux) becomes a WARNING in the :class:`RtReport` (logged at
WARNING unless ``quiet``), never an exception. ``RtConfig.enabled = false`` (the ``--no-rt``
path) touches nothing.

Call :func:`configure_realtime` from the loop thread (the scheduling policy and affinity are
per-thread on Linux and inherited by threads created later). Helper threads (ctl server,
telemetry writer) call :func:`demote_current_thread` first thing, so they run SCHED_OTHER on the
other CPUs and never compete with the loop at its priority.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys
from dataclasses import dataclass, field

from rmtc_hil.config.daemon import RtConfig

_MCL_CURRENT, _MCL_FUTURE = 1, 2

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RtReport:
    """What :func:`configure_realtime` obtained (each field: what was actually set) and its warnings."""

    requested: bool
    sched_fifo_priority: int | None = None  #: the priority obtained, None = not SCHED_FIFO
    cpus: tuple[int, ...] | None = None  #: the affinity set obtained, None = unchanged
    memory_locked: bool = False
    gil_switch_interval_s: float | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, object]:
        """The report as a JSON-ready dict (tuples as lists)."""
        return {
            "requested": self.requested,
            "sched_fifo_priority": self.sched_fifo_priority,
            "cpus": list(self.cpus) if self.cpus is not None else None,
            "memory_locked": self.memory_locked,
            "gil_switch_interval_s": self.gil_switch_interval_s,
            "warnings": list(self.warnings),
        }

    def line(self) -> str:
        """One human line for the start-up log."""
        if not self.requested:
            return "real-time: not requested (--no-rt)"
        parts = [
            f"SCHED_FIFO {self.sched_fifo_priority}" if self.sched_fifo_priority else "SCHED_OTHER",
            f"cpus {list(self.cpus)}" if self.cpus is not None else "cpus unchanged",
            "memory locked" if self.memory_locked else "memory not locked",
        ]
        return "real-time: " + ", ".join(parts)


def configure_realtime(
    priority: int | None = 50,
    cpu: int | None = None,
    lock_memory: bool = True,
    *,
    pin: bool = True,
    gil_switch_interval_s: float | None = 0.0005,
    quiet: bool = False,
) -> RtReport:
    """Try SCHED_FIFO ``priority`` (None = skip), pin to ``cpu`` (None = the last allowed CPU;
    ``pin=False`` = skip), mlockall when ``lock_memory``. Failures are warnings in the report."""
    warnings: list[str] = []
    prio_got: int | None = None
    cpus_got: tuple[int, ...] | None = None
    locked = False
    switch_got: float | None = None

    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            prio_got = priority
        except (OSError, AttributeError, ValueError) as exc:
            warnings.append(f"SCHED_FIFO {priority} not permitted ({_why(exc)}); running SCHED_OTHER")
    if pin:
        try:
            allowed = os.sched_getaffinity(0)
            target = max(allowed) if cpu is None else cpu
            if target not in allowed:
                raise OSError(f"cpu {target} is not in the allowed set {sorted(allowed)}")
            os.sched_setaffinity(0, {target})
            cpus_got = (target,)
        except (OSError, AttributeError, ValueError) as exc:
            warnings.append(f"CPU affinity not set ({_why(exc)})")
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
                locked = True
            else:
                warnings.append(f"mlockall failed ({os.strerror(ctypes.get_errno())}); memory may be paged")
        except (OSError, AttributeError) as exc:
            warnings.append(f"mlockall unavailable ({_why(exc)})")
    if gil_switch_interval_s is not None:
        sys.setswitchinterval(gil_switch_interval_s)
        switch_got = sys.getswitchinterval()

    report = RtReport(True, prio_got, cpus_got, locked, switch_got, tuple(warnings))
    if not quiet:
        for w in warnings:
            log.warning("real-time: %s", w)
    return report


def configure_from(cfg: RtConfig, *, quiet: bool = False) -> RtReport:
    """:func:`configure_realtime` with a config section; ``enabled: false`` does nothing."""
    if not cfg.enabled:
        return RtReport(requested=False)
    return configure_realtime(
        cfg.priority, cfg.cpu, cfg.lock_memory, gil_switch_interval_s=cfg.gil_switch_interval_s, quiet=quiet
    )


def demote_current_thread(avoid_cpus: tuple[int, ...] | None = None) -> None:
    """Put the calling (helper) thread back to SCHED_OTHER and, when possible, off ``avoid_cpus``.

    Best effort and silent: a helper thread must never fail because of this."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        every = set(range(os.cpu_count() or 1))
        others = every - set(avoid_cpus or ())
        os.sched_setaffinity(0, others or every)
    except (OSError, AttributeError, ValueError):
        pass


def _why(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__

"""Pure timing statistics: percentiles of nanosecond samples, reported in seconds."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

#: The percentiles every timing report carries, as (key suffix, q).
PERCENTILES: tuple[tuple[str, float], ...] = (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))


def summarize_ns(samples_ns: npt.ArrayLike, prefix: str) -> dict[str, float | None]:
    """``{prefix_p50_s, prefix_p99_s, prefix_p999_s, prefix_max_s}`` of nanosecond samples.

    Empty input gives ``None`` values (JSON null), never NaN."""
    a = np.asarray(samples_ns, dtype=np.float64)
    out: dict[str, float | None] = {}
    if a.size == 0:
        for name, _ in PERCENTILES:
            out[f"{prefix}_{name}_s"] = None
        out[f"{prefix}_max_s"] = None
        return out
    qs = np.percentile(a, [q for _, q in PERCENTILES])
    for (name, _), v in zip(PERCENTILES, qs, strict=True):
        out[f"{prefix}_{name}_s"] = float(v) * 1e-9
    out[f"{prefix}_max_s"] = float(a.max()) * 1e-9
    return out


def histogram_ns(samples_ns: npt.ArrayLike, edges_s: npt.ArrayLike) -> list[int]:
    """Counts of samples per bin, bin edges in seconds (values outside the edges are dropped)."""
    a = np.asarray(samples_ns, dtype=np.float64) * 1e-9
    counts, _ = np.histogram(a, bins=np.asarray(edges_s, dtype=np.float64))
    return [int(c) for c in counts]


#: A window whose reference workload's median is above this many times the fastest window's is slow.
SLOW_WINDOW_FACTOR = 1.5


def speed_windows(work_ns: npt.ArrayLike, reference_ns: npt.ArrayLike, window: int,
                  slow_factor: float = SLOW_WINDOW_FACTOR) -> dict[str, float | int | None]:
    """The host's speed told apart from the code's cost, for a machine whose speed changes under it
    (a VM on a shared host: seconds-long spells where everything runs about twice as slow).

    ``work_ns`` and ``reference_ns`` are per-sample times in the order they were taken; the
    reference is a fixed workload run beside the work every sample (the in-process emulator: the
    same plant steps and frames every cycle), so its median tracks the host's speed, not the work's.
    The samples are cut into windows of ``window`` (a trailing partial window is left out); a window
    is *slow* when its reference median exceeds ``slow_factor`` times the fastest window's (no window
    is slow when the fastest window's median is 0).

    Keys: ``windows``, ``slow_windows``, ``reference_p50_fastest_s`` and
    ``reference_p50_slowest_s`` (the fastest and slowest window's reference median), and
    ``work_p50_steady_s``/``work_p99_steady_s``: the work's percentiles over the windows that are
    not slow (None when there is no window)."""
    if not (isinstance(window, int) and window >= 1):
        raise ValueError(f"window: expected an int >= 1, got {window!r}")
    if not (math.isfinite(slow_factor) and slow_factor > 1.0):
        raise ValueError(f"slow_factor: expected a finite number > 1, got {slow_factor!r}")
    work = np.asarray(work_ns, dtype=np.float64)
    ref = np.asarray(reference_ns, dtype=np.float64)
    if work.shape != ref.shape or work.ndim != 1:
        raise ValueError(f"work_ns and reference_ns: expected two 1-D arrays of one length, got shapes "
                         f"{work.shape} and {ref.shape}")
    n = work.size // window
    out: dict[str, float | int | None] = {
        "windows": n, "slow_windows": 0, "reference_p50_fastest_s": None, "reference_p50_slowest_s": None,
        "work_p50_steady_s": None, "work_p99_steady_s": None,
    }
    if n == 0:
        return out
    medians = np.median(ref[: n * window].reshape(n, window), axis=1)
    fastest = float(medians.min())
    # a reference that took no time in some window (none ran) cannot tell the host's speed there
    slow = medians > slow_factor * fastest if fastest > 0.0 else np.zeros(n, dtype=bool)
    steady = work[: n * window].reshape(n, window)[~slow].ravel()  # the fastest window is never slow
    p50, p99 = np.percentile(steady, [50.0, 99.0])
    out.update({
        "slow_windows": int(slow.sum()), "reference_p50_fastest_s": fastest * 1e-9,
        "reference_p50_slowest_s": float(medians.max()) * 1e-9,
        "work_p50_steady_s": float(p50) * 1e-9, "work_p99_steady_s": float(p99) * 1e-9,
    })
    return out

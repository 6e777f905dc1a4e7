"""The preflight's verdicts (``rmtc-hil check``): results, their order and shape, and the numbers of
the direction tests. Pure: the values come from the drives through :mod:`rmtc_hil.app.check`.

A check gives one :class:`CheckResult` per subject (an axis, or the bus): PASS, WARN (works, but look),
SKIP (not run, with the reason) or FAIL (what was expected, what was read, what to change). A report
with any FAIL exits non-zero.

The torque pulse (``--pulse``) is a bang-bang pair, +u for n periods then −u for n periods, so the
stage, pushed and braked, ends near rest wherever its encoder says it went: a reversed encoder cannot
make it run away. :func:`plan_pulse` sizes u and n on the config's nominal model (ÿ + aẏ = b·(u − F),
F the planned Coulomb friction) so that the predicted peak displacement is at most the target;
:func:`judge_pulse` compares the measured peak with it: its sign gives the polarity, its size the
scale (counts per metre, torque per volt and the nominal b all enter it).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from rmtc_hil.core.plant import MassDamperPlant, StageParams


class Status(Enum):
    PASS = "PASS"
    WARN = "WARN"  #: works, but worth a look
    SKIP = "SKIP"  #: not run (the reason says why)
    FAIL = "FAIL"  #: `run` would fail or misbehave: the line says what to change


class CheckId(Enum):
    """The checks, in report order."""

    BUS = "bus"
    NODE = "node"
    FAULT_STATE = "fault state"
    MODES = "modes"
    RATED_TORQUE = "rated torque"
    POLARITY = "polarity"
    CONFIGURE = "configure"
    PDO_MAPPING = "pdo mapping"
    HEARTBEAT = "heartbeat"
    WATCHDOG = "watchdog"
    MID_STROKE = "mid-stroke"
    DIRECTION = "direction"

    @property
    def key(self) -> str:
        """The JSON key form (``rated_torque``)."""
        return self.value.replace(" ", "_").replace("-", "_")


_ORDER = {c: i for i, c in enumerate(CheckId)}
_NAME_WIDTH = max(len(c.value) for c in CheckId)


@dataclass(frozen=True)
class CheckResult:
    check: CheckId
    status: Status
    subject: str  #: "coarse (node 1)", or the bus
    detail: str
    axis: str | None = None
    node_id: int | None = None
    expected: Any = None  #: what the config / EDS / model says (JSON-able), where there is one
    read: Any = None  #: what the drive said (JSON-able), where there is one

    def line(self) -> str:
        return f"{self.status.value} {self.check.value:<{_NAME_WIDTH}} {self.subject}: {self.detail}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "check": self.check.key,
            "status": self.status.value,
            "axis": self.axis,
            "node_id": self.node_id,
            "subject": self.subject,
            "detail": self.detail,
            "expected": self.expected,
            "read": self.read,
        }


@dataclass
class Report:
    """Every result of one ``check`` run; :meth:`ordered` is the report order (check, then axis)."""

    header: dict[str, Any] = field(default_factory=dict)
    results: list[CheckResult] = field(default_factory=list)
    axes: tuple[str, ...] = ()  #: the config's axis order (within a check, lines follow it)

    def add(self, result: CheckResult) -> CheckResult:
        self.results.append(result)
        return result

    def ordered(self) -> list[CheckResult]:
        def rank(r: CheckResult) -> tuple[int, int]:
            return _ORDER[r.check], self.axes.index(r.axis) if r.axis in self.axes else -1

        return sorted(self.results, key=rank)  # stable: otherwise in the order found

    @property
    def failed(self) -> list[CheckResult]:
        return [r for r in self.ordered() if r.status is Status.FAIL]

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    def counts(self) -> dict[str, int]:
        return {s.value: sum(r.status is s for r in self.results) for s in Status}

    def lines(self) -> list[str]:
        return [r.line() for r in self.ordered()]

    def summary(self) -> str:
        c = self.counts()
        verdict = "ready for `rmtc-hil run`" if self.ok else "fix the FAIL lines before `rmtc-hil run`"
        return f"check: {c['PASS']} pass, {c['WARN']} warn, {c['SKIP']} skip, {c['FAIL']} fail: {verdict}"

    def as_dict(self) -> dict[str, Any]:
        return {**self.header, "ok": self.ok, "counts": self.counts(),
                "checks": [r.as_dict() for r in self.ordered()]}


# ---------------------------------------------------------------------------------------------
# numbers
# ---------------------------------------------------------------------------------------------


def fmt_m(x: float) -> str:
    """A length for a message: µm below 1 mm, else mm (sign kept)."""
    if not math.isfinite(x):
        return str(x)
    if abs(x) < 1e-3:
        return f"{x * 1e6:+.1f} µm"
    return f"{x * 1e3:+.3f} mm"


def fmt_len(x: float) -> str:
    """A length without a sign (a bound, a travel)."""
    return fmt_m(abs(x)).lstrip("+")


#: the pulse: at most this fraction of the axis's u_max (the daemon's own clamp, safety.*.u_max_v)
PULSE_FRACTION = 0.3
PULSE_FRACTION_MAX = 0.5
PULSE_ON_MIN_CYCLES = 5
PULSE_ON_MAX_CYCLES = 50
PULSE_PRE_CYCLES = 20  #: zero torque before the pulse: the start position and the encoder noise
PULSE_SETTLE_CYCLES = 60  #: zero torque after it: the peak and the rest position
PULSE_ABORT_FACTOR = 4.0  #: the pulse is cut (zero torque, drive disabled) beyond this × the prediction
#: a measured peak within [1/k, k] × the nominal model's prediction is a plausible scale
PULSE_SCALE_TOLERANCE = 4.0
#: a peak must exceed max(this many encoder counts, PULSE_NOISE_SIGMAS × the measured noise) to count as motion
PULSE_MIN_COUNTS = 10
PULSE_NOISE_SIGMAS = 6.0
#: the feedback may miss at most this fraction of the pulse's cycles
PULSE_MAX_MISSING = 0.2
#: heartbeat: FAIL when the period exceeds this fraction of the loss timeout, WARN when one interval does this
HEARTBEAT_PERIOD_OF_TIMEOUT = 0.5
HEARTBEAT_LATE_OF_TIMEOUT = 0.8
#: the fine stage must start within this fraction of ±R from centre (and the pulse's room needs it)
MID_STROKE_FRACTION = 0.5


@dataclass(frozen=True)
class PulsePlan:
    """+u_v for ``on_cycles`` periods, then −u_v for ``on_cycles``, then zero for ``settle_cycles``."""

    u_v: float
    on_cycles: int
    period_s: float
    predicted_peak_m: float  #: the nominal model's peak displacement (> 0: the pulse is +)
    pre_cycles: int = PULSE_PRE_CYCLES
    settle_cycles: int = PULSE_SETTLE_CYCLES

    @property
    def abort_excursion_m(self) -> float:
        return PULSE_ABORT_FACTOR * self.predicted_peak_m

    @property
    def cycles(self) -> int:
        return self.pre_cycles + 2 * self.on_cycles + self.settle_cycles

    def u_at(self, k: int) -> float:
        """The command of cycle k (0 = the first of the pre-hold)."""
        j = k - self.pre_cycles
        if 0 <= j < self.on_cycles:
            return self.u_v
        if self.on_cycles <= j < 2 * self.on_cycles:
            return -self.u_v
        return 0.0

    def describe(self) -> str:
        return (f"{self.u_v:+.3f} V for {self.on_cycles * self.period_s * 1e3:.0f} ms, then "
                f"{-self.u_v:+.3f} V as long")


def predict_pulse_peak(params: StageParams, u_v: float, on_cycles: int, period_s: float,
                       settle_cycles: int = PULSE_SETTLE_CYCLES) -> float:
    """The signed largest displacement of the nominal plant from rest under the bang-bang pulse."""
    plant = MassDamperPlant(params)
    peak = 0.0
    for k in range(2 * on_cycles + settle_cycles):
        u = u_v if k < on_cycles else (-u_v if k < 2 * on_cycles else 0.0)
        plant.step(u, period_s)
        if abs(plant.position_m) > abs(peak):
            peak = plant.position_m
    return peak


def plan_pulse(a: float, b: float, coulomb_v: float, u_max_v: float, period_s: float, target_m: float,
               fraction: float = PULSE_FRACTION) -> PulsePlan | str:
    """The largest pulse (at most ``fraction`` · u_max, 5..50 periods a side) whose predicted peak is
    at most ``target_m``; a string says why there is none."""
    if not 0.0 < fraction <= PULSE_FRACTION_MAX:
        raise ValueError(f"pulse fraction {fraction!r} outside (0, {PULSE_FRACTION_MAX}]")
    if not (target_m > 0.0 and period_s > 0.0 and u_max_v > 0.0):
        raise ValueError("target_m, period_s and u_max_v must be > 0")
    params = StageParams(a, b, coulomb_v, coulomb_v)
    u = fraction * u_max_v
    if u <= coulomb_v:
        return (f"a pulse of {fraction:.0%} of u_max ({u:.3f} V) does not overcome the planned Coulomb friction "
                f"(control.plan_coulomb_v {coulomb_v:g} V): raise --pulse-fraction")
    chosen: tuple[int, float] | None = None
    for n in range(PULSE_ON_MAX_CYCLES, PULSE_ON_MIN_CYCLES - 1, -1):
        peak = predict_pulse_peak(params, u, n, period_s)
        if 0.0 < peak <= target_m:
            chosen = (n, peak)
            break
    if chosen is None:
        n = PULSE_ON_MIN_CYCLES
        for _ in range(30):  # shorter cannot: a smaller u (friction makes it non-linear: a few rounds)
            peak = predict_pulse_peak(params, u, n, period_s)
            if peak <= target_m:
                break
            u = max(coulomb_v + (u - coulomb_v) * 0.9 * target_m / peak, coulomb_v * 1.0001)
        peak = predict_pulse_peak(params, u, n, period_s)
        if not 0.0 < peak <= target_m * 1.0001:
            return f"no pulse of {PULSE_ON_MIN_CYCLES}+ periods stays within {fmt_len(target_m)} on the nominal model"
        chosen = (n, peak)
    n, peak = chosen
    return PulsePlan(u_v=u, on_cycles=n, period_s=period_s, predicted_peak_m=peak)


def pulse_room(position_m: float, lo_m: float, hi_m: float, plan: PulsePlan) -> str | None:
    """None if the stage at ``position_m`` has the pulse's abort excursion of room on both sides
    within [lo, hi] (a reversed axis moves the other way); else why not."""
    need = plan.abort_excursion_m
    if position_m - need < lo_m or position_m + need > hi_m:
        return (f"at {fmt_m(position_m)}, the pulse needs {fmt_len(need)} of room on both sides inside "
                f"[{fmt_m(lo_m)}, {fmt_m(hi_m)}]: move the stage towards the middle first")
    return None


@dataclass(frozen=True)
class PulseVerdict:
    status: Status
    detail: str
    peak_m: float
    ratio: float | None


def judge_pulse(y0_m: float, noise_m: float, samples_m: Sequence[float], plan: PulsePlan,
                resolution_m: float) -> PulseVerdict:
    """Compare the measured peak displacement from ``y0_m`` with the plan's prediction."""
    peak = 0.0
    for y in samples_m:
        d = y - y0_m
        if abs(d) > abs(peak):
            peak = d
    pred = plan.predicted_peak_m
    detect = max(PULSE_MIN_COUNTS * resolution_m, PULSE_NOISE_SIGMAS * noise_m)
    how = f"for a pulse of {plan.describe()}"
    if abs(peak) < detect:
        return PulseVerdict(Status.FAIL, (
            f"did not move: peak {fmt_m(peak)} (below the {fmt_len(detect)} of noise and resolution) {how}; the "
            f"nominal model predicts {fmt_m(pred)}: is torque applied (mode, enable, brake), is friction above "
            "the pulse (--pulse-fraction), is the encoder counting?"), peak, None)
    ratio = abs(peak) / pred
    if peak < 0:
        return PulseVerdict(Status.FAIL, (
            f"moved {fmt_m(peak)} {how} (the nominal model predicts {fmt_m(pred)}): the position counts against "
            "the torque and the loop would run away: reverse the encoder direction (CiA 402 0x607E polarity, "
            "ODrive encoder direction) or the motor phases"), peak, ratio)
    if not 1.0 / PULSE_SCALE_TOLERANCE <= ratio <= PULSE_SCALE_TOLERANCE:
        return PulseVerdict(Status.FAIL, (
            f"moved {fmt_m(peak)} {how}, {ratio:.2f}× the {fmt_m(pred)} the nominal model predicts (plausible: "
            f"1/{PULSE_SCALE_TOLERANCE:g}..{PULSE_SCALE_TOLERANCE:g}×): check the scaling (encoder_counts_per_rev, "
            "lead_m_per_rev, gear_ratio, torque_nm_per_v) and control.nominal (b)"), peak, ratio)
    return PulseVerdict(Status.PASS, (
        f"moved {fmt_m(peak)} {how}: + torque moves it + and {ratio:.2f}× the nominal model's {fmt_m(pred)} "
        "(direction and scale plausible)"), peak, ratio)


def noise_of(samples_m: Sequence[float]) -> tuple[float, float]:
    """(mean, standard deviation) of a still stage's samples."""
    if not samples_m:
        raise ValueError("no samples")
    mean = statistics.fmean(samples_m)
    sd = statistics.pstdev(samples_m) if len(samples_m) > 1 else 0.0
    return mean, sd


def push_distance_m(travel_m: float) -> float:
    """How far to push a stage by hand for ``--push``: 1 mm, or a fifth of a shorter travel."""
    return min(1e-3, 0.2 * travel_m)


def judge_push(displacement_m: float, distance_m: float, waited_s: float, timeout_s: float) -> tuple[Status, str]:
    """The verdict of a push by hand in + (``displacement_m`` the largest seen, from the start)."""
    if displacement_m >= distance_m:
        return Status.PASS, (f"moved {fmt_m(displacement_m)} when pushed in + (after {waited_s:.1f} s): the "
                             "encoder counts in the axis's + direction (the torque sign needs --pulse)")
    if displacement_m <= -distance_m:
        return Status.FAIL, (f"moved {fmt_m(displacement_m)} when pushed in +: the encoder counts the other way: "
                             "reverse its direction (CiA 402 0x607E position polarity, ODrive encoder direction), "
                             "then check the torque sign with --pulse")
    return Status.FAIL, (f"no push of {fmt_len(distance_m)} seen within {timeout_s:g} s (largest "
                         f"{fmt_m(displacement_m)}): push the stage in + by hand, or is the encoder counting?")


def judge_mid_stroke(position_m: float, range_m: float, fraction: float = MID_STROKE_FRACTION) -> tuple[Status, str]:
    """The fine stage's start position against its travel ±R."""
    bound = fraction * range_m
    if abs(position_m) <= bound:
        return Status.PASS, (f"at {fmt_m(position_m)}, within ±{fmt_len(bound)} of centre "
                             f"({fraction:.0%} of its travel ±{fmt_len(range_m)})")
    where = "beyond its travel" if abs(position_m) > range_m else "off centre"
    return Status.FAIL, (f"at {fmt_m(position_m)}, {where}: expected within ±{fmt_len(bound)} of centre "
                         f"({fraction:.0%} of ±R = ±{fmt_len(range_m)}): centre the fine stage (or zero its "
                         "encoder at mid-stroke) before `run`")


def judge_heartbeat(intervals_s: Sequence[float], expected_s: float, timeout_s: float) -> tuple[Status, str]:
    """Measured heartbeat intervals against the configured period and the daemon's loss timeout: FAIL
    when the period itself exceeds half the timeout (one lost heartbeat trips the daemon), WARN when one
    came late by most of the timeout or the period is not the configured one."""
    if not intervals_s:
        return Status.FAIL, (f"no two heartbeats within the wait (expected every {expected_s * 1e3:.0f} ms; the "
                             f"daemon declares a drive lost after {timeout_s * 1e3:.0f} ms)")
    worst = max(intervals_s)
    mean = statistics.fmean(intervals_s)
    txt = f"every {mean * 1e3:.0f} ms (worst {worst * 1e3:.0f} ms) over {len(intervals_s)} intervals"
    if mean > HEARTBEAT_PERIOD_OF_TIMEOUT * timeout_s:
        return Status.FAIL, (f"{txt}: more than half the daemon's {timeout_s * 1e3:.0f} ms loss timeout, so one "
                             "lost heartbeat trips it: make the drive's heartbeat faster or raise "
                             "drives.heartbeat_timeout_s")
    if worst > HEARTBEAT_LATE_OF_TIMEOUT * timeout_s:
        return Status.WARN, (f"{txt}: one came within {100 * (1 - worst / timeout_s):.0f} % of the daemon's "
                             f"{timeout_s * 1e3:.0f} ms loss timeout (a loaded host or bus?)")
    if not 0.5 * expected_s <= mean <= 1.5 * expected_s:
        return Status.WARN, (f"{txt}, configured {expected_s * 1e3:.0f} ms (drives.heartbeat_period_s): within the "
                             f"{timeout_s * 1e3:.0f} ms loss timeout, but not what the config says")
    return Status.PASS, f"{txt} (configured {expected_s * 1e3:.0f} ms, loss timeout {timeout_s * 1e3:.0f} ms)"

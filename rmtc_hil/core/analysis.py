"""Closed-loop poles and stability margins of a law on the delay-augmented nominal plant.

The linear model is taken from the code that runs, not written a second time: every state of the
loop (the plant's y and ẏ, the drive timing model's set-point pipeline and lag, the encoder's last
sample, and every filter, observer and predictor state of the law) is set to one column of a small
scaled identity matrix, the loop is stepped once on the vectorised path (numpy arrays of shape (n,)
through the same controller code the simulator and the daemon run), and the result is the column of
the one-period transition matrix. The law is linear away from saturation, range clipping and
friction (the perturbations are far too small to saturate), so this is the exact linearisation.

Reported per loop:

- the discrete closed-loop poles z_i of the whole loop (and s_i = ln(z_i)/T) and the spectral
  radius max |z_i|: < 1 is stable;
- with the loop broken at each stage's drive input (the other stage's loop closed): the gain margin
  (how much more drive gain, dB), the phase margin and the delay margin (extra delay the loop
  tolerates before it goes unstable, in seconds and periods), from the loop's frequency response.
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import schur

from rmtc_hil.core.controllers import (
    PerturbationCompensator,
    ReferenceSample,
    TrackingController,
)
from rmtc_hil.core.dual import DualStageController, FineController
from rmtc_hil.core.filters import FirstOrderFilter, SecondOrderFilter, VelocityFilter
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.predictor import DelayPredictor
from rmtc_hil.core.timing import DriveTiming, DriveTimingModel, advance_period

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

_EPS = 1e-9  #: size of a state perturbation: far inside every saturation

#: the state attributes of each building block (lists are expanded element by element)
_STATE_FIELDS: dict[type, tuple[str, ...]] = {
    VelocityFilter: ("_prev", "value"),
    FirstOrderFilter: ("value",),
    SecondOrderFilter: ("s1", "s2"),
    PerturbationCompensator: ("q_b", "q_f", "psi_f_prev", "_x1p", "_x2p", "_xd1p", "_xd2p", "_u_hist"),
    DelayPredictor: ("hist", "zeta"),
    DriveTimingModel: ("pipe", "z"),
    TrackingController: ("velocity", "error_filter", "reference_filter", "compensator", "predictor"),
    FineController: ("velocity", "error_filter", "compensator", "predictor"),
}


class _Slot:
    __slots__ = ("index", "key", "obj")

    def __init__(self, obj: Any, key: str, index: int | None) -> None:
        self.obj, self.key, self.index = obj, key, index

    def get(self) -> Any:
        v = getattr(self.obj, self.key)
        return v if self.index is None else v[self.index]

    def set(self, value: Any) -> None:
        if self.index is None:
            setattr(self.obj, self.key, value)
        else:
            getattr(self.obj, self.key)[self.index] = value


def _slots(obj: Any, out: list[_Slot]) -> None:
    fields = _STATE_FIELDS.get(type(obj))
    if fields is None:
        raise TypeError(f"no state fields known for {type(obj).__name__}")
    for f in fields:
        v = getattr(obj, f)
        if v is None:
            continue
        if type(v) in _STATE_FIELDS:
            _slots(v, out)
        elif isinstance(v, list):
            out.extend(_Slot(obj, f, i) for i in range(len(v)))
        else:
            out.append(_Slot(obj, f, None))


class _LinearStage:
    """The nominal frictionless stage with arrays: y, ẏ exact over any step."""

    __slots__ = ("a", "b", "position_m", "velocity_mps")

    def __init__(self, params: StageParams, n: int) -> None:
        self.a, self.b = params.a, params.b
        self.position_m: Any = np.zeros(n)
        self.velocity_mps: Any = np.zeros(n)

    def step(self, u: Any, dt: float) -> None:
        a, b = self.a, self.b
        x = a * dt
        if abs(x) < 1e-8:
            g, psi = 1.0 - x / 2.0, 0.5 - x / 6.0
        else:
            g, psi = -math.expm1(-x) / x, (x + math.expm1(-x)) / (x * x)
        self.position_m = self.position_m + self.velocity_mps * dt * g + b * dt * dt * psi * u
        self.velocity_mps = self.velocity_mps * math.exp(-x) + b * dt * g * u


class _Tap:
    __slots__ = ("stage", "value")

    def __init__(self, stage: _LinearStage) -> None:
        self.stage = stage
        self.value: Any = stage.position_m * 0.0

    def sample(self) -> None:
        self.value = self.stage.position_m * 1.0


@dataclass(frozen=True)
class Margins:
    """Margins of one loop broken at a drive input (None: no such crossing in (0, π/T))."""

    gain_margin_db: float | None
    phase_margin_deg: float | None
    delay_margin_s: float | None
    crossover_rad_s: float | None
    delay_margin_periods: float | None

    def as_dict(self) -> dict[str, float | None]:
        return {"gain_margin_db": self.gain_margin_db, "phase_margin_deg": self.phase_margin_deg,
                "delay_margin_s": self.delay_margin_s, "delay_margin_periods": self.delay_margin_periods,
                "crossover_rad_s": self.crossover_rad_s}


@dataclass(frozen=True)
class LoopAnalysis:
    """Poles and margins of one law on one timing."""

    period_s: float
    poles_z: tuple[complex, ...]  #: sorted by |z|, largest first
    spectral_radius: float
    margins: tuple[Margins, ...]  #: per stage (coarse first)
    timing: str

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 - 1e-9

    def poles_s(self, count: int = 6) -> list[complex]:
        """The ``count`` slowest poles as s = ln(z)/T [rad/s] (poles at z = 0 are left out)."""
        out = [cmath.log(z) / self.period_s for z in self.poles_z if abs(z) > 1e-6]
        return out[:count]

    def as_dict(self) -> dict[str, Any]:
        def c(z: complex) -> list[float]:
            return [round(z.real, 6), round(z.imag, 6)]

        return {
            "stable": self.stable,
            "spectral_radius": round(self.spectral_radius, 6),
            "timing": self.timing,
            "poles_z": [c(z) for z in self.poles_z if abs(z) > 1e-6],
            "dominant_poles_s": [[round(s.real, 2), round(s.imag, 2)] for s in self.poles_s()],
            "margins": [m.as_dict() for m in self.margins],
        }

    def summary(self) -> str:
        """One line: stable or not, |z|max, the slowest poles and the coarse loop's margins."""
        m = self.margins[0] if self.margins else None
        poles = ", ".join(f"{s.real:.0f}{s.imag:+.0f}j" for s in self.poles_s(3))
        txt = (f"{'stable' if self.stable else 'UNSTABLE'}: |z|max = {self.spectral_radius:.4f}, "
               f"slowest poles s = {poles} rad/s")
        if m is not None:
            gm = "inf" if m.gain_margin_db is None else f"{m.gain_margin_db:.1f} dB"
            pm = "n/a" if m.phase_margin_deg is None else f"{m.phase_margin_deg:.0f}°"
            dm = "n/a" if m.delay_margin_s is None else f"{m.delay_margin_s * 1e3:.2f} ms"
            txt += f"; margins GM {gm}, PM {pm}, delay {dm}"
        return txt


# --------------------------------------------------------------------------- the harness

Law = TrackingController | DualStageController


class _Harness:
    """One period of the linear loop on arrays of width n, with the drive inputs overridable."""

    def __init__(self, law: Law, stages: list[StageParams], timing: DriveTiming, n: int,
                 plant_timing: DriveTiming | None = None) -> None:
        self.law = law
        self.period_s = law.coarse.period_s if isinstance(law, DualStageController) else law.period_s
        self.stages = [_LinearStage(p, n) for p in stages]
        self.taps = [_Tap(s) for s in self.stages]
        pt = (plant_timing if plant_timing is not None else timing).for_control()
        self.acts = [DriveTimingModel(pt, self.period_s) for _ in stages]
        z = np.zeros(n)
        if isinstance(law, DualStageController):
            law.reset(z.copy(), z.copy())  # (NMC has no state)
        else:
            law.reset(z.copy())
        for a in self.acts:
            a.reset(z.copy())
        self.slots: list[_Slot] = []
        for s in self.stages:
            self.slots.append(_Slot(s, "position_m", None))
            self.slots.append(_Slot(s, "velocity_mps", None))
        for t in self.taps:
            self.slots.append(_Slot(t, "value", None))
        for a in self.acts:
            _slots(a, self.slots)
        parts = [law.coarse, law.fine] if isinstance(law, DualStageController) else [law]
        for p in parts:
            _slots(p, self.slots)
        self.ref = ReferenceSample()

    def load(self, x: FloatArray) -> None:
        for i, s in enumerate(self.slots):
            s.set(x[i].copy())

    def read(self) -> FloatArray:
        return np.array([np.broadcast_to(s.get(), (self.width,)) for s in self.slots])

    @property
    def width(self) -> int:
        return int(self.stages[0].position_m.shape[0])

    def period(self, w: list[Any] | None) -> list[Any]:
        """One period; ``w`` replaces the law's outputs at the drive inputs (None = closed loop).
        Returns the law's outputs."""
        law = self.law
        if isinstance(law, DualStageController):
            o = law.step(0, self.taps[0].value, self.taps[1].value, self.ref)
            u = [o.u1_v * 1.0, o.u2_v * 1.0]
        else:
            u = [law.step(0, self.taps[0].value, self.ref).u_v * 1.0]
        drive = u if w is None else w
        stages, taps = self.stages, self.taps
        for i, (act, st) in enumerate(zip(self.acts, stages, strict=True)):
            act.push(drive[i])

            def step(us: list[Any], t0: float, dt: float, st: _LinearStage = st) -> None:
                st.step(us[0], dt)

            tap = taps[i]

            def on_sample(_j: int, tap: _Tap = tap) -> None:
                tap.sample()

            advance_period((act,), step, on_sample, self.period_s)
        return u


def _linearise(make_law: Callable[[], Law], stages: list[StageParams], timing: DriveTiming,
               plant_timing: DriveTiming | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(A, B, C) of the loop opened at the drive inputs: x+ = A x + B w, u = C x."""
    probe = _Harness(make_law(), stages, timing, 1, plant_timing)
    n = len(probe.slots)
    m = len(stages)
    h = _Harness(make_law(), stages, timing, n + m, plant_timing)
    x0 = np.zeros((n, n + m))
    x0[:, :n] = np.eye(n) * _EPS
    h.load(x0)
    w = [np.zeros(n + m) for _ in range(m)]
    for j in range(m):
        w[j][n + j] = _EPS
    u = h.period(w)
    x1 = h.read() / _EPS
    a = x1[:, :n]
    b = x1[:, n:]
    c = np.array([np.broadcast_to(ui, (n + m,))[:n] / _EPS for ui in u])
    # drop inert states (an unused filter holds its value: x+ = x, touching nothing): eigenvalue 1,
    # neither controllable nor observable, not a property of the loop
    eye = np.eye(n)
    tol = 1e-9
    keep = [i for i in range(n)
            if not (np.allclose(a[i], eye[i], atol=tol) and np.allclose(a[:, i], eye[:, i], atol=tol)
                    and np.allclose(c[:, i], 0.0, atol=tol) and np.allclose(b[i], 0.0, atol=tol))]
    return a[np.ix_(keep, keep)], b[keep], c[:, keep]


def _margins(a: FloatArray, b: FloatArray, c: FloatArray, period_s: float, j: int) -> Margins:
    """Loop j broken at its drive input, every other loop closed: L = −G_jj."""
    m = b.shape[1]
    others = [i for i in range(m) if i != j]
    a_j = a + b[:, others] @ c[others, :] if others else a
    bj, cj = b[:, j], c[j, :]
    nyq = math.pi / period_s
    w = np.geomspace(0.05, nyq * 0.999, 1500)
    z = np.exp(1j * w * period_s)
    # G(z) = c (zI − A)^-1 b through the complex Schur form A = Q U Qᴴ (A may be defective: delay
    # chains): one back-substitution on the triangular U, vectorised over every frequency
    u_t, q = schur(a_j, output="complex")
    bt = q.conj().T @ bj.astype(complex)
    ct = cj.astype(complex) @ q
    n = a_j.shape[0]
    x = np.empty((n, z.size), dtype=complex)
    for r in range(n - 1, -1, -1):
        x[r] = (bt[r] + u_t[r, r + 1:] @ x[r + 1:]) / (z - u_t[r, r])
    g = ct @ x
    loop = -g
    mag = np.abs(loop)
    ph = np.unwrap(np.angle(loop))
    gm_db = pm = dm = wc = None
    # gain crossovers |L| = 1
    sgn = np.sign(mag - 1.0)
    idx = np.flatnonzero(sgn[:-1] * sgn[1:] < 0)
    pms, dms, wcs = [], [], []
    for i in idx:
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        wi = w[i] + f * (w[i + 1] - w[i])
        phi = ph[i] + f * (ph[i + 1] - ph[i])
        wrapped = math.degrees(math.atan2(math.sin(phi), math.cos(phi)))  # ∠L in (−180°, 180°]
        pms.append(180.0 - abs(wrapped))  # angular distance of L from −1 on the unit circle
        wcs.append(wi)
        # extra delay turns L clockwise: the angle left before it reaches −180°
        dms.append(math.radians((wrapped + 180.0) % 360.0) / wi)
    if pms:
        k = int(np.argmin(dms))
        pm, dm, wc = min(pms), dms[k], wcs[k]
    # phase crossovers: L real negative
    angles = np.angle(loop)
    im = loop.imag
    idx = np.flatnonzero((np.sign(im[:-1]) * np.sign(im[1:]) < 0) & (np.abs(angles[:-1]) > math.pi / 2))
    gms = []
    for i in idx:
        f = im[i] / (im[i] - im[i + 1])
        re = loop.real[i] + f * (loop.real[i + 1] - loop.real[i])
        if re < 0 and -re < 1.0:
            gms.append(-20.0 * math.log10(-re))
    if gms:
        gm_db = min(gms)
    return Margins(gm_db, pm, dm, wc, None if dm is None else dm / period_s)


def analyse(make_law: Callable[[], Law], stages: list[StageParams], timing: DriveTiming,
            plant_timing: DriveTiming | None = None) -> LoopAnalysis:
    """Poles and margins of ``make_law()`` (a fresh law each call) on the nominal ``stages`` (coarse
    first; friction is ignored) with the drive ``timing`` (its deterministic part). ``plant_timing``:
    the drives' actual timing when it differs from the one the law was designed for (robustness)."""
    a, b, c = _linearise(make_law, stages, timing, plant_timing)
    period = make_law()
    period_s = period.coarse.period_s if isinstance(period, DualStageController) else period.period_s
    a_cl = a + b @ c
    poles = np.linalg.eigvals(a_cl)
    order = np.argsort(-np.abs(poles))
    poles = poles[order]
    stable = float(np.max(np.abs(poles))) < 1.0 - 1e-9
    # margins mean nothing for an unstable loop (and cost most of the time)
    margins = tuple(_margins(a, b, c, period_s, j) for j in range(b.shape[1])) if stable else tuple(
        Margins(None, None, None, None, None) for _ in range(b.shape[1]))
    return LoopAnalysis(period_s, tuple(complex(p) for p in poles), float(np.max(np.abs(poles))), margins,
                        timing.describe(period_s))

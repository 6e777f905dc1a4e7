"""Dual-stage (coarse/fine) control of Section 3: Fig. 6 with the range limit and null-motion control.

- The coarse stage tracks the MTT r(t) with its own error e1 = r − y1 (any tracking law of
  :mod:`rmtc_hil.core.controllers`, normally rmtc or rmtc-ff).
- The fine stage (position y2 relative to the coarse stage, travel |y2| ≤ R) corrects the end-point
  error e = r − (y1 + y2) = e1 − y2, clipped to the movable range (28)–(29):
  S_min = −R − y2, S_max = R − y2, e* = clip(e, S_min, S_max); u2 = K_P2·e* + K_D2·ė* [− ψ̂2].
- Null-motion control (33)–(34) as corrected in docs/paper-notes.md: τ_o = −k_P·y2 − k_D·ẏ2,
  n1 = −H1/(H1 + H2)·τ_o, n2 = H2/(H1 + H2)·τ_o, so n1/H1 + n2/H2 = 0: the null-motion inputs
  cause no end-point acceleration on the decoupled plant (26)–(27) and pull the fine stage home.
  They are added to the stage inputs before saturation, and each stage's compensator counts them
  in the applied input u(k−1) (docs/paper-notes.md).

Fine-stage gains (defaults of :class:`FineStageGains`): the fine plant is (a2, b2) = (10, 50). The
coarse loop with K_P = 90², K_D = 153 on (10, 5) has closed-loop poles at 56 and 718 rad/s (its
dominant, tracking-error pole is 56 rad/s). The fine loop s² + (a2 + b2·K_D2)s + b2·K_P2 is placed
at ω_n = 250 rad/s, ζ = 0.7 (4.5× the coarse dominant pole: "several times the coarse bandwidth"):
K_P2 = 250²/50 = 1250 V/m, K_D2 = (2·0.7·250 − 10)/50 = 6.8 V/(m/s). A sweep of ω_n ∈ {200 … 600},
ζ ∈ {0.7, 0.9, 1.2} (20 seeds, case 3, coarse rmtc) showed ω_n ≥ 450 rad/s degrading (sensor noise
of both encoders and the ~1.5 ms sample-and-filter lag at 1 kHz) and 200–300 rad/s all settling at
≈1.02·t_f; 250/0.7 tolerates the NMC best. NMC default (k_P, k_D) = (2000 V/m, 40 V·s/m): the
smallest gains that cut the peak stroke by > 20 %. Its cost: the fine PD must hold y2 against n2
statically, so the end-point error grows by ≈ n2/K_P2 (dynamic consistency removes the end-point
ACCELERATION of (n1, n2), not the reaction of the two feedback loops to the null motion).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from rmtc_hil.core.controllers import (
    ControllerKind,
    ControlOutput,
    ErrorRateMode,
    NominalModel,
    PerturbationCompensator,
    ReferenceSample,
    TrackingController,
    check_loop_gains,
    make_predictor,
    ops_for,
    record_sent,
    saturate,
    zeros_like,
)
from rmtc_hil.core.filters import Signal, VelocityFilter
from rmtc_hil.core.params import check, finite
from rmtc_hil.core.timing import DriveTiming

# --------------------------------------------------------------------------- (28)–(29)


def movable_range(y2: float, range_m: float) -> tuple[float, float]:
    """(28): the fine stage at y2 can still move by s with S_min < s < S_max, |y2 + s| ≤ R."""
    return -(range_m + y2), range_m - y2


def clip_fine_error(e: float, y2: float, range_m: float) -> float:
    """(29): e* = e clipped to the movable range of the fine stage at y2."""
    s_min, s_max = movable_range(y2, range_m)
    return s_max if e >= s_max else (s_min if e <= s_min else e)


# --------------------------------------------------------------------------- (33)–(34)


def nmc_projection(tau_o: Signal, inertia_coarse: float, inertia_fine: float) -> tuple[Signal, Signal]:
    """(33) as corrected: n1 = −H1/(H1+H2)·τ_o, n2 = H2/(H1+H2)·τ_o (τ_o acts on the fine joint), with the
    stages' inertias H1 = ``inertia_coarse``, H2 = ``inertia_fine`` (H = 1/b, V/(m/s²))."""
    total = inertia_coarse + inertia_fine
    return -(inertia_coarse / total) * tau_o, (inertia_fine / total) * tau_o


class FineCompensation(enum.Enum):
    NONE = "none"
    #: standard perturbation observer (19) on the fine stage's own state (y2, ẏ2)
    PO = "po"


@dataclass(frozen=True)
class FineStageGains:
    """Fine-stage law u2 = K_P2·e* + K_D2·ė* (− ψ̂2). See the module doc for the choice."""

    k_p: float = 1250.0
    k_d: float = 6.8
    u_max_v: float = 1.3
    compensation: FineCompensation = FineCompensation.NONE
    q_gain: float = 0.15
    q_pole: float = 0.85
    velocity_filter_w: float = 0.3

    def __post_init__(self) -> None:
        check_loop_gains(self)
        check(isinstance(self.compensation, FineCompensation), "compensation", "must be a FineCompensation")


@dataclass(frozen=True)
class NmcGains:
    """Null-motion PD (34) τ_o = −k_P·y2 − k_D·ẏ2; ``enabled=False`` turns NMC off."""

    enabled: bool = False
    k_p: float = 2000.0  #: V/m of fine displacement
    k_d: float = 40.0  #: V/(m/s)

    def __post_init__(self) -> None:
        check(isinstance(self.enabled, bool), "enabled", f"must be true or false, got {self.enabled!r}")
        for name in ("k_p", "k_d"):
            v = getattr(self, name)
            check(finite(v) and v >= 0.0, name, f"must be a finite number >= 0, got {v!r}")


class NullMotionController:
    """(33)–(34): the null-motion inputs (n1, n2) from the fine stage's position and velocity.

    ``inertia_coarse`` and ``inertia_fine`` are the stages' H1, H2 = 1/b [V/(m/s²)] of their nominal models."""

    def __init__(self, gains: NmcGains, inertia_coarse: float, inertia_fine: float) -> None:
        check(finite(inertia_coarse) and inertia_coarse > 0.0, "inertia_coarse", f"must be > 0, got {inertia_coarse}")
        check(finite(inertia_fine) and inertia_fine > 0.0, "inertia_fine", f"must be > 0, got {inertia_fine}")
        self.gains = gains
        self.c1 = -inertia_coarse / (inertia_coarse + inertia_fine)
        self.c2 = inertia_fine / (inertia_coarse + inertia_fine)

    def step(self, y2: Signal, y2_dot: Signal) -> tuple[Signal, Signal]:
        if not self.gains.enabled:
            return 0.0 * y2, 0.0 * y2
        tau_o = -self.gains.k_p * y2 - self.gains.k_d * y2_dot
        return self.c1 * tau_o, self.c2 * tau_o


# --------------------------------------------------------------------------- fine stage


class FineController:
    """Fine stage: PD on the clipped end-point error e* (29), optional PO (19) on its own state.

    Delay-aware with a non-ideal ``timing`` (as the coarse law, :mod:`rmtc_hil.core.predictor`):
    :meth:`observe` predicts the fine state to where this step's command takes effect, and the
    clip (29), the PD and the null-motion control use the prediction."""

    def __init__(self, model: NominalModel, gains: FineStageGains, range_m: float,
                 error_rate: ErrorRateMode = ErrorRateMode.FILTERED_DIFFERENCE, *,
                 input_delay_samples: int = 0, timing: DriveTiming | None = None,
                 delay_compensation: bool = True) -> None:
        check(finite(range_m) and range_m > 0.0, "range_m", f"must be > 0, got {range_m}")
        self.model = model
        self.gains = gains
        self.range_m = float(range_m)
        self.rate_mode = error_rate
        self.timing = timing if timing is not None else DriveTiming(input_delay_samples=input_delay_samples)
        self.velocity = VelocityFilter(model.period_s, gains.velocity_filter_w)
        self.error_filter = VelocityFilter(model.period_s, gains.velocity_filter_w)
        self.predictor = make_predictor(model, self.timing, delay_compensation, gains.velocity_filter_w)
        self.compensator = (
            PerturbationCompensator(model, gains.q_gain, gains.q_pole, feedforward=False,
                                    input_delay_samples=self.timing.input_delay_samples)
            if gains.compensation is FineCompensation.PO else None
        )
        self.out = ControlOutput()
        self.e_star: Signal = 0.0
        self.y_hat: Signal = 0.0  #: the fine position the law acts on (predicted, or measured)
        self.v_hat: Signal = 0.0
        self.ops = ops_for(0.0)
        self.reset(0.0)

    def reset(self, position_m: Signal = 0.0) -> None:
        self.ops = ops_for(position_m)
        z = zeros_like(position_m)
        self.velocity.reset(position_m * 1.0, z)
        self.error_filter.reset(z, z)
        if self.compensator is not None:
            self.compensator.reset(position_m)
        if self.predictor is not None:
            self.predictor.reset(z)
        o = self.out
        o.u_v = o.u_feedback_v = o.psi_hat_v = o.u_ff_v = o.u_nmc_v = z
        o.error_m = o.error_rate_mps = o.velocity_mps = z
        self.e_star = z
        self.y_hat = position_m * 1.0
        self.v_hat = z

    def observe(self, y2_measured: Signal) -> tuple[Signal, Signal]:
        """Step the velocity filter (39) and the observer with y2(k) (once per sample, before
        :meth:`step`); returns the fine (position, velocity) the law acts on: the measurement, or
        with a delaying timing the prediction to where this step's command takes effect."""
        v = self.velocity.step(y2_measured)
        self.out.velocity_mps = v
        pred = self.predictor
        u_prev = pred.begin() if pred is not None else None
        comp = self.compensator
        psi: Signal = 0.0
        if comp is not None:
            psi = comp.estimate(y2_measured, v, 0.0, 0.0, u_prev)
            self.out.psi_hat_v = psi
        if pred is None:
            self.y_hat, self.v_hat = y2_measured, v
        else:
            self.y_hat, self.v_hat = pred.predict(y2_measured, v, psi, u_prev)
        return self.y_hat, self.v_hat

    def step(self, y2_measured: Signal, e_end: Signal, e_end_rate_ref: Signal, extra_v: Signal = 0.0) -> ControlOutput:
        """End-point error e = e1 − y2 (with the fine position of :meth:`observe`);
        ``e_end_rate_ref`` = ė1 − ẏ2 for the REFERENCE_MINUS_ESTIMATE mode."""
        g = self.gains
        ops = self.ops
        r = self.range_m
        y2 = self.y_hat
        e_star = ops.clip(e_end, -r - y2, r - y2)
        # predicted: ė* from the predicted rates (as the coarse law, the filter's lag is compensated)
        filtered = self.rate_mode is ErrorRateMode.FILTERED_DIFFERENCE and self.predictor is None
        edot = self.error_filter.step(e_star) if filtered else e_end_rate_ref
        mu = g.k_p * e_star + g.k_d * edot
        u = mu + extra_v
        o = self.out
        comp = self.compensator
        if comp is not None:
            u = u - o.psi_hat_v
        o.finish(saturate(ops, u, g.u_max_v, comp, self.predictor), mu, extra_v, e_star, edot)
        self.e_star = e_star
        return o

    def record_sent(self, u_sent: Signal) -> None:
        """The command actually sent this step (after the supervisor): see TrackingController."""
        record_sent(self.predictor, self.compensator, u_sent)


class DualOutput:
    """One dual-stage step: the stage outputs (their ``u_v`` are the applied u1, u2) and the
    null-motion inputs (already included in u1, u2)."""

    __slots__ = ("coarse", "e_end_m", "fine", "n1_v", "n2_v")

    def __init__(self, coarse: ControlOutput, fine: ControlOutput) -> None:
        self.coarse = coarse
        self.fine = fine
        self.n1_v: Signal = 0.0
        self.n2_v: Signal = 0.0
        self.e_end_m: Signal = 0.0

    @property
    def u1_v(self) -> Signal:
        return self.coarse.u_v

    @property
    def u2_v(self) -> Signal:
        return self.fine.u_v


class DualStageController:
    """Fig. 6: coarse tracking law + fine end-point corrector (28)–(29) + optional NMC (33)–(34)."""

    def __init__(self, coarse: TrackingController, fine: FineController, nmc: NullMotionController) -> None:
        check(not coarse.kind.is_ptos, "coarse", "the coarse stage needs a tracking law (not PTOS)")
        self.coarse = coarse
        self.fine = fine
        self.nmc = nmc
        self.out = DualOutput(coarse.out, fine.out)

    @classmethod
    def build(cls, *, coarse_kind: ControllerKind, coarse_model: NominalModel, fine_model: NominalModel,
              range_m: float, coarse_gains: object = None, fine_gains: FineStageGains | None = None,
              nmc: NmcGains | None = None, input_delay_samples: int = 0,
              timing: DriveTiming | None = None) -> DualStageController:
        """Both stages designed for the same drive ``timing`` (None: a whole-period delay of
        ``input_delay_samples``); the coarse gains' ``delay_compensation`` switches both."""
        from rmtc_hil.core.controllers import ControllerGains

        cg = coarse_gains if isinstance(coarse_gains, ControllerGains) else ControllerGains()
        fg = fine_gains if fine_gains is not None else FineStageGains()
        tm = timing if timing is not None else DriveTiming(input_delay_samples=input_delay_samples)
        coarse = TrackingController(coarse_kind, coarse_model, cg, timing=tm)
        fine = FineController(fine_model, fg, range_m, cg.error_rate, timing=tm,
                              delay_compensation=cg.delay_compensation)
        inertia_coarse, inertia_fine = 1.0 / coarse_model.b, 1.0 / fine_model.b  # H1, H2 of (33)
        return cls(coarse, fine, NullMotionController(nmc if nmc is not None else NmcGains(), inertia_coarse,
                                                      inertia_fine))

    def record_sent(self, u1_sent: Signal, u2_sent: Signal) -> None:
        """The commands actually sent this step (after the supervisor's clamps)."""
        self.coarse.record_sent(u1_sent)
        self.fine.record_sent(u2_sent)

    def reset(self, coarse_position_m: Signal, fine_position_m: Signal = 0.0) -> None:
        self.coarse.reset(coarse_position_m)
        self.fine.reset(fine_position_m + 0.0 * coarse_position_m)

    @property
    def reference_offsets_s(self) -> tuple[float, float]:
        return self.coarse.reference_offsets_s

    def step(self, k: int, y1_measured: Signal, y2_measured: Signal, ref: ReferenceSample) -> DualOutput:
        y2, v2 = self.fine.observe(y2_measured)
        n1, n2 = self.nmc.step(y2, v2)
        c = self.coarse.step(k, y1_measured, ref, n1)
        e_end = c.error_m - y2
        self.fine.step(y2_measured, e_end, c.error_rate_mps - v2, n2)
        o = self.out
        o.n1_v = n1
        o.n2_v = n2
        o.e_end_m = e_end
        return o

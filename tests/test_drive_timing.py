"""Real drive timing (issue 9): the shared timing model, the delay-aware laws, the loop analysis, the
design rule, the emulator's presets, and the issue's figures (worst of 20 seeds, ±10 µm band)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import numpy as np
import pytest

from rmtc_hil.core import sim
from rmtc_hil.core.analysis import _Harness, _linearise, analyse
from rmtc_hil.core.controllers import ControllerGains, ControllerKind, NominalModel, TrackingController
from rmtc_hil.core.design import (
    MIN_GAIN_MARGIN_DB,
    MIN_PHASE_MARGIN_DEG,
    NOISE_FRACTION,
    _acceptable,
    _stage,
    design_dual,
    design_single,
)
from rmtc_hil.core.dual import NmcGains
from rmtc_hil.core.plant import MassDamperPlant, StageParams
from rmtc_hil.core.predictor import AugmentedModel, DelayPredictor
from rmtc_hil.core.timing import (
    DriveTiming,
    DriveTimingModel,
    EncoderClock,
    TimingPreset,
    advance_period,
    preset,
)

T = 1e-3
PAPER = StageParams(10.0, 5.0)
CIA = preset("cia402-sync")
ODRIVE = preset("odrive-async")
SEEDS = 20


# --------------------------------------------------------------------------- the timing model


def _run_open_loop(tm: DriveTiming, commands: list[float], extra: list[float] | None = None
                   ) -> tuple[list[float], MassDamperPlant]:
    """Positions at each encoder sample of a frictionless paper plant driven through ``tm``."""
    p = MassDamperPlant(PAPER)
    act = DriveTimingModel(tm, T)
    samples: list[float] = []

    def step(us: list[float], t0: float, dt: float) -> None:
        p.step(us[0], dt)

    for u in commands:
        act.push(u)
        advance_period([act], step, lambda _i: samples.append(p.position_m), T, extra or [])
    return samples, p


def test_presets_and_validation() -> None:
    assert preset("ideal").is_ideal and not CIA.is_ideal
    assert (CIA.input_delay_samples, CIA.torque_lag_s, CIA.encoder_clock) == (1, 0.2e-3, EncoderClock.SYNC)
    assert ODRIVE.input_delay_samples == 0 and ODRIVE.encoder_clock is EncoderClock.DRIVE
    assert ODRIVE.encoder_drift_ppm == 50.0
    with pytest.raises(ValueError, match=r"unknown drive timing 'fast'.*cia402-sync"):
        preset("fast")
    for bad, key in ((dict(input_delay_samples=-1), "input_delay_samples"),
                     (dict(input_delay_fraction=1.0), "input_delay_fraction"),
                     (dict(torque_lag_s=math.nan), "torque_lag_s"),
                     (dict(encoder_jitter_s=0.01), "encoder_jitter_s")):
        with pytest.raises(ValueError, match=rf"^{key}:"):
            DriveTiming(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^encoder_phase_s: expected < the encoder period"):
        DriveTimingModel(DriveTiming(encoder_clock=EncoderClock.DRIVE, encoder_phase_s=2e-3), T)


def test_ideal_timing_is_one_plant_step_bit_for_bit() -> None:
    cmds = [0.3, -0.2, 0.5, 0.0, 1.0]
    got, _ = _run_open_loop(preset("ideal"), cmds)
    p = MassDamperPlant(PAPER)
    want = []
    for u in cmds:
        p.step(u, T)
        want.append(p.position_m)
    assert got == want


def test_whole_and_fractional_delay_shift_the_input() -> None:
    cmds = [1.0] + [0.0] * 5
    ideal, _ = _run_open_loop(preset("ideal"), cmds)
    d1, _ = _run_open_loop(DriveTiming(input_delay_samples=1), cmds)
    assert d1[0] == 0.0 and d1[1] == pytest.approx(ideal[0], abs=1e-18)  # the same pulse, one period later
    d2, _ = _run_open_loop(DriveTiming(input_delay_samples=2), cmds)
    assert d2[:2] == [0.0, 0.0] and d2[2] == pytest.approx(ideal[0], abs=1e-18)
    # fraction f: the unit pulse acts over [fT, T + fT): after one period the plant moved as under a
    # shorter pulse of (1 − f)T from rest
    f = 0.3
    frac, _ = _run_open_loop(DriveTiming(input_delay_fraction=f), [1.0])
    q = MassDamperPlant(PAPER)
    q.step(1.0, (1 - f) * T)
    assert frac[0] == pytest.approx(q.position_m, rel=1e-12)


def test_torque_lag_is_a_first_order_current_loop() -> None:
    tau = 0.4e-3
    act = DriveTimingModel(DriveTiming(torque_lag_s=tau), T)
    act.push(1.0)
    means = []
    grid = [0.0, *sorted(act.breakpoints()), T]
    for t0, t1 in itertools.pairwise(grid):
        means.append((act.take_input(t0, t1), t1 - t0))
    # the integral of z over the period equals the exact one of 1 − e^(−t/τ)
    integral = sum(m * h for m, h in means)
    assert integral == pytest.approx(T - tau * (1 - math.exp(-T / tau)), rel=1e-12)
    assert act.z == pytest.approx(1 - math.exp(-T / tau), rel=1e-12)


def test_drive_clock_samples_drift_through_the_period() -> None:
    """A drive clock 1 % slow: one period in a hundred has no new sample (the master sees a stale one)."""
    tm = DriveTiming(encoder_clock=EncoderClock.DRIVE, encoder_drift_ppm=1e4, encoder_phase_s=0.2e-3)
    act = DriveTimingModel(tm, T)
    counts: list[int] = []

    def on_sample(_i: int) -> None:
        counts[-1] += 1

    for _ in range(300):
        act.push(0.0)
        counts.append(0)
        advance_period([act], lambda us, t0, dt: None, on_sample, T)
    assert set(counts) == {0, 1} and 2 <= counts.count(0) <= 4


def test_jitter_is_seeded_and_bounded() -> None:
    tm = DriveTiming(encoder_clock=EncoderClock.DRIVE, encoder_jitter_s=20e-6, encoder_phase_s=0.5e-3)

    def instants(seed: int) -> list[float]:
        """The drive's next sample instants, as each sample is taken."""
        act = DriveTimingModel(tm, T, rng=np.random.default_rng(seed))
        out = []
        for _ in range(50):
            assert act.sample_due(1e9)
            out.append(act._next_sample)
        return out

    a, b = instants(1), instants(1)
    assert a == b and instants(2) != a
    steps = np.diff(a)
    assert np.all(np.abs(steps - T) <= 0.25 * T) and np.std(steps) > 5e-6


# --------------------------------------------------------------------------- the predictor


@pytest.mark.parametrize("tm", [DriveTiming(input_delay_samples=1), DriveTiming(input_delay_samples=2),
                                DriveTiming(input_delay_samples=1, input_delay_fraction=0.4)],
                         ids=["d1", "d2", "d1+0.4"])
def test_prediction_is_exact_for_delays(tm: DriveTiming) -> None:
    """Fed the true state at the sample, the predictor gives the true state at t_k + L (pure delays:
    every command that acts within the horizon is already known)."""
    pr = DelayPredictor(AugmentedModel.build(10.0, 5.0, T, tm))
    p = MassDamperPlant(PAPER)
    act = DriveTimingModel(tm, T)
    rng = np.random.default_rng(3)
    cmds = rng.normal(0.0, 1.0, 200)
    preds: list[tuple[float, float, float]] = []
    y, v = 0.0, 0.0
    for k, u in enumerate(cmds):
        pr.begin()
        preds.append((k * T + pr.model.lead_s, *pr.predict(y, v, 0.0)))
        pr.record(float(u))
        act.push(float(u))
        advance_period([act], lambda us, t0, dt: p.step(us[0], dt), lambda _i: None, T)
        y, v = p.position_m, p.velocity_mps
    # replay on a fine grid and compare at the predicted instants
    q = MassDamperPlant(PAPER)
    act2 = DriveTimingModel(tm, T)
    truth: dict[int, tuple[float, float]] = {}
    for k, u in enumerate(cmds):
        act2.push(float(u))

        def step(us: list[float], t0: float, dt: float, k: int = k) -> None:
            q.step(us[0], dt)
            truth[round((k * T + t0 + dt) * 1e7)] = (q.position_m, q.velocity_mps)

        advance_period([act2], step, lambda _i: None, T, [j * T / 10 for j in range(1, 10)])
    errs = [(abs(truth[round(t * 1e7)][0] - yh), abs(truth[round(t * 1e7)][1] - vh))
            for t, yh, vh in preds[5:190]]
    scale = max(abs(x[0]) for x in truth.values())
    assert max(e[0] for e in errs) < 1e-12 * max(1.0, scale * 1e3)
    assert max(e[1] for e in errs) < 1e-9


def test_ideal_timing_bypasses_the_predictor() -> None:
    m = NominalModel.of(10.0, 5.0, T)
    law = TrackingController(ControllerKind.RMTC_FF, m, timing=preset("ideal"))
    assert law.predictor is None and law.reference_offsets_s == (0.0, 0.0)
    aware = TrackingController(ControllerKind.RMTC_FF, m, timing=CIA)
    assert aware.predictor is not None
    assert aware.reference_offsets_s == pytest.approx((1.2e-3, 0.0))


# --------------------------------------------------------------------------- the analysis


def _law(kind: ControllerKind, tm: DriveTiming, **gains: Any) -> Any:
    m = NominalModel.of(10.0, 5.0, T)
    g = ControllerGains(**gains)
    return lambda: TrackingController(kind, m, g, timing=tm)


def test_linearisation_is_the_running_code() -> None:
    """A^k·x0 of the extracted matrices equals stepping the law and the plant from the same state."""
    make = _law(ControllerKind.RMTC_FF, CIA)
    a, b, c = _linearise(make, [PAPER], CIA)
    a_cl = a + b @ c
    h = _Harness(make(), [PAPER], CIA, 1)
    n_all = len(h.slots)
    assert a_cl.shape[0] <= n_all
    # perturb the plant position by 1 nm and compare 60 steps of the output u
    h2 = _Harness(make(), [PAPER], CIA, 1)
    x0 = np.zeros((n_all, 1))
    x0[0, 0] = 1e-9
    h2.load(x0)
    u_run = [float(h2.period(None)[0][0]) for _ in range(60)]
    # the same through the (reduced) matrices: position is state 0 in both
    x = np.zeros(a_cl.shape[0])
    x[0] = 1e-9
    u_lin = []
    for _ in range(60):
        u_lin.append(float(c[0] @ x))
        x = a_cl @ x
    assert np.allclose(u_run, u_lin, rtol=1e-6, atol=1e-15)


def test_poles_say_which_law_limit_cycles() -> None:
    unaware = analyse(_law(ControllerKind.RMTC_FF, CIA, delay_compensation=False), [PAPER], CIA)
    aware = analyse(_law(ControllerKind.RMTC_FF, CIA), [PAPER], CIA)
    assert not unaware.stable and unaware.spectral_radius > 1.02
    assert aware.stable and aware.spectral_radius < 0.96
    # and the simulator agrees (noise-free, frictionless): the unaware law sits in a saturated limit
    # cycle of tens of µm a second after the move; the aware one's error has died out
    for gains, cycles in ((ControllerGains(delay_compensation=False), True), (ControllerGains(), False)):
        sc = sim.paper_case(1, ControllerKind.RMTC_FF, gains=gains, sensor=sim.Sensor(0.0),
                            settings=sim.SimSettings(duration_s=1.5, drive_timing=TimingPreset.CIA402_SYNC))
        r = sim.run(sc)
        e, u = np.abs(r.series["e"][1300:]), np.abs(r.series["u"][1300:])
        if cycles:
            assert e.max() > 10e-6 and u.max() == pytest.approx(1.3)
        else:
            assert e.max() < 1e-9 and u.max() < 1e-3


def test_delay_margin_predicts_the_delay_that_breaks_the_loop() -> None:
    """The law designed for the ideal timing, on drives with extra (unknown) fractional delay: stable
    just below its delay margin, unstable just above."""
    ideal = preset("ideal")
    an = analyse(_law(ControllerKind.RMTC_FF, ideal), [PAPER], ideal)
    dm = an.margins[0].delay_margin_s
    assert an.stable and dm is not None and 0.2e-3 < dm < 0.9e-3
    below = DriveTiming(input_delay_fraction=0.85 * dm / T)
    above = DriveTiming(input_delay_fraction=1.15 * dm / T)
    assert analyse(_law(ControllerKind.RMTC_FF, ideal), [PAPER], ideal, plant_timing=below).stable
    assert not analyse(_law(ControllerKind.RMTC_FF, ideal), [PAPER], ideal, plant_timing=above).stable


# --------------------------------------------------------------------------- the design rule


def test_design_rule_on_the_paper_plant() -> None:
    d = design_single(ControllerKind.RMTC_FF, 10.0, 5.0, T, CIA)
    assert d.coarse.omega_rad_s == pytest.approx(300.0)
    g = d.coarse_gains
    assert (g.k_p, g.k_d) == pytest.approx((300.0**2 / 5.0, (600.0 - 10.0) / 5.0))
    assert g.q_gain + g.q_pole == pytest.approx(1.0) and g.q_pole == pytest.approx(math.exp(-0.75 * 0.3))
    m = d.analysis.margins[0]
    assert d.analysis.stable and m.phase_margin_deg is not None and m.gain_margin_db is not None
    assert m.phase_margin_deg >= MIN_PHASE_MARGIN_DEG and m.gain_margin_db >= MIN_GAIN_MARGIN_DB
    # more delay: a lower bandwidth
    d2 = design_single(ControllerKind.RMTC_FF, 10.0, 5.0, T, CIA.with_delay_samples(2))
    assert d2.coarse.omega_rad_s < d.coarse.omega_rad_s


def test_design_rule_noise_budget() -> None:
    noisy = design_single(ControllerKind.RMTC_FF, 10.0, 5.0, T, CIA, noise_std_m=20e-6)
    quiet = design_single(ControllerKind.RMTC_FF, 10.0, 5.0, T, CIA)
    assert noisy.coarse.omega_rad_s < quiet.coarse.omega_rad_s
    assert noisy.coarse.noise_u_v <= NOISE_FRACTION * noisy.coarse_gains.u_max_v
    with pytest.raises(ValueError, match=r"tracking laws, not ptos"):
        design_single(ControllerKind.PTOS, 10.0, 5.0, T, CIA)


# --------------------------------------------------------------------------- the figures


def _worst(sc: sim.Scenario) -> tuple[float | None, sim.SeedStats]:
    ss = sim.run_seeds(sc, SEEDS)
    st = ss["settle_time_s"]
    return (None if st.count < SEEDS else st.max / ss["t_f"].mean), ss


def _single(case: int, kind: ControllerKind, tm: DriveTiming, hold_s: float = 2.0) -> sim.SingleStageScenario:
    g = design_single(kind, 10.0, 5.0, T, tm).coarse_gains
    return sim.paper_case(case, kind, gains=g, settings=sim.SimSettings(duration_s=0.8 + hold_s, timing=tm))


def _no_limit_cycle(ss: sim.SeedStats) -> None:
    """Final error ≤ 5 µm and no growing oscillation over the 2 s hold (last 0.5 s vs the one before)."""
    assert ss["final_error_m"].max <= 5e-6
    for r in ss.results:
        e = np.abs(r.series["y"] - r.trajectory.target)
        n = len(e)
        assert e[n - 500:].max() <= max(1.2 * e[n - 1000:n - 500].max(), 6e-6)


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_rmtc_ff_at_one_period_of_delay(case: int) -> None:
    worst, ss = _worst(_single(case, ControllerKind.RMTC_FF, CIA))
    assert worst is not None and worst <= (1.03 if case < 4 else 1.10), worst
    _no_limit_cycle(ss)


@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("tm", [CIA.with_delay_samples(2), ODRIVE], ids=["2-periods", "odrive-async"])
def test_rmtc_ff_at_two_periods_and_on_odrive(case: int, tm: DriveTiming) -> None:
    worst, ss = _worst(_single(case, ControllerKind.RMTC_FF, tm))
    assert worst is not None and worst <= 1.10, worst
    _no_limit_cycle(ss)


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_the_papers_law_made_delay_aware_settles(case: int) -> None:
    """rmtc (the paper's law, no feed-forward) at one period, rule gains: every seed settles in ±10 µm,
    case 4's 0.2 V at 40 rad/s included (the rule's second-order Q: measured 1.053–1.056 t_f)."""
    worst, ss = _worst(_single(case, ControllerKind.RMTC, CIA))
    assert worst is not None and worst <= 1.10, worst
    _no_limit_cycle(ss)


def test_the_second_order_q_is_what_settles_case4() -> None:
    """The rule picks q_order 2 for rmtc at one period: with the paper's first-order Q the best
    bandwidth that keeps the margins is 215 rad/s, and there case 4 leaves 10–12 µm (seeds that never
    settle)."""
    d = design_single(ControllerKind.RMTC, 10.0, 5.0, T, CIA)
    assert d.coarse_gains.q_order == 2 and d.coarse.omega_rad_s == pytest.approx(300.0)

    def gains(omega: float, order: int) -> dict[str, Any]:
        st = _stage(omega, 10.0, 5.0, T, 0.3, 1e-6, order)
        return {"k_p": st.k_p, "k_d": st.k_d, "q_gain": st.q_gain, "q_pole": st.q_pole, "q_order": order}

    best1 = next(om for om in (300.0 * 0.92**j for j in range(20))
                 if _acceptable(analyse(_law(ControllerKind.RMTC, CIA, **gains(om, 1)), [PAPER], CIA)))
    assert best1 == pytest.approx(300.0 * 0.92**4)  # 215 rad/s
    sc = sim.paper_case(4, ControllerKind.RMTC, gains=ControllerGains(**gains(best1, 1)),
                        settings=sim.SimSettings(duration_s=2.8, timing=CIA))
    worst1, ss1 = _worst(sc)
    residual = max(float(np.abs(r.series["y"][-1000:] - 0.1).max()) for r in ss1.results)
    assert worst1 is None and residual > 10e-6, (worst1, residual)


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_no_limit_cycle_at_any_delay(delay: int) -> None:
    tm = CIA.with_delay_samples(delay)
    for case in (1, 3):
        _, ss = _worst(_single(case, ControllerKind.RMTC_FF, tm))
        _no_limit_cycle(ss)


def test_the_delay_unaware_law_fails_where_the_aware_one_settles() -> None:
    """The regression this issue is about: today's law (only the observers shifted) at one period."""
    sc = sim.paper_case(1, ControllerKind.RMTC_FF, gains=ControllerGains(delay_compensation=False),
                        settings=sim.SimSettings(duration_s=0.8, drive_timing=TimingPreset.CIA402_SYNC))
    worst, _ = _worst(sc)
    assert worst is None


def test_dual_stage_at_one_period_with_nmc() -> None:
    d = design_dual(ControllerKind.RMTC_FF, (10.0, 5.0), (10.0, 50.0), T, CIA, 0.5e-3, nmc=NmcGains(enabled=True))
    runs = {}
    for nmc in (False, True):
        sc = sim.paper_dual_case3(nmc, coarse_controller=ControllerKind.RMTC_FF, coarse_gains=d.coarse_gains,
                                  fine_gains=d.fine_gains, settings=sim.SimSettings(duration_s=2.5, timing=CIA))
        runs[nmc] = _worst(sc)
    worst, ss = runs[True]
    assert worst is not None and worst <= 1.05, worst
    assert runs[False][0] is not None and runs[False][0] <= 1.05
    cut = 1.0 - ss["fine_stroke_max_m"].max / runs[False][1]["fine_stroke_max_m"].max
    assert cut >= 0.20, cut
    assert ss["fine_limit_hits"].max == 0


def test_another_plant_with_the_design_rule() -> None:
    """a = 5, b = 20, D = 37 mm, 0.08 V Coulomb friction, one period of delay: ≤ 1.05 t_f."""
    g = design_single(ControllerKind.RMTC_FF, 5.0, 20.0, T, CIA).coarse_gains
    sc = sim.SingleStageScenario(plant=StageParams(5.0, 20.0, 0.08, 0.08), nominal=sim.Nominal(5.0, 20.0),
                                 distance_m=0.037, controller=ControllerKind.RMTC_FF, gains=g,
                                 settings=sim.SimSettings(duration_s=2.5, timing=CIA))
    worst, ss = _worst(sc)
    assert worst is not None and worst <= 1.05, worst
    _no_limit_cycle(ss)


def test_simulator_reports_the_timing() -> None:
    sc = dataclasses.replace(sim.paper_case(1), settings=sim.SimSettings(drive_timing=TimingPreset.ODRIVE_ASYNC,
                                                                         duration_s=0.05))
    r = sim.run(sc)
    assert r.modes["drive_timing"] == "odrive-async" and r.modes["delay_aware"] is True
    assert r.modes["input_delay_samples"] == 0

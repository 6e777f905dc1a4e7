"""``reproduce`` section 6, "with drive delay": cases 1–4 on the drive timings of real drives.

For each timing (0 periods = the paper's ideal drive, 1 period = ``cia402-sync``, 2 periods, and
``odrive-async``) and each case, the worst settle time over the seeds of:

- the paper's law (``rmtc``) with the paper's gains as it was before (delay-unaware: only the
  observers' u(k−1) shifted by the whole-period delay);
- the paper's law made delay-aware, with the design rule's gains for that timing;
- PTOS with the printed set (the paper's baseline; a regulator, delay-unaware);
- ours (``rmtc-ff``) delay-unaware with the paper's gains (the daemon's law before issue 9);
- ours delay-aware with the design rule's gains.

Plus the closed-loop poles and margins of each delay-aware design and of the delay-unaware law, so
the text can say, from computed numbers, why the delay-unaware law fails. Every number in the
rendered section comes from this run.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from dataclasses import dataclass

from rmtc_hil.core.analysis import LoopAnalysis
from rmtc_hil.core.controllers import ControllerGains, q_text, velocity_filter_lag_s
from rmtc_hil.core.controllers import ControllerKind as K
from rmtc_hil.core.design import RULE_TEXT, analyse_scenario, design_single
from rmtc_hil.core.sim import Disturbance, SeedStats, SimSettings, paper_case, run_batch, seed_stats
from rmtc_hil.core.timing import DriveTiming, preset

CASES = (1, 2, 3, 4)
DURATION_S = 1.0


def timings() -> list[tuple[str, DriveTiming]]:
    """The section's drive timings, each with its label: 0, 1 and 2 periods of delay, and ``odrive-async``."""
    cia = preset("cia402-sync")
    return [("0 periods (ideal)", preset("ideal")), ("1 period (cia402-sync)", cia),
            ("2 periods (cia402-sync, d = 2)", cia.with_delay_samples(2)), ("odrive-async", preset("odrive-async"))]


@dataclass(frozen=True)
class Law:
    """One law of the section: its label, controller kind, and whether it is the delay-aware design."""

    label: str
    kind: K
    aware: bool  #: delay-aware with the rule's gains (else the paper's gains, delay-unaware)


LAWS = (
    Law("paper's law (rmtc), paper gains, delay-unaware", K.RMTC, False),
    Law("paper's law (rmtc), delay-aware, rule gains", K.RMTC, True),
    Law("PTOS, printed set", K.PTOS, False),
    Law("ours (rmtc-ff), paper gains, delay-unaware", K.RMTC_FF, False),
    Law("ours (rmtc-ff), delay-aware, rule gains", K.RMTC_FF, True),
)


@dataclass
class DelayData:
    """Everything the section is rendered from: the seeds, per-case statistics, loop analyses, gains."""

    seeds: tuple[int, ...]
    #: (law index, timing index, case) -> statistics
    stats: dict[tuple[int, int, int], SeedStats]
    #: (law index, timing index) -> the analysis of that law's loop (None: PTOS)
    analysis: dict[tuple[int, int], LoopAnalysis | None]
    gains: dict[tuple[int, int], ControllerGains]


def _gains(law: Law, tm: DriveTiming) -> ControllerGains:
    if law.aware:
        return design_single(law.kind, 10.0, 5.0, 1e-3, tm).coarse_gains
    return ControllerGains(delay_compensation=False)


def delay_data(seeds: Sequence[int]) -> DelayData:
    """Simulate every law of :data:`LAWS` on every timing and paper case 1–4 over ``seeds`` (CPU-bound:
    many closed-loop runs), and analyse each law's loop on case 1."""
    stats: dict[tuple[int, int, int], SeedStats] = {}
    analysis: dict[tuple[int, int], LoopAnalysis | None] = {}
    gains: dict[tuple[int, int], ControllerGains] = {}
    for li, law in enumerate(LAWS):
        for ti, (_label, tm) in enumerate(timings()):
            g = _gains(law, tm)
            gains[(li, ti)] = g
            settings = SimSettings(duration_s=DURATION_S, timing=tm)
            for case in CASES:
                sc = paper_case(case, law.kind, gains=g, settings=settings)
                stats[(li, ti, case)] = seed_stats(run_batch(sc, seeds))
            analysis[(li, ti)] = analyse_scenario(paper_case(1, law.kind, gains=g, settings=settings))
    return DelayData(tuple(seeds), stats, analysis, gains)


def _cell(s: SeedStats) -> str:
    st = s["settle_time_s"]
    n = len(s.seeds)
    tf = s["t_f"].mean
    if st.count < n:
        worst = s["final_error_m"].max * 1e6
        return (f"never ({st.count}/{n} settle, final ≤ {worst:.1f} µm)" if st.count
                else f"never (final ≤ {worst:.1f} µm)")
    return f"{st.max / tf:.3f}"


def _margin_text(an: LoopAnalysis | None) -> str:
    if an is None:
        return "(nonlinear regulator: not analysed)"
    if not an.stable:
        return f"**unstable**, max \\|z\\| = {an.spectral_radius:.4f}"
    m = an.margins[0]
    gm = "∞" if m.gain_margin_db is None else f"{m.gain_margin_db:.1f} dB"
    pm = "n/a" if m.phase_margin_deg is None else f"{m.phase_margin_deg:.0f}°"
    dm = "n/a" if m.delay_margin_s is None else f"{m.delay_margin_s * 1e3:.2f} ms"
    return f"stable, max \\|z\\| = {an.spectral_radius:.4f}; GM {gm}, PM {pm}, delay margin {dm}"


RESIDUAL_WINDOW_S = 0.3


def residual_m(s: SeedStats) -> float:
    """max |y − target| over the last RESIDUAL_WINDOW_S of every run (the residual oscillation)."""
    worst = 0.0
    for r in s.results:
        t = r.series["t"]
        e = abs(r.series["y"][t >= t[-1] - RESIDUAL_WINDOW_S] - r.trajectory.target)
        worst = max(worst, float(e.max()))
    return worst


def _disturbance_text(dist: Disturbance) -> str:
    return f"{dist.sine_amplitude_v:g} V, {dist.sine_omega_rad_s:g} rad/s"


def render(d: DelayData) -> list[str]:
    """Markdown lines of section 6."""
    lines: list[str] = []
    add = lines.append
    n = len(d.seeds)
    tms = timings()
    period = SimSettings().period_s
    cia, od = preset("cia402-sync"), preset("odrive-async")
    enc_hz = 1.0 / (od.encoder_period_s or period)
    add("## 6. With drive delay")
    add("")
    add("Real drives are not the paper's ideal drive. A CiA 402 drive applies a synchronous RPDO at the *next* "
      "SYNC, one period after it was computed, through its current loop (`cia402-sync`: "
      f"{cia.input_delay_samples} period + a {cia.torque_lag_s * 1e3:g} ms "
      "first-order lag, encoder latched at SYNC, per-mille torque); an ODrive applies torque when it arrives "
      f"({od.input_delay_fraction * period * 1e3:g} ms into the cycle, current loop τ = {od.torque_lag_s * 1e3:g} ms) "
      f"but samples its encoder on its own {enc_hz / 1e3:g} kHz clock, so the "
      "position the master reads is 0 to T old (`odrive-async`: the phase here is "
      f"{od.encoder_phase_s / period:g} T, drift {od.encoder_drift_ppm:g} ppm). The "
      "same timing model drives the simulator and the emulator (rmtc_hil.core.timing).")
    add("")
    band_um = SimSettings().settle_band_m * 1e6
    add(f"Worst settle time to ±{band_um:g} µm over {n} seeds, as a multiple of t_f (\"never\": at least one seed "
      "does not "
      f"settle within the {DURATION_S:g} s run):")
    add("")
    for case in CASES:
        add(f"**Case {case}**")
        add("")
        header = ["law", *[label for label, _ in tms]]
        rows = [[law.label, *[_cell(d.stats[(li, ti, case)]) for ti in range(len(tms))]]
                for li, law in enumerate(LAWS)]
        add("| " + " | ".join(header) + " |")
        add("|" + "---|" * len(header))
        for r in rows:
            add("| " + " | ".join(r) + " |")
        add("")
    add("**The loops, on the nominal plant** (rmtc_hil.core.analysis: linearised from the running code):")
    add("")
    add("| law | timing | gains | closed loop |")
    add("|---|---|---|---|")
    for li, law in enumerate(LAWS):
        if law.kind is K.PTOS:
            continue
        for ti, (label, _tm) in enumerate(tms):
            g = d.gains[(li, ti)]
            gt = f"K_P = {g.k_p:.0f}, K_D = {g.k_d:.1f}, {q_text(g.q_gain, g.q_pole, g.q_order)}"
            add(f"| {law.label} | {label} | {gt} | {_margin_text(d.analysis[(li, ti)])} |")
    add("")
    unaware0 = d.analysis[(3, 0)]
    unaware1 = d.analysis[(3, 1)]
    paper0 = d.analysis[(0, 0)]
    dm0 = unaware0.margins[0].delay_margin_s if unaware0 is not None and unaware0.stable else None
    dmp = paper0.margins[0].delay_margin_s if paper0 is not None and paper0.stable else None
    add("**Why the delay-unaware law fails.** "
      + (f"At zero delay the paper's gains leave a delay margin of only {dm0 * 1e3:.2f} ms (ours) and "
         f"{dmp * 1e3:.2f} ms (the paper's law): " if dm0 is not None and dmp is not None else "")
      + "less than the one period a CiA 402 drive adds, before its current loop and the filter (39)'s own "
        f"≈{velocity_filter_lag_s(period, ControllerGains().velocity_filter_w) * 1e3:.2f} ms lag are counted. "
      + (f"With one period of delay the same law's loop is unstable (max |z| = {unaware1.spectral_radius:.3f}); "
         f"it saturates into a limit cycle around the target instead of settling (case 1: up to "
         f"{residual_m(d.stats[(3, 1, 1)]) * 1e6:.1f} µm over the last {RESIDUAL_WINDOW_S:g} s, worst seed)."
         if unaware1 is not None and not unaware1.stable else "")
      + " Shifting the observers' u(k−1) by the delay (what the daemon did before) keeps the compensation "
        "consistent but leaves the PD acting on a state that is more than a period old.")
    add("")
    add("**The delay-aware law** (rmtc_hil.core.predictor) predicts the state to the instant its command takes "
      "effect, from the commands already sent but not yet applied and the drive's lag state; it starts the "
      "prediction from the velocity at the sample instant (filter (39) advanced by its own lag along the model); "
      "the feed-forward leads by the same time; the observers compare with the input the drive actually "
      "applied over the last interval. On the nominal plant its loop is the undelayed one shifted in time. Its "
      f"gains come from the design rule: {RULE_TEXT}.")
    add("")
    s4 = d.stats[(1, 1, 4)]
    resid = residual_m(s4) * 1e6
    g4 = d.gains[(1, 1)]
    st4 = s4["settle_time_s"]
    if st4.count == len(s4.seeds):
        add(f"**Case 4 and the paper's law.** Made delay-aware, it settles case 4 at one period in every seed "
          f"(worst {st4.max / s4['t_f'].mean:.3f}·t_f; its error over the last {RESIDUAL_WINDOW_S:g} s stays within "
          f"{resid:.1f} µm). With the paper's first-order Q the rule reaches a lower bandwidth there and more of "
          f"the {_disturbance_text(paper_case(4).disturbance)} disturbance remains, at the band (docs/drive-timing.md "
          "has that run's figures; this report does not repeat it): the RPC's ψ̂_F difference feeds the command back "
          "through a high pass that costs gain margin. The rule's second-order Q "
          f"(q_order {g4.q_order}: {q_text(g4.q_gain, g4.q_pole, g4.q_order)}) rolls that feedback off and "
          "cancels the observer's own lag, so the loop reaches a higher bandwidth (docs/drive-timing.md).")
    else:
        add(f"**Not met**: the paper's law made delay-aware does not hold ±{band_um:g} µm in case 4 at one period "
          "of delay "
          f"({st4.count}/{len(s4.seeds)} seeds settle; its error over the last {RESIDUAL_WINDOW_S:g} s reaches "
          f"{resid:.1f} µm, worst seed).")
    add("")
    return lines


def results(d: DelayData) -> dict[str, object]:
    """The section's numbers as JSON-ready values for results.json: statistics per law/timing/case,
    analyses and gains."""
    out: dict[str, object] = {}
    for (li, ti, case), s in d.stats.items():
        out[f"{LAWS[li].kind.value}/{'aware' if LAWS[li].aware else 'unaware'}/{timings()[ti][0]}/case{case}"] = {
            "stats": s.as_dict(), "seeds": list(s.seeds)}
    out["analysis"] = {f"{LAWS[li].label} @ {timings()[ti][0]}": (a.as_dict() if a is not None else None)
                       for (li, ti), a in d.analysis.items()}
    out["gains"] = {f"{LAWS[li].label} @ {timings()[ti][0]}": {k: (v.value if isinstance(v, enum.Enum) else v)
                                                                for k, v in dataclasses.asdict(g).items()}
                    for (li, ti), g in d.gains.items()}
    return out

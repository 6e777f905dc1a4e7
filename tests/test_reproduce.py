"""``rmtc-hil reproduce``: the report, its figures and numbers; the Fig. 13-like loop; the committed copy."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rmtc_hil.app.report import (
    FIGURES,
    CasesData,
    Check,
    DualData,
    SmoothReference,
    TrackingSetup,
    cases_data,
    checks,
    dual_data,
    mtt_data,
    paper_law_error_scale_m,
    render_markdown,
    track_reference,
)
from rmtc_hil.cli import main
from rmtc_hil.core.controllers import ControllerGains, ControllerKind
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.sim import Disturbance, SeedStats, Sensor

os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")

REPO = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
NUMBER = re.compile(r"\d+\.\d+")
LINK = re.compile(r"!\[[^\]]*\]\(([^)]+)\)")


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reproduce") / "out"  # does not exist yet: reproduce creates it
    assert main(["reproduce", "--out", str(out), "--quick"]) == 0
    return out


def _tables(text: str) -> list[list[str]]:
    """Markdown tables as lists of data rows (header and separator dropped)."""
    tables: list[list[str]] = []
    cur: list[str] = []
    for line in text.splitlines():
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            tables.append(cur[2:])
            cur = []
    if cur:
        tables.append(cur[2:])
    return tables


def _check_report_dir(d: Path, *, quick: bool) -> str:
    report = d / "README.md"
    text = report.read_text(encoding="utf-8")
    links = LINK.findall(text)
    assert sorted(set(links)) == sorted(FIGURES.values())
    for name in links:
        assert not name.startswith("/") and "/" not in name and "\\" not in name  # relative, beside the report
        png = d / name
        assert png.read_bytes()[:8] == PNG, name
        assert png.stat().st_size > 20_000, name
    for heading in ("## 1. Minimum-time trajectory", "## 2. PTOS vs RMTC", "## 3. Dual stage",
                    "## 4. RPC (21) vs the perturbation observer", "## 5. Checks", "## 6. With drive delay"):
        assert heading in text
    assert ("Quick run" in text) is quick
    tables = _tables(text)
    assert len(tables) >= 10
    for rows in tables:
        assert rows, "a table without data rows"
        for row in rows:
            assert NUMBER.search(row), row  # every data row carries measured numbers
    return text


def test_quick_report_files_and_tables(quick_report: Path) -> None:
    text = _check_report_dir(quick_report, quick=True)
    assert "3 noise seeds (0…2)" in text
    # the paper's printed values and the two failing printed equations
    assert "| ÿ + 10ẏ = 5u | 0.2657 | 0.3315 |" in text
    assert "t_f = t_s = 0.2657 s" in text
    assert "81.76 mm" in text and "100.00 mm" in text
    # every law of Figs 8-10 in each of the four cases, modes stated
    for law in ("ptos (printed set)", "ptos-continuous", "rmtc (paper's law)", "rmtc-ff (our extension)"):
        assert text.count(f"| {law} |") >= 4, law
    for mode in ("filtered-difference", "reference-minus-estimate", "input delay", "σ = 1 µm"):
        assert mode in text
    assert "| dual, with NMC |" in text and "| coarse stage alone |" in text
    assert "| rmtc: RPC (21) |" in text and "| pd-po: PO (19) |" in text
    _check_delay_section(text)


def _check_delay_section(text: str) -> None:
    """Section 6: every law in each case's table, the delay-unaware law unstable at one period (from the
    analysis), the delay-aware rmtc-ff settling at one period in cases 1–3."""
    sec = text[text.index("## 6. With drive delay"):]
    for law in ("paper's law (rmtc), paper gains, delay-unaware", "paper's law (rmtc), delay-aware, rule gains",
                "PTOS, printed set", "ours (rmtc-ff), paper gains, delay-unaware",
                "ours (rmtc-ff), delay-aware, rule gains"):
        assert sec.count(f"| {law} |") >= 4, law
    assert "max \\|z\\| = 1.0" in sec and "**unstable**" in sec
    assert "Why the delay-unaware law fails" in sec and "{" not in sec
    for case in (1, 2, 3):
        block = sec[sec.index(f"**Case {case}**"):]
        row = next(line for line in block.splitlines() if line.startswith("| ours (rmtc-ff), delay-aware"))
        one_period = row.split("|")[3].strip()
        assert not one_period.startswith("never") and float(one_period) <= 1.03, row


def test_quick_results_json(quick_report: Path) -> None:
    res = json.loads((quick_report / "results.json").read_text(encoding="utf-8"))
    assert res["seeds"] == [0, 1, 2] and res["quick"] is True
    assert res["mtt"]["damped"]["t_s"] == pytest.approx(0.2657, abs=5e-5)
    assert res["mtt"]["damped"]["t_f"] == pytest.approx(0.3315, abs=5e-5)
    assert res["mtt"]["printed_13_t_f"] == res["mtt"]["damped"]["t_s"]
    assert res["mtt"]["printed_14_end_m"] == pytest.approx(0.08176, abs=5e-6)
    assert res["mtt"]["corrected_14_end_m"] == pytest.approx(0.1, abs=1e-12)
    assert set(res["cases"]) == {f"case{c}/{k}" for c in (1, 2, 3, 4)
                                 for k in ("ptos", "ptos-continuous", "rmtc", "rmtc-ff")}
    for entry in res["cases"].values():
        assert entry["seeds"] == [0, 1, 2]
        assert entry["modes"]["input_delay_samples"] == 0
    dual = res["dual"]
    assert dual["nmc"]["modes"]["nmc"] is True and dual["no_nmc"]["modes"]["nmc"] is False
    assert dual["stroke_cut"] == pytest.approx(
        1 - dual["nmc"]["stats"]["fine_stroke_max_m"]["max"] / dual["no_nmc"]["stats"]["fine_stroke_max_m"]["max"])
    assert set(res["rpc_vs_po"]) == {"pd", "pd-po", "rmtc", "rmtc-ff"}
    assert len(res["checks"]) == 15 and len({c["claim"] for c in res["checks"]}) == 15
    assert all(set(c) == {"claim", "measured", "ok", "basis"} for c in res["checks"])
    # ψ̂ reconstructs the case-3 Coulomb friction (−0.1 V on the input while moving forward)
    for law in ("rmtc", "rmtc-ff"):
        assert res["friction_psi_hat"][law]["cruise_mean_v"] == pytest.approx(-0.1, abs=0.02)


def test_reproduce_out_is_a_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x", encoding="utf-8")
    assert main(["reproduce", "--out", str(f), "--quick"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rmtc-hil reproduce: error: --out: ") and "\n" not in err


def test_committed_copy_is_a_full_run() -> None:
    d = REPO / "docs" / "reproduce"
    text = _check_report_dir(d, quick=False)
    assert "20 noise seeds (0…19)" in text
    res = json.loads((d / "results.json").read_text(encoding="utf-8"))
    assert res["seeds"] == list(range(20)) and res["quick"] is False
    _check_delay_section(text)


def test_mtt_printed_equations() -> None:
    m = mtt_data()
    assert m.printed_13_t_f == m.damped.t_s
    assert m.printed_14_end_m * 1e3 == pytest.approx(81.76, abs=0.005)
    assert m.corrected_14_end_m == pytest.approx(0.1, abs=1e-12)
    assert abs(m.corrected_15_end_mps) < 1e-12
    # the corrected deceleration arc is the trajectory's own
    y, _, _ = m.damped.sample(m.decel_t[:-1])
    np.testing.assert_allclose(m.decel_corrected_m[:-1], y, atol=1e-12)


# --------------------------------------------------------------------------- the Fig. 13-like loop

LINEAR = StageParams(10.0, 5.0)
QUIET = Sensor(noise_std_m=0.0)


def _setup(**kw: object) -> TrackingSetup:
    base = dict(plant=LINEAR, nominal_a=10.0, nominal_b=5.0, sensor=QUIET, duration_s=1.0,
                disturbance=Disturbance(), gains=ControllerGains(u_max_v=10.0))
    base.update(kw)
    return TrackingSetup(**base)  # type: ignore[arg-type]


def test_feed_forward_tracks_the_nominal_plant_exactly() -> None:
    """Plant = model, no noise, no disturbance: the model feed-forward alone moves the plant along the
    reference's ZOH-exact path, so the error is only the reference's inter-sample (non-ZOH) part."""
    run = track_reference(ControllerKind.RMTC_FF, _setup(), [0])
    e = run.y_d - run.y[:, 0]
    assert np.max(np.abs(e)) < 1e-6
    pd = track_reference(ControllerKind.PD, _setup(), [0])
    assert pd.max_abs_m.max is not None and pd.max_abs_m.max > 20e-6  # PD alone lags by ≈ u_d/K_P


@pytest.mark.parametrize("kind", [ControllerKind.PD_PO, ControllerKind.RMTC])
def test_matched_constant_disturbance_is_cancelled(kind: ControllerKind) -> None:
    """Hold at y_d = 0 under d = 0.5 V: PD leaves e = d/K_P; the observers drive it to zero."""
    setup = _setup(reference=SmoothReference(amplitude_m=0.0), disturbance=Disturbance(constant_v=0.5),
                   duration_s=2.0)
    pd = track_reference(ControllerKind.PD, setup, [0])
    k_p = setup.gains.k_p
    assert pd.y[-1, 0] == pytest.approx(0.5 / k_p, rel=1e-3)  # pushed forward, held back by the PD
    comp = track_reference(kind, setup, [0])
    assert abs(comp.y[-1, 0]) < 1e-9
    assert comp.rms_m.max is not None and comp.rms_m.max < 1e-3 * pd.rms_m.max  # type: ignore[operator]


def test_seeds_step_together_like_one_by_one() -> None:
    setup = _setup(plant=StageParams(10.0, 5.0, 0.1, 0.12), sensor=Sensor(noise_std_m=1e-6), duration_s=0.8,
                   disturbance=Disturbance(sine_amplitude_v=0.3, sine_omega_rad_s=20.0))
    both = track_reference(ControllerKind.RMTC, setup, [4, 9])
    alone = track_reference(ControllerKind.RMTC, setup, [9])
    np.testing.assert_allclose(both.y[:, 1], alone.y[:, 0], rtol=0, atol=1e-15)
    assert not np.allclose(both.y[:, 0], both.y[:, 1], rtol=0, atol=1e-9)  # different noise per seed


def test_track_reference_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"^kind: ptos is not a tracking law"):
        track_reference(ControllerKind.PTOS, _setup(), [0])
    with pytest.raises(ValueError, match=r"^duration_s: must exceed transient_s"):
        track_reference(ControllerKind.RMTC, _setup(duration_s=0.5), [0])
    with pytest.raises(ValueError, match=r"^seeds: "):
        track_reference(ControllerKind.RMTC, _setup(), [])


def test_failed_check_is_visible_in_the_report() -> None:
    """A target that is not met must be flagged, not hidden: render with one check forced to fail."""
    from rmtc_hil.app import report as rp

    rep = rp.build_report(1, tracking_setup=TrackingSetup(duration_s=0.6))
    rep.checks = [*rep.checks[:-1], Check("forced", "for the test", False, "the mean")]
    text = render_markdown(rep)
    assert "| forced | for the test | the mean | **NO** |" in text


# --------------------------------------------------------------------------- the verdicts follow the numbers

VERDICT_SEEDS = (0, 1)


@pytest.fixture(scope="module")
def verdict_data() -> tuple[CasesData, DualData]:
    return cases_data(VERDICT_SEEDS), dual_data(VERDICT_SEEDS)


def _bump(s: SeedStats, key: str, **fields: Any) -> SeedStats:
    """``s`` with the Stat under ``key`` changed: the same runs, other numbers."""
    stats = dict(s.stats)
    stats[key] = dataclasses.replace(stats[key], **fields)
    return dataclasses.replace(s, stats=stats)


def _rejudge(cases: CasesData, dual: DualData) -> list[bool]:
    """The 15 targets of section 5, judged here from the statistics with the thresholds the claims state
    (written independently of report.checks): rmtc-ff cases 1–4, the paper's law 1–4, PTOS 1–4, dual, NMC,
    stroke."""
    K = ControllerKind
    st = cases.stats
    out: list[bool] = []

    def worst(s: SeedStats) -> float | None:
        x = s["settle_time_s"]
        return x.max if x.count == len(s.seeds) else None

    for c in (1, 2, 3, 4):
        s = st[(c, K.RMTC_FF)]
        w = worst(s)
        out.append(w is not None and w <= (1.04 if c == 4 else 1.02) * s["t_f"].mean
                   and s["rms_tracking_error_m"].max <= 10e-6)
    for c in (1, 2, 3, 4):
        s = st[(c, K.RMTC)]
        scale = paper_law_error_scale_m(s)
        assert scale == pytest.approx(1.0 / 8100)  # 123.5 µm: |u_d| = 1 V, K_P = 8100 V/m
        rms, ov = s["rms_tracking_error_m"], s["overshoot_m"]
        out.append(0.85 * scale <= rms.min and rms.max <= 1.15 * scale and 0.85 * scale <= ov.min
                   and ov.max <= 1.15 * scale and s["final_error_m"].mean <= 5e-6)
    for c in (1, 2, 3, 4):
        p = st[(c, K.PTOS)]["settle_time_s"]
        if c in (3, 4):
            out.append(p.count == 0)
        else:
            w = worst(st[(c, K.RMTC_FF)])
            out.append(w is not None and (p.count == 0 or p.min > w + 0.1 * st[(c, K.RMTC_FF)]["t_f"].mean))
    tf = dual.no_nmc["t_f"].mean
    w = worst(dual.no_nmc)
    alone = dual.coarse_alone["settle_time_s"]
    out.append(w is not None and w <= 1.03 * tf and alone.min is not None and w < alone.min)
    w = worst(dual.nmc)
    out.append(w is not None and w <= 1.03 * tf)  # the worst seed, as without NMC: not the mean
    a = dual.no_nmc["fine_stroke_max_m"]
    b = dual.nmc["fine_stroke_max_m"]
    out.append(1 - b.max / a.max >= 0.2 and 1 - b.mean / a.mean >= 0.2
               and dual.nmc["fine_limit_hits"].max == 0)
    return out


def test_verdicts_are_the_numbers_judged(verdict_data: tuple[CasesData, DualData]) -> None:
    """Each 'met' is the claim's threshold applied to this run's statistics (not the count or keys of
    the list: forcing every verdict to 'met' must fail here)."""
    cases, dual = verdict_data
    got = checks(cases, dual)
    assert len(got) == 15
    assert [c.ok for c in got] == _rejudge(cases, dual)


def _perturbations(cases: CasesData, dual: DualData) -> list[tuple[int, str, CasesData, DualData]]:
    """(index of the check that must fail, what, cases, dual): one bad number each."""
    K = ControllerKind
    st = cases.stats
    tf = st[(1, K.RMTC_FF)]["t_f"].mean
    out: list[tuple[int, str, CasesData, DualData]] = []

    def with_case(key: tuple[int, ControllerKind], new: SeedStats) -> CasesData:
        return dataclasses.replace(cases, stats={**st, key: new})

    for i, c in enumerate((1, 2, 3, 4)):
        s = st[(c, K.RMTC_FF)]
        lim = 1.04 if c == 4 else 1.02
        out.append((i, f"rmtc-ff case {c} worst settle past {lim}·t_f",
                    with_case((c, K.RMTC_FF), _bump(s, "settle_time_s", max=(lim + 0.005) * tf)), dual))
        out.append((i, f"rmtc-ff case {c} worst RMS 11 µm", with_case((c, K.RMTC_FF),
                    _bump(s, "rms_tracking_error_m", max=11e-6)), dual))
    for i, c in enumerate((1, 2, 3, 4), start=4):
        s = st[(c, K.RMTC)]
        # "tens of µm" passed the old check (> 20 µm on the mean); u_d/K_P is 123.5 µm
        out.append((i, f"paper's law case {c} RMS 40 µm", with_case((c, K.RMTC), _bump(
            s, "rms_tracking_error_m", min=40e-6, mean=40e-6, max=40e-6)), dual))
        out.append((i, f"paper's law case {c} one seed's overshoot 150 µm",
                    with_case((c, K.RMTC), _bump(s, "overshoot_m", max=150e-6)), dual))
        out.append((i, f"paper's law case {c} mean final error 6 µm",
                    with_case((c, K.RMTC), _bump(s, "final_error_m", mean=6e-6)), dual))
    for i, c in enumerate((1, 2), start=8):
        s = st[(c, K.PTOS)]
        w = st[(c, K.RMTC_FF)]["settle_time_s"].max
        out.append((i, f"ptos case {c} settles only 0.05·t_f after rmtc-ff", with_case((c, K.PTOS), _bump(
            s, "settle_time_s", min=w + 0.05 * tf, mean=w + 0.05 * tf, max=w + 0.05 * tf, count=len(s.seeds))),
            dual))
    for i, c in enumerate((3, 4), start=10):
        s = st[(c, K.PTOS)]
        out.append((i, f"ptos case {c} settles in one run", with_case((c, K.PTOS), _bump(
            s, "settle_time_s", min=0.4, mean=0.4, max=0.4, count=1)), dual))
    d = dual
    out.append((12, "dual worst settle 1.04·t_f", cases, dataclasses.replace(
        d, no_nmc=_bump(d.no_nmc, "settle_time_s", max=1.04 * tf))))
    out.append((12, "coarse alone as fast as the dual", cases, dataclasses.replace(
        d, coarse_alone=_bump(d.coarse_alone, "settle_time_s", min=0.9 * tf))))
    nmc = d.nmc["settle_time_s"]
    out.append((13, "NMC: mean within 3 %, one seed at 1.04·t_f", cases, dataclasses.replace(
        d, nmc=_bump(d.nmc, "settle_time_s", mean=min(nmc.mean, 1.01 * tf), max=1.04 * tf))))
    a = d.no_nmc["fine_stroke_max_m"].max
    out.append((14, "NMC cuts the peak stroke by 10 % only", cases, dataclasses.replace(
        d, nmc=_bump(d.nmc, "fine_stroke_max_m", max=0.9 * a))))
    out.append((14, "NMC hits ±R once", cases, dataclasses.replace(
        d, nmc=_bump(d.nmc, "fine_limit_hits", max=1.0))))
    return out


def test_each_verdict_turns_on_its_own_number(verdict_data: tuple[CasesData, DualData]) -> None:
    """One number made bad at a time: exactly its check turns to NOT met, the others keep this run's
    verdict, and the report shows **NO** in that row."""
    cases, dual = verdict_data
    base = [c.ok for c in checks(cases, dual)]
    perturbations = _perturbations(cases, dual)
    assert {i for i, *_ in perturbations} == set(range(15))  # every check is exercised
    for i, what, c2, d2 in perturbations:
        got = checks(c2, d2)
        expect = [*base[:i], False, *base[i + 1:]]
        assert [c.ok for c in got] == expect, what
        assert [c.ok for c in got] == _rejudge(c2, d2), what


# --------------------------------------------------------------------------- the committed copy is a rerun

FENCE = re.compile(r"^```.*?^```", re.S | re.M)
CODE_SPAN = re.compile(r"`[^`\n]*`")


def _prose(text: str) -> str:
    """The report without its fenced code blocks and inline code spans."""
    return CODE_SPAN.sub("", FENCE.sub("", text))


def _no_template_left(text: str) -> None:
    """A brace in the prose is an f-string that was not one (`{setup.reference.amplitude_m * 1e3:g}` was)."""
    prose = _prose(text)
    bad = [line for line in prose.splitlines() if "{" in line or "}" in line]
    assert not bad, bad[:3]


def _deterministic(text: str) -> list[str]:
    """The report's lines but the one naming the machine and library versions (report.ENVIRONMENT_PREFIX)."""
    from rmtc_hil.app.report import ENVIRONMENT_PREFIX

    lines = text.splitlines()
    assert sum(line.startswith(ENVIRONMENT_PREFIX) for line in lines) == 1
    return [line for line in lines if not line.startswith(ENVIRONMENT_PREFIX)]


#: results.json numbers: the same machine gives the same bits; a tolerance far below any printed digit
#: absorbs a library's different summation order (docs/testing.md)
REL_TOL, ABS_TOL = 1e-9, 1e-12


def _same_numbers(a: Any, b: Any, path: str = "") -> list[str]:
    import math

    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(set(a) ^ set(b))}"]
        return [d for k in a for d in _same_numbers(a[k], b[k], f"{path}/{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _same_numbers(x, y, f"{path}[{i}]")]
    if isinstance(a, float) and isinstance(b, int | float) and not isinstance(b, bool):
        return [] if math.isclose(a, b, rel_tol=REL_TOL, abs_tol=ABS_TOL) else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_no_template_text_in_the_reports(quick_report: Path) -> None:
    _no_template_left((quick_report / "README.md").read_text(encoding="utf-8"))
    _no_template_left((REPO / "docs" / "reproduce" / "README.md").read_text(encoding="utf-8"))
    with pytest.raises(AssertionError):  # the check itself: the old §4 line
        _no_template_left("reference y_d(t) = {setup.reference.amplitude_m * 1e3:g} mm, `{code}` is fine")
    _no_template_left("`{code}` is fine\n```\n{block}\n```\n")


@pytest.mark.slow
def test_committed_copy_equals_a_fresh_full_run(tmp_path: Path) -> None:
    """`rmtc-hil reproduce` (20 seeds) into a fresh directory: README.md equal to docs/reproduce/README.md line
    for line but the environment line, results.json equal but its "environment" (numbers to 1e-9 relative).
    A report change that is not regenerated, or a number that is not computed, fails here."""
    out = tmp_path / "fresh"
    assert main(["reproduce", "--out", str(out)]) == 0
    committed = REPO / "docs" / "reproduce"
    fresh_text = (out / "README.md").read_text(encoding="utf-8")
    _no_template_left(fresh_text)
    assert _deterministic(fresh_text) == _deterministic((committed / "README.md").read_text(encoding="utf-8"))
    fresh = json.loads((out / "results.json").read_text(encoding="utf-8"))
    old = json.loads((committed / "results.json").read_text(encoding="utf-8"))
    assert set(fresh.pop("environment")) == set(old.pop("environment")) == {
        "python", "numpy", "scipy", "matplotlib", "system", "cpu"}
    diffs = _same_numbers(fresh, old)
    assert not diffs, diffs[:10]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in committed.iterdir())

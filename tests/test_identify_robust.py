"""Identification that knows when it is wrong: recordings from an independent plant simulation
(tests/indep_plant.py: matrix-exponential integration, its own friction/stick logic and controller,
not rmtc_hil.core.plant), with noise, quantisation, an undeclared delay, a spring, Stribeck
friction, sweeps without multisine; and bad data through the CLI.

The seed sweeps simulate all seeds at once (arrays over seeds) and fit each recording once.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from indep_plant import Stage, simulate, simulate_open_loop

from rmtc_hil.app.identify import write_csv
from rmtc_hil.cli import main
from rmtc_hil.core.excitation import ExcitationLimits, design_excitation
from rmtc_hil.core.identify import PARAM_NAMES, FitResult, StageRecording, fit_stage, identify
from rmtc_hil.core.plant import StageParams
from rmtc_hil.errors import IdentificationError

T = 1e-3
# The paper's experimental values (Section 5): the bottom (coarse) and the top (fine) stage.
PAPER_BOTTOM = Stage(0.2020, 2.25, 0.11, 0.13)
PAPER_TOP = Stage(0.1665, 1.35, 0.09, 0.29)
COARSE = Stage(0.35, 3.1, 0.17, 0.21)  # not the paper's
PLANS = {
    "bottom": design_excitation(StageParams.from_h_c(0.25, 2.0, 0.1, 0.1), ExcitationLimits((-0.05, 0.05), 5.0, 0.5)),
    "top": design_excitation(StageParams.from_h_c(0.15, 1.5, 0.2, 0.2), ExcitationLimits((-1e-3, 1e-3), 3.0, 0.05)),
    "coarse": design_excitation(StageParams.from_h_c(0.3, 2.5, 0.1, 0.1), ExcitationLimits((-0.05, 0.05), 5.0, 0.5)),
}
SEEDS = range(20)


def _fits(recs: list[StageRecording]) -> list[FitResult]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [fit_stage(r) for r in recs]


def _values(fit: FitResult) -> np.ndarray:
    return np.array([fit.value(k) for k in PARAM_NAMES])


def _half_widths(fit: FitResult) -> np.ndarray:
    return np.array([fit.ci95[k] for k in PARAM_NAMES])


def _coverage(stage: Stage, fits: list[FitResult]) -> np.ndarray:
    hits = np.array([np.abs(_values(f) - stage.truth) <= _half_widths(f) for f in fits])
    return np.asarray(hits.mean(axis=0))


# ------------------------------------------------------------------------------- 95 % coverage
@pytest.mark.slow
@pytest.mark.parametrize("sweep_only", [False, True], ids=["sweeps+multisine", "sweeps-only"])
@pytest.mark.parametrize("case", ["bottom", "top"])
def test_intervals_cover_the_truth_at_1um(case: str, sweep_only: bool) -> None:
    """σ = 1 µm, 0.1 µm counts, 20 s at 1 kHz, 20 seeds: each parameter's 95 % interval covers the
    truth in at least 18 of 20 seeds, with the planned excitation and with sweeps alone."""
    stage = PAPER_BOTTOM if case == "bottom" else PAPER_TOP
    fits = _fits(simulate(stage, PLANS[case], SEEDS, noise_m=1e-6, sweep_only=sweep_only))
    cover = _coverage(stage, fits)
    assert cover.min() >= 0.9, dict(zip(PARAM_NAMES, cover, strict=True))
    # the intervals are not merely wide: with the multisine every parameter is within 0.5 %
    if not sweep_only:
        err = np.array([np.abs(_values(f) / stage.truth - 1) for f in fits])
        assert err.max() < 5e-3
        assert all(abs(f.input_delay_s) < 0.25 * T for f in fits)


# ------------------------------------------------------------------------------ σ = 5 µm
@pytest.mark.slow
@pytest.mark.parametrize("case", ["bottom", "top"])
def test_5um_noise_is_accurate_or_says_so(case: str) -> None:
    """σ = 5 µm (the noise the old fit lost 26–31 % of H to without a word): every seed either has
    all four parameters within 2 % or warns."""
    stage = PAPER_BOTTOM if case == "bottom" else PAPER_TOP
    fits = _fits(simulate(stage, PLANS[case], range(10), noise_m=5e-6))
    for f in fits:
        worst = float(np.abs(_values(f) / stage.truth - 1).max())
        assert worst <= 0.02 or f.warnings, (worst, f.warnings)
    if case == "bottom":  # the coarse stage's sweeps are fast enough: accurate, no excuse needed
        assert max(float(np.abs(_values(f) / stage.truth - 1).max()) for f in fits) < 2e-3


# ------------------------------------------------------------------------- undeclared delay
@pytest.mark.slow
@pytest.mark.parametrize("case", ["coarse", "top"])
def test_undeclared_one_period_delay_is_found(case: str) -> None:
    """u_k acts one period late and nobody says so: the delay comes out within 0.25 periods and the
    parameters within 1 %."""
    stage = COARSE if case == "coarse" else PAPER_TOP
    fits = _fits(simulate(stage, PLANS[case], range(5), noise_m=1e-6, delay_periods=1.0))
    for f in fits:
        assert f.input_delay_estimated
        assert abs(f.input_delay_s - T) < 0.25 * T
        assert f.input_delay_ci95_s < 0.25 * T
        assert np.abs(_values(f) / stage.truth - 1).max() < 0.01


# --------------------------------------------------------------------------- unmodelled forces
def _warnings_and_refusal(stage: Stage, seed: int = 0) -> tuple[tuple[str, ...], str | None]:
    rec = simulate(stage, PLANS["coarse"], [seed], noise_m=1e-6)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(rec)
    return ident.fit.warnings, ident.refusal()


@pytest.mark.slow
def test_spring_is_flagged() -> None:
    """k = 1 V/m (0.035 V at the sweep ends, a fifth of the friction): named, with its size."""
    notes, refusal = _warnings_and_refusal(Stage(0.35, 3.1, 0.17, 0.21, spring_v_per_m=1.0))
    spring = [n for n in notes if "depends on position" in n]
    assert spring or refusal is not None
    assert spring and "spring-like force of 0.9" in spring[0]  # it is estimated too (truth 1 V/m)


@pytest.mark.slow
def test_stribeck_friction_is_flagged() -> None:
    """0.1 V more friction at rest than sliding (v_s = 20 mm/s): the breakaway check names it."""
    notes, refusal = _warnings_and_refusal(
        Stage(0.35, 3.1, 0.17, 0.21, stribeck_v=0.1, stribeck_speed_mps=0.02)
    )
    assert refusal is not None or any("stiction or Stribeck" in n for n in notes), notes


@pytest.mark.slow
def test_clean_recording_raises_no_flag() -> None:
    notes, refusal = _warnings_and_refusal(COARSE)
    assert notes == () and refusal is None


# ------------------------------------------------------------------------------- bad data
@pytest.fixture(scope="module")
def clean_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rec = simulate(COARSE, design_excitation(StageParams.from_h_c(0.3, 2.5, 0.1, 0.1),
                                             ExcitationLimits((-0.05, 0.05), 5.0, 0.5), 6.0), [0])[0]
    path = tmp_path_factory.mktemp("rec") / "rec.csv"
    write_csv(path, {"coarse": rec})
    return path


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], rc: int = 2) -> str:
    assert main(argv) == rc
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def _rewrite(src: Path, dst: Path, col: int, factor: float) -> Path:
    lines = src.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        v = line.split(",")
        v[col] = repr(float(v[col]) * factor)
        out.append(",".join(v))
    dst.write_text("\n".join(out) + "\n")
    return dst


def test_y_in_micrometres_is_refused(clean_csv: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _rewrite(clean_csv, tmp_path / "um.csv", 2, 1e6)
    msg = _one_line_error(capsys, ["identify", "--recording", str(bad), "--out", str(tmp_path / "x.yaml")])
    assert "is y in metres (µm? mm?)" in msg
    assert not (tmp_path / "x.yaml").exists()


def test_y_in_millimetres_is_refused(clean_csv: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _rewrite(clean_csv, tmp_path / "mm.csv", 2, 1e3)
    assert "is y in metres" in _one_line_error(capsys, ["identify", "--recording", str(bad)])


def test_t_in_milliseconds_is_refused(clean_csv: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _rewrite(clean_csv, tmp_path / "ms.csv", 0, 1e3)
    msg = _one_line_error(capsys, ["identify", "--recording", str(bad)])
    assert "sample period is 1 s" in msg and "(ms?)" in msg


def test_non_utf8_csv_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "latin1.csv"
    bad.write_bytes("# Position in µm\nt_s,u_v,y_m\n0,0,0\n".encode("latin-1"))
    msg = _one_line_error(capsys, ["identify", "--recording", str(bad)])
    assert "not a UTF-8 text CSV (byte 0xB5" in msg


def test_utf8_bom_is_not_part_of_the_header(clean_csv: Path, tmp_path: Path) -> None:
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + clean_csv.read_bytes())
    out = tmp_path / "id.yaml"
    assert main(["identify", "--recording", str(bom), "--out", str(out)]) == 0
    assert out.stat().st_size > 0


def test_plot_format_is_checked_before_the_fit(clean_csv: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    msg = _one_line_error(capsys, ["identify", "--recording", str(clean_csv), "--out", str(tmp_path / "x.yaml"),
                                   "--plot", str(tmp_path / "x.xyz")])
    assert ".xyz is not an image format" in msg and "png" in msg
    assert not (tmp_path / "x.yaml").exists()


def _open_loop(u: np.ndarray, noise_m: float = 1e-6) -> StageRecording:
    return simulate_open_loop(COARSE, u, noise_m=noise_m)


def test_short_one_way_stretches_are_named(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Reversing every 80 ms: it moves both ways, but never long enough one way for the filter.
    The message says so (not "velocity never reverses")."""
    t = np.arange(8000) * T
    u = 0.8 * np.sin(2 * np.pi * 6.25 * t) + 0.1 * np.sin(2 * np.pi * 2.3 * t)
    rec = _open_loop(u)
    with pytest.raises(IdentificationError, match="no one-way stretch is long enough") as info:
        fit_stage(rec)
    assert "never reverses" not in str(info.value)
    csv = tmp_path / "short.csv"
    write_csv(csv, {"coarse": rec})
    assert "no one-way stretch is long enough" in _one_line_error(capsys, ["identify", "--recording", str(csv)])


def test_never_reversing_is_still_named_so() -> None:
    t = np.arange(6000) * T
    with pytest.raises(IdentificationError, match=r"never reverses.*negative"):
        fit_stage(_open_loop(0.8 + 0.3 * np.sin(2 * np.pi * 3 * t)))


@pytest.mark.slow
def test_a_bad_validation_fit_is_refused_unless_forced(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A strong spring (20 V/m): the fitted mass-damper does not describe the data; exit 2 with one
    line and nothing written; --force writes it, marked validation_ok: false."""
    import yaml

    rec = simulate(Stage(0.35, 3.1, 0.17, 0.21, spring_v_per_m=20.0), PLANS["coarse"], [0])[0]
    csv = tmp_path / "spring.csv"
    write_csv(csv, {"coarse": rec})
    out = tmp_path / "id.yaml"
    assert main(["identify", "--recording", str(csv), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "does not describe the data" in err[-1] and "--force" in err[-1]
    assert not out.exists()
    assert main(["identify", "--recording", str(csv), "--out", str(out), "--force"]) == 0
    data = yaml.safe_load(out.read_text())["coarse"]
    assert data["validation_ok"] is False
    assert any("written anyway (--force)" in w for w in data["warnings"])
    assert data["diagnostics"]["spring_v_per_m"] == pytest.approx(20.0, rel=0.2)


@pytest.mark.slow
def test_a_drifting_frictionless_stage_is_not_refused() -> None:
    """No friction, light damping: the open-loop simulated position drifts away (a low position fit)
    although the parameters are right; the velocity fit keeps it from being refused."""
    stage = Stage(0.1665, 0.2, 0.0, 0.0)
    plan = design_excitation(StageParams.from_h_c(0.15, 0.3, 0.0, 0.0), ExcitationLimits((-1e-3, 1e-3), 3.0, 0.05))
    rec = simulate(stage, plan, [0], noise_m=1e-6)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(rec)
    assert ident.validation.fit_percent < 50.0 < ident.validation.fit_percent_velocity
    assert ident.refusal() is None
    assert ident.fit.h == pytest.approx(stage.h, rel=5e-3) and ident.fit.c == pytest.approx(stage.c, rel=5e-3)

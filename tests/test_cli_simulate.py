"""``rmtc-hil simulate``: JSON keys, statistics, overrides, --plot, --rrd, error handling (in-process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rmtc_hil.cli import main
from rmtc_hil.config.sim import load_sim_config
from rmtc_hil.core.controllers import ControllerKind
from rmtc_hil.core.sim import run, run_batch, seed_stats

os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")

REPO = Path(__file__).resolve().parents[1]
CASE3 = str(REPO / "configs" / "paper" / "case3.yaml")
CASE4 = str(REPO / "configs" / "paper" / "case4.yaml")
DUAL = str(REPO / "configs" / "paper" / "dual_case3.yaml")
DUAL_NMC = str(REPO / "configs" / "paper" / "dual_case3_nmc.yaml")
EXPERIMENT = str(REPO / "configs" / "experiment.yaml")

INTERFACE_KEYS = {"settle_time_s", "settle_time_50um_s", "overshoot_m", "rms_tracking_error_m", "final_error_m",
                  "max_abs_u_v", "t_f"}
DUAL_INTERFACE_KEYS = {"fine_stroke_max_m", "fine_stroke_rms_m", "fine_limit_hits"}
MODE_KEYS = {"controller", "error_rate", "input_delay_samples", "modes", "loop_analysis", "design", "design_summary"}


def _json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(["simulate", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on stdout
    obj = json.loads(out)
    assert isinstance(obj, dict)
    return obj


def test_json_single_keys_and_values_match_the_core(capsys: pytest.CaptureFixture[str]) -> None:
    obj = _json(capsys, CASE3)
    assert set(obj) == INTERFACE_KEYS | MODE_KEYS | {"seed"}
    assert obj["seed"] == 0
    assert obj["controller"] == "rmtc-ff"
    assert obj["error_rate"] == "filtered-difference"
    assert obj["input_delay_samples"] == 0
    assert obj["modes"]["stages"] == 1
    assert isinstance(obj["max_abs_u_v"], list) and len(obj["max_abs_u_v"]) == 1
    expected = run(load_sim_config(CASE3).scenario, 0).metrics.as_dict()
    assert {k: obj[k] for k in INTERFACE_KEYS} == json.loads(json.dumps(expected))  # floats round-trip exactly
    assert obj["t_f"] == pytest.approx(0.3314908908306155, abs=1e-9)


@pytest.mark.parametrize("path", [DUAL, DUAL_NMC, EXPERIMENT], ids=["dual", "dual-nmc", "experiment"])
def test_json_dual_keys(capsys: pytest.CaptureFixture[str], path: str) -> None:
    obj = _json(capsys, path)
    assert set(obj) == INTERFACE_KEYS | DUAL_INTERFACE_KEYS | MODE_KEYS | {"seed"}
    assert len(obj["max_abs_u_v"]) == 2
    assert obj["modes"]["stages"] == 2
    assert obj["modes"]["nmc"] is (path == DUAL_NMC)
    assert isinstance(obj["fine_limit_hits"], int)
    assert 0.0 < obj["fine_stroke_max_m"] < load_sim_config(path).scenario.fine_range_m


def test_json_never_settled_is_null(capsys: pytest.CaptureFixture[str]) -> None:
    obj = _json(capsys, CASE3, "--controller", "ptos")  # the printed PTOS set never reaches ±10 µm with friction
    assert obj["settle_time_s"] is None
    assert obj["controller"] == "ptos"
    assert obj["error_rate"] is None  # PTOS has no ė option
    assert "ptos_phi_m" in obj["modes"]


def test_seeds_statistics_shape(capsys: pytest.CaptureFixture[str]) -> None:
    obj = _json(capsys, DUAL, "--seeds", "3")
    assert set(obj) == INTERFACE_KEYS | DUAL_INTERFACE_KEYS | MODE_KEYS | {"seeds"}
    assert obj["seeds"] == [0, 1, 2]
    for key in (INTERFACE_KEYS | DUAL_INTERFACE_KEYS) - {"max_abs_u_v"}:
        assert set(obj[key]) == {"mean", "std", "min", "max", "count"}, key
        if obj[key]["mean"] is not None:
            assert obj[key]["min"] <= obj[key]["mean"] <= obj[key]["max"]
    assert len(obj["max_abs_u_v"]) == 2
    assert all(set(s) == {"mean", "std", "min", "max", "count"} for s in obj["max_abs_u_v"])
    stats = seed_stats(run_batch(load_sim_config(DUAL).scenario, [0, 1, 2])).as_dict()
    assert obj["rms_tracking_error_m"] == pytest.approx(stats["rms_tracking_error_m"])
    assert obj["fine_stroke_max_m"] == pytest.approx(stats["fine_stroke_max_m"])


def test_seed_and_seeds_combine(capsys: pytest.CaptureFixture[str]) -> None:
    assert _json(capsys, CASE4, "--seed", "5", "--seeds", "2")["seeds"] == [5, 6]
    single = _json(capsys, CASE4, "--seed", "7")
    assert single["seed"] == 7
    assert single["rms_tracking_error_m"] == pytest.approx(
        run(load_sim_config(CASE4).scenario, 7).metrics.rms_tracking_error_m)


def test_config_seeds_default_gives_statistics(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    text = Path(CASE3).read_text(encoding="utf-8").replace("seeds: 1 ", "seeds: 4 ").replace("seed: 0", "seed: 2")
    assert "seeds: 4" in text
    p = tmp_path / "c.yaml"
    p.write_text(text, encoding="utf-8")
    assert _json(capsys, str(p))["seeds"] == [2, 3, 4, 5]
    assert _json(capsys, str(p), "--seed", "9")["seed"] == 9  # --seed forces one run


@pytest.mark.parametrize("kind", ["rmtc", "rmtc-ff", "pd", "pd-po", "ptos", "ptos-continuous"])
def test_controller_override_single(capsys: pytest.CaptureFixture[str], kind: str) -> None:
    obj = _json(capsys, CASE3, "--controller", kind)
    assert obj["controller"] == kind == obj["modes"]["controller"]
    expected = run(load_sim_config(CASE3).with_controller(ControllerKind(kind)).scenario, 0).metrics
    assert obj["overshoot_m"] == pytest.approx(expected.overshoot_m)


def test_controller_override_dual(capsys: pytest.CaptureFixture[str]) -> None:
    obj = _json(capsys, DUAL, "--controller", "rmtc-ff")
    assert obj["controller"] == "rmtc-ff" and obj["modes"]["stages"] == 2


def _fails(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as info:
        rc = main(["simulate", *argv])
        raise SystemExit(rc)
    assert info.value.code not in (0, None)
    cap = capsys.readouterr()
    assert cap.out == ""
    err = cap.err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("kind", ["ptos", "ptos-continuous"])
def test_ptos_rejected_for_dual(capsys: pytest.CaptureFixture[str], kind: str) -> None:
    err = _fails(capsys, DUAL, "--controller", kind)
    assert "--controller" in err and "not a tracking law" in err and "rmtc" in err


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--controller", "lqr"], "--controller: expected one of rmtc, rmtc-ff"),
        (["--seeds", "0"], "--seeds"),
        (["--seeds", "many"], "--seeds"),
        (["--seed", "-1"], "--seed"),
        (["--bogus"], "unrecognized arguments"),
    ],
)
def test_bad_arguments(capsys: pytest.CaptureFixture[str], argv: list[str], fragment: str) -> None:
    assert fragment in _fails(capsys, CASE3, *argv)


def test_missing_config_argument(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["simulate"])
    assert info.value.code == 2
    assert "CONFIG" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("kind: single\nscenario:\n  plant: {a: 10.0, b: -5.0}\n", "scenario.plant.b: expected b > 0"),
        ("kind: dual\nscenario:\n  fine_range_m: 0.0\n", "scenario.fine_range_m: must be > 0"),
        ("kind: single\nscenario:\n  gains: {q_pole: 1.0}\n", "scenario.gains.q_pole: must be in [0, 1)"),
        ("kind: single\nwhat: 1\n", "what: unknown key"),
        ("kind: single\nscenario: {plant: [1\n", "invalid YAML"),
        ("", "empty config"),
        ("[1, 2]\n", "expected a mapping at the top level"),
    ],
    ids=["negative-b", "fine-range", "q-pole", "unknown-key", "yaml", "empty", "not-mapping"],
)
def test_config_errors_are_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path, text: str,
                                    fragment: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text, encoding="utf-8")
    err = _fails(capsys, str(p))
    assert err.startswith(f"rmtc-hil simulate: error: {p}: "), err
    assert fragment in err, err


def test_missing_config_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    err = _fails(capsys, str(tmp_path / "none.yaml"))
    assert "none.yaml: no such file, and no packaged config of that name" in err


def test_human_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", DUAL]) == 0
    out = capsys.readouterr().out
    assert "dual stage" in out and "settle (±band)" in out and "fine stroke max" in out and "µm" in out
    assert main(["simulate", CASE3, "--seeds", "2", "--controller", "rmtc"]) == 0
    out = capsys.readouterr().out
    assert "mean" in out and "2/2" in out and "the paper's law" in out


@pytest.mark.parametrize("path", [CASE3, DUAL], ids=["single", "dual"])
def test_plot_writes_a_png(capsys: pytest.CaptureFixture[str], tmp_path: Path, path: str) -> None:
    png = tmp_path / "run.png"
    assert main(["simulate", path, "--plot", str(png), "--seeds", "2"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000
    assert "plot (seed 0)" in capsys.readouterr().err


def test_plot_unwritable(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # refused before the run: the directory does not exist
    err = _fails(capsys, CASE3, "--plot", str(tmp_path / "no" / "such" / "dir.png"))
    assert "--plot" in err and "does not exist" in err


@pytest.mark.parametrize("path", [CASE4, DUAL_NMC], ids=["single", "dual"])
def test_rrd_is_readable_and_holds_the_run(capsys: pytest.CaptureFixture[str], tmp_path: Path, path: str) -> None:
    from rmtc_hil.edge.telemetry import read_rrd

    rrd = tmp_path / "run.rrd"
    obj = _json(capsys, path, "--rrd", str(rrd), "--seed", "3")
    assert rrd.stat().st_size > 0
    contents = read_rrd(rrd)
    assert contents.application_id == "rmtc-hil-sim"
    res = run(load_sim_config(path).scenario, 3)
    n = len(res.series["t"])
    end = contents.scalars["endpoint/position_m"]
    assert np.array_equal(end.cycle, np.arange(n))
    np.testing.assert_allclose(end.values, res.series["y"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(contents.entities["endpoint/error_um"].values[:, 0], res.series["e"] * 1e6, atol=1e-9)
    np.testing.assert_allclose(contents.scalars["coarse/u_v"].values, res.series["u"], atol=1e-15)
    assert contents.scalars["coarse/u_limit_pos_v"].values[0] == 1.3
    if "dual" in path:
        np.testing.assert_allclose(contents.scalars["fine/stroke_m"].values, res.series["y2"], atol=1e-15)
        assert contents.scalars["fine/stroke_limit_pos_m"].values[0] == 0.5e-3
    assert "meta" in contents.static_paths
    assert obj["seed"] == 3


def test_console_script_entry_point(tmp_path: Path) -> None:
    """Through a real process (python -m rmtc_hil): exit codes, one line on stderr, JSON on stdout."""
    env = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}
    ok = subprocess.run([sys.executable, "-m", "rmtc_hil", "simulate", CASE3, "--json"], capture_output=True,
                        text=True, env=env, timeout=120, check=False)
    assert ok.returncode == 0, ok.stderr
    assert set(json.loads(ok.stdout)) >= INTERFACE_KEYS
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: dual\nscenario:\n  fine_range_m: -1.0\n", encoding="utf-8")
    fail = subprocess.run([sys.executable, "-m", "rmtc_hil", "simulate", str(bad)], capture_output=True, text=True,
                          env=env, timeout=120, check=False)
    assert fail.returncode == 2
    assert fail.stdout == ""
    assert fail.stderr.count("\n") == 1 and "scenario.fine_range_m" in fail.stderr

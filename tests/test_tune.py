"""``rmtc-hil tune``: gains for an identified plant (core/tuning.py, app/tune.py).

The issue's figures: the paper's plant at zero delay (tuned at least as good as the paper's gains,
worst over seeds), at one period of delay (tuned settles, the paper's gains do not), a plant that is
not the paper's (×3 H, ×0.4 c, ×2 friction) tuned, written and run on its emulator within 1.05 t_f,
the Dask scheduler giving the same result as the local pool, and the bad inputs."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from emulated_run import run_scripted_moves

from rmtc_hil import cli
from rmtc_hil.app import tune as app_tune
from rmtc_hil.config.sim import load_sim_config
from rmtc_hil.config.system import load_system
from rmtc_hil.core import tuning as tu
from rmtc_hil.core.controllers import ControllerGains
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.sim import run_batch
from rmtc_hil.core.timing import DriveTiming, TimingPreset, preset

T = 1e-3
PAPER = StageParams(10.0, 5.0, 0.1, 0.1)  # case 3's friction: the plan and the observers must handle it
#: the paper's gains as the paper gives them: no delay compensation (the delay-aware law is ours)
PAPER_GAINS = ControllerGains(delay_compensation=False)


def _stage_yaml(st: StageParams, sigma: float = 1e-6, delay_s: float = 0.0, **extra: Any) -> dict[str, Any]:
    """One stage as `identify --out` writes it."""
    return {
        "plant": {"a": st.a, "b": st.b, "coulomb_pos_v": st.coulomb_pos_v, "coulomb_neg_v": st.coulomb_neg_v},
        "nominal": {"a": st.a, "b": st.b},
        "h": 1.0 / st.b, "c": st.a / st.b,
        "ci95": {"h": 1e-5, "c": 1e-4, "coulomb_pos_v": 1e-5, "coulomb_neg_v": 1e-5},
        "fit_percent": 99.9, "fit_percent_velocity": 99.9, "samples_used": 18000, "duration_s": 20.0,
        "period_s": T, "noise_std_m": sigma, "input_delay_s": delay_s, "warnings": [], **extra,
    }


def _plant_file(tmp_path: Path, coarse: StageParams, fine: StageParams | None = None, name: str = "plant.yaml",
                **kw: Any) -> Path:
    doc: dict[str, Any] = {"coarse": _stage_yaml(coarse, **kw)}
    if fine is not None:
        doc["fine"] = _stage_yaml(fine, **kw)
    doc["source"] = "test"
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return p


def _sweep(p: tu.TuneProblem, size: tu.SweepSize, *, count: int = 2, seed: int = 0
           ) -> tuple[list[tu.Candidate], tu.Choice]:
    cands = tu.candidates(p, count, rejected_shown=0)
    cands.append(tu.given_candidate(p, len(cands), "paper", dataclasses.replace(PAPER_GAINS, u_max_v=p.u_max_v)))
    results = [tu.evaluate_chunk(ch) for ch in tu.sweep_chunks(p, cands, size, seed)]
    return cands, tu.choose(cands, results)


# --------------------------------------------------------------------------- the paper's plant


def test_paper_plant_at_zero_delay_at_least_as_good_as_the_papers_gains() -> None:
    """Worst settle over 6 seeds on the paper's plant and 2 random plants of the ±20 %/±50 % box."""
    p = tu.TuneProblem(coarse=PAPER, timing=preset("ideal"))
    size = tu.SweepSize(random_perturbations=2, seeds=6, corners=False)
    cands, choice = _sweep(p, size)
    paper = choice.scores[cands[-1].index]
    tuned = choice.scores[choice.chosen]
    assert cands[-1].source is tu.CandidateSource.GIVEN and choice.chosen != cands[-1].index
    assert tuned.nominal.unsettled == 0 and paper.nominal.unsettled == 0
    assert tuned.nominal.worst_settle_s is not None and paper.nominal.worst_settle_s is not None
    assert tuned.nominal.worst_settle_s <= paper.nominal.worst_settle_s
    assert tuned.feasible.worst_settle_s is not None and paper.feasible.worst_settle_s is not None
    assert tuned.feasible.worst_settle_s <= paper.feasible.worst_settle_s
    assert tuned.nominal.worst_settle_s / tuned.t_f <= 1.0
    chosen = next(c for c in cands if c.index == choice.chosen)
    m = chosen.analysis.margins[0]
    assert chosen.margins_ok and m.phase_margin_deg is not None and m.phase_margin_deg >= 20.0
    assert m.gain_margin_db is not None and m.gain_margin_db >= 4.0
    # the rule's own choice on this plant and timing is the top candidate: 276 rad/s with the second-order Q
    assert chosen.omega_rad_s == pytest.approx(300.0 * 0.92) and chosen.coarse_gains.q_order == 2


def test_paper_plant_at_one_period_tuned_settles_where_the_papers_gains_do_not() -> None:
    p = tu.TuneProblem(coarse=PAPER, timing=preset("cia402-sync"))
    size = tu.SweepSize(random_perturbations=1, seeds=4, corners=False)
    cands, choice = _sweep(p, size)
    paper = choice.scores[cands[-1].index]
    tuned = choice.scores[choice.chosen]
    assert not cands[-1].analysis.stable  # the paper's gains, delay-unaware, on one period: |z|max > 1
    assert paper.nominal.unsettled >= 1  # worst over the seeds: never (a limit cycle, stuck by friction at times)
    assert paper.worst_final_error_m > p.settle_band_m
    assert tuned.feasible.unsettled == 0 and tuned.nominal.unsettled == 0
    ratio = tuned.worst_ratio
    assert ratio is not None and ratio <= 1.01, ratio
    chosen = next(c for c in cands if c.index == choice.chosen)
    assert chosen.analysis.stable and chosen.robust  # stable at every (a, b) corner too
    assert chosen.omega_rad_s == pytest.approx(300.0)


def test_plan_feasibility_of_the_corners() -> None:
    """The corners whose plan needs more than u_max (slower than the plan) are told apart."""
    p = tu.TuneProblem(coarse=PAPER, timing=preset("ideal"))
    perts = tu.perturbations(p, tu.SweepSize(random_perturbations=0), 0)
    demand = {x.label: tu.plan_demand_v(p, x) for x in perts}
    assert demand["nominal"] == pytest.approx(1.0, abs=1e-3)
    assert demand["a+ b- C+"] > p.u_max_v > demand["a- b+ C-"]
    assert len(perts) == 9 and [x.index for x in perts] == list(range(9))


# --------------------------------------------------------------------------- a plant that is not the paper's


@pytest.mark.slow
def test_non_paper_plant_tuned_written_and_run_on_its_emulator(tmp_path: Path, virtual_channel: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """×3 H, ×0.4 c, ×2 friction of the paper's coarse stage on cia402-sync (the identified delay
    1.2 ms): tune → DIR/daemon.yaml runs on its emulator, every move within 1.05 t_f; DIR/simulate.yaml
    loads and settles."""
    h, c = 3.0 * 0.2, 0.4 * 2.0
    plant = StageParams(c / h, 1.0 / h, 0.2, 0.2)
    path = _plant_file(tmp_path, plant, delay_s=1.2e-3)
    out = tmp_path / "out"
    rc = cli.main(["tune", str(path), "--out", str(out), "--jobs", "1", "--candidates", "2", "--perturbations", "1",
                   "--seeds", "3", "--no-corners", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["timing_keys"] == {"drive_timing": "cia402-sync"}  # 1.2 ms = one period + the 0.2 ms lag
    ch = res["chosen"]
    assert ch["analysis"]["stable"] and ch["sweep"]["unsettled"] == 0
    assert ch["sweep"]["worst_settle_ratio"] <= 1.02
    assert sorted(x.name for x in out.iterdir()) == ["daemon.yaml", "simulate.yaml", "tune.png"]
    assert (out / "tune.png").stat().st_size > 10_000

    sim_cfg = load_sim_config(out / "simulate.yaml")
    r = run_batch(sim_cfg.scenario, [0, 1])
    for x in r:
        assert x.metrics.settle_time_s is not None and x.metrics.settle_time_s <= 1.02 * x.metrics.t_f

    cfg = load_system(out / "daemon.yaml")
    assert cfg.control.gains.k_p == pytest.approx(ch["gains"]["k_p"])
    assert cfg.emulator is not None and cfg.emulator.stages[0].plant == plant
    records = run_scripted_moves(cfg, virtual_channel)
    assert len(records) == 4
    for rec in records:
        assert rec.settled and rec.settle_time_s is not None
        assert rec.settle_time_s <= 1.05 * rec.t_f, (rec.settle_time_s, rec.t_f)
    # a second tune into the same directory (a previous tune output) is accepted
    rc = cli.main(["tune", str(path), "--out", str(out), "--jobs", "1", "--candidates", "1", "--perturbations", "0",
                   "--seeds", "1", "--no-corners", "--json"])
    assert rc == 0



# --------------------------------------------------------------------------- Dask = local pool


@pytest.mark.slow
def test_scheduler_gives_the_same_result_as_the_local_pool(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    distributed = pytest.importorskip("dask.distributed")
    path = _plant_file(tmp_path, PAPER, delay_s=1.2e-3)
    args = ["tune", str(path), "--candidates", "2", "--perturbations", "1", "--seeds", "2", "--no-corners",
            "--seed", "7", "--json"]
    assert cli.main([*args, "--jobs", "2"]) == 0
    local = json.loads(capsys.readouterr().out)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as lc:
        assert cli.main([*args, "--scheduler", lc.scheduler_address]) == 0
    dask = json.loads(capsys.readouterr().out)
    assert dask["chosen"] == local["chosen"]  # the same gains, poles, margins and worst settle, bit for bit
    assert dask["candidates"] == local["candidates"]
    assert local["chosen"]["sweep"]["runs"] == 2 * 2


def test_chunks_are_deterministic_data() -> None:
    """The sweep's plants and seeds follow from the seed alone; a chunk's result from the chunk alone."""
    p = tu.TuneProblem(coarse=PAPER, timing=preset("cia402-sync"))
    size = tu.SweepSize(random_perturbations=3, seeds=2)
    a, b = tu.perturbations(p, size, 11), tu.perturbations(p, size, 11)
    assert a == b and a != tu.perturbations(p, size, 12)
    assert tu.noise_seeds(11, 3, 4) == tu.noise_seeds(11, 3, 4) != tu.noise_seeds(11, 4, 4)
    cands = tu.candidates(p, 1, rejected_shown=0)
    chunks = tu.sweep_chunks(p, cands, tu.SweepSize(random_perturbations=1, seeds=2, corners=False), 11)
    assert [(c.candidate, c.perturbation) for c in chunks] == [(0, 0), (0, 1)]
    assert tu.evaluate_chunk(chunks[1]) == tu.evaluate_chunk(chunks[1])
    results = list(reversed([tu.evaluate_chunk(ch) for ch in chunks]))  # any order
    assert tu.choose(cands, results).chosen == 0


# --------------------------------------------------------------------------- the drive timing


def test_identified_delay_sets_the_timing() -> None:
    cia, od = preset("cia402-sync"), preset("odrive-async")
    assert tu.timing_with(cia, T, total_delay_s=1.2e-3) is cia  # one period + its 0.2 ms lag
    assert tu.timing_with(od, T, total_delay_s=1.2e-3) is od  # 0.2 periods + its 1 ms lag
    two = tu.timing_with(cia, T, total_delay_s=2.2e-3)
    assert (two.input_delay_samples, two.input_delay_fraction, two.torque_lag_s) == (2, 0.0, 0.2e-3)
    frac = tu.timing_with(cia, T, delay_s=1.5e-3, lag_s=0.0)
    assert (frac.input_delay_samples, frac.input_delay_fraction, frac.torque_lag_s) == (1, pytest.approx(0.5), 0.0)
    assert frac.preset is None
    with pytest.raises(ValueError, match=r"^delay_s:"):
        tu.timing_with(cia, T, delay_s=0.05)


def test_problem_refuses_friction_the_input_cannot_beat() -> None:
    with pytest.raises(ValueError, match=r"^coarse: friction 0.9 V"):
        tu.TuneProblem(coarse=StageParams(10.0, 5.0, 0.9, 0.9))


def test_read_plant_accepts_newer_keys(tmp_path: Path) -> None:
    path = _plant_file(tmp_path, PAPER, estimated_input_delay_s=2.2e-3, something_new={"x": 1})
    pf = app_tune.read_plant(str(path))
    assert pf.coarse.plant == PAPER and pf.fine is None and pf.found_delay_s == pytest.approx(2.2e-3)


# --------------------------------------------------------------------------- bad inputs


def _err(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    try:
        rc = cli.main(list(argv))
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    err = capsys.readouterr().err
    return rc, err


def _one_line(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_bad_inputs_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _err(capsys, "tune", str(tmp_path / "missing.yaml"))
    assert rc == 2 and "no such file" in _one_line(err)

    notident = tmp_path / "run.yaml"
    notident.write_text("drives: {protocol: cia402}\ncontrol: {kind: rmtc-ff}\n", encoding="utf-8")
    rc, err = _err(capsys, "tune", str(notident))
    assert rc == 2 and "not an `rmtc-hil identify --out` file" in _one_line(err)

    bad = _plant_file(tmp_path, PAPER, name="bad.yaml")
    doc = yaml.safe_load(bad.read_text(encoding="utf-8"))
    doc["coarse"]["plant"]["b"] = -5.0
    bad.write_text(yaml.safe_dump(doc), encoding="utf-8")
    rc, err = _err(capsys, "tune", str(bad))
    line = _one_line(err)
    assert rc == 2 and "coarse.plant.b" in line and "b > 0" in line, line

    good = _plant_file(tmp_path, PAPER)
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine\n", encoding="utf-8")
    rc, err = _err(capsys, "tune", str(good), "--out", str(full))
    assert rc == 2 and "is not empty and holds no tune output" in _one_line(err)
    (full / "notes.txt").unlink()
    (full / "daemon.yaml").write_text("name: mine\n", encoding="utf-8")
    rc, err = _err(capsys, "tune", str(good), "--out", str(full))
    assert rc == 2 and "exists and is not a tune output" in _one_line(err)
    assert (full / "daemon.yaml").read_text(encoding="utf-8") == "name: mine\n"  # untouched

    rc, err = _err(capsys, "tune", str(good), "--delay", "0.02")
    assert rc == 2 and "--delay" in _one_line(err)
    rc, err = _err(capsys, "tune", str(good), "--seeds", "0")
    assert rc == 2 and "--seeds" in _one_line(err)


def test_previous_tune_output_is_accepted(tmp_path: Path) -> None:
    out = tmp_path / "prev"
    out.mkdir()
    (out / "daemon.yaml").write_text(f"{app_tune.HEADER} (earlier)\nname: tuned\n", encoding="utf-8")
    app_tune._check_out(out)  # no error
    new = tmp_path / "new" / "deeper"
    app_tune._check_out(new)
    assert new.is_dir()


def test_without_out_nothing_is_written(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    path = _plant_file(tmp_path, PAPER)
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["tune", str(path), "--drive-timing", "ideal", "--jobs", "1", "--candidates", "1",
                   "--perturbations", "0", "--seeds", "1", "--no-corners"])
    out = capsys.readouterr().out
    assert rc == 0 and "chosen: #" in out and "worst/t_f" in out
    assert sorted(x.name for x in tmp_path.iterdir()) == ["plant.yaml"]


def test_written_configs_load(tmp_path: Path) -> None:
    """daemon.yaml (dual stage, a custom timing) loads with load_system, simulate.yaml with
    load_sim_config, and both carry the tuned gains."""
    p = tu.TuneProblem(coarse=PAPER, fine=StageParams(10.0, 50.0, 0.02, 0.02),
                       timing=tu.timing_with(preset("cia402-sync"), T, delay_s=1e-3, lag_s=0.3e-3))
    cands = tu.candidates(p, 1, rejected_shown=0)
    c = cands[0]
    assert c.fine_gains is not None and c.nmc.enabled
    plant = app_tune.PlantFile("x.yaml", _ident(p.coarse), _ident(p.fine), "test", None)
    (tmp_path / "daemon.yaml").write_text(app_tune._dump(app_tune.daemon_config(p, c, plant, app_tune.Family.CIA402)),
                                          encoding="utf-8")
    (tmp_path / "simulate.yaml").write_text(app_tune._dump(app_tune.simulate_config(p, c, 2)), encoding="utf-8")
    cfg = load_system(tmp_path / "daemon.yaml")
    assert cfg.dual and cfg.control.fine is not None and cfg.control.fine.gains == c.fine_gains
    assert cfg.control.gains == c.coarse_gains and cfg.control.nmc == c.nmc
    assert cfg.control.timing == dataclasses.replace(p.timing, preset=None)
    assert cfg.emulator is not None and cfg.emulator.resolved_timing == cfg.control.timing
    assert cfg.emulator.stages[1].travel_limits_m == (-p.fine_range_m, p.fine_range_m)
    sim = load_sim_config(tmp_path / "simulate.yaml")
    assert sim.scenario == tu.scenario(p, c)
    od = app_tune.daemon_config(p, c, plant, app_tune.Family.ODRIVE)
    (tmp_path / "odrive.yaml").write_text(app_tune._dump(od), encoding="utf-8")
    assert load_system(tmp_path / "odrive.yaml").drives.protocol.value == "odrive"


def _ident(st: StageParams | None) -> Any:
    from rmtc_hil.config.loader import build
    from rmtc_hil.core.identify import IdentifiedStage

    assert st is not None
    return build(IdentifiedStage, _stage_yaml(st))


def test_timing_keys_round_trip() -> None:
    assert app_tune._timing_keys(preset("ideal")) == {"drive_timing": "ideal"}
    custom = DriveTiming(input_delay_samples=2, torque_lag_s=0.2e-3)
    keys = app_tune._timing_keys(custom)["timing"]
    assert keys["input_delay_samples"] == 2 and keys["encoder_clock"] == "sync" and "preset" not in keys
    assert math.isclose(keys["torque_lag_s"], 0.2e-3)
    assert TimingPreset(app_tune._timing_keys(preset("cia402-sync"))["drive_timing"]) is TimingPreset.CIA402_SYNC


def test_identified_delay_snaps_to_the_family_preset(tmp_path: Path) -> None:
    """A delay identification found within its interval (or 0.1 T) of the family's preset keeps the
    preset; another one becomes a custom timing with the preset's lag; --drive-timing overrides it."""
    def problem(*argv: str, **kw: Any) -> tu.TuneProblem:
        path = _plant_file(tmp_path, PAPER, name=f"p{len(list(tmp_path.iterdir()))}.yaml", **kw)
        args = cli.build_parser().parse_args(["tune", str(path), *argv])
        return app_tune._problem(args, app_tune.read_plant(str(path)))

    assert problem(delay_s=1.19e-3, input_delay_ci95_s=2e-5).timing is preset("cia402-sync")
    assert problem(delay_s=0.0).timing is preset("cia402-sync")  # none stated: the family's preset
    assert problem("--family", "odrive", delay_s=1.21e-3).timing is preset("odrive-async")
    two = problem(delay_s=2.2e-3).timing
    assert (two.input_delay_samples, two.input_delay_fraction, two.torque_lag_s, two.preset) == (2, 0.0, 0.2e-3, None)
    assert problem("--drive-timing", "ideal", delay_s=2.2e-3).timing is preset("ideal")
    lagged = problem("--lag", "0.5e-3", delay_s=1.2e-3).timing
    assert (lagged.input_delay_samples, lagged.input_delay_fraction, lagged.torque_lag_s) == (0, 0.7, 0.5e-3)


def test_delay_samples_is_whole_periods_of_delay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`tune --delay-samples N` (the interface's name) is `--delay N·T`; giving both is one error line."""
    path = _plant_file(tmp_path, PAPER)

    def timing(*argv: str) -> Any:
        args = cli.build_parser().parse_args(["tune", str(path), *argv])
        return app_tune._problem(args, app_tune.read_plant(str(path))).timing

    by_samples = timing("--delay-samples", "2")
    assert by_samples == timing("--delay", str(2 * T))
    assert by_samples.input_delay_samples == 2 and by_samples.input_delay_fraction == 0.0
    rc, err = _err(capsys, "tune", str(path), "--delay-samples", "1", "--delay", "0.001")
    assert rc == 2 and "give --delay or --delay-samples, not both" in _one_line(err)

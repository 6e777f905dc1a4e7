"""``rmtc-hil identify``: offline from CSV / .rrd, the YAML it writes, the bus experiment on the emulator."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from rmtc_hil.app.identify import bus_session, read_recording, write_csv
from rmtc_hil.cli import main
from rmtc_hil.config.loader import build, load
from rmtc_hil.core.excitation import ExcitationLimits, design_excitation, simulate_excitation
from rmtc_hil.core.identify import IdentificationReport, StageRecording
from rmtc_hil.core.plant import Encoder, MassDamperPlant, StageParams
from rmtc_hil.core.sim import Nominal
from rmtc_hil.edge.drives.base import DriveState

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TRUE = StageParams.from_h_c(0.35, 3.1, 0.17, 0.21)


def _rec(name: str = "coarse", seconds: float = 8.0, seed: int = 0) -> StageRecording:
    nominal = StageParams.from_h_c(0.3, 2.5, 0.1, 0.1)
    plan = design_excitation(nominal, ExcitationLimits((-0.05, 0.05), 5.0, 0.5), seconds)
    return simulate_excitation(plan, MassDamperPlant(TRUE), Encoder(1e-6, 1e-7, np.random.default_rng(seed)), name=name)


def _check_close(d: dict[str, Any], true: StageParams, rel: float) -> None:
    assert d["h"] == pytest.approx(true.h, rel=rel)
    assert d["c"] == pytest.approx(true.c, rel=rel)
    assert d["plant"]["coulomb_pos_v"] == pytest.approx(true.coulomb_pos_v, rel=rel)
    assert d["plant"]["coulomb_neg_v"] == pytest.approx(true.coulomb_neg_v, rel=rel)


def test_csv_to_yaml_that_loads_as_config(tmp_path: Path) -> None:
    csv = tmp_path / "rec.csv"
    write_csv(csv, {"coarse": _rec()})
    out = tmp_path / "id.yaml"
    png = tmp_path / "id.png"
    assert main(["identify", "--recording", str(csv), "--out", str(out), "--plot", str(png)]) == 0
    data = yaml.safe_load(out.read_text())
    _check_close(data["coarse"], TRUE, 5e-3)
    # The whole file validates (unknown keys are errors) ...
    report = load(IdentificationReport, out)
    assert report.coarse is not None and report.fine is None
    # ... and its mappings are what the configs take: StageParams (emulator stages[].plant) and
    # Nominal (the daemon's control.nominal).
    plant = build(StageParams, data["coarse"]["plant"], file=str(out), prefix="coarse.plant")
    assert plant.a == pytest.approx(TRUE.a, rel=5e-3) and plant.b == pytest.approx(TRUE.b, rel=5e-3)
    nominal = build(Nominal, data["coarse"]["nominal"])
    assert nominal.b == pytest.approx(1.0 / data["coarse"]["h"], rel=1e-5)
    from rmtc_hil.config.emulator import StageConfig

    stage = build(StageConfig, {"name": "coarse", "node_id": 1, "plant": data["coarse"]["plant"]})
    assert stage.plant == plant
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_single_stage_csv_columns_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _rec(seconds=6.0)
    csv = tmp_path / "one.csv"
    rows = (f"{t:.6f},{u:.9g},{y:.9g}" for t, u, y in zip(rec.t_s, rec.u_v, rec.y_m, strict=True))
    csv.write_text("t_s,u_v,y_m\n" + "\n".join(rows))
    assert main(["identify", "--recording", str(csv), "--stage", "fine", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert set(obj) >= {"fine", "out", "plot"}
    assert obj["fine"]["h"] == pytest.approx(TRUE.h, rel=5e-3)
    assert obj["fine"]["fit_percent"] > 95


def test_rrd_recording(tmp_path: Path) -> None:
    from rmtc_hil.edge.telemetry import log_simulation, standard_channels

    rec = _rec(seconds=6.0)
    ch = standard_channels(dual=False)
    table = np.zeros((len(rec), len(ch)))
    table[:, ch.index("coarse/u_v")] = rec.u_v
    table[:, ch.index("coarse/position_m")] = rec.y_m
    path = tmp_path / "run.rrd"
    log_simulation(path, ch, rec.t_s, table)
    got = read_recording(path)
    assert list(got) == ["coarse"]
    np.testing.assert_allclose(got["coarse"].y_m, rec.y_m)
    out = tmp_path / "id.yaml"
    assert main(["identify", "--recording", str(path), "--out", str(out)]) == 0
    _check_close(yaml.safe_load(out.read_text())["coarse"], TRUE, 5e-3)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("a,b\n1,2\n", "no time column"),
        ("t_s,u_v,y_m\n0,0,0\n0.001,0,0\n0.002,0,x\n", "not a number"),
        ("t_s,u_v,y_m\n" + "".join(f"{k * 1e-3},0.0,0.0\n" for k in range(500)), "too short"),
        ("t_s,u_v,y_m\n" + "".join(f"{k * 1e-3},0.0,1e-9\n" for k in range(5000)), "no motion"),
    ],
)
def test_bad_recordings_exit_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, message: str
) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(content)
    assert main(["identify", "--recording", str(p), "--out", str(tmp_path / "x.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "x.yaml").exists()


def test_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify"]) == 2
    assert "expected CONFIG" in capsys.readouterr().err
    assert main(["identify", "--recording", "/nonexistent.csv"]) == 2
    assert "no such file" in capsys.readouterr().err


# --------------------------------------------------------------------------- on the bus (emulator)
def _bus_config(tmp_path: Path, channel: str) -> Path:
    """demo.yaml with a coarse stage that is not the paper's: H = 0.35, c = 3.1, C_f = 0.17/0.21."""
    cfg = yaml.safe_load((CONFIGS / "demo.yaml").read_text())
    cfg["drives"]["channel"] = channel
    cfg["emulator"]["stages"][0]["plant"] = {
        "a": TRUE.a, "b": TRUE.b, "coulomb_pos_v": TRUE.coulomb_pos_v, "coulomb_neg_v": TRUE.coulomb_neg_v,
    }
    cfg["control"]["nominal"] = {"a": 8.0, "b": 3.2}  # a rough prior (±15 %): it only scales the design
    cfg["rt"] = {"enabled": False}
    cfg["loop"]["pacing"] = "sleep"
    p = tmp_path / "bus.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def test_bus_experiment_against_the_emulator(tmp_path: Path, virtual_channel: str) -> None:
    """The closed-loop experiment through the CiA 402 drive objects and the in-process emulator
    (encoder σ = 1 µm, 76 nm counts, torque in per mille): a short run, 4 s."""
    cfg = _bus_config(tmp_path, virtual_channel)
    out = tmp_path / "id.yaml"
    rec = tmp_path / "bus.csv"
    assert main(["identify", str(cfg), "--stage", "coarse", "--seconds", "4", "--out", str(out),
                 "--save-recording", str(rec)]) == 0
    data = yaml.safe_load(out.read_text())
    _check_close(data["coarse"], TRUE, 5e-3)
    assert data["coarse"]["duration_s"] <= 4.0
    assert load(IdentificationReport, out).coarse is not None
    # the saved record is the applied u (torque per-mille steps of 3.33 mV) and the measured y
    again = read_recording(rec)["coarse"]
    steps = np.unique(np.round(again.u_v / (10.0 / 3000.0), 6))
    assert np.allclose(steps, np.round(steps))


def test_bus_session_disables_the_drives_on_ctrl_c(tmp_path: Path, virtual_channel: str) -> None:
    from rmtc_hil.config.system import load_system

    cfg = load_system(_bus_config(tmp_path, virtual_channel))
    seen: list[Any] = []
    with pytest.raises(KeyboardInterrupt), bus_session(cfg) as (group, _peer, _lockstep):
        seen.append(group)
        assert all(d.state is DriveState.ENABLED for d in group.drives)
        raise KeyboardInterrupt
    assert all(d.state is DriveState.DISABLED for d in seen[0].drives)

"""Hidden plants, end to end (issue 12): identify → tune → run, nothing set by hand.

Three emulated dual stages that differ from the paper's by ×0.3 … ×4 in H, c and friction, both
stages scaled by the same factors, on CiA 402 drives with the ``cia402-sync`` timing (the RPDO
applied at the next SYNC, a 0.2 ms current loop). The paper's plant: coarse H = 0.2, c = 2.0 with
case 3's 0.1 V Coulomb friction; fine H = 0.02, c = 0.2, frictionless (so it stays frictionless: a
fine stage with 0.08 V of friction defeats the fine PD near the target, see the doc):

=====  =====  =====  ========  ================================  ================================
plant  H ×    c ×    C ×       coarse H, c, C±                   fine H, c, C±
=====  =====  =====  ========  ================================  ================================
p1     0.3    2      4         0.06, 4.0, 0.4 V                  0.006, 0.4, 0
p2     4      0.3    0.5       0.8, 0.6, 0.05 V                  0.08, 0.06, 0
p3     2      4      0.3       0.4, 8.0, 0.03 V                  0.04, 0.8, 0
=====  =====  =====  ========  ================================  ================================

The user's flow, through the CLI's entry point (``cli.main``, in this process):

1. ``rmtc-hil identify RIG.yaml --out plant.yaml`` (20 s per stage, after its 4 s probe): the rig
   config is the packaged demo's with the hidden plant in its in-process emulator and the paper's
   (a, b) as ``control.nominal`` (the rough guess identification starts from);
2. ``rmtc-hil tune plant.yaml --out DIR`` (a smaller sweep than the default, to keep the test's
   time: ``--seeds 2 --perturbations 2``; the sweep's size is not a parameter of the law);
3. ``DIR/daemon.yaml`` run with its scripted moves — with the emulator's plant section replaced by
   the hidden truth (the harness's act: tune wrote the identified plant there), on a simulated
   clock (the emulator is in lockstep: the same frames and plant steps as in real time).

Each move's settle time (the daemon's definition: from the move's start until |y − target| ≤
``settle_band_m`` (10 µm) has held for 5 ms, the dwell included) must be ≤ 1.05·t_f, t_f the
minimum-time plan of that move on the TRUE coarse plant (rmtc_hil.core.moves.MovePlant: a, b,
u = the daemon's ``u_plan_v`` (1 V), Remark 1 with the true max(C⁺, C⁻)).

Identification runs in real time on the virtual bus (≈ 1 min a plant); the whole test takes a few
minutes. docs/identify-tune-run.md, "Hidden plants", has the figures.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from emulated_run import run_scripted_moves

from rmtc_hil import cli
from rmtc_hil.config.system import load_system
from rmtc_hil.core.moves import MovePlant
from rmtc_hil.core.plant import StageParams

PAPER = {"coarse": (0.2, 2.0, 0.1), "fine": (0.02, 0.2, 0.0)}  # H, c, C per stage at ×1
HIDDEN = {"p1": (0.3, 2.0, 4.0), "p2": (4.0, 0.3, 0.5), "p3": (2.0, 4.0, 0.3)}  # H ×, c ×, C ×
ROOT = Path(__file__).resolve().parents[1]


def truth(factors: tuple[float, float, float]) -> dict[str, StageParams]:
    """The hidden plant of both stages."""
    kh, kc, kf = factors
    return {s: StageParams.from_h_c(kh * h, kc * c, kf * f, kf * f) for s, (h, c, f) in PAPER.items()}


def rig_config(path: Path, name: str, plant: dict[str, StageParams], channel: str) -> Path:
    """The packaged demo with the hidden plant in its emulator (the nominal stays the paper's)."""
    cfg = yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text(encoding="utf-8"))
    cfg["name"] = name
    cfg["drives"]["channel"] = channel
    for st in cfg["emulator"]["stages"]:
        p = plant[st["name"]]
        st["plant"] = {"a": p.a, "b": p.b, "coulomb_pos_v": p.coulomb_pos_v, "coulomb_neg_v": p.coulomb_neg_v}
    path.write_text(yaml.safe_dump(cfg, sort_keys=False), encoding="utf-8")
    return path



def with_true_plant(daemon_yaml: Path, plant: dict[str, StageParams], out: Path) -> Path:
    """DIR/daemon.yaml with the emulator's plants replaced by the hidden truth (nothing else touched)."""
    doc = yaml.safe_load(daemon_yaml.read_text(encoding="utf-8"))
    for st in doc["emulator"]["stages"]:
        p = plant[st["name"]]
        st["plant"] = {"a": p.a, "b": p.b, "coulomb_pos_v": p.coulomb_pos_v, "coulomb_neg_v": p.coulomb_neg_v}
    out.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(HIDDEN))
def test_hidden_plant_identify_tune_run(name: str, tmp_path: Path, virtual_channel: str,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    plant = truth(HIDDEN[name])
    rig = rig_config(tmp_path / "rig.yaml", name, plant, virtual_channel)
    ident = tmp_path / "plant.yaml"
    assert cli.main(["identify", str(rig), "--out", str(ident), "--json", "-q"]) == 0
    found = json.loads(capsys.readouterr().out)
    report = {}
    for stage, p in plant.items():
        f = found[stage]
        report[stage] = {k: f[k] for k in ("h", "c", "coulomb_pos_v", "coulomb_neg_v", "input_delay_s")}
        assert f["h"] == pytest.approx(p.h, rel=0.03), (stage, f["h"], p.h)
        assert f["c"] == pytest.approx(p.c, rel=0.06), (stage, f["c"], p.c)

    out = tmp_path / "tuned"
    assert cli.main(["tune", str(ident), "--out", str(out), "--seeds", "2", "--perturbations", "2", "--json",
                     "-q"]) == 0
    tuned = json.loads(capsys.readouterr().out)
    ch = tuned["chosen"]
    assert tuned["timing_keys"] == {"drive_timing": "cia402-sync"}
    assert ch["analysis"]["stable"]

    cfg = load_system(with_true_plant(out / "daemon.yaml", plant, tmp_path / "daemon-true.yaml"))
    records = run_scripted_moves(cfg, virtual_channel)
    c = plant["coarse"]
    mtt = MovePlant(c.a, c.b, cfg.control.u_plan_v, max(c.coulomb_pos_v, c.coulomb_neg_v))
    assert len(records) == len(cfg.script.moves_m) >= 4
    ratios = []
    for rec in records:
        t_f = mtt.plan(rec.start_m, rec.target_m).t_f
        assert rec.settled and rec.settle_time_s is not None, rec
        ratios.append(rec.settle_time_s / t_f)
    with capsys.disabled():  # the figures docs/identify-tune-run.md quotes (pytest -s)
        print(f"\n{name}: identified {report}\n{name}: chosen {ch['label']}: K_P {ch['gains']['k_p']:.0f}, "
              f"K_D {ch['gains']['k_d']:.1f}, Q order {ch['gains']['q_order']}, "
              f"fine K_P2 {ch['fine_gains']['k_p']:.0f}, "
              f"NMC {ch['nmc']['enabled']}; sweep worst {ch['sweep']['worst_settle_ratio']}\n"
              f"{name}: settle/t_f (true plant) {[f'{r:.3f}' for r in ratios]}")
    assert max(ratios) <= 1.05, ratios

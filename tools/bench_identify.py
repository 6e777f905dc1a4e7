#!/usr/bin/env python3
"""Identification accuracy benchmark: prints one JSON object (no timed assertions anywhere).

- ``sim``: closed-loop excitation against core plant models (20 s at 1 kHz, σ = 1 µm, counts of
  0.1 µm and 1 µm), N seeds, for a coarse-like and a fine-like stage that are not the paper's and
  for the paper's experimental values; relative errors (mean, std, max |.|) in percent and the mean
  reported 95 % half-width.
- ``zoh``: the same fit with the ZOH ignored (u treated as a point sample): the bias it causes.
- ``closed_loop_bias``: mean error over seeds for σ = 1, 5, 20 µm (the PD feeds encoder noise into
  u, which is correlated with the noise in the filtered regressors): bias ± its standard error.
- ``robust`` (``--robust``, alone): the identification bars against the independent plant of
  tests/indep_plant.py (coverage of the 95 % intervals at σ = 1 µm with and without multisine,
  σ = 5 µm, an undeclared one-period delay, a spring, Stribeck friction).
- ``emulator`` (``--emulator``): the on-bus experiment (CiA 402 drive objects, in-process emulator,
  76/9.5 nm counts, torque in 3.33 mV steps), 20 s per stage, real time.

Usage: .venv/bin/python tools/bench_identify.py [--seeds 10] [--emulator]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rmtc_hil.core.excitation import ExcitationLimits, design_excitation, simulate_excitation  # noqa: E402
from rmtc_hil.core.identify import FitOptions, ZohMode, fit_stage, identify, validate  # noqa: E402
from rmtc_hil.core.plant import Encoder, MassDamperPlant, StageParams  # noqa: E402

KEYS = ("h", "c", "coulomb_pos_v", "coulomb_neg_v")
CASES: dict[str, tuple[StageParams, StageParams, ExcitationLimits]] = {
    "coarse_like": (StageParams.from_h_c(0.35, 3.1, 0.17, 0.21), StageParams.from_h_c(0.3, 2.5, 0.1, 0.1),
                    ExcitationLimits((-0.05, 0.05), 5.0, 0.5)),
    "fine_like": (StageParams.from_h_c(0.025, 0.3, 0.02, 0.035), StageParams.from_h_c(0.02, 0.2, 0.03, 0.03),
                  ExcitationLimits((-1e-3, 1e-3), 1.0, 0.05)),
    "paper_bottom": (StageParams.from_h_c(0.2020, 2.25, 0.11, 0.13), StageParams.from_h_c(0.25, 2.0, 0.1, 0.1),
                     ExcitationLimits((-0.05, 0.05), 5.0, 0.5)),
    "paper_top": (StageParams.from_h_c(0.1665, 1.35, 0.09, 0.29), StageParams.from_h_c(0.15, 1.5, 0.2, 0.2),
                  ExcitationLimits((-1e-3, 1e-3), 3.0, 0.05)),
}


def _truth(p: StageParams) -> np.ndarray:
    return np.array([p.h, p.c, p.coulomb_pos_v, p.coulomb_neg_v])


def _run(case: str, seed: int, noise: float, count: float, opts: FitOptions | None = None) -> tuple[Any, Any]:
    true, nominal, lim = CASES[case]
    plan = design_excitation(nominal, lim, 20.0)
    rec = simulate_excitation(plan, MassDamperPlant(true, position_m=lim.centre_m),
                              Encoder(noise, count, np.random.default_rng(seed)))
    return rec, fit_stage(rec, opts)


def _stats(errs: list[np.ndarray]) -> dict[str, dict[str, float]]:
    e = 100 * np.array(errs)
    return {k: {"mean_pct": round(float(e[:, i].mean()), 4), "std_pct": round(float(e[:, i].std(ddof=1)), 4),
                "max_abs_pct": round(float(np.abs(e[:, i]).max()), 4)} for i, k in enumerate(KEYS)}


def bench_sim(seeds: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for case in CASES:
        true = _truth(CASES[case][0])
        for count in (1e-7, 1e-6):
            errs, cis, fits = [], [], []
            for s in range(seeds):
                rec, f = _run(case, s, 1e-6, count)
                errs.append(np.array([f.value(k) for k in KEYS]) / true - 1)
                cis.append(np.array([f.ci95[k] for k in KEYS]) / true)
                fits.append(validate(rec, f).fit_percent)
            out[f"{case}/count_{count * 1e6:g}um"] = {
                "errors": _stats(errs),
                "ci95_mean_pct": {k: round(100 * float(np.mean(cis, 0)[i]), 4) for i, k in enumerate(KEYS)},
                "fit_percent_mean": round(float(np.mean(fits)), 3),
                "seconds": rec.duration_s,
            }
    return out


def bench_zoh() -> dict[str, Any]:
    out = {}
    for case in ("coarse_like", "paper_bottom", "paper_top"):
        true = _truth(CASES[case][0])
        row = {}
        for mode in ZohMode:
            _, f = _run(case, 0, 0.0, 0.0, FitOptions(zoh=mode))
            row[mode.value] = {k: round(100 * (f.value(k) / true[i] - 1), 4) for i, k in enumerate(KEYS)}
        out[case] = row
    return out


def bench_bias(seeds: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for case in ("coarse_like", "fine_like"):
        true = _truth(CASES[case][0])
        for noise in (1e-6, 5e-6, 20e-6):
            errs = []
            for s in range(seeds):
                try:
                    _, f = _run(case, 100 + s, noise, 1e-7)
                except Exception as exc:  # report, do not hide
                    out[f"{case}/sigma_{noise * 1e6:g}um"] = {"error": str(exc)}
                    break
                errs.append(np.array([f.value(k) for k in KEYS]) / true - 1)
            else:
                e = 100 * np.array(errs)
                out[f"{case}/sigma_{noise * 1e6:g}um"] = {
                    k: {"bias_pct": round(float(e[:, i].mean()), 4),
                        "stderr_pct": round(float(e[:, i].std(ddof=1) / np.sqrt(len(e))), 4)}
                    for i, k in enumerate(KEYS)
                }
    return out


def bench_emulator(seconds: float) -> dict[str, Any]:
    from rmtc_hil.cli import main

    coarse, _, _ = CASES["coarse_like"]
    fine, _, _ = CASES["fine_like"]
    out: dict[str, Any] = {}
    sets = {
        "not_paper": (coarse, fine, (8.0, 3.2), (10.0, 35.0)),
        "paper": (CASES["paper_bottom"][0], CASES["paper_top"][0], (10.0, 5.5), (7.0, 7.0)),
    }
    for label, (pc, pf, nc, nf) in sets.items():
        cfg = yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text())
        chan = f"bench-identify-{label}"
        cfg["drives"]["channel"] = chan
        cfg["emulator"]["bus"]["channel"] = chan
        for i, p in enumerate((pc, pf)):
            cfg["emulator"]["stages"][i]["plant"] = {"a": p.a, "b": p.b, "coulomb_pos_v": p.coulomb_pos_v,
                                                    "coulomb_neg_v": p.coulomb_neg_v}
        cfg["emulator"]["stages"][1]["travel_limits_m"] = [-1.2e-3, 1.2e-3]
        cfg["control"]["nominal"] = {"a": nc[0], "b": nc[1]}
        cfg["control"]["fine"]["nominal"] = {"a": nf[0], "b": nf[1]}
        cfg["control"]["fine"]["range_m"] = 1e-3
        cfg["safety"]["fine"] = {"range_m": 1e-3, "u_max_v": 3.0 if label == "paper" else 1.0}
        cfg["safety"]["coarse"]["u_max_v"] = 5.0
        cfg["control"]["gains"] = {"u_max_v": 5.0}
        cfg["rt"] = {"enabled": False}
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "bus.yaml"
            path.write_text(yaml.safe_dump(cfg))
            res = Path(d) / "id.yaml"
            with contextlib.redirect_stdout(sys.stderr):  # its summary lines; stdout is our JSON
                rc = main(["identify", str(path), "--seconds", str(seconds), "--out", str(res)])
            if rc != 0:
                out[label] = {"error": f"exit {rc}"}
                continue
            data = yaml.safe_load(res.read_text())
        row = {}
        for stage, p in (("coarse", pc), ("fine", pf)):
            got = data[stage]
            est = [got["h"], got["c"], got["plant"]["coulomb_pos_v"], got["plant"]["coulomb_neg_v"]]
            row[stage] = {k: round(100 * (est[i] / _truth(p)[i] - 1), 4) for i, k in enumerate(KEYS)}
            row[stage]["fit_percent"] = got["fit_percent"]
        out[label] = row
    return out


def bench_robust(seeds: int) -> dict[str, Any]:
    """The identification bars against the independent plant of tests/indep_plant.py."""
    sys.path.insert(0, str(ROOT / "tests"))
    import dataclasses

    from indep_plant import Stage, simulate

    stages = {"paper_bottom": Stage(0.2020, 2.25, 0.11, 0.13), "paper_top": Stage(0.1665, 1.35, 0.09, 0.29),
              "coarse_like": Stage(0.35, 3.1, 0.17, 0.21)}
    plans = {k: design_excitation(CASES[k][1], CASES[k][2], 20.0) for k in stages}

    def run(case: str, stage: Any, n: int, **kw: Any) -> dict[str, Any]:
        recs = simulate(stage, plans[case], range(n), **kw)
        fits = [fit_stage(r) for r in recs]
        est = np.array([[f.value(k) for k in KEYS] for f in fits])
        ci = np.array([[f.ci95[k] for k in KEYS] for f in fits])
        err = est / stage.truth - 1
        worst = np.abs(err).max(axis=1)
        return {
            "coverage": {k: float(np.mean(np.abs(est - stage.truth)[:, i] <= ci[:, i])) for i, k in enumerate(KEYS)},
            "max_abs_err_pct": {k: round(100 * float(np.abs(err[:, i]).max()), 4) for i, k in enumerate(KEYS)},
            "mean_ci95_pct": {k: round(100 * float((ci / stage.truth)[:, i].mean()), 4) for i, k in enumerate(KEYS)},
            "delay_periods": [round(f.input_delay_s / T_S, 3) for f in fits],
            "seeds_warned": int(sum(bool(f.warnings) for f in fits)),
            "seeds_within_2pct_or_warned": int(sum(w <= 0.02 or bool(f.warnings) for w, f in zip(worst, fits,
                                                                                                   strict=True))),
            "warnings_seed0": list(fits[0].warnings),
        }

    out: dict[str, Any] = {"seeds": seeds}
    for case in ("paper_bottom", "paper_top"):
        for so in (False, True):
            out[f"{case}/sigma_1um/{'sweeps_only' if so else 'sweeps_multisine'}"] = run(
                case, stages[case], seeds, noise_m=1e-6, sweep_only=so)
        out[f"{case}/sigma_5um"] = run(case, stages[case], seeds, noise_m=5e-6)
    for case in ("coarse_like", "paper_top"):
        out[f"{case}/delay_1_period"] = run(case, stages[case], min(seeds, 5), noise_m=1e-6, delay_periods=1.0)
    base = stages["coarse_like"]
    for label, st in (("spring_1_V_per_m", dataclasses.replace(base, spring_v_per_m=1.0)),
                      ("stribeck_0.1V_20mmps", dataclasses.replace(base, stribeck_v=0.1, stribeck_speed_mps=0.02))):
        rec = simulate(st, plans["coarse_like"], [0], noise_m=1e-6)[0]
        ident = identify(rec)
        out[f"coarse_like/{label}"] = {"warnings": list(ident.fit.warnings),
                                       "fit_percent": ident.validation.fit_percent,
                                       "refused": ident.refusal() is not None}
    return out


T_S = 1e-3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--emulator", action="store_true", help="also run the on-bus experiment (real time)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--robust", action="store_true",
                    help="only the bars against the independent plant (tests/indep_plant.py): coverage, 5 µm, "
                         "undeclared delay, spring, Stribeck")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    if args.robust:
        print(json.dumps({"robust": bench_robust(args.seeds)}))
        return 0
    result: dict[str, Any] = {"seeds": args.seeds, "sim": bench_sim(args.seeds), "zoh": bench_zoh(),
                              "closed_loop_bias": bench_bias(args.seeds)}
    if args.emulator:
        result["emulator"] = bench_emulator(args.seconds)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

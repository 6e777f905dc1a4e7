#!/usr/bin/env python3
"""A hostile / careless user's probe: every config key mutated, plus hostile CLI arguments and files.

    .venv/bin/python tools/probe.py [--quick] [--json]

Part 1 (in-process, fast): every leaf key of the shipped configs (simulate, daemon + emulator,
emulator) replaced in turn by each of a set of bad values (wrong type, NaN, ±inf, 1e308, a
400-digit integer, negative, empty, a 10 kB string, a deep list). Each load must end in a
ConfigError (one line naming the file) or be accepted; anything else (another exception) is a
*crash*. An accepted non-finite number, or an accepted huge/absurd value where the schema has a
bound nearby, is listed as *suspect* for a human to read.

Part 2 (subprocesses, each with a 15 s limit): hostile command lines and files. Each must exit by
itself within the limit (else a *hang*), print no traceback (else a *traceback*), and exit non-zero
(else *accepted*).

Prints one JSON object with the counts and every finding. Exit 0 when there are no crashes,
hangs, tracebacks or accepted hostile cases.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rmtc_hil.config.emulator import load_emulator_config  # noqa: E402
from rmtc_hil.config.sim import load_sim_config  # noqa: E402
from rmtc_hil.config.system import load_system  # noqa: E402
from rmtc_hil.errors import ConfigError  # noqa: E402

BAD_VALUES: list[Any] = ["not-a-number", float("nan"), float("inf"), -float("inf"), 1e308, 10**400, -1, 0, "",
                         "x" * 10_000, [[[[[[1]]]]]], {"nested": {"deeper": 1}}, True, None]
LOADERS = {
    "configs/paper/case3.yaml": load_sim_config,
    "configs/paper/case4.yaml": load_sim_config,
    "configs/paper/dual_case3_nmc.yaml": load_sim_config,
    "configs/demo.yaml": load_system,
    "configs/vcan-daemon-odrive.yaml": load_system,
    "configs/emulator-cia402.yaml": load_emulator_config,
}
TIMEOUT_S = 15.0
#: command lines among the generated ones that are legitimate (signed distances, zero seeds and delays):
#: exit 0 is right for them
LEGITIMATE = {("trajectory", "--a", "10", "--b", "5", "--distance", "-1"),
              ("trajectory", "--a", "0", "--b", "5", "--distance", "0.1"),
              ("trajectory", "--a", "10", "--b", "5", "--distance", "0"),
              ("simulate", "configs/paper/case3.yaml", "--seed", "0"),
              ("simulate", "configs/paper/case3.yaml", "--delay-samples", "0"),
              ("trajectory", "--a", "1e-320", "--b", "5", "--distance", "0.1"),  # a tiny damping is a damping
              ("trajectory", "--a", "10", "--b", "5", "--distance", "1e-320"),  # a tiny move is a move
              ("--version", "--bogus")}  # argparse prints the version before it reads further


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _leaves(v, (*path, k))] or [path]
    if isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        return [p for i, v in enumerate(obj) for p in _leaves(v, (*path, i))]
    return [path]


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> None:
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


def _suspect(value: Any) -> bool:
    return (isinstance(value, float) and not math.isfinite(value)) or (isinstance(value, int | float)
                                                                      and not isinstance(value, bool)
                                                                      and abs(value) >= 1e300)


def part1(tmp: Path) -> dict[str, Any]:
    cases = crashes = errors = accepted = 0
    findings: list[dict[str, Any]] = []
    for rel, loader in LOADERS.items():
        src = (REPO / rel).read_text(encoding="utf-8")
        base = yaml.safe_load(src)
        for path in _leaves(base):
            if not path:
                continue
            for bad in BAD_VALUES:
                cfg = copy.deepcopy(base)
                _set(cfg, path, bad)
                f = tmp / Path(rel).name
                try:
                    text = yaml.safe_dump(cfg, allow_unicode=True)
                except (OverflowError, ValueError):
                    continue
                f.write_text(text, encoding="utf-8")
                cases += 1
                key = ".".join(map(str, path))
                try:
                    loader(f)
                    accepted += 1
                    if _suspect(bad):
                        findings.append({"kind": "suspect", "file": rel, "key": key, "value": repr(bad)[:40]})
                except ConfigError as exc:
                    errors += 1
                    msg = str(exc)
                    if "\n" in msg or len(msg) > 1000:
                        findings.append({"kind": "long-message", "file": rel, "key": key, "len": len(msg)})
                except Exception as exc:  # anything else is a crash: a traceback for the user
                    crashes += 1
                    findings.append({"kind": "crash", "file": rel, "key": key, "value": repr(bad)[:40],
                                     "error": f"{type(exc).__name__}: {str(exc)[:120]}"})
    return {"cases": cases, "config_errors": errors, "accepted": accepted, "crashes": crashes, "findings": findings}


def _cli_cases(tmp: Path) -> list[list[str]]:
    fifo = tmp / "fifo.yaml"
    if not fifo.exists():
        os.mkfifo(fifo)
    binary = tmp / "binary.yaml"
    binary.write_bytes(bytes(range(256)) * 4)
    deep = tmp / "deep.yaml"
    deep.write_text("a: " + "[" * 500 + "]" * 500 + "\n", encoding="utf-8")
    dup = tmp / "dup.yaml"
    dup.write_text((REPO / "configs" / "paper" / "case3.yaml").read_text(encoding="utf-8") + "\nkind: single\n",
                   encoding="utf-8")
    laughs = tmp / "laughs.yaml"
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    laughs.write_text("\n".join(lines) + "\n", encoding="utf-8")
    big = tmp / "big.yaml"
    big.write_bytes(b"# " + b"x" * (3 << 20) + b"\n")
    files = ["/dev/zero", "/dev/urandom", str(fifo), str(binary), str(deep), str(dup), str(laughs), str(big),
             str(tmp), "/nonexistent/x.yaml", "", "x" * 5000]
    out: list[list[str]] = []
    for f in files:
        out += [["simulate", f], ["demo", "--config", f], ["run", f], ["emulate", f], ["identify", f],
                ["bench", "--config", f], ["identify", "--recording", f]]
    nums = ["1e308", "-1", "0", "nan", "inf", "-inf", "1" + "0" * 400, "abc", "", "0x10", "-1e308", "1e-320",
            "9" * 30, " 5", "5e"]  # (" 5" is a 5 with a space: legitimate wherever 5 is)
    for n in nums:
        out += [["demo", "--duration", n], ["bench", "--seconds", n], ["identify", "--seconds", n],
                ["simulate", "configs/paper/case3.yaml", "--seeds", n], ["simulate", "configs/paper/case3.yaml",
                                                                          "--seed", n],
                ["trajectory", "--a", n, "--b", "5", "--distance", "0.1"],
                ["trajectory", "--a", "10", "--b", n, "--distance", "0.1"],
                ["trajectory", "--a", "10", "--b", "5", "--distance", n],
                ["trajectory", "--a", "10", "--b", "5", "--distance", "0.1", "--dt", n],
                ["simulate", "configs/paper/case3.yaml", "--delay-samples", n],
                ["ctl", "move", n, "--socket", str(tmp / "none.sock")],
                ["emulate", "configs/emulator-cia402.yaml", "--duration", n],
                ["run", "configs/demo.yaml", "--duration", n, "--socket", str(tmp / "p.sock")],
                ["identify", "--recording", "x.csv", "--input-delay", n]]
    paths = ["", "/", str(REPO / "docs"), str(tmp)]
    for p in paths:
        out += [["reproduce", "--out", p, "--quick"] if p != str(tmp) else ["simulate", "configs/paper/case3.yaml",
                                                                             "--plot", p],
                ["simulate", "configs/paper/case3.yaml", "--rrd", p], ["run", "configs/demo.yaml", "--socket", p],
                ["ctl", "status", "--socket", p], ["demo", "--rrd", p]]
    out += [["demo", "--connect", "127.0.0.1:9"], ["demo", "--connect", "192.168.1.1:9876"],
            ["simulate", "configs/paper/case3.yaml", "--controller", "warp"],
            ["simulate", "configs/paper/case3.yaml", "--drive-timing", "x" * 1000], ["nosuchcommand"], [],
            ["ctl", "fly"], ["trajectory"], ["--version", "--bogus"]]
    return out


def part2(tmp: Path, quick: bool) -> dict[str, Any]:
    cases = _cli_cases(tmp)
    if quick:
        cases = cases[::5]
    env = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}
    hangs = tracebacks = accepted = legitimate = 0
    findings: list[dict[str, Any]] = []
    for argv in cases:
        try:
            proc = subprocess.run([sys.executable, "-m", "rmtc_hil", *argv], capture_output=True, text=True,
                                  timeout=TIMEOUT_S, env=env, cwd=tmp, check=False, errors="replace")
        except subprocess.TimeoutExpired:
            hangs += 1
            findings.append({"kind": "hang", "argv": [a[:60] for a in argv]})
            continue
        if "Traceback (most recent call last)" in proc.stderr:
            tracebacks += 1
            findings.append({"kind": "traceback", "argv": [a[:60] for a in argv],
                             "tail": proc.stderr.strip().splitlines()[-1][:200]})
        elif proc.returncode == 0 and (tuple(argv) in LEGITIMATE or " 5" in argv):
            legitimate += 1
        elif proc.returncode == 0:
            accepted += 1
            findings.append({"kind": "accepted", "argv": [a[:60] for a in argv]})
    return {"cases": len(cases), "hangs": hangs, "tracebacks": tracebacks, "accepted": accepted,
            "legitimate_accepted": legitimate, "findings": findings}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--quick", action="store_true", help="every fifth command line only")
    ap.add_argument("--skip-cli", action="store_true", help="part 1 only")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rmtc-probe-") as d:
        tmp = Path(d)
        (tmp / "configs").symlink_to(REPO / "configs")
        out: dict[str, Any] = {"configs": part1(tmp)}
        if not args.skip_cli:
            out["cli"] = part2(tmp, args.quick)
    print(json.dumps(out, indent=1))
    bad = out["configs"]["crashes"] + sum(out.get("cli", {}).get(k, 0) for k in ("hangs", "tracebacks", "accepted"))
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())

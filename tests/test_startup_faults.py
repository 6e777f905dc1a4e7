"""A drive that is already faulted at start-up is reported, never cleared implicitly: the demo and
the daemon refuse to start unless the operator says --clear-faults, and then it is on the record."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

from rmtc_hil.edge.telemetry import drive_event_path, read_rrd

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def _faulted_config(tmp_path: Path) -> Path:
    cfg = yaml.safe_load((REPO / "configs" / "demo.yaml").read_text(encoding="utf-8"))
    cfg["emulator"]["faults"] = [{"kind": "drive_fault", "at_s": 0.0, "stage": "fine", "error_code": 0x2310}]
    p = tmp_path / "faulted.yaml"
    p.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return p


def _demo(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rmtc_hil", "demo", *argv], capture_output=True, text=True,
                          env=ENV, timeout=120, check=False, cwd=REPO)


def test_a_faulted_drive_at_start_up_is_an_error(tmp_path: Path) -> None:
    proc = _demo("--config", str(_faulted_config(tmp_path)), "--json")
    assert proc.returncode != 0 and proc.stdout == ""
    lines = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert lines == [lines[-1]] and "fine (node 2): in FAULT before start-up" in lines[0], proc.stderr
    assert "--clear-faults" in lines[0] and "Traceback" not in proc.stderr


def test_clear_faults_clears_it_and_puts_it_on_the_record(tmp_path: Path) -> None:
    rrd = tmp_path / "cleared.rrd"
    proc = _demo("--config", str(_faulted_config(tmp_path)), "--clear-faults", "--json", "--rrd", str(rrd))
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["faults_cleared_at_start"] == {"fine": "statusword 0x0208"}
    assert out["moves_settled"] == 4 and out["faults"] == 0
    events = read_rrd(rrd).texts[drive_event_path("fine")]
    first = events[0]
    assert first.cycle == 0 and first.level == "WARN"
    assert first.text == "fine: fault at start-up cleared (--clear-faults): statusword 0x0208"
    assert events[-1].text == "fine: disabled"

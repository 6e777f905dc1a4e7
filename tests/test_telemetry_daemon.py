"""Telemetry of the real daemon: record demo runs to .rrd and read them back with Rerun's own reader.

Every entity of the standard layout is present with exactly one sample per loop cycle (cycle indices
0..N-1, N = the cycles the loop ran): nothing lost. The run metadata is in the recording; a drive fault
shows as events. The CLI paths (`demo --rrd`, `run --rrd` stopped by SIGTERM mid-move) leave complete
recordings. Rerun analytics are off; no viewer is ever spawned (file sinks only).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ["RERUN_ANALYTICS"] = "0"  # before rerun is imported (via the telemetry package)

import numpy as np

from rmtc_hil.app.compose import build_system
from rmtc_hil.config.emulator import FaultKind, FaultSpec
from rmtc_hil.config.system import SystemConfig, load_system, packaged_config
from rmtc_hil.edge.ctl import request as ctl_request
from rmtc_hil.edge.loop import SimClock
from rmtc_hil.edge.telemetry import (
    DROPPED_PATH,
    EVENTS_DROPPED_PATH,
    EVENTS_FAULTS,
    META_PATH,
    MemorySink,
    RrdContents,
    drive_event_path,
    logged_paths,
    read_rrd,
    rerun_layout,
    standard_channels,
)

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONPATH": str(REPO)}
DEMO_TARGETS_M = (0.05, -0.03, 0.08, 0.0)
# control channels: deterministic on a simulated clock (the loop/* timing channels are measured)
CONTROL_PATHS = [p for p in standard_channels(True).paths if not p.startswith("loop/")]


def _cfg(channel: str, *faults: FaultSpec) -> SystemConfig:
    cfg = load_system(packaged_config("demo.yaml"))
    assert cfg.emulator is not None
    em = dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus, channel=channel),
                             faults=tuple(faults))
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=channel), emulator=em)
    return cfg


def _record(cfg: SystemConfig, rrd: Path | None) -> tuple[int, int, dict[str, object], MemorySink | None]:
    """Run the scripted demo on a SimClock to ``rrd`` (or into a MemorySink when None).

    Returns (loop cycles, daemon cycles, daemon summary, memory sink)."""
    mem = None if rrd is not None else MemorySink(standard_channels(cfg.dual))
    with build_system(cfg, clock=SimClock(), realtime=False, rrd=None if rrd is None else str(rrd),
                      sink=mem, source="test") as system:
        d = system.daemon
        d.finish_script()
        d.stop_on_fault = True
        result = system.run(duration_s=30.0, handle_signals=False)
        summary = d.summary()
        daemon_cycles = d.cycles
    return result.cycles, daemon_cycles, summary, mem


def _assert_complete(c: RrdContents, n: int, dual: bool = True) -> None:
    """Every per-cycle entity has exactly the cycles 0..n-1, once each; the constant limits are
    sampled at both ends of the run; every channel reads back; nothing was dropped."""
    ch = standard_channels(dual)
    layout = rerun_layout(ch)
    missing = [e.entity for e in layout if e.entity not in c.entities]
    assert not missing, f"entities missing from the recording: {missing}"
    assert set(ch.paths) <= set(c.scalars)
    cycles = np.arange(n)
    for e in layout:
        s = c.entities[e.entity]
        assert s.values.shape[1] == len(e.channels), e.entity
        assert np.all(np.diff(s.monotonic_ns) >= 0), f"{e.entity}: monotonic time goes backwards"
        assert np.all(np.isfinite(s.values)), e.entity
        if e.per_cycle:
            assert len(s.cycle) == n, f"{e.entity}: {len(s.cycle)} samples for {n} cycles"
            assert np.array_equal(s.cycle, cycles), f"{e.entity}: cycle indices not exactly 0..{n - 1}"
        else:
            assert s.cycle[0] == 0 and s.cycle[-1] == n - 1 and np.all(np.diff(s.cycle) > 0), e.entity
    for stage in ("endpoint", "coarse", "fine"):
        assert np.allclose(c.entities[f"{stage}/error_um"].values[:, 0], c.scalars[f"{stage}/error_m"].values * 1e6)
    # the sink's own counters: present, logged at the last cycle, zero
    for p in (DROPPED_PATH, EVENTS_DROPPED_PATH):
        assert p in c.scalars and int(c.scalars[p].cycle[-1]) == n - 1, p
        assert np.all(c.scalars[p].values == 0), f"{p}: {c.scalars[p].values}"
    assert set(logged_paths(ch)) <= set(c.entities)


def test_demo_recording_is_complete_and_exact(virtual_channel: str, tmp_path: Path) -> None:
    rrd = tmp_path / "x.rrd"
    n, daemon_cycles, summary, _ = _record(_cfg(virtual_channel), rrd)
    assert summary["moves_settled"] == 4 and summary["faults"] == 0, summary
    assert n == daemon_cycles and n > 1000
    c = read_rrd(rrd)
    assert c.application_id == "rmtc-hil" and c.n_blueprints >= 1
    _assert_complete(c, n)

    # the values are the daemon's own: the same run into a MemorySink (deterministic on a SimClock)
    n2, _, _, mem = _record(_cfg(virtual_channel + "-mem"), None)
    assert mem is not None and n2 == n and np.array_equal(mem.k, np.arange(n))
    for p in CONTROL_PATHS:
        ours = c.scalars[p]
        # (positions are recorded in mm, errors and the stroke in µm: back in SI to within an ulp)
        np.testing.assert_allclose(ours.values, mem.column(p)[ours.cycle], rtol=1e-15, atol=1e-300, err_msg=p)

    # what the plots show: the moves, the limits, the stroke inside ±R, µm-scale errors
    ref = c.scalars["endpoint/reference_m"].values
    pos = c.scalars["endpoint/position_m"].values
    for target in DEMO_TARGETS_M:
        assert np.any(np.abs(ref - target) < 1e-12), f"reference never reaches {target}"
    assert abs(pos[-1] - DEMO_TARGETS_M[-1]) < 50e-6
    assert np.max(np.abs(c.entities["endpoint/error_um"].values)) < 50.0
    for stage in ("coarse", "fine"):
        hi = c.scalars[f"{stage}/u_limit_pos_v"].values
        lo = c.scalars[f"{stage}/u_limit_neg_v"].values
        assert np.all(hi == 1.3) and np.all(lo == -1.3), stage
        u = c.scalars[f"{stage}/u_v"].values
        assert np.all(u <= hi.max() + 1e-12) and np.all(u >= lo.min() - 1e-12), stage
    assert np.all(c.scalars["fine/stroke_limit_pos_m"].values == 0.0005)
    assert np.all(c.scalars["fine/stroke_limit_neg_m"].values == -0.0005)
    assert np.max(np.abs(c.scalars["fine/stroke_m"].values)) < 0.0005
    assert np.max(np.abs(c.scalars["coarse/u_v"].values)) > 1.0  # the moves saturate the coarse stage

    # metadata: config, versions, controller mode, start time
    doc = c.static_texts[META_PATH]
    for key in ("config", "rmtc_hil", "python", "rerun_sdk", "controller", "start_time"):
        assert f"- **{key}" in doc, key
    props = c.properties["rmtc"]
    assert props["controller"] == "rmtc-ff" and props["source"] == "test"
    assert props["dual_stage"] is True and props["rerun_sdk"]
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", str(props["start_time"]))
    assert props["config_control_kind"] == "rmtc-ff" and props["config_loop_period_s"] == 0.001
    assert props["config_drives_channel"] == virtual_channel

    # events: enabled at start, drives' states, disabled at the end
    faults = [e.text for e in c.texts[EVENTS_FAULTS]]
    assert faults[0] == "enable: enabled" and not any("trip" in t for t in faults)
    for name in ("coarse", "fine"):
        states = [e.text for e in c.texts[drive_event_path(name)]]
        assert states[0] == f"{name}: enabled" and states[-1] == f"{name}: disabled", (name, states)


def test_drive_fault_is_recorded_as_events(virtual_channel: str, tmp_path: Path) -> None:
    rrd = tmp_path / "fault.rrd"
    fault = FaultSpec(kind=FaultKind.DRIVE_FAULT, at_s=0.15, stage="fine", error_code=0x2310, error_register=0x02)
    n, daemon_cycles, summary, _ = _record(_cfg(virtual_channel, fault), rrd)
    assert summary["faults"] == 1 and "0x2310" in str(summary["fault"]), summary
    assert n == daemon_cycles
    c = read_rrd(rrd)
    _assert_complete(c, n)
    trips = [e for e in c.texts[EVENTS_FAULTS] if e.text.startswith("trip:")]
    assert len(trips) == 1 and trips[0].level == "ERROR", c.texts[EVENTS_FAULTS]
    assert "drive_fault" in trips[0].text and "0x2310" in trips[0].text
    assert 0 < trips[0].cycle < n
    fine = c.texts[drive_event_path("fine")]
    assert any(e.text.startswith("fine: fault") and e.level == "ERROR" for e in fine), [e.text for e in fine]
    # the trip cuts the effort: after it the commands are zero
    u = c.scalars["coarse/u_v"].values
    assert np.all(u[trips[0].cycle + 1:] == 0.0)


def test_cli_demo_rrd_matches_its_json(tmp_path: Path) -> None:
    rrd = tmp_path / "demo.rrd"
    proc = subprocess.run([sys.executable, "-m", "rmtc_hil", "demo", "--rrd", str(rrd), "--json"],
                          capture_output=True, text=True, check=False, env=ENV, timeout=180)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["faults"] == 0 and out["recording"] == str(rrd)
    c = read_rrd(rrd)
    _assert_complete(c, int(out["cycles"]))
    assert c.properties["rmtc"]["source"] == "demo"


def test_sigterm_mid_move_leaves_a_complete_recording(tmp_path: Path) -> None:
    cfg_text = (REPO / "configs" / "demo.yaml").read_text()
    assert "moves_m: [0.05, -0.03, 0.08, 0.0]" in cfg_text and "channel: rmtc-demo" in cfg_text
    cfg_text = cfg_text.replace("moves_m: [0.05, -0.03, 0.08, 0.0]", "moves_m: []")
    cfg_text = cfg_text.replace("channel: rmtc-demo", f"channel: rrd-run-{os.getpid()}")
    cfg_file = tmp_path / "run.yaml"
    cfg_file.write_text(cfg_text)
    sock = str(tmp_path / "ctl.sock")
    rrd = tmp_path / "run.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "rmtc_hil", "run", str(cfg_file), "--rrd", str(rrd),
                             "--socket", sock], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        deadline = time.monotonic() + 60
        while not os.path.exists(sock):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the daemon never opened its control socket"
            time.sleep(0.05)
        # the socket is claimed before the drives are enabled: wait for the loop's status
        while "mode" not in ctl_request(sock, {"cmd": "status"}):
            assert time.monotonic() < deadline, "the daemon never published a status"
            time.sleep(0.05)
        reply = ctl_request(sock, {"cmd": "move", "position_m": 0.05})
        assert reply["ok"] is True, reply
        # the 0.05 m move takes ~0.22 s: signal once the end point is under way but far from the target
        # (polled in-process: a client subprocess's own start and exit took up to the whole move on a
        # loaded machine, and the signal then arrived after it)
        while True:
            st = ctl_request(sock, {"cmd": "status"})
            y = float(st.get("endpoint_m") or 0.0)
            if y > 2e-3:
                break
            assert time.monotonic() < deadline, st
            time.sleep(0.002)
        assert y < 0.03, f"the move was nearly over before the signal: {y}"
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "drives disabled" in err
    m = re.search(r"stopped \((.*?)\) after (\d+) cycles", err)
    assert m is not None, err
    assert m.group(1) == "controlled stop complete"
    n = int(m.group(2))

    c = read_rrd(rrd)
    _assert_complete(c, n)
    assert c.properties["rmtc"]["source"] == "run"
    ref = c.scalars["endpoint/reference_m"].values
    pos = c.scalars["endpoint/position_m"].values
    # the move started, then the minimum-time stop ended it short of the target: the last cycles
    # show the reference decelerating to rest (the run ends when it is there), the stages on it
    assert 1e-3 < ref[-1] < 0.05 - 1e-3, ref[-1]
    assert np.max(ref) <= ref[-1] + 1e-12
    step = np.diff(ref[n - 21:])  # the reference's travel per cycle over the last 20 cycles
    assert np.all(step >= -1e-12) and np.all(np.diff(step) <= 1e-9), step
    # the last cycle's travel is at most one period of full deceleration, |ÿ|·T² ≤ (b + a·v)·T² ≈ 6 µm
    # (it depends on where the stop lands on the 1 ms grid); 20 cycles earlier it is ~100 µm
    assert step[-1] < 1e-5 < step[0]
    assert np.all(np.abs(pos[n - 20:] - ref[n - 20:]) < 50e-6)
    for name in ("coarse", "fine"):
        assert c.texts[drive_event_path(name)][-1].text == f"{name}: disabled", name


def test_demo_recording_is_complete_under_cpu_load(virtual_channel: str, tmp_path: Path) -> None:
    """The same checks with a busy process pinned to every CPU beside the run: once, on a loaded
    machine, the coarse drive's last recorded event was `enabled` (the final events lost)."""
    busy = []
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    for cpu in cpus:
        p = subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{cpu}}})\nwhile True: pass"])
        busy.append(p)
    try:
        test_demo_recording_is_complete_and_exact(virtual_channel + "-load", tmp_path)
    finally:
        for p in busy:
            p.kill()
            p.wait(10)

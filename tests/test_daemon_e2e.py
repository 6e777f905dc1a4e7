"""End to end: the daemon against the emulator on the virtual bus, in lockstep, on a simulated clock.

Every test ends with every drive disabled (checked on the emulated drives and on the master side).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rmtc_hil.app.compose import build_system
from rmtc_hil.config.emulator import FaultKind, FaultSpec
from rmtc_hil.config.system import SystemConfig, load_system, packaged_config
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.edge.drives.base import DriveState
from rmtc_hil.edge.loop import SimClock
from rmtc_hil.edge.telemetry import MemorySink, standard_channels
from rmtc_hil.errors import MoveRejected

REPO = Path(__file__).resolve().parents[1]


def _cfg(channel: str, **script: object) -> SystemConfig:
    cfg = load_system(packaged_config("demo.yaml"))
    em = dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus, channel=channel))  # type: ignore[arg-type]
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=channel), emulator=em)
    if script:
        cfg = dataclasses.replace(cfg, script=dataclasses.replace(cfg.script, **script))
    return cfg


def _with_faults(cfg: SystemConfig, *faults: FaultSpec) -> SystemConfig:
    assert cfg.emulator is not None
    return dataclasses.replace(cfg, emulator=dataclasses.replace(cfg.emulator, faults=tuple(faults)))


def _run(cfg: SystemConfig, seconds: float = 30.0, *, simulated: bool = True
         ) -> tuple[dict[str, object], MemorySink, list[DriveState]]:
    """Run the scripted moves; ``simulated``: on a SimClock (instant), else in real time (no RT)."""
    sink = MemorySink(standard_channels(cfg.dual))
    clock = SimClock() if simulated else None
    with build_system(cfg, clock=clock, sink=sink, realtime=False, source="test") as system:
        d = system.daemon
        d.finish_script()
        d.stop_on_fault = True
        system.run(duration_s=seconds, handle_signals=False)
        summary = d.summary()
        states = [dr.state for dr in system.group.drives]
        emulated = system.emulator
        assert emulated is not None
        # the emulated drives no longer apply torque (CiA 402: not OPERATION_ENABLED)
        summary["emulated_enabled"] = [e.state is co.Cia402State.OPERATION_ENABLED for e in emulated.cia402] + [
            a.axis_state is od.AxisState.CLOSED_LOOP_CONTROL for a in emulated.odrive]
    return summary, sink, states


def test_scripted_moves_settle_deterministically(virtual_channel: str) -> None:
    cfg = _cfg(virtual_channel)
    a, sink, states = _run(cfg)
    assert a["moves_completed"] == 4 and a["moves_settled"] == 4 and a["faults"] == 0
    assert a["max_following_error_m"] < 50e-6  # type: ignore[operator]
    assert all(s in (DriveState.DISABLED,) for s in states)
    assert a["emulated_enabled"] == [False, False]
    # exactly one telemetry sample per executed cycle, k consecutive
    k = sink.k
    assert len(k) > 1000 and list(k[:5]) == [0, 1, 2, 3, 4] and (k[1:] - k[:-1] == 1).all()
    b, sink2, _ = _run(_cfg(virtual_channel + "-b"))
    assert b["moves_settled"] == 4
    assert (sink.column("endpoint/position_m") == sink2.column("endpoint/position_m")).all()


def test_one_percent_frame_loss_still_settles(virtual_channel: str) -> None:
    cfg = _with_faults(_cfg(virtual_channel), FaultSpec(kind=FaultKind.DROP, at_s=0.0, duration_s=60.0,
                                                        probability=0.01))
    a, _, states = _run(cfg)
    assert a["faults"] == 0 and a["moves_settled"] == 4, a
    assert all(s is DriveState.DISABLED for s in states)


def test_20ms_burst_of_loss_trips_and_disables(virtual_channel: str) -> None:
    cfg = _with_faults(_cfg(virtual_channel), FaultSpec(kind=FaultKind.DROP, at_s=0.2, duration_s=0.02,
                                                        probability=1.0, stage="coarse"))
    a, _, states = _run(cfg)
    assert a["faults"] == 1 and "missing_frames" in str(a["fault"]), a
    assert all(s is DriveState.DISABLED for s in states)
    assert a["emulated_enabled"] == [False, False]


def test_drive_fault_with_emcy_mid_move_trips(virtual_channel: str) -> None:
    cfg = _with_faults(_cfg(virtual_channel), FaultSpec(kind=FaultKind.DRIVE_FAULT, at_s=0.15, stage="fine",
                                                        error_code=0x2310, error_register=0x02))
    a, sink, states = _run(cfg)
    assert a["faults"] == 1 and "drive_fault" in str(a["fault"]) and "0x2310" in str(a["fault"]), a
    assert DriveState.FAULT in states or all(s is DriveState.DISABLED for s in states)
    assert a["emulated_enabled"] == [False, False]
    assert any("trip" in e.text for e in sink.events)


def test_lost_heartbeat_trips(virtual_channel: str) -> None:
    cfg = _with_faults(_cfg(virtual_channel), FaultSpec(kind=FaultKind.LOST_HEARTBEAT, at_s=0.1, duration_s=5.0,
                                                        stage="coarse"))
    a, _, _ = _run(cfg, seconds=5.0)  # simulated clock: frames are stamped on it too
    assert a["faults"] == 1 and "heartbeat" in str(a["fault"]), a
    # and in real time
    a, _, _ = _run(cfg, seconds=5.0, simulated=False)
    assert a["faults"] == 1 and "heartbeat" in str(a["fault"]), a
    assert a["emulated_enabled"] == [False, False]


def test_move_beyond_limits_refused(virtual_channel: str) -> None:
    cfg = _cfg(virtual_channel, moves_m=())
    with build_system(cfg, clock=SimClock(), realtime=False) as system:
        with pytest.raises(MoveRejected, match="limit"):
            system.daemon.submit("move", 0.5)
        system.run(max_cycles=20, handle_signals=False)
    assert all(d.state is DriveState.DISABLED for d in system.group.drives)


def test_run_ctl_and_sigterm_controlled_stop(tmp_path: Path) -> None:
    """`rmtc-hil run` (in-process emulator from the config) + `ctl`; SIGTERM mid-move stops cleanly."""
    cfg_text = (REPO / "configs" / "demo.yaml").read_text().replace("moves_m: [0.05, -0.03, 0.08, 0.0]", "moves_m: []")
    cfg_text = cfg_text.replace("channel: rmtc-demo", f"channel: run-{os.getpid()}")
    cfg_file = tmp_path / "run.yaml"
    cfg_file.write_text(cfg_text)
    sock = str(tmp_path / "ctl.sock")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    proc = subprocess.Popen([sys.executable, "-m", "rmtc_hil", "run", str(cfg_file), "--socket", sock],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while not os.path.exists(sock):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.1)

        def ctl(*argv: str) -> dict[str, object]:
            out = subprocess.run([sys.executable, "-m", "rmtc_hil", "ctl", *argv, "--socket", sock, "--json"],
                                 capture_output=True, text=True, check=False, timeout=30)
            return dict(json.loads(out.stdout))

        # the socket is claimed before the drives are touched: status says so until the loop runs
        status = ctl("status")
        while "mode" not in status and time.monotonic() < deadline:
            assert status["ok"] is True and status.get("starting") is True, status
            time.sleep(0.1)
            status = ctl("status")
        assert status["ok"] is True and status["mode"] == "enabled"
        beyond = ctl("move", "0.5")
        assert beyond["ok"] is False and "limit" in str(beyond["error"])
        assert ctl("move", "0.05")["ok"] is True
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "drives disabled" in err
    assert not os.path.exists(sock)


def test_run_bad_yaml_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("drives: {protocol: cia402, axes: [{name: coarse, node_id: 1}]}\ncontrol: {kind: warp}\n")
    proc = subprocess.run([sys.executable, "-m", "rmtc_hil", "run", str(bad)], capture_output=True, text=True,
                          check=False, timeout=60)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    line = proc.stderr.strip().splitlines()
    assert len(line) == 1 and "bad.yaml" in line[0] and "control.kind" in line[0]


def test_bus_off_trips_and_disables(virtual_channel: str) -> None:
    """A SocketCAN bus-off error frame mid-move: trip, every drive disabled."""
    import can

    from rmtc_hil.core.protocol.can_errors import CAN_ERR_BUSOFF

    cfg = _cfg(virtual_channel)
    with build_system(cfg, clock=SimClock(), realtime=False) as system:
        d = system.daemon
        d.stop_on_fault = True
        system.loop.run(max_cycles=150)
        assert d.supervisor.fault is None and d.moves.active_move_id is not None  # mid-move
        system.group.transport.inject(
            can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8), is_extended_id=False)
        )
        system.loop.run(max_cycles=50)
        assert "bus" in d.supervisor.fault_text() and d.faults == 1
        emulated = [e.state is co.Cia402State.OPERATION_ENABLED for e in system.emulator.cia402]
    assert all(dr.state in (DriveState.DISABLED, DriveState.FAULT) for dr in system.group.drives)
    assert emulated == [False, False]


BAD_CONFIGS = {
    "syntax": ("drives: {protocol: cia402\n", "invalid YAML"),
    "unknown_key": ("drives: {protocol: cia402, axes: [{name: coarse, node_id: 1}]}\nloops: {}\n", "loops"),
    "wrong_type": ("drives: {protocol: cia402, axes: [{name: coarse, node_id: one}]}\n", "node_id"),
    "out_of_range": ("drives: {protocol: cia402, axes: [{name: coarse, node_id: 1}]}\nloop: {period_s: -1}\n",
                     "loop.period_s"),
    "bad_enum": ("drives: {protocol: canfd, axes: [{name: coarse, node_id: 1}]}\n", "drives.protocol"),
    "missing_section": ("control: {kind: rmtc}\n", "drives"),
    "empty": ("", "drives"),
    "not_a_mapping": ("- 1\n- 2\n", "mapping"),
    "axis_names": ("drives: {protocol: cia402, axes: [{name: x, node_id: 1}]}\n", "axes must be named"),
    "ptos_law": ("drives: {protocol: cia402, axes: [{name: coarse, node_id: 1}]}\ncontrol: {kind: ptos}\n",
                 "control.kind"),
}


@pytest.mark.parametrize("name", sorted(BAD_CONFIGS))
def test_run_rejects_bad_yaml_in_one_line(name: str, tmp_path: Path) -> None:
    text, needle = BAD_CONFIGS[name]
    f = tmp_path / f"{name}.yaml"
    f.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "rmtc_hil", "run", str(f)], capture_output=True, text=True,
                          check=False, timeout=60)
    assert proc.returncode == 2 and proc.stdout == "" and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f.name in lines[0] and needle in lines[0], lines


def _odrive(cfg: SystemConfig) -> SystemConfig:
    """The same dual stage as two ODrive CAN Simple axes (node ids 0, 1)."""
    from rmtc_hil.config.drives import DriveProtocol
    from rmtc_hil.core.protocol.scaling import DriveFamily

    assert cfg.emulator is not None
    axes = tuple(dataclasses.replace(a, node_id=i) for i, a in enumerate(cfg.drives.axes))
    stages = tuple(dataclasses.replace(s, node_id=i) for i, s in enumerate(cfg.emulator.stages))
    return dataclasses.replace(
        cfg, drives=dataclasses.replace(cfg.drives, protocol=DriveProtocol.ODRIVE, axes=axes),
        emulator=dataclasses.replace(cfg.emulator, family=DriveFamily.ODRIVE, stages=stages),
    )


def test_odrive_dual_stage_moves_settle(virtual_channel: str) -> None:
    """Regression: a torque left over from start-up used to pair the fine axis's command with the
    previous cycle (a one-sample delay on the fine stage: the moves never settled)."""
    a, _sink, states = _run(_odrive(_cfg(virtual_channel)))
    assert a["moves_completed"] == 4 and a["moves_settled"] == 4 and a["faults"] == 0, a
    assert a["max_following_error_m"] < 50e-6  # type: ignore[operator]
    assert all(s is DriveState.DISABLED for s in states)
    assert a["emulated_enabled"] == [False, False]  # the axes went back to IDLE


def test_fault_latches_until_clear_then_enable_and_move(virtual_channel: str) -> None:
    """EMCY trip -> enable refused while latched -> clear -> enable re-walks the drives -> a move settles."""
    cfg = _with_faults(_cfg(virtual_channel, moves_m=(0.02,)),
                       FaultSpec(kind=FaultKind.DRIVE_FAULT, at_s=0.05, stage="coarse", error_code=0x2310))
    # real time: clear and enable block the loop while the emulator answers from its own thread on
    # the monotonic clock, so the loop must be on that clock too
    with build_system(cfg, realtime=False) as system:
        d, loop = system.daemon, system.loop
        loop.run(max_cycles=200)
        assert d.supervisor.tripped and "0x2310" in d.supervisor.fault_text()
        assert all(dr.state in (DriveState.DISABLED, DriveState.FAULT) for dr in system.group.drives)
        d.submit("enable")
        loop.run(max_cycles=5)
        assert d.supervisor.tripped and "clear it first" in str(d.last_command_error)
        d.submit("clear")
        loop.run(max_cycles=300)  # the drives' quick stop runs out (the frictionless fine stage coasts)
        assert not d.supervisor.tripped and all(dr.state is not DriveState.FAULT for dr in system.group.drives)
        d.submit("enable")
        loop.run(max_cycles=5)
        assert all(dr.state is DriveState.ENABLED for dr in system.group.drives), (
            d.last_command_error, d.supervisor.mode)
        d.submit("move", 0.03)
        loop.run(max_cycles=1000)
        assert d.moves.settled >= 1 and abs(sum(d.positions) - 0.03) < 10e-6 and not d.supervisor.tripped


def _rate_limited(channel: str, du_max: float) -> SystemConfig:
    cfg = _cfg(channel, moves_m=(0.05, 0.0))
    safety = dataclasses.replace(cfg.safety, coarse=dataclasses.replace(cfg.safety.coarse, du_max_v_per_s=du_max))
    return dataclasses.replace(cfg, safety=safety)


def _clamped_run(cfg: SystemConfig, feed_back: bool) -> tuple[dict[str, object], MemorySink]:
    sink = MemorySink(standard_channels(cfg.dual))
    with build_system(cfg, clock=SimClock(), sink=sink, realtime=False, source="test") as system:
        d = system.daemon
        if not feed_back:  # the law as it was: it never hears what the supervisor actually sent
            d.law.record_sent = lambda *u: None  # type: ignore[method-assign]
        d.finish_script()
        d.stop_on_fault = True
        system.run(duration_s=5.0, handle_signals=False)
        summary = d.summary()
    return summary, sink


def test_observer_is_fed_the_command_the_supervisor_sent(virtual_channel: str) -> None:
    """A du/dt clamp of 300 V/s (0.3 V per period) bites at every acceleration jump of the moves. Fed
    the clamped command, the coarse observer's ψ̂ peaks at 0.38 V (0.1 V friction + the clamp's
    transient) and every move settles; fed the law's own unclamped output, it takes the clamp for a
    disturbance and peaks at 0.74 V (measured; at 150 V/s, where the MTT is no longer trackable, 2.5 V)."""
    cfg = _rate_limited(virtual_channel, 300.0)
    fixed, sink = _clamped_run(cfg, feed_back=True)
    u = sink.column("coarse/u_v")
    assert max(abs(float(x)) for x in (u[1:] - u[:-1])) <= 0.3 + 1e-9  # the clamp did bite, and held
    assert fixed["faults"] == 0 and fixed["moves_settled"] == fixed["moves_completed"] == 2, fixed
    psi_fixed = float(abs(sink.column("coarse/psi_hat_v")).max())
    assert psi_fixed < 0.5, psi_fixed  # friction 0.1 V + model error: bounded
    before, sink_b = _clamped_run(_rate_limited(virtual_channel + "-b", 300.0), feed_back=False)
    psi_before = float(abs(sink_b.column("coarse/psi_hat_v")).max())
    assert psi_before > 1.6 * psi_fixed, (psi_before, psi_fixed)
    print(json.dumps({"psi_max_v": {"fed_sent": psi_fixed, "fed_own_output": psi_before},
                      "settled": {"fed_sent": fixed["moves_settled"], "fed_own_output": before["moves_settled"]},
                      "faults": {"fed_sent": fixed["faults"], "fed_own_output": before["faults"]}}))


class _RecordingCtl:
    """The two calls the cycle makes on a ctl server: no requests, and the snapshots handed over."""

    def __init__(self) -> None:
        self.published: list[dict[str, object]] = []

    def poll(self) -> None:
        return None

    def publish(self, status: dict[str, object]) -> None:
        self.published.append(status)


@pytest.mark.parametrize("with_ctl", [False, True])
def test_status_snapshot_is_built_for_ctl_only(virtual_channel: str, with_ctl: bool) -> None:
    """Every status_every cycles with a ctl server (a new dict each time); none without one (bench, demo)."""
    cfg = _cfg(virtual_channel, moves_m=(0.01,))
    ctl = _RecordingCtl()
    with build_system(cfg, clock=SimClock(), realtime=False, source="test") as system:
        d = system.daemon
        if with_ctl:
            d.ctl = ctl  # type: ignore[assignment]
        d.finish_script()
        system.run(duration_s=5.0, handle_signals=False)
        cycles = d.cycles
    if not with_ctl:
        assert d.status == {}
        return
    every = cfg.loop.status_every_cycles
    assert [s["cycle"] for s in ctl.published] == list(range(0, cycles, every))
    assert len({id(s) for s in ctl.published}) == len(ctl.published)  # never one dict mutated in place
    last = ctl.published[-1]
    assert last["mode"] == "enabled" and len(last["positions_m"]) == 2  # type: ignore[arg-type]
    assert cycles - every <= last["cycle"] < cycles  # type: ignore[operator]

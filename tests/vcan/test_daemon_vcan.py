"""The daemon (``rmtc-hil run``) against the emulator (``rmtc-hil emulate``) on a real SocketCAN vcan0,
the two in SEPARATE PROCESSES, this test process watching the bus with its own socket (like candump).

* CiA 402, lockstep emulator: a sequence of moves commanded over the control socket (the first with
  the ``rmtc-hil ctl`` command itself) settles as the offline simulator (:mod:`rmtc_hil.core.sim`)
  predicts for the same plant and law; then SIGTERM mid-move: controlled stop, exit 0, every
  drive's statusword (TPDO1) no longer OPERATION_ENABLED.
* CiA 402, lockstep emulator: kill -9 of the daemon mid-move: both drives fault
  themselves with EMCY 0x8130 once the master's heartbeat has been silent for their consumer time
  (0x1016, written by the daemon from ``drives.master_heartbeat_timeout_s``).
* ODrive, lockstep emulator: kill -9 mid-move: the axes' watchdog expires and their heartbeats
  show IDLE with WATCHDOG_TIMER_EXPIRED.
* Bus-off: an error frame with the bus-off class fed onto vcan0 mid-move trips the daemon (in this
  process, with its in-process emulator), which disables every drive (statusword on the bus).

The daemon and the emulator are ``rmtc-hil run`` / ``rmtc-hil emulate`` entered through
``rmtc_hil.cli.main`` in processes FORKED from this one (a fresh interpreter costs a minute of
imports in the VM); the first move goes through the ``rmtc-hil ctl`` command itself.

Everything is observed on the bus: SYNC k indexes the samples, TPDO1 / Get_Encoder_Estimates carry
the positions, RPDO1 / Set_Input_Torque the commands. Timeouts are generous (the guest CPU is
emulated); the only timing assertions are the drives' own timeouts, measured with the kernel's
receive timestamps of the frames on the bus.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

import rmtc_hil.app.emulate
import rmtc_hil.app.run
import rmtc_hil.cli
from rmtc_hil.config.emulator import load_emulator_config
from rmtc_hil.config.system import SystemConfig, load_system
from rmtc_hil.core import sim
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.core.protocol.can_errors import CAN_ERR_BUSOFF
from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.edge.ctl import request
from rmtc_hil.edge.drives.base import DriveState

pytestmark = pytest.mark.vcan
# imported here, once, so that the forked daemon and emulator processes inherit them (rerun,
# canopen, ...: a minute of imports per process on the VM's emulated CPU)
_PRELOADED = (rmtc_hil.app.emulate, rmtc_hil.app.run, rmtc_hil.cli)
T0 = time.monotonic()


def phase(what: str) -> None:
    """A time stamp in the test's output (shown with -s or on failure): where the VM's time goes."""
    print(f"[{time.monotonic() - T0:7.1f} s] {what}", flush=True)

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
CHANNEL = "vcan0"
START_TIMEOUT_S = 180.0  #: a fresh interpreter in the VM needs many seconds to import numpy/can/canopen
MOVE_TIMEOUT_S = 120.0  #: one move, wall time (the plant may run slower than real time in the VM)
EXIT_TIMEOUT_S = 120.0
NODES_402 = (1, 2)
NODES_ODRIVE = (0, 1)
WATCHDOG_BIT = 0x01000000  #: ODrive.Error.WATCHDOG_TIMER_EXPIRED
EMCY_HEARTBEAT = 0x8130  #: CiA 301: life guard / heartbeat error
DEPARTURE_M = 50e-6  #: a move has begun when the end point is this far from where it rested


# --------------------------------------------------------------------------- processes and the bus


class BusRecorder:
    """Every frame on vcan0 (kernel receive timestamps) from its own socket, like candump.

    No thread (the daemon and the emulator are forked from this process): :meth:`pump` drains the
    socket (4 MiB receive buffer) and every wait below pumps."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.frames: list[can.Message] = []
        self.syncs = 0

    def pump(self) -> None:
        while (m := self.bus.recv(timeout=0)) is not None:
            self.frames.append(m)
            self.syncs += m.arbitration_id == co.COB_SYNC

    def wait_for(self, pred: Callable[[can.Message], bool], timeout_s: float, start: int = 0) -> can.Message:
        """The first frame from index ``start`` on that satisfies ``pred`` (waits for it)."""
        deadline = time.monotonic() + timeout_s
        i = start
        while True:
            self.pump()
            for m in self.frames[i:]:
                if pred(m):
                    return m
            i = len(self.frames)
            assert time.monotonic() < deadline, f"no such frame on {CHANNEL} within {timeout_s} s"
            time.sleep(0.02)

    def wait_syncs(self, n: int, timeout_s: float = MOVE_TIMEOUT_S) -> None:
        """Until ``n`` more SYNCs (plant periods, in lockstep) have passed."""
        self.pump()
        goal = self.syncs + n
        self.wait_for(lambda m: self.syncs >= goal, timeout_s, start=len(self.frames))


@pytest.fixture
def recorder(vcan_bus: Callable[..., can.BusABC]) -> BusRecorder:
    return BusRecorder(vcan_bus())


def _child(argv: list[str], out: str) -> None:
    """A forked child: ``rmtc-hil ARGV`` through the console script's entry point, stderr to ``out``."""
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    # pytest's capture replaced sys.stdout/sys.stderr (not fd 1/2) in this process: point them at the file
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from rmtc_hil.cli import main

    rc = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


@dataclass
class Child:
    proc: Any  #: multiprocessing.Process (fork)
    log: Path

    def signal(self, sig: int) -> tuple[int, str]:
        assert self.proc.pid is not None
        os.kill(self.proc.pid, sig)
        self.proc.join(EXIT_TIMEOUT_S)
        assert self.proc.exitcode is not None, "the process did not exit"
        return int(self.proc.exitcode), self.log.read_text()


@dataclass
class Procs:
    """The processes of one test: ``rmtc-hil emulate`` and ``rmtc-hil run`` FORKED from this one and
    entering through ``rmtc_hil.cli.main`` (as the console script does): a fresh interpreter would
    spend a minute importing numpy/canopen/rerun on the emulated CPU. Killed at the end if alive."""

    tmp: Path
    started: list[Child] = field(default_factory=list)

    def spawn(self, name: str, *argv: str) -> Child:
        log = self.tmp / f"{name}.log"
        ctx = multiprocessing.get_context("fork")
        p = ctx.Process(target=_child, args=(list(argv), str(log)), name=name, daemon=True)
        p.start()
        c = Child(p, log)
        self.started.append(c)
        return c

    def emulator(self, config: str) -> Child:
        return self.spawn("emulate", "emulate", str(CONFIGS / config), "--interface", "socketcan",
                          "--channel", CHANNEL, "--duration", "900")

    def daemon(self, config: str, sock: str, rec: BusRecorder) -> Child:
        c = self.spawn("run", "run", str(CONFIGS / config), "--socket", sock)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not os.path.exists(sock):
            rec.pump()
            if not c.proc.is_alive():
                pytest.fail(f"the daemon exited ({c.proc.exitcode}) before opening its socket: {c.log.read_text()}")
            assert time.monotonic() < deadline, "the daemon did not open its control socket"
            time.sleep(0.1)
        # the socket is claimed before the drives are touched: the loop runs once status has a mode
        while "mode" not in ctl(sock, "status"):
            rec.pump()
            if not c.proc.is_alive():
                pytest.fail(f"the daemon exited ({c.proc.exitcode}) during start-up: {c.log.read_text()}")
            assert time.monotonic() < deadline, "the daemon did not start its loop"
            time.sleep(0.1)
        return c


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    ps = Procs(tmp_path)
    yield ps
    for c in ps.started:
        if c.proc.is_alive():
            c.proc.kill()
        c.proc.join(30)


def ctl(sock: str, cmd: str, position_m: float | None = None) -> dict[str, Any]:
    """One request on the daemon's control socket (the protocol ``rmtc-hil ctl`` speaks)."""
    obj: dict[str, Any] = {"cmd": cmd}
    if position_m is not None:
        obj["position_m"] = position_m
    return request(sock, obj, timeout_s=30.0)


def ctl_cli(sock: str, *argv: str) -> dict[str, Any]:
    """``rmtc-hil ctl ... --json`` as a user runs it (imports little: a few seconds in the VM)."""
    out = subprocess.run([sys.executable, "-m", "rmtc_hil", "ctl", *argv, "--socket", sock, "--json"],
                         capture_output=True, text=True, check=False, timeout=START_TIMEOUT_S, cwd=ROOT)
    assert "Traceback" not in out.stderr, out.stderr
    return dict(json.loads(out.stdout))


def settled(n: int) -> Callable[[dict[str, Any]], bool]:
    return lambda st: bool(st.get("moves_settled", 0) >= n)


def wait_status(sock: str, rec: BusRecorder, pred: Callable[[dict[str, Any]], bool],
                timeout_s: float = MOVE_TIMEOUT_S) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        rec.pump()
        st = ctl(sock, "status")
        if pred(st):
            return st
        assert time.monotonic() < deadline, f"status never satisfied the condition: {st}"
        time.sleep(0.1)


# --------------------------------------------------------------------------- the bus as a trace


@dataclass
class Trace:
    """Per cycle k (k = index of the SYNC, or of the closed command cycle for ODrive): the end point
    measured by the drives (m) and the coarse command (V)."""

    y: np.ndarray
    u1: np.ndarray


def cia402_trace(frames: list[can.Message], scaling: Sequence[AxisScaling]) -> Trace:
    """SYNC k: the TPDO1s that follow carry y(t_k), the RPDO1s u_k (lockstep order on the bus)."""
    k = -1
    y = {1: [], 2: []}  # type: dict[int, list[float]]
    u: list[float] = []
    for m in frames:
        arb = m.arbitration_id
        if arb == co.COB_SYNC:
            k += 1
        elif k < 0:
            continue
        elif arb in (0x181, 0x182):
            node = arb - 0x180
            _sw, counts = co.decode_tpdo1(m.data)
            ys = y[node]
            while len(ys) < k:  # a missing TPDO: hold (never seen in these runs)
                ys.append(ys[-1] if ys else 0.0)
            if len(ys) == k:
                ys.append(scaling[node - 1].position_m_from_counts(counts))
        elif arb == 0x201:
            _cw, permille = co.decode_rpdo1(m.data)
            while len(u) < k:
                u.append(u[-1] if u else 0.0)
            if len(u) == k:
                u.append(scaling[0].u_v_from_torque_permille(permille))
    n = min(len(y[1]), len(y[2]), len(u))
    return Trace(np.array(y[1][:n]) + np.array(y[2][:n]), np.array(u[:n]))


@dataclass(frozen=True)
class MoveMetrics:
    """One move on a measured end-point series, the same way for the bus trace and the simulator."""

    departure_k: int  #: first cycle more than DEPARTURE_M from the rest position
    settle_s: float | None  #: from departure to the last entry into ±band around the target
    final_error_m: float  #: |mean of the last FINAL_SAMPLES − target|


FINAL_SAMPLES = 50
SETTLE_TOLERANCE_S = 0.010  #: |settle(daemon + emulator) − settle(simulator)|; measured on the host: ≤ 1 ms
FINAL_ERROR_M = 5e-6  #: |mean of the last FINAL_SAMPLES − target| (the band is 10 µm, the noise 1 µm)
KILL_MARGIN_S = 0.5  #: the emulator notices a silent master within its service period; the VM is slow


def move_metrics(y: np.ndarray, k_cmd: int, end: int, target_m: float, period_s: float,
                 band_m: float) -> MoveMetrics:
    off = np.flatnonzero(np.abs(y[k_cmd:end] - y[k_cmd]) > DEPARTURE_M)
    assert off.size, f"no motion after cycle {k_cmd}"
    dep = k_cmd + int(off[0])
    outside = np.flatnonzero(np.abs(y[dep:end] - target_m) > band_m)
    first_in = 0 if outside.size == 0 else int(outside[-1]) + 1
    settle = first_in * period_s if dep + first_in < end - FINAL_SAMPLES else None  # must stay in the band
    final = abs(float(np.mean(y[end - FINAL_SAMPLES:end])) - target_m)
    return MoveMetrics(dep, settle, final)


def simulate_move(cfg: SystemConfig, plant: tuple[StageParams, StageParams], start_m: float, target_m: float,
                  noise_std_m: float, resolution_m: float, duration_s: float = 1.0) -> MoveMetrics:
    """The offline simulator's metrics for the same plant, law (the designed gains), drive timing, period
    and move (measured end point)."""
    from rmtc_hil.app.compose import control_timing, design_gains

    cfg = design_gains(cfg)
    c = cfg.control
    assert c.fine is not None
    period = cfg.loop.period_s
    sc = sim.DualStageScenario(
        coarse=plant[0], fine=plant[1], coarse_nominal=sim.Nominal(c.nominal.a, c.nominal.b),
        fine_nominal=sim.Nominal(c.fine.nominal.a, c.fine.nominal.b), fine_range_m=c.fine.range_m,
        distance_m=target_m - start_m, start_m=start_m, coarse_controller=c.kind, coarse_gains=c.gains,
        fine_gains=c.fine.gains, nmc=c.nmc, trajectory_coulomb=c.plan_coulomb_v / c.u_plan_v,
        sensor=sim.Sensor(noise_std_m, resolution_m),
        settings=sim.SimSettings(period_s=period, duration_s=duration_s, settle_band_m=c.settle_band_m,
                                 timing=control_timing(cfg)),
    )
    y = sim.run(sc, seed=0).series["y_meas"]
    return move_metrics(y, 0, len(y), target_m, period, c.settle_band_m)


# --------------------------------------------------------------------------- CiA 402


def _tpdo_states(frames: list[can.Message]) -> dict[int, co.Cia402State]:
    """The CiA 402 state in each node's last TPDO1."""
    out: dict[int, co.Cia402State] = {}
    for m in frames:
        if m.arbitration_id - 0x180 in NODES_402:
            out[m.arbitration_id - 0x180] = co.state_from_statusword(co.decode_tpdo1(m.data)[0])
    return out


def _sdo_state(rec: BusRecorder, node: int) -> co.Cia402State:
    """Statusword 0x6041 by an expedited SDO upload from the recorder's socket."""
    start = len(rec.frames)
    rec.bus.send(can.Message(arbitration_id=co.cob_id(co.FrameKind.SDO_RX, node),
                             data=co.encode_sdo_upload_request(0x6041, 0), is_extended_id=False))
    ans = rec.wait_for(lambda m: m.arbitration_id == co.cob_id(co.FrameKind.SDO_TX, node), 30.0, start)
    sw = co.decode_value(co.DataType.UNSIGNED16, co.decode_sdo_response(ans.data).data)
    return co.state_from_statusword(int(sw))


def _start_cia402(procs: Procs, rec: BusRecorder, sock: str) -> tuple[Child, Child]:
    phase("start emulator")
    emu = procs.emulator("vcan-emulator-cia402.yaml")
    rec.wait_for(lambda m: m.arbitration_id == 0x702, START_TIMEOUT_S)  # both nodes booted
    phase("emulator up; start daemon")
    daemon = procs.daemon("vcan-daemon-cia402.yaml", sock, rec)
    st = wait_status(sock, rec, lambda st: st.get("mode") is not None, 60.0)
    phase("daemon up")
    assert st["mode"] == "enabled", st
    return emu, daemon


def _emulator_summary(log: str) -> dict[str, Any]:
    return dict(json.loads(log.strip().splitlines()[-1].removeprefix("rmtc-hil emulate: ")))


def test_cia402_lockstep_moves_match_sim_then_sigterm(procs: Procs, recorder: BusRecorder, tmp_path: Path) -> None:
    sock = str(tmp_path / "ctl.sock")
    cfg = load_system(CONFIGS / "vcan-daemon-cia402.yaml")
    em, scaling = load_emulator_config(CONFIGS / "vcan-emulator-cia402.yaml")
    emu, daemon = _start_cia402(procs, recorder, sock)
    targets = (0.02, -0.01)
    k_cmd: list[int] = []
    for i, target in enumerate(targets):
        recorder.pump()
        k_cmd.append(recorder.syncs - 1)
        reply = ctl_cli(sock, "move", str(target)) if i == 0 else ctl(sock, "move", target)
        assert reply["ok"] is True, reply
        wait_status(sock, recorder, settled(i + 1))
        phase(f"move {i + 1} settled")
        recorder.wait_syncs(FINAL_SAMPLES + 100)  # rests in the band: the final-error window
    recorder.pump()
    k_end = recorder.syncs - 1
    status = ctl(sock, "status")
    assert status["faults"] == 0 and status["mode"] == "enabled", status
    # SIGTERM mid-move: a controlled stop, exit 0, both drives disabled
    assert ctl(sock, "move", 0.05)["ok"] is True
    y_rest = status["endpoint_m"]
    wait_status(sock, recorder, lambda st: abs(st["endpoint_m"] - y_rest) > 1e-3)
    n_before = len(recorder.frames)
    phase("SIGTERM")
    rc, log = daemon.signal(signal.SIGTERM)
    phase("daemon exited")
    assert rc == 0, log
    assert "Traceback" not in log and "drives disabled" in log and "controlled stop" in log, log
    recorder.pump()
    after = recorder.frames[n_before:]
    states = _tpdo_states(after)
    assert set(states) == set(NODES_402) and co.Cia402State.OPERATION_ENABLED not in states.values(), states
    rc, elog = emu.signal(signal.SIGTERM)
    summary = _emulator_summary(elog)
    assert rc == 0 and summary["faults"] == 0 and summary["heartbeat_timeouts"] == 0, elog

    # the moves as the offline simulator predicts them (same plant, law, period, noise level, counts)
    trace = cia402_trace(recorder.frames, scaling)
    plant = (em.stages[0].plant, em.stages[1].plant)
    bounds = [*k_cmd[1:], k_end]
    for target, k0, k1 in zip(targets, k_cmd, bounds, strict=True):
        got = move_metrics(trace.y, k0, k1, target, cfg.loop.period_s, cfg.control.settle_band_m)
        want = simulate_move(cfg, plant, float(trace.y[k0]), target, em.stages[0].noise_std_m,
                             scaling[0].resolution_m)
        print(f"move to {target} m: daemon/emulator settle {got.settle_s} s, final error {got.final_error_m:.2e} m;"
              f" simulator {want.settle_s} s, {want.final_error_m:.2e} m")
        assert got.settle_s is not None and want.settle_s is not None
        assert abs(got.settle_s - want.settle_s) <= SETTLE_TOLERANCE_S, (got, want)
        assert got.final_error_m <= FINAL_ERROR_M and want.final_error_m <= FINAL_ERROR_M, (got, want)
    print(f"daemon in the VM: {status['cycles']} cycles, {status['overruns']} overruns, "
          f"lateness p99 {status['lateness_p99_s']} s, compute p50 {status['compute_p50_s']} s")


def test_cia402_kill9_drives_disable_within_consumer_timeout(procs: Procs, recorder: BusRecorder,
                                                             tmp_path: Path) -> None:
    sock = str(tmp_path / "ctl.sock")
    cfg = load_system(CONFIGS / "vcan-daemon-cia402.yaml")
    timeout_s = cfg.drives.master_heartbeat_timeout_s
    master_hb = co.cob_id(co.FrameKind.HEARTBEAT, cfg.drives.master_node_id)
    emu, daemon = _start_cia402(procs, recorder, sock)
    assert ctl(sock, "move", 0.05)["ok"] is True
    wait_status(sock, recorder, lambda st: abs(st["endpoint_m"]) > 1e-3)  # mid-move, torque on
    phase("SIGKILL")
    daemon.signal(signal.SIGKILL)
    emcy = {n: co.cob_id(co.FrameKind.EMCY, n) for n in NODES_402}
    got: dict[int, can.Message] = {}
    start = 0
    while len(got) < len(NODES_402):
        m = recorder.wait_for(lambda m: m.arbitration_id in emcy.values(), timeout_s + 30.0, start)
        start = recorder.frames.index(m) + 1
        if co.decode_emcy(m.data).error_code == EMCY_HEARTBEAT:
            got[m.arbitration_id - 0x80] = m
    last_hb = max(m.timestamp for m in recorder.frames if m.arbitration_id == master_hb)
    for node, m in got.items():
        silent_s = m.timestamp - last_hb
        print(f"node {node}: EMCY 0x8130 {silent_s * 1e3:.0f} ms after the master's last heartbeat "
              f"(consumer time {timeout_s * 1e3:.0f} ms)")
        assert timeout_s - 0.01 <= silent_s <= timeout_s + KILL_MARGIN_S, silent_s
        assert _sdo_state(recorder, node) is co.Cia402State.FAULT  # torque off: not OPERATION_ENABLED
    rc, elog = emu.signal(signal.SIGTERM)
    summary = _emulator_summary(elog)
    assert rc == 0 and summary["heartbeat_timeouts"] == len(NODES_402), elog


# --------------------------------------------------------------------------- ODrive


def test_odrive_kill9_watchdog_disarms_the_axes(procs: Procs, recorder: BusRecorder,
                                                                  tmp_path: Path) -> None:
    sock = str(tmp_path / "ctl.sock")
    em, _ = load_emulator_config(CONFIGS / "vcan-emulator-odrive.yaml")
    watchdog_s = em.odrive.watchdog_timeout_s
    hb_period_s = em.odrive.heartbeat_period_s
    hb_ids = {od.arbitration_id(n, od.CommandId.HEARTBEAT): n for n in NODES_ODRIVE}
    torque_ids = {od.arbitration_id(n, od.CommandId.SET_INPUT_TORQUE): n for n in NODES_ODRIVE}
    phase("start ODrive emulator")
    emu = procs.emulator("vcan-emulator-odrive.yaml")
    recorder.wait_for(lambda m: m.arbitration_id in hb_ids, START_TIMEOUT_S)
    daemon = procs.daemon("vcan-daemon-odrive.yaml", sock, recorder)
    assert wait_status(sock, recorder, lambda st: st.get("mode") is not None, 60.0)["mode"] == "enabled"
    phase("daemon up")
    # a move settles on the ODrive's real timing (odrive-async: torque on reception, encoder on the
    # drive's own clock) with the daemon and the emulator in separate processes
    assert ctl(sock, "move", 0.02)["ok"] is True
    st = wait_status(sock, recorder, settled(1))
    assert st["faults"] == 0 and abs(st["endpoint_m"] - 0.02) < 20e-6, st
    phase("move settled")
    assert ctl(sock, "move", 0.05)["ok"] is True
    wait_status(sock, recorder, lambda st: st["endpoint_m"] > 1e-3)  # mid-move, torque on
    phase("SIGKILL")
    daemon.signal(signal.SIGKILL)
    kill_index = len(recorder.frames)
    disarmed: dict[int, can.Message] = {}
    start = 0
    while len(disarmed) < len(NODES_ODRIVE):
        m = recorder.wait_for(lambda m: m.arbitration_id in hb_ids and not m.is_remote_frame, watchdog_s + 30.0,
                              start)
        start = recorder.frames.index(m) + 1
        beat = od.decode(m.arbitration_id, m.data)[1]
        assert isinstance(beat, od.Heartbeat)
        if beat.axis_state is od.AxisState.IDLE and beat.axis_error & WATCHDOG_BIT:
            disarmed.setdefault(hb_ids[m.arbitration_id], m)
    for node, m in disarmed.items():
        last_cmd = max(f.timestamp for f in recorder.frames[:kill_index + 1000]
                       if torque_ids.get(f.arbitration_id) == node)
        silent_s = m.timestamp - last_cmd
        print(f"axis {node}: heartbeat IDLE + WATCHDOG_TIMER_EXPIRED {silent_s * 1e3:.0f} ms after its last "
              f"command (watchdog {watchdog_s * 1e3:.0f} ms, heartbeat every {hb_period_s * 1e3:.0f} ms)")
        assert watchdog_s - 0.01 <= silent_s <= watchdog_s + hb_period_s + KILL_MARGIN_S, silent_s
    rc, elog = emu.signal(signal.SIGTERM)
    summary = _emulator_summary(elog)
    assert rc == 0 and summary["watchdog_timeouts"] == len(NODES_ODRIVE), elog


# --------------------------------------------------------------------------- bus-off (last: threads in this process)

def test_cia402_bus_off_error_frame_trips_and_disables(recorder: BusRecorder) -> None:
    """A bus-off error frame on vcan0 (as a controller reports it: CAN_ERR_BUSOFF) mid-move: the
    daemon's transport decodes it, the supervisor trips (latched), every drive is disabled.

    The daemon and the emulator run in THIS process here (the composition root's in-process
    emulator, serviced in the loop's thread) on the real vcan0: what is under test is SocketCAN's
    error-frame path into the daemon, not the process boundary (tested above)."""
    from rmtc_hil.app.compose import build_system

    cfg = load_system(CONFIGS / "vcan-daemon-cia402.yaml")
    em, _ = load_emulator_config(CONFIGS / "vcan-emulator-cia402.yaml")
    cfg = dataclasses.replace(cfg, emulator=em)
    injector = recorder.bus
    with build_system(cfg, realtime=False, source="test") as system:
        d = system.daemon
        d.stop_on_fault = True
        emulator_peer = d.peer
        assert emulator_peer is not None
        service = emulator_peer.service

        def peer(now_ns: int) -> None:  # the in-process emulator, plus the error frame at cycle 100
            service(now_ns)
            if d.cycles == 100:
                injector.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, data=bytes(8), is_error_frame=True,
                                          is_extended_id=False))

        d.peer = dataclasses.replace(emulator_peer, service=peer)
        d.submit("move", 0.05)
        result = system.run(duration_s=60.0, handle_signals=False)
        summary = d.summary()
        drives = [dr.state for dr in system.group.drives]
        emulated = [e.state for e in system.emulator.cia402]
        bus_state = system.group.transport.bus_state
    phase(f"bus-off: {result.stop_reason}")
    assert result.cycles < 1000 and "fault" in result.stop_reason, result
    assert summary["fault"] is not None and "bus_off" in str(summary["fault"]), summary
    assert bus_state.value == "bus_off"
    assert all(s is not DriveState.ENABLED for s in drives), drives
    assert co.Cia402State.OPERATION_ENABLED not in emulated, emulated
    recorder.pump()
    assert co.Cia402State.OPERATION_ENABLED not in _tpdo_states(recorder.frames).values()


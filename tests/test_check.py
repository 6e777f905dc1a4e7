"""``rmtc-hil check``: the preflight against the emulator on python-can's in-process ``virtual`` bus.

A correctly configured emulator passes every check (CiA 402 and ODrive); each misconfiguration gives
exactly one FAIL line that names it (a wrong node id, a reversed polarity, a wrong rated torque, and
more); every drive ends disabled; the CLI's lines, JSON and exit codes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import canopen
import pytest
import yaml

from rmtc_hil.app.check import CheckOptions, DirectionTest, run_checks
from rmtc_hil.config.drives import DriveProtocol
from rmtc_hil.config.emulator import FaultKind, FaultSpec, StageConfig
from rmtc_hil.config.system import SystemConfig, load_system, packaged_config
from rmtc_hil.core import preflight as pf
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.preflight import CheckId, CheckResult, Report, Status
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.core.protocol.scaling import DriveFamily
from rmtc_hil.edge.emulator import Emulator
from rmtc_hil.edge.emulator.cia402_node import DEFAULT_EDS

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
PULSE = CheckOptions(direction=DirectionTest.PULSE)

#: what an ODrive cannot report over CAN Simple: SKIP, with the reason
ODRIVE_NOT_APPLICABLE = {CheckId.MODES, CheckId.RATED_TORQUE, CheckId.POLARITY, CheckId.PDO_MAPPING}


# ---- helpers -------------------------------------------------------------------------------------


def _cfg(channel: str) -> SystemConfig:
    """configs/demo.yaml (two emulated CiA 402 drives, nodes 1 and 2) on this test's own channel."""
    cfg = load_system(packaged_config("demo.yaml"))
    assert cfg.emulator is not None
    em = dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus, channel=channel))
    return dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=channel), emulator=em)


def _stage(cfg: SystemConfig, name: str, **changes: Any) -> SystemConfig:
    assert cfg.emulator is not None
    stages = tuple(dataclasses.replace(s, **changes) if s.name == name else s for s in cfg.emulator.stages)
    return dataclasses.replace(cfg, emulator=dataclasses.replace(cfg.emulator, stages=stages))


def _axis(cfg: SystemConfig, name: str, **changes: Any) -> SystemConfig:
    axes = tuple(dataclasses.replace(a, **changes) if a.name == name else a for a in cfg.drives.axes)
    return dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, axes=axes))


def _odrive(cfg: SystemConfig, *, watchdog_s: float = 0.1) -> SystemConfig:
    """The same dual stage as two ODrive CAN Simple axes (node ids 0, 1), heartbeat 50 ms, watchdog on."""
    assert cfg.emulator is not None
    axes = tuple(dataclasses.replace(a, node_id=i) for i, a in enumerate(cfg.drives.axes))
    stages = tuple(dataclasses.replace(s, node_id=i) for i, s in enumerate(cfg.emulator.stages))
    odrive = dataclasses.replace(cfg.emulator.odrive, heartbeat_period_s=0.05, watchdog_timeout_s=watchdog_s)
    return dataclasses.replace(
        cfg, drives=dataclasses.replace(cfg.drives, protocol=DriveProtocol.ODRIVE, axes=axes),
        emulator=dataclasses.replace(cfg.emulator, family=DriveFamily.ODRIVE, stages=stages, odrive=odrive),
    )


def _fails(report: Report) -> list[CheckResult]:
    return report.failed


def _one(report: Report, check: CheckId, axis: str | None) -> CheckResult:
    found = [r for r in report.results if r.check is check and r.axis == axis]
    assert len(found) == 1, (check, axis, report.lines())
    return found[0]


def _statuses(report: Report) -> dict[tuple[str, str | None], Status]:
    return {(r.check.key, r.axis): r.status for r in report.results}


@pytest.fixture
def emulator_on(virtual_channel: str) -> Iterator[Any]:
    """Start a config's emulator here (not inside check), to look at its drives after the check."""
    opened: list[Emulator] = []

    def start(cfg: SystemConfig) -> Emulator:
        assert cfg.emulator is not None
        emu = Emulator.open(cfg.emulator, cfg.emulator.resolve_scaling(), cfg.drives.interface.value,
                            cfg.drives.channel)
        emu.start_background()
        opened.append(emu)
        return emu

    yield start
    for emu in opened:
        emu.close()


def _write_polarity(channel: str, node_id: int, value: int) -> None:
    """An SDO write of 0x607E from a plain canopen master, as a vendor tool would leave it."""
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    try:
        node = net.add_node(node_id, str(DEFAULT_EDS))
        node.sdo.RESPONSE_TIMEOUT = 2.0
        node.sdo.download(co.OD_POLARITY.index, co.OD_POLARITY.subindex, bytes((value,)))
        assert node.sdo.upload(co.OD_POLARITY.index, co.OD_POLARITY.subindex) == bytes((value,))
    finally:
        net.disconnect()


# ---- a correctly configured emulator passes ----------------------------------------------------------


def test_demo_config_passes_every_check(virtual_channel: str) -> None:
    report = run_checks(_cfg(virtual_channel))
    assert report.ok and report.exit_code == 0, report.lines()
    st = _statuses(report)
    skipped = {k for k, s in st.items() if s is Status.SKIP}
    assert skipped == {("direction", "coarse"), ("direction", "fine")}  # needs --pulse or --push
    assert all(s is Status.PASS for k, s in st.items() if k not in skipped), report.lines()
    want = {c.key for c in CheckId}
    assert {k for k, _ in st} == want
    assert st[("bus", None)] is Status.PASS
    assert ("mid_stroke", "coarse") not in st  # the fine stage's check only
    rated = _one(report, CheckId.RATED_TORQUE, "coarse")
    assert rated.expected == 637 and rated.read == 637
    assert _one(report, CheckId.WATCHDOG, "fine").read == (127 << 16) | 200
    node = _one(report, CheckId.NODE, "coarse")
    assert node.read == {"vendor_id": 0, "product_code": 0x402, "revision": 0x00010000, "serial": 0}
    pdo = _one(report, CheckId.PDO_MAPPING, "fine").read
    assert pdo["TPDO1"] == {"cob_id": 0x182, "transmission_type": 1, "mapping": [0x60410010, 0x60640020]}
    assert pdo["RPDO1"]["mapping"] == [0x60400010, 0x60710010]
    hb = _one(report, CheckId.HEARTBEAT, "coarse").read
    assert len(hb) == 3 and 0.03 < sum(hb) / 3 < 0.07 and all(0 < x < 0.16 for x in hb), hb  # every 50 ms
    assert report.summary() == "check: 20 pass, 0 warn, 2 skip, 0 fail: ready for `rmtc-hil run`"


def test_pulse_passes_and_every_drive_ends_disabled(virtual_channel: str, emulator_on: Any) -> None:
    cfg = _cfg(virtual_channel)
    emu = emulator_on(cfg)
    t0 = time.monotonic()
    report = run_checks(cfg, dataclasses.replace(PULSE, with_emulator=False))
    assert time.monotonic() - t0 < 30
    assert report.ok and report.counts() == {"PASS": 22, "WARN": 0, "SKIP": 0, "FAIL": 0}, report.lines()
    for name in ("coarse", "fine"):
        r = _one(report, CheckId.DIRECTION, name)
        assert r.read > 0 and 0.25 <= r.read / r.expected <= 4.0, r.line()
        assert "+ torque moves it +" in r.detail
    # coarse: about 1 mm predicted; fine: a tenth of R = 0.5 mm at most
    assert 0.5e-3 < _one(report, CheckId.DIRECTION, "coarse").expected <= 1e-3
    assert 10e-6 < _one(report, CheckId.DIRECTION, "fine").expected <= 50e-6
    time.sleep(0.05)  # the emulator's thread takes the last frames
    for d in emu.cia402:
        assert d.state is not co.Cia402State.OPERATION_ENABLED and not d.torque_enabled
        assert d.nmt is co.NmtState.PRE_OPERATIONAL  # left quiet ...
        assert d.consumer_ms == 0  # ... and its heartbeat consumer off: the check's silence faults nothing
    time.sleep(0.3)  # longer than 0x1016's 200 ms: still no fault
    assert all(d.state is not co.Cia402State.FAULT for d in emu.cia402)
    assert emu.stats.get("heartbeat_timeouts", 0) == 0


def test_odrive_passes_every_check_that_applies(virtual_channel: str, emulator_on: Any) -> None:
    cfg = _odrive(_cfg(virtual_channel))
    emu = emulator_on(cfg)
    report = run_checks(cfg, dataclasses.replace(PULSE, with_emulator=False))
    assert report.ok, report.lines()
    for r in report.results:
        if r.check in ODRIVE_NOT_APPLICABLE:
            assert r.status is Status.SKIP and r.detail, r.line()
        else:
            assert r.status is Status.PASS, r.line()
    assert report.counts() == {"PASS": 14, "WARN": 0, "SKIP": 8, "FAIL": 0}
    wd = _one(report, CheckId.WATCHDOG, "coarse")
    assert "WATCHDOG_TIMER_EXPIRED" in wd.detail and wd.read & od.OdriveError.WATCHDOG_TIMER_EXPIRED
    assert _one(report, CheckId.DIRECTION, "fine").read > 0
    time.sleep(0.05)
    assert all(a.axis_state is od.AxisState.IDLE and a.axis_error == 0 for a in emu.odrive)


def test_odrive_check_without_pulse_skips_the_watchdog(virtual_channel: str) -> None:
    report = run_checks(_odrive(_cfg(virtual_channel)))
    assert report.ok, report.lines()
    wd = _one(report, CheckId.WATCHDOG, "fine")
    assert wd.status is Status.SKIP and "--pulse tests it" in wd.detail


# ---- each misconfiguration: exactly one FAIL that names it -------------------------------------------


def test_wrong_node_id_is_one_fail_naming_the_node_that_answers(virtual_channel: str) -> None:
    cfg = _axis(_cfg(virtual_channel), "coarse", node_id=3)  # the emulated coarse drive is node 1
    t0 = time.monotonic()
    report = run_checks(cfg)
    assert time.monotonic() - t0 < 15  # bounded: one SDO timeout (0.5 s) and a scan, never a hang
    fails = _fails(report)
    assert len(fails) == 1, report.lines()
    f = fails[0]
    assert (f.check, f.axis, f.node_id) == (CheckId.NODE, "coarse", 3)
    assert f.line().startswith("FAIL node         coarse (node 3): no answer to an SDO read of 0x1000 within 0.5 s")
    assert "node 1 answers but is not in the config: set drives.axes[0].node_id (coarse)" in f.detail
    assert f.read == [1]
    others = [r for r in report.results if r.axis == "coarse" and r is not f]
    assert others and all(r.status is Status.SKIP and "node 3 does not answer" in r.detail for r in others)
    assert all(r.status is Status.PASS for r in report.results if r.axis == "fine" and r.check is not
               CheckId.DIRECTION)
    assert report.exit_code == 1


def test_no_node_at_all_says_so(virtual_channel: str) -> None:
    cfg = dataclasses.replace(_cfg(virtual_channel), emulator=None)  # nothing on this bus
    report = run_checks(cfg)
    fails = _fails(report)
    assert [(r.check, r.axis) for r in fails] == [(CheckId.NODE, "coarse"), (CheckId.NODE, "fine")]
    assert all("no other node answered either: check the wiring" in r.detail for r in fails)
    assert "--interface/--channel (virtual:" in fails[0].detail


def test_reversed_polarity_is_one_fail_from_the_pulse(virtual_channel: str) -> None:
    cfg = _stage(_cfg(virtual_channel), "coarse", polarity_reversed=True)  # + torque moves the stage −
    report = run_checks(cfg, PULSE)
    fails = _fails(report)
    assert len(fails) == 1, report.lines()
    f = fails[0]
    assert (f.check, f.axis) == (CheckId.DIRECTION, "coarse")
    assert "the position counts against the torque and the loop would run away" in f.detail
    assert "0x607E polarity" in f.detail
    assert f.read < 0 < f.expected
    assert _one(report, CheckId.POLARITY, "coarse").status is Status.PASS  # 0x607E cannot see a miswired motor
    assert _one(report, CheckId.DIRECTION, "fine").status is Status.PASS


def test_reversed_polarity_without_pulse_is_not_a_pass(virtual_channel: str) -> None:
    report = run_checks(_stage(_cfg(virtual_channel), "coarse", polarity_reversed=True))
    d = _one(report, CheckId.DIRECTION, "coarse")
    assert d.status is Status.SKIP and "--pulse" in d.detail and "--push" in d.detail


def test_polarity_0x607E_set_in_the_drive_warns_and_the_pulse_fails(virtual_channel: str, emulator_on: Any) -> None:
    cfg = _cfg(virtual_channel)
    emu = emulator_on(cfg)
    _write_polarity(virtual_channel, 1, co.POLARITY_POSITION)  # the drive reports its position × −1
    assert emu.cia402[0].polarity == co.POLARITY_POSITION
    report = run_checks(cfg, dataclasses.replace(PULSE, with_emulator=False))
    fails = _fails(report)
    assert [(r.check, r.axis) for r in fails] == [(CheckId.DIRECTION, "coarse")], report.lines()
    pol = _one(report, CheckId.POLARITY, "coarse")
    assert pol.status is Status.WARN and pol.read == 0x80
    assert pol.line() == ("WARN polarity     coarse (node 1): 0x607E = 0x80: the drive inverts position; fine if it "
                          "compensates a reversed encoder: --pulse checks that + torque moves the position +")


def test_polarity_0x607E_that_compensates_a_reversed_motor_passes_the_pulse(virtual_channel: str,
                                                                           emulator_on: Any) -> None:
    cfg = _stage(_cfg(virtual_channel), "coarse", polarity_reversed=True)
    emulator_on(cfg)
    _write_polarity(virtual_channel, 1, co.POLARITY_POSITION)
    report = run_checks(cfg, dataclasses.replace(PULSE, with_emulator=False))
    assert report.ok, report.lines()
    assert _one(report, CheckId.POLARITY, "coarse").status is Status.WARN
    assert _one(report, CheckId.DIRECTION, "coarse").status is Status.PASS


def test_wrong_rated_torque_is_one_fail(virtual_channel: str) -> None:
    cfg = _cfg(virtual_channel)
    scaling = cfg.drives.axis_scaling(cfg.drives.axes[0])
    cfg = _stage(cfg, "coarse", scaling=dataclasses.replace(scaling, rated_torque_nm=0.35))  # the drive's 0x6076
    report = run_checks(cfg, PULSE)
    fails = _fails(report)
    assert len(fails) == 1, report.lines()
    f = fails[0]
    assert (f.check, f.axis, f.expected, f.read) == (CheckId.RATED_TORQUE, "coarse", 637, 350)
    assert f.line().startswith("FAIL rated torque coarse (node 1): 0x6076 reads 350 mN·m, scaling says "
                               "rated_torque_nm 0.637 (637 mN·m); every torque command would be applied ×0.549: "
                               "fix ")
    assert f.detail.endswith("drivers/cia402/scaling.yaml (coarse.rated_torque_nm) or the drive's 0x6076")
    # the start-up that would refuse it too is skipped, not a second FAIL
    for c in (CheckId.CONFIGURE, CheckId.PDO_MAPPING, CheckId.HEARTBEAT, CheckId.WATCHDOG, CheckId.DIRECTION):
        r = _one(report, c, "coarse")
        assert r.status is Status.SKIP and "rated torque differs" in r.detail
    assert _one(report, CheckId.DIRECTION, "fine").status is Status.PASS


def test_odrive_wrong_node_id_and_no_watchdog(virtual_channel: str) -> None:
    cfg = _axis(_odrive(_cfg(virtual_channel), watchdog_s=0.0), "fine", node_id=5)  # the fine axis is node 1
    report = run_checks(cfg, PULSE)
    fails = _fails(report)
    assert [(r.check, r.axis) for r in fails] == [(CheckId.NODE, "fine"), (CheckId.WATCHDOG, "coarse")]
    assert [r.axis for r in report.ordered() if r.check is CheckId.HEARTBEAT] == ["coarse", "fine"]  # config order
    assert "node 1 answers but is not in the config: set drives.axes[1].node_id (fine)" in fails[0].detail
    assert "set axis.config.enable_watchdog = True" in fails[1].detail
    assert _one(report, CheckId.DIRECTION, "coarse").status is Status.PASS


def test_fine_stage_off_centre_fails_and_is_not_pulsed(virtual_channel: str) -> None:
    cfg = _stage(_cfg(virtual_channel), "fine", initial_position_m=0.4e-3)  # R = 0.5 mm
    report = run_checks(cfg, PULSE)
    fails = _fails(report)
    assert [(r.check, r.axis) for r in fails] == [(CheckId.MID_STROKE, "fine")], report.lines()
    assert fails[0].read == pytest.approx(0.4e-3, abs=1e-7)
    assert "at +400.0 µm, off centre: expected within ±250.0 µm of centre" in fails[0].detail
    d = _one(report, CheckId.DIRECTION, "fine")
    assert d.status is Status.SKIP and "move the stage towards the middle first" in d.detail


def test_a_faulted_drive_is_one_fail_and_is_not_enabled(virtual_channel: str, emulator_on: Any) -> None:
    cfg = _cfg(virtual_channel)
    cfg = dataclasses.replace(cfg, emulator=dataclasses.replace(  # type: ignore[arg-type]
        cfg.emulator, faults=(FaultSpec(kind=FaultKind.DRIVE_FAULT, at_s=0.0, stage="fine", error_code=0x2310),)))
    emu = emulator_on(cfg)
    report = run_checks(cfg, dataclasses.replace(PULSE, with_emulator=False))
    fails = _fails(report)
    assert [(r.check, r.axis) for r in fails] == [(CheckId.FAULT_STATE, "fine")], report.lines()
    assert "in FAULT (statusword 0x0208, error register 0x01)" in fails[0].detail
    assert "--clear-faults" in fails[0].detail
    assert _one(report, CheckId.DIRECTION, "fine").status is Status.SKIP
    assert emu.cia402[1].state is co.Cia402State.FAULT  # never reset behind the operator's back


def test_an_emulator_section_is_never_started_on_a_real_interface(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from rmtc_hil.config.drives import Interface

    caplog.set_level(logging.INFO)

    cfg = _cfg("rmtc-no-such-can0")
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, interface=Interface.SOCKETCAN))
    report = run_checks(cfg)
    assert report.header["emulator"] is None
    assert [(r.check, r.status) for r in report.results] == [(CheckId.BUS, Status.FAIL)]
    assert report.results[0].line().startswith("FAIL bus          socketcan:rmtc-no-such-can0: cannot open the bus")
    assert "the config's emulator section is not started on socketcan" in caplog.text


def test_a_stop_signal_mid_pulse_disables_the_drive(virtual_channel: str, emulator_on: Any,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGINT during the pulse (StopRequested, as the CLI's signal router raises it): the drive that was
    enabled is disabled, every node is left quiet, and the exception goes on to the CLI."""
    from rmtc_hil.app import check as check_mod
    from rmtc_hil.errors import StopRequested

    cfg = _cfg(virtual_channel)
    emu = emulator_on(cfg)
    real_cycle = check_mod._Checker.cycle
    enabled_seen: list[bool] = []

    def cycle(self: Any, commands: dict[str, float], target: Any) -> Any:
        if commands.get("coarse"):  # inside the pulse, torque on
            enabled_seen.append(emu.cia402[0].state is co.Cia402State.OPERATION_ENABLED)
            if len(enabled_seen) == 3:
                raise StopRequested("SIGINT", 2)
        return real_cycle(self, commands, target)

    monkeypatch.setattr(check_mod._Checker, "cycle", cycle)
    with pytest.raises(StopRequested):
        run_checks(cfg, dataclasses.replace(PULSE, with_emulator=False))
    assert enabled_seen == [True, True, True]
    time.sleep(0.05)
    d = emu.cia402[0]
    assert d.state is not co.Cia402State.OPERATION_ENABLED and not d.torque_enabled
    assert d.nmt is co.NmtState.PRE_OPERATIONAL and d.consumer_ms == 0


# ---- --push -----------------------------------------------------------------------------------------


def _pusher(emu: Emulator, by_m: dict[str, float]) -> Any:
    """A prompt that 'pushes' the emulated stage (sets its position for a while, from another thread)."""
    prompts: list[str] = []

    def prompt(axis: str, text: str) -> None:
        prompts.append(text)
        i = emu.config.stage_index(axis)
        plant = emu.bank.plants[i]
        target = plant.position_m + by_m[axis]

        def push() -> None:
            for _ in range(40):
                plant.position_m, plant.velocity_mps = target, 0.0
                time.sleep(0.01)

        threading.Thread(target=push, daemon=True).start()

    prompt.prompts = prompts  # type: ignore[attr-defined]
    return prompt


def test_a_real_sigint_during_push_stops_the_check_at_its_next_cycle(virtual_channel: str, emulator_on: Any) -> None:
    """The signal only sets a flag (raising from the handler could land inside a queue's lock); the check
    raises StopRequested at its next checkpoint, through the exit path, and every node is left quiet."""
    import signal

    from rmtc_hil.errors import StopRequested

    cfg = _cfg(virtual_channel)
    emu = emulator_on(cfg)

    def prompt(axis: str, text: str) -> None:
        os.kill(os.getpid(), signal.SIGINT)

    before = signal.getsignal(signal.SIGINT)
    t0 = time.monotonic()
    with pytest.raises(StopRequested) as info:
        run_checks(cfg, CheckOptions(direction=DirectionTest.PUSH, push_timeout_s=60.0, with_emulator=False),
                   prompt=prompt)
    assert time.monotonic() - t0 < 15 and info.value.exit_code == 130
    time.sleep(0.05)
    assert all(d.nmt is co.NmtState.PRE_OPERATIONAL and d.consumer_ms == 0 and not d.torque_enabled
               for d in emu.cia402)
    assert signal.getsignal(signal.SIGINT) is before  # the check's handler is gone again


def test_push_by_hand_in_plus_passes(virtual_channel: str, emulator_on: Any) -> None:
    cfg = _cfg(virtual_channel)
    emu = emulator_on(cfg)
    prompt = _pusher(emu, {"coarse": 2e-3, "fine": 0.2e-3})
    opts = CheckOptions(direction=DirectionTest.PUSH, push_timeout_s=5.0, with_emulator=False)
    report = run_checks(cfg, opts, prompt=prompt)
    assert report.ok, report.lines()
    assert prompt.prompts == [
        "push coarse by hand in its + direction by at least 1.000 mm (within 5 s; the drive stays disabled) ...",
        "push fine by hand in its + direction by at least 100.0 µm (within 5 s; the drive stays disabled) ...",
    ]
    c = _one(report, CheckId.DIRECTION, "coarse")
    assert c.status is Status.PASS and c.read == pytest.approx(2e-3, abs=5e-6)
    assert all(not d.torque_enabled for d in emu.cia402)


def test_push_against_a_reversed_encoder_and_no_push(virtual_channel: str, emulator_on: Any) -> None:
    cfg = _cfg(virtual_channel)
    emu = emulator_on(cfg)
    _write_polarity(virtual_channel, 1, co.POLARITY_POSITION)
    prompt = _pusher(emu, {"coarse": 2e-3, "fine": 0.0})  # the fine stage is never pushed
    opts = CheckOptions(direction=DirectionTest.PUSH, push_timeout_s=1.0, with_emulator=False)
    t0 = time.monotonic()
    report = run_checks(cfg, opts, prompt=prompt)
    assert time.monotonic() - t0 < 15  # the wait is bounded
    c, f = _one(report, CheckId.DIRECTION, "coarse"), _one(report, CheckId.DIRECTION, "fine")
    assert c.status is Status.FAIL and "the encoder counts the other way" in c.detail and c.read < 0
    assert f.status is Status.FAIL and f.detail.startswith("no push of 100.0 µm seen within 1 s")


# ---- the command line ---------------------------------------------------------------------------------


def _cli(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rmtc_hil", "check", *argv], capture_output=True, text=True,
                          env=ENV, timeout=timeout, check=False, cwd=REPO)


def test_cli_check_demo_out_of_the_box() -> None:
    proc = _cli("configs/demo.yaml")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 23 and lines[-1].startswith("check: 20 pass, 0 warn, 2 skip, 0 fail")
    assert lines[0].startswith("PASS bus          virtual:rmtc-demo: at 1000000 bit/s")
    assert all(ln.split()[0] in ("PASS", "SKIP") for ln in lines[:-1])
    assert "(the config's emulator, in-process)" in proc.stderr and "Traceback" not in proc.stderr


def test_cli_json_shape_and_exit_code_of_a_failing_config(tmp_path: Path) -> None:
    raw = yaml.safe_load((REPO / "configs" / "demo.yaml").read_text(encoding="utf-8"))
    raw["drives"]["channel"] = f"rmtc-check-{os.getpid()}"
    raw["emulator"]["stages"][1]["scaling"] = {
        "encoder_counts_per_rev": 1048576, "lead_m_per_rev": 0.010, "torque_nm_per_v": 0.1911,
        "rated_torque_nm": 0.5, "max_torque_nm": 1.911}
    p = tmp_path / "bad-rated.yaml"
    p.write_text(yaml.safe_dump(raw), encoding="utf-8")
    proc = _cli(str(p), "--json")
    assert proc.returncode == 1, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) == {"command", "config", "protocol", "interface", "channel", "bitrate", "emulator",
                        "direction_test", "ok", "counts", "checks"}
    assert out["ok"] is False and out["counts"]["FAIL"] == 1 and out["emulator"] == "in-process"
    assert out["direction_test"] == "none" and out["protocol"] == "cia402"
    for c in out["checks"]:
        assert set(c) == {"check", "status", "axis", "node_id", "subject", "detail", "expected", "read"}
    fail = [c for c in out["checks"] if c["status"] == "FAIL"]
    assert fail == [{"check": "rated_torque", "status": "FAIL", "axis": "fine", "node_id": 2,
                     "subject": "fine (node 2)", "expected": 637, "read": 500,
                     "detail": fail[0]["detail"]}]
    assert fail[0]["detail"].startswith("0x6076 reads 500 mN·m, scaling says rated_torque_nm 0.637 (637 mN·m)")
    assert [c["check"] for c in out["checks"]][:3] == ["bus", "node", "node"]  # report order


def test_cli_bus_that_cannot_open_is_a_fail_line() -> None:
    proc = _cli("configs/vcan-daemon-cia402.yaml", "--channel", "rmtc-no-such-can0")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("FAIL bus          socketcan:rmtc-no-such-can0: cannot open the bus: ")
    assert lines[-1].startswith("check: 0 pass, 0 warn, 0 skip, 1 fail")


def test_cli_sigint_while_waiting_for_a_push_is_a_clean_stop() -> None:
    import signal

    proc = subprocess.Popen([sys.executable, "-m", "rmtc_hil", "check", "configs/demo.yaml", "--push",
                             "--push-timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV, cwd=REPO)
    assert proc.stderr is not None
    seen = []
    for line in proc.stderr:  # wait for the prompt
        seen.append(line)
        if line.startswith("rmtc-hil check: push coarse by hand"):
            break
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()  # never leave a hung check behind
        proc.communicate()
        raise
    assert proc.returncode == 130 and out == ""
    assert err.strip().splitlines() == ["rmtc-hil check: stopped by SIGINT before the control loop started; every "
                                        "drive disabled"], "".join(seen) + err


@pytest.mark.parametrize(("argv", "needle"), [
    (("configs/demo.yaml", "--pulse", "--push"), "not allowed with argument"),
    (("configs/demo.yaml", "--pulse-fraction", "0.9"), "expected a number in [0.01, 0.5]"),
    (("configs/demo.yaml", "--interface", "udp_multicast"), "argument --interface: invalid choice: 'udp_multicast'"),
    (("configs/demo.yaml", "--bitrate", "5"), "expected an integer in [10000, 1000000]"),
    (("configs/no-such.yaml",), "no-such.yaml"),
])
def test_cli_bad_input_is_one_line_exit_2(argv: tuple[str, ...], needle: str) -> None:
    proc = _cli(*argv)
    assert proc.returncode == 2 and proc.stdout == "" and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) <= 2 and needle in lines[-1], proc.stderr  # argparse: usage + one error line


# ---- the pure verdicts ------------------------------------------------------------------------------------


def test_plan_pulse_stays_within_the_target_and_the_fraction() -> None:
    p = pf.plan_pulse(10.0, 5.0, 0.0, 1.3, 1e-3, 1e-3)
    assert isinstance(p, pf.PulsePlan)
    assert p.u_v == pytest.approx(0.39) and p.on_cycles == 25
    assert 0.9e-3 < p.predicted_peak_m <= 1e-3
    assert p.predicted_peak_m == pytest.approx(pf.predict_pulse_peak(StageParams(10.0, 5.0), 0.39, 25, 1e-3))
    fine = pf.plan_pulse(10.0, 50.0, 0.0, 1.3, 1e-3, 50e-6)
    assert isinstance(fine, pf.PulsePlan)
    assert fine.on_cycles == pf.PULSE_ON_MIN_CYCLES and fine.u_v < 0.39 and fine.predicted_peak_m <= 50e-6
    assert [fine.u_at(k) for k in (0, 19, 20, 24, 25, 29, 30)] == [0, 0, fine.u_v, fine.u_v, -fine.u_v,
                                                                  -fine.u_v, 0]
    assert fine.cycles == 20 + 10 + 60
    assert "does not overcome the planned Coulomb friction" in str(pf.plan_pulse(10.0, 5.0, 0.5, 1.3, 1e-3, 1e-3))
    with pytest.raises(ValueError, match="pulse fraction"):
        pf.plan_pulse(10.0, 5.0, 0.0, 1.3, 1e-3, 1e-3, fraction=0.9)


def test_pulse_room() -> None:
    p = pf.plan_pulse(10.0, 5.0, 0.0, 1.3, 1e-3, 1e-3)
    assert isinstance(p, pf.PulsePlan)
    assert pf.pulse_room(0.0, -0.2, 0.2, p) is None
    why = pf.pulse_room(0.198, -0.2, 0.2, p)
    assert why is not None and "needs 3.913 mm of room on both sides" in why


def test_judge_pulse_sign_scale_and_no_motion() -> None:
    p = pf.PulsePlan(u_v=0.3, on_cycles=10, period_s=1e-3, predicted_peak_m=1e-3)
    ok = pf.judge_pulse(0.0, 1e-6, [0.0, 0.4e-3, 0.8e-3, 0.7e-3], p, 1e-7)
    assert ok.status is Status.PASS and ok.peak_m == 0.8e-3 and ok.ratio == pytest.approx(0.8)
    rev = pf.judge_pulse(0.0, 1e-6, [0.0, -0.5e-3, -0.9e-3], p, 1e-7)
    assert rev.status is Status.FAIL and "counts against the torque" in rev.detail and rev.peak_m == -0.9e-3
    small = pf.judge_pulse(0.0, 1e-6, [0.0, 0.1e-3], p, 1e-7)
    assert small.status is Status.FAIL and "0.10× the +1.000 mm" in small.detail and "lead_m_per_rev" in small.detail
    big = pf.judge_pulse(0.0, 1e-6, [5e-3], p, 1e-7)
    assert big.status is Status.FAIL and "5.00×" in big.detail
    still = pf.judge_pulse(1e-3, 1e-6, [1e-3 + 2e-6, 1e-3 - 3e-6], p, 1e-7)
    assert still.status is Status.FAIL and still.detail.startswith("did not move: peak -3.0 µm")


def test_judge_heartbeat_mid_stroke_and_push() -> None:
    assert pf.judge_heartbeat([0.05, 0.05], 0.05, 0.2)[0] is Status.PASS
    assert pf.judge_heartbeat([0.1, 0.1], 0.05, 0.2)[0] is Status.WARN  # not the configured period
    assert pf.judge_heartbeat([0.05, 0.05, 0.17], 0.1, 0.2)[0] is Status.WARN  # one came close to the timeout
    s, txt = pf.judge_heartbeat([0.12, 0.12], 0.1, 0.2)
    assert s is Status.FAIL and "one lost heartbeat trips it" in txt
    assert pf.judge_heartbeat([], 0.05, 0.2)[0] is Status.FAIL
    assert pf.judge_mid_stroke(0.2e-3, 0.5e-3) == (
        Status.PASS, "at +200.0 µm, within ±250.0 µm of centre (50% of its travel ±500.0 µm)")
    s, txt = pf.judge_mid_stroke(-0.6e-3, 0.5e-3)
    assert s is Status.FAIL and "beyond its travel" in txt
    assert pf.judge_push(1.2e-3, 1e-3, 2.0, 20.0)[0] is Status.PASS
    assert pf.judge_push(-1.2e-3, 1e-3, 2.0, 20.0)[0] is Status.FAIL
    assert pf.push_distance_m(0.2) == 1e-3 and pf.push_distance_m(0.5e-3) == pytest.approx(0.1e-3)


def test_report_order_exit_code_and_json() -> None:
    r = Report(header={"command": "check"}, axes=("coarse", "fine"))
    r.add(CheckResult(CheckId.DIRECTION, Status.SKIP, "coarse (node 1)", "not tested", "coarse", 1))
    r.add(CheckResult(CheckId.NODE, Status.PASS, "fine (node 2)", "ok", "fine", 2))
    r.add(CheckResult(CheckId.NODE, Status.PASS, "coarse (node 1)", "ok", "coarse", 1))
    r.add(CheckResult(CheckId.BUS, Status.PASS, "virtual:x", "ok"))
    assert r.ok and r.exit_code == 0
    assert [x.line() for x in r.ordered()] == [
        "PASS bus          virtual:x: ok", "PASS node         coarse (node 1): ok",
        "PASS node         fine (node 2): ok", "SKIP direction    coarse (node 1): not tested"]
    r.add(CheckResult(CheckId.RATED_TORQUE, Status.FAIL, "coarse (node 1)", "0x6076 reads 350", "coarse", 1,
                      637, 350))
    assert not r.ok and r.exit_code == 1
    d = r.as_dict()
    assert d["command"] == "check" and d["ok"] is False
    assert d["counts"] == {"PASS": 3, "WARN": 0, "SKIP": 1, "FAIL": 1}
    assert d["checks"][3] == {"check": "rated_torque", "status": "FAIL", "axis": "coarse", "node_id": 1,
                              "subject": "coarse (node 1)", "detail": "0x6076 reads 350", "expected": 637,
                              "read": 350}
    assert pf.fmt_m(-2.5e-6) == "-2.5 µm" and pf.fmt_m(1.5e-3) == "+1.500 mm" and pf.fmt_len(-1e-3) == "1.000 mm"


def test_emulator_stage_polarity_reversed_flips_the_input() -> None:
    from rmtc_hil.config.emulator import EmulatorConfig
    from rmtc_hil.edge.emulator.plant_bank import PlantBank

    stages = (StageConfig("coarse", 1, StageParams(10.0, 5.0)),
              StageConfig("fine", 2, StageParams(10.0, 50.0), polarity_reversed=True))
    cfg = EmulatorConfig(family=DriveFamily.CIA402, stages=stages)
    bank = PlantBank(cfg, cfg.resolve_scaling())
    bank.u_v[:] = [1.0, 1.0]
    bank.step(0.01)
    assert bank.plants[0].position_m > 0 > bank.plants[1].position_m
    assert bank.input_sign == [1.0, -1.0]


def test_bus_line_error_frames_warn_and_error_passive_fails(virtual_channel: str) -> None:
    import can

    from rmtc_hil.app.check import bus_result
    from rmtc_hil.core.protocol.can_errors import CAN_ERR_CNT, CAN_ERR_PROT
    from rmtc_hil.edge.transport import CanTransport

    with CanTransport.open("virtual", virtual_channel) as t:
        ok = bus_result(t, "virtual:x", 1_000_000, 1.0)
        assert ok.status is Status.PASS and ok.read["error_frames"] == 0 and ok.read["error_counters"] is None

        def error_frame(tec: int) -> can.Message:
            return can.Message(is_error_frame=True, arbitration_id=CAN_ERR_PROT | CAN_ERR_CNT,
                               data=bytes([0, 0, 0, 0, 0, 0, tec, 0]))

        t.inject(error_frame(12))
        warn = bus_result(t, "virtual:x", 1_000_000, 1.0)
        assert warn.status is Status.WARN and warn.read["error_counters"] == [12, 0]
        assert "1 error frames" in warn.detail and "error counters TX 12, RX 0" in warn.detail
        assert warn.detail.endswith("both 120 Ω terminations, and that every node uses the same bitrate")
        t.inject(error_frame(130))  # TX error counter ≥ 128: error passive
        fail = bus_result(t, "virtual:x", 1_000_000, 1.0)
        assert fail.status is Status.FAIL and fail.read["state"] == "error_passive"

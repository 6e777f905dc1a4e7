"""The real-rig templates configs/rig/*-can0.yaml: they load with the loader `rmtc-hil run` uses, say
what a real rig needs (SocketCAN can0, the drive family's timing, supervision times for real drives,
limits that nest), the system builds from them up to opening the bus, and the same settings run a
move against the emulated drives on an in-process bus."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from rmtc_hil.app.compose import build_law, build_moves, build_system, check_stability, control_timing, design_gains
from rmtc_hil.config.daemon import Pacing, RangeAction, ReferenceTime
from rmtc_hil.config.drives import DriveProtocol, Interface
from rmtc_hil.config.emulator import EmulatorConfig, family_timing
from rmtc_hil.config.loader import build
from rmtc_hil.config.resources import DRIVERS_DIR
from rmtc_hil.config.system import SystemConfig, load_system
from rmtc_hil.core.dual import DualStageController
from rmtc_hil.core.safety import Supervisor
from rmtc_hil.core.timing import TimingPreset
from rmtc_hil.edge.drives.cia402 import DEFAULT_EDS, Cia402Drive
from rmtc_hil.edge.drives.factory import build_drives
from rmtc_hil.edge.drives.odrive import ODriveDrive
from rmtc_hil.edge.loop import SimClock
from rmtc_hil.edge.telemetry import MemorySink, standard_channels
from rmtc_hil.edge.transport import CanTransport

RIG = Path(__file__).resolve().parents[1] / "configs" / "rig"
TEMPLATES = {"cia402": RIG / "cia402-can0.yaml", "odrive": RIG / "odrive-can0.yaml"}
NODE_IDS = {"cia402": [1, 2], "odrive": [0, 1]}
PRESET = {"cia402": TimingPreset.CIA402_SYNC, "odrive": TimingPreset.ODRIVE_ASYNC}


@pytest.fixture(params=sorted(TEMPLATES))
def family(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def _load(family: str) -> SystemConfig:
    return load_system(TEMPLATES[family])  # what `rmtc-hil run CONFIG` calls first


def test_the_rig_folder_holds_the_two_templates_and_their_scaling_tables() -> None:
    assert sorted(p.name for p in RIG.iterdir()) == [
        "cia402-can0.yaml", "cia402-scaling.yaml", "odrive-can0.yaml", "odrive-scaling.yaml"]


def test_a_template_is_a_real_rig_on_can0(family: str) -> None:
    cfg = _load(family)
    d = cfg.drives
    assert d.protocol is DriveProtocol(family)
    assert (d.interface, d.channel, d.bitrate) == (Interface.SOCKETCAN, "can0", 1_000_000)
    assert [(a.name, a.node_id) for a in d.axes] == list(zip(["coarse", "fine"], NODE_IDS[family], strict=True))
    assert cfg.emulator is None  # a real rig: the daemon talks to whatever answers on can0
    assert cfg.dual and cfg.script.moves_m == () and cfg.script.random_moves == 0  # nothing moves by itself
    # the scaling table beside the template (a relative scaling_file is read from the config's folder)
    assert d.scaling_file == str(RIG / f"{family}-scaling.yaml")
    assert d.eds_file is None  # CiA 402: the shipped EDS, whose RPDO1/TPDO1 mapping the daemon programs


def test_timing_is_the_drive_familys_real_preset(family: str) -> None:
    cfg = _load(family)
    c = cfg.control
    assert c.drive_timing is PRESET[family] is family_timing(cfg.drives.protocol.family)
    assert c.timing is None and c.input_delay_samples is None
    tm = control_timing(cfg)
    assert tm.input_delay_samples == (1 if family == "cia402" else 0)  # CiA 402: the RPDO acts at the next SYNC
    assert tm.torque_lag_s == pytest.approx(0.2e-3 if family == "cia402" else 1e-3)
    assert c.design.value == "rule" and c.kind.value == "rmtc-ff" and c.nmc.enabled


def test_loop_and_realtime_options_are_for_real_drives(family: str) -> None:
    cfg = _load(family)
    lp, rt = cfg.loop, cfg.rt
    assert lp.period_s == cfg.drives.cycle_period_s == 0.001
    assert lp.reference_time is ReferenceTime.WALL  # not the lockstep emulator's `cycles`
    assert lp.frame_wait_s == 0.0005  # half the period: the other half is the law and the commands
    assert lp.pacing is Pacing.SPIN and lp.spin_margin_s == 0.0002
    assert rt.enabled and rt.lock_memory and rt.priority == 49 and rt.cpu is None


def test_supervision_times_are_for_a_real_host(family: str) -> None:
    d = _load(family).drives
    assert (d.heartbeat_period_s, d.heartbeat_timeout_s) == (0.02, 0.1)  # the vcan configs' 1.0 s is for a VM
    assert (d.configure_timeout_s, d.enable_timeout_s) == (5.0, 2.0)
    if family == "cia402":
        assert d.master_node_id == 127 and d.master_node_id not in NODE_IDS[family]
        assert (d.master_heartbeat_period_s, d.master_heartbeat_timeout_s) == (0.02, 0.1)  # 0x1016 on the drives
        assert d.sdo_timeout_s == 0.5 and d.sync_counter is False


def test_limits_nest_law_within_supervisor_within_drive(family: str) -> None:
    cfg = _load(family)
    c, s, d = cfg.control, cfg.safety, cfg.drives
    assert c.fine is not None and s.fine is not None
    assert c.gains.u_max_v <= s.coarse.u_max_v and c.fine.gains.u_max_v <= s.fine.u_max_v
    assert (c.gains.u_max_v, s.coarse.u_max_v, c.fine.gains.u_max_v, s.fine.u_max_v) == (1.3, 1.3, 1.3, 1.3)
    assert c.plan_coulomb_v < c.u_plan_v < c.gains.u_max_v  # the plan leaves the feedback a margin
    # the supervisor's |u| is a torque the drive's own limit (0x6072 / the ODrive codec's) allows
    for axis, lim in zip(d.axes, (s.coarse.u_max_v, s.fine.u_max_v), strict=True):
        sc = d.axis_scaling(axis)
        assert lim * sc.torque_nm_per_v <= sc.max_torque_nm
        assert lim <= sc.u_max_v
    assert (s.coarse.min_position_m, s.coarse.max_position_m) == (-0.05, 0.05)
    assert s.fine.range_m == c.fine.range_m == 0.0005 and s.fine.range_action is RangeAction.CLAMP
    assert s.following_error_m == 0.002 and s.missing_frames_hold == 5 and s.trip_on_error_passive
    if family == "cia402":  # 0x607D: a backstop just outside the supervisor's limits
        coarse, fine = (a.software_limits_m for a in d.axes)
        assert coarse == (-0.055, 0.055) and fine == (-0.0006, 0.0006)
        assert coarse[0] < s.coarse.min_position_m < s.coarse.max_position_m < coarse[1]
        assert fine[0] < -s.fine.range_m < s.fine.range_m < fine[1]
    else:
        assert all(a.software_limits_m is None for a in d.axes)  # CiA 402 only


def test_every_value_to_change_is_marked(family: str) -> None:
    text = TEMPLATES[family].read_text(encoding="utf-8")
    lines = text.splitlines()

    def marked(pattern: str) -> bool:
        hits = [i for i, line in enumerate(lines) if re.search(pattern, line)]
        assert hits, pattern
        # the marker on the line, or on the comment block right above it (the axes list)
        return all("# CHANGE" in lines[i] or any("CHANGE" in lines[j] for j in range(max(0, i - 4), i))
                   for i in hits)

    for key in (r"^\s+channel:", r"^\s+scaling_file:", r"node_id:", r"^\s+nominal:", r"^\s+range_m: 0.0005 ",
                r"min_position_m:", r"max_position_m:", r"noise_std_m:", r"plan_coulomb_v:", r"following_error_m:",
                r"^\s+cpu:"):
        assert marked(key), key
    assert text.count("# CHANGE") >= 14
    assert "emulator:" not in text
    scaling = (RIG / f"{family}-scaling.yaml").read_text(encoding="utf-8")
    assert scaling.count("# CHANGE") == 12  # six numbers per axis, each one the user's


def test_the_scaling_templates_start_from_the_shipped_tables(family: str) -> None:
    cfg = _load(family)
    shipped = load_system(TEMPLATES[family])  # same file: what differs is only the table
    shipped = dataclasses.replace(shipped, drives=dataclasses.replace(shipped.drives, scaling_file=str(
        DRIVERS_DIR / family / "scaling.yaml")))
    for a, b in zip(cfg.drives.axes, shipped.drives.axes, strict=True):
        assert cfg.drives.axis_scaling(a) == shipped.drives.axis_scaling(b)


def test_the_system_builds_up_to_opening_the_bus(family: str, virtual_channel: str) -> None:
    """What build_system does before start_drives, then the drive objects on an in-process bus in place
    of can0 (no frame is sent: constructing a drive only registers its frame ids)."""
    cfg = design_gains(_load(family))
    an = check_stability(cfg)  # the daemon refuses an unstable law before it touches a drive
    assert an.stable and an.spectral_radius < 0.95
    assert cfg.control.gains.k_p == pytest.approx(18000.0) and cfg.control.gains.k_d == pytest.approx(118.0)
    law = build_law(cfg)
    assert isinstance(law, DualStageController)
    moves = build_moves(cfg)
    moves.push(0.01)  # within the coarse limits
    Supervisor(cfg.safety, cfg.loop.period_s)
    drives_cfg = dataclasses.replace(cfg.drives, interface=Interface.VIRTUAL, channel=virtual_channel)
    transport = CanTransport.open(drives_cfg.interface, virtual_channel)
    try:
        group = build_drives(drives_cfg, transport)
        assert [dr.name for dr in group.drives] == ["coarse", "fine"]
        if family == "cia402":
            ds = [dr for dr in group.drives if isinstance(dr, Cia402Drive)]
            assert len(ds) == 2 and group.master is not None
            assert group.master.heartbeat_cob == 0x77F
            assert [(dr.tpdo1_cob, dr.rpdo1_cob, dr.heartbeat_cob) for dr in ds] == [(0x181, 0x201, 0x701),
                                                                                      (0x182, 0x202, 0x702)]
            o = ds[0].options
            assert (o.cycle_period_s, o.heartbeat_period_s, o.master_heartbeat_timeout_s) == (0.001, 0.02, 0.1)
            assert o.eds_path == DEFAULT_EDS and o.software_limits_m == (-0.055, 0.055)
            assert [dr.scaling.rated_torque_mnm for dr in ds] == [637, 637]  # must equal each drive's 0x6076
            assert [dr.scaling.max_torque_permille for dr in ds] == [3000, 3000]  # written to 0x6072
        else:
            od = [dr for dr in group.drives if isinstance(dr, ODriveDrive)]
            assert len(od) == 2 and group.master is None
            # CAN Simple ids node_id << 5 | cmd: heartbeat 0x01, encoder estimates 0x09, torque 0x0E
            assert [(dr.heartbeat_id, dr.encoder_id, dr.input_torque_id) for dr in od] == [(0x001, 0x009, 0x00E),
                                                                                          (0x021, 0x029, 0x02E)]
            assert od[0].options.heartbeat_timeout_s == 0.1
    finally:
        transport.close()


def _with_emulator(cfg: SystemConfig, channel: str) -> SystemConfig:
    """The template's drives on an in-process bus with emulated drives that have the template's node
    ids and scaling table (the paper's dual stage as the plant), the real-time set-up off."""
    fam = cfg.drives.protocol.value
    ids = [a.node_id for a in cfg.drives.axes]
    emu = build(EmulatorConfig, {
        "family": fam, "clock": "lockstep", "seed": 0, "scaling_table": cfg.drives.scaling_file,
        "bus": {"interface": "virtual", "channel": channel},
        "stages": [
            {"name": "coarse", "node_id": ids[0], "plant": {"a": 10.0, "b": 5.0, "coulomb_pos_v": 0.1,
                                                            "coulomb_neg_v": 0.1}, "noise_std_m": 1.0e-6},
            {"name": "fine", "node_id": ids[1], "plant": {"a": 10.0, "b": 50.0}, "noise_std_m": 1.0e-6,
             "travel_limits_m": [-0.0005, 0.0005]},
        ],
        "cia402": {"master_node_id": cfg.drives.master_node_id, "sdo_thread": False},
        "odrive": {"heartbeat_period_s": cfg.drives.heartbeat_period_s, "watchdog_timeout_s": 0.1},
    }, file="test")
    drives = dataclasses.replace(cfg.drives, interface=Interface.VIRTUAL, channel=channel)
    return dataclasses.replace(cfg, drives=drives, emulator=emu, rt=dataclasses.replace(cfg.rt, enabled=False),
                               script=dataclasses.replace(cfg.script, moves_m=(0.01, 0.0)))


def test_the_templates_settings_move_emulated_drives(family: str, virtual_channel: str) -> None:
    """Heartbeat, 0x1016 / watchdog, PDO, limit and scaling settings of the template, against the
    emulated drives (lockstep, on a simulated clock): two moves settle, no fault, drives disabled."""
    cfg = _with_emulator(_load(family), virtual_channel)
    sink = MemorySink(standard_channels(True))
    with build_system(cfg, clock=SimClock(), sink=sink, realtime=False, source="test") as system:
        d = system.daemon
        d.finish_script()
        d.stop_on_fault = True
        result = system.run(duration_s=5.0, handle_signals=False)
        summary = d.summary()
        end = d.positions[0] + d.positions[1]
    assert summary["fault"] is None and summary["faults"] == 0, summary
    assert summary["moves_completed"] == 2 and summary["moves_settled"] == 2, summary
    assert summary["max_following_error_m"] < 100e-6, summary  # type: ignore[operator]
    assert abs(end) < 10e-6 and result.cycles < 5000
    assert summary["faults_cleared_at_start"] == {}

"""The plant emulator on python-can's virtual bus, on a simulated clock (CiA 402 and ODrive)."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from test_emulator_support import MS, Rig, make_config, stage

from rmtc_hil.config.emulator import EmulatorConfig, load_emulator_config
from rmtc_hil.config.loader import build
from rmtc_hil.core.plant import MassDamperPlant, StageParams
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.core.protocol.scaling import DriveFamily
from rmtc_hil.edge.emulator import OdriveError
from rmtc_hil.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CW_EN = int(co.Controlword.ENABLE_OPERATION)


@pytest.fixture
def rig_factory(virtual_channel: str):
    rigs: list[Rig] = []

    def make(config: EmulatorConfig, suffix: str = "") -> Rig:
        r = Rig(config, virtual_channel + suffix)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


# ---------------------------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["emulator-cia402.yaml", "emulator-odrive.yaml"])
def test_shipped_configs_load_and_resolve_scaling(name: str) -> None:
    cfg, scaling = load_emulator_config(ROOT / "configs" / name)
    assert [s.name for s in cfg.stages] == ["coarse", "fine"]
    assert len(scaling) == 2 and scaling[1].counts_per_m > scaling[0].counts_per_m
    assert cfg.stages[1].travel_limits_m == (-0.002, 0.002)


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"stages\[0\]\.colour"):
        make_config(stages=[stage("coarse", 1, colour="red")])
    with pytest.raises(ConfigError, match="coupled"):
        make_config(coupled=True)
    with pytest.raises(ConfigError, match=r"faults\[0\]\.at_s"):
        make_config(faults=[{"kind": "drop"}])
    with pytest.raises(ConfigError, match="node ids"):
        make_config(family="odrive", stages=[stage("coarse", 64)])
    p = tmp_path / "bad.yaml"
    p.write_text("family: cia402\nstages:\n  - {name: x, node_id: 1, plant: {a: 1, b: 1}}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*stages\[0\]\.scaling.*no axis 'x'"):
        load_emulator_config(p)


def test_inline_scaling() -> None:
    sc = {"encoder_counts_per_rev": 1000, "lead_m_per_rev": 0.001, "torque_nm_per_v": 0.1,
          "rated_torque_nm": 1.0, "max_torque_nm": 1.0}
    cfg = make_config(stages=[stage("x", 1, scaling=sc)])
    assert cfg.resolve_scaling()[0].counts_per_m == pytest.approx(1e6)


# ---------------------------------------------------------------------------------------------
# CiA 402: NMT, heartbeat, SDO
# ---------------------------------------------------------------------------------------------


def test_cia402_bootup_heartbeat_and_nmt(rig_factory) -> None:
    rig = rig_factory(make_config(stages=[stage("coarse", 1), stage("fine", 2, scaling="fine")]))
    frames = rig.service(0)
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == [(0x701, b"\x00"), (0x702, b"\x00")]
    assert rig.service(50 * MS) == []
    hb = [(m.arbitration_id, bytes(m.data)) for m in rig.service(100 * MS)]
    assert hb == [(0x701, b"\x7f"), (0x702, b"\x7f")]  # 0x1017 = 100 ms (EDS default), pre-operational
    rig.nmt(co.NmtCommand.START_REMOTE_NODE, 2)
    hb = {m.arbitration_id: bytes(m.data) for m in rig.service(200 * MS)}
    assert hb == {0x701: b"\x7f", 0x702: b"\x05"}
    rig.nmt(co.NmtCommand.STOP_REMOTE_NODE)
    hb = {m.arbitration_id: bytes(m.data) for m in rig.service(300 * MS)}
    assert hb == {0x701: b"\x04", 0x702: b"\x04"}
    frames = rig.nmt(co.NmtCommand.RESET_NODE, 1)
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == [(0x701, b"\x00")]


def test_cia402_producer_heartbeat_follows_sdo_write_of_0x1017(rig_factory) -> None:
    rig = rig_factory(make_config())
    rig.service(0)
    assert rig.sdo_write(1, co.OD_PRODUCER_HEARTBEAT_TIME, 20).kind is co.SdoKind.DOWNLOAD_RESPONSE
    times = []
    for t in range(1, 101):
        if any(m.arbitration_id == 0x701 for m in rig.service(t * MS)):
            times.append(t)
    assert times == [20, 40, 60, 80, 100]  # timer restarted by the write (served at t = 0)
    assert rig.sdo_write(1, co.OD_PRODUCER_HEARTBEAT_TIME, 0).kind is co.SdoKind.DOWNLOAD_RESPONSE
    assert not [m for t in range(101, 200) for m in rig.service(t * MS)]


def test_cia402_sdo_objects(rig_factory) -> None:
    rig = rig_factory(make_config())
    rig.service(0)
    assert rig.sdo_read(1, co.OD_STATUSWORD) == co.statusword_for_state(co.Cia402State.SWITCH_ON_DISABLED)
    assert rig.sdo_read(1, co.OD_MOTOR_RATED_TORQUE) == 637
    assert rig.sdo_read(1, co.OD_MAX_TORQUE) == 3000
    assert rig.sdo_read(1, co.OD_POSITION_ACTUAL) == 0
    assert rig.sdo_read(1, co.OD_SUPPORTED_DRIVE_MODES) == 0x380
    assert rig.sdo_write(1, co.OD_MODES_OF_OPERATION, 10).kind is co.SdoKind.DOWNLOAD_RESPONSE
    assert rig.sdo_read(1, co.OD_MODES_OF_OPERATION_DISPLAY) == 10
    bad = rig.sdo_write(1, co.OD_MODES_OF_OPERATION, 4)  # profile torque: not supported
    assert bad.kind is co.SdoKind.ABORT and bad.abort_code == co.SDO_ABORT_VALUE_RANGE
    assert rig.sdo_read(1, co.OD_MODES_OF_OPERATION_DISPLAY) == 10
    ro = rig.sdo_write(1, co.OD_STATUSWORD, 0)
    assert ro.kind is co.SdoKind.ABORT and ro.abort_code == co.SDO_ABORT_READ_ONLY
    # SDO state machine: controlword over SDO moves the 402 state machine (NMT not needed)
    for cw, state in ((6, co.Cia402State.READY_TO_SWITCH_ON), (7, co.Cia402State.SWITCHED_ON),
                      (15, co.Cia402State.OPERATION_ENABLED)):
        rig.sdo_write(1, co.OD_CONTROLWORD, cw)
        sw = rig.sdo_read(1, co.OD_STATUSWORD)
        assert isinstance(sw, int) and co.state_from_statusword(sw) is state
    rig.nmt(co.NmtCommand.STOP_REMOTE_NODE)
    rig.send(0x601, co.encode_sdo_upload_request(0x6041, 0))
    assert [m for m in rig.service() if m.arbitration_id == 0x581] == []  # no SDO in STOPPED


def test_cia402_pdo_state_machine_and_motion(rig_factory) -> None:
    rig = rig_factory(make_config())
    rig.service(0)
    assert rig.sync() == {}  # pre-operational: no TPDO
    rig.nmt(co.NmtCommand.START_REMOTE_NODE)
    assert rig.sync()[1] == (0x0240, 0)
    rig.sdo_write(1, co.OD_MODES_OF_OPERATION, 10)
    seen = []
    for cw in (6, 7):
        seen.append(rig.sync({1: (cw, 300)})[1][0])
    assert rig.emu.bank.plants[0].position_m == 0.0  # target torque is not applied before enabled
    seen.append(rig.sync({1: (15, 300)})[1][0])
    assert seen == [0x0231, 0x0233, 0x0237]
    pos = [rig.sync({1: (CW_EN, 300)})[1][1] for _ in range(20)]
    assert pos[0] > 0 and all(b > a for a, b in itertools.pairwise(pos))
    assert rig.sdo_read(1, co.OD_TORQUE_ACTUAL) == 300
    # disable operation: torque off, the stage coasts to rest (viscous damping)
    sw, _ = rig.sync({1: (7, 300)})[1]
    assert co.state_from_statusword(sw) is co.Cia402State.SWITCHED_ON
    assert rig.emu.bank.u_v[0] == 0.0


def test_cia402_lockstep_timing_matches_offline_zoh(rig_factory) -> None:
    """On SYNC k the drive integrates with the torque of the RPDO received after SYNC k-1."""
    rig = rig_factory(make_config(stages=[stage("coarse", 1, plant={"a": 10.0, "b": 5.0, "coulomb_pos_v": 0.1,
                                                                     "coulomb_neg_v": 0.1})]))
    rig.service(0)
    rig.enable(1)
    sc = rig.emu.scaling[0]
    offline = MassDamperPlant(StageParams(10.0, 5.0, 0.1, 0.1), position_m=rig.emu.bank.plants[0].position_m)
    offline.velocity_mps = rig.emu.bank.plants[0].velocity_mps
    torques = [(600 * (1 if k < 60 else -1)) for k in range(120)]
    got, want = [], []
    for p in torques:
        got.append(rig.sync({1: (CW_EN, p)})[1][1])
        offline.step(sc.u_v_from_torque_permille(p), 1e-3)
        want.append(round(offline.position_m * sc.counts_per_m))
    assert got == want


def _run_cia402(rig_factory, seed: int, suffix: str, n: int = 200) -> list[bytes]:
    cfg = make_config(seed=seed, stages=[stage("coarse", 1, noise_std_m=1e-6),
                                         stage("fine", 2, scaling="fine", noise_std_m=1e-6)])
    rig = rig_factory(cfg, suffix)
    rig.service(0)
    rig.enable(1)
    rig.enable(2)
    out = []
    for k in range(n):
        u = 300 if k % 50 < 25 else -300
        for node in (1, 2):
            rig.send(co.cob_id(co.FrameKind.RPDO1, node), co.encode_rpdo1(CW_EN, u))
        rig.send(co.COB_SYNC)
        rig.now_ns += MS
        out += [bytes(m.data) for m in rig.service() if m.arbitration_id in (0x181, 0x182)]
    return out


def test_lockstep_determinism_same_seed_same_samples(rig_factory) -> None:
    a = _run_cia402(rig_factory, 7, "-a")
    b = _run_cia402(rig_factory, 7, "-b")
    c = _run_cia402(rig_factory, 8, "-c")
    assert len(a) == 400 and a == b
    assert a != c


def test_noise_stream_is_the_core_encoder_stream(rig_factory) -> None:
    """One normal draw per sample, stage i from SeedSequence(seed).spawn(n)[i] (the simulator's streams)."""
    import numpy as np

    from rmtc_hil.core.plant import Encoder

    cfg = make_config(seed=3, stages=[stage("coarse", 1, noise_std_m=1e-6), stage("fine", 2, scaling="fine",
                                                                                   noise_std_m=2e-6)])
    rig = rig_factory(cfg)
    rig.service(0)
    rig.nmt(co.NmtCommand.START_REMOTE_NODE)
    sc = rig.emu.scaling
    rngs = [np.random.default_rng(ss) for ss in np.random.SeedSequence(3).spawn(2)]
    enc = [Encoder(1e-6, sc[0].resolution_m, rngs[0]), Encoder(2e-6, sc[1].resolution_m, rngs[1])]
    for _ in range(50):
        tp = rig.sync()
        assert tp[1][1] == round(enc[0].measure(0.0) * sc[0].counts_per_m)
        assert tp[2][1] == round(enc[1].measure(0.0) * sc[1].counts_per_m)


def test_cia402_quick_stop_then_switch_on_disabled(rig_factory) -> None:
    rig = rig_factory(make_config())
    rig.service(0)
    rig.enable(1)
    for _ in range(50):
        rig.sync({1: (CW_EN, 500)})
    sw, _ = rig.sync({1: (0x000B, 500)})[1]  # bit 2 clear: quick stop
    assert co.state_from_statusword(sw) is co.Cia402State.QUICK_STOP_ACTIVE
    assert rig.emu.bank.u_v[0] == 0.0
    states = [co.state_from_statusword(rig.sync({1: (0x000B, 500)})[1][0]) for _ in range(2000)]
    n_qs = states.index(co.Cia402State.SWITCH_ON_DISABLED)  # option code 2: once at rest
    assert n_qs > 10 and set(states[:n_qs]) == {co.Cia402State.QUICK_STOP_ACTIVE}
    assert set(states[n_qs:]) == {co.Cia402State.SWITCH_ON_DISABLED}
    assert abs(rig.emu.bank.plants[0].velocity_mps) <= rig.emu.scaling[0].resolution_m / 1e-3


def test_cia402_software_position_limit(rig_factory) -> None:
    rig = rig_factory(make_config())
    rig.service(0)
    rig.sdo_write(1, co.OD_SOFTWARE_POSITION_LIMIT_MAX, 1000)
    rig.enable(1)
    for _ in range(100):
        sw, pos = rig.sync({1: (CW_EN, 1000)})[1]
    assert sw & co.SW_INTERNAL_LIMIT_ACTIVE
    assert rig.emu.bank.u_v[0] == 0.0 and pos >= 1000
    sw, _ = rig.sync({1: (CW_EN, -1000)})[1]  # away from the limit: allowed
    assert rig.emu.bank.u_v[0] < 0.0


def test_cia402_tpdo_remap_over_sdo(rig_factory) -> None:
    rig = rig_factory(make_config())
    rig.service(0)
    assert rig.sdo_write(1, co.OD_TPDO1_COB_ID, 0x80000181).kind is co.SdoKind.DOWNLOAD_RESPONSE
    map_sub2 = co.ObjectEntry(0x1A00, 2, co.DataType.UNSIGNED32, "map 2")
    rig.sdo_write(1, co.OD_TPDO1_MAPPING_COUNT, 0)
    rig.sdo_write(1, map_sub2, co.OD_VELOCITY_ACTUAL.mapping_value)
    rig.sdo_write(1, co.OD_TPDO1_MAPPING_COUNT, 2)
    rig.nmt(co.NmtCommand.START_REMOTE_NODE)
    assert rig.sync() == {}  # COB-ID still "not valid"
    rig.sdo_write(1, co.OD_TPDO1_COB_ID, 0x181)
    rig.sdo_write(1, co.OD_MODES_OF_OPERATION, 10)
    for cw in (6, 7, 15):
        rig.sync({1: (cw, 0)})
    for _ in range(10):
        _, vel = rig.sync({1: (CW_EN, 500)})[1]  # statusword u16 + velocity i32 (same layout, other object)
    assert vel == rig.emu.scaling[0].counts_s_from_velocity_m_s(rig.emu.bank.plants[0].velocity_mps) and vel > 0


# ---------------------------------------------------------------------------------------------
# CiA 402: heartbeat consumer, faults, EMCY
# ---------------------------------------------------------------------------------------------


def test_cia402_master_heartbeat_lost_faults_the_drive(rig_factory) -> None:
    rig = rig_factory(make_config(cia402={"sdo_thread": False, "producer_heartbeat_ms": 0}))
    rig.service(0)
    assert rig.sdo_write(1, co.OD_CONSUMER_HEARTBEAT_TIME_1, (127 << 16) | 50).kind is co.SdoKind.DOWNLOAD_RESPONSE
    rig.enable(1)
    t0 = rig.now_ns
    for k in range(5):  # master heartbeats every 20 ms: no fault
        rig.send(0x77F, b"\x05")
        rig.service(t0 + k * 20 * MS)
        rig.sync({1: (CW_EN, 100)})
    last = t0 + 4 * 20 * MS
    frames = rig.service(last + 49 * MS)
    assert [m for m in frames if m.arbitration_id == 0x81] == []
    frames = rig.service(last + 51 * MS)  # > 50 ms without the master's heartbeat
    emcy = [bytes(m.data) for m in frames if m.arbitration_id == 0x81]
    assert emcy == [bytes.fromhex("3081110000000000")]  # 0x8130 heartbeat error, register 0x11
    sw, _ = rig.sync({1: (CW_EN, 100)})[1]
    assert co.state_from_statusword(sw) is co.Cia402State.FAULT and sw == 0x0208
    assert rig.emu.bank.u_v[0] == 0.0
    assert rig.sdo_read(1, co.OD_ERROR_REGISTER) == 0x11
    # fault reset: rising edge of bit 7 -> EMCY error reset, SWITCH ON DISABLED
    rig.sync({1: (0x0000, 0)})
    rig.send(0x201, co.encode_rpdo1(0x0080, 0))
    rig.send(co.COB_SYNC)
    frames = rig.service()
    assert [bytes(m.data) for m in frames if m.arbitration_id == 0x81] == [bytes(8)]
    sw = next(co.decode_tpdo1(m.data)[0] for m in frames if m.arbitration_id == 0x181)
    assert co.state_from_statusword(sw) is co.Cia402State.SWITCH_ON_DISABLED


def test_scheduled_drive_fault_emcy_golden(rig_factory) -> None:
    cfg = make_config(faults=[{"kind": "drive_fault", "at_cycle": 10, "error_code": 0x2310, "error_register": 0x02}])
    rig = rig_factory(cfg)
    rig.service(0)
    rig.nmt(co.NmtCommand.START_REMOTE_NODE)
    emcy_at = []
    for k in range(1, 21):
        rig.send(co.COB_SYNC)
        rig.now_ns += MS
        for m in rig.service():
            if m.arbitration_id == 0x81:
                emcy_at.append((k, bytes(m.data)))
    assert emcy_at == [(10, bytes.fromhex("1023030000000000"))]  # 0x2310, register 0x02 | generic 0x01


def test_runtime_drive_fault_default_code(rig_factory) -> None:
    from rmtc_hil.config.emulator import FaultKind

    rig = rig_factory(make_config())
    rig.service(0)
    rig.emu.inject(FaultKind.DRIVE_FAULT, stage="coarse")
    assert rig.drain() == []  # applied by the next service call (the emulator's thread)
    frames = rig.service(MS)
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == [(0x81, bytes.fromhex("0050010000000000"))]


def test_lost_heartbeat_window(rig_factory) -> None:
    cfg = make_config(cia402={"sdo_thread": False, "producer_heartbeat_ms": 10},
                      faults=[{"kind": "lost_heartbeat", "at_cycle": 20, "duration_s": 0.03}])
    rig = rig_factory(cfg)
    rig.service(0)
    beats = []
    for k in range(1, 81):
        rig.send(co.COB_SYNC)
        rig.now_ns = k * MS
        if any(m.arbitration_id == 0x701 for m in rig.service()):
            beats.append(k)
    assert beats == [10, 50, 60, 70, 80]  # lockstep cycles 20..49 without heartbeats
    assert rig.emu.stats["heartbeats_suppressed"] == 3


def _positions(rig: Rig, n: int, node: int = 1, torque: int = 0) -> list[int | None]:
    out: list[int | None] = []
    for _ in range(n):
        tp = rig.sync({node: (CW_EN, torque)} if torque else None)
        out.append(tp[node][1] if node in tp else None)
    return out


def test_drop_probability_is_seeded_and_near_the_rate(rig_factory) -> None:
    def run(suffix: str) -> list[int | None]:
        cfg = make_config(seed=5, faults=[{"kind": "drop", "at_s": 0.0, "probability": 0.3}])
        rig = rig_factory(cfg, suffix)
        rig.service(0)
        rig.nmt(co.NmtCommand.START_REMOTE_NODE)
        return _positions(rig, 1000)

    a, b = run("-a"), run("-b")
    dropped = sum(p is None for p in a)
    assert a == b  # same seed, same losses
    assert 240 <= dropped <= 360  # binomial(1000, 0.3): mean 300, sd 14.5


def test_drop_burst_window(rig_factory) -> None:
    cfg = make_config(faults=[{"kind": "drop", "at_cycle": 10, "duration_s": 0.005}])
    rig = rig_factory(cfg)
    rig.service(0)
    rig.nmt(co.NmtCommand.START_REMOTE_NODE)
    got = _positions(rig, 20)
    assert [k + 1 for k, p in enumerate(got) if p is None] == [10, 11, 12, 13, 14]
    assert rig.emu.stats["tx_dropped"] == 5


def test_delay_holds_tpdos_for_n_cycles(rig_factory) -> None:
    base_rig = rig_factory(make_config(), "-base")
    base_rig.service(0)
    base_rig.enable(1)
    ref = _positions(base_rig, 30, torque=800)
    cfg = make_config(faults=[{"kind": "delay", "at_cycle": 15, "duration_s": 0.005, "delay_cycles": 2}])
    rig = rig_factory(cfg)
    rig.service(0)
    rig.enable(1)
    got = _positions(rig, 30, torque=800)
    # enable() used 4 cycles: cycles 15..19 are indices 10..14; each arrives 2 cycles late
    assert got[:10] == ref[:10]
    assert got[10:12] == [None, None]
    assert got[12:15] == ref[10:13]  # the late ones, in order ...
    assert got[15:] == ref[15:]  # ... and at cycle 20 the delayed frames of 18, 19 came with 20's


def test_encoder_glitch_appears_once(rig_factory) -> None:
    def run(faults: list[dict], suffix: str) -> list[int | None]:
        rig = rig_factory(make_config(seed=1, faults=faults, stages=[stage("coarse", 1, noise_std_m=1e-6)]), suffix)
        rig.service(0)
        rig.nmt(co.NmtCommand.START_REMOTE_NODE)
        return _positions(rig, 40)

    clean = run([], "-a")
    glitched = run([{"kind": "encoder_glitch", "at_cycle": 25, "glitch_m": 1e-4}], "-b")
    diff = [(k + 1, g - c) for k, (c, g) in enumerate(zip(clean, glitched, strict=True)) if g != c]  # type: ignore[operator]
    assert len(diff) == 1 and diff[0][0] == 25  # once, at cycle 25
    assert abs(diff[0][1] - 1e-4 * 13_107_200) <= 1.0  # 100 µm at 13 107 200 counts/m (± the rounding)


def test_torque_limit_clamps_applied_torque(rig_factory) -> None:
    cfg = make_config(faults=[{"kind": "torque_limit", "at_s": 0.0, "torque_limit_nm": 0.05}])
    rig = rig_factory(cfg)
    rig.service(0)
    rig.enable(1)
    rig.sync({1: (CW_EN, 1000)})  # 0.637 N·m requested
    assert rig.emu.bank.u_v[0] == pytest.approx(0.05 / rig.emu.scaling[0].torque_nm_per_v)
    assert rig.sdo_read(1, co.OD_TORQUE_ACTUAL) == round(0.05 / 0.637 * 1000)


def test_rx_drop_keeps_the_previous_torque(rig_factory) -> None:
    cfg = make_config(faults=[{"kind": "drop", "at_cycle": 10, "duration_s": 0.002, "direction": "rx"}])
    rig = rig_factory(cfg)
    rig.service(0)
    rig.enable(1)  # cycles 1..4
    u = []
    for k in range(5, 15):
        rig.sync({1: (CW_EN, 10 * k)})
        u.append(round(rig.emu.bank.u_v[0] / rig.emu.scaling[0].v_per_permille))
    # window = cycles 10, 11: the RPDOs received then (meant for cycles 11, 12) are lost, those
    # cycles keep cycle 10's 100 ‰
    assert u == [50, 60, 70, 80, 90, 100, 100, 100, 130, 140]
    assert rig.emu.stats["rx_dropped"] == 2


# ---------------------------------------------------------------------------------------------
# plants: hard stops, coupling
# ---------------------------------------------------------------------------------------------


def test_fine_stage_hard_stop_and_coupling(rig_factory) -> None:
    fine = stage("fine", 2, scaling="fine", plant={"a": 10.0, "b": 50.0}, travel_limits_m=[-1e-4, 1e-4])
    for coupled, suffix in ((False, "-d"), (True, "-c")):
        rig = rig_factory(make_config(coupled=coupled, stages=[stage("coarse", 1), fine]), suffix)
        rig.service(0)
        rig.enable(2)
        for _ in range(200):
            rig.sync({2: (CW_EN, 500)})
        assert rig.emu.bank.plants[1].position_m == 1e-4 and rig.emu.bank.plants[1].at_limit
        if coupled:
            assert rig.emu.bank.plants[0].position_m < 0.0  # the fine actuator's reaction pushes the coarse back
        else:
            assert rig.emu.bank.plants[0].position_m == 0.0


# ---------------------------------------------------------------------------------------------
# ODrive
# ---------------------------------------------------------------------------------------------


def _odrive_cfg(**kw) -> EmulatorConfig:
    stages = [stage("coarse", 0), stage("fine", 1, scaling="fine")]
    return make_config(family="odrive", stages=kw.pop("stages", stages), **kw)


def _arm(rig: Rig, node: int) -> None:
    rig.send(od.arbitration_id(node, od.CommandId.SET_CONTROLLER_MODE),
             od.encode_payload(od.SetControllerMode(od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH)))
    rig.send(od.arbitration_id(node, od.CommandId.SET_AXIS_STATE),
             od.encode_payload(od.SetAxisState(od.AxisState.CLOSED_LOOP_CONTROL)))


def _torque(rig: Rig, node: int, nm: float) -> None:
    rig.send(od.arbitration_id(node, od.CommandId.SET_INPUT_TORQUE), od.encode_payload(od.SetInputTorque(nm)))


def _decoded(frames) -> list[tuple[int, od.OdriveMessage]]:
    return [od.decode(m.arbitration_id, m.data) for m in frames]


def test_odrive_boot_heartbeat_and_initial_estimates(rig_factory) -> None:
    rig = rig_factory(_odrive_cfg())
    got = _decoded(rig.service(0))
    assert got == [(0, od.Heartbeat(0, od.AxisState.IDLE, 0, True)), (0, od.EncoderEstimates(0.0, 0.0)),
                   (1, od.Heartbeat(0, od.AxisState.IDLE, 0, True)), (1, od.EncoderEstimates(0.0, 0.0))]
    assert rig.service(99 * MS) == []
    assert {n for n, m in _decoded(rig.service(100 * MS)) if isinstance(m, od.Heartbeat)} == {0, 1}


def test_odrive_lockstep_cycle_all_axes(rig_factory) -> None:
    rig = rig_factory(_odrive_cfg())
    rig.service(0)
    _arm(rig, 0)
    _arm(rig, 1)
    hb = [m for _, m in _decoded(rig.service(100 * MS)) if isinstance(m, od.Heartbeat)]
    assert [h.axis_state for h in hb] == [od.AxisState.CLOSED_LOOP_CONTROL] * 2
    _torque(rig, 0, 0.5)
    assert rig.service() == []  # waiting for axis 1's command of this cycle
    _torque(rig, 1, 0.1)
    est = _decoded(rig.service())
    assert [n for n, _ in est] == [0, 1] and rig.emu.cycle == 1
    assert rig.emu.bank.u_v == pytest.approx([0.5 / 0.18, 0.1 / 0.18])
    # axis 0 twice before axis 1: the second closes the cycle with axis 1's previous torque
    _torque(rig, 0, 0.2)
    _torque(rig, 0, 0.3)
    rig.service()
    assert rig.emu.cycle == 2 and rig.emu.bank.u_v == pytest.approx([0.2 / 0.18, 0.1 / 0.18])


def test_odrive_estimates_follow_the_plant(rig_factory) -> None:
    rig = rig_factory(_odrive_cfg(stages=[stage("coarse", 0)]))
    rig.service(0)
    _arm(rig, 0)
    rig.service(MS)
    offline = MassDamperPlant(StageParams(10.0, 5.0))
    sc = rig.emu.scaling[0]
    for _k in range(100):
        _torque(rig, 0, 0.9)
        (_n, est), = _decoded(rig.service())
        offline.step(0.9 / 0.18, 1e-3)
        q = round(offline.position_m / sc.resolution_m) * sc.resolution_m
        assert isinstance(est, od.EncoderEstimates)
        assert est.pos_turns == pytest.approx(q * sc.turns_per_m, rel=1e-6)
        assert est.vel_turns_s == pytest.approx(offline.velocity_mps * sc.turns_per_m, rel=1e-6)


def test_odrive_torque_needs_closed_loop_and_torque_mode(rig_factory) -> None:
    rig = rig_factory(_odrive_cfg(stages=[stage("coarse", 0)]))
    rig.service(0)
    _torque(rig, 0, 0.5)
    rig.service()
    assert rig.emu.bank.u_v[0] == 0.0  # IDLE
    rig.send(od.arbitration_id(0, od.CommandId.SET_AXIS_STATE),
             od.encode_payload(od.SetAxisState(od.AxisState.CLOSED_LOOP_CONTROL)))
    _torque(rig, 0, 0.5)
    rig.service()
    assert rig.emu.bank.u_v[0] == 0.0  # closed loop, but position control (firmware default)
    _arm(rig, 0)
    _torque(rig, 0, 5.0)  # beyond max_torque_nm 1.8: clamped
    rig.service()
    assert rig.emu.bank.u_v[0] == pytest.approx(1.8 / 0.18)


def test_odrive_watchdog_disables_the_axis(rig_factory) -> None:
    rig = rig_factory(_odrive_cfg(stages=[stage("coarse", 0)], odrive={"watchdog_timeout_s": 0.05}))
    rig.service(0)
    _arm(rig, 0)
    for k in range(1, 31):  # commands every ms: fed
        _torque(rig, 0, 0.5)
        rig.service(k * MS)
    assert rig.emu.odrive[0].axis_state is od.AxisState.CLOSED_LOOP_CONTROL
    rig.service(30 * MS + 50 * MS)
    assert rig.emu.odrive[0].axis_state is od.AxisState.CLOSED_LOOP_CONTROL  # exactly the timeout: not yet
    rig.service(30 * MS + 51 * MS)
    hb = [m for _, m in _decoded(rig.service(100 * MS)) if isinstance(m, od.Heartbeat)]
    assert hb == [od.Heartbeat(int(OdriveError.WATCHDOG_TIMER_EXPIRED), od.AxisState.IDLE, 0, True)]
    _torque(rig, 0, 0.5)
    rig.service(101 * MS)
    assert rig.emu.bank.u_v[0] == 0.0
    # Get_Error by RTR, then Clear_Errors and re-arm
    rig.send(od.arbitration_id(0, od.CommandId.GET_ERROR), remote=True, dlc=8)
    (_, err), = _decoded(rig.service())
    assert err == od.Error(0x01000000, 0x01000000)
    rig.send(od.arbitration_id(0, od.CommandId.CLEAR_ERRORS), od.encode_payload(od.ClearErrors()))
    _arm(rig, 0)
    rig.service()
    assert rig.emu.odrive[0].axis_state is od.AxisState.CLOSED_LOOP_CONTROL and rig.emu.odrive[0].axis_error == 0


def test_odrive_rtr_encoder_estimates_and_estop(rig_factory) -> None:
    rig = rig_factory(_odrive_cfg(stages=[stage("coarse", 0)]))
    rig.service(0)
    rig.send(od.arbitration_id(0, od.CommandId.GET_ENCODER_ESTIMATES), remote=True, dlc=8)
    assert _decoded(rig.service()) == [(0, od.EncoderEstimates(0.0, 0.0))]
    _arm(rig, 0)
    rig.send(od.arbitration_id(0, od.CommandId.ESTOP))
    rig.send(od.arbitration_id(0, od.CommandId.HEARTBEAT), remote=True, dlc=8)
    (_, hb), = _decoded(rig.service())
    assert hb == od.Heartbeat(int(OdriveError.ESTOP_REQUESTED), od.AxisState.IDLE, 0, True)
    _arm(rig, 0)  # refused while the error is active
    rig.send(od.arbitration_id(0, od.CommandId.HEARTBEAT), remote=True, dlc=8)
    (_, hb), = _decoded(rig.service())
    assert hb.axis_state is od.AxisState.IDLE and hb.procedure_result == od.ProcedureResult.DISARMED


def test_odrive_drive_fault_and_drop(rig_factory) -> None:
    cfg = _odrive_cfg(stages=[stage("coarse", 0)], faults=[
        {"kind": "drive_fault", "at_cycle": 5},
        {"kind": "drop", "at_cycle": 2, "duration_s": 0.002},
    ])
    rig = rig_factory(cfg)
    rig.service(0)
    _arm(rig, 0)
    rig.service()
    got = []
    for _ in range(8):
        _torque(rig, 0, 0.5)
        got.append(len(_decoded(rig.service())))
    assert got == [1, 0, 0, 1, 1, 1, 1, 1]  # cycles 2, 3 dropped
    ax = rig.emu.odrive[0]
    assert ax.axis_error == 0x20 and ax.axis_state is od.AxisState.IDLE  # DRV_FAULT at cycle 5


def test_odrive_realtime_encoder_period(rig_factory) -> None:
    cfg = _odrive_cfg(stages=[stage("coarse", 0)], clock="realtime", odrive={"encoder_period_s": 0.002})
    rig = rig_factory(cfg)
    rig.service(0)
    _arm(rig, 0)
    rig.service(0)
    _torque(rig, 0, 0.9)
    counts = [len([m for m in rig.service(k * 500_000) if m.arbitration_id == 0x009]) for k in range(1, 41)]
    assert sum(counts) == 10 and counts[3] == 1  # every 2 ms of 20 ms
    # realtime: the plant moved for the elapsed 20 ms with u = 5 V (exact ZOH, one held input)
    offline = MassDamperPlant(StageParams(10.0, 5.0))
    u_v = od.unpack_set_input_torque(od.encode_payload(od.SetInputTorque(0.9))) / 0.18  # float32 on the wire
    offline.step(u_v, 0.0195)  # the torque frame was handled at the 0.5 ms service
    assert rig.emu.bank.plants[0].position_m == pytest.approx(offline.position_m, rel=1e-9)


def test_emulate_command_runs_and_summarises(capsys) -> None:
    from rmtc_hil.cli import main

    assert main(["emulate", str(ROOT / "configs" / "emulator-odrive.yaml"), "--duration", "0.3",
                 "--channel", "emulate-cli-test"]) == 0
    err = capsys.readouterr()
    assert err.out == ""
    last = err.err.strip().splitlines()[-1]
    assert last.startswith("rmtc-hil emulate: {") and '"family":"odrive"' in last
    with pytest.raises(SystemExit) as missing:
        main(["emulate", str(ROOT / "configs" / "missing.yaml")])
    assert missing.value.code == 2 and "missing.yaml: no such file" in capsys.readouterr().err


def test_emulate_rrd_records_the_true_plant_state(tmp_path, virtual_channel) -> None:
    """`emulate --rrd`: one row of the true plant state per encoder sample (here: per SYNC)."""
    import can

    from rmtc_hil.app.emulate import attach_recorder, emulator_channels
    from rmtc_hil.cli import main
    from rmtc_hil.config.emulator import load_emulator_config
    from rmtc_hil.edge.emulator.emulator import Emulator
    from rmtc_hil.edge.telemetry import MemorySink, read_rrd

    cfg, scaling = load_emulator_config(ROOT / "configs" / "emulator-cia402.yaml")
    sink = MemorySink(emulator_channels(("coarse", "fine")))
    with Emulator.open(cfg, scaling, interface="virtual", channel=virtual_channel) as emu, \
            can.Bus(interface="virtual", channel=virtual_channel) as master:
        attach_recorder(emu, sink)
        for k in range(5):
            master.send(can.Message(arbitration_id=co.COB_SYNC, data=b"", is_extended_id=False))
            emu.service(k * 1_000_000)
    assert list(sink.k) == [1, 2, 3, 4, 5]
    assert (sink.column("emulator/coarse/position_m") == 0.0).all()  # not enabled: no torque, at rest
    out = tmp_path / "emu.rrd"
    assert main(["emulate", str(ROOT / "configs" / "emulator-cia402.yaml"), "--duration", "0.2",
                 "--channel", virtual_channel + "-cli", "--rrd", str(out)]) == 0
    contents = read_rrd(out)
    assert "meta" in contents.static_texts


def test_config_family_enum() -> None:
    cfg = build(EmulatorConfig, {"family": "odrive", "stages": [stage("coarse", 0)]})
    assert cfg.family is DriveFamily.ODRIVE and cfg.odrive.cycle.value == "all_axes"


def test_cia402_realtime_advances_by_elapsed_time(rig_factory) -> None:
    rig = rig_factory(make_config(clock="realtime"))
    rig.service(0)
    rig.enable(1)  # 4 SYNCs, 1 ms apart (Rig.sync advances now by 1 ms)
    t_on = rig.now_ns
    rig.send(0x201, co.encode_rpdo1(CW_EN, 600))
    rig.service(t_on)  # the torque applies from its reception
    for k in range(1, 8):  # irregular SYNC times: the plant follows wall time, not SYNC count
        rig.send(co.COB_SYNC)
        rig.service(t_on + k * k * 300_000)
    elapsed_s = 49 * 300_000 * 1e-9
    offline = MassDamperPlant(StageParams(10.0, 5.0))
    offline.step(rig.emu.scaling[0].u_v_from_torque_permille(600), elapsed_s)
    assert rig.emu.bank.plants[0].position_m == pytest.approx(offline.position_m, rel=1e-12)
    assert rig.emu.cycle == 4 + 7

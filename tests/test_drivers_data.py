"""drivers/ data against the codecs: the DBC (cantools), the EDS (canopen), the scaling tables,
and the bus-load arithmetic against the timing note in docs (two axes at 1 kHz, 1 Mbit/s).

DBC source: ODrive CAN Simple docs (odriverobotics/ODrive docs/can-protocol.rst,
docs/_static/can-protocol.csv) and the 0.6.x definitions generated from ODrive's DBC
(odriverobotics/ros_odrive odrive_base/include/can_simple_messages.hpp). EDS semantics: CiA 301 / 402.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import canopen
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rmtc_hil.config.scaling import default_scaling_path, load_scaling
from rmtc_hil.core.protocol import busload as bl
from rmtc_hil.core.protocol import cia402 as c
from rmtc_hil.core.protocol import odrive as o
from rmtc_hil.core.protocol import scaling as sc
from rmtc_hil.errors import ConfigError, ValueRangeError

DRIVERS = Path(__file__).resolve().parents[1] / "drivers"
DBC = DRIVERS / "odrive" / "odrive-cansimple.dbc"
EDS = DRIVERS / "cia402" / "rmtc_cst_drive.eds"


# ---- DBC vs odrive.py -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC))


def _signals(msg: o.OdriveMessage) -> dict[str, float | int]:
    """Our message as DBC signal values (raw numbers)."""
    if isinstance(msg, o.Heartbeat):
        return {
            "Axis_Error": msg.axis_error,
            "Axis_State": int(msg.axis_state),
            "Procedure_Result": msg.procedure_result,
            "Trajectory_Done_Flag": int(msg.trajectory_done),
        }
    if isinstance(msg, o.Error):
        return {"Active_Errors": msg.active_errors, "Disarm_Reason": msg.disarm_reason}
    if isinstance(msg, o.SetAxisState):
        return {"Axis_Requested_State": int(msg.requested_state)}
    if isinstance(msg, o.EncoderEstimates):
        return {"Pos_Estimate": msg.pos_turns, "Vel_Estimate": msg.vel_turns_s}
    if isinstance(msg, o.SetControllerMode):
        return {"Control_Mode": int(msg.control_mode), "Input_Mode": int(msg.input_mode)}
    if isinstance(msg, o.SetInputTorque):
        return {"Input_Torque": msg.torque_nm}
    if isinstance(msg, o.ClearErrors):
        return {"Identify": int(msg.identify)}
    if isinstance(msg, o.Torques):
        return {"Torque_Target": msg.torque_target_nm, "Torque_Estimate": msg.torque_estimate_nm}
    if isinstance(msg, o.Estop):
        return {}
    raise AssertionError(msg)


def test_dbc_has_every_command_for_nodes_0_and_1(db: Any) -> None:
    for node in (0, 1):
        for cmd, spec in o.MESSAGES.items():
            m = db.get_message_by_frame_id(o.arbitration_id(node, cmd))
            assert m.name == f"Axis{node}_{spec.name}"
            assert m.length == spec.dlc
            assert not m.is_extended_frame
    assert len(db.messages) == 2 * len(o.MESSAGES)


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(min_value=0, max_value=2**32 - 1)
MESSAGES = st.one_of(
    st.builds(o.Heartbeat, u32, st.sampled_from(o.AxisState), st.integers(0, 255), st.booleans()),
    st.just(o.Estop()),
    st.builds(o.Error, u32, u32),
    st.builds(o.SetAxisState, st.sampled_from(o.AxisState)),
    st.builds(o.EncoderEstimates, f32, f32),
    st.builds(o.SetControllerMode, st.sampled_from(o.ControlMode), st.sampled_from(o.InputMode)),
    st.builds(o.SetInputTorque, f32),
    st.builds(o.ClearErrors, st.booleans()),
    st.builds(o.Torques, f32, f32),
)


@settings(max_examples=600, deadline=None)
@given(node=st.sampled_from((0, 1)), msg=MESSAGES)
def test_cantools_and_codec_agree(db: Any, node: int, msg: o.OdriveMessage) -> None:
    arb, data = o.encode(node, msg)
    m = db.get_message_by_frame_id(arb)
    # cantools encodes the same bytes (unused bits 0, cantools default padding=False) ...
    assert m.encode(_signals(msg), scaling=False) == data
    # ... and decodes our bytes to the same values
    assert m.decode(data, decode_choices=False, scaling=False) == _signals(msg)
    # and our decoder reads cantools' bytes back to the message
    assert o.decode(arb, m.encode(_signals(msg), scaling=False)) == (node, msg)


def test_dbc_golden_set_input_torque(db: Any) -> None:
    # ODrive docs: Set_Input_Torque node 0 (id 0x00E), float32 1.0 N·m -> 00 00 80 3F
    assert db.get_message_by_name("Axis0_Set_Input_Torque").encode({"Input_Torque": 1.0}) == bytes.fromhex("0000803f")


# ---- EDS vs cia402.py --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def od() -> Any:
    return canopen.import_od(str(EDS), 1)


def _var(od: Any, entry: c.ObjectEntry) -> Any:
    obj = od[entry.index]
    if isinstance(obj, canopen.objectdictionary.ODVariable):
        assert entry.subindex == 0
        return obj
    return obj[entry.subindex]


@pytest.mark.parametrize("entry", c.OBJECTS, ids=lambda e: f"{e.index:04X}sub{e.subindex}")
def test_every_codec_object_in_eds_with_its_type(od: Any, entry: c.ObjectEntry) -> None:
    var = _var(od, entry)
    assert var.data_type == int(entry.data_type), var.name


def _mapping(od: Any, index: int) -> list[int]:
    rec = od[index]
    n = rec[0].default
    return [rec[i].default for i in range(1, n + 1)]


def test_eds_pdo_mapping_matches_codec(od: Any) -> None:
    assert _mapping(od, 0x1600) == [e.mapping_value for e in c.RPDO1_MAPPING]
    assert _mapping(od, 0x1A00) == [e.mapping_value for e in c.TPDO1_MAPPING]
    node = 1
    assert od[0x1400][1].default == c.cob_id(c.FrameKind.RPDO1, node)
    assert od[0x1800][1].default == c.cob_id(c.FrameKind.TPDO1, node)
    assert od[0x1400][2].default == c.PDO_TRANSMISSION_SYNC_EVERY
    assert od[0x1800][2].default == c.PDO_TRANSMISSION_SYNC_EVERY
    assert od[0x1005].default == c.COB_SYNC
    assert od[0x1014].default == c.cob_id(c.FrameKind.EMCY, node)
    for entry in (*c.RPDO1_MAPPING, *c.TPDO1_MAPPING):
        assert _var(od, entry).pdo_mappable


def test_eds_node_relative_cob_ids() -> None:
    od7 = canopen.import_od(str(EDS), 7)
    assert od7[0x1800][1].default == 0x187
    assert od7[0x1400][1].default == 0x207


def test_eds_profile_values(od: Any) -> None:
    assert od[0x1000].default & 0xFFFF == 402  # device profile number
    m = c.ModeOfOperation
    csx = (m.CYCLIC_SYNC_POSITION, m.CYCLIC_SYNC_VELOCITY, m.CYCLIC_SYNC_TORQUE)
    assert od[0x6502].default == c.supported_modes_mask(csx)
    coarse = load_scaling(default_scaling_path(sc.DriveFamily.CIA402)).axis("coarse")
    assert od[0x6076].default == coarse.rated_torque_mnm
    assert od[0x6072].default == coarse.max_torque_permille
    assert od[0x608F][1].default == coarse.encoder_counts_per_rev
    assert od.device_information.nr_of_RXPDO == 1
    assert od.device_information.nr_of_TXPDO == 1
    assert 1_000_000 in od.device_information.allowed_baudrates


# ---- scaling tables ---------------------------------------------------------------------------


@pytest.mark.parametrize("family", list(sc.DriveFamily))
def test_scaling_tables_load(family: sc.DriveFamily) -> None:
    table = load_scaling(default_scaling_path(family))
    assert table.family is family
    assert set(table.axes) == {"coarse", "fine"}
    for axis in table.axes.values():
        assert axis.u_max_v == pytest.approx(10.0)


def test_scaling_cia402_numbers() -> None:
    a = load_scaling(default_scaling_path(sc.DriveFamily.CIA402)).axis("coarse")
    assert a.counts_per_m == pytest.approx(131072 / 0.010)  # 17 bit, 10 mm lead
    assert a.counts_from_position_m(0.010) == 131072
    assert a.position_m_from_counts(131072) == pytest.approx(0.010)
    assert a.counts_from_position_m(-1e-6) == -13  # 1 µm ≈ 13.1 counts
    assert a.torque_permille_from_u_v(10.0) == 3000
    assert a.torque_permille_from_u_v(-10.0 / 3) == -1000  # rated torque
    assert a.torque_permille_from_u_v(0.0) == 0
    assert a.u_v_from_torque_permille(1000) == pytest.approx(10.0 / 3)
    assert a.velocity_m_s_from_counts_s(13107200) == pytest.approx(1.0)
    for bad in (10.1, -10.1, math.nan, math.inf):
        with pytest.raises(ValueRangeError):
            a.torque_permille_from_u_v(bad)
    for bad in (200.0, math.nan):
        with pytest.raises(ValueRangeError):
            a.counts_from_position_m(bad)


def test_scaling_odrive_numbers() -> None:
    a = load_scaling(default_scaling_path(sc.DriveFamily.ODRIVE)).axis("fine")
    assert a.turns_per_m == pytest.approx(100.0)
    assert a.turns_from_position_m(0.05) == pytest.approx(5.0)
    assert a.position_m_from_turns(5.0) == pytest.approx(0.05)
    assert a.velocity_m_s_from_turns_s(100.0) == pytest.approx(1.0)
    assert a.torque_nm_from_u_v(5.0) == pytest.approx(0.9)
    assert a.u_v_from_torque_nm(0.9) == pytest.approx(5.0)
    with pytest.raises(ValueRangeError):
        a.torque_nm_from_u_v(10.5)
    with pytest.raises(ValueRangeError):
        a.turns_from_position_m(math.nan)
    with pytest.raises(ValueRangeError):
        load_scaling(default_scaling_path(sc.DriveFamily.ODRIVE)).axis("middle")


def test_scaling_rejects_bad_tables(tmp_path: Path) -> None:
    p = tmp_path / "s.yaml"
    p.write_text("family: cia402\naxes:\n  x:\n    encoder_counts_per_rev: 0\n    lead_m_per_rev: 0.01\n"
                 "    torque_nm_per_v: 0.1\n    rated_torque_nm: 1.0\n    max_torque_nm: 2.0\n")
    with pytest.raises(ConfigError, match="encoder_counts_per_rev"):
        load_scaling(p)
    p.write_text("family: cia402\naxes:\n  x:\n    encoder_counts_per_rev: 4\n    lead_m_per_rev: 0.01\n"
                 "    torque_nm_per_v: 0.1\n    rated_torque_nm: 1.0\n    max_torque_nm: 2.0\n    colour: red\n")
    with pytest.raises(ConfigError, match="colour"):
        load_scaling(p)
    p.write_text("family: canbus\naxes: {}\n")
    with pytest.raises(ConfigError, match="family"):
        load_scaling(p)


@settings(max_examples=300, deadline=None)
@given(x=st.floats(min_value=-0.5, max_value=0.5))
def test_position_round_trip_within_one_count(x: float) -> None:
    a = load_scaling(default_scaling_path(sc.DriveFamily.CIA402)).axis("fine")
    assert abs(a.position_m_from_counts(a.counts_from_position_m(x)) - x) <= 0.5 * a.resolution_m + 1e-15


# ---- bus load --------------------------------------------------------------------------------


def test_frame_bits() -> None:
    # classic CAN standard frame: 47 + 8n bits incl. 3 bits intermission; worst-case stuffing
    # adds floor((34 + 8n - 1) / 4)
    assert bl.frame_bits(0) == 47
    assert bl.frame_bits(8) == 111
    assert bl.frame_bits(0, bl.Stuffing.WORST) == 55
    assert bl.frame_bits(8, bl.Stuffing.WORST) == 135
    assert bl.frame_bits(8, extended=True) == 131
    with pytest.raises(ValueRangeError):
        bl.frame_bits(9)


def test_bus_load_matches_timing_floor_note() -> None:
    # measured on the bench: two axes at 1 kHz, 1 Mbit/s: CiA 402 (SYNC + 2 RPDO of 4 B +
    # 2 TPDO of 6 B) 39.5 % nominal, 47.5 % worst-case stuffing; ODrive (2 torque + 2 encoder) 38 % / 46 %.
    cia = bl.cia402_cycle_frames(2)
    od = bl.odrive_cycle_frames(2)
    assert bl.bus_load(cia, 1000, 1e6) == pytest.approx(0.395)
    assert bl.bus_load(cia, 1000, 1e6, bl.Stuffing.WORST) == pytest.approx(0.475)
    assert bl.bus_load(od, 1000, 1e6) == pytest.approx(0.38)
    assert bl.bus_load(od, 1000, 1e6, bl.Stuffing.WORST) == pytest.approx(0.46)
    # the cyclic frame lengths are the codecs' DLCs
    assert cia == (0, c.RPDO1_DLC, c.RPDO1_DLC, c.TPDO1_DLC, c.TPDO1_DLC)
    assert od == (4, 4, 8, 8)
    assert o.MESSAGES[o.CommandId.SET_INPUT_TORQUE].dlc == 4
    assert o.MESSAGES[o.CommandId.GET_ENCODER_ESTIMATES].dlc == 8
    # two heartbeats at 10 Hz add 2 * 111 * 10 bit/s
    assert bl.periodic_load([(8, 10.0), (8, 10.0)], 1e6) == pytest.approx(0.00222)

"""The drives: config section (rmtc_hil.config.drives) through the YAML loader, and the relative
paths of a config (read beside the config file, not in the current directory)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rmtc_hil.config.drives import DriveProtocol, DrivesConfig
from rmtc_hil.config.emulator import load_emulator_config
from rmtc_hil.config.loader import build
from rmtc_hil.config.resources import DRIVERS_DIR
from rmtc_hil.config.system import load_system
from rmtc_hil.edge.drives.cia402 import Cia402Drive
from rmtc_hil.edge.drives.factory import build_drives
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import ConfigError

BASE = {"protocol": "cia402", "axes": [{"name": "coarse", "node_id": 1}, {"name": "fine", "node_id": 2}]}


def test_defaults_and_scaling_lookup() -> None:
    cfg = build(DrivesConfig, BASE)
    # no bus named anywhere: nothing defaults to an in-process bus
    assert cfg.protocol is DriveProtocol.CIA402 and cfg.interface is None and cfg.channel is None
    assert cfg.bitrate is None and cfg.master_node_id == 0x7F
    assert cfg.axis_scaling(cfg.axes[0]).rated_torque_mnm == 637


def test_max_torque_override_and_inline_scaling() -> None:
    inline = {"encoder_counts_per_rev": 1000, "lead_m_per_rev": 0.005, "torque_nm_per_v": 0.1,
              "rated_torque_nm": 1.0, "max_torque_nm": 2.0}
    cfg = build(DrivesConfig, {**BASE, "axes": [{"name": "x", "node_id": 3, "scaling": inline, "max_torque_nm": 1.5}]})
    s = cfg.axis_scaling(cfg.axes[0])
    assert s.max_torque_nm == 1.5 and s.max_torque_permille == 1500 and s.counts_per_m == 200_000


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"bogus": 1}, "bogus"),
        ({"interface": "udp_multicast"}, "interface"),
        ({"axes": [{"name": "a", "node_id": 1}, {"name": "a", "node_id": 2}]}, "axes"),
        ({"axes": [{"name": "a", "node_id": 1}, {"name": "b", "node_id": 1}]}, "axes"),
        ({"axes": [{"name": "a", "node_id": 127}]}, "master_node_id"),
        ({"protocol": "odrive", "axes": [{"name": "a", "node_id": 64}]}, "axes[0].node_id"),
        ({"master_heartbeat_timeout_s": 0.01}, "master_heartbeat_timeout_s"),
        ({"axes": [{"name": "a", "node_id": 1, "software_limits_m": [0.1, -0.1]}]}, "software_limits_m"),
        ({"cycle_period_s": 0}, "cycle_period_s"),
    ],
)
def test_bad_values_name_the_key(patch: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        build(DrivesConfig, {**BASE, **patch}, file="drives.yaml")


def test_max_torque_beyond_the_table_is_refused() -> None:
    cfg = build(DrivesConfig, {**BASE, "axes": [{"name": "coarse", "node_id": 1, "max_torque_nm": 50.0}]})
    with pytest.raises(ConfigError, match="max_torque_nm"):
        cfg.axis_scaling(cfg.axes[0])


# --- relative paths: against the folder of the config file, not the current directory ----------

_SYSTEM = """\
drives:
  protocol: cia402
  interface: virtual
  channel: rmtc-paths
  scaling_file: {scaling}
  eds_file: {eds}
  axes:
    - {{name: coarse, node_id: 1}}
    - {{name: fine, node_id: 2}}
control:
  fine: {{range_m: 0.0005}}
safety:
  fine: {{range_m: 0.0005}}
"""


def _table(rated_torque_nm: float) -> str:
    """A CiA 402 scaling table with both axes, told apart by their rated torque."""
    axis = (f"    encoder_counts_per_rev: 131072\n    lead_m_per_rev: 0.01\n    torque_nm_per_v: 0.2\n"
            f"    rated_torque_nm: {rated_torque_nm}\n    max_torque_nm: 2.0\n")
    return f"family: cia402\naxes:\n  coarse:\n{axis}  fine:\n{axis}"


def _rig(tmp_path: Path, scaling: str = "my-scaling.yaml", eds: str = "eds/my-drive.eds") -> tuple[Path, Path]:
    """rig/config.yaml beside rig/my-scaling.yaml and rig/eds/my-drive.eds; the cwd (another folder)
    holds a decoy my-scaling.yaml and eds/my-drive.eds that must not be read."""
    rig, elsewhere = tmp_path / "rig", tmp_path / "elsewhere"
    for d in (rig / "eds", elsewhere / "eds"):
        d.mkdir(parents=True)
    (rig / "my-scaling.yaml").write_text(_table(0.5), encoding="utf-8")
    (elsewhere / "my-scaling.yaml").write_text(_table(0.9), encoding="utf-8")
    eds_text = (DRIVERS_DIR / "cia402" / "rmtc_cst_drive.eds").read_text(encoding="utf-8")
    (rig / "eds" / "my-drive.eds").write_text(eds_text, encoding="utf-8")
    (elsewhere / "eds" / "my-drive.eds").write_text(eds_text, encoding="utf-8")
    (rig / "config.yaml").write_text(_SYSTEM.format(scaling=scaling, eds=eds), encoding="utf-8")
    return rig, elsewhere


def test_relative_scaling_and_eds_files_are_read_beside_the_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig, elsewhere = _rig(tmp_path)
    monkeypatch.chdir(elsewhere)
    cfg = load_system("../rig/config.yaml")  # a relative config path, from another cwd
    d = cfg.drives
    assert d.scaling_file == str(rig.resolve() / "my-scaling.yaml")
    assert d.eds_file == str(rig.resolve() / "eds" / "my-drive.eds")
    assert [d.axis_scaling(a).rated_torque_nm for a in d.axes] == [0.5, 0.5]  # not the cwd's 0.9
    assert d.axis_scaling(d.axes[0]).rated_torque_mnm == 500


def test_the_drive_objects_get_the_resolved_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, virtual_channel: str
) -> None:
    """Up to the drive objects (the factory's seam, on an in-process bus): EDS path and scaling."""
    rig, elsewhere = _rig(tmp_path)
    monkeypatch.chdir(elsewhere)
    cfg = load_system(rig / "config.yaml")
    drives_cfg = dataclasses.replace(cfg.drives, channel=virtual_channel)
    transport = CanTransport.open("virtual", virtual_channel)
    try:
        group = build_drives(drives_cfg, transport)
        assert all(isinstance(dr, Cia402Drive) for dr in group.drives)
        opts = [dr.options.eds_path for dr in group.drives if isinstance(dr, Cia402Drive)]
        assert opts == [rig.resolve() / "eds" / "my-drive.eds"] * 2
        assert [dr.scaling.rated_torque_mnm for dr in group.drives] == [500, 500]
    finally:
        transport.close()


def test_absolute_and_default_paths_are_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rig, elsewhere = _rig(tmp_path, scaling=str(tmp_path / "elsewhere" / "my-scaling.yaml"), eds="null")
    monkeypatch.chdir(tmp_path)
    cfg = load_system(rig / "config.yaml")
    assert cfg.drives.scaling_file == str(elsewhere / "my-scaling.yaml")  # absolute: as written
    assert cfg.drives.eds_file is None
    assert cfg.drives.axis_scaling(cfg.drives.axes[0]).rated_torque_nm == 0.9
    text = (rig / "config.yaml").read_text(encoding="utf-8")
    (rig / "config.yaml").write_text(text.replace(str(elsewhere / "my-scaling.yaml"), "null"), encoding="utf-8")
    cfg = load_system(rig / "config.yaml")
    assert cfg.drives.scaling_file is None
    assert cfg.drives.axis_scaling(cfg.drives.axes[0]).rated_torque_mnm == 637  # drivers/cia402/scaling.yaml


@pytest.mark.parametrize(
    ("scaling", "eds", "key", "needles"),
    [
        ("missing.yaml", "null", "drives.scaling_file", ["missing.yaml: file not found"]),
        ("eds/my-drive.eds", "null", "drives.scaling_file", ["my-drive.eds: invalid YAML"]),
        ("my-scaling.yaml", "missing.eds", "drives.eds_file", ["missing.eds: file not found"]),
        ("my-scaling.yaml", "eds", "drives.eds_file", ["eds: not a regular file"]),
        (str(DRIVERS_DIR / "odrive" / "scaling.yaml"), "null", "drives.scaling_file",
         ["is a odrive scaling table, the drives are cia402"]),
    ],
)
def test_a_bad_file_names_the_config_and_the_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, scaling: str, eds: str, key: str, needles: list[str]
) -> None:
    rig, elsewhere = _rig(tmp_path, scaling=scaling, eds=eds)
    monkeypatch.chdir(elsewhere)
    with pytest.raises(ConfigError) as info:
        load_system("../rig/config.yaml")
    msg = str(info.value)
    assert msg.startswith(f"../rig/config.yaml: {key}: "), msg
    assert info.value.file == "../rig/config.yaml" and info.value.key == key
    for n in needles:
        assert n in msg, msg
    if "not found" in msg:  # the path it looked for: in the config's folder, not the cwd
        assert str(rig.resolve()) in msg, msg


def test_an_axis_missing_from_the_table_or_over_its_torque_is_refused_at_load(tmp_path: Path) -> None:
    rig, _ = _rig(tmp_path)
    cfg_path = rig / "config.yaml"
    text = cfg_path.read_text(encoding="utf-8")
    cfg_path.write_text(text.replace("{name: fine, node_id: 2}", "{name: fine, node_id: 2, scaling_axis: top}"),
                        encoding="utf-8")
    with pytest.raises(ConfigError, match=r"config.yaml: drives.axes\[1\].scaling_axis: no axis 'top' in the "
                                          r"scaling table .*my-scaling.yaml; it has coarse, fine"):
        load_system(cfg_path)
    cfg_path.write_text(text.replace("{name: coarse, node_id: 1}", "{name: coarse, node_id: 1, max_torque_nm: 3.0}"),
                        encoding="utf-8")
    with pytest.raises(ConfigError, match=r"config.yaml: drives.axes\[0\].max_torque_nm: got 3.0, expected at most "
                                          r"the scaling's 2.0 N·m"):
        load_system(cfg_path)


def test_the_emulator_section_and_an_emulator_config_resolve_beside_their_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig, elsewhere = _rig(tmp_path)
    emulator = ("emulator:\n  family: cia402\n  scaling_table: my-scaling.yaml\n  cia402: {eds: eds/my-drive.eds}\n"
                "  stages:\n    - {name: coarse, node_id: 1, plant: {a: 10.0, b: 5.0}}\n")
    (rig / "config.yaml").write_text((rig / "config.yaml").read_text(encoding="utf-8") + emulator, encoding="utf-8")
    (rig / "emu.yaml").write_text(emulator.replace("emulator:\n", "").replace("\n  ", "\n")[2:], encoding="utf-8")
    monkeypatch.chdir(elsewhere)
    cfg = load_system("../rig/config.yaml")
    assert cfg.emulator is not None
    assert cfg.emulator.scaling_table == str(rig.resolve() / "my-scaling.yaml")
    assert cfg.emulator.cia402.eds == str(rig.resolve() / "eds" / "my-drive.eds")
    assert cfg.emulator.resolve_scaling()[0].rated_torque_nm == 0.5
    emu, scaling = load_emulator_config("../rig/emu.yaml")
    assert emu.scaling_table == str(rig.resolve() / "my-scaling.yaml")
    assert emu.cia402.eds == str(rig.resolve() / "eds" / "my-drive.eds")
    assert scaling[0].rated_torque_nm == 0.5  # not the cwd's decoy (0.9), which the old lookup preferred

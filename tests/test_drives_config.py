"""The drives: config section (rmtc_hil.config.drives) through the YAML loader."""

from __future__ import annotations

import pytest

from rmtc_hil.config.drives import DriveProtocol, DrivesConfig
from rmtc_hil.config.loader import build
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

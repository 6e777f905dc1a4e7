"""The generic YAML -> frozen dataclass loader: keys, types, bounds, nesting, file errors."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from rmtc_hil.config.loader import build, field_, load
from rmtc_hil.errors import ConfigError


class Color(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclass(frozen=True)
class Inner:
    gain: float = field_(1.0, gt=0.0)
    name: str = "x"

    def __post_init__(self) -> None:
        if self.name == "bad":
            raise ValueError("name: 'bad' is reserved")


@dataclass(frozen=True)
class Outer:
    count: int
    color: Color = Color.RED
    inner: Inner = field(default_factory=Inner)
    optional: Inner | None = None
    pair: tuple[float, float] = (0.0, 1.0)
    many: tuple[int, ...] = ()


def test_builds_nested_with_defaults() -> None:
    o = build(Outer, {"count": 3, "color": "blue", "optional": {"gain": 2}, "many": [1, 2]})
    assert o == Outer(3, Color.BLUE, Inner(), Inner(2.0), (0.0, 1.0), (1, 2))


@pytest.mark.parametrize(
    ("data", "key", "words"),
    [
        ({}, "count", "missing required key"),
        ({"count": 1, "extra": 2}, "extra", "unknown key"),
        ({"count": "three"}, "count", "expected an integer"),
        ({"count": True}, "count", "expected an integer"),
        ({"count": 1, "color": "green"}, "color", "one of"),
        ({"count": 1, "inner": {"gain": -1}}, "inner.gain", ">"),
        ({"count": 1, "inner": {"gian": 1}}, "inner.gian", "unknown key"),
        ({"count": 1, "optional": {"gain": 0}}, "optional.gain", ">"),
        ({"count": 1, "optional": {"name": "bad"}}, "optional.name", "reserved"),
        ({"count": 1, "pair": [1.0]}, "pair", "expected 2"),
        ({"count": 1, "many": [1, "x"]}, "many[1]", "integer"),
        ({"count": 1, "inner": {"gain": float("nan")}}, "inner.gain", "finite"),
    ],
)
def test_errors_name_the_key(data: dict[str, object], key: str, words: str) -> None:
    with pytest.raises(ConfigError) as exc:
        build(Outer, data, file="f.yaml")
    msg = str(exc.value)
    assert msg.startswith("f.yaml: ") and f"{key}:" in msg and words in msg, msg


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load(Outer, tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("count: [1,\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: invalid YAML: line \d+"):
        load(Outer, bad)
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load(Outer, top)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="count: missing required key"):
        load(Outer, empty)


# --- one key per fact: the period and the in-process emulator's bus ---------------------------------


def test_the_period_is_loop_period_s_alone(tmp_path: Path) -> None:
    import yaml

    from rmtc_hil.config.resources import packaged_config
    from rmtc_hil.config.system import load_system

    demo = yaml.safe_load(packaged_config("demo").read_text(encoding="utf-8"))
    demo["loop"]["period_s"] = 0.002
    p = tmp_path / "d.yaml"
    p.write_text(yaml.safe_dump(demo), encoding="utf-8")
    cfg = load_system(p)
    assert cfg.loop.period_s == cfg.drives.cycle_period_s == 0.002
    assert cfg.emulator is not None and cfg.emulator.period_s == 0.002
    for section, key, value, why in (
        ("drives", "cycle_period_s", 0.002, "loop.period_s alone: the drives' SYNC"),
        ("emulator", "period_s", 0.001, "loop.period_s alone: the in-process emulator follows it"),
        ("emulator", "bus", {"interface": "virtual", "channel": "x"}, "answers on the drives' bus"),
    ):
        bad = yaml.safe_load(yaml.safe_dump(demo))
        bad[section][key] = value
        p.write_text(yaml.safe_dump(bad), encoding="utf-8")
        with pytest.raises(ConfigError) as exc:
            load_system(p)
        assert str(exc.value).startswith(f"{p}: {section}.{key}: ") and why in str(exc.value), str(exc.value)


@pytest.mark.parametrize(
    ("patch", "key", "fragment"),
    [
        ({"control": {"gains": {"u_max_v": 1.5}}}, "control",
         "gains.u_max_v 1.5 V is above the supervisor's clamp safety.coarse.u_max_v 1.3 V"),
        ({"control": {"u_plan_v": 1.31}}, "control", "u_plan_v 1.31 V is above gains.u_max_v 1.3 V"),
        ({"control": {"fine": {"gains": {"u_max_v": 2.0}}}}, "control",
         "fine.gains.u_max_v 2.0 V is above the supervisor's clamp safety.fine.u_max_v 1.3 V"),
        ({"drives": {"axes": [{"name": "coarse", "node_id": 1, "software_limits_m": [-0.1, 0.1]},
                              {"name": "fine", "node_id": 2}]}}, "drives",
         "axes[0].software_limits_m [-0.1, 0.1] must contain the supervisor's range [-0.2, 0.2] m"),
        ({"safety": {"coarse": {"u_max_v": 12.0}}}, "safety.coarse.u_max_v",
         "12.0 V is 2.293 N·m at torque_nm_per_v 0.1911, above the drive's max_torque_nm 1.911 N·m"),
    ],
)
def test_limits_nest_law_supervisor_drive(tmp_path: Path, patch: dict, key: str, fragment: str) -> None:
    """One clamp per stage (safety.*): the law saturates at it or below, the plan below the law, the
    drive's own software limit outside it and its torque limit above it — each checked at load."""
    import yaml

    from rmtc_hil.config.resources import packaged_config
    from rmtc_hil.config.system import load_system

    def merge(base: dict, extra: dict) -> dict:
        out = dict(base)
        for k, v in extra.items():
            out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    demo = yaml.safe_load(packaged_config("demo").read_text(encoding="utf-8"))
    p = tmp_path / "d.yaml"
    p.write_text(yaml.safe_dump(merge(demo, patch)), encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load_system(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {key}") and fragment in msg, msg

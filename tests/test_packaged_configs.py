"""The data shipped in the package (configs/, drivers/ through importlib.resources) and the CLI's
CONFIG arguments: a file path or a packaged name; ``rmtc-hil configs list|show``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rmtc_hil.cli import main
from rmtc_hil.config import resources
from rmtc_hil.config.resources import list_configs, packaged_config, resolve_config
from rmtc_hil.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_the_package_reaches_the_top_level_data_folders() -> None:
    assert resources.CONFIGS_DIR.resolve() == (REPO / "configs").resolve()
    assert resources.DRIVERS_DIR.resolve() == (REPO / "drivers").resolve()
    assert resources.default_eds_path().is_file() and resources.default_eds_path().suffix == ".eds"


def test_every_shipped_file_is_declared_package_data() -> None:
    """Each file under configs/ and drivers/ matches a package-data pattern, so the wheel has it."""
    from fnmatch import fnmatch

    patterns = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"][
        "package-data"]["rmtc_hil"]
    for top in ("configs", "drivers"):
        for f in (REPO / top).rglob("*"):
            if f.is_file() and not f.name.startswith("."):  # (.gitattributes: git's, not data)
                rel = f.relative_to(REPO).as_posix()
                assert any(fnmatch(rel, p) and rel.count("/") == p.count("/") for p in patterns), rel


def test_list_and_resolve_names() -> None:
    names = [c.name for c in list_configs()]
    assert names == sorted(names) and {"demo", "paper/case3", "paper/dual_case3_nmc"} <= set(names)
    case3 = next(c for c in list_configs() if c.name == "paper/case3")
    assert case3.summary == "The paper's Section 4, case 3: Coulomb friction f_c = +0.1 V for ẏ > 0, −0.1 V for ẏ < 0."
    assert packaged_config("paper/case3") == packaged_config("paper/case3.yaml") == case3.path
    assert resolve_config("paper/case3") == case3.path


def test_a_file_path_wins_over_a_packaged_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").write_text("x: 1\n", encoding="utf-8")
    assert resolve_config("demo") == Path("demo")
    (tmp_path / "dir.yaml").mkdir()
    with pytest.raises(ConfigError, match=r"dir\.yaml: not a regular file"):
        resolve_config("dir.yaml")


@pytest.mark.parametrize("name", ["../pyproject", "/etc/passwd", "paper/../../pyproject", "x" * 300, "a\0b", "nope"])
def test_hostile_or_unknown_names_are_one_clear_error(name: str) -> None:
    with pytest.raises(ConfigError) as exc:
        packaged_config(name)
    assert "packaged config" in str(exc.value) and len(str(exc.value)) < 700


def test_configs_list_and_show(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["configs", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(list_configs()) and any(line.startswith("paper/case3 ") for line in lines)
    assert main(["configs", "list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)["configs"]
    assert {c["name"] for c in listed} == {c.name for c in list_configs()}
    assert all(Path(c["file"]).is_file() for c in listed)
    assert main(["configs", "show", "paper/case3"]) == 0
    assert capsys.readouterr().out == (REPO / "configs" / "paper" / "case3.yaml").read_text(encoding="utf-8")


def test_configs_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["configs", "show"]) == 2
    assert "configs show needs a NAME" in capsys.readouterr().err
    assert main(["configs", "show", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no packaged config 'nope'; the packaged configs are: demo," in err
    assert main(["configs", "list", "demo"]) == 2


def test_commands_take_packaged_names_from_any_directory(tmp_path: Path) -> None:
    """From a directory with no configs/ in it, as after `pip install`."""
    env = {**os.environ, "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-m", "rmtc_hil", "simulate", "paper/case3", "--json"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["settle_time_s"] < 0.36
    out = subprocess.run([sys.executable, "-m", "rmtc_hil", "simulate", "paper/nope"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "paper/nope: no such file, and no packaged config" in out.stderr
    assert list(tmp_path.iterdir()) == []

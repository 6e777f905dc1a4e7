"""The data shipped with the package: configs and per-drive description files.

In the source tree they are the top-level ``configs/`` and ``drivers/`` folders; the package reaches
them through the links ``rmtc_hil/configs`` and ``rmtc_hil/drivers``, and a wheel carries them as
package data (``pyproject.toml``, ``[tool.setuptools.package-data]``). Everything here reads them
through :mod:`importlib.resources`, so the same names work in a checkout, an editable install and
a wheel installed anywhere.

A *packaged name* is a config's path below ``configs/`` without ``.yaml``: ``demo``,
``paper/case3``, ``rig/cia402-can0``. Every CONFIG argument of the CLI takes either a file path or
such a name (:func:`resolve_config`); ``rmtc-hil configs list`` shows them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from rmtc_hil.core.protocol.scaling import DriveFamily
from rmtc_hil.errors import ConfigError

__all__ = [
    "CONFIGS_DIR",
    "DRIVERS_DIR",
    "MAX_SHOW_BYTES",
    "PackagedConfig",
    "default_eds_path",
    "default_scaling_path",
    "list_configs",
    "packaged_config",
    "resolve_config",
]


def _package_dir(name: str) -> Path:
    # An installed wheel or a checkout: the package is a folder on disk (a zipped install is not
    # supported: canopen and the YAML loader want real files).
    root = resources.files("rmtc_hil") / name
    if not isinstance(root, Path):
        raise ConfigError(f"rmtc_hil is not installed as files on disk; cannot read its {name}/ data ({root})")
    return root


CONFIGS_DIR = _package_dir("configs")
DRIVERS_DIR = _package_dir("drivers")

MAX_SHOW_BYTES = 1 << 20  #: the config loader's own limit

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}(?:/[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}){0,3}")


@dataclass(frozen=True)
class PackagedConfig:
    """A config shipped with the package: its name, its file and the first line of its comment."""

    name: str
    path: Path
    summary: str


def _summary(path: Path, width: int = 100) -> str:
    """The config's first sentence of its leading comment, without ``rmtc-hil <command> <file>:``."""
    words: list[str] = []
    try:
        with path.open(encoding="utf-8") as f:
            for _ in range(6):
                line = f.readline(400).strip()
                if not line.startswith("#") or not line.lstrip("#").strip():
                    break
                words.append(line.lstrip("#").strip())
    except (OSError, UnicodeDecodeError):
        return ""
    text = " ".join(words)
    head, sep, rest = text.partition(": ")
    if sep and head.startswith("rmtc-hil "):
        text = rest
    end = re.search(r"\.\s(?=[A-Z(])", text)  # a sentence's end, not "Fig. 12"
    if end is not None:
        text = text[: end.start() + 1]
    return text if len(text) <= width else text[: width - 1].rstrip() + "…"


def list_configs() -> list[PackagedConfig]:
    """Every packaged config, sorted by name."""
    out = []
    for path in sorted(CONFIGS_DIR.rglob("*.yaml")):
        if path.name == "scaling.yaml" or path.name.endswith("-scaling.yaml"):
            continue  # a scaling table kept beside a rig template (its drives.scaling_file), not a config
        name = path.relative_to(CONFIGS_DIR).with_suffix("").as_posix()
        out.append(PackagedConfig(name, path, _summary(path)))
    return out


def packaged_config(name: str) -> Path:
    """The file of a packaged config (``demo``, ``paper/case3``; ``.yaml`` optional)."""
    stem = name.removesuffix(".yaml")
    if not _NAME.fullmatch(stem) or ".." in stem:
        raise ConfigError(f"{name!r} is not a packaged config name (like demo or paper/case3)")
    path = CONFIGS_DIR / f"{stem}.yaml"
    if not path.is_file():
        names = ", ".join(c.name for c in list_configs())
        raise ConfigError(f"no packaged config {stem!r}; the packaged configs are: {names} "
                          "(rmtc-hil configs list)")
    return path


def resolve_config(text: str) -> Path:
    """A CONFIG argument: an existing file path, else a packaged config name.

    A path that names no file and is not a packaged name either gets one error that says both.
    """
    path = Path(text)
    shown = text if len(text) <= 80 else text[:79] + "…"
    try:
        if path.is_file():
            return path
        if path.exists():
            raise ConfigError(f"{shown}: not a regular file")
    except OSError as exc:  # a name too long, a path through a file, ...
        raise ConfigError(f"{shown!r}: not a usable path ({exc.strerror or exc})") from None
    stem = text.removesuffix(".yaml")
    if _NAME.fullmatch(stem) and ".." not in stem and (CONFIGS_DIR / f"{stem}.yaml").is_file():
        return CONFIGS_DIR / f"{stem}.yaml"
    raise ConfigError(f"{shown}: no such file, and no packaged config of that name "
                      "(rmtc-hil configs list shows them)")


def default_scaling_path(family: DriveFamily) -> Path:
    """The shipped scaling table of a drive family: ``drivers/<family>/scaling.yaml``."""
    return DRIVERS_DIR / family.value / "scaling.yaml"


def default_eds_path() -> Path:
    """The shipped CiA 402 EDS (a template: take the object dictionary from the vendor's EDS)."""
    return DRIVERS_DIR / "cia402" / "rmtc_cst_drive.eds"

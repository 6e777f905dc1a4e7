"""Loading the per-axis scaling tables (``drivers/<family>/scaling.yaml`` or a user's own file).

The table types are pure and live in :mod:`rmtc_hil.core.protocol.scaling`; reading the YAML is
I/O, so it lives here, through :func:`rmtc_hil.config.loader.load` (errors name file, key and value).
"""

from __future__ import annotations

from pathlib import Path

from rmtc_hil.config.loader import load
from rmtc_hil.config.resources import default_scaling_path
from rmtc_hil.core.protocol.scaling import AxisScaling, DriveFamily, ScalingTable

__all__ = ["AxisScaling", "DriveFamily", "ScalingTable", "default_scaling_path", "load_scaling"]


def load_scaling(path: str | Path) -> ScalingTable:
    """Read and validate a scaling table (ConfigError naming file/key/value on bad input)."""
    return load(ScalingTable, path)

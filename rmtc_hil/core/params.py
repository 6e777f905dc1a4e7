"""Helpers for the core's frozen parameter dataclasses (pure: no I/O, no config imports).

:func:`check` and :func:`finite` are the one form of the ``__post_init__`` checks: a failed check
raises ``ValueError("<field>: <message>")``, which the config loader reports at that key.

:func:`field_` declares a field's bounds (``ge``, ``gt``, ``le``, ``lt``) and a one-line ``doc`` as
dataclass metadata. The core only declares them; :func:`rmtc_hil.config.loader.build` reads them
when it validates a YAML mapping into the dataclass (and names the key, the value and the bound).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

_MISSING = dataclasses.MISSING


def field_(
    default: Any = _MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    doc: str = "",
    default_factory: Any = _MISSING,
) -> Any:
    """A dataclass field with bounds that :func:`rmtc_hil.config.loader.build` enforces."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "doc": doc}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def check(cond: bool, field: str, message: str) -> None:
    """ValueError ``"<field>: <message>"`` unless ``cond`` (the key prefix lets a config name the key)."""
    if not cond:
        raise ValueError(f"{field}: {message}")


def finite(x: object) -> bool:
    """True for a finite int or float (a bool is not a number here)."""
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

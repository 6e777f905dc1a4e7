"""Helpers for the core's frozen parameter dataclasses (pure: no I/O, no config imports).

:func:`field_` declares a field's bounds (``ge``, ``gt``, ``le``, ``lt``) and a one-line ``doc`` as
dataclass metadata. The core only declares them; :func:`rmtc_hil.config.loader.build` reads them
when it validates a YAML mapping into the dataclass (and names the key, the value and the bound).
"""

from __future__ import annotations

import dataclasses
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

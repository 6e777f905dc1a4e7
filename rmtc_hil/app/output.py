"""Shared output helpers for commands: a command's result on stdout (one JSON object with ``--json``).

Diagnostics (start-up notes, warnings, progress notes) are not output: they go through
``logging.getLogger(__name__)`` to stderr (:mod:`rmtc_hil.logs`), progress bars through
:mod:`rmtc_hil.app.progress`.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
from typing import Any

_log = logging.getLogger(__name__)
_PREFIX = re.compile(r"^rmtc-hil(?: [\w-]+)?: ")


def json_safe(obj: Any) -> Any:
    """Make numpy scalars/arrays and non-finite floats JSON-safe (NaN/inf -> null)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):
        return json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def print_json(obj: dict[str, Any]) -> None:
    """Print ``obj`` as one JSON object on stdout."""
    sys.stdout.write(json.dumps(json_safe(obj), sort_keys=False) + "\n")
    sys.stdout.flush()


def info(message: str) -> None:
    """A diagnostic line at INFO (kept for callers written before logging: new code uses
    ``logging.getLogger(__name__).info``). A leading ``rmtc-hil <command>: `` is dropped: the
    handler puts the command in front of every line."""
    _log.info("%s", _PREFIX.sub("", message, count=1))

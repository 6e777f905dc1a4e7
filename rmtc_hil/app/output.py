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
from pathlib import Path
from typing import Any

from rmtc_hil.errors import UsageError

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


def claim_out_dir(out: Path, marker: str, header: str, what: str) -> None:
    """Create ``out`` for a command's files, or accept it empty or holding that command's previous
    output (its ``marker`` file starting with ``header``): never write into someone's directory
    (``--out .`` in a project, ``--out ~``). ``what`` names the output in the one-line UsageError."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out: cannot create {out}: {exc.strerror or exc}") from None
    if not out.is_dir():
        raise UsageError(f"--out: {out} is not a directory")
    existing = out / marker
    if existing.exists():
        try:
            with existing.open(encoding="utf-8", errors="replace") as fh:
                head = fh.readline()
        except OSError:
            head = ""
        if not head.startswith(header):
            raise UsageError(f"--out: {existing} exists and is not a {what}; choose an empty or new directory")
    elif any(out.iterdir()):
        raise UsageError(f"--out: {out} is not empty and holds no {what}; choose an empty or new directory")

"""Shared output helpers for commands: one JSON object on stdout, progress on stderr."""

from __future__ import annotations

import json
import math
import sys
from typing import Any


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
    """A progress or log line for humans, on stderr."""
    print(message, file=sys.stderr, flush=True)

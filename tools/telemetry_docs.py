#!/usr/bin/env python3
"""Regenerate the signal tables of docs/telemetry.md from the signal table
(rmtc_hil/edge/telemetry/signals.py): ``python tools/telemetry_docs.py [--check] [FILE]``.

Without ``--check`` the generated part of FILE (default docs/telemetry.md) is rewritten in place;
with it nothing is written and the exit status is 1 when the file is out of date
(tests/test_telemetry_signals.py checks the same).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("RERUN_ANALYTICS", "0")

from rmtc_hil.edge.telemetry.signals import generated_block, render_markdown, update_document  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file", nargs="?", type=Path, default=REPO / "docs" / "telemetry.md")
    ap.add_argument("--check", action="store_true", help="only report whether FILE is up to date")
    args = ap.parse_args(argv)
    if args.check:
        ok = generated_block(args.file.read_text(encoding="utf-8")) == render_markdown()
        print(f"{args.file}: {'up to date' if ok else 'out of date: run python tools/telemetry_docs.py'}",
              file=sys.stderr)
        return 0 if ok else 1
    changed = update_document(args.file)
    print(f"{args.file}: {'updated' if changed else 'up to date'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

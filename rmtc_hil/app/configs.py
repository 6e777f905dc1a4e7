"""``rmtc-hil configs list|show NAME``: the configs shipped with the package.

Every CONFIG argument takes a file or one of these names, so ``rmtc-hil simulate paper/case3``
works from a wheel installed anywhere. ``show`` prints the file unchanged, comments included, to
copy and edit: ``rmtc-hil configs show rig/cia402-can0 > my-rig.yaml``.
"""

from __future__ import annotations

import argparse
import sys

from rmtc_hil.app.output import print_json
from rmtc_hil.config.resources import MAX_SHOW_BYTES, list_configs, packaged_config
from rmtc_hil.errors import ConfigError


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil configs list|show NAME``: list the packaged configs or print one unchanged; exit status 0.
    ConfigError for a misplaced or missing NAME, or a file over ``MAX_SHOW_BYTES``."""
    if args.action == "list":
        if args.name is not None:
            raise ConfigError("configs list takes no NAME (configs show NAME prints one)")
        configs = list_configs()
        if args.json:
            print_json({"configs": [{"name": c.name, "file": str(c.path), "summary": c.summary} for c in configs]})
            return 0
        width = max(len(c.name) for c in configs)
        for c in configs:
            print(f"{c.name:<{width}}  {c.summary}")
        return 0
    if args.name is None:
        raise ConfigError("configs show needs a NAME (configs list shows them)")
    path = packaged_config(args.name)
    with path.open("rb") as f:
        data = f.read(MAX_SHOW_BYTES + 1)
    if len(data) > MAX_SHOW_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_SHOW_BYTES} bytes")
    sys.stdout.write(data.decode("utf-8"))
    sys.stdout.flush()
    return 0

"""``rmtc-hil reproduce [--out DIR] [--quick]``: re-run the paper's simulation section.

Writes ``DIR/README.md`` (the report; figures linked by relative name so it renders on a forge),
the PNG figures and ``DIR/results.json`` (every table's numbers). ``--quick`` uses 3 noise seeds
instead of 20. The content is built by :mod:`rmtc_hil.app.report`. On a terminal, a progress bar
of the report's sections.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from rmtc_hil.app import progress
from rmtc_hil.app.output import claim_out_dir, json_safe
from rmtc_hil.app.plots import save
from rmtc_hil.app.report import (
    FULL_SEEDS,
    QUICK_SEEDS,
    REPORT_SECTIONS,
    build_report,
    figures,
    render_markdown,
    results_json,
)
from rmtc_hil.errors import UsageError

log = logging.getLogger(__name__)

REPORT_NAME = "README.md"
REPORT_TITLE = "# Reproduction of the paper's simulation section"  #: the report's first line


def write_report(out: str | Path, *, quick: bool = False) -> Path:
    """Build the report and write it with its figures into ``out``; returns the report's path."""
    out_dir = Path(out)
    # never overwrite someone's README (`--out ""` or `--out .` in a project, `--out ~`)
    claim_out_dir(out_dir, REPORT_NAME, REPORT_TITLE, "reproduce report")
    n_seeds = QUICK_SEEDS if quick else FULL_SEEDS
    log.debug("%d seeds, into %s", n_seeds, out_dir)
    # one step per section of the report, one for the figures and the files
    with progress.bar("reproduce", total=REPORT_SECTIONS + 1, unit="section") as bar:
        started = [0]

        def section(message: str) -> None:
            log.info("%s", message)
            if started[0]:
                bar.update(1)  # the previous section is done
            started[0] += 1
            bar.set_postfix_str(message[:40], refresh=True)

        rep = build_report(n_seeds, quick=quick, progress=section)
        bar.update(1)
        bar.set_postfix_str("figures and report", refresh=True)
        for name, fig in figures(rep).items():
            save(fig, out_dir / name)
        path = out_dir / REPORT_NAME
        try:
            path.write_text(render_markdown(rep), encoding="utf-8")
            (out_dir / "results.json").write_text(json.dumps(json_safe(results_json(rep)), indent=1) + "\n",
                                                  encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"--out: cannot write into {out_dir}: {exc.strerror or exc}") from None
        bar.update(1)
    failed = [c for c in rep.checks if not c.ok]
    log.info("report written to %s (%d/%d checks met)", path, len(rep.checks) - len(failed), len(rep.checks))
    for c in failed:
        log.warning("NOT met: %s: %s", c.claim, c.measured)
    return path


def run(args: argparse.Namespace) -> int:
    """`rmtc-hil reproduce`: write the report, its figures and results.json into --out; exit 0."""
    write_report(args.out, quick=args.quick)
    return 0

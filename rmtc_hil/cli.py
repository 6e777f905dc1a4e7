"""The ``rmtc-hil`` command line (its command and flag names are a stable interface that users script against).

Each command's implementation lives in ``rmtc_hil.app.<module>`` as ``run(args) -> int`` and is
imported lazily, so ``rmtc-hil trajectory`` does not pay for importing rerun or python-can.
Any :class:`~rmtc_hil.errors.RmtcError` becomes a one-line message on stderr and a non-zero exit.

A command's result goes to stdout; its diagnostics go through :mod:`logging` to stderr
(:mod:`rmtc_hil.logs`), at the level of ``-v``/``-q`` (given before or after the command).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import sys
import threading
from collections.abc import Callable, Sequence

from rmtc_hil import __version__
from rmtc_hil.errors import RmtcError, StopRequested
from rmtc_hil.logs import Verbosity
from rmtc_hil.logs import configure as configure_logging

log = logging.getLogger(__name__)


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions and epilogs as written (examples keep their lines); an option's default is shown
    as ``(default: X)`` unless its help already says what it defaults to, or it has no value
    (None, a flag's False, a count's 0)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "%(default)" in text or "default" in text.lower():
            return text
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return text
        if isinstance(action, argparse._CountAction | argparse._VersionAction):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line naming the argument (exit 2), and shows defaults and
    examples in ``--help`` (:class:`HelpFormatter`)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def finite_float(text: str) -> float:
    """argparse type: a finite float (not nan or inf); ArgumentTypeError otherwise."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def bounded_float(lo: float, hi: float, *, lo_open: bool = False) -> Callable[[str], float]:
    """A finite number in [lo, hi] (or (lo, hi] with ``lo_open``): every physical argument has a bound,
    so 1e308 is a one-line error, not an overflow traceback or an absurd result with exit 0."""

    def parse(text: str) -> float:
        v = finite_float(text)
        if v > hi or v < lo or (lo_open and v == lo):
            lb = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(f"expected a number in {lb}{lo:g}, {hi:g}], got {text[:40]!r}")
        return v

    return parse


def bounded_int(lo: int, hi: int) -> Callable[[str], int]:
    """argparse type: an integer in [lo, hi]; ArgumentTypeError otherwise."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text[:40]!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer in [{lo}, {hi}], got {text[:40]!r}")
        return v

    return parse


def out_file(text: str) -> str:
    """A file to write: not empty, not a directory, in a directory that exists."""
    from pathlib import Path

    if not text.strip():
        raise argparse.ArgumentTypeError("expected a file path, got an empty one")
    p = Path(text)
    shown = text if len(text) <= 80 else text[:79] + "…"
    try:
        if p.is_dir():
            raise argparse.ArgumentTypeError(f"{shown!r} is a directory; expected a file path")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise argparse.ArgumentTypeError(f"{shown!r}: the directory {str(parent)[:80]!r} does not exist")
    except OSError as exc:  # a name too long, a path through a file, ...
        raise argparse.ArgumentTypeError(f"{shown!r}: not a usable path ({exc.strerror or exc})") from None
    return text


def out_dir(text: str) -> str:
    """argparse type: an output directory path, not empty (it need not exist yet)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a directory path, got an empty one")
    return text


def config_arg(text: str) -> str:
    """A CONFIG argument: a YAML file, or the name of a packaged config (``demo``, ``paper/case3``)."""
    from rmtc_hil.config.resources import resolve_config

    if not text.strip():
        raise argparse.ArgumentTypeError("expected a config file or a packaged config name, got an empty one")
    try:
        return str(resolve_config(text))
    except RmtcError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def channel_arg(text: str) -> str:
    """argparse type: a CAN channel name (can0, vcan0, a virtual bus: short, printable, no '/')."""
    from rmtc_hil.config.drives import check_channel

    try:
        check_channel(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("channel: ")) from None
    return text


def socket_path(text: str) -> str:
    """argparse type: a control socket path, not empty and without a NUL byte."""
    if not text.strip() or "\0" in text:
        raise argparse.ArgumentTypeError("expected a socket file path, got an empty one")
    return text


#: bounds of the command-line's physical and count arguments
MAX_SECONDS = 7 * 86400.0
seconds_arg = bounded_float(1e-3, MAX_SECONDS)  #: at least one cycle


def nonneg_int(text: str) -> int:
    """argparse type: an integer >= 0; ArgumentTypeError otherwise."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def _add_rerun(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rrd", type=out_file, metavar="FILE", help="record telemetry to this .rrd file "
                   "(view it with `rerun FILE`)")
    p.add_argument("--viewer", action="store_true", help="spawn a local Rerun viewer")
    p.add_argument("--connect", metavar="ADDR", help="stream to a running Rerun viewer on this machine")


def _add_bus(p: argparse.ArgumentParser) -> None:
    """--interface/--channel/--bitrate: over the config's drives.interface/channel/bitrate, which are
    over python-can's own configuration (CAN_INTERFACE, CAN_CHANNEL, ~/.canrc)."""
    p.add_argument("--interface", choices=["socketcan", "virtual"], default=None,
                   help="python-can interface (over the config's, then python-can's CAN_INTERFACE / ~/.canrc)")
    p.add_argument("--channel", type=channel_arg, default=None, metavar="NAME",
                   help="CAN channel: can0, vcan0, or a virtual bus name (over the config's, then python-can's)")
    p.add_argument("--bitrate", type=bounded_int(10_000, 1_000_000), default=None, metavar="BIT/S",
                   help="nominal bitrate; socketcan's is the kernel's (ip link): checked, a warning if it differs")


#: one or two example invocations per command, shown at the end of ``rmtc-hil COMMAND --help``
EXAMPLES: dict[str, tuple[str, ...]] = {
    "trajectory": ("rmtc-hil trajectory --a 10 --b 5 --distance 0.1",
                   "rmtc-hil trajectory --a 10 --b 5 --distance 0.1 --coulomb 0.02 --csv move.csv --json"),
    "simulate": ("rmtc-hil simulate paper/case3 --seeds 20",
                 "rmtc-hil simulate configs/paper/dual_case3_nmc.yaml --drive-timing cia402-sync --design rule --json"),
    "reproduce": ("rmtc-hil reproduce --out reproduce-out",
                  "rmtc-hil reproduce --quick --out /tmp/reproduce-quick"),
    "emulate": ("rmtc-hil emulate vcan-emulator-cia402 --interface socketcan --channel vcan0",
                "rmtc-hil emulate emulator-odrive --duration 10 --rrd plant.rrd"),
    "run": ("rmtc-hil run vcan-daemon-cia402 --rrd today.rrd",
            "rmtc-hil run demo --socket /tmp/rmtc.sock --duration 60"),
    "demo": ("rmtc-hil demo",
             "rmtc-hil demo --loop --duration 60 --viewer"),
    "ctl": ("rmtc-hil ctl status",
            "rmtc-hil ctl move 0.05 --socket /tmp/rmtc.sock --json"),
    "identify": ("rmtc-hil identify demo --stage coarse --out plant.yaml --plot fit.png",
                 "rmtc-hil identify --recording rec.csv --out plant.yaml"),
    "bench": ("rmtc-hil bench --seconds 60 --json --floor",
              "rmtc-hil bench --seconds 10 --sink rerun"),
    "configs": ("rmtc-hil configs list",
                "rmtc-hil configs show paper/case3"),
    "tune": ("rmtc-hil tune plants/paper-dual --out tuned",
             "rmtc-hil tune plants/paper-dual --drive-timing cia402-sync --seeds 4 --json"),
    "check": ("rmtc-hil check demo",
              "rmtc-hil check rig/cia402-can0 --pulse --json"),
}

TOP_EPILOG = """\
-v/-q may be given before or after the command. Diagnostics go to stderr as
`rmtc-hil COMMAND: [LEVEL: ]MESSAGE`; a command's result (stdout, --json) is
the same at every level. Progress bars are drawn only when stderr is a terminal.
`rmtc-hil COMMAND --help` lists a command's flags, their defaults and examples.

examples:
  rmtc-hil demo
  rmtc-hil -v simulate paper/case3 --seeds 20"""


def examples_epilog(name: str) -> str | None:
    """The ``examples:`` epilog of command ``name``'s ``--help`` from :data:`EXAMPLES` (None: it has none)."""
    lines = EXAMPLES.get(name)
    if not lines:
        return None
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def _add_bus_config(p: argparse.ArgumentParser, what: str) -> None:
    """The CONFIG a command runs on the bus (a file or a packaged name; ``what`` says which config), then
    the bus options over its drives' (:func:`_add_bus`)."""
    p.add_argument("config", type=config_arg, metavar="CONFIG", help=what)
    _add_bus(p)


def _add_verbosity(p: argparse.ArgumentParser, *, after_command: bool) -> None:
    """``-v``/``-q`` (counted); after the command they count into ``verbose_after``/``quiet_after``
    (absent unless given), which :func:`verbosity_of` adds to the top-level counts."""
    suffix = "_after" if after_command else ""
    default: object = argparse.SUPPRESS if after_command else 0
    p.add_argument("-v", "--verbose", action="count", dest="verbose" + suffix, default=default,
                   help="more diagnostics on stderr: debug lines, canopen's log")
    p.add_argument("-q", "--quiet", action="count", dest="quiet" + suffix, default=default,
                   help="fewer diagnostics: warnings and errors only, no progress bar (-qq: errors only)")


def verbosity_of(args: argparse.Namespace) -> Verbosity:
    """The verbosity of the ``-v``/``-q`` counts given before and after the command, added up."""
    verbose = getattr(args, "verbose", 0) + getattr(args, "verbose_after", 0)
    quiet = getattr(args, "quiet", 0) + getattr(args, "quiet_after", 0)
    return Verbosity.from_counts(verbose, quiet)


def _finish_subparsers(sub: argparse._SubParsersAction) -> None:
    """Every command: ``-v``/``-q`` after it too, and its examples as the epilog of its ``--help``."""
    for name, sp in sub.choices.items():
        _add_verbosity(sp, after_command=True)
        if sp.epilog is None:
            sp.epilog = examples_epilog(name)


def build_parser() -> argparse.ArgumentParser:
    """The ``rmtc-hil`` parser with every command's subparser; CONFIG arguments are resolved (files read)
    while parsing."""
    parser = _Parser(prog="rmtc-hil", description=__doc__.splitlines()[0] if __doc__ else None,
                     epilog=TOP_EPILOG)
    parser.add_argument("--version", action="version", version=f"rmtc-hil {__version__}",
                        help="print the version and exit")
    _add_verbosity(parser, after_command=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("trajectory", help="minimum-time trajectory of ÿ + aẏ = b·u, |u| <= 1")
    p.add_argument("--a", type=bounded_float(0.0, 1e5), required=True,
                   help="viscous pole a = c/H [1/s], in [0, 1e5]")
    p.add_argument("--b", type=bounded_float(1e-6, 1e6), required=True,
                   help="input gain b = 1/H [m/s²/V], in [1e-6, 1e6]")
    p.add_argument("--distance", type=bounded_float(-1e3, 1e3), required=True,
                   help="signed move distance D [m], |D| <= 1000")
    p.add_argument("--start", type=bounded_float(-1e3, 1e3), default=0.0, help="start position y0 [m]")
    p.add_argument("--coulomb", type=finite_float, default=None,
                   help="normalised Coulomb friction f_c in [0, 1) (Remark 1; default: 0, none)")
    p.add_argument("--dt", type=bounded_float(1e-6, 1.0), default=1e-3, help="CSV sample period [s], in [1e-6, 1]")
    p.add_argument("--json", action="store_true", help="print the trajectory as one JSON object")
    p.add_argument("--csv", type=out_file, metavar="FILE", help="write t, y, ẏ, ÿ sampled at --dt")
    p.set_defaults(module="trajectory")

    p = sub.add_parser("simulate", help="offline closed-loop simulation of a move")
    p.add_argument("config", type=config_arg, metavar="CONFIG",
                   help="simulation config: a YAML file or a packaged name (e.g. paper/case3)")
    p.add_argument("--controller", default=None,
                   help="rmtc, rmtc-ff, pd, pd-po, ptos, ptos-continuous (default: the config's)")
    p.add_argument("--drive-timing", default=None, metavar="NAME",
                   help="drive timing: ideal (the paper), cia402-sync, odrive-async (default: the config's)")
    p.add_argument("--delay-samples", type=nonneg_int, default=None, metavar="N",
                   help="whole periods of input delay (default: the drive timing's)")
    p.add_argument("--design", default=None, choices=("given", "rule"),
                   help="gains as the config gives them, or by the design rule (default: the config's)")
    p.add_argument("--seeds", type=bounded_int(1, 10_000), default=None, metavar="N",
                   help="run N noise seeds (1 to 10000), report statistics (default: the config's seeds)")
    p.add_argument("--seed", type=bounded_int(0, 2**63 - 1), default=None,
                   help="noise seed (single run; with --seeds the first of N; default: the config's)")
    p.add_argument("--json", action="store_true", help="print one JSON object (the metrics) instead of the table")
    p.add_argument("--plot", type=out_file, metavar="FILE.png", help="write a figure of the run (the first seed)")
    _add_rerun(p)
    p.set_defaults(module="simulate")

    p = sub.add_parser("reproduce", help="re-run the paper's simulation section, write a report")
    p.add_argument("--out", type=out_dir, default="reproduce-out", metavar="DIR",
                   help="directory for README.md, the figures and results.json (new, empty, or a previous report's)")
    p.add_argument("--quick", action="store_true", help="3 noise seeds instead of 20, for a fast check")
    p.set_defaults(module="reproduce")

    p = sub.add_parser("emulate", help="plant emulator on the CAN bus")
    _add_bus_config(p, "emulator config: a YAML file or a packaged name (e.g. emulator-cia402)")
    p.add_argument("--duration", type=seconds_arg, default=None,
                   help="stop after S seconds (default: run until SIGINT/SIGTERM)")
    _add_rerun(p)
    p.set_defaults(module="emulate")

    p = sub.add_parser("run", help="the control daemon on the configured bus")
    _add_bus_config(p, "daemon config: a YAML file or a packaged name (e.g. vcan-daemon-cia402)")
    p.add_argument("--socket", type=socket_path, default=None, metavar="PATH",
                   help="control socket path (default: the config's ctl.socket_path, else "
                        "$XDG_RUNTIME_DIR/rmtc-hil.sock or /tmp/rmtc-hil-<uid>.sock)")
    p.add_argument("--duration", type=seconds_arg, default=None,
                   help="stop (controlled) after S seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--clear-faults", action="store_true",
                   help="clear a fault a drive is in at start-up (logged); without it such a drive is an error")
    _add_rerun(p)
    p.set_defaults(module="run")

    p = sub.add_parser("check", help="preflight against the drives before the first run: one PASS/FAIL line per check")
    _add_bus_config(p, "the daemon config `run` takes (a file or a packaged name)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pulse", action="store_true",
                   help="direction and scale: a small bounded torque pulse per stage (drive disabled afterwards)")
    g.add_argument("--push", action="store_true",
                   help="direction: push each stage by hand in + while the drive stays disabled")
    p.add_argument("--pulse-fraction", type=bounded_float(0.01, 0.5), default=0.3, metavar="F",
                   help="pulse amplitude as a fraction of the stage's safety u_max_v (0.01 to 0.5, default 0.3)")
    p.add_argument("--push-timeout", type=bounded_float(1.0, 600.0), default=20.0, metavar="S",
                   help="--push: seconds to wait for each push (1 to 600, default 20)")
    p.add_argument("--no-emulator", action="store_true",
                   help="do not start the config's emulator section in-process: check what answers on the bus")
    p.add_argument("--json", action="store_true", help="print one JSON object (ok, counts, checks)")
    p.set_defaults(module="check")

    p = sub.add_parser("demo", help="daemon + emulator in one process on an in-process bus")
    p.add_argument("--duration", type=seconds_arg, default=None,
                   help="seconds of moves (default: the config's script.duration_s, else until the moves are done)")
    p.add_argument("--clear-faults", action="store_true",
                   help="clear a fault a drive is in at start-up (logged); without it such a drive is an error")
    p.add_argument("--loop", action="store_true",
                   help="keep moving (the scripted moves over and over) until Ctrl-C or --duration: to watch "
                        "live with --viewer or --connect")
    p.add_argument("--config", type=config_arg, default=None,
                   help="demo config: a file or a packaged name (default: the packaged demo)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _add_rerun(p)
    p.set_defaults(module="demo")

    p = sub.add_parser("ctl", help="talk to a running daemon over its control socket")
    p.add_argument("action", choices=["status", "move", "stop", "enable", "disable", "clear"],
                   help="status, move POS, stop (minimum-time stop), enable, disable, clear (a latched fault)")
    p.add_argument("position", nargs="?", type=finite_float, default=None, metavar="POS",
                   help="end-point target [m] (move)")
    p.add_argument("--socket", type=socket_path, default=None, metavar="PATH",
                   help="the daemon's control socket (default: $XDG_RUNTIME_DIR/rmtc-hil.sock or "
                        "/tmp/rmtc-hil-<uid>.sock)")
    p.add_argument("--json", action="store_true", help="print the daemon's reply as one JSON object")
    p.set_defaults(module="ctl")

    p = sub.add_parser("identify", help="identify H, c and Coulomb friction")
    p.add_argument("config", nargs="?", type=config_arg, default=None, metavar="CONFIG",
                   help="daemon config for a bus experiment (its drives, or its in-process emulator): a file "
                        "or a packaged name; omit with --recording")
    _add_bus(p)
    p.add_argument("--stage", choices=["coarse", "fine"], default=None,
                   help="identify this stage only (default: every stage, one after the other)")
    p.add_argument("--recording", default=None, metavar="FILE", help=".rrd or CSV (t, u, y) to fit offline")
    p.add_argument("--out", type=out_file, default=None, metavar="FILE.yaml",
                   help="write the identified parameters as YAML (default: print the YAML on stdout)")
    p.add_argument("--plot", type=out_file, default=None, metavar="FILE.png",
                   help="write a figure: measured vs model, residual, velocity, u")
    p.add_argument("--seconds", type=bounded_float(0.1, 3600.0), default=None,
                   help="excitation length per stage [s], 0.1 to 3600 (default: 20)")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    p.add_argument("--input-delay", type=finite_float, default=None, metavar="S",
                   help="u_k acts from t_k + S (0 <= S < 2 periods; default: estimated offline, on the bus the "
                        "configured drive timing's delay + current-loop lag)")
    p.add_argument("--travel", type=bounded_float(0.0, 10.0, lo_open=True), default=None, metavar="M",
                   help="bus: at most this half-range around the start position [m]")
    p.add_argument("--save-recording", type=out_file, default=None, metavar="FILE.csv",
                   help="bus: also write t, u, y as CSV")
    p.add_argument("--force", action="store_true",
                   help="write the result even when its validation fit is below the threshold (marked so)")
    p.set_defaults(module="identify")

    p = sub.add_parser("tune", help="gains for an identified plant: margins + a Monte-Carlo sweep, configs to run")
    p.add_argument("plant", type=config_arg, metavar="PLANT.yaml", help="the YAML `identify --out` wrote")
    p.add_argument("--out", type=out_dir, default=None, metavar="DIR",
                   help="write DIR/daemon.yaml, DIR/simulate.yaml, DIR/tune.png (default: print only)")
    p.add_argument("--json", action="store_true", help="print one JSON object (gains, poles, margins, worst settle)")
    p.add_argument("--family", choices=["cia402", "odrive"], default="cia402",
                   help="the drives: the daemon's protocol and the default timing preset (default cia402)")
    p.add_argument("--drive-timing", choices=["ideal", "cia402-sync", "odrive-async"], default=None,
                   help="timing preset instead of the family's (and of the identified delay)")
    p.add_argument("--delay", type=bounded_float(0.0, 0.1), default=None, metavar="S",
                   help="input delay (d + f)·T [s] (default: identified delay − lag, else the timing's)")
    p.add_argument("--delay-samples", type=bounded_int(0, 10), default=None, metavar="N",
                   help="the input delay in whole periods, N·T (instead of --delay)")
    p.add_argument("--lag", type=bounded_float(0.0, 0.1), default=None, metavar="S",
                   help="torque (current-loop) lag τ [s] (default: the timing's)")
    p.add_argument("--noise", type=bounded_float(0.0, 1e-3), default=None, metavar="M",
                   help="encoder noise σ [m] (default: the identified σ, the larger of the stages)")
    p.add_argument("--ab-uncertainty", type=bounded_float(0.0, 0.8), default=0.2, metavar="F",
                   help="robust to a and b within ×(1 ± F) (default 0.2)")
    p.add_argument("--friction-uncertainty", type=bounded_float(0.0, 1.0), default=0.5, metavar="F",
                   help="robust to friction within ×(1 ± F) (default 0.5)")
    p.add_argument("--controller", choices=["rmtc-ff", "rmtc", "pd-po", "pd"], default="rmtc-ff",
                   help="the (coarse) law (default rmtc-ff)")
    p.add_argument("--distance", type=bounded_float(-10.0, 10.0), default=0.1, metavar="M",
                   help="the representative move D [m] (default 0.1)")
    p.add_argument("--fine-range", type=bounded_float(0.0, 0.1, lo_open=True), default=0.5e-3, metavar="M",
                   help="the fine stage's travel ±R [m] (default 0.0005)")
    p.add_argument("--u-max", type=bounded_float(1.0, 100.0, lo_open=True), default=1.3, metavar="V",
                   help="the laws' |u| limit [V], above the plan's 1 V (default 1.3)")
    p.add_argument("--candidates", type=bounded_int(1, 64), default=3, metavar="N",
                   help="candidates of the rule's grid that meet the margins, swept (default 3; dual stage: "
                        "+ the first with a fine observer and with NMC off)")
    p.add_argument("--perturbations", type=bounded_int(0, 10_000), default=4, metavar="N",
                   help="random plants in the uncertainty box besides the nominal one and its 8 corners (default 4)")
    p.add_argument("--no-corners", action="store_true", help="sweep the nominal and random plants only")
    p.add_argument("--seeds", type=bounded_int(1, 10_000), default=8, metavar="N", help="noise seeds per plant (8)")
    p.add_argument("--seed", type=bounded_int(0, 2**63 - 1), default=0, help="the sweep's seed (default 0)")
    p.add_argument("--jobs", type=bounded_int(1, 1024), default=None, metavar="N",
                   help="local worker processes (default: every CPU; 1: in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="run the sweep on this Dask distributed scheduler (tcp://host:8786) instead")
    p.add_argument("--baseline", choices=["paper"], default=None,
                   help="also sweep the paper's gains, for comparison (never chosen)")
    p.set_defaults(module="tune")

    p = sub.add_parser("bench", help="control-loop timing benchmark against the emulator")
    p.add_argument("--seconds", type=bounded_float(0.01, 3600.0), default=10.0,
                   help="seconds of random moves, 0.01 to 3600")
    p.add_argument("--config", type=config_arg, default=None,
                   help="config: a file or a packaged name (default: the packaged demo)")
    p.add_argument("--json", action="store_true", help="print every measurement as one JSON object")
    p.add_argument("--floor", action="store_true", help="also measure this machine's no-op loop floor")
    p.add_argument("--sink", choices=["null", "rerun"], default="null", help="telemetry sink during the run")
    p.set_defaults(module="bench")

    p = sub.add_parser("configs", help="list the packaged configs, or print one to copy and edit")
    p.add_argument("action", choices=["list", "show"], help="list: names and summaries; show: print NAME's YAML")
    p.add_argument("name", nargs="?", default=None, metavar="NAME", help="a packaged config name, e.g. paper/case3")
    p.add_argument("--json", action="store_true", help="list: one JSON object (names, files, summaries)")
    p.set_defaults(module="configs")
    _finish_subparsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The ``rmtc-hil`` entry point: parse ``argv`` (default ``sys.argv[1:]``), run the command, return its
    exit status; an RmtcError is one line on stderr and its exit code. In the main thread, stop signals
    are installed first (a controlled stop) and restored on return."""
    from rmtc_hil.edge.signals import install_stop_signals

    restore: Callable[[], None] = lambda: None  # noqa: E731
    if threading.current_thread() is threading.main_thread():
        # first: a stop signal from here on is a controlled stop, never a kill with drives enabled
        restore = install_stop_signals()
    try:
        return _main(argv)
    finally:
        restore()


def _main(argv: Sequence[str] | None) -> int:
    try:  # building the parser and the argument types (CONFIG reads files): a stop signal may come here too
        parser = build_parser()
        args = parser.parse_args(argv)
    except StopRequested as exc:
        print(f"rmtc-hil: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("rmtc-hil: interrupted", file=sys.stderr)
        return 130
    restore_logging = configure_logging(verbosity_of(args), args.command)
    try:
        return _run(args)
    finally:
        restore_logging()


def _run(args: argparse.Namespace) -> int:
    # the lines below are the command's outcome when it fails: printed at every verbosity (even -qq)
    try:
        log.debug("rmtc-hil %s (Python %s): %s", __version__, sys.version.split()[0], args.command)
        module = importlib.import_module(f"rmtc_hil.app.{args.module}")
        rc: int = module.run(args)
        return rc
    except StopRequested as exc:
        print(f"rmtc-hil {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except RmtcError as exc:
        print(f"rmtc-hil {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"rmtc-hil {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 141


if __name__ == "__main__":
    raise SystemExit(main())

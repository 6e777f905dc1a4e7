"""``--help``: every flag of every command has a help text, defaults are shown, every command has examples."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import pytest

from rmtc_hil.cli import EXAMPLES, HelpFormatter, build_parser

REPO = Path(__file__).resolve().parents[1]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(actions) == 1
    return dict(actions[0].choices)


def test_every_argument_of_every_command_has_help_and_every_command_an_example() -> None:
    parser = build_parser()
    commands = _subparsers(parser)
    expected = {"trajectory", "simulate", "reproduce", "emulate", "run", "demo", "ctl", "identify", "bench"}
    assert expected <= set(commands)
    missing = []
    for name, sp in [("rmtc-hil", parser), *commands.items()]:
        for action in sp._actions:
            if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
                continue
            if not (action.help and action.help.strip()):
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    assert missing == []
    for name, sp in commands.items():
        assert sp.epilog is not None and f"rmtc-hil {name}" in sp.epilog, name
        assert sp.formatter_class is HelpFormatter, name
        # -v/-q are accepted after the command as well
        flags = {s for a in sp._actions for s in a.option_strings}
        assert {"-v", "--verbose", "-q", "--quiet"} <= flags, name


def test_defaults_are_shown_and_never_as_none(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    texts = {name: sp.format_help() for name, sp in _subparsers(parser).items()}
    assert "(default: 10.0)" in texts["bench"] and "(default: null)" in texts["bench"]  # --seconds, --sink
    assert "(default: reproduce-out)" in texts["reproduce"]
    assert "(default: 0.0)" in texts["trajectory"] and "(default: 0.001)" in texts["trajectory"]  # --start, --dt
    for name, text in texts.items():
        assert "(default: None)" not in text and "(default: False)" not in text, name
        assert "examples:\n  rmtc-hil " + name in text, name  # the epilog keeps its lines
    top = parser.format_help()
    assert "-v, --verbose" in top and "-q, --quiet" in top and "examples:" in top


def test_every_example_is_a_valid_invocation(monkeypatch: pytest.MonkeyPatch) -> None:
    """The examples parse (flag names, choices, bounds) and name configs that exist (CONFIG is checked
    by its argument type)."""
    monkeypatch.chdir(REPO)
    parser = build_parser()
    for name, lines in EXAMPLES.items():
        if name not in _subparsers(parser):
            continue  # a command another branch adds
        assert 1 <= len(lines) <= 2, name
        for line in lines:
            argv = shlex.split(line)
            assert argv[:2] == ["rmtc-hil", name], line
            args = parser.parse_args(argv[1:])
            assert args.command == name
            config = getattr(args, "config", None)
            if config is not None:  # a file or a packaged name, resolved to a file by the argument's type
                assert Path(config).is_file(), line


@pytest.mark.parametrize("line", [
    "rmtc-hil trajectory --a 10 --b 5 --distance 0.1 --json",
    "rmtc-hil configs list",
    "rmtc-hil simulate paper/case3 --seeds 20 --json",
    "rmtc-hil reproduce --out DIR",
    "rmtc-hil emulate emulator-cia402 --interface socketcan --channel vcan0",
    "rmtc-hil run CONFIG",
    "rmtc-hil ctl status",
    "rmtc-hil ctl move 0.05",
    "rmtc-hil demo",
    "rmtc-hil identify CONFIG",
    "rmtc-hil bench --seconds 60 --json --floor",
    "rmtc-hil emulate configs/vcan-emulator-cia402.yaml --interface socketcan --channel vcan0",
    "rmtc-hil run configs/vcan-daemon-cia402.yaml --rrd today.rrd",
])
def test_the_readme_commands_parse(line: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The concrete command lines of README.md's command table and lab session (CONFIG: a packaged one)."""
    monkeypatch.chdir(REPO)
    readme = (REPO / "README.md").read_text(encoding="utf-8").replace("\n", " ")
    assert " ".join(line.split()) in " ".join(readme.split()), line
    args = build_parser().parse_args(shlex.split(line.replace("CONFIG", "demo"))[1:])
    assert args.command == line.split()[1]


@pytest.mark.parametrize(("argv", "verbose", "quiet"), [
    (["simulate", "paper/case3"], 0, 0),
    (["-v", "simulate", "paper/case3"], 1, 0),
    (["simulate", "paper/case3", "-v"], 1, 0),
    (["-v", "simulate", "paper/case3", "--verbose"], 2, 0),
    (["-qq", "bench"], 0, 2),
    (["bench", "-q"], 0, 1),
    (["-q", "bench", "-q"], 0, 2),
])
def test_verbosity_flags_before_and_after_the_command(argv: list[str], verbose: int, quiet: int) -> None:
    from rmtc_hil.cli import verbosity_of
    from rmtc_hil.logs import Verbosity

    args = build_parser().parse_args(argv)
    assert verbosity_of(args) is Verbosity.from_counts(verbose, quiet)
    assert int(verbosity_of(args)) == max(-2, min(1, verbose - quiet))

"""Diagnostics through logging: -v/-q levels, the one-line format, canopen's records, nothing from the loop."""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
from pathlib import Path

import pytest

from rmtc_hil.cli import main
from rmtc_hil.edge.canopen_log import route_canopen_logging
from rmtc_hil.logs import CLI_HANDLER_NAME, OneLineFormatter, Verbosity, configure, current_verbosity

REPO = Path(__file__).resolve().parents[1]
CASE3 = str(REPO / "configs" / "paper" / "case3.yaml")
INFO_LINE = "rmtc-hil simulate: closed loop on the nominal plant: stable: "


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_quiet_hides_the_info_line_and_verbose_adds_debug_lines(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _run(capsys, "simulate", CASE3, "--seed", "2")
    assert rc == 0 and err.count(INFO_LINE) == 1 and "debug:" not in err
    assert all(line.startswith("rmtc-hil simulate: ") for line in err.splitlines())
    for quiet in (["-q", "simulate", CASE3, "--seed", "2"], ["simulate", CASE3, "--seed", "2", "--quiet"]):
        rc_q, out_q, err_q = _run(capsys, *quiet)
        assert rc_q == 0 and err_q == "" and out_q == out  # the result is the same; the diagnostics are gone
    rc_v, out_v, err_v = _run(capsys, "-v", "simulate", CASE3, "--seed", "2")
    assert rc_v == 0 and out_v == out and err_v.count(INFO_LINE) == 1
    debug = [line for line in err_v.splitlines() if line.startswith("rmtc-hil simulate: debug: ")]
    assert any("case3.yaml: SingleStageScenario, seeds 2…2" in line for line in debug), err_v


def test_json_output_is_the_same_at_every_level(capsys: pytest.CaptureFixture[str]) -> None:
    outs = {}
    for flags in ([], ["-q"], ["-qq"], ["-v"]):
        rc, out, _ = _run(capsys, *flags, "simulate", CASE3, "--seeds", "2", "--json")
        assert rc == 0
        outs[tuple(flags)] = json.loads(out)
    assert all(o == outs[()] for o in outs.values()) and outs[()]["seeds"] == [0, 1]


def test_errors_are_printed_even_with_qq(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    sock = str(tmp_path / "none.sock")
    rc, out, err = _run(capsys, "-qq", "ctl", "status", "--socket", sock)
    assert rc == 2 and out == "" and err == f"rmtc-hil ctl: error: no daemon at {sock}\n"
    bad = tmp_path / "bad.yaml"
    bad.write_text("scenario: {plant: {a: -1}}\n", encoding="utf-8")
    rc, _, err = _run(capsys, "-qq", "simulate", str(bad))
    assert rc == 2 and err.count("\n") == 1 and err.startswith("rmtc-hil simulate: error: ") and "bad.yaml" in err


def test_warnings_show_with_q_but_not_qq(capsys: pytest.CaptureFixture[str]) -> None:
    log = logging.getLogger("rmtc_hil.app.test")
    for verbosity, shown in ((Verbosity.WARNINGS, True), (Verbosity.ERRORS, False)):
        restore = configure(verbosity, "bench")
        try:
            log.info("an info line")
            log.warning("a warning line")
            log.error("an error line")
        finally:
            restore()
        err = capsys.readouterr().err
        expected = ["rmtc-hil bench: warning: a warning line"] if shown else []
        expected.append("rmtc-hil bench: error: an error line")
        assert err.splitlines() == expected


def test_main_puts_logging_back_as_it_was(capsys: pytest.CaptureFixture[str]) -> None:
    pkg, co = logging.getLogger("rmtc_hil"), logging.getLogger("canopen")
    before = [(list(lg.handlers), lg.level, lg.propagate) for lg in (pkg, co)]
    assert main(["-v", "trajectory", "--a", "10", "--b", "5", "--distance", "0.1"]) == 0
    assert [(list(lg.handlers), lg.level, lg.propagate) for lg in (pkg, co)] == before
    assert current_verbosity() is Verbosity.NORMAL
    assert "debug: rmtc-hil " in capsys.readouterr().err


def test_canopen_records_go_through_the_cli_handler(capsys: pytest.CaptureFixture[str],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # handlers earlier tests of this process left on the canopen logger (pytest's, unnamed) are not ours
    monkeypatch.setattr(logging.getLogger("canopen"), "handlers", [])
    co = logging.getLogger("canopen.sdo.server")
    restore = configure(Verbosity.NORMAL, "demo")
    try:
        route_canopen_logging()  # the drive factory and the emulator call it: the CLI's handler stays the one
        handlers = logging.getLogger("canopen").handlers
        assert [h.get_name() for h in handlers] == [CLI_HANDLER_NAME]
        co.info("Expedited upload for 0x1000:00")  # canopen's chatter: not at the default level
        try:
            raise ValueError("boom\nsecond line")
        except ValueError:
            co.exception("error in a callback")
    finally:
        restore()
    assert capsys.readouterr().err == "rmtc-hil demo: canopen: error: error in a callback (ValueError: boom)\n"
    restore = configure(Verbosity.DEBUG, "demo")
    try:
        co.info("Expedited upload for 0x1000:00")
    finally:
        restore()
    assert capsys.readouterr().err == "rmtc-hil demo: canopen: info: Expedited upload for 0x1000:00\n"


def test_the_format_is_one_line() -> None:
    fmt = OneLineFormatter("rmtc-hil run")

    def record(name: str, level: int, msg: str, *args: object) -> logging.LogRecord:
        return logging.LogRecord(name, level, __file__, 1, msg, args, None)

    assert fmt.format(record("rmtc_hil.app.run", logging.INFO, "stopped after %d cycles", 5)) == \
        "rmtc-hil run: stopped after 5 cycles"
    assert fmt.format(record("rmtc_hil.edge.rt", logging.WARNING, "real-time: %s", "no\nmlockall")) == \
        "rmtc-hil run: warning: real-time: no mlockall"
    assert fmt.format(record("rmtc_hil", logging.DEBUG, "x")) == "rmtc-hil run: debug: x"
    assert fmt.format(record("canopen.nmt", logging.INFO, "y")) == "rmtc-hil run: canopen: info: y"
    bad = fmt.format(record("canopen", logging.WARNING, "%d and %d", 1))  # a broken third-party call
    assert bad.startswith("rmtc-hil run: canopen: warning: '%d and %d' (unformattable") and "\n" not in bad
    assert len(fmt.format(record("rmtc_hil", logging.INFO, "z" * 10_000))) < 2100


def test_output_info_keeps_working_for_older_callers(caplog: pytest.LogCaptureFixture) -> None:
    from rmtc_hil.app.output import info

    with caplog.at_level(logging.INFO, logger="rmtc_hil"):
        info("rmtc-hil check: 3 drives found")
        info("reproduce: report written")
    assert [r.getMessage() for r in caplog.records] == ["3 drives found", "reproduce: report written"]
    assert {r.name for r in caplog.records} == {"rmtc_hil.app.output"}


def test_nothing_logs_from_inside_the_control_loop(virtual_channel: str) -> None:
    """The daemon's loop (lockstep with the in-process emulator) emits no log record, even at DEBUG
    for our loggers and canopen's: diagnostics come from start-up and shut-down only."""
    from rmtc_hil.app.compose import build_system
    from rmtc_hil.config.system import load_system, packaged_config
    from rmtc_hil.edge.loop import SimClock
    from rmtc_hil.edge.telemetry import MemorySink, standard_channels

    cfg = load_system(packaged_config("demo.yaml"))
    assert cfg.emulator is not None
    em = dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus, channel=virtual_channel))
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=virtual_channel), emulator=em)
    seen: list[tuple[int, str]] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append((record.thread or 0, record.getMessage()))

    handler = Collect(logging.DEBUG)
    restore = configure(Verbosity.DEBUG, "test")
    for name in ("rmtc_hil", "canopen"):
        logging.getLogger(name).addHandler(handler)
    try:
        with build_system(cfg, clock=SimClock(), sink=MemorySink(standard_channels(cfg.dual)), realtime=False,
                          source="test") as system:
            system.daemon.finish_script()
            startup = list(seen)
            seen.clear()
            system.loop.run(max_cycles=2000)  # the moves: the loop's cycles only
            during = [msg for thread, msg in seen if thread == threading.get_ident()]
            assert system.daemon.moves.completed >= 2
    finally:
        for name in ("rmtc_hil", "canopen"):
            logging.getLogger(name).removeHandler(handler)
        restore()
    assert startup != []  # the collector does see records: start-up's (canopen's SDO chatter at DEBUG)
    assert during == []

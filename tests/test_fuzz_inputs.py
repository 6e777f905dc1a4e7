"""Property tests: the control-socket parser, the config reader and the command-line parser answer
any input with their one error type (a one-line message), never another exception."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rmtc_hil.cli import build_parser
from rmtc_hil.config.loader import read_yaml
from rmtc_hil.edge.ctl import CtlError, CtlRequest, parse_request
from rmtc_hil.errors import ConfigError

json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
                           lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids,
                                                                                       max_size=4), max_leaves=20)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=5000))
def test_ctl_parser_any_bytes(data: bytes) -> None:
    try:
        req = parse_request(data)
    except CtlError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 400
        return
    assert isinstance(req, CtlRequest)


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(st.sampled_from(["cmd", "position_m", "deadline_unix_s", "x"]),
                       json_values | st.sampled_from(["status", "move", "stop", "enable", "disable", "clear"]),
                       max_size=4))
def test_ctl_parser_any_object(obj: dict[str, object]) -> None:
    line = json.dumps(obj).encode()
    try:
        req = parse_request(line)
    except CtlError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 400
        return
    # accepted: exactly the documented shapes
    assert set(obj) <= {"cmd", "position_m", "deadline_unix_s"} and req.cmd.value == obj["cmd"]
    if req.position_m is not None:
        assert req.cmd.value == "move" and isinstance(obj["position_m"], int | float)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=3000) | st.text(max_size=3000).map(lambda t: t.encode("utf-8", "surrogatepass")))
def test_config_reader_any_file(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.yaml"
        p.write_bytes(data)
        try:
            read_yaml(p)
        except ConfigError as exc:
            assert str(exc).startswith(f"{p}: ") and "\n" not in str(exc) and len(str(exc)) < 1000, str(exc)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(["trajectory", "simulate", "demo", "bench", "ctl", "--a", "--b", "--distance",
                                 "--seeds", "--duration", "--seconds", "--socket", "--rrd", "move", "1e308", "nan",
                                 "-1", "0.1", "", "x" * 300, "configs/paper/case3.yaml"]), max_size=8))
def test_cli_parser_any_argv(argv: list[str]) -> None:
    parser = build_parser()
    try:
        parser.parse_args(argv)
    except SystemExit as exc:
        assert exc.code in (0, 2)


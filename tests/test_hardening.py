"""Careless input that used to pass silently: refused with one line naming the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from rmtc_hil.config.system import load_system
from rmtc_hil.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def _demo_with(tmp_path: Path, **script: object) -> Path:
    cfg = yaml.safe_load((REPO / "configs" / "demo.yaml").read_text(encoding="utf-8"))
    cfg["script"].update(script)
    p = tmp_path / "demo.yaml"
    p.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return p


def test_a_scripted_move_outside_the_limits_is_refused_at_load(tmp_path: Path) -> None:
    """It was dropped at run time, and the demo reported "3 moves"."""
    with pytest.raises(ConfigError, match=r"demo.yaml: script: moves_m\[1\] = 0.5 m is outside the coarse limits "
                                          r"\[-0.2, 0.2\] m"):
        load_system(_demo_with(tmp_path, moves_m=[0.05, 0.5, 0.0]))
    with pytest.raises(ConfigError, match=r"script: random_range_m \[-0.5, 0.05\] m must be an interval inside"):
        load_system(_demo_with(tmp_path, random_moves=3, random_range_m=[-0.5, 0.05]))
    assert load_system(_demo_with(tmp_path, moves_m=[0.2, -0.2])).script.moves_m == (0.2, -0.2)


# --------------------------------------------------------------------------- config files


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


@pytest.mark.parametrize(("data", "message"), [
    (b"\xff\xfe\x00\x01 binary", r"not UTF-8 text \(byte 0xFF at offset 0\)"),
    (b"a: " + b"[" * 200 + b"]" * 200 + b"\n", r"nested deeper than 32 levels"),
    (b"loop: {period_s: 0.001}\nloop: {period_s: 0.002}\n",
     r"duplicate key 'loop' \(the last one would silently win\)"),
    (b"a: 1\x00\n", r"NUL bytes"),
], ids=["binary", "deep", "duplicate-key", "nul"])
def test_a_bad_config_file_is_one_line(tmp_path: Path, data: bytes, message: str) -> None:
    with pytest.raises(ConfigError, match=r"bad.yaml: .*" + message):
        load_system(_write(tmp_path, "bad.yaml", data))


def test_billion_laughs_is_refused_quickly(tmp_path: Path) -> None:
    """It took 230 s and 5.9 GB (the error message repr-ed the expanded value)."""
    import time

    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"aliases expand to more than 10000 nodes"):
        load_system(_write(tmp_path, "laughs.yaml", ("\n".join(lines) + "\n").encode()))
    assert time.monotonic() - t0 < 5.0


def test_devices_fifos_and_huge_files_are_refused_before_reading(tmp_path: Path) -> None:
    import os

    for dev in ("/dev/zero", "/dev/urandom"):
        with pytest.raises(ConfigError, match=rf"{dev}: not a regular file"):
            load_system(dev)
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match=r"fifo.yaml: not a regular file"):
        load_system(fifo)  # returned never: open() blocked on the FIFO
    big = _write(tmp_path, "big.yaml", b"# " + b"x" * (2 << 20) + b"\n")
    with pytest.raises(ConfigError, match=r"big.yaml: \d+ bytes: larger than a config can be"):
        load_system(big)


def test_error_messages_cut_a_huge_value(tmp_path: Path) -> None:
    p = _write(tmp_path, "long.yaml", b"loop: {period_s: '" + b"x" * 100_000 + b"'}\n")
    with pytest.raises(ConfigError) as info:
        load_system(p)
    assert len(str(info.value)) < 400 and "expected" in str(info.value)


# --------------------------------------------------------------------------- command-line arguments


@pytest.mark.parametrize("argv", [
    ["demo", "--duration", "1e308"], ["bench", "--seconds", "1e308"], ["identify", "--seconds", "1e308"],
    ["simulate", "configs/paper/case3.yaml", "--seeds", "1000000000"],
    ["trajectory", "--a", "1e300", "--b", "5", "--distance", "0.1"],
    ["trajectory", "--a", "10", "--b", "1e300", "--distance", "0.1"],
    ["trajectory", "--a", "10", "--b", "5", "--distance", "1e308"],
    ["run", "configs/demo.yaml", "--socket", ""], ["reproduce", "--out", ""],
    ["simulate", "configs/paper/case3.yaml", "--rrd", ""], ["simulate", "configs/paper/case3.yaml", "--plot", "/"],
    ["simulate", "configs/paper/case3.yaml", "--rrd", "/no/such/dir/x.rrd"],
], ids=lambda a: " ".join(a)[:60])
def test_out_of_range_and_bad_path_arguments_are_one_line_errors(argv: list[str],
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from rmtc_hil.cli import main

    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err and "Traceback" not in err, err


def test_reproduce_never_overwrites_a_readme_that_is_not_its_own(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from rmtc_hil.cli import main

    (tmp_path / "README.md").write_text("# my project\n", encoding="utf-8")
    assert main(["reproduce", "--out", str(tmp_path), "--quick"]) == 2
    assert "exists and is not a reproduce report" in capsys.readouterr().err
    assert (tmp_path / "README.md").read_text(encoding="utf-8") == "# my project\n"


def test_demo_connect_to_a_dead_viewer_is_one_line_before_anything_starts() -> None:
    """It printed a gRPC traceback when the recording closed, and exited 0."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.run([sys.executable, "-m", "rmtc_hil", "demo", "--connect", f"127.0.0.1:{port}", "--json"],
                          capture_output=True, text=True, timeout=120, check=False,
                          env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert proc.returncode == 2 and proc.stdout == ""
    assert f"--connect 127.0.0.1:{port}: no Rerun viewer is listening there" in proc.stderr
    assert "Traceback" not in proc.stderr and "control:" not in proc.stderr  # refused before the drives


@pytest.mark.parametrize("what", ["/dev/zero", "/dev/urandom", "fifo", "binary", "long-name"])
def test_identify_recording_that_is_not_a_recording(tmp_path: Path, what: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """/dev/zero and a FIFO never returned; binary files and a long name gave tracebacks."""
    import os

    from rmtc_hil.cli import main

    path = what
    if what == "fifo":
        path = str(tmp_path / "rec.csv")
        os.mkfifo(path)
    elif what == "binary":
        path = str(_write(tmp_path, "rec.csv", bytes(range(256)) * 8))
    elif what == "long-name":
        path = "x" * 5000
    rc = main(["identify", "--recording", path])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert ("not a regular file" in err) or ("not a UTF-8 text CSV" in err) or ("File name too long" in err), err


def test_an_empty_config_path_is_not_the_default(capsys: pytest.CaptureFixture[str]) -> None:
    from rmtc_hil.cli import main

    for argv in (["demo", "--config", ""], ["bench", "--config", ""]):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 2 and "expected a config file or a packaged config name, got an empty one" in (
            capsys.readouterr().err)


def test_reproduce_refuses_a_directory_with_other_things_in_it(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    from rmtc_hil.cli import main

    (tmp_path / "notes.txt").write_text("mine\n", encoding="utf-8")
    assert main(["reproduce", "--out", str(tmp_path), "--quick"]) == 2
    assert "is not empty and holds no reproduce report" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize(("key", "value"), [("a", 1e11), ("b", 1e11), ("b", 1e-300), ("a", -1.0)])
def test_a_plant_outside_the_physical_range_is_refused(tmp_path: Path, key: str, value: float,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """b = 1e-300 divided by zero; a or b of 1e11 gave an absurd result with exit 0."""
    from rmtc_hil.cli import main

    cfg = yaml.safe_load((REPO / "configs" / "paper" / "case3.yaml").read_text(encoding="utf-8"))
    cfg["scenario"]["plant"][key] = value
    p = tmp_path / "plant.yaml"
    p.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    assert main(["simulate", str(p), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"scenario.plant.{key}: expected" in err and "Traceback" not in err, err

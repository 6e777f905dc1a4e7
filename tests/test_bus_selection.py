"""Which bus a command opens: --interface/--channel/--bitrate over the YAML keys over python-can's
own configuration; the kernel's socketcan bitrate read back; run/identify refuse a bare virtual bus."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from rmtc_hil.config.drives import BusOverride, DrivesConfig, Interface, python_can_defaults
from rmtc_hil.config.loader import build
from rmtc_hil.config.resources import packaged_config
from rmtc_hil.config.system import load_system, refuse_virtual_without_emulator
from rmtc_hil.edge.linkinfo import LinkInfo, LinkKind, bitrate_note, parse_link
from rmtc_hil.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
BASE = {"protocol": "cia402", "axes": [{"name": "coarse", "node_id": 1}, {"name": "fine", "node_id": 2}]}


def _pc(**values: Any) -> Any:
    calls: list[int] = []

    def source() -> dict[str, Any]:
        calls.append(1)
        return dict(values)

    source.calls = calls  # type: ignore[attr-defined]
    return source


def test_command_line_over_yaml_over_python_can() -> None:
    yaml_cfg = build(DrivesConfig, {**BASE, "interface": "socketcan", "channel": "can1", "bitrate": 500_000})
    pc = _pc(interface="virtual", channel="from-canrc", bitrate=250_000)
    # the YAML names everything: python-can's config is not even read
    bus = yaml_cfg.with_bus(None, pc).bus
    assert (bus.interface, bus.channel, bus.bitrate) == (Interface.SOCKETCAN, "can1", 500_000)
    assert pc.calls == []
    # the command line wins over the YAML, key by key
    bus = yaml_cfg.with_bus(BusOverride(channel="can0"), pc).bus
    assert (bus.interface, bus.channel, bus.bitrate) == (Interface.SOCKETCAN, "can0", 500_000)
    bus = yaml_cfg.with_bus(BusOverride(Interface.VIRTUAL, "x", 125_000), pc).bus
    assert (bus.interface, bus.channel, bus.bitrate) == (Interface.VIRTUAL, "x", 125_000)


def test_python_can_config_fills_what_yaml_leaves_unset() -> None:
    bare = build(DrivesConfig, BASE)
    bus = bare.with_bus(None, _pc(interface="socketcan", channel="can0", bitrate=500_000)).bus
    assert (bus.interface, bus.channel, bus.bitrate) == (Interface.SOCKETCAN, "can0", 500_000)
    # only the channel from the YAML: interface and bitrate from python-can
    half = build(DrivesConfig, {**BASE, "channel": "can3"})
    bus = half.with_bus(None, _pc(interface="socketcan", channel="can9")).bus
    assert (bus.interface, bus.channel, bus.bitrate) == (Interface.SOCKETCAN, "can3", 1_000_000)


def test_unnamed_bus_is_an_error_naming_the_ways_to_name_it() -> None:
    bare = build(DrivesConfig, BASE)
    with pytest.raises(ConfigError, match=r"drives\.interface: no CAN interface.*--interface.*CAN_INTERFACE"):
        bare.with_bus(None, _pc())
    with pytest.raises(ConfigError, match=r"drives\.channel: no CAN channel for socketcan"):
        bare.with_bus(BusOverride(interface=Interface.SOCKETCAN), _pc())
    # a virtual bus without a channel gets the default in-process name
    assert bare.with_bus(BusOverride(interface=Interface.VIRTUAL), _pc()).bus.channel == "rmtc"


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"interface": "pcan", "channel": "PCAN_USBBUS1"}, r"names interface 'pcan'.*SocketCAN drivers"),
        ({"interface": "socketcan", "channel": "can0", "bitrate": "fast"}, r"bitrate 'fast'"),
        ({"interface": "socketcan", "channel": "can0", "bitrate": -5}, r"bitrate '-5'"),
        ({"interface": "socketcan", "channel": "x" * 200}, r"drives\.channel: expected a CAN channel name"),
    ],
)
def test_bad_python_can_config_is_one_clear_error(values: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build(DrivesConfig, BASE).with_bus(None, _pc(**values))


def test_python_can_environment_is_honoured(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc of the developer's
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can7")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    pc = python_can_defaults()
    assert (pc["interface"], pc["channel"], pc["bitrate"]) == ("socketcan", "can7", 500_000)
    bus = build(DrivesConfig, BASE).with_bus().bus
    assert (bus.interface, bus.channel, bus.bitrate) == (Interface.SOCKETCAN, "can7", 500_000)
    # a ~/.canrc (python-can's file) when the environment says nothing
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE"):
        monkeypatch.delenv(k)
    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = can5\n", encoding="utf-8")
    assert build(DrivesConfig, BASE).with_bus().bus.channel == "can5"
    monkeypatch.setenv("CAN_CONFIG", "{not json")
    with pytest.raises(ConfigError, match=r"python-can's configuration .* is unusable"):
        build(DrivesConfig, BASE).with_bus()


def test_load_system_errors_name_the_file(tmp_path: Path) -> None:
    text = packaged_config("demo").read_text(encoding="utf-8").replace("interface: virtual", "interface: socketcan")
    text = text.replace("channel: rmtc-demo", "channel: ''", 1)
    p = tmp_path / "rig.yaml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=r"rig\.yaml: .*channel"):
        load_system(p)


def test_run_refuses_a_virtual_bus_without_an_emulator(tmp_path: Path) -> None:
    demo = load_system(packaged_config("demo"))
    refuse_virtual_without_emulator(demo, "run")  # the demo's emulator answers on its virtual bus
    import dataclasses

    bare = dataclasses.replace(demo, emulator=None)
    with pytest.raises(ConfigError, match=r"run: the bus is python-can's in-process 'virtual' bus .* no emulator"):
        refuse_virtual_without_emulator(bare, "run")
    real = dataclasses.replace(bare, drives=dataclasses.replace(bare.drives, interface=Interface.SOCKETCAN,
                                                                channel="can0"))
    refuse_virtual_without_emulator(real, "run")


def test_cli_run_refuses_virtual_without_emulator_before_touching_a_bus(tmp_path: Path) -> None:
    text = packaged_config("demo").read_text(encoding="utf-8")
    text = text[: text.index("\nemulator:")] + "\n"  # the same daemon config, its emulator section cut off
    p = tmp_path / "noemu.yaml"
    p.write_text(text, encoding="utf-8")
    env = {**os.environ, "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-m", "rmtc_hil", "run", str(p), "--socket", str(tmp_path / "s")],
                         capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "no emulator" in out.stderr and "--interface socketcan --channel can0" in out.stderr
    assert "Traceback" not in out.stderr and "did not answer" not in out.stderr


def test_cli_bus_flags_are_validated() -> None:
    from rmtc_hil.cli import build_parser

    parser = build_parser()
    for argv in (["run", "demo", "--interface", "udp_multicast"], ["run", "demo", "--bitrate", "5000000"],
                 ["identify", "demo", "--channel", ""], ["emulate", "emulator-cia402", "--channel", "a/b"]):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(argv)
        assert exc.value.code == 2
    args = parser.parse_args(["run", "demo", "--interface", "socketcan", "--channel", "can0", "--bitrate", "500000"])
    from rmtc_hil.app.compose import bus_override

    assert bus_override(args) == BusOverride(Interface.SOCKETCAN, "can0", 500_000)


# --- the kernel's bitrate (iproute2 JSON; recorded shapes) ------------------------------------------

CAN0_500K = ('[{"ifindex":4,"ifname":"can0","flags":["NOARP","UP","LOWER_UP","ECHO"],"mtu":16,'
             '"qdisc":"pfifo_fast","operstate":"UP","linkmode":"DEFAULT","group":"default","txqlen":10,'
             '"link_type":"can","promiscuity":0,"linkinfo":{"info_kind":"can","info_data":{"ctrlmode":[],'
             '"state":"ERROR-ACTIVE","berr_counter":{"tx":0,"rx":3},"restart_ms":100,"bittiming":'
             '{"bitrate":500000,"sample_point":"0.875","tq":125,"prop_seg":6,"phase_seg1":7,"phase_seg2":2,'
             '"sjw":1,"brp":6},"clock":48000000},"info_xstats":{"restarts":0,"bus_error":0,"error_warning":0,'
             '"error_passive":0,"bus_off":2,"arbitration_lost":0}}}]')
VCAN0 = ('[{"ifindex":3,"ifname":"vcan0","flags":["NOARP","UP","LOWER_UP"],"mtu":72,"qdisc":"noqueue",'
         '"operstate":"UNKNOWN","linkmode":"DEFAULT","group":"default","txqlen":1000,"link_type":"can",'
         '"promiscuity":0,"linkinfo":{"info_kind":"vcan"}}]')


def test_parse_link_reads_bitrate_state_and_counters() -> None:
    link = parse_link("can0", CAN0_500K)
    assert link.kind is LinkKind.CAN and link.up is True and link.bitrate == 500_000
    assert (link.state, link.tx_errors, link.rx_errors, link.bus_off_count, link.restart_ms) == (
        "ERROR-ACTIVE", 0, 3, 2, 100)
    v = parse_link("vcan0", VCAN0)
    assert v.kind is LinkKind.VCAN and v.bitrate is None and v.up is True
    assert parse_link("x", "not json").kind is LinkKind.UNKNOWN
    assert parse_link("x", "[]").error == "no interface 'x'"
    assert parse_link("x", '[{"linkinfo": 5, "flags": "UP"}]').kind is LinkKind.OTHER


def test_bitrate_note_says_whether_the_kernel_agrees() -> None:
    level, text = bitrate_note(parse_link("can0", CAN0_500K), 500_000)
    assert level == logging.INFO and text == "can0: 500000 bit/s, as configured"
    level, text = bitrate_note(parse_link("can0", CAN0_500K), 1_000_000)
    assert level == logging.WARNING
    assert text.startswith("can0 runs at 500000 bit/s but the config says 1000000; rmtc-hil does not change it")
    assert "ip link set can0 type can bitrate 1000000" in text
    level, text = bitrate_note(parse_link("vcan0", VCAN0), 1_000_000)
    assert level == logging.INFO and "virtual CAN device" in text and "not applied" in text
    level, text = bitrate_note(LinkInfo("can0", LinkKind.UNKNOWN, error="iproute2's ip command is not installed"),
                               1_000_000)
    assert level == logging.WARNING and "cannot check its bitrate (iproute2's ip command is not installed)" in text

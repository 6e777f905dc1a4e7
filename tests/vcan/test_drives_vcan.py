"""The transport and drive protocol tests on a real SocketCAN vcan0 (run in the VM).

* CanTransport between two socketcan buses: dispatch, garbage counting, raised receive buffer.
* CiA 402 / ODrive drives against the raw-frame fakes (a thread on its own socketcan bus).
* CiA 402 / ODrive drives against the emulator in a SEPARATE PROCESS (fork), the daemon's setup.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the raw-frame fakes

from test_drives_fakes import FakeCia402Node, FakeODrive

from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, DrivesConfig, Interface
from rmtc_hil.config.emulator import ClockMode, load_emulator_config
from rmtc_hil.config.scaling import DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.edge.drives.base import DriveState
from rmtc_hil.edge.drives.cia402 import Cia402Drive, Cia402Master, Cia402Options
from rmtc_hil.edge.drives.factory import DriveGroup, build_drive_group
from rmtc_hil.edge.drives.odrive import ODriveDrive, ODriveOptions
from rmtc_hil.edge.transport import CanTransport

pytestmark = pytest.mark.vcan
CHANNEL = "vcan0"
SLOW = 10.0  # generous timeouts: the guest CPU is emulated (TCG)
CONFIGS = Path(__file__).resolve().parents[2] / "configs"
BusFactory = Callable[..., can.BusABC]


@pytest.fixture
def transport() -> Iterator[CanTransport]:
    t = CanTransport.open("socketcan", CHANNEL)
    while t.poll(1024):  # frames of earlier tests
        pass
    yield t
    t.close()


def test_transport_dispatch_and_garbage_on_socketcan(transport: CanTransport, vcan_bus: BusFactory) -> None:
    peer = vcan_bus()
    got: list[tuple[int, bytes]] = []
    transport.register(0x181, lambda a, d, ts: got.append((a, d)))
    assert transport.send(0x201, b"\x0f\x00\x2c\x01")
    rx = peer.recv(SLOW)
    assert rx is not None and (rx.arbitration_id, bytes(rx.data)) == (0x201, b"\x0f\x00\x2c\x01")
    peer.send(can.Message(arbitration_id=0x181, data=b"\x27\x02\x01\x00\x00\x00", is_extended_id=False))
    peer.send(can.Message(arbitration_id=0x7E4, data=bytes(8), is_extended_id=False))
    peer.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=True))
    t0 = time.monotonic_ns()
    assert transport.receive_until(t0 + int(SLOW * 1e9), lambda: transport.stats.frames_rx >= 3)
    assert got == [(0x181, b"\x27\x02\x01\x00\x00\x00")] and transport.stats.unknown_ids == 2
    sock = transport.bus.socket  # type: ignore[attr-defined]
    assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 4 << 20  # raised (SO_RCVBUFFORCE as root)


def test_cia402_drive_against_fake_node_on_vcan(transport: CanTransport, vcan_bus: BusFactory) -> None:
    node = FakeCia402Node(vcan_bus(), 9, counts=4242).start()
    try:
        master = Cia402Master(transport, heartbeat_period_s=0.05)
        scaling = load_scaling(default_scaling_path(DriveFamily.CIA402)).axis("coarse")
        opts = Cia402Options(heartbeat_timeout_s=SLOW, configure_timeout_s=SLOW, sdo_timeout_s=SLOW,
                             master_heartbeat_timeout_s=SLOW)
        drive = Cia402Drive("coarse", 9, transport, scaling, master, opts)
        drive.configure()
        assert node.written(0x6060) == 10 and node.nmt is co.NmtState.OPERATIONAL
        drive.enable(SLOW)
        assert drive.state is DriveState.ENABLED
        assert drive.read().position_m == pytest.approx(4242 / scaling.counts_per_m)
        drive.write(1.0, time.monotonic_ns())
        deadline = time.monotonic() + SLOW
        while time.monotonic() < deadline and (not node.rpdos or node.rpdos[-1] != (0x0F, 300)):
            time.sleep(0.01)
        assert node.rpdos[-1] == (0x0F, 300)
        drive.disable()
    finally:
        node.stop()


def test_odrive_drive_against_fake_axis_on_vcan(transport: CanTransport, vcan_bus: BusFactory) -> None:
    axis = FakeODrive(vcan_bus(), 7, watchdog_s=SLOW).start()
    try:
        scaling = load_scaling(default_scaling_path(DriveFamily.ODRIVE)).axis("coarse")
        drive = ODriveDrive("coarse", 7, transport, scaling,
                            ODriveOptions(heartbeat_timeout_s=SLOW, configure_timeout_s=SLOW))
        drive.configure()
        drive.enable(SLOW)
        assert drive.state is DriveState.ENABLED
        assert transport.receive_until(time.monotonic_ns() + int(SLOW * 1e9), lambda: drive.read().sequence > 0)
        assert drive.read().position_m == pytest.approx(1.5 / scaling.turns_per_m, rel=1e-6)
        drive.disable()
    finally:
        axis.stop()


# ---- the emulator in another process ----------------------------------------------------------


def _emulate(name: str, clock: ClockMode, stop: Any, ready: Any, odrive: dict[str, Any]) -> None:
    from rmtc_hil.edge.emulator.emulator import Emulator

    cfg, scaling = load_emulator_config(CONFIGS / name)
    cfg = dataclasses.replace(cfg, clock=clock)
    if odrive:
        cfg = dataclasses.replace(cfg, odrive=dataclasses.replace(cfg.odrive, **odrive))
    with Emulator.open(cfg, scaling, interface="socketcan", channel=CHANNEL) as emu:
        ready.set()
        emu.run_forever(stop)


@pytest.fixture
def emulator_process(request: pytest.FixtureRequest) -> Iterator[None]:
    name, clock, odrive = request.param
    ctx = multiprocessing.get_context("fork")
    stop, ready = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_emulate, args=(name, clock, stop, ready, odrive), daemon=True)
    proc.start()
    assert ready.wait(60), "emulator process did not start"
    yield
    stop.set()
    proc.join(20)
    if proc.is_alive():
        proc.kill()


def _group(protocol: DriveProtocol, ids: tuple[int, int]) -> DriveGroup:
    cfg = DrivesConfig(
        protocol=protocol,
        axes=(AxisDriveConfig(name="coarse", node_id=ids[0]), AxisDriveConfig(name="fine", node_id=ids[1])),
        interface=Interface.SOCKETCAN,
        channel=CHANNEL,
        heartbeat_timeout_s=SLOW,
        master_heartbeat_timeout_s=2.0,
        sdo_timeout_s=SLOW,
        configure_timeout_s=SLOW,
    )
    return build_drive_group(cfg)


@pytest.mark.parametrize("emulator_process", [("emulator-cia402.yaml", ClockMode.LOCKSTEP, {})], indirect=True)
def test_cia402_against_emulator_process(emulator_process: None) -> None:
    group = _group(DriveProtocol.CIA402, (1, 2))
    try:
        group.configure()
        group.enable(SLOW)
        y0 = [d.read().position_m for d in group.drives]
        for _ in range(100):
            seqs = group.sequences()
            now = time.monotonic_ns()
            group.begin_cycle(now)
            assert group.transport.receive_until(now + int(SLOW * 1e9), group.all_fresh(seqs))
            for d in group.drives:
                d.write(2.0, now)
        y1 = [d.read().position_m for d in group.drives]
        assert all(b > a for a, b in zip(y0, y1, strict=True)) and not group.any_fault
        group.disable()
    finally:
        group.close()


@pytest.mark.parametrize(
    "emulator_process",
    [("emulator-odrive.yaml", ClockMode.REALTIME, {"watchdog_timeout_s": 5.0, "heartbeat_period_s": 0.05})],
    indirect=True,
)
def test_odrive_against_emulator_process(emulator_process: None) -> None:
    group = _group(DriveProtocol.ODRIVE, (0, 1))
    try:
        group.configure()
        group.enable(SLOW)
        y0 = [d.read().position_m for d in group.drives]
        # torque until both stages have moved (the guest CPU is emulated: up to 5 s, usually < 1 s)
        t_end = time.monotonic() + 5.0
        y1 = y0
        while time.monotonic() < t_end and not all(b > a for a, b in zip(y0, y1, strict=True)):
            t_burst = time.monotonic() + 0.2
            while time.monotonic() < t_burst:
                now = time.monotonic_ns()
                for d in group.drives:
                    d.write(2.0, now)
                group.transport.receive_until(now + 2_000_000, lambda: False)
            y1 = [d.read().position_m for d in group.drives]
        faults = [(d.name, d.fault_reason) for d in group.drives if d.fault_reason]
        assert all(b > a for a, b in zip(y0, y1, strict=True)) and not group.any_fault, (y0, y1, faults)
        group.disable()
    finally:
        group.close()

#!/usr/bin/env python3
"""Per-cycle CPU cost of the cyclic drive path, two axes, each protocol, on python-can's virtual bus.

One JSON object on stdout. Everything runs in ONE thread (no Notifier, no hand-offs): a raw
responder on a second virtual bus handle answers in the same thread. Per cycle we time

* ``host``: the master side only -- CiA 402: SYNC encode+send, receive + dispatch + decode of two
  TPDO1, ``read()`` x2, ``write(u)`` x2 (scale, clamp, pack, send RPDO1); ODrive: two
  Set_Input_Torque + receive/decode two Get_Encoder_Estimates. The responder's time is measured
  around its calls and subtracted.
* ``responder``: the raw same-thread responder (pre-encoded answers), for reference.

and compare with python-canopen's own PDO path in the same run (same bus, same responder):
``network.sync.transmit()``, ``network.notify()`` (canopen's dispatch, called directly instead of
from its Notifier thread) -> TPDO map parsing + callback, ``rpdo[1]['Controlword'].raw = ...;
['Target torque'].raw = ...; rpdo[1].transmit()``.

The drives are put in ENABLED without configure() (no SDO server in this bench). The virtual bus
deep-copies each frame per receiver, which is part of every figure here (a socketcan send is a
syscall instead). Bus load at 1 kHz / 1 Mbit/s from rmtc_hil.core.protocol.busload.

Usage: .venv/bin/python tools/bench_cyclic.py [--cycles N] [--warmup N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import canopen

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rmtc_hil.config.scaling import DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.core.protocol import busload
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.edge.drives.base import DriveState
from rmtc_hil.edge.drives.cia402 import DEFAULT_EDS, Cia402Drive, Cia402Master
from rmtc_hil.edge.drives.odrive import ODriveDrive
from rmtc_hil.edge.transport import CanTransport

NODES = (1, 2)
ns = time.perf_counter_ns


def _stats(samples: list[int]) -> dict[str, float]:
    s = sorted(samples)
    n = len(s)
    return {
        "mean_us": statistics.fmean(s) / 1e3,
        "p50_us": s[n // 2] / 1e3,
        "p99_us": s[min(n - 1, int(n * 0.99))] / 1e3,
        "max_us": s[-1] / 1e3,
    }


class Responder:
    """Same-thread raw responder: CiA 402 (SYNC -> two TPDO1) or ODrive (torque -> estimates)."""

    def __init__(self, bus: can.BusABC, family: DriveFamily) -> None:
        self.bus = bus
        self.family = family
        self.k = 0
        self.pending = 0

    def serve(self) -> None:
        while True:
            msg = self.bus.recv(0)
            if msg is None:
                return
            a = msg.arbitration_id
            if self.family is DriveFamily.CIA402:
                if a == co.COB_SYNC:
                    self.k += 1
                    for n in NODES:
                        data = co.encode_tpdo1(0x0227, self.k * 10 + n)
                        self.bus.send(can.Message(arbitration_id=0x180 + n, data=data, is_extended_id=False))
            elif a & 0x1F == od.CommandId.SET_INPUT_TORQUE:
                self.pending += 1
                if self.pending == len(NODES):
                    self.pending = 0
                    self.k += 1
                    for n in NODES:
                        _, data = od.encode(n, od.EncoderEstimates(self.k * 1e-3 + n, 0.5))
                        self.bus.send(can.Message(arbitration_id=(n << 5) | 0x09, data=data, is_extended_id=False))


def _run(cycles: int, warmup: int, cycle: Callable[[], tuple[int, int]]) -> dict[str, Any]:
    host: list[int] = []
    resp: list[int] = []
    for i in range(warmup + cycles):
        h, r = cycle()
        if i >= warmup:
            host.append(h)
            resp.append(r)
    return {"host": _stats(host), "responder": _stats(resp)}


def bench_ours_cia402(cycles: int, warmup: int) -> dict[str, Any]:
    ch = f"bench-{uuid.uuid4().hex}"
    scaling = load_scaling(default_scaling_path(DriveFamily.CIA402))
    with CanTransport.open("virtual", ch) as t, can.Bus(interface="virtual", channel=ch) as rb:
        master = Cia402Master(t, heartbeat_period_s=0.05)
        axes = zip(("coarse", "fine"), NODES, strict=True)
        drives = [Cia402Drive(name, n, t, scaling.axis(name), master) for name, n in axes]
        for d in drives:
            d._state = DriveState.ENABLED  # bench only: no SDO server here, skip configure()/enable()
        resp = Responder(rb, DriveFamily.CIA402)
        now = [0]

        def cycle() -> tuple[int, int]:
            now[0] += 1_000_000
            t0 = ns()
            master.begin_cycle(now[0])
            t1 = ns()
            resp.serve()  # SYNC -> 2 x TPDO1
            t2 = ns()
            t.poll()
            fb = [d.read() for d in drives]
            for d, f in zip(drives, fb, strict=True):
                d.write(0.5 + 1e-3 * (f.sequence % 7), now[0])
            t3 = ns()
            resp.serve()  # drain the RPDOs
            t4 = ns()
            return (t1 - t0) + (t3 - t2), (t2 - t1) + (t4 - t3)

        out = _run(cycles, warmup, cycle)
        out["frames_per_cycle"] = 1 + 2 * len(NODES)
        out["decode_errors"] = t.stats.decode_errors
        out["check_rx_frames"] = t.stats.frames_rx
        return out


def bench_canopen_cia402(cycles: int, warmup: int) -> dict[str, Any]:
    ch = f"bench-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=ch) as hb, can.Bus(interface="virtual", channel=ch) as rb:
        network = canopen.Network(hb)  # no connect(): no Notifier thread, we call notify() ourselves
        nodes = []
        got = {"n": 0}
        for n in NODES:
            node = network.add_node(n, str(DEFAULT_EDS))
            node.tpdo.read(from_od=True)
            node.rpdo.read(from_od=True)
            node.tpdo[1].add_callback(lambda m: got.__setitem__("n", got["n"] + 1))
            nodes.append(node)
        resp = Responder(rb, DriveFamily.CIA402)

        def cycle() -> tuple[int, int]:
            t0 = ns()
            network.sync.transmit()
            t1 = ns()
            resp.serve()
            t2 = ns()
            while (msg := hb.recv(0)) is not None:
                network.notify(msg.arbitration_id, msg.data, msg.timestamp)
            for node in nodes:
                pos = node.tpdo[1]["Position actual value"].raw
                sw = node.tpdo[1]["Statusword"].raw
                rp = node.rpdo[1]
                rp["Controlword"].raw = 0x0F if sw & 0x6F == 0x27 else 0x06
                rp["Target torque"].raw = 150 + pos % 7
                rp.transmit()
            t3 = ns()
            resp.serve()
            t4 = ns()
            return (t1 - t0) + (t3 - t2), (t2 - t1) + (t4 - t3)

        out = _run(cycles, warmup, cycle)
        out["check_tpdo_callbacks"] = got["n"]
        return out


def bench_ours_odrive(cycles: int, warmup: int) -> dict[str, Any]:
    ch = f"bench-{uuid.uuid4().hex}"
    scaling = load_scaling(default_scaling_path(DriveFamily.ODRIVE))
    with CanTransport.open("virtual", ch) as t, can.Bus(interface="virtual", channel=ch) as rb:
        axes = zip(("coarse", "fine"), NODES, strict=True)
        drives = [ODriveDrive(name, n, t, scaling.axis(name)) for name, n in axes]
        for d in drives:
            d._state = DriveState.ENABLED  # bench only
        resp = Responder(rb, DriveFamily.ODRIVE)
        now = [0]

        def cycle() -> tuple[int, int]:
            now[0] += 1_000_000
            t0 = ns()
            fb = [d.read() for d in drives]
            for d, f in zip(drives, fb, strict=True):
                d.write(0.5 + 1e-3 * (f.sequence % 7), now[0])
            t1 = ns()
            resp.serve()  # 2 x torque -> 2 x estimates
            t2 = ns()
            t.poll()
            t3 = ns()
            return (t1 - t0) + (t3 - t2), t2 - t1

        out = _run(cycles, warmup, cycle)
        out["frames_per_cycle"] = 2 * len(NODES)
        out["decode_errors"] = t.stats.decode_errors
        out["check_rx_frames"] = t.stats.frames_rx
        return out


def bus_loads() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, frames in (("cia402", busload.cia402_cycle_frames(2)), ("odrive", busload.odrive_cycle_frames(2))):
        out[name] = {
            "frames_per_cycle": len(frames),
            "data_bytes": list(frames),
            "load_nominal": busload.bus_load(frames, 1000.0, 1e6),
            "load_worst_stuffing": busload.bus_load(frames, 1000.0, 1e6, busload.Stuffing.WORST),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--warmup", type=int, default=1000)
    args = ap.parse_args(argv)
    result = {
        "axes": len(NODES),
        "interface": "virtual",
        "cycles": args.cycles,
        "python": sys.version.split()[0],
        "python_can": can.__version__,
        "canopen": canopen.__version__,
        "measured": "host side per cycle (responder time subtracted); same thread, no Notifier",
        "cia402_rmtc": bench_ours_cia402(args.cycles, args.warmup),
        "cia402_python_canopen": bench_canopen_cia402(args.cycles, args.warmup),
        "odrive_rmtc": bench_ours_odrive(args.cycles, args.warmup),
        "bus_load_1khz_1mbit": bus_loads(),
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

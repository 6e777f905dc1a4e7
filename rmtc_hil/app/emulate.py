"""``rmtc-hil emulate CONFIG [--interface I] [--channel C] [--duration S]``: the plant emulator.

Runs the configured drives on the bus until SIGINT/SIGTERM or ``--duration`` seconds, then prints
one summary line on stderr (nothing on stdout; the summary is printed at every verbosity). With
``--duration`` on a terminal, a progress bar of the seconds elapsed (advanced between the
emulator's 50 ms slices, never inside one). Exit 0 on a normal stop; a bus that cannot be
opened or a bad config is a one-line error (BusError / ConfigError) from the CLI.

Run-time fault injection: SIGUSR1 faults every drive (EMCY on CiA 402, an axis error on ODrive),
SIGUSR2 adds a one-sample encoder glitch of 100 µm on every stage.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType

import numpy as np

from rmtc_hil.app import progress
from rmtc_hil.config.emulator import FaultKind, load_emulator_config
from rmtc_hil.edge.emulator.emulator import Emulator
from rmtc_hil.edge.telemetry import Channels, RecordingTarget, TelemetrySink

_SIGNAL_GLITCH_M = 1e-4

log = logging.getLogger(__name__)


EMULATOR_CHANNELS = ("position_m", "measured_m", "velocity_mps", "u_v", "friction_v")


def emulator_channels(stage_names: tuple[str, ...]) -> Channels:
    """``emulator/<stage>/...``: the TRUE plant state (the daemon records what it measures)."""
    return Channels(tuple(f"emulator/{n}/{c}" for n in stage_names for c in EMULATOR_CHANNELS))


def attach_recorder(emu: Emulator, sink: TelemetrySink) -> None:
    """Log the plant state after every encoder sample (a copy into the sink's ring, no I/O)."""
    bank = emu.bank
    n = len(bank.plants)
    row = np.zeros(n * len(EMULATOR_CHANNELS))

    def on_sample(cycle: int, now_ns: int) -> None:
        j = 0
        for i, p in enumerate(bank.plants):
            row[j] = p.position_m
            row[j + 1] = bank.sample_m[i]
            row[j + 2] = p.velocity_mps
            row[j + 3] = bank.u_v[i]
            row[j + 4] = p.friction_v
            j += 5
        sink.log_cycle(cycle, now_ns, row)

    emu.on_sample = on_sample


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil emulate CONFIG``: serve the emulated drives on the bus until SIGINT/SIGTERM or
    ``--duration`` (SIGUSR1 injects a drive fault, SIGUSR2 an encoder glitch); the summary goes to
    stderr; exit status 0."""
    config, scaling = load_emulator_config(args.config)
    bus = config.bus
    config = dataclasses.replace(config, bus=dataclasses.replace(
        bus, interface=args.interface or bus.interface, channel=args.channel or bus.channel,
        bitrate=args.bitrate or bus.bitrate))
    sink: TelemetrySink | None = None
    if args.rrd or args.viewer or args.connect:
        from rmtc_hil.edge.telemetry.process_sink import ProcessRerunSink  # Rerun in its own process

        sink = ProcessRerunSink(emulator_channels(tuple(s.name for s in config.stages)),
                                RecordingTarget(args.rrd, args.viewer, args.connect, app_id="rmtc-hil-emulator"))
        sink.set_metadata({"source": "emulate", "config": args.config, "family": config.family.value,
                           "clock": config.clock.value, "seed": config.seed})
    try:
        emu = Emulator.open(config, scaling)
    except BaseException:
        if sink is not None:
            sink.close()
        raise
    if sink is not None:
        attach_recorder(emu, sink)
    stop = threading.Event()
    requests: list[FaultKind] = []

    def on_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    def on_fault(signum: int, frame: FrameType | None) -> None:
        requests.append(FaultKind.DRIVE_FAULT if signum == signal.SIGUSR1 else FaultKind.ENCODER_GLITCH)

    previous = {s: signal.signal(s, on_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    previous.update({s: signal.signal(s, on_fault) for s in (signal.SIGUSR1, signal.SIGUSR2)})
    log.info("%d %s drive(s) on %s:%s, %s clock", len(config.stages), config.family.value, config.bus.interface,
             config.bus.channel, config.clock.value)
    try:
        with progress.bar("emulate", total=args.duration, unit="s", bar_format=progress.SECONDS_FORMAT,
                          show=args.duration is not None) as bar:
            _loop(emu, stop, args.duration, requests, lambda elapsed: progress.set_to(bar, elapsed))
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        emu.close()
        if sink is not None:
            sink.close()  # flushed on every exit path, signals included (they only set the stop event)
    print("rmtc-hil emulate: " + json.dumps(emu.summary(), separators=(",", ":")), file=sys.stderr, flush=True)
    return 0


def _loop(emu: Emulator, stop: threading.Event, duration_s: float | None, requests: list[FaultKind],
          on_slice: Callable[[float], None] | None = None) -> None:
    # run_forever in slices so that signal-requested faults are applied from this thread
    t0 = time.monotonic()
    end = None if duration_s is None else t0 + duration_s
    while not stop.is_set():
        slice_s = 0.05 if end is None else min(0.05, end - time.monotonic())
        if slice_s <= 0:
            break
        emu.run_forever(stop, duration_s=slice_s)
        if on_slice is not None:
            on_slice(min(time.monotonic() - t0, duration_s or float("inf")))
        while requests:
            kind = requests.pop(0)
            if kind is FaultKind.DRIVE_FAULT:
                emu.inject(kind)
            else:
                emu.inject(kind, glitch_m=_SIGNAL_GLITCH_M)

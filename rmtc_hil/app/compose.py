"""The composition root: config -> bus -> drives -> controller -> loop -> telemetry.

:func:`build_system` wires a :class:`~rmtc_hil.config.system.SystemConfig` into a :class:`System`
(used by ``run``, ``demo``, ``bench`` and the end-to-end tests); :meth:`System.run` runs the loop
with signal handling; :meth:`System.close` disables every drive and closes everything, on every exit
path (normal end, SIGINT/SIGTERM, exceptions). SIGKILL cannot be caught: the drives' own watchdog
(CiA 402 consumer heartbeat 0x1016, ODrive watchdog) stops them; the emulator enforces it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from rmtc_hil import __version__
from rmtc_hil.app.daemon import Daemon, Law, Peer
from rmtc_hil.config.daemon import ReferenceTime
from rmtc_hil.config.drives import BusOverride, Interface
from rmtc_hil.config.system import GainDesign, SystemConfig
from rmtc_hil.core.analysis import LoopAnalysis, analyse
from rmtc_hil.core.controllers import NominalModel, TrackingController, make_controller, q_text
from rmtc_hil.core.design import design_dual, design_single
from rmtc_hil.core.dual import DualStageController
from rmtc_hil.core.moves import MovePlant, MoveQueue
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.safety import Supervisor
from rmtc_hil.core.timing import DriveTiming
from rmtc_hil.edge.ctl import CtlServer
from rmtc_hil.edge.drives.factory import DriveGroup, build_drive_group
from rmtc_hil.edge.loop import Clock, FixedRateLoop, LoopResult, LoopStats, SimClock, SimStamp
from rmtc_hil.edge.rt import configure_from
from rmtc_hil.edge.signals import stop_on_signals
from rmtc_hil.edge.telemetry import (
    EventLevel,
    NullSink,
    RecordingTarget,
    TelemetrySink,
    drive_event_path,
    standard_channels,
)
from rmtc_hil.errors import ConfigError, RmtcError


def control_timing(cfg: SystemConfig) -> DriveTiming:
    """The drive timing the law is designed for (control.timing / drive_timing / the family's preset)."""
    return cfg.control.resolved_timing(cfg.drives.protocol.family)


def design_gains(cfg: SystemConfig) -> SystemConfig:
    """``control.design: rule``: the config with the rule's gains in place (coarse, and fine); else as is."""
    c = cfg.control
    if c.design is not GainDesign.RULE:
        return cfg
    tm = control_timing(cfg)
    period = cfg.loop.period_s
    try:
        if c.fine is not None:
            d = design_dual(c.kind, (c.nominal.a, c.nominal.b), (c.fine.nominal.a, c.fine.nominal.b), period, tm,
                            c.fine.range_m, noise_std_m=c.noise_std_m, base=c.gains, fine_base=c.fine.gains,
                            nmc=c.nmc)
            assert d.fine_gains is not None
            fine = dataclasses.replace(c.fine, gains=d.fine_gains)
            control = dataclasses.replace(c, gains=d.coarse_gains, fine=fine)
        else:
            d = design_single(c.kind, c.nominal.a, c.nominal.b, period, tm, noise_std_m=c.noise_std_m, base=c.gains)
            control = dataclasses.replace(c, gains=d.coarse_gains)
    except ValueError as exc:
        raise ConfigError(f"control.design: rule: {exc}") from None
    return dataclasses.replace(cfg, control=control)


def build_law(cfg: SystemConfig) -> Law:
    """The configured control law with its gains as given (dual stage when ``control.fine`` is set), for the
    drive timing of :func:`control_timing`; apply :func:`design_gains` first for ``design: rule``."""
    c = cfg.control
    period = cfg.loop.period_s
    tm = control_timing(cfg)
    coarse_model = NominalModel.of(c.nominal.a, c.nominal.b, period)
    if c.fine is not None:
        fine_model = NominalModel.of(c.fine.nominal.a, c.fine.nominal.b, period)
        return DualStageController.build(
            coarse_kind=c.kind, coarse_model=coarse_model, fine_model=fine_model, range_m=c.fine.range_m,
            coarse_gains=c.gains, fine_gains=c.fine.gains, nmc=c.nmc, timing=tm,
        )
    law = make_controller(c.kind, a=c.nominal.a, b=c.nominal.b, period_s=period, gains=c.gains, timing=tm)
    assert isinstance(law, TrackingController)
    return law


def analyse_law(cfg: SystemConfig) -> LoopAnalysis:
    """Closed-loop poles and margins of the configured law on its nominal plant and drive timing."""
    c = cfg.control
    stages = [StageParams(c.nominal.a, c.nominal.b)]
    if c.fine is not None:
        stages.append(StageParams(c.fine.nominal.a, c.fine.nominal.b))
    return analyse(lambda: build_law(cfg), stages, control_timing(cfg))


def check_stability(cfg: SystemConfig) -> LoopAnalysis:
    """Refuse (ConfigError, one line) a law whose loop is unstable for its drive timing."""
    an = analyse_law(cfg)
    if not an.stable:
        raise ConfigError(
            f"control: the loop is unstable for its drive timing ({an.timing}): |z|max = {an.spectral_radius:.4f}; "
            f"use control.design: rule, softer gains, or check control.input_delay_samples", key="control")
    return an


def bus_override(args: Any) -> BusOverride:
    """The command line's --interface/--channel/--bitrate (argparse attributes; absent = not given)."""
    interface = getattr(args, "interface", None)
    return BusOverride(
        interface=Interface(interface) if interface is not None else None,
        channel=getattr(args, "channel", None),
        bitrate=getattr(args, "bitrate", None),
    )


def build_moves(cfg: SystemConfig) -> MoveQueue:
    """The move queue: minimum-time plans on the nominal coarse plant, targets bounded by the coarse
    safety limits [m], with the configured settle band, dwell and timeout."""
    c = cfg.control
    lim = cfg.safety.coarse
    return MoveQueue(
        MovePlant(c.nominal.a, c.nominal.b, c.u_plan_v, c.plan_coulomb_v),
        lim.min_position_m,
        lim.max_position_m,
        settle_band_m=c.settle_band_m,
        settle_dwell_s=c.settle_dwell_s,
        settle_timeout_s=c.settle_timeout_s,
    )


def recording_metadata(cfg: SystemConfig, source: str, analysis: LoopAnalysis | None = None) -> dict[str, Any]:
    """The recording's metadata: drive timing, loop analysis, ``source`` (the command), versions, law,
    bus, UTC start time and the whole config as plain JSON-ready values."""
    return {
        "drive_timing": control_timing(cfg).describe(cfg.loop.period_s),
        "loop_analysis": analysis.summary() if analysis is not None else None,
        "source": source,
        "rmtc_hil": __version__,
        "python": platform.python_version(),
        "controller": cfg.control.kind.value,
        "dual_stage": cfg.dual,
        "nmc": cfg.control.nmc.enabled,
        "protocol": cfg.drives.protocol.value,
        "interface": cfg.drives.bus.interface.value,
        "channel": cfg.drives.bus.channel,
        "start_time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "config": _plain(asdict(cfg)),
    }


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if hasattr(x, "value") and not isinstance(x, int | float | str | bool):
        return x.value
    return x


@dataclass
class System:
    """Everything one daemon run owns. Close it (or use it as a context manager) on every path."""

    cfg: SystemConfig
    group: DriveGroup
    daemon: Daemon
    loop: FixedRateLoop
    sink: TelemetrySink
    emulator: Any = None
    rt_report: Any = None
    _closers: list[Callable[[], None]] = field(default_factory=list)
    _closed: bool = False
    analysis: LoopAnalysis | None = None  #: the law's closed-loop poles and margins on its drive timing

    def control_line(self) -> str:
        """One line for start-up: the drive timing, the gains' origin and the loop's poles and margins."""
        c = self.cfg.control
        g = c.gains
        txt = (f"control: {c.kind.value} on {control_timing(self.cfg).describe(self.cfg.loop.period_s)}; gains "
               f"({c.design.value}) K_P = {g.k_p:.0f} V/m, K_D = {g.k_d:.1f} V·s/m, "
               f"{q_text(g.q_gain, g.q_pole, g.q_order)}")
        if c.fine is not None:
            txt += f", fine K_P2 = {c.fine.gains.k_p:.0f}, K_D2 = {c.fine.gains.k_d:.2f}"
        if self.analysis is not None:
            txt += f"; {self.analysis.summary()}"
        return txt

    def __enter__(self) -> System:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, *, max_cycles: int | None = None, duration_s: float | None = None,
            handle_signals: bool = True) -> LoopResult:
        """Run the loop; SIGINT/SIGTERM start a controlled stop (a second one stops at once)."""
        d = self.daemon
        d.on_stop = self.loop.stop
        cycles = max_cycles
        if duration_s is not None:
            n = round(duration_s / self.cfg.loop.period_s)
            cycles = n if cycles is None else min(cycles, n)
        restore: Callable[[], None] | None = None
        if handle_signals:
            restore = stop_on_signals(d.begin_controlled_stop, lambda why: self.loop.stop(why))
        try:
            return self.loop.run(max_cycles=cycles)
        finally:
            if restore is not None:
                restore()
            d.shutdown()

    def close(self) -> None:
        """Disable every drive, then close telemetry, the emulator and the bus. Idempotent."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.daemon.shutdown()
        for closer in reversed(self._closers):
            with contextlib.suppress(Exception):
                closer()


def start_drives(
    cfg: SystemConfig, closers: list[Callable[[], None]], *, with_emulator: bool | None = None,
    clear_faults: bool = False,
) -> tuple[DriveGroup, Any]:
    """Open the bus (and the config's in-process emulator), configure and enable the drives. A drive
    already in a fault is an error (DriveFault, nothing enabled) unless ``clear_faults``.

    Appends to ``closers`` what must be undone (in reverse order: disable, close the bus, close the
    emulator). The emulator runs on its own thread during start-up, answering NMT/SDO/402; hand it
    to the loop thread with :func:`hand_over` right before the loop starts."""
    emulator = None
    use_emulator = cfg.emulator is not None if with_emulator is None else with_emulator
    if use_emulator:
        if cfg.emulator is None:
            raise RmtcError("this config has no emulator section")
        from rmtc_hil.edge.emulator.emulator import Emulator

        emulator = Emulator.open(cfg.emulator, cfg.emulator.resolve_scaling(), cfg.drives.bus.interface.value,
                                 cfg.drives.bus.channel)
        closers.append(emulator.close)
        emulator.start_background()
    group = build_drive_group(cfg.drives)
    closers.append(group.close)
    closers.append(group.disable)
    group.configure(clear_faults=clear_faults)
    group.enable(clear_faults=clear_faults)
    return group, emulator


def hand_over(emulator: Any) -> Peer | None:
    """Move the in-process emulator from its start-up thread into the loop's thread: the :class:`Peer`
    the cycle services (after SYNC), with its lockstep flag and its way of running blocking steps."""
    if emulator is None:
        return None
    emulator.stop_background()
    return Peer(emulator.service, bool(emulator.lockstep), _serviced_by_thread(emulator))


def _serviced_by_thread(emulator: Any) -> Callable[[Callable[[], object]], None]:
    """Run a blocking drive operation while the in-process emulator answers from its own thread."""

    def run(fn: Callable[[], object]) -> None:
        emulator.start_background()
        try:
            fn()
        finally:
            emulator.stop_background()

    return run


def build_system(
    cfg: SystemConfig,
    *,
    clock: Clock | None = None,
    sink: TelemetrySink | None = None,
    rrd: str | None = None,
    viewer: bool = False,
    connect: str | None = None,
    with_emulator: bool | None = None,
    realtime: bool = True,
    source: str = "run",
    clear_faults: bool = False,
    ctl: CtlServer | None = None,
) -> System:
    """Wire the system; on any failure everything opened so far is closed (drives disabled)."""
    closers: list[Callable[[], None]] = []
    # the law is designed and its loop checked before anything is opened: an unstable configuration
    # is refused without touching a drive
    cfg = design_gains(cfg)
    analysis = check_stability(cfg)
    try:
        # Slow set-up first (mlockall ~0.6 s, sinks): once the drives are enabled the loop must start
        # at once, or their heartbeat/watchdog supervision would see a silent master.
        rt_report = None
        if realtime and cfg.rt.enabled and clock is None:
            rt_report = configure_from(cfg.rt)
        channels = standard_channels(cfg.dual)
        if sink is None:
            rrd = rrd or cfg.telemetry.rrd
            viewer = viewer or cfg.telemetry.viewer
            connect = connect or cfg.telemetry.connect
            if connect:
                from rmtc_hil.edge.telemetry.rerun_sink import check_viewer_listening

                check_viewer_listening(connect)
            if rrd or viewer or connect:
                # Rerun in a child process: the loop only copies rows into shared memory (no GIL sharing)
                from rmtc_hil.edge.telemetry.process_sink import ProcessRerunSink

                sink = ProcessRerunSink(channels, RecordingTarget(rrd, viewer, connect))
            else:
                sink = NullSink(channels)
        closers.append(sink.close)
        with contextlib.suppress(Exception):
            sink.set_metadata(recording_metadata(cfg, source, analysis))
        law = build_law(cfg)
        moves = build_moves(cfg)
        supervisor = Supervisor(cfg.safety, cfg.loop.period_s)
        stats = LoopStats(cfg.loop.stats_capacity)
        group, emulator = start_drives(cfg, closers, with_emulator=with_emulator, clear_faults=clear_faults)
        for d in group.drives:  # the operator cleared these: on the record, at cycle 0
            if getattr(d, "cleared_at_start", None):
                with contextlib.suppress(Exception):
                    sink.log_event(0, time.monotonic_ns(), drive_event_path(d.name),
                                   f"{d.name}: fault at start-up cleared (--clear-faults): {d.cleared_at_start}",
                                   EventLevel.WARN)
        daemon = Daemon(
            group, law, moves, supervisor, sink, stats,
            period_s=cfg.loop.period_s,
            peer=hand_over(emulator),  # the emulator now runs in the loop's thread: no hand-off per cycle
            ctl=ctl,
            reference_from_cycles=cfg.loop.reference_time is ReferenceTime.CYCLES,  # lockstep, other process
            status_every=cfg.loop.status_every_cycles, command_queue=cfg.ctl.queue_size,
            frame_wait_s=cfg.loop.frame_wait_s,
        )
        loop = FixedRateLoop.from_config(daemon.cycle, cfg.loop, clock, stats=stats)
        if isinstance(clock, SimClock):
            # One time base: start-up ran on real time; from here frames are stamped on the loop's
            # simulated clock (plus the real time spent inside the cycle, so bounded waits still end),
            # so heartbeat and frame-age checks compare like with like, however long the run.
            clock.t_ns = max(clock.t_ns, time.monotonic_ns())
            group.transport.now_ns = SimStamp(clock)
        # start from the measured position, enabled, holding
        supervisor.enable()
        daemon.script.extend(_script_targets(cfg))
        if cfg.script.loop:
            daemon.script_loop = tuple(daemon.script)
        system = System(cfg, group, daemon, loop, sink, emulator, rt_report, closers, analysis=analysis)
        return system
    except BaseException:
        for closer in reversed(closers):
            with contextlib.suppress(Exception):
                closer()
        raise


def _script_targets(cfg: SystemConfig) -> list[float]:
    import numpy as np

    s = cfg.script
    targets = list(s.moves_m) * s.repeat
    if s.random_moves:
        rng = np.random.default_rng(s.seed)
        lo, hi = s.random_range_m
        targets += [float(x) for x in rng.uniform(lo, hi, s.random_moves)]
    return targets


def wall_clock_s() -> float:
    """Monotonic seconds (``time.monotonic()``): for elapsed times, not the time of day."""
    return time.monotonic()


"""``rmtc-hil check CONFIG``: a preflight against the drives, before the first ``run``.

Takes the same config as ``rmtc-hil run`` and prints one line per check and drive: ``PASS``, ``WARN``
(works, but look), ``SKIP`` (not run, and why) or ``FAIL`` (what was expected, what was read, what to
change), then a summary; ``--json`` prints one JSON object instead (``ok``, ``counts``, ``checks``: a list
of ``{check, status, axis, node_id, subject, detail, expected, read}``). Exit status 0 when nothing
FAILs, 1 when something does, 2 for a bad config or argument. Every bus read is bounded in time (SDO
timeouts, heartbeat waits): a drive that does not answer is a FAIL line, never a hang.

The checks, per drive (CiA 402 / ODrive CAN Simple):

``node``          it answers: CiA 402 SDO reads of 0x1000 (device profile 402) and of 0x1018 identity
                  (vendor, product, revision, serial), compared with the EDS (``drives.eds_file``); ODrive
                  its heartbeat. A node that does not answer names the nodes that do and are not in the
                  config (a wrong ``node_id``).
``fault state``   not in FAULT (statusword 0x6041 / the heartbeat's axis error): ``run`` refuses that
                  unless ``--clear-faults``.
``modes``         0x6502 supported drive modes includes cyclic synchronous torque (mode 10).
``rated torque``  0x6076 motor rated torque equals the scaling's ``rated_torque_nm`` (torque commands
                  are per mille of it: a mismatch scales every command wrongly).
``polarity``      0x607E: 0 is PASS, anything else a WARN (it may compensate a reversed encoder; the
                  sign that matters is what ``--pulse`` measures).
``configure``     the daemon's own start-up sequence (``configure()``: mapping, mode, heartbeats).
``pdo mapping``   read back after configure: RPDO1/TPDO1 COB-IDs, transmission type, the mapped objects
                  against the codec's layout, and a SYNC answered by TPDO1.
``heartbeat``     the drive's heartbeat arrives at the configured period (0x1017 read back) and well
                  within ``drives.heartbeat_timeout_s``.
``watchdog``      CiA 402: 0x1016:1 watches the master's heartbeat with ``master_heartbeat_timeout_s``;
                  ODrive (``--pulse`` only: CAN Simple cannot read it): armed at zero torque, the axis
                  must disarm itself (WATCHDOG_TIMER_EXPIRED) within 1 s of the commands stopping.
``mid-stroke``    the fine stage starts within half its travel ±R of centre.
``direction``     ``--pulse``: a bang-bang torque pulse (at most ``--pulse-fraction``, default 30 %, of the
                  axis's ``safety.*.u_max_v``, 5 to 50 ms a side, sized on ``control.nominal`` to move at
                  most 1 mm, or a tenth of ±R on the fine stage), only when the stage has four times that
                  of room on both sides inside its limits; cut at once beyond that; the drive is disabled
                  afterwards on every path (a stop signal included). The position must move
                  the commanded way (+ torque, + position: the loop's sign) by 1/4 to 4 × the nominal
                  model's prediction (the scale). ``--push``: the drive stays disabled and you push each
                  stage by hand in its + direction (the encoder's sign; not the torque's); the wait is
                  bounded by ``--push-timeout``. Without either: SKIP.
``bus``           python-can's bus state, the error frames (the controller's state and error counters in
                  them) and the dropped transmissions seen during the check.

With an ``emulator:`` section (``configs/demo.yaml``) on the ``virtual`` bus the emulated drives are
started in-process first, as ``demo`` does, so ``rmtc-hil check configs/demo.yaml`` works out of the box
(``--no-emulator`` checks whatever else answers; on a real interface the section is never started, beside
real drives). ``--interface/--channel/--bitrate`` override ``drives.interface/channel/bitrate``.

It touches the drives as ``run`` would (configure, and with ``--pulse`` enable) and leaves them disabled,
CiA 402 nodes in PRE-OPERATIONAL with the consumer heartbeat off (0x1016:1 = 0; ``run`` arms it again), so
the end of the check's own heartbeat does not fault them.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import can
import canopen

from rmtc_hil.app.compose import bus_override
from rmtc_hil.app.output import info, print_json
from rmtc_hil.config.drives import AxisDriveConfig, DriveProtocol, Interface
from rmtc_hil.config.system import SystemConfig, load_system
from rmtc_hil.core import preflight as pf
from rmtc_hil.core.preflight import CheckId, CheckResult, PulsePlan, Report, Status, fmt_len, fmt_m
from rmtc_hil.core.protocol import cia402 as co
from rmtc_hil.core.protocol import odrive as od
from rmtc_hil.core.protocol.can_errors import BusCondition, BusState
from rmtc_hil.core.protocol.odrive import odrive_error_text
from rmtc_hil.core.protocol.scaling import AxisScaling
from rmtc_hil.edge.drives.base import Drive, DriveState, Feedback
from rmtc_hil.edge.drives.cia402 import DEFAULT_EDS, Cia402Drive
from rmtc_hil.edge.drives.factory import DriveGroup, build_drive_group
from rmtc_hil.edge.drives.odrive import ODriveDrive
from rmtc_hil.edge.signals import stop_on_signals
from rmtc_hil.edge.transport import CanTransport
from rmtc_hil.errors import BusError, DriveError, ProtocolError, StopRequested, UsageError

#: how long a wait for a heartbeat that proves an ODrive axis is there may last at most
NODE_WAIT_MAX_S = 5.0
#: the ODrive watchdog test: how long the axis may stay armed without commands
WATCHDOG_WAIT_S = 1.0
#: at least this long per cycle for the feedback of the check's own cycles (returns when it arrives)
CYCLE_WAIT_MIN_S = 0.02
#: the SDO scan for node ids when a node does not answer: time for the answers
SCAN_WAIT_S = 0.3
PUSH_TIMEOUT_S = 20.0
#: coarse stage: pulse / push distance (at most this, or a fiftieth of its travel); fine: a tenth of ±R
COARSE_PULSE_TARGET_M = 1e-3
FINE_PULSE_TARGET_FRACTION = 0.1


class DirectionTest(Enum):
    """How ``check`` tests encoder direction: not at all, a torque pulse (``--pulse``) or a hand push (``--push``)."""

    NONE = "none"
    PULSE = "pulse"
    PUSH = "push"


@dataclass(frozen=True)
class CheckOptions:
    """The command line's choices for :func:`run_checks` (direction test, pulse size, push wait, emulator)."""

    direction: DirectionTest = DirectionTest.NONE
    pulse_fraction: float = pf.PULSE_FRACTION  #: of the axis's u_max_v
    push_timeout_s: float = PUSH_TIMEOUT_S
    with_emulator: bool | None = None  #: None: the config's emulator section decides


#: called as prompt(axis name, text) when the user must act (``--push``)
Prompt = Callable[[str, str], None]


def _default_prompt(axis: str, text: str) -> None:
    info(f"rmtc-hil check: {text}")


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil check CONFIG``: print the checks (lines, or ``--json``); exit status 0 when none FAILs, else 1."""
    cfg = load_system(args.config, bus=bus_override(args))
    direction = DirectionTest.PULSE if args.pulse else DirectionTest.PUSH if args.push else DirectionTest.NONE
    opts = CheckOptions(direction=direction, pulse_fraction=args.pulse_fraction, push_timeout_s=args.push_timeout,
                        with_emulator=False if args.no_emulator else None)
    report = run_checks(cfg, opts, config_path=args.config)
    if args.json:
        print_json(report.as_dict())
    else:
        for line in report.lines():
            print(line)
        print(report.summary(), flush=True)
    return report.exit_code


def run_checks(cfg: SystemConfig, options: CheckOptions | None = None, *, config_path: str | None = None,
               prompt: Prompt = _default_prompt) -> Report:
    """Run every check against the drives of ``cfg`` (and its in-process emulator, if it has one and
    ``options.with_emulator`` is not False). Every drive is disabled on every way out."""
    opts = options or CheckOptions()
    d = cfg.drives
    bus = d.bus
    if opts.with_emulator is None:
        # the config's emulated drives only on the in-process bus: never beside real drives on a real one
        use_emulator = cfg.emulator is not None and bus.interface is Interface.VIRTUAL
        if cfg.emulator is not None and not use_emulator:
            info(f"rmtc-hil check: the config's emulator section is not started on {bus.interface.value} "
                 "(only on the virtual bus): checking what answers there")
    else:
        use_emulator = opts.with_emulator
    if use_emulator and cfg.emulator is None:
        raise UsageError("this config has no emulator section")
    report = Report(header={
        "command": "check",
        "config": config_path,
        "protocol": d.protocol.value,
        "interface": bus.interface.value,
        "channel": bus.channel,
        "bitrate": bus.bitrate,
        "emulator": "in-process" if use_emulator else None,
        "direction_test": opts.direction.value,
    }, axes=tuple(a.name for a in d.axes))
    bus_subject = f"{bus.interface.value}:{bus.channel}"
    info(f"rmtc-hil check: {d.protocol.value} on {bus_subject}, {len(d.axes)} axes"
         + (" (the config's emulator, in-process)" if use_emulator else ""))
    emulator: Any = None
    group: DriveGroup | None = None
    t0 = time.monotonic()
    try:
        try:
            if use_emulator:
                assert cfg.emulator is not None
                from rmtc_hil.edge.emulator.emulator import Emulator

                emulator = Emulator.open(cfg.emulator, cfg.emulator.resolve_scaling(), bus.interface.value, bus.channel)
                emulator.start_background()
            group = build_drive_group(d)
        except BusError as exc:
            report.add(CheckResult(CheckId.BUS, Status.FAIL, bus_subject, (
                f"cannot open the bus: {exc}: check --interface/--channel (drives.interface/channel) and that the "
                "interface is up")))
            return report
        checker: _Checker
        if d.protocol is DriveProtocol.CIA402:
            checker = _Cia402Checker(cfg, group, report, opts, prompt)
        else:
            checker = _OdriveChecker(cfg, group, report, opts, prompt)
        # a stop signal sets a flag that the check acts on between bus operations (raising StopRequested
        # from the handler could land inside a queue's lock and hang the exit path)
        restore: Callable[[], None] = lambda: None  # noqa: E731
        if threading.current_thread() is threading.main_thread():
            restore = stop_on_signals(checker.request_stop)
        try:
            checker.run()
        except BusError as exc:  # the bus failed under the check: what was found so far, and this
            report.add(CheckResult(CheckId.BUS, Status.FAIL, bus_subject, f"the bus failed during the check: {exc}"))
            return report
        finally:
            restore()
        report.add(bus_result(group.transport, bus_subject, bus.bitrate, time.monotonic() - t0))
    finally:
        _close(group, emulator)
    return report


def _close(group: DriveGroup | None, emulator: Any) -> None:
    if group is not None:
        with contextlib.suppress(Exception):
            group.disable()
        with contextlib.suppress(Exception):
            group.close()
    if emulator is not None:
        with contextlib.suppress(Exception):
            emulator.close()


def bus_result(t: CanTransport, subject: str, bitrate: int, seconds: float) -> CheckResult:
    """The bus line: python-can's bus state, and what the error frames of the check said (socketcan
    delivers them; the controller's state and its error counters are in them)."""
    try:
        pc_state: can.BusState | None = t.bus.state
    except (NotImplementedError, can.CanError, OSError):
        pc_state = None
    s = t.stats
    state = t.bus_state
    counters = [(e.error_frame.tx_error_count, e.error_frame.rx_error_count) for e in t.events
                if e.error_frame is not None and e.error_frame.tx_error_count is not None]
    seen = t.bus_conditions_seen()
    pc_txt = pc_state.name if pc_state is not None else "not reported by this interface"
    txt = (f"at {bitrate} bit/s: python-can bus state {pc_txt}, controller {state.value}; {s.error_frames} error "
           f"frames, {s.tx_dropped} dropped transmissions, {s.decode_errors} undecodable frames in {seconds:.1f} s")
    if counters:
        txt += f"; error counters TX {counters[-1][0]}, RX {counters[-1][1]} (last error frame)"
    if seen:
        txt += f"; seen: {', '.join(c.name.lower() for c in BusCondition if c and c in seen and c.name)}"
    read = {"python_can_state": pc_state.name if pc_state is not None else None, "state": state.value,
            "error_frames": s.error_frames, "tx_dropped": s.tx_dropped, "decode_errors": s.decode_errors,
            "error_counters": list(counters[-1]) if counters else None}
    hint = ": check the wiring, both 120 Ω terminations, and that every node uses the same bitrate"
    if t.bus_off or state is BusState.ERROR_PASSIVE or pc_state is can.BusState.ERROR:
        return CheckResult(CheckId.BUS, Status.FAIL, subject, txt + hint, read=read)
    if s.error_frames or s.tx_dropped or s.decode_errors or pc_state is can.BusState.PASSIVE:
        return CheckResult(CheckId.BUS, Status.WARN, subject, txt + hint, read=read)
    return CheckResult(CheckId.BUS, Status.PASS, subject, txt, read=read)


# ---------------------------------------------------------------------------------------------
# shared by both families
# ---------------------------------------------------------------------------------------------


@dataclass
class _Axis:
    index: int
    cfg: AxisDriveConfig
    drive: Drive
    scaling: AxisScaling
    fine: bool
    present: bool = False
    blocked: str | None = None  #: why configure and what needs it are skipped
    faulted: str | None = None  #: why the direction test is skipped
    configured: bool = False
    touched: bool = False  #: configure() ran (perhaps half-way): the drive has the daemon's settings
    node: canopen.RemoteNode | None = None
    #: the axis's name and node id (its config's), and how a result names it: ``coarse (node 3)``
    name: str = field(init=False)
    node_id: int = field(init=False)
    subject: str = field(init=False)

    def __post_init__(self) -> None:
        self.name, self.node_id = self.cfg.name, self.cfg.node_id
        self.subject = f"{self.name} (node {self.node_id})"


class _Checker:
    family = ""

    def __init__(self, cfg: SystemConfig, group: DriveGroup, report: Report, opts: CheckOptions,
                 prompt: Prompt) -> None:
        self.cfg = cfg
        self.group = group
        self.report = report
        self.opts = opts
        self.prompt = prompt
        self.transport = group.transport
        self.period_s = cfg.loop.period_s
        self.period_ns = round(self.period_s * 1e9)
        self.wait_ns = round(max(cfg.loop.frame_wait_s, CYCLE_WAIT_MIN_S) * 1e9)
        self._next_ns: int | None = None
        self.heard: set[int] = set()  #: node ids heard on the bus that are not in the config
        self.stop_signal: str | None = None  #: set by a stop signal: the check ends at the next checkpoint
        self.axes = [
            _Axis(i, a, group[a.name], self.cfg.drives.axis_scaling(a), fine=(i == 1 and cfg.dual))
            for i, a in enumerate(cfg.drives.axes)
        ]

    # --- results --------------------------------------------------------------------------------
    def add(self, check: CheckId, status: Status, ax: _Axis, detail: str, *, expected: Any = None,
            read: Any = None) -> None:
        self.report.add(CheckResult(check, status, ax.subject, detail, ax.name, ax.node_id, expected, read))

    def skip(self, check: CheckId, ax: _Axis, why: str) -> None:
        self.add(check, Status.SKIP, ax, why)

    def skip_blocked(self, checks: tuple[CheckId, ...], ax: _Axis) -> None:
        for c in checks:
            if c is CheckId.MID_STROKE and not ax.fine:
                continue
            self.skip(c, ax, f"skipped: {ax.blocked}")

    # --- the run ------------------------------------------------------------------------------------
    def run(self) -> None:
        raise NotImplementedError

    def _start_up(self, ax: _Axis) -> bool:
        """The daemon's start-up of ``ax`` (its drive's configure()): True when it passed (the axis is
        configured; the caller records the PASS), False when a SKIP (the axis is blocked) or a FAIL (it
        is blocked now) is recorded."""
        self.checkpoint()
        if ax.blocked is not None:
            self.skip(CheckId.CONFIGURE, ax, f"skipped: {ax.blocked}")
            return False
        ax.touched = True
        try:
            ax.drive.configure()
        except (DriveError, ProtocolError) as exc:
            self.add(CheckId.CONFIGURE, Status.FAIL, ax, f"the daemon's start-up failed: {exc}")
            ax.blocked = "configure failed"
            return False
        finally:
            self._after_configure(ax)
        ax.configured = True
        return True

    def _after_configure(self, ax: _Axis) -> None:
        """Hook: what a protocol restores once configure() returned or failed (CiA 402: its node)."""

    def now_ns(self) -> int:
        return self.transport.now_ns()

    def request_stop(self, signame: str) -> None:
        """The signal handler's part: only a flag (see :meth:`checkpoint`)."""
        if self.stop_signal is None:
            self.stop_signal = signame

    def stopping(self) -> bool:
        return self.stop_signal is not None

    def checkpoint(self) -> None:
        """Between bus operations: a stop signal ends the check here, through every ``finally``."""
        name = self.stop_signal
        if name is not None:
            raise StopRequested(name, int(signal.Signals[name]))

    def _heard_node(self, node_id: int) -> Callable[[int, bytes, int], None]:
        def handler(arbitration_id: int, data: bytes, timestamp_ns: int) -> None:
            self.heard.add(node_id)

        return handler

    def unclaimed_hint(self, ax: _Axis, answered: set[int]) -> str:
        others = sorted(answered - {a.node_id for a in self.axes if a.present})
        if others:
            ids = ", ".join(str(n) for n in others)
            return (f"node {ids} answers but is not in the config: set drives.axes[{ax.index}].node_id "
                    f"({ax.name}) to the drive's node id, or the drive's node id to {ax.node_id}")
        bus = self.cfg.drives.bus
        return (f"no other node answered either: check the wiring, termination, that the drive is powered, the "
                f"bitrate ({bus.bitrate} bit/s) and --interface/--channel ({bus.interface.value}:{bus.channel})")

    # --- the loop's cycle, for the direction tests -----------------------------------------------------
    def cycle(self, commands: dict[str, float], target: _Axis) -> Feedback | None:
        """One cycle as the daemon runs it: begin (CiA 402: heartbeat + SYNC), wait for ``target``'s
        fresh feedback, write every configured drive (``commands`` or zero), supervise, pace."""
        self.checkpoint()
        now = self.now_ns()
        self.group.begin_cycle(now)
        d = target.drive
        seq0 = d.read().sequence
        self.transport.receive_until(now + self.wait_ns, lambda: d.read().sequence != seq0 or self.stopping())
        fb = d.read()
        fresh = fb if fb.sequence != seq0 else None
        for ax in self.axes:
            if ax.configured:
                ax.drive.write(commands.get(ax.name, 0.0), now)
        self.group.supervise(now)
        self._pace()
        return fresh

    def _pace(self) -> None:
        now = time.monotonic_ns()
        nxt = self._next_ns
        nxt = now + self.period_ns if nxt is None or nxt < now - 10 * self.period_ns else nxt + self.period_ns
        self._next_ns = nxt
        wait = nxt - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait * 1e-9)

    def read_position(self, ax: _Axis, cycles: int = 5) -> float | None:
        """The position after a few zero-torque cycles (None: no feedback)."""
        y = None
        for _ in range(cycles):
            fb = self.cycle({}, ax)
            if fb is not None:
                y = fb.position_m
        return y

    def limits(self, ax: _Axis) -> tuple[float, float]:
        """Where the stage may be: the coarse safety limits / the fine stage's ±R of ``safety.fine``,
        within the axis's 0x607D software limits if configured."""
        if ax.fine:
            fine = self.cfg.safety.fine
            assert fine is not None
            lo, hi = -fine.range_m, fine.range_m
        else:
            lo, hi = self.cfg.safety.coarse.min_position_m, self.cfg.safety.coarse.max_position_m
        if ax.cfg.software_limits_m is not None:
            lo, hi = max(lo, ax.cfg.software_limits_m[0]), min(hi, ax.cfg.software_limits_m[1])
        return lo, hi

    def pulse_target_m(self, ax: _Axis) -> float:
        lo, hi = self.limits(ax)
        if ax.fine:
            return FINE_PULSE_TARGET_FRACTION * (hi - lo) / 2
        return min(COARSE_PULSE_TARGET_M, (hi - lo) / 50)

    def plan(self, ax: _Axis) -> PulsePlan | str:
        c = self.cfg.control
        if ax.fine:
            assert c.fine is not None and self.cfg.safety.fine is not None
            a, b, coulomb, u_max = c.fine.nominal.a, c.fine.nominal.b, 0.0, self.cfg.safety.fine.u_max_v
        else:
            a, b, coulomb, u_max = c.nominal.a, c.nominal.b, c.plan_coulomb_v, self.cfg.safety.coarse.u_max_v
        return pf.plan_pulse(a, b, coulomb, u_max, self.period_s, self.pulse_target_m(ax), self.opts.pulse_fraction)

    # --- direction ---------------------------------------------------------------------------------
    def direction(self) -> None:
        for ax in self.axes:
            if ax.blocked is not None:
                self.skip(CheckId.DIRECTION, ax, f"skipped: {ax.blocked}")
            elif ax.faulted is not None:
                self.skip(CheckId.DIRECTION, ax, f"skipped: {ax.faulted}")
            elif self.opts.direction is DirectionTest.PULSE:
                self.pulse(ax)
            elif self.opts.direction is DirectionTest.PUSH:
                self.push(ax)
            else:
                self.skip(CheckId.DIRECTION, ax, "not tested: --pulse sends a small bounded torque pulse and checks "
                          "the sign and size of the motion; --push asks you to move the stage by hand")

    def pulse(self, ax: _Axis) -> None:
        self.checkpoint()
        plan = self.plan(ax)
        if isinstance(plan, str):
            self.skip(CheckId.DIRECTION, ax, f"no pulse: {plan}")
            return
        lo, hi = self.limits(ax)
        y_start = self.read_position(ax)
        if y_start is None:
            self.add(CheckId.DIRECTION, Status.FAIL, ax, "no position feedback from the drive in 5 cycles")
            return
        room = pf.pulse_room(y_start, lo, hi, plan)
        if room is not None:
            self.skip(CheckId.DIRECTION, ax, f"no pulse: {room}")
            return
        d = ax.drive
        samples: list[tuple[int, float]] = []
        missing = 0
        cut: str | None = None
        try:
            d.enable(self.cfg.drives.enable_timeout_s)
            for k in range(plan.cycles):
                fb = self.cycle({ax.name: plan.u_at(k)}, ax)
                if d.state is DriveState.FAULT:
                    cut = f"the drive faulted during the pulse: {d.fault_reason}"
                    break
                if fb is None:
                    missing += 1
                    continue
                samples.append((k, fb.position_m))
                dy = fb.position_m - y_start
                if abs(dy) > plan.abort_excursion_m or not lo <= fb.position_m <= hi:
                    cut = (f"cut after {k + 1} cycles: moved {fmt_m(dy)}, beyond the pulse's bound "
                           f"±{fmt_len(plan.abort_excursion_m)} (nominal {fmt_m(plan.predicted_peak_m)}): check the "
                           "scaling and control.nominal")
                    break
        except (DriveError, ProtocolError) as exc:  # a stop signal (StopRequested) or BusError goes on up
            cut = f"could not run the pulse: {exc}"
        finally:
            with contextlib.suppress(Exception):
                d.write(0.0, self.now_ns())
            d.disable()
        if cut is not None:
            self.add(CheckId.DIRECTION, Status.FAIL, ax, cut)
            return
        pre = [y for k, y in samples if k < plan.pre_cycles]
        during = [y for k, y in samples if k >= plan.pre_cycles]
        if missing > pf.PULSE_MAX_MISSING * plan.cycles or len(pre) < 5 or not during:
            self.add(CheckId.DIRECTION, Status.FAIL, ax, (
                f"feedback missing in {missing} of {plan.cycles} cycles of the pulse (within "
                f"{self.wait_ns / 1e6:.0f} ms of each): check the encoder stream (TPDO1 / Get_Encoder_Estimates)"))
            return
        y0, noise = pf.noise_of(pre)
        v = pf.judge_pulse(y0, noise, during, plan, ax.scaling.resolution_m)
        self.add(CheckId.DIRECTION, v.status, ax, v.detail, expected=plan.predicted_peak_m, read=v.peak_m)

    def push(self, ax: _Axis) -> None:
        self.checkpoint()
        lo, hi = self.limits(ax)
        dist = pf.push_distance_m((hi - lo) / 2)
        y0 = self.read_position(ax)
        if y0 is None:
            self.add(CheckId.DIRECTION, Status.FAIL, ax, "no position feedback from the drive in 5 cycles")
            return
        timeout = self.opts.push_timeout_s
        self.prompt(ax.name, f"push {ax.name} by hand in its + direction by at least {fmt_len(dist)} "
                             f"(within {timeout:g} s; the drive stays disabled) ...")
        t0 = time.monotonic()
        largest = 0.0
        while time.monotonic() - t0 < timeout:
            fb = self.cycle({}, ax)
            if fb is None:
                continue
            dy = fb.position_m - y0
            if abs(dy) > abs(largest):
                largest = dy
            if abs(largest) >= dist:
                break
        status, detail = pf.judge_push(largest, dist, time.monotonic() - t0, timeout)
        self.add(CheckId.DIRECTION, status, ax, detail, expected=dist, read=largest)

    def mid_stroke(self, ax: _Axis, position_m: float | None, why_none: str = "") -> None:
        fine = self.cfg.control.fine
        if not ax.fine or fine is None:
            return
        if position_m is None:
            self.add(CheckId.MID_STROKE, Status.FAIL, ax, f"position not read: {why_none}")
            return
        status, detail = pf.judge_mid_stroke(position_m, fine.range_m)
        self.add(CheckId.MID_STROKE, status, ax, detail, expected=[-pf.MID_STROKE_FRACTION * fine.range_m,
                                                                    pf.MID_STROKE_FRACTION * fine.range_m],
                 read=position_m)

    def measure_heartbeats(self, axes: list[_Axis], period_s: float) -> dict[str, list[float]]:
        """Intervals between the next few heartbeats of each axis (bounded wait)."""
        window_ns = round(min(10.0, 4.5 * period_s + self.cfg.drives.heartbeat_timeout_s) * 1e9)
        deadline = self.now_ns() + window_ns
        self.transport.poll(4096)  # what is queued is old
        stamps: dict[str, list[int]] = {a.name: [] for a in axes}
        last = {a.name: _last_heartbeat(a.drive) for a in axes}

        def changed() -> bool:
            return any(_last_heartbeat(a.drive) != last[a.name] for a in axes)

        while self.now_ns() < deadline and any(len(v) < 4 for v in stamps.values()):
            self.transport.receive_until(deadline, lambda: changed() or self.stopping())
            self.checkpoint()
            for a in axes:
                t = _last_heartbeat(a.drive)
                if t is not None and t != last[a.name]:
                    stamps[a.name].append(t)
                    last[a.name] = t
        return {k: [(b - a) * 1e-9 for a, b in itertools.pairwise(v)] for k, v in stamps.items()}

    def heartbeat_results(self, axes: list[_Axis], expected_s: float) -> None:
        got = self.measure_heartbeats(axes, expected_s)
        for ax in axes:
            status, detail = pf.judge_heartbeat(got[ax.name], expected_s, self.cfg.drives.heartbeat_timeout_s)
            self.add(CheckId.HEARTBEAT, status, ax, detail, expected=expected_s,
                     read=[round(x, 6) for x in got[ax.name]])


def _last_heartbeat(d: Drive) -> int | None:
    t = getattr(d, "last_heartbeat_ns", None)
    return int(t) if t is not None else None


# ---------------------------------------------------------------------------------------------
# CiA 402
# ---------------------------------------------------------------------------------------------


class _SdoProblem(Exception):
    """An SDO read that did not give a value: no answer, an abort, or a value of the wrong size."""

    def __init__(self, text: str, *, answered: bool, abort_code: int | None = None) -> None:
        super().__init__(text)
        self.answered = answered
        self.abort_code = abort_code


def _sdo_read(node: canopen.RemoteNode, entry: co.ObjectEntry) -> int:
    where = f"0x{entry.index:04X}:{entry.subindex}"
    try:
        data = node.sdo.upload(entry.index, entry.subindex)
    except canopen.SdoAbortedError as exc:
        raise _SdoProblem(f"the read of {where} ({entry.name}) was aborted: {exc}", answered=True,
                          abort_code=int(exc.code)) from None
    except canopen.SdoCommunicationError as exc:
        raise _SdoProblem(f"no answer to an SDO read of {where} within {node.sdo.RESPONSE_TIMEOUT:g} s ({exc})",
                          answered=False) from None
    except (can.CanError, OSError) as exc:
        raise BusError(f"SDO read of {where}: {exc}") from None
    n = max(1, entry.bit_length // 8)
    try:
        return int(co.decode_value(entry.data_type, data[:n]))
    except ProtocolError as exc:
        raise _SdoProblem(f"{where} ({entry.name}): {exc}", answered=True) from None


@contextlib.contextmanager
def _quiet_sdo_timeouts() -> Iterator[None]:
    """canopen logs an error when it aborts a transfer that timed out: here a timeout is the finding
    (a node that is not there), reported as its FAIL line, not as a log line beside it."""
    log = logging.getLogger("canopen.sdo.client")
    old = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(old)


def _shown_path(p: Path) -> str:
    """A path relative to the working directory when it is below it."""
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except (ValueError, OSError):
        return str(p)


def _sdo_write(node: canopen.RemoteNode, entry: co.ObjectEntry, value: int) -> None:
    node.sdo.download(entry.index, entry.subindex, co.encode_value(entry.data_type, value))


def _ms(seconds: float) -> int:
    return max(1, round(seconds * 1e3))


class _Cia402Checker(_Checker):
    family = "cia402"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        master = self.group.master
        assert master is not None
        self.master = master
        self.eds_path = Path(self.cfg.drives.eds_file) if self.cfg.drives.eds_file else DEFAULT_EDS
        self.network: canopen.Network | None = None
        configured = {a.node_id for a in self.axes} | {master.node_id}
        for n in range(co.NODE_ID_MIN, co.NODE_ID_MAX + 1):
            if n not in configured:
                self.transport.register(co.cob_id(co.FrameKind.HEARTBEAT, n), self._heard_node(n))

    def drive(self, ax: _Axis) -> Cia402Drive:
        assert isinstance(ax.drive, Cia402Drive)
        return ax.drive

    def run(self) -> None:
        with self.master.sdo_session() as network:
            try:
                self._run(network)
            finally:
                self._leave()

    def measure_heartbeats(self, axes: list[_Axis], period_s: float) -> dict[str, list[float]]:
        """CiA 402: the intervals from the frames' own receive stamps (socketcan: the kernel's), taken on
        the SDO session's bus, so the check's own scheduling does not enter them."""
        network = self.network
        if network is None:
            return super().measure_heartbeats(axes, period_s)
        window_ns = round(min(10.0, 4.5 * period_s + self.cfg.drives.heartbeat_timeout_s) * 1e9)
        stamps: dict[str, list[float]] = {a.name: [] for a in axes}
        callbacks = []
        for a in axes:
            def on_heartbeat(can_id: int, data: bytearray, timestamp: float, got: list[float] = stamps[a.name]) -> None:
                got.append(timestamp)

            cob = co.cob_id(co.FrameKind.HEARTBEAT, a.node_id)
            network.subscribe(cob, on_heartbeat)
            callbacks.append((cob, on_heartbeat))
        try:
            deadline = self.now_ns() + window_ns
            self.transport.receive_until(deadline, lambda: all(len(v) >= 4 for v in stamps.values())
                                         or self.stopping())
            self.checkpoint()
        finally:
            for cob, cb in callbacks:
                network.unsubscribe(cob, cb)
        return {k: [b - a for a, b in itertools.pairwise(v[:4])] for k, v in stamps.items()}

    def _reattach(self, ax: _Axis) -> None:
        """configure() puts its own RemoteNode in our node's place on the network: ours back."""
        node, network = ax.node, self.network
        if node is not None and network is not None and not node.has_network():
            network.add_node(node)

    def _run(self, network: canopen.Network) -> None:
        self.network = network
        timeout = self.cfg.drives.sdo_timeout_s
        for ax in self.axes:
            node = canopen.RemoteNode(ax.node_id, str(self.eds_path))
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = timeout
            ax.node = node
        for ax in self.axes:
            self._node(ax)
        missing = [ax for ax in self.axes if not ax.present and ax.blocked is None]
        if missing:
            answered = self._scan(network) | self.heard
            for ax in missing:
                hb = "and no heartbeat" if _last_heartbeat(ax.drive) is None else "(a heartbeat was seen)"
                self.add(CheckId.NODE, Status.FAIL, ax, (
                    f"no answer to an SDO read of 0x{co.OD_DEVICE_TYPE.index:04X} within {timeout:g} s {hb}: "
                    f"{self.unclaimed_hint(ax, answered)}"), expected=ax.node_id,
                    read=sorted(answered - {a.node_id for a in self.axes if a.present}))
                ax.blocked = f"node {ax.node_id} does not answer"
        for ax in self.axes:
            if ax.present:
                self._read_only(ax)
            else:
                self.skip_blocked((CheckId.FAULT_STATE, CheckId.MODES, CheckId.RATED_TORQUE, CheckId.POLARITY,
                                   CheckId.MID_STROKE), ax)
        for ax in self.axes:
            self._configure(ax)
        configured = [ax for ax in self.axes if ax.configured]
        for ax in self.axes:
            if ax.configured:
                self._pdo_mapping(ax)
            else:
                self.skip_blocked((CheckId.PDO_MAPPING,), ax)
        self._heartbeats(configured)
        for ax in self.axes:
            if ax.configured:
                self._watchdog(ax)
            else:
                self.skip_blocked((CheckId.HEARTBEAT, CheckId.WATCHDOG), ax)
        self.direction()

    # --- phase 1: reads that change nothing -----------------------------------------------------------
    def _node(self, ax: _Axis) -> None:
        self.checkpoint()
        node = ax.node
        assert node is not None
        try:
            with _quiet_sdo_timeouts():
                device_type = _sdo_read(node, co.OD_DEVICE_TYPE)
        except _SdoProblem as exc:
            if not exc.answered:
                return  # reported with the scan's findings
            self.add(CheckId.NODE, Status.FAIL, ax, f"{exc}: not a CANopen device the daemon can use")
            ax.blocked = "its device type is unreadable"
            return
        ax.present = True
        profile = device_type & 0xFFFF
        if profile != co.DEVICE_PROFILE_402:
            self.add(CheckId.NODE, Status.FAIL, ax, (
                f"0x1000 device type 0x{device_type:08X}: device profile {profile}, expected "
                f"{co.DEVICE_PROFILE_402} (a CiA 402 drive): is node {ax.node_id} the drive?"),
                expected=co.DEVICE_PROFILE_402, read=profile)
            ax.blocked = "not a CiA 402 drive"
            return
        ident: dict[str, int | None] = {}
        for key, entry in (("vendor_id", co.OD_IDENTITY_VENDOR_ID), ("product_code", co.OD_IDENTITY_PRODUCT_CODE),
                           ("revision", co.OD_IDENTITY_REVISION), ("serial", co.OD_IDENTITY_SERIAL)):
            try:
                ident[key] = _sdo_read(node, entry)
            except _SdoProblem:
                ident[key] = None
        info_ = node.object_dictionary.device_information
        want = {"vendor_id": info_.vendor_number, "product_code": info_.product_number,
                "revision": info_.revision_number}
        shown = ", ".join(f"{k.replace('_', ' ')} " + (f"0x{v:08X}" if v is not None else "n/a")
                          for k, v in ident.items())
        hb = ("heartbeat seen" if _last_heartbeat(ax.drive) is not None
              else "no heartbeat seen yet (configure sets 0x1017; see heartbeat)")
        differs = [k for k in ("vendor_id", "product_code")
                   if want[k] is not None and ident[k] is not None and ident[k] != want[k]]
        expected = {k: v for k, v in want.items() if v is not None}
        eds = self.eds_path.name
        if differs:
            what = ", ".join(f"{k.replace('_', ' ')} 0x{want[k]:08X}" for k in differs)
            if self.cfg.drives.eds_file is not None:
                self.add(CheckId.NODE, Status.FAIL, ax, (
                    f"identity {shown}, but the EDS {eds} (drives.eds_file) describes {what}: set drives.eds_file "
                    "to this drive's EDS, or is this the wrong node?"), expected=expected, read=ident)
                ax.blocked = "its identity differs from the EDS"
            else:
                self.add(CheckId.NODE, Status.WARN, ax, (
                    f"identity {shown}; the shipped EDS ({eds}, the emulated drive) says {what}: set "
                    "drives.eds_file to your drive's EDS to have it checked"), expected=expected, read=ident)
            return
        rev = want["revision"]
        if rev is not None and ident["revision"] is not None and ident["revision"] != rev:
            self.add(CheckId.NODE, Status.WARN, ax, (
                f"identity {shown}: revision differs from the EDS {eds}'s 0x{rev:08X} (a newer firmware?); {hb}"),
                expected=expected, read=ident)
            return
        self.add(CheckId.NODE, Status.PASS, ax, f"CiA 402 drive, identity {shown} (as {eds}); {hb}",
                 expected=expected, read=ident)

    def _read_only(self, ax: _Axis) -> None:
        self.checkpoint()
        node = ax.node
        assert node is not None
        if ax.blocked is not None:
            self.skip_blocked((CheckId.FAULT_STATE, CheckId.MODES, CheckId.RATED_TORQUE, CheckId.POLARITY,
                               CheckId.MID_STROKE), ax)
            return
        # fault state
        try:
            sw = _sdo_read(node, co.OD_STATUSWORD)
            try:
                state = co.state_from_statusword(sw)
                name = state.name
            except ProtocolError:
                state, name = None, f"no CiA 402 state (statusword 0x{sw:04X})"
            if state in (co.Cia402State.FAULT, co.Cia402State.FAULT_REACTION_ACTIVE):
                try:
                    reg = f", error register 0x{_sdo_read(node, co.OD_ERROR_REGISTER):02X}"
                except _SdoProblem:
                    reg = ""
                self.add(CheckId.FAULT_STATE, Status.FAIL, ax, (
                    f"in {name} (statusword 0x{sw:04X}{reg}): `run` refuses a drive faulted at start-up: find "
                    "the cause, then `rmtc-hil run --clear-faults`"), read=sw)
                ax.faulted = "the drive is in FAULT"
            else:
                self.add(CheckId.FAULT_STATE, Status.PASS, ax, f"{name} (statusword 0x{sw:04X}), no fault", read=sw)
        except _SdoProblem as exc:
            self.add(CheckId.FAULT_STATE, Status.FAIL, ax, f"{exc}: the daemon reads 0x6041 at start-up")
            ax.blocked = "0x6041 is unreadable"
        # modes
        cst = co.supported_modes_mask((co.ModeOfOperation.CYCLIC_SYNC_TORQUE,))
        try:
            modes = _sdo_read(node, co.OD_SUPPORTED_DRIVE_MODES)
            names = [m.name for m in co.ModeOfOperation if m is not co.ModeOfOperation.NO_MODE
                     and modes & co.supported_modes_mask((m,))]
            if modes & cst:
                self.add(CheckId.MODES, Status.PASS, ax, (
                    f"0x6502 = 0x{modes:08X}: cyclic synchronous torque (mode 10) supported ({', '.join(names)})"),
                    expected=cst, read=modes)
            else:
                self.add(CheckId.MODES, Status.FAIL, ax, (
                    f"0x6502 = 0x{modes:08X} ({', '.join(names) or 'no modes'}): no cyclic synchronous torque "
                    "(mode 10, bit 9), the only mode the daemon runs: enable CST in the drive, or use one that has it"),
                    expected=cst, read=modes)
                ax.blocked = ax.blocked or "no CST (mode 10)"
        except _SdoProblem as exc:
            self.add(CheckId.MODES, Status.WARN, ax, f"{exc}; configure checks mode 10 through 0x6061")
        # rated torque
        s = ax.scaling
        try:
            rated = _sdo_read(node, co.OD_MOTOR_RATED_TORQUE)
            if rated == s.rated_torque_mnm:
                self.add(CheckId.RATED_TORQUE, Status.PASS, ax, (
                    f"0x6076 = {rated} mN·m, as the scaling's rated_torque_nm {s.rated_torque_nm:g}"),
                    expected=s.rated_torque_mnm, read=rated)
            else:
                factor = f"; every torque command would be applied ×{rated / s.rated_torque_mnm:.3g}" if rated else ""
                self.add(CheckId.RATED_TORQUE, Status.FAIL, ax, (
                    f"0x6076 reads {rated} mN·m, scaling says rated_torque_nm {s.rated_torque_nm:g} "
                    f"({s.rated_torque_mnm} mN·m){factor}: fix {self._scaling_where(ax)} or the drive's 0x6076"),
                    expected=s.rated_torque_mnm, read=rated)
                ax.blocked = ax.blocked or "the rated torque differs (configure refuses it too)"
        except _SdoProblem as exc:
            self.add(CheckId.RATED_TORQUE, Status.FAIL, ax, f"{exc}: the torque scaling needs 0x6076")
            ax.blocked = ax.blocked or "0x6076 is unreadable"
        # polarity
        try:
            pol = _sdo_read(node, co.OD_POLARITY)
            if pol == 0:
                self.add(CheckId.POLARITY, Status.PASS, ax, "0x607E = 0x00: no position or velocity inversion",
                         expected=0, read=pol)
            else:
                bits = [n for b, n in ((co.POLARITY_POSITION, "position"), (co.POLARITY_VELOCITY, "velocity"))
                        if pol & b]
                self.add(CheckId.POLARITY, Status.WARN, ax, (
                    f"0x607E = 0x{pol:02X}: the drive inverts {' and '.join(bits) or 'something'}; fine if it "
                    "compensates a reversed encoder: --pulse checks that + torque moves the position +"),
                    expected=0, read=pol)
        except _SdoProblem as exc:
            if exc.answered:
                self.skip(CheckId.POLARITY, ax, f"0x607E not readable ({exc}): --pulse checks the direction")
            else:
                self.add(CheckId.POLARITY, Status.FAIL, ax, str(exc))
        # the fine stage's position
        if ax.fine:
            try:
                counts = _sdo_read(node, co.OD_POSITION_ACTUAL)
                self.mid_stroke(ax, s.position_m_from_counts(counts))
            except _SdoProblem as exc:
                self.mid_stroke(ax, None, str(exc))

    def _scaling_where(self, ax: _Axis) -> str:
        if ax.cfg.scaling is not None:
            return f"drives.axes[{ax.index}].scaling.rated_torque_nm"
        key = ax.cfg.scaling_axis or ax.name
        return f"{_shown_path(self.cfg.drives.scaling_path())} ({key}.rated_torque_nm)"

    def _scan(self, network: canopen.Network) -> set[int]:
        """Node ids that answer an SDO read of 0x1000 (every id but the master's), or were heard."""
        network.scanner.reset()
        req = co.encode_sdo_upload_request(co.OD_DEVICE_TYPE.index, co.OD_DEVICE_TYPE.subindex)
        for n in range(co.NODE_ID_MIN, co.NODE_ID_MAX + 1):
            if n == self.master.node_id:
                continue
            for _ in range(3):  # a full TX queue: wait and retry (never a burst that floods the bus)
                try:
                    network.send_message(co.COB_SDO_RX_BASE + n, req)
                    break
                except can.CanError:
                    time.sleep(0.005)
            time.sleep(0.0005)
        deadline = self.now_ns() + round(SCAN_WAIT_S * 1e9)
        self.transport.receive_until(deadline, self.stopping)
        self.checkpoint()
        return {n for n in network.scanner.nodes if n != self.master.node_id}

    # --- phase 2: the daemon's start-up ----------------------------------------------------------------
    def _after_configure(self, ax: _Axis) -> None:
        self._reattach(ax)

    def _configure(self, ax: _Axis) -> None:
        if not self._start_up(ax):
            return
        d = self.cfg.drives
        self.add(CheckId.CONFIGURE, Status.PASS, ax, (
            f"NMT OPERATIONAL; 0x6060 = 10 (CST) shown in 0x6061, 0x6072 = {ax.scaling.max_torque_permille} ‰, "
            f"SYNC every {d.cycle_period_s * 1e3:g} ms"))

    # --- phase 3: read back -----------------------------------------------------------------------------
    def _read_mapping(self, node: canopen.RemoteNode, count: co.ObjectEntry) -> list[int]:
        n = _sdo_read(node, count)
        return [_sdo_read(node, co.pdo_mapping_entry(count, i)) for i in range(1, min(n, 8) + 1)]

    def _pdo_mapping(self, ax: _Axis) -> None:
        self.checkpoint()
        node = ax.node
        assert node is not None
        d = self.drive(ax)
        problems: list[str] = []
        read: dict[str, Any] = {}
        try:
            for pdo, cob_e, trans_e, count_e, layout, cob in (
                ("RPDO1", co.OD_RPDO1_COB_ID, co.OD_RPDO1_TRANSMISSION_TYPE, co.OD_RPDO1_MAPPING_COUNT,
                 co.RPDO1_MAPPING, d.rpdo1_cob),
                ("TPDO1", co.OD_TPDO1_COB_ID, co.OD_TPDO1_TRANSMISSION_TYPE, co.OD_TPDO1_MAPPING_COUNT,
                 co.TPDO1_MAPPING, d.tpdo1_cob),
            ):
                got_cob = _sdo_read(node, cob_e)
                got_trans = _sdo_read(node, trans_e)
                got_map = self._read_mapping(node, count_e)
                want_map = [e.mapping_value for e in layout]
                read[pdo] = {"cob_id": got_cob, "transmission_type": got_trans, "mapping": got_map}
                if got_cob & co.PDO_COB_ID_NOT_VALID or got_cob & co.PDO_COB_ID_MASK != cob:
                    problems.append(f"{pdo} COB-ID 0x{got_cob:08X} (0x{cob_e.index:04X}:{cob_e.subindex}), expected "
                                    f"0x{cob:03X} valid")
                if got_trans != co.PDO_TRANSMISSION_SYNC_EVERY:
                    problems.append(f"{pdo} transmission type {got_trans}, expected {co.PDO_TRANSMISSION_SYNC_EVERY}")
                if got_map != want_map:
                    problems.append(f"0x{count_e.index:04X} maps [{', '.join(f'0x{v:08X}' for v in got_map)}], "
                                    f"expected [{', '.join(f'0x{v:08X}' for v in want_map)}] "
                                    f"({' + '.join(e.name for e in layout)})")
        except _SdoProblem as exc:
            problems.append(str(exc))
        if problems:
            self.add(CheckId.PDO_MAPPING, Status.FAIL, ax, (
                f"after configure: {'; '.join(problems)}: the drive did not take the daemon's mapping (does it "
                "allow these objects in a PDO?)"), read=read)
            ax.blocked = "the PDO mapping is not the daemon's"
            return
        # live: one SYNC, one TPDO1
        seq0 = d.read().sequence
        t0 = self.now_ns()
        self.master.send_sync()
        ok = self.transport.receive_until(t0 + self.wait_ns, lambda: d.read().sequence != seq0)
        if not ok:
            self.add(CheckId.PDO_MAPPING, Status.FAIL, ax, (
                f"mapping as expected, but no TPDO1 (0x{d.tpdo1_cob:03X}) within {self.wait_ns / 1e6:.0f} ms of a "
                "SYNC: is the drive in NMT OPERATIONAL and consuming SYNC (0x1005)?"), read=read)
            ax.blocked = "no TPDO1 after SYNC"
            return
        dt_ms = (self.now_ns() - t0) / 1e6
        self.add(CheckId.PDO_MAPPING, Status.PASS, ax, (
            f"RPDO1 0x{d.rpdo1_cob:03X} = controlword + target torque, TPDO1 0x{d.tpdo1_cob:03X} = statusword + "
            f"position actual, both on every SYNC; a SYNC was answered in {dt_ms:.1f} ms"), read=read)

    def _heartbeats(self, axes: list[_Axis]) -> None:
        if not axes:
            return
        d = self.cfg.drives
        want = _ms(d.heartbeat_period_s)
        ok_axes = []
        for ax in axes:
            assert ax.node is not None
            try:
                got = _sdo_read(ax.node, co.OD_PRODUCER_HEARTBEAT_TIME)
            except _SdoProblem as exc:
                self.add(CheckId.HEARTBEAT, Status.FAIL, ax, str(exc))
                continue
            if got != want:
                self.add(CheckId.HEARTBEAT, Status.FAIL, ax, (
                    f"0x1017 reads {got} ms after configure wrote {want} ms (drives.heartbeat_period_s): the drive "
                    "does not keep its producer heartbeat time"), expected=want, read=got)
                continue
            ok_axes.append(ax)
        self.heartbeat_results(ok_axes, d.heartbeat_period_s)

    def _watchdog(self, ax: _Axis) -> None:
        self.checkpoint()
        assert ax.node is not None
        d = self.cfg.drives
        want = co.encode_consumer_heartbeat(self.master.node_id, _ms(d.master_heartbeat_timeout_s))
        try:
            got = _sdo_read(ax.node, co.OD_CONSUMER_HEARTBEAT_TIME_1)
        except _SdoProblem as exc:
            self.add(CheckId.WATCHDOG, Status.FAIL, ax, f"{exc}: without it a dead master leaves the drive enabled")
            return
        node, ms = co.decode_consumer_heartbeat(got)
        if got != want:
            self.add(CheckId.WATCHDOG, Status.FAIL, ax, (
                f"0x1016:1 = 0x{got:08X} (node {node}, {ms} ms), expected 0x{want:08X} (master node "
                f"{self.master.node_id}, {_ms(d.master_heartbeat_timeout_s)} ms, drives.master_heartbeat_timeout_s): "
                "the drive does not keep its consumer heartbeat"), expected=want, read=got)
            return
        self.add(CheckId.WATCHDOG, Status.PASS, ax, (
            f"0x1016:1 = 0x{got:08X}: the drive disables itself when master node {node} is silent for {ms} ms"),
            expected=want, read=got)

    # --- leaving ------------------------------------------------------------------------------------------
    def _leave(self) -> None:
        """Every drive disabled; configured nodes: consumer heartbeat off and PRE-OPERATIONAL (never raises)."""
        for ax in self.axes:
            ax.drive.disable()
        for ax in self.axes:
            if ax.touched and ax.node is not None:
                with contextlib.suppress(Exception):
                    self._reattach(ax)
                with contextlib.suppress(Exception):
                    _sdo_write(ax.node, co.OD_CONSUMER_HEARTBEAT_TIME_1, 0)
                with contextlib.suppress(Exception):
                    self.master.send_nmt(co.NmtCommand.ENTER_PRE_OPERATIONAL, ax.node_id)
        for ax in self.axes:
            if ax.node is not None:
                with contextlib.suppress(Exception):
                    ax.node.remove_network()
        with contextlib.suppress(Exception):
            self.transport.poll(4096)


# ---------------------------------------------------------------------------------------------
# ODrive CAN Simple
# ---------------------------------------------------------------------------------------------


class _OdriveChecker(_Checker):
    family = "odrive"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        configured = {a.node_id for a in self.axes}
        for n in range(od.NODE_ID_MIN, od.NODE_ID_MAX + 1):
            if n not in configured:
                self.transport.register(od.arbitration_id(n, od.CommandId.HEARTBEAT), self._heard_node(n))

    def drive(self, ax: _Axis) -> ODriveDrive:
        assert isinstance(ax.drive, ODriveDrive)
        return ax.drive

    def error_text(self, bits: int) -> str:
        """Axis_Error bits named as the configured firmware names them."""
        return odrive_error_text(bits, self.cfg.drives.odrive_firmware)

    def run(self) -> None:
        try:
            self._run()
        finally:
            for ax in self.axes:
                ax.drive.disable()
            with contextlib.suppress(Exception):
                self.transport.poll(4096)

    def _run(self) -> None:
        d = self.cfg.drives
        wait_s = min(NODE_WAIT_MAX_S, max(1.0, d.heartbeat_timeout_s, 3 * d.heartbeat_period_s))
        deadline = self.now_ns() + round(wait_s * 1e9)
        drives = [self.drive(ax) for ax in self.axes]
        for ax in self.axes:  # ask for a heartbeat now (a remote frame) rather than wait for the next one
            arb, dlc = od.encode_request(ax.node_id, od.CommandId.HEARTBEAT)
            self.transport.send(arb, b"", is_remote=True, dlc=dlc)
        self.transport.receive_until(deadline, lambda: all(dr.heartbeat is not None for dr in drives)
                                     or self.stopping())
        self.checkpoint()
        for ax in self.axes:
            hb = self.drive(ax).heartbeat
            if hb is None:
                self.add(CheckId.NODE, Status.FAIL, ax, (
                    f"no heartbeat (0x{od.arbitration_id(ax.node_id, od.CommandId.HEARTBEAT):03X}) within "
                    f"{wait_s:.1f} s: {self.unclaimed_hint(ax, set(self.heard))}"), expected=ax.node_id,
                    read=sorted(self.heard))
                ax.blocked = f"node {ax.node_id} does not answer"
                continue
            ax.present = True
            self.add(CheckId.NODE, Status.PASS, ax, (
                f"ODrive CAN Simple heartbeat: {hb.axis_state.name}, {hb.detail}; identity "
                "not read (no Get_Version in this codec)"), read={"axis_state": hb.axis_state.name})
            if hb.axis_error:
                self.add(CheckId.FAULT_STATE, Status.FAIL, ax, (
                    f"axis error {self.error_text(hb.axis_error)} in {hb.axis_state.name}: `run` refuses it: find "
                    "the cause, then `rmtc-hil run --clear-faults`"), read=hb.axis_error)
                ax.faulted = "the axis reports an error"
                ax.blocked = "the axis reports an error (configure refuses it)"
            else:
                self.add(CheckId.FAULT_STATE, Status.PASS, ax, "axis error none", read=0)
        for ax in self.axes:
            for c, why in ((CheckId.MODES, "CAN Simple has no mode list: configure sets TORQUE_CONTROL"),
                           (CheckId.RATED_TORQUE, "ODrive takes torque in N·m: no rated-torque scaling"),
                           (CheckId.POLARITY, "the encoder direction is not readable over CAN Simple: --pulse "
                                              "checks the sign")):
                self.skip(c, ax, why)
            if not ax.present:
                self.skip_blocked((CheckId.FAULT_STATE, CheckId.MID_STROKE), ax)
            elif ax.fine:
                self.mid_stroke(ax, *self._position(ax))
        for ax in self.axes:
            self._configure(ax)
            self.skip(CheckId.PDO_MAPPING, ax, "CAN Simple frames are fixed: no mapping")
        configured = [ax for ax in self.axes if ax.configured]
        if configured:
            self.heartbeat_results(configured, d.heartbeat_period_s)
        for ax in self.axes:
            if not ax.configured:
                self.skip_blocked((CheckId.HEARTBEAT, CheckId.WATCHDOG), ax)
            elif self.opts.direction is DirectionTest.PULSE:
                self._watchdog(ax)
            else:
                self.skip(CheckId.WATCHDOG, ax, "not readable over CAN Simple: --pulse tests it (the axis, armed at "
                          f"zero torque, must disarm itself within {WATCHDOG_WAIT_S:g} s of the commands stopping)")
        self.direction()

    def _position(self, ax: _Axis) -> tuple[float | None, str]:
        """The latest encoder estimate (asked for with a remote frame)."""
        d = self.drive(ax)
        seq0 = d.read().sequence
        arb, dlc = od.encode_request(ax.node_id, od.CommandId.GET_ENCODER_ESTIMATES)
        self.transport.send(arb, b"", is_remote=True, dlc=dlc)
        if self.transport.receive_until(self.now_ns() + self.wait_ns * 5, lambda: d.read().sequence != seq0):
            return d.read().position_m, ""
        return None, f"no Get_Encoder_Estimates within {self.wait_ns * 5 / 1e6:.0f} ms of a request"

    def _configure(self, ax: _Axis) -> None:
        if not self._start_up(ax):
            return
        self.add(CheckId.CONFIGURE, Status.PASS, ax, "TORQUE_CONTROL / PASSTHROUGH set, a clean heartbeat followed")

    def _watchdog(self, ax: _Axis) -> None:
        self.checkpoint()
        d = self.drive(ax)
        disarmed: od.AnyHeartbeat | None = None
        waited_s = 0.0
        try:
            d.enable(self.cfg.drives.enable_timeout_s)
            for _ in range(10):
                self.cycle({}, ax)  # zero torque: armed and fed
            t0 = self.now_ns()
            seq0 = d.heartbeat_seq

            def gone() -> bool:
                hb = d.heartbeat
                return (d.heartbeat_seq != seq0 and hb is not None
                        and (hb.axis_state is not od.AxisState.CLOSED_LOOP_CONTROL or bool(hb.axis_error)))

            if self.transport.receive_until(t0 + round(WATCHDOG_WAIT_S * 1e9), lambda: gone() or self.stopping()):
                self.checkpoint()
                disarmed = d.heartbeat
            waited_s = (self.now_ns() - t0) * 1e-9
        except (DriveError, ProtocolError) as exc:
            self.add(CheckId.WATCHDOG, Status.FAIL, ax, f"could not arm the axis for the watchdog test: {exc}")
            return
        finally:
            d.disable()
            if d.state is DriveState.FAULT:
                with contextlib.suppress(DriveError, ProtocolError):
                    d.clear_fault(self.cfg.drives.enable_timeout_s)
            d.disable()
        if disarmed is None:
            self.add(CheckId.WATCHDOG, Status.FAIL, ax, (
                f"the axis stayed in CLOSED_LOOP_CONTROL {WATCHDOG_WAIT_S:g} s without a command: without the "
                "watchdog a dead master leaves it armed: set axis.config.enable_watchdog = True and "
                "axis.config.watchdog_timeout to a few cycles (odrivetool)"))
        elif disarmed.axis_error & od.OdriveError.WATCHDOG_TIMER_EXPIRED:
            self.add(CheckId.WATCHDOG, Status.PASS, ax, (
                f"the axis disarmed itself within {waited_s * 1e3:.0f} ms of the commands stopping "
                "(WATCHDOG_TIMER_EXPIRED; cleared again)"), read=disarmed.axis_error)
        else:
            self.add(CheckId.WATCHDOG, Status.WARN, ax, (
                f"the axis left closed loop {waited_s * 1e3:.0f} ms after the commands stopped, but with "
                f"{self.error_text(disarmed.axis_error) if disarmed.axis_error else 'no error'} in "
                f"{disarmed.axis_state.name}, not WATCHDOG_TIMER_EXPIRED"), read=disarmed.axis_error)


"""The daemon's configuration (``rmtc-hil run``, ``demo``, ``bench``): one YAML file, every section
validated into frozen dataclasses at start-up.

    drives:    DrivesConfig        bus, protocol, axes (coarse [, fine]), supervision times
    control:   ControlConfig       the law: nominal models, gains, fine range, NMC, planning
    loop / rt / safety / ctl:      rmtc_hil.config.daemon
    telemetry: TelemetryConfig     recording / viewer
    emulator:  EmulatorConfig      optional: an in-process emulator on the same bus (demo, bench, tests)
    script:    ScriptConfig        optional: moves to run at start (demo, bench)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rmtc_hil.config.daemon import CtlConfig, LoopConfig, RtConfig, SafetyConfig
from rmtc_hil.config.drives import BusOverride, DrivesConfig, Interface, rebase
from rmtc_hil.config.emulator import EmulatorConfig, family_timing
from rmtc_hil.config.loader import build, field_, read_yaml
from rmtc_hil.config.resources import packaged_config
from rmtc_hil.core.controllers import ControllerGains, ControllerKind
from rmtc_hil.core.design import GainDesign
from rmtc_hil.core.dual import FineStageGains, NmcGains
from rmtc_hil.core.plant import Nominal
from rmtc_hil.core.protocol.scaling import DriveFamily
from rmtc_hil.core.timing import DriveTiming, TimingPreset, resolve
from rmtc_hil.errors import ConfigError

__all__ = ["ControlConfig", "FineControl", "GainDesign", "ScriptConfig", "SystemConfig", "TelemetryConfig",
           "load_system", "packaged_config", "refuse_virtual_without_emulator"]


@dataclass(frozen=True)
class FineControl:
    """The fine stage's law (eqs 28–29 range limit) and its nominal model."""

    nominal: Nominal = field(default_factory=lambda: Nominal(10.0, 50.0))
    gains: FineStageGains = field(default_factory=FineStageGains)
    range_m: float = field_(0.5e-3, gt=0.0, doc="R: the fine stage's travel is ±R")


@dataclass(frozen=True)
class ControlConfig:
    """The control law. ``kind`` is the coarse stage's law (the whole law for a single stage)."""

    kind: ControllerKind = ControllerKind.RMTC_FF
    nominal: Nominal = field(default_factory=Nominal)
    gains: ControllerGains = field(default_factory=ControllerGains)
    fine: FineControl | None = None  #: null = single stage
    nmc: NmcGains = field(default_factory=NmcGains)
    u_plan_v: float = field_(1.0, gt=0.0, doc="|u| the minimum-time plan uses (margin below u_max_v)")
    plan_coulomb_v: float = field_(0.0, ge=0.0, doc="Coulomb friction [V] for Remark 1 planning (0 = none)")
    #: the drives' timing the law is designed for; null = the drive family's real preset
    #: (cia402-sync / odrive-async), ``ideal`` = the paper's zero-delay idealisation
    drive_timing: TimingPreset | None = None
    timing: DriveTiming | None = None  #: a custom drive timing instead of the preset
    input_delay_samples: int | None = field_(
        None, ge=0, le=10,
        doc="whole periods between computing a command and the drive applying it; null = the timing's own "
        "(cia402-sync: 1, odrive-async: 0)",
    )
    #: ``given``: the gains as written (default: the paper's); ``rule``: derived at start-up by the
    #: design rule (rmtc_hil.core.design) from the nominal models, the timing and noise_std_m
    design: GainDesign = GainDesign.GIVEN
    noise_std_m: float = field_(1e-6, ge=0.0, le=1e-3, doc="encoder noise σ the design rule budgets for")
    settle_band_m: float = field_(10e-6, gt=0.0)
    settle_dwell_s: float = field_(5e-3, ge=0.0)
    settle_timeout_s: float = field_(1.0, gt=0.0)

    def resolved_timing(self, family: DriveFamily) -> DriveTiming:
        """The timing the law is designed for (custom, the preset, or the family's), with the
        whole-period delay of ``input_delay_samples`` when given."""
        return resolve(self.timing, self.drive_timing, family_timing(family), self.input_delay_samples)

    def _validate(self) -> None:
        if self.kind.is_ptos:
            raise ValueError(f"kind: the daemon tracks trajectories; {self.kind.value} is a regulator (use simulate)")
        if self.plan_coulomb_v >= self.u_plan_v:
            raise ValueError(f"plan_coulomb_v: {self.plan_coulomb_v} must be below u_plan_v ({self.u_plan_v})")


@dataclass(frozen=True)
class TelemetryConfig:
    rrd: str | None = None  #: record to this .rrd file
    viewer: bool = False  #: spawn a local viewer
    connect: str | None = None  #: stream to a running viewer (loopback address)


@dataclass(frozen=True)
class ScriptConfig:
    """Moves queued at start (end-point targets, m); ``repeat`` times; the run ends when all are done."""

    moves_m: tuple[float, ...] = ()
    repeat: int = field_(1, ge=1)
    duration_s: float | None = field_(None, gt=0.0, doc="stop after this long even if moves remain")
    random_moves: int = field_(0, ge=0, doc="extra random moves (seeded) within random_range_m")
    random_range_m: tuple[float, float] = (-0.05, 0.05)
    seed: int = field_(0, ge=0)
    loop: bool = field_(False, doc="queue the moves again each time they are done, until the duration or a stop")


@dataclass(frozen=True)
class SystemConfig:
    drives: DrivesConfig
    control: ControlConfig = field(default_factory=ControlConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    rt: RtConfig = field(default_factory=RtConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    ctl: CtlConfig = field(default_factory=CtlConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    emulator: EmulatorConfig | None = None
    script: ScriptConfig = field(default_factory=ScriptConfig)
    name: str = ""

    def __post_init__(self) -> None:
        # One period: loop.period_s. The drives' SYNC / command period and the in-process emulator's
        # are derived from it here (load_system refuses them as keys of a daemon config).
        period = self.loop.period_s
        if self.drives.cycle_period_s != period:
            object.__setattr__(self, "drives", dataclasses.replace(self.drives, cycle_period_s=period))
        if self.emulator is not None and self.emulator.period_s != period:
            object.__setattr__(self, "emulator", dataclasses.replace(self.emulator, period_s=period))

    @property
    def dual(self) -> bool:
        return self.control.fine is not None

    def _check_limits_nest(self) -> None:
        """Each limit is one key per stage, in safety: the supervisor clamps with it, the law
        saturates at it or below, the minimum-time plan below the law, and a drive-side software
        limit (CiA 402 0x607D) is a second line outside it. The viewer draws the supervisor's."""
        c, s = self.control, self.safety
        if c.gains.u_max_v > s.coarse.u_max_v:
            raise ValueError(f"control: gains.u_max_v {c.gains.u_max_v} V is above the supervisor's clamp "
                             f"safety.coarse.u_max_v {s.coarse.u_max_v} V: the law must saturate at it or below")
        if c.u_plan_v > c.gains.u_max_v:
            raise ValueError(f"control: u_plan_v {c.u_plan_v} V is above gains.u_max_v {c.gains.u_max_v} V: the "
                             "minimum-time plan must leave the feedback a margin")
        if c.fine is not None and s.fine is not None and c.fine.gains.u_max_v > s.fine.u_max_v:
            raise ValueError(f"control: fine.gains.u_max_v {c.fine.gains.u_max_v} V is above the supervisor's "
                             f"clamp safety.fine.u_max_v {s.fine.u_max_v} V: the law must saturate at it or below")
        ranges = [(s.coarse.min_position_m, s.coarse.max_position_m)]
        if self.dual and s.fine is not None:
            ranges.append((-s.fine.range_m, s.fine.range_m))
        for i, (axis, (lo, hi)) in enumerate(zip(self.drives.axes, ranges, strict=False)):
            soft = axis.software_limits_m
            if soft is not None and not (soft[0] <= lo and hi <= soft[1]):
                raise ValueError(f"drives: axes[{i}].software_limits_m {list(soft)} must contain the supervisor's "
                                 f"range [{lo}, {hi}] m (safety.{'coarse' if i == 0 else 'fine'}): the drive's own "
                                 "limit is a second line outside it, not a tighter one")

    def _validate(self) -> None:
        names = [a.name for a in self.drives.axes]
        want = ["coarse", "fine"] if self.dual else ["coarse"]
        if names != want:
            raise ValueError(f"drives: axes must be named {want} in that order for this control law, got {names}")
        if self.dual and self.safety.fine is None:
            raise ValueError("safety: a dual-stage law needs safety.fine (the fine range R and limits)")
        if not self.dual and self.safety.fine is not None:
            raise ValueError("safety: safety.fine is set but control.fine is not (single stage)")
        fine_ctl, fine_safety = self.control.fine, self.safety.fine
        if fine_ctl is not None and fine_safety is not None and fine_safety.range_m > fine_ctl.range_m:
            raise ValueError(
                f"safety: fine.range_m {fine_safety.range_m} exceeds control.fine.range_m {fine_ctl.range_m}"
            )
        try:
            self.control.resolved_timing(self.drives.protocol.family).validate_for(self.loop.period_s)
        except ValueError as exc:
            raise ValueError(f"control: timing.{exc}") from None
        emu = self.emulator
        if (emu is not None and emu.family is DriveFamily.ODRIVE and self.drives.protocol.family is DriveFamily.ODRIVE
                and emu.odrive.firmware is not self.drives.odrive_firmware):
            raise ValueError(
                f"emulator: odrive.firmware {emu.odrive.firmware.value!r} differs from drives.odrive_firmware "
                f"{self.drives.odrive_firmware.value!r} (the daemon would misread the emulated axes' heartbeats)"
            )
        self._check_limits_nest()
        # a scripted move outside the limits is an error here, not a move silently dropped at run time
        lo, hi = self.safety.coarse.min_position_m, self.safety.coarse.max_position_m
        for i, x in enumerate(self.script.moves_m):
            if not (math.isfinite(x) and lo <= x <= hi):
                raise ValueError(f"script: moves_m[{i}] = {x!r} m is outside the coarse limits [{lo}, {hi}] m "
                                 "(safety.coarse.min_position_m / max_position_m)")
        rlo, rhi = self.script.random_range_m
        if self.script.random_moves and not (lo <= rlo < rhi <= hi):
            raise ValueError(f"script: random_range_m [{rlo}, {rhi}] m must be an interval inside the coarse limits "
                             f"[{lo}, {hi}] m")


def _check_drive_torque(cfg: SystemConfig, file: str) -> None:
    """The supervisor's |u| clamp must be a torque the drive can apply: else the drive clamps again,
    silently, and the law's observers are told a command that never reached the motor."""
    sup = [cfg.safety.coarse.u_max_v] + ([cfg.safety.fine.u_max_v] if cfg.dual and cfg.safety.fine else [])
    for i, (axis, u_max) in enumerate(zip(cfg.drives.axes, sup, strict=False)):
        s = cfg.drives.axis_scaling(axis)
        torque = u_max * s.torque_nm_per_v
        if torque > s.max_torque_nm * (1 + 1e-9):
            stage = "coarse" if i == 0 else "fine"
            raise ConfigError(
                f"{u_max} V is {torque:.4g} N·m at torque_nm_per_v {s.torque_nm_per_v}, above the drive's "
                f"max_torque_nm {s.max_torque_nm} N·m (axis {axis.name}): lower it, or raise the axis's max "
                "torque (scaling table / drives.axes[].max_torque_nm)", file=file, key=f"safety.{stage}.u_max_v")


def load_system(path: str | Path, bus: BusOverride | None = None) -> SystemConfig:
    """Read and validate a daemon config file (errors name the file and the key), and settle its bus:
    ``bus`` (the command line) over ``drives.interface/channel/bitrate`` over python-can's own config.

    Relative paths of input files in it (``drives.scaling_file``, ``drives.eds_file``, and in an
    ``emulator:`` section ``scaling_table`` and ``cia402.eds``) are resolved against the folder of
    the file, not the current directory, and the drives' scaling table and EDS are read here."""
    data = read_yaml(path)
    _refuse_derived_keys(data, path)
    cfg = build(SystemConfig, data, file=str(path))
    base = Path(path).resolve().parent
    try:
        drives = cfg.drives.with_bus(bus)
    except ConfigError as exc:
        raise ConfigError(str(exc), file=str(path)) from None
    cfg = dataclasses.replace(cfg, drives=drives.with_base_dir(base))
    if cfg.emulator is not None:
        emu = cfg.emulator
        cfg = dataclasses.replace(cfg, emulator=dataclasses.replace(
            emu, scaling_table=rebase(emu.scaling_table, base),
            cia402=dataclasses.replace(emu.cia402, eds=rebase(emu.cia402.eds, base))))
    cfg.drives.check_files(str(path))
    _check_drive_torque(cfg, str(path))
    return cfg


#: keys a daemon config must not set: each is derived from one other key
DERIVED_KEYS = {
    ("drives", "cycle_period_s"): "the control period is loop.period_s alone: the drives' SYNC/command period "
                                  "follows it",
    ("emulator", "period_s"): "the control period is loop.period_s alone: the in-process emulator follows it",
    ("emulator", "bus"): "the in-process emulator answers on the drives' bus (drives.interface/channel)",
}


def _refuse_derived_keys(data: Any, path: str | Path) -> None:
    if not isinstance(data, dict):
        return  # build() names the problem
    for (section, key), why in DERIVED_KEYS.items():
        sec = data.get(section)
        if isinstance(sec, dict) and key in sec:
            raise ConfigError(f"{why}; remove this key", file=str(path), key=f"{section}.{key}")


def refuse_virtual_without_emulator(cfg: SystemConfig, command: str) -> None:
    """``run``/``identify`` on real drives: a virtual bus with no emulator on it has no drives, so the
    first SDO would time out with "node 1 did not answer" and send the user off to check wiring."""
    if cfg.drives.bus.interface is Interface.VIRTUAL and cfg.emulator is None:
        raise ConfigError(
            f"{command}: the bus is python-can's in-process 'virtual' bus and this config has no emulator: section, "
            "so no drive can answer on it. For real drives set drives.interface: socketcan and drives.channel: can0 "
            "(or pass --interface socketcan --channel can0); to emulate the stages, add an emulator: section "
            "(see the packaged config demo) or run `rmtc-hil emulate` on a vcan channel", key="drives.interface")



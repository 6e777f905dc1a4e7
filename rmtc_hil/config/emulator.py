"""Configuration of the plant emulator (``rmtc-hil emulate CONFIG``, and in-process in demo/bench).

YAML -> frozen dataclasses through :func:`rmtc_hil.config.loader.load` (unknown keys are errors)::

    family: cia402              # or odrive
    period_s: 0.001             # plant period: one lockstep cycle, the realtime encoder period
    clock: lockstep             # or realtime
    seed: 0                     # encoder noise + random frame loss
    bus: {interface: virtual, channel: rmtc}
    coupled: false              # two stages: fine stage rides on the coarse one (DualStagePlant, eq. 24)
    stages:
      - name: coarse
        node_id: 1
        plant: {a: 10.0, b: 5.0, coulomb_pos_v: 0.1, coulomb_neg_v: 0.1}
        scaling: coarse         # an axis of drivers/<family>/scaling.yaml, or an inline AxisScaling mapping
        noise_std_m: 1.0e-6
        travel_limits_m: null   # hard stops [lo, hi] (the fine stage's ±R)
        polarity_reversed: false  # true: + torque moves the stage − (a miswired rig, for `check --pulse`)
    cia402: {...}               # Cia402Options
    odrive: {...}               # OdriveOptions
    faults: [...]               # FaultSpec schedule

Times in the fault schedule are emulator time: in LOCKSTEP ``cycle · period_s`` (deterministic), in
REALTIME the monotonic time since the emulator started.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from pathlib import Path

from rmtc_hil.config.loader import check_named_nodes, field_, load
from rmtc_hil.config.scaling import default_scaling_path, load_scaling
from rmtc_hil.core.params import check
from rmtc_hil.core.plant import StageParams
from rmtc_hil.core.protocol.odrive import OdriveFirmware, firmware_spec
from rmtc_hil.core.protocol.scaling import AxisScaling, DriveFamily, ScalingTable
from rmtc_hil.core.timing import DriveTiming, TimingPreset, resolve
from rmtc_hil.errors import ConfigError


def family_timing(family: DriveFamily) -> TimingPreset:
    """The timing a real drive of ``family`` has: the emulator's and the daemon's default."""
    return TimingPreset.CIA402_SYNC if family is DriveFamily.CIA402 else TimingPreset.ODRIVE_ASYNC

__all__ = [
    "BusOptions",
    "Cia402Options",
    "ClockMode",
    "EmulatorConfig",
    "FaultDirection",
    "FaultKind",
    "FaultSpec",
    "OdriveCycle",
    "OdriveOptions",
    "StageConfig",
    "family_timing",
    "load_emulator_config",
]


class ClockMode(enum.Enum):
    """How the emulated plants advance.

    LOCKSTEP: exactly one ``period_s`` per SYNC (CiA 402) or per command cycle (ODrive, see
    :class:`OdriveCycle`), independent of wall time, so a run is deterministic.
    REALTIME: by elapsed monotonic time; ODrive encoder estimates at ``odrive.encoder_period_s``.
    """

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class OdriveCycle(enum.Enum):
    """What closes an ODrive lockstep cycle.

    ALL_AXES: the cycle completes when every emulated axis has received a Set_Input_Torque since
    the previous cycle; an axis that receives a second one first, or the first axis while others
    are pending (masters write the axes in stage order), closes the cycle early (axes that got none
    hold their previous torque), so a master that commands only some axes never stalls it and a
    command left over from start-up cannot shift the pairing by one cycle.
    PER_FRAME: every Set_Input_Torque frame closes a cycle (meant for one axis).
    """

    ALL_AXES = "all_axes"
    PER_FRAME = "per_frame"


class FaultKind(enum.Enum):
    DROP = "drop"  #: drop cyclic frames (with ``probability``, within the window)
    DELAY = "delay"  #: hold cyclic frames for ``delay_cycles`` cycles
    DRIVE_FAULT = "drive_fault"  #: EMCY + FAULT (CiA 402) / axis error + IDLE (ODrive)
    LOST_HEARTBEAT = "lost_heartbeat"  #: the drive stops sending heartbeats (within the window)
    ENCODER_GLITCH = "encoder_glitch"  #: one sample offset by ``glitch_m``
    TORQUE_LIMIT = "torque_limit"  #: clamp the applied torque to ±``torque_limit_nm`` (within the window)


class FaultDirection(enum.Enum):
    TX = "tx"  #: frames the emulated drive sends (TPDO1 / encoder estimates)
    RX = "rx"  #: frames it receives (RPDO1 / Set_Input_Torque)
    BOTH = "both"


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault. Start at ``at_s`` or ``at_cycle`` (exactly one); a window lasts
    ``duration_s`` (None = to the end of the run). ``stage`` None = every stage."""

    kind: FaultKind
    at_s: float | None = field_(None, ge=0)
    at_cycle: int | None = field_(None, ge=0)
    duration_s: float | None = field_(None, gt=0)
    stage: str | None = None
    probability: float = field_(1.0, ge=0, le=1, doc="DROP: chance that each frame is dropped")
    direction: FaultDirection = FaultDirection.TX
    delay_cycles: int = field_(1, ge=1, doc="DELAY: cycles a frame is held")
    error_code: int | None = field_(None, ge=0, le=0xFFFFFFFF,
                                    doc="DRIVE_FAULT: EMCY code (CiA 402, default 0x5000) / axis error bits (ODrive)")
    error_register: int = field_(0x01, ge=0, le=0xFF, doc="DRIVE_FAULT: CiA 402 error register (0x1001)")
    glitch_m: float = 0.0
    torque_limit_nm: float = field_(0.0, ge=0)

    def _validate(self) -> None:
        if (self.at_s is None) == (self.at_cycle is None):
            raise ValueError("at_s: give exactly one of at_s and at_cycle")


@dataclass(frozen=True)
class StageConfig:
    """One emulated stage = one drive (node) moving one plant."""

    name: str
    node_id: int  #: CiA 402: 1..127, ODrive: 0..63 (checked by EmulatorConfig)
    plant: StageParams
    scaling: AxisScaling | str | None = None  #: None = the axis named like the stage in the family's table
    initial_position_m: float = 0.0
    noise_std_m: float = field_(0.0, ge=0)
    quantise: bool = True  #: round the encoder sample to one count of the scaling
    travel_limits_m: tuple[float, float] | None = None  #: inelastic hard stops [lo, hi]
    #: a misconfigured rig: the drive's torque and its encoder disagree in sign (motor or encoder wired the
    #: other way round), so a + torque moves the reported position −; what ``rmtc-hil check --pulse`` finds
    polarity_reversed: bool = False

    def _validate(self) -> None:
        check_stage_name(self.name)
        if self.travel_limits_m is not None:
            lo, hi = self.travel_limits_m
            check(lo < hi, "travel_limits_m", f"expected [low, high] with low < high, got [{lo}, {hi}]")
            check(lo <= self.initial_position_m <= hi, "initial_position_m",
                  f"{self.initial_position_m} outside travel_limits_m")


_NAME = __import__("re").compile(r"[A-Za-z0-9_-]{1,32}")


def check_stage_name(name: str) -> None:
    """A stage's name goes into telemetry paths and messages: 1 to 32 of A-Z a-z 0-9 _ -."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"name: expected 1 to 32 letters, digits, _ or -, got {name[:40]!r}")


@dataclass(frozen=True)
class BusOptions:
    interface: str = "virtual"
    channel: str = "rmtc"
    bitrate: int = field_(1_000_000, gt=0)

    def _validate(self) -> None:
        from rmtc_hil.config.drives import Interface

        allowed = [i.value for i in Interface]  # the daemon's: never udp_multicast (not loopback-only)
        if self.interface not in allowed:
            raise ValueError(f"interface: expected one of {', '.join(allowed)}, got {self.interface[:40]!r}")
        if not self.channel.strip():
            raise ValueError("channel: expected a CAN channel name (vcan0, can0, …), got an empty one")


@dataclass(frozen=True)
class Cia402Options:
    """CiA 402 nodes: EDS, heartbeat defaults (0x1017/0x1016 before any SDO write), master id."""

    eds: str | None = None  #: default drivers/cia402/rmtc_cst_drive.eds
    producer_heartbeat_ms: int | None = field_(None, ge=0, le=0xFFFF)  #: None = the EDS default of 0x1017
    consumer_heartbeat_ms: int = field_(0, ge=0, le=0xFFFF)  #: 0 = off until the master writes 0x1016
    master_node_id: int = field_(127, ge=1, le=127)  #: whose heartbeat 0x1016 watches by default
    sdo_thread: bool = True  #: serve SDO from a canopen Notifier thread (False: from service())


@dataclass(frozen=True)
class OdriveOptions:
    """The emulated ODrive axes. ``firmware``: which CAN Simple they speak ("0.5": ODrive v3.x boards,
    firmware 0.5.6; "0.6": Pro / S1 / Micro), see :mod:`rmtc_hil.core.protocol.odrive`."""

    heartbeat_period_s: float = field_(0.1, gt=0)
    encoder_period_s: float = field_(0.001, gt=0)  #: REALTIME only; LOCKSTEP sends once per cycle
    watchdog_timeout_s: float = field_(0.0, ge=0)  #: 0 = watchdog disabled
    cycle: OdriveCycle = OdriveCycle.ALL_AXES
    #: DRIVE_FAULT default: null = the firmware's gate-driver fault (0.6.x DRV_FAULT 0x20; 0.5.x
    #: MOTOR_FAILED 0x40 with motor.error DRV_FAULT)
    axis_error_on_fault: int | None = field_(None, ge=1, le=0xFFFFFFFF)
    firmware: OdriveFirmware = OdriveFirmware.V0_6

    @property
    def fault_axis_error(self) -> int:
        """The Axis_Error bits a DRIVE_FAULT without error_code raises."""
        if self.axis_error_on_fault is not None:
            return self.axis_error_on_fault
        return firmware_spec(self.firmware).drive_fault_error


@dataclass(frozen=True)
class EmulatorConfig:
    family: DriveFamily
    stages: tuple[StageConfig, ...]
    period_s: float = field_(0.001, gt=0, le=1.0)
    clock: ClockMode = ClockMode.LOCKSTEP
    seed: int = field_(0, ge=0)
    coupled: bool = False
    scaling_table: str | None = None  #: default drivers/<family>/scaling.yaml
    bus: BusOptions = field(default_factory=BusOptions)
    cia402: Cia402Options = field(default_factory=Cia402Options)
    odrive: OdriveOptions = field(default_factory=OdriveOptions)
    faults: tuple[FaultSpec, ...] = ()
    #: the drives' timing; None = the family's real preset (cia402-sync / odrive-async); ``ideal`` =
    #: zero-delay lockstep (the offline simulator's idealisation, for equivalence tests)
    drive_timing: TimingPreset | None = None
    timing: DriveTiming | None = None  #: a custom timing instead of the preset

    @property
    def resolved_timing(self) -> DriveTiming:
        """The timing every emulated drive applies (custom, preset, or the family's real preset)."""
        return resolve(self.timing, self.drive_timing, family_timing(self.family))

    def _validate(self) -> None:
        try:
            self.resolved_timing.validate_for(self.period_s)
        except ValueError as exc:
            raise ValueError(f"timing.{exc}") from None
        names, ids = check_named_nodes("stages", "stage", self.stages)
        lo = 1 if self.family is DriveFamily.CIA402 else 0
        hi = 127 if self.family is DriveFamily.CIA402 else 63
        for i, s in enumerate(self.stages):
            if not lo <= s.node_id <= hi:
                raise ValueError(f"stages[{i}].node_id: {self.family.value} node ids are {lo}..{hi}, got {s.node_id}")
        if self.family is DriveFamily.CIA402 and self.cia402.master_node_id in ids:
            raise ValueError(f"cia402.master_node_id: {self.cia402.master_node_id} is also a stage's node id")
        if self.coupled and len(self.stages) != 2:
            raise ValueError("coupled: needs exactly two stages (coarse first, fine second)")
        for i, fault in enumerate(self.faults):
            if fault.stage is not None and fault.stage not in names:
                raise ValueError(f"faults[{i}].stage: unknown stage {fault.stage!r}; stages are {names}")

    def stage_index(self, name: str) -> int:
        for i, s in enumerate(self.stages):
            if s.name == name:
                return i
        raise KeyError(name)

    def resolve_scaling(self, base_dir: Path | None = None) -> tuple[AxisScaling, ...]:
        """The AxisScaling of every stage (inline, or looked up in the scaling table)."""
        table: ScalingTable | None = None
        out = []
        for i, s in enumerate(self.stages):
            if isinstance(s.scaling, AxisScaling):
                out.append(s.scaling)
                continue
            if table is None:
                path = self._table_path(base_dir)
                table = load_scaling(path)
                if table.family is not self.family:
                    raise ConfigError(f"scaling table {path} is for {table.family.value}, not {self.family.value}",
                                      key="scaling_table")
            axis = s.name if s.scaling is None else s.scaling
            if axis not in table.axes:
                raise ConfigError(f"no axis {axis!r} in the scaling table; have {', '.join(sorted(table.axes))}",
                                  key=f"stages[{i}].scaling")
            out.append(table.axes[axis])
        return tuple(out)

    def _table_path(self, base_dir: Path | None) -> Path:
        if self.scaling_table is None:
            return default_scaling_path(self.family)
        p = Path(self.scaling_table)
        if not p.is_absolute() and base_dir is not None and not p.exists():
            p = base_dir / p
        return p


def load_emulator_config(path: str | Path) -> tuple[EmulatorConfig, tuple[AxisScaling, ...]]:
    """Load an emulator config and resolve every stage's scaling (ConfigError names file and key).
    A relative ``scaling_table`` or ``cia402.eds`` names a file beside the config (not in the
    current directory)."""
    from rmtc_hil.config.drives import rebase

    cfg = load(EmulatorConfig, path)
    base = Path(path).resolve().parent
    cfg = dataclasses.replace(cfg, scaling_table=rebase(cfg.scaling_table, base),
                              cia402=dataclasses.replace(cfg.cia402, eds=rebase(cfg.cia402.eds, base)))
    try:
        scaling = cfg.resolve_scaling(base)
    except ConfigError as exc:
        if exc.file is None:
            raise ConfigError(str(exc), file=str(path)) from None
        raise
    return cfg, scaling

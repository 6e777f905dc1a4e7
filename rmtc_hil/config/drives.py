"""The ``drives:`` config section: bus, protocol, per-axis node ids, scaling, supervision times.

Example (YAML)::

    drives:
      interface: socketcan        # or virtual; unset: --interface, else python-can's own config
      channel: vcan0              # unset: --channel, else python-can's own config
      bitrate: 1000000            # unset: --bitrate, else 1 Mbit/s
      protocol: cia402            # or odrive
      odrive_firmware: "0.6"      # odrive only: "0.5" (ODrive v3.x boards, fw 0.5.6) or "0.6" (Pro/S1/Micro)
      scaling_file: null          # default drivers/<protocol>/scaling.yaml; relative: to this file's folder
      axes:
        - {name: coarse, node_id: 1}
        - {name: fine, node_id: 2, max_torque_nm: 1.0, software_limits_m: [-0.001, 0.001]}

Times are seconds; the CiA 402 objects get milliseconds / microseconds (rounded) at configure time.

Which bus. The command line's ``--interface``/``--channel``/``--bitrate`` win over the YAML keys,
which win over python-can's own configuration (the ``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE`` and ``CAN_CONFIG`` environment variables, then ``~/can.conf``, ``/etc/can.conf``,
``~/.can``, ``~/.canrc``; consulted only if the interface or the channel is still unset).
:meth:`DrivesConfig.with_bus` applies that order once, at start-up; :attr:`DrivesConfig.bus` is the
result. A bus that none of them names is an error, never a silent
in-process bus.

A relative ``scaling_file`` or ``eds_file`` names a file beside the config it is written in (not the
current directory): :meth:`DrivesConfig.with_base_dir` resolves them when the config is loaded
(:func:`rmtc_hil.config.system.load_system`), and :meth:`DrivesConfig.check_files` reads them there, so a
missing or bad file is an error naming the config file and the key before any bus is opened.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from rmtc_hil.config.loader import check_named_nodes, field_
from rmtc_hil.config.scaling import default_scaling_path, load_scaling
from rmtc_hil.core.protocol.odrive import OdriveFirmware
from rmtc_hil.core.protocol.scaling import AxisScaling, DriveFamily, ScalingTable
from rmtc_hil.errors import ConfigError


class Interface(Enum):
    """python-can interfaces we support (never udp_multicast: it leaves the host)."""

    SOCKETCAN = "socketcan"
    VIRTUAL = "virtual"


DEFAULT_BITRATE = 1_000_000  #: bit/s when nothing names one (used for bus-load figures and the socketcan check)
DEFAULT_VIRTUAL_CHANNEL = "rmtc"
MAX_CHANNEL_CHARS = 128  #: socketcan names are at most 15 (IFNAMSIZ); virtual bus names are free-form


@dataclass(frozen=True)
class BusSpec:
    """The bus a command opens: every value settled (see :meth:`DrivesConfig.with_bus`)."""

    interface: Interface
    channel: str
    bitrate: int

    def describe(self) -> str:
        return f"{self.interface.value}:{self.channel} at {self.bitrate} bit/s"


@dataclass(frozen=True)
class BusOverride:
    """The command line's ``--interface``/``--channel``/``--bitrate`` (None: not given)."""

    interface: Interface | None = None
    channel: str | None = None
    bitrate: int | None = None


def check_channel(channel: str) -> None:
    """A CAN channel name: a network interface name or a virtual bus name, short and printable."""
    if not channel.strip() or len(channel) > MAX_CHANNEL_CHARS or not channel.isprintable() or "/" in channel:
        raise ValueError(f"channel: expected a CAN channel name (can0, vcan0, ...) of at most {MAX_CHANNEL_CHARS} "
                         f"printable characters without '/', got {channel[:40]!r}")


def python_can_defaults() -> Mapping[str, Any]:
    """python-can's own configuration (environment, then its config files), as python-can reads it."""
    import can

    try:
        return dict(can.util.load_config())
    except Exception as exc:  # a malformed ~/.canrc, CAN_CONFIG that is not JSON, an unknown interface, ...
        raise ConfigError(f"python-can's configuration (CAN_INTERFACE / CAN_CONFIG / ~/.canrc) is unusable: "
                          f"{str(exc)[:200]}") from None


def _interface_from_python_can(value: Any) -> Interface:
    try:
        return Interface(str(value))
    except ValueError:
        allowed = ", ".join(i.value for i in Interface)
        raise ConfigError(f"python-can's configuration names interface {str(value)[:40]!r}; rmtc-hil drives {allowed} "
                          "(USB adapters such as PCAN or Kvaser work through their SocketCAN drivers on Linux)",
                          key="drives.interface") from None


def _bitrate_from_python_can(value: Any) -> int:
    try:
        v = int(value)
    except (TypeError, ValueError):
        v = 0
    if not 0 < v <= 8_000_000:
        raise ConfigError(f"python-can's configuration gives bitrate {str(value)[:40]!r}; expected bit/s in "
                          "(0, 8000000]", key="drives.bitrate")
    return v


class DriveProtocol(Enum):
    CIA402 = "cia402"
    ODRIVE = "odrive"

    @property
    def family(self) -> DriveFamily:
        return DriveFamily(self.value)


@dataclass(frozen=True)
class AxisDriveConfig:
    """One axis: which drive node moves it and how its units scale."""

    name: str = field_(doc="axis name, e.g. coarse / fine; also the scaling table key by default")
    node_id: int = field_(ge=0, le=127, doc="CANopen node id 1..127 or ODrive node id 0..63")
    scaling_axis: str | None = field_(None, doc="key in the scaling table (default: name)")
    scaling: AxisScaling | None = field_(None, doc="inline scaling (instead of the scaling file)")  # noqa: RUF009
    max_torque_nm: float | None = field_(None, gt=0, doc="torque limit; at most the scaling's max_torque_nm")
    software_limits_m: tuple[float, float] | None = field_(None, doc="CiA 402 0x607D (min, max) position, m")

    def _validate(self) -> None:
        from rmtc_hil.config.emulator import check_stage_name

        check_stage_name(self.name)
        if self.scaling is not None and self.scaling_axis is not None:
            raise ValueError("scaling_axis: give either scaling_axis or an inline scaling, not both")
        if self.software_limits_m is not None and not self.software_limits_m[0] < self.software_limits_m[1]:
            raise ValueError(f"software_limits_m: {self.software_limits_m} is not (min, max) with min < max")
        s = self.scaling
        if self.max_torque_nm is not None and s is not None and self.max_torque_nm > s.max_torque_nm:
            raise ValueError(f"max_torque_nm: {self.max_torque_nm} exceeds the scaling's {s.max_torque_nm}")


@dataclass(frozen=True)
class DrivesConfig:
    protocol: DriveProtocol = field_(doc="cia402 (CANopen CST, mode 10) or odrive (CAN Simple)")  # noqa: RUF009
    axes: tuple[AxisDriveConfig, ...] = field_(doc="one entry per axis, in control order")
    interface: Interface | None = field_(None, doc="socketcan or virtual (never udp_multicast); unset: "  # noqa: RUF009
                                                  "--interface, else python-can's config")
    channel: str | None = field_(None, doc="vcan0 / can0, or a virtual channel name; unset: --channel, else "
                                           "python-can's config (virtual: 'rmtc')")
    bitrate: int | None = field_(None, gt=0, doc="bit/s; socketcan: set with `ip link` (checked, warned if it "
                                                 "differs); default python-can's config, else 1000000")
    scaling_file: str | None = field_(None, doc="scaling table; default drivers/<protocol>/scaling.yaml")
    eds_file: str | None = field_(None, doc="CiA 402 EDS; default drivers/cia402/rmtc_cst_drive.eds")
    cycle_period_s: float = field_(0.001, gt=0, le=1.0, doc="control/SYNC period (CiA 402 0x1006)")
    heartbeat_period_s: float = field_(0.05, gt=0, le=60.0, doc="drive heartbeat period (0x1017 / ODrive rate)")
    heartbeat_timeout_s: float = field_(0.2, gt=0, le=60.0, doc="the master declares a drive lost after this")
    master_node_id: int = field_(0x7F, ge=1, le=127, doc="CANopen node id of the daemon's own heartbeat")
    master_heartbeat_period_s: float = field_(0.05, gt=0, le=60.0, doc="the daemon's heartbeat period")
    master_heartbeat_timeout_s: float = field_(0.2, gt=0, le=60.0, doc="drive-side consumer time (0x1016)")
    sdo_timeout_s: float = field_(0.5, gt=0, le=60.0, doc="one SDO request")
    configure_timeout_s: float = field_(2.0, gt=0, le=600.0, doc="NMT/heartbeat waits in configure()")
    enable_timeout_s: float = field_(1.0, gt=0, le=600.0, doc="enable() default")
    max_consecutive_tx_drops: int = field_(10, ge=1, doc="TX drops in a row before BusError")
    sync_counter: bool = field_(False, doc="SYNC with a counter byte (CiA 301 0x1019); default empty SYNC")
    odrive_firmware: OdriveFirmware = field_(OdriveFirmware.V0_6,  # noqa: RUF009
                                             doc='odrive: the axes\' firmware, "0.5" (v3.x boards) or "0.6"')

    def _validate(self) -> None:
        if self.channel is not None:
            check_channel(self.channel)
        _, ids = check_named_nodes("axes", "axis", self.axes)
        lo, hi = (1, 127) if self.protocol is DriveProtocol.CIA402 else (0, 63)
        for i, a in enumerate(self.axes):
            if not lo <= a.node_id <= hi:
                raise ValueError(f"axes[{i}].node_id: {a.node_id} outside {lo}..{hi} for {self.protocol.value}")
        if self.protocol is DriveProtocol.CIA402 and self.master_node_id in ids:
            raise ValueError(f"master_node_id: {self.master_node_id} is also a drive's node id")
        if self.master_heartbeat_timeout_s <= self.master_heartbeat_period_s:
            raise ValueError("master_heartbeat_timeout_s: must exceed master_heartbeat_period_s")
        if self.heartbeat_timeout_s <= self.heartbeat_period_s:
            raise ValueError("heartbeat_timeout_s: must exceed heartbeat_period_s")

    @property
    def bus(self) -> BusSpec:
        """The bus to open (after :meth:`with_bus`; ConfigError if nothing named an interface)."""
        if self.interface is None:
            raise ConfigError("no CAN interface: set drives.interface (socketcan or virtual), pass --interface, "
                              "or set python-can's CAN_INTERFACE / ~/.canrc", key="drives.interface")
        channel = self.channel
        if channel is None:
            if self.interface is not Interface.VIRTUAL:
                raise ConfigError(f"no CAN channel for {self.interface.value}: set drives.channel (can0, vcan0, ...), "
                                  "pass --channel, or set python-can's CAN_CHANNEL / ~/.canrc", key="drives.channel")
            channel = DEFAULT_VIRTUAL_CHANNEL
        return BusSpec(self.interface, channel, self.bitrate if self.bitrate is not None else DEFAULT_BITRATE)

    def with_bus(
        self,
        override: BusOverride | None = None,
        python_can_config: Callable[[], Mapping[str, Any]] | None = None,
    ) -> DrivesConfig:
        """This config with its bus settled: ``override`` (the command line) first, then the YAML keys,
        then python-can's own configuration (``python_can_config``, default :func:`python_can_defaults`;
        read only if the interface or the channel is still unset, and then its bitrate too). The result
        has ``interface`` set, or ConfigError."""
        o = override or BusOverride()
        interface = o.interface or self.interface
        channel = o.channel or self.channel
        bitrate = o.bitrate or self.bitrate
        if interface is None or channel is None:
            pc = (python_can_config or python_can_defaults)()
            if interface is None and pc.get("interface") is not None:
                interface = _interface_from_python_can(pc["interface"])
            if channel is None and pc.get("channel") is not None:
                channel = str(pc["channel"])
            if bitrate is None and pc.get("bitrate") is not None:
                bitrate = _bitrate_from_python_can(pc["bitrate"])
        if channel is not None:
            try:
                check_channel(channel)
            except ValueError as exc:
                raise ConfigError(str(exc).removeprefix("channel: "), key="drives.channel") from None
        out = dataclasses.replace(self, interface=interface, channel=channel, bitrate=bitrate)
        _ = out.bus  # the error, if the bus is still unnamed, comes here at start-up
        return out

    def with_base_dir(self, base_dir: Path) -> DrivesConfig:
        """This section with a relative ``scaling_file`` / ``eds_file`` made ``base_dir / path`` (the
        folder of the config file they are written in); absolute paths and null are kept."""
        return dataclasses.replace(self, scaling_file=rebase(self.scaling_file, base_dir),
                                   eds_file=rebase(self.eds_file, base_dir))

    def check_files(self, file: str | None = None) -> None:
        """Read what the section names before anything is opened: the scaling table (for the axes
        without an inline scaling: the table loads, is for this protocol, has the axis, and
        ``max_torque_nm`` is within it) and, for CiA 402, that ``eds_file`` is a regular file. A
        ConfigError names the config ``file`` and the key (``drives.scaling_file``, ``drives.axes[i].…``)."""
        table: ScalingTable | None = None
        for i, axis in enumerate(self.axes):
            s = axis.scaling
            if s is None:
                if table is None:
                    path = self.scaling_path()
                    try:
                        table = load_scaling(path)
                    except ConfigError as exc:
                        raise ConfigError(str(exc), file=file, key="drives.scaling_file") from None
                    if table.family is not self.protocol.family:
                        raise ConfigError(f"{path} is a {table.family.value} scaling table, the drives are "
                                          f"{self.protocol.value}", file=file, key="drives.scaling_file")
                name = axis.scaling_axis or axis.name
                if name not in table.axes:
                    raise ConfigError(f"no axis {name!r} in the scaling table {self.scaling_path()}; it has "
                                      f"{', '.join(sorted(table.axes))}", file=file,
                                      key=f"drives.axes[{i}].{'scaling_axis' if axis.scaling_axis else 'name'}")
                s = table.axes[name]
            if axis.max_torque_nm is not None and axis.max_torque_nm > s.max_torque_nm:
                raise ConfigError(f"got {axis.max_torque_nm}, expected at most the scaling's {s.max_torque_nm} N·m",
                                  file=file, key=f"drives.axes[{i}].max_torque_nm")
        if self.protocol is DriveProtocol.CIA402 and self.eds_file is not None:
            p = Path(self.eds_file)
            if not p.is_file():
                what = "file not found" if not p.exists() else "not a regular file"
                raise ConfigError(f"{p}: {what}", file=file, key="drives.eds_file")

    def scaling_path(self) -> Path:
        return Path(self.scaling_file) if self.scaling_file else default_scaling_path(self.protocol.family)

    def axis_scaling(self, axis: AxisDriveConfig) -> AxisScaling:
        """The axis's scaling (inline or from the table), with ``max_torque_nm`` applied."""
        if axis.scaling is not None:
            s = axis.scaling
        else:
            s = load_scaling(self.scaling_path()).axis(axis.scaling_axis or axis.name)
        if axis.max_torque_nm is not None:
            if axis.max_torque_nm > s.max_torque_nm:
                raise ConfigError(
                    f"got {axis.max_torque_nm}, expected at most the scaling's {s.max_torque_nm} N·m",
                    key=f"axes.{axis.name}.max_torque_nm",
                )
            s = dataclasses.replace(s, max_torque_nm=axis.max_torque_nm)
        return s


def rebase(path: str | None, base_dir: Path) -> str | None:
    """``path`` under ``base_dir`` when it is relative (``~`` expanded first); None and "" (the
    default file) are kept."""
    if not path:
        return path
    p = Path(path)
    with contextlib.suppress(RuntimeError):  # ~user that does not exist: left as written
        p = p.expanduser()
    return str(p if p.is_absolute() else base_dir / p)


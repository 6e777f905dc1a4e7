"""The ``drives:`` config section: bus, protocol, per-axis node ids, scaling, supervision times.

Example (YAML)::

    drives:
      interface: socketcan        # or virtual
      channel: vcan0
      bitrate: 1000000
      protocol: cia402            # or odrive
      scaling_file: null          # default drivers/<protocol>/scaling.yaml
      axes:
        - {name: coarse, node_id: 1}
        - {name: fine, node_id: 2, max_torque_nm: 1.0, software_limits_m: [-0.001, 0.001]}

Times are seconds; the CiA 402 objects get milliseconds / microseconds (rounded) at configure time.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from rmtc_hil.config.loader import field_
from rmtc_hil.core.protocol.scaling import AxisScaling, DriveFamily, default_scaling_path, load_scaling
from rmtc_hil.errors import ConfigError


class Interface(Enum):
    """python-can interfaces we support (never udp_multicast: it leaves the host)."""

    SOCKETCAN = "socketcan"
    VIRTUAL = "virtual"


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
    interface: Interface = field_(Interface.VIRTUAL, doc="socketcan or virtual (never udp_multicast)")  # noqa: RUF009
    channel: str = field_("rmtc", doc="vcan0 / can0, or a virtual channel name")
    bitrate: int = field_(1_000_000, gt=0, doc="bit/s (socketcan: set with `ip link`, used for bus load)")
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

    def _validate(self) -> None:
        if not self.axes:
            raise ValueError("axes: at least one axis is required")
        names = [a.name for a in self.axes]
        if len(set(names)) != len(names):
            raise ValueError(f"axes: axis names must be unique, got {names}")
        ids = [a.node_id for a in self.axes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"axes: node ids must be unique, got {ids}")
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

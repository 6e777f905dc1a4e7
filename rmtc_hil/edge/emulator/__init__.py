"""The plant emulator: CiA 402 / ODrive drives moving simulated stages on a CAN bus.

Public API::

    cfg, scaling = load_emulator_config("configs/emulator-cia402.yaml")
    emu = Emulator.open(cfg, scaling, interface="virtual", channel="rmtc")   # or Emulator(cfg, scaling, bus)
    emu.service(time.monotonic_ns())        # in the daemon's loop, right after SYNC / commands
    emu.run_forever(stop_event)             # standalone, absolute 1 ms deadlines
    emu.inject(FaultKind.DRIVE_FAULT, stage="coarse")
    emu.close()
"""

from rmtc_hil.config.emulator import ClockMode, EmulatorConfig, FaultKind, FaultSpec, load_emulator_config
from rmtc_hil.core.protocol.cia402 import (  # the EMCY codes a fault injection uses, named in the protocol module
    EMCY_DEVICE_HARDWARE,
    EMCY_HEARTBEAT_ERROR,
    ERR_REG_COMMUNICATION,
    ERR_REG_GENERIC,
)
from rmtc_hil.core.protocol.odrive import AxisError05, OdriveError
from rmtc_hil.edge.emulator.cia402_node import EmulatedCia402Drive
from rmtc_hil.edge.emulator.emulator import Emulator, open_bus
from rmtc_hil.edge.emulator.faults import FaultInjector
from rmtc_hil.edge.emulator.odrive_axis import EmulatedOdriveAxis
from rmtc_hil.edge.emulator.plant_bank import PlantBank

__all__ = [
    "EMCY_DEVICE_HARDWARE",
    "EMCY_HEARTBEAT_ERROR",
    "ERR_REG_COMMUNICATION",
    "ERR_REG_GENERIC",
    "AxisError05",
    "ClockMode",
    "EmulatedCia402Drive",
    "EmulatedOdriveAxis",
    "Emulator",
    "EmulatorConfig",
    "FaultInjector",
    "FaultKind",
    "FaultSpec",
    "OdriveError",
    "PlantBank",
    "load_emulator_config",
    "open_bus",
]

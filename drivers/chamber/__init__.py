"""Environmental chamber: a PLC over Modbus TCP (pymodbus), its register map, an emulated PLC."""

from drivers.chamber.client import (
    ChamberClient,
    ChamberConnectionError,
    ChamberError,
    ChamberProtocolError,
    ChamberReading,
    ChamberSetpoints,
    HeartbeatLost,
)
from drivers.chamber.emulated_plc import ChamberDynamics, ChamberModel, EmulatedChamberPlc
from drivers.chamber.register_map import (
    DEFAULT_MAP_PATH,
    RegisterMap,
    RegisterMapError,
    Signal,
    load_register_map,
    parse_register_map,
)

__all__ = [
    "DEFAULT_MAP_PATH",
    "ChamberClient",
    "ChamberConnectionError",
    "ChamberDynamics",
    "ChamberError",
    "ChamberModel",
    "ChamberProtocolError",
    "ChamberReading",
    "ChamberSetpoints",
    "EmulatedChamberPlc",
    "HeartbeatLost",
    "RegisterMap",
    "RegisterMapError",
    "Signal",
    "load_register_map",
    "parse_register_map",
]

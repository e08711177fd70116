"""What the CAN bench and the emulated nodes agree on: files, PDO mappings, units, frames.

Units are in the headers of ``trackbench_drive.eds`` (torque in per mille of the rated torque
0x6076, velocity in 0.001 rad/s, both at the sprocket) and ``trackbench_sensors.dbc`` (SI).
"""

from __future__ import annotations

from pathlib import Path

from canopen.profiles.p402 import State402

HERE = Path(__file__).resolve().parent
DEFAULT_EDS = HERE / "trackbench_drive.eds"
DEFAULT_DBC = HERE / "trackbench_sensors.dbc"

SIDES = ("left", "right")
# modes of operation 0x6060. PT (profile torque) is the fallback for a drive without CST, PV
# (profile velocity) for one without CSV: the same target in the same synchronous RPDO1,
# applied as it arrives on each SYNC (by SDO where the target cannot be mapped)
MODES = {"CST": 10, "CSV": 9, "PT": 4, "PV": 3}
MODE_NAMES = {"CST": "cyclic synchronous torque", "CSV": "cyclic synchronous velocity",
              "PT": "profile torque", "PV": "profile velocity"}
# supported drive modes 0x6502
MODE_SUPPORT_BIT = {"CST": 1 << 9, "CSV": 1 << 8, "PT": 1 << 3, "PV": 1 << 2}
TORQUE_MODES = ("CST", "PT")  # the modes in which the loop commands torque (CanBench)
VELOCITY_MODES = ("CSV", "PV")  # the modes CanVelocityBench commands by speed
PROFILE_MODES = ("PT", "PV")  # the target by SDO where it cannot be mapped into RPDO1
CIA402_DEVICE_TYPE = 0x0192  # low 16 bits of 0x1000

# Object indices (CiA 301 / CiA 402)
DEVICE_TYPE = 0x1000
CYCLE_PERIOD = 0x1006
HEARTBEAT_PRODUCER = 0x1017
IDENTITY = 0x1018  # sub 1 vendor-ID, sub 2 product code
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
INTERPOLATION_PERIOD = 0x60C2
TARGET_VELOCITY = 0x60FF
SUPPORTED_MODES = 0x6502

# the set-point object of each mode, and its name
SET_POINT = {"CST": (TARGET_TORQUE, "target torque"), "PT": (TARGET_TORQUE, "target torque"),
             "CSV": (TARGET_VELOCITY, "target velocity"),
             "PV": (TARGET_VELOCITY, "target velocity")}

# Cyclic PDOs, transmission type 1 (RPDO applied on, TPDO sent on, every SYNC)
# In CSV and PV the max torque rides along, so that stop() can ramp the torque to zero in any
# mode.
RPDO_MAPPING = {
    "CST": ((CONTROLWORD, 16), (TARGET_TORQUE, 16)),
    "CSV": ((CONTROLWORD, 16), (TARGET_VELOCITY, 32), (MAX_TORQUE, 16)),
    "PT": ((CONTROLWORD, 16), (TARGET_TORQUE, 16)),
    "PV": ((CONTROLWORD, 16), (TARGET_VELOCITY, 32), (MAX_TORQUE, 16)),
}
TPDO_MAPPING = ((STATUSWORD, 16), (TORQUE_ACTUAL, 16))
SYNC_COB_ID = 0x080

# Controlword commands (CiA 402)
CW_DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE
CW_SHUTDOWN = State402.CW_SHUTDOWN
CW_ENABLE_OPERATION = State402.CW_OPERATION_ENABLED
CW_FAULT_RESET = 0x0080

# Sensor frames of the DBC
SPROCKET_FRAMES = {"left": "SprocketLeft", "right": "SprocketRight"}
STEERING_FRAME = "SteeringWheel"

VELOCITY_UNIT = 0.001  # rad/s per increment of 0x606C / 0x60FF


def pdo_bytes(mapping: tuple[tuple[int, int], ...]) -> int:
    """DLC of a PDO with this mapping."""
    return sum(bits for _, bits in mapping) // 8


def state_name(statusword: int) -> str:
    """The CiA 402 state a statusword shows ('UNKNOWN' if none matches)."""
    for name, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return name
    return "UNKNOWN"


def is_fault(statusword: int) -> bool:
    return state_name(statusword) in ("FAULT", "FAULT REACTION ACTIVE")


def torque_to_permille(torque: float, rated: float) -> int:
    """N·m (drive sign) -> the INTEGER16 per-mille value of 0x6071, saturated."""
    return max(-32768, min(32767, round(1000.0 * torque / rated)))


def permille_to_torque(value: int, rated: float) -> float:
    return value * rated / 1000.0

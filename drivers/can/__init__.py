"""CAN bench: CiA 402 load drives (canopen), DBC sensor frames (cantools), emulated nodes."""

from drivers.can.bench import (
    CanBench,
    CanBenchConfig,
    CanBenchError,
    CanDrives,
    CanStats,
    CanVelocityBench,
    StopReport,
    open_can_bench,
)
from drivers.can.bus_load import FrameLoad, bus_load, check_bus_load, frame_bits
from drivers.can.emulated_nodes import EmulatedCanNodes, emulated_can_bench
from drivers.can.unix_bus import UnixBus, open_bus

__all__ = [
    "CanBench",
    "CanBenchConfig",
    "CanBenchError",
    "CanDrives",
    "CanStats",
    "CanVelocityBench",
    "EmulatedCanNodes",
    "FrameLoad",
    "StopReport",
    "UnixBus",
    "bus_load",
    "check_bus_load",
    "emulated_can_bench",
    "frame_bits",
    "open_bus",
    "open_can_bench",
]

"""Expected CAN bus load of a configuration, and the check that refuses an overloaded one.

A classic CAN data frame with an 11-bit identifier and n data bytes has 47 + 8n bits (SOF,
identifier, RTR, IDE, r0, DLC, data, CRC, CRC and ACK delimiters, ACK, EOF, intermission). Bit
stuffing adds one bit after five equal bits in the 34 + 8n bits from SOF to the CRC; the estimate
takes the worst case, floor((34 + 8n - 1) / 4) stuff bits (Davis et al., "Controller Area
Network (CAN) schedulability analysis", 2007), so 135 bits for 8 bytes. A load computed this way
is an upper bound: real data stuff less, so a bus this estimate passes is never overloaded.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

MAX_CLASSIC_BITRATE = 1_000_000  # bit/s: CAN 2.0 (classic CAN) tops out at 1 Mbit/s
STANDARD_BITRATES = (125_000, 250_000, 500_000, 800_000, 1_000_000)
DEFAULT_LOAD_LIMIT = 0.8


@dataclass(frozen=True)
class FrameLoad:
    """Frames of one kind on the bus: ``per_cycle`` frames each loop cycle, or ``rate`` frames
    per second independent of the loop (heartbeats, a sensor with its own cycle time)."""

    name: str
    dlc: int
    per_cycle: int = 0
    rate: float = 0.0  # frames/s outside the loop cycle

    def __post_init__(self) -> None:
        if not 0 <= self.dlc <= 8:
            raise ValueError(f"FrameLoad.dlc of {self.name}: must be 0..8, got {self.dlc!r}")
        if self.per_cycle < 0:
            raise ValueError(f"FrameLoad.per_cycle of {self.name}: must be >= 0, "
                             f"got {self.per_cycle!r}")
        if not (math.isfinite(self.rate) and self.rate >= 0):
            raise ValueError(f"FrameLoad.rate of {self.name}: must be >= 0, got {self.rate!r}")


def frame_bits(dlc: int) -> int:
    """Bits on the wire of one standard (11-bit) data frame, worst-case stuffing included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc: must be 0..8, got {dlc!r}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def _bits(frames: Sequence[FrameLoad]) -> tuple[int, float]:
    """(bits per loop cycle, bits per second outside the cycle)."""
    per_cycle = sum(f.per_cycle * frame_bits(f.dlc) for f in frames)
    other = sum(f.rate * frame_bits(f.dlc) for f in frames)
    return per_cycle, other


def bus_load(frames: Sequence[FrameLoad], loop_rate: float, bitrate: int) -> float:
    """Fraction of the bus's bit time the frames use (1.0 = saturated)."""
    if not (math.isfinite(loop_rate) and loop_rate > 0):
        raise ValueError(f"loop_rate: must be a finite number > 0, got {loop_rate!r}")
    if bitrate <= 0:
        raise ValueError(f"bitrate: must be > 0, got {bitrate!r}")
    per_cycle, other = _bits(frames)
    return (per_cycle * loop_rate + other) / bitrate


def check_bus_load(
    frames: Sequence[FrameLoad],
    loop_rate: float,
    bitrate: int,
    limit: float = DEFAULT_LOAD_LIMIT,
) -> float:
    """The expected load; a ValueError saying the load and what to change if above ``limit``."""
    load = bus_load(frames, loop_rate, bitrate)
    if load <= limit:
        return load
    per_cycle, other = _bits(frames)
    max_rate = (limit * bitrate - other) / per_cycle if per_cycle else math.inf
    need_bitrate = (per_cycle * loop_rate + other) / limit
    cycle_frames = ", ".join(
        f"{f.per_cycle}x {f.name} ({f.dlc} B, {frame_bits(f.dlc)} bit)"
        for f in frames if f.per_cycle
    )
    options = []
    if max_rate > 0:
        options.append(f"lower the loop rate to <= {math.floor(max_rate)} Hz")
    faster = [b for b in STANDARD_BITRATES if b >= need_bitrate]
    if faster:
        options.append(f"raise the bitrate to {faster[0] // 1000} kbit/s")
    else:
        options.append(f"a bitrate of {math.ceil(need_bitrate / 1000)} kbit/s would be needed, "
                       f"above classic CAN's {MAX_CLASSIC_BITRATE // 1000} kbit/s")
    options.append("or send fewer or shorter frames per cycle")
    raise ValueError(
        f"CAN bus load {100 * load:.1f} % at {loop_rate:g} Hz and {bitrate // 1000} kbit/s "
        f"exceeds the {100 * limit:.0f} % limit ({per_cycle} bit per cycle: {cycle_frames}; "
        f"{other:.0f} bit/s besides): {'; '.join(options)}"
    )

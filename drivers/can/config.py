"""The CAN bench's configuration and its checks, made offline: no bus is touched here.

``CanBenchConfig`` holds everything the bench needs to know about the bus and the drives; its
checks (core/validation.py) name the field. ``expected_bus_load`` is the bus-load check the
bench makes before it goes near the bus; ``config_from_dict`` reads a bench's JSON config (the
loop rate is a run's to set: ``loop_config``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cantools

from core.validation import check_fields, in_range, one_of
from drivers.can import protocol as p
from drivers.can.bus_load import DEFAULT_LOAD_LIMIT, FrameLoad, check_bus_load

if TYPE_CHECKING:
    from core.profiles import TestProfile

_OWNER = "CanBenchConfig."
_INTEGERS = ("bitrate", "stale_frames", "bus_error_limit")
_POSITIVE = ("loop_rate", "max_torque", "speed_limit", "torque_limit", "heartbeat_period",
             "heartbeat_timeout", "feedback_timeout", "stop_ramp_time", "disable_timeout",
             "sdo_timeout", "bringup_timeout", "max_bus_load")
# set by the profile (one SYNC per lower-layer period), never by a bench's configuration
PROFILE_FIELDS = ("loop_rate",)


@dataclass(frozen=True)
class CanBenchConfig:
    """Everything the CAN bench needs to know about the bus and the bench."""

    interface: str = "socketcan"  # any python-can interface: socketcan, virtual, pcan, ...
    channel: str = "can0"
    bitrate: int = 1_000_000  # bit/s
    left_node_id: int = 1
    right_node_id: int = 2
    loop_rate: float = 1000.0  # Hz: one SYNC per write()
    mode: str = "CST"  # "CST" cyclic synchronous torque, "PT" profile torque (a drive without
    # CST), "CSV" cyclic synchronous velocity, "PV" profile velocity (a drive without CSV)
    eds: str | Path = p.DEFAULT_EDS
    dbc: str | Path = p.DEFAULT_DBC
    max_torque: float = 30_000.0  # N·m at the sprocket: commands are clamped, 0x6072 is set
    speed_limit: float = 100.0  # rad/s: |sprocket speed| above trips
    torque_limit: float = 45_000.0  # N·m: |flange torque| above trips
    heartbeat_period: float = 0.02  # s, written to the drives' 0x1017
    heartbeat_timeout: float = 0.1  # s without a heartbeat trips
    feedback_timeout: float = 0.02  # s of SYNC cycles without a TPDO or sensor frame trips
    stale_frames: int = 3  # sensor frames in a row with an unchanged counter trip
    bus_error_limit: int = 10  # error frames within one second that trip (bus off trips at once)
    stop_ramp_time: float = 0.05  # s: stop() ramps torque to zero in this
    disable_timeout: float = 0.1  # s: then waits at most this for the drives to disable
    sdo_timeout: float = 0.3  # s per SDO response
    bringup_timeout: float = 2.0  # s for each wait of the bring-up (boot-up, heartbeat, frames)
    reset_faults: bool = True  # reset a drive found in FAULT at bring-up
    max_bus_load: float = DEFAULT_LOAD_LIMIT

    def __post_init__(self) -> None:
        one_of(_OWNER + "mode", self.mode, tuple(p.MODES))
        for name in ("left_node_id", "right_node_id"):
            _integer(name, getattr(self, name), 1, 127)
        if self.left_node_id == self.right_node_id:
            raise ValueError(f"{_OWNER}right_node_id: must differ from left_node_id "
                             f"({self.left_node_id})")
        for name in _INTEGERS:
            _integer(name, getattr(self, name), 1)
        check_fields(self, positive=_POSITIVE, prefix=_OWNER)
        # 0x1017 holds whole milliseconds in an UNSIGNED16
        in_range(_OWNER + "heartbeat_period", self.heartbeat_period, 0.001, 65.535, unit="s")
        if self.heartbeat_timeout <= self.heartbeat_period:
            raise ValueError(f"{_OWNER}heartbeat_timeout: must exceed heartbeat_period "
                             f"({self.heartbeat_period} s), got {self.heartbeat_timeout}")
        interpolation_period(self.period)  # the drives must be able to take the period

    @property
    def node_ids(self) -> tuple[int, int]:
        return self.left_node_id, self.right_node_id

    @property
    def period(self) -> float:
        return 1.0 / self.loop_rate


def _integer(name: str, value: object, low: int, high: int | None = None) -> None:
    """An int (not a bool) within [low, high]; ValueError naming ``CanBenchConfig.name``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{_OWNER}{name}: must be an integer, got {value!r}")
    in_range(_OWNER + name, value, low, high)


def interpolation_period(period: float) -> tuple[int, int]:
    """0x60C2: period = value x 10^index s, value an UNSIGNED8."""
    for exponent in range(-3, -7, -1):
        value = period / 10.0**exponent
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return round(value), exponent
    raise ValueError(f"{_OWNER}loop_rate: the period {period} s cannot be written to "
                     f"0x60C2 (value 1..255 times 10^-3..10^-6 s)")


def load_dbc(path: str | Path) -> cantools.database.can.Database:
    try:
        return cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ValueError(f"{_OWNER}dbc: cannot load {path}: {exc}") from exc


def expected_frames(config: CanBenchConfig, db: cantools.database.can.Database | None = None
                    ) -> list[FrameLoad]:
    """The frames the configuration puts on the bus, for the bus-load check."""
    db = db if db is not None else load_dbc(config.dbc)
    frames = [
        FrameLoad("SYNC", 0, per_cycle=1),
        FrameLoad("RPDO1", p.pdo_bytes(p.RPDO_MAPPING[config.mode]), per_cycle=2),
        FrameLoad("TPDO1", p.pdo_bytes(p.TPDO_MAPPING), per_cycle=2),
    ]
    for message in db.messages:
        if message.cycle_time:
            frames.append(FrameLoad(message.name, message.length,
                                    rate=1000.0 / message.cycle_time))
        else:
            frames.append(FrameLoad(message.name, message.length, per_cycle=1))
    frames.append(FrameLoad("heartbeat", 1, rate=2.0 / config.heartbeat_period))
    return frames


def expected_bus_load(config: CanBenchConfig,
                      db: cantools.database.can.Database | None = None) -> float:
    """The load check of the config: the expected load, or a ValueError saying what to change."""
    return check_bus_load(expected_frames(config, db), config.loop_rate, config.bitrate,
                          config.max_bus_load)


def loop_config(profile: TestProfile, config: CanBenchConfig) -> CanBenchConfig:
    """``config`` with the loop rate of the profile's lower layer (one SYNC per period)."""
    return dataclasses.replace(config, loop_rate=profile.control.lower_rate_hz)


def config_from_dict(data: Mapping[str, Any]) -> CanBenchConfig:
    """A CanBenchConfig from a bench's JSON configuration (field names as in CanBenchConfig;
    the loop rate is a run's to set, see loop_config). An unknown field, a ``loop_rate`` or a
    bad value raise a ValueError naming the field."""
    if not isinstance(data, Mapping):
        raise ValueError(f"bench config: must be a JSON object, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(CanBenchConfig)}
    for name in data:
        if name in PROFILE_FIELDS:
            raise ValueError(f"bench config: {name!r} is set by the test profile "
                             f"(control.lower_rate_hz), not by the bench")
        if name not in known:
            raise ValueError(f"bench config: unknown field {name!r}; known fields: "
                             f"{', '.join(sorted(known - set(PROFILE_FIELDS)))}")
    try:
        return CanBenchConfig(**data)
    except TypeError as exc:  # a value of a type the checks cannot compare
        raise ValueError(f"bench config: {exc}") from exc

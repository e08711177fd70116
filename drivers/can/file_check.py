"""The bench's EDS and DBC checked up front, offline: everything the bench reads or writes.

A vendor's drive EDS or sensor DBC that lacks an object, a frame or a signal, has the wrong data
type, cannot map a set-point into a PDO or does not offer the mode is refused here with every
problem at once, each saying why the bench needs it, instead of failing at run time one object
per run. ``check_files(...)`` returns the problems; ``require_files(...)`` raises
``FileCheckError`` (a ValueError) listing them. ``trackbench can check`` and the bench config
check (drivers/registry.py, so POST/PATCH /api/benches) run it.

What is required is what drivers/can/bringup.py, bench.py and watchdog.py use; docs/can.md
lists it for users.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import canopen
import cantools

from drivers.can import protocol as p

# CiA 301 data types the bench's objects have
BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x01, 0x02, 0x03, 0x04
UNSIGNED8, UNSIGNED16, UNSIGNED32 = 0x05, 0x06, 0x07
TYPE_NAMES = {BOOLEAN: "BOOLEAN", INTEGER8: "INTEGER8", INTEGER16: "INTEGER16",
              INTEGER32: "INTEGER32", UNSIGNED8: "UNSIGNED8", UNSIGNED16: "UNSIGNED16",
              UNSIGNED32: "UNSIGNED32", 0x08: "REAL32", 0x09: "VISIBLE_STRING"}


@dataclass(frozen=True)
class Need:
    """One object the bench uses: how (``r`` read / ``w`` write over SDO, ``rpdo`` / ``tpdo``
    mapped into a PDO) and why."""

    index: int
    subindex: int | None
    name: str
    data_type: int
    use: str  # "r", "w", "rpdo" or "tpdo"
    why: str

    @property
    def label(self) -> str:
        sub = f":{self.subindex:02X}" if self.subindex is not None else ""
        return f"0x{self.index:04X}{sub} {self.name}"


@dataclass(frozen=True)
class Problem:
    """One thing a file lacks: ``file`` is "eds" or "dbc"."""

    file: str
    path: str
    what: str
    problem: str
    why: str = ""

    def __str__(self) -> str:
        because = f" (needed: {self.why})" if self.why else ""
        return f"{self.file} {self.path}: {self.what}: {self.problem}{because}"


class FileCheckError(ValueError):
    """The EDS or DBC cannot serve the bench: ``problems`` lists every one."""

    def __init__(self, problems: Iterable[Problem]) -> None:
        self.problems = tuple(problems)
        lines = "\n".join(f"- {problem}" for problem in self.problems)
        super().__init__(f"the bench's files cannot serve it ({len(self.problems)} "
                         f"problem(s)):\n{lines}")


def _pdo_needs() -> list[Need]:
    """The PDO objects the bring-up writes: RPDO1/TPDO1 COB-ID, type and mapping; the others
    disabled through their COB-ID."""
    needs = []
    for n, (rx, tx) in enumerate(((0x1400, 0x1800),) + tuple((0x1400 + k, 0x1800 + k)
                                                             for k in range(1, 4))):
        for base, kind in ((rx, "RPDO"), (tx, "TPDO")):
            needs.append(Need(base, 1, f"{kind}{n + 1} COB-ID", UNSIGNED32, "w",
                              f"{kind}{n + 1} is set up" if n == 0 else
                              f"{kind}{n + 1} is disabled so that only {kind}1 is sent"))
    for base, kind in ((0x1400, "RPDO1"), (0x1800, "TPDO1")):
        needs.append(Need(base, 2, f"{kind} transmission type", UNSIGNED8, "w",
                          f"{kind} is synchronous (type 1, on every SYNC)"))
    longest = max(len(m) for m in (*p.RPDO_MAPPING.values(), p.TPDO_MAPPING))
    for base, kind in ((0x1600, "RPDO1"), (0x1A00, "TPDO1")):
        needs.append(Need(base, 0, f"{kind} number of mapped objects", UNSIGNED8, "w",
                          f"the bench writes {kind}'s mapping"))
        entries = len(p.TPDO_MAPPING) if kind == "TPDO1" else longest
        for sub in range(1, entries + 1):
            needs.append(Need(base, sub, f"{kind} mapped object {sub}", UNSIGNED32, "w",
                              f"the bench writes {kind}'s mapping"))
    return needs


def drive_needs(mode: str) -> list[Need]:
    """Every object of the drive the bench uses in ``mode`` ("CST", "PT", "CSV" or "PV")."""
    set_point = {
        "CST": Need(p.TARGET_TORQUE, None, "target torque", INTEGER16, "rpdo",
                    "the torque command, in RPDO1 every cycle (CST)"),
        "PT": Need(p.TARGET_TORQUE, None, "target torque", INTEGER16, "w",
                   "the torque command every cycle (PT): in RPDO1 where mappable, else by SDO"),
        "CSV": Need(p.TARGET_VELOCITY, None, "target velocity", INTEGER32, "rpdo",
                    "the velocity command, in RPDO1 every cycle (CSV)"),
        "PV": Need(p.TARGET_VELOCITY, None, "target velocity", INTEGER32, "w",
                   "the velocity command every cycle (PV): in RPDO1 where mappable, else by "
                   "SDO"),
    }[mode]
    max_torque = Need(p.MAX_TORQUE, None, "max torque", UNSIGNED16,
                      "rpdo" if mode in p.VELOCITY_MODES else "w",
                      "set from max_torque at bring-up" + (
                          f"; in RPDO1, the stop ramps it to zero ({mode})"
                          if mode in p.VELOCITY_MODES else ""))
    return [
        Need(p.DEVICE_TYPE, None, "device type", UNSIGNED32, "r",
             "checked at bring-up: a CiA 402 drive, the EDS's device type"),
        Need(p.IDENTITY, 1, "vendor-ID", UNSIGNED32, "r",
             "checked at bring-up against the EDS: the drive the EDS describes"),
        Need(p.IDENTITY, 2, "product code", UNSIGNED32, "r",
             "checked at bring-up against the EDS: the drive the EDS describes"),
        Need(p.CYCLE_PERIOD, None, "communication cycle period", UNSIGNED32, "w",
             "the loop period, written at bring-up"),
        Need(p.HEARTBEAT_PRODUCER, None, "producer heartbeat time", UNSIGNED16, "w",
             "written from heartbeat_period; the bench trips when heartbeats stop"),
        *_pdo_needs(),
        Need(p.ERROR_CODE, None, "error code", UNSIGNED16, "r",
             "read when a drive is in FAULT at bring-up or faults without an EMCY"),
        Need(p.CONTROLWORD, None, "controlword", UNSIGNED16, "rpdo",
             "the CiA 402 state machine, in RPDO1 every cycle"),
        Need(p.STATUSWORD, None, "statusword", UNSIGNED16, "tpdo",
             "the drive's CiA 402 state, in TPDO1 every cycle"),
        Need(p.MODES_OF_OPERATION, None, "modes of operation", INTEGER8, "w",
             f"the mode ({mode}) is set at bring-up"),
        Need(p.MODES_DISPLAY, None, "modes of operation display", INTEGER8, "r",
             "read back at bring-up to confirm the mode"),
        Need(p.SUPPORTED_MODES, None, "supported drive modes", UNSIGNED32, "r",
             f"checked at bring-up: the drive supports {mode}"),
        set_point,
        max_torque,
        Need(p.RATED_TORQUE, None, "motor rated torque", UNSIGNED32, "r",
             "read at bring-up: the unit (per mille) of every torque object"),
        Need(p.TORQUE_ACTUAL, None, "torque actual value", INTEGER16, "tpdo",
             "the drive's torque, in TPDO1 every cycle"),
        Need(p.INTERPOLATION_PERIOD, 1, "interpolation time period value", UNSIGNED8, "w",
             "the loop period, written at bring-up"),
        Need(p.INTERPOLATION_PERIOD, 2, "interpolation time index", INTEGER8, "w",
             "the loop period, written at bring-up"),
    ]


# The sensor node's frames and signals (drivers/can/watchdog.py)
SENSOR_SIGNALS = {
    "Speed": "the sprocket speed the loop reads (rad/s)",
    "Torque": "the flange torque the loop reads (N·m)",
    "Angle": "the steering-wheel angle the loop reads (rad)",
    "Valid": "the sensor's own validity flag: Valid = 0 trips",
    "Counter": "the rolling counter (+1 a frame): a stale or lost frame is found by it",
}
SENSOR_FRAMES = {
    p.SPROCKET_FRAMES["left"]: ("the left sprocket's speed and torque, every SYNC",
                                ("Speed", "Torque", "Valid", "Counter")),
    p.SPROCKET_FRAMES["right"]: ("the right sprocket's speed and torque, every SYNC",
                                 ("Speed", "Torque", "Valid", "Counter")),
    p.STEERING_FRAME: ("the steering-wheel angle", ("Angle", "Valid", "Counter")),
}


def load_eds(path: str | Path) -> Any:
    """The object dictionary of ``path``; ValueError naming the file and what is wrong."""
    if not Path(path).is_file():
        raise ValueError(f"eds {path}: no such file")
    try:
        return canopen.import_od(str(path))
    except Exception as exc:  # noqa: BLE001 - configparser and canopen raise many kinds
        raise ValueError(f"eds {path}: does not parse: {type(exc).__name__}: {exc}") from exc


def load_dbc(path: str | Path) -> cantools.database.can.Database:
    """The database of ``path``; ValueError naming the file and what is wrong."""
    if not Path(path).is_file():
        raise ValueError(f"dbc {path}: no such file")
    try:
        return cantools.database.load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - cantools raises many kinds
        raise ValueError(f"dbc {path}: does not parse: {type(exc).__name__}: {exc}") from exc


def _entry(od: Any, need: Need) -> Any:
    """The object (variable) of ``need`` in ``od``, or None."""
    if need.index not in od:
        return None
    obj = od[need.index]
    if isinstance(obj, canopen.objectdictionary.ODVariable):
        return obj if need.subindex in (None, 0) else None
    if need.subindex is None or need.subindex not in obj:
        return None
    return obj[need.subindex]


def _object_problems(var: Any, need: Need) -> list[str]:
    problems = []
    if var.data_type != need.data_type:
        problems.append(f"data type {TYPE_NAMES.get(var.data_type, hex(var.data_type))}, the "
                        f"bench needs {TYPE_NAMES[need.data_type]}")
    writes = need.use in ("w", "rpdo")
    if writes and not var.writable:
        problems.append(f"not writable (AccessType={var.access_type})")
    if not writes and not var.readable:
        problems.append(f"not readable (AccessType={var.access_type})")
    if need.use in ("rpdo", "tpdo") and not var.pdo_mappable:
        problems.append(f"not mappable into {need.use.upper()}1 (PDOMapping=0)")
    return problems


def check_eds(path: str | Path, mode: str = "CST") -> list[Problem]:
    """Every problem of the drive EDS at ``path`` for a bench in ``mode``."""
    try:
        od = load_eds(path)
    except ValueError as exc:
        return [Problem("eds", str(path), "file", str(exc).split(": ", 1)[1])]
    problems = []
    for need in drive_needs(mode):
        var = _entry(od, need)
        if var is None:
            problems.append(Problem("eds", str(path), need.label, "missing", need.why))
            continue
        problems += [Problem("eds", str(path), need.label, text, need.why)
                     for text in _object_problems(var, need)]
    problems += _mode_problems(od, str(path), mode)
    return problems


def _mode_problems(od: Any, path: str, mode: str) -> list[Problem]:
    """The EDS's value of 0x6502 must offer ``mode``."""
    var = od.get(p.SUPPORTED_MODES)
    if not isinstance(var, canopen.objectdictionary.ODVariable) or not isinstance(var.default,
                                                                                   int):
        return []
    if var.default & p.MODE_SUPPORT_BIT[mode]:
        return []
    offered = [name for name, bit in p.MODE_SUPPORT_BIT.items() if var.default & bit]
    return [Problem("eds", path, f"0x{p.SUPPORTED_MODES:04X} supported drive modes",
                    f"0x{var.default:08X} lacks {p.MODE_NAMES[mode]} ({mode}, bit "
                    f"{p.MODE_SUPPORT_BIT[mode].bit_length() - 1}); offered: "
                    f"{', '.join(offered) or 'neither CST nor CSV'}",
                    f"a run's loop commands the drives in {mode}")]


def canopen_ids(node_ids: Iterable[int]) -> dict[int, str]:
    """The CAN ids the bench's CANopen traffic uses with these drives."""
    ids = {0x000: "NMT", p.SYNC_COB_ID: "SYNC"}
    for node_id in node_ids:
        for base, name in ((0x080, "EMCY"), (0x180, "TPDO1"), (0x200, "RPDO1"),
                           (0x580, "SDO response"), (0x600, "SDO request"),
                           (0x700, "heartbeat")):
            ids[base + node_id] = f"{name} of node {node_id}"
    return ids


def check_dbc(path: str | Path, node_ids: Iterable[int] = (1, 2)) -> list[Problem]:
    """Every problem of the sensor DBC at ``path``: frames, signals, ids clear of CANopen's."""
    try:
        db = load_dbc(path)
    except ValueError as exc:
        return [Problem("dbc", str(path), "file", str(exc).split(": ", 1)[1])]
    problems, taken = [], canopen_ids(node_ids)
    for frame, (why, signals) in SENSOR_FRAMES.items():
        try:
            message = db.get_message_by_name(frame)
        except KeyError:
            problems.append(Problem("dbc", str(path), f"frame {frame}", "missing", why))
            continue
        if message.frame_id in taken:
            problems.append(Problem("dbc", str(path), f"frame {frame}",
                                    f"id 0x{message.frame_id:03X} is the {taken[message.frame_id]}",
                                    why + "; an id of its own on the bus"))
        names = {s.name: s for s in message.signals}
        for signal in signals:
            if signal not in names:
                problems.append(Problem("dbc", str(path), f"frame {frame} signal {signal}",
                                        "missing", SENSOR_SIGNALS[signal]))
        counter = names.get("Counter")
        if counter is not None and (counter.length != 8 or counter.is_signed
                                    or counter.scale != 1 or counter.offset != 0):
            problems.append(Problem("dbc", str(path), f"frame {frame} signal Counter",
                                    "must be 8-bit unsigned, scale 1, offset 0",
                                    SENSOR_SIGNALS["Counter"]))
    return problems


def check_files(eds: str | Path = p.DEFAULT_EDS, dbc: str | Path | None = p.DEFAULT_DBC,
                mode: str = "CST", node_ids: Iterable[int] = (1, 2)) -> list[Problem]:
    """Every problem of the drive EDS and (unless None) the sensor DBC."""
    problems = check_eds(eds, mode)
    if dbc is not None:
        problems += check_dbc(dbc, node_ids)
    return problems


def require_files(eds: str | Path, dbc: str | Path | None, mode: str = "CST",
                  node_ids: Iterable[int] = (1, 2)) -> None:
    """FileCheckError listing every problem, if there is one."""
    problems = check_files(eds, dbc, mode, node_ids)
    if problems:
        raise FileCheckError(problems)

"""The CAN bench: core.bench_interface.Bench over CiA 402 load drives and DBC sensor frames.

``CanBench(config, clock)`` opens the python-can interface and channel of the config and brings
the bench up before it returns:

1. NMT reset communication of each drive, waiting for its boot-up message;
2. over SDO: device type (CiA 402), supported drive modes, rated torque 0x6076, max torque
   0x6072, communication cycle 0x1006 and interpolation period 0x60C2, modes of operation
   (CST or CSV, read back from 0x6061), the PDO mapping (RPDO1 and TPDO1 synchronous, the other
   PDOs disabled) and the heartbeat producer time 0x1017;
3. NMT start, then the CiA 402 state machine to OPERATION ENABLED through ``canopen``'s
   BaseNode402 (with SYNC and RPDO1 sent in the background meanwhile; a drive found in FAULT
   is reset when ``reset_faults``);
4. one SYNC cycle after another until every drive and sensor frame has answered;
5. until the loop's first ``write()``, SYNC and RPDO1 (enabled, zero torque) go on from a
   background thread, so the drives' own SYNC monitoring stays satisfied while the loop starts;
   the first write() ends it and waits for its last frame, so no held frame follows a command.

Then each ``write()`` sends RPDO1 to both drives followed by one SYNC: the drives apply the
command on that SYNC and answer with TPDO1 (statusword, torque actual), the sensor node with
its sprocket frames. ``read()`` returns the latest decoded values at once (it never waits), so
what it reports is the answer to the previous cycle's SYNC; its ``time`` is when the oldest
of those frames arrived. The clock only timestamps: a loop may pass a RealTimeClock that it
restarts at t = 0 when its run begins (``start_run(reset_time=True)``).

Watchdog (a fault text in BenchSample.faults names the node or frame and the problem; faults
latch, the first text of each kind is kept): heartbeat lost or not OPERATIONAL, no TPDO or
sensor frame for more than the timeout (counted in SYNC cycles, so a paused loop is not a
fault, and also at least half the timeout in time, so the cycles a late loop runs back to back
to catch up are not either), a drive in FAULT (EMCY or statusword) or out of OPERATION
ENABLED, a stale sensor frame (its counter stuck), a value outside the DBC range or flagged
invalid, speed or flange torque above the configured limits, bus off, too many error frames, a
failed send. The watchdog's times are time.monotonic(), whatever the loop's clock does.

``stop()`` ramps the torque to zero over ``stop_ramp_time`` (in CST the target torque, in CSV
the max torque 0x6072), then sends shutdown until the drives confirm they are disabled or
``disable_timeout`` passes: it returns within stop_ramp_time + disable_timeout (+ a cycle). What
happened is in ``stop_report``.

Load torque (the Bench's sign: positive brakes forward rotation) is sent to the drives as the
negative target torque, see the EDS header for the units.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import cantools
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from core.bench_interface import BenchSample, Clock
from core.pair import Pair
from drivers.can import protocol as p
from drivers.can.bus_load import DEFAULT_LOAD_LIMIT, FrameLoad, check_bus_load

logger = logging.getLogger(__name__)

_NMT_OPERATIONAL = 5
_NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
_CAN_ERR_CRTL, _CAN_ERR_BUSOFF = 0x0004, 0x0040  # SocketCAN error classes (error frame id)


class CanBenchError(RuntimeError):
    """The bench could not be brought up: the text names the node, object and problem."""


@dataclass(frozen=True)
class CanBenchConfig:
    """Everything the CAN bench needs to know about the bus and the bench."""

    interface: str = "socketcan"  # any python-can interface: socketcan, virtual, pcan, ...
    channel: str = "can0"
    bitrate: int = 1_000_000  # bit/s
    left_node_id: int = 1
    right_node_id: int = 2
    loop_rate: float = 1000.0  # Hz: one SYNC per write()
    mode: str = "CST"  # "CST" cyclic synchronous torque, "CSV" cyclic synchronous velocity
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
        if self.mode not in p.MODES:
            raise ValueError(f"CanBenchConfig.mode: must be 'CST' or 'CSV', got {self.mode!r}")
        for name in ("left_node_id", "right_node_id"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 1 <= value <= 127:
                raise ValueError(f"CanBenchConfig.{name}: must be a node id 1..127, got {value!r}")
        if self.left_node_id == self.right_node_id:
            raise ValueError(f"CanBenchConfig.right_node_id: must differ from left_node_id "
                             f"({self.left_node_id})")
        for name in ("bitrate", "stale_frames", "bus_error_limit"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"CanBenchConfig.{name}: must be an integer > 0, got {value!r}")
        for name in ("loop_rate", "max_torque", "speed_limit", "torque_limit", "heartbeat_period",
                     "heartbeat_timeout", "feedback_timeout", "stop_ramp_time", "disable_timeout",
                     "sdo_timeout", "bringup_timeout", "max_bus_load"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0):
                raise ValueError(f"CanBenchConfig.{name}: must be a finite number > 0, "
                                 f"got {value!r}")
        if self.heartbeat_timeout <= self.heartbeat_period:
            raise ValueError(f"CanBenchConfig.heartbeat_timeout: must exceed heartbeat_period "
                             f"({self.heartbeat_period} s), got {self.heartbeat_timeout}")
        if not 1 <= round(self.heartbeat_period * 1000) <= 0xFFFF:
            raise ValueError(f"CanBenchConfig.heartbeat_period: must be 0.001..65.535 s, "
                             f"got {self.heartbeat_period}")
        _interpolation_period(self.period)  # the drives must be able to take the period

    @property
    def node_ids(self) -> tuple[int, int]:
        return self.left_node_id, self.right_node_id

    @property
    def period(self) -> float:
        return 1.0 / self.loop_rate


@dataclass(frozen=True)
class StopReport:
    """What stop() did. ``drive_states`` is the last CiA 402 state each drive reported."""

    reason: tuple[str, ...]  # the faults when stop() was called; empty for a normal end
    started: float  # s, on the loop's clock
    duration: float  # s
    ramp_cycles: int
    disable_cycles: int
    disabled: tuple[bool, bool]  # each drive confirmed it is disabled (or in FAULT)
    drive_states: tuple[str, str]
    error_codes: tuple[int | None, int | None]  # from EMCY, None if none was received


@dataclass(frozen=True)
class CanStats:
    """Counters of the cyclic exchange since bring-up."""

    cycles: int  # SYNCs sent since bring-up
    round_trips: int  # cycles whose feedback (both TPDO1 and both sprocket frames) came back
    round_trip_p50: float  # s, from write() to the last feedback frame of that cycle
    round_trip_p99: float
    round_trip_max: float
    lost_frames: int  # sensor frames missing by their counters
    error_frames: int
    bus_load: float  # expected, from the configuration


def expected_frames(config: CanBenchConfig, db: cantools.database.can.Database | None = None
                    ) -> list[FrameLoad]:
    """The frames the configuration puts on the bus, for the bus-load check."""
    db = db if db is not None else _load_dbc(config.dbc)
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


def expected_bus_load(config: CanBenchConfig) -> float:
    """The load check of the config: the expected load, or a ValueError saying what to change."""
    return check_bus_load(expected_frames(config), config.loop_rate, config.bitrate,
                          config.max_bus_load)


def _load_dbc(path: str | Path) -> cantools.database.can.Database:
    try:
        return cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ValueError(f"CanBenchConfig.dbc: cannot load {path}: {exc}") from exc


class _Drive:
    """The bench's view of one drive; the receive thread writes, the loop reads."""

    def __init__(self, side: str, node_id: int, eds: str | Path) -> None:
        self.side = side
        self.label = f"drive {side} (node {node_id})"
        self.node = canopen.BaseNode402(node_id, str(eds))
        self.rated = 1.0  # N·m per 1000 per mille, from 0x6076
        self.max_raw = 1000
        self.statusword: int | None = None
        self.rx_sync = 0  # SYNC count when TPDO1 last arrived
        self.rx_time = 0.0  # clock time when it arrived
        self.rx_mono = 0.0  # time.monotonic() then: the watchdog's, whatever the loop's clock
        self.heartbeat_time: float | None = None  # time.monotonic() of the last heartbeat
        self.heartbeat_state: int | None = None
        self.booted = False
        self.error_code: int | None = None
        self.vars: list[Any] = []  # RPDO1 variables in mapping order
        self.status_var: Any = None


class _Frame:
    """The bench's view of one DBC sensor frame."""

    def __init__(self, message: cantools.database.can.Message, timeout_cycles: int,
                 timeout: float) -> None:
        self.message = message
        self.label = f"sensor {message.name} (0x{message.frame_id:03X})"
        self.per_cycle = not message.cycle_time
        self.timeout_cycles = timeout_cycles
        self.timeout = timeout  # s
        self.checked = [s for s in message.signals if s.name not in ("Valid", "Counter")]
        self.counter: int | None = None
        self.stuck = 0
        self.rx_sync = 0
        self.rx_time = 0.0
        self.rx_mono = 0.0


class _ErrorFrames(can.Listener):
    """Sees the error frames that canopen's listener drops."""

    def __init__(self, on_error: Callable[[can.Message], None]) -> None:
        self._on_error = on_error

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error(msg)


class CanBench:
    """The Bench protocol over CAN (see the module docstring)."""

    def __init__(self, config: CanBenchConfig, clock: Clock) -> None:
        self.config = config
        self._clock = clock
        self._db = _load_dbc(config.dbc)
        self.bus_load = check_bus_load(expected_frames(config, self._db), config.loop_rate,
                                       config.bitrate, config.max_bus_load)
        self._period = config.period
        self._lock = threading.Lock()
        self._faults: dict[tuple[str, str], str] = {}
        self._running = False  # cyclic operation: the watchdog is armed
        self._holding = False  # SYNC and zero torque in the background until the first write
        self._hold_stop = threading.Event()
        self._hold_thread = threading.Thread()
        self._stop_started = False
        self.stop_report: StopReport | None = None
        self._sync_count = 0  # SYNCs of write() cycles (the watchdog counts in these)
        self.syncs_sent = 0  # every SYNC this bench has sent, the hold's included
        self._sync_at_start = 0
        self._speed = [0.0, 0.0]
        self._torque = [0.0, 0.0]
        self._steering = 0.0
        self._targets = [0, 0]  # last raw target (torque or velocity) per drive
        self._awaiting = 0
        self._cycle_start = 0.0
        self._round_trips: list[float] = []
        self._lost_frames = 0
        self._error_frames: deque[float] = deque()
        self._error_count = 0
        self._drives = tuple(_Drive(side, node_id, config.eds)
                             for side, node_id in zip(p.SIDES, config.node_ids, strict=True))
        self._frames = self._frame_watches()
        self._network = canopen.Network()
        self._network.NOTIFIER_CYCLE = 0.1  # s: lets close() return quickly
        self._network.listeners.append(_ErrorFrames(self._on_error_frame))
        try:
            self._bring_up()
        except BaseException:
            self._disconnect()
            raise

    # --- the Bench protocol ------------------------------------------------------------------

    def read(self) -> BenchSample:
        """The latest sensor values and every fault so far (the watchdog runs here).

        The sample's time is when its oldest part arrived (the earliest of the latest TPDO1s
        and sprocket frames, on the loop's clock), so its age shows how fresh the feedback is.
        """
        self._watch()
        with self._lock:
            faults = tuple(self._faults.values())
        arrived = min(min(d.rx_time for d in self._drives),
                      min(f.rx_time for f in self._frames.values() if f.per_cycle))
        return BenchSample(arrived, Pair(*self._speed), Pair(*self._torque), self._steering,
                           faults)

    def write(self, torque_command: Pair) -> None:
        """Load torque per side (N·m, > 0 brakes forward rotation), clamped to max_torque, sent
        as RPDO1 + SYNC. CST only; ignored after stop()."""
        if self.config.mode != "CST":
            raise RuntimeError("CanBench.write: the bench is in CSV mode, use write_velocity()")
        if self._stop_started:
            return
        limit = self.config.max_torque
        raw = []
        for drive, value in zip(self._drives, torque_command, strict=True):
            if not math.isfinite(value):
                raise ValueError(f"torque_command.{drive.side}: must be finite, got {value!r}")
            load = max(-limit, min(limit, float(value)))
            raw.append(p.torque_to_permille(-load, drive.rated))
        self._targets = raw
        self._send_cycle(p.CW_ENABLE_OPERATION, raw)

    def write_velocity(self, speed: Pair) -> None:
        """Target sprocket speed per side (rad/s), sent as RPDO1 + SYNC. CSV only."""
        if self.config.mode != "CSV":
            raise RuntimeError("CanBench.write_velocity: the bench is in CST mode, use write()")
        if self._stop_started:
            return
        raw = []
        for drive, value in zip(self._drives, speed, strict=True):
            if not math.isfinite(value):
                raise ValueError(f"speed.{drive.side}: must be finite, got {value!r}")
            raw.append(max(-(2**31), min(2**31 - 1, round(value / p.VELOCITY_UNIT))))
        self._targets = raw
        self._send_cycle(p.CW_ENABLE_OPERATION, raw)

    def stop(self) -> None:
        """Ramp the torque to zero, then disable the drives (bounded time, see stop_report)."""
        if self._stop_started:
            return
        self._stop_started = True
        with self._lock:
            reason = tuple(self._faults.values())
        started = self._clock.now()
        deadline = started
        ramp_cycles = max(1, math.ceil(self.config.stop_ramp_time * self.config.loop_rate))
        for k in range(1, ramp_cycles + 1):
            self._send_ramp(1.0 - k / ramp_cycles)
            deadline += self._period
            self._clock.wait_until(deadline)
        disable_from = self._sync_count + 1
        disable_cycles = 0
        while disable_cycles < self._timeout_cycles(self.config.disable_timeout):
            self._send_cycle(p.CW_SHUTDOWN, [0, 0], max_torque=0)
            disable_cycles += 1
            deadline += self._period
            self._clock.wait_until(deadline)
            if all(self._confirmed_disabled(d, disable_from) for d in self._drives):
                break
        self.stop_report = StopReport(
            reason=reason, started=started, duration=self._clock.now() - started,
            ramp_cycles=ramp_cycles, disable_cycles=disable_cycles,
            disabled=tuple(self._confirmed_disabled(d, disable_from) for d in self._drives),
            drive_states=tuple(self._state_of(d) for d in self._drives),
            error_codes=tuple(d.error_code for d in self._drives),
        )
        level = logging.WARNING if reason or not all(self.stop_report.disabled) else logging.INFO
        logger.log(level, "CAN bench stopped: %s", self.stop_report)

    # --- more than the protocol --------------------------------------------------------------

    @property
    def faults(self) -> tuple[str, ...]:
        with self._lock:
            return tuple(self._faults.values())

    def read_error_code(self, side: str) -> int:
        """The drive's error code 0x603F, over SDO (not for use inside the cycle)."""
        drive = self._drives[p.SIDES.index(side)]
        return self._sdo_read(drive, p.ERROR_CODE, None, "read 0x603F error code")

    def stats(self) -> CanStats:
        times = np.asarray(self._round_trips, dtype=float)
        p50, p99, worst = (np.percentile(times, [50, 99]).tolist() + [float(times.max())]
                           if times.size else (0.0, 0.0, 0.0))
        return CanStats(
            cycles=self._sync_count - self._sync_at_start, round_trips=int(times.size),
            round_trip_p50=p50, round_trip_p99=p99, round_trip_max=worst,
            lost_frames=self._lost_frames, error_frames=self._error_count,
            bus_load=self.bus_load,
        )

    def close(self) -> None:
        """Stop (if not yet) and leave the bus."""
        if self._running and not self._stop_started:
            self.stop()
        self._running = False
        if self._holding:
            self._release_hold()
        self._disconnect()

    def __enter__(self) -> CanBench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the cycle ---------------------------------------------------------------------------

    def _send_cycle(self, controlword: int, targets: list[int], max_torque: int | None = None
                    ) -> None:
        """RPDO1 to each drive, then SYNC: the drives apply the command on that SYNC."""
        try:
            for drive, target in zip(self._drives, targets, strict=True):
                # while holding, the hold thread sends this frame from now on, so a send of
                # it racing the release carries this command, not the held zero
                self._set_rpdo(drive, controlword, target, max_torque)
            if self._holding:
                self._release_hold()
            for drive in self._drives:
                drive.node.rpdo[1].transmit()
            self._cycle_start = self._clock.now()
            self._awaiting = 4  # TPDO1 of both drives and both sprocket frames
            self._sync_count += 1  # before the SYNC goes out: answers see the new count
            self.syncs_sent += 1
            self._network.sync.transmit()
        except Exception as exc:  # noqa: BLE001 - any send failure must trip, not crash the loop
            self._latch(("bus", "send"), f"CAN bus: send failed ({type(exc).__name__}: {exc})")

    @staticmethod
    def _set_rpdo(drive: _Drive, controlword: int, target: int, max_torque: int | None = None
                  ) -> None:
        values = [controlword, target]
        if len(drive.vars) == 3:  # CSV: max torque rides along
            values.append(drive.max_raw if max_torque is None else max_torque)
        for var, value in zip(drive.vars, values, strict=True):
            var.raw = value

    def _send_ramp(self, fraction: float) -> None:
        if self.config.mode == "CST":
            self._send_cycle(p.CW_ENABLE_OPERATION, [round(t * fraction) for t in self._targets])
        else:
            limit = min(d.max_raw for d in self._drives)
            self._send_cycle(p.CW_ENABLE_OPERATION, self._targets,
                             max_torque=round(limit * fraction))

    def _confirmed_disabled(self, drive: _Drive, since_sync: int) -> bool:
        return (drive.rx_sync >= since_sync and drive.statusword is not None
                and p.state_name(drive.statusword) not in ("OPERATION ENABLED",
                                                           "QUICK STOP ACTIVE"))

    def _state_of(self, drive: _Drive) -> str:
        return "NO FEEDBACK" if drive.statusword is None else p.state_name(drive.statusword)

    def _arrived(self, rx_sync: int, per_cycle: bool) -> None:
        """Round trip: the last of the cycle's feedback frames closes it."""
        if per_cycle and rx_sync != self._sync_count:
            self._awaiting -= 1
            if self._awaiting == 0 and self._running:
                self._round_trips.append(self._clock.now() - self._cycle_start)

    # --- receive callbacks (the network's receive thread) ------------------------------------

    def _on_tpdo(self, drive: _Drive, pdo_map: Any) -> None:
        statusword = drive.status_var.raw
        drive.statusword = statusword
        drive.rx_time, drive.rx_mono = self._clock.now(), time.monotonic()
        self._arrived(drive.rx_sync, per_cycle=True)
        drive.rx_sync = self._sync_count
        if not self._running:
            return
        state = p.state_name(statusword)
        if p.is_fault(statusword):
            self._latch((drive.side, "fault"), f"{drive.label}: FAULT (statusword "
                        f"0x{statusword:04X}); error code not received, read 0x603F")
        elif state != "OPERATION ENABLED" and not self._stop_started:
            self._latch((drive.side, "state"), f"{drive.label}: left OPERATION ENABLED, "
                        f"now {state} (statusword 0x{statusword:04X})")

    def _on_emcy(self, drive: _Drive, entry: canopen.emcy.EmcyError) -> None:
        if entry.code & 0xFF00 == 0:
            return  # error reset
        drive.error_code = entry.code
        if self._running:
            self._latch((drive.side, "fault"), f"{drive.label}: FAULT, emergency "
                        f"0x{entry.code:04X} ({entry.get_desc() or 'no description'})")

    def _on_heartbeat(self, drive: _Drive, can_id: int, data: bytearray, timestamp: float
                      ) -> None:
        state = data[0] & 0x7F
        drive.heartbeat_time = time.monotonic()
        drive.heartbeat_state = state
        if state == 0:
            drive.booted = True
        if self._running and state != _NMT_OPERATIONAL:
            what = "sent a boot-up message (it restarted)" if state == 0 else (
                f"reports NMT {_NMT_NAMES.get(state, state)}, expected OPERATIONAL")
            self._latch((drive.side, "nmt"), f"{drive.label}: {what}")

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        frame = self._frames[can_id]
        try:
            values = frame.message.decode(bytes(data), decode_choices=False)
        except Exception as exc:  # noqa: BLE001 - a malformed frame is a fault, not a crash
            self._latch((frame.label, "decode"), f"{frame.label}: cannot decode ({exc})")
            return
        self._count(frame, int(values["Counter"]))
        frame.rx_time, frame.rx_mono = self._clock.now(), time.monotonic()
        self._arrived(frame.rx_sync, frame.per_cycle)
        frame.rx_sync = self._sync_count
        if self._running:
            self._check_frame(frame, values)
        self._store(frame.message.name, values)

    def _count(self, frame: _Frame, counter: int) -> None:
        if frame.counter is not None:
            step = (counter - frame.counter) & 0xFF
            frame.stuck = frame.stuck + 1 if step == 0 else 0
            if step > 1:
                self._lost_frames += step - 1
        frame.counter = counter

    def _check_frame(self, frame: _Frame, values: dict[str, Any]) -> None:
        if frame.stuck >= self.config.stale_frames:
            self._latch((frame.label, "stale"), f"{frame.label}: stale, counter stuck at "
                        f"{frame.counter} for {frame.stuck} frames")
        if values["Valid"] == 0:
            self._latch((frame.label, "invalid"), f"{frame.label}: the sensor flags its "
                        f"reading invalid (Valid = 0)")
        for signal in frame.checked:
            value = values[signal.name]
            if not signal.minimum <= value <= signal.maximum:
                self._latch((frame.label, signal.name), f"{frame.label}: {signal.name} "
                            f"{value:g} {signal.unit} out of range "
                            f"[{signal.minimum:g}, {signal.maximum:g}]")

    def _store(self, name: str, values: dict[str, Any]) -> None:
        if name == p.STEERING_FRAME:
            self._steering = float(values["Angle"])
            return
        side = next(s for s, frame in p.SPROCKET_FRAMES.items() if frame == name)
        i = p.SIDES.index(side)
        self._speed[i], self._torque[i] = float(values["Speed"]), float(values["Torque"])
        if not self._running:
            return
        if abs(self._speed[i]) > self.config.speed_limit:
            self._latch((side, "speed"), f"sprocket {side}: speed {self._speed[i]:.2f} rad/s "
                        f"above the limit {self.config.speed_limit:g} rad/s")
        if abs(self._torque[i]) > self.config.torque_limit:
            self._latch((side, "torque"), f"sprocket {side}: flange torque "
                        f"{self._torque[i]:.0f} N·m above the limit "
                        f"{self.config.torque_limit:g} N·m")

    def _on_error_frame(self, msg: can.Message) -> None:
        self._error_count += 1
        if msg.arbitration_id & _CAN_ERR_BUSOFF:
            self._latch(("bus", "bus_off"), f"CAN bus: bus off (error frame class "
                        f"0x{msg.arbitration_id:03X})")
            return
        if msg.arbitration_id & _CAN_ERR_CRTL and len(msg.data) > 1 and msg.data[1] & 0x30:
            self._latch(("bus", "passive"), "CAN bus: controller error passive "
                        f"(error frame data 0x{msg.data[1]:02X})")
        now = self._clock.now()
        self._error_frames.append(now)
        while self._error_frames and now - self._error_frames[0] > 1.0:
            self._error_frames.popleft()
        if len(self._error_frames) > self.config.bus_error_limit:
            self._latch(("bus", "errors"), f"CAN bus: {len(self._error_frames)} error frames "
                        f"within 1 s (limit {self.config.bus_error_limit})")

    # --- watchdog ----------------------------------------------------------------------------

    def _watch(self) -> None:
        if not self._running or self._stop_started:
            return
        now, count = time.monotonic(), self._sync_count
        timeout = self.config.heartbeat_timeout
        cycles = self._timeout_cycles(self.config.feedback_timeout)
        silent = 0.5 * self.config.feedback_timeout  # s: see _missed
        for drive in self._drives:
            age = now - (drive.heartbeat_time if drive.heartbeat_time is not None else now)
            if age > timeout:
                self._latch((drive.side, "heartbeat"), f"{drive.label}: heartbeat lost (none "
                            f"for {1000 * age:.0f} ms, timeout {1000 * timeout:.0f} ms)")
            if _missed(count - drive.rx_sync, cycles, now - drive.rx_mono, silent):
                self._latch((drive.side, "feedback"), f"{drive.label}: no TPDO1 for "
                            f"{count - drive.rx_sync} SYNC cycles (timeout {cycles})")
        for frame in self._frames.values():
            if _missed(count - frame.rx_sync, frame.timeout_cycles, now - frame.rx_mono,
                       0.5 * frame.timeout):
                self._latch((frame.label, "timeout"), f"{frame.label}: no frame for "
                            f"{count - frame.rx_sync} SYNC cycles (timeout "
                            f"{frame.timeout_cycles})")
        notifier = self._network.notifier
        if notifier is not None and notifier.exception is not None:
            self._latch(("bus", "receive"), f"CAN bus: receiving stopped "
                        f"({type(notifier.exception).__name__}: {notifier.exception})")

    def _timeout_cycles(self, seconds: float) -> int:
        return max(1, math.ceil(seconds * self.config.loop_rate))

    def _latch(self, key: tuple[str, str], text: str) -> None:
        with self._lock:
            if key in self._faults:
                return
            self._faults[key] = text
        logger.error("CAN bench fault: %s", text)

    # --- bring-up ----------------------------------------------------------------------------

    def _frame_watches(self) -> dict[int, _Frame]:
        names = list(p.SPROCKET_FRAMES.values()) + [p.STEERING_FRAME]
        frames = {}
        for name in names:
            try:
                message = self._db.get_message_by_name(name)
            except KeyError as exc:
                raise ValueError(f"CanBenchConfig.dbc: {self.config.dbc} has no frame {name!r}"
                                 ) from exc
            cycle = (message.cycle_time or 0) / 1000.0
            seconds = max(self.config.feedback_timeout, 2.5 * cycle)
            frames[message.frame_id] = _Frame(message, self._timeout_cycles(seconds), seconds)
        return frames

    def _bring_up(self) -> None:
        self._connect()
        for drive in self._drives:
            self._reset_communication(drive)
        for drive in self._drives:
            self._configure(drive)
        for drive in self._drives:
            self._start_node(drive)
        self._enable()
        self._prime()
        self._hold()
        self._sync_at_start = self._sync_count
        self._running = True
        logger.info("CAN bench up: %s %s at %d kbit/s, %g Hz %s, expected bus load %.1f %%",
                    self.config.interface, self.config.channel, self.config.bitrate // 1000,
                    self.config.loop_rate, self.config.mode, 100 * self.bus_load)

    def _connect(self) -> None:
        for drive in self._drives:
            self._network.add_node(drive.node)
            drive.node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout
            # canopen's 402 waits (0.4 s a transition, 0.8 s in all) are too tight for a busy
            # computer: a transition gets bringup_timeout, the whole way twice that
            drive.node.TIMEOUT_SWITCH_STATE_SINGLE = self.config.bringup_timeout
            drive.node.TIMEOUT_SWITCH_STATE_FINAL = 2 * self.config.bringup_timeout
            drive.node.TIMEOUT_CHECK_TPDO = self.config.bringup_timeout
            heartbeat_id = 0x700 + drive.node.id
            self._network.subscribe(heartbeat_id, self._bind(self._on_heartbeat, drive))
            drive.node.emcy.add_callback(self._bind(self._on_emcy, drive))
        for frame_id in self._frames:
            self._network.subscribe(frame_id, self._on_frame)
        cfg = self.config
        try:
            self._network.connect(interface=cfg.interface, channel=cfg.channel,
                                  bitrate=cfg.bitrate)
        except Exception as exc:  # noqa: BLE001 - python-can raises many kinds here
            raise CanBenchError(f"CAN bus: cannot open interface {cfg.interface!r} channel "
                                f"{cfg.channel!r} at {cfg.bitrate} bit/s: {exc}") from exc

    @staticmethod
    def _bind(method: Callable[..., None], drive: _Drive) -> Callable[..., None]:
        return lambda *args: method(drive, *args)

    def _reset_communication(self, drive: _Drive) -> None:
        drive.booted = False
        drive.node.nmt.send_command(0x82)  # reset communication: PDOs back to the EDS defaults
        if not self._wait_for(lambda: drive.booted):
            raise CanBenchError(
                f"{drive.label}: no boot-up message within {self.config.bringup_timeout:g} s "
                f"after NMT reset communication; is the drive powered, on this bus "
                f"({self.config.channel}, {self.config.bitrate // 1000} kbit/s) and at node id "
                f"{drive.node.id}?")

    def _configure(self, drive: _Drive) -> None:
        device_type = self._sdo_read(drive, p.DEVICE_TYPE, None, "read 0x1000 device type")
        if device_type & 0xFFFF != p.CIA402_DEVICE_TYPE:
            raise CanBenchError(f"{drive.label}: not a CiA 402 drive (0x1000 device type = "
                                f"0x{device_type:08X})")
        mode = self.config.mode
        supported = self._sdo_read(drive, p.SUPPORTED_MODES, None, "read 0x6502 supported "
                                   "drive modes")
        if not supported & p.MODE_SUPPORT_BIT[mode]:
            raise CanBenchError(f"{drive.label}: does not support {p.MODE_NAMES[mode]} ({mode}):"
                                f" 0x6502 supported drive modes = 0x{supported:08X}")
        self._configure_torque(drive)
        self._configure_timing(drive)
        self._sdo_write(drive, p.MODES_OF_OPERATION, None, p.MODES[mode],
                        f"write 0x6060 modes of operation = {p.MODES[mode]} ({mode})")
        shown = self._sdo_read(drive, p.MODES_DISPLAY, None, "read 0x6061 modes of operation "
                               "display")
        if shown != p.MODES[mode]:
            raise CanBenchError(f"{drive.label}: 0x6061 modes of operation display = {shown} "
                                f"after writing {p.MODES[mode]} ({mode}) to 0x6060")
        self._map_pdos(drive)
        self._sdo_write(drive, p.HEARTBEAT_PRODUCER, None,
                        round(self.config.heartbeat_period * 1000),
                        "write 0x1017 producer heartbeat time")
        self._check_fault(drive)
        with _quiet_mode_warnings():
            drive.node.setup_402_state_machine(read_pdos=False)

    def _configure_torque(self, drive: _Drive) -> None:
        rated = self._sdo_read(drive, p.RATED_TORQUE, None, "read 0x6076 motor rated torque")
        if rated <= 0:
            raise CanBenchError(f"{drive.label}: 0x6076 motor rated torque is {rated} mN·m")
        drive.rated = rated / 1000.0
        drive.max_raw = min(32767, math.ceil(1000.0 * self.config.max_torque / drive.rated))
        self._sdo_write(drive, p.MAX_TORQUE, None, drive.max_raw,
                        f"write 0x6072 max torque = {drive.max_raw} per mille")

    def _configure_timing(self, drive: _Drive) -> None:
        period_us = round(self._period * 1e6)
        self._sdo_write(drive, p.CYCLE_PERIOD, None, period_us,
                        f"write 0x1006 communication cycle period = {period_us} µs")
        value, exponent = _interpolation_period(self._period)
        self._sdo_write(drive, p.INTERPOLATION_PERIOD, 1, value,
                        "write 0x60C2:01 interpolation time period value")
        self._sdo_write(drive, p.INTERPOLATION_PERIOD, 2, exponent,
                        "write 0x60C2:02 interpolation time index")

    def _map_pdos(self, drive: _Drive) -> None:
        node_id = drive.node.id
        for n in range(1, 4):  # RPDO2-4 and TPDO2-4 off
            self._sdo_write(drive, 0x1400 + n, 1, 0x80000000 | (0x200 + 0x100 * n + node_id),
                            f"write 0x{0x1400 + n:04X}:01 (disable RPDO{n + 1})")
            self._sdo_write(drive, 0x1800 + n, 1, 0x80000000 | (0x180 + 0x100 * n + node_id),
                            f"write 0x{0x1800 + n:04X}:01 (disable TPDO{n + 1})")
        rpdo, tpdo = drive.node.rpdo[1], drive.node.tpdo[1]
        drive.vars = self._map(drive, rpdo, "RPDO1", 0x200 + node_id,
                               p.RPDO_MAPPING[self.config.mode])
        drive.status_var = self._map(drive, tpdo, "TPDO1", 0x180 + node_id, p.TPDO_MAPPING)[0]
        tpdo.add_callback(self._bind(self._on_tpdo, drive))

    def _map(self, drive: _Drive, pdo_map: Any, name: str, cob_id: int,
             entries: tuple[tuple[int, int], ...]) -> list[Any]:
        pdo_map.clear()
        variables = []
        for index, bits in entries:
            var = pdo_map.add_variable(index, 0, bits)
            if var is None:
                raise CanBenchError(f"{drive.label}: the EDS {self.config.eds} has no object "
                                    f"0x{index:04X} to map into {name}")
            variables.append(var)
        pdo_map.cob_id, pdo_map.trans_type, pdo_map.enabled = cob_id, 1, True
        content = ", ".join(f"0x{i:04X} {v.name}" for (i, _), v in zip(entries, variables,
                                                                        strict=True))
        self._sdo(drive, f"configure {name} mapping ({content}) at COB-ID 0x{cob_id:03X}",
                  pdo_map.save)
        return variables

    def _check_fault(self, drive: _Drive) -> None:
        statusword = self._sdo_read(drive, p.STATUSWORD, None, "read 0x6041 statusword")
        if not p.is_fault(statusword):
            return
        code = self._sdo_read(drive, p.ERROR_CODE, None, "read 0x603F error code")
        drive.error_code = code
        if not self.config.reset_faults:
            raise CanBenchError(f"{drive.label}: in FAULT (0x603F error code 0x{code:04X}) and "
                                f"reset_faults is off")
        logger.warning("%s: in FAULT (error code 0x%04X) at start-up, resetting", drive.label,
                       code)

    def _start_node(self, drive: _Drive) -> None:
        drive.node.nmt.send_command(0x01)  # start remote node
        if not self._wait_for(lambda: drive.heartbeat_state == _NMT_OPERATIONAL):
            state = _NMT_NAMES.get(drive.heartbeat_state, drive.heartbeat_state)
            raise CanBenchError(f"{drive.label}: no heartbeat reporting NMT OPERATIONAL within "
                                f"{self.config.bringup_timeout:g} s of NMT start (last: {state})")

    def _enable(self) -> None:
        """402 state machine to OPERATION ENABLED with SYNC and RPDO1 sent in the background."""
        self._hold(p.CW_DISABLE_VOLTAGE)
        try:
            for drive in self._drives:
                try:
                    drive.node.check_statusword()  # start from the state the drive is in
                    drive.node.state = "OPERATION ENABLED"
                except (RuntimeError, ValueError) as exc:
                    raise CanBenchError(self._enable_failure(drive, exc)) from exc
        finally:
            self._release_hold()

    def _hold(self, controlword: int = p.CW_ENABLE_OPERATION) -> None:
        """SYNC and RPDO1 (zero torque) from a background thread, so that the drives' SYNC
        monitoring is satisfied between bring-up and the loop's first write()."""
        for drive in self._drives:
            self._set_rpdo(drive, controlword, 0)
            # sent by the hold thread: canopen's 402 node must not send it on a state change
            drive.node.rpdo[1].period = self._period
        self._hold_stop = threading.Event()
        self._hold_thread = threading.Thread(target=self._hold_cycles, args=(self._hold_stop,),
                                             daemon=True, name="CAN bench hold")
        self._holding = True
        self._hold_thread.start()

    def _hold_cycles(self, stop: threading.Event) -> None:
        due = time.monotonic()
        while not stop.is_set():
            try:
                for drive in self._drives:
                    drive.node.rpdo[1].transmit()
                self.syncs_sent += 1
                self._network.sync.transmit()
            except Exception as exc:  # noqa: BLE001 - a send failure is a fault, not a crash
                self._latch(("bus", "send"), f"CAN bus: send failed ({type(exc).__name__}: {exc})")
                return
            due += self._period
            stop.wait(max(0.0, due - time.monotonic()))

    def _release_hold(self) -> None:
        """Ends the hold; returns once its last frame is out, so none follows the caller's."""
        self._holding = False
        self._hold_stop.set()
        self._hold_thread.join()

    def _enable_failure(self, drive: _Drive, exc: Exception) -> str:
        state = self._state_of(drive)
        text = f"{drive.label}: could not reach OPERATION ENABLED ({exc}); state {state}"
        if state == "FAULT":
            code = drive.error_code
            text += (f", error code 0x{code:04X}" if code is not None else "") + (
                " (the fault persists after fault reset)" if self.config.reset_faults else "")
        return text

    def _prime(self) -> None:
        """Cycles with zero torque until every drive and sensor frame has answered."""
        first = self._sync_count + 1
        end = time.monotonic() + self.config.bringup_timeout
        while time.monotonic() < end:
            self._send_cycle(p.CW_ENABLE_OPERATION, [0, 0])
            time.sleep(self._period)
            if self._missing(first) == []:
                return
        raise CanBenchError(f"no answer to SYNC within {self.config.bringup_timeout:g} s of "
                            f"start-up from: {', '.join(self._missing(first))}; are those "
                            f"nodes on the bus?")

    def _missing(self, since_sync: int) -> list[str]:
        missing = [d.label + " TPDO1" for d in self._drives if d.rx_sync < since_sync]
        return missing + [f.label for f in self._frames.values() if f.rx_sync < since_sync]

    def _wait_for(self, condition: Callable[[], bool]) -> bool:
        end = time.monotonic() + self.config.bringup_timeout
        while not condition():
            if time.monotonic() > end:
                return False
            time.sleep(0.001)
        return True

    # --- SDO with clear errors ---------------------------------------------------------------

    def _sdo(self, drive: _Drive, what: str, action: Callable[[], Any]) -> Any:
        try:
            return action()
        except SdoAbortedError as exc:
            raise CanBenchError(f"{drive.label}: SDO {what} aborted by the drive: {exc}"
                                ) from exc
        except SdoCommunicationError as exc:
            raise CanBenchError(f"{drive.label}: SDO {what}: no valid response ({exc}); is the "
                                f"drive on the bus at node id {drive.node.id}?") from exc
        except KeyError as exc:
            raise CanBenchError(f"{drive.label}: SDO {what}: the EDS {self.config.eds} has no "
                                f"such object ({exc})") from exc

    def _sdo_entry(self, drive: _Drive, index: int, subindex: int | None) -> Any:
        entry = drive.node.sdo[index]
        return entry if subindex is None else entry[subindex]

    def _sdo_read(self, drive: _Drive, index: int, subindex: int | None, what: str) -> int:
        return self._sdo(drive, what, lambda: self._sdo_entry(drive, index, subindex).raw)

    def _sdo_write(self, drive: _Drive, index: int, subindex: int | None, value: int,
                   what: str) -> None:
        def write() -> None:
            self._sdo_entry(drive, index, subindex).raw = value
        self._sdo(drive, what, write)

    def _disconnect(self) -> None:
        try:
            if self._network.bus is not None:
                self._network.disconnect()
        except Exception as exc:  # noqa: BLE001 - leaving the bus must not mask the first error
            logger.warning("CAN bench: error while leaving the bus: %s", exc)


def _missed(cycles: int, timeout_cycles: int, seconds: float, min_seconds: float) -> bool:
    """Feedback is missing: for more than ``timeout_cycles`` SYNC cycles (a paused loop sends
    none, so it is not a fault) and for at least ``min_seconds`` (half the timeout): a loop
    that fell behind catches up with cycles back to back, far faster than half their period,
    and the feedback of a frame with its own cycle time cannot keep pace with those."""
    return cycles > timeout_cycles and seconds >= min_seconds


class _DropModeWarnings(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "Operation Mode" not in record.getMessage()


@contextmanager
def _quiet_mode_warnings() -> Iterator[None]:
    """canopen warns that 0x6060/0x6061 are not in a PDO: by design, the mode is set once over
    SDO at bring-up and never changes in the cycle."""
    log, drop = logging.getLogger("canopen.profiles.p402"), _DropModeWarnings()
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)


def _interpolation_period(period: float) -> tuple[int, int]:
    """0x60C2: period = value x 10^index s, value an UNSIGNED8."""
    for exponent in range(-3, -7, -1):
        value = period / 10.0**exponent
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return round(value), exponent
    raise ValueError(f"CanBenchConfig.loop_rate: the period {period} s cannot be written to "
                     f"0x60C2 (value 1..255 times 10^-3..10^-6 s)")

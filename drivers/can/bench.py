"""The CAN bench: core.bench_interface.Bench over CiA 402 load drives and DBC sensor frames.

Lifecycle (ros2_control's configure -> activate -> deactivate -> cleanup):

- ``CanBench(config, clock)`` configures offline: it loads the DBC and the EDS and makes the
  bus-load check, and touches no bus;
- ``activate()`` opens the python-can interface and channel and brings the drives up
  (drivers/can/bringup.py): OPERATION ENABLED under SYNC, zero torque held until the first
  command;
- ``deactivate()`` stops (the ramp below) and ends the cyclic exchange; a bench is activated
  once;
- ``close()`` deactivates if needed and leaves the bus. ``with CanBench(...) as bench:``
  activates on entry and closes on exit.

Each ``write()`` sends RPDO1 to both drives followed by one SYNC: the drives apply the command
on that SYNC and answer with TPDO1 (statusword, torque actual), the sensor node with its
sprocket frames. ``read()`` returns the latest decoded values at once (it never waits), so what
it reports is the answer to the previous cycle's SYNC; its ``time`` is when the oldest of those
frames arrived. The clock only timestamps: a loop may pass a RealTimeClock that it restarts at
t = 0 when its run begins (``start_run(reset_time=True)``). ``first_command_sync`` is the
number of the SYNC that carried the first command (an emulated plant can start its time there,
see drivers/can/rehearsal.py). The feedback's checks are drivers/can/watchdog.py's.

``stop()`` ramps the torque to zero over ``stop_ramp_time`` (in CST the target torque, in CSV
the max torque 0x6072), then sends shutdown until the drives confirm they are disabled or
``disable_timeout`` passes: it returns within stop_ramp_time + disable_timeout (+ a cycle). What
happened is in ``stop_report``.

``halt()`` is the stop from another thread (the worker's reader, on an e-stop, while the loop
may be stuck): zero torque and shutdown at once, sent from the caller's thread until the drives
confirm or ``disable_timeout`` passes. Every cycle goes out under the exchange lock and, once
halted, only halt()'s own: the loop's writes and its stop() send nothing, so no later cycle
enables a drive again. The watchdog stops judging the feedback then (a disabled drive is what
was asked for).

``CanDrives`` is the exchange; ``CanBench`` commands it by torque (CST), as the loop does, and
``CanVelocityBench`` by speed in CSV (``write_velocity``): not a core Bench, it has no write.

Load torque (the Bench's sign: positive brakes forward rotation) is sent to the drives as the
negative target torque, see the EDS header for the units.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from core.bench_interface import BenchSample, Clock
from core.pair import Pair
from core.validation import in_range
from drivers.can import protocol as p
from drivers.can.bringup import BringUp, CanBenchError
from drivers.can.bus_log import BusLog, LoggedNetwork
from drivers.can.config import CanBenchConfig, expected_bus_load, load_dbc
from drivers.can.file_check import require_files
from drivers.can.watchdog import DriveView, ErrorFrames, Watchdog

logger = logging.getLogger(__name__)

__all__ = ["CanBench", "CanBenchConfig", "CanBenchError", "CanDrives", "CanStats",
           "CanVelocityBench",
           "RoundTrips", "StopReport", "can_metrics", "open_can_bench"]

ROUND_TRIP_WINDOW = 65_536  # round trips kept for the percentiles: about a minute at 1 kHz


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
    # s, from write() to the last feedback frame of that cycle: the percentiles over the last
    # ROUND_TRIP_WINDOW round trips, the maximum over all
    round_trip_p50: float
    round_trip_p99: float
    round_trip_max: float
    lost_frames: int  # sensor frames missing by their counters
    error_frames: int
    bus_load: float  # expected, from the configuration


class RoundTrips:
    """Round-trip times in bounded memory: the last ``window`` in a ring (for percentiles),
    the count and the maximum of all (a run at 1 kHz would otherwise keep 3.6 million floats an
    hour). One writer (the receive thread); a reader sees a consistent enough snapshot."""

    def __init__(self, window: int = ROUND_TRIP_WINDOW) -> None:
        self._size = int(in_range("window", window, 1))
        self._ring = np.zeros(self._size)
        self.count = 0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        self._ring[self.count % self._size] = seconds
        self.count += 1
        if seconds > self.max:
            self.max = seconds

    def recent(self) -> np.ndarray:
        """The last min(count, window) round trips (in no particular order)."""
        return self._ring[:min(self.count, self._size)].copy()

    def percentiles(self, q: list[float]) -> list[float]:
        """Percentiles ``q`` of the recent round trips; zeros if there are none."""
        recent = self.recent()
        return np.percentile(recent, q).tolist() if recent.size else [0.0] * len(q)


class CanDrives(BringUp, Watchdog):
    """The cyclic exchange with the two drives and the sensor node: lifecycle, read(), stop(),
    statistics (see the module docstring). A subclass commands it in its ``MODE``: CanBench by
    torque, CanVelocityBench by speed."""

    MODE = ""
    MODES: tuple[str, ...] = ()  # the modes it runs in: MODE, and its fallback

    def __init__(self, config: CanBenchConfig, clock: Clock) -> None:
        if config.mode not in self.MODES:
            other = "CanVelocityBench" if config.mode in p.VELOCITY_MODES else "CanBench"
            raise ValueError(f"CanBenchConfig.mode: {type(self).__name__} runs in {self.MODE}, "
                             f"got {config.mode!r} (use {other})")
        self.config = config
        self._clock = clock
        self._db = load_dbc(config.dbc)
        require_files(config.eds, config.dbc, config.mode, config.node_ids)
        self.bus_load = expected_bus_load(config, self._db)
        self._period = config.period
        self._lock = threading.Lock()
        self._faults: dict[tuple[str, str], str] = {}
        self._activated = False  # activate() succeeded: read and write work
        self._deactivated = False  # deactivate() or close() ran: a bench is activated once
        self._running = False  # cyclic operation: the watchdog is armed
        self._holding = False  # SYNC and zero torque in the background until the first write
        self._hold_stop = threading.Event()
        self._hold_thread = threading.Thread()
        self._stop_started = False
        self._exchange = threading.RLock()  # one cycle at a time: the loop's or halt()'s
        self._halted = False  # halt() ran: only its cycles go out
        self.stop_report: StopReport | None = None
        self._sync_count = 0  # SYNCs of write() cycles (the watchdog counts in these)
        self.syncs_sent = 0  # every SYNC this bench has sent, the hold's included
        self.first_command_sync: int | None = None  # the SYNC of the first command
        # told that number just before that SYNC goes out (a plant in another process starts
        # there, see drivers/can/rehearsal.py)
        self.on_first_command: Callable[[int], None] | None = None
        self.set_point_rate: float | None = None  # Hz, PT or PV by SDO: measured at bring-up
        self._sync_at_start = 0
        self._speed = [0.0, 0.0]
        self._torque = [0.0, 0.0]
        self._steering = 0.0
        self._targets = [0, 0]  # last raw target (torque or velocity) per drive
        self._awaiting = 0
        self._cycle_start = 0.0
        self._round_trips = RoundTrips()
        self._lost_frames = 0
        self._error_frames: deque[float] = deque()
        self._error_count = 0
        self._drives = tuple(DriveView(side, node_id, config.eds)
                             for side, node_id in zip(p.SIDES, config.node_ids, strict=True))
        self._frames = self._frame_watches()
        self._network = LoggedNetwork()  # not connected until activate()
        self.bus_log: BusLog | None = None
        self._network.NOTIFIER_CYCLE = 0.1  # s: lets close() return quickly
        self._network.listeners.append(ErrorFrames(self._on_error_frame))

    # --- the lifecycle -----------------------------------------------------------------------

    def activate(self) -> None:
        """Open the bus and bring the drives up (drivers/can/bringup.py); on failure the bus
        is left again and CanBenchError says what is wrong. Idempotent while active."""
        if self._activated:
            return
        if self._deactivated:
            raise RuntimeError("CanBench.activate: this bench was deactivated; a CanBench is "
                               "activated once, make a new one")
        try:
            self._bring_up()
        except BaseException:
            self._disconnect()
            raise
        self._activated = True

    def deactivate(self) -> None:
        """Stop (ramp, disable) if not yet, and end the cyclic exchange; the bus stays open."""
        if self._activated and not self._stop_started:
            self.stop()
        self._running = False
        if self._holding:
            self._release_hold()
        self._activated = False
        self._deactivated = True

    def record_bus(self, path: str | Path) -> BusLog:
        """Record the bus traffic (every frame sent and received, from the bring-up on) to
        ``path``, .blf or .asc (drivers/can/bus_log.py); before activate(). The file is
        complete once the bench is closed."""
        if self._activated or self._deactivated:
            raise RuntimeError("CanBench.record_bus: call it before activate()")
        self.bus_log = BusLog(path)
        self._network.record(self.bus_log)
        return self.bus_log

    def close(self) -> None:
        """Deactivate and leave the bus (and close the bus log); idempotent."""
        self.deactivate()
        self._disconnect()
        if self.bus_log is not None:
            self.bus_log.stop()

    def __enter__(self) -> CanDrives:
        self.activate()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def active(self) -> bool:
        return self._activated

    def _check_active(self, what: str) -> None:
        if not self._activated:
            raise RuntimeError(f"{type(self).__name__}.{what}: the bench is not active; call "
                               f"activate() first")

    # --- the Bench protocol ------------------------------------------------------------------

    def read(self) -> BenchSample:
        """The latest sensor values and every fault so far (the watchdog runs here).

        The sample's time is when its oldest part arrived (the earliest of the latest TPDO1s
        and sprocket frames, on the loop's clock), so its age shows how fresh the feedback is.
        """
        if not self._activated:
            self._check_active("read")
        if not self._halted:  # halted, the drives leave OPERATION ENABLED as asked
            self._watch()
        with self._lock:
            faults = tuple(self._faults.values())
        arrived = min(min(d.rx_time for d in self._drives),
                      min(f.rx_time for f in self._frames.values() if f.per_cycle))
        return BenchSample(arrived, Pair(*self._speed), Pair(*self._torque), self._steering,
                           faults)

    def stop(self) -> None:
        """Ramp the torque to zero, then disable the drives (bounded time, see stop_report)."""
        if self._stop_started or not self._activated:
            return  # before activation no drive is enabled: nothing to stop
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

    def halt(self) -> str:
        """Disable the drives now, from any thread (see the module docstring); what it did."""
        with self._exchange:
            if self._halted or not self._activated:
                return "CAN bench: " + ("already halted" if self._halted else "not active")
            self._halted = self._stop_started = True
            with self._lock:
                reason = tuple(self._faults.values())
        if self._holding:
            self._release_hold()
        started, due = self._clock.now(), time.monotonic()
        disable_from = self._sync_count + 1
        cycles = 0
        while cycles < self._timeout_cycles(self.config.disable_timeout):
            self._send_cycle(p.CW_SHUTDOWN, [0, 0], max_torque=0, halt=True)
            cycles += 1
            due += self._period
            time.sleep(max(0.0, due - time.monotonic()))  # not the loop's clock: its thread's
            if all(self._confirmed_disabled(d, disable_from) for d in self._drives):
                break
        disabled = tuple(self._confirmed_disabled(d, disable_from) for d in self._drives)
        states = tuple(self._state_of(d) for d in self._drives)
        self.stop_report = StopReport(
            reason=reason, started=started, duration=self._clock.now() - started,
            ramp_cycles=0, disable_cycles=cycles, disabled=disabled, drive_states=states,
            error_codes=tuple(d.error_code for d in self._drives),
        )
        logger.warning("CAN bench halted: %s", self.stop_report)
        verdict = "drives disabled" if all(disabled) else "drives NOT confirmed disabled"
        return f"CAN bench: {verdict} after {cycles} cycles ({', '.join(states)})"

    # --- more than the protocol --------------------------------------------------------------

    @property
    def faults(self) -> tuple[str, ...]:
        with self._lock:
            return tuple(self._faults.values())

    def report_fault(self, source: str, text: str) -> None:
        """A fault found outside the bench's own checks (the emulated nodes' process ended):
        read() reports it from now on, so the loop stops as for any fault."""
        self._latch(("external", source), text)

    def read_error_code(self, side: str) -> int:
        """The drive's error code 0x603F, over SDO (not for use inside the cycle)."""
        drive = self._drives[p.SIDES.index(side)]
        return self._sdo_read(drive, p.ERROR_CODE, None, "read 0x603F error code")

    def stats(self) -> CanStats:
        trips = self._round_trips
        p50, p99 = trips.percentiles([50, 99])
        return CanStats(
            cycles=self._sync_count - self._sync_at_start, round_trips=trips.count,
            round_trip_p50=p50, round_trip_p99=p99, round_trip_max=trips.max,
            lost_frames=self._lost_frames, error_frames=self._error_count,
            bus_load=self.bus_load,
        )

    # --- the cycle ---------------------------------------------------------------------------

    def _command(self, raw: list[int]) -> None:
        """A command cycle of the loop: the first one ends the hold and is numbered."""
        if not self._activated:
            self._check_active("write")
        if self._holding:  # its SYNCs end here, so the next one sent is this command's
            self._release_hold()
        if self.first_command_sync is None:
            self.first_command_sync = self.syncs_sent + 1
            if self.on_first_command is not None:
                self.on_first_command(self.first_command_sync)
        self._targets = raw
        self._send_cycle(p.CW_ENABLE_OPERATION, raw)

    def _send_cycle(self, controlword: int, targets: list[int], max_torque: int | None = None,
                    *, halt: bool = False) -> None:
        """RPDO1 to each drive, then SYNC: the drives apply the command on that SYNC. Once
        halted, only halt()'s cycles go out."""
        with self._exchange:
            if self._halted and not halt:
                return
            self._send_cycle_unlocked(controlword, targets, max_torque)

    def _send_cycle_unlocked(self, controlword: int, targets: list[int],
                             max_torque: int | None) -> None:
        try:
            for drive, target in zip(self._drives, targets, strict=True):
                # while holding, the hold thread sends this frame from now on, so a send of
                # it racing the release carries this command, not the held zero
                self._set_rpdo(drive, controlword, target, max_torque)
            if self._holding:
                self._release_hold()
            for drive, target in zip(self._drives, targets, strict=True):
                if drive.sdo_target and target != drive.sdo_last:
                    self._send_target_by_sdo(drive, target)
            for drive in self._drives:
                drive.node.rpdo[1].transmit()
            self._cycle_start = self._clock.now()
            self._awaiting = 4  # TPDO1 of both drives and both sprocket frames
            self._sync_count += 1  # before the SYNC goes out: answers see the new count
            self.syncs_sent += 1
            self._network.sync.transmit()
        except Exception as exc:  # noqa: BLE001 - any send failure must trip, not crash the loop
            self._latch(("bus", "send"), f"CAN bus: send failed ({type(exc).__name__}: {exc})")

    def _set_rpdo(self, drive: DriveView, controlword: int, target: int,
                  max_torque: int | None = None) -> None:
        values = [controlword] if drive.sdo_target else [controlword, target]
        if self.config.mode in p.VELOCITY_MODES:  # max torque rides along
            values.append(drive.max_raw if max_torque is None else max_torque)
        for var, value in zip(drive.vars, values, strict=True):
            var.raw = value

    def _send_ramp(self, fraction: float) -> None:
        if self.config.mode in p.TORQUE_MODES:
            self._send_cycle(p.CW_ENABLE_OPERATION, [round(t * fraction) for t in self._targets])
        else:
            limit = min(d.max_raw for d in self._drives)
            self._send_cycle(p.CW_ENABLE_OPERATION, self._targets,
                             max_torque=round(limit * fraction))

    def _send_target_by_sdo(self, drive: DriveView, target: int) -> None:
        """PT or PV on a drive that cannot map its target (0x6071, 0x60FF): the set-point by
        SDO, before the cycle's SYNC."""
        index, name = p.SET_POINT[self.config.mode]
        try:
            drive.node.sdo[index].raw = target
            drive.sdo_last = target
        except (SdoAbortedError, SdoCommunicationError) as exc:
            self._latch((drive.side, "sdo"), f"{drive.label}: SDO write 0x{index:04X} {name} "
                        f"failed ({exc})")

    def _confirmed_disabled(self, drive: DriveView, since_sync: int) -> bool:
        return (drive.rx_sync >= since_sync and drive.statusword is not None
                and p.state_name(drive.statusword) not in ("OPERATION ENABLED",
                                                           "QUICK STOP ACTIVE"))

    def _state_of(self, drive: DriveView) -> str:
        return "NO FEEDBACK" if drive.statusword is None else p.state_name(drive.statusword)

    def _arrived(self, rx_sync: int, per_cycle: bool) -> None:
        """Round trip: the last of the cycle's feedback frames closes it."""
        if per_cycle and rx_sync != self._sync_count:
            self._awaiting -= 1
            if self._awaiting == 0 and self._running:
                self._round_trips.add(self._clock.now() - self._cycle_start)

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


class CanBench(CanDrives):
    """The Bench protocol over CAN: the drives in CST (or, on a drive without it, profile
    torque PT) follow the loop's load torque."""

    MODE = "CST"
    MODES = p.TORQUE_MODES

    def write(self, torque_command: Pair) -> None:
        """Load torque per side (N·m, > 0 brakes forward rotation), clamped to max_torque, sent
        as RPDO1 + SYNC; ignored after stop()."""
        if self._stop_started:
            return
        limit = self.config.max_torque
        raw = []
        for drive, value in zip(self._drives, torque_command, strict=True):
            if not math.isfinite(value):
                raise ValueError(f"torque_command.{drive.side}: must be finite, got {value!r}")
            load = max(-limit, min(limit, float(value)))
            raw.append(p.torque_to_permille(-load, drive.rated))
        self._command(raw)


class CanVelocityBench(CanDrives):
    """The CAN exchange in CSV (or, on a drive without it, profile velocity PV): the drives'
    own speed loops follow ``write_velocity``.

    Not a core.bench_interface.Bench: it has no ``write`` (the loop commands torque), so it
    cannot stand in for one.
    """

    MODE = "CSV"
    MODES = p.VELOCITY_MODES

    def write_velocity(self, speed: Pair) -> None:
        """Target sprocket speed per side (rad/s), sent as RPDO1 + SYNC; ignored after stop()."""
        if self._stop_started:
            return
        raw = []
        for drive, value in zip(self._drives, speed, strict=True):
            if not math.isfinite(value):
                raise ValueError(f"speed.{drive.side}: must be finite, got {value!r}")
            raw.append(max(-(2**31), min(2**31 - 1, round(value / p.VELOCITY_UNIT))))
        self._command(raw)


def open_can_bench(config: CanBenchConfig, clock: Clock) -> CanDrives:
    """The bench class of ``config.mode`` (CST, PT: CanBench; CSV, PV: CanVelocityBench),
    configured."""
    cls = CanVelocityBench if config.mode in CanVelocityBench.MODES else CanBench
    return cls(config, clock)


def can_metrics(bench: CanDrives) -> dict[str, float | int | bool]:
    """The CAN side of a run's metrics: round trip, lost and error frames, bus load, stop."""
    stats = bench.stats()
    metrics: dict[str, float | int | bool] = {
        f"can_{name}": value for name, value in dataclasses.asdict(stats).items()}
    if bench.set_point_rate is not None:
        metrics["can_set_point_rate"] = bench.set_point_rate
    report = bench.stop_report
    if report is not None:
        metrics["can_stop_duration"] = report.duration
        metrics["can_drives_disabled"] = all(report.disabled)
    return metrics

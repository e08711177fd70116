"""The CAN bench's feedback and watchdog: what the receive thread does with each frame.

A fault text (in BenchSample.faults) names the node or frame and the problem; faults latch and
the first text of each kind is kept: heartbeat lost or not OPERATIONAL, no TPDO or sensor frame
for more than the timeout (counted in SYNC cycles, so a paused loop is not a fault, and also at
least half the timeout in time, so the cycles a late loop runs back to back to catch up are not
either), a drive in FAULT (EMCY or statusword) or out of OPERATION ENABLED, a stale sensor
frame (its counter stuck), a value outside the DBC range or flagged invalid, speed or flange
torque above the configured limits, bus off, too many error frames, a failed send. The
watchdog's times are time.monotonic(), whatever the loop's clock does.

``Watchdog`` is a part of CanBench (drivers/can/bench.py), split off to keep each concern in
one file: it works on the bench's state (``config``, ``_drives``, ``_frames``, ``_lock``,
``_faults``, ``_running``, ``_stop_started``, ``_sync_count``, the readings) and the heartbeat
comes through canopen's own NMT master (``nmt.add_heartbeat_callback``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import canopen
import cantools

from drivers.can import protocol as p

logger = logging.getLogger("drivers.can.bench")

NMT_OPERATIONAL = 5
NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
_CAN_ERR_CRTL, _CAN_ERR_BUSOFF = 0x0004, 0x0040  # SocketCAN error classes (error frame id)


class DriveView:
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
        self.sdo_target = False  # PT/PV on a drive that cannot map its target: the target by SDO
        self.sdo_last: int | None = None  # the target last written by SDO
        self.status_var: Any = None


class FrameView:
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


class ErrorFrames(can.Listener):
    """Sees the error frames that canopen's listener drops."""

    def __init__(self, on_error: Callable[[can.Message], None]) -> None:
        self._on_error = on_error

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error(msg)


def _missed(cycles: int, timeout_cycles: int, seconds: float, min_seconds: float) -> bool:
    """Feedback is missing: for more than ``timeout_cycles`` SYNC cycles (a paused loop sends
    none, so it is not a fault) and for at least ``min_seconds`` (half the timeout): a loop
    that fell behind catches up with cycles back to back, far faster than half their period,
    and the feedback of a frame with its own cycle time cannot keep pace with those."""
    return cycles > timeout_cycles and seconds >= min_seconds


class Watchdog:
    """Receive callbacks and the watchdog of a CanBench (see the module docstring)."""

    config: Any
    _drives: tuple[DriveView, DriveView]
    _frames: dict[int, FrameView]

    def _frame_watches(self) -> dict[int, FrameView]:
        names = list(p.SPROCKET_FRAMES.values()) + [p.STEERING_FRAME]
        frames = {}
        for name in names:
            try:
                message = self._db.get_message_by_name(name)
            except KeyError as exc:
                raise ValueError(f"CanBenchConfig.dbc: {self.config.dbc} has no frame "
                                 f"{name!r}") from exc
            cycle = (message.cycle_time or 0) / 1000.0
            seconds = max(self.config.feedback_timeout, 2.5 * cycle)
            frames[message.frame_id] = FrameView(message, self._timeout_cycles(seconds), seconds)
        return frames

    def _on_tpdo(self, drive: DriveView, pdo_map: Any) -> None:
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

    def _on_emcy(self, drive: DriveView, entry: canopen.emcy.EmcyError) -> None:
        if entry.code & 0xFF00 == 0:
            return  # error reset
        drive.error_code = entry.code
        if self._running:
            self._latch((drive.side, "fault"), f"{drive.label}: FAULT, emergency "
                        f"0x{entry.code:04X} ({entry.get_desc() or 'no description'})")

    def _on_heartbeat(self, drive: DriveView, state: int) -> None:
        """canopen's NMT master calls this with each heartbeat's state (toggle bit masked)."""
        drive.heartbeat_time = time.monotonic()
        drive.heartbeat_state = state
        if state == 0:
            drive.booted = True
        if self._running and state != NMT_OPERATIONAL:
            what = "sent a boot-up message (it restarted)" if state == 0 else (
                f"reports NMT {NMT_NAMES.get(state, state)}, expected OPERATIONAL")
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

    def _count(self, frame: FrameView, counter: int) -> None:
        if frame.counter is not None:
            step = (counter - frame.counter) & 0xFF
            frame.stuck = frame.stuck + 1 if step == 0 else 0
            if step > 1:
                self._lost_frames += step - 1
        frame.counter = counter

    def _check_frame(self, frame: FrameView, values: dict[str, Any]) -> None:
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

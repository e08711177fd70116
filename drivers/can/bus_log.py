"""A CAN bench's bus traffic recorded with python-can's loggers (BLF or ASC, by the file's suffix:
the formats CANalyzer, SavvyCAN and asammdf read), decodable with cantools and the bench's DBC.

Every frame the bench receives (the drives' TPDOs, heartbeats, EMCYs and SDO answers, the sensor
frames, error frames) comes through canopen's notifier to ``BusLog`` as a listener; the frames it
sends itself (SYNC, RPDOs, SDO requests, NMT) the bus does not hand back, so ``LoggedNetwork``
logs each as it sends it (``is_rx=False``). A thread of the log's own writes them.
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from pathlib import Path

import can
import canopen

LOG_SUFFIXES = (".blf", ".asc")
logger = logging.getLogger(__name__)


class BusLog(can.Listener):
    """Writes every frame it is given to ``path`` (.blf or .asc) from a thread of its own: the
    receive thread and the loop only queue a frame (the writer formats, and BLF compresses,
    which must not stall a cycle)."""

    def __init__(self, path: str | Path) -> None:
        if Path(path).suffix.lower() not in LOG_SUFFIXES:
            raise ValueError(f"CAN log {path}: must end in {' or '.join(LOG_SUFFIXES)}")
        self.path = Path(path)
        self._writer = can.Logger(str(path))
        self._queue: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self._stop_lock = threading.Lock()
        self._stopped = False
        self.frames = 0  # written
        self.error: str | None = None  # why recording stopped early
        self._thread = threading.Thread(target=self._write, daemon=True, name="CAN log writer")
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def sent(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """A frame the bench sent."""
        self._queue.put(can.Message(
            timestamp=time.time(), arbitration_id=can_id, data=data, is_remote_frame=remote,
            is_extended_id=can_id > 0x7FF, is_rx=False))

    def _write(self) -> None:
        failed = False
        while (msg := self._queue.get()) is not None:
            if failed:
                continue  # drain: the writer is gone
            if msg.channel is not None:
                # BLF takes a channel name's trailing digits for its 16-bit channel number (a
                # virtual channel "trackbench-...123456" would not fit): one bus, one channel
                msg = copy.copy(msg)
                msg.channel = None
            try:
                self._writer.on_message_received(msg)
                self.frames += 1
            except Exception as exc:  # noqa: BLE001 - a log that fails must not stop a run
                self.error, failed = f"{type(exc).__name__}: {exc}", True
                logger.error("CAN log %s: recording stopped (%s)", self.path, self.error)
        try:
            self._writer.stop()
        except Exception as exc:  # noqa: BLE001 - as above
            self.error = self.error or f"{type(exc).__name__}: {exc}"
            logger.error("CAN log %s: could not be closed (%s)", self.path, self.error)

    def stop(self) -> None:
        """Write what is queued, then flush and close the file; idempotent."""
        with self._stop_lock:
            if not self._stopped:
                self._stopped = True
                self._queue.put(None)
        self._thread.join()


class LoggedNetwork(canopen.Network):
    """A canopen network that hands each frame it sends to ``bus_log`` (when set)."""

    def __init__(self) -> None:
        super().__init__()
        self.bus_log: BusLog | None = None

    def record(self, log: BusLog) -> None:
        """Log every frame from now on (call before connect: the notifier takes the listeners
        then)."""
        self.bus_log = log
        self.listeners.append(log)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        log = self.bus_log
        if log is not None:
            log.sent(can_id, bytes(data), remote)

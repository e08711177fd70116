"""The clock of an emulated plant behind the CAN nodes: held at 0 until the loop's first command
reaches the nodes, then real time or one period per SYNC (see drivers/can/rehearsal.py)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

PlantTiming = Literal["realtime", "sync"]


class PlantClock:
    """Time of an emulated plant: 0 until it starts, then seconds of real time since; or, with
    ``sync_period``, ``sync_period`` per SYNC since (see the module docstring).

    ``start()`` starts it now; ``start_at_sync(n)`` at the nodes' n-th SYNC, which they report
    through ``on_sync`` as they process it (SYNCs still queued for them when the loop starts
    must not move the plant); ``start_sync`` asks for that number when none was given (a
    CanBench's ``first_command_sync``, None until its first command).
    """

    def __init__(self, sync_period: float | None = None,
                 start_sync: Callable[[], int | None] | None = None) -> None:
        if sync_period is not None and not 0 < sync_period < 1.0:
            raise ValueError(f"sync_period: must be None or in (0, 1) s, got {sync_period!r}")
        self.sync_period = sync_period
        self.start_sync = start_sync
        self._origin: float | None = None
        self._start_sync: int | None = None
        self._syncs = 0  # SYNCs since the start

    @property
    def started(self) -> bool:
        return self._origin is not None

    @property
    def armed(self) -> bool:
        return self._start_sync is not None or self.started

    def start(self) -> None:
        if self._origin is None:
            self._origin = time.perf_counter()

    def start_at_sync(self, number: int) -> None:
        if not self.armed:
            self._start_sync = number

    def on_sync(self, number: int) -> None:
        """The nodes process their ``number``-th SYNC (before reading the plant)."""
        if self._start_sync is None and self.start_sync is not None:
            self._start_sync = self.start_sync()
        if self._start_sync is None or number < self._start_sync:
            return
        self.start()
        self._syncs = number - self._start_sync

    def now(self) -> float:
        origin = self._origin
        if origin is None:
            return 0.0
        if self.sync_period is not None:
            return self._syncs * self.sync_period
        return time.perf_counter() - origin

    def wait_until(self, t: float) -> None:
        """For the Clock protocol: the plant never waits."""
        if not self.started:
            raise RuntimeError("PlantClock.wait_until: the clock has not started")
        time.sleep(max(0.0, t - self.now()))

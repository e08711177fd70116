"""A real-time clock for the loop: monotonic deadlines, sleep-then-spin, per-run lateness.

``RealTimeClock`` implements core.bench_interface.Clock on ``time.perf_counter`` (CLOCK_MONOTONIC
on Linux; the origin is the clock's creation, so the loop's time starts near 0). ``wait_until``
sleeps until ``spin_time`` before the deadline (the OS wakes a sleeping thread up to ~100 µs
late) and spins for the rest.

Between ``start_run()`` and ``end_run()`` (or inside ``with clock.run():``) the clock

- keeps the garbage collector out of the cycle: a young-generation collection and
  ``gc.freeze()`` before the run (a full collection would stall every thread for tens of ms
  while the bench already holds its drives enabled), ``gc.disable()`` during it, a
  young-generation collection only in the idle part of a wait (when at least ``gc_slack`` is
  left before the deadline), and a full collection after the run (stop the bench first);
- asks for SCHED_FIFO and ``mlockall`` (future pages locked as they are first touched, see
  ``_mlockall``) when the process is allowed them, and logs one clear line either way. The
  calling thread (the loop) gets ``priority``; every other thread of the process at the start
  of the run gets ``priority - 1``: with the GIL, a normal-priority I/O
  thread preempted by another process while it holds the lock would stall the loop for a
  scheduler slice (milliseconds). Threads started during the run inherit their creator's
  policy;
- records every wait's lateness (return time - deadline) and returns a ``LatenessStats``, the
  run metrics to store with the run. Memory stays bounded however long the run: the cycles,
  the maximum, overruns and missed periods are counted exactly; the percentiles come from at
  most LATENESS_SAMPLES samples (8 bytes each), all of them up to that many cycles, then every
  2nd, 4th, ... (the kept samples are thinned by half each time the buffer fills).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno as errno_module
import gc
import logging
import math
import os
import threading
import time
from array import array
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace

import numpy as np

logger = logging.getLogger(__name__)

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4  # <sys/mman.h> on Linux
LATENESS_SAMPLES = 1 << 18  # kept for the percentiles: 2 MiB, 4.4 min of cycles at 1 kHz


@dataclass(frozen=True)
class LatenessStats:
    """Lateness of one run's waits, in seconds. An overrun is a wait whose deadline had already
    passed when it was called (the cycle's work did not fit in its period), except the run's
    first wait when its deadline is the run's start or before (a loop's t = 0: its first period
    starts there, there was no work before it to be late); a missed period is a wait that
    returned a whole period or more after its deadline (a cycle was lost)."""

    cycles: int
    period: float | None  # s, the loop period the run was counted against (None: not given)
    p50: float
    p99: float
    p999: float
    max: float
    overruns: int
    missed_periods: int
    realtime_scheduling: bool  # SCHED_FIFO was granted
    memory_locked: bool  # mlockall was granted

    def as_metrics(self) -> dict[str, float | int | bool | None]:
        """A flat dict (seconds, counts, flags) to store as run metrics."""
        return {f"lateness_{k}" if k in ("p50", "p99", "p999", "max") else k: v
                for k, v in asdict(self).items()}


def lateness_stats(
    lateness: Sequence[float],
    overruns: int,
    period: float | None = None,
    *,
    realtime_scheduling: bool = False,
    memory_locked: bool = False,
) -> LatenessStats:
    """Percentiles of the lateness samples (s); zeros for an empty run."""
    if overruns < 0:
        raise ValueError(f"overruns: must be >= 0, got {overruns}")
    if period is not None and not (math.isfinite(period) and period > 0):
        raise ValueError(f"period: must be a finite number > 0, got {period!r}")
    values = np.asarray(lateness, dtype=float)
    if values.size == 0:
        p50 = p99 = p999 = worst = 0.0
    else:
        p50, p99, p999 = (float(x) for x in np.percentile(values, [50.0, 99.0, 99.9]))
        worst = float(values.max())
    missed = 0 if period is None else int(np.count_nonzero(values >= period))
    return LatenessStats(
        cycles=int(values.size), period=period, p50=p50, p99=p99, p999=p999, max=worst,
        overruns=overruns, missed_periods=missed, realtime_scheduling=realtime_scheduling,
        memory_locked=memory_locked,
    )


class RealTimeClock:
    """Wall-clock time for the loop (see the module docstring)."""

    def __init__(
        self,
        period: float | None = None,
        *,
        spin_time: float = 0.0002,
        gc_slack: float = 0.0005,
        realtime: bool = True,
        priority: int = 50,
        lock_memory: bool = True,
    ) -> None:
        if period is not None and not (math.isfinite(period) and period > 0):
            raise ValueError(f"RealTimeClock.period: must be a finite number > 0, got {period!r}")
        for name, value in (("spin_time", spin_time), ("gc_slack", gc_slack)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"RealTimeClock.{name}: must be a finite number >= 0, "
                                 f"got {value!r}")
        if not 2 <= priority <= 99:
            raise ValueError(f"RealTimeClock.priority: must be in 2..99, got {priority!r}")
        self.period = period
        self.spin_time = spin_time
        self.gc_slack = gc_slack
        self.realtime = realtime
        self.priority = priority
        self.lock_memory = lock_memory
        self._t0 = time.perf_counter()
        self._reset_counts()
        self._in_run = False
        self._first_wait = False  # the next wait is the run's first
        self._run_start = 0.0  # clock time of the run's start
        self._gc_was_enabled = True
        self._saved_scheduler: tuple[int, int] | None = None
        self._saved_threads: dict[int, tuple[int, int]] = {}  # native id -> (policy, priority)
        self._memory_locked = False
        self.last_stats: LatenessStats | None = None

    # the Clock protocol

    def now(self) -> float:
        """Seconds since the clock was created (monotonic; safe to call from any thread)."""
        return time.perf_counter() - self._t0

    def wait_until(self, t: float) -> None:
        """Return at time t: sleep until spin_time before it, then spin."""
        remaining = t - self.now()
        first, self._first_wait = self._first_wait, False
        if remaining <= 0.0:
            if self._in_run:
                if not (first and t <= self._run_start):  # see LatenessStats
                    self._overruns += 1
                self._note(-remaining)
            time.sleep(0)  # late: still let the I/O threads have the GIL for a moment
            return
        if self._in_run and remaining > self.gc_slack and gc.get_count()[0] > 0:
            gc.collect(0)  # the idle part of the cycle: young objects only, frozen heap untouched
            remaining = t - self.now()
        if remaining > self.spin_time:
            time.sleep(remaining - self.spin_time)
        perf, t_abs = time.perf_counter, t + self._t0
        while perf() < t_abs:
            pass
        if self._in_run:
            self._note(self.now() - t)

    def _note(self, late: float) -> None:
        """One wait's lateness: counted exactly, kept for the percentiles every stride-th."""
        self._cycles += 1
        if late > self._max:
            self._max = late
        if self.period is not None and late >= self.period:
            self._missed += 1
        self._skip -= 1
        if self._skip > 0:
            return
        self._skip = self._stride
        self._lateness.append(late)
        if len(self._lateness) >= LATENESS_SAMPLES:  # thin by half: bounded memory
            self._lateness = self._lateness[::2]
            self._stride *= 2
            self._skip = self._stride

    def _reset_counts(self) -> None:
        self._lateness = array("d")
        self._overruns = self._cycles = self._missed = 0
        self._max = 0.0
        self._stride = self._skip = 1

    # runs

    def start_run(self, reset_time: bool = False) -> None:
        """Begin a run: reset the statistics, take the GC out of the cycle, ask for real time.

        ``reset_time``: the clock reads 0 now, for a loop that counts its deadlines from t = 0
        (core/loop.py). Anything else on this clock sees time jump back, so an emulated plant
        should then have a clock of its own.
        """
        if self._in_run:
            raise RuntimeError("RealTimeClock.start_run: a run is already in progress")
        self._reset_counts()
        gc.collect(1)
        gc.freeze()  # everything alive now is never scanned again during the run
        self._gc_was_enabled = gc.isenabled()
        gc.disable()
        if self.realtime:
            self._enter_realtime()
        if reset_time:
            self._t0 = time.perf_counter()
        self._run_start = self.now()
        self._first_wait = self._in_run = True

    def end_run(self) -> LatenessStats:
        """End the run: restore scheduling and GC, collect, and return the run's statistics."""
        if not self._in_run:
            raise RuntimeError("RealTimeClock.end_run: no run in progress")
        self._in_run = False
        realtime_scheduling = self._saved_scheduler is not None
        memory_locked = self._memory_locked
        self._leave_realtime()
        gc.unfreeze()
        if self._gc_was_enabled:
            gc.enable()
        gc.collect()
        stats = lateness_stats(
            self._lateness, self._overruns, self.period,
            realtime_scheduling=realtime_scheduling, memory_locked=memory_locked,
        )
        # the exact counts (the kept samples may be a thinned subset of a long run)
        self.last_stats = replace(stats, cycles=self._cycles, max=self._max,
                                  missed_periods=self._missed)
        return self.last_stats

    @contextmanager
    def run(self, reset_time: bool = False) -> Iterator[RealTimeClock]:
        """``with clock.run():`` start_run() ... end_run(); the stats are in ``last_stats``."""
        self.start_run(reset_time)
        try:
            yield self
        finally:
            self.end_run()

    # real-time scheduling and memory locking (Linux; logged and skipped elsewhere)

    def _enter_realtime(self) -> None:
        granted = []
        try:
            self._saved_scheduler = _set_fifo(0, self.priority)
            granted.append(f"SCHED_FIFO priority {self.priority}")
        except (AttributeError, OSError) as exc:  # no such call here, or EPERM
            logger.warning("real-time clock: SCHED_FIFO not granted (%s); running with normal "
                           "scheduling, expect more lateness", _reason(exc))
        else:
            self._saved_threads = _raise_other_threads(self.priority - 1)
            if self._saved_threads:
                granted.append(f"{len(self._saved_threads)} other threads at priority "
                               f"{self.priority - 1}")
        if self.lock_memory:
            error = _mlockall()
            if error is None:
                self._memory_locked = True
                granted.append("memory locked (mlockall)")
            else:
                logger.warning("real-time clock: mlockall not granted (%s); pages may be "
                               "swapped or faulted in during the run", error)
        if granted:
            logger.info("real-time clock: %s", ", ".join(granted))

    def _leave_realtime(self) -> None:
        for tid, (policy, priority) in self._saved_threads.items():
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(priority))
            except OSError:
                pass  # the thread has ended
        self._saved_threads = {}
        if self._saved_scheduler is not None:
            policy, priority = self._saved_scheduler
            try:
                os.sched_setscheduler(0, policy, os.sched_param(priority))
            except OSError as exc:
                logger.warning("real-time clock: could not restore scheduling (%s)", _reason(exc))
            self._saved_scheduler = None
        if self._memory_locked:
            _munlockall()
            self._memory_locked = False


def _set_fifo(tid: int, priority: int) -> tuple[int, int]:
    """SCHED_FIFO for a thread (0: the calling one); returns its previous (policy, priority)."""
    saved = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    return saved


def _raise_other_threads(priority: int) -> dict[int, tuple[int, int]]:
    saved = {}
    for thread in threading.enumerate():
        tid = thread.native_id
        if thread is threading.current_thread() or tid is None:
            continue
        try:
            saved[tid] = _set_fifo(tid, priority)
        except OSError as exc:
            logger.warning("real-time clock: thread %r stays at normal scheduling (%s)",
                           thread.name, _reason(exc))
    return saved


def _reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


def _mlockall() -> str | None:
    """Lock current and future pages; None on success, else why not.

    Pages not yet touched, current and future, are locked as they are first touched
    (MCL_ONFAULT, Linux 4.4 on; those already in memory are locked now), not all at once when
    they are mapped: with MCL_FUTURE alone every new mapping is faulted in whole by
    the mmap call, and CPython's allocator maps a 1 MiB arena whenever it runs out (and unmaps
    an empty one), so every second or two one loop period spent ~300 µs faulting in 256 pages
    (issue 18, goal 2). A kernel without MCL_ONFAULT (EINVAL) gets MCL_FUTURE alone."""
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        return "mlockall is not available on this system"
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
        return None
    if ctypes.get_errno() == errno_module.EINVAL and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        return None
    errno = ctypes.get_errno()
    return f"{os.strerror(errno)} (errno {errno})"


def _munlockall() -> None:
    libc = _libc()
    if libc is not None and hasattr(libc, "munlockall"):
        libc.munlockall()

"""A stall sentinel: a process that only sleeps and notes when it woke late, to tell the
machine's stalls from a loop's own.

    .venv/bin/python -m bench.stall_sentinel 60   # 60 s; its stalls on standard output

A loop's overrun can be its own (its work, a lock, the GIL, a page fault) or the machine's:
on a VM the host may stop the guest's vCPUs for milliseconds (both at once: no interrupt, no
timer, no scheduling in the guest), and every thread wakes late together. A second process
that does nothing but sleep 1 ms at a time, at SCHED_FIFO just below the loop's threads (48:
it must not delay them, and it is above the emulated nodes' 45), sees the machine's stalls and
none of the loop's: an overrun of the loop at the same time as one of its stalls is the
machine's (``machine_share``). Its cost: a wake-up a millisecond (~1 % of a core). At the
loop's own priority it raised the bare clock's lateness p99 from ~0.5 to 10-14 µs (it woke on
the spinning loop's CPU), so it stays below.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

STALL = 1e-3  # s: a wait that returns this late, or a sentinel's sleep that wakes this late


def sentinel(seconds: float, period: float = 1e-3, priority: int = 48) -> None:
    """Another process that only sleeps, ``period`` at a time, at SCHED_FIFO ``priority``
    (when granted; see the module docstring); on standard output, one line per sleep that woke
    STALL or more late: its deadline and wake time (CLOCK_MONOTONIC, s). It takes no GIL of
    the loop's and does no work, so a stall it sees at the same time as the loop is the
    machine's (the VM's vCPUs not running, an interrupt storm), not the loop's software."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    gc.collect()
    gc.freeze()
    gc.disable()
    signal.signal(signal.SIGTERM, _end)  # Sentinel.close(): the stalls, then exit
    perf, stalls = time.perf_counter, []
    due = start = perf()
    try:
        while due - start < seconds:
            due += period
            remaining = due - perf()
            if remaining > 0:
                time.sleep(remaining)
            woke = perf()
            if woke - due >= STALL:
                stalls.append((due, woke))
                due = woke  # one stall, not the periods it covered
    except _Ended:
        pass
    for due, woke in stalls:
        print(f"{due:.6f} {woke:.6f}")


class _Ended(Exception):
    pass


def _end(signum: int, frame: object) -> None:
    raise _Ended


class Sentinel:
    """``sentinel`` in a process of its own, started for at most ``seconds``; ``close()`` ends
    it and returns its stalls."""

    def __init__(self, seconds: float) -> None:
        self._process = subprocess.Popen(
            [sys.executable, "-m", "bench.stall_sentinel", str(seconds)],
            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
        self._stalls: list[tuple[float, float]] | None = None

    def close(self) -> list[tuple[float, float]]:
        if self._stalls is None:
            self._process.terminate()
            out, _ = self._process.communicate()
            self._stalls = [(float(a), float(b)) for a, b in
                            (line.split() for line in out.splitlines() if line.strip())]
        return self._stalls


def machine_share(overruns: list[tuple[float, float]], stalls: list[tuple[float, float]],
                  period: float) -> int:
    """How many of a loop's ``overruns`` (deadline, entered) overlap one of the sentinel's
    ``stalls`` (deadline, woke): the overrun from its previous deadline to its late entry, the
    stall from a period before it to twice its length and two periods after it (the loop
    catches up on the periods a stall took, one period's slack at a time)."""
    return sum(any(due - period <= woke + 2 * (woke - s_due) + 2 * period
                   and entered >= s_due - period for s_due, woke in stalls)
               for due, entered in overruns)


if __name__ == "__main__":
    sentinel(float(sys.argv[1]))

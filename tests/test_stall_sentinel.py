"""bench/stall_sentinel.py: the machine's stalls told from a loop's own overruns."""

from __future__ import annotations

import os
import signal
import time

import pytest

from bench.stall_sentinel import STALL, Sentinel, machine_share

pytestmark = pytest.mark.integration  # the sentinel runs in a subprocess

PERIOD = 2e-3


@pytest.mark.unit
def test_overruns_in_or_just_after_a_stall_are_the_machines() -> None:
    stalls = [(10.0, 10.004)]  # the sentinel slept through 4 ms from t = 10 s
    overruns = [
        (10.002, 10.0041),  # its deadline passed inside the stall
        (10.004, 10.0062),  # the loop catching up on the periods the stall took
        (10.5, 10.5003),  # long after: the loop's own
        (9.9, 9.9001),  # before
    ]
    assert machine_share(overruns, stalls, PERIOD) == 2
    assert machine_share(overruns, [], PERIOD) == 0


def test_the_sentinel_reports_a_stopped_machine() -> None:
    """A process stopped for 50 ms is, to the sentinel, a machine that stopped: it reports one
    stall that covers the stop (and perhaps others of a busy machine)."""
    sentinel = Sentinel(30.0)
    time.sleep(1.0)  # its interpreter up and sleeping
    os.kill(sentinel._process.pid, signal.SIGSTOP)
    stopped = time.perf_counter()
    time.sleep(0.05)
    resumed = time.perf_counter()
    os.kill(sentinel._process.pid, signal.SIGCONT)
    time.sleep(0.1)
    stalls = sentinel.close()
    assert any(due <= stopped + STALL and woke >= resumed for due, woke in stalls), stalls

"""core.realtime_clock: deadlines, per-run statistics, GC and real-time set-up and their logs."""

from __future__ import annotations

import ctypes
import errno
import gc
import logging
import os

import pytest

from core import realtime_clock
from core.realtime_clock import LatenessStats, RealTimeClock, lateness_stats

pytestmark = pytest.mark.unit


def test_lateness_percentiles_overruns_and_missed_periods() -> None:
    lateness = [i * 1e-6 for i in range(1000)]  # 0 .. 999 µs
    lateness[-1] = 2.5e-3  # one wait returned more than a period late
    stats = lateness_stats(lateness, overruns=3, period=1e-3)
    assert stats.cycles == 1000
    assert stats.p50 == pytest.approx(499.5e-6)
    assert stats.p99 == pytest.approx(989.01e-6)
    assert stats.max == 2.5e-3
    assert stats.overruns == 3
    assert stats.missed_periods == 1


def test_empty_run_and_bad_input() -> None:
    stats = lateness_stats([], 0)
    assert (stats.cycles, stats.p99, stats.max, stats.missed_periods) == (0, 0.0, 0.0, 0)
    with pytest.raises(ValueError, match="overruns"):
        lateness_stats([], -1)
    with pytest.raises(ValueError, match="period"):
        lateness_stats([], 0, period=0.0)
    with pytest.raises(ValueError, match="RealTimeClock.spin_time"):
        RealTimeClock(spin_time=-1.0)
    with pytest.raises(ValueError, match="RealTimeClock.priority"):
        RealTimeClock(priority=100)


def test_metrics_are_flat() -> None:
    metrics = lateness_stats([1e-6, 2e-6], 0, 1e-3).as_metrics()
    assert set(metrics) == {"cycles", "period", "lateness_p50", "lateness_p99", "lateness_p999",
                            "lateness_max", "overruns", "missed_periods", "realtime_scheduling",
                            "memory_locked"}


def test_wait_until_never_returns_early_and_counts_every_wait() -> None:
    clock = RealTimeClock(period=0.002, realtime=False)
    with clock.run():
        t = clock.now()
        for _ in range(20):
            t += 0.002
            clock.wait_until(t)
            assert clock.now() >= t
        clock.wait_until(t - 1.0)  # a deadline already past: an overrun, returns at once
    stats = clock.last_stats
    assert isinstance(stats, LatenessStats)
    assert stats.cycles == 21
    assert stats.overruns >= 1
    assert stats.max >= 1.0  # the overrun's lateness
    assert stats.period == 0.002


def test_the_first_wait_at_the_runs_start_is_not_an_overrun() -> None:
    """A loop counting from t = 0 waits for t = 0 first, a deadline that has passed by the
    time it is called: that is the run's start, not an overrun; any later past deadline is."""
    clock = RealTimeClock(period=0.002, realtime=False)
    with clock.run(reset_time=True):
        clock.wait_until(0.0)
        clock.wait_until(0.002)
        clock.wait_until(0.002)  # passed: an overrun
    stats = clock.last_stats
    assert stats is not None
    assert (stats.cycles, stats.overruns) == (3, 1)
    with clock.run(reset_time=True):
        clock.wait_until(0.002)
        clock.wait_until(0.0)  # the run's start, but not its first wait
    assert clock.last_stats is not None and clock.last_stats.overruns == 1


class _FakeLibc:
    """mlockall's flags recorded; EINVAL for MCL_ONFAULT when ``onfault`` is False."""

    def __init__(self, onfault: bool) -> None:
        self.onfault = onfault
        self.calls: list[int] = []

    def mlockall(self, flags: int) -> int:
        self.calls.append(flags)
        if flags & 4 and not self.onfault:
            ctypes.set_errno(errno.EINVAL)
            return -1
        return 0


@pytest.mark.parametrize(("onfault", "calls"), [(True, [1 | 2 | 4]), (False, [1 | 2 | 4, 1 | 2])])
def test_future_pages_are_locked_as_they_are_touched(monkeypatch: pytest.MonkeyPatch,
                                                     onfault: bool, calls: list[int]) -> None:
    """MCL_ONFAULT: a new mapping (CPython's 1 MiB arenas) is not faulted in whole by its
    mmap inside a loop period; a kernel without it gets MCL_CURRENT | MCL_FUTURE."""
    libc = _FakeLibc(onfault)
    monkeypatch.setattr(realtime_clock, "_libc", lambda: libc)
    assert realtime_clock._mlockall() is None
    assert libc.calls == calls


def test_gc_is_out_of_the_run_and_restored() -> None:
    clock = RealTimeClock(realtime=False)
    assert gc.isenabled()
    clock.start_run()
    try:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    finally:
        clock.end_run()
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_reset_time_starts_the_run_at_zero() -> None:
    clock = RealTimeClock(realtime=False)
    clock.wait_until(0.01)
    with clock.run(reset_time=True):
        assert 0.0 <= clock.now() < 0.01
    with pytest.raises(RuntimeError, match="no run"):
        clock.end_run()


def test_refused_realtime_is_logged(monkeypatch: pytest.MonkeyPatch,
                                    caplog: pytest.LogCaptureFixture) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime_clock, "_mlockall", lambda: "Operation not permitted (errno 1)")
    clock = RealTimeClock(period=0.001)
    with caplog.at_level(logging.WARNING, logger="core.realtime_clock"), clock.run():
        pass
    text = caplog.text
    assert "SCHED_FIFO not granted (PermissionError" in text
    assert "mlockall not granted (Operation not permitted (errno 1))" in text
    assert clock.last_stats is not None
    assert not clock.last_stats.realtime_scheduling
    assert not clock.last_stats.memory_locked


def test_granted_realtime_is_logged_and_undone(monkeypatch: pytest.MonkeyPatch,
                                               caplog: pytest.LogCaptureFixture) -> None:
    calls: list[tuple[int, int, int]] = []
    monkeypatch.setattr(os, "sched_getscheduler", lambda tid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda tid, policy, param: calls.append((tid, policy,
                                                                 param.sched_priority)))
    monkeypatch.setattr(realtime_clock, "_mlockall", lambda: None)
    monkeypatch.setattr(realtime_clock, "_munlockall", lambda: None)
    clock = RealTimeClock(priority=60)
    with caplog.at_level(logging.INFO, logger="core.realtime_clock"), clock.run():
        assert calls[0] == (0, os.SCHED_FIFO, 60)  # the loop's thread first
        assert all(prio == 59 for _, policy, prio in calls[1:] if policy == os.SCHED_FIFO)
    assert "SCHED_FIFO priority 60" in caplog.text
    assert "memory locked (mlockall)" in caplog.text
    assert calls[-1][0] == 0 and calls[-1][1] == os.SCHED_OTHER  # restored at the end
    assert clock.last_stats is not None and clock.last_stats.realtime_scheduling


def test_a_long_run_keeps_bounded_samples_and_exact_counts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(realtime_clock, "LATENESS_SAMPLES", 16)
    clock = RealTimeClock(period=1e-3, realtime=False)
    with clock.run():
        for i in range(1000):  # what wait_until records, without its timing: 0 .. 999 µs
            clock._note(i * 1e-6)
        clock._note(5e-3)  # one missed period, the worst
    stats = clock.last_stats
    assert len(clock._lateness) < 16  # thinned, not grown
    assert (stats.cycles, stats.missed_periods, stats.max) == (1001, 1, 5e-3)
    assert 350e-6 < stats.p50 < 650e-6  # the thinned samples still span the run

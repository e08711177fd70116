"""The CAN bench over emulated nodes in real time: lateness, overruns, CPU, round trip, bus load.

    .venv/bin/python -m bench.bench_can_loop                 # the loop, 30 s per rate and nodes
    .venv/bin/python -m bench.bench_can_loop --seconds 60 --check  # exit 1 if a target is missed
    .venv/bin/python -m bench.bench_can_loop --rates 500 --nodes unix
    .venv/bin/python -m bench.bench_can_loop --mode roundtrip  # the CAN exchange alone
    .venv/bin/python -m bench.bench_can_loop --mode all        # both

Loop (the default mode). For each rate (500 Hz, 1 kHz): first the bare clock, the same waits
with no work and no CAN (``--baseline-seconds``, default 5), then the full two-layer loop
(core/loop.py: upper layer at 100 Hz, lower layer at the rate) as the server's bench worker
runs it (an ``emulated-can`` bench, a RealTimeClock run from the loop's first wait, SCHED_FIFO
and mlockall when granted) on the ramp-steering profile cut to ``--seconds`` (the 50 m turn on
the 10° circular ramp from 5 m/s, the 2000 N·m pulse halfway), once per ``--nodes``: ``unix``,
the emulated nodes in a process of their own (the kind's default), and ``virtual``, in the
loop's process. All in one run, so the ratios compare like with like.

Reported per run: lateness (p50, p99, p99.9, max), overruns (a wait whose deadline had passed)
and missed periods; the ratio loop p99 / bare p99; CPU time per period, metered by the clock:
the loop thread's own outside its waits (``time.thread_time``: read, both layers, write),
the loop process's (every thread, the loop's waits left out: the CAN receive thread's too) and
the nodes' process's (/proc); the round trip and the frames lost.

Overruns beside the machine's stalls: the bare clock's and the loop's overruns a minute and
their waits that returned 1 ms or more late, side by side, and, unless ``--no-sentinel``, how
many of the loop's overruns came while a stall sentinel (bench/stall_sentinel.py: another
process that only sleeps 1 ms at a time) was stalled too: those are the machine's (a VM whose
vCPUs the host stopped); the rest are the loop's own or a stall of the loop's vCPU alone (the
sentinel, on the other one, cannot see those: the count is an upper bound of the loop's
own). The reports are printed after the last run (the sentinel's stalls are read when it
ends).

Targets (``--check``), on the ``unix`` runs: at 1 kHz, loop p99 <= 2 x the bare clock's p99 and
the loop thread's CPU <= 25 % of the period; at 500 Hz, no overruns (the claim is for 60 s on a
quiet machine: ``--seconds 60``).

Round trip (``--mode roundtrip``): the CAN bench against in-process nodes on the virtual bus
under a trivial speed controller (load torque = K (ω - ω*)), a late cycle skipping ahead: the
lateness, the loop's work per cycle, the command-to-feedback round trip and the bus load, with
the bare clock first. Its target: p99 lateness under 100 µs and no overruns at 500 Hz.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from array import array
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.worker import BenchSpec, warm_up  # noqa: E402
from bench.stall_sentinel import STALL, Sentinel, machine_share  # noqa: E402
from core.loop import run_loop  # noqa: E402
from core.pair import Pair  # noqa: E402
from core.profiles import TestProfile, preset  # noqa: E402
from core.realtime_clock import LatenessStats, RealTimeClock  # noqa: E402
from drivers.can import CanBenchConfig  # noqa: E402
from drivers.can.bench import can_metrics  # noqa: E402
from drivers.can.emulated_nodes import emulated_can_bench  # noqa: E402
from drivers.emulated import EmulatedBench  # noqa: E402

TARGET_RATE, TARGET_P99 = 500.0, 100e-6
GAIN = 400.0  # N·m per rad/s
GOAL = Pair(10.0, 6.0)  # rad/s


class StallClock(RealTimeClock):
    """A RealTimeClock that also notes, during a run, when each overrun and each stall
    happened (CLOCK_MONOTONIC, as ``time.perf_counter``, so another process's times compare):
    ``overrun_times`` (deadline, entered: the wait was called after its deadline) and
    ``stall_times`` (deadline, returned: it returned STALL or more after its deadline)."""

    def start_run(self, reset_time: bool = False) -> None:
        self.overrun_times: list[tuple[float, float]] = []
        self.stall_times: list[tuple[float, float]] = []
        super().start_run(reset_time)
        self.started_at = time.perf_counter()

    def wait_until(self, t: float) -> None:
        if not self._in_run:
            super().wait_until(t)
            return
        entered = time.perf_counter()
        due = t + self._t0
        overruns = self._overruns
        super().wait_until(t)
        returned = time.perf_counter()
        if self._overruns != overruns:
            self.overrun_times.append((due, entered))
        if returned - due >= STALL:
            self.stall_times.append((due, returned))

    def end_run(self) -> LatenessStats:
        self.ended_at = time.perf_counter()
        return super().end_run()


def baseline(rate: float, seconds: float, realtime: bool) -> LatenessStats:
    """The same waits with no work and no CAN: the machine's own lateness."""
    return bare_run(rate, seconds, realtime)[0]


def bare_run(rate: float, seconds: float, realtime: bool) -> tuple[LatenessStats, StallClock]:
    """``baseline``, and its clock with the overrun and stall times."""
    clock = StallClock(1.0 / rate, realtime=realtime)
    with clock.run():
        deadline = clock.now()
        for _ in range(round(seconds * rate)):
            deadline = max(deadline + 1.0 / rate, clock.now())
            clock.wait_until(deadline)
    assert clock.last_stats is not None
    return clock.last_stats, clock


def can_run(rate: float, seconds: float, realtime: bool, feedback_timeout: float) -> dict:
    period = 1.0 / rate
    clock = RealTimeClock(period, realtime=realtime)
    config = CanBenchConfig(interface="virtual", channel="", loop_rate=rate,
                            feedback_timeout=feedback_timeout)
    work: list[float] = []
    trip = None
    with emulated_can_bench(EmulatedBench(clock), clock, config) as (bench, _):
        with clock.run():
            deadline = start = clock.now()
            for _ in range(round(seconds * rate)):
                deadline = max(deadline + period, clock.now())
                clock.wait_until(deadline)
                t0 = time.perf_counter()
                sample = bench.read()
                if sample.faults:
                    trip = (clock.now() - start, sample.faults)
                    break
                speed = sample.sprocket_speed
                bench.write(Pair(GAIN * (speed.left - GOAL.left),
                                 GAIN * (speed.right - GOAL.right)))
                work.append(time.perf_counter() - t0)
            bench.stop()
        stats = bench.stats()
        final = bench.read().sprocket_speed
    assert clock.last_stats is not None
    return {"lateness": clock.last_stats, "work": np.array(work), "can": stats, "trip": trip,
            "final": final}


def us(seconds: float) -> str:
    return f"{1e6 * seconds:8.0f}"


def report(rate: float, base: LatenessStats, run: dict) -> bool:
    late, can, work = run["lateness"], run["can"], run["work"]
    print(f"\n{rate:g} Hz, period {1e6 / rate:.0f} µs, expected bus load "
          f"{100 * can.bus_load:.1f} % at 1 Mbit/s")
    print("                         p50 µs   p99 µs p99.9 µs   max µs  overruns  missed")
    print(f"  bare clock lateness  {us(base.p50)} {us(base.p99)} {us(base.p999)} {us(base.max)}"
          f"  {base.overruns:8d}  {base.missed_periods:6d}")
    print(f"  CAN loop lateness    {us(late.p50)} {us(late.p99)} {us(late.p999)} {us(late.max)}"
          f"  {late.overruns:8d}  {late.missed_periods:6d}   ({late.cycles} cycles)")
    if work.size:
        print(f"  loop work per cycle  {us(np.median(work))} {us(np.percentile(work, 99))} "
              f"{us(np.percentile(work, 99.9))} {us(work.max())}")
    print(f"  round trip           {us(can.round_trip_p50)} {us(can.round_trip_p99)} "
          f"{'':8} {us(can.round_trip_max)}   ({can.round_trips} of {can.cycles} cycles, "
          f"{can.lost_frames} sensor frames lost)")
    print(f"  real-time scheduling {'granted' if late.realtime_scheduling else 'NOT granted'}, "
          f"memory {'locked' if late.memory_locked else 'NOT locked'}; final speed "
          f"{run['final'].left:.3f} / {run['final'].right:.3f} rad/s")
    if run["trip"] is not None:
        at, faults = run["trip"]
        print(f"  TRIPPED at {at:.3f} s: {'; '.join(faults)}")
    ok = run["trip"] is None and late.p99 < TARGET_P99 and late.overruns == 0
    if rate == TARGET_RATE:
        print(f"  target (p99 < {1e6 * TARGET_P99:.0f} µs, no overruns, no trip): "
              f"{'PASS' if ok else 'FAIL'}")
    return ok or rate != TARGET_RATE


def loop_profile(rate: float, seconds: float) -> TestProfile:
    base = preset("ramp-steering")
    turn = {"curvature": 0.02, "slope_deg": 10.0, "heading_mode": "follow-yaw"}
    return base.replace(
        duration=seconds, initial_speed=5.0,
        segments=[{"start": 0.0, "end": seconds, "speed": 5.0, "heading_deg": 0.0, **turn}],
        disturbances=[{"type": "torque-pulse", "side": "left", "amplitude": 2000.0,
                       "start": seconds / 2, "duration": 0.5}],
        control={**base.control.model_dump(), "upper_rate_hz": 100.0, "lower_rate_hz": rate},
    )  # fmt: skip


def process_cpu(pid: int) -> float:
    """CPU time (s, user + system) of a process so far, from /proc (10 ms steps)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def child_pids() -> list[int]:
    """This process's children (the emulated nodes' process, when there is one)."""
    me = os.getpid()
    return [int(task) for task in Path(f"/proc/{me}/task/{me}/children").read_text().split()]


class MeteredClock(StallClock):
    """The worker's RealTimeClock that also meters CPU time during a run: the loop thread's
    outside its waits, per period (``work``: read, both layers, write, the trace), the whole
    loop process's, and its children's (the emulated nodes)."""

    def start_run(self, reset_time: bool = False) -> None:
        # /proc before the run starts: its ~0.3 ms are not the first wait's lateness
        self._children = child_pids()
        self._children_cpu = sum(map(process_cpu, self._children))
        super().start_run(reset_time)
        self.work = array("d")
        self.wait_cpu = 0.0
        self._metering = True
        self._process_cpu = time.process_time()
        self._left_wait = time.thread_time()

    def wait_until(self, t: float) -> None:
        if not getattr(self, "_metering", False):
            super().wait_until(t)
            return
        entered = time.thread_time()
        self.work.append(entered - self._left_wait)
        super().wait_until(t)
        self._left_wait = time.thread_time()
        self.wait_cpu += self._left_wait - entered

    def end_run(self) -> LatenessStats:
        self._metering = False
        self.process_cpu = time.process_time() - self._process_cpu - self.wait_cpu
        self.children_cpu = sum(map(process_cpu, self._children)) - self._children_cpu
        return super().end_run()


def loop_run(rate: float, seconds: float, interface: str, feedback_timeout: float) -> dict:
    """The two-layer loop as the worker runs it (an ``emulated-can`` bench on ``interface``:
    ``unix``, the nodes in a process of their own; ``virtual``, in this one), metered."""
    profile = loop_profile(rate, seconds)
    clock = MeteredClock(period=profile.control.lower_period)
    spec = BenchSpec("emulated-can", {"interface": interface,
                                      "feedback_timeout": feedback_timeout})
    with spec.open(profile, clock) as bench:
        bench.activate()
        try:
            result = run_loop(profile, bench, clock, keep_trace=False,
                              on_start=lambda: clock.start_run(reset_time=True))
        finally:
            lateness = clock.end_run()
    events = [(e.time, e.kind, e.message) for e in result.events
              if e.kind not in ("start", "end")]
    return {"status": result.status, "events": events, "lateness": lateness,
            "can": can_metrics(bench), "work": np.array(clock.work[1:]),  # [0]: before t = 0
            "process_cpu": clock.process_cpu, "children_cpu": clock.children_cpu,
            "children": len(clock._children), "clock": clock}


NODES = {"unix": "nodes in a process of their own (unix bus)",
         "virtual": "nodes in the loop's process (virtual bus)"}


def stall_report(name: str, clock: StallClock, stalls: list[tuple[float, float]] | None
                 ) -> str:
    """One line: a run's overruns and stalls a minute, and how many of its overruns came in a
    stall the sentinel process saw too (``stalls``; None: no sentinel)."""
    minutes = max(clock.ended_at - clock.started_at, 1e-9) / 60
    overruns, own = clock.overrun_times, len(clock.overrun_times)
    text = (f"  {name:<20} {len(overruns)} overruns ({len(overruns) / minutes:.1f} a minute), "
            f"{len(clock.stall_times)} waits >= {1e3 * STALL:g} ms late in "
            f"{60 * minutes:.0f} s")
    if stalls is not None:
        inside = [s for s in stalls if clock.started_at <= s[0] <= clock.ended_at]
        machine = machine_share(overruns, inside, clock.period or 0.0)
        late = machine_share(clock.stall_times, inside, clock.period or 0.0)
        own -= machine
        text += (f"; the sentinel stalled {len(inside)} times meanwhile: {machine} overruns "
                 f"in its stalls (the whole machine's), {own} outside them (the loop's own, or "
                 f"a stall of its vCPU alone); {late} of the late waits in its stalls")
    return text


def loop_report(rate: float, interface: str, base: LatenessStats, run: dict,
                bare: StallClock | None = None,
                stalls: list[tuple[float, float]] | None = None) -> dict[str, bool]:
    """Print one run; the targets it is judged on (bench README), met or not. ``bare``: the
    bare clock's run, ``stalls``: the sentinel's (bench/stall_sentinel.py), to show the
    overruns beside the machine's stalls."""
    late, m, work, period = run["lateness"], run["can"], run["work"], 1.0 / rate
    cycles = max(1, late.cycles)
    print(f"\ntwo-layer loop at {rate:g} Hz (upper 100 Hz), {NODES[interface]}: "
          f"{run['status']}, {late.cycles} cycles")
    print("                         p50 µs   p99 µs p99.9 µs   max µs  overruns  missed")
    print(f"  bare clock lateness  {us(base.p50)} {us(base.p99)} {us(base.p999)} {us(base.max)}"
          f"  {base.overruns:8d}  {base.missed_periods:6d}")
    print(f"  loop lateness        {us(late.p50)} {us(late.p99)} {us(late.p999)} {us(late.max)}"
          f"  {late.overruns:8d}  {late.missed_periods:6d}")
    ratio = late.p99 / base.p99 if base.p99 > 0 else float("inf")
    print(f"  loop p99 / bare p99  {ratio:8.2f}   ({late.p99 * 1e6:.2f} / {base.p99 * 1e6:.2f} µs)")
    if work.size:
        print(f"  loop thread CPU      {us(np.median(work))} {us(np.percentile(work, 99))} "
              f"{us(np.percentile(work, 99.9))} {us(work.max())}   per period; mean "
              f"{1e6 * work.mean():.0f} µs = {100 * work.mean() / period:.1f} % of the period")
    print(f"  process CPU          mean {1e6 * run['process_cpu'] / cycles:.0f} µs per period "
          f"= {100 * run['process_cpu'] / cycles / period:.1f} % (every thread of the loop's "
          f"process, its waits left out)")
    if run["children"]:
        print(f"  nodes process CPU    mean {1e6 * run['children_cpu'] / cycles:.0f} µs per "
              f"period = {100 * run['children_cpu'] / cycles / period:.1f} %")
    print(f"  round trip           {us(m['can_round_trip_p50'])} {us(m['can_round_trip_p99'])} "
          f"{'':8} {us(m['can_round_trip_max'])}   ({m['can_round_trips']} of "
          f"{m['can_cycles']} cycles, {m['can_lost_frames']} sensor frames lost)")
    print(f"  real-time scheduling {'granted' if late.realtime_scheduling else 'NOT granted'}, "
          f"memory {'locked' if late.memory_locked else 'NOT locked'}")
    if bare is not None:
        print(stall_report("bare clock", bare, stalls))
    print(stall_report("loop", run["clock"], stalls))
    for time_, kind, message in run["events"]:
        print(f"  {kind} at {time_:.3f} s: {message}")
    completed = run["status"] == "completed"
    targets = {}
    if interface == "unix" and rate == 1000.0:
        targets["1 kHz: loop p99 <= 2 x bare p99"] = completed and ratio <= 2.0
        targets["1 kHz: loop thread CPU <= 25 % of the period"] = (
            completed and work.size > 0 and work.mean() <= 0.25 * period)
    if interface == "unix" and rate == TARGET_RATE:
        targets["500 Hz: no overruns"] = completed and late.overruns == 0
    for name, met in targets.items():
        print(f"  target {name}: {'PASS' if met else 'FAIL'}")
    return targets


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="per rate (default 30)")
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument("--baseline-seconds", type=float, default=5.0)
    parser.add_argument("--mode", choices=("roundtrip", "loop", "all"), default="loop",
                        help="the CAN round trip, the full two-layer loop, or both")
    parser.add_argument("--no-realtime", action="store_true",
                        help="do not ask for SCHED_FIFO and mlockall (round-trip mode; the "
                             "loop mode runs as the worker does)")
    parser.add_argument("--feedback-timeout", type=float,
                        default=CanBenchConfig.feedback_timeout,
                        help="s of SYNC cycles without feedback that trip (default %(default)s, "
                             "the bench's)")
    parser.add_argument("--nodes", nargs="+", choices=tuple(NODES), default=list(NODES),
                        help="loop mode: where the emulated nodes run (default both: unix, "
                             "their own process; virtual, the loop's)")
    parser.add_argument("--no-sentinel", action="store_true",
                        help="loop mode: no stall sentinel (bench/stall_sentinel.py: a process "
                             "that only sleeps, to tell the machine's stalls from the loop's)")
    parser.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    realtime = not args.no_realtime
    ok = True
    if args.mode in ("roundtrip", "all"):
        for rate in args.rates:
            base = baseline(rate, args.baseline_seconds, realtime)
            run = can_run(rate, args.seconds, realtime, args.feedback_timeout)
            ok = report(rate, base, run) and ok
    if args.mode in ("loop", "all"):
        warm_up()  # numba's caches and first calls, as the worker does before its hello
        print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        results: dict[str, bool] = {}
        measured = []
        total = len(args.rates) * (args.baseline_seconds + len(args.nodes) * (args.seconds + 30))
        sentinel = None if args.no_sentinel else Sentinel(total + 60)
        try:
            for rate in args.rates:
                base, bare = bare_run(rate, args.baseline_seconds, realtime=True)
                for interface in args.nodes:
                    run = loop_run(rate, args.seconds, interface, args.feedback_timeout)
                    measured.append((rate, interface, base, run, bare))
        finally:
            stalls = None if sentinel is None else sentinel.close()
        for rate, interface, base, run, bare in measured:  # after the runs: the sentinel's ended
            results |= loop_report(rate, interface, base, run, bare, stalls)
        print(f"\nload average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        ok = all(results.values()) and ok
    return 1 if args.check and not ok else 0


if __name__ == "__main__":
    sys.exit(main())

"""The CAN bench over emulated nodes in real time: lateness, overruns, round trip, bus load.

    .venv/bin/python -m bench.bench_can_loop                 # 30 s at 500 Hz and at 1 kHz
    .venv/bin/python -m bench.bench_can_loop --seconds 10 --rates 500
    .venv/bin/python -m bench.bench_can_loop --mode loop     # the full two-layer loop
    .venv/bin/python -m bench.bench_can_loop --mode all --check  # both; exit 1 if 500 Hz misses

Two modes. ``roundtrip`` (the default) times the CAN exchange under a trivial controller;
``loop`` runs the full two-layer loop (core/loop.py: upper layer at 100 Hz, lower layer at the
rate) exactly as the server's bench worker runs it (``app.worker.run_test`` on an
``emulated-can`` bench: RealTimeClock run from the loop's first wait, SCHED_FIFO and mlockall
when granted) on the ramp-steering profile cut to ``--seconds`` (the 50 m turn on the 10°
circular ramp from 5 m/s, the 2000 N·m pulse halfway).

Round trip. For each rate: the CAN bench (drivers/can/bench.py) brings up the two emulated
CiA 402 drives and the sensor node (drivers/can/emulated_nodes.py) on python-can's virtual
bus, then a loop of read(), a speed controller (load torque = K (ω - ω*), ω* = 10 and 6 rad/s)
and write() runs for the given time on core.realtime_clock.RealTimeClock inside a run (GC out
of the cycle, SCHED_FIFO and mlockall when granted). A late cycle skips ahead rather than
catching up.

Reported per rate: lateness of the waits (p50, p99, p99.9, max), overruns (a deadline already
past when the wait began) and missed periods (a wait a whole period late), the loop's own work
per cycle (read + control + write), the command-to-feedback round trip (write() until the last
of the cycle's TPDO1s and sprocket frames arrived) and the computed bus load. A bare-clock run
(no CAN, the same waits) first shows how much lateness the machine itself adds. Everything --
loop, CAN stack, emulated drives and plant -- shares one Python process and its GIL, so this
measures the worst case of the emulation, not of a real bench.

Loop. For each rate: the run's status, its lateness and overruns (a loop that falls behind
catches up, it does not skip), the round trip and the bus load, from the run's metrics.

Target: p99 lateness under 100 µs and no overruns at 500 Hz; 1 kHz is reported as it is.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.worker import BenchSpec, run_test, warm_up  # noqa: E402
from core.pair import Pair  # noqa: E402
from core.profiles import TestProfile, preset  # noqa: E402
from core.realtime_clock import LatenessStats, RealTimeClock  # noqa: E402
from drivers.can import CanBenchConfig  # noqa: E402
from drivers.can.emulated_nodes import emulated_can_bench  # noqa: E402
from drivers.emulated import EmulatedBench  # noqa: E402

TARGET_RATE, TARGET_P99 = 500.0, 100e-6
GAIN = 400.0  # N·m per rad/s
GOAL = Pair(10.0, 6.0)  # rad/s


def baseline(rate: float, seconds: float, realtime: bool) -> LatenessStats:
    """The same waits with no work and no CAN: the machine's own lateness."""
    clock = RealTimeClock(1.0 / rate, realtime=realtime)
    with clock.run():
        deadline = clock.now()
        for _ in range(round(seconds * rate)):
            deadline = max(deadline + 1.0 / rate, clock.now())
            clock.wait_until(deadline)
    assert clock.last_stats is not None
    return clock.last_stats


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


def loop_run(rate: float, seconds: float, feedback_timeout: float) -> dict:
    """The two-layer loop as the worker runs it; the run's status, events and metrics."""
    messages: list[tuple] = []
    bench = BenchSpec("emulated-can", {"feedback_timeout": feedback_timeout})
    status, metrics = run_test(loop_profile(rate, seconds), True, messages.append, bench=bench)
    events = [m[1:] for m in messages if m[0] == "event" and m[2] not in ("start", "end")]
    rows = sum(len(m[1]) for m in messages if m[0] == "frames")
    return {"status": status, "events": events, "metrics": metrics or {}, "rows": rows}


def loop_report(rate: float, run: dict) -> bool:
    m = run["metrics"]
    print(f"\ntwo-layer loop at {rate:g} Hz (upper 100 Hz), period {1e6 / rate:.0f} µs: "
          f"{run['status']}, {run['rows']} periods recorded")
    if "lateness_p50" not in m:
        print(f"  no metrics: {run['events']}")
        return rate != TARGET_RATE
    print("                         p50 µs   p99 µs p99.9 µs   max µs  overruns  missed")
    print(f"  loop lateness        {us(m['lateness_p50'])} {us(m['lateness_p99'])} "
          f"{us(m['lateness_p999'])} {us(m['lateness_max'])}  {m['overruns']:8d}  "
          f"{m['missed_periods']:6d}   ({m['cycles']} cycles, the stop ramp's included)")
    print(f"  round trip           {us(m['can_round_trip_p50'])} {us(m['can_round_trip_p99'])} "
          f"{'':8} {us(m['can_round_trip_max'])}   ({m['can_round_trips']} of "
          f"{m['can_cycles']} cycles, {m['can_lost_frames']} sensor frames lost, "
          f"{m['can_error_frames']} error frames)")
    print(f"  bus load {100 * m['can_bus_load']:.1f} % at 1 Mbit/s; stop "
          f"{1e3 * m.get('can_stop_duration', float('nan')):.0f} ms, drives disabled: "
          f"{m.get('can_drives_disabled')}; real-time scheduling "
          f"{'granted' if m['realtime_scheduling'] else 'NOT granted'}, memory "
          f"{'locked' if m['memory_locked'] else 'NOT locked'}")
    for time_, kind, message in run["events"]:
        print(f"  {kind} at {time_:.3f} s: {message}")
    ok = (run["status"] == "completed" and m["lateness_p99"] < TARGET_P99
          and m["overruns"] == 0)
    if rate == TARGET_RATE:
        print(f"  target (p99 < {1e6 * TARGET_P99:.0f} µs, no overruns, completed): "
              f"{'PASS' if ok else 'FAIL'}")
    return ok or rate != TARGET_RATE


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="per rate (default 30)")
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument("--baseline-seconds", type=float, default=5.0)
    parser.add_argument("--mode", choices=("roundtrip", "loop", "all"), default="roundtrip",
                        help="the CAN round trip, the full two-layer loop, or both")
    parser.add_argument("--no-realtime", action="store_true",
                        help="do not ask for SCHED_FIFO and mlockall (round-trip mode; the "
                             "loop mode runs as the worker does)")
    parser.add_argument("--feedback-timeout", type=float,
                        default=CanBenchConfig.feedback_timeout,
                        help="s of SYNC cycles without feedback that trip (default %(default)s, "
                             "the bench's)")
    parser.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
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
        for rate in args.rates:
            ok = loop_report(rate, loop_run(rate, args.seconds, args.feedback_timeout)) and ok
    return 1 if args.check and not ok else 0


if __name__ == "__main__":
    sys.exit(main())

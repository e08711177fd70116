"""Benchmark: one upper-layer step, warm-started, over a 60 s steering profile at 100 Hz.

Run from the repository root: ``.venv/bin/python -m bench.bench_upper``. The profile: the paper's
38 t vehicle at 5 m/s on a 10° circular ramp, the steering wheel swept sinusoidally through
±60° (period 20 s), drive torques equal to the road load of the previous step plus a 500 N·m
ripple, as a driver holding speed would produce. The run is repeated (``--runs``) and the best
run reported, since other processes on a shared machine only ever add time.

Targets: median step ≤ 60 µs (the warm path: one compiled Broyden solve plus the Python around
it), p99 ≤ 500 µs, and the whole 60 s run (6000 steps) well under 0.4 s. Always exits 0 (a
report) unless ``--check`` is given, then 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from core.bench_interface import BenchSample
from core.pair import Pair
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.road_load import solve_steady_turn
from core.upper import Terrain, UpperConfig, UpperLayer

DURATION, DT = 60.0, 0.01
TARGET_MEDIAN_US = 60.0
TARGET_P99_US = 500.0
TARGET_TOTAL_S = 0.4


def run() -> tuple[np.ndarray, int]:
    """Per-step wall times in µs over the profile, and how many steps were flagged."""
    config = UpperConfig(PAPER_VEHICLE, PAPER_SOIL, dt=DT)
    start = solve_steady_turn(
        PAPER_VEHICLE, PAPER_SOIL, slope=0.0, heading=0.0, speed=5.0, curvature=0.0
    )
    layer = UpperLayer(config, initial_speed=start.sprocket_speed)
    ramp = Terrain(slope=math.radians(10), heading=0.0, follow_yaw=True)
    torque = start.sprocket_torque
    times, flagged = [], 0
    for k in range(int(DURATION / DT)):
        t = k * DT
        angle = math.radians(60) * math.sin(2 * math.pi * t / 20.0)
        ripple = 500.0 * math.sin(2 * math.pi * t)
        sample = BenchSample(t, Pair(17.5, 17.5), Pair(torque.left + ripple, torque.right), angle)
        begin = time.perf_counter_ns()
        out = layer.step(sample, ramp)
        times.append(time.perf_counter_ns() - begin)
        torque = out.road_load
        flagged += bool(out.flags)
    return np.array(times) * 1e-3, flagged


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    parser.add_argument("--runs", type=int, default=3, metavar="N", help="repeats (best shown)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs: must be >= 1")

    run()  # warm-up: numba compiles (or loads its cache)
    print(f"upper-layer step over {DURATION:.0f} s at {1 / DT:.0f} Hz ({int(DURATION / DT)} steps)")
    results = []
    for index in range(args.runs):
        us, flagged = run()
        p50, p99, total = np.percentile(us, 50), np.percentile(us, 99), us.sum() * 1e-6
        results.append((p50, p99, total))
        print(
            f"run {index + 1}: median {p50:5.1f} µs   p99 {p99:5.0f} µs   max {us.max():6.0f} µs"
            f"   total {total:.3f} s   ({flagged} steps flagged)"
        )
    p50, p99, total = np.min(results, axis=0)  # each the quietest run's: others only add time
    checks = {
        f"median ≤ {TARGET_MEDIAN_US:.0f} µs": p50 <= TARGET_MEDIAN_US,
        f"p99 ≤ {TARGET_P99_US:.0f} µs": p99 <= TARGET_P99_US,
        f"60 s run ≤ {TARGET_TOTAL_S:.1f} s": total <= TARGET_TOTAL_S,
    }
    print(f"best of {args.runs}: median {p50:.1f} µs   p99 {p99:.0f} µs   total {total:.3f} s")
    for target, met in checks.items():
        print(f"{'PASS' if met else 'FAIL'}: {target}")
    return 0 if all(checks.values()) or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())

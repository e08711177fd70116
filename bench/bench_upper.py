"""Benchmark: one upper-layer step, warm-started, over a 60 s steering profile at 100 Hz.

Run from the repository root: ``.venv/bin/python -m bench.bench_upper``. The profile: the paper's
38 t vehicle at 5 m/s on a 10° circular ramp, the steering wheel swept sinusoidally through
±60° (period 20 s), drive torques equal to the road load of the previous step plus a 500 N·m
ripple, as a driver holding speed would produce. Target: p99 ≤ 500 µs per step.
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.bench_interface import BenchSample
from core.pair import Pair
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.road_load import solve_steady_turn
from core.upper import Terrain, UpperConfig, UpperLayer

DURATION, DT = 60.0, 0.01
TARGET_P99_US = 500.0


def run() -> np.ndarray:
    config = UpperConfig(PAPER_VEHICLE, PAPER_SOIL, dt=DT)
    start = solve_steady_turn(
        PAPER_VEHICLE, PAPER_SOIL, slope=0.0, heading=0.0, speed=5.0, curvature=0.0
    )
    layer = UpperLayer(config, initial_speed=start.sprocket_speed)
    ramp = Terrain(slope=math.radians(10), heading=0.0, follow_yaw=True)
    torque = start.sprocket_torque
    times = []
    for k in range(int(DURATION / DT)):
        t = k * DT
        angle = math.radians(60) * math.sin(2 * math.pi * t / 20.0)
        ripple = 500.0 * math.sin(2 * math.pi * t)
        sample = BenchSample(t, Pair(17.5, 17.5), Pair(torque.left + ripple, torque.right), angle)
        begin = time.perf_counter()
        out = layer.step(sample, ramp)
        times.append(time.perf_counter() - begin)
        torque = out.road_load
    return np.array(times) * 1e6


def main() -> None:
    run()  # warm-up: numba compiles (or loads its cache)
    us = run()
    p50, p99, worst = np.percentile(us, 50), np.percentile(us, 99), us.max()
    verdict = "PASS" if p99 <= TARGET_P99_US else "FAIL"
    print(f"upper-layer step over {DURATION:.0f} s at {1 / DT:.0f} Hz ({us.size} steps)")
    print(
        f"median {p50:.0f} µs   p99 {p99:.0f} µs   max {worst:.0f} µs   "
        f"target p99 ≤ {TARGET_P99_US:.0f} µs: {verdict}"
    )


if __name__ == "__main__":
    main()

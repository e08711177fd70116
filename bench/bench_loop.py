"""Benchmark: a whole headless test run, the two-layer loop against the emulated bench.

Run from the repository root: ``.venv/bin/python -m bench.bench_loop``. It runs the 60 s
``ramp-steering`` preset (100 Hz upper, 1 kHz lower layer) in virtual time ``--repeats`` times
after one warm-up run (numba's compile or cache load stays out of the timing) and reports the
median wall time (and CPU time) and the ratio simulated time / wall time. Target: at least 60×
faster than real time (under 1 s). ``--check`` exits 1 when the median misses it. A profile of
one run follows with ``--profile``: where the time goes, by function.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import sys
import time

from core.bench_interface import VirtualClock
from core.loop import run_loop
from core.profiles import preset
from drivers.profile_bench import emulated_bench_for

TARGET_RATIO = 60.0


def one_run(name: str) -> tuple[float, float]:
    """(wall time, CPU time) of one run, in s."""
    profile = preset(name)
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    started, cpu = time.perf_counter(), time.process_time()
    result = run_loop(profile, bench, clock)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    if result.status != "completed":
        raise RuntimeError(f"{name}: run ended {result.status}: {result.events[-2:]}")
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="ramp-steering")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    parser.add_argument("--profile", action="store_true", help="print a cProfile of one run")
    args = parser.parse_args(argv)

    duration = preset(args.preset).duration
    one_run(args.preset)  # warm-up: numba caches, imports, first-call costs
    runs = [one_run(args.preset) for _ in range(args.repeats)]
    walls = [wall for wall, _ in runs]
    median = statistics.median(walls)
    ratio = duration / median
    print(f"{args.preset}: {duration:g} s simulated at 100 Hz / 1 kHz")
    print(f"wall time per run: median {median:.3f} s, min {min(walls):.3f} s, "
          f"max {max(walls):.3f} s over {len(walls)} runs")
    print(f"CPU time per run: median {statistics.median(cpu for _, cpu in runs):.3f} s "
          "(less moved by the neighbours' load than wall time)")
    print(f"faster than real time: {ratio:.1f}x (target >= {TARGET_RATIO:g}x)")
    if args.profile:
        profiler = cProfile.Profile()
        profiler.runcall(one_run, args.preset)
        pstats.Stats(profiler).sort_stats("tottime").print_stats(15)
    return 1 if args.check and ratio < TARGET_RATIO else 0


if __name__ == "__main__":
    sys.exit(main())

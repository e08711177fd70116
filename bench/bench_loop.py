"""Benchmark: a whole headless test run, the two-layer loop against the emulated bench.

Run from the repository root: ``.venv/bin/python -m bench.bench_loop``. It runs the 60 s
``ramp-steering`` preset (100 Hz upper, 1 kHz lower layer) in virtual time ``--repeats`` times
after one warm-up run (numba's compile or cache load stays out of the timing) and reports the
median wall time (and CPU time) and the ratio simulated time / wall time. Target (issue 18):
at least 200× faster than real time (0.3 s); ``--check`` exits 1 when the CPU median misses it
(CPU time: on the shared machine the wall time mostly measures the other jobs).
The same runs with every lower-layer period in Python through read() and write()
(``run_loop(compiled_periods=False)``, the path before the compiled periods and the one every
other bench takes) alternate with them, so the before/after ratio comes from one machine state;
``--no-compare`` skips them. A profile of one run of each follows with ``--profile``.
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

TARGET_RATIO = 200.0


def one_run(name: str, compiled: bool = True) -> tuple[float, float]:
    """(wall time, CPU time) of one run, in s; ``compiled``: the compiled lower-layer periods."""
    profile = preset(name)
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    started, cpu = time.perf_counter(), time.process_time()
    result = run_loop(profile, bench, clock, compiled_periods=compiled)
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
    parser.add_argument("--no-compare", action="store_true",
                        help="skip the runs with every period in Python")
    args = parser.parse_args(argv)

    duration = preset(args.preset).duration
    one_run(args.preset)  # warm-up: numba caches, imports, first-call costs
    runs, before = [], []
    for _ in range(args.repeats):  # alternating, so both see the same neighbours
        runs.append(one_run(args.preset))
        if not args.no_compare:
            before.append(one_run(args.preset, compiled=False))
    print(f"{args.preset}: {duration:g} s simulated at 100 Hz / 1 kHz, {len(runs)} runs each")
    median = _report("compiled lower-layer periods", runs, duration)
    if before:
        old = _report("every period in Python (before)", before, duration)
        print(f"speed-up: {old / median:.2f}x CPU (medians)")
    ratio = duration / median
    print(f"faster than real time on CPU time: {ratio:.1f}x (target >= {TARGET_RATIO:g}x)")
    if args.profile:
        for compiled in (False, True)[args.no_compare:]:
            profiler = cProfile.Profile()
            profiler.runcall(one_run, args.preset, compiled)
            stats = pstats.Stats(profiler)
            print(f"\nwhere the time goes, {'compiled' if compiled else 'Python'} periods "
                  "(cProfile tottime, which inflates Python calls):")
            total = sum(tt for _, _, tt, _, _ in stats.stats.values())
            for part, spent in sorted(_by_part(stats).items(), key=lambda item: -item[1]):
                print(f"  {part:<58} {spent:6.3f} s {100 * spent / total:5.1f} %")
            stats.sort_stats("tottime").print_stats(12)
    return 1 if args.check and ratio < TARGET_RATIO else 0


PARTS = (  # (part of the run, the file names it is measured by)
    ("upper layer (upper, road_load, inertia, profile state)",
     ("upper", "road_load", "inertia", "steering_input", "schedule")),
    ("driver model (drivers/profile_bench.py)", ("profile_bench",)),
    ("emulated bench (drivers/emulated.py)", ("emulated",)),
    ("lower layer (core/control.py)", ("control",)),
    ("loop body (core/loop.py, core/lower_periods.py)", ("loop", "lower_periods")),
    ("safety check (core/safety.py)", ("safety",)),
)


def _by_part(stats: pstats.Stats) -> dict[str, float]:
    """cProfile's tottime summed by PARTS; the rest (builtins, numpy) as "other"."""
    out: dict[str, float] = {}
    for (file, _, _), (_, _, tottime, _, _) in stats.stats.items():
        name = file.rsplit("/", 1)[-1]
        part = next((label for label, keys in PARTS if any(k in name for k in keys)),
                    "other (builtins, numpy, tuple building)")
        out[part] = out.get(part, 0.0) + tottime
    return out


def _report(label: str, runs: list[tuple[float, float]], duration: float) -> float:
    """Print the wall and CPU medians of ``runs``; the CPU median."""
    walls, cpus = sorted(wall for wall, _ in runs), sorted(c for _, c in runs)
    median, cpu = statistics.median(walls), statistics.median(cpus)
    print(f"{label}: wall median {median:.3f} s (min {walls[0]:.3f}, max {walls[-1]:.3f}), "
          f"CPU median {cpu:.3f} s (min {cpus[0]:.3f}), {duration / cpu:.1f}x real time on CPU")
    return cpu


if __name__ == "__main__":
    sys.exit(main())

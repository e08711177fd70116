"""Benchmark: sweep throughput (``app.sweep``, ``trackbench sweep``) at 1 and 2 Dask workers.

Run from the repository root::

    .venv/bin/python -m bench.bench_sweep                  # 16 points of 20 s, 1 and 2 workers
    .venv/bin/python -m bench.bench_sweep --points 8 --duration 10   # quicker
    .venv/bin/python -m bench.bench_sweep --check          # exit 1 if 2 workers < 1.7x one

A sweep of ``--points`` copies of the ``straight`` preset cut to ``--duration`` s of virtual time
(only ``segments.1.speed`` differs) runs on a local cluster of 1, then 2 worker processes. Each
cluster first runs one warm-up point per worker (Numba compiles or loads its cache, the worker
imports everything), then the timed sweep: points per second of wall-clock time, from submitting
to the last result. Target on the project's 2-core machine: 2 workers >= 1.7x the throughput of
one. A cluster of N hosts should scale close to N x (the points are independent and their
results are a few hundred bytes), until the scheduler's per-task overhead (~1 ms) matters.
"""

from __future__ import annotations

import argparse
import sys
import time

from app.sweep import SweepPoint, dask_client, plan_sweep, run_point

TARGET_RATIO = 1.7


def points(count: int, duration: float) -> list[SweepPoint]:
    from core.profiles import preset

    profile = preset("straight").to_dict()
    profile["duration"] = duration
    profile["segments"][-1]["end"] = duration
    profile["stable_phase"] = {"start": duration / 2, "end": duration}
    speeds = [4.0 + 2.0 * i / max(count - 1, 1) for i in range(count)]
    return plan_sweep({"name": "bench", "profile": profile, "sweep": {"segments.1.speed": speeds}})


def throughput(workers: int, planned: list[SweepPoint]) -> tuple[float, float]:
    """Points per second on a local cluster of ``workers`` processes, after a warm-up, and the
    mean wall time of one simulation in its worker (it grows when the cores are shared)."""
    with dask_client(workers, None) as client:
        warm = [client.submit(run_point, planned[0], pure=False) for _ in range(workers)]
        client.gather(warm)
        begin = time.perf_counter()
        rows = client.gather([client.submit(run_point, p, pure=False) for p in planned])
        spent = time.perf_counter() - begin
    errors = [row["error"] for row in rows if row["error"]]
    if errors:
        raise RuntimeError(f"{len(errors)} point(s) failed: {errors[0]}")
    return len(planned) / spent, sum(row["wall_time_s"] for row in rows) / len(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=16, help="points per sweep (16)")
    parser.add_argument("--duration", type=float, default=20.0, help="virtual s per point (20)")
    parser.add_argument("--check", action="store_true", help=f"exit 1 if 2 workers < "
                                                             f"{TARGET_RATIO}x one")
    args = parser.parse_args(argv)
    planned = points(args.points, args.duration)
    rates = {}
    for workers in (1, 2):
        rates[workers], per_point = throughput(workers, planned)
        print(f"{workers} worker(s): {rates[workers]:.2f} points/s "
              f"({rates[workers] * args.duration:.0f} s of virtual time per wall second), "
              f"{per_point:.2f} s per simulation in its worker")
    ratio = rates[2] / rates[1]
    verdict = "PASS" if ratio >= TARGET_RATIO else "FAIL"
    print(f"2 workers / 1 worker: {ratio:.2f}x, target >= {TARGET_RATIO}x: {verdict}")
    return 1 if args.check and verdict == "FAIL" else 0


if __name__ == "__main__":
    sys.exit(main())

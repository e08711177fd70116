"""Benchmark: storing a simulated run on a server (``trackbench sweep --server``), against the
time the simulation itself takes.

Run from the repository root::

    .venv/bin/python -m bench.bench_run_import                 # a 30 s point, stored 5 times
    .venv/bin/python -m bench.bench_run_import --duration 60 --repeat 3

One point of ``--duration`` s of virtual time (the ``straight`` preset, cut) is simulated once
(after a warm-up that compiles or loads Numba's cache), then stored ``--repeat`` times on a
server in this process (uvicorn in a thread, SQLite in a temporary directory) with
``Client.store_simulated_run``: the import, the trace in Parquet blocks within the 1 MiB body
limit, the finish (the server computes the metrics from the stored trace). It reports the
median time to store and its ratio to the simulation's time. The sweep uploads from its one
client process while the Dask workers go on simulating, so the sweep is not slowed by storing
while a store takes less than a simulation divided by the number of workers.
"""

from __future__ import annotations

import argparse
import re
import statistics
import tempfile
import time

from app.client import Client
from app.server import ServerThread, bootstrap_admin, create_app
from app.storage import make_engine, upgrade
from app.sweep import plan_sweep, simulate_point_run


def point_profile(duration: float) -> dict:
    from core.profiles import preset

    profile = preset("straight").to_dict()
    profile["duration"] = duration
    profile["segments"][-1]["end"] = duration
    profile["stable_phase"] = {"start": duration / 2, "end": duration}
    return plan_sweep({"name": "bench", "profile": profile})[0].profile


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="s of virtual time (30)")
    parser.add_argument("--repeat", type=int, default=5, help="times the run is stored (5)")
    args = parser.parse_args(argv)

    profile = point_profile(args.duration)
    simulate_point_run(point_profile(10.0))  # warm-up: Numba compiles or loads its cache
    started = time.perf_counter()
    run = simulate_point_run(profile)
    simulated = time.perf_counter() - started

    with tempfile.TemporaryDirectory() as directory:
        url = f"sqlite:///{directory}/bench.db"
        upgrade(url)
        engine = make_engine(url)
        printed: list[str] = []
        bootstrap_admin(engine, out=printed.append)
        engine.dispose()
        password = re.search(r"password (\S+)", printed[0]).group(1)
        with ServerThread(create_app(url, spawn_local_workers=False)) as server, \
                Client.login(server.url, "admin", password) as client:
            client.post("/benches", {"name": "virtual", "kind": "virtual"})
            times = []
            for _ in range(args.repeat):
                started = time.perf_counter()
                stored = client.store_simulated_run(profile, run.trace, run.status, run.events)
                times.append(time.perf_counter() - started)
    store = statistics.median(times)
    samples = stored["trace"]["n_samples"]
    print(f"{samples} samples x {len(run.trace)} columns; simulation {simulated:.2f} s; "
          f"store median {store:.2f} s (min {min(times):.2f}, max {max(times):.2f}); "
          f"store / simulation {store / simulated:.2f}; {samples / store / 1000:.0f} k samples/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

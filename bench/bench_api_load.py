"""Benchmark: the REST API under 20 concurrent clients while a 1 kHz real-time run goes on.

Run from the repository root::

    .venv/bin/python -m bench.bench_api_load                 # 20 clients, 10 s runs
    .venv/bin/python -m bench.bench_api_load --duration 20 --clients 20 --check

``trackbench serve`` runs in a subprocess (bench.bench_ingest.Server: its own interpreter, one
emulated bench with a spawned worker) on a SQLite database in ``out/bench_api_load/`` that holds
``--stored-runs`` finished runs (written once). Side by side:

1. *idle*: the clients alone, no run (``--idle-seconds``);
2. *baseline*: a real-time run of ``--duration`` s with no client;
3. *loaded*: the same run with ``--clients`` threads (one httpx client each) requesting, in turn,
   ``GET /api/runs?limit=50``, ``GET /api/runs/{id}`` and ``GET /api/runs/{id}/trace?points=2000``
   (all channels, on the baseline run, a finished one) for as long as the run lasts. With
   ``--query-run live`` the run detail and trace queries are of the run going on (what an
   operator's console asks): its row and trace change with every block, so nothing of them can
   be kept (app/api/answer_cache.py, the run list's kept elements), the harder case.

It prints the API latency (p50, p99, max per request kind and overall; target p99 <= 200 ms
during the run), the CPU time per request of the server and of the clients (this process: 20
threads parsing JSON under one interpreter lock) and the two runs' loop lateness and stored
samples (the clients must not change them: same sample count, lateness p99 within the machine's
noise). On a loaded machine latency is mostly waiting for a CPU: compare the CPU per request.
The clients parse answers with orjson: they share this machine's two cores with the server, and
``json`` spent ~8 ms per request of them (the trace answers are ~600 kB), which only measured
the load generator.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
from sqlalchemy import func, select

from app.storage import (
    BenchRow,
    Run,
    create_profile,
    make_engine,
    make_sessionmaker,
    session_scope,
    transition,
    upgrade,
)
from bench.bench_ingest import REPO, USER, Server, ensure_user, realtime_profile, report_lateness
from core.profiles import preset

P99_TARGET_MS = 200.0
KINDS = ("run list", "run detail", "trace query")


def stored_runs(url: str, count: int) -> None:
    """``count`` finished runs in the database (written once), for the run list to page."""
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with session_scope(sessions) as session:
        have = session.scalar(select(func.count()).select_from(Run)) or 0
        if have < count:
            bench = session.scalar(select(BenchRow).where(BenchRow.name == "emulated")) or \
                BenchRow(name="emulated", kind="emulated")
            version = create_profile(session, f"bench_api_load {time.time():.0f}",
                                     preset("straight").to_dict())
            for _ in range(count - have):
                run = Run(bench=bench, profile_version=version, realtime=False)
                session.add(run)
                session.flush()
                transition(run, "running")
                transition(run, "completed", message="stored by bench_api_load")
                run.metrics = {"passed": True, "verdict": "pass", "measurements": []}
    engine.dispose()


def client(base: str, headers: dict[str, str], run_id: int, stop: threading.Event,
           out: dict[str, list[float]]) -> None:
    """One client: the three requests in turn until ``stop``; latencies in ms by kind."""
    requests = (
        ("run list", "/api/runs", {"limit": 50}),
        ("run detail", f"/api/runs/{run_id}", {}),
        ("trace query", f"/api/runs/{run_id}/trace", {"points": 2000}),
    )
    with httpx.Client(base_url=base, headers=headers, timeout=60) as http:
        i = 0
        while not stop.is_set():
            kind, path, params = requests[i % len(requests)]
            begin = time.perf_counter()
            answer = http.get(path, params=params)
            if not (answer.status_code == 409 and kind == "trace query"):  # no trace yet
                answer.raise_for_status()
            orjson.loads(answer.content)  # the load generator's parse: see the docstring
            out[kind].append((time.perf_counter() - begin) * 1e3)
            i += 1


def load(base: str, headers: dict[str, str], run_id: int, clients: int,
         until: Any) -> dict[str, np.ndarray]:
    """``clients`` threads requesting until ``until()`` is true; latencies by kind."""
    stop = threading.Event()
    results = [{kind: [] for kind in KINDS} for _ in range(clients)]
    threads = [threading.Thread(target=client, args=(base, headers, run_id, stop, r))
               for r in results]
    for thread in threads:
        thread.start()
    try:
        until()
    finally:
        stop.set()
        for thread in threads:
            thread.join(120)
    return {kind: np.array([x for r in results for x in r[kind]]) for kind in KINDS}


def cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU time of process ``pid`` (None: this one), s (Linux /proc)."""
    if pid is None:
        return time.process_time()
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def measured_load(server_pid: int, *args: Any) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """``load(*args)`` with the CPU time the server and this process (the clients) spent."""
    server, clients, wall = cpu_seconds(server_pid), cpu_seconds(), time.perf_counter()
    times = load(*args)
    spent = {"server": cpu_seconds(server_pid) - server, "clients": cpu_seconds() - clients,
             "wall": time.perf_counter() - wall}
    return times, spent


def report_cpu(times: dict[str, np.ndarray], spent: dict[str, float]) -> None:
    n = sum(v.size for v in times.values())
    print(f"    CPU per request: server {spent['server'] / n * 1e3:.1f} ms, clients "
          f"{spent['clients'] / n * 1e3:.1f} ms; {n / spent['wall']:.0f} requests/s; the server "
          f"busy {spent['server'] / spent['wall'] * 100:.0f} % of one core")


def real_time_run(http: httpx.Client, profile_id: int) -> tuple[int, Any]:
    """A held real-time run, and a function that starts it and waits for its end."""
    run = http.post("/api/runs", json={"profile_id": profile_id, "realtime": True,
                                       "hold": True}).json()

    def start_and_wait() -> None:
        http.post(f"/api/runs/{run['id']}/start").raise_for_status()
        while http.get(f"/api/runs/{run['id']}").json()["state"] in ("queued", "running"):
            time.sleep(0.2)

    return run["id"], start_and_wait


def report_latency(label: str, times: dict[str, np.ndarray]) -> float:
    """Print p50/p99/max per kind and overall; the overall p99 (ms)."""
    print(f"  {label}:")
    for kind, values in {**times, "all": np.concatenate(list(times.values()))}.items():
        if values.size:
            print(f"    {kind:<12} n {values.size:5d}  p50 {np.percentile(values, 50):7.1f}  "
                  f"p99 {np.percentile(values, 99):7.1f}  max {values.max():7.1f} ms")
    everything = np.concatenate(list(times.values()))
    return float(np.percentile(everything, 99)) if everything.size else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=20, help="concurrent clients (20)")
    parser.add_argument("--duration", type=float, default=10.0, help="each run in s (10)")
    parser.add_argument("--idle-seconds", type=float, default=5.0, help="clients, no run (5)")
    parser.add_argument("--stored-runs", type=int, default=200, help="runs in the list (200)")
    parser.add_argument("--cache-dir", type=Path, default=REPO / "out" / "bench_api_load")
    parser.add_argument("--query-run", choices=("finished", "live"), default="finished",
                        help="during the run, the detail and trace queries are of the finished "
                             "baseline run (default) or of the run going on")
    parser.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    args = parser.parse_args(argv)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{args.cache_dir}/bench.db"
    upgrade(url)
    stored_runs(url, args.stored_runs)
    password = ensure_user(url)

    server = Server(url)
    try:
        server.wait_ready()
        token = httpx.post(f"{server.base}/api/auth/token",
                           data={"username": USER, "password": password}).json()["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        http = httpx.Client(base_url=server.base, timeout=120, headers=headers)
        profile = http.post("/api/profiles", json={
            "spec": realtime_profile(args.duration),
            "name": f"bench_api_load {time.time():.0f}"}).json()

        baseline_id, run_baseline = real_time_run(http, profile["id"])
        run_baseline()
        baseline = http.get(f"/api/runs/{baseline_id}").json()

        print(f"API under {args.clients} clients; real-time runs of {args.duration:g} s at 1 kHz")
        pid = server.process.pid
        idle, spent = measured_load(pid, server.base, headers, baseline_id, args.clients,
                                    lambda: time.sleep(args.idle_seconds))
        report_latency("no run (idle)", idle)
        report_cpu(idle, spent)
        loaded_id, run_loaded = real_time_run(http, profile["id"])
        queried = loaded_id if args.query_run == "live" else baseline_id
        busy, spent = measured_load(pid, server.base, headers, queried, args.clients,
                                    run_loaded)
        p99 = report_latency(f"during the real-time run (details and traces of the "
                             f"{args.query_run} run)", busy)
        report_cpu(busy, spent)
        loaded = http.get(f"/api/runs/{loaded_id}").json()
        http.close()
    finally:
        server.stop()

    for label, run in (("no client", baseline), (f"{args.clients} clients", loaded)):
        report_lateness(label, run["metrics"])
        print(f"    samples stored {run['trace']['n_samples']}, state {run['state']}")
    same = baseline["trace"]["n_samples"] == loaded["trace"]["n_samples"]
    ok = p99 <= P99_TARGET_MS and same
    print(f"\nAPI p99 during the run {p99:.1f} ms, target <= {P99_TARGET_MS:.0f} ms; stored "
          f"samples {'equal' if same else 'DIFFER'}: {'PASS' if ok else 'FAIL'}")
    return 1 if args.check and not ok else 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: the server end to end over the network: live latency to WebSocket clients, and
trace queries over HTTP on a long run.

Run from the repository root::

    .venv/bin/python -m bench.bench_ingest                     # 20 clients, 20 s run, 1 h trace
    .venv/bin/python -m bench.bench_ingest --duration 10 --long-duration 600   # quicker
    .venv/bin/python -m bench.bench_ingest --check             # exit 1 if a target is missed
    .venv/bin/python -m bench.bench_ingest --database postgresql+psycopg://postgres@127.0.0.1/bi

``trackbench serve`` runs in a subprocess (its own interpreter, as in production) on
127.0.0.1 with a SQLite database in ``out/bench_ingest/`` (or ``--database URL``, e.g. a
PostgreSQL one: run it once per backend to compare) and one emulated bench (a spawned
worker). The long run for the trace queries is written into that database once (synthetic 1 kHz
data on the loop's channels) and reused; ``--rebuild`` writes it again.

1. *live latency*: a real-time run of ``--duration`` s with ``--clients`` WebSocket clients
   (the ``websockets`` library, one asyncio loop in this process) subscribed at full rate from
   before it starts. For each frame a client receives: ``time.time()`` on arrival minus
   ``t0 + time[i]`` (t0: the wall time of the run's loop time 0, from the worker; both
   processes share the machine's clock). *Per sample* includes the wait for a frame to fill
   (the worker sends every 50 ms of loop time); *per frame* is the frame's newest sample, the
   pipeline alone (worker → scheduler → hub → WebSocket → client). Target: per-sample p99 under
   100 ms. The run's own lateness statistics (RealTimeClock) are printed beside those of a run
   with no client (``--no-baseline`` skips it): the clients must not disturb the loop.
2. *trace over HTTP*: ``GET /api/runs/{id}/trace`` on the long run (``--long-duration`` s):
   the whole run, all channels, 2000 points; the whole run, 4 channels; a 10 s window at full
   rate. Wall-clock medians over ``--repeats`` requests after a warm-up (the JSON is parsed).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import select
from tqdm import tqdm

from app.scheduler import TRACE_CHANNELS
from app.storage import (
    BenchRow,
    Run,
    TraceWriter,
    User,
    create_profile,
    hash_password,
    make_engine,
    make_sessionmaker,
    session_scope,
    transition,
    upgrade,
)
from core.profiles import preset

REPO = Path(__file__).resolve().parents[1]
LATENCY_TARGET_MS = 100.0
QUERY_TARGET_MS = 100.0
LONG_RUN = "bench_ingest long run"  # the stored profile's name marks the long run
USER = "bench"


# --- the database --------------------------------------------------------------------------


def ensure_user(url: str) -> str:
    """A ``bench`` operator with a fresh random password (returned): nothing to keep."""
    password = secrets.token_urlsafe(12)
    engine = make_engine(url)
    with session_scope(make_sessionmaker(engine)) as session:
        user = session.scalar(select(User).where(User.name == USER))
        if user is None:
            session.add(User(name=USER, role="operator", password_hash=hash_password(password)))
        else:
            user.password_hash = hash_password(password)
    engine.dispose()
    return password


def long_run(url: str, duration: int, rebuild: bool) -> int:
    """The id of the stored long run, written now if missing (or ``rebuild``)."""
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    name = f"{LONG_RUN} {duration} s"
    with sessions() as session:
        run_id = session.scalar(select(Run.id).where(Run.message == name)
                                .order_by(Run.id.desc()))
    if run_id is not None and not rebuild:
        engine.dispose()
        return run_id
    with session_scope(sessions) as session:
        # on the emulated bench (a run of its past), so that the server still runs it
        bench = session.scalar(select(BenchRow).where(BenchRow.name == "emulated")) or \
            BenchRow(name="emulated", kind="emulated")
        version = create_profile(session, f"{name} {time.time():.0f}",
                                 {**preset("straight").to_dict(), "name": name})
        run = Run(bench=bench, profile_version=version, realtime=False)
        session.add(run)
        session.flush()
        transition(run, "running")
        run_id = run.id
    rng = np.random.default_rng(0)
    index = np.arange(len(TRACE_CHANNELS))[None, :]
    begin = time.perf_counter()
    with TraceWriter(engine, run_id, TRACE_CHANNELS) as writer:
        for second in tqdm(range(duration), desc="writing the long run", unit="s",
                           mininterval=2.0):
            t = second + np.arange(1000) / 1000
            data = 10 * np.sin(2 * np.pi * t[:, None] / (5.0 + 3.0 * index))
            data += rng.normal(0, 0.1, data.shape)
            for start in range(0, 1000, 100):
                writer.append(t[start:start + 100], {
                    c: data[start:start + 100, j] for j, c in enumerate(TRACE_CHANNELS)})
    spent = time.perf_counter() - begin
    with session_scope(sessions) as session:
        transition(session.get(Run, run_id), "completed", message=name)
    engine.dispose()
    values = duration * 1000 * len(TRACE_CHANNELS)
    print(f"wrote {duration} s x {len(TRACE_CHANNELS)} channels: {values / spent / 1e6:.2f} M "
          f"values/s ({spent:.0f} s)")
    return run_id


# --- the server ------------------------------------------------------------------------------


class Server:
    def __init__(self, url: str) -> None:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            self.port = sock.getsockname()[1]
        self.base = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port), "--database",
             url], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, start_new_session=True)
        self.output: list[str] = []
        threading.Thread(target=lambda: self.output.extend(self.process.stdout),
                         daemon=True).start()

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError("the server exited:\n" + "".join(self.output))
            try:
                if httpx.get(f"{self.base}/api/health").json()["benches"].get(
                        "emulated") == "idle":
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("the server did not get ready:\n" + "".join(self.output))

    def stop(self) -> None:
        os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)


# --- live latency ------------------------------------------------------------------------------


def realtime_profile(duration: float) -> dict[str, Any]:
    spec = preset("straight").to_dict()
    spec.update(name=f"bench_ingest live {duration:g} s", duration=duration, stable_phase=None,
                segments=[{"start": 0.0, "end": duration / 2, "speed": 3.0},
                          {"start": duration / 2, "end": duration, "speed": 3.0}])
    return spec


async def client(url: str, out: dict[str, Any]) -> None:
    """One WebSocket client: latencies of every sample and of each frame's newest."""
    from websockets.asyncio.client import connect

    samples: list[np.ndarray] = []
    newest: list[float] = []
    async with connect(url, max_size=2**24) as ws:
        async for text in ws:
            arrived = time.time()
            message = json.loads(text)
            kind = message["type"]
            if kind == "frame" and message.get("t0") and not message.get("history"):
                t = message["t0"] + np.asarray(message["time"])
                samples.append(arrived - t)
                newest.append(arrived - t[-1])
            elif kind == "dropped":
                out["dropped"] += message["count"]
    out["samples"] = np.concatenate(samples) if samples else np.array([])
    out["newest"] = np.array(newest)


async def watch(urls: list[str]) -> list[dict[str, Any]]:
    results = [{"dropped": 0} for _ in urls]
    await asyncio.gather(*(client(u, r) for u, r in zip(urls, results, strict=True)))
    return results


def live_run(http: httpx.Client, token: str, profile_id: int, clients: int) -> dict[str, Any]:
    run = http.post("/api/runs", json={"profile_id": profile_id, "hold": True}).json()
    url = (f"ws://{http.base_url.host}:{http.base_url.port}/api/runs/{run['id']}/live"
           f"?token={token}")
    results: list[dict[str, Any]] = []
    if clients:
        loop_thread = threading.Thread(
            target=lambda: results.extend(asyncio.run(watch([url] * clients))))
        loop_thread.start()
        time.sleep(1.0)  # every client subscribed before the run starts
    http.post(f"/api/runs/{run['id']}/start")
    while http.get(f"/api/runs/{run['id']}").json()["state"] in ("queued", "running"):
        time.sleep(0.2)
    if clients:
        loop_thread.join(30)
    return {"run": http.get(f"/api/runs/{run['id']}").json(), "clients": results}


def ms(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) * 1e3 if len(values) else float("nan")


def report_lateness(label: str, metrics: dict[str, Any]) -> None:
    print(f"  loop lateness, {label:<16} p50 {metrics['lateness_p50'] * 1e6:6.1f} µs  "
          f"p99 {metrics['lateness_p99'] * 1e6:7.1f} µs  max {metrics['lateness_max'] * 1e3:6.2f} "
          f"ms  overruns {metrics['overruns']}  missed {metrics['missed_periods']}")


# --- trace queries -----------------------------------------------------------------------------


def timed_get(http: httpx.Client, path: str, params: dict[str, Any], repeats: int) -> np.ndarray:
    http.get(path, params=params).raise_for_status()  # warm-up
    times = []
    for _ in range(repeats):
        begin = time.perf_counter()
        answer = http.get(path, params=params)
        answer.raise_for_status()
        answer.json()
        times.append(time.perf_counter() - begin)
    return np.array(times) * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=20, help="WebSocket clients (20)")
    parser.add_argument("--duration", type=float, default=20.0, help="live run in s (20)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the run with no client")
    parser.add_argument("--long-duration", type=int, default=3600, help="long run in s (3600)")
    parser.add_argument("--repeats", type=int, default=20, help="timed trace queries (20)")
    parser.add_argument("--cache-dir", type=Path, default=REPO / "out" / "bench_ingest")
    parser.add_argument("--rebuild", action="store_true", help="write the long run again")
    parser.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    parser.add_argument("--database", metavar="URL",
                        help="the server's database (default: SQLite in --cache-dir), e.g. "
                             "postgresql+psycopg://postgres@127.0.0.1/bench_ingest")
    args = parser.parse_args(argv)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    url = args.database or f"sqlite:///{args.cache_dir}/bench.db"
    print(f"database: {url}")
    upgrade(url)
    long_id = long_run(url, args.long_duration, args.rebuild)
    password = ensure_user(url)

    server = Server(url)
    try:
        server.wait_ready()
        token = httpx.post(f"{server.base}/api/auth/token",
                           data={"username": USER, "password": password}).json()["access_token"]
        http = httpx.Client(base_url=server.base, timeout=120,
                            headers={"Authorization": f"Bearer {token}"})
        profile = http.post("/api/profiles", json={
            "spec": realtime_profile(args.duration),
            "name": f"bench_ingest live {time.time():.0f}"}).json()

        print(f"\nlive: {args.duration:g} s real-time run, {args.clients} WebSocket clients at "
              "full rate (1 kHz)")
        baseline = None if args.no_baseline else live_run(http, token, profile["id"], 0)
        live = live_run(http, token, profile["id"], args.clients)
        samples = np.concatenate([c["samples"] for c in live["clients"]])
        newest = np.concatenate([c["newest"] for c in live["clients"]])
        received = [len(c["samples"]) for c in live["clients"]]
        expected = live["run"]["trace"]["n_samples"]
        print(f"  samples per client: {min(received)}-{max(received)} of {expected}; "
              f"dropped messages: {sum(c['dropped'] for c in live['clients'])}")
        print(f"  latency per sample   p50 {ms(samples, 50):6.1f}  p99 {ms(samples, 99):6.1f}  "
              f"max {ms(samples, 100):6.1f} ms")
        print(f"  latency per frame    p50 {ms(newest, 50):6.1f}  p99 {ms(newest, 99):6.1f}  "
              f"max {ms(newest, 100):6.1f} ms  (newest sample: the pipeline alone)")
        if baseline is not None:
            report_lateness("no client", baseline["run"]["metrics"])
        report_lateness(f"{args.clients} clients", live["run"]["metrics"])

        print(f"\ntrace over HTTP: {args.long_duration} s x {len(TRACE_CHANNELS)} channels "
              f"at 1 kHz, {args.repeats} requests each after a warm-up")
        path = f"/api/runs/{long_id}/trace"
        start = args.long_duration / 2
        cases = {
            "whole run, all channels, 2000 points": {"points": 2000},
            "whole run, 4 channels, 2000 points": {
                "points": 2000, "channels": "speed_l,speed_r,torque_l,torque_r"},
            "10 s window, 4 channels, full rate": {
                "points": 20000, "start": start, "end": start + 10,
                "channels": "speed_l,speed_r,torque_l,torque_r"},
        }
        medians = {}
        print("  case                                      median    p90     max   body")
        for name, params in cases.items():
            times = timed_get(http, path, params, args.repeats)
            size = len(http.get(path, params=params).content)
            medians[name] = float(np.median(times))
            print(f"  {name:<40} {np.median(times):6.1f} {np.percentile(times, 90):6.1f} "
                  f"{times.max():7.1f} ms {size / 1e6:5.2f} MB")
        http.close()
    finally:
        server.stop()

    latency_ok = ms(samples, 99) < LATENCY_TARGET_MS
    query_ok = medians["whole run, all channels, 2000 points"] < QUERY_TARGET_MS
    print(f"\nlive latency p99 {ms(samples, 99):.1f} ms, target < {LATENCY_TARGET_MS:.0f} ms: "
          f"{'PASS' if latency_ok else 'FAIL'}")
    print(f"whole-run trace over HTTP median "
          f"{medians['whole run, all channels, 2000 points']:.1f} ms, target < "
          f"{QUERY_TARGET_MS:.0f} ms: {'PASS' if query_ok else 'FAIL'}")
    return 1 if args.check and not (latency_ok and query_ok) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: a 1 kHz real-time emulated run streaming through the scheduler to live subscribers.

Run from the repository root::

    .venv/bin/python -m bench.bench_live                  # 20 s runs, 20 subscribers
    .venv/bin/python -m bench.bench_live --duration 5     # quicker
    .venv/bin/python -m bench.bench_live --check          # exit 1 if the latency target is missed

Four runs, each in a fresh worker process:

1. *bare loop*: the worker's run (``app.worker.run_test``) in a process of its own with no
   server: frames built and thrown away. The loop's lateness without storage or streaming.
2. *storage*: the same run queued on a ``Scheduler`` (SQLite file in WAL mode, a spawned
   worker over ``multiprocessing.connection`` on 127.0.0.1), nobody watching.
3. *storage + N subscribers*: the same with ``--subscribers`` live-hub subscriptions at full
   rate on one asyncio event loop in the server process, as WebSocket handlers would be; each
   takes the JSON text of every message it gets (``Message.json()``, encoded once and shared).
   No WebSocket: the network hop to a browser is measured end to end by Helper B's benchmark.
4. *as fast as possible*: a longer virtual-time run through the scheduler: the sustained rate at
   which samples are stored when the loop is not the limit.

Reported: the loop's lateness (``RealTimeClock`` statistics of the run: p50, p99, p99.9, max,
overruns, missed periods), samples stored per second, the storage backlog (messages waiting for
the bench thread) and the live latency from a sample's loop time to its arrival at a subscriber
(``time.time()`` on arrival minus ``t0 + time``; the worker and the server share the clock).
Latency is given per sample (includes the wait for the frame to fill: ``frame_interval``) and
per frame for its newest sample (the pipeline alone). Target: per-sample p99 under 100 ms.
Last, the command latency: from ``abort()``/``estop()`` to the loop time the loop stopped at
(the loop polls its stop request every upper step, 10 ms).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from sqlalchemy import select

from app.live import Subscription
from app.scheduler import Scheduler
from app.storage import (
    BenchRow,
    EventKind,
    EventRow,
    Run,
    create_profile,
    make_engine,
    make_sessionmaker,
    session_scope,
    trace_info,
    upgrade,
)
from app.worker import FRAME_INTERVAL
from core.profiles import TestProfile, preset

BENCH = "emulated"
TARGET_P99 = 0.100  # s, live latency per sample
LATENESS_KEYS = ("lateness_p50", "lateness_p99", "lateness_p999", "lateness_max", "overruns",
                 "missed_periods", "realtime_scheduling")

BARE = """
import json, sys
from app.worker import run_test, warm_up
from core.profiles import profile_from_dict
warm_up()
status, lateness = run_test(profile_from_dict(json.loads(sys.argv[1])), True, lambda m: None,
                            frame_interval=float(sys.argv[2]))
print(json.dumps({"status": status, **lateness}))
"""


def cruise(duration: float) -> TestProfile:
    """Straight at 5 m/s from the start (already at speed): a steady 1 kHz run."""
    return preset("straight").replace(
        name=f"cruise-{duration:g}s", duration=duration, initial_speed=5.0,
        segments=[{"start": 0.0, "end": duration, "speed": 5.0}], stable_phase=None,
    )  # fmt: skip


def bare_loop(profile: TestProfile, frame_interval: float) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", BARE, json.dumps(profile.to_dict()), str(frame_interval)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return json.loads(out.stdout.splitlines()[-1])


class Watchers:
    """N subscriptions on one asyncio loop in a thread of its own; latencies on arrival."""

    def __init__(self, subs: list[Subscription]) -> None:
        self.subs = subs
        self.per_sample: list[np.ndarray] = []
        self.newest: list[float] = []
        self.dropped = 0
        self.frames = 0
        self.thread = threading.Thread(target=asyncio.run, args=(self._main(),))
        self.thread.start()

    async def _main(self) -> None:
        await asyncio.gather(*(self._watch(sub) for sub in self.subs))

    async def _watch(self, sub: Subscription) -> None:
        async for message in sub:
            now = time.time()
            message.json()  # what a WebSocket handler sends (encoded once, shared)
            if message["type"] == "dropped":
                self.dropped += message["count"]
            elif message["type"] == "frame" and message.get("t0") is not None:
                sample_times = message["t0"] + np.asarray(message["time"])
                self.per_sample.append(now - sample_times)
                self.newest.append(now - sample_times[-1])
                self.frames += 1


def add_run(engine, profile: TestProfile, realtime: bool) -> int:
    with session_scope(make_sessionmaker(engine)) as session:
        bench = session.query(BenchRow).filter_by(name=BENCH).one()
        version = create_profile(session, f"{profile.name}-{time.monotonic_ns()}", profile)
        run = Run(profile_version=version, bench=bench, realtime=realtime)
        session.add(run)
        session.flush()
        return run.id


def scheduled_run(scheduler: Scheduler, profile: TestProfile, realtime: bool,
                  subscribers: int) -> dict:
    engine = scheduler.engine
    run_id = add_run(engine, profile, realtime)
    subs = [scheduler.hub.subscribe(run_id) for _ in range(subscribers)]
    watchers = Watchers(subs) if subs else None
    started = time.perf_counter()
    scheduler.queue(run_id)
    backlog = 0
    while scheduler.wait_for(run_id, 0.1) is None:
        backlog = max(backlog, scheduler.pending(BENCH))
    wall = time.perf_counter() - started
    if watchers is not None:
        watchers.thread.join()
    with make_sessionmaker(engine)() as session:
        metrics = dict(session.get(Run, run_id).metrics)
    samples = trace_info(engine, run_id).n_samples
    result = {"metrics": metrics, "samples": samples, "wall": wall, "backlog": backlog}
    if watchers is not None:
        result.update(per_sample=np.concatenate(watchers.per_sample),
                      newest=np.asarray(watchers.newest), dropped=watchers.dropped,
                      frames=watchers.frames)
    return result


def command_latency(scheduler: Scheduler, repeats: int) -> list[float]:
    """Wall time from ``abort()`` / ``estop()`` to the loop time at which the loop stopped."""
    engine, latencies = scheduler.engine, []
    for k in range(repeats):
        run_id = add_run(engine, cruise(30.0), True)
        scheduler.queue(run_id)
        while scheduler.run_clock_origin(BENCH, run_id) is None:
            time.sleep(0.01)
        time.sleep(0.3)
        asked = time.time()
        if k == repeats - 1:
            scheduler.estop(BENCH, "bench")
        else:
            scheduler.abort(run_id, "bench")
        scheduler.wait_for(run_id, 60)
        with make_sessionmaker(engine)() as session:
            stop = session.scalars(
                select(EventRow.run_time).where(EventRow.run_id == run_id,
                                             EventRow.kind == EventKind.OPERATOR_ACTION)
            ).one()
        latencies.append(scheduler.run_clock_origin(BENCH, run_id) + stop - asked)
    scheduler.reset(BENCH, "bench")
    return latencies


def lateness_line(name: str, m: dict) -> str:
    us = 1e6
    return (f"  {name:<28} p50 {m['lateness_p50'] * us:7.1f} µs  p99 {m['lateness_p99'] * us:7.1f}"
            f" µs  p99.9 {m['lateness_p999'] * us:8.1f} µs  max {m['lateness_max'] * 1e3:6.2f} ms"
            f"  overruns {m['overruns']:4d}  missed {m['missed_periods']:3d}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="s of each real-time run")
    parser.add_argument("--subscribers", type=int, default=20)
    parser.add_argument("--frame-interval", type=float, default=FRAME_INTERVAL,
                        help="s of loop time per frames message")
    parser.add_argument("--fast-duration", type=float, default=60.0,
                        help="s of the as-fast-as-possible run")
    parser.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    args = parser.parse_args(argv)

    profile = cruise(args.duration)
    print(f"1 kHz emulated run, {args.duration:g} s real time; frames every "
          f"{args.frame_interval * 1e3:g} ms of loop time; {args.subscribers} subscribers")
    bare = bare_loop(profile, args.frame_interval)
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        upgrade(url)
        engine = make_engine(url)
        scheduler = Scheduler(engine, frame_interval=args.frame_interval)
        scheduler.start()
        try:
            if not scheduler.wait_ready(BENCH, 60):
                raise RuntimeError("the worker did not connect")
            stored = scheduled_run(scheduler, profile, True, 0)
            watched = scheduled_run(scheduler, profile, True, args.subscribers)
            fast = scheduled_run(scheduler, cruise(args.fast_duration), False, 0)
            commands = np.asarray(command_latency(scheduler, 5)) * 1e3
        finally:
            scheduler.stop()
            engine.dispose()

    print("loop lateness (RealTimeClock, per 1 ms period), SCHED_FIFO granted:",
          bare["realtime_scheduling"])
    print(lateness_line("bare loop (no server)", bare))
    print(lateness_line("storage", stored["metrics"]))
    print(lateness_line(f"storage + {args.subscribers} subscribers", watched["metrics"]))
    for name, r in (("storage", stored), (f"storage + {args.subscribers} subscribers", watched)):
        print(f"stored ({name}): {r['samples']} samples in {r['wall']:.2f} s wall "
              f"(queue to final state), max backlog {r['backlog']} messages")
    print(f"as fast as possible: {fast['samples']} samples stored in {fast['wall']:.2f} s = "
          f"{fast['samples'] / fast['wall']:,.0f} samples/s sustained "
          f"({fast['samples'] * 33 / fast['wall']:,.0f} values/s), max backlog "
          f"{fast['backlog']} messages")
    per_sample, newest = watched["per_sample"] * 1e3, watched["newest"] * 1e3
    p50, p99 = np.percentile(per_sample, [50, 99])
    n50, n99, nmax = *np.percentile(newest, [50, 99]), newest.max()
    print(f"live latency over {args.subscribers} subscribers, {watched['frames']} frames, "
          f"{watched['dropped']} messages dropped:")
    print(f"  per sample:             p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  "
          f"(target p99 < {TARGET_P99 * 1e3:g} ms)")
    print(f"  newest sample of frame: p50 {n50:6.1f} ms  p99 {n99:6.1f} ms  max {nmax:6.1f} ms")
    print(f"command latency (abort x{len(commands) - 1}, e-stop x1: call to the loop's stop): "
          f"median {np.median(commands):.1f} ms, max {commands.max():.1f} ms")
    return 1 if args.check and p99 >= TARGET_P99 * 1e3 else 0


if __name__ == "__main__":
    sys.exit(main())

"""Soak benchmark (not in CI): one long real-time run through the scheduler, sampled each minute.

Run from the repository root::

    .venv/bin/python -m bench.bench_soak                # 60 minutes
    .venv/bin/python -m bench.bench_soak --minutes 3    # shorter

One 1 kHz real-time run of the ``straight`` preset stretched to ``--minutes`` (5 m/s), queued on
a Scheduler with an SQLite file (WAL) and a spawned emulated-bench worker, one live-hub
subscriber taking every frame (as the console does). Every ``--interval`` s (60) it prints:

- *worker RSS* and *server RSS* (MiB, /proc/PID/statm): what must stay flat;
- *delay*: for the newest sample of each live frame, its arrival at the subscriber minus its
  loop time on the wall clock (``t0 + time``), p99 and max over the interval: it grows if the
  loop or the pipeline falls behind;
- *samples* stored so far and *storage* (the database file with its WAL, MiB).

At the end: the run's own lateness statistics (RealTimeClock: p99, max, overruns) and the RSS
growth of each process from the second sample to the last, in MiB per hour ("flat" below
10 MiB/h).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from sqlalchemy import select

from app.scheduler import Scheduler
from app.storage import (
    BenchRow,
    Run,
    create_profile,
    make_engine,
    make_sessionmaker,
    session_scope,
    trace_info,
    upgrade,
)
from core.profiles import preset

PAGE = os.sysconf("SC_PAGE_SIZE")
FLAT = 10.0  # MiB/h: growth below this counts as flat


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/statm") as statm:
        return int(statm.read().split()[1]) * PAGE / 2**20


class Delays:
    """One subscriber on its own asyncio loop: each frame's newest-sample delay on arrival."""

    def __init__(self, scheduler: Scheduler, bench: str, run_id: int) -> None:
        self.scheduler, self.bench, self.run_id = scheduler, bench, run_id
        self.sub = scheduler.hub.subscribe(run_id, max_queue=10_000)
        self.lock = threading.Lock()
        self.delays: list[float] = []
        self.thread = threading.Thread(target=asyncio.run, args=(self._watch(),), daemon=True)
        self.thread.start()

    async def _watch(self) -> None:
        async for message in self.sub:
            if message["type"] == "frame" and message.get("t0") is not None:
                delay = time.time() - (message["t0"] + float(message["time"][-1]))
                with self.lock:
                    self.delays.append(delay)

    def take(self) -> np.ndarray:
        with self.lock:
            taken, self.delays = self.delays, []
        return np.asarray(taken)


def storage_mib(path: Path) -> float:
    files = [path, path.with_name(path.name + "-wal")]
    return sum(f.stat().st_size for f in files if f.exists()) / 2**20


def queue_run(scheduler: Scheduler, seconds: float) -> int:
    profile = preset("straight").replace(
        name="soak", duration=seconds, stable_phase=None,
        segments=[{"start": 0.0, "end": seconds, "speed": 5.0}])
    with session_scope(scheduler.sessions) as session:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == "emulated"))
        run = Run(profile_version=create_profile(session, profile.name, profile), bench=bench,
                  realtime=True, parameters={})
        session.add(run)
        session.flush()
        run_id = run.id
    scheduler.queue(run_id)
    return run_id


def growth(samples: list[tuple[float, float]]) -> float:
    """MiB per hour from the second sample to the last (the first is the warm-up)."""
    if len(samples) < 3:
        return float("nan")
    (t1, m1), (t2, m2) = samples[1], samples[-1]
    return (m2 - m1) / max(t2 - t1, 1e-9) * 3600


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--interval", type=float, default=60.0, help="s between samples")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "soak.db"
        url = f"sqlite:///{db}"
        upgrade(url)
        engine = make_engine(url)
        with session_scope(make_sessionmaker(engine)) as session:
            session.add(BenchRow(name="emulated"))
        with Scheduler(engine) as scheduler:
            assert scheduler.wait_ready("emulated", 60)
            worker = scheduler.worker_pid("emulated")
            run_id = queue_run(scheduler, args.minutes * 60)
            delays = Delays(scheduler, "emulated", run_id)
            start = time.monotonic()
            worker_rss, server_rss = [], []
            print(f"{'min':>5} {'worker MiB':>10} {'server MiB':>10} {'delay p99 ms':>12} "
                  f"{'max ms':>8} {'samples':>10} {'storage MiB':>11}")
            while scheduler.wait_for(run_id, args.interval) is None:
                minute = (time.monotonic() - start) / 60
                w, s = rss_mib(worker), rss_mib(os.getpid())
                worker_rss.append((time.monotonic(), w))
                server_rss.append((time.monotonic(), s))
                d = delays.take() * 1000
                p99, dmax = (np.percentile(d, 99), d.max()) if d.size else (np.nan, np.nan)
                samples = trace_info(engine, run_id).n_samples
                print(f"{minute:5.1f} {w:10.1f} {s:10.1f} {p99:12.1f} {dmax:8.1f} "
                      f"{samples:10d} {storage_mib(db):11.1f}", flush=True)
            with scheduler.sessions() as session:
                metrics = session.get(Run, run_id).metrics or {}
        engine.dispose()
    print(f"run: {metrics.get('status')}, {metrics.get('samples')} samples, lateness p99 "
          f"{1e6 * metrics.get('lateness_p99', float('nan')):.0f} µs, max "
          f"{1e3 * metrics.get('lateness_max', float('nan')):.1f} ms, overruns "
          f"{metrics.get('overruns')}")
    for name, series in (("worker", worker_rss), ("server", server_rss)):
        rate = growth(series)
        verdict = "flat" if abs(rate) < FLAT else "GROWING"
        print(f"{name} RSS growth: {rate:+.1f} MiB/h ({verdict})")


if __name__ == "__main__":
    main()

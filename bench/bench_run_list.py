"""Benchmark: CPU time of one run list page and one run (``app.api.runs``), in-process.

Run from the repository root::

    .venv/bin/python -m bench.bench_run_list                    # both backends, 200 runs
    .venv/bin/python -m bench.bench_run_list --database sqlite --repeats 400

A fresh database per backend (a temporary SQLite file; a temporary PostgreSQL database on the
server of ``--postgres URL``, a role that may CREATE DATABASE: default
$TRACKBENCH_BENCH_POSTGRES, else postgres@127.0.0.1:5432) holds ``--runs`` runs as a console
sees them: most finished with a run record, metrics with a measurement, a note and a trace
header; some queued, some still running. Side by side, alternating in the same loop, on a new
session per request (as a request has):

- *ORM path*: the page as run_out builds it: the runs loaded as ORM objects
  (``RUN_OUT_LOADS``), each validated as a ``RunOut``, the ``RunPage`` serialised by pydantic;
- *list_runs*: the route itself (rows of exactly RunOut's columns, elements kept by their row);
- and the same for one run (``GET /api/runs/{id}``: ``get_run`` against ``run_out``).

Both must answer the same bytes (checked once). Figures are CPU-time medians (``time.process_time``
over ``--repeats`` requests of each): on a shared machine wall time measures the neighbours. The
route's HTTP and token-check costs are not included (bench_api_load measures those).
"""

from __future__ import annotations

import argparse
import os
import secrets
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from app import run_record
from app.api import runs
from app.api.answers import json_answer
from app.api.schemas import RunOut, RunPage
from app.storage import (
    BenchRow,
    Run,
    TraceRow,
    create_profile,
    create_user,
    make_engine,
    make_sessionmaker,
    session_scope,
    transition,
    upgrade,
    utcnow,
)
from bench.bench_trace_query import DEFAULT_POSTGRES, POSTGRES_ENV, _admin, postgres_database
from core.profiles import preset

LIMIT = 50  # bench_api_load's page


def seed(url: str, count: int) -> None:
    """``count`` runs: every 7th queued, every 11th still running, the others completed."""
    upgrade(url)
    engine = make_engine(url)
    with session_scope(make_sessionmaker(engine)) as session:
        user = create_user(session, "bench", "operator", secrets.token_hex(8))
        bench = BenchRow(name="emulated", kind="emulated")
        version = create_profile(session, "bench_run_list", preset("straight").to_dict())
        for i in range(count):
            run = Run(bench=bench, profile_version=version, realtime=bool(i % 2), created_by=user,
                      parameters={"hold": True} if i % 5 == 0 else {"x": i})
            session.add(run)
            session.flush()
            if i % 7 == 0:
                continue
            transition(run, "running")
            run.record = run_record.at_start(run, {"host": "rig", "pid": 1})
            if i % 11 == 0:
                continue
            transition(run, "completed", message="stored by bench_run_list")
            run.metrics = {"passed": True, "verdict": "pass", "sync_deviation_max": 0.1 * i,
                           "measurements": [{"name": "m", "value": 1.5 * i, "unit": "m",
                                             "low": 0.0, "high": 2.0, "outcome": "pass",
                                             "reason": ""}]}
            run.passed, run.verdict = True, "pass"
            run.notes = [{"user": "bench", "time": utcnow().isoformat(), "text": "note ≤ 200"}]
            session.add(TraceRow(run=run, channels=["speed_l", "speed_r"], dtype="<f4",
                                 bucket_samples=64, fanout=16, block_buckets=64, n_samples=1000,
                                 t_first=0.0, t_last=0.999, complete=True))
    engine.dispose()


def orm_page(session: Any) -> bytes:
    """The page as the ORM path makes it: what list_runs answered before issue 18's change."""
    total = session.scalar(select(func.count()).select_from(select(Run).subquery())) or 0
    page = session.scalars(select(Run).order_by(Run.id.desc()).limit(LIMIT)
                           .options(*runs.RUN_OUT_LOADS))
    return json_answer(RunPage(total=total, items=[runs.run_out(session, r) for r in page]),
                       RunPage).body


def route_page(session: Any) -> bytes:
    return runs.list_runs(user=None, session=session, state=None, bench=None, campaign_id=None,
                          verdict=None, limit=LIMIT, offset=0).body


def measure(url: str, repeats: int) -> dict[str, float]:
    """CPU ms (median) of each way, alternating."""
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with sessions() as session:
        run_id = session.scalar(select(func.max(Run.id)).where(Run.state == "completed"))
    ways: dict[str, Callable[[Any], bytes]] = {
        "page, ORM path": orm_page,
        "page, list_runs": route_page,
        "run, ORM path": lambda s: json_answer(
            runs.run_out(s, runs.find_run(s, run_id, *runs.RUN_OUT_LOADS)), RunOut).body,
        "run, get_run": lambda s: runs.get_run(run_id, None, s).body,
    }
    answers = {}
    times: dict[str, list[float]] = {name: [] for name in ways}
    for i in range(repeats + 1):
        for name, way in ways.items() if i % 2 else reversed(ways.items()):
            with sessions() as session:
                begin = time.process_time()
                answers[name] = way(session)
                if i:  # the first round warms up (statement caches, kept elements)
                    times[name].append(time.process_time() - begin)
    engine.dispose()
    names = list(ways)
    for orm, new in (names[:2], names[2:]):
        if answers[orm] != answers[new]:
            raise SystemExit(f"{new} answers other bytes than the {orm}")
    return {name: statistics.median(t) * 1e3 for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=200, help="runs in the database (200)")
    parser.add_argument("--repeats", type=int, default=200, help="requests of each way (200)")
    parser.add_argument("--database", choices=("sqlite", "postgresql", "both"), default="both")
    parser.add_argument("--postgres", metavar="URL",
                        default=os.environ.get(POSTGRES_ENV, DEFAULT_POSTGRES),
                        help=f"PostgreSQL admin URL (${POSTGRES_ENV}, else {DEFAULT_POSTGRES})")
    args = parser.parse_args(argv)
    backends = ["sqlite", "postgresql"] if args.database == "both" else [args.database]
    print(f"CPU per request (median of {args.repeats}), {args.runs} runs, pages of {LIMIT}; "
          f"load average {os.getloadavg()[0]:.2f}")
    for backend in backends:
        with tempfile.TemporaryDirectory() as directory:
            if backend == "sqlite":
                url, name = f"sqlite:///{Path(directory) / 'runs.db'}", None
            else:
                name = f"bench_run_list_{secrets.token_hex(4)}"
                url, _ = postgres_database(args.postgres, name, fresh=True)
            try:
                seed(url, args.runs)
                ms = measure(url, args.repeats)
            finally:
                if name is not None:
                    _admin(args.postgres, f"DROP DATABASE {name} WITH (FORCE)")
        print(f"  {backend}:")
        for orm, new in (list(ms)[:2], list(ms)[2:]):
            print(f"    {orm:<16} {ms[orm]:6.2f} ms   {new:<16} {ms[new]:6.2f} ms   "
                  f"{ms[orm] / ms[new]:4.1f}x")
    print(f"  load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())

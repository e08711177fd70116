"""Benchmark: trace ingest and trace queries on a long 1 kHz run (``app.storage.traces``).

Run from the repository root::

    .venv/bin/python -m bench.bench_trace_query              # 1 h x 40 channels (built once)
    .venv/bin/python -m bench.bench_trace_query --duration 300   # a quick run: 5 min
    .venv/bin/python -m bench.bench_trace_query --check      # exit 1 if the target is missed
    .venv/bin/python -m bench.bench_trace_query --database sqlite   # one backend only

Both backends by default, side by side: SQLite and PostgreSQL (``--postgres URL``: a role that
may CREATE DATABASE; default $TRACKBENCH_BENCH_POSTGRES, else postgres@127.0.0.1:5432). The run
is written once per backend, into ``out/bench_trace_query/`` (SQLite, ~0.7 GB for 1 h x 40
channels as float32) or into the database ``bench_trace_<duration>s_<channels>ch``, and reused
by later invocations; ``--rebuild`` writes it again. The building pass reports its ingest rate;
every invocation also measures ingest afresh on a short run (``--ingest-duration``) in a
temporary database. The size is the SQLite file, or the trace tables with their indexes and
TOAST on PostgreSQL (after a VACUUM FULL of the pyramid, whose open blocks are rewritten at each
flush: what autovacuum keeps it at); "per hour" scales it to a 1 h run at 1 kHz.

Target: a whole-run query of all channels downsampled to 2000 points per channel takes under
100 ms median. Window queries (random positions, all or a few channels) and a full-rate export
pass (``iter_trace``) are reported for comparison. Times are wall-clock medians over
``--repeats`` queries after one warm-up; the database file is then in the OS page cache, as it
is on a server that answers queries all day. Ingest rates are channel values per second
(samples x channels), counting only the time spent in the writer (not making the signals).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from tqdm import tqdm

from app.storage import (
    BenchRow,
    Run,
    TraceWriter,
    create_profile,
    iter_trace,
    make_engine,
    make_sessionmaker,
    read_trace,
    upgrade,
)

RATE = 1000  # Hz
FRAME = 100  # samples per append: the worker sends a batch every 0.1 s
TARGET_MS = 100.0
POINTS = 2000
POSTGRES_ENV = "TRACKBENCH_BENCH_POSTGRES"
DEFAULT_POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
TRACE_TABLES = ("traces", "trace_chunks", "trace_chunk_channels", "trace_summaries")


def signal_second(second: int, channels: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """One second of data: sines of different periods, noise, and now and then a spike."""
    t = second + np.arange(RATE) / RATE
    j = np.arange(channels)[None, :]
    data = 100.0 * np.sin(2 * np.pi * t[:, None] / (5.0 + 3.0 * j)) + rng.normal(0, 1, (RATE, 1))
    if second % 97 == 0:
        data[rng.integers(RATE), rng.integers(channels)] += 1e4
    return t, data


def new_run(url: str) -> int:
    upgrade(url)
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        version = create_profile(session, "bench", {"name": "bench"})
        run = Run(bench=BenchRow(name="bench"), profile_version=version)
        session.add(run)
        session.commit()
        run_id = run.id
    engine.dispose()
    return run_id


def ingest(url: str, duration: int, channels: int, progress: bool) -> dict[str, float]:
    """Write a ``duration`` s run; return the writer's time and channel values per second."""
    run_id = new_run(url)
    engine = make_engine(url)
    names = [f"channel_{j:02d}" for j in range(channels)]
    rng = np.random.default_rng(0)
    writer = TraceWriter(engine, run_id, names)
    spent = 0.0
    for second in tqdm(
        range(duration),
        desc="writing",
        unit="s",
        disable=not progress,
        mininterval=2.0,
        file=sys.stdout,
    ):
        t, data = signal_second(second, channels, rng)
        begin = time.perf_counter()
        for start in range(0, RATE, FRAME):
            stop = start + FRAME
            writer.append(t[start:stop], {n: data[start:stop, j] for j, n in enumerate(names)})
        spent += time.perf_counter() - begin
    begin = time.perf_counter()
    writer.close()
    spent += time.perf_counter() - begin
    engine.dispose()
    values = duration * RATE * channels
    return {"seconds": spent, "values_per_s": values / spent, "run_id": run_id}


def _admin(admin_url: str, statement: str) -> None:
    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(text(statement))
    engine.dispose()


def postgres_database(admin_url: str, name: str, fresh: bool) -> tuple[str, bool]:
    """The URL of database ``name`` on the server of ``admin_url`` (dropped first if fresh),
    and whether it is new."""
    engine = create_engine(admin_url)
    with engine.connect() as connection:
        exists = connection.scalar(text("SELECT 1 FROM pg_database WHERE datname = :n"),
                                   {"n": name})
    engine.dispose()
    if exists and fresh:
        _admin(admin_url, f"DROP DATABASE {name} WITH (FORCE)")
    if fresh or not exists:
        _admin(admin_url, f"CREATE DATABASE {name}")
    url = make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    return url, fresh or not exists


def stored_bytes(url: str) -> int:
    """Bytes the traces take: the SQLite file (+ WAL), or the trace tables on PostgreSQL."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        return sum(Path(f"{parsed.database}{s}").stat().st_size
                   for s in ("", "-wal") if Path(f"{parsed.database}{s}").exists())
    # The writer rewrites the open blocks of the min/max pyramid at each flush; autovacuum
    # reclaims the old versions on a production server (this one may run without it).
    _admin(url, "VACUUM FULL traces, trace_summaries")
    engine = make_engine(url)
    with engine.connect() as connection:
        size = sum(connection.scalar(text(f"SELECT pg_total_relation_size('{table}')"))
                   for table in TRACE_TABLES)
    engine.dispose()
    return size


def cached_run(backend: str, args: argparse.Namespace) -> tuple[str, dict]:
    """The benchmark database's URL (the run built if missing) and the stats of the build."""
    duration, channels, cache = args.duration, args.channels, args.cache_dir
    stem = f"trace_{duration}s_{channels}ch"
    stats_path = cache / (f"{stem}.json" if backend == "sqlite" else f"postgres_{stem}.json")
    build = args.rebuild or not stats_path.exists()
    if backend == "sqlite":
        path = cache / f"{stem}.db"
        if build:
            for stale in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
                stale.unlink(missing_ok=True)
        url = f"sqlite:///{path}"
    else:
        url, new = postgres_database(args.postgres, f"bench_{stem}", fresh=build)
        build = build or new  # the stats of a database since dropped
    if build:
        stats_path.unlink(missing_ok=True)
        print(f"building {duration} s x {channels} channels at {RATE} Hz on {backend} ...")
        stats = ingest(url, duration, channels, progress=True)
        stats["built"] = time.strftime("%Y-%m-%d %H:%M")
        stats_path.write_text(json.dumps(stats))
    return url, json.loads(stats_path.read_text())


def fresh_ingest(backend: str, args: argparse.Namespace) -> dict[str, float]:
    """Ingest measured now, on a short run in a temporary database."""
    if backend == "sqlite":
        with tempfile.TemporaryDirectory(dir=args.cache_dir) as scratch:
            return ingest(f"sqlite:///{scratch}/ingest.db", args.ingest_duration, args.channels,
                          progress=False)
    name = f"bench_ingest_{secrets.token_hex(4)}"
    url, _ = postgres_database(args.postgres, name, fresh=True)
    try:
        return ingest(url, args.ingest_duration, args.channels, progress=False)
    finally:
        _admin(args.postgres, f"DROP DATABASE {name} WITH (FORCE)")


def timed(query: Callable[[], object], repeats: int) -> np.ndarray:
    query()  # warm-up
    times = []
    for _ in range(repeats):
        begin = time.perf_counter()
        query()
        times.append(time.perf_counter() - begin)
    return np.array(times) * 1e3


def window_query(engine, run_id, names, length, points, duration, rng) -> Callable[[], object]:
    def query() -> object:
        start = float(rng.uniform(0, max(duration - length, 0)))
        return read_trace(engine, run_id, names, start=start, end=start + length, points=points)

    return query


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=int, default=3600, help="run length in s (3600)")
    parser.add_argument("--channels", type=int, default=40, help="channels (40)")
    parser.add_argument("--repeats", type=int, default=20, help="timed queries per case (20)")
    parser.add_argument(
        "--ingest-duration",
        type=int,
        default=120,
        help="length in s of the fresh ingest measurement (120; 0 skips it)",
    )
    parser.add_argument("--cache-dir", type=Path, default=Path("out/bench_trace_query"))
    parser.add_argument("--rebuild", action="store_true", help="write the cached run again")
    parser.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    parser.add_argument("--database", choices=("sqlite", "postgresql", "both"), default="both",
                        help="which backend(s) (both)")
    parser.add_argument("--postgres", metavar="URL",
                        default=os.environ.get(POSTGRES_ENV, DEFAULT_POSTGRES),
                        help=f"PostgreSQL admin URL (${POSTGRES_ENV}, else {DEFAULT_POSTGRES})")
    args = parser.parse_args(argv)
    if args.duration < 10 or args.channels < 4:
        parser.error("--duration must be ≥ 10 and --channels ≥ 4")
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    backends = ["sqlite", "postgresql"] if args.database == "both" else [args.database]
    results = {backend: measure(backend, args) for backend in backends}

    names = list(next(iter(results.values()))["medians"])
    print("\nside by side (medians, ms)" + "".join(f"{b:>13}" for b in backends))
    for name in names:
        print(f"  {name:<42}" + "".join(f"{results[b]['medians'][name]:11.1f}   "
                                        for b in backends))
    for label, key, scale in (("MB per hour at 1 kHz", "bytes_per_hour", 1e-6),
                              ("ingest, M values/s", "ingest", 1e-6)):
        print(f"  {label:<42}" + "".join(f"{results[b][key] * scale:11.1f}   "
                                         for b in backends))
    failed = False
    for backend, result in results.items():
        whole = result["medians"][names[0]]
        verdict = "PASS" if whole < TARGET_MS else "FAIL"
        failed |= verdict == "FAIL"
        print(f"{backend}: whole-run query median {whole:.1f} ms, target < {TARGET_MS:.0f} ms: "
              f"{verdict}")
    return 1 if args.check and failed else 0


def measure(backend: str, args: argparse.Namespace) -> dict:
    """Build (or reuse) the run on ``backend``, time the queries; print as it goes."""
    print(f"\n=== {backend}")
    url, stats = cached_run(backend, args)
    size = stored_bytes(url)
    values = args.duration * RATE * args.channels
    print(
        f"run: {args.duration} s x {args.channels} channels at {RATE} Hz, float32, "
        f"{size / 1e6:.0f} MB stored ({size / values:.2f} B per value, "
        f"{size / args.duration * 3600 / 1e9:.2f} GB per hour)"
    )
    print(
        f"ingest while building ({stats['built']}): {stats['values_per_s'] / 1e6:.2f} M "
        f"values/s ({stats['seconds']:.1f} s of writer time)"
    )
    ingest_rate = stats["values_per_s"]
    if args.ingest_duration:
        fresh = fresh_ingest(backend, args)
        ingest_rate = fresh["values_per_s"]
        print(
            f"ingest now, {args.ingest_duration} s run: {fresh['values_per_s'] / 1e6:.2f} M "
            f"values/s = {fresh['values_per_s'] / args.channels / RATE:.0f}x real time"
        )

    engine = make_engine(url)
    run_id = int(stats["run_id"])
    all_names = [f"channel_{j:02d}" for j in range(args.channels)]
    few = all_names[:4]
    rng = np.random.default_rng(1)
    d = args.duration
    cases = [
        ("whole run, all channels, 2000 points", lambda: read_trace(engine, run_id, all_names,
                                                                    points=POINTS)),
        ("whole run, 4 channels, 2000 points", lambda: read_trace(engine, run_id, few,
                                                                  points=POINTS)),
        ("10 min window, all channels, 2000 points",
         window_query(engine, run_id, all_names, 600.0, POINTS, d, rng)),
        ("10 s window, all channels, 2000 points",
         window_query(engine, run_id, all_names, 10.0, POINTS, d, rng)),
        ("10 s window, 4 channels, 2000 points",
         window_query(engine, run_id, few, 10.0, POINTS, d, rng)),
        ("1 s window, all channels, full rate",
         window_query(engine, run_id, all_names, 1.0, POINTS, d, rng)),
    ]  # fmt: skip
    print(f"queries ({args.repeats} each after a warm-up)         median     p90      max")
    medians = {}
    for name, query in cases:
        ms = timed(query, args.repeats)
        medians[name] = float(np.median(ms))
        print(f"  {name:<42} {np.median(ms):7.1f} {np.percentile(ms, 90):7.1f} {ms.max():7.1f} ms")

    export_seconds = min(d, 300)
    begin = time.perf_counter()
    exported = 0
    for batch in iter_trace(engine, run_id, all_names):
        exported += len(batch) * args.channels
        if len(batch) and batch.time[-1] >= export_seconds:
            break
    export_rate = exported / (time.perf_counter() - begin)
    print(f"  full-rate export (iter_trace), all channels: {export_rate / 1e6:.1f} M values/s")
    engine.dispose()
    return {"medians": medians, "bytes_per_hour": size / d * 3600, "ingest": ingest_rate}


if __name__ == "__main__":
    sys.exit(main())

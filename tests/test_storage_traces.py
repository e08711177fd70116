"""Trace storage: exact full-rate read-back, min/max downsampling against a brute-force
reference, window edges, bad input, flushing, and a writer killed with SIGKILL mid-run."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator

import numpy as np
import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.exc import OperationalError

from app.storage import (
    BenchRow,
    Profile,
    Run,
    TraceData,
    TraceWriter,
    create_profile,
    iter_trace,
    latest_version,
    make_engine,
    make_sessionmaker,
    read_full_trace,
    read_trace,
    trace_info,
    transition,
)
from app.storage.engine import REPO_ROOT
from app.storage.models import TraceChunk, TraceChunkChannel, TraceSummary

pytestmark = pytest.mark.integration

RATE = 1000.0
# Small pyramid parameters: many levels and block boundaries with little data.
SMALL = {"bucket_samples": 4, "fanout": 2, "block_buckets": 8}


@pytest.fixture
def url(database_url: str) -> str:
    """A fresh migrated database, SQLite and PostgreSQL in turn (conftest.py)."""
    return database_url


@pytest.fixture
def engine(url: str) -> Iterator[Engine]:
    engine = make_engine(url)
    yield engine
    engine.dispose()


def new_run(engine: Engine) -> int:
    with make_sessionmaker(engine)() as session:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == "traces")) or \
            BenchRow(name="traces")
        profile = session.scalar(select(Profile).where(Profile.name == "trace-test"))
        if profile is None:
            version = create_profile(session, "trace-test", {"name": "trace-test"})
        else:
            version = latest_version(session, profile)
        run = Run(bench=bench, profile_version=version)
        session.add(run)
        session.commit()
        return run.id


def signals(n: int, channels: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Times at 1 kHz with a little jitter, and noisy sines (n, channels) without ties."""
    rng = np.random.default_rng(seed)
    time = np.arange(n) / RATE + rng.uniform(0, 2e-4, n)
    phase = np.arange(1, channels + 1)[None, :]
    data = np.sin(time[:, None] * phase) + rng.normal(0, 0.1, (n, channels))
    return time, data


def write(
    engine: Engine, time: np.ndarray, data: np.ndarray, frame: int = 50, **options: object
) -> int:
    run_id = new_run(engine)
    names = [f"ch{j}" for j in range(data.shape[1])]
    with TraceWriter(engine, run_id, names, **options) as writer:
        for start in range(0, len(time), frame):
            stop = start + frame
            writer.append(time[start:stop], {n: data[start:stop, j] for j, n in enumerate(names)})
    return run_id


def brute_force_check(
    result: TraceData, time: np.ndarray, raw: dict[str, np.ndarray], i0: int, i1: int
) -> None:
    """Each output pair is the (min, max) of the raw samples its bucket spans, in the order
    they occurred, and the buckets tile samples [i0, i1) without gaps or overlaps."""
    assert result.downsampled and len(result) % 2 == 0
    assert list(result.channels) == list(raw)
    cursor = i0
    for b in range(len(result) // 2):
        first = np.searchsorted(time, result.time[2 * b])
        last = np.searchsorted(time, result.time[2 * b + 1], side="right")
        assert first == cursor and last > first
        for name, values in raw.items():
            segment = values[first:last]
            low, high = sorted([segment.argmin(), segment.argmax()])
            assert tuple(result.channels[name][2 * b : 2 * b + 2]) == (segment[low], segment[high])
        cursor = last
    assert cursor == i1


def columns(data: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
    return {name: data[:, int(name[2:])] for name in names}


# --- full resolution ------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_full_rate_reads_back_exactly(engine: Engine, dtype: str) -> None:
    time, data = signals(3517, 3)
    run_id = new_run(engine)
    names = ["speed left", "speed right", "torque/left [N·m]"]
    sizes = itertools.cycle([1, 7, 13, 100, 250])
    with TraceWriter(
        engine, run_id, names, dtype=dtype, flush_interval=0.3, max_chunk_samples=200
    ) as writer:
        start = 0
        while start < len(time):
            stop = start + next(sizes)
            writer.append(time[start:stop], {n: data[start:stop, j] for j, n in enumerate(names)})
            start = stop
    stored = data.astype(dtype)

    full = read_full_trace(engine, run_id)
    np.testing.assert_array_equal(full.time, time)
    for j, name in enumerate(names):
        np.testing.assert_array_equal(full.channels[name], stored[:, j])
        assert full.channels[name].dtype == np.dtype(dtype)
    assert list(full.channels) == names and not full.downsampled

    batches = list(iter_trace(engine, run_id, ["torque/left [N·m]"], batch_samples=1000))
    assert [len(b) for b in batches] == [1000, 1000, 1000, 517]
    np.testing.assert_array_equal(
        np.concatenate([b.channels["torque/left [N·m]"] for b in batches]), stored[:, 2]
    )
    window = read_trace(
        engine, run_id, ["speed right"], start=time[1000], end=time[2999], points=2000
    )
    assert not window.downsampled
    np.testing.assert_array_equal(window.time, time[1000:3000])
    np.testing.assert_array_equal(window.channels["speed right"], stored[1000:3000, 1])
    info = trace_info(engine, run_id)
    assert (info.n_samples, info.t_first, info.t_last) == (3517, time[0], time[-1])
    assert info.complete and info.channels == tuple(names)


# --- downsampling ---------------------------------------------------------------------------


@pytest.mark.parametrize("options", [{}, SMALL], ids=["default-pyramid", "small-pyramid"])
def test_downsampling_matches_a_brute_force_min_max(engine: Engine, options: dict) -> None:
    time, data = signals(60_013, 3, seed=1)
    run_id = write(engine, time, data, frame=97, dtype="float64", **options)
    names = ["ch0", "ch2"]
    rng = np.random.default_rng(2)
    windows = [(0, len(time)), (1, len(time) - 1), (17, 40_000), (30_000, 30_900)]
    windows += [tuple(sorted(rng.integers(0, len(time), 2))) for _ in range(6)]
    for (i0, i1), points in itertools.product(windows, [2, 3, 50, 401, 2000]):
        if i1 - i0 <= points:
            continue
        result = read_trace(engine, run_id, names, start=time[i0], end=time[i1 - 1], points=points)
        assert len(result) <= points
        brute_force_check(result, time, columns(data, names), i0, i1)
    whole = read_trace(engine, run_id, names, points=2000)
    assert len(whole) == 2000  # as many points as asked for


def test_a_single_sample_spike_survives_downsampling(engine: Engine) -> None:
    n = 200_000
    time = np.arange(n) / RATE
    data = np.zeros((n, 2))
    data[123_457, 0], data[7, 1], data[n - 1, 1] = 7.5, -3.25, 2.0
    run_id = write(engine, time, data, frame=1000)
    for points in (2, 10, 1000):
        result = read_trace(engine, run_id, points=points)
        assert result.channels["ch0"].max() == 7.5 and result.channels["ch0"].min() == 0.0
        assert result.channels["ch1"].min() == -3.25 and result.channels["ch1"].max() == 2.0
        # The spike is drawn inside the bucket that holds it.
        b = int(np.argmax(result.channels["ch0"])) // 2
        assert result.time[2 * b] <= time[123_457] <= result.time[2 * b + 1]
    zoom = read_trace(engine, run_id, ["ch0"], start=123.0, end=124.0, points=100)
    assert zoom.channels["ch0"].max() == 7.5
    assert zoom.time[0] == 123.0 and zoom.time[-1] == 124.0


def test_downsampling_keeps_the_order_of_extremes(engine: Engine) -> None:
    time = np.arange(50_000) / RATE
    data = np.stack([np.linspace(10, -10, len(time)), np.linspace(-1, 1, len(time))], axis=1)
    run_id = write(engine, time, data, frame=500)
    result = read_trace(engine, run_id, points=300)
    assert (np.diff(result.channels["ch0"]) <= 0).all()  # a falling ramp stays falling
    assert (np.diff(result.channels["ch1"]) >= 0).all()
    assert (np.diff(result.time) >= 0).all()


# --- windows --------------------------------------------------------------------------------


def test_window_edges(engine: Engine) -> None:
    time = np.arange(5000) / RATE  # 0 … 4.999 s
    data = np.arange(5000.0)[:, None]
    run_id = write(engine, time, data, frame=333)

    def values(start: float | None, end: float | None) -> np.ndarray:
        return read_trace(engine, run_id, start=start, end=end, points=10_000).channels["ch0"]

    assert values(1.0, 1.004).tolist() == [1000, 1001, 1002, 1003, 1004]  # both ends included
    assert values(1.0005, 1.0025).tolist() == [1001, 1002]
    assert values(None, 0.002).tolist() == [0, 1, 2]
    assert values(4.998, None).tolist() == [4998, 4999]
    assert values(-10.0, 0.001).tolist() == [0, 1]  # partly outside: clipped
    assert values(4.999, 99.0).tolist() == [4999]
    assert values(2.0, 2.0).tolist() == [2000]
    assert values(2.0001, 2.0002).tolist() == []  # inside the run, between two samples
    assert len(values(None, None)) == 5000
    for start, end in [(5.0, 6.0), (-2.0, -0.001)]:
        with pytest.raises(ValueError, match=r"outside the time span of run \d+ \[0.0, 4.999\]"):
            values(start, end)
    with pytest.raises(ValueError, match="start .* is after end"):
        values(3.0, 2.0)
    with pytest.raises(ValueError, match="finite"):
        values(float("nan"), 2.0)


# --- bad input ------------------------------------------------------------------------------


def test_bad_queries_raise_clear_errors(engine: Engine) -> None:
    run_id = write(engine, *signals(100, 2))
    with pytest.raises(ValueError, match="unknown run 987654"):
        read_trace(engine, 987654)
    with pytest.raises(ValueError, match=f"run {new_run(engine)} has no trace"):
        read_full_trace(engine, run_id + 1)
    with pytest.raises(ValueError, match=r"unknown channel\(s\) 'nope' .*channels: ch0, ch1"):
        read_trace(engine, run_id, ["ch0", "nope"])
    with pytest.raises(ValueError, match="list of channel names"):
        read_trace(engine, run_id, "ch0")
    for points in (1, 0, -5, 2.5, True):
        with pytest.raises(ValueError, match="points: must be an integer ≥ 2"):
            read_trace(engine, run_id, points=points)


def test_writer_rejects_bad_frames(engine: Engine) -> None:
    run_id = new_run(engine)
    for channels, message in [([], "at least one"), (["a", "a"], "duplicate"), ([""], "non-empty")]:
        with pytest.raises(ValueError, match=message):
            TraceWriter(engine, run_id, channels)
    with pytest.raises(ValueError, match="dtype"):
        TraceWriter(engine, run_id, ["a"], dtype="int16")
    with pytest.raises(ValueError, match="unknown run 987654"):
        TraceWriter(engine, 987654, ["a"])
    writer = TraceWriter(engine, run_id, ["a", "b"])
    with pytest.raises(ValueError, match="already has a trace"):
        TraceWriter(engine, run_id, ["a"])
    writer.append([0.0, 0.001], {"a": [1, 2], "b": [3, 4]})
    bad = [
        ([0.002, 0.002], {"a": [1, 2], "b": [3, 4]}, "strictly increasing"),
        ([0.001], {"a": [1], "b": [3]}, "not after the last sample"),
        ([0.003], {"a": [1]}, r"missing \['b'\]"),
        ([0.003], {"a": [1], "b": [2], "c": [3]}, r"unknown \['c'\]"),
        ([0.003], {"a": [1, 2], "b": [2]}, "channel 'a': expected 1 values"),
        ([0.003], {"a": [-np.inf], "b": [2]}, "channel 'a': values must be finite"),
        ([0.003], {"a": [1e39], "b": [2]}, "finite for float32"),
        ([[0.003]], {"a": [1], "b": [2]}, "1-D"),
        ([np.inf], {"a": [1], "b": [2]}, "time: values must be finite"),
    ]
    for time, values, message in bad:
        with pytest.raises(ValueError, match=message):
            writer.append(time, values)
    writer.close()
    assert read_full_trace(engine, run_id).channels["a"].tolist() == [1, 2]  # bad frames left out
    with pytest.raises(ValueError, match="closed"):
        writer.append([1.0], {"a": [1], "b": [2]})


def test_nan_is_stored_as_no_value(engine: Engine) -> None:
    # a bench without a chamber records its chamber channels as NaN; the rest stays readable
    run_id = new_run(engine)
    writer = TraceWriter(engine, run_id, ["speed", "chamber_temperature"])
    writer.append([0.0, 0.001, 0.002], {"speed": [1, 2, 3], "chamber_temperature": [np.nan] * 3})
    writer.close()
    full = read_full_trace(engine, run_id)
    assert full.channels["speed"].tolist() == [1, 2, 3]
    assert np.isnan(full.channels["chamber_temperature"]).all()


# --- flushing and concurrency ---------------------------------------------------------------


def test_flushes_by_trace_time_and_reads_while_writing(engine: Engine) -> None:
    time, data = signals(10_000, 2, seed=3)
    run_id = new_run(engine)
    writer = TraceWriter(engine, run_id, ["ch0", "ch1"], dtype="float64", **SMALL)
    writer.append(time[:900], {"ch0": data[:900, 0], "ch1": data[:900, 1]})
    assert trace_info(engine, run_id).n_samples == 0 and writer.pending_samples == 900
    for start in range(900, 7_300, 100):
        writer.append(
            time[start : start + 100],
            {"ch0": data[start : start + 100, 0], "ch1": data[start : start + 100, 1]},
        )
    committed = trace_info(engine, run_id).n_samples
    assert committed == writer.n_samples and 6_000 <= committed < 7_300
    assert committed + writer.pending_samples == 7_300
    # A reader sees exactly the committed part, pyramid included, while the run goes on.
    live = read_trace(engine, run_id, points=100)
    brute_force_check(live, time, columns(data, ["ch0", "ch1"]), 0, committed)
    np.testing.assert_array_equal(read_full_trace(engine, run_id).time, time[:committed])
    writer.close()
    assert trace_info(engine, run_id).n_samples == 7_300


def test_one_second_chunks_at_1khz(engine: Engine) -> None:
    run_id = write(engine, np.arange(3500) / RATE, np.zeros((3500, 1)), frame=100)
    trace_id = trace_info(engine, run_id).trace_id
    with engine.connect() as connection:
        sizes = connection.scalars(
            select(TraceChunk.n).where(TraceChunk.trace_id == trace_id).order_by(TraceChunk.seq)
        ).all()
    assert sizes == [1000, 1000, 1000, 500]  # the last one written by close()


def test_chunks_are_stored_as_raw_binary(engine: Engine) -> None:
    # One BLOB / bytea per chunk and channel: 8 bytes a float64 sample, 4 a float32 one.
    run_id = write(engine, np.arange(2000) / RATE, np.ones((2000, 2)), frame=100, dtype="float32")
    trace_id = trace_info(engine, run_id).trace_id
    with engine.connect() as connection:
        times = connection.scalars(select(func.sum(func.length(TraceChunk.time))).where(
            TraceChunk.trace_id == trace_id)).one()
        values = connection.scalars(select(func.sum(func.length(TraceChunkChannel.data))).where(
            TraceChunkChannel.trace_id == trace_id)).one()
        if engine.dialect.name == "postgresql":
            kind = connection.exec_driver_sql(
                "SELECT data_type FROM information_schema.columns "
                "WHERE table_name = 'trace_chunk_channels' AND column_name = 'data'").scalar()
            assert kind == "bytea"
    assert (times, values) == (2000 * 8, 2000 * 2 * 4)


def test_a_failed_flush_keeps_the_data_for_the_next_one(url: str, backend: str) -> None:
    # Another connection holds a lock the flush needs; the flush gives up after 50 ms.
    if backend == "sqlite":
        wait, hold, refusal = {"timeout": 0.05}, "BEGIN IMMEDIATE", "locked"
    else:
        wait = {"options": "-c lock_timeout=50"}
        hold, refusal = "BEGIN; LOCK TABLE trace_chunks IN ACCESS EXCLUSIVE MODE", "lock timeout"
    engine = make_engine(url, connect_args=wait)
    run_id = new_run(engine)
    writer = TraceWriter(engine, run_id, ["x"], flush_interval=100.0)
    writer.append(np.arange(10) / RATE, {"x": np.arange(10.0)})
    blocker = make_engine(url).raw_connection()
    blocker.cursor().execute(hold)
    with pytest.raises(OperationalError, match=refusal):
        writer.flush()
    blocker.rollback()
    blocker.close()
    assert trace_info(engine, run_id).n_samples == 0 and writer.pending_samples == 10
    writer.append(np.arange(10, 20) / RATE, {"x": np.arange(10.0, 20.0)})
    writer.close()
    assert read_full_trace(engine, run_id).channels["x"].tolist() == list(range(20))
    engine.dispose()


def test_deleting_a_run_deletes_its_trace(engine: Engine) -> None:
    run_id = write(engine, *signals(5000, 2))
    trace_id = trace_info(engine, run_id).trace_id
    tables = (TraceChunk, TraceChunkChannel, TraceSummary)

    def rows(table: type) -> int:
        with engine.connect() as connection:
            count = select(func.count()).select_from(table).where(table.trace_id == trace_id)
            return connection.scalar(count)

    assert all(rows(table) > 0 for table in tables)
    with make_sessionmaker(engine)() as session:
        session.delete(session.get(Run, run_id))
        session.commit()
        assert [rows(table) for table in tables] == [0, 0, 0]
        with pytest.raises(ValueError, match=f"unknown run {run_id}"):
            trace_info(session, run_id)


# --- crash safety ---------------------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from app.storage import TraceWriter, make_engine

    engine = make_engine(sys.argv[1])
    writer = TraceWriter(engine, int(sys.argv[2]), ["index", "minus", "sine"], dtype="float64",
                         flush_interval=0.05, bucket_samples=4, fanout=2, block_buckets=8)
    i, reported = 0, 0
    while True:
        k = i + np.arange(10)
        t = k / 1000
        writer.append(t, {"index": k * 1.0, "minus": -k * 1.0, "sine": np.sin(t)})
        if writer.n_samples != reported:
            reported = writer.n_samples
            print(reported, flush=True)
        i += 10
        time.sleep(0.0005)
    """
)


def test_a_killed_writer_keeps_everything_up_to_its_last_flush(url: str, engine: Engine) -> None:
    run_id = new_run(engine)
    with make_sessionmaker(engine)() as session:
        run = session.get(Run, run_id)
        transition(run, "running")
        session.commit()
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, url, str(run_id)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        reported = 0
        while reported < 3000:
            line = child.stdout.readline()
            assert line, f"writer exited early with {child.wait()}"
            reported = int(line)
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        child.kill()
        child.stdout.close()

    info = trace_info(engine, run_id)
    n = info.n_samples
    assert n >= reported and not info.complete
    full = read_full_trace(engine, run_id)
    k = np.arange(n)
    np.testing.assert_array_equal(full.time, k / 1000)
    np.testing.assert_array_equal(full.channels["index"], k * 1.0)
    np.testing.assert_array_equal(full.channels["minus"], -k * 1.0)
    np.testing.assert_array_equal(full.channels["sine"], np.sin(k / 1000))
    # The pyramid is as consistent as the raw data.
    for points in (2, 64, 999):
        result = read_trace(engine, run_id, ["index", "sine"], points=points)
        raw = {name: full.channels[name] for name in ("index", "sine")}
        brute_force_check(result, full.time, raw, 0, n)
    if engine.dialect.name == "sqlite":
        with engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
            assert connection.exec_driver_sql("PRAGMA foreign_key_check").all() == []
    # The server would now mark the run interrupted; the database takes writes again.
    with make_sessionmaker(engine)() as session:
        transition(session.get(Run, run_id), "interrupted", message="worker killed")
        session.commit()
    write(engine, *signals(2000, 2))

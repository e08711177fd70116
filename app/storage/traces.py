"""Trace storage: many float channels at 1 kHz, written while a run runs, read back fast.

Layout (tables in ``app.storage.models``)
-----------------------------------------
- ``traces``: one header row per run: channel names (fixed for the run), the dtype of the values
  (``<f4`` by default, ``<f8`` on request), the pyramid parameters, and what is committed so
  far (``n_samples``, ``t_first``, ``t_last``; ``complete`` once closed normally).
- ``trace_chunks``: one row per flushed chunk (at most ``max_chunk_samples`` samples): its first
  sample index, count, first and last time, and the time stamps as float64 bytes.
- ``trace_chunk_channels``: one row per chunk and channel: the values as little-endian bytes of
  the trace's dtype. A query for two channels reads two channels, not forty.
- ``trace_summaries``: the min/max pyramid. Level 1 buckets hold ``bucket_samples`` (16)
  consecutive samples, level k+1 buckets ``fanout`` (4) level k buckets: 16, 64, 256, ... samples.
  For each bucket and channel the two extremes are kept *in the order they occurred* (so a ramp
  stays a ramp), with the bucket's first and last sample time. Buckets are stored in blocks of
  ``block_buckets`` (256) per row, all channels together; the pyramid costs ~1/6 of the raw data.

Writing
-------
``TraceWriter.append`` buffers frames; once the buffer spans ``flush_interval`` (1 s) of trace
time it flushes: the new chunks, every pyramid bucket they complete (the open block of each level
is rewritten) and the header, in one transaction. A crash loses only the unflushed buffer, and
after every commit the pyramid covers exactly the committed samples: level L has
``n_samples // size(L)`` buckets. Rows are only ever appended (blocks only grow), so readers need
no lock: what the header they read says is committed is there and does not change.

Reading and downsampling
------------------------
``read_trace`` turns the time window into a sample range [i0, i1). At most ``points`` samples
come back raw. Otherwise the window is cut into at most ``points // 2`` consecutive buckets and
each gives two points: its two extremes in the order they occurred, at the bucket's first and
last sample time (min/max decimation: a single-sample spike keeps its value; its time is moved
by less than one bucket). The buckets are built from the coarsest pyramid level whose bucket is
not larger than the output bucket, so a query reads between ``points/2`` and ``2 * points``
stored buckets whatever the window length; the partial buckets at the window's edges come
exactly from finer levels, down to the raw samples.

One piece, though long: the writer and the reader share the chunk and pyramid layout, and
keeping both beside it is what keeps them in step.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sqlalchemy import Connection, Engine, delete, func, insert, select, update
from sqlalchemy.orm import Session

from app.storage.models import Run, TraceChunk, TraceChunkChannel, TraceRow, TraceSummary

DTYPES = {"float32": "<f4", "float64": "<f8"}
DEFAULT_POINTS = 2000
FLUSH_INTERVAL = 1.0  # s of trace time between flushes: what a crash can lose
MAX_CHUNK_SAMPLES = 8192
BUCKET_SAMPLES = 16
FANOUT = 4
BLOCK_BUCKETS = 256

_TRACES = TraceRow.__table__
_CHUNKS = TraceChunk.__table__
_CHANNELS = TraceChunkChannel.__table__
_SUMMARIES = TraceSummary.__table__
_RUNS = Run.__table__

Source = Engine | Connection | Session


@dataclass(frozen=True)
class TraceData:
    """Time stamps (s, float64) and one array per requested channel, all the same length."""

    time: np.ndarray
    channels: dict[str, np.ndarray]
    downsampled: bool = False

    def __len__(self) -> int:
        return len(self.time)


@dataclass(frozen=True)
class TraceInfo:
    """A trace's header as committed when it was read."""

    trace_id: int
    run_id: int
    channels: tuple[str, ...]
    dtype: np.dtype
    n_samples: int
    t_first: float | None
    t_last: float | None
    complete: bool
    bucket_samples: int
    fanout: int
    block_buckets: int

    def bucket_size(self, level: int) -> int:
        """Samples per bucket at pyramid ``level`` (0 is the raw samples)."""
        return 1 if level == 0 else self.bucket_samples * self.fanout ** (level - 1)


@dataclass(frozen=True)
class _Items:
    """A run of consecutive buckets, each holding m values in time order per channel:
    ``time`` (n, m), ``data`` (n, m, C). Pyramid buckets have m = 2 (the two extremes at the
    bucket's first and last time), raw samples m = 1."""

    time: np.ndarray
    data: np.ndarray

    def __len__(self) -> int:
        return len(self.time)

    def __getitem__(self, index: slice) -> _Items:
        return _Items(self.time[index], self.data[index])

    @staticmethod
    def from_samples(time: np.ndarray, data: np.ndarray) -> _Items:
        """Raw samples (time (n,), data (n, C)) as one-value buckets (views, no copy)."""
        return _Items(time[:, None], data[:, None, :])

    @staticmethod
    def concat(parts: Sequence[_Items]) -> _Items:
        parts = [p for p in parts if len(p)] or parts[:1]  # an empty part may differ in m
        if len(parts) == 1:
            return parts[0]
        return _Items(
            np.concatenate([p.time for p in parts]), np.concatenate([p.data for p in parts])
        )


def _merge(items: _Items, k: int) -> _Items:
    """Merge every ``k`` consecutive buckets into one; ``len(items)`` is a multiple of ``k``.

    Keeps each channel's lowest and highest value in the order they occurred (on a tie, the
    first occurrence), at the group's first and last time.
    """
    groups = len(items) // k
    values = items.data.reshape(groups, -1, items.data.shape[2])  # time order along axis 1
    low, high = values.argmin(axis=1)[:, None, :], values.argmax(axis=1)[:, None, :]
    low_value = np.take_along_axis(values, low, axis=1)[:, 0]
    high_value = np.take_along_axis(values, high, axis=1)[:, 0]
    low_first = (low <= high)[:, 0]
    data = np.stack(
        [np.where(low_first, low_value, high_value), np.where(low_first, high_value, low_value)],
        axis=1,
    )
    time = items.time.reshape(groups, -1)
    return _Items(time[:, [0, -1]], data)


def _reduce(items: _Items, k: int) -> _Items:
    """Merge every ``k`` consecutive buckets into one (the last group may be shorter)."""
    full = len(items) // k * k
    parts = [_merge(items[:full], k)] if full else []
    if full < len(items):
        parts.append(_merge(items[full:], len(items) - full))
    return _Items.concat(parts)


def _split(items: _Items, groups: int) -> _Items:
    """Merge the buckets into ``groups`` (or fewer) groups whose sizes differ by at most one."""
    groups = min(groups, len(items))
    size, larger = divmod(len(items), groups)
    cut = larger * (size + 1)  # the first ``larger`` groups get one bucket more
    parts = [_merge(items[:cut], size + 1)] if larger else []
    return _Items.concat([*parts, _merge(items[cut:], size)])


# --------------------------------------------------------------------------------------------
# writing


@dataclass
class _Level:
    """Writer state of one pyramid level."""

    pending: _Items  # input not yet filling a bucket of this level
    block: _Items  # complete buckets of the open (last) block
    block_index: int = 0
    block_written: bool = False  # the open block already has a row (update, not insert)


@dataclass
class _Flush:
    """What one flush writes; applied to the writer only once committed."""

    levels: dict[int, _Level] = field(default_factory=dict)
    inserts: list[dict[str, Any]] = field(default_factory=list)
    updates: list[dict[str, Any]] = field(default_factory=list)


class TraceWriter:
    """Appends one run's frames to its trace, flushing every ``flush_interval`` s of trace time.

    One writer per run, used from one thread. Each flush is its own transaction on ``engine``,
    so the rows are safe once ``flush`` returns. Flushes are driven by the data's time stamps;
    if frames can stop coming while a run is live (a stalled bench), call ``flush`` from a
    timer as well. Use as a context manager, or call ``close`` at the end of the run (it
    flushes and marks the trace complete).
    """

    def __init__(
        self,
        engine: Engine,
        run_id: int,
        channels: Sequence[str],
        *,
        dtype: str = "float32",
        flush_interval: float = FLUSH_INTERVAL,
        max_chunk_samples: int = MAX_CHUNK_SAMPLES,
        bucket_samples: int = BUCKET_SAMPLES,
        fanout: int = FANOUT,
        block_buckets: int = BLOCK_BUCKETS,
    ) -> None:
        self.channels = _check_channels(channels)
        if dtype not in DTYPES:
            raise ValueError(f"dtype: must be one of {', '.join(DTYPES)}, got {dtype!r}")
        if not (math.isfinite(flush_interval) and flush_interval > 0):
            raise ValueError(f"flush_interval: must be a positive number, got {flush_interval}")
        for name, value, least in (
            ("max_chunk_samples", max_chunk_samples, 1),
            ("bucket_samples", bucket_samples, 2),
            ("fanout", fanout, 2),
            ("block_buckets", block_buckets, 1),
        ):
            if not isinstance(value, int) or value < least:
                raise ValueError(f"{name}: must be an integer ≥ {least}, got {value!r}")
        self.engine = engine
        self.run_id = run_id
        self.dtype = np.dtype(DTYPES[dtype])
        self.flush_interval = flush_interval
        self.max_chunk_samples = max_chunk_samples
        self._bucket_samples = bucket_samples
        self._fanout = fanout
        self._block_buckets = block_buckets
        self.trace_id = self._create_header()
        self.n_samples = 0  # committed
        self.closed = False
        self._n_chunks = 0
        self._t_first: float | None = None
        self._t_last: float | None = None  # last appended, flushed or not
        self._buffer_time: list[np.ndarray] = []
        self._buffer_data: list[np.ndarray] = []
        self._levels: dict[int, _Level] = {}

    def _create_header(self) -> int:
        with self.engine.begin() as conn:
            if conn.scalar(select(_RUNS.c.id).where(_RUNS.c.id == self.run_id)) is None:
                raise ValueError(f"unknown run {self.run_id}")
            if conn.scalar(select(_TRACES.c.id).where(_TRACES.c.run_id == self.run_id)):
                raise ValueError(f"run {self.run_id} already has a trace")
            result = conn.execute(
                insert(_TRACES).values(
                    run_id=self.run_id,
                    channels=list(self.channels),
                    dtype=self.dtype.str,
                    bucket_samples=self._bucket_samples,
                    fanout=self._fanout,
                    block_buckets=self._block_buckets,
                )
            )
            return int(result.inserted_primary_key[0])

    @property
    def pending_samples(self) -> int:
        """Samples appended but not flushed yet (what a crash now would lose)."""
        return sum(len(t) for t in self._buffer_time)

    def append(self, time: ArrayLike, values: Mapping[str, ArrayLike]) -> None:
        """Add a frame: increasing times (s) and an equally long array for every channel.

        Flushes when the unflushed data spans ``flush_interval``. ValueError for a frame that
        does not fit (wrong channels or lengths, infinite numbers, time not increasing); NaN is
        stored as NaN (no value).
        """
        if self.closed:
            raise ValueError(f"trace of run {self.run_id} is closed")
        t = _check_time(time, self._t_last)
        if len(t) == 0:
            return
        self._buffer_data.append(self._frame_data(values, len(t)))
        self._buffer_time.append(t)
        self._t_last = float(t[-1])
        if self._buffered_span() >= self.flush_interval:
            self.flush()

    def _buffered_span(self) -> float:
        """Trace time the buffer covers, counting one sample period per sample (so that 1000
        samples at 1 kHz make 1 s)."""
        n = self.pending_samples
        if n < 2:
            return 0.0
        return (self._t_last - float(self._buffer_time[0][0])) * n / (n - 1)

    def _frame_data(self, values: Mapping[str, ArrayLike], n: int) -> np.ndarray:
        missing = [c for c in self.channels if c not in values]
        extra = [c for c in values if c not in self.channels]
        if missing or extra:
            raise ValueError(
                f"frame channels do not match the trace: missing {missing}, unknown {extra}"
            )
        data = np.empty((n, len(self.channels)))
        for j, name in enumerate(self.channels):
            column = np.asarray(values[name], dtype=np.float64)
            if column.shape != (n,):
                raise ValueError(f"channel {name!r}: expected {n} values, got shape {column.shape}")
            data[:, j] = column
        with np.errstate(over="ignore"):  # too large for float32 becomes inf: caught below
            data = data.astype(self.dtype, copy=False)
        infinite = np.isinf(data).any(axis=0)  # NaN is "no value" (a bench without a chamber)
        if infinite.any():
            name = self.channels[int(np.argmax(infinite))]
            raise ValueError(f"channel {name!r}: values must be finite for {self.dtype.name} "
                             "(or NaN: no value)")
        return data

    def flush(self) -> None:
        """Write everything appended so far, in one transaction. Does nothing if nothing is new.

        If the transaction fails the data stays buffered, so a later flush can retry.
        """
        if not self._buffer_time:
            return
        time = np.concatenate(self._buffer_time)
        data = np.concatenate(self._buffer_data)
        plan = self._plan_summaries(_Items.from_samples(time, data))
        with self.engine.begin() as conn:
            chunks = self._write_chunks(conn, time, data)
            if plan.inserts:
                conn.execute(insert(_SUMMARIES), plan.inserts)
            for row in plan.updates:  # one statement each: the blobs differ in size
                conn.execute(
                    update(_SUMMARIES)
                    .where(_SUMMARIES.c.trace_id == self.trace_id)
                    .where(_SUMMARIES.c.level == row["level"])
                    .where(_SUMMARIES.c.block == row["block"])
                    .values(n=row["n"], time=row["time"], data=row["data"])
                )
            t_first = self._t_first if self._t_first is not None else float(time[0])
            conn.execute(
                update(_TRACES)
                .where(_TRACES.c.id == self.trace_id)
                .values(
                    n_samples=self.n_samples + len(time),
                    n_chunks=self._n_chunks + chunks,
                    t_first=t_first,
                    t_last=float(time[-1]),
                )
            )
        # Committed: only now does the writer's state move on.
        self._levels.update(plan.levels)
        self.n_samples += len(time)
        self._n_chunks += chunks
        self._t_first = t_first
        self._buffer_time.clear()
        self._buffer_data.clear()

    def _write_chunks(self, conn: Connection, time: np.ndarray, data: np.ndarray) -> int:
        chunk_rows, channel_rows = [], []
        starts = range(0, len(time), self.max_chunk_samples)
        for seq, start in enumerate(starts, self._n_chunks):
            t = time[start : start + self.max_chunk_samples]
            values = data[start : start + self.max_chunk_samples]
            chunk_rows.append(
                {
                    "trace_id": self.trace_id,
                    "seq": seq,
                    "first_sample": self.n_samples + start,
                    "n": len(t),
                    "t_first": float(t[0]),
                    "t_last": float(t[-1]),
                    "time": t.tobytes(),
                }
            )
            channel_rows += [
                {
                    "trace_id": self.trace_id,
                    "channel": j,
                    "seq": seq,
                    "data": values[:, j].tobytes(),
                }
                for j in range(len(self.channels))
            ]
        conn.execute(insert(_CHUNKS), chunk_rows)
        conn.execute(insert(_CHANNELS), channel_rows)
        return len(chunk_rows)

    def _plan_summaries(self, items: _Items) -> _Flush:
        """The pyramid buckets that ``items`` (new raw samples) complete, level by level."""
        plan = _Flush()
        level = 1
        while len(items):
            state = self._levels.get(level) or _Level(items[:0], items[:0])
            size = self._bucket_samples if level == 1 else self._fanout
            pending = _Items.concat([state.pending, items])
            full = len(pending) // size * size
            items = _reduce(pending[:full], size) if full else pending[:0]
            state = _Level(pending[full:], state.block, state.block_index, state.block_written)
            if len(items):
                state = self._plan_blocks(plan, level, state, items)
            plan.levels[level] = state
            level += 1
        return plan

    def _plan_blocks(self, plan: _Flush, level: int, state: _Level, new: _Items) -> _Level:
        block = _Items.concat([state.block, new])
        index, written = state.block_index, state.block_written
        while len(block):
            part = block[: self._block_buckets]
            row = {
                "trace_id": self.trace_id,
                "level": level,
                "block": index,
                "n": len(part),
                "time": part.time.tobytes(),
                "data": part.data.tobytes(),
            }
            (plan.updates if written else plan.inserts).append(row)
            if len(part) < self._block_buckets:
                return _Level(state.pending, part, index, True)
            block, index, written = block[self._block_buckets :], index + 1, False
        return _Level(state.pending, block, index, False)

    def close(self) -> None:
        """Flush and mark the trace complete. Idempotent."""
        if self.closed:
            return
        self.flush()
        with self.engine.begin() as conn:
            conn.execute(update(_TRACES).where(_TRACES.c.id == self.trace_id).values(complete=True))
        self.closed = True

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.close()
        else:  # keep what the run produced, but do not call the trace complete
            self.flush()


def _check_channels(channels: Sequence[str]) -> tuple[str, ...]:
    names = tuple(channels)
    if not names:
        raise ValueError("channels: a trace needs at least one channel")
    for name in names:
        if not isinstance(name, str) or not name:
            raise ValueError(f"channels: names must be non-empty strings, got {name!r}")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"channels: duplicate names {duplicates}")
    return names


def _check_time(time: ArrayLike, last: float | None) -> np.ndarray:
    t = np.asarray(time, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"time: expected a 1-D array, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError("time: values must be finite")
    if len(t) > 1 and not (np.diff(t) > 0).all():
        raise ValueError("time: must be strictly increasing")
    if len(t) and last is not None and t[0] <= last:
        raise ValueError(f"time: frame starts at {t[0]} s, not after the last sample ({last} s)")
    return t


# --------------------------------------------------------------------------------------------
# reading


@contextmanager
def _connection(source: Source) -> Iterator[Connection]:
    if isinstance(source, Session):
        yield source.connection()
    elif isinstance(source, Connection):
        yield source
    else:
        with source.connect() as conn:
            yield conn


def _info(conn: Connection, run_id: int) -> TraceInfo:
    row = conn.execute(select(_TRACES).where(_TRACES.c.run_id == run_id)).first()
    if row is None:
        if conn.scalar(select(_RUNS.c.id).where(_RUNS.c.id == run_id)) is None:
            raise ValueError(f"unknown run {run_id}")
        raise ValueError(f"run {run_id} has no trace")
    return TraceInfo(
        trace_id=row.id,
        run_id=row.run_id,
        channels=tuple(row.channels),
        dtype=np.dtype(row.dtype),
        n_samples=row.n_samples,
        t_first=row.t_first,
        t_last=row.t_last,
        complete=row.complete,
        bucket_samples=row.bucket_samples,
        fanout=row.fanout,
        block_buckets=row.block_buckets,
    )


def trace_info(source: Source, run_id: int) -> TraceInfo:
    """The header of a run's trace: channels, samples and time span committed so far."""
    with _connection(source) as conn:
        return _info(conn, run_id)


def _channel_indices(info: TraceInfo, channels: Sequence[str] | None) -> list[int]:
    if channels is None:
        return list(range(len(info.channels)))
    if isinstance(channels, str):
        raise ValueError("channels: expected a list of channel names, got one string")
    unknown = [c for c in channels if c not in info.channels]
    if unknown:
        raise ValueError(
            f"unknown channel(s) {', '.join(map(repr, unknown))} in run {info.run_id} "
            f"(channels: {', '.join(info.channels)})"
        )
    if not channels:
        raise ValueError("channels: ask for at least one channel")
    return [info.channels.index(c) for c in channels]


def _sample_window(
    conn: Connection, info: TraceInfo, start: float | None, end: float | None
) -> tuple[int, int]:
    """The sample range [i0, i1) of the samples with start ≤ t ≤ end (clipped to the run)."""
    for name, value in (("start", start), ("end", end)):
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{name}: must be a finite time in s, got {value}")
    if start is not None and end is not None and start > end:
        raise ValueError(f"window: start ({start} s) is after end ({end} s)")
    if info.n_samples == 0 or info.t_first is None or info.t_last is None:
        if start is None and end is None:
            return 0, 0
        raise ValueError(f"window: run {info.run_id} has no trace samples yet")
    if (start is not None and start > info.t_last) or (end is not None and end < info.t_first):
        raise ValueError(
            f"window [{start}, {end}] s is outside the time span of run {info.run_id} "
            f"[{info.t_first}, {info.t_last}] s"
        )
    i0 = 0 if start is None else _index_after(conn, info, start, strict=False)
    i1 = info.n_samples if end is None else _index_after(conn, info, end, strict=True)
    return i0, i1


def _index_after(conn: Connection, info: TraceInfo, t: float, strict: bool) -> int:
    """Index of the first sample with time ≥ t (strict: > t), at most ``n_samples``."""
    reaches = _CHUNKS.c.t_last > t if strict else _CHUNKS.c.t_last >= t
    row = conn.execute(
        select(_CHUNKS.c.first_sample, _CHUNKS.c.time)
        .where(_CHUNKS.c.trace_id == info.trace_id, reaches)
        .order_by(_CHUNKS.c.t_last)
        .limit(1)
    ).first()
    if row is None:
        return info.n_samples
    times = np.frombuffer(row.time, dtype="<f8")
    index = row.first_sample + int(np.searchsorted(times, t, side="right" if strict else "left"))
    return min(index, info.n_samples)


def _read_raw(
    conn: Connection, info: TraceInfo, i0: int, i1: int, idx: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Samples [i0, i1): time (n,) and values (n, len(idx))."""
    if i1 <= i0:
        return np.empty(0), np.empty((0, len(idx)), dtype=info.dtype)
    c = _CHUNKS.c
    first_chunk = (
        select(func.max(c.first_sample))
        .where(c.trace_id == info.trace_id, c.first_sample <= i0)
        .scalar_subquery()
    )
    chunks = conn.execute(
        select(c.seq, c.first_sample, c.n, c.time)
        .where(c.trace_id == info.trace_id, c.first_sample >= first_chunk, c.first_sample < i1)
        .order_by(c.seq)
    ).all()
    seqs = [chunk.seq for chunk in chunks]
    k = _CHANNELS.c
    rows = conn.execute(
        select(k.channel, k.seq, k.data).where(
            k.trace_id == info.trace_id,
            k.channel.in_(sorted(set(idx))),
            k.seq >= seqs[0],
            k.seq <= seqs[-1],
        )
    ).all()
    blobs = {(row.channel, row.seq): row.data for row in rows}
    times, columns = [], {j: [] for j in idx}
    for chunk in chunks:
        cut = slice(max(i0 - chunk.first_sample, 0), min(i1 - chunk.first_sample, chunk.n))
        times.append(np.frombuffer(chunk.time, dtype="<f8")[cut])
        for j in columns:
            columns[j].append(np.frombuffer(blobs[j, chunk.seq], dtype=info.dtype)[cut])
    time = np.concatenate(times)
    data = np.empty((len(time), len(idx)), dtype=info.dtype)
    for position, j in enumerate(idx):
        data[:, position] = np.concatenate(columns[j])
    if len(time) != i1 - i0:
        raise RuntimeError(f"trace of run {info.run_id}: chunks missing in samples [{i0}, {i1})")
    return time, data


def _read_level(
    conn: Connection, info: TraceInfo, level: int, j0: int, j1: int, idx: Sequence[int]
) -> _Items:
    """Buckets [j0, j1) of pyramid ``level``, for the channels ``idx``."""
    per_block = info.block_buckets
    s = _SUMMARIES.c
    rows = conn.execute(
        select(s.block, s.n, s.time, s.data)
        .where(s.trace_id == info.trace_id, s.level == level)
        .where(s.block >= j0 // per_block, s.block <= (j1 - 1) // per_block)
        .order_by(s.block)
    ).all()
    width = len(info.channels)
    time = np.concatenate([np.frombuffer(r.time, dtype="<f8").reshape(-1, 2) for r in rows])
    data = np.concatenate(
        [np.frombuffer(r.data, dtype=info.dtype).reshape(-1, 2, width)[:, :, idx] for r in rows]
    )
    offset = j0 // per_block * per_block
    if len(time) < j1 - offset:
        raise RuntimeError(f"trace of run {info.run_id}: summary level {level} is incomplete")
    return _Items(time[j0 - offset : j1 - offset], data[j0 - offset : j1 - offset])


def _cover(
    conn: Connection, info: TraceInfo, level: int, i0: int, i1: int, idx: Sequence[int]
) -> _Items:
    """Buckets covering samples [i0, i1) exactly: whole ``level`` buckets in the middle, one
    merged bucket from finer levels for each partial edge."""
    if level == 0:
        return _Items.from_samples(*_read_raw(conn, info, i0, i1, idx))
    size = info.bucket_size(level)
    j0, j1 = -(-i0 // size), i1 // size
    if j0 >= j1:
        return _cover(conn, info, level - 1, i0, i1, idx)
    parts = []
    if i0 < j0 * size:
        head = _cover(conn, info, level - 1, i0, j0 * size, idx)
        parts.append(_reduce(head, len(head)))
    parts.append(_read_level(conn, info, level, j0, j1, idx))
    if j1 * size < i1:
        tail = _cover(conn, info, level - 1, j1 * size, i1, idx)
        parts.append(_reduce(tail, len(tail)))
    return _Items.concat(parts)


def _coarsest_level(info: TraceInfo, samples_per_bucket: float) -> int:
    """The coarsest pyramid level whose buckets are not larger than ``samples_per_bucket``."""
    level = 0
    while info.bucket_size(level + 1) <= min(samples_per_bucket, info.n_samples):
        level += 1
    return level


def _result(
    info: TraceInfo, idx: Sequence[int], time: np.ndarray, data: np.ndarray, downsampled: bool
) -> TraceData:
    channels = {info.channels[j]: np.ascontiguousarray(data[:, p]) for p, j in enumerate(idx)}
    return TraceData(time, channels, downsampled)


def read_trace(
    source: Source,
    run_id: int,
    channels: Sequence[str] | None = None,
    start: float | None = None,
    end: float | None = None,
    points: int = DEFAULT_POINTS,
) -> TraceData:
    """The samples of ``run_id`` with start ≤ t ≤ end, at most ``points`` per channel.

    ``channels`` None means all; ``start``/``end`` None mean the trace's first/last sample; a
    window that overlaps the run only partly is clipped. With more than ``points`` samples in
    the window the result is min/max-decimated (see the module docstring) and ``downsampled``
    is True. ValueError: unknown run, run without trace, unknown channel, window outside the
    run's time span (or start > end), ``points`` < 2.
    """
    if not isinstance(points, int) or isinstance(points, bool) or points < 2:
        raise ValueError(f"points: must be an integer ≥ 2, got {points!r}")
    with _connection(source) as conn:
        info = _info(conn, run_id)
        idx = _channel_indices(info, channels)
        i0, i1 = _sample_window(conn, info, start, end)
        if i1 - i0 <= points:
            return _result(info, idx, *_read_raw(conn, info, i0, i1, idx), downsampled=False)
        buckets = points // 2
        level = _coarsest_level(info, (i1 - i0) / buckets)
        items = _cover(conn, info, level, i0, i1, idx)
    out = _split(items, buckets)
    data = out.data.reshape(2 * len(out), len(idx))  # (bucket, first/second) → time order
    return _result(info, idx, out.time.reshape(-1), data, downsampled=True)


def read_full_trace(
    source: Source, run_id: int, channels: Sequence[str] | None = None
) -> TraceData:
    """Every committed sample of ``run_id`` at full rate (for exports). See ``iter_trace``."""
    with _connection(source) as conn:
        info = _info(conn, run_id)
        idx = _channel_indices(info, channels)
        return _result(info, idx, *_read_raw(conn, info, 0, info.n_samples, idx), False)


def iter_trace(
    source: Source,
    run_id: int,
    channels: Sequence[str] | None = None,
    batch_samples: int = 65536,
) -> Iterator[TraceData]:
    """The full-rate trace in consecutive batches of ``batch_samples``: exports of long runs
    without holding the whole run in memory."""
    if not isinstance(batch_samples, int) or batch_samples < 1:
        raise ValueError(f"batch_samples: must be a positive integer, got {batch_samples!r}")
    with _connection(source) as conn:
        info = _info(conn, run_id)
        idx = _channel_indices(info, channels)
        for i0 in range(0, info.n_samples, batch_samples):
            i1 = min(i0 + batch_samples, info.n_samples)
            yield _result(info, idx, *_read_raw(conn, info, i0, i1, idx), False)


def prune_trace(session: Session, run_id: int) -> int:
    """Delete a run's trace (header, chunks, pyramid) in ``session``'s transaction; the number
    of samples it held (0 without a trace). Only for a run that has ended and whose data went
    elsewhere (``trackbench runs archive``): readers assume rows are never removed under them."""
    conn = session.connection()
    row = conn.execute(select(_TRACES.c.id, _TRACES.c.n_samples)
                       .where(_TRACES.c.run_id == run_id)).first()
    if row is None:
        return 0
    for table in (_CHANNELS, _CHUNKS, _SUMMARIES):
        conn.execute(delete(table).where(table.c.trace_id == row.id))
    conn.execute(delete(_TRACES).where(_TRACES.c.id == row.id))
    session.expire_all()  # a loaded Run.trace is gone
    return row.n_samples

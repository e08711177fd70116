"""A run's full-rate trace as a file: CSV, Parquet, MATLAB .mat or MDF4 (ASAM, via asammdf).

Every format carries the time (s, float64), every channel in the trace's dtype, and the units
(CSV: in the header as ``name [unit]``; Parquet: field metadata; .mat: a ``units`` struct in
ASCII spellings, ``N*m``, ``kg*m^2``, ``degC``, since MAT readers such as GNU Octave cut
non-ASCII text short; MDF4: the channel unit), and the run's metadata with its run record
(app.run_record): CSV ``# key: value`` comment lines above the header, Parquet the schema's
``trackbench`` metadata (JSON), .mat the ``run`` struct, MDF4 the header comment (JSON), with
the MDF4 start of measurement set to the run's start. CSV, Parquet and MDF4 are written batch
by batch (``iter_trace``), so a long run does not have to fit in memory; .mat is written in
one go (scipy's ``savemat`` takes whole arrays).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.io import savemat
from sqlalchemy import Engine

from app import run_record
from app.run_record import as_text
from app.storage import Run, TraceData, TraceInfo, iter_trace, read_full_trace, trace_info
from core.loop import CHANNEL_UNITS

MEDIA_TYPES = {
    "csv": "text/csv",
    "parquet": "application/vnd.apache.parquet",
    "mat": "application/x-matlab-data",
    "mf4": "application/octet-stream",
}
BATCH_SAMPLES = 65536


def unit(channel: str) -> str:
    return CHANNEL_UNITS.get(channel, "")


# The ASCII spelling of each non-ASCII character a unit uses (the longest match first).
ASCII_UNIT_SPELLINGS = (("°C", "degC"), ("°", "deg"), ("·", "*"), ("²", "^2"), ("³", "^3"),
                        ("µ", "u"), ("μ", "u"), ("Ω", "Ohm"), ("−", "-"))


def ascii_text(text: str) -> str:
    """``text`` in ASCII for a .mat file: units spelt as above (``N·m`` -> ``N*m``), any other
    non-ASCII character as a Python escape (``\\u00fc``): Octave reads a .mat string's
    UTF-8 bytes as if each were one character and cuts the string at its character count."""
    for character, spelling in ASCII_UNIT_SPELLINGS:
        text = text.replace(character, spelling)
    return text.encode("ascii", "backslashreplace").decode("ascii")


def data_channels(channels: tuple[str, ...]) -> list[str]:
    """The stored channels without ``time`` (it is the time axis in every format)."""
    return [c for c in channels if c != "time"]


def export_meta(run: Run, info: TraceInfo) -> dict[str, Any]:
    """What every export carries about its run (the files' metadata, see the docstring)."""
    version = run.profile_version
    return {"run_id": run.id, "state": run.state.value, "bench": run.bench.name,
            "profile": version.profile.name, "profile_version": version.version,
            "n_samples": info.n_samples, "complete": info.complete, "verdict": run.verdict,
            "started_at": run.started_at.isoformat() if run.started_at else None,
            "record": run_record.for_run(run)}


def _batches(engine: Engine, run_id: int, channels: list[str]) -> Iterator[TraceData]:
    return iter_trace(engine, run_id, channels, batch_samples=BATCH_SAMPLES)


def write_csv(engine: Engine, run_id: int, path: Path, meta: dict[str, Any]) -> None:
    channels = data_channels(trace_info(engine, run_id).channels)
    header = ",".join(f"{name} [{unit(name)}]" for name in ["time", *channels])
    with path.open("w", encoding="utf-8", newline="") as file:
        for line in csv_comment(meta):
            file.write(f"# {line}\n")
        file.write(header + "\n")
        for batch in _batches(engine, run_id, channels):
            table = np.column_stack([batch.time, *(batch.channels[c] for c in channels)])
            np.savetxt(file, table, delimiter=",", fmt="%.9g")


def csv_comment(meta: dict[str, Any]) -> list[str]:
    """The run's metadata as ``key: value`` lines, the record's keys dotted (``record.seed``)."""
    flat = {k: v for k, v in meta.items() if k != "record"}
    lines = [f"{k}: {v}" for k, v in flat.items()]
    if meta.get("record"):
        lines += [f"record.{line}" for line in as_text(meta["record"]).splitlines()]
    return lines


def write_parquet(engine: Engine, run_id: int, path: Path, meta: dict[str, Any]) -> None:
    info = trace_info(engine, run_id)
    channels = data_channels(info.channels)
    value_type = pa.from_numpy_dtype(info.dtype)
    fields = [pa.field("time", pa.float64(), metadata={"unit": "s"})]
    fields += [pa.field(c, value_type, metadata={"unit": unit(c)}) for c in channels]
    schema = pa.schema(fields, metadata={"trackbench": json.dumps(meta)})
    with pq.ParquetWriter(path, schema) as writer:
        for batch in _batches(engine, run_id, channels):
            columns = [pa.array(batch.time)] + [pa.array(batch.channels[c]) for c in channels]
            writer.write_table(pa.table(columns, schema=schema))


def write_mat(engine: Engine, run_id: int, path: Path, meta: dict[str, Any]) -> None:
    trace = read_full_trace(engine, run_id)
    channels = data_channels(tuple(trace.channels))
    content: dict[str, Any] = {"time": trace.time}
    content |= {c: trace.channels[c] for c in channels}
    content["units"] = {c: ascii_text(unit(c)) for c in ["time", *channels]}
    content["run"] = {k: _mat_value(v) for k, v in meta.items() if v is not None}
    savemat(path, content, do_compression=True, oned_as="column")


def _mat_value(value: Any) -> Any:
    """A metadata value as the ``run`` struct holds it: objects as JSON, text in ASCII."""
    if isinstance(value, dict):
        return json.dumps(value)  # ensure_ascii: escapes are JSON's own
    return ascii_text(value) if isinstance(value, str) else value


def write_mf4(engine: Engine, run_id: int, path: Path, meta: dict[str, Any]) -> None:
    from asammdf import MDF, Signal  # heavy import: only when someone exports MDF

    channels = data_channels(trace_info(engine, run_id).channels)
    with MDF(version="4.10") as mdf:
        mdf.header.comment = json.dumps(meta)
        if meta.get("started_at"):  # start of measurement: the run's, not the export's
            mdf.header.start_time = datetime.fromisoformat(meta["started_at"])
        group = None
        for batch in _batches(engine, run_id, channels):
            if group is None:
                signals = [Signal(batch.channels[c], batch.time, name=c, unit=unit(c))
                           for c in channels]
                group = mdf.append(signals, comment=f"trackbench run {run_id}")
            else:
                mdf.extend(group, [(batch.time, None)]
                           + [(batch.channels[c], None) for c in channels])
        mdf.save(path, overwrite=True)


WRITERS: dict[str, Callable[[Engine, int, Path, dict[str, Any]], None]] = {
    "csv": write_csv,
    "parquet": write_parquet,
    "mat": write_mat,
    "mf4": write_mf4,
}

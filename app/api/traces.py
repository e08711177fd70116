"""Trace queries (a time window of some channels at a given resolution) and exports."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Annotated

import numpy as np
import orjson
from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response
from sqlalchemy.orm import Session
from starlette.background import BackgroundTask

from app.api.deps import SessionDep, Viewer
from app.api.errors import (
    AUTHED,
    CONFLICT,
    GONE,
    NOT_FOUND,
    binary_content,
    conflict,
    gone,
    invalid,
)
from app.api.exports import MEDIA_TYPES, WRITERS, data_channels, export_meta, unit
from app.api.runs import find_run
from app.api.schemas import ExportFormat, Id, TraceOut
from app.storage import TraceData, TraceInfo, read_trace, trace_info

router = APIRouter(tags=["runs"])
Time = Annotated[float | None, Query(allow_inf_nan=False, description="s since the run start")]


def stored_trace(session: Session, run_id: int) -> TraceInfo:
    """The trace header of an existing run; 404 for an unknown run, 409 if it has no trace,
    410 naming the archive if it was archived (``trackbench runs archive``)."""
    run = find_run(session, run_id)
    if run.archive_path is not None:
        gone(f"run {run_id} is archived: its trace went to {run.archive_path} (MF4 and report) "
             f"at {run.archived_at.isoformat()} and is no longer stored here")
    try:
        return trace_info(session, run_id)
    except ValueError:
        conflict(f"run {run_id} is {run.state.value} and has no trace yet")


def parse_channels(text: str | None, info: TraceInfo) -> list[str]:
    """Comma-separated channel names (all when None); 422 naming unknown ones."""
    available = data_channels(info.channels)
    if text is None:
        return available
    names = [name.strip() for name in text.split(",") if name.strip() and name.strip() != "time"]
    if not names:
        invalid(("query", "channels"), "name at least one channel (comma-separated)", text)
    unknown = [name for name in names if name not in available]
    if unknown:
        invalid(("query", "channels"), f"unknown channel(s) {', '.join(map(repr, unknown))}; "
                f"run {info.run_id} has {', '.join(available)}", text)
    return names


def check_window(info: TraceInfo, start: float | None, end: float | None) -> None:
    if start is not None and end is not None and start > end:
        invalid(("query", "start"), f"start ({start} s) is after end ({end} s)", start)
    if start is None and end is None:
        return
    if info.n_samples == 0 or info.t_first is None or info.t_last is None:
        return  # nothing to cut: any window of an empty trace is empty
    span = f"run {info.run_id} has samples from {info.t_first} s to {info.t_last} s"
    if start is not None and start > info.t_last:
        invalid(("query", "start"), f"start ({start} s) is after the end of the trace: {span}",
                start)
    if end is not None and end < info.t_first:
        invalid(("query", "end"), f"end ({end} s) is before the start of the trace: {span}", end)


def _json_values(values: np.ndarray) -> np.ndarray:
    """An array orjson writes directly (NaN and infinities become null)."""
    return np.ascontiguousarray(values)


@router.get("/runs/{run_id}/trace", response_model=TraceOut,
            summary="Time window of some channels, min/max-downsampled to at most `points`",
            responses=AUTHED | NOT_FOUND | CONFLICT | GONE)
def get_run_trace(
    run_id: Id, request: Request, user: Viewer, session: SessionDep,
    channels: str | None = Query(None, description="comma-separated names (default: all)"),
    start: Time = None, end: Time = None,
    points: int = Query(2000, ge=2, le=100_000, description="at most this many per channel"),
) -> Response:
    """Works while the run runs (everything flushed so far, i.e. up to about a second ago).
    Downsampling keeps each bucket's minimum and maximum in their order, so peaks survive."""
    info = stored_trace(session, run_id)
    names = parse_channels(channels, info)
    check_window(info, start, end)
    # the same query of the same committed samples has the same answer (app.api.answer_cache)
    key = (info.trace_id, info.n_samples, tuple(names), start, end, points)
    cache = request.app.state.trace_answers
    answer = cache.get_or_make(
        key, lambda: _trace_answer(session, info, names, start, end, points))
    return Response(answer, media_type="application/json")


def _trace_answer(session: Session, info: TraceInfo, names: list[str], start: float | None,
                  end: float | None, points: int) -> bytes:
    if info.n_samples == 0:  # any window of an empty trace is empty: 200, as export answers
        data = TraceData(np.empty(0), {name: np.empty(0) for name in names}, False)
    else:
        try:
            data = read_trace(session, info.run_id, names, start, end, points)
        except ValueError as exc:  # anything the checks above did not foresee is bad input
            invalid(("query",), str(exc))
    body = {
        "run_id": info.run_id,
        "time": _json_values(data.time),
        "channels": {name: _json_values(data.channels[name]) for name in names},
        "units": {name: unit(name) for name in ["time", *names]},
        "downsampled": data.downsampled,
        "n_samples": info.n_samples,
    }
    # Built by hand and written by orjson straight from the arrays: validating and encoding
    # ~10⁵ floats through the response model and json would cost several times the query
    # itself. The shape is TraceOut's (a test checks it against the schema).
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


@router.get(
    "/runs/{run_id}/export",
    summary="The run's full-rate trace as a CSV, Parquet, .mat or MF4 file",
    responses=AUTHED | NOT_FOUND | CONFLICT | GONE | {
        200: {"description": "the file", "content": binary_content(MEDIA_TYPES.values())}},
    response_class=FileResponse,
)
def export_run(
    run_id: Id, request: Request, user: Viewer, session: SessionDep,
    format: Annotated[ExportFormat, Query(description="csv, parquet, mat or mf4")],
) -> FileResponse:
    """A trace without samples (a run stopped before its first one) is a file with the
    channels and no rows, as ``/trace`` answers it with empty arrays: both 200."""
    run = find_run(session, run_id)
    info = stored_trace(session, run_id)
    meta = export_meta(run, info)
    handle, name = tempfile.mkstemp(prefix=f"trackbench-run{run_id}-", suffix=f".{format}")
    os.close(handle)
    path = Path(name)
    try:
        WRITERS[format](request.app.state.engine, run_id, path, meta)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return FileResponse(path, media_type=MEDIA_TYPES[format],
                        filename=f"run-{run_id}.{format}", background=BackgroundTask(path.unlink))

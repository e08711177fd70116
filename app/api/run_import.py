"""Runs the server did not execute: headless simulations (``trackbench sweep --server``) stored
as runs of a virtual bench, so the run page, trace queries, exports and reports work for them.

An import is three calls, all by an operator:

1. ``POST /api/runs/import``: the run, on a bench of kind ``virtual``, with its profile (a
   preset, a stored profile version or an inline spec), stored ``running`` with its record
   (clock virtual, the profile's seed, the client's software and host).
2. ``POST /api/runs/{id}/import/trace``, as often as needed: a block of the trace as a Parquet
   file (the columns of ``GET /api/runs/{id}/export?format=parquet``: ``time`` and every
   channel), each within the server's body limit. Each block is stored (flushed) at once, so
   an import that stops midway keeps what came.
3. ``POST /api/runs/{id}/import/finish``: the end state and the run's events. The recorder
   (app/scheduler/recorder.py) then does what it does at a worker's ``Done``: closes the trace
   and computes the metrics, measurements and verdict from the stored trace.

The trace is stored as float64 (a worker's as float32), so the server's metrics are the
simulation's own. The trace writer of an import in progress lives in this process; an import
with no call for ``IDLE_TIMEOUT`` s ends ``interrupted`` (its data kept; a daemon thread looks
every ``EXPIRY_PERIOD`` s), as does one open when the server restarts (the recorder's start-up
recovery).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from fastapi import APIRouter, Body, Depends, Request, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import run_record
from app.api.deps import Operator, SessionDep
from app.api.errors import AUTHED, BINARY, CONFLICT, NOT_FOUND, OCTET_STREAM, conflict, invalid
from app.api.library import find_bench
from app.api.profiles import resolve_version, validated_spec, with_retry
from app.api.runs import find_run, new_run, refreshed, run_out
from app.api.schemas import Id, RunImportCreate, RunImportFinish, RunOut, TraceBlockOut
from app.scheduler.recorder import TRACE_CHANNELS, Recorder
from app.scheduler.slot import ActiveRun
from app.storage import (
    Profile,
    ProfileVersion,
    RunState,
    TraceWriter,
    User,
    create_profile,
    profile_version,
    transition,
)
from core.loop import TRACE_COLUMNS
from core.profiles import profile_from_dict
from drivers.registry import executes_runs

router = APIRouter(tags=["runs"])
logger = logging.getLogger(__name__)

# a block is a Parquet file, sent as plain bytes (what generated clients can send)
BLOCK_BODY = {"requestBody": {"required": True, "content": {OCTET_STREAM: BINARY}}}
IDLE_TIMEOUT = 600.0  # s without a call before an import in progress ends interrupted
EXPIRY_PERIOD = 30.0  # s between looks for such imports
_REGISTRY_LOCK = threading.Lock()


@dataclass
class OpenImport:
    """An import in progress: the recorder's view of the run, one call at a time."""

    active: ActiveRun
    lock: threading.Lock = field(default_factory=threading.Lock)
    last_call: float = field(default_factory=time.monotonic)
    t_last: float | None = None  # the last stored sample's time


@dataclass
class Imports:
    """The imports in progress of this server process, by run id."""

    recorder: Recorder
    open: dict[int, OpenImport] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def expire(self) -> None:
        """End the imports nobody called for IDLE_TIMEOUT s: interrupted, data kept."""
        now = time.monotonic()
        with self.lock:
            stale = [i for i in self.open.values() if now - i.last_call > IDLE_TIMEOUT]
            for item in stale:
                del self.open[item.active.run_id]
        for item in stale:
            kept = item.active.writer.n_samples
            with item.lock:
                try:
                    self.recorder.interrupt(item.active, f"import abandoned: no upload for "
                                                         f"{IDLE_TIMEOUT:.0f} s; {kept} "
                                                         f"samples kept")
                except ValueError:  # it ended from outside meanwhile (an operator's abort)
                    pass

    def take(self, session: Session, run_id: int) -> OpenImport:
        """The import in progress of run ``run_id``: 404 for no run, 409 for a run that is
        not one (not imported, finished already, or interrupted by a server restart)."""
        run = find_run(session, run_id)
        with self.lock:
            item = self.open.get(run_id)
            if item is not None and run.state is not RunState.RUNNING:
                del self.open[run_id]  # ended from outside (an operator's abort): let go
                item = None  # (every block was flushed when it came)
        if item is None:
            conflict(f"run {run_id} is not an import in progress (it is {run.state.value}; "
                     f"an import takes blocks until it is finished, once)")
        item.last_call = time.monotonic()
        return item

    def still_open(self, run_id: int, item: OpenImport) -> None:
        """409 unless ``item`` is still the run's import in progress (under its lock)."""
        with self.lock:
            if self.open.get(run_id) is not item:  # finished or expired meanwhile
                conflict(f"run {run_id} is not an import in progress")

    def watch(self) -> None:
        """Expire abandoned imports every EXPIRY_PERIOD s, in a daemon thread of the server."""
        def loop() -> None:
            while True:
                time.sleep(EXPIRY_PERIOD)
                try:
                    self.expire()
                except Exception:  # a database hiccup: the next look tries again
                    logger.exception("expiring abandoned run imports failed")

        threading.Thread(target=loop, name="run-import-expiry", daemon=True).start()


def get_imports(request: Request) -> Imports:
    """The server's imports in progress (made, and watched, at the first import call)."""
    state = request.app.state
    with _REGISTRY_LOCK:
        if not hasattr(state, "run_imports"):
            state.run_imports = Imports(Recorder(state.engine, state.sessions))
            state.run_imports.watch()
    return state.run_imports


ImportsDep = Annotated[Imports, Depends(get_imports)]


def virtual_bench(session: Session, name: str) -> Any:
    """The named bench if it is virtual: 404 for none, 422 at body.bench for another kind."""
    bench = find_bench(session, name)
    if executes_runs(bench.kind):
        invalid(("body", "bench"), f"bench {name!r} is of kind {bench.kind!r}: imported runs "
                                   "go on a bench of kind 'virtual'", name)
    if not bench.enabled:
        conflict(f"bench {name!r} is disabled")
    return bench


def import_version(session: Session, body: RunImportCreate, user: User) -> ProfileVersion:
    """The profile version of the import: as POST /api/runs resolves it, or the inline spec
    as a version of the profile of its name (the same content: the same version)."""
    if body.spec is None:
        return resolve_version(session, body.preset, body.profile_id, body.version)
    spec = validated_spec(body.spec)
    profile = session.scalar(select(Profile).where(Profile.name == spec.name))
    if profile is None:
        return create_profile(session, spec.name, spec, spec.description, user)
    return profile_version(session, profile, spec, user)


@router.post("/runs/import", response_model=RunOut, status_code=status.HTTP_201_CREATED,
             summary="Store a run simulated elsewhere on a virtual bench (then upload its "
                     "trace and finish it)",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def create_imported_run(body: RunImportCreate, user: Operator, session: SessionDep,
               imports: ImportsDep) -> RunOut:
    """The run is ``running`` until ``POST /api/runs/{id}/import/finish``; its record says
    clock ``virtual``, the profile's seed, and the client's software and host."""
    def store() -> Any:
        bench = virtual_bench(session, body.bench)
        version = import_version(session, body, user)
        run = new_run(version, bench, user, realtime=False, hold=False,
                      parameters={**body.parameters, "imported": True})
        session.add(run)
        session.flush()
        transition(run, RunState.RUNNING, message="imported: simulated elsewhere", user=user)
        record = run_record.at_start(run, {"host": body.host, "pid": body.pid})
        if body.software is not None:
            record["software"] = body.software.model_dump()
        run.record = record
        session.commit()
        return run

    run = with_retry(session, store)
    try:
        profile = profile_from_dict(dict(run.profile_version.spec))
        # float64: the server's metrics of the stored trace are the simulation's own
        writer = TraceWriter(imports.recorder.engine, run.id, TRACE_CHANNELS, dtype="float64")
    except Exception as exc:  # never a run left running with no import to end it
        imports.recorder.fail(run.id, f"import failed: {type(exc).__name__}: {exc}")
        raise
    with imports.lock:
        imports.open[run.id] = OpenImport(ActiveRun(run.id, profile, writer))
    return run_out(session, refreshed(session, run))


def block_columns(data: bytes) -> dict[str, np.ndarray]:
    """A Parquet block's columns as float64 arrays; 422 at body for anything else."""
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowException, OSError, ValueError) as exc:
        invalid(("body",), f"not a Parquet file: {exc}")
    names = table.column_names
    missing = [c for c in TRACE_COLUMNS if c not in names]
    unknown = [c for c in names if c not in TRACE_COLUMNS]
    if missing or unknown or len(set(names)) != len(names):
        invalid(("body",), f"a block has the columns time and every channel "
                           f"({len(TRACE_COLUMNS)} in all), got {len(names)}: missing {missing}, "
                           f"unknown {unknown}")
    try:
        return {name: table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
                for name in names}
    except (pa.ArrowException, TypeError, ValueError) as exc:
        invalid(("body",), f"columns must be numbers: {exc}")


@router.post("/runs/{run_id}/import/trace", response_model=TraceBlockOut,
             summary="Append a block of an imported run's trace (a Parquet file)",
             responses=AUTHED | NOT_FOUND | CONFLICT, openapi_extra=BLOCK_BODY)
def upload_imported_trace(run_id: Id, user: Operator, session: SessionDep, imports: ImportsDep,
                     data: Annotated[bytes, Body(media_type=OCTET_STREAM)]) -> TraceBlockOut:
    """The block's columns: ``time`` (s, after the last stored sample, increasing) and every
    channel of the trace (core.loop.TRACE_COLUMNS; NaN: no value). Stored at once."""
    item = imports.take(session, run_id)
    columns = block_columns(data)
    with item.lock:
        imports.still_open(run_id, item)
        writer, times = item.active.writer, columns.pop("time")
        try:
            writer.append(times, columns)
            writer.flush()
        except ValueError as exc:
            invalid(("body",), str(exc))
        if len(times):
            item.t_last = float(times[-1])
        return TraceBlockOut(run_id=run_id, n_samples=writer.n_samples, t_last=item.t_last)


@router.post("/runs/{run_id}/import/finish", response_model=RunOut,
             summary="End an imported run: its state and events; the server computes its "
                     "metrics and verdict",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def finish_imported_run(run_id: Id, body: RunImportFinish, user: Operator,
                        session: SessionDep, imports: ImportsDep) -> RunOut:
    """Once per import (409 after). A ``completed`` run needs a trace (422 at body.state)."""
    item = imports.take(session, run_id)
    with item.lock, imports.lock:
        if imports.open.get(run_id) is not item:  # a parallel finish came first
            conflict(f"run {run_id} is not an import in progress")
        if body.state == "completed" and item.active.writer.n_samples == 0:
            invalid(("body", "state"), "a completed run has a trace: upload it first "
                                       "(POST .../import/trace)", body.state)
        del imports.open[run_id]
    recorder, active = imports.recorder, item.active
    for event in body.events:
        recorder.store_event(active, event.time, event.kind, event.message)
    extras = {k: v for k, v in (("wall_time_s", body.wall_time_s),
                                ("realtime_factor", body.realtime_factor)) if v is not None}
    # an interrupted import may lack samples: kept, but not called complete
    recorder.finish(active, body.state, extras, body.message,
                    complete=body.state != "interrupted")
    return run_out(session, refreshed(session, find_run(session, run_id)))

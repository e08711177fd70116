"""Runs: queue, list, status, start, abort, events, metrics; bench e-stop, reset, pause and
resume."""

from __future__ import annotations

import json
from types import SimpleNamespace
from typing import Any

from fastapi import APIRouter, Query, Response, status
from sqlalchemy import Text, cast, func, select
from sqlalchemy.orm import Session, joinedload

from app import run_record
from app.api.answers import plain_json
from app.api.deps import Operator, SchedulerDep, SessionDep, Viewer
from app.api.errors import AUTHED, CONFLICT, NOT_FOUND, conflict, not_found
from app.api.library import bench_out, find_bench
from app.api.profiles import resolve_version, with_retry
from app.api.schemas import (
    ArchivedOut,
    BenchOut,
    EventOut,
    Id,
    Name,
    NoteCreate,
    RunCreate,
    RunMetricsOut,
    RunOut,
    RunPage,
    Verdict,
)
from app.api.schemas import TraceSummaryOut as TraceSummary
from app.chamber_run import chamber_alarm
from app.storage import (
    FINAL_STATES,
    BenchRow,
    EventKind,
    EventRow,
    Profile,
    ProfileVersion,
    Run,
    RunState,
    TraceRow,
    User,
    utcnow,
)
from drivers.registry import VIRTUAL_RUNS_NOTHING, executes_runs, worker_kind_names

router = APIRouter()
DEFAULT_BENCH = "emulated"


def actor(user: User) -> str:
    """How the scheduler is told who did something: the user's name."""
    return user.name


def find_run(session: Session, run_id: int, *options: Any) -> Run:
    """The run (loader ``options`` as Session.get takes them), or 404."""
    run = session.get(Run, run_id, options=options)
    if run is None:
        not_found(f"run {run_id}")
    return run


# what run_out reads of a run, joined into the one query of a run (instead of five lazy loads
# per run, issue 18: 35 ms for a page of 50 runs); of the profile version only what RunOut
# shows: its spec is a large JSON document, decoded per row if loaded. The run list and a run
# read rows instead (page_query); tests/test_api.py checks them against run_out with these.
RUN_OUT_LOADS = (
    joinedload(Run.bench), joinedload(Run.created_by), joinedload(Run.trace),
    joinedload(Run.profile_version)
    .load_only(ProfileVersion.profile_id, ProfileVersion.version)
    .joinedload(ProfileVersion.profile),
)  # fmt: skip


def run_out(session: Session, run: Run) -> RunOut:
    trace = run.trace
    parameters = {k: v for k, v in (run.parameters or {}).items() if k != "hold"}
    version = run.profile_version
    return RunOut(
        id=run.id, state=run.state, bench=run.bench.name, profile_id=version.profile_id,
        profile_name=version.profile.name, profile_version=version.version,
        campaign_id=run.campaign_id, realtime=run.realtime,
        hold=bool((run.parameters or {}).get("hold")), parameters=parameters,
        created_at=run.created_at, started_at=run.started_at, finished_at=run.finished_at,
        created_by=run.created_by.name if run.created_by else None, passed=run.passed,
        verdict=run.verdict, measurements=(run.metrics or {}).get("measurements") or [],
        message=run.message, metrics=run.metrics, record=run_record.for_run(run),
        notes=list(run.notes or []),
        trace=None if trace is None else TraceSummary(
            channels=list(trace.channels), n_samples=trace.n_samples, t_first=trace.t_first,
            t_last=trace.t_last, complete=trace.complete),
        archived=None if run.archive_path is None else ArchivedOut(path=run.archive_path,
                                                                   at=run.archived_at),
        waiting=waiting_for(run),
    )


def waiting_for(run: Run) -> str | None:
    """Why a queued run waits for its bench (as stored in the bench's row), else None."""
    if run.state is not RunState.QUEUED:
        return None
    bench = run.bench
    if bench.estop_reason is not None:
        return "bench e-stopped"
    if bench.paused:
        return "bench paused"
    return None if bench.enabled else "bench disabled"


def choose_bench(session: Session, name: str | None) -> BenchRow:
    """The named bench, else ``emulated``, else the first enabled one that runs anything; 409
    if disabled or virtual (it runs nothing: POST /api/runs/import stores runs on it)."""
    if name is not None:
        bench = find_bench(session, name)
    else:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == DEFAULT_BENCH)) or \
            session.scalar(select(BenchRow).where(BenchRow.enabled.is_(True),
                                                  BenchRow.kind.in_(worker_kind_names()))
                           .order_by(BenchRow.id))
        if bench is None:
            conflict("no bench is configured: add one (POST /api/benches) or name one")
    if not bench.enabled:
        conflict(f"bench {bench.name!r} is disabled")
    if not executes_runs(bench.kind):
        conflict(f"bench {bench.name!r} is virtual: {VIRTUAL_RUNS_NOTHING}")
    return bench


def new_run(
    version: ProfileVersion, bench: BenchRow, user: User, *, realtime: bool, hold: bool,
    parameters: dict[str, Any] | None = None,
) -> Run:
    params = dict(parameters or {})
    if hold:
        params["hold"] = True
    return Run(profile_version=version, bench=bench, realtime=realtime, parameters=params,
               created_by=user)


def refreshed(session: Session, run: Run) -> Run:
    """``run`` as the scheduler left it (it writes through its own sessions)."""
    session.commit()  # ends the read snapshot, so the next read sees other writers' commits
    session.refresh(run)
    return run


@router.post("/runs", response_model=RunOut, status_code=status.HTTP_201_CREATED, tags=["runs"],
             summary="Queue a run of a preset or a stored profile",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def create_run(body: RunCreate, user: Operator, session: SessionDep,
               scheduler: SchedulerDep) -> RunOut:
    """The run keeps the exact profile version. It starts when its bench is free, in queue
    order, unless ``hold`` (then ``POST /api/runs/{id}/start`` starts it). 409 for a real-time
    run on a bench whose chamber answers with an alarm."""
    def store() -> Run:
        bench = choose_bench(session, body.bench)
        alarm = chamber_alarm(dict(bench.config or {})) if body.realtime else None
        if alarm is not None:  # a virtual-time run uses an emulated chamber of its own
            conflict(f"bench {bench.name!r}: {alarm}")
        version = resolve_version(session, body.preset, body.profile_id, body.version)
        run = new_run(version, bench, user, realtime=body.realtime, hold=body.hold)
        session.add(run)
        session.commit()
        return run

    run = with_retry(session, store)
    scheduler.queue(run.id)
    return run_out(session, refreshed(session, run))


@router.get("/runs", response_model=RunPage, tags=["runs"], summary="List runs, newest first",
            responses=AUTHED)
def list_runs(
    user: Viewer, session: SessionDep,
    state: RunState | None = None,
    bench: Name | None = None,
    campaign_id: Id | None = None,
    verdict: Verdict | None = None,
    limit: int = Query(50, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=2**31 - 1),
) -> Response:
    query = select(Run)
    if state is not None:
        query = query.where(Run.state == state)
    if bench is not None:
        query = query.join(Run.bench).where(BenchRow.name == bench)
    if campaign_id is not None:
        query = query.where(Run.campaign_id == campaign_id)
    if verdict is not None:
        query = query.where(Run.verdict == verdict)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.execute(
        page_query(state, bench, campaign_id, verdict).limit(limit).offset(offset))
    items = b",".join([_element(row) for row in rows])
    return Response(b'{"total":%d,"items":[%s]}' % (total, items), media_type="application/json")


# A page of the run list is read as rows of exactly the columns RunOut shows, in one Core query,
# and answered as plain dicts in RunOut's field order (issue 18): no ORM objects, no pydantic
# validation. The answer is byte for byte what run_out and RunPage write (tests/test_api.py
# compares both paths for runs in every state); a field added to RunOut must be added here too.
# The JSON columns are read as their text, so that a row is its own key: the JSON of a run's
# element is kept by the row it was made of (_ITEMS), and a row that is the same as last time
# (a finished run, mostly) costs no JSON decoding, no dict and no serialising. Any change to
# what the element shows (a note, an archive, a renamed bench, user or profile, a trace that
# grows, a queued run's bench paused), through the API or behind the server's back, changes
# the row: no invalidation to forget.
_runs, _benches, _versions = Run.__table__.c, BenchRow.__table__.c, ProfileVersion.__table__.c
_profiles, _users, _traces = Profile.__table__.c, User.__table__.c, TraceRow.__table__.c
_JSON_COLUMNS = (_runs.parameters, _runs.metrics, _runs.record, _runs.notes, _traces.channels)
_PAGE_COLUMNS = (
    _runs.id, _runs.state, _benches.name.label("bench"), _benches.estop_reason.label("estop"),
    _benches.paused, _benches.enabled, _versions.profile_id, _profiles.name.label("profile_name"),
    _versions.version, _runs.campaign_id, _runs.realtime, _runs.created_at, _runs.started_at,
    _runs.finished_at, _users.name.label("created_by"), _runs.passed, _runs.verdict,
    _runs.message, _traces.id.label("trace_id"), _traces.n_samples, _traces.t_first,
    _traces.t_last, _traces.complete, _runs.archive_path, _runs.archived_at,
    # as stored (PostgreSQL's json keeps the text given), decoded only for a row not kept
    *(cast(column, Text).label(column.name) for column in _JSON_COLUMNS),
)  # fmt: skip
_PAGE_QUERY = (  # built once: a statement costs 0.2 ms to build
    select(*_PAGE_COLUMNS)
    .select_from(Run.__table__)
    .join(BenchRow.__table__, _benches.id == _runs.bench_id)
    .join(ProfileVersion.__table__, _versions.id == _runs.profile_version_id)
    .join(Profile.__table__, _profiles.id == _versions.profile_id)
    .outerjoin(User.__table__, _users.id == _runs.created_by_id)
    .outerjoin(TraceRow.__table__, _traces.run_id == _runs.id)
)
_ITEMS: dict[tuple[Any, ...], bytes] = {}  # _key(page row) -> its element's JSON
_ITEMS_KEPT = 2000  # at most (some 10 MB with their rows): cleared when full


def page_query(state: RunState | None, bench: str | None, campaign_id: int | None,
               verdict: str | None) -> Any:
    """The run list's rows (``_PAGE_COLUMNS``), newest first, with the list's filters."""
    query = _PAGE_QUERY
    if state is not None:
        query = query.where(_runs.state == state)
    if bench is not None:
        query = query.where(_benches.name == bench)
    if campaign_id is not None:
        query = query.where(_runs.campaign_id == campaign_id)
    if verdict is not None:
        query = query.where(_runs.verdict == verdict)
    return query.order_by(_runs.id.desc())


def _key(row: Any) -> tuple[Any, ...]:
    """``row`` as the key of its element: its values, and the floats' signs (-0.0 == 0.0)."""
    return (*row, repr(row.t_first), repr(row.t_last))


def _element(row: Any) -> bytes:
    """The JSON of ``row``'s element, kept for the next page with the same row."""
    key = _key(row)
    value = _ITEMS.get(key)
    if value is None:
        if len(_ITEMS) >= _ITEMS_KEPT:
            _ITEMS.clear()
        _ITEMS[key] = value = plain_json(page_item(row))
    return value


def _decoded(text: str | None) -> Any:
    return None if text is None else json.loads(text)  # as the JSON type's result processor


def page_item(row: Any) -> dict[str, Any]:
    """One row of ``page_query`` as run_out's RunOut dumps it (same keys, order, values)."""
    given = _decoded(row.parameters) or {}
    metrics = _decoded(row.metrics)
    record = _decoded(row.record)
    waiting = None
    if row.state is RunState.QUEUED:
        waiting = "bench e-stopped" if row.estop is not None else "bench paused" if row.paused \
            else None if row.enabled else "bench disabled"
    return {
        "id": row.id, "state": row.state, "bench": row.bench, "profile_id": row.profile_id,
        "profile_name": row.profile_name, "profile_version": row.version,
        "campaign_id": row.campaign_id, "realtime": row.realtime, "hold": bool(given.get("hold")),
        "parameters": {k: v for k, v in given.items() if k != "hold"},
        "created_at": row.created_at, "started_at": row.started_at,
        "finished_at": row.finished_at, "created_by": row.created_by, "passed": row.passed,
        "verdict": row.verdict, "measurements": (metrics or {}).get("measurements") or [],
        "message": row.message, "metrics": metrics,
        "record": run_record.for_run(SimpleNamespace(
            record=record, created_at=row.created_at, started_at=row.started_at,
            finished_at=row.finished_at)),
        "notes": list(_decoded(row.notes) or []),
        "trace": None if row.trace_id is None else {
            "channels": list(_decoded(row.channels)), "n_samples": row.n_samples,
            "t_first": row.t_first, "t_last": row.t_last,  # floats (REAL on SQLite)
            "complete": row.complete},
        "archived": None if row.archive_path is None else {"path": row.archive_path,
                                                           "at": row.archived_at},
        "waiting": waiting,
    }


@router.get("/runs/{run_id}", response_model=RunOut, tags=["runs"],
            summary="A run: state, profile version, metrics, trace size",
            responses=AUTHED | NOT_FOUND)
def get_run(run_id: Id, user: Viewer, session: SessionDep) -> Response:
    # the run list's element of the run (its row, kept JSON and all): the RunOut run_out makes
    row = session.execute(_PAGE_QUERY.where(_runs.id == run_id)).first()
    if row is None:
        not_found(f"run {run_id}")
    return Response(_element(row), media_type="application/json")


@router.post("/runs/{run_id}/start", response_model=RunOut, tags=["runs"],
             summary="Start a held or queued run now", responses=AUTHED | NOT_FOUND | CONFLICT)
def start_run(run_id: Id, user: Operator, session: SessionDep,
              scheduler: SchedulerDep) -> RunOut:
    """409 if the run is not queued, or its bench is running another run or is e-stopped."""
    from app.scheduler import BenchBusy

    run = find_run(session, run_id)
    if run.state is not RunState.QUEUED:
        conflict(f"run {run_id} is {run.state.value}: only a queued run can be started")
    try:
        scheduler.start_run(run_id, actor(user))
    except BenchBusy as exc:
        conflict(f"bench {run.bench.name!r} cannot start run {run_id} now: {exc}")
    except ValueError as exc:
        conflict(str(exc))
    return run_out(session, refreshed(session, run))


@router.post("/runs/{run_id}/abort", response_model=RunOut, tags=["runs"],
             summary="Abort a queued or running run", responses=AUTHED | NOT_FOUND | CONFLICT)
def abort_run(run_id: Id, user: Operator, session: SessionDep,
              scheduler: SchedulerDep) -> RunOut:
    """A queued run ends aborted at once; a running one is stopped by its worker (the bench
    ramps its torque down) and ends aborted with its data, shortly after this returns. 409 for
    a run already over; an abort that meets the run's end (it completed first, on its worker
    or within 2 s before) is recorded as an event of the run and answered 409 saying so."""
    from app.scheduler import just_completed

    run = find_run(session, run_id)
    if run.state in FINAL_STATES and not just_completed(run.state, run.finished_at):
        conflict(f"run {run_id} is {run.state.value}: only a queued or running run can be "
                 "aborted")
    try:  # a run that has just completed: the scheduler records the late abort, says so
        scheduler.abort(run_id, actor(user))
    except ValueError as exc:
        conflict(str(exc))
    return run_out(session, refreshed(session, run))


def event_out(event: EventRow) -> EventOut:
    return EventOut(
        id=event.id, run_id=event.run_id, bench=event.bench.name if event.bench else None,
        time=event.time, run_time=event.run_time, kind=event.kind, message=event.message,
        user=event.user.name if event.user else None, data=event.data,
    )


def _events(session: Session, where: Any, kind: EventKind | None, after: int,
            limit: int) -> list[EventOut]:
    query = select(EventRow).where(where, EventRow.id > after)
    if kind is not None:
        query = query.where(EventRow.kind == kind)
    return [event_out(e) for e in session.scalars(query.order_by(EventRow.id).limit(limit))]


@router.get("/runs/{run_id}/events", response_model=list[EventOut], tags=["runs"],
            summary="A run's events (state changes, limit trips, faults, operator actions)",
            responses=AUTHED | NOT_FOUND)
def list_run_events(
    run_id: Id, user: Viewer, session: SessionDep, kind: EventKind | None = None,
    after_id: int = Query(0, ge=0, le=2**62, description="only events with a larger id"),
    limit: int = Query(1000, ge=1, le=10000),
) -> list[EventOut]:
    find_run(session, run_id)
    return _events(session, EventRow.run_id == run_id, kind, after_id, limit)


@router.get("/runs/{run_id}/metrics", response_model=RunMetricsOut, tags=["runs"],
            summary="A finished run's metrics and pass/fail (null until it ends)",
            responses=AUTHED | NOT_FOUND)
def get_run_metrics(run_id: Id, user: Viewer, session: SessionDep) -> RunMetricsOut:
    run = find_run(session, run_id)
    return RunMetricsOut(run_id=run.id, state=run.state, passed=run.passed, metrics=run.metrics)


@router.post("/runs/{run_id}/notes", response_model=RunOut, tags=["runs"],
             status_code=status.HTTP_201_CREATED,
             summary="Add an operator note to a run (who and when are recorded)",
             responses=AUTHED | NOT_FOUND)
def create_run_note(run_id: Id, body: NoteCreate, user: Operator, session: SessionDep) -> RunOut:
    run = find_run(session, run_id)
    note = {"user": user.name, "time": utcnow().isoformat(), "text": body.text}
    run.notes = [*(run.notes or []), note]  # a new list: JSON columns track assignment only
    session.commit()
    return run_out(session, run)


# --- bench control -----------------------------------------------------------------------------


def control_bench(session: Session, scheduler: Any, name: str, command: Any,
                  user: Any) -> BenchOut:
    """``command(name, user)`` of the scheduler on a stored bench: 404 for a bench no worker
    has registered, 409 for a command its state refuses; the bench as the scheduler left it."""
    bench = find_bench(session, name)
    try:
        command(name, actor(user))
    except KeyError:
        not_found(f"bench {name!r} (no worker has registered it)")
    except ValueError as exc:
        conflict(str(exc))
    return bench_out(scheduler, refreshed(session, bench))


@router.post("/benches/{name}/estop", response_model=BenchOut, tags=["benches"],
             summary="Emergency stop: stop the bench now and latch it until reset",
             responses=AUTHED | NOT_FOUND)
def estop_bench(name: Name, user: Operator, session: SessionDep,
                scheduler: SchedulerDep) -> BenchOut:
    return control_bench(session, scheduler, name, scheduler.estop, user)


@router.post("/benches/{name}/reset", response_model=BenchOut, tags=["benches"],
             summary="Release an e-stopped bench; its queue stays paused until resumed",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def reset_bench(name: Name, user: Operator, session: SessionDep,
                scheduler: SchedulerDep) -> BenchOut:
    return control_bench(session, scheduler, name, scheduler.reset, user)


@router.post("/benches/{name}/pause", response_model=BenchOut, tags=["benches"],
             operation_id="pause_bench", summary="Pause the bench's queue: no run starts",
             responses=AUTHED | NOT_FOUND)
def pause_bench(name: Name, user: Operator, session: SessionDep,
                scheduler: SchedulerDep) -> BenchOut:
    """The queue starts no run until resumed; a running run goes on (e-stop or abort it)."""
    return control_bench(session, scheduler, name, scheduler.pause, user)


@router.post("/benches/{name}/resume", response_model=BenchOut, tags=["benches"],
             operation_id="resume_bench",
             summary="Resume the bench's queue: its next run starts when the bench is free",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def resume_bench(name: Name, user: Operator, session: SessionDep,
                 scheduler: SchedulerDep) -> BenchOut:
    """After a reset the queue stays paused (a reset never starts motion): this starts it
    again, and ``status.next_run`` of the bench (before the call) names the run that starts.
    409 while the bench is e-stopped (reset it first)."""
    return control_bench(session, scheduler, name, scheduler.resume, user)


@router.get("/benches/{name}/events", response_model=list[EventOut], tags=["benches"],
            summary="A bench's events (e-stops, resets, worker faults, its runs' events)",
            responses=AUTHED | NOT_FOUND)
def list_bench_events(
    name: Name, user: Viewer, session: SessionDep, kind: EventKind | None = None,
    after_id: int = Query(0, ge=0, le=2**62), limit: int = Query(1000, ge=1, le=10000),
) -> list[EventOut]:
    bench = find_bench(session, name)
    return _events(session, EventRow.bench_id == bench.id, kind, after_id, limit)

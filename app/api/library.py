"""The library: vehicles and soils (operators keep them), benches (admins keep them)."""


from typing import Any

from fastapi import APIRouter, Response, status
from pydantic import BaseModel, ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.api.answers import json_answer
from app.api.deps import Admin, Operator, SchedulerDep, SessionDep, Viewer
from app.api.errors import (
    AUTHED,
    CONFLICT,
    NOT_FOUND,
    conflict,
    error_item,
    invalid,
    invalid_many,
    not_found,
    unique_name,
)
from app.api.schemas import (
    BenchIn,
    BenchOut,
    BenchStatusOut,
    BenchUpdate,
    Id,
    Name,
    SoilIn,
    SoilOut,
    VehicleIn,
    VehicleOut,
)
from app.chamber_run import connection_problem
from app.storage import BenchRow, EventRow, Run, Soil, Vehicle
from core.profiles import SoilSpec, VehicleSpec
from drivers.can.file_check import FileCheckError
from drivers.registry import BenchSpec

router = APIRouter()

Item = type[Vehicle] | type[Soil]


def _validated_params(spec: type[BaseModel], params: dict[str, Any]) -> dict[str, Any]:
    """The params as the profile schema normalises them; 422 naming each bad field."""
    try:
        return spec.model_validate(params).model_dump(mode="json")
    except ValidationError as exc:
        invalid_many([error_item(("body", "params", *e["loc"]), e["msg"], e.get("input"))
                      for e in exc.errors()])


NOUNS = {"vehicles": "vehicle", "soils": "soil", "benches": "bench"}


def _check_unique(
    session: Session, model: Item | type[BenchRow], name: str, own_id: int | None
) -> None:
    """409 if another row has this name (the database has the last word: ``unique_name``)."""
    existing = session.scalar(select(model.id).where(model.name == name))
    if existing is not None and existing != own_id:
        conflict(f"a {NOUNS[model.__tablename__]} named {name!r} already exists")


def _get(session: Session, model: Item, item_id: int) -> Any:
    item = session.get(model, item_id)
    if item is None:
        not_found(f"{model.__tablename__[:-1]} {item_id}")
    return item


def _library_routes(model: Item, body_model: type[VehicleIn] | type[SoilIn],
                    out_model: type[VehicleOut] | type[SoilOut], spec: type[BaseModel],
                    path: str) -> None:
    noun = model.__tablename__[:-1]
    tag = [model.__tablename__]

    @router.get(f"/{path}", response_model=list[out_model], tags=tag, summary=f"List {path}",
                responses=AUTHED, name=f"list_{path}")
    def list_items(user: Viewer, session: SessionDep) -> list[Any]:
        return list(session.scalars(select(model).order_by(model.id)))

    @router.post(f"/{path}", response_model=out_model, status_code=status.HTTP_201_CREATED,
                 tags=tag, summary=f"Add a {noun}", responses=AUTHED | CONFLICT,
                 name=f"create_{noun}")
    def add_item(body: body_model, user: Operator, session: SessionDep) -> Any:  # type: ignore[valid-type]
        params = _validated_params(spec, body.params)
        _check_unique(session, model, body.name, None)
        item = model(name=body.name, description=body.description, params=params)
        with unique_name(session, noun, body.name):
            session.add(item)
            session.commit()
        return item

    @router.get(f"/{path}/{{item_id}}", response_model=out_model, tags=tag,
                summary=f"One {noun}", responses=AUTHED | NOT_FOUND, name=f"get_{noun}")
    def get_item(item_id: Id, user: Viewer, session: SessionDep) -> Any:
        return _get(session, model, item_id)

    @router.put(f"/{path}/{{item_id}}", response_model=out_model, tags=tag,
                summary=f"Replace a {noun}", responses=AUTHED | NOT_FOUND | CONFLICT,
                name=f"replace_{noun}")
    def put_item(item_id: Id, body: body_model, user: Operator, session: SessionDep) -> Any:  # type: ignore[valid-type]
        item = _get(session, model, item_id)
        params = _validated_params(spec, body.params)
        _check_unique(session, model, body.name, item.id)
        item.name, item.description, item.params = body.name, body.description, params
        with unique_name(session, noun, body.name):
            session.commit()
        return item

    @router.delete(f"/{path}/{{item_id}}", status_code=status.HTTP_204_NO_CONTENT, tags=tag,
                   summary=f"Delete a {noun}", responses=AUTHED | NOT_FOUND,
                   name=f"delete_{noun}")
    def delete_item(item_id: Id, user: Operator, session: SessionDep) -> None:
        session.delete(_get(session, model, item_id))
        session.commit()


_library_routes(Vehicle, VehicleIn, VehicleOut, VehicleSpec, "vehicles")
_library_routes(Soil, SoilIn, SoilOut, SoilSpec, "soils")


# --- benches -----------------------------------------------------------------------------------


def bench_status(scheduler: Any, name: str) -> BenchStatusOut:
    try:
        return BenchStatusOut(**scheduler.bench_status(name))
    except KeyError:  # a bench the scheduler has not met (added since it started)
        return BenchStatusOut(state="offline")


def bench_out(scheduler: Any, bench: BenchRow) -> BenchOut:
    # A disabled bench is not asked about (asking makes the scheduler take it up): its row
    # still holds the e-stop latch, which a disabled bench keeps too.
    if bench.enabled:
        status = bench_status(scheduler, bench.name)
    elif bench.estop_reason is not None:
        status = BenchStatusOut(state="estopped", estop_reason=bench.estop_reason,
                                estopped_at=bench.estopped_at, paused=bench.paused)
    else:
        status = BenchStatusOut(state="offline", paused=bench.paused)
    return BenchOut(
        id=bench.id, name=bench.name, kind=bench.kind, config=bench.config,
        description=bench.description, enabled=bench.enabled, created_at=bench.created_at,
        status=status,
    )


def find_bench(session: Session, name: str) -> BenchRow:
    bench = session.scalar(select(BenchRow).where(BenchRow.name == name))
    if bench is None:
        not_found(f"bench {name!r}")
    return bench


bench_tag = ["benches"]


@router.get("/benches", response_model=list[BenchOut], tags=bench_tag,
            summary="List benches with their state", responses=AUTHED)
def list_benches(user: Viewer, session: SessionDep, scheduler: SchedulerDep) -> Response:
    benches = session.scalars(select(BenchRow).order_by(BenchRow.id))
    return json_answer([bench_out(scheduler, b) for b in benches], list[BenchOut])


@router.post("/benches", response_model=BenchOut, status_code=status.HTTP_201_CREATED,
             tags=bench_tag, summary="Add a bench (the scheduler takes it up within seconds)",
             responses=AUTHED | CONFLICT)
def create_bench(body: BenchIn, user: Admin, session: SessionDep,
                 scheduler: SchedulerDep) -> BenchOut:
    _check_unique(session, BenchRow, body.name, None)
    _check_bench_config(body.kind, body.config)
    bench = BenchRow(**body.model_dump())
    with unique_name(session, "bench", body.name):
        session.add(bench)
        session.commit()
    return bench_out(scheduler, bench)


def _check_bench_config(kind: str, config: Any) -> None:
    """422 at body.config unless the worker could drive this kind with this config."""
    try:
        BenchSpec(kind, config)
    except FileCheckError as exc:  # every problem of the EDS and DBC, each at its file's field
        invalid_many([error_item(("body", "config", problem.file), str(problem))
                      for problem in exc.problems])
    except ValueError as exc:  # every problem its own item (BenchSpec joins them with "; ")
        invalid_many([error_item(("body", "config"), problem, config)
                      for problem in str(exc).split("; ")])
    problem = connection_problem(config)  # the chamber it names answers
    if problem is not None:
        invalid(("body", "config", "chamber"), problem, config.get("chamber"))


@router.get("/benches/{name}", response_model=BenchOut, tags=bench_tag,
            summary="One bench with its state", responses=AUTHED | NOT_FOUND)
def get_bench(name: Name, user: Viewer, session: SessionDep,
              scheduler: SchedulerDep) -> Response:
    return json_answer(bench_out(scheduler, find_bench(session, name)), BenchOut)


@router.patch("/benches/{name}", response_model=BenchOut, tags=bench_tag,
              summary="Change a bench's description, config or enabled flag",
              responses=AUTHED | NOT_FOUND)
def update_bench(name: Name, body: BenchUpdate, user: Admin, session: SessionDep,
                 scheduler: SchedulerDep) -> BenchOut:
    bench = find_bench(session, name)
    if body.config is not None:
        _check_bench_config(bench.kind, body.config)
    for field, value in body.model_dump(exclude_none=True).items():
        setattr(bench, field, value)
    session.commit()
    if body.enabled is not None:  # now, not at the scheduler's next look (a race otherwise)
        scheduler.refresh_benches()
    return bench_out(scheduler, bench)


@router.delete("/benches/{name}", status_code=status.HTTP_204_NO_CONTENT, tags=bench_tag,
               summary="Delete a disabled bench that never ran anything",
               responses=AUTHED | NOT_FOUND | CONFLICT)
def delete_bench(name: Name, user: Admin, session: SessionDep) -> None:
    bench = find_bench(session, name)
    if bench.enabled:
        conflict(f"bench {name!r} is enabled: disable it first (PATCH enabled=false)")
    runs = session.scalar(select(func.count(Run.id)).where(Run.bench_id == bench.id))
    events = session.scalar(select(func.count(EventRow.id)).where(EventRow.bench_id == bench.id))
    if runs or events:
        conflict(f"bench {name!r} has {runs} run(s) and {events} event(s) on record; "
                 "disable it instead")
    session.delete(bench)
    session.commit()

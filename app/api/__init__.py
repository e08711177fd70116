"""The REST and WebSocket API under ``/api`` (FastAPI routers; ``app.server`` mounts them).

Modules: ``deps`` (session, user, roles), ``errors`` (error answers), ``schemas`` (bodies),
``auth`` (log-in, users), ``library`` (vehicles, soils, benches), ``profiles`` (presets,
versioned profiles, preview), ``runs`` (runs, events, bench e-stop), ``campaigns`` (sweeps),
``run_import`` (runs simulated elsewhere, on a virtual bench), ``traces`` and ``exports``
(trace queries, file exports), ``reports`` (run and campaign test reports), ``live_ws`` (the
live WebSocket), ``security`` (body limit, strict JSON, security headers, token redaction in
logs) and ``throttle`` (log-in backoff).

A route's OpenAPI operation id is its function's name (``operation_id``), which generated
clients call: name a route function verb first, one verb per action (``create_run``,
``list_bench_events``, ``export_run``), and tag it with its resource (``runs``, ``benches``...).
"""

from __future__ import annotations

from alembic.runtime.migration import MigrationContext
from fastapi import APIRouter, Request
from fastapi.routing import APIRoute
from sqlalchemy import select

from app import __version__
from app.api import (
    auth,
    campaigns,
    can_logs,
    library,
    live_ws,
    profiles,
    reports,
    run_import,
    runs,
    traces,
)
from app.api.schemas import HealthOut
from app.storage import BenchRow

API_PREFIX = "/api"


def get_health(request: Request) -> HealthOut:
    """No token needed: for load balancers and the compose healthcheck."""
    state = request.app.state
    with state.engine.connect() as connection:
        revision = MigrationContext.configure(connection).get_current_revision()
        rows = connection.execute(
            select(BenchRow.name, BenchRow.enabled).order_by(BenchRow.id)).all()
    benches: dict[str, str] = {}
    for name, enabled in rows:
        benches[name] = "offline"  # a disabled bench is not asked about (see app.api.library)
        if enabled:
            try:
                benches[name] = state.scheduler.bench_status(name)["state"]
            except KeyError:
                pass
    return HealthOut(status="ok", version=__version__, database_revision=revision,
                     benches=benches)


def operation_id(route: APIRoute) -> str:
    """A route's OpenAPI operation id: its function's name (``create_run``, ``export_run``),
    what generated clients call their functions, one verb per action."""
    return route.name


def build_router() -> APIRouter:
    router = APIRouter(prefix=API_PREFIX, generate_unique_id_function=operation_id)
    router.add_api_route("/health", get_health, methods=["GET"], response_model=HealthOut,
                         tags=["health"], summary="Server health (no token needed)")
    for module in (auth, profiles, library, runs, run_import, campaigns, traces, can_logs,
                   reports, live_ws):
        router.include_router(module.router)
    return router

"""What the browser console needs beyond the REST API: its settings, the Table-1 comparison of a
run, and the 3D view (``app.view3d``) it links to. Mounted under ``/api/console`` by
``app.console.mount_console``.
"""

from __future__ import annotations

import threading
import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Request
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session

from app.api import operation_id
from app.api.deps import SessionDep, Viewer
from app.api.errors import AUTHED, CONFLICT, NOT_FOUND, conflict, not_found
from app.api.runs import find_run
from app.api.schemas import Id, _In
from app.settings import load_settings
from app.storage import read_trace, trace_info
from core.loop import CHANNEL_UNITS
from core.metrics import relative_error_pct
from core.profiles import ProfileError, TestProfile, profile_from_dict
from core.safety import SafetyLimits

router = APIRouter(prefix="/console", tags=["console"], generate_unique_id_function=operation_id)

KMH_PER_MS = 3.6
_view3d_lock = threading.Lock()


class SafetyLimitsOut(BaseModel):
    max_speed: float = Field(description="rad/s per side")
    max_torque: float = Field(description="N·m per side")
    max_sync_error: float = Field(description="rad/s")


class View3DOut(BaseModel):
    port: int | None = Field(description="the viser server's port (None: not started yet)")
    run_id: int | None = Field(description="the run it shows")


class ConsoleConfigOut(BaseModel):
    server_time: float = Field(description="the server's clock (time.time()), s")
    safety_limits: SafetyLimitsOut = Field(description="what trips a bench (core.safety)")
    units: dict[str, str] = Field(description="channel name → unit")
    view3d: View3DOut


class TableRow(BaseModel):
    side: str
    theoretical_speed_kmh: float | None
    measured_speed_kmh: float | None
    speed_error_pct: float | None
    theoretical_torque_knm: float | None
    measured_torque_knm: float | None
    torque_error_pct: float | None


class TableOut(BaseModel):
    """Table 1 of the paper for one run: means over the stable phase, theoretical (the upper
    layer's target speed and road load) against measured (speed sensor, torque flange)."""

    run_id: int
    start: float = Field(description="s, the stable phase as the trace covers it")
    end: float
    samples: int
    sprocket_radius: float = Field(description="m: speed in km/h is ω·r·3.6")
    rows: list[TableRow]


class View3DIn(_In):
    run_id: Annotated[int, Field(ge=1, le=2**31 - 1, strict=True)]  # strict: true is not 1


def _profile(session: Session, run_id: int) -> TestProfile:
    run = find_run(session, run_id)
    try:
        return profile_from_dict(run.profile_version.spec)
    except ProfileError as exc:
        conflict(f"run {run_id}: its stored profile cannot be read: {exc}")


def _view3d_out(request: Request) -> View3DOut:
    view = getattr(request.app.state, "view3d", None)
    if view is None:
        return View3DOut(port=None, run_id=None)
    return View3DOut(port=view.port, run_id=view.run.run_id if view.run else None)


@router.get("/config", response_model=ConsoleConfigOut, summary="The console's settings",
            responses=AUTHED)
def get_console_config(request: Request, user: Viewer) -> ConsoleConfigOut:
    limits = SafetyLimits()
    return ConsoleConfigOut(
        server_time=time.time(),
        safety_limits=SafetyLimitsOut(max_speed=limits.max_speed, max_torque=limits.max_torque,
                                      max_sync_error=limits.max_sync_error),
        units=dict(CHANNEL_UNITS), view3d=_view3d_out(request))


def _mean(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def _finite(value: float) -> float | None:
    return value if np.isfinite(value) else None


@router.get("/runs/{run_id}/table", response_model=TableOut,
            summary="Table-1 style theoretical vs measured speed and torque over the stable "
                    "phase", responses=AUTHED | NOT_FOUND | CONFLICT)
def get_run_table(run_id: Id, user: Viewer, session: SessionDep) -> TableOut:
    profile = _profile(session, run_id)
    try:
        info = trace_info(session, run_id)
    except ValueError:
        conflict(f"run {run_id} has no trace yet")
    start, end = profile.stable_window
    if info.n_samples == 0 or info.t_last is None or info.t_last < start:
        reached = "no samples" if info.t_last is None else f"samples up to {info.t_last:.3g} s"
        conflict(f"run {run_id} has {reached}: its stable phase ({start:g} to {end:g} s) "
                 "was not reached")
    names = ["speed_l", "speed_r", "target_speed_l", "target_speed_r",
             "torque_l", "torque_r", "road_load_l", "road_load_r"]
    data = read_trace(session, run_id, names, start, end, points=info.n_samples + 2)
    radius = profile.vehicle.sprocket_radius
    rows = []
    for side, suffix in (("left", "_l"), ("right", "_r")):
        speed, target = data.channels["speed" + suffix], data.channels["target_speed" + suffix]
        torque, load = data.channels["torque" + suffix], data.channels["road_load" + suffix]
        rows.append(TableRow(
            side=side,
            theoretical_speed_kmh=_scaled(_mean(target), radius * KMH_PER_MS),
            measured_speed_kmh=_scaled(_mean(speed), radius * KMH_PER_MS),
            speed_error_pct=_finite(relative_error_pct(speed, target)),
            theoretical_torque_knm=_scaled(_mean(load), 1e-3),
            measured_torque_knm=_scaled(_mean(torque), 1e-3),
            torque_error_pct=_finite(relative_error_pct(torque, load)),
        ))
    span = (float(data.time[0]), float(data.time[-1])) if len(data) else (start, start)
    return TableOut(run_id=run_id, start=span[0], end=span[1], samples=len(data),
                    sprocket_radius=radius, rows=rows)


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


def view3d(request: Request) -> Any:
    """The app's 3D view, created on first use (viser listens on its own port)."""
    from app.view3d import View3D, storage_loaders

    state = request.app.state
    with _view3d_lock:
        if getattr(state, "view3d", None) is None:
            settings = load_settings()  # TRACKBENCH_VIEW3D_HOST, TRACKBENCH_VIEW3D_PORT
            host = settings.view3d_host or _local_host(request)
            view = View3D(*storage_loaders(state.engine), state.scheduler.hub,
                          host=host, port=settings.view3d_port,
                          console_url=f"{str(request.base_url).rstrip('/')}/console/")
            view.start()
            state.view3d = view
        return state.view3d


def _local_host(request: Request) -> str:
    """The address this request reached the server on: the 3D view listens there too."""
    server = request.scope.get("server")
    return server[0] if server else "127.0.0.1"


@router.get("/view3d", response_model=View3DOut, summary="The 3D view's port and run",
            responses=AUTHED)
def get_view3d(request: Request, user: Viewer) -> View3DOut:
    return _view3d_out(request)


@router.post("/view3d", response_model=View3DOut,
             summary="Show a run in the 3D view (started on first use)",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def show_run_in_view3d(body: View3DIn, request: Request, user: Viewer,
                       session: SessionDep) -> View3DOut:
    """Live while the run runs, scrubbable once it has ended. Everyone looking at the 3D view
    sees the run shown last."""
    _profile(session, body.run_id)  # 404 / 409 before anything starts
    view = view3d(request)
    try:
        view.show_run(body.run_id)
    except KeyError:
        not_found(f"run {body.run_id}")
    except ValueError as exc:
        conflict(str(exc))
    return _view3d_out(request)

"""The REST API over real HTTP (uvicorn in a thread), with the real scheduler but no workers.

Without a worker no run starts by itself, so every state here is set by the API or by hand in
the database. Runs with real workers are in tests/test_e2e.py and tests/test_client.py.
Every refused request is checked to leave every table's row count unchanged.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import secrets
import shutil
import subprocess
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import httpx
import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.io
from fastapi.routing import serialize_response
from pydantic import TypeAdapter
from sqlalchemy import Engine, func, select, update

from app import run_record
from app.api import library, runs
from app.api.campaigns import MAX_RUNS, SweepError, point_profiles, set_path, sweep_points
from app.api.exports import ascii_text
from app.api.schemas import RunOut, RunPage
from app.scheduler import TRACE_CHANNELS
from app.server import ServerThread, create_app
from app.storage import (
    FINAL_STATES,
    Base,
    BenchRow,
    Campaign,
    Run,
    RunState,
    TraceRow,
    TraceWriter,
    User,
    create_profile,
    create_user,
    make_engine,
    make_sessionmaker,
    prune_trace,
    read_full_trace,
    session_scope,
    transition,
    utcnow,
)
from core.loop import CHANNEL_UNITS
from core.profiles import preset, preset_names
from tests.conftest import BACKENDS, Databases

pytestmark = pytest.mark.integration

PASSWORD = "correct horse"
ROLES = ("viewer", "operator", "admin")


def short_spec(name: str = "short", duration: float = 2.0, speed: float = 2.0) -> dict:
    spec = preset("straight").to_dict()
    half = duration / 2
    spec.update(name=name, duration=duration, stable_phase=None,
                segments=[{"start": 0.0, "end": half, "speed": speed},
                          {"start": half, "end": duration, "speed": speed}])
    return spec


def row_counts(engine: Engine) -> dict[str, int]:
    with engine.connect() as conn:
        return {t.name: conn.scalar(select(func.count()).select_from(t))
                for t in Base.metadata.sorted_tables}


@dataclass
class Api:
    http: httpx.Client
    engine: Engine
    tokens: dict[str, str]
    app: Any = None  # the server's app (it runs in a thread of this process)

    def headers(self, role: str | None) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}"} if role else {}

    def call(self, method: str, path: str, role: str | None = "admin", **kw: Any) -> httpx.Response:
        return self.http.request(method, path, headers=self.headers(role), **kw)

    def ok(self, method: str, path: str, role: str = "admin", **kw: Any) -> Any:
        answer = self.call(method, path, role, **kw)
        assert answer.is_success, (answer.status_code, answer.text)
        return answer.json() if answer.content else None

    def refused(self, method: str, path: str, status: int, match: str, *,
                loc: tuple | None = None, role: str | None = "admin", **kw: Any) -> Any:
        """Assert the request is refused with ``status``, a message containing ``match``
        (and for a 422 an error at ``loc``), and that no table changed."""
        before = row_counts(self.engine)
        answer = self.call(method, path, role, **kw)
        assert answer.status_code == status, answer.text
        detail = answer.json()["detail"]
        if status == 422:
            assert isinstance(detail, list) and detail, detail
            if loc is not None:
                assert any(tuple(e["loc"]) == loc for e in detail), detail
            assert any(match in e["msg"] for e in detail), detail
        else:
            assert isinstance(detail, str) and match in detail, detail
        assert row_counts(self.engine) == before
        return detail


@pytest.fixture(scope="module", params=BACKENDS)
def api_database(request: pytest.FixtureRequest, databases: Databases) -> Iterator[str]:
    """One fresh migrated database per backend for this module's server."""
    with databases.new(request.param) as url:
        yield url


@pytest.fixture(scope="module")
def api(api_database: str) -> Iterator[Api]:
    url = api_database
    engine = make_engine(url)
    with session_scope(make_sessionmaker(engine)) as session:
        for role in ROLES:
            create_user(session, role, role, PASSWORD)
    app = create_app(url, spawn_local_workers=False)
    with ServerThread(app) as server, httpx.Client(base_url=server.url, timeout=30) as http:
        tokens = {}
        for role in ROLES:
            answer = http.post("/api/auth/token", data={"username": role, "password": PASSWORD})
            tokens[role] = answer.json()["access_token"]
        yield Api(http, engine, tokens, app)
    engine.dispose()


def finished_run_with_trace(api: Api, seconds: float = 5.0, spike: float = 1e4) -> int:
    """A completed run whose trace was written by hand: sines, and one spike in speed_l."""
    sessions = make_sessionmaker(api.engine)
    version_id = api.ok("POST", "/api/runs", "operator",
                        json={"preset": "straight", "hold": True})["id"]
    n = int(seconds * 1000)
    t = np.arange(n) / 1000.0
    values = {name: np.sin(t * (i + 1)) for i, name in enumerate(TRACE_CHANNELS)}
    values["speed_l"][n // 3] = spike
    with session_scope(sessions) as session:
        run = session.get(Run, version_id)
        transition(run, "running")
        run.record = run_record.at_start(run, {"host": "rig-pc", "pid": 4242})
    with TraceWriter(api.engine, version_id, TRACE_CHANNELS) as writer:
        for i in range(0, n, 100):
            writer.append(t[i:i + 100], {k: v[i:i + 100] for k, v in values.items()})
    with session_scope(sessions) as session:
        run = session.get(Run, version_id)
        run.metrics = {"passed": True, "sync_deviation_max": 0.1}
        run.passed = True
        run.verdict = "pass"
        transition(run, "completed")
    return version_id


# --- auth and roles -------------------------------------------------------------------------------

# Each operation with the least role it needs (None: public). A test checks this covers every
# route the app has, so a new route cannot skip its role check unnoticed.
ROUTES: dict[tuple[str, str], str | None] = {
    ("GET", "/api/health"): None,
    ("POST", "/api/auth/token"): None,
    ("POST", "/api/auth/revoke"): "viewer",
    ("GET", "/api/auth/me"): "viewer",
    ("GET", "/api/users"): "admin",
    ("POST", "/api/users"): "admin",
    ("PATCH", "/api/users/{user_id}"): "admin",
    ("GET", "/api/presets"): "viewer",
    ("GET", "/api/profiles"): "viewer",
    ("POST", "/api/profiles"): "operator",
    ("GET", "/api/profiles/{profile_id}"): "viewer",
    ("POST", "/api/profiles/{profile_id}/versions"): "operator",
    ("GET", "/api/profiles/{profile_id}/versions/{version}"): "viewer",
    ("POST", "/api/profiles/preview"): "viewer",
    ("GET", "/api/vehicles"): "viewer",
    ("POST", "/api/vehicles"): "operator",
    ("GET", "/api/vehicles/{item_id}"): "viewer",
    ("PUT", "/api/vehicles/{item_id}"): "operator",
    ("DELETE", "/api/vehicles/{item_id}"): "operator",
    ("GET", "/api/soils"): "viewer",
    ("POST", "/api/soils"): "operator",
    ("GET", "/api/soils/{item_id}"): "viewer",
    ("PUT", "/api/soils/{item_id}"): "operator",
    ("DELETE", "/api/soils/{item_id}"): "operator",
    ("GET", "/api/console/config"): "viewer",
    ("GET", "/api/console/runs/{run_id}/table"): "viewer",
    ("GET", "/api/console/view3d"): "viewer",
    ("POST", "/api/console/view3d"): "viewer",
    ("GET", "/api/benches"): "viewer",
    ("POST", "/api/benches"): "admin",
    ("GET", "/api/benches/{name}"): "viewer",
    ("PATCH", "/api/benches/{name}"): "admin",
    ("DELETE", "/api/benches/{name}"): "admin",
    ("POST", "/api/benches/{name}/estop"): "operator",
    ("POST", "/api/benches/{name}/reset"): "operator",
    ("POST", "/api/benches/{name}/pause"): "operator",
    ("POST", "/api/benches/{name}/resume"): "operator",
    ("GET", "/api/benches/{name}/events"): "viewer",
    ("POST", "/api/runs"): "operator",
    ("GET", "/api/runs"): "viewer",
    ("GET", "/api/runs/{run_id}"): "viewer",
    ("POST", "/api/runs/{run_id}/start"): "operator",
    ("POST", "/api/runs/{run_id}/abort"): "operator",
    ("GET", "/api/runs/{run_id}/events"): "viewer",
    ("GET", "/api/runs/{run_id}/metrics"): "viewer",
    ("GET", "/api/runs/{run_id}/trace"): "viewer",
    ("GET", "/api/runs/{run_id}/export"): "viewer",
    ("GET", "/api/runs/{run_id}/canlog"): "viewer",
    ("GET", "/api/runs/{run_id}/report"): "viewer",
    ("POST", "/api/runs/{run_id}/notes"): "operator",
    ("POST", "/api/runs/import"): "operator",
    ("POST", "/api/runs/{run_id}/import/trace"): "operator",
    ("POST", "/api/runs/{run_id}/import/finish"): "operator",
    ("GET", "/api/campaigns/{campaign_id}/report"): "viewer",
    ("POST", "/api/campaigns"): "operator",
    ("GET", "/api/campaigns"): "viewer",
    ("GET", "/api/campaigns/{campaign_id}"): "viewer",
}
# Path parameters that exist nowhere: an allowed role then gets 404 (or 422 for a missing
# body), never a change, which proves it got past the role check.
UNKNOWN = {"user_id": "999999", "profile_id": "999999", "version": "999", "item_id": "999999",
           "name": "no-such-bench", "run_id": "999999", "campaign_id": "999999"}


def concrete(path: str) -> str:
    for key, value in UNKNOWN.items():
        path = path.replace("{" + key + "}", value)
    return path


def test_role_table_covers_every_route(api: Api) -> None:
    schema = api.http.get("/api/openapi.json").json()
    operations = {(method.upper(), path) for path, item in schema["paths"].items()
                  for method in item}
    assert operations == set(ROUTES)


@pytest.mark.parametrize(("method", "path", "needed"),
                         [(m, p, r) for (m, p), r in ROUTES.items() if r])
def test_every_role_boundary(api: Api, method: str, path: str, needed: str) -> None:
    """No token and a bad token: 401; a lesser role: 403; the role needed gets past."""
    before = row_counts(api.engine)
    missing = api.http.request(method, concrete(path))
    assert missing.status_code == 401
    assert "not authenticated" in missing.json()["detail"]
    assert missing.headers["www-authenticate"] == "Bearer"
    bad = api.http.request(method, concrete(path), headers={"Authorization": "Bearer nope"})
    assert bad.status_code == 401
    assert "invalid token" in bad.json()["detail"]
    for role in ROLES:
        if path.endswith("/revoke"):
            break  # it would revoke the role's token: see the log-in test
        answer = api.call(method, concrete(path), role)
        if ROLES.index(role) < ROLES.index(needed):
            assert answer.status_code == 403, (role, answer.text)
            assert f"needs the {needed} role" in answer.json()["detail"]
        else:
            assert answer.status_code in (200, 404, 422), (role, answer.text)
    assert row_counts(api.engine) == before


def test_login_logout_and_deactivated_users(api: Api) -> None:
    api.refused("POST", "/api/auth/token", 401, "incorrect username or password", role=None,
                data={"username": "viewer", "password": "wrong"})
    api.refused("POST", "/api/auth/token", 401, "incorrect", role=None,
                data={"username": "nobody", "password": PASSWORD})
    api.refused("POST", "/api/auth/token", 422, "Field required", role=None,
                data={"username": "viewer"}, loc=("body", "password"))
    token = api.http.post("/api/auth/token",
                          data={"username": "viewer", "password": PASSWORD}).json()
    assert token["token_type"] == "bearer"
    headers = {"Authorization": f"Bearer {token['access_token']}"}
    assert api.http.get("/api/auth/me", headers=headers).json()["role"] == "viewer"
    assert api.http.post("/api/auth/revoke", headers=headers).status_code == 204
    assert api.http.get("/api/auth/me", headers=headers).status_code == 401

    new = api.ok("POST", "/api/users", json={"name": "temp", "role": "viewer",
                                             "password": PASSWORD})
    login = api.http.post("/api/auth/token", data={"username": "temp", "password": PASSWORD})
    temp = {"Authorization": f"Bearer {login.json()['access_token']}"}
    assert api.http.get("/api/presets", headers=temp).status_code == 200
    api.ok("PATCH", f"/api/users/{new['id']}", json={"active": False})
    assert api.http.get("/api/presets", headers=temp).status_code == 401
    api.ok("PATCH", f"/api/users/{new['id']}", json={"active": True, "role": "operator"})
    assert api.http.get("/api/auth/me", headers=temp).json()["role"] == "operator"


def test_user_admin_refusals(api: Api) -> None:
    api.refused("POST", "/api/users", 409, "a user named 'viewer' already exists",
                json={"name": "viewer", "role": "viewer", "password": PASSWORD})
    api.refused("POST", "/api/users", 422, "at least 8 characters", loc=("body", "password"),
                json={"name": "x", "role": "viewer", "password": "short"})
    api.refused("POST", "/api/users", 422, "Input should be", loc=("body", "role"),
                json={"name": "x", "role": "root", "password": PASSWORD})
    with make_sessionmaker(api.engine)() as session:
        admin_id = session.scalar(select(User.id).where(User.name == "admin"))
    api.refused("PATCH", f"/api/users/{admin_id}", 422, "cannot demote or deactivate yourself",
                json={"role": "viewer"})
    api.refused("PATCH", "/api/users/999999", 404, "user 999999 not found", json={})


# --- health, OpenAPI ---------------------------------------------------------------------------


def test_many_concurrent_clients_are_all_answered(api: Api) -> None:
    """More requests at once than the database pool has connections (5 + 10 overflow): each
    waits its turn. A request used to keep its connection from the role check to its route,
    and with the worker threads all waiting for connections the server stalled until the
    pool's timeout and answered 500."""
    headers = {"Authorization": f"Bearer {api.tokens['viewer']}"}

    def client(_: int) -> list[int]:
        with httpx.Client(base_url=str(api.http.base_url), headers=headers, timeout=60) as http:
            return [http.get(path).status_code for _ in range(3)
                    for path in ("/api/auth/me", "/api/runs?limit=5")]

    with ThreadPoolExecutor(60) as pool:
        codes = [code for codes in pool.map(client, range(60)) for code in codes]
    assert codes == [200] * 360, Counter(codes)


def test_health_needs_no_token(api: Api) -> None:
    health = api.http.get("/api/health").json()
    assert health["status"] == "ok"
    assert health["database_revision"] is not None
    with make_sessionmaker(api.engine)() as session:
        names = set(session.scalars(select(BenchRow.name)))  # test_benches may have added some
    assert set(health["benches"]) == names
    assert health["benches"]["emulated"] == "offline"  # the scheduler made it; no worker


def test_openapi_documents_every_operation(api: Api) -> None:
    schema = api.http.get("/api/openapi.json").json()
    for path, item in schema["paths"].items():
        assert path.startswith("/api/")
        for method, operation in item.items():
            assert operation.get("summary"), (method, path)
            success = [c for c in operation["responses"] if c.startswith("2")]
            assert success, (method, path)
            if ROUTES[(method.upper(), path)]:
                assert {"401", "403"} <= set(operation["responses"]), (method, path)
    assert "OAuth2PasswordBearer" in schema["components"]["securitySchemes"]


# --- profiles -------------------------------------------------------------------------------------


def test_presets_and_profile_versions(api: Api) -> None:
    presets = api.ok("GET", "/api/presets", "viewer")
    assert [p["name"] for p in presets] == list(preset_names())
    spec = short_spec("versioned")
    created = api.ok("POST", "/api/profiles", "operator", json={"spec": spec})
    assert created["name"] == "versioned" and created["versions"] == [1]
    pid = created["id"]
    same = api.call("POST", f"/api/profiles/{pid}/versions", "operator", json={"spec": spec})
    assert same.status_code == 200 and same.json()["version"] == 1  # not stored twice
    changed = api.call("POST", f"/api/profiles/{pid}/versions", "operator",
                       json={"spec": {**spec, "duration": 3.0, "segments": [
                           {"start": 0, "end": 3, "speed": 2.0}]}})
    assert changed.status_code == 201 and changed.json()["version"] == 2  # created
    assert api.ok("GET", f"/api/profiles/{pid}")["versions"] == [1, 2]
    assert api.ok("GET", f"/api/profiles/{pid}/versions/1")["spec"]["duration"] == 2.0
    run = api.ok("POST", "/api/runs", "operator",
                 json={"profile_id": pid, "version": 1, "hold": True})
    assert (run["profile_version"], run["hold"], run["state"]) == (1, True, "queued")
    assert api.ok("GET", "/api/profiles", params={"name": "versioned"})[0]["id"] == pid
    copied = api.ok("POST", "/api/profiles", "operator",
                    json={"preset": "ramp-steering", "name": "my ramp"})
    assert copied["latest"]["spec"] == preset("ramp-steering").to_dict()


def test_profile_refusals(api: Api) -> None:
    bad = {**short_spec("bad"), "duration": -1.0}
    api.refused("POST", "/api/profiles", 422, "greater than 0", loc=("body", "spec", "duration"),
                role="operator", json={"spec": bad})
    broken = short_spec("broken")
    broken["segments"][1]["end"] = 0.5
    api.refused("POST", "/api/profiles", 422, "must be after start",
                loc=("body", "spec", "segments", 1, "end"), role="operator",
                json={"spec": broken})
    api.refused("POST", "/api/profiles", 422, "give exactly one of spec, preset",
                role="operator", json={"spec": short_spec(), "preset": "straight"})
    api.refused("POST", "/api/profiles", 422, "kept for presets", role="operator",
                json={"preset": "straight", "name": "preset:straight"})
    api.ok("POST", "/api/profiles", "operator", json={"spec": short_spec("taken")})
    api.refused("POST", "/api/profiles", 409, "a profile named 'taken' already exists",
                role="operator", json={"spec": short_spec("taken")})
    api.refused("POST", "/api/profiles", 422, "unknown preset 'nope'", role="operator",
                loc=("body", "preset"), json={"preset": "nope"})
    api.refused("GET", "/api/profiles/999999", 404, "profile 999999 not found")
    api.refused("POST", "/api/profiles/999999/versions", 404, "profile 999999 not found",
                role="operator", json={"spec": short_spec()})


def test_preview_follows_the_model(api: Api) -> None:
    spec = short_spec("turn", duration=10.0, speed=5.0)
    spec["segments"] = [
        {"start": 0, "end": 5, "speed": 5.0, "curvature": 0.02, "slope_deg": 10,
         "heading_mode": "follow-yaw"},
        {"start": 5, "end": 10, "speed": 5.0, "steering_wheel_angle_deg": 0.0,
         "heading_deg": 0.0},
    ]
    preview = api.ok("POST", "/api/profiles/preview", "viewer", json={"spec": spec, "points": 11})
    t = np.array(preview["time"])
    assert t[0] == 0 and t[-1] == 10 and len(t) == 11
    speed = np.array(preview["speed"])
    np.testing.assert_allclose(speed, np.minimum(t, 5.0) * 1.0)  # ramp 0 → 5 m/s over 5 s
    first = t < 5
    np.testing.assert_allclose(np.array(preview["curvature"])[first], 0.02)
    np.testing.assert_allclose(np.array(preview["yaw_rate"])[first], 0.02 * speed[first])
    assert np.array(preview["curvature"])[~first].tolist() == [0.0] * 6  # wheel centred
    # the circular ramp's heading turns by the integrated yaw: ∫ 0.02 v dt over [0, 4] ≈ 0.16
    assert math.isclose(preview["heading"][4], 0.02 * 0.5 * 4 * 4, rel_tol=0.15)
    np.testing.assert_allclose(np.array(preview["slope"])[first], math.radians(10))
    stored = api.ok("POST", "/api/profiles/preview", json={"preset": "straight", "points": 2})
    assert stored["time"] == [0.0, preset("straight").duration]
    api.refused("POST", "/api/profiles/preview", 422, "give exactly one of", json={})
    api.refused("POST", "/api/profiles/preview", 422, "less than or equal to 20000",
                loc=("body", "points"), json={"preset": "straight", "points": 10**6})


# --- library --------------------------------------------------------------------------------------


def test_vehicle_and_soil_library(api: Api) -> None:
    vehicle = preset("straight").vehicle.model_dump(mode="json")
    made = api.ok("POST", "/api/vehicles", "operator",
                  json={"name": "38 t", "params": vehicle})
    assert made["params"] == vehicle
    api.refused("POST", "/api/vehicles", 422, "greater than or equal to 100",
                loc=("body", "params", "mass"), role="operator",
                json={"name": "bad", "params": {**vehicle, "mass": -5}})
    api.refused("POST", "/api/vehicles", 409, "a vehicle named '38 t' already exists",
                role="operator", json={"name": "38 t", "params": vehicle})
    changed = api.ok("PUT", f"/api/vehicles/{made['id']}", "operator",
                     json={"name": "38 t", "description": "paper", "params": vehicle})
    assert changed["description"] == "paper"
    assert api.ok("GET", "/api/vehicles", "viewer")[0]["name"] == "38 t"
    api.ok("DELETE", f"/api/vehicles/{made['id']}", "operator")
    api.refused("GET", f"/api/vehicles/{made['id']}", 404, f"vehicle {made['id']} not found")
    soil = preset("straight").soil.model_dump(mode="json")
    assert api.ok("POST", "/api/soils", "operator",
                  json={"name": "clay", "params": soil})["params"] == soil


def test_benches(api: Api) -> None:
    made = api.ok("POST", "/api/benches", json={"name": "spare", "enabled": False})
    assert made["status"]["state"] in ("offline", "idle")
    api.refused("POST", "/api/benches", 409, "a bench named 'spare' already exists",
                json={"name": "spare"})
    api.refused("POST", "/api/benches", 422,
                "Input should be 'emulated', 'can', 'emulated-can' or 'virtual'",
                loc=("body", "kind"), json={"name": "x", "kind": "steam"})
    api.refused("POST", "/api/benches", 422, "a virtual bench takes none, got 'bitrate'",
                loc=("body", "config"), json={"name": "x", "kind": "virtual",
                                              "config": {"bitrate": 1}})
    api.refused("POST", "/api/benches", 422, "interface of an emulated-can bench must be",
                loc=("body", "config"),
                json={"name": "x", "kind": "emulated-can", "config": {"interface": "socketcan"}})
    api.refused("POST", "/api/benches", 422, "bitrate", loc=("body", "config"),
                json={"name": "x", "kind": "can", "config": {"interface": "socketcan",
                                                             "channel": "can0", "bitrate": -1}})
    api.refused("POST", "/api/runs", 409, "bench 'spare' is disabled", role="operator",
                json={"preset": "straight", "bench": "spare"})
    assert api.ok("PATCH", "/api/benches/spare", json={"description": "d"})["description"] == "d"
    api.ok("DELETE", "/api/benches/spare")
    api.refused("GET", "/api/benches/spare", 404, "bench 'spare' not found")
    held = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    api.refused("DELETE", "/api/benches/emulated", 409, "disable it first")
    # (emulated stays enabled: the scheduler notices flag changes only every few seconds)
    api.ok("POST", "/api/benches", json={"name": "used", "enabled": False})
    with session_scope(make_sessionmaker(api.engine)) as session:
        used = session.scalar(select(BenchRow).where(BenchRow.name == "used"))
        session.add(Run(bench=used, profile_version=session.get(Run, held["id"]).profile_version))
    api.refused("DELETE", "/api/benches/used", 409, "disable it instead")


def test_a_bench_chamber_is_checked_and_a_chamber_alarm_refuses_a_run(api: Api) -> None:
    from drivers.chamber import EmulatedChamberPlc

    problems = api.refused("POST", "/api/benches", 422, "chamber.port", loc=("body", "config"),
                           json={"name": "climate", "config": {"chamber": {
                               "port": 0, "map": "/no/such/map.yaml"}}})
    messages = " | ".join(e["msg"] for e in problems)
    assert "chamber.host" in messages and "cannot read the file" in messages
    with EmulatedChamberPlc("127.0.0.1", 0) as plc:
        chamber = {"host": "127.0.0.1", "port": plc.port}
        plc.stop()  # nothing listens there now
        api.refused("POST", "/api/benches", 422, "cannot connect", loc=("body", "config",
                                                                         "chamber"),
                    json={"name": "climate", "config": {"chamber": chamber}})
    with EmulatedChamberPlc("127.0.0.1", 0) as plc:
        chamber = {"host": "127.0.0.1", "port": plc.port}
        api.ok("POST", "/api/benches", json={"name": "climate", "config": {"chamber": chamber}})
        plc.inject_alarm("door_open")
        run = {"preset": "straight", "bench": "climate", "hold": True, "realtime": True}
        api.refused("POST", "/api/runs", 409,
                    "bench 'climate': chamber alarm: door_open (state alarm)", role="operator",
                    json=run)
        plc.clear_alarm("door_open")
        held = api.ok("POST", "/api/runs", "operator", json=run)
        api.ok("POST", f"/api/runs/{held['id']}/abort", "operator")
    api.ok("PATCH", "/api/benches/climate", json={"enabled": False})


def test_estop_latches_until_reset(api: Api) -> None:
    status = api.ok("POST", "/api/benches/emulated/estop", "operator")["status"]
    assert status["state"] == "estopped"
    events = api.ok("GET", "/api/benches/emulated/events",
                    params={"kind": "operator_action"})
    assert events[-1]["message"] == "e-stop by operator" and events[-1]["user"] == "operator"
    # a disabled bench keeps its latch, and shows it
    disabled = api.ok("PATCH", "/api/benches/emulated", json={"enabled": False})["status"]
    assert disabled["state"] == "estopped" and disabled["estop_reason"] == "e-stopped by operator"
    assert disabled["estopped_at"] is not None
    api.ok("PATCH", "/api/benches/emulated", json={"enabled": True})
    run = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    api.refused("POST", f"/api/runs/{run['id']}/start", 409, "reset it first", role="operator")
    waiting = api.ok("POST", "/api/runs", "operator", json={"preset": "straight"})
    assert (waiting["state"], waiting["waiting"]) == ("queued", "bench e-stopped")
    api.refused("POST", "/api/benches/emulated/resume", 409, "reset it first", role="operator")
    # a reset never starts motion: the queue stays paused, and names the run that would start
    status = api.ok("POST", "/api/benches/emulated/reset", "operator")["status"]
    assert status["state"] != "estopped" and status["paused"] is True
    assert status["next_run"] == {"id": waiting["id"], "profile": "preset:straight"}
    assert api.ok("GET", f"/api/runs/{waiting['id']}", "viewer")["waiting"] == "bench paused"
    api.refused("POST", f"/api/runs/{run['id']}/start", 409, "paused; resume it first",
                role="operator")
    listed = {b["name"]: b for b in api.ok("GET", "/api/benches", "viewer")}
    assert listed["emulated"]["status"]["paused"] is True
    resumed = api.ok("POST", "/api/benches/emulated/resume", "operator")["status"]
    assert resumed["paused"] is False and resumed["next_run"]["id"] == waiting["id"]
    assert api.ok("GET", f"/api/runs/{waiting['id']}", "viewer")["waiting"] is None
    # paused by hand, and resumed
    assert api.ok("POST", "/api/benches/emulated/pause", "operator")["status"]["paused"]
    assert api.ok("GET", "/api/benches/emulated", "viewer")["status"]["paused"] is True
    api.ok("POST", "/api/benches/emulated/resume", "operator")
    events = api.ok("GET", "/api/benches/emulated/events", params={"kind": "operator_action"})
    assert [e["message"] for e in events[-4:]] == [
        "e-stop reset by operator; the queue stays paused until an operator resumes it",
        "queue resumed by operator", "queue paused by operator", "queue resumed by operator"]
    api.ok("POST", f"/api/runs/{waiting['id']}/abort", "operator")
    api.refused("POST", "/api/benches/nope/estop", 404, "bench 'nope' not found",
                role="operator")
    api.refused("POST", "/api/benches/nope/resume", 404, "bench 'nope' not found",
                role="operator")


# --- runs -----------------------------------------------------------------------------------------


def test_run_refusals(api: Api) -> None:
    api.refused("POST", "/api/runs", 422, "give exactly one of preset, profile_id",
                role="operator", json={})
    api.refused("POST", "/api/runs", 422, "valid boolean", loc=("body", "realtime"),
                role="operator", json={"preset": "straight", "realtime": "maybe"})
    api.refused("POST", "/api/runs", 422, "Extra inputs are not permitted",
                loc=("body", "bogus"), role="operator", json={"preset": "straight", "bogus": 1})
    api.refused("POST", "/api/runs", 422, "unknown preset", role="operator",
                json={"preset": "nope"})
    api.refused("POST", "/api/runs", 404, "profile 999999 not found", role="operator",
                json={"profile_id": 999999})
    pid = api.ok("POST", "/api/profiles", "operator", json={"spec": short_spec("runs")})["id"]
    api.refused("POST", "/api/runs", 404, f"version 7 of profile {pid}", role="operator",
                json={"profile_id": pid, "version": 7})
    api.refused("POST", "/api/runs", 404, "bench 'nope' not found", role="operator",
                json={"preset": "straight", "bench": "nope"})
    api.refused("GET", "/api/runs/999999", 404, "run 999999 not found")
    api.refused("GET", "/api/runs/abc", 422, "valid integer", loc=("path", "run_id"))
    api.refused("POST", "/api/runs/999999/abort", 404, "run 999999 not found", role="operator")
    done = finished_run_with_trace(api, seconds=1.0)
    # an abort that meets the end of its run (it completed just now) is refused and recorded
    late = api.call("POST", f"/api/runs/{done}/abort", "operator")
    assert late.status_code == 409
    assert f"run {done} had already completed" in late.json()["detail"]
    recorded = api.ok("GET", f"/api/runs/{done}/events", "viewer")
    assert recorded[-1]["message"].startswith("abort by operator after the run had completed")
    api.refused("POST", f"/api/runs/{done}/start", 409, "only a queued run", role="operator")
    queued = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    api.refused("POST", f"/api/runs/{queued['id']}/start", 409, "offline", role="operator")


def test_abort_a_queued_run(api: Api) -> None:
    run = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    assert api.ok("POST", f"/api/runs/{run['id']}/abort", "operator")["state"] == "aborted"
    events = api.ok("GET", f"/api/runs/{run['id']}/events", "viewer")
    assert events[-1]["kind"] == "state" and events[-1]["user"] == "operator"
    assert "aborted by operator" in events[-1]["message"]


def test_presets_share_one_stored_profile_and_runs_list(api: Api) -> None:
    first = api.ok("POST", "/api/runs", "operator", json={"preset": "pulse-disturbance",
                                                          "hold": True})
    second = api.ok("POST", "/api/runs", "operator", json={"preset": "pulse-disturbance",
                                                           "hold": True, "realtime": False})
    assert first["profile_name"] == "preset:pulse-disturbance"
    assert (first["profile_id"], first["profile_version"]) == \
        (second["profile_id"], second["profile_version"])
    assert second["realtime"] is False and second["created_by"] == "operator"
    page = api.ok("GET", "/api/runs", "viewer", params={"state": "queued", "limit": 1})
    assert page["total"] >= 2 and len(page["items"]) == 1
    assert page["items"][0]["id"] == second["id"]  # newest first
    assert all(r["bench"] == "emulated"
               for r in api.ok("GET", "/api/runs", params={"bench": "emulated"})["items"])



def test_hot_reads_answer_the_bytes_fastapi_writes(api: Api) -> None:
    # These routes serialise their answers themselves (app.api.answers: one thread hop fewer);
    # each answer must be byte for byte what FastAPI writes for the route's response model.
    run_id = api.ok("POST", "/api/runs", "operator", json={"preset": "pulse-disturbance",
                                                           "hold": True})["id"]
    api.ok("POST", f"/api/runs/{run_id}/notes", "operator", json={"text": "Grüße, ≤ 200 ms"})
    reads = ((runs.router, "list_runs", "/api/runs?limit=5"),
             (runs.router, "get_run", f"/api/runs/{run_id}"),
             (library.router, "list_benches", "/api/benches"),
             (library.router, "get_bench", "/api/benches/emulated"))
    for router, name, path in reads:
        route = next(r for r in router.routes if getattr(r, "name", None) == name)
        answer = api.call("GET", path, "viewer")
        assert answer.status_code == 200, (name, answer.text)
        assert answer.headers["content-type"] == "application/json", name
        value = TypeAdapter(route.response_model).validate_json(answer.content)
        fastapi_writes = asyncio.run(serialize_response(
            field=route.response_field, response_content=value, dump_json=True))
        assert answer.content == fastapi_writes, name
    api.ok("POST", f"/api/runs/{run_id}/abort", "operator")

def varied_runs(api: Api) -> int:
    """Runs in every state with and without each optional field RunOut shows; their campaign."""
    with session_scope(make_sessionmaker(api.engine)) as session:
        user = session.scalar(select(User).where(User.name == "operator"))
        version = create_profile(session, f"run list {secrets.token_hex(3)}",
                                 preset("straight").to_dict())
        free = BenchRow(name=f"list-free-{secrets.token_hex(3)}", kind="emulated")
        waits = [BenchRow(name=f"list-{tag}-{secrets.token_hex(3)}", kind="emulated", **state)
                 for tag, state in (("paused", {"paused": True}), ("off", {"enabled": False}),
                                    ("estop", {"estop_reason": "e-stopped by ü", "paused": True,
                                               "estopped_at": utcnow()}))]
        campaign = Campaign(name="run list", created_by=user)
        # a held queued run on a free bench (not waiting), and one on each waiting bench
        runs_ = [Run(bench=free, profile_version=version, parameters={"hold": True, "a.b": 3},
                     created_by=user, campaign=campaign)]
        runs_ += [Run(bench=bench, profile_version=version, realtime=False) for bench in waits]
        for path in (["conditioning"], ["running"], ["conditioning", "interrupted"],
                     ["running", "completed"], ["running", "failed"], ["aborted"],
                     ["running", "completed"], ["running", "aborted"]):
            run = Run(bench=free, profile_version=version, created_by=user if len(runs_) % 2
                      else None, campaign=campaign if len(runs_) % 3 else None,
                      parameters={"x": [1.5, None, "ü"], "hold": False})
            session.add(run)
            session.flush()
            for state in path:
                transition(run, state, message=f"{state} ≤ 200 ms" if state != "running" else "")
                if state in ("running", "conditioning"):
                    run.record = run_record.at_start(run, {"host": "rig", "pid": len(runs_)})
            runs_.append(run)
        session.add_all(runs_)
        session.flush()
        done = [r for r in runs_ if r.state in (RunState.COMPLETED, RunState.FAILED)]
        measured = {"name": "speed", "value": 1 / 3, "unit": "m/s", "low": 0, "high": 2.5,
                    "outcome": "pass", "reason": "≤"}
        for i, (run, verdict) in enumerate(zip(done, ("pass", "fail", "not judged"),
                                               strict=True)):
            run.passed = {"pass": True, "fail": False}.get(verdict)
            run.verdict = verdict
            run.metrics = {"passed": run.passed, "sync_deviation_max": 0.1 + i, "big": 2**70,
                           "tiny": 1e-300, "nested": {"ü": [True, None, 3]},
                           **({"measurements": [measured]} if i == 0 else
                              {"measurements": []} if i == 1 else {})}
            run.notes = [None, [], [{"user": "operator", "time": utcnow().isoformat(),
                                     "text": f"n{j} ✓"} for j in range(2)]][i]
        for i, run in enumerate(runs_[4:8]):  # traces: none, ints as floats, inf, NULL times
            session.add(TraceRow(run=run, channels=["speed_l", "ü"], dtype="<f4",
                                 bucket_samples=64, fanout=16, block_buckets=64,
                                 n_samples=10 * i, t_first=None if i == 3 else 0.0 + i,
                                 t_last=[2.0, math.inf, 5.25, None][i], complete=i % 2 == 0))
        done[1].archive_path = "/archive/ü run"
        done[1].archived_at = utcnow()
        session.flush()
        return campaign.id


def test_run_list_answers_what_the_orm_and_pydantic_path_answers(api: Api) -> None:
    # list_runs and get_run read plain rows (page_query, page_item) instead of ORM objects
    # validated as RunOut: for every filter and page (every run) their bytes must be those of the
    # ORM path, as FastAPI writes RunPage (RunOut); a field dropped, renamed, reordered or typed
    # differently shows here, and so does a kept element that hides a change to its run.
    campaign_id = varied_runs(api)
    route, detail = (next(r for r in runs.router.routes if getattr(r, "name", None) == name)
                     for name in ("list_runs", "get_run"))
    sessions = make_sessionmaker(api.engine)

    def orm_path(session: Any, **filters: Any) -> bytes:
        limit, offset = filters.pop("limit", 50), filters.pop("offset", 0)
        query = select(Run)
        for name, value in filters.items():
            query = query.join(Run.bench).where(BenchRow.name == value) if name == "bench" \
                else query.where(getattr(Run, name) == value)
        total = session.scalar(select(func.count()).select_from(query.subquery()))
        page = session.scalars(query.order_by(Run.id.desc()).limit(limit).offset(offset)
                               .options(*runs.RUN_OUT_LOADS))
        value = RunPage(total=total, items=[runs.run_out(session, r) for r in page])
        return asyncio.run(serialize_response(field=route.response_field, response_content=value,
                                              dump_json=True))

    with sessions() as session:
        free = session.scalar(select(BenchRow.name).where(BenchRow.name.like("list-free-%"))
                              .order_by(BenchRow.id.desc()))
    cases = [{"limit": 1000}, {"limit": 3}, {"limit": 4, "offset": 2}, {"offset": 10**6},
             {"bench": free}, {"bench": free, "state": RunState.COMPLETED, "limit": 1},
             {"campaign_id": campaign_id}, {"campaign_id": 10**6}, {"bench": "no such"}]
    cases += [{"state": state} for state in RunState]
    cases += [{"verdict": verdict} for verdict in ("pass", "fail", "not judged")]
    seen: set[str] = set()

    def compare() -> None:
        for filters in cases:
            with sessions() as session:
                answer = runs.list_runs(user=None, session=session, **{
                    "state": None, "bench": None, "campaign_id": None, "verdict": None,
                    "limit": 50, "offset": 0, **filters})
                assert answer.body == orm_path(session, **filters), filters
            for item in json.loads(answer.body)["items"]:
                seen.update(k for k, v in item.items() if v not in (None, [], {}))
                seen.update((f"{item['state']}", f"waiting {item['waiting']}"))
        with sessions() as session:  # a run: the list's element, as FastAPI writes RunOut
            for run in session.scalars(select(Run).options(*runs.RUN_OUT_LOADS)):
                assert runs.get_run(run.id, None, session).body == asyncio.run(serialize_response(
                    field=detail.response_field, response_content=runs.run_out(session, run),
                    dump_json=True)), run.id

    compare()
    compare()  # the elements kept from the first time
    # what can still change a finished run's element, through the API or behind its back: the
    # kept elements must not hide it (they are kept by the whole row they were made of)
    with session_scope(sessions) as session:
        page = session.scalars(select(Run).join(Run.bench).where(BenchRow.name == free)
                               .order_by(Run.id.desc())).all()
        finished = [r for r in page if r.state in FINAL_STATES]
        finished[0].archive_path, finished[0].archived_at = "/elsewhere", utcnow()
        finished[1].profile_version.profile.name += " renamed"
        session.get(BenchRow, page[0].bench_id).paused = True  # the held run now waits
        note_to = finished[2].id
    api.ok("POST", f"/api/runs/{note_to}/notes", "operator", json={"text": "later ✓"})
    with sessions() as session:
        changed = runs.list_runs(user=None, session=session, state=None, bench=free,
                                 campaign_id=None, verdict=None, limit=50, offset=0).body
    compare()
    assert b"/elsewhere" in changed and b" renamed" in changed and b"later \xe2\x9c\x93" in changed
    assert b'"waiting":"bench paused"' in changed
    # -0.0 == 0.0, the only change to a row (the ORM would write none; SQLite drops the sign)
    with session_scope(sessions) as session:
        session.execute(update(TraceRow).where(TraceRow.t_first == 0.0).values(t_first=-0.0))
    compare()
    # the runs covered every state, every waiting reason and every optional field
    assert seen >= {*RunState, *RunOut.model_fields, "waiting bench paused",
                    "waiting bench disabled", "waiting bench e-stopped", "waiting None"}
    http = api.ok("GET", "/api/runs", "viewer", params={"campaign_id": campaign_id})
    assert http["total"] >= 1 and {r["campaign_id"] for r in http["items"]} == {campaign_id}


# --- campaigns ------------------------------------------------------------------------------------


def test_sweep_points_are_the_cartesian_product() -> None:
    points = sweep_points({"a.b": [1, 2], "c": [True, False, None]})
    assert len(points) == 6
    assert points[:3] == [{"a.b": 1, "c": True}, {"a.b": 1, "c": False}, {"a.b": 1, "c": None}]
    assert sweep_points({}) == [{}]
    with pytest.raises(SweepError, match="non-empty list"):
        sweep_points({"a": []})
    with pytest.raises(SweepError, match=f"at most {MAX_RUNS}"):
        sweep_points({"a": list(range(100)), "b": list(range(11))})


def test_set_path_names_what_is_missing() -> None:
    spec = {"vehicle": {"mass": 1.0}, "segments": [{"speed": 1.0}]}
    set_path(spec, "segments.0.speed", 3.0)
    set_path(spec, "vehicle.mass", 2.0)
    assert spec == {"vehicle": {"mass": 2.0}, "segments": [{"speed": 3.0}]}
    with pytest.raises(SweepError, match="vehicle has no field 'mas'"):
        set_path(spec, "vehicle.mas", 1)
    with pytest.raises(SweepError, match="segments is a list of 1: '3' is not an index"):
        set_path(spec, "segments.3.speed", 1)
    with pytest.raises(SweepError, match="vehicle.mass is a value"):
        set_path(spec, "vehicle.mass.x", 1)


def test_point_profiles_are_validated() -> None:
    base = preset("straight")
    profiles = point_profiles(base, [{"control.cross_coupling": False,
                                      "segments.1.speed": 3.0}])
    assert profiles[0].control.cross_coupling is False
    assert profiles[0].segments[1].speed == 3.0
    with pytest.raises(SweepError, match=r"point 1 \(vehicle.mass=-1\).*greater than or equal"):
        point_profiles(base, [{"vehicle.mass": 30000.0}, {"vehicle.mass": -1}])


def test_campaign_queues_one_run_per_point(api: Api) -> None:
    pid = api.ok("POST", "/api/profiles", "operator", json={"spec": short_spec("sweep")})["id"]
    campaign = api.ok("POST", "/api/campaigns", "operator", json={
        "name": "ccc", "profile_id": pid, "hold": True, "realtime": False,
        "sweep": {"control.cross_coupling": [True, False], "segments.1.speed": [2.0, 3.0]}})
    runs = campaign["runs"]
    assert [r["parameters"] for r in runs] == [
        {"control.cross_coupling": True, "segments.1.speed": 2.0},
        {"control.cross_coupling": True, "segments.1.speed": 3.0},
        {"control.cross_coupling": False, "segments.1.speed": 2.0},
        {"control.cross_coupling": False, "segments.1.speed": 3.0},
    ]
    assert campaign["states"] == {"queued": 4} and campaign["done"] is False
    assert all(r["campaign_id"] == campaign["id"] and r["hold"] for r in runs)
    # each point ran as its own profile version; the base content is version 1 again
    assert [r["profile_version"] for r in runs] == [1, 2, 3, 4]
    spec = api.ok("GET", f"/api/profiles/{pid}/versions/4")["spec"]
    assert spec["control"]["cross_coupling"] is False and spec["segments"][1]["speed"] == 3.0
    assert api.ok("GET", f"/api/campaigns/{campaign['id']}", "viewer")["name"] == "ccc"
    assert api.ok("GET", "/api/runs", params={"campaign_id": campaign["id"]})["total"] == 4
    for run in runs:
        api.ok("POST", f"/api/runs/{run['id']}/abort", "operator")
    assert api.ok("GET", f"/api/campaigns/{campaign['id']}")["done"] is True


def test_campaign_refusals(api: Api) -> None:
    body = {"name": "bad", "preset": "straight"}
    api.refused("POST", "/api/campaigns", 422, "vehicle has no field 'mas'", role="operator",
                loc=("body", "sweep", "vehicle.mas"), json={**body, "sweep": {"vehicle.mas": [1]}})
    api.refused("POST", "/api/campaigns", 422, "makes an invalid profile", role="operator",
                loc=("body", "sweep", "vehicle.mass"),
                json={**body, "sweep": {"vehicle.mass": [30000.0, -1]}})
    api.refused("POST", "/api/campaigns", 422, "non-empty list", role="operator",
                json={**body, "sweep": {"vehicle.mass": []}})
    api.refused("POST", "/api/campaigns", 422, f"at most {MAX_RUNS}", role="operator",
                json={**body, "sweep": {"seed": list(range(1001))}})
    api.refused("POST", "/api/campaigns", 422, "valid list", role="operator",
                loc=("body", "sweep", "seed"), json={**body, "sweep": {"seed": 3}})
    api.refused("POST", "/api/campaigns", 404, "bench 'x' not found", role="operator",
                json={**body, "bench": "x"})
    api.refused("GET", "/api/campaigns/999999", 404, "campaign 999999 not found")


# --- traces and exports ---------------------------------------------------------------------------


def test_trace_query(api: Api) -> None:
    run_id = finished_run_with_trace(api, seconds=5.0)
    run = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    assert run["trace"]["n_samples"] == 5000 and run["trace"]["complete"]
    assert api.ok("GET", f"/api/runs/{run_id}/metrics")["metrics"]["passed"] is True
    down = api.ok("GET", f"/api/runs/{run_id}/trace", "viewer",
                  params={"channels": "speed_l,speed_r", "points": 200})
    assert down["downsampled"] and set(down["channels"]) == {"speed_l", "speed_r"}
    assert len(down["time"]) <= 200 and down["units"]["speed_l"] == "rad/s"
    assert max(down["channels"]["speed_l"]) == pytest.approx(1e4)  # the spike survives
    raw = api.ok("GET", f"/api/runs/{run_id}/trace",
                 params={"channels": "sync_error", "start": 1.0, "end": 1.2})
    assert not raw["downsampled"]
    np.testing.assert_allclose(raw["time"], np.arange(1000, 1201) / 1000)
    index = TRACE_CHANNELS.index("sync_error")
    np.testing.assert_allclose(raw["channels"]["sync_error"],
                               np.sin(np.array(raw["time"]) * (index + 1)), atol=1e-6)
    everything = api.ok("GET", f"/api/runs/{run_id}/trace", params={"points": 100})
    assert set(everything["channels"]) == set(TRACE_CHANNELS)


def test_trace_answers_stay_current(api: Api) -> None:
    """Answers are kept by the trace's committed sample count (app.api.answer_cache): a
    growing trace answers its new samples after each flush, the same samples the same bytes,
    and a kept answer never outlives the archiving of its run."""
    body = {"preset": "straight", "hold": True}
    run_id = api.ok("POST", "/api/runs", "operator", json=body)["id"]
    sessions = make_sessionmaker(api.engine)
    with session_scope(sessions) as session:
        transition(session.get(Run, run_id), "running")
    t = np.arange(2000) / 1000.0
    path, query = f"/api/runs/{run_id}/trace", {"channels": "speed_l", "points": 100}
    with TraceWriter(api.engine, run_id, TRACE_CHANNELS) as writer:
        writer.append(t[:1000], {name: np.full(1000, 1.0) for name in TRACE_CHANNELS})
        writer.flush()
        first = api.ok("GET", path, params=query)
        hits = api.app.state.trace_answers.hits
        assert api.ok("GET", path, params=query) == first  # no flush between: kept
        assert api.app.state.trace_answers.hits == hits + 1
        writer.append(t[1000:], {name: np.full(1000, 2.0) for name in TRACE_CHANNELS})
        writer.flush()
        second = api.ok("GET", path, params=query)
    assert first["n_samples"] == 1000 and max(first["channels"]["speed_l"]) == 1.0
    assert second["n_samples"] == 2000 and max(second["channels"]["speed_l"]) == 2.0
    with session_scope(sessions) as session:
        transition(session.get(Run, run_id), "completed")
    kept = api.call("GET", path, "viewer", params=query)
    again = api.call("GET", path, "viewer", params=query)
    assert kept.status_code == again.status_code == 200 and kept.content == again.content
    assert json.loads(kept.content)["n_samples"] == 2000
    with session_scope(sessions) as session:  # what `trackbench runs archive` does
        prune_trace(session, run_id)
        run = session.get(Run, run_id)
        run.archive_path, run.archived_at = "/archive/here", utcnow()
    api.refused("GET", path, 410, "is archived", params=query)


def test_trace_refusals(api: Api) -> None:
    run_id = finished_run_with_trace(api, seconds=1.0)
    path = f"/api/runs/{run_id}/trace"
    api.refused("GET", path, 422, "after the end of the trace", loc=("query", "start"),
                params={"start": 50.0})
    api.refused("GET", path, 422, "before the start of the trace", loc=("query", "end"),
                params={"end": -1.0})
    api.refused("GET", path, 422, "is after end", loc=("query", "start"),
                params={"start": 0.8, "end": 0.2})
    api.refused("GET", path, 422, "unknown channel(s) 'warp'", loc=("query", "channels"),
                params={"channels": "speed_l,warp"})
    api.refused("GET", path, 422, "at least one channel", params={"channels": ","})
    api.refused("GET", path, 422, "greater than or equal to 2", loc=("query", "points"),
                params={"points": 1})
    api.refused("GET", path, 422, "finite number", loc=("query", "start"),
                params={"start": "nan"})
    api.refused("GET", "/api/runs/999999/trace", 404, "run 999999 not found")
    queued = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    api.refused("GET", f"/api/runs/{queued['id']}/trace", 409, "has no trace yet")
    api.refused("GET", f"/api/runs/{queued['id']}/export", 409, "has no trace yet",
                params={"format": "csv"})
    api.refused("GET", f"/api/runs/{run_id}/export", 422, "'csv', 'parquet', 'mat' or 'mf4'",
                loc=("query", "format"), params={"format": "xls"})


def test_exports_read_back(api: Api, tmp_path: Any) -> None:
    from asammdf import MDF

    run_id = finished_run_with_trace(api, seconds=2.0)
    stored = read_full_trace(api.engine, run_id)
    files = {}
    for fmt in ("csv", "parquet", "mat", "mf4"):
        answer = api.call("GET", f"/api/runs/{run_id}/export", "viewer", params={"format": fmt})
        assert answer.status_code == 200, answer.text
        assert f'filename="run-{run_id}.{fmt}"' in answer.headers["content-disposition"]
        files[fmt] = tmp_path / f"run.{fmt}"
        files[fmt].write_bytes(answer.content)

    detail = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    record = detail["record"]
    assert record["worker"] == {"host": "rig-pc", "pid": 4242}
    assert record["started_at"] == detail["started_at"].replace("Z", "+00:00")
    lines = files["csv"].read_text().splitlines()
    comments = [line for line in lines if line.startswith("# ")]
    assert "# record.worker.host: rig-pc" in comments
    assert f"# record.profile.spec_sha256: {record['profile']['spec_sha256']}" in comments
    csv = np.loadtxt(io.StringIO(files["csv"].read_text()), delimiter=",",
                     skiprows=len(comments) + 1)
    header = lines[len(comments)].split(",")
    assert header[0] == "time [s]" and "target_speed_l [rad/s]" in header and len(csv) == 2000
    assert len(header) == 1 + len(TRACE_CHANNELS)
    assert "chamber_temperature [°C]" in header and "chamber_state [1]" in header
    np.testing.assert_allclose(csv[:, header.index("chamber_humidity [%]")],
                               stored.channels["chamber_humidity"], rtol=1e-6)
    np.testing.assert_allclose(csv[:, header.index("speed_l [rad/s]")],
                               stored.channels["speed_l"], rtol=1e-6)

    table = pq.read_table(files["parquet"])
    np.testing.assert_array_equal(table.column("time").to_numpy(), stored.time)
    np.testing.assert_array_equal(table.column("torque_r").to_numpy(), stored.channels["torque_r"])
    assert table.schema.field("torque_r").metadata[b"unit"] == "N·m".encode()
    assert table.schema.field("chamber_temperature").metadata[b"unit"] == "°C".encode()

    mat = scipy.io.loadmat(files["mat"], squeeze_me=True)
    np.testing.assert_array_equal(mat["time"], stored.time)
    np.testing.assert_array_equal(mat["speed_r"], stored.channels["speed_r"])
    assert str(mat["units"]["speed_r"]) == "rad/s"
    assert json.loads(str(mat["run"]["record"]))["seed"] == record["seed"]
    parquet_meta = json.loads(table.schema.metadata[b"trackbench"])
    assert parquet_meta["record"] == record

    with MDF(files["mf4"]) as mdf:
        signal = mdf.get("sync_error")
        np.testing.assert_array_equal(signal.samples, stored.channels["sync_error"])
        np.testing.assert_allclose(signal.timestamps, stored.time)
        assert signal.unit == "rad/s"
        assert mdf.get("chamber_temperature").unit == "°C"
        assert json.loads(mdf.header.description)["record"] == record
        started = datetime.fromisoformat(record["started_at"])
        assert mdf.header.start_time.timestamp() == pytest.approx(started.timestamp(), abs=1e-6)



def test_mat_units_are_ascii_and_whole_in_every_reader(api: Api, tmp_path: Any) -> None:
    """Octave reads a .mat string's UTF-8 bytes as characters and cut "N·m" to "N·": the
    units are spelt in ASCII (N*m, kg*m^2), so scipy and Octave read them whole."""
    run_id = finished_run_with_trace(api, seconds=0.5)
    path = tmp_path / "run.mat"
    path.write_bytes(api.call("GET", f"/api/runs/{run_id}/export", "viewer",
                              params={"format": "mat"}).content)
    units = scipy.io.loadmat(path, squeeze_me=True)["units"]
    read = {name: str(units[name]) for name in units.dtype.names}
    assert read == {name: ascii_text(CHANNEL_UNITS[name]) for name in ["time", *TRACE_CHANNELS]}
    assert read["torque_r"] == "N*m" and read["inertia_l"] == "kg*m^2"
    assert read["speed_l"] == "rad/s" and all(text.isascii() for text in read.values())
    octave = shutil.which("octave-cli")
    if octave is None:
        return  # Octave is optional (Debian's octave package): scipy has read them
    script = (f"s = load('{path}'); names = fieldnames(s.units);"
              "for i = 1:numel(names) printf('%s=%s\\n', names{i}, s.units.(names{i})); end")
    output = subprocess.run([octave, "--no-gui", "--quiet", "--eval", script], check=True,
                            capture_output=True, text=True, timeout=120).stdout
    assert dict(line.split("=", 1) for line in output.splitlines() if "=" in line) == read


def test_ascii_text_spells_units_and_escapes_the_rest() -> None:
    assert [ascii_text(u) for u in ("N·m", "kg·m²", "°C", "m³", "µs", "1/m")] == \
        ["N*m", "kg*m^2", "degC", "m^3", "us", "1/m"]
    assert ascii_text("Prüfung") == "Pr\\xfcfung"

# --- reports and notes ----------------------------------------------------------------------------


def test_run_report_html_and_pdf_with_notes_and_refusals(api: Api) -> None:
    from pypdf import PdfReader

    run_id = finished_run_with_trace(api, seconds=2.0)
    measurements = [
        {"name": "sync_deviation_max", "value": 0.1, "unit": "rad/s", "low": None, "high": 0.5,
         "outcome": "pass", "reason": None},
        {"name": "torque_error_table1.left", "value": 14.3, "unit": "%", "low": None,
         "high": 2.5, "outcome": "not judged", "reason": "signal too small to judge"},
    ]
    with session_scope(make_sessionmaker(api.engine)) as session:
        session.get(Run, run_id).metrics = {"passed": True, "measurements": measurements}
    answer = api.call("POST", f"/api/runs/{run_id}/notes", "operator",
                      json={"text": "chamber at 23 °C"})
    assert answer.status_code == 201  # a note is created
    noted = answer.json()
    assert [(n["user"], n["text"]) for n in noted["notes"]] == [("operator", "chamber at 23 °C")]
    detail = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    assert detail["verdict"] == "pass" and detail["measurements"] == measurements
    passing = api.ok("GET", "/api/runs", "viewer", params={"verdict": "pass"})["items"]
    assert run_id in {r["id"] for r in passing} and {r["verdict"] for r in passing} == {"pass"}
    failing = api.ok("GET", "/api/runs", "viewer", params={"verdict": "fail"})["items"]
    assert run_id not in {r["id"] for r in failing}

    page = api.call("GET", f"/api/runs/{run_id}/report", "viewer", params={"format": "html"})
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "Verdict: PASS" in page.text and "chamber at 23 °C" in page.text
    # 6 plots: the synthetic trace fills every channel, the chamber's too (a chamber plot)
    assert page.text.count("data:image/png;base64,") == 6 and "http://" not in page.text
    pdf = api.call("GET", f"/api/runs/{run_id}/report", "viewer", params={"format": "pdf"})
    assert pdf.headers["content-type"] == "application/pdf"
    text = " ".join(p.extract_text() for p in PdfReader(io.BytesIO(pdf.content)).pages)
    assert "VERDICT: PASS" in text and "rig-pc" in text
    for m in measurements:
        assert m["name"] in text

    queued = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    api.refused("GET", f"/api/runs/{queued['id']}/report", 409, "its report comes when it has "
                "ended")
    api.refused("GET", "/api/runs/999999/report", 404, "run 999999 not found")
    api.refused("GET", f"/api/runs/{run_id}/report", 422, "'html' or 'pdf'",
                loc=("query", "format"), params={"format": "doc"})
    api.refused("POST", f"/api/runs/{run_id}/notes", 422, "at least 1 character",
                loc=("body", "text"), role="operator", json={"text": ""})


def test_campaign_report_puts_measurements_beside_the_swept_parameters(api: Api) -> None:
    from pypdf import PdfReader

    campaign = api.ok("POST", "/api/campaigns", "operator", json={
        "name": "masses", "preset": "straight", "hold": True, "realtime": False,
        "sweep": {"vehicle.mass": [30000.0, 38000.0]}})
    sessions = make_sessionmaker(api.engine)
    for run, sync in zip(campaign["runs"], (0.1, 0.7), strict=True):
        with session_scope(sessions) as session:
            stored = session.get(Run, run["id"])
            stored.metrics = {"measurements": [
                {"name": "sync_deviation_max", "value": sync, "unit": "rad/s", "low": None,
                 "high": 0.5, "outcome": "pass" if sync < 0.5 else "fail", "reason": None}]}
            stored.verdict = "pass" if sync < 0.5 else "fail"
    page = api.call("GET", f"/api/campaigns/{campaign['id']}/report", "viewer")
    assert page.status_code == 200
    assert "vehicle.mass" in page.text and "sync_deviation_max" in page.text
    assert "0.7 FAIL" in page.text and "1 pass, 1 fail" in page.text
    assert page.text.count("data:image/png;base64,") == 1  # one parameter swept
    pdf = api.call("GET", f"/api/campaigns/{campaign['id']}/report", "viewer",
                   params={"format": "pdf"})
    text = " ".join(p.extract_text() for p in PdfReader(io.BytesIO(pdf.content)).pages)
    assert "masses" in text and "38000" in text
    api.refused("GET", "/api/campaigns/999999/report", 404, "campaign 999999 not found")

"""The console's own endpoints (/api/console/...) and static files, on a real uvicorn server
(in a thread, no bench worker: runs stay queued and their traces are written here)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from app.scheduler import TRACE_CHANNELS
from app.server import ServerThread, create_app
from app.storage import (
    Run,
    TraceWriter,
    create_user,
    make_engine,
    make_sessionmaker,
    session_scope,
    transition,
    upgrade,
)
from core.profiles import preset
from core.safety import SafetyLimits

pytestmark = pytest.mark.integration

RADIUS = preset("straight").vehicle.sprocket_radius


class Lab:
    def __init__(self, http: httpx.Client, engine: Any) -> None:
        self.http, self.engine = http, engine

    def run_with_trace(self, seconds: float, values: dict[str, float]) -> int:
        """A run of a 4 s profile (stable phase 2–4 s) with a constant trace of ``seconds``."""
        spec = preset("straight").to_dict()
        spec.update(name=f"table {seconds} {len(values)}", duration=4.0,
                    stable_phase={"start": 2.0, "end": 4.0},
                    segments=[{"start": 0.0, "end": 4.0, "speed": 3.0}])
        profile = self.http.post("/api/profiles", json={"spec": spec})
        if profile.status_code == 422:  # same spec stored by an earlier test
            profile = self.http.get("/api/profiles", params={"name": spec["name"]}).json()[0]
        else:
            profile = profile.json()
        run = self.http.post("/api/runs", json={"profile_id": profile["id"], "hold": True}).json()
        sessions = make_sessionmaker(self.engine)
        with session_scope(sessions) as session:
            transition(session.get(Run, run["id"]), "running")
        t = np.arange(int(seconds * 1000)) / 1000.0
        with TraceWriter(self.engine, run["id"], TRACE_CHANNELS) as writer:
            writer.append(t, {name: np.full(t.size, values.get(name, 0.0))
                              for name in TRACE_CHANNELS})
        with session_scope(sessions) as session:
            transition(session.get(Run, run["id"]), "completed")
        return run["id"]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    url = f"sqlite:///{tmp_path_factory.mktemp('console-api')}/lab.db"
    upgrade(url)
    engine = make_engine(url)
    with session_scope(make_sessionmaker(engine)) as session:
        create_user(session, "otto", "operator", "operator password")
    with ServerThread(create_app(url, spawn_local_workers=False)) as server:
        http = httpx.Client(base_url=server.url, timeout=30)
        token = http.post("/api/auth/token", data={"username": "otto",
                                                   "password": "operator password"}).json()
        http.headers["Authorization"] = f"Bearer {token['access_token']}"
        yield Lab(http, engine)
        http.close()
    engine.dispose()


def test_the_console_is_served(lab: Lab) -> None:
    http = lab.http
    root = http.get("/", follow_redirects=False)
    assert root.status_code in (302, 307) and root.headers["location"] == "/console/"
    page = http.get("/console/")
    assert page.status_code == 200 and "E-STOP" in page.text and "importmap" in page.text
    script = http.get("/console/js/main.js")
    assert script.status_code == 200 and "javascript" in script.headers["content-type"]
    uplot = http.get("/console/vendor/uplot/uPlot.esm.js")
    assert uplot.status_code == 200 and "export { uPlot as default }" in uplot.text
    assert http.get("/console/../pyproject.toml").status_code == 404
    assert http.get("/console/package.json").status_code == 404  # only web/public is served


def test_config_gives_the_limits_units_and_clock(lab: Lab) -> None:
    config = lab.http.get("/api/console/config").json()
    limits = SafetyLimits()
    assert config["safety_limits"] == {"max_speed": limits.max_speed,
                                       "max_torque": limits.max_torque,
                                       "max_sync_error": limits.max_sync_error}
    assert config["units"]["speed_l"] == "rad/s" and config["units"]["inertia_l"] == "kg·m²"
    assert config["server_time"] > 1.7e9
    assert lab.http.get("/api/console/config", headers={"Authorization": ""}).status_code == 401


def test_table1_compares_theoretical_and_measured(lab: Lab) -> None:
    run_id = lab.run_with_trace(4.0, {
        "speed_l": 9.9, "target_speed_l": 10.0, "speed_r": 12.12, "target_speed_r": 12.0,
        "torque_l": 9430.0, "road_load_l": 9220.0, "torque_r": 13290.0, "road_load_r": 13170.0})
    table = lab.http.get(f"/api/console/runs/{run_id}/table").json()
    assert table["start"] == pytest.approx(2.0) and table["end"] == pytest.approx(3.999)
    assert table["samples"] == 2000 and table["sprocket_radius"] == RADIUS
    left, right = table["rows"]
    assert (left["side"], right["side"]) == ("left", "right")
    assert left["theoretical_speed_kmh"] == pytest.approx(10.0 * RADIUS * 3.6, rel=1e-6)
    assert left["measured_speed_kmh"] == pytest.approx(9.9 * RADIUS * 3.6, rel=1e-6)
    assert left["speed_error_pct"] == pytest.approx(1.0, rel=1e-5)
    assert right["speed_error_pct"] == pytest.approx(1.0, rel=1e-4)
    assert left["theoretical_torque_knm"] == pytest.approx(9.22, rel=1e-6)
    assert left["torque_error_pct"] == pytest.approx(210 / 9220 * 100, rel=1e-5)  # Table 1: 2.25
    assert right["measured_torque_knm"] == pytest.approx(13.29, rel=1e-6)


def test_table1_refuses_a_run_that_did_not_reach_its_stable_phase(lab: Lab) -> None:
    run_id = lab.run_with_trace(1.0, {"speed_l": 1.0})
    answer = lab.http.get(f"/api/console/runs/{run_id}/table")
    assert answer.status_code == 409 and "stable phase (2 to 4 s) was not reached" in \
        answer.json()["detail"]
    held = lab.http.post("/api/runs", json={"preset": "straight", "hold": True}).json()
    answer = lab.http.get(f"/api/console/runs/{held['id']}/table")
    assert answer.status_code == 409 and "no trace" in answer.json()["detail"]
    assert lab.http.get("/api/console/runs/999999/table").status_code == 404


def test_view3d_shows_a_run_on_its_own_port(lab: Lab, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRACKBENCH_VIEW3D_PORT", "0")  # any free port
    assert lab.http.get("/api/console/view3d").json() == {"port": None, "run_id": None}
    assert lab.http.post("/api/console/view3d", json={"run_id": 999999}).status_code == 404
    assert lab.http.get("/api/console/view3d").json()["port"] is None  # nothing started
    bad = lab.http.post("/api/console/view3d", json={"run_id": True})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "run_id"]
    run_id = lab.run_with_trace(3.0, {"vehicle_speed": 3.0, "curvature": 0.02, "slope": 0.1})
    shown = lab.http.post("/api/console/view3d", json={"run_id": run_id}).json()
    assert shown["run_id"] == run_id and shown["port"] > 0
    viewer = httpx.get(f"http://127.0.0.1:{shown['port']}/", timeout=10)
    assert viewer.status_code == 200 and "<html" in viewer.text.lower()
    assert lab.http.get("/api/console/view3d").json() == shown

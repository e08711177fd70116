"""End to end: `trackbench serve` in a subprocess on 127.0.0.1, one emulated bench (a real
worker process), a fresh database, and real HTTP (httpx) and WebSocket (websockets) clients,
as an operator's day looks: profiles, runs queued, watched live, aborted, read back and
exported; the server killed mid-run and started again; every refusal leaves the database as it
was. Every test on SQLite and on PostgreSQL (one server per backend): each one stores or reads
back through the server, and the module is short.
"""

from __future__ import annotations

import io
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.io
import yaml
from sqlalchemy import Engine, func, select

from app.client import ApiError, Client
from app.scheduler import TRACE_CHANNELS
from app.storage import Base, make_engine
from core.profiles import preset
from tests.conftest import BACKENDS, Databases
from tests.helpers import eventually
from tests.server_process import Server

pytestmark = pytest.mark.integration

PASSWORDS = {"vera": "viewer password", "otto": "operator password"}


def spec(name: str, duration: float, speed: float = 2.0) -> dict[str, Any]:
    """A short straight run; limits off but a loose sync limit, so that a run that completes
    passes (with nothing judged its verdict would be "not judged")."""
    data = preset("straight").to_dict()
    half = duration / 2
    data.update(name=name, duration=duration, stable_phase=None,
                limits={**{key: None for key in data["limits"] if key.startswith("max_")},
                        "max_sync_error": 5.0},
                segments=[{"start": 0.0, "end": half, "speed": speed},
                          {"start": half, "end": duration, "speed": speed}])
    return data


def row_counts(engine: Engine) -> dict[str, int]:
    with engine.connect() as conn:
        return {t.name: conn.scalar(select(func.count()).select_from(t))
                for t in Base.metadata.sorted_tables}


def alive(pid: int) -> bool:
    """True for a running process (not a zombie waiting for a parent that is gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


class Lab:
    def __init__(self, server: Server, engine: Engine, admin: Client) -> None:
        self.server, self.engine, self.admin = server, engine, admin

    def client(self, user: str) -> Client:
        return Client.login(self.server.url, user, PASSWORDS[user])

    def quiet(self) -> None:
        """Wait until no run is active (so row counts only change by what a test does)."""
        eventually(lambda: self.admin.bench("emulated")["status"]["state"] == "idle",
                   interval=0.1, message="the bench did not become idle")

    def unchanged(self, call: Any, status: int, match: str) -> Any:
        """Run ``call`` (which must raise ApiError ``status`` mentioning ``match``) and check
        that no table changed."""
        self.quiet()
        before = row_counts(self.engine)
        with pytest.raises(ApiError) as refused:
            call()
        assert refused.value.status_code == status, refused.value
        assert match in str(refused.value), refused.value
        assert row_counts(self.engine) == before
        return refused.value


@pytest.fixture(scope="module", params=BACKENDS)
def lab_database(request: pytest.FixtureRequest, databases: Databases) -> Iterator[str]:
    """One fresh migrated database per backend for this module's server."""
    with databases.new(request.param) as url:
        yield url


@pytest.fixture(scope="module")
def lab(lab_database: str) -> Iterator[Lab]:
    database = lab_database
    server = Server(database).start()
    try:
        printed = re.search(r"created the user 'admin' with the password (\S+)",
                            "".join(server.output))
        assert printed, "".join(server.output)
        admin = Client.login(server.url, "admin", printed.group(1))
        admin.post("/users", {"name": "vera", "role": "viewer", "password": PASSWORDS["vera"]})
        admin.post("/users", {"name": "otto", "role": "operator",
                              "password": PASSWORDS["otto"]})
        engine = make_engine(database)
        assert row_counts(engine)["users"] == 3  # the server's database is the one we read
        yield Lab(server, engine, admin)
        engine.dispose()
    finally:
        server.stop()


def live_until_frame(client: Client, run_id: int) -> list[dict]:
    """Watch a run until its first frame from the running loop (not history)."""

    async def watch() -> list[dict]:
        seen = []
        async for message in client.live(run_id):
            seen.append(message)
            if message["type"] == "frame" and not message.get("history"):
                return seen
        return seen

    import asyncio

    return asyncio.run(asyncio.wait_for(watch(), 30))


def test_an_operators_session(lab: Lab, tmp_path: Path) -> None:
    otto = lab.client("otto")
    profile = otto.create_profile(spec("e2e short", 3.0))
    long = otto.create_profile(spec("e2e long", 30.0))
    first = otto.create_run(profile_id=profile["id"], realtime=True)
    second = otto.create_run(profile_id=long["id"], realtime=True)
    assert (first["state"], second["state"]) in (("queued", "queued"), ("running", "queued"))

    # the first run, live: a hello, frames at the requested rate, the end
    messages = lab.client("vera").watch(first["id"], rate=100, timeout=30)
    assert messages[0]["type"] == "hello" and messages[0]["run_id"] == first["id"]
    assert messages[-1] == {**messages[-1], "type": "end", "state": "completed"}
    frames = [m for m in messages if m["type"] == "frame"]
    times = np.concatenate([m["time"] for m in frames])
    assert np.all(np.diff(times) > 0) and times[-1] > 2.9
    np.testing.assert_allclose(np.diff(times), 0.01, atol=1e-9)  # 1 kHz decimated to 100 Hz
    assert list(frames[0]["channels"]) == list(TRACE_CHANNELS)
    assert any(m["type"] == "event" and "cross-coupling" in m["message"] for m in messages)

    # the second started by itself; abort it once frames flow
    seen = live_until_frame(otto, second["id"])
    assert any(m["type"] == "frame" for m in seen)
    otto.abort_run(second["id"])
    aborted = otto.wait_run(second["id"], timeout=20)
    assert aborted["state"] == "aborted"
    assert aborted["trace"]["n_samples"] > 0  # its data is kept
    actions = otto.events(second["id"], kind="operator_action")
    assert actions and actions[0]["user"] == "otto"

    # metrics and a downsampled trace of the first
    done = otto.run(first["id"])
    assert done["passed"] is True and done["trace"]["n_samples"] == 3000
    metrics = otto.metrics(first["id"])["metrics"]
    assert metrics["status"] == "completed" and metrics["sync_deviation_max"] < 0.5
    assert metrics["wall_time_s"] > 2.9 and metrics["lateness_p99"] is not None  # real time
    trace = otto.trace(first["id"], channels=["speed_l", "speed_r"], points=100)
    assert trace["downsampled"] and len(trace["time"]) <= 100
    assert trace["channels"]["speed_l"].max() > 6.0  # 2 m/s on a 0.286 m sprocket: 7 rad/s
    window = otto.trace(first["id"], channels=["speed_l"], start=1.0, end=1.05)
    assert not window["downsampled"] and len(window["time"]) == 51

    # every export format, read back
    stored = {}
    for fmt in ("csv", "parquet", "mat", "mf4"):
        path = otto.export(first["id"], fmt, tmp_path / f"run.{fmt}")
        assert path.stat().st_size > 0
        stored[fmt] = read_export(path)
    for fmt, (t, speed) in stored.items():
        assert len(t) == 3000, fmt
        np.testing.assert_allclose(t, stored["parquet"][0], atol=1e-9, err_msg=fmt)
        np.testing.assert_allclose(speed, stored["parquet"][1], rtol=1e-6, err_msg=fmt)
    inside = (stored["mat"][0] >= 1.0) & (stored["mat"][0] <= 1.05)
    np.testing.assert_allclose(stored["mat"][1][inside], window["channels"]["speed_l"])


def read_export(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(time, speed_l) from an exported file."""
    fmt = path.suffix[1:]
    if fmt == "csv":
        lines = path.read_text().splitlines()
        comments = sum(line.startswith("# ") for line in lines)  # the run record heads the file
        assert lines[0].startswith("# run_id: ") and comments > 10
        header = lines[comments].split(",")
        table = np.loadtxt(path, delimiter=",", skiprows=comments + 1)
        return table[:, 0], table[:, header.index("speed_l [rad/s]")]
    if fmt == "parquet":
        table = pq.read_table(path)
        return table.column("time").to_numpy(), table.column("speed_l").to_numpy()
    if fmt == "mat":
        mat = scipy.io.loadmat(path, squeeze_me=True)
        return mat["time"], mat["speed_l"]
    from asammdf import MDF

    with MDF(path) as mdf:
        signal = mdf.get("speed_l")
        return signal.timestamps, signal.samples


def test_busy_and_unknown_benches(lab: Lab) -> None:
    otto = lab.client("otto")
    long = otto.create_profile(spec("e2e busy", 30.0))
    held = otto.create_run(profile_id=long["id"], hold=True)
    lab.unchanged(lambda: otto.create_run("straight", bench="nowhere"), 404,
                  "bench 'nowhere' not found")
    running = otto.create_run(profile_id=long["id"])
    live_until_frame(otto, running["id"])
    before = row_counts(lab.engine)
    with pytest.raises(ApiError) as busy:
        otto.start_run(held["id"])
    assert busy.value.status_code == 409
    assert f"bench emulated is running run {running['id']}" in str(busy.value)
    otto.abort_run(running["id"])
    otto.wait_run(running["id"], timeout=20)
    assert row_counts(lab.engine)["runs"] == before["runs"]
    otto.start_run(held["id"])  # free now
    live_until_frame(otto, held["id"])
    otto.abort_run(held["id"])
    assert otto.wait_run(held["id"], timeout=20)["state"] == "aborted"


def test_bad_input_changes_nothing(lab: Lab) -> None:
    otto = lab.client("otto")
    done = otto.create_run(profile_id=otto.create_profile(spec("e2e bad", 1.0))["id"],
                           realtime=False)
    done = otto.wait_run(done["id"], timeout=30)
    lab.unchanged(lambda: otto.post("/runs", {"preset": "straight", "realtime": "soon"}), 422,
                  "body.realtime: Input should be a valid boolean")
    lab.unchanged(lambda: otto.post("/runs", {}), 422, "give exactly one of preset, profile_id")
    lab.unchanged(lambda: otto.create_run(profile_id=987654), 404, "profile 987654 not found")
    lab.unchanged(lambda: otto.run(987654), 404, "run 987654 not found")
    # an abort of a run that has just completed is refused, and recorded if it raced the end
    # (within 2 s of it): so not "unchanged"
    with pytest.raises(ApiError, match="completed") as late:
        otto.abort_run(done["id"])
    assert late.value.status_code == 409
    lab.unchanged(lambda: otto.create_profile({"name": "x", "duration": 0}), 422,
                  "body.spec.duration: Input should be greater than 0")
    lab.unchanged(lambda: otto.trace(done["id"], start=100.0), 422,
                  "query.start: start (100.0 s) is after the end of the trace")
    lab.unchanged(lambda: otto.trace(done["id"], channels=["warp"]), 422,
                  "unknown channel(s) 'warp'")
    lab.unchanged(lambda: otto.create_campaign("c", preset="straight",
                                               sweep={"vehicle.mas": [1]}), 422,
                  "body.sweep.vehicle.mas: vehicle has no field 'mas'")


def test_malformed_websocket_requests(lab: Lab) -> None:
    vera, otto = lab.client("vera"), lab.client("otto")
    ended = otto.create_run(profile_id=otto.create_profile(spec("e2e websocket", 1.0))["id"],
                            realtime=False)
    run_id = otto.wait_run(ended["id"], timeout=30)["id"]

    def refused(url: str) -> Any:
        async def connect() -> None:
            async for _ in vera.live_from(url):
                pass

        import asyncio

        return lambda: asyncio.run(connect())

    base = vera.live_url(run_id).split("?")[0]
    token = vera.token
    lab.unchanged(refused(base), 401, "not authenticated")
    lab.unchanged(refused(f"{base}?token=forged"), 401, "invalid token")
    lab.unchanged(refused(base.replace(f"/{run_id}/", "/987654/") + f"?token={token}"), 404,
                  "run 987654 not found")
    lab.unchanged(refused(base.replace(f"/{run_id}/", "/abc/") + f"?token={token}"), 422,
                  "path.run_id: must be a positive integer")
    lab.unchanged(refused(f"{base}?token={token}&rate=fast"), 422,
                  "query.rate: must be a number of Hz")
    lab.unchanged(refused(f"{base}?token={token}&rate=0"), 422, "query.rate")
    lab.unchanged(refused(f"{base}?token={token}&channels=warp"), 422,
                  "query.channels: unknown channel(s) 'warp'")
    # a run that has ended: what the hub still has, then its end
    messages = vera.watch(run_id, timeout=10)
    assert messages[0]["type"] == "hello" and messages[-1]["type"] == "end"


def test_role_boundaries_over_http(lab: Lab) -> None:
    vera, otto, admin = lab.client("vera"), lab.client("otto"), lab.admin
    lab.unchanged(lambda: vera.create_run("straight"), 403, "needs the operator role")
    lab.unchanged(lambda: vera.estop("emulated"), 403, "needs the operator role")
    lab.unchanged(lambda: otto.post("/benches", {"name": "b2"}), 403, "needs the admin role")
    lab.unchanged(lambda: otto.post("/users", {"name": "u", "role": "admin",
                                               "password": "12345678"}), 403, "admin role")
    lab.unchanged(lambda: Client(lab.server.url).runs(), 401, "not authenticated")
    lab.unchanged(lambda: Client(lab.server.url, "forged").runs(), 401, "invalid token")
    assert vera.runs()["total"] >= 0 and vera.presets()
    made = admin.post("/benches", {"name": "b2", "enabled": False})
    assert made["name"] == "b2" and made["status"]["state"] == "offline"
    admin.request("DELETE", "/benches/b2")
    assert [b["name"] for b in vera.benches()] == ["emulated"]


def test_campaign_run_command(lab: Lab, tmp_path: Path, run_cli: Any,
                              monkeypatch: pytest.MonkeyPatch) -> None:
    spec_file = tmp_path / "SPEC.yaml"
    spec_file.write_text(yaml.safe_dump({
        "name": "e2e sweep", "realtime": False, "profile": spec("e2e campaign", 1.0),
        "sweep": {"control.cross_coupling": [True, False]},
    }))
    monkeypatch.setattr(sys, "stdin", io.StringIO(PASSWORDS["otto"] + "\n"))
    result = run_cli("campaign", "run", str(spec_file), "--server", lab.server.url,
                     "--user", "otto", "--password-stdin", "--no-progress", "--poll", "0.2")
    assert result.code == 0, result.err
    lines = result.out.strip().splitlines()
    assert lines[0].split()[:3] == ["run", "control.cross_coupling", "state"]
    assert [line.split()[1:4] for line in lines[1:]] == [["True", "completed", "yes"],
                                                         ["False", "completed", "yes"]]
    assert "2 run(s) queued" in result.err


def test_restart_mid_run_interrupts_it(lab: Lab) -> None:
    """Kill the server (and its worker) mid-run; the next server marks the run interrupted
    and keeps its data; the bench works again."""
    otto = lab.client("otto")
    run = otto.create_run(profile_id=otto.create_profile(spec("e2e crash", 30.0))["id"])
    eventually(lambda: (otto.run(run["id"])["trace"] or {}).get("n_samples", 0) >= 1000,
               interval=0.2, message=lambda: otto.run(run["id"]))
    worker_pid = otto.bench("emulated")["status"]["worker"]
    lab.server.kill()
    kept = row_counts(lab.engine)["trace_chunks"]
    lab.server.start()
    lab.admin = Client(lab.server.url, lab.admin.token)
    otto = lab.client("otto")
    after = otto.run(run["id"])
    assert after["state"] == "interrupted"
    assert "server restarted" in after["message"]
    assert after["trace"]["n_samples"] >= 1000
    assert row_counts(lab.engine)["trace_chunks"] == kept
    assert otto.events(run["id"])[-1]["data"] == {"from": "running", "to": "interrupted"}
    assert not alive(worker_pid["pid"])  # the old worker did not outlive its server
    again = otto.create_run(profile_id=after["profile_id"], realtime=False)
    assert otto.wait_run(again["id"], timeout=60)["state"] == "completed"

"""`trackbench sweep --server`: each simulation stored as a run of a virtual bench on a real
server (uvicorn over HTTP), through the import API (app/api/run_import.py); that API's refusals;
and a virtual bench never runs anything."""

from __future__ import annotations

import io
import json
import re
import socket
from collections.abc import Iterator
from multiprocessing.connection import Client as LinkClient
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from app import protocol, run_record
from app.api.run_import import IDLE_TIMEOUT
from app.client import ApiError, Client
from app.protocol import Hello, Reject, Welcome
from app.scheduler import BenchBusy
from app.server import ServerThread, bootstrap_admin, create_app
from app.storage import (
    BenchRow,
    Run,
    make_engine,
    make_sessionmaker,
    session_scope,
    upgrade,
)
from app.sweep import check_server, plan_sweep, simulate_point_run
from core.loop import TRACE_COLUMNS
from tests.test_sweep import SHORT

pytestmark = pytest.mark.integration

PASSWORD = "sweep password"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerThread]:
    """A server without workers, the operator cleo, the viewer vera and the virtual bench
    ``virtual``."""
    database = f"sqlite:///{tmp_path_factory.mktemp('sweep-server')}/lab.db"
    upgrade(database)
    engine = make_engine(database)
    printed: list[str] = []
    bootstrap_admin(engine, out=printed.append)
    password = re.search(r"password (\S+)", printed[0]).group(1)
    engine.dispose()
    with ServerThread(create_app(database, spawn_local_workers=False)) as thread:
        with Client.login(thread.url, "admin", password) as admin:
            admin.post("/users", {"name": "cleo", "role": "operator", "password": PASSWORD})
            admin.post("/users", {"name": "vera", "role": "viewer", "password": PASSWORD})
            admin.post("/benches", {"name": "virtual", "kind": "virtual"})
        yield thread


@pytest.fixture
def client(server: ServerThread) -> Iterator[Client]:
    with Client.login(server.url, "cleo", PASSWORD) as client:
        yield client


def sweep_args(tmp_path: Path, server_url: str, sweep: dict, *extra: str) -> list[str]:
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"name": "stored sweep", "profile": SHORT, "sweep": sweep}))
    return ["sweep", str(spec), "--workers", "2", "--out", str(tmp_path / "out"),
            "--no-progress", "--server", server_url, "--user", "cleo", "--password-stdin",
            *extra]


def with_password(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))


# --- the sweep ------------------------------------------------------------------------------------


def test_each_point_is_a_run_of_the_virtual_bench(server: ServerThread, client: Client,
                                                  tmp_path: Path, run_cli: Any,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    with_password(monkeypatch)
    args = sweep_args(tmp_path, server.url, {"segments.0.speed": [1.0, 3.0]})
    result = run_cli(*args)
    assert result.code == 0, result.err
    rows = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    assert len({row["run_id"] for row in rows}) == 2
    points = plan_sweep(yaml.safe_load((tmp_path / "spec.yaml").read_text()))
    for row in rows:
        assert row["upload_error"] is None
        run = client.run(row["run_id"])
        assert (run["bench"], run["state"]) == ("virtual", row["status"])
        assert run["verdict"] == row["verdict"] and run["passed"] == row["passed"]
        assert run["measurements"] == json.loads(row["measurements"])
        assert run["metrics"]["wall_time_s"] == row["wall_time_s"]
        assert run["parameters"]["segments.0.speed"] == row["segments.0.speed"]
        assert run["parameters"]["point"] == row["point"]
        record = run["record"]
        assert (record["clock"], record["seed"]) == ("virtual", 0)
        assert record["software"] == run_record.software()
        assert record["bench"]["kind"] == "virtual"
        assert run["trace"]["complete"] and run["trace"]["n_samples"] == 2000
        # the stored samples are the simulation's own (float64, not rounded)
        alone = simulate_point_run(points[row["point"]].profile)
        trace = client.trace(row["run_id"], channels=["speed_l", "torque_r"], points=4000)
        assert not trace["downsampled"]
        np.testing.assert_array_equal(trace["time"], alone.trace["time"])
        np.testing.assert_array_equal(trace["channels"]["speed_l"], alone.trace["speed_l"])
        np.testing.assert_array_equal(trace["channels"]["torque_r"], alone.trace["torque_r"])
    # what works for an executed run works for it: events, report, exports
    run_id = rows[0]["run_id"]
    assert [e["data"]["loop_kind"] for e in client.events(run_id, kind="info")][:1] == ["start"]
    page = client.report("runs", run_id, tmp_path / "run.html").read_text()
    assert "short" in page and "virtual" in page
    exported = pq.read_table(client.export(run_id, "parquet", tmp_path / "run.parquet"))
    assert exported.num_rows == 2000 and exported.column_names == list(TRACE_COLUMNS)


def test_a_point_that_raised_is_not_stored(server: ServerThread, client: Client,
                                           tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           ) -> None:
    from app.sweep import run_sweep

    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"name": "half broken", "profile": SHORT,
                                    "sweep": {"segments.0.speed": [1.0, 3.0]}}))
    before = client.runs(bench="virtual")["total"]
    path, code = run_sweep(spec, tmp_path / "out", workers=1, progress=False, server=client,
                           simulate=fails_above_or_kept)
    assert code == 1
    rows = pq.read_table(path).to_pylist()
    assert rows[1]["error"] == "RuntimeError: the emulated bench fell over"
    assert rows[1]["run_id"] is None and rows[1]["upload_error"] is None
    assert rows[0]["run_id"] is not None
    assert client.runs(bench="virtual")["total"] == before + 1


def fails_above_or_kept(profile: dict[str, Any]) -> Any:
    """A simulation that raises above 2 m/s, else keeps its run (imported by the workers)."""
    if profile["segments"][0]["speed"] > 2.0:
        raise RuntimeError("the emulated bench fell over")
    return simulate_point_run(profile)


def test_an_unreachable_server_is_named_and_nothing_runs(tmp_path: Path, run_cli: Any,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         server: ServerThread) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"  # nothing listens there
    with_password(monkeypatch)
    result = run_cli(*sweep_args(tmp_path, url, {"segments.0.speed": [1.0]}))
    assert result.code == 2
    assert f"--server {url}: unreachable" in result.err
    assert not (tmp_path / "out").exists()
    # an operator cannot add a missing virtual bench: an admin must, the message says how
    with_password(monkeypatch)
    missing = run_cli(*sweep_args(tmp_path, server.url, {"segments.0.speed": [1.0]},
                                  "--bench", "nope"))
    assert missing.code == 2 and "an admin adds it" in missing.err
    with_password(monkeypatch)
    emulated = run_cli(*sweep_args(tmp_path, server.url, {"segments.0.speed": [1.0]},
                                   "--bench", "emulated"))
    assert emulated.code == 2 and "of kind 'emulated'" in emulated.err
    with Client.login(server.url, "cleo", PASSWORD) as cleo:
        cleo.post("/auth/revoke")  # a token that is no longer valid
        with pytest.raises(ValueError, match=f"--server {server.url}: 401: invalid token"):
            check_server(cleo, "virtual")
    with Client.login(server.url, "vera", PASSWORD) as vera:
        with pytest.raises(ValueError, match="'vera' is a viewer: storing runs needs the "
                                             "operator role"):
            check_server(vera, "virtual")
    assert not (tmp_path / "out").exists()


# --- the import API -------------------------------------------------------------------------------


def short_run() -> Any:
    return simulate_point_run(profile_spec())


def profile_spec() -> dict[str, Any]:
    return plan_sweep({"name": "x", "profile": SHORT})[0].profile


def block(trace: dict[str, np.ndarray], start: int = 0, stop: int | None = None,
          drop: str | None = None) -> bytes:
    table = pa.table({name: values[start:stop] for name, values in trace.items()
                      if name != drop})
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    return buffer.getvalue()


def post_block(client: Client, run_id: int, data: bytes) -> httpx.Response:
    return client.http.post(f"/api/runs/{run_id}/import/trace", content=data,
                            headers={**client._headers(),
                                     "Content-Type": "application/octet-stream"})


def refused(answer: httpx.Response, status: int, match: str, loc: tuple | None = None) -> None:
    assert answer.status_code == status, answer.text
    detail = answer.json()["detail"]
    if status == 422:
        assert any(match in e["msg"] and (loc is None or tuple(e["loc"]) == loc)
                   for e in detail), detail
    else:
        assert match in detail, detail


def test_import_refusals_name_the_field(server: ServerThread, client: Client) -> None:
    post = lambda path, body: client.http.post(  # noqa: E731
        "/api" + path, json=body, headers=client._headers())
    spec = profile_spec()
    refused(post("/runs/import", {"spec": spec, "bench": "emulated"}), 422,
            "of kind 'emulated': imported runs go on a bench of kind 'virtual'",
            ("body", "bench"))
    refused(post("/runs/import", {"spec": spec, "bench": "nope"}), 404, "bench 'nope'")
    refused(post("/runs/import", {"spec": spec, "preset": "straight"}), 422,
            "give exactly one of preset, profile_id, spec")
    refused(post("/runs/import", {"spec": {**spec, "duration": -1}}), 422,
            "greater than 0", ("body", "spec", "duration"))

    run = short_run()
    run_id = client.import_run(spec, parameters={"note": "refusals"})["id"]
    assert client.run(run_id)["state"] == "running"
    refused(post(f"/runs/{run_id}/import/finish", {"state": "completed"}), 422,
            "a completed run has a trace", ("body", "state"))
    refused(post_block(client, run_id, b"not parquet"), 422, "not a Parquet file", ("body",))
    refused(post_block(client, run_id, block(run.trace, drop="speed_l")), 422,
            f"{len(TRACE_COLUMNS)} in all), got {len(TRACE_COLUMNS) - 1}: missing ['speed_l']")
    first = post_block(client, run_id, block(run.trace, 0, 1000))
    assert first.status_code == 200 and first.json()["n_samples"] == 1000
    refused(post_block(client, run_id, block(run.trace, 500, 1500)), 422,
            "not after the last sample", ("body",))
    assert post_block(client, run_id, block(run.trace, 1000)).json()["n_samples"] == 2000
    refused(post(f"/runs/{run_id}/import/finish", {"state": "done"}), 422, "Input should be",
            ("body", "state"))
    done = client.finish_import(run_id, run.status, events=run.events)
    assert done["state"] == run.status and done["measurements"] == run.metrics["measurements"]
    refused(post(f"/runs/{run_id}/import/finish", {"state": "completed"}), 409,
            f"run {run_id} is not an import in progress (it is {run.status}")
    refused(post_block(client, run_id, block(run.trace, 0, 10)), 409, "not an import")
    refused(post_block(client, 999999, block(run.trace, 0, 10)), 404, "run 999999")


def test_an_upload_that_fails_midway_leaves_an_interrupted_run_with_its_data(
        client: Client) -> None:
    run = short_run()
    broken = dict(run.trace)
    broken["time"] = broken["time"].copy()
    broken["time"][1500:] -= 1.0  # the second block goes back in time: refused
    before = client.runs(bench="virtual", state="interrupted")["total"]
    two_blocks = 1000 * 8 * len(TRACE_COLUMNS)  # bytes of float64: 1000 rows a block
    with pytest.raises(ApiError, match="422"):
        client.store_simulated_run(profile_spec(), broken, run.status, run.events,
                                   block_bytes=two_blocks)
    stored = client.runs(bench="virtual", state="interrupted")
    assert stored["total"] == before + 1
    interrupted = stored["items"][0]
    assert interrupted["message"].startswith("upload interrupted: ApiError: 422")
    assert not interrupted["trace"]["complete"]
    assert interrupted["trace"]["n_samples"] == 1000  # the first block
    faults = client.events(interrupted["id"], kind="fault")
    assert faults and faults[-1]["message"] == interrupted["message"]


def test_an_abandoned_or_aborted_import_ends_with_its_data(server: ServerThread,
                                                            client: Client) -> None:
    run = short_run()
    run_id = client.import_run(profile_spec())["id"]
    assert post_block(client, run_id, block(run.trace, 0, 700)).status_code == 200
    imports = server.server.config.app.state.run_imports
    imports.open[run_id].last_call -= IDLE_TIMEOUT + 1  # its client went away that long ago
    imports.expire()  # what the server's expiry thread does every EXPIRY_PERIOD s
    abandoned = client.run(run_id)
    assert abandoned["state"] == "interrupted" and abandoned["trace"]["n_samples"] == 700
    assert abandoned["message"] == "import abandoned: no upload for 600 s; 700 samples kept"
    refused(post_block(client, run_id, block(run.trace, 700, 800)), 409, "is interrupted")
    # an operator may abort an import in progress: it ends aborted, its data kept
    run_id = client.import_run(profile_spec())["id"]
    assert post_block(client, run_id, block(run.trace, 0, 300)).status_code == 200
    assert client.abort_run(run_id)["state"] == "aborted"
    refused(post_block(client, run_id, block(run.trace, 300, 400)), 409, "it is aborted")
    refused(client.http.post(f"/api/runs/{run_id}/import/finish", json={"state": "completed"},
                             headers=client._headers()), 409, "it is aborted")
    assert client.run(run_id)["trace"]["n_samples"] == 300


def test_blocks_shrink_to_a_lower_body_limit(tmp_path: Path) -> None:
    database = f"sqlite:///{tmp_path}/small.db"
    upgrade(database)
    engine = make_engine(database)
    printed: list[str] = []
    bootstrap_admin(engine, out=printed.append)
    engine.dispose()
    app = create_app(database, spawn_local_workers=False, max_body_bytes=100_000)
    with ServerThread(app) as thread, Client.login(
            thread.url, "admin", re.search(r"password (\S+)", printed[0]).group(1)) as admin:
        admin.post("/benches", {"name": "virtual", "kind": "virtual"})
        run = short_run()  # 2000 rows: one default block of ~720 kB, over this limit
        stored = admin.store_simulated_run(profile_spec(), run.trace, run.status, run.events)
    assert stored["trace"]["n_samples"] == 2000 and stored["trace"]["complete"]
    assert stored["measurements"] == run.metrics["measurements"]


# --- a virtual bench runs nothing -----------------------------------------------------------------


def test_a_virtual_bench_never_runs_anything(server: ServerThread, client: Client) -> None:
    refused(client.http.post("/api/runs", json={"preset": "straight", "bench": "virtual"},
                             headers=client._headers()), 409, "bench 'virtual' is virtual")
    refused(client.http.post("/api/campaigns", json={"name": "c", "preset": "straight",
                                                     "bench": "virtual", "sweep": {}},
                             headers=client._headers()), 409, "is virtual")
    status = client.bench("virtual")["status"]
    assert status["state"] == "virtual" and not status["worker_alive"]
    assert client.health()["benches"]["virtual"] == "virtual"
    scheduler = server.server.config.app.state.scheduler
    # a worker that says it drives it is turned away
    conn = LinkClient(scheduler.address, authkey=scheduler.authkey)
    protocol.send(conn, Hello("virtual", TRACE_COLUMNS))
    reply = protocol.receive(conn, (Welcome, Reject))
    conn.close()
    assert isinstance(reply, Reject) and "is virtual" in reply.reason
    # a run queued on it behind the API's back is never started
    engine = server.server.config.app.state.engine
    imported = client.import_run(profile_spec())["id"]
    client.finish_import(imported, "failed", message="only its profile version was needed")
    with session_scope(make_sessionmaker(engine)) as session:
        queued = session.get(Run, imported)
        bench = session.query(BenchRow).filter_by(name="virtual").one()
        copy = Run(profile_version_id=queued.profile_version_id, bench_id=bench.id,
                   realtime=False, parameters={})
        session.add(copy)
        session.flush()
        copy_id = copy.id
    with pytest.raises(BenchBusy, match="is virtual: a virtual bench runs nothing"):
        scheduler.start_run(copy_id)
    assert client.run(copy_id)["state"] == "queued"

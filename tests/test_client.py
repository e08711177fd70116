"""The Python client (app/client.py) and the server's command-line side (app/cli.py: users,
db, worker, campaign), against a server in a thread with a real scheduler and worker."""

from __future__ import annotations

import io
import re
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from app.client import (
    ApiError,
    Client,
    format_detail,
    load_campaign_spec,
    metrics_table,
    submit_campaign,
)
from app.server import ServerThread, bootstrap_admin, create_app
from app.storage import (
    Run,
    RunState,
    authenticate,
    make_engine,
    make_sessionmaker,
    trace_info,
    upgrade,
)
from core.profiles import preset
from tests.helpers import eventually

pytestmark = pytest.mark.integration

PASSWORD = "client password"


def spec(name: str, duration: float = 1.0) -> dict[str, Any]:
    data = preset("straight").to_dict()
    data.update(name=name, duration=duration, stable_phase=None,
                # only a loose sync limit is judged: the verdict is pass, whatever the start-up
                limits={**{key: None for key in data["limits"] if key.startswith("max_")},
                        "max_sync_error": 5.0},
                segments=[{"start": 0.0, "end": duration, "speed": 2.0}])
    return data


@pytest.fixture(scope="module")
def database(tmp_path_factory: pytest.TempPathFactory) -> str:
    return f"sqlite:///{tmp_path_factory.mktemp('client')}/client.db"


@contextmanager
def serving(database: str) -> Iterator[ServerThread]:
    """A server on ``database`` with the operator cleo, once its emulated bench is ready."""
    upgrade(database)
    engine = make_engine(database)
    printed: list[str] = []
    bootstrap_admin(engine, out=printed.append)  # before the app: it finds the user and skips
    password = re.search(r"password (\S+)", printed[0]).group(1)
    engine.dispose()
    with ServerThread(create_app(database)) as thread:
        admin = Client.login(thread.url, "admin", password)
        admin.post("/users", {"name": "cleo", "role": "operator", "password": PASSWORD})
        scheduler = thread.server.config.app.state.scheduler
        assert scheduler.wait_ready("emulated", timeout=60)
        yield thread


@pytest.fixture(scope="module")
def server(database: str) -> Iterator[ServerThread]:
    with serving(database) as thread:
        yield thread


@pytest.fixture
def client(server: ServerThread) -> Iterator[Client]:
    with Client.login(server.url, "cleo", PASSWORD) as client:
        yield client


def test_errors_carry_status_and_detail(server: ServerThread, client: Client) -> None:
    with pytest.raises(ApiError) as wrong:
        Client.login(server.url, "cleo", "wrong password")
    assert wrong.value.status_code == 401 and "incorrect username" in str(wrong.value)
    with pytest.raises(ApiError) as bad:
        client.create_run("no-such-preset")
    assert bad.value.status_code == 422
    assert str(bad.value).startswith("422: body.preset: unknown preset 'no-such-preset'")
    assert format_detail([{"loc": ["query", "x"], "msg": "m"}, "other"]) == "query.x: m; other"


def test_a_run_from_start_to_files(client: Client, tmp_path: Path) -> None:
    profile = client.create_profile(spec("client run", 2.0))
    run = client.create_run(profile_id=profile["id"], realtime=False)
    done = client.wait_run(run["id"], timeout=60)
    assert done["state"] == "completed" and done["passed"] is True
    trace = client.trace(run["id"], channels=["speed_l", "target_speed_l"])
    assert isinstance(trace["time"], np.ndarray) and len(trace["time"]) == 2000
    assert not trace["downsampled"]
    error = np.abs(trace["channels"]["speed_l"] - trace["channels"]["target_speed_l"])
    assert error[1000:].max() < 0.5  # the bench tracks the model's target speed
    path = client.export(run["id"], "parquet", tmp_path / "run.parquet")
    table = pq.read_table(path)
    np.testing.assert_allclose(table.column("speed_l").to_numpy(), trace["channels"]["speed_l"])
    with pytest.raises(ApiError, match="422: query.format"):
        client.export(run["id"], "xls", tmp_path / "run.xls")

    # the hub keeps a recently ended run: a late watcher gets its last seconds and the end
    messages = client.watch(run["id"], rate=50, timeout=20)
    frames = [m for m in messages if m["type"] == "frame"]
    assert frames and all(m.get("history") for m in frames)
    times = np.concatenate([m["time"] for m in frames])
    np.testing.assert_allclose(np.diff(times), 0.02, atol=1e-9)
    assert messages[-1]["type"] == "end" and messages[-1]["state"] == "completed"


def test_live_refusal_is_an_api_error(client: Client) -> None:
    with pytest.raises(ApiError) as refused:
        client.watch(987654, timeout=10)
    assert refused.value.status_code == 404 and "run 987654 not found" in str(refused.value)


def test_campaign_from_a_spec_file(client: Client, tmp_path: Path) -> None:
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(spec("client campaign")))
    spec_file = tmp_path / "SPEC.yaml"
    spec_file.write_text(yaml.safe_dump({
        "name": "speeds", "profile": "profile.yaml", "realtime": False,
        "sweep": {"segments.0.speed": [1.0, 2.0], "control.cross_coupling": [False]},
    }, sort_keys=False))
    campaign_spec = load_campaign_spec(spec_file)
    assert campaign_spec["profile"]["name"] == "client campaign"
    first = submit_campaign(client, campaign_spec)
    again = submit_campaign(client, campaign_spec)  # same profile content: same version
    assert first["profile_id"] == again["profile_id"]
    assert first["profile_version"] == again["profile_version"] == 1
    updates: list[dict] = []
    done = client.follow_campaign(again["id"], updates.append, poll=0.2, timeout=60)
    assert done["done"] and done["states"] == {"completed": 2}
    assert updates[-1] == done
    table = metrics_table(done).splitlines()
    assert table[0].split()[:4] == ["run", "segments.0.speed", "control.cross_coupling",
                                    "state"]
    assert [row.split()[1:6] for row in table[1:]] == [
        ["1.0", "False", "completed", "yes", "pass"], ["2.0", "False", "completed", "yes", "pass"]]
    report = client.report("campaigns", done["id"], tmp_path / "campaign.html")
    assert "segments.0.speed" in report.read_text() and "sync_deviation_max" in report.read_text()
    with pytest.raises(ValueError, match="no file"):
        spec_file.write_text(yaml.safe_dump({"name": "x", "profile": "missing.yaml"}))
        load_campaign_spec(spec_file)


# --- the command line --------------------------------------------------------------------------


def test_users_add_and_db_upgrade(tmp_path: Path, run_cli: Any,
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    url = f"sqlite:///{tmp_path}/cli.db"
    result = run_cli("db", "upgrade", "--database", url)
    assert result.code == 0 and re.match(r"database at revision \w+", result.out)
    monkeypatch.setattr(sys, "stdin", io.StringIO("s3cret pass\n"))
    result = run_cli("users", "add", "ida", "--role", "operator", "--password-stdin",
                     "--database", url)
    assert result.code == 0 and "added user 'ida' (operator)" in result.out
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        assert authenticate(session, "ida", "s3cret pass").role.value == "operator"
    engine.dispose()
    monkeypatch.setattr(sys, "stdin", io.StringIO("other pass\n"))
    result = run_cli("users", "add", "ida", "--role", "viewer", "--password-stdin",
                     "--database", url)
    assert result.code == 2 and "already exists" in result.err
    assert run_cli("users", "add", "x", "--role", "root").code == 2  # argparse: bad choice


def test_worker_and_campaign_commands_need_their_settings(run_cli: Any,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           tmp_path: Path) -> None:
    monkeypatch.delenv("TRACKBENCH_WORKER_KEY", raising=False)
    result = run_cli("worker", "--bench", "b", "--connect", "127.0.0.1:1")
    assert result.code == 2 and "TRACKBENCH_WORKER_KEY" in result.err
    monkeypatch.setenv("TRACKBENCH_WORKER_KEY", "k")
    result = run_cli("worker", "--bench", "b", "--connect", "nowhere")
    assert result.code == 2 and "--connect: expected HOST:PORT" in result.err
    spec_file = tmp_path / "SPEC.yaml"
    spec_file.write_text("name: c\nprofile: straight\n")
    monkeypatch.delenv("TRACKBENCH_TOKEN", raising=False)
    result = run_cli("campaign", "run", str(spec_file), "--server", "http://127.0.0.1:1")
    assert result.code == 2 and "TRACKBENCH_TOKEN" in result.err


def test_stopping_the_server_interrupts_a_running_run(tmp_path: Path) -> None:
    """A graceful stop (the app's shut-down stops the scheduler) ends the running run
    interrupted, its data kept. On a server of its own, so the module's keeps running."""
    database = f"sqlite:///{tmp_path}/stop.db"
    with serving(database) as server, Client.login(server.url, "cleo", PASSWORD) as client:
        run = client.create_run(profile_id=client.create_profile(spec("client stop", 30.0))["id"])
        eventually(lambda: (client.run(run["id"])["trace"] or {}).get("n_samples", 0) >= 500,
                   interval=0.1, message=lambda: client.run(run["id"]))
        server.stop()
    engine = make_engine(database)
    with make_sessionmaker(engine)() as session:
        stored = session.get(Run, run["id"])
        assert stored.state is RunState.INTERRUPTED
        assert "server stopped" in stored.message
        assert trace_info(session, run["id"]).n_samples >= 500
    engine.dispose()

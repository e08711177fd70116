"""A client generated from the API's OpenAPI document works as it is generated.

openapi-python-client (pinned in the test extras) generates a package from the running server's
/api/openapi.json; the test imports it unedited and, through it alone, logs in, stores a short
profile, starts a run of it on the emulated bench (a real worker), waits for it to end and
downloads its exports. The document itself is checked for what client generators rely on:
one operation id per action named for client code, tags per resource, schemas everywhere.
"""

from __future__ import annotations

import importlib
import io
import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import numpy as np
import pytest
import scipy.io
from asammdf import MDF

from app.server import create_app
from core.profiles import preset
from tests.helpers import eventually
from tests.server_process import Server

GENERATOR = Path(sys.executable).with_name("openapi-python-client")
PACKAGE = "trackbench_client"
VERBS = ("create", "get", "list", "update", "replace", "delete", "start", "abort", "estop",
         "reset", "pause", "resume", "export", "preview", "show", "login", "logout",
         "upload", "finish")
RESOURCE_TAGS = {"runs", "benches", "profiles", "vehicles", "soils", "campaigns", "users",
                 "auth", "health", "console"}


def short_spec(name: str, duration: float = 2.0) -> dict[str, Any]:
    data = preset("straight").to_dict()
    data.update(name=name, duration=duration, stable_phase=None,
                segments=[{"start": 0.0, "end": duration, "speed": 2.0}])
    return data


# --- the document ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def document() -> dict[str, Any]:
    return create_app("sqlite://").openapi()


def operations(document: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in document["paths"].items():
        for method, operation in item.items():
            yield method.upper(), path, operation


@pytest.mark.unit
def test_operation_ids_are_one_verb_per_action_and_unique(document: dict[str, Any]) -> None:
    ids = [operation["operationId"] for _, _, operation in operations(document)]
    assert len(ids) == len(set(ids)), sorted(ids)
    for name in ids:
        assert re.fullmatch(r"[a-z0-9]+(_[a-z0-9]+)*", name), name
        assert name.split("_")[0] in VERBS, name
    assert {"login", "create_run", "get_run", "list_runs", "export_run", "create_profile",
            "create_profile_version", "get_bench", "estop_bench"} <= set(ids)


@pytest.mark.unit
def test_tags_name_resources_and_creations_answer_201(document: dict[str, Any]) -> None:
    for method, path, operation in operations(document):
        assert len(operation["tags"]) == 1 and operation["tags"][0] in RESOURCE_TAGS, path
        if operation["operationId"].startswith("create_"):
            assert "201" in operation["responses"], (method, path)
    users = [op["tags"] for _, path, op in operations(document) if path.startswith("/api/users")]
    assert users and all(tags == ["users"] for tags in users)


@pytest.mark.unit
def test_every_answer_has_a_schema(document: dict[str, Any]) -> None:
    for method, path, operation in operations(document):
        for status, answer in operation["responses"].items():
            if status == "204":
                assert "content" not in answer, (method, path)
                continue
            assert answer.get("content"), (method, path, status)
            for media, content in answer["content"].items():
                assert content.get("schema"), (method, path, status, media)
    export = document["paths"]["/api/runs/{run_id}/export"]["get"]["responses"]["200"]
    assert set(export["content"]) == {"text/csv", "application/vnd.apache.parquet",
                                      "application/x-matlab-data", "application/octet-stream"}
    assert all(c["schema"] == {"type": "string", "format": "binary"}
               for c in export["content"].values())



def free_form_objects(schema: Any, where: str) -> Iterator[str]:
    """The places in ``schema`` that are an object with no declared properties."""
    if isinstance(schema, list):
        for item in schema:
            yield from free_form_objects(item, where)
        return
    if not isinstance(schema, dict):
        return
    if schema.get("type") == "object" and "properties" not in schema \
            and schema.get("additionalProperties", True) in (True, {}):
        yield where
    for key, value in schema.items():
        if key == "properties":
            for name, field in value.items():
                yield from free_form_objects(field, f"{where}.{name}")
        else:
            yield from free_form_objects(value, where)


@pytest.mark.unit
def test_bodies_are_typed_with_the_models_that_check_them(document: dict[str, Any]) -> None:
    schemas = document["components"]["schemas"]
    free = [place for name, schema in schemas.items()
            for place in free_form_objects(schema, name)]
    # an event's data depends on its kind, a campaign run's parameters are its sweep point
    assert sorted(free) == ["EventOut.data", "RunOut.parameters", "ValidationError.ctx"]
    ref = {"$ref": "#/components/schemas/TestProfile"}
    assert schemas["VersionOut"]["properties"]["spec"] == {**ref, "title": "Spec"}
    assert set(schemas["TestProfile"]["required"]) == {"name", "duration", "segments"}
    assert schemas["TestProfile"]["properties"]["duration"]["exclusiveMinimum"] == 0
    assert "$ref" in str(schemas["BenchIn"]["properties"]["config"])
    assert {"bitrate", "eds", "dbc", "left_node_id"} <= set(schemas["CanBenchConfig"]
                                                            ["properties"])
    assert schemas["VehicleOut"]["properties"]["params"]["$ref"].endswith("/VehicleSpec")
    measurement = schemas["MeasurementOut"]["properties"]["outcome"]
    assert set(measurement["enum"]) == {"pass", "fail", "not judged"}

# --- the generated client against a real server -------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    database = f"sqlite:///{tmp_path_factory.mktemp('generated-client')}/lab.db"
    running = Server(database).start()
    try:
        yield running
    finally:
        running.stop()


@pytest.fixture(scope="module")
def client_package(server: Server, tmp_path_factory: pytest.TempPathFactory
                   ) -> Iterator[ModuleType]:
    """The package openapi-python-client generates from the server's own document."""
    where = tmp_path_factory.mktemp("client")
    document = where / "openapi.json"
    document.write_bytes(httpx.get(f"{server.url}/api/openapi.json", timeout=30).content)
    config = where / "config.json"  # no post hooks: ruff need not be on PATH
    config.write_text(json.dumps({"post_hooks": [], "package_name_override": PACKAGE}))
    generated = subprocess.run(
        [str(GENERATOR), "generate", "--path", str(document), "--meta", "none",
         "--output-path", str(where / PACKAGE), "--config", str(config)],
        capture_output=True, text=True, timeout=300)
    assert generated.returncode == 0, generated.stdout + generated.stderr
    assert "Warning" not in generated.stdout, generated.stdout  # nothing was left out
    sys.path.insert(0, str(where))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(where))
        for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[name]


def part(package: ModuleType, name: str) -> Any:
    return importlib.import_module(f"{package.__name__}.{name}")


@pytest.mark.integration
def test_generated_client_logs_in_runs_and_downloads_exports(
    server: Server, client_package: ModuleType
) -> None:
    models = part(client_package, "models")
    login = part(client_package, "api.auth.login")
    create_profile = part(client_package, "api.profiles.create_profile")
    create_run = part(client_package, "api.runs.create_run")
    get_run = part(client_package, "api.runs.get_run")
    export_run = part(client_package, "api.runs.export_run")

    anonymous = client_package.Client(base_url=server.url, raise_on_unexpected_status=True)
    token = login.sync(client=anonymous, body=models.BodyLogin(
        username="admin", password=server.admin_password))
    assert isinstance(token, models.TokenOut) and token.token_type == "bearer"
    client = client_package.AuthenticatedClient(base_url=server.url, token=token.access_token,
                                                raise_on_unexpected_status=True)

    profile = create_profile.sync(client=client, body=models.ProfileCreate.from_dict(
        {"spec": short_spec("generated client")}))
    assert isinstance(profile, models.ProfileOut) and profile.versions == [1]
    run = create_run.sync(client=client, body=models.RunCreate(profile_id=profile.id,
                                                                realtime=False))
    assert isinstance(run, models.RunOut) and run.state == models.RunState.QUEUED

    def ended() -> Any:
        current = get_run.sync(run.id, client=client)
        return current if current.state.value in ("completed", "failed", "aborted") else None

    done = eventually(ended, 120, interval=0.2, message="the run did not end")
    assert done.state == models.RunState.COMPLETED, done.message
    samples = done.trace.n_samples
    assert samples == pytest.approx(2000, abs=2)  # 2 s at the 1 kHz lower layer

    csv = export_run.sync(run.id, client=client, format_=models.ExportRunFormat.CSV)
    assert isinstance(csv, client_package.types.File)
    text = csv.payload.read().decode("utf-8")
    lines = [line for line in text.splitlines() if not line.startswith("#")]
    header = lines[0].split(",")
    assert header[0] == "time [s]" and "speed_l [rad/s]" in header
    table = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2)
    assert table.shape == (samples, len(header))
    assert table[-1, header.index("profile_speed [m/s]")] == pytest.approx(2.0, abs=0.02)
    speed = table[:, header.index("vehicle_speed [m/s]")]
    assert speed[0] < 0.1 < 1.0 < speed[-1] <= 2.0 * 1.05  # from rest towards the 2 m/s

    mf4 = export_run.sync(run.id, client=client, format_=models.ExportRunFormat.MF4)
    with MDF(io.BytesIO(mf4.payload.read())) as mdf:  # the start of measurement: the run's
        assert mdf.header.start_time.timestamp() == pytest.approx(
            done.started_at.timestamp(), abs=1e-3)
        assert len(mdf.get("speed_l").samples) == samples

    mat = export_run.sync(run.id, client=client, format_=models.ExportRunFormat.MAT)
    content = scipy.io.loadmat(io.BytesIO(mat.payload.read()), squeeze_me=True)
    assert str(content["units"]["torque_l"]) == "N*m"
    np.testing.assert_allclose(content["vehicle_speed"], speed, rtol=1e-8)  # the same trace

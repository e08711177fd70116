"""Fuzz the API from its own OpenAPI schema (schemathesis) over real HTTP.

Every operation gets a bounded number of generated requests, valid and invalid, sent with an
admin token. No answer may be a 5xx, and every answer must be documented: its status code,
content type, headers and body schema. Requests the schema says are invalid must be refused
with a 4xx. The server runs the real scheduler without workers (runs stay queued).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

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

pytestmark = pytest.mark.fuzz

MAX_EXAMPLES = 10  # per operation: ~45 operations, a few hundred requests in all
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_headers_conformance, response_schema_conformance, negative_data_rejection]


class Target:
    def __init__(self, url: str, token: str) -> None:
        self.url, self.headers = url, {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Target]:
    url = f"sqlite:///{tmp_path_factory.mktemp('fuzz')}/fuzz.db"
    upgrade(url)
    engine = make_engine(url)
    with session_scope(make_sessionmaker(engine)) as session:
        create_user(session, "root", "admin", "fuzz password")
    with ServerThread(create_app(url, spawn_local_workers=False)) as server:
        http = httpx.Client(base_url=server.url)
        token = http.post("/api/auth/token",
                          data={"username": "root", "password": "fuzz password"}).json()
        headers = {"Authorization": f"Bearer {token['access_token']}"}
        # Something for the ids the fuzzer tries first (1, 2, ...) to find: a profile, a
        # run with a trace, a campaign.
        http.post("/api/profiles", json={"preset": "straight", "name": "p"}, headers=headers)
        run = http.post("/api/runs", json={"preset": "straight", "hold": True},
                        headers=headers).json()
        _write_trace(engine, run["id"])
        http.post("/api/campaigns", headers=headers, json={
            "name": "c", "preset": "straight", "hold": True, "sweep": {"seed": [1, 2]}})
        http.close()
        yield Target(server.url, token["access_token"])
    engine.dispose()


def _write_trace(engine: Any, run_id: int) -> None:
    sessions = make_sessionmaker(engine)
    with session_scope(sessions) as session:
        transition(session.get(Run, run_id), "running")
    t = np.arange(2000) / 1000.0
    with TraceWriter(engine, run_id, TRACE_CHANNELS) as writer:
        writer.append(t, {name: np.cos(t + i) for i, name in enumerate(TRACE_CHANNELS)})
    with session_scope(sessions) as session:
        transition(session.get(Run, run_id), "completed")


# The schema comes from the app itself (no server needed to build it), so that each operation is
# its own test. Revoking would end the fuzzer's own session; every other operation is fuzzed.
SCHEMA = schemathesis.openapi.from_dict(create_app("sqlite://").openapi())
OPERATIONS = [(method.upper(), path) for path, item in SCHEMA.raw_schema["paths"].items()
              for method in item if path != "/api/auth/revoke"]


@pytest.mark.parametrize(("method", "path"), OPERATIONS)
def test_api_conforms_to_its_schema(target: Target, method: str, path: str) -> None:
    operation = SCHEMA[path][method]
    cases = operation.as_strategy(GenerationMode.POSITIVE) | \
        operation.as_strategy(GenerationMode.NEGATIVE)

    @given(case=cases)
    @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def check(case: Any) -> None:
        case.call_and_validate(base_url=target.url, headers=target.headers, checks=CHECKS)

    check()

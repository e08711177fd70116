"""Hardening of the server (issue 12): bounded input, errors that leak nothing, tokens and
sessions, headers. Over real HTTP and real WebSockets (uvicorn in a thread, no workers)."""

from __future__ import annotations

import asyncio
import io
import json
import logging
import re
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from app.api.security import RedactTokens, json_depth, non_finite_path, redact_url
from app.api.throttle import USER_FREE_FAILURES, LoginThrottle
from app.scheduler import TRACE_CHANNELS
from app.server import ServerThread, create_app
from app.storage import (
    Base,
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

pytestmark = pytest.mark.integration

PASSWORD = "correct horse battery"
ROLES = ("viewer", "operator", "admin")


CLIENT_LOGGERS = ("httpx", "httpcore", "websockets.client")  # this test's own side


class Lines(logging.Handler):
    """Every formatted log line of the server, whatever logger it came from."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith(CLIENT_LOGGERS):
            return
        text = record.getMessage()
        if record.exc_info:
            text += logging.Formatter().formatException(record.exc_info)
        self.lines.append(text)


@dataclass
class Lab:
    url: str
    http: httpx.Client
    engine: Any
    tokens: dict[str, str]

    def auth(self, role: str = "admin") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def login(self, name: str, password: str) -> httpx.Response:
        return self.http.post("/api/auth/token", data={"username": name, "password": password})

    def rows(self) -> dict[str, int]:
        with self.engine.connect() as conn:
            return {t.name: conn.scalar(select(func.count()).select_from(t))
                    for t in Base.metadata.sorted_tables}

    def ws_url(self, run_id: int, query: str = "") -> str:
        return f"ws{self.url.removeprefix('http')}/api/runs/{run_id}/live{query}"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    url = f"sqlite:///{tmp_path_factory.mktemp('security')}/security.db"
    upgrade(url)
    engine = make_engine(url)
    with session_scope(make_sessionmaker(engine)) as session:
        for role in ROLES:
            create_user(session, role, role, PASSWORD)
    app = create_app(url, spawn_local_workers=False)
    with ServerThread(app, log_level="info") as server:
        http = httpx.Client(base_url=server.url, timeout=30)
        tokens = {role: http.post("/api/auth/token", data={
            "username": role, "password": PASSWORD}).json()["access_token"] for role in ROLES}
        yield Lab(server.url, http, engine, tokens)
        http.close()
    engine.dispose()


@pytest.fixture
def server_log() -> Iterator[Lines]:
    """What the server logs during the test, at INFO and above, from any logger."""
    log = Lines()
    loggers = [logging.getLogger(n) for n in ("", "uvicorn", "uvicorn.error", "uvicorn.access")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:  # uvicorn's loggers do not propagate: listen on each
        logger.addHandler(log)
        logger.setLevel(logging.INFO)
    yield log
    for logger, level in zip(loggers, levels, strict=True):
        logger.removeHandler(log)
        logger.setLevel(level)


def held_run(lab: Lab) -> int:
    answer = lab.http.post("/api/runs", json={"preset": "straight", "hold": True},
                           headers=lab.auth("operator"))
    assert answer.status_code == 201, answer.text
    return answer.json()["id"]


def new_user(lab: Lab, name: str, role: str = "viewer") -> tuple[int, str]:
    """A user and a token of theirs."""
    made = lab.http.post("/api/users", json={"name": name, "role": role, "password": PASSWORD},
                         headers=lab.auth())
    assert made.status_code == 201, made.text
    return made.json()["id"], lab.login(name, PASSWORD).json()["access_token"]


# --- bounded input --------------------------------------------------------------------------


NON_FINITE_BODIES = [
    ("/api/users", b'{"name": NaN, "role": "viewer", "password": "%s"}' % PASSWORD.encode(),
     ["body", "name"]),
    ("/api/vehicles", b'{"name": "v", "params": {"mass": Infinity}}', ["body", "params", "mass"]),
    ("/api/profiles", b'{"spec": {"segments": [{"speed": 1}, {"speed": -Infinity}]}}',
     ["body", "spec", "segments", 1, "speed"]),
    ("/api/runs", b'{"preset": "straight", "version": 1e999}', ["body", "version"]),
    ("/api/profiles/preview", b'[1, 2, NaN]', ["body", 2]),
]


@pytest.mark.parametrize(("path", "body", "loc"), NON_FINITE_BODIES)
def test_non_finite_json_numbers_are_422_naming_the_field(lab: Lab, path: str, body: bytes,
                                                          loc: list) -> None:
    before = lab.rows()
    answer = lab.http.post(path, content=body, headers={
        **lab.auth(), "Content-Type": "application/json"})
    assert answer.status_code == 422, answer.text
    (error,) = answer.json()["detail"]
    assert error["loc"] == loc and "finite number" in error["msg"]
    assert lab.rows() == before
    assert PASSWORD not in answer.text


def json_operations() -> list[tuple[str, str]]:
    """Every (method, path) of the API that takes a JSON body, path parameters set to 1."""
    schema = create_app("sqlite://").openapi()
    return [(method.upper(), re.sub(r"\{[^}]+\}", "1", path))
            for path, item in schema["paths"].items() for method, op in item.items()
            if "application/json" in op.get("requestBody", {}).get("content", {})]


@pytest.mark.parametrize(("method", "path"), json_operations())
def test_every_json_body_refuses_non_finite_numbers(lab: Lab, method: str, path: str) -> None:
    before = lab.rows()
    for literal in (b"NaN", b"Infinity", b"-Infinity", b"1e400"):
        body = b'{"ok": 1, "field": {"deep": [0.5, %s]}}' % literal
        answer = lab.http.request(method, path, content=body, headers={
            **lab.auth(), "Content-Type": "application/json"})
        assert answer.status_code == 422, (literal, answer.text)
        assert answer.json()["detail"][0]["loc"] == ["body", "field", "deep", 1]
    assert lab.rows() == before


@pytest.mark.parametrize("depth", [40, 900, 100_000])  # parsed, and past the parser's stack
def test_deeply_nested_json_is_422_not_500(lab: Lab, depth: int) -> None:
    body = b'{"name": "v", "params": {"a": ' + b"[" * depth + b"]" * depth + b"}}"
    answer = lab.http.post("/api/vehicles", content=body, headers={
        **lab.auth("operator"), "Content-Type": "application/json"})
    assert answer.status_code == 422 and "nested too deeply" in answer.text


def test_json_depth_counts_lists_and_objects() -> None:
    assert json_depth(1) == 0 and json_depth([]) == 1 and json_depth({"a": [{"b": 2}]}) == 3


def test_non_finite_path_finds_the_first_one() -> None:
    assert non_finite_path({"a": [1.0, {"b": float("nan")}]}) == ("a", 1, "b")
    assert non_finite_path({"a": [1.0, 2, "NaN", None, True]}) is None


def test_a_body_over_the_limit_is_413(lab: Lab) -> None:
    big = json.dumps({"name": "big", "params": {}, "description": "x" * 1_100_000})
    before = lab.rows()
    answer = lab.http.post("/api/vehicles", content=big, headers={
        **lab.auth("operator"), "Content-Type": "application/json"})
    assert answer.status_code == 413
    assert "at most 1048576 bytes" in answer.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
        for _ in range(20):
            yield b" " * 100_000

    answer = lab.http.post("/api/vehicles", content=chunks(), headers={
        **lab.auth("operator"), "Content-Type": "application/json"})
    assert answer.status_code == 413
    assert lab.rows() == before


def test_the_body_limit_is_configurable(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    url = f"sqlite:///{tmp_path}/small.db"
    with ServerThread(create_app(url, spawn_local_workers=False, max_body_bytes=100)) as server:
        answer = httpx.post(f"{server.url}/api/auth/token",
                            data={"username": "admin", "password": "p" * 200})
        assert answer.status_code == 413 and "at most 100 bytes" in answer.text
    monkeypatch.setenv("TRACKBENCH_MAX_BODY_BYTES", "lots")
    with pytest.raises(ValueError, match="TRACKBENCH_MAX_BODY_BYTES"):
        create_app(url)


def test_text_fields_are_bounded(lab: Lab) -> None:
    vehicle = preset("straight").vehicle.model_dump(mode="json")
    for body, loc in [
        ({"name": "v", "params": vehicle, "description": "d" * 10_001}, ["body", "description"]),
        ({"name": "n" * 201, "params": vehicle}, ["body", "name"]),
    ]:
        answer = lab.http.post("/api/vehicles", json=body, headers=lab.auth("operator"))
        assert answer.status_code == 422 and answer.json()["detail"][0]["loc"] == loc
    answer = lab.http.post("/api/users", json={"name": "long", "role": "viewer",
                                               "password": "p" * 1025}, headers=lab.auth())
    assert answer.status_code == 422 and "at most 1024" in answer.text


@pytest.mark.parametrize(("path", "body", "loc"), [
    ("/api/benches", {"name": "x/y"}, ["body", "name"]),
    ("/api/benches", {"name": "-dash"}, ["body", "name"]),
    ("/api/benches", {"name": "a b"}, ["body", "name"]),
    ("/api/users", {"name": "ev il", "role": "viewer", "password": PASSWORD}, ["body", "name"]),
    ("/api/profiles", {"preset": "straight", "name": "a/b"}, ["body", "name"]),
    ("/api/profiles", {"spec": {**preset("straight").to_dict(), "name": "a\\b"}},
     ["body", "spec", "name"]),
    ("/api/vehicles", {"name": "line\nbreak", "params": {}}, ["body", "name"]),
])
def test_unsafe_names_are_refused(lab: Lab, path: str, body: dict, loc: list) -> None:
    before = lab.rows()
    answer = lab.http.post(path, json=body, headers=lab.auth())
    assert answer.status_code == 422, answer.text
    assert any(e["loc"] == loc for e in answer.json()["detail"]), answer.text
    assert lab.rows() == before


def test_names_stored_before_the_rule_stay_reachable(lab: Lab) -> None:
    from app.storage import BenchRow

    with session_scope(make_sessionmaker(lab.engine)) as session:
        session.add(BenchRow(name="old bench", kind="emulated", config={}, enabled=False))
    answer = lab.http.get("/api/benches/old bench", headers=lab.auth("viewer"))
    assert answer.status_code == 200 and answer.json()["name"] == "old bench"
    assert lab.http.delete("/api/benches/old bench", headers=lab.auth()).status_code == 204


@pytest.mark.parametrize(("path", "body"), [
    ("/api/benches", {"name": "race-bench", "enabled": False}),
    ("/api/vehicles", {"name": "race vehicle",
                       "params": preset("straight").vehicle.model_dump(mode="json")}),
    ("/api/profiles", {"preset": "straight", "name": "race profile"}),
    ("/api/users", {"name": "race-user", "role": "viewer", "password": PASSWORD}),
])
def test_parallel_creates_of_one_name_give_one_201_and_409s(lab: Lab, path: str,
                                                            body: dict) -> None:
    def create(_: int) -> httpx.Response:
        with httpx.Client(base_url=lab.url, timeout=30) as http:
            return http.post(path, json=body, headers=lab.auth())

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(create, range(8)))
    codes = sorted(a.status_code for a in answers)
    assert codes == [201] + [409] * 7, [a.text for a in answers]
    for answer in answers[1:] if answers[0].status_code == 201 else answers:
        if answer.status_code == 409:
            assert f"named {body['name']!r} already exists" in answer.json()["detail"]


def test_parallel_first_runs_of_a_preset_all_queue(lab: Lab) -> None:
    """They race to store the preset's copy (a unique name): none may fail for it."""

    def create(_: int) -> httpx.Response:
        with httpx.Client(base_url=lab.url, timeout=30) as http:
            return http.post("/api/runs", json={"preset": "ramp-steering", "hold": True},
                             headers=lab.auth("operator"))

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(create, range(8)))
    assert [a.status_code for a in answers] == [201] * 8, [a.text for a in answers]
    assert len({a.json()["profile_id"] for a in answers}) == 1


# --- errors and logs leak no secrets -----------------------------------------------------------


def test_no_password_or_token_in_answers_or_logs(lab: Lab, server_log: Lines) -> None:
    secret = "hunter2-but-longer"
    bodies = [
        b'{"name": NaN, "role": "viewer", "password": "%s"}' % secret.encode(),
        b'{"name": "leak", "password": "%s"}' % secret.encode(),  # role missing: body echoed
        b'{"name": "leak", "role": "root", "password": "%s"}' % secret.encode(),
        b'{"name": "leak", "role": "viewer", "password": "%s", "extra": 1}' % secret.encode(),
        b'{"name": "leak", "role": "viewer", "password": "short"}',
    ]
    for body in bodies:
        answer = lab.http.post("/api/users", content=body, headers={
            **lab.auth(), "Content-Type": "application/json"})
        assert answer.status_code == 422, answer.text
        assert secret not in answer.text and '"short"' not in answer.text
    assert lab.login("admin", secret).status_code == 401
    token = lab.tokens["viewer"]
    assert lab.http.get(f"/api/auth/me?token={token}", headers=lab.auth("viewer")).is_success
    run_id = held_run(lab)
    asyncio.run(_hello(lab.ws_url(run_id, f"?token={token}")))
    lines = wait_for_log(server_log, "/api/auth/me?", f"/api/runs/{run_id}/live?")
    assert "token=[redacted]" in lines  # the access log saw those URLs, redacted
    for value in (secret, PASSWORD, *lab.tokens.values()):
        assert value not in lines


def wait_for_log(log: Lines, *needles: str) -> str:
    """The log once every needle is in it (uvicorn logs after it answered)."""
    for _ in range(200):
        lines = "\n".join(log.lines)
        if all(n in lines for n in needles):
            return lines
        time.sleep(0.05)
    raise AssertionError(f"{needles} not logged: {lines[-2000:]}")


async def _hello(url: str, **options: Any) -> dict:
    async with connect(url, **options) as ws:
        return json.loads(await ws.recv())


def test_the_log_filter_redacts_tokens_in_urls() -> None:
    assert redact_url("/api/runs/1/live?rate=5&token=abc-DEF_1&x=2") == \
        "/api/runs/1/live?rate=5&token=[redacted]&x=2"
    record = logging.LogRecord("uvicorn.access", logging.INFO, "", 0, '%s - "%s %s"',
                               ("1.2.3.4", "GET", "/live?token=s3cret"), None)
    RedactTokens().filter(record)
    assert "s3cret" not in record.getMessage() and "token=[redacted]" in record.getMessage()


# --- log-in rate limit --------------------------------------------------------------------------


def test_throttle_backs_off_exponentially_per_user_and_address() -> None:
    now = [0.0]
    throttle = LoginThrottle(base_s=1.0, max_s=8.0, clock=lambda: now[0])
    for _ in range(USER_FREE_FAILURES):
        assert throttle.retry_after("ada", "10.0.0.1") == 0
        throttle.failed("ada", "10.0.0.1")
    assert throttle.retry_after("ada", "10.0.0.1") == 0  # that many failures are free
    throttle.failed("ada", "10.0.0.1")
    assert throttle.retry_after("ada", "10.0.0.1") == 1  # then the backoff starts
    waits = []
    for _ in range(5):
        now[0] += 100
        throttle.failed("ada", "10.0.0.1")
        waits.append(throttle.retry_after("ada", "10.0.0.2"))
    assert waits == [2, 4, 8, 8, 8]  # doubling, capped
    assert throttle.retry_after("bob", "10.0.0.2") == 0  # another user elsewhere: free
    throttle.succeeded("ada")
    assert throttle.retry_after("ada", "10.0.0.2") == 0


def test_failed_logins_get_429_with_retry_after(lab: Lab) -> None:
    new_user(lab, "guessed")
    codes = [lab.login("guessed", f"wrong {i}").status_code
             for i in range(USER_FREE_FAILURES + 1)]
    assert codes == [401] * (USER_FREE_FAILURES + 1)
    answer = lab.login("guessed", PASSWORD)  # even the right password waits now
    assert answer.status_code == 429 and int(answer.headers["Retry-After"]) >= 1
    assert "too many failed log-ins" in answer.json()["detail"]
    assert lab.login("viewer", PASSWORD).status_code == 200  # others are not locked out


def test_the_cli_keeps_the_password_rule(run_cli: Any, tmp_path: Any,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    url = f"sqlite:///{tmp_path}/cli.db"
    monkeypatch.setattr(sys, "stdin", io.StringIO("x\n"))
    result = run_cli("users", "add", "ida", "--role", "viewer", "--password-stdin",
                     "--database", url)
    assert result.code == 2 and "at least 8 characters" in result.err
    result = run_cli("users", "add", "i/da", "--role", "viewer", "--password-stdin",
                     "--database", url)
    assert result.code == 2 and "not a valid user name" in result.err


# --- WebSocket authentication and session ends ---------------------------------------------------


def test_websocket_token_in_the_subprotocol(lab: Lab) -> None:
    run_id = held_run(lab)
    url = lab.ws_url(run_id)

    async def talk() -> tuple[str | None, dict]:
        async with connect(url, subprotocols=["trackbench",
                                              f"bearer.{lab.tokens['viewer']}"]) as ws:
            return ws.subprotocol, json.loads(await ws.recv())

    protocol, hello = asyncio.run(talk())
    assert protocol == "trackbench" and hello["type"] == "hello" and hello["run_id"] == run_id
    with pytest.raises(InvalidStatus) as refused:
        asyncio.run(_hello(url, subprotocols=["trackbench", "bearer.forged"]))
    assert refused.value.response.status_code == 401


def test_websocket_token_in_the_first_message(lab: Lab) -> None:
    url = lab.ws_url(held_run(lab))

    async def talk(first: str) -> Any:
        async with connect(url, subprotocols=["trackbench"]) as ws:
            await ws.send(first)
            try:
                return json.loads(await ws.recv())
            except ConnectionClosed as closed:
                return closed.rcvd.code, closed.rcvd.reason

    hello = asyncio.run(talk(json.dumps({"type": "auth", "token": lab.tokens["viewer"]})))
    assert hello["type"] == "hello"
    code, reason = asyncio.run(talk(json.dumps({"type": "auth", "token": "forged"})))
    assert code == 4401 and "invalid token" in reason
    code, reason = asyncio.run(talk("hello?"))
    assert code == 4401 and "first message" in reason


def _closed_by_server(url: str, token: str, action: Any) -> tuple[int, str]:
    """Open a live socket with ``token``, run ``action`` once it streams; how it closed."""

    async def watch() -> tuple[int, str]:
        async with connect(url, subprotocols=["trackbench", f"bearer.{token}"]) as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
            await asyncio.to_thread(action)
            try:
                async with asyncio.timeout(10):  # generous: the server checks every 0.5 s
                    while True:
                        await ws.recv()
            except ConnectionClosed as closed:
                return closed.rcvd.code, closed.rcvd.reason
        raise AssertionError("not closed")

    return asyncio.run(watch())


def test_revoking_a_token_closes_its_open_socket(lab: Lab) -> None:
    _, token = new_user(lab, "revoked")
    url = lab.ws_url(held_run(lab))

    def revoke() -> None:
        answer = lab.http.post("/api/auth/revoke", headers={"Authorization": f"Bearer {token}"})
        assert answer.status_code == 204

    code, reason = _closed_by_server(url, token, revoke)
    assert code == 4401 and "log in again" in reason


@pytest.mark.parametrize("change", [{"active": False}, {"role": "operator"},
                                    {"password": "a new password"}])
def test_changing_a_user_closes_their_sockets(lab: Lab, change: dict) -> None:
    user_id, token = new_user(lab, f"changed-{next(iter(change))}")

    def patch() -> None:
        answer = lab.http.patch(f"/api/users/{user_id}", json=change, headers=lab.auth())
        assert answer.status_code == 200, answer.text

    code, _ = _closed_by_server(lab.ws_url(held_run(lab)), token, patch)
    assert code == 4401


def test_a_password_change_ends_the_users_other_tokens(lab: Lab) -> None:
    user_id, first = new_user(lab, "rotates", role="admin")
    second = lab.login("rotates", PASSWORD).json()["access_token"]
    answer = lab.http.patch(f"/api/users/{user_id}", json={"password": "brand new password"},
                            headers={"Authorization": f"Bearer {first}"})
    assert answer.status_code == 200
    me = "/api/auth/me"
    assert lab.http.get(me, headers={"Authorization": f"Bearer {second}"}).status_code == 401
    assert lab.http.get(me, headers={"Authorization": f"Bearer {first}"}).status_code == 200
    assert lab.login("rotates", "brand new password").status_code == 200


# --- headers -------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ["/console/", "/docs", "/api/health", "/docs/oauth2-redirect"])
def test_security_headers(lab: Lab, path: str) -> None:
    answer = lab.http.get(path)
    assert answer.status_code == 200
    csp = answer.headers["Content-Security-Policy"]
    assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert "'unsafe-inline'" not in csp and "'unsafe-eval'" not in csp
    assert answer.headers["X-Frame-Options"] == "DENY"
    assert answer.headers["X-Content-Type-Options"] == "nosniff"
    assert answer.headers["Referrer-Policy"] == "no-referrer"
    if path != "/api/health":  # pages with inline scripts allow exactly those, by hash
        assert "'sha256-" in csp


def test_console_and_docs_run_under_their_csp(lab: Lab) -> None:
    from playwright.sync_api import sync_playwright

    from tests.test_console import CHROMIUM

    run_id = held_run(lab)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        page = browser.new_page()
        violations: list[str] = []
        page.on("console", lambda m: violations.append(m.text)
                if "Content Security Policy" in m.text else None)
        page.goto(f"{lab.url}/docs")
        page.wait_for_selector(".opblock")
        page.goto(f"{lab.url}/console/")
        page.fill("#username", "viewer")
        page.fill("#password", PASSWORD)
        page.click("button[type=submit]")
        page.wait_for_selector("#benches .bench")  # modules, styles and the API: all 'self'
        hello = page.evaluate("""([url, token]) => new Promise((resolve) => {
            const ws = new WebSocket(url, ["trackbench", "bearer." + token]);
            ws.onmessage = (event) => resolve(JSON.parse(event.data).type);
            ws.onerror = () => resolve("refused");
        })""", [lab.ws_url(run_id), lab.tokens["viewer"]])
        browser.close()
    assert hello == "hello"  # the same-origin WebSocket is 'self' for connect-src
    assert not violations, violations


# --- a run without samples --------------------------------------------------------------------


def test_a_run_without_samples_answers_trace_and_export_alike(lab: Lab) -> None:
    run_id = held_run(lab)
    for path, params in [("trace", {}), ("export", {"format": "csv"})]:
        answer = lab.http.get(f"/api/runs/{run_id}/{path}", params=params,
                              headers=lab.auth("viewer"))
        assert answer.status_code == 409 and "has no trace yet" in answer.text
    with session_scope(make_sessionmaker(lab.engine)) as session:
        transition(session.get(Run, run_id), "running")
    with TraceWriter(lab.engine, run_id, TRACE_CHANNELS):
        pass  # started, stopped before its first sample
    with session_scope(make_sessionmaker(lab.engine)) as session:
        transition(session.get(Run, run_id), "aborted")
    trace = lab.http.get(f"/api/runs/{run_id}/trace", params={"start": 0, "end": 1},
                         headers=lab.auth("viewer"))
    assert trace.status_code == 200
    assert trace.json()["time"] == [] and trace.json()["n_samples"] == 0
    for fmt in ("csv", "parquet", "mat", "mf4"):
        export = lab.http.get(f"/api/runs/{run_id}/export", params={"format": fmt},
                              headers=lab.auth("viewer"))
        assert export.status_code == 200, (fmt, export.text)
    csv = lab.http.get(f"/api/runs/{run_id}/export", params={"format": "csv"},
                       headers=lab.auth("viewer")).text
    rows = [line for line in csv.splitlines() if not line.startswith("# ")]  # record header
    assert rows[0].startswith("time [s],") and len(rows) == 1


def test_env_files_are_ignored_by_git() -> None:
    import subprocess
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    for name in (".env", ".env.local"):
        ignored = subprocess.run(["git", "check-ignore", "-q", name], cwd=repo, check=False)
        assert ignored.returncode == 0, f"{name} is not ignored"

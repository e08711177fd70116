"""The test-management server: the FastAPI app, its start-up and shut-down, and ``serve``.

``create_app`` migrates the database to the newest schema, creates the first admin when there
is no user yet (printing the one-time password), starts the scheduler (which starts one worker
per bench) and mounts the API under ``/api``; the OpenAPI docs are at ``/docs``, with Swagger
UI served from ``web/node_modules`` (no CDN: benches are often offline).
``serve`` runs it with uvicorn; ``ServerThread`` runs it in a background thread (tests,
benchmarks, notebooks).
"""

from __future__ import annotations

import os
import secrets
import socket
import sys
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import uvicorn
from fastapi import FastAPI, HTTPException, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse
from sqlalchemy import Engine, func, select

from app import __version__
from app.api import API_PREFIX, build_router
from app.api.answer_cache import AnswerCache
from app.api.errors import install_error_handlers, not_found
from app.api.security import (
    DEFAULT_MAX_BODY_BYTES,
    RequestGuard,
    content_security_policy,
    install_log_redaction,
    script_hashes,
)
from app.api.throttle import LoginThrottle
from app.api.token_checks import TokenChecks
from app.chamber_run import start_emulator, stop_emulator
from app.console import PUBLIC, WEB, mount_console
from app.settings import load_settings
from app.storage import (
    Role,
    User,
    create_user,
    make_engine,
    make_sessionmaker,
    session_scope,
    upgrade,
)
from app.storage import database_url as resolve_url

ADMIN_NAME = "admin"
DOCS_PATH = "/docs"
SWAGGER_DIST = WEB / "node_modules" / "swagger-ui-dist"
# The only files of swagger-ui-dist that /docs loads, served under /docs/assets/.
DOCS_ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "favicon-32x32.png")
ENV_MAX_BODY = "TRACKBENCH_MAX_BODY_BYTES"

DESCRIPTION = """Test management for a dual-side load-simulation bench for tracked vehicles.

Log in with `POST /api/auth/token` (OAuth2 password form); send the token as
`Authorization: Bearer <token>`. Roles: **viewer** reads, **operator** also runs tests, aborts,
e-stops and keeps profiles, vehicles and soils, **admin** also keeps benches and users.
Live frames: WebSocket `/api/runs/{id}/live?rate=HZ`, the token in the subprotocol
`bearer.<token>` beside `trackbench`, or in a first message (see docs/server.md).
"""


def bootstrap_admin(engine: Engine, login_url: str | None = None,
                    out: Callable[[str], Any] = print) -> str | None:
    """On a database without users, create ``admin`` with a random password and print it once.

    Returns the password (None if there were users). Nothing secret is stored but its hash.
    """
    sessions = make_sessionmaker(engine)
    with session_scope(sessions) as session:
        if session.scalar(select(func.count(User.id))):
            return None
        password = secrets.token_urlsafe(12)
        create_user(session, ADMIN_NAME, Role.ADMIN, password)
    where = f" at {login_url}" if login_url else ""
    out(f"trackbench: first start, created the user {ADMIN_NAME!r} with the password "
        f"{password}\n  log in{where}; this password is shown only once (change it with "
        f"PATCH {API_PREFIX}/users/{{id}}, add users with `trackbench users add`)")
    return password


def create_app(
    database_url: str | None = None,
    *,
    scheduler: Any = None,
    worker_address: tuple[str, int] = ("127.0.0.1", 0),
    authkey: bytes | None = None,
    spawn_local_workers: bool = True,
    login_url: str | None = None,
    migrate: bool = True,
    max_body_bytes: int | None = None,
) -> FastAPI:
    """The app on ``database_url`` (default: $TRACKBENCH_DATABASE, else var/trackbench.db).

    ``scheduler``: a ready-made scheduler (started and stopped with the app); by default an
    ``app.scheduler.Scheduler`` on the app's engine with ``worker_address``, ``authkey`` and
    ``spawn_local_workers``. ``login_url`` is printed with the first admin's password.
    ``max_body_bytes``: larger request bodies are refused with 413 (default:
    $TRACKBENCH_MAX_BODY_BYTES, else 1 MiB).
    """
    url = resolve_url(database_url)
    body_limit = max_body_bytes or _env_body_limit()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_log_redaction()  # after uvicorn configured its loggers
        if migrate:
            upgrade(url)
        engine = make_engine(url)
        app.state.engine = engine
        app.state.sessions = make_sessionmaker(engine)
        bootstrap_admin(engine, login_url)
        app.state.scheduler = scheduler or _default_scheduler(
            engine, worker_address, authkey, spawn_local_workers)
        emulator = start_emulator(load_settings().chamber) if spawn_local_workers else None
        app.state.scheduler.start()
        try:
            yield
        finally:
            app.state.scheduler.stop()
            stop_emulator(emulator)  # the default bench's emulated chamber PLC, if it has one
            engine.dispose()

    app = FastAPI(
        title="trackbench", version=__version__, description=DESCRIPTION, lifespan=lifespan,
        openapi_url=f"{API_PREFIX}/openapi.json", docs_url=None, redoc_url=None,
        separate_input_output_schemas=False,  # one schema per model (see app.api.schemas)
    )
    app.state.database_url = url
    app.state.login_throttle = LoginThrottle()
    app.state.trace_answers = AnswerCache()
    app.state.token_checks = TokenChecks()
    app.add_middleware(RequestGuard, max_body_bytes=body_limit, csp=console_csp())
    app.include_router(build_router())
    install_error_handlers(app)
    mount_console(app)
    mount_docs(app)
    return app


def _env_body_limit() -> int:
    text = os.environ.get(ENV_MAX_BODY, "").strip()
    if not text:
        return DEFAULT_MAX_BODY_BYTES
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"${ENV_MAX_BODY}: must be a positive number of bytes, got {text!r}")
    return int(text)


def console_csp(index: Path = PUBLIC / "index.html") -> str:
    """The CSP of every answer: self only, plus the console page's inline import map."""
    html = index.read_text(encoding="utf-8") if index.is_file() else ""
    return content_security_policy(script_hashes(html))


def mount_docs(app: FastAPI, dist: Path = SWAGGER_DIST) -> None:
    """Swagger UI at ``/docs`` like FastAPI's default, but its JS and CSS come from ``dist``
    (``web/node_modules/swagger-ui-dist``) instead of a CDN. Without it, 503 (not a crash)."""

    def asset_file(name: str) -> Path:
        path = dist / name
        if not path.is_file():
            raise HTTPException(503, f"Swagger UI is not installed ({path} is missing): "
                                     f"run `make install`")
        return path

    def docs(request: Request) -> HTMLResponse:
        asset_file("swagger-ui-bundle.js")  # 503 rather than a page that cannot work
        root = request.scope.get("root_path", "").rstrip("/")
        assets = f"{root}{DOCS_PATH}/assets"
        page = get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} API",
            swagger_js_url=f"{assets}/swagger-ui-bundle.js",
            swagger_css_url=f"{assets}/swagger-ui.css",
            swagger_favicon_url=f"{assets}/favicon-32x32.png",
            oauth2_redirect_url=f"{root}{app.swagger_ui_oauth2_redirect_url}",
            init_oauth=app.swagger_ui_init_oauth, swagger_ui_parameters=app.swagger_ui_parameters)
        return with_inline_scripts_allowed(page)

    def asset(name: str) -> FileResponse:
        if name not in DOCS_ASSETS:  # only these, not the whole of node_modules
            not_found(f"docs asset {name!r}")
        return FileResponse(asset_file(name))

    app.add_api_route(DOCS_PATH, docs, methods=["GET"], include_in_schema=False)
    app.add_api_route(f"{DOCS_PATH}/assets/{{name}}", asset, methods=["GET"],
                      include_in_schema=False)
    def oauth2_redirect() -> HTMLResponse:
        return with_inline_scripts_allowed(get_swagger_ui_oauth2_redirect_html())

    app.add_api_route(str(app.swagger_ui_oauth2_redirect_url), oauth2_redirect,
                      methods=["GET"], include_in_schema=False)


def with_inline_scripts_allowed(page: HTMLResponse) -> HTMLResponse:
    """``page`` with a CSP that lets its own inline scripts (by hash) and no others run."""
    html = bytes(page.body).decode("utf-8")
    page.headers["Content-Security-Policy"] = content_security_policy(script_hashes(html))
    return page


def _default_scheduler(engine: Engine, address: tuple[str, int], authkey: bytes | None,
                       spawn_local_workers: bool) -> Any:
    from app.scheduler import Scheduler

    return Scheduler(engine, worker_address=address, authkey=authkey,
                     spawn_local_workers=spawn_local_workers)


def serve(host: str = "127.0.0.1", port: int = 8000, database_url: str | None = None,
          **options: Any) -> None:
    """Run the server with uvicorn until interrupted; ``options`` go to ``create_app``."""
    shown = "localhost" if host in ("0.0.0.0", "::") else host
    url = f"http://{shown}:{port}"
    app = create_app(database_url, login_url=f"{url}/console/", **options)
    print(f"trackbench {__version__}: serving on {url} (console {url}/console/, "
          f"API {url}{API_PREFIX}, docs {url}/docs)", file=sys.stderr, flush=True)
    uvicorn.run(app, host=host, port=port, log_level="info", ws="websockets-sansio")


class ServerThread:
    """Uvicorn serving ``app`` on ``host`` and a free port, in a daemon thread.

    Use as a context manager: ``with ServerThread(app) as server: httpx.get(server.url + ...)``.
    Start-up (migrations, scheduler) has finished when ``__enter__`` returns.
    """

    def __init__(self, app: FastAPI, host: str = "127.0.0.1", port: int = 0,
                 startup_timeout: float = 60.0, log_level: str = "warning") -> None:
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._socket.bind((host, port))
        self.host, self.port = self._socket.getsockname()[:2]
        self.url = f"http://{self.host}:{self.port}"
        config = uvicorn.Config(app, log_level=log_level, ws="websockets-sansio",
                                lifespan="on")
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._run, name="uvicorn", daemon=True)
        self._timeout = startup_timeout

    def _run(self) -> None:
        self.server.run(sockets=[self._socket])

    def start(self) -> ServerThread:
        self._thread.start()
        deadline = threading.Event()
        for _ in range(int(self._timeout / 0.02)):
            if self.server.started or not self._thread.is_alive():
                break
            deadline.wait(0.02)
        if not self.server.started:
            self.stop()
            raise RuntimeError(f"the server did not start within {self._timeout} s")
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self._thread.join(timeout=30)
        self._socket.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *_: Any) -> None:
        self.stop()

"""`trackbench serve` and `trackbench db upgrade` on a database URL: SQLite and PostgreSQL work
alike; a database that cannot be reached is one clear error (exit 2) and nothing starts."""

from __future__ import annotations

import os
import subprocess
import sys

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.engine import make_url

from app.storage import (
    BenchRow,
    current_revision,
    head_revision,
    make_engine,
    make_sessionmaker,
    upgrade,
)
from tests.conftest import Databases
from tests.postgres import answers, fresh_database, private_server
from tests.server_process import REPO, Server, free_port

pytestmark = pytest.mark.integration


def trackbench(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "app.cli", *argv], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


def test_db_upgrade_migrates_an_empty_database(empty_database_url: str) -> None:
    result = trackbench("db", "upgrade", "--database", empty_database_url)
    assert result.returncode == 0, result.stderr
    assert f"database at revision {head_revision()}" in result.stdout
    assert current_revision(empty_database_url) == head_revision()


def test_serve_on_postgresql_works_as_on_sqlite(databases: Databases) -> None:
    with databases.new("postgresql", migrated=False) as url:
        server = Server(url).start()  # migrates, creates the admin and the emulated bench
        try:
            health = httpx.get(f"{server.url}/api/health", timeout=10).json()
            assert health["database_revision"] == head_revision()
            token = httpx.post(f"{server.url}/api/auth/token", timeout=10, data={
                "username": "admin", "password": server.admin_password}).json()["access_token"]
            benches = httpx.get(f"{server.url}/api/benches", timeout=10,
                                headers={"Authorization": f"Bearer {token}"}).json()
            assert [bench["name"] for bench in benches] == ["emulated"]
        finally:
            server.stop()
        engine = make_engine(url)
        with make_sessionmaker(engine)() as session:
            assert session.scalars(select(BenchRow.name)).all() == ["emulated"]
        engine.dispose()


@pytest.mark.parametrize("command", [["serve"], ["db", "upgrade"]])
def test_an_unreachable_database_is_one_clear_error(command: list[str]) -> None:
    port, web = free_port(), free_port()  # nothing listens on port
    url = f"postgresql+psycopg://postgres@127.0.0.1:{port}/labdb"
    extra = ["--port", str(web)] if command == ["serve"] else []
    result = trackbench(*command, "--database", url, *extra)
    assert result.returncode == 2
    assert f"cannot connect to the database 'labdb' on host '127.0.0.1:{port}'" in result.stderr
    assert "Traceback" not in result.stderr and "serving on" not in result.stderr
    with pytest.raises(httpx.ConnectError):  # nothing started
        httpx.get(f"http://127.0.0.1:{web}/api/health", timeout=2)


def test_a_database_url_without_a_driver_is_named() -> None:
    result = trackbench("db", "upgrade", "--database", "nosuchdb://host/db")
    assert result.returncode == 2
    assert "database URL 'nosuchdb://host/db'" in result.stderr


def test_a_private_server_starts_from_the_debian_binaries() -> None:
    # What the fixtures fall back to on a machine with no server: initdb + pg_ctl, then gone.
    with private_server() as admin:
        with fresh_database(admin) as url:
            assert answers(url) and url != admin
            upgrade(url)
            assert current_revision(url) == head_revision()
        assert not answers(url)  # dropped
        port = make_url(admin).port
    with pytest.raises(httpx.ConnectError):  # stopped: nothing listens on its port any more
        httpx.get(f"http://127.0.0.1:{port}/", timeout=2)

"""A PostgreSQL server for the tests, and one fresh database per test.

The server is, in order: the one named by $TRACKBENCH_TEST_POSTGRES (a SQLAlchemy URL of a role
that may CREATE DATABASE), else one answering on 127.0.0.1:5432 (trust auth as postgres or root),
else a private one started from Debian's postgresql binaries (initdb + pg_ctl in a temporary
directory on a free port, as an unprivileged user when the tests run as root).
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

TEST_POSTGRES_ENV = "TRACKBENCH_TEST_POSTGRES"
DRIVER = "postgresql+psycopg"
LOCAL_USERS = ("postgres", "root")


def answers(url: str) -> bool:
    """True if a connection to ``url`` succeeds within two seconds."""
    engine = create_engine(url, connect_args={"connect_timeout": 2})
    try:
        with engine.connect():
            return True
    except Exception:
        return False
    finally:
        engine.dispose()


def local_server_url() -> str | None:
    """The URL of a trust-auth server on 127.0.0.1:5432, or None if none answers."""
    with socket.socket() as probe:
        probe.settimeout(1)
        if probe.connect_ex(("127.0.0.1", 5432)) != 0:
            return None
    for user in LOCAL_USERS:
        url = f"{DRIVER}://{user}@127.0.0.1:5432/postgres"
        if answers(url):
            return url
    return None


def postgres_binaries() -> Path:
    """The bin/ directory of the newest Debian postgresql package installed."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=_major_version)
    if not found:
        raise RuntimeError(
            "no PostgreSQL for the tests: set $TRACKBENCH_TEST_POSTGRES, run one on "
            "127.0.0.1:5432, or install Debian's postgresql package (make install does)"
        )
    return Path(found[-1]).parent


def _major_version(initdb: str) -> int:
    version = Path(initdb).parts[-3]
    return int(version) if version.isdigit() else 0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _as_user(user: str | None, argv: list[str]) -> list[str]:
    return ["runuser", "-u", user, "--", *argv] if user else argv


@contextmanager
def private_server() -> Iterator[str]:
    """A throw-away server in a temporary directory; yields its admin URL, stops it after."""
    binaries = postgres_binaries()
    # PostgreSQL refuses to run as root: then the server belongs to nobody.
    user = "nobody" if os.geteuid() == 0 else None
    role = user or pwd.getpwuid(os.geteuid()).pw_name
    home = Path(tempfile.mkdtemp(prefix="trackbench-pg-"))
    data = home / "data"
    port = free_port()
    if user:
        shutil.chown(home, user)
    try:
        subprocess.run(
            _as_user(user, [str(binaries / "initdb"), "-D", str(data), "-A", "trust",
                            "-U", role, "--no-sync"]),
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        options = f"-k {home} -h 127.0.0.1 -p {port} -F"  # -F: no fsync, a test server
        subprocess.run(
            _as_user(user, [str(binaries / "pg_ctl"), "-D", str(data), "-o", options,
                            "-l", str(home / "log"), "-w", "start"]),
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        try:
            yield f"{DRIVER}://{role}@127.0.0.1:{port}/postgres"
        finally:
            subprocess.run(
                _as_user(user, [str(binaries / "pg_ctl"), "-D", str(data), "-m", "immediate",
                                "stop"]),
                capture_output=True, timeout=60,
            )  # fmt: skip
    finally:
        shutil.rmtree(home, ignore_errors=True)


@contextmanager
def postgres_server() -> Iterator[str]:
    """The admin URL of a server for the tests (see the module docstring for which)."""
    named = os.environ.get(TEST_POSTGRES_ENV)
    if named:
        yield named
        return
    local = local_server_url()
    if local:
        yield local
        return
    with private_server() as url:
        yield url


def _autocommit(admin_url: str, statement: str) -> None:
    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as connection:
            connection.execute(text(statement))
    finally:
        engine.dispose()


@contextmanager
def fresh_database(admin_url: str, template: str | None = None) -> Iterator[str]:
    """A new database with a random name (a copy of ``template`` if given); dropped after."""
    name = f"trackbench_test_{secrets.token_hex(6)}"
    copy = f" TEMPLATE {template}" if template else ""
    _autocommit(admin_url, f"CREATE DATABASE {name}{copy}")
    try:
        yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    finally:
        _autocommit(admin_url, f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")

"""Engines, sessions and migrations.

``make_engine`` gives every SQLite connection WAL mode (readers never block the writer: the API
can query a trace while the bench worker's storage appends to it), enforced foreign keys and
``synchronous=NORMAL`` (in WAL mode a commit is still atomic and survives a process crash; only
a power cut can lose the last commits). PostgreSQL needs only its URL,
``postgresql+psycopg://USER[:PASSWORD]@HOST[:PORT]/DB`` (psycopg 3; ``postgresql://`` means the
same). ``check_connection`` turns a database that cannot be reached into one clear error.

The schema is created and changed only by Alembic (``migrations/``): ``upgrade(url)`` here, or
``alembic upgrade head`` from the repository root.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.settings import DEFAULT_DATABASE_URL as DEFAULT_DATABASE_URL  # re-exported
from app.settings import env_name, load_settings

REPO_ROOT = Path(__file__).resolve().parents[2]
MIGRATIONS_DIR = REPO_ROOT / "migrations"
DATABASE_URL_ENV = env_name("database_url")  # read by migrations/env.py when no URL is given
CONNECT_TIMEOUT = 5  # seconds check_connection waits for a database server


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")  # stays "memory" for in-memory databases
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()


def make_engine(url: str, **options: Any) -> Engine:
    """An engine for ``url``; for SQLite with WAL, foreign keys and synchronous=NORMAL.

    The parent directory of a SQLite file is created if missing. ``options`` go to
    ``sqlalchemy.create_engine``.
    """
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database or ""
        if database and database != ":memory:" and not database.startswith("file:"):
            Path(database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, **options)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def describe(url: str) -> str:
    """Where ``url`` points, for messages: the file of SQLite, else the host and database."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        return f"SQLite database {parsed.database or ':memory:'!r}"
    host = parsed.host or "localhost"
    if parsed.port:
        host = f"{host}:{parsed.port}"
    return f"database {parsed.database!r} on host {host!r}"


def check_connection(url: str) -> None:
    """Connect once to ``url``; a ValueError naming the host and database if that fails."""
    try:
        parsed = make_url(url)
        options = {} if parsed.get_backend_name() == "sqlite" else {
            "connect_args": {"connect_timeout": CONNECT_TIMEOUT}}
        engine = make_engine(url, **options)
    except (ArgumentError, ImportError) as exc:
        raise ValueError(f"database URL {url!r}: {exc}") from None
    try:
        with engine.connect():
            pass
    except DBAPIError as exc:
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise ValueError(f"cannot connect to the {describe(url)}: {reason}") from None
    finally:
        engine.dispose()


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Sessions that keep loaded objects usable after commit (``expire_on_commit=False``)."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that commits if the block succeeds and rolls back if it raises."""
    with factory() as session, session.begin():
        yield session


def alembic_config(url: str) -> Config:
    """An Alembic config for ``migrations/`` and ``url``, without reading alembic.ini."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    # Passed as an attribute, not an option: ConfigParser would interpolate '%' in passwords.
    config.attributes["url"] = url
    return config


def upgrade(url: str, revision: str = "head") -> None:
    """Migrate the database at ``url`` up to ``revision`` (creates a fresh database's schema)."""
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str) -> None:
    """Migrate the database at ``url`` down to ``revision`` (``"base"`` drops everything)."""
    command.downgrade(alembic_config(url), revision)


def current_revision(url: str) -> str | None:
    """The migration revision the database is at (None for an empty database)."""
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def head_revision() -> str:
    """The newest migration revision in ``migrations/``."""
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    if head is None:
        raise RuntimeError(f"no migrations found in {MIGRATIONS_DIR}")
    return head


def database_url(url: str | None = None) -> str:
    """``url`` if given, else $TRACKBENCH_DATABASE, else the default SQLite file."""
    return url or load_settings().database_url

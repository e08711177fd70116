"""Fixtures shared by the test suite."""

from __future__ import annotations

import secrets
import shutil
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import NamedTuple

import pytest
from sqlalchemy.engine import make_url

from app.cli import main
from app.storage import upgrade
from tests.postgres import fresh_database, postgres_server


class CliResult(NamedTuple):
    code: int
    out: str
    err: str


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., CliResult]:
    """Run ``trackbench ARGS...`` in-process (fast) and return its exit code, stdout, stderr."""

    def run(*argv: str) -> CliResult:
        code = main(list(argv))
        captured = capsys.readouterr()
        return CliResult(code, captured.out, captured.err)

    return run


# --- databases: every storage and API test runs on SQLite and on PostgreSQL ------------------

BACKENDS = ["sqlite", "postgresql"]


class Databases:
    """Fresh databases, migrated to head or empty, on either backend.

    A migrated database is a copy of one migrated once per session (a file copy for SQLite,
    ``CREATE DATABASE ... TEMPLATE`` for PostgreSQL): fast, and no test sees another's data.
    """

    def __init__(self, directory: Path, stack: ExitStack) -> None:
        self.directory = directory
        self.stack = stack
        self._admin: str | None = None
        self._templates: dict[str, str] = {}

    def postgres_admin(self) -> str:
        if self._admin is None:
            self._admin = self.stack.enter_context(postgres_server())
        return self._admin

    def _template(self, backend: str) -> str:
        if backend not in self._templates:
            if backend == "sqlite":
                path = self.directory / "template.db"
                upgrade(f"sqlite:///{path}")
                self._templates[backend] = str(path)
            else:
                url = self.stack.enter_context(fresh_database(self.postgres_admin()))
                upgrade(url)
                self._templates[backend] = make_url(url).database
        return self._templates[backend]

    @contextmanager
    def new(self, backend: str, migrated: bool = True) -> Iterator[str]:
        """The URL of a new database (at head if ``migrated``), removed afterwards."""
        if backend == "sqlite":
            path = self.directory / f"{secrets.token_hex(6)}.db"
            if migrated:
                shutil.copyfile(self._template(backend), path)
            yield f"sqlite:///{path}"
            for leftover in self.directory.glob(f"{path.name}*"):
                leftover.unlink()
            return
        template = self._template(backend) if migrated else None
        with fresh_database(self.postgres_admin(), template) as url:
            yield url


@pytest.fixture(scope="session")
def databases(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Databases]:
    with ExitStack() as stack:
        yield Databases(tmp_path_factory.mktemp("databases"), stack)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def database_url(databases: Databases, backend: str) -> Iterator[str]:
    """A fresh database migrated to head, on each backend in turn."""
    with databases.new(backend) as url:
        yield url


@pytest.fixture
def empty_database_url(databases: Databases, backend: str) -> Iterator[str]:
    """A fresh empty database (no schema), on each backend in turn."""
    with databases.new(backend, migrated=False) as url:
        yield url


CATEGORIES = ("unit", "integration", "browser", "fuzz")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test carries one of the category markers (a module's ``pytestmark``), so that
    ``-m unit`` and the like select what they say."""
    unmarked = sorted({item.module.__name__ for item in items
                       if not any(item.get_closest_marker(c) for c in CATEGORIES)})
    if unmarked:
        raise pytest.UsageError(f"test modules without a category marker "
                                f"({', '.join(CATEGORIES)}): {', '.join(unmarked)}")

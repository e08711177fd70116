"""Fixtures shared by the test suite."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import pytest

from app.cli import main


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


CATEGORIES = ("unit", "integration", "browser", "fuzz")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test carries one of the category markers (a module's ``pytestmark``), so that
    ``-m unit`` and the like select what they say."""
    unmarked = sorted({item.module.__name__ for item in items
                       if not any(item.get_closest_marker(c) for c in CATEGORIES)})
    if unmarked:
        raise pytest.UsageError(f"test modules without a category marker "
                                f"({', '.join(CATEGORIES)}): {', '.join(unmarked)}")

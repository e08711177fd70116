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

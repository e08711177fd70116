"""The ``trackbench`` command line: parsing, error reporting, and the figures command."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import pytest

import app

pytestmark = pytest.mark.unit


def test_version_prints_package_version(run_cli):
    result = run_cli("--version")
    assert result.code == 0
    assert result.out.strip() == f"trackbench {app.__version__}"


def test_no_command_is_a_usage_error(run_cli):
    result = run_cli()
    assert result.code == 2
    assert "usage: trackbench" in result.err
    assert "required" in result.err


def test_unknown_command_is_a_usage_error(run_cli):
    result = run_cli("frobnicate")
    assert result.code == 2
    assert "usage: trackbench" in result.err
    assert "invalid choice: 'frobnicate'" in result.err
    assert "figures" in result.err  # the message lists the commands that do exist


def test_figures_without_a_name_says_which_argument_is_missing(run_cli):
    result = run_cli("figures")
    assert result.code == 2
    assert "usage: trackbench figures" in result.err
    assert "the following arguments are required: figure" in result.err
    assert "fig6" in result.err  # the usage line shows the valid names


def test_figures_unknown_name_is_rejected(run_cli):
    result = run_cli("figures", "fig99", "--out", "x")
    assert result.code == 2
    assert "invalid choice: 'fig99'" in result.err


def test_figures_requires_an_output_directory(run_cli):
    result = run_cli("figures", "fig6")
    assert result.code == 2
    assert "--out" in result.err


@pytest.fixture
def fake_figures(monkeypatch):
    """Stand in for app.figures, so these tests check the CLI's wiring and not the physics."""
    module = types.ModuleType("app.figures")
    module.calls = []

    def write_fig6(out_dir: Path, progress: bool = True) -> list[Path]:
        module.calls.append((out_dir, progress))
        return [out_dir / "fig6_A.png", out_dir / "fig6.csv"]

    module.write_fig6 = write_fig6
    monkeypatch.setitem(sys.modules, "app.figures", module)
    return module


def test_figures_fig6_calls_the_writer_and_lists_the_files(run_cli, fake_figures, tmp_path):
    result = run_cli("figures", "fig6", "--out", str(tmp_path))
    assert result.code == 0
    assert fake_figures.calls == [(tmp_path, True)]
    assert result.out.splitlines() == [str(tmp_path / "fig6_A.png"), str(tmp_path / "fig6.csv")]


def test_figures_no_progress_is_passed_on(run_cli, fake_figures, tmp_path):
    run_cli("figures", "fig6", "--out", str(tmp_path), "--no-progress")
    assert fake_figures.calls == [(tmp_path, False)]


def test_value_error_is_reported_without_traceback(run_cli, fake_figures, tmp_path):
    def broken(out_dir: Path, progress: bool = True) -> list[Path]:
        raise ValueError("slope must be below the friction limit")

    fake_figures.write_fig6 = broken
    result = run_cli("figures", "fig6", "--out", str(tmp_path))
    assert result.code == 2
    assert result.err == "error: slope must be below the friction limit\n"
    assert "Traceback" not in result.err

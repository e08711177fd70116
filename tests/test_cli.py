"""The ``trackbench`` command line: parsing, error reporting, and the figures command."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

import app


def test_version_prints_package_version(run_cli):
    result = run_cli("--version")
    assert result.code == 0
    assert result.out.strip() == f"trackbench {app.__version__}"


def test_installed_metadata_matches_package_version():
    # make install installs it (editable): a missing package is a broken set-up, not a skip
    assert importlib.metadata.version("trackbench") == app.__version__


def test_console_script_runs():
    # The entry point declared in pyproject.toml, next to this interpreter when installed.
    script = Path(sys.executable).parent / "trackbench"
    assert script.exists(), f"{script} missing: run make install"
    done = subprocess.run([script, "--version"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    assert done.stdout.strip() == f"trackbench {app.__version__}"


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


def test_the_app_keeps_blas_single_threaded():
    """Importing the app before numpy leaves OpenBLAS without a busy-waiting worker thread
    (one thread in the process, where numpy alone starts one per core), unless the user set
    OPENBLAS_NUM_THREADS."""
    count = ("import os; "
             "print(len(os.listdir('/proc/self/task')), os.environ['OPENBLAS_NUM_THREADS'])")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", f"import app.cli, numpy; {count}"], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == ["1", "1"]
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", f"import app, numpy; {count}"], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[1] == "2"

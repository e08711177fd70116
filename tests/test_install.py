"""The installed package: its metadata, its console script, and what importing the app does to a
fresh interpreter (subprocesses, so these are integration tests; the CLI's parsing is in
tests/test_cli.py)."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

import app

pytestmark = pytest.mark.integration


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

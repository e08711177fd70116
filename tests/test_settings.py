"""app/settings.py: every environment variable the app reads, with its default; a variable set
overrides the default (also the command line's), a bad value is refused naming the variable;
one HOST:PORT parser; one worker entry point behind both commands; the documented table."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import build_parser
from app.cli import main as trackbench
from app.settings import Settings, format_address, load_settings, parse_address, settings_table
from app.storage import database_url

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]


def test_defaults_without_the_environment() -> None:
    settings = load_settings({})
    assert settings == Settings()
    assert (settings.host, settings.port, settings.worker_listen) == ("127.0.0.1", 8000,
                                                                      ("127.0.0.1", 0))
    assert settings.database_url == "sqlite:///var/trackbench.db"
    assert settings.local_workers is True and settings.worker_key_bytes is None
    assert settings.view3d_port == 8080 and settings.connect is None


def test_variables_override_the_defaults_and_empty_means_unset() -> None:
    settings = load_settings({
        "TRACKBENCH_DATABASE": "postgresql://lab/tb", "TRACKBENCH_PORT": "9000",
        "TRACKBENCH_WORKER_LISTEN": "[::]:7000", "TRACKBENCH_LOCAL_WORKERS": "0",
        "TRACKBENCH_CONNECT": "server:7000", "TRACKBENCH_WORKER_KEY": "k3y",
        "TRACKBENCH_VIEW3D_PORT": "0", "TRACKBENCH_HOST": "",
    })  # fmt: skip
    assert settings.database_url == "postgresql://lab/tb" and settings.port == 9000
    assert settings.worker_listen == ("::", 7000) and settings.connect == ("server", 7000)
    assert settings.local_workers is False and settings.worker_key_bytes == b"k3y"
    assert settings.view3d_port == 0 and settings.host == "127.0.0.1"
    assert "k3y" not in repr(settings)  # secrets stay out of logs


@pytest.mark.parametrize(("name", "value", "error"), [
    ("TRACKBENCH_PORT", "eighty", "TRACKBENCH_PORT: expected a port number 0..65535, got "
                                  "'eighty'"),
    ("TRACKBENCH_VIEW3D_PORT", "70000", "TRACKBENCH_VIEW3D_PORT: expected a port number"),
    ("TRACKBENCH_WORKER_LISTEN", "7000", "TRACKBENCH_WORKER_LISTEN: expected HOST:PORT, got "
                                         "'7000'"),
    ("TRACKBENCH_CONNECT", "server:0", "TRACKBENCH_CONNECT: expected HOST:PORT, got "
                                       "'server:0'"),
    ("TRACKBENCH_LOCAL_WORKERS", "maybe", "TRACKBENCH_LOCAL_WORKERS: expected 1 or 0"),
])  # fmt: skip
def test_a_bad_value_names_the_variable(name: str, value: str, error: str) -> None:
    with pytest.raises(ValueError, match=re.escape(error)):
        load_settings({name: value})


def test_the_command_line_falls_back_to_the_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRACKBENCH_PORT", "9001")
    monkeypatch.setenv("TRACKBENCH_WORKER_LISTEN", "0.0.0.0:7000")
    monkeypatch.setenv("TRACKBENCH_LOCAL_WORKERS", "0")
    args = build_parser().parse_args(["serve"])
    assert (args.port, args.worker_listen, args.no_local_workers) == (9001, ("0.0.0.0", 7000),
                                                                      True)
    args = build_parser().parse_args(["serve", "--port", "9002", "--worker-listen", "h:1"])
    assert (args.port, args.worker_listen) == (9002, ("h", 1))  # an option wins
    monkeypatch.setenv("TRACKBENCH_DATABASE", "sqlite:///elsewhere.db")
    assert database_url() == "sqlite:///elsewhere.db"
    assert database_url("sqlite://") == "sqlite://"


def test_a_bad_variable_fails_the_command_with_its_name(monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("TRACKBENCH_PORT", "eighty")
    assert trackbench(["serve"]) == 2
    assert "error: TRACKBENCH_PORT: expected a port number" in capsys.readouterr().err


def test_one_host_port_parser() -> None:
    assert parse_address("server.lab:7000") == ("server.lab", 7000)
    assert parse_address("[::1]:7000") == ("::1", 7000)
    assert parse_address("0.0.0.0:0", free_port_ok=True) == ("0.0.0.0", 0)
    for text in ("server", ":7000", "server:", "server:x", "server:65536", "server:0"):
        with pytest.raises(ValueError, match=f"--connect: expected HOST:PORT, got '{text}'"):
            parse_address(text, "--connect")
    for address in (("server.lab", 7000), ("::1", 7000)):
        assert parse_address(format_address(address)) == address


def test_both_worker_commands_are_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """``python -m app.worker`` is ``trackbench worker``: the same options, the same errors."""
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), "TRACKBENCH_WORKER_KEY": "k"}
    result = subprocess.run([sys.executable, "-m", "app.worker", "--bench", "b", "--connect",
                             "nowhere"], cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2
    assert "argument --connect: --connect: expected HOST:PORT, got 'nowhere'" in result.stderr
    result = subprocess.run([sys.executable, "-m", "app.worker", "--bench", "b", "--connect",
                             "127.0.0.1:1", "--kind", "teapot"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "error: bench kind: must be one of emulated, can, emulated-can, got 'teapot'" in \
        result.stderr
    result = subprocess.run([sys.executable, "-m", "app.worker", "--bench", "b", "--connect",
                             "127.0.0.1:1", "--kind", "virtual"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2  # a virtual bench runs nothing: no worker drives one
    assert "must be one of emulated, can, emulated-can, got 'virtual'" in result.stderr


def test_every_setting_is_documented_with_its_default() -> None:
    doc = (REPO / "docs" / "server.md").read_text()
    table = {row.split("|")[1].strip(" `"): row for row in doc.splitlines()
             if row.startswith("| `TRACKBENCH_")}
    assert set(table) == {field.metadata["env"] for field in dataclasses.fields(Settings)}
    for name, default, _ in settings_table():
        assert f"`{default}`" in table[name] or default == "unset", (name, default)

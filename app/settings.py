"""Every environment variable trackbench reads, its default, and the one ``HOST:PORT`` parser.

``load_settings()`` reads them from the environment each time it is called (no module-level
state: a test or a supervisor may change the environment between calls). A variable that is
unset or empty takes its default; a bad value raises ValueError naming the variable. Command-line
options fall back to these (app/cli.py); the table in docs/server.md lists them.

A plain frozen dataclass rather than pydantic-settings: the handful of variables need no more,
the error names the variable (not a field path), and the CLI's ``--help`` stays a fast import.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

Address = tuple[str, int]

DEFAULT_DATABASE_URL = "sqlite:///var/trackbench.db"  # relative to the working directory
DEFAULT_VIEW3D_PORT = 8080  # viser's own default; the next free port is taken if it is busy


def parse_address(text: str, name: str = "address", *, free_port_ok: bool = False) -> Address:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) as (host, port); ValueError naming ``name``.
    Port 0 (any free port) only where ``free_port_ok`` (a listening address)."""
    host, sep, port = text.strip().rpartition(":")
    lowest = 0 if free_port_ok else 1
    if not sep or not host or not port.isdigit() or not lowest <= int(port) < 65536:
        raise ValueError(f"{name}: expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


def format_address(address: Address) -> str:
    host, port = address
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _port(text: str, name: str) -> int:
    if not text.strip().isdigit() or not 0 <= int(text) < 65536:
        raise ValueError(f"{name}: expected a port number 0..65535, got {text!r}")
    return int(text)


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _flag(text: str, name: str) -> bool:
    if text.strip().lower() not in _TRUE + _FALSE:
        raise ValueError(f"{name}: expected 1 or 0 (true/false, yes/no, on/off), got {text!r}")
    return text.strip().lower() in _TRUE


def _text(text: str, _name: str) -> str:
    return text


def _listen(text: str, name: str) -> Address:
    return parse_address(text, name, free_port_ok=True)


def _connect(text: str, name: str) -> Address:
    return parse_address(text, name)


def _chamber(text: str, name: str) -> str:
    """``emulate``, ``emulate:PORT`` or ``HOST:PORT`` (checked, kept as text)."""
    text = text.strip()
    if text == "emulate":
        return text
    if text.startswith("emulate:"):
        _port(text.removeprefix("emulate:"), name)
        return text
    parse_address(text, name)
    return text


def _env(name: str, parse: Callable[[str, str], Any], default: Any, what: str,
         secret: bool = False) -> Any:
    return field(default=default, repr=not secret,
                 metadata={"env": name, "parse": parse, "what": what})


@dataclass(frozen=True)
class Settings:
    """The environment's settings; ``load_settings()`` reads them."""

    database_url: str = _env("TRACKBENCH_DATABASE", _text, DEFAULT_DATABASE_URL,
                             "SQLAlchemy URL of the database (PostgreSQL works too)")
    host: str = _env("TRACKBENCH_HOST", _text, "127.0.0.1",
                     "address the HTTP server listens on")
    port: int = _env("TRACKBENCH_PORT", _port, 8000, "HTTP port")
    worker_listen: Address = _env("TRACKBENCH_WORKER_LISTEN", _listen, ("127.0.0.1", 0),
                                  "HOST:PORT the server takes bench workers on (port 0: a "
                                  "free one)")
    local_workers: bool = _env("TRACKBENCH_LOCAL_WORKERS", _flag, True,
                               "0: the server spawns no worker processes (workers connect "
                               "on their own)")
    worker_key: str | None = _env("TRACKBENCH_WORKER_KEY", _text, None,
                                  "the shared key workers authenticate with (server: random "
                                  "per start if unset; a worker needs it)", secret=True)
    bench: str | None = _env("TRACKBENCH_BENCH", _text, None,
                             "the bench a worker drives (`trackbench worker --bench`)")
    connect: Address | None = _env("TRACKBENCH_CONNECT", _connect, None,
                                   "HOST:PORT of the server's worker port, for a worker "
                                   "(`--connect`)")
    server: str | None = _env("TRACKBENCH_SERVER", _text, None,
                              "the server's URL for `trackbench campaign run` (`--server`)")
    token: str | None = _env("TRACKBENCH_TOKEN", _text, None,
                             "an API token for `trackbench campaign run` without `--user`",
                             secret=True)
    view3d_host: str | None = _env("TRACKBENCH_VIEW3D_HOST", _text, None,
                                   "address the console's 3D view listens on (default: the "
                                   "address the console was reached on)")
    chamber: str | None = _env("TRACKBENCH_CHAMBER", _chamber, None,
                               "the default bench's chamber PLC: HOST:PORT, or `emulate` "
                               "(`emulate:PORT`, default 5020): the server runs an emulated "
                               "PLC in a process of its own")
    view3d_port: int = _env("TRACKBENCH_VIEW3D_PORT", _port, DEFAULT_VIEW3D_PORT,
                            "port of the 3D view (the next free one if taken; 0: any free "
                            "port)")

    @property
    def worker_key_bytes(self) -> bytes | None:
        return self.worker_key.encode() if self.worker_key else None


def env_name(setting: str) -> str:
    """The environment variable of a Settings field (for messages that name it)."""
    return next(item.metadata["env"] for item in fields(Settings) if item.name == setting)


def load_settings(environ: Mapping[str, str] | None = None) -> Settings:
    """The settings from ``environ`` (default ``os.environ``); ValueError naming the variable
    whose value is bad."""
    environ = os.environ if environ is None else environ
    values = {}
    for item in fields(Settings):
        text = environ.get(item.metadata["env"], "")
        if text:
            values[item.name] = item.metadata["parse"](text, item.metadata["env"])
    return Settings(**values)


def settings_table() -> list[tuple[str, str, str]]:
    """(variable, default, what) of every setting, as docs/server.md lists them."""
    rows = []
    for item in fields(Settings):
        default = item.default
        shown = "unset" if default is None else (
            format_address(default) if isinstance(default, tuple) else
            ("1" if default is True else str(default)))
        rows.append((item.metadata["env"], shown, item.metadata["what"]))
    return rows

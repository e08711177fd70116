"""`trackbench serve` as a subprocess for end-to-end tests: its own process group (with its
bench workers), a temporary database, stdout gathered; the same port across restarts."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import httpx

from tests.helpers import eventually

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Server:
    """`trackbench serve` on 127.0.0.1; ``start`` returns once the emulated bench is idle."""

    def __init__(self, database: str, env: dict[str, str] | None = None) -> None:
        self.database, self.port = database, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = env or {}
        self.output: list[str] = []
        self.process: subprocess.Popen | None = None

    def start(self) -> Server:
        env = {**os.environ, "PYTHONPATH": str(REPO), **self.env}
        env.pop("TRACKBENCH_WORKER_KEY", None)  # local workers get a fresh random key
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port",
             str(self.port), "--database", self.database],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True,
        )  # fmt: skip
        threading.Thread(target=self._drain, args=(self.process,), daemon=True).start()
        eventually(self._ready, 60, interval=0.1,
                   message=lambda: "the server did not become ready:\n" + "".join(self.output))
        return self

    def _ready(self) -> bool:
        assert self.process.poll() is None, "".join(self.output)
        try:
            health = httpx.get(f"{self.url}/api/health", timeout=2).json()
        except httpx.HTTPError:
            return False
        return health["benches"].get("emulated") == "idle"

    def _drain(self, process: subprocess.Popen) -> None:
        for line in process.stdout:
            self.output.append(line)

    @property
    def admin_password(self) -> str:
        """The one-time password the first start printed."""
        found = re.search(r"created the user 'admin' with the password (\S+)",
                          "".join(self.output))
        assert found, "".join(self.output)
        return found.group(1)

    def kill(self) -> None:
        """SIGKILL the server and its workers: a crash, nothing gets to clean up."""
        os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(10)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()

"""Worker supervision: a *monitor* thread spawns a local worker for each enabled bench this
machine can run itself (and respawns it, with a backoff, when it dies), drops a worker that
went silent, and every REFRESH_PERIOD asks the scheduler to take up benches added to the
database. A real CAN bench's worker runs on the bench's own computer and connects by itself.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from app.scheduler.slot import BenchSlot
from app.settings import env_name, format_address
from drivers.registry import runs_local_worker

logger = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT = 10.0  # s of silence after which a worker counts as hung
RESPAWN_BACKOFF = (1.0, 30.0)  # s: first and longest wait before respawning a dead worker
MONITOR_PERIOD = 0.25  # s
REFRESH_PERIOD = 5.0  # s between looks for new benches in the database
REPO_ROOT = Path(__file__).resolve().parents[2]
WORKER_KEY_ENV = env_name("worker_key")


class WorkerSupervisor:
    """The monitor thread over the scheduler's ``slots`` (see the module docstring)."""

    def __init__(self, slots: Callable[[], list[BenchSlot]], *, address: tuple[str, int],
                 authkey: bytes, spawn_local_workers: bool, refresh: Callable[[], None],
                 stopping: threading.Event) -> None:
        self._slots, self._refresh, self._stopping = slots, refresh, stopping
        self.address, self.authkey = address, authkey
        self.spawn_local_workers = spawn_local_workers
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._monitor_loop, name="scheduler-monitor",
                                        daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def _monitor_loop(self) -> None:
        next_refresh = time.monotonic() + REFRESH_PERIOD
        while True:
            for slot in self._slots():
                self._drop_if_silent(slot)
                self._maybe_spawn(slot)
            if time.monotonic() >= next_refresh:
                next_refresh = time.monotonic() + REFRESH_PERIOD
                try:
                    self._refresh()
                except Exception:
                    logger.exception("looking for new benches failed")
            if self._stopping.wait(MONITOR_PERIOD):
                return

    def _drop_if_silent(self, slot: BenchSlot) -> None:
        link = slot.link
        if link is not None and time.monotonic() - link.last_seen > HEARTBEAT_TIMEOUT:
            logger.warning("bench %s: worker silent for %.0f s", slot.name, HEARTBEAT_TIMEOUT)
            link.kill()  # its reader reports it lost
            if slot.process is not None:
                slot.process.kill()

    def _maybe_spawn(self, slot: BenchSlot) -> None:
        # benches this machine can run itself; a real CAN bench's worker runs on its computer
        local = self.spawn_local_workers and runs_local_worker(slot.kind) and slot.enabled
        if not local or slot.link is not None:
            return
        process = slot.process
        if process is not None and process.poll() is None:
            return  # starting up
        now = time.monotonic()
        if now < slot.spawn_after:
            return
        first, longest = RESPAWN_BACKOFF
        slot.spawn_after = now + min(longest, first * 2 ** slot.failures)
        slot.failures += 1
        slot.process = self._spawn(slot.name)

    def _spawn(self, bench_name: str) -> subprocess.Popen:
        host, port = self.address
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        env = {**os.environ, WORKER_KEY_ENV: self.authkey.decode()}
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
        logger.info("bench %s: spawning a local worker", bench_name)
        # Its own session: a Ctrl-C in the server's terminal reaches the server, which stops
        # the worker in order (bench stopped first); a worker whose server is gone exits.
        return subprocess.Popen(
            [sys.executable, "-m", "app.worker", "--bench", bench_name,
             "--connect", format_address((host, port)), "--no-reconnect"],
            env=env, cwd=REPO_ROOT, start_new_session=True,
        )  # fmt: skip


def reap(process: subprocess.Popen | None, timeout: float) -> int | None:
    """Wait for a local worker process to exit (killed after ``timeout``); its exit code."""
    if process is None:
        return None
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()

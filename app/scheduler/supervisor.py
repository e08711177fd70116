"""Worker supervision: a *monitor* thread spawns a local worker for each enabled bench this
machine can run itself (and respawns it, with a backoff, when it dies), drops a worker that
went silent, and every REFRESH_PERIOD asks the scheduler to take up benches added to the
database. A real CAN bench's worker runs on the bench's own computer and connects by itself.

It also watches every stop (``watch_stop``): the worker must confirm an e-stop or abort with
``Stopped`` within ``stop_grace`` (TRACKBENCH_STOP_GRACE), and the stopped run must end within
STOP_END_TIMEOUT after that. Otherwise the supervisor stops the bench by a path of its own: it
kills the local worker (SIGKILL), cuts its connection and puts the bench in its safe state
(drivers/registry.put_in_safe_state: for CAN kinds the drives disabled over a bus of the
server's). Either way a ``StopNote`` says which path stopped the bench and how long it took.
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

from app.protocol import Stopped
from app.scheduler.slot import BenchSlot, StopNote, StopWatch
from app.settings import env_name, format_address
from drivers.registry import put_in_safe_state, runs_local_worker

logger = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT = 10.0  # s of silence after which a worker counts as hung
RESPAWN_BACKOFF = (1.0, 30.0)  # s: first and longest wait before respawning a dead worker
MONITOR_PERIOD = 0.25  # s
REFRESH_PERIOD = 5.0  # s between looks for new benches in the database
STOP_END_TIMEOUT = 5.0  # s a run stopped by its worker has to end before the worker is killed
KILL_WAIT = 1.0  # s to wait for a killed worker process to be gone
REPO_ROOT = Path(__file__).resolve().parents[2]
WORKER_KEY_ENV = env_name("worker_key")


class WorkerSupervisor:
    """The monitor thread over the scheduler's ``slots`` (see the module docstring)."""

    def __init__(self, slots: Callable[[], list[BenchSlot]], *, address: tuple[str, int],
                 authkey: bytes, spawn_local_workers: bool, refresh: Callable[[], None],
                 stopping: threading.Event, stop_grace: float = 0.5) -> None:
        self._slots, self._refresh, self._stopping = slots, refresh, stopping
        self.stop_grace = stop_grace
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


    # -- the stop path ------------------------------------------------------------------------

    def watch_stop(self, slot: BenchSlot, watch: StopWatch) -> None:
        """Expect the worker's ``Stopped`` for ``watch`` within the grace (see the docstring)."""
        with slot.lock:
            slot.stops.append(watch)
        self._timer(self.stop_grace, self._check_confirmed, slot, watch)

    def confirm_stop(self, slot: BenchSlot, message: Stopped) -> StopWatch | None:
        """The worker's ``Stopped``: the oldest waiting watch of its run (else the oldest),
        confirmed, and the note that says so put in the bench's inbox. None if no stop was
        waiting (one the supervisor forced already)."""
        with slot.lock:
            mine = [w for w in slot.stops if w.run_id == message.run_id] or slot.stops
            watch = mine[0] if mine else None
            if watch is not None:
                slot.stops.remove(watch)
        if watch is None:
            return None
        watch.confirm(message)
        late = message.detail.startswith("the run was not running")
        text = (f"{watch.what} reached the worker after the run had ended: nothing to stop"
                if late else f"{watch.what}: bench stopped by its worker "
                             f"{1000 * watch.confirmed_after:.0f} ms after the command "
                             f"({message.detail})")
        slot.inbox.put(StopNote(message.run_id, "info", text, {
            "stop_path": "worker", "stop_s": watch.confirmed_after, "detail": message.detail,
            "late": late}))
        return watch

    def _timer(self, delay: float, action: Callable, *args: object) -> None:
        timer = threading.Timer(delay, action, args)
        timer.daemon = True
        timer.start()

    def _check_confirmed(self, slot: BenchSlot, watch: StopWatch) -> None:
        if watch.confirmed.is_set():
            if watch.run_id is not None:
                self._timer(STOP_END_TIMEOUT, self._check_ended, slot, watch)
            return
        with slot.lock:
            if watch in slot.stops:
                slot.stops.remove(watch)
        self._force_stop(slot, watch, f"no confirmation from the worker within "
                                      f"{self.stop_grace:g} s")

    def _check_ended(self, slot: BenchSlot, watch: StopWatch) -> None:
        active = slot.active
        if active is not None and active.run_id == watch.run_id:
            self._force_stop(slot, watch, f"the worker stopped the bench but its run did not "
                                          f"end within {STOP_END_TIMEOUT:g} s")

    def _force_stop(self, slot: BenchSlot, watch: StopWatch, why: str) -> None:
        """Kill the worker, cut its link, put the bench in its safe state; note it all."""
        with slot.lock:
            if slot.link is not watch.link or self._stopping.is_set():
                return  # that worker is gone already (its run ended with it)
            if slot.active is not None:
                slot.active.forced_stop = why
            process = slot.process
        killed = kill_worker(process)
        watch.link.kill()  # its reader reports the worker lost, which ends the run aborted
        safe = put_in_safe_state(slot.kind, slot.config)
        elapsed = time.monotonic() - watch.accepted
        message = (f"{watch.what}: {why}; bench stopped by the server "
                   f"{1000 * elapsed:.0f} ms after the command: {killed}; {safe}")
        logger.error("bench %s: %s", slot.name, message)
        slot.inbox.put(StopNote(watch.run_id, "fault", message, {
            "stop_path": "server", "stop_s": elapsed, "detail": f"{killed}; {safe}"}))


def kill_worker(process: subprocess.Popen | None) -> str:
    """SIGKILL the local worker process and wait for it to be gone; what was done."""
    if process is None or process.poll() is not None:
        return "no local worker process to kill (a remote worker: its connection is cut)"
    process.kill()
    try:
        process.wait(KILL_WAIT)
    except subprocess.TimeoutExpired:
        return f"worker process {process.pid} sent SIGKILL, not yet gone after {KILL_WAIT:g} s"
    return f"worker process {process.pid} killed (SIGKILL)"


def reap(process: subprocess.Popen | None, timeout: float) -> int | None:
    """Wait for a local worker process to exit (killed after ``timeout``); its exit code."""
    if process is None:
        return None
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()

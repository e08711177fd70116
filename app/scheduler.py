"""The scheduler: one queue per bench, one run at a time, executed by the bench's worker.

Threads, all in the server process:

- an *accept* thread takes worker connections (``multiprocessing.connection``, authenticated
  with a shared key) on ``address``; each worker says hello with its bench name;
- one *reader* thread per worker receives its messages, publishes frames, events and states to
  the live hub at once, and hands them to the bench's thread (so a slow database never delays
  live streaming, and nothing the worker sends waits on storage);
- one *bench* thread per bench owns its storage: it appends frames to the run's
  ``TraceWriter`` (flushed every second, also when frames stall), stores events, finishes runs
  (metrics, pass/fail, final state) and starts the next queued run;
- a *monitor* thread spawns a local worker for each enabled emulated bench (and respawns it
  when it dies), drops a worker that went silent, and picks up benches added to the database.

A run's state changes only through ``app.storage.transition``. The API calls ``queue``,
``start``, ``abort``, ``estop``, ``reset`` and ``bench_status`` from its own threads.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from multiprocessing.connection import Connection, answer_challenge, deliver_challenge
from pathlib import Path
from queue import Empty, Queue
from typing import Any

import numpy as np
from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session

from app.live import LiveHub
from app.storage import (
    FINAL_STATES,
    Bench,
    Event,
    EventKind,
    Run,
    RunState,
    TraceWriter,
    User,
    make_sessionmaker,
    read_full_trace,
    session_scope,
    trace_info,
    transition,
    utcnow,
)
from app.worker import FRAME_INTERVAL, WORKER_KEY_ENV
from core.loop import CHANNEL_NAMES
from core.metrics import json_safe, run_metrics
from core.profiles import TestProfile, profile_from_dict
from drivers.registry import runs_local_worker

logger = logging.getLogger(__name__)

DEFAULT_BENCH = "emulated"
TRACE_CHANNELS = CHANNEL_NAMES[1:]  # "time" is the trace's own column
FLUSH_PERIOD = 1.0  # s of wall time: the longest a received frame waits to be stored
HANDSHAKE_TIMEOUT = 5.0  # s for a new connection to authenticate and say hello
HEARTBEAT_TIMEOUT = 10.0  # s of silence after which a worker counts as hung
RESPAWN_BACKOFF = (1.0, 30.0)  # s: first and longest wait before respawning a dead worker
MONITOR_PERIOD = 0.25  # s
REFRESH_PERIOD = 5.0  # s between looks for new benches in the database

# The loop's event kinds as stored event kinds.
EVENT_KINDS = {
    "limit_trip": EventKind.LIMIT_TRIP,
    "fault": EventKind.FAULT,
    "abort": EventKind.OPERATOR_ACTION,
    "estop": EventKind.OPERATOR_ACTION,
}
QUIET_KINDS = ("start", "end", "upper_flag")  # events that do not say why a run ended

UserRef = User | str | None

# A bench's row as a slot is made from it (see Scheduler._add_slot).
_SLOT_COLUMNS = (Bench.id, Bench.name, Bench.kind, Bench.enabled, Bench.estop_reason,
                 Bench.estopped_at)


class BenchBusy(Exception):
    """The bench cannot start that run now: it is running another, e-stopped or offline."""


@dataclass
class _ActiveRun:
    """The run a bench is executing, as its bench thread tracks it."""

    run_id: int
    profile: TestProfile
    writer: TraceWriter
    started: float = field(default_factory=time.perf_counter)
    last_flush: float = field(default_factory=time.monotonic)
    stop_user_id: int | None = None  # who aborted or e-stopped it
    end_message: str = ""  # the last event that says why it ended
    storage_error: bool = False


class _Link:
    """One connected worker: its connection, socket (to unblock it) and what it told us."""

    def __init__(self, conn: Connection, sock: socket.socket, bench: str, info: dict) -> None:
        self.conn, self.sock, self.bench, self.info = conn, sock, bench, info
        self.last_seen = time.monotonic()
        self.t0: dict[int, float | None] = {}  # run id -> wall time of its loop time 0
        self._send_lock = threading.Lock()
        self.closed = False

    def send(self, message: tuple) -> bool:
        """Send, or return False if the connection is gone (its reader then reports it)."""
        try:
            with self._send_lock:
                self.conn.send(message)
            return True
        except (OSError, ValueError) as exc:
            logger.warning("bench %s: send to worker failed: %s", self.bench, exc)
            self.kill()
            return False

    def kill(self) -> None:
        """Break the connection: its reader sees EOF and reports the worker lost."""
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.kill()
            self.conn.close()
            self.sock.close()


class _Slot:
    """A bench as the scheduler runs it."""

    def __init__(self, bench_id: int, name: str, kind: str, enabled: bool,
                 estopped: str | None = None, estopped_at: datetime | None = None) -> None:
        self.id, self.name, self.kind, self.enabled = bench_id, name, kind, enabled
        self.lock = threading.RLock()
        self.inbox: Queue[tuple] = Queue()
        self.link: _Link | None = None
        self.process: subprocess.Popen | None = None
        self.active: _ActiveRun | None = None
        # The e-stop latch: why and when, while latched. Stored in the bench's row too
        # (estop_reason, estopped_at), so a new server starts with it latched.
        self.estopped = estopped
        self.estopped_at = estopped_at
        self.spawn_after = 0.0  # monotonic time before which no respawn
        self.failures = 0  # spawns in a row that died before saying hello
        self.thread: threading.Thread | None = None


def _user_name(user: UserRef) -> str:
    if user is None:
        return "unknown user"
    return user.name if isinstance(user, User) else str(user)


def _user_id(session: Session, user: UserRef) -> tuple[int | None, str]:
    """(id, name) of a user given as a User, a name or None."""
    if user is None or isinstance(user, User):
        return (user.id if user is not None else None), _user_name(user)
    return session.scalar(select(User.id).where(User.name == user)), _user_name(user)


class Scheduler:
    """Queues, starts and supervises runs on the benches (see the module docstring)."""

    def __init__(
        self,
        engine: Engine,
        *,
        worker_address: tuple[str, int] = ("127.0.0.1", 0),
        authkey: bytes | None = None,
        spawn_local_workers: bool = True,
        frame_interval: float = FRAME_INTERVAL,
        hub: LiveHub | None = None,
    ) -> None:
        self.engine = engine
        self.sessions = make_sessionmaker(engine)
        self.hub = hub if hub is not None else LiveHub()
        self.authkey = authkey if authkey is not None else secrets.token_hex(32).encode()
        self.spawn_local_workers = spawn_local_workers
        self.frame_interval = frame_interval
        self._bind = worker_address
        self._server: socket.socket | None = None
        self._slots: dict[str, _Slot] = {}
        self._slots_lock = threading.Lock()
        self._stopping = threading.Event()
        self._finished = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._started = False

    # -- life cycle -----------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) workers connect to."""
        if self._server is None:
            raise RuntimeError("Scheduler.address: the scheduler is not started")
        host, port = self._server.getsockname()[:2]
        return host, port

    def start(self, run_id: int | None = None, user: UserRef = None) -> None:
        """``start()``: start the scheduler; ``start(run_id)``: start that run now (see
        ``start_run``). One name for both, as the server contract has it."""
        if run_id is None:
            self._start_scheduler()
        else:
            self.start_run(run_id, user)

    def _start_scheduler(self) -> None:
        """Recover from a previous server, listen for workers, start the bench threads."""
        if self._started:
            raise RuntimeError("Scheduler.start: already started")
        self._started = True
        self._interrupt_orphans()
        self._ensure_default_bench()
        family = socket.AF_INET6 if ":" in self._bind[0] else socket.AF_INET
        self._server = socket.create_server(self._bind, family=family)
        self._server.settimeout(0.5)  # so the accept thread sees stop() promptly
        self._thread(self._accept_loop, "scheduler-accept")
        self.refresh_benches()
        self._thread(self._monitor_loop, "scheduler-monitor")

    def stop(self, timeout: float = 5.0) -> None:
        """Interrupt running runs, shut the workers down and join every thread."""
        if not self._started or self._stopping.is_set():
            return
        self._stopping.set()
        slots = list(self._slots.values())
        for slot in slots:
            slot.inbox.put(("stop",))  # interrupts its run and tells its worker to shut down
        for slot in slots:
            if slot.thread is not None:
                slot.thread.join(timeout)
            _reap(slot.process, timeout)
            if slot.link is not None:
                slot.link.close()  # a remote worker: just hang up
        for thread in self._threads:
            thread.join(timeout)
        if self._server is not None:
            self._server.close()

    def __enter__(self) -> Scheduler:
        self.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()

    def _thread(self, target: Any, name: str, *args: Any) -> threading.Thread:
        thread = threading.Thread(target=target, name=name, args=args, daemon=True)
        thread.start()
        self._threads.append(thread)
        return thread

    def _interrupt_orphans(self) -> None:
        """Runs left ``running`` by a server that went away: interrupted, data kept."""
        with session_scope(self.sessions) as session:
            for run in session.scalars(select(Run).where(Run.state == RunState.RUNNING)).all():
                kept = self._samples(session, run.id)
                transition(run, RunState.INTERRUPTED,
                           message=f"the server restarted while the run was running; "
                                   f"{kept} samples kept")
                logger.info("run %d: interrupted (found running at start-up)", run.id)

    def _ensure_default_bench(self) -> None:
        with session_scope(self.sessions) as session:
            if session.scalar(select(Bench.id).limit(1)) is None:
                session.add(Bench(name=DEFAULT_BENCH, kind="emulated",
                                  description="emulated dual-side bench (created at start-up)"))

    def refresh_benches(self) -> None:
        """Take up the enabled benches in the database that have no slot yet, and note which
        benches were enabled or disabled (a disabled bench starts no run and gets no worker
        spawned; a worker it has stays connected)."""
        with self.sessions() as session:
            benches = session.execute(select(*_SLOT_COLUMNS)).all()
        for row in benches:
            slot = self._slots.get(row.name)
            if slot is not None:  # its latch is the slot's own now (set first, then stored)
                slot.enabled = bool(row.enabled)
            elif row.enabled:
                self._add_slot(row)

    def _add_slot(self, row: Any) -> _Slot:
        """The bench's slot (a row of ``_SLOT_COLUMNS``), made and its thread started if new;
        a new slot takes up the e-stop latch stored in the row."""
        with self._slots_lock:
            slot = self._slots.get(row.name)
            if slot is None:
                if self._stopping.is_set():
                    raise RuntimeError("the scheduler is stopping")
                slot = self._slots[row.name] = _Slot(
                    row.id, row.name, row.kind, bool(row.enabled), row.estop_reason,
                    row.estopped_at)
                if slot.estopped is not None:
                    logger.warning("bench %s: still latched (%s at %s); no run starts on it "
                                   "until an operator resets it", slot.name, slot.estopped,
                                   _iso(slot.estopped_at))
                slot.thread = threading.Thread(target=self._bench_loop, args=(slot,),
                                               name=f"bench-{row.name}", daemon=True)
                slot.thread.start()
        return slot

    def _slot(self, name: str) -> _Slot:
        """The bench's slot; KeyError for a bench not in the database."""
        slot = self._slots.get(name)
        if slot is not None:
            return slot
        with self.sessions() as session:
            row = session.execute(select(*_SLOT_COLUMNS).where(Bench.name == name)).first()
        if row is None:
            raise KeyError(f"unknown bench {name!r}")
        return self._add_slot(row)

    # -- the API's calls ------------------------------------------------------------------------

    def queue(self, run_id: int) -> None:
        """Wake the run's bench: the run (already stored, state queued) starts in its turn.

        The bench threads also look for queued runs every second, so this only makes it prompt;
        a run no longer queued (its bench took it already) is left alone. KeyError for an
        unknown run."""
        slot, _ = self._run_slot(run_id)
        with slot.lock:  # a run starts under this lock: "queued" cannot overtake "running"
            with self.sessions() as session:
                state = session.scalar(select(Run.state).where(Run.id == run_id))
            if state is not RunState.QUEUED:
                return
            self.hub.publish(run_id, {"type": "state", "run_id": run_id, "state": "queued"})
        slot.inbox.put(("wake",))

    def start_run(self, run_id: int, user: UserRef = None) -> None:
        """Start a queued (or held) run now; BenchBusy if its bench cannot, ValueError if the
        run is not queued, KeyError if there is no such run."""
        slot, state = self._run_slot(run_id)
        if state is not RunState.QUEUED:
            raise ValueError(f"run {run_id} is {state.value}, not queued")
        with slot.lock:
            self._check_free(slot)
            self._begin(slot, run_id, user)

    def abort(self, run_id: int, user: UserRef = None) -> None:
        """A queued run is aborted at once; a running one is told to stop (it ends aborted,
        its data kept). ValueError for a run already over, KeyError for an unknown run."""
        slot, _ = self._run_slot(run_id)
        with slot.lock:
            active = slot.active
            if active is not None and active.run_id == run_id:
                with self.sessions() as session:  # before the worker can answer
                    active.stop_user_id, name = _user_id(session, user)
                if slot.link is not None:
                    slot.link.send(("abort", run_id, name))
                return
            with session_scope(self.sessions) as session:
                run = session.get(Run, run_id)
                if run.state in FINAL_STATES:
                    raise ValueError(f"run {run_id} is already {run.state.value}")
                user_id, name = _user_id(session, user)
                when = "before it started" if run.state is RunState.QUEUED else "(no worker had it)"
                transition(run, RunState.ABORTED, message=f"aborted by {name} {when}",
                           user=session.get(User, user_id) if user_id else None)
        self._publish_end(run_id, "aborted", f"aborted by {name} {when}", None)

    def estop(self, bench_name: str, user: UserRef = None) -> None:
        """Emergency stop: the running run ends aborted and the bench is latched e-stopped
        (no run starts, also after a server restart) until ``reset``. KeyError for an unknown
        bench."""
        slot = self._slot(bench_name)
        with slot.lock:
            with self.sessions() as session:  # before the worker can answer
                user_id, name = _user_id(session, user)
            # Latched and sent first: the stop never waits for the database write.
            slot.estopped, slot.estopped_at = f"e-stopped by {name}", utcnow()
            if slot.active is not None:
                slot.active.stop_user_id = user_id
            if slot.link is not None:
                slot.link.send(("estop", name))
            try:
                self._store_latch(slot, slot.estopped, slot.estopped_at, f"e-stop by {name}",
                                  user_id)
            except Exception:
                logger.exception("bench %s: storing the e-stop latch failed; it holds only "
                                 "until the server restarts", bench_name)
                raise
        logger.warning("bench %s: e-stop by %s", bench_name, name)

    def reset(self, bench_name: str, user: UserRef = None) -> None:
        """Release the bench's e-stop latch (a no-op if it is not latched)."""
        slot = self._slot(bench_name)
        with slot.lock:
            if slot.estopped is None:
                return
            with self.sessions() as session:
                user_id, name = _user_id(session, user)
            # Stored first: if that fails, the bench stays latched.
            self._store_latch(slot, None, None, f"e-stop reset by {name}", user_id)
            slot.estopped = slot.estopped_at = None
        slot.inbox.put(("wake",))

    def bench_status(self, name: str) -> dict[str, Any]:
        """``state`` (idle | running | estopped | offline), ``run_id``, ``worker_alive`` and
        details. KeyError for an unknown bench."""
        slot = self._slot(name)
        with slot.lock:
            link, active = slot.link, slot.active
            if slot.estopped is not None:
                state = "estopped"
            elif active is not None:
                state = "running"
            elif link is None:
                state = "offline"
            else:
                state = "idle"
            return {
                "name": slot.name,
                "state": state,
                "run_id": active.run_id if active is not None else None,
                "worker_alive": link is not None,
                "enabled": slot.enabled,
                "estopped": slot.estopped is not None,
                "estop_reason": slot.estopped,
                "estopped_at": _iso(slot.estopped_at),
                "worker": dict(link.info) if link is not None else None,
            }

    def bench_statuses(self) -> list[dict[str, Any]]:
        """``bench_status`` of every bench the scheduler runs."""
        return [self.bench_status(name) for name in sorted(self._slots)]

    def wait_ready(self, bench_name: str, timeout: float | None = None) -> bool:
        """Wait until the bench has a connected worker; False on timeout."""
        slot = self._slot(bench_name)
        deadline = None if timeout is None else time.monotonic() + timeout
        while slot.link is None:
            if deadline is not None and time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True

    def wait_for(self, run_id: int, timeout: float | None = None) -> RunState | None:
        """Wait until the run is in a final state and return it; None on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._finished:
            while True:
                with self.sessions() as session:
                    state = session.scalar(select(Run.state).where(Run.id == run_id))
                if state is None:
                    raise KeyError(f"unknown run {run_id}")
                if state in FINAL_STATES:
                    return state
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._finished.wait(min(left, 1.0) if left is not None else 1.0)

    def _run_slot(self, run_id: int) -> tuple[_Slot, RunState]:
        with self.sessions() as session:
            row = session.execute(
                select(Run.state, Bench.name).join(Bench, Run.bench_id == Bench.id)
                .where(Run.id == run_id)
            ).first()
        if row is None:
            raise KeyError(f"unknown run {run_id}")
        return self._slot(row.name), row.state

    def _check_free(self, slot: _Slot) -> None:
        if not slot.enabled:
            raise BenchBusy(f"bench {slot.name} is disabled")
        if slot.estopped is not None:
            raise BenchBusy(f"bench {slot.name} is {slot.estopped}; reset it first")
        if slot.active is not None:
            raise BenchBusy(f"bench {slot.name} is running run {slot.active.run_id}")
        if slot.link is None:
            raise BenchBusy(f"bench {slot.name} is offline (no worker connected)")

    # -- starting and finishing runs (under the slot's lock) -----------------------------------

    def _begin(self, slot: _Slot, run_id: int, user: UserRef = None) -> None:
        """queued → running, a trace writer, and the start command to the worker."""
        with session_scope(self.sessions) as session:
            run = session.get(Run, run_id)
            if run is None or run.state is not RunState.QUEUED:
                state = run.state.value if run is not None else "gone"
                raise ValueError(f"run {run_id} is {state}, not queued")
            user_id, name = _user_id(session, user)
            spec, realtime = dict(run.profile_version.spec), bool(run.realtime)
            how = f"started by {name}" if user is not None else "started from the queue"
            event = transition(run, RunState.RUNNING,
                               user=session.get(User, user_id) if user_id else None)
            event.message = f"queued → running ({how})"
        try:
            profile = profile_from_dict(spec)
        except ValueError as exc:
            self._fail_now(run_id, f"invalid profile: {exc}")
            return
        writer = TraceWriter(self.engine, run_id, TRACE_CHANNELS)
        slot.active = _ActiveRun(run_id, profile, writer)
        self.hub.publish(run_id, {"type": "state", "run_id": run_id, "state": "running"})
        options = {"frame_interval": self.frame_interval}
        slot.link.send(("start", run_id, spec, realtime, options))  # failure: reader reports it
        logger.info("bench %s: run %d started (%s)", slot.name, run_id,
                    "real time" if realtime else "as fast as possible")

    def _fail_now(self, run_id: int, message: str) -> None:
        with session_scope(self.sessions) as session:
            transition(session.get(Run, run_id), RunState.FAILED, message=message)
        self._publish_end(run_id, "failed", message, False)

    def _dispatch(self, slot: _Slot) -> None:
        """Start the bench's next queued run (not held) if the bench is free."""
        if self._stopping.is_set():
            return
        with slot.lock:
            busy = slot.active is not None or slot.estopped is not None
            if busy or slot.link is None or not slot.enabled:
                return
            with self.sessions() as session:
                rows = session.execute(
                    select(Run.id, Run.parameters)
                    .where(Run.bench_id == slot.id, Run.state == RunState.QUEUED)
                    .order_by(Run.created_at, Run.id)
                ).all()
            for run_id, parameters in rows:  # held runs wait for start(run_id)
                if not (parameters or {}).get("hold"):
                    self._begin(slot, run_id)
                    return

    def _finish(self, slot: _Slot, status: str, lateness: dict | None, why: str,
                complete: bool) -> None:
        """Store the run's end: flush (and close) the trace, metrics, final state."""
        active = slot.active
        try:
            if complete:
                active.writer.close()
            else:  # frames may be missing: keep what came, but do not call it complete
                active.writer.flush()
        except Exception:
            logger.exception("run %d: storing the last frames failed", active.run_id)
        metrics = self._metrics(active, status, lateness)
        message = why or active.end_message
        try:
            with session_scope(self.sessions) as session:
                run = session.get(Run, active.run_id)
                run.metrics = metrics
                run.passed = bool(metrics.get("passed"))
                user = session.get(User, active.stop_user_id) if active.stop_user_id else None
                transition(run, status, message=message,
                           user=user if status == RunState.ABORTED else None)
        finally:  # the bench is free even if storing failed (a restart then interrupts it)
            with slot.lock:
                slot.active = None
        self._publish_end(active.run_id, status, message, metrics.get("passed"))
        logger.info("bench %s: run %d %s%s", slot.name, active.run_id, status,
                    f" ({message})" if message else "")

    def _metrics(self, active: _ActiveRun, status: str, lateness: dict | None) -> dict:
        """run_metrics of the stored trace, the worker's lateness, wall time and samples."""

        wall_time = time.perf_counter() - active.started
        try:
            data = read_full_trace(self.engine, active.run_id)
            metrics = run_metrics({**data.channels, "time": data.time}, active.profile, status)
            metrics["samples"] = len(data)
        except Exception:
            logger.exception("run %d: metrics failed", active.run_id)
            metrics = {"status": status, "passed": False, "samples": 0}
        metrics.update(lateness or {})
        metrics["wall_time_s"] = wall_time
        return json_safe(metrics)

    def _publish_end(self, run_id: int, state: str, message: str, passed: bool | None) -> None:
        self.hub.publish(run_id, {"type": "state", "run_id": run_id, "state": state})
        self.hub.publish(run_id, {"type": "end", "run_id": run_id, "state": state,
                                  "message": message, "passed": passed})
        with self._finished:
            self._finished.notify_all()

    def _interrupt_active(self, slot: _Slot, why: str) -> None:
        if slot.active is None:
            return
        try:
            slot.active.writer.flush()
        except Exception:
            logger.exception("run %d: storing the last frames failed", slot.active.run_id)
        with session_scope(self.sessions) as session:
            transition(session.get(Run, slot.active.run_id), RunState.INTERRUPTED, message=why)
        run_id, slot.active = slot.active.run_id, None
        self._publish_end(run_id, "interrupted", why, False)

    # -- storage ---------------------------------------------------------------------------------

    def _samples(self, session: Session, run_id: int) -> int:
        try:
            return trace_info(session, run_id).n_samples
        except ValueError:  # no trace yet
            return 0

    def _store_frames(self, active: _ActiveRun, table: np.ndarray) -> None:
        try:
            active.writer.append(table[:, 0], {name: table[:, i + 1]
                                               for i, name in enumerate(TRACE_CHANNELS)})
        except ValueError as exc:  # a frame the trace cannot hold (non-finite values)
            if not active.storage_error:
                active.storage_error = True
                self._run_event(active, None, "fault", f"frames not stored: {exc}")
            return
        if active.writer.pending_samples == 0:
            active.last_flush = time.monotonic()

    def _flush_if_due(self, slot: _Slot) -> None:
        active = slot.active
        if active is None or not active.writer.pending_samples:
            return
        if time.monotonic() - active.last_flush >= FLUSH_PERIOD:
            active.writer.flush()
            active.last_flush = time.monotonic()

    def _run_event(self, active: _ActiveRun, run_time: float | None, kind: str,
                   message: str) -> None:
        stored = EVENT_KINDS.get(kind, EventKind.INFO)
        user_id = active.stop_user_id if kind in ("abort", "estop") else None
        with session_scope(self.sessions) as session:
            run = session.get(Run, active.run_id)
            session.add(Event(run_id=run.id, bench_id=run.bench_id, run_time=run_time,
                              kind=stored, message=message, user_id=user_id,
                              data={"loop_kind": kind}))
        if kind not in QUIET_KINDS:
            active.end_message = message

    def _store_latch(self, slot: _Slot, reason: str | None, at: datetime | None, message: str,
                     user_id: int | None) -> None:
        """The bench's e-stop latch (None: released) into its row, with the operator's event,
        in one transaction."""
        with session_scope(self.sessions) as session:
            session.execute(update(Bench).where(Bench.id == slot.id)
                            .values(estop_reason=reason, estopped_at=at))
            session.add(Event(bench_id=slot.id, kind=EventKind.OPERATOR_ACTION,
                              message=message, user_id=user_id))

    # -- the bench thread ------------------------------------------------------------------------

    def _bench_loop(self, slot: _Slot) -> None:
        while True:
            try:
                item = slot.inbox.get(timeout=FLUSH_PERIOD)
            except Empty:
                item = ("tick",)
            try:
                if item[0] == "stop":
                    self._shutdown_bench(slot)
                    return
                self._handle(slot, item)
                self._flush_if_due(slot)
                self._dispatch(slot)
            except Exception:
                logger.exception("bench %s: handling %r failed", slot.name, item[0])

    def _handle(self, slot: _Slot, item: tuple) -> None:
        kind = item[0]
        if kind in ("tick", "wake"):
            return
        if kind == "lost":
            self._worker_lost(slot, item[1], item[2])
            return
        link, run_id = item[1], item[2]
        active = slot.active
        if link is not slot.link or active is None or active.run_id != run_id:
            return  # from a worker or a run we no longer track
        if kind == "frames":
            self._store_frames(active, item[3])
        elif kind == "event":
            self._run_event(active, *item[3:])
        elif kind == "done":
            self._finish(slot, item[3], item[4], "", complete=True)

    def _worker_lost(self, slot: _Slot, link: _Link, reason: str) -> None:
        with slot.lock:
            if slot.link is link:
                slot.link = None
            process = slot.process  # before the monitor can spawn a new one
        link.close()
        exit_code = _reap(process, 2.0)
        if exit_code is not None:
            reason += f"; worker process exited with code {exit_code}"
        logger.warning("bench %s: worker lost (%s)", slot.name, reason)
        if slot.active is None:
            return
        message = f"worker lost mid-run: {reason}"
        try:
            self._run_event(slot.active, None, "fault", message)
        except Exception:
            logger.exception("run %d: storing the fault event failed", slot.active.run_id)
        self._finish(slot, "failed", None, message, complete=False)

    def _shutdown_bench(self, slot: _Slot) -> None:
        self._interrupt_active(slot, "the server stopped while the run was running")
        link = slot.link
        if link is not None:
            link.send(("shutdown",))

    # -- workers ---------------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                sock, peer = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._thread(self._handshake, f"scheduler-hello-{peer[1]}", sock, peer)

    def _handshake(self, sock: socket.socket, peer: tuple) -> None:
        """Authenticate a new connection and take its hello; closed if it does not manage in
        HANDSHAKE_TIMEOUT (the socket is shut down, which unblocks the reads)."""
        sock.setblocking(True)
        timer = threading.Timer(HANDSHAKE_TIMEOUT, lambda: _shutdown(sock))
        timer.start()
        conn = Connection(os.dup(sock.fileno()))
        try:
            deliver_challenge(conn, self.authkey)
            answer_challenge(conn, self.authkey)
            hello = conn.recv()
        except Exception as exc:  # wrong key, garbage, timeout
            logger.warning("worker connection from %s refused: %s", peer[0], exc)
            conn.close()
            sock.close()
            return
        finally:
            timer.cancel()
        link = self._register(conn, sock, hello)
        if link is not None:
            self._reader_loop(link)

    def _register(self, conn: Connection, sock: socket.socket, hello: Any) -> _Link | None:
        """Attach a worker that said hello to its bench, or reject it."""
        ok = isinstance(hello, tuple) and len(hello) >= 2 and hello[0] == "hello"
        name = hello[1] if ok and isinstance(hello[1], str) else None
        info = hello[2] if ok and len(hello) > 2 and isinstance(hello[2], dict) else {}
        link = _Link(conn, sock, name or "?", info)
        reason = None if ok else "expected a hello"
        try:
            slot = self._slot(name) if name is not None else None
        except KeyError:
            slot, reason = None, f"unknown bench {name!r}"
        if slot is not None and info.get("channels") != list(CHANNEL_NAMES):
            # rows carry no names: a worker of another version would store speed_l as torque_l
            reason = ("the worker records other channels than this server stores (another "
                      "trackbench version?): update both to the same version")
        if slot is not None and reason is None:
            with slot.lock:
                if self._stopping.is_set():
                    reason = "the server is stopping"
                elif slot.link is not None:
                    reason = f"bench {name!r} already has a worker"
                else:
                    slot.link, slot.failures = link, 0
        if slot is None or reason is not None:
            logger.warning("worker rejected: %s", reason)
            link.send(("reject", reason))
            link.close()
            return None
        link.send(("welcome", {"bench": name, "kind": slot.kind, "config": self._config(slot)}))
        logger.info("bench %s: worker connected (%s)", name, info)
        slot.inbox.put(("wake",))
        return link

    def _reader_loop(self, link: _Link) -> None:
        slot = self._slots[link.bench]
        while True:
            try:
                message = link.conn.recv()
            except (EOFError, OSError) as exc:
                if not self._stopping.is_set():
                    slot.inbox.put(("lost", link, f"connection closed ({type(exc).__name__})"))
                link.close()
                return
            link.last_seen = time.monotonic()
            kind = message[0]
            if kind == "heartbeat":
                continue
            if kind == "started":
                link.t0[message[1]] = message[2]
                continue
            if kind == "frames":
                table = np.asarray(message[2], dtype=float).reshape(-1, len(CHANNEL_NAMES))
                self._publish_frames(link, message[1], table)
                slot.inbox.put(("frames", link, message[1], table))
            elif kind == "event":
                run_id, run_time, loop_kind, text = message[1:5]
                self.hub.publish(run_id, {
                    "type": "event", "run_id": run_id, "time": run_time,
                    "kind": EVENT_KINDS.get(loop_kind, EventKind.INFO).value,
                    "loop_kind": loop_kind, "message": text,
                })  # fmt: skip
                slot.inbox.put(("event", link, run_id, run_time, loop_kind, text))
            elif kind == "done":
                slot.inbox.put(("done", link, *message[1:4]))
            else:
                logger.warning("bench %s: unknown worker message %r", link.bench, kind)

    def _publish_frames(self, link: _Link, run_id: int, table: np.ndarray) -> None:
        self.hub.publish(run_id, {
            "type": "frame", "run_id": run_id, "time": table[:, 0],
            "channels": {name: table[:, i + 1] for i, name in enumerate(TRACE_CHANNELS)},
            "t0": link.t0.get(run_id),
        })  # fmt: skip

    def _monitor_loop(self) -> None:
        next_refresh = time.monotonic() + REFRESH_PERIOD
        while True:
            for slot in list(self._slots.values()):
                link = slot.link
                if link is not None and time.monotonic() - link.last_seen > HEARTBEAT_TIMEOUT:
                    logger.warning("bench %s: worker silent for %.0f s", slot.name,
                                   HEARTBEAT_TIMEOUT)
                    link.kill()
                    if slot.process is not None:
                        slot.process.kill()
                self._maybe_spawn(slot)
            if time.monotonic() >= next_refresh:
                next_refresh = time.monotonic() + REFRESH_PERIOD
                try:
                    self.refresh_benches()
                except Exception:
                    logger.exception("looking for new benches failed")
            if self._stopping.wait(MONITOR_PERIOD):
                return

    def _config(self, slot: _Slot) -> dict:
        """The bench's configuration (kind-specific JSON: a CAN bench's interface, ids...)."""
        with self.sessions() as session:
            bench = session.get(Bench, slot.id)
            return dict(bench.config or {}) if bench is not None else {}

    def _maybe_spawn(self, slot: _Slot) -> None:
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
        root = Path(__file__).resolve().parents[1]
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
        logger.info("bench %s: spawning a local worker", bench_name)
        # Its own session: a Ctrl-C in the server's terminal reaches the server, which stops
        # the worker in order (bench stopped first); a worker whose server is gone exits.
        return subprocess.Popen(
            [sys.executable, "-m", "app.worker", "--bench", bench_name,
             "--connect", f"{host}:{port}"],
            env=env, cwd=root, start_new_session=True,
        )  # fmt: skip

    # -- introspection (tests, benchmarks) -------------------------------------------------------

    def worker_pid(self, bench_name: str) -> int | None:
        """The pid of the bench's local worker process, if it has one running."""
        process = self._slot(bench_name).process
        return process.pid if process is not None and process.poll() is None else None

    def run_clock_origin(self, bench_name: str, run_id: int) -> float | None:
        """Wall time (``time.time()``) of the run's loop time 0, for a real-time run."""
        link = self._slot(bench_name).link
        return link.t0.get(run_id) if link is not None else None

    def pending(self, bench_name: str) -> int:
        """Messages waiting for the bench's thread (a storage backlog)."""
        return self._slot(bench_name).inbox.qsize()


def _iso(when: datetime | None) -> str | None:
    return when.isoformat() if when is not None else None


def _reap(process: subprocess.Popen | None, timeout: float) -> int | None:
    """Wait for a local worker process to exit (killed after ``timeout``); its exit code."""
    if process is None:
        return None
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


__all__: Sequence[str] = ("BenchBusy", "DEFAULT_BENCH", "Scheduler", "TRACE_CHANNELS")

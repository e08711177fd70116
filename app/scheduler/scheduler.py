"""The Scheduler: the object the API calls. It keeps each bench's queue (one run at a time,
in order, held runs waiting for ``start_run``) and the e-stop policy (a latch, stored, that
no run passes until ``reset``), and wires the other parts together: the worker link
(link.py), worker supervision (supervisor.py) and the recorder (recorder.py).

Each bench has a *bench* thread that owns its storage: it takes the bench's inbox (worker
messages, a lost worker, wake-ups), has the recorder store frames, events and ends, and starts
the next queued run. The API calls ``queue``, ``start_run``, ``abort``, ``estop``, ``reset``,
``pause``, ``resume`` and ``bench_status`` from its own threads.

A reset never starts motion: it releases the latch and pauses the bench's queue, which starts
nothing until an operator resumes it (``resume``); ``pause`` pauses it by hand. The pause is
stored in the bench's row, so a restarted server stays paused. Every e-stop and abort sent to a
worker is watched by the supervisor (supervisor.py: confirmed by the worker, or the worker is
killed and the bench put in its safe state by the server).

One piece, though long: the queue, the latch and the pause are one state machine per bench
under one lock, and splitting its methods across files would hide which of them hold it.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from queue import Empty
from typing import Any

from sqlalchemy import Engine, select, update

from app import run_record
from app.chamber_run import default_chamber
from app.live import LiveHub
from app.protocol import (
    Abort,
    CanLog,
    Done,
    EStop,
    Frames,
    Hello,
    Reject,
    RunEvent,
    Shutdown,
    Start,
    Stopped,
    Welcome,
    WorkerMessage,
)
from app.scheduler.link import WorkerLink, WorkerListener
from app.scheduler.recorder import (
    FLUSH_PERIOD,
    Recorder,
    chamber_reading,
    event_alarms,
    frames_table,
    publish_event,
    publish_frames,
)
from app.scheduler.slot import (
    SLOT_COLUMNS,
    BenchSlot,
    FromWorker,
    InboxItem,
    StopBench,
    StopNote,
    StopWatch,
    UserRef,
    Wake,
    WorkerLost,
    iso,
    user_id,
)
from app.scheduler.supervisor import WorkerSupervisor, reap
from app.settings import load_settings
from app.storage import (
    FINAL_STATES,
    BenchRow,
    EventKind,
    EventRow,
    Profile,
    ProfileVersion,
    Run,
    RunState,
    User,
    make_sessionmaker,
    session_scope,
    transition,
    utcnow,
)
from app.worker import FRAME_INTERVAL
from core.loop import TRACE_COLUMNS
from core.profiles import profile_from_dict
from drivers.registry import VIRTUAL_RUNS_NOTHING, executes_runs

logger = logging.getLogger(__name__)

DEFAULT_BENCH = "emulated"


def conditioning_state(spec: dict[str, Any]) -> RunState:
    """A run's first state once started: ``conditioning`` if its profile conditions the
    chamber first (the worker's "conditioned" event then makes it ``running``)."""
    environment = spec.get("environment") or {}
    return RunState.CONDITIONING if environment.get("conditioning") else RunState.RUNNING


LATE_ABORT_WINDOW = 2.0  # s after a run completed in which an abort counts as racing its end


def just_completed(state: RunState, finished_at: Any) -> bool:
    """The run completed within LATE_ABORT_WINDOW: an abort now raced its end (recorded)."""
    return state is RunState.COMPLETED and finished_at is not None and \
        (utcnow() - finished_at).total_seconds() <= LATE_ABORT_WINDOW


class BenchBusy(Exception):
    """The bench cannot start that run now: it is running another, e-stopped or offline."""


class Scheduler:
    """Queues, starts and supervises runs on the benches (see the module docstring).

    ``start()`` starts the scheduler (recovery, the worker link, the threads), ``stop()``
    stops it; ``start_run(run_id)`` starts one run now."""

    def __init__(
        self,
        engine: Engine,
        *,
        worker_address: tuple[str, int] = ("127.0.0.1", 0),
        authkey: bytes | None = None,
        spawn_local_workers: bool = True,
        frame_interval: float = FRAME_INTERVAL,
        hub: LiveHub | None = None,
        stop_grace: float | None = None,
    ) -> None:
        self.engine = engine
        self.sessions = make_sessionmaker(engine)
        self.hub = hub if hub is not None else LiveHub()
        self.authkey = authkey if authkey is not None else secrets.token_hex(32).encode()
        self.spawn_local_workers = spawn_local_workers
        self.frame_interval = frame_interval
        # s for a worker to confirm a stop (default: TRACKBENCH_STOP_GRACE)
        self.stop_grace = stop_grace if stop_grace is not None else load_settings().stop_grace
        self.recorder = Recorder(engine, self.sessions)
        self._bind = worker_address
        self._listener: WorkerListener | None = None
        self._supervisor: WorkerSupervisor | None = None
        self._slots: dict[str, BenchSlot] = {}
        self._slots_lock = threading.Lock()
        self._stopping = threading.Event()
        self._finished = threading.Condition()
        self._started = False

    # -- life cycle -----------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) workers connect to."""
        if self._listener is None:
            raise RuntimeError("Scheduler.address: the scheduler is not started")
        return self._listener.address

    def start(self) -> None:
        """Recover from a previous server, listen for workers, start the bench threads and
        the supervision of the workers."""
        if self._started:
            raise RuntimeError("Scheduler.start: already started")
        self._started = True
        self.recorder.interrupt_orphans()
        self._ensure_default_bench()
        self._listener = WorkerListener(self._bind, self.authkey, admit=self._admit,
                                        deliver=self._deliver, lost=self._lost,
                                        stopping=self._stopping)
        self._listener.start()
        self.refresh_benches()
        self._supervisor = WorkerSupervisor(
            lambda: list(self._slots.values()), address=self.address, authkey=self.authkey,
            spawn_local_workers=self.spawn_local_workers, refresh=self.refresh_benches,
            stopping=self._stopping, stop_grace=self.stop_grace)
        self._supervisor.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Interrupt running runs, shut the workers down and join every thread."""
        if not self._started or self._stopping.is_set():
            return
        self._stopping.set()
        slots = list(self._slots.values())
        for slot in slots:
            slot.inbox.put(StopBench())  # interrupts its run and tells its worker to shut down
        for slot in slots:
            if slot.thread is not None:
                slot.thread.join(timeout)
            reap(slot.process, timeout)
            if slot.link is not None:
                slot.link.close()  # a remote worker: just hang up
        if self._supervisor is not None:
            self._supervisor.join(timeout)
        if self._listener is not None:
            self._listener.join(timeout)

    def __enter__(self) -> Scheduler:
        self.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()

    def _ensure_default_bench(self) -> None:
        with session_scope(self.sessions) as session:
            if session.scalar(select(BenchRow.id).limit(1)) is None:
                chamber = default_chamber(load_settings().chamber)  # $TRACKBENCH_CHAMBER
                session.add(BenchRow(name=DEFAULT_BENCH, kind="emulated",
                                  config={"chamber": chamber} if chamber else {},
                                  description="emulated dual-side bench (created at start-up)"))

    def refresh_benches(self) -> None:
        """Take up the enabled benches in the database that have no slot yet, and note which
        benches were enabled or disabled (a disabled bench starts no run and gets no worker
        spawned; a worker it has stays connected)."""
        with self.sessions() as session:
            benches = session.execute(select(*SLOT_COLUMNS)).all()
        for row in benches:
            slot = self._slots.get(row.name)
            if slot is not None:  # its latch is the slot's own now (set first, then stored)
                slot.enabled = bool(row.enabled)
            elif row.enabled:
                self._add_slot(row)

    def _add_slot(self, row: Any) -> BenchSlot:
        """The bench's slot (a row of ``SLOT_COLUMNS``), made and its thread started if new;
        a new slot takes up the e-stop latch stored in the row."""
        with self._slots_lock:
            slot = self._slots.get(row.name)
            if slot is None:
                if self._stopping.is_set():
                    raise RuntimeError("the scheduler is stopping")
                slot = self._slots[row.name] = BenchSlot.from_row(row)
                if slot.estopped is not None:
                    logger.warning("bench %s: still latched (%s at %s); no run starts on it "
                                   "until an operator resets it", slot.name, slot.estopped,
                                   iso(slot.estopped_at))
                slot.thread = threading.Thread(target=self._bench_loop, args=(slot,),
                                               name=f"bench-{row.name}", daemon=True)
                slot.thread.start()
        return slot

    def _slot(self, name: str) -> BenchSlot:
        """The bench's slot; KeyError for a bench not in the database."""
        slot = self._slots.get(name)
        if slot is not None:
            return slot
        with self.sessions() as session:
            row = session.execute(select(*SLOT_COLUMNS).where(BenchRow.name == name)).first()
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
        slot.inbox.put(Wake())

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
        its data kept; its worker stops the bench and confirms, see the supervisor).
        ValueError for a run already over, KeyError for an unknown run. An abort that finds
        the run completed, here or on its worker (the race with the run's last cycles), is
        recorded as an event of the run and answered with a ValueError that says so."""
        slot, _ = self._run_slot(run_id)
        watch = None
        with slot.lock:
            active = slot.active
            if active is not None and active.run_id == run_id:
                with self.sessions() as session:  # before the worker can answer
                    active.stop_user_id, name = user_id(session, user)
                active.stop_what = f"abort by {name}"
                if slot.link is not None:
                    watch = self._send_stop(slot, Abort(run_id, name), active.stop_what, run_id)
            else:
                name = self._abort_stored(run_id, user)
        if watch is None:
            if active is None or active.run_id != run_id:
                self._publish_end(run_id, "aborted", name, None)
            return
        self._answer_late_abort(run_id, watch)

    def _answer_late_abort(self, run_id: int, watch: StopWatch) -> None:
        """ValueError if the worker says the run had ended when the abort reached it."""
        if not watch.confirmed.wait(self.stop_grace) or watch.stopped is None:
            return  # unconfirmed: the supervisor's path stops it
        if not watch.stopped.detail.startswith("the run was not running"):
            return
        state = self.wait_for(run_id, 5.0)
        if state is RunState.COMPLETED:
            raise ValueError(f"run {run_id} had already completed when the abort reached its "
                             f"worker: nothing was stopped (recorded as an event of the run)")

    def _abort_stored(self, run_id: int, user: UserRef) -> str:
        """Abort a run no worker has: queued, or over (ValueError; recorded if it completed).
        The message it ended with."""
        with session_scope(self.sessions) as session:
            run = session.get(Run, run_id)
            uid, name = user_id(session, user)
            state, finished = run.state, iso(run.finished_at)
            if just_completed(run.state, run.finished_at):
                session.add(EventRow(run_id=run.id, bench_id=run.bench_id,
                                     kind=EventKind.INFO, user_id=uid,
                                     message=f"abort by {name} after the run had completed "
                                             f"(at {finished}): nothing to abort"))
            if state not in FINAL_STATES:
                when = "before it started" if run.state is RunState.QUEUED else "(no worker had it)"
                transition(run, RunState.ABORTED, message=f"aborted by {name} {when}",
                           user=session.get(User, uid) if uid else None)
                return f"aborted by {name} {when}"
        if just_completed(state, run.finished_at):
            raise ValueError(f"run {run_id} had already completed (at {finished}) when the "
                             f"abort arrived: nothing to abort (recorded as an event of the run)")
        raise ValueError(f"run {run_id} is already {state.value}")

    def _send_stop(self, slot: BenchSlot, message: Abort | EStop, what: str,
                   run_id: int | None) -> StopWatch:
        """Send a stop to the bench's worker, watched by the supervisor (under slot.lock)."""
        watch = StopWatch(what, run_id, slot.link)
        if self._supervisor is not None:  # watched before sent: the answer may come at once
            self._supervisor.watch_stop(slot, watch)
        slot.link.send(message)
        return watch

    def estop(self, bench_name: str, user: UserRef = None) -> None:
        """Emergency stop: the running run ends aborted and the bench is latched e-stopped
        (no run starts, also after a server restart) until ``reset``. KeyError for an unknown
        bench."""
        slot = self._slot(bench_name)
        with slot.lock:
            with self.sessions() as session:  # before the worker can answer
                uid, name = user_id(session, user)
            # Latched and sent first: the stop never waits for the database write.
            slot.estopped, slot.estopped_at = f"e-stopped by {name}", utcnow()
            run_id = None
            if slot.active is not None:
                slot.active.stop_user_id = uid
                slot.active.stop_what = f"e-stop by {name}"
                run_id = slot.active.run_id
            if slot.link is not None:
                self._send_stop(slot, EStop(name), f"e-stop by {name}", run_id)
            try:
                self._store_latch(slot, slot.estopped, slot.estopped_at, f"e-stop by {name}",
                                  uid)
            except Exception:
                logger.exception("bench %s: storing the e-stop latch failed; it holds only "
                                 "until the server restarts", bench_name)
                raise
        logger.warning("bench %s: e-stop by %s", bench_name, name)

    def reset(self, bench_name: str, user: UserRef = None) -> None:
        """Release the bench's e-stop latch (a no-op if it is not latched). A reset never
        starts motion: the bench's queue stays paused until ``resume``."""
        slot = self._slot(bench_name)
        with slot.lock:
            if slot.estopped is None:
                return
            with self.sessions() as session:
                uid, name = user_id(session, user)
            # Stored first: if that fails, the bench stays latched.
            self._store_latch(slot, None, None, f"e-stop reset by {name}; the queue stays "
                                                f"paused until an operator resumes it", uid,
                              paused=True)
            slot.estopped = slot.estopped_at = None
            slot.paused = True

    def pause(self, bench_name: str, user: UserRef = None) -> None:
        """Pause the bench's queue: no run starts from it until ``resume`` (a running run goes
        on). A no-op if it is paused already. KeyError for an unknown bench."""
        self._set_paused(bench_name, True, user)

    def resume(self, bench_name: str, user: UserRef = None) -> None:
        """Resume the bench's queue: its next queued run starts when the bench is free.
        ValueError while it is e-stopped (reset first); a no-op if it is not paused."""
        self._set_paused(bench_name, False, user)

    def _set_paused(self, bench_name: str, paused: bool, user: UserRef) -> None:
        slot = self._slot(bench_name)
        with slot.lock:
            if not paused and slot.estopped is not None:
                raise ValueError(f"bench {bench_name} is {slot.estopped}: reset it first")
            if slot.paused == paused:
                return
            with self.sessions() as session:
                uid, name = user_id(session, user)
            with session_scope(self.sessions) as session:  # stored first, as the latch
                session.execute(update(BenchRow).where(BenchRow.id == slot.id)
                                .values(paused=paused))
                session.add(EventRow(bench_id=slot.id, kind=EventKind.OPERATOR_ACTION,
                                     message=f"queue {'paused' if paused else 'resumed'} by "
                                             f"{name}", user_id=uid))
            slot.paused = paused
        if not paused:
            slot.inbox.put(Wake())

    def bench_status(self, name: str) -> dict[str, Any]:
        """``state`` (idle | running | estopped | offline | virtual), ``run_id``,
        ``worker_alive`` and details. KeyError for an unknown bench."""
        slot = self._slot(name)
        with slot.lock:
            link, active = slot.link, slot.active
            if slot.estopped is not None:
                state = "estopped"
            elif not executes_runs(slot.kind):
                state = "virtual"  # no worker by design, not a fault: it holds imported runs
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
                "estopped_at": iso(slot.estopped_at),
                "paused": slot.paused,
                "next_run": self._next_run(slot),
                "worker": dict(link.info) if link is not None else None,
                "chamber": slot.chamber,
            }

    def _next_run(self, slot: BenchSlot) -> dict[str, Any] | None:
        """``{"id", "profile"}`` of the queued run that starts next (not held), or None."""
        with self.sessions() as session:
            rows = session.execute(
                select(Run.id, Run.parameters, Profile.name)
                .join(ProfileVersion, Run.profile_version_id == ProfileVersion.id)
                .join(Profile, ProfileVersion.profile_id == Profile.id)
                .where(Run.bench_id == slot.id, Run.state == RunState.QUEUED)
                .order_by(Run.created_at, Run.id)
            ).all()
        for run_id, parameters, profile in rows:  # held runs wait for start_run(run_id)
            if not (parameters or {}).get("hold"):
                return {"id": run_id, "profile": profile}
        return None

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

    def _run_slot(self, run_id: int) -> tuple[BenchSlot, RunState]:
        with self.sessions() as session:
            row = session.execute(
                select(Run.state, BenchRow.name).join(BenchRow, Run.bench_id == BenchRow.id)
                .where(Run.id == run_id)
            ).first()
        if row is None:
            raise KeyError(f"unknown run {run_id}")
        return self._slot(row.name), row.state

    def _check_free(self, slot: BenchSlot) -> None:
        if not executes_runs(slot.kind):
            raise BenchBusy(f"bench {slot.name} is virtual: {VIRTUAL_RUNS_NOTHING}")
        if not slot.enabled:
            raise BenchBusy(f"bench {slot.name} is disabled")
        if slot.estopped is not None:
            raise BenchBusy(f"bench {slot.name} is {slot.estopped}; reset it first")
        if slot.paused:
            raise BenchBusy(f"bench {slot.name} is paused; resume it first")
        if slot.active is not None:
            raise BenchBusy(f"bench {slot.name} is running run {slot.active.run_id}")
        if slot.link is None:
            raise BenchBusy(f"bench {slot.name} is offline (no worker connected)")

    def _store_latch(self, slot: BenchSlot, reason: str | None, at: Any, message: str,
                     uid: int | None, paused: bool | None = None) -> None:
        """The bench's e-stop latch (None: released) into its row (and its pause, if given),
        with the operator's event, in one transaction."""
        values: dict[str, Any] = {"estop_reason": reason, "estopped_at": at}
        if paused is not None:
            values["paused"] = paused
        with session_scope(self.sessions) as session:
            session.execute(update(BenchRow).where(BenchRow.id == slot.id).values(**values))
            session.add(EventRow(bench_id=slot.id, kind=EventKind.OPERATOR_ACTION,
                              message=message, user_id=uid))

    # -- the queue (under the slot's lock) ------------------------------------------------------

    def _begin(self, slot: BenchSlot, run_id: int, user: UserRef = None) -> None:
        """queued → running, a trace writer, and the start command to the worker."""
        with session_scope(self.sessions) as session:
            run = session.get(Run, run_id)
            if run is None or run.state is not RunState.QUEUED:
                state = run.state.value if run is not None else "gone"
                raise ValueError(f"run {run_id} is {state}, not queued")
            uid, name = user_id(session, user)
            spec, realtime = dict(run.profile_version.spec), bool(run.realtime)
            how = f"started by {name}" if user is not None else "started from the queue"
            first = conditioning_state(spec)  # the chamber first, if the profile says
            event = transition(run, first, user=session.get(User, uid) if uid else None)
            event.message = f"queued → {first.value} ({how})"
            run.record = run_record.at_start(run, slot.link.info if slot.link else None)
        try:
            profile = profile_from_dict(spec)
        except ValueError as exc:
            self.recorder.fail(run_id, f"invalid profile: {exc}")
            self._publish_end(run_id, "failed", f"invalid profile: {exc}", False)
            return
        slot.active = self.recorder.begin(run_id, profile)
        self.hub.publish(run_id, {"type": "state", "run_id": run_id, "state": first.value})
        # a failed send: the link's reader reports the worker lost, which fails the run
        slot.link.send(Start(run_id, spec, realtime, frame_interval=self.frame_interval))
        logger.info("bench %s: run %d started (%s)", slot.name, run_id,
                    "real time" if realtime else "as fast as possible")

    def _dispatch(self, slot: BenchSlot) -> None:
        """Start the bench's next queued run (not held) if the bench is free."""
        if self._stopping.is_set():
            return
        with slot.lock:
            busy = slot.active is not None or slot.estopped is not None or slot.paused
            if busy or slot.link is None or not slot.enabled or not executes_runs(slot.kind):
                return
            with self.sessions() as session:
                rows = session.execute(
                    select(Run.id, Run.parameters)
                    .where(Run.bench_id == slot.id, Run.state == RunState.QUEUED)
                    .order_by(Run.created_at, Run.id)
                ).all()
            for run_id, parameters in rows:  # held runs wait for start_run(run_id)
                if not (parameters or {}).get("hold"):
                    self._begin(slot, run_id)
                    return

    def _publish_end(self, run_id: int, state: str, message: str, passed: bool | None) -> None:
        self.hub.publish(run_id, {"type": "state", "run_id": run_id, "state": state})
        self.hub.publish(run_id, {"type": "end", "run_id": run_id, "state": state,
                                  "message": message, "passed": passed})
        with self._finished:
            self._finished.notify_all()

    # -- the worker link's calls (a worker's reader thread) -------------------------------------

    def _admit(self, link: WorkerLink, hello: Hello) -> Reject | None:
        """Welcome a worker that said hello and attach it to its bench, or say why not."""
        try:
            slot = self._slot(hello.bench)
        except KeyError:
            return Reject(f"unknown bench {hello.bench!r}")
        if not executes_runs(slot.kind):
            return Reject(f"bench {hello.bench!r} is virtual: {VIRTUAL_RUNS_NOTHING}")
        if hello.channels != TRACE_COLUMNS:
            # rows carry no names: a worker of another version would store speed_l as torque_l
            return Reject("the worker records other channels than this server stores (another "
                          "trackbench version?): update both to the same version")
        with self.sessions() as session:
            bench = session.get(BenchRow, slot.id)
            config = dict(bench.config or {}) if bench is not None else {}
        with slot.lock:  # welcomed before attached: no Start can overtake the Welcome
            if self._stopping.is_set():
                return Reject("the server is stopping")
            if slot.link is not None:
                return Reject(f"bench {hello.bench!r} already has a worker")
            link.send(Welcome(hello.bench, slot.kind, config))
            slot.link, slot.failures, slot.config = link, 0, config
        logger.info("bench %s: worker connected (%s)", hello.bench, link.info)
        slot.inbox.put(Wake())
        return None

    def _deliver(self, link: WorkerLink, message: WorkerMessage) -> None:
        """A run's message: to the live hub at once, then to the bench's thread to store."""
        slot = self._slots[link.bench]
        if isinstance(message, Frames):
            table = frames_table(message.rows)
            publish_frames(self.hub, message.run_id, table, link.t0.get(message.run_id))
            alarms = slot.chamber["alarms"] if slot.chamber and slot.chamber["run_id"] == \
                message.run_id else []
            slot.chamber = chamber_reading(message.run_id, table, alarms) or slot.chamber
            slot.inbox.put(FromWorker(link, message, table))
        elif isinstance(message, RunEvent):
            publish_event(self.hub, message.run_id, message.time, message.kind,
                          message.message)
            alarm = event_alarms(message.message)
            if alarm is not None and slot.chamber is not None:
                slot.chamber = {**slot.chamber, **alarm}
            slot.inbox.put(FromWorker(link, message))
        elif isinstance(message, CanLog | Done):
            slot.inbox.put(FromWorker(link, message))
        elif isinstance(message, Stopped):  # at once, here: the supervisor waits for it
            if self._supervisor is not None:
                self._supervisor.confirm_stop(slot, message)
        else:
            logger.warning("bench %s: unexpected %s from its worker", link.bench,
                           type(message).__name__)

    def _lost(self, link: WorkerLink, reason: str) -> None:
        self._slots[link.bench].inbox.put(WorkerLost(link, reason))

    # -- the bench thread -----------------------------------------------------------------------

    def _bench_loop(self, slot: BenchSlot) -> None:
        while True:
            try:
                item: InboxItem | None = slot.inbox.get(timeout=FLUSH_PERIOD)
            except Empty:
                item = None  # a tick: flush what waits, look at the queue
            try:
                if isinstance(item, StopBench):
                    self._shutdown_bench(slot)
                    return
                self._handle(slot, item)
                self.recorder.flush_if_due(slot.active)
                self._dispatch(slot)
            except Exception:
                logger.exception("bench %s: handling %s failed", slot.name,
                                 type(item).__name__)

    def _handle(self, slot: BenchSlot, item: InboxItem | None) -> None:
        if isinstance(item, WorkerLost):
            self._worker_lost(slot, item.link, item.reason)
        if isinstance(item, StopNote):
            self.recorder.store_note(slot.id, slot.active, item)
        if not isinstance(item, FromWorker):
            return
        message, active = item.message, slot.active
        if item.link is not slot.link or active is None or active.run_id != message.run_id:
            return  # from a worker or a run we no longer track
        if isinstance(message, Frames):
            self.recorder.store_frames(active, item.table)
        elif isinstance(message, RunEvent):
            self.recorder.store_event(active, message.time, message.kind, message.message)
            if message.kind == "conditioned" and self.recorder.conditioned(active):
                self.hub.publish(active.run_id, {"type": "state", "run_id": active.run_id,
                                                 "state": "running"})
        elif isinstance(message, CanLog):
            self.recorder.store_can_log(active, message.seq, message.data)
        elif isinstance(message, Done):
            if active.stop_what is not None and message.status == "completed":
                self.recorder.store_event(active, None, "late_stop", f"{active.stop_what} "
                                          f"arrived in the run's last cycles: it ran to its end")
            self._finish(slot, message.status, message.metrics, "", complete=True)

    def _finish(self, slot: BenchSlot, status: str, lateness: dict | None, why: str,
                complete: bool) -> None:
        active = slot.active
        try:
            message, metrics = self.recorder.finish(active, status, lateness, why, complete)
        finally:  # the bench is free even if storing failed (a restart then interrupts it)
            with slot.lock:
                slot.active = None
        self._publish_end(active.run_id, status, message, metrics.get("passed"))
        logger.info("bench %s: run %d %s%s", slot.name, active.run_id, status,
                    f" ({message})" if message else "")

    def _worker_lost(self, slot: BenchSlot, link: WorkerLink, reason: str) -> None:
        with slot.lock:
            if slot.link is link:
                slot.link = None
            process = slot.process  # before the supervisor can spawn a new one
        link.close()
        exit_code = reap(process, 2.0)
        if exit_code is not None:
            reason += f"; worker process exited with code {exit_code}"
        logger.warning("bench %s: worker lost (%s)", slot.name, reason)
        if slot.active is None:
            return
        forced = slot.active.forced_stop
        if forced is not None:  # the supervisor's stop path: the run ends as asked, aborted
            message = f"{slot.active.stop_what}: the server stopped the bench ({forced})"
            self._finish(slot, "aborted", None, message, complete=False)
            return
        message = f"worker lost mid-run: {reason}"
        try:
            self.recorder.store_event(slot.active, None, "fault", message)
        except Exception:
            logger.exception("run %d: storing the fault event failed", slot.active.run_id)
        if exit_code is None:  # a link cut, no process seen dying: the run's end is unknown
            self._interrupt(slot, f"{message}; its data is kept")
            return
        self._finish(slot, "failed", None, message, complete=False)

    def _interrupt(self, slot: BenchSlot, why: str) -> None:
        """The bench's active run ends interrupted, the frames that came kept."""
        active = slot.active
        try:
            self.recorder.interrupt(active, why)
        finally:
            with slot.lock:
                slot.active = None
        self._publish_end(active.run_id, "interrupted", why, False)
        logger.info("bench %s: run %d interrupted (%s)", slot.name, active.run_id, why)

    def _shutdown_bench(self, slot: BenchSlot) -> None:
        active = slot.active
        if active is not None:
            why = "the server stopped while the run was running"
            self.recorder.interrupt(active, why)
            slot.active = None
            self._publish_end(active.run_id, "interrupted", why, False)
        if slot.link is not None:
            slot.link.send(Shutdown())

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

"""A bench as the scheduler runs it (``BenchSlot``), the run it executes (``ActiveRun``) and
what its bench thread's inbox carries.

The inbox serialises everything that touches a bench's storage on its one thread: worker
messages (``FromWorker``), a lost worker (``WorkerLost``), a nudge to look at the queue
(``Wake``), what a stop did (``StopNote``) and the order to stop (``StopBench``). A stop the
server asked a worker for is a ``StopWatch`` until the worker confirms it or the supervisor
forces it (supervisor.py).
"""

from __future__ import annotations

import subprocess
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from queue import Queue
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.protocol import Stopped, WorkerMessage
from app.storage import BenchRow, TraceWriter, User
from core.profiles import TestProfile

if TYPE_CHECKING:
    from app.scheduler.link import WorkerLink

UserRef = User | str | None

# A bench's row as a slot is made from it (see Scheduler._add_slot).
SLOT_COLUMNS = (BenchRow.id, BenchRow.name, BenchRow.kind, BenchRow.enabled, BenchRow.estop_reason,
                BenchRow.estopped_at, BenchRow.paused)


@dataclass
class ActiveRun:
    """The run a bench is executing, as its bench thread tracks it."""

    run_id: int
    profile: TestProfile
    writer: TraceWriter
    started: float = field(default_factory=time.perf_counter)
    last_flush: float = field(default_factory=time.monotonic)
    stop_user_id: int | None = None  # who aborted or e-stopped it
    end_message: str = ""  # the last event that says why it ended
    storage_error: bool = False
    stop_what: str | None = None  # "e-stop by alice", once a stop was asked for
    forced_stop: str | None = None  # the supervisor killed its worker to stop it: why


@dataclass
class StopWatch:
    """A stop the server sent a worker (``EStop`` or ``Abort``), until it is confirmed."""

    what: str  # "e-stop by alice", "abort by alice"
    run_id: int | None  # the run it stops (None: an e-stop with no run running)
    link: WorkerLink
    accepted: float = field(default_factory=time.monotonic)
    confirmed: threading.Event = field(default_factory=threading.Event)
    stopped: Stopped | None = None  # the worker's confirmation
    confirmed_after: float | None = None  # s from accepted to the confirmation's arrival

    def confirm(self, message: Stopped) -> None:
        self.stopped = message
        self.confirmed_after = time.monotonic() - self.accepted
        self.confirmed.set()


@dataclass(frozen=True)
class Wake:
    """Look at the queue now (a run was queued, a worker connected, a latch was reset)."""


@dataclass(frozen=True)
class StopBench:
    """The scheduler is stopping: interrupt the run, shut the worker down, end the thread."""


@dataclass(frozen=True)
class WorkerLost:
    link: WorkerLink
    reason: str


@dataclass(frozen=True)
class FromWorker:
    """A worker's message about a run, as its reader received it (Frames with ``table``, the
    rows as one array, already made for the live hub)."""

    link: WorkerLink
    message: WorkerMessage
    table: np.ndarray | None = None


@dataclass(frozen=True)
class StopNote:
    """What a stop did (confirmed by the worker or forced by the supervisor), to store as an
    event of the run (``run_id``) or of the bench; ``data`` says which path stopped it."""

    run_id: int | None
    kind: str  # an EventKind value
    message: str
    data: dict


InboxItem = Wake | StopBench | WorkerLost | FromWorker | StopNote


class BenchSlot:
    """A bench as the scheduler runs it: its worker link and process, its run, its latch."""

    def __init__(self, bench_id: int, name: str, kind: str, enabled: bool,
                 estopped: str | None = None, estopped_at: datetime | None = None,
                 paused: bool = False) -> None:
        self.id, self.name, self.kind, self.enabled = bench_id, name, kind, enabled
        self.config: dict = {}  # the bench's config, as its worker was welcomed with it
        self.lock = threading.RLock()
        self.inbox: Queue[InboxItem] = Queue()
        self.link: WorkerLink | None = None
        self.process: subprocess.Popen | None = None
        self.active: ActiveRun | None = None
        # The e-stop latch: why and when, while latched. Stored in the bench's row too
        # (estop_reason, estopped_at), so a new server starts with it latched.
        self.estopped = estopped
        self.estopped_at = estopped_at
        # The queue's pause: set by a reset (a reset never starts motion) or an operator,
        # cleared by resume; stored in the row (paused) too.
        self.paused = paused
        self.stops: list[StopWatch] = []  # stops sent to the worker, not yet confirmed
        self.spawn_after = 0.0  # monotonic time before which no respawn
        self.failures = 0  # spawns in a row that died before saying hello
        self.thread: threading.Thread | None = None
        # the last chamber reading in a run's frames (recorder.chamber_reading), kept after
        # the run; None until a run on this bench had a chamber
        self.chamber: dict | None = None

    @classmethod
    def from_row(cls, row: Any) -> BenchSlot:
        """A slot from a row of ``SLOT_COLUMNS`` (with its stored e-stop latch)."""
        return cls(row.id, row.name, row.kind, bool(row.enabled), row.estop_reason,
                   row.estopped_at, bool(row.paused))


def user_name(user: UserRef) -> str:
    if user is None:
        return "unknown user"
    return user.name if isinstance(user, User) else str(user)


def user_id(session: Session, user: UserRef) -> tuple[int | None, str]:
    """(id, name) of a user given as a User, a name or None."""
    if user is None or isinstance(user, User):
        return (user.id if user is not None else None), user_name(user)
    return session.scalar(select(User.id).where(User.name == user)), user_name(user)


def iso(when: datetime | None) -> str | None:
    return when.isoformat() if when is not None else None

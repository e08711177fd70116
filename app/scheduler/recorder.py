"""The recorder: a run's frames into its ``TraceWriter``, its events, its metrics and its end
into storage, and what the live hub hears of it.

All storage calls run on the bench's own thread (app/scheduler/scheduler.py), so a slow
database delays nothing but that bench's storing; the live hub is fed from the worker's reader
at once (``publish_frames``, ``publish_event``). A run's state changes only through
``app.storage.transition``. ``Recorder.metrics`` is the one place a run's metrics are computed.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from app.live import LiveHub
from app.scheduler.slot import ActiveRun, StopNote
from app.storage import (
    CanLogChunk,
    EventKind,
    EventRow,
    Run,
    RunState,
    TraceWriter,
    User,
    read_full_trace,
    session_scope,
    trace_info,
    transition,
)
from core.loop import CHAMBER_STATE_CODES, ENVIRONMENT_CHANNELS, TRACE_COLUMNS
from core.metrics import json_safe, run_metrics
from core.profiles import TestProfile

logger = logging.getLogger(__name__)

TRACE_CHANNELS = TRACE_COLUMNS[1:]  # "time" is the trace's own column
FLUSH_PERIOD = 1.0  # s of wall time: the longest a received frame waits to be stored

# The loop's event kinds as stored event kinds.
EVENT_KINDS = {
    "limit_trip": EventKind.LIMIT_TRIP,
    "fault": EventKind.FAULT,
    "abort": EventKind.OPERATOR_ACTION,
    "estop": EventKind.OPERATOR_ACTION,
}
QUIET_KINDS = ("start", "end", "upper_flag")  # events that do not say why a run ended


def frames_table(rows: list) -> np.ndarray:
    """A Frames message's rows as one (n, channels) array, time first."""
    return np.asarray(rows, dtype=float).reshape(-1, len(TRACE_COLUMNS))


def publish_frames(hub: LiveHub, run_id: int, table: np.ndarray, t0: float | None) -> None:
    hub.publish(run_id, {
        "type": "frame", "run_id": run_id, "time": table[:, 0],
        "channels": {name: table[:, i + 1] for i, name in enumerate(TRACE_CHANNELS)},
        "t0": t0,
    })  # fmt: skip


def chamber_reading(run_id: int, table: np.ndarray, alarms: list[str]
                    ) -> dict[str, Any] | None:
    """The last chamber reading in a run's frames, for the bench status (None: the frames
    carry none, the run has no chamber). ``alarms``: those the run's events named."""
    time_s, (temperature, humidity, temperature_set, humidity_set, code) = (
        float(table[-1, 0]), (float(v) for v in table[-1, -len(ENVIRONMENT_CHANNELS):]))
    if not math.isfinite(temperature):
        return None
    state = next((name for name, value in CHAMBER_STATE_CODES.items() if value == code), None)
    return {"run_id": run_id, "time": time_s, "temperature_c": temperature,
            "humidity_pct": _finite(humidity), "state": state, "alarms": alarms,
            "setpoints": {"temperature_c": _finite(temperature_set),
                          "humidity_pct": _finite(humidity_set)}}


def event_alarms(message: str) -> dict[str, Any] | None:
    """``{"alarms", "state"}`` an event names ("abort: chamber alarm: door_open, over_temperature
    (state alarm)", app/chamber_run.py), None if it names no chamber alarm."""
    _, found, rest = message.partition("chamber alarm: ")
    if not found:
        return None
    names, _, state = rest.rpartition(" (state ")
    return {"alarms": [] if names == "no alarm bit set" else names.split(", "),
            "state": state.rstrip(")") or None}


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def publish_event(hub: LiveHub, run_id: int, run_time: float, loop_kind: str,
                  message: str) -> None:
    hub.publish(run_id, {
        "type": "event", "run_id": run_id, "time": run_time,
        "kind": EVENT_KINDS.get(loop_kind, EventKind.INFO).value,
        "loop_kind": loop_kind, "message": message,
    })  # fmt: skip


class Recorder:
    """Stores runs: see the module docstring. Every method but ``begin`` runs on the bench's
    thread."""

    def __init__(self, engine: Engine, sessions: sessionmaker[Session]) -> None:
        self.engine, self.sessions = engine, sessions

    def begin(self, run_id: int, profile: TestProfile) -> ActiveRun:
        """A run that has just started: its trace writer, its clock."""
        return ActiveRun(run_id, profile, TraceWriter(self.engine, run_id, TRACE_CHANNELS))

    def store_frames(self, active: ActiveRun, table: np.ndarray) -> None:
        try:
            active.writer.append(table[:, 0], {name: table[:, i + 1]
                                               for i, name in enumerate(TRACE_CHANNELS)})
        except ValueError as exc:  # a frame the trace cannot hold (non-finite values)
            if not active.storage_error:
                active.storage_error = True
                self.store_event(active, None, "fault", f"frames not stored: {exc}")
            return
        if active.writer.pending_samples == 0:
            active.last_flush = time.monotonic()

    def flush_if_due(self, active: ActiveRun | None) -> None:
        if active is None or not active.writer.pending_samples:
            return
        if time.monotonic() - active.last_flush >= FLUSH_PERIOD:
            active.writer.flush()
            active.last_flush = time.monotonic()

    def store_event(self, active: ActiveRun, run_time: float | None, kind: str,
                    message: str) -> None:
        stored = EVENT_KINDS.get(kind, EventKind.INFO)
        user_id = active.stop_user_id if kind in ("abort", "estop") else None
        with session_scope(self.sessions) as session:
            run = session.get(Run, active.run_id)
            session.add(EventRow(run_id=run.id, bench_id=run.bench_id, run_time=run_time,
                              kind=stored, message=message, user_id=user_id,
                              data={"loop_kind": kind}))
        if kind not in QUIET_KINDS:
            active.end_message = message

    def store_can_log(self, active: ActiveRun, seq: int, data: bytes) -> None:
        """A piece of the run's CAN bus log (GET /api/runs/{id}/canlog joins them)."""
        with session_scope(self.sessions) as session:
            session.add(CanLogChunk(run_id=active.run_id, seq=seq, data=data))

    def store_note(self, bench_id: int, active: ActiveRun | None, note: StopNote) -> None:
        """What a stop did, as an event of its run (or of the bench, if it stopped none)."""
        user_id = active.stop_user_id if active is not None and \
            active.run_id == note.run_id else None
        with session_scope(self.sessions) as session:
            session.add(EventRow(run_id=note.run_id, bench_id=bench_id, kind=EventKind(note.kind),
                                 message=note.message, user_id=user_id, data=note.data))

    def finish(self, active: ActiveRun, status: str, lateness: dict | None, why: str,
               complete: bool) -> tuple[str, dict]:
        """Store the run's end: flush (and close) the trace, metrics, final state. Returns
        (the message it ended with, its metrics); raises if storing the state failed."""
        try:
            if complete:
                active.writer.close()
            else:  # frames may be missing: keep what came, but do not call it complete
                active.writer.flush()
        except Exception:
            logger.exception("run %d: storing the last frames failed", active.run_id)
        metrics = self.metrics(active, status, lateness)
        message = why or active.end_message
        with session_scope(self.sessions) as session:
            run = session.get(Run, active.run_id)
            run.metrics = metrics
            run.passed = bool(metrics.get("passed"))
            run.verdict = metrics.get("verdict")
            user = session.get(User, active.stop_user_id) if active.stop_user_id else None
            transition(run, status, message=message,
                       user=user if status == RunState.ABORTED else None)
        return message, metrics

    def metrics(self, active: ActiveRun, status: str, lateness: dict | None) -> dict:
        """run_metrics of the stored trace, the worker's lateness (an imported run's: its
        simulation's wall time and real-time factor), wall time and samples."""
        wall_time = time.perf_counter() - active.started
        try:
            data = read_full_trace(self.engine, active.run_id)
            metrics = run_metrics({**data.channels, "time": data.time}, active.profile, status,
                                  timing=lateness)
            metrics["samples"] = len(data)
        except Exception:
            logger.exception("run %d: metrics failed", active.run_id)
            metrics = {"status": status, "passed": False, "samples": 0}
        metrics.update(lateness or {})
        metrics.setdefault("wall_time_s", wall_time)  # an imported run brings its own
        return json_safe(metrics)

    def conditioned(self, active: ActiveRun) -> bool:
        """conditioning → running (the chamber is ready, the drive test starts); False if the
        run was not conditioning."""
        with session_scope(self.sessions) as session:
            run = session.get(Run, active.run_id)
            if run.state is not RunState.CONDITIONING:
                return False
            transition(run, RunState.RUNNING)
        return True

    def interrupt(self, active: ActiveRun, why: str) -> None:
        """The run ends interrupted (the server stops), the frames that came kept."""
        try:
            active.writer.flush()
        except Exception:
            logger.exception("run %d: storing the last frames failed", active.run_id)
        with session_scope(self.sessions) as session:
            transition(session.get(Run, active.run_id), RunState.INTERRUPTED, message=why)

    def fail(self, run_id: int, message: str) -> None:
        """A run that could not start ends failed."""
        with session_scope(self.sessions) as session:
            transition(session.get(Run, run_id), RunState.FAILED, message=message)

    def interrupt_orphans(self) -> None:
        """Runs left ``running`` by a server that went away: interrupted, data kept."""
        with session_scope(self.sessions) as session:
            left = select(Run).where(Run.state.in_([RunState.RUNNING, RunState.CONDITIONING]))
            for run in session.scalars(left).all():
                kept = samples(session, run.id)
                transition(run, RunState.INTERRUPTED,
                           message=f"the server restarted while the run was {run.state.value}; "
                                   f"{kept} samples kept")
                logger.info("run %d: interrupted (found running at start-up)", run.id)


def samples(session: Session, run_id: int) -> int:
    try:
        return trace_info(session, run_id).n_samples
    except ValueError:  # no trace yet
        return 0

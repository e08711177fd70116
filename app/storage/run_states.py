"""The run state machine: the states and the legal moves between them.

    queued ──► running ──► completed | aborted | failed | interrupted
       │          ▲
       ├─► conditioning ──► aborted | failed | interrupted
       └─────► aborted

``conditioning``: the environmental chamber is brought to the profile's conditions before the
drive test (app/chamber_run.py); the run is running once the chamber is conditioned.

The end states are final. ``Run.state`` (``app.storage.models``) checks every assignment
against this table, so no code path can skip it. This module imports no ORM model, so the
models can use it and ``app.storage.runs.transition`` can use both.
"""

from __future__ import annotations

import enum


class RunState(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"
    FAILED = "failed"
    INTERRUPTED = "interrupted"
    CONDITIONING = "conditioning"  # last: the order of the CHECK constraint (migration 0005)


TRANSITIONS: dict[RunState, frozenset[RunState]] = {
    RunState.QUEUED: frozenset({RunState.CONDITIONING, RunState.RUNNING, RunState.ABORTED}),
    RunState.CONDITIONING: frozenset(
        {RunState.RUNNING, RunState.ABORTED, RunState.FAILED, RunState.INTERRUPTED}
    ),
    RunState.RUNNING: frozenset(
        {RunState.COMPLETED, RunState.ABORTED, RunState.FAILED, RunState.INTERRUPTED}
    ),
    RunState.COMPLETED: frozenset(),
    RunState.ABORTED: frozenset(),
    RunState.FAILED: frozenset(),
    RunState.INTERRUPTED: frozenset(),
}
FINAL_STATES = frozenset(state for state, targets in TRANSITIONS.items() if not targets)


def as_state(value: RunState | str) -> RunState:
    """``value`` as a ``RunState``; ValueError naming the valid states otherwise."""
    try:
        return RunState(value)
    except ValueError:
        valid = ", ".join(state.value for state in RunState)
        raise ValueError(f"unknown run state {value!r} (valid: {valid})") from None


def check_transition(
    old: RunState | str | None, new: RunState | str, run_id: int | None = None
) -> RunState:
    """Return ``new`` as a ``RunState`` if ``old → new`` is legal, else raise ValueError.

    ``old`` is None for a run being created, which must start ``queued``.
    """
    target = as_state(new)
    name = "run" if run_id is None else f"run {run_id}"
    if old is None:
        if target is not RunState.QUEUED:
            raise ValueError(f"{name}: a new run starts queued, not {target.value}")
        return target
    source = as_state(old)
    if target not in TRANSITIONS[source]:
        allowed = ", ".join(sorted(s.value for s in TRANSITIONS[source])) or "none, it is final"
        raise ValueError(
            f"{name}: illegal state transition {source.value} → {target.value} "
            f"(allowed from {source.value}: {allowed})"
        )
    return target

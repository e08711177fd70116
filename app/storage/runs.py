"""The run state machine.

    queued ──► running ──► completed | aborted | failed | interrupted
       └─────► aborted

The end states are final. ``Run.state`` checks every assignment against this table (so no code
path can skip it; assigning the current state again is a no-op). ``transition`` is the normal
way to change state: it refuses X → X too, stamps the start and finish times and logs a
``state`` event with who did it.
"""

from __future__ import annotations

from datetime import datetime

from app.storage.models import Event, EventKind, Run, RunState, User, utcnow

TRANSITIONS: dict[RunState, frozenset[RunState]] = {
    RunState.QUEUED: frozenset({RunState.RUNNING, RunState.ABORTED}),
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


def transition(
    run: Run,
    new: RunState | str,
    *,
    message: str = "",
    user: User | None = None,
    at: datetime | None = None,
) -> Event:
    """Move ``run`` to state ``new`` (ValueError if illegal) and log it as a ``state`` event.

    Sets ``started_at`` on entering ``running`` and ``finished_at`` on entering an end state;
    a non-empty ``message`` (why it failed, who aborted) is kept on the run too. The event is
    appended to ``run.events``, so it is saved with the run. Returns the event.
    """
    at = at or utcnow()
    old = run.state
    run.state = check_transition(old, new, run_id=run.id)
    if run.state is RunState.RUNNING:
        run.started_at = at
    if run.state in FINAL_STATES:
        run.finished_at = at
    if message:
        run.message = message
    event = Event(
        bench=run.bench,
        time=at,
        kind=EventKind.STATE,
        message=message or f"{old.value} → {run.state.value}",
        user=user,
        data={"from": old.value, "to": run.state.value},
    )
    run.events.append(event)
    return event

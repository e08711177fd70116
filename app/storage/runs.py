"""Run state changes: ``transition`` is the normal way to change a run's state.

The states and their legal moves are in ``app.storage.run_states``; ``Run.state`` checks every
assignment against them (assigning the current state again is a no-op). ``transition`` refuses
X → X too, stamps the start and finish times and logs a ``state`` event with who did it.
"""

from __future__ import annotations

from datetime import datetime

from app.storage.models import EventKind, EventRow, Run, User, utcnow
from app.storage.run_states import FINAL_STATES, RunState, check_transition


def transition(
    run: Run,
    new: RunState | str,
    *,
    message: str = "",
    user: User | None = None,
    at: datetime | None = None,
) -> EventRow:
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
    event = EventRow(
        bench=run.bench,
        time=at,
        kind=EventKind.STATE,
        message=message or f"{old.value} → {run.state.value}",
        user=user,
        data={"from": old.value, "to": run.state.value},
    )
    run.events.append(event)
    return event

"""The live WebSocket: ``/api/runs/{id}/live?token=...&rate=HZ`` streams a run's frames.

A bad request is refused before the WebSocket opens, with an HTTP status and a JSON
``{"detail": ...}`` body like any other endpoint (401 no or bad token, 404 unknown run, 422 bad
``rate`` or run id). Once open, the server sends JSON text messages:

- ``{"type": "hello", "run_id", "state", "channels", "units", "rate"}`` first;
- ``{"type": "frame", "run_id", "time": [...], "channels": {name: [...]}}``: a batch of
  samples (decimated to ``rate`` Hz if given); a late joiner first gets the last ~10 s;
- ``{"type": "event", ...}``, ``{"type": "state", "state"}``;
- ``{"type": "dropped", "count"}``: this client was too slow and missed that many messages;
- ``{"type": "end", "state"}``: the run ended; the server then closes the socket (1000).

Non-finite numbers are sent as null. What the client sends is ignored (except that closing
ends the subscription).
"""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from app.api.errors import error_item
from app.api.exports import unit
from app.storage import FINAL_STATES, Run, User, user_for_token
from core.loop import TRACE_COLUMNS
from core.metrics import json_safe

router = APIRouter()
MAX_RATE_HZ = 1000.0
STATE_POLL_S = 2.0  # how often a quiet socket re-checks that its run has not ended


class Refused(Exception):
    def __init__(self, status_code: int, detail: Any) -> None:
        super().__init__(status_code, detail)
        self.status_code, self.detail = status_code, detail


def encode(message: dict[str, Any]) -> str:
    """Strict JSON text; the hub's messages carry their own (encoded once for all clients)."""
    shared = getattr(message, "json", None)
    if callable(shared):
        return shared()
    try:
        return json.dumps(message, allow_nan=False)
    except (TypeError, ValueError):  # numpy values or NaN in it: the slow, careful way
        return json.dumps(json_safe(message), allow_nan=False)


def parse_rate(text: str | None) -> float | None:
    if text is None:
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise Refused(422, [error_item(("query", "rate"),
                                       f"must be a number of Hz in (0, {MAX_RATE_HZ:g}]", text)])
    return rate


def parse_run_id(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) < 2**31:
        raise Refused(422, [error_item(("path", "run_id"), "must be a positive integer", text)])
    return int(text)


def parse_channels(text: str | None) -> list[str] | None:
    if text is None:
        return None
    available = [c for c in TRACE_COLUMNS if c != "time"]
    names = [n.strip() for n in text.split(",") if n.strip() and n.strip() != "time"]
    unknown = [n for n in names if n not in available]
    if not names or unknown:
        problem = f"unknown channel(s) {', '.join(map(repr, unknown))}" if unknown else \
            "name at least one channel"
        raise Refused(422, [error_item(("query", "channels"),
                                       f"{problem} (channels: {', '.join(available)})", text)])
    return names


def check_access(sessions: Any, token: str | None, run_id: int) -> tuple[str, bool]:
    """(run state, ended) for a valid token and an existing run; ``Refused`` otherwise."""
    with sessions() as session:
        if not token:
            raise Refused(401, "not authenticated: pass the token as ?token=...")
        user: User | None = user_for_token(session, token)
        if user is None:
            raise Refused(401, "invalid token: unknown, expired or revoked (log in again)")
        run = session.get(Run, run_id)
        if run is None:
            raise Refused(404, f"run {run_id} not found")
        return run.state.value, run.state in FINAL_STATES


def _token(websocket: WebSocket) -> str | None:
    token = websocket.query_params.get("token")
    header = websocket.headers.get("authorization", "")
    if not token and header.lower().startswith("bearer "):
        token = header[7:].strip()
    return token


async def refuse(websocket: WebSocket, refused: Refused) -> None:
    response = JSONResponse({"detail": refused.detail}, status_code=refused.status_code)
    try:
        await websocket.send_denial_response(response)
    except RuntimeError:  # a server without the denial extension: open, then close with why
        await websocket.accept()
        reason = refused.detail if isinstance(refused.detail, str) else encode(
            {"detail": refused.detail})
        await websocket.close(code=4000 + refused.status_code, reason=reason[:120])


@router.websocket("/runs/{run_id}/live", name="live")
async def live(websocket: WebSocket, run_id: str) -> None:
    app = websocket.app
    try:
        number = parse_run_id(run_id)
        rate = parse_rate(websocket.query_params.get("rate"))
        names = parse_channels(websocket.query_params.get("channels"))
        state, ended = await run_in_threadpool(check_access, app.state.sessions,
                                               _token(websocket), number)
    except Refused as refused:
        await refuse(websocket, refused)
        return
    await websocket.accept()
    channels = names or [c for c in TRACE_COLUMNS if c != "time"]
    await websocket.send_text(encode({
        "type": "hello", "run_id": number, "state": state, "channels": channels,
        "units": {c: unit(c) for c in ["time", *channels]}, "rate": rate}))
    subscription = app.state.scheduler.hub.subscribe(number, rate_hz=rate, channels=names)
    try:
        if ended:
            await _replay(websocket, subscription, number, state)
        else:
            await _stream(websocket, subscription, number)
    except WebSocketDisconnect:
        pass
    finally:
        subscription.close()


async def _replay(websocket: WebSocket, subscription: Any, run_id: int, state: str) -> None:
    """An ended run: what the hub still holds of it (its last seconds), then the end."""
    while (message := subscription.get_nowait()) is not None:
        await websocket.send_text(encode(message))
        if message.get("type") == "end":
            break
    else:
        await websocket.send_text(encode({"type": "end", "run_id": run_id, "state": state}))
    await websocket.close(status.WS_1000_NORMAL_CLOSURE)


async def _stream(websocket: WebSocket, subscription: Any, run_id: int) -> None:
    """Forward the subscription until the run ends or the client goes away."""
    sessions = websocket.app.state.sessions
    receive = asyncio.ensure_future(websocket.receive())
    get = asyncio.ensure_future(subscription.get())
    try:
        while True:
            done, _ = await asyncio.wait({receive, get}, timeout=STATE_POLL_S,
                                         return_when=asyncio.FIRST_COMPLETED)
            if receive in done:
                if receive.result()["type"] == "websocket.disconnect":
                    return
                receive = asyncio.ensure_future(websocket.receive())
            if get in done:
                message = _result(get)
                if message is None:  # the subscription ended without telling why
                    message = {"type": "end", "run_id": run_id,
                               "state": (await run_in_threadpool(_state, sessions, run_id))[0]}
                await websocket.send_text(encode(message))
                if message.get("type") == "end":
                    await websocket.close(status.WS_1000_NORMAL_CLOSURE)
                    return
                get = asyncio.ensure_future(subscription.get())
            if not done:  # quiet: make sure the run did not end while nobody told the hub
                state, ended = await run_in_threadpool(_state, sessions, run_id)
                if ended:
                    await websocket.send_text(encode({"type": "end", "run_id": run_id,
                                                      "state": state}))
                    await websocket.close(status.WS_1000_NORMAL_CLOSURE)
                    return
    finally:
        for task in (receive, get):
            task.cancel()


def _result(task: asyncio.Future) -> dict[str, Any] | None:
    try:
        return task.result()
    except (StopAsyncIteration, asyncio.CancelledError):
        return None


def _state(sessions: Any, run_id: int) -> tuple[str, bool]:
    with sessions() as session:
        run = session.get(Run, run_id)
        if run is None:
            return "unknown", True
        return run.state.value, run.state in FINAL_STATES

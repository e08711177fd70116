"""The live WebSocket: ``/api/runs/{id}/live?rate=HZ`` streams a run's frames.

The token never has to be in the URL (URLs end up in logs). A client sends it as one of:

- the subprotocols ``trackbench`` and ``bearer.<token>`` (a browser: ``new WebSocket(url,
  ["trackbench", "bearer." + token])``); the server answers with ``trackbench``;
- the subprotocol ``trackbench`` alone, then a first message ``{"type": "auth", "token": ...}``
  within ``AUTH_TIMEOUT_S``;
- ``Authorization: Bearer <token>`` (clients that can set headers);
- ``?token=`` (older clients; uvicorn's log lines show it as ``token=[redacted]``).

A bad request is refused before the WebSocket opens, with an HTTP status and a JSON
``{"detail": ...}`` body like any other endpoint (401 no or bad token, 404 unknown run, 422 bad
``rate`` or run id); with first-message auth, after it, by a close with code 4000 + that status.
While open, the token is re-checked every ``AUTH_RECHECK_S``: once it is revoked or expired, or
its user is deactivated or changed (role, password), the server closes with 4401.
Once open, the server sends JSON text messages:

- ``{"type": "hello", "run_id", "state", "channels", "units", "rate"}`` first;
- ``{"type": "frame", "run_id", "time": [...], "channels": {name: [...]}}``: a batch of
  samples (decimated to ``rate`` Hz if given); a late joiner first gets the last ~10 s;
- ``{"type": "event", ...}``, ``{"type": "state", "state"}``;
- ``{"type": "dropped", "count"}``: this client was too slow and missed that many messages;
- ``{"type": "end", "state"}``: the run ended; the server then closes the socket (1000).

Non-finite numbers are sent as null. What the client sends after authenticating is ignored
(except that closing ends the subscription).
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
AUTH_RECHECK_S = 0.5  # how often an open socket re-checks its token: closed within a second
AUTH_TIMEOUT_S = 5.0  # for the first message, with first-message auth
PROTOCOL = "trackbench"
BEARER_PREFIX = "bearer."
CLOSE_UNAUTHORIZED = 4401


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


def fingerprint(user: User) -> tuple[Any, ...]:
    """What must stay the same for an open socket to stay open."""
    return user.id, user.role.value, user.active, user.password_hash


def check_access(sessions: Any, token: str | None, run_id: int
                 ) -> tuple[str, bool, tuple[Any, ...]]:
    """(run state, ended, the user's fingerprint) for a valid token and an existing run;
    ``Refused`` otherwise."""
    with sessions() as session:
        if not token:
            raise Refused(401, f"not authenticated: offer the subprotocols {PROTOCOL!r} and "
                               f"'{BEARER_PREFIX}<token>' (see docs/server.md)")
        user: User | None = user_for_token(session, token)
        if user is None:
            raise Refused(401, "invalid token: unknown, expired or revoked (log in again)")
        run = session.get(Run, run_id)
        if run is None:
            raise Refused(404, f"run {run_id} not found")
        return run.state.value, run.state in FINAL_STATES, fingerprint(user)


def current_fingerprint(sessions: Any, token: str) -> tuple[Any, ...] | None:
    """The token's user's fingerprint now; None once the token is no longer valid."""
    with sessions() as session:
        user = user_for_token(session, token)
        return fingerprint(user) if user is not None else None


def _offered(websocket: WebSocket) -> list[str]:
    return list(websocket.scope.get("subprotocols") or [])


def _token(websocket: WebSocket) -> str | None:
    for protocol in _offered(websocket):
        if protocol.startswith(BEARER_PREFIX):
            return protocol[len(BEARER_PREFIX):]
    header = websocket.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return websocket.query_params.get("token")


async def _first_message_token(websocket: WebSocket) -> str:
    """The token of the client's first message ``{"type": "auth", "token": ...}``."""
    try:
        text = await asyncio.wait_for(websocket.receive_text(), AUTH_TIMEOUT_S)
        message = json.loads(text)
    except TimeoutError:
        raise Refused(401, f"not authenticated: no auth message within {AUTH_TIMEOUT_S:g} s"
                      ) from None
    except (ValueError, KeyError, RuntimeError):
        message = None
    token = message.get("token") if isinstance(message, dict) else None
    if not isinstance(message, dict) or message.get("type") != "auth" or \
            not isinstance(token, str) or not token:
        raise Refused(401, 'not authenticated: the first message must be '
                           '{"type": "auth", "token": "..."}')
    return token


async def refuse(websocket: WebSocket, refused: Refused) -> None:
    response = JSONResponse({"detail": refused.detail}, status_code=refused.status_code)
    try:
        await websocket.send_denial_response(response)
    except RuntimeError:  # a server without the denial extension: open, then close with why
        await websocket.accept()
        await close_refused(websocket, refused)


async def close_refused(websocket: WebSocket, refused: Refused) -> None:
    """Close an open socket with 4000 + the status and the reason."""
    reason = refused.detail if isinstance(refused.detail, str) else encode(
        {"detail": refused.detail})
    await websocket.close(code=4000 + refused.status_code, reason=reason[:120])


@router.websocket("/runs/{run_id}/live", name="live")
async def live(websocket: WebSocket, run_id: str) -> None:
    app = websocket.app
    token = _token(websocket)
    first_message = token is None and PROTOCOL in _offered(websocket)
    try:
        number = parse_run_id(run_id)
        rate = parse_rate(websocket.query_params.get("rate"))
        names = parse_channels(websocket.query_params.get("channels"))
        if not first_message:
            state, ended, user = await run_in_threadpool(check_access, app.state.sessions,
                                                         token, number)
    except Refused as refused:
        await refuse(websocket, refused)
        return
    await websocket.accept(subprotocol=PROTOCOL if PROTOCOL in _offered(websocket) else None)
    if first_message:
        try:
            token = await _first_message_token(websocket)
            state, ended, user = await run_in_threadpool(check_access, app.state.sessions,
                                                         token, number)
        except Refused as refused:
            await close_refused(websocket, refused)
            return
        except WebSocketDisconnect:
            return
    assert token is not None
    channels = names or [c for c in TRACE_COLUMNS if c != "time"]
    await websocket.send_text(encode({
        "type": "hello", "run_id": number, "state": state, "channels": channels,
        "units": {c: unit(c) for c in ["time", *channels]}, "rate": rate}))
    subscription = app.state.scheduler.hub.subscribe(number, rate_hz=rate, channels=names)
    try:
        if ended:
            await _replay(websocket, subscription, number, state)
        else:
            await _stream(websocket, subscription, number, _Session(token, user))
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


class _Session:
    """An open socket's credentials and when they were last found still good."""

    def __init__(self, token: str, user: tuple[Any, ...]) -> None:
        self.token, self.user = token, user
        self.checked = asyncio.get_running_loop().time()

    async def still_valid(self, sessions: Any) -> bool:
        """Re-checks at most every AUTH_RECHECK_S; False once the token or user changed."""
        now = asyncio.get_running_loop().time()
        if now - self.checked < AUTH_RECHECK_S:
            return True
        self.checked = now
        return await run_in_threadpool(current_fingerprint, sessions, self.token) == self.user


async def _stream(websocket: WebSocket, subscription: Any, run_id: int,
                  credentials: _Session) -> None:
    """Forward the subscription until the run ends, the client goes away or its token or user
    is no longer what it was."""
    sessions = websocket.app.state.sessions
    receive = asyncio.ensure_future(websocket.receive())
    get = asyncio.ensure_future(subscription.get())
    quiet = 0.0  # seconds without a message from the hub
    try:
        while True:
            done, _ = await asyncio.wait({receive, get}, timeout=AUTH_RECHECK_S,
                                         return_when=asyncio.FIRST_COMPLETED)
            if not await credentials.still_valid(sessions):
                await websocket.close(CLOSE_UNAUTHORIZED, "token revoked or expired, or the "
                                      "user changed: log in again")
                return
            quiet = 0.0 if get in done else quiet + (AUTH_RECHECK_S if not done else 0.0)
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
            if quiet >= STATE_POLL_S:  # make sure the run did not end while nobody told the hub
                quiet = 0.0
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

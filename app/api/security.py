"""What every request passes through before a route: body limits, strict JSON, security headers,
and the log filter that keeps tokens out of the access log.

- ``RequestGuard`` (ASGI middleware): a body larger than ``max_body_bytes`` is a 413 before any
  route reads it; a JSON body with ``NaN``, ``Infinity`` or ``-Infinity`` (Python's json accepts
  them; JSON does not) or a number too large for a float is a 422 naming the field; so is a
  body nested deeper than ``MAX_JSON_DEPTH`` (never a RecursionError's 500). Every
  response gets the security headers (CSP, no framing, nosniff, no referrer); a route may set
  its own ``Content-Security-Policy`` (the docs page does, for its inline script).
- ``RedactTokens``: a logging filter for uvicorn's loggers that replaces ``token=...`` in
  logged URLs (the live WebSocket still takes ``?token=`` from older clients).
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import math
import re
from collections.abc import Iterable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

DEFAULT_MAX_BODY_BYTES = 1024 * 1024
MAX_JSON_DEPTH = 32  # a profile is ~4 levels deep; far deeper only serves to exhaust the stack
REDACTED = "[redacted]"
_TOKEN_IN_URL = re.compile(r"((?:^|[?&])(?:token|access_token)=)[^&\s\"']*")


def script_hashes(html: str) -> list[str]:
    """CSP hash sources (``'sha256-...'``) of the inline ``<script>`` elements of a page."""
    bodies = re.findall(r"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", html, flags=re.S)
    return [f"'sha256-{base64.b64encode(hashlib.sha256(b.encode()).digest()).decode()}'"
            for b in bodies]


def content_security_policy(script_sources: Iterable[str] = ()) -> str:
    """Self only: scripts, styles, connections (``'self'`` covers the same-origin WebSocket);
    images may also be data: URIs (icons inlined in CSS); never framed by anyone."""
    scripts = " ".join(["'self'", *script_sources])
    return ("default-src 'self'; "
            f"script-src {scripts}; "
            "style-src 'self'; img-src 'self' data:; connect-src 'self'; "
            "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")


def security_headers(csp: str) -> list[tuple[bytes, bytes]]:
    return [
        (b"content-security-policy", csp.encode()),
        (b"x-frame-options", b"DENY"),  # frame-ancestors for browsers without CSP 2
        (b"x-content-type-options", b"nosniff"),
        (b"referrer-policy", b"no-referrer"),
    ]


def json_depth(value: Any) -> int:
    """How deeply lists and objects nest in a parsed JSON value (iterative: any depth)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item \
            if isinstance(item, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in children)
    return deepest


def non_finite_path(value: Any, path: tuple[str | int, ...] = ()) -> tuple[str | int, ...] | None:
    """Where in a parsed JSON value the first non-finite number is, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, dict):
        items: Iterable[tuple[Any, Any]] = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = non_finite_path(item, (*path, key))
        if found is not None:
            return found
    return None


def _is_json(scope: Scope) -> bool:
    for name, value in scope.get("headers", ()):
        if name == b"content-type":
            kind = value.split(b";")[0].strip().lower()
            return kind == b"application/json" or kind.endswith(b"+json")
    return False


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


async def _send_json(send: Send, status: int, body: Any, headers: list[tuple[bytes, bytes]]
                     ) -> None:
    content = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(content)).encode()),
        *headers]})
    await send({"type": "http.response.body", "body": content})


class RequestGuard:
    """ASGI middleware: see the module docstring."""

    def __init__(self, app: ASGIApp, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
                 csp: str | None = None) -> None:
        if max_body_bytes < 1:
            raise ValueError(f"max_body_bytes: must be >= 1, got {max_body_bytes}")
        self.app, self.max_body_bytes = app, max_body_bytes
        self.headers = security_headers(csp or content_security_policy())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        send = self._with_headers(send)
        body = await self._read_body(scope, receive)
        if body is None:
            await _send_json(send, 413, {"detail": self._too_large()}, [])
            return
        if _is_json(scope) and (error := self._non_finite(body)) is not None:
            await _send_json(send, 422, {"detail": [error]}, [])
            return
        await self.app(scope, _replay(body, receive), send)

    def _too_large(self) -> str:
        return (f"request body too large: at most {self.max_body_bytes} bytes "
                "(TRACKBENCH_MAX_BODY_BYTES)")

    async def _read_body(self, scope: Scope, receive: Receive) -> bytes | None:
        """The whole body, or None if it is over the limit (read no further than that)."""
        declared = _content_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            return None
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)

    @staticmethod
    def _non_finite(body: bytes) -> dict[str, Any] | None:
        """The 422 error item for a non-finite number or a body nested too deeply."""
        too_deep = {"type": "json_invalid", "loc": ["body"], "input": None,
                    "msg": f"the JSON is nested too deeply (at most {MAX_JSON_DEPTH} levels)"}
        try:
            data = json.loads(body)
        except RecursionError:
            return too_deep
        except (ValueError, UnicodeDecodeError):
            return None  # not JSON at all: the route's own parsing says so
        if json_depth(data) > MAX_JSON_DEPTH:
            return too_deep
        path = non_finite_path(data)
        if path is None:
            return None
        return {"type": "finite_number", "loc": ["body", *path], "input": None,
                "msg": "must be a finite number (NaN, Infinity and numbers beyond the float "
                       "range are not JSON numbers)"}

    def _with_headers(self, send: Send) -> Send:
        async def wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                present = {name.lower() for name, _ in headers}
                headers += [h for h in self.headers if h[0] not in present]
                message = {**message, "headers": headers}
            await send(message)

        return wrapped


def _replay(body: bytes, receive: Receive) -> Receive:
    """A receive that hands out the body read already, then what the client sends next."""
    sent = False

    async def replayed() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replayed


def redact_url(text: str) -> str:
    """``text`` with the value of every ``token=`` / ``access_token=`` query field hidden."""
    return _TOKEN_IN_URL.sub(rf"\g<1>{REDACTED}", text)


class RedactTokens(logging.Filter):
    """Hides tokens in URLs that uvicorn logs (the access log and the WebSocket lines)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and "token=" in record.msg:
            record.msg = redact_url(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact_url(a) if isinstance(a, str) and "token=" in a else a
                                for a in record.args)
        return True


def install_log_redaction(names: Iterable[str] = ("uvicorn.access", "uvicorn.error")) -> None:
    """Add ``RedactTokens`` to uvicorn's loggers (once; idempotent)."""
    for name in names:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())

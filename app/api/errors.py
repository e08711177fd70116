"""Errors the API answers with, one helper per status code, and the OpenAPI docs of them.

Every error body is ``{"detail": ...}``: a message for 401/403/404/409, and for 422 the list of
pydantic-style errors (``loc``, ``msg``, ``type``) that FastAPI itself gives for schema
violations, so a client reads bad input the same way whoever found it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

from fastapi import FastAPI, HTTPException, Request, Response, status
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.metrics import json_safe

logger = logging.getLogger(__name__)
# Fields whose values never go back out in an error (nor into a log).
SECRET_FIELDS = frozenset({"password", "token", "access_token", "client_secret"})
REDACTED = "[redacted]"


class ErrorOut(BaseModel):
    """The body of a 401, 403, 404, 409 or 410 answer."""

    detail: str


def _doc(description: str) -> dict[str, Any]:
    return {"model": ErrorOut, "description": description}


UNAUTHORIZED = {401: _doc("no token, or an invalid or expired one")}
FORBIDDEN = {403: _doc("the user's role may not do this")}
NOT_FOUND = {404: _doc("no such resource")}
CONFLICT = {409: _doc("not possible in the resource's current state, or the name is taken")}
GONE = {410: _doc("the run is archived: its trace is no longer stored here; the message names "
                  "the archive")}
TOO_MANY = {429: {**_doc("too many failed log-ins: wait Retry-After seconds"),
                  "headers": {"Retry-After": {"schema": {"type": "integer"},
                                              "description": "seconds to wait"}}}}
AUTHED = UNAUTHORIZED | FORBIDDEN  # every route behind a role


BINARY = {"schema": {"type": "string", "format": "binary"}}
OCTET_STREAM = "application/octet-stream"


def binary_content(media_types: Iterable[str]) -> dict[str, Any]:
    """The OpenAPI ``content`` of a file answer: bytes in each media type, so a generated
    client hands back the file's bytes. ``application/octet-stream`` first when it is one of
    them: openapi-python-client reads the answer as the first media type it knows."""
    ordered = sorted(media_types, key=lambda media: media != OCTET_STREAM)
    return {media: BINARY for media in ordered}


def not_found(what: str) -> NoReturn:
    """404 with ``what`` (e.g. "run 7") in the message."""
    raise HTTPException(status.HTTP_404_NOT_FOUND, f"{what} not found")


def conflict(message: str) -> NoReturn:
    raise HTTPException(status.HTTP_409_CONFLICT, message)


def gone(message: str) -> NoReturn:
    raise HTTPException(status.HTTP_410_GONE, message)


def unauthorized(message: str) -> NoReturn:
    raise HTTPException(
        status.HTTP_401_UNAUTHORIZED, message, headers={"WWW-Authenticate": "Bearer"}
    )


def forbidden(message: str) -> NoReturn:
    raise HTTPException(status.HTTP_403_FORBIDDEN, message)


@contextmanager
def unique_name(session: Session, noun: str, name: str) -> Iterator[None]:
    """409 naming ``name`` when the database refuses it as taken: the race of two creates of
    one name, which a look-up before the insert cannot rule out."""
    try:
        yield
    except IntegrityError:
        session.rollback()
        conflict(f"a {noun} named {name!r} already exists")


def error_item(loc: Sequence[str | int], message: str, value: Any = None) -> dict[str, Any]:
    """One pydantic-style error: where (``loc``), what (``msg``), and the offending input."""
    return {"type": "value_error", "loc": tuple(loc), "msg": message, "input": value}


def invalid(loc: Sequence[str | int], message: str, value: Any = None) -> NoReturn:
    """422 for one bad field, in the same shape as FastAPI's own validation errors."""
    raise RequestValidationError([error_item(loc, message, value)])


def invalid_many(errors: Sequence[dict[str, Any]]) -> NoReturn:
    raise RequestValidationError(list(errors))


def profile_errors(
    prefix: Sequence[str | int], errors: Sequence[tuple[str, str]]
) -> list[dict[str, Any]]:
    """A ``ProfileError``'s (dotted path, message) list as errors located under ``prefix``."""
    items = []
    for path, message in errors:
        parts: list[str | int] = [int(p) if p.isdigit() else p for p in path.split(".")]
        if path == "(document)":
            parts = []
        items.append(error_item([*prefix, *parts], message))
    return items


_PARSE_ERROR = "There was an error parsing the body"  # FastAPI's 400 for undecodable bytes


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    """FastAPI's own answers, except that an unparsable body is a 422 like any bad input."""
    if exc.status_code == 400 and exc.detail == _PARSE_ERROR:
        item = error_item(("body",), "the body could not be parsed: send UTF-8 encoded JSON "
                                     "(or form fields where a form is expected)")
        return JSONResponse({"detail": [{**item, "type": "json_invalid"}]}, status_code=422)
    return await http_exception_handler(request, exc)


def redact(value: Any, key: str | int | None = None) -> Any:
    """``value`` with every secret field (``SECRET_FIELDS``) in it replaced by a marker."""
    if isinstance(key, str) and key in SECRET_FIELDS:
        return REDACTED
    if isinstance(value, dict):
        return {k: redact(v, k) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [redact(v) for v in value]
    return value


def public_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    """Validation errors fit to send: secrets redacted, non-finite numbers as null."""
    out = []
    for error in errors:
        item = dict(error)
        if "input" in item:
            secret = any(isinstance(part, str) and part in SECRET_FIELDS
                         for part in item.get("loc", ()))
            item["input"] = REDACTED if secret else redact(item["input"])
        out.append(item)
    return json_safe(jsonable_encoder(out))


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    return JSONResponse({"detail": public_errors(exc.errors())}, status_code=422)


async def _integrity_error(request: Request, exc: IntegrityError) -> Response:
    """A constraint the route did not foresee (a concurrent change): 409, not a 500. Only
    the constraint's kind is logged: its statement parameters may hold request data."""
    logger.warning("integrity error on %s %s: %s", request.method, request.url.path,
                   type(exc.orig).__name__)
    return JSONResponse({"detail": "a concurrent change conflicted with this request (a name "
                                   "or number was taken meanwhile): try again"}, status_code=409)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(IntegrityError, _integrity_error)

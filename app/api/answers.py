"""JSON answers serialised in the route's own worker thread (issue 18).

A sync route that returns a model costs FastAPI a second thread hop after it returns: the value
is validated against the route's response model in the thread pool, then serialised on the
event loop. The hot read routes (the run list, a run, the bench list, a bench: what the console
polls and the e-stop confirms with) build their models themselves, so they serialise them where
they run and return the bytes: the bytes FastAPI writes for the response model
(``TypeAdapter(model).dump_json(value, by_alias=True)``, checked by tests/test_api.py), one
thread hop fewer per request and no serialising on the event loop. Such a route keeps its
``response_model``, so the OpenAPI document does not change.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from fastapi import Response
from pydantic import TypeAdapter


@cache
def _adapter(model: Any) -> TypeAdapter:
    return TypeAdapter(model)


def json_answer(value: Any, model: Any) -> Response:
    """``value`` (an instance of ``model``, e.g. ``RunOut`` or ``list[BenchOut]``) as the 200
    answer FastAPI would make of it for ``response_model=model``."""
    return Response(_adapter(model).dump_json(value, by_alias=True), media_type="application/json")


def plain_json(value: Any) -> bytes:
    """``value``, plain dicts and lists already in a response model's field order and with its
    field types (e.g. an element of the run list, app.api.runs.page_item), as FastAPI writes
    the model: pydantic's serialiser without the model's validation (the same JSON for
    datetimes, enums, floats; non-finite floats as null)."""
    return _adapter(Any).dump_json(value)

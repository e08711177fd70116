"""Helpers shared by the test modules (fixtures are in conftest.py)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def eventually(
    condition: Callable[[], T],
    timeout: float = 30.0,
    interval: float = 0.05,
    message: str | Callable[[], object] = "the condition",
) -> T:
    """Poll ``condition`` until it returns something truthy, and return that.

    For waiting on another thread or process, never for measuring speed: ``timeout`` only bounds
    a hang. On timeout raises AssertionError with ``message`` (a callable is called then, so it
    can show the state that did not change).
    """
    deadline = time.monotonic() + timeout
    while not (value := condition()):
        if time.monotonic() > deadline:
            what = message() if callable(message) else message
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(interval)
    return value

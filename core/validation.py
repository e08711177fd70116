"""Input checks shared by core/ and drivers/: one mechanism, one message format naming the field.

Every check runs where a value enters (a dataclass's ``__post_init__``, a function's arguments),
never inside a hot loop. Messages read ``"<field>: must be <rule>, got <value>"``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping


def finite(name: str, value: float) -> float:
    """``value`` as a float, or ValueError "name: must be a finite number, got ..."."""
    if isinstance(value, (bool, str, bytes)):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a finite number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    return number


def in_range(
    name: str,
    value: float,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    unit: str = "",
) -> float:
    """``value`` as a finite float within [low, high] (``low_open``: ``low`` itself excluded),
    else ValueError naming ``name`` and the bound it broke."""
    number = finite(name, value)
    suffix = f" {unit}" if unit else ""
    if low is not None and (number <= low if low_open else number < low):
        rule = ">" if low_open else ">="
        raise ValueError(f"{name}: must be {rule} {low:g}{suffix}, got {value!r}")
    if high is not None and number > high:
        raise ValueError(f"{name}: must be <= {high:g}{suffix}, got {value!r}")
    return number


def check_fields(
    obj: object,
    *,
    positive: Iterable[str] = (),
    non_negative: Iterable[str] = (),
    finite_fields: Iterable[str] = (),
    ranges: Mapping[str, tuple[float | None, float | None]] | None = None,
    prefix: str = "",
) -> None:
    """Check the named attributes of ``obj`` (a dataclass in its ``__post_init__``): each must be
    a finite number, > 0 (``positive``), >= 0 (``non_negative``) or within its ``ranges`` entry
    (low, high; None for no bound). ValueError names ``prefix + field`` of the first offender."""
    for name in positive:
        in_range(prefix + name, getattr(obj, name), 0.0, low_open=True)
    for name in non_negative:
        in_range(prefix + name, getattr(obj, name), 0.0)
    for name in finite_fields:
        finite(prefix + name, getattr(obj, name))
    for name, (low, high) in (ranges or {}).items():
        in_range(prefix + name, getattr(obj, name), low, high)


def check_flag(name: str, value: object) -> bool:
    """``value`` if it is a bool, else ValueError naming ``name``."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}: must be True or False, got {value!r}")
    return value


def one_of(name: str, value: object, choices: Iterable[object]) -> object:
    """``value`` if it is one of ``choices``, else ValueError listing them."""
    options = tuple(choices)
    if value not in options:
        listed = ", ".join(repr(c) for c in options)
        raise ValueError(f"{name}: must be one of {listed}, got {value!r}")
    return value

"""Input checks shared by core/: one message format, naming the field."""

from __future__ import annotations

import math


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

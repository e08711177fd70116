"""Measurements with limits and outcomes, and a run's verdict (modelled on OpenHTF's measurements).

A measurement is a named value with a unit, optional limits (``low`` and/or ``high``, both
inclusive) and an outcome: ``pass``, ``fail`` or ``not judged`` with the reason. A measurement
without limits, or whose value is missing (NaN), is never a fail: it is ``not judged``.

A run's verdict: ``pass`` when at least one measurement was judged and every judged one passed,
``fail`` when any judged one failed, else ``not judged``. The run's end state (completed,
aborted, failed, interrupted) is separate: an aborted run is judged on what it reached.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any, Literal

Outcome = Literal["pass", "fail", "not judged"]
PASS: Outcome = "pass"
FAIL: Outcome = "fail"
NOT_JUDGED: Outcome = "not judged"

# reasons for "not judged"
NOT_REACHED = "phase not reached"
NO_DATA = "no data"
SWITCHED_OFF = "switched off"
TOO_SMALL = "signal too small to judge"


@dataclass(frozen=True)
class Measurement:
    name: str
    value: float | None
    unit: str
    low: float | None = None
    high: float | None = None
    outcome: Outcome = NOT_JUDGED
    reason: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        if out["value"] is not None and not math.isfinite(out["value"]):
            out["value"] = None
        return out

    def limit_text(self) -> str:
        """The limits in words: "<= 2.5 %", "0.1 … 0.5 rad/s" or "" without limits."""
        if self.low is not None and self.high is not None:
            return f"{self.low:g} … {self.high:g} {self.unit}"
        if self.high is not None:
            return f"<= {self.high:g} {self.unit}"
        if self.low is not None:
            return f">= {self.low:g} {self.unit}"
        return ""

    def failure_text(self) -> str:
        """A failed measurement in words: "torque_accuracy_fs.left = 3.1 % FS > 2.5 % FS"."""
        assert self.value is not None
        if self.high is not None and self.value > self.high:
            return f"{self.name} = {self.value:.4g} {self.unit} > {self.high:g} {self.unit}"
        return f"{self.name} = {self.value:.4g} {self.unit} < {self.low:g} {self.unit}"


def judged(
    name: str,
    value: float | None,
    unit: str,
    low: float | None = None,
    high: float | None = None,
    *,
    reason: str | None = None,
) -> Measurement:
    """A measurement judged against [low, high]. No limits: not judged (switched off);
    ``reason`` given: not judged for that reason; a missing or NaN value: not judged (no data)."""
    if low is not None and high is not None and low > high:
        raise ValueError(f"{name}.low: must be <= high ({high:g}), got {low:g}")
    if low is None and high is None:
        reason = SWITCHED_OFF
    if reason is None and (value is None or not math.isfinite(value)):
        reason = NO_DATA
    if reason is not None:
        return Measurement(name, value, unit, low, high, NOT_JUDGED, reason)
    assert value is not None
    inside = (low is None or value >= low) and (high is None or value <= high)
    return Measurement(name, value, unit, low, high, PASS if inside else FAIL)


def verdict(measurements: Iterable[Measurement]) -> Outcome:
    """pass: >= 1 judged and all judged pass; fail: any fails; else not judged."""
    outcomes = [m.outcome for m in measurements]
    if FAIL in outcomes:
        return FAIL
    return PASS if PASS in outcomes else NOT_JUDGED


def failures(measurements: Iterable[Measurement]) -> list[str]:
    return [m.failure_text() for m in measurements if m.outcome == FAIL]

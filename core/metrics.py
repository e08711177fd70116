"""Metrics of a finished run, from its trace, and pass/fail against the profile's limits.

- Sync deviation: |sync error| (core.control.sync_error), its maximum over the run and its mean
  over the last second.
- Speed and torque errors, per side over the stable phase, as in Table 1: the relative difference
  of the mean measured value from the mean theoretical one, |mean(x) − mean(x*)| / |mean(x*)|.
  Theoretical speed is the upper layer's target ω*, measured speed the speed sensor; theoretical
  torque is the road load T_l the model asks for, measured torque the torque flange's T_e.
- Response time (Figure 14C): how late the measured speed follows the target. Over windows of
  ``RESPONSE_WINDOW`` the lag τ that best fits ω(t) ≈ ω*(t − τ) (least squares over a 1 ms grid
  up to ``MAX_RESPONSE_LAG``); a first-order follower with time constant T gives τ = T at the
  start of a ramp (the tracker's integrator then slowly takes the lag out). Only windows whose
  target swings by ``MIN_TARGET_SWING`` (40× the speed sensor's noise) count: on a flat target
  any offset would read as a lag.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from core.profiles import TestProfile

RESPONSE_WINDOW = 0.5  # s
MAX_RESPONSE_LAG = 0.2  # s
MIN_TARGET_SWING = 0.2  # rad/s: a window whose target moves less than this has no response


def sync_deviation(trace: dict[str, np.ndarray], final_span: float = 1.0) -> tuple[float, float]:
    """(max |sync error|, mean |sync error| over the last ``final_span`` s), rad/s."""
    t, sync = trace["time"], np.abs(trace["sync_error"])
    if t.size == 0:
        return math.nan, math.nan
    last = t >= t[-1] - final_span
    return float(sync.max()), float(sync[last].mean())


def _window(trace: dict[str, np.ndarray], start: float, end: float) -> np.ndarray:
    t = trace["time"]
    return (t >= start) & (t <= end)


def relative_error_pct(measured: np.ndarray, theoretical: np.ndarray) -> float:
    """|mean(measured) − mean(theoretical)| / |mean(theoretical)| in %, as in Table 1."""
    if measured.size == 0:
        return math.nan
    reference = float(np.mean(theoretical))
    if reference == 0:
        return math.nan
    return abs(float(np.mean(measured)) - reference) / abs(reference) * 100


def tracking_errors(trace: dict[str, np.ndarray], window: tuple[float, float]) -> dict[str, Any]:
    """Table 1 errors per side over ``window`` (s): speed_error_pct and torque_error_pct."""
    inside = _window(trace, *window)
    out: dict[str, Any] = {"speed_error_pct": {}, "torque_error_pct": {}}
    for side, suffix in (("left", "_l"), ("right", "_r")):
        out["speed_error_pct"][side] = relative_error_pct(
            trace["speed" + suffix][inside], trace["target_speed" + suffix][inside]
        )
        out["torque_error_pct"][side] = relative_error_pct(
            trace["torque" + suffix][inside], trace["road_load" + suffix][inside]
        )
    return out


def response_lags(trace: dict[str, np.ndarray], dt: float) -> np.ndarray:
    """Best-fit lag (s) of measured speed behind target in each window that moves, both sides."""
    lags = []
    window = max(int(round(RESPONSE_WINDOW / dt)), 2)
    max_shift = int(round(MAX_RESPONSE_LAG / dt))
    for suffix in ("_l", "_r"):
        target, speed = trace["target_speed" + suffix], trace["speed" + suffix]
        for start in range(max_shift, target.size - window + 1, window):
            piece = target[start - max_shift:start + window]
            if np.ptp(piece) < MIN_TARGET_SWING:
                continue
            measured = speed[start:start + window]
            errors = [
                np.mean((measured - target[start - s:start - s + window]) ** 2)
                for s in range(max_shift + 1)
            ]
            lags.append(int(np.argmin(errors)) * dt)
    return np.array(lags)


def step_response_times(
    time: np.ndarray, reference: np.ndarray, measured: np.ndarray, fraction: float = 0.632
) -> np.ndarray:
    """For each step of ``reference``, the time (s) until ``measured`` has covered ``fraction``
    of it (0.632: the time constant of a first-order response); NaN if it never does before
    the next step."""
    steps = np.flatnonzero(np.diff(reference) != 0) + 1
    ends = np.append(steps[1:], reference.size)
    out = []
    for start, end in zip(steps, ends, strict=True):
        before, after = measured[start - 1], reference[start]
        level = before + fraction * (after - before)
        sign = np.sign(after - before)
        reached = np.flatnonzero(sign * (measured[start:end] - level) >= 0)
        out.append(time[start + reached[0]] - time[start - 1] if reached.size else math.nan)
    return np.array(out)


def run_metrics(
    trace: dict[str, np.ndarray], profile: TestProfile, status: str = "completed"
) -> dict[str, Any]:
    """All metrics of a run, and ``passed`` against the profile's limits."""
    sync_max, sync_final = sync_deviation(trace)
    errors = tracking_errors(trace, profile.stable_window)
    lags = response_lags(trace, profile.control.lower_period) * 1000
    response = {
        "mean": float(lags.mean()) if lags.size else math.nan,
        "max": float(lags.max()) if lags.size else math.nan,
        "windows": int(lags.size),
    }
    t = trace["time"]
    metrics: dict[str, Any] = {
        "sync_deviation_max": sync_max,
        "sync_deviation_final": sync_final,
        **errors,
        "response_time_ms": response,
        "simulated_time_s": float(t[-1] + profile.control.lower_period) if t.size else 0.0,
        "status": status,
    }
    metrics["failures"] = limit_failures(metrics, profile)
    metrics["passed"] = status == "completed" and not metrics["failures"]
    return metrics


def limit_failures(metrics: dict[str, Any], profile: TestProfile) -> list[str]:
    """Each broken pass/fail limit, in words (a NaN metric fails its limit: it was not met)."""
    limits = profile.limits
    checks = [("sync_deviation_max", metrics["sync_deviation_max"], limits.max_sync_error,
               "rad/s")]
    for side in ("left", "right"):
        checks.append((f"speed_error_pct.{side}", metrics["speed_error_pct"][side],
                       limits.max_speed_error_pct, "%"))
        checks.append((f"torque_error_pct.{side}", metrics["torque_error_pct"][side],
                       limits.max_torque_error_pct, "%"))
    if metrics["response_time_ms"]["windows"]:  # no window moved: nothing to judge
        checks.append(("response_time_ms.max", metrics["response_time_ms"]["max"],
                       limits.max_response_time_ms, "ms"))
    failures = []
    for name, value, limit, unit in checks:
        if limit is None:
            continue
        if not value <= limit:  # also catches NaN
            failures.append(f"{name} = {value:.4g} {unit} exceeds the limit {limit:g} {unit}")
    return failures


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON types: NaN and infinities become null, numpy arrays lists and
    numpy scalars Python numbers (metrics, live frames, anything a browser must parse)."""
    if isinstance(value, dict):
        return {key: json_safe(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value

"""Metrics of a run, from its trace, as measurements judged against the profile's limits.

- Sync deviation: |sync error| (core.control.sync_error), its maximum over the run (judged
  against ``limits.max_sync_error``) and its mean over the last second.
- Accuracy, per side over the stable phase: the mean measured value minus the mean theoretical
  one, |mean(x) − mean(x*)|, in % of full scale (the load motor's rated speed and torque at
  the sprocket, ``limits.full_scale_speed`` and ``full_scale_torque``), as bench makers quote
  accuracy. Theoretical speed is the upper layer's target ω*, measured speed the speed sensor;
  theoretical torque is the road load T_l the model asks for, measured torque the torque
  flange's T_e.
- Table 1 error: the same difference relative to the theoretical mean,
  |mean(x) − mean(x*)| / |mean(x*)|, judged only where |mean(x*)| is at least
  ``limits.table1_min_share_pct`` % of full scale (near zero it divides by almost nothing).
- Response time (Figure 14C): how late the measured speed follows the target. Over windows of
  ``RESPONSE_WINDOW`` the lag τ that best fits ω(t) ≈ ω*(t − τ) (least squares over a 1 ms grid
  up to ``MAX_RESPONSE_LAG``); a first-order follower with time constant T gives τ = T at the
  start of a ramp (the tracker's integrator then slowly takes the lag out). A window contains a
  response, and counts, only when it lies (with the ``MAX_RESPONSE_LAG`` before it) inside a
  segment where the profile commands a speed ramp, and its target swings by
  ``MIN_TARGET_SWING`` (40× the speed sensor's noise): on a flat target any offset would read
  as a lag, and where the target moves only because the model settles after a ramp there is
  no command to respond to. The measurement is the largest τ of those windows, both sides.

- Loop timing, on a real-time run only (the worker's RealTimeClock statistics): the overrun
  count (periods whose work did not fit before the next deadline) and the 99th percentile of
  each period's lateness, against ``limits.max_overruns`` and ``limits.max_lateness_p99_ms``.
  A run in virtual time has no timing to judge: "not judged: virtual clock".

A run that stopped early is judged on what it reached: the stable-phase measurements are not
judged unless the trace covers the whole stable phase; a NaN is never a fail.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from core.measurements import (
    NO_DATA,
    NOT_REACHED,
    TOO_SMALL,
    Measurement,
    failures,
    judged,
    verdict,
)
from core.profiles import TestProfile

RESPONSE_WINDOW = 0.5  # s
MAX_RESPONSE_LAG = 0.2  # s
MIN_TARGET_SWING = 0.2  # rad/s: a window whose target moves less than this has no response
VIRTUAL_CLOCK = "virtual clock"  # why a run's loop timing is not judged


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


def table1_rows(trace: dict[str, np.ndarray], window: tuple[float, float]) -> list[dict[str, Any]]:
    """Table 1 as the paper prints it: per side, mean theoretical and measured speed and
    torque over ``window`` and their relative error (%)."""
    inside = _window(trace, *window)
    rows = []
    for quantity, measured, theory, unit in (("speed", "speed", "target_speed", "rad/s"),
                                             ("torque", "torque", "road_load", "N·m")):
        for side, suffix in (("left", "_l"), ("right", "_r")):
            x, x_star = trace[measured + suffix][inside], trace[theory + suffix][inside]
            rows.append({
                "quantity": quantity, "side": side, "unit": unit,
                "theoretical": float(x_star.mean()) if x_star.size else math.nan,
                "measured": float(x.mean()) if x.size else math.nan,
                "error_pct": relative_error_pct(x, x_star),
            })
    return rows


def response_lags(
    trace: dict[str, np.ndarray], dt: float, commanded: np.ndarray | None = None
) -> np.ndarray:
    """Best-fit lag (s) of measured speed behind target in each window that contains a
    response, both sides. ``commanded``: per sample, whether the profile commands a speed ramp
    there (None: everywhere); a window counts only if it and the lag span before it are."""
    lags = []
    window = max(int(round(RESPONSE_WINDOW / dt)), 2)
    max_shift = int(round(MAX_RESPONSE_LAG / dt))
    for suffix in ("_l", "_r"):
        target, speed = trace["target_speed" + suffix], trace["speed" + suffix]
        for start in range(max_shift, target.size - window + 1, window):
            if commanded is not None and not commanded[start - max_shift:start + window].all():
                continue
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


def commanded_ramps(time: np.ndarray, profile: TestProfile) -> np.ndarray:
    """Per sample of ``time``: True inside a segment whose commanded speed ramps."""
    out = np.zeros(time.shape, dtype=bool)
    for segment in profile.segments:
        if profile.state_at(segment.start).acceleration != 0:
            out |= (time >= segment.start) & (time < segment.end)
    return out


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
    trace: dict[str, np.ndarray],
    profile: TestProfile,
    status: str = "completed",
    timing: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """All metrics of a run, its ``measurements`` (dicts), ``verdict``, ``failures`` in words
    and ``passed`` (a completed run whose verdict is pass). ``status`` is the run's end state,
    kept beside the verdict: an aborted run has a verdict on what it reached, yet never passed.
    ``timing``: a real-time run's clock statistics (``LatenessStats.as_metrics()``: seconds
    and counts), None for a run in virtual time."""
    t = trace["time"]
    dt = profile.control.lower_period
    sync_max, sync_final = sync_deviation(trace)
    errors = tracking_errors(trace, profile.stable_window)
    errors.update(full_scale_errors(trace, profile))
    lags = response_lags(trace, dt, commanded_ramps(t, profile)) * 1000
    response = {
        "mean": float(lags.mean()) if lags.size else math.nan,
        "max": float(lags.max()) if lags.size else math.nan,
        "windows": int(lags.size),
    }
    metrics: dict[str, Any] = {
        "sync_deviation_max": sync_max,
        "sync_deviation_final": sync_final,
        **errors,
        "response_time_ms": response,
        "simulated_time_s": float(t[-1] + dt) if t.size else 0.0,
        "status": status,
    }
    measurements = judge(metrics, trace, profile) + timing_measurements(timing, profile)
    metrics["measurements"] = [m.to_dict() for m in measurements]
    metrics["verdict"] = verdict(measurements)
    metrics["failures"] = failures(measurements)
    metrics["passed"] = status == "completed" and metrics["verdict"] == "pass"
    return metrics


def full_scale(profile: TestProfile) -> tuple[float, float]:
    """(speed rad/s, torque N·m) full scale at the sprocket."""
    limits = profile.limits
    torque = limits.full_scale_torque
    return limits.full_scale_speed, torque if torque is not None else profile.control.max_torque


def full_scale_errors(trace: dict[str, np.ndarray], profile: TestProfile) -> dict[str, Any]:
    """|mean(x) − mean(x*)| over the stable phase in % of full scale, per side."""
    inside = _window(trace, *profile.stable_window)
    speed_fs, torque_fs = full_scale(profile)
    out: dict[str, Any] = {"speed_error_fs_pct": {}, "torque_error_fs_pct": {}}
    for side, suffix in (("left", "_l"), ("right", "_r")):
        for key, measured, theory, scale in (
            ("speed_error_fs_pct", "speed", "target_speed", speed_fs),
            ("torque_error_fs_pct", "torque", "road_load", torque_fs),
        ):
            x, x_star = trace[measured + suffix][inside], trace[theory + suffix][inside]
            out[key][side] = (abs(float(x.mean() - x_star.mean())) / scale * 100
                              if x.size else math.nan)
    return out


def reached_stable_phase(trace: dict[str, np.ndarray], profile: TestProfile) -> bool:
    t = trace["time"]
    end = profile.stable_window[1]
    return bool(t.size) and t[-1] + profile.control.lower_period >= end - 1e-6


def judge(
    metrics: dict[str, Any], trace: dict[str, np.ndarray], profile: TestProfile
) -> list[Measurement]:
    """The run's measurements against the profile's limits (see the module docstring)."""
    limits = profile.limits
    reached = None if reached_stable_phase(trace, profile) else NOT_REACHED
    if not trace["time"].size:
        reached = NO_DATA
    out = [judged("sync_deviation_max", metrics["sync_deviation_max"], "rad/s",
                  high=limits.max_sync_error)]
    for side in ("left", "right"):
        out.append(judged(f"speed_accuracy_fs.{side}", metrics["speed_error_fs_pct"][side],
                          "% FS", high=limits.max_speed_error_fs_pct, reason=reached))
        out.append(judged(f"torque_accuracy_fs.{side}", metrics["torque_error_fs_pct"][side],
                          "% FS", high=limits.max_torque_error_fs_pct, reason=reached))
    out += _table1_measurements(metrics, trace, profile, reached)
    windows = metrics["response_time_ms"]["windows"]
    out.append(judged("response_time_max", metrics["response_time_ms"]["max"], "ms",
                      high=limits.max_response_time_ms,
                      reason=None if windows else "no window contains a response"))
    return out


def timing_measurements(
    timing: Mapping[str, Any] | None, profile: TestProfile
) -> list[Measurement]:
    """Overruns and lateness p99 of a real-time run against the profile's limits; without
    ``timing`` (a run in virtual time) not judged: virtual clock."""
    limits = profile.limits
    realtime = timing is not None and "lateness_p99" in timing and "overruns" in timing
    reason = None if realtime else VIRTUAL_CLOCK
    overruns = float(timing["overruns"]) if realtime else None
    p99 = timing["lateness_p99"] if realtime else None
    return [
        judged("loop_overruns", overruns, "periods", high=limits.max_overruns, reason=reason),
        judged("loop_lateness_p99", None if p99 is None else float(p99) * 1000, "ms",
               high=limits.max_lateness_p99_ms, reason=reason),
    ]


def _table1_measurements(
    metrics: dict[str, Any], trace: dict[str, np.ndarray], profile: TestProfile,
    reached: str | None,
) -> list[Measurement]:
    """Table 1 errors, judged only where the theoretical mean is a fair share of full scale."""
    limits = profile.limits
    inside = _window(trace, *profile.stable_window)
    speed_fs, torque_fs = full_scale(profile)
    out = []
    for quantity, theory, scale, unit, limit in (
        ("speed", "target_speed", speed_fs, "rad/s", limits.max_speed_error_pct),
        ("torque", "road_load", torque_fs, "N·m", limits.max_torque_error_pct),
    ):
        for side, suffix in (("left", "_l"), ("right", "_r")):
            reason = reached
            x_star = trace[theory + suffix][inside]
            mean = abs(float(x_star.mean())) if x_star.size else math.nan
            floor = limits.table1_min_share_pct / 100 * scale
            if reason is None and mean < floor:
                reason = (f"{TOO_SMALL}: |mean| {mean:.4g} {unit} < "
                          f"{limits.table1_min_share_pct:g} % of full scale ({floor:.4g} {unit})")
            out.append(judged(f"{quantity}_error_table1.{side}",
                              metrics[f"{quantity}_error_pct"][side], "%", high=limit,
                              reason=reason))
    return out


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

"""Safety limits of a bench, checked on every sample, whatever the test profile says.

A trip is not a test result: it protects the vehicle and the bench (a 30 t vehicle's drive line
against two load motors). The loop stops the bench on the first trip — the drives ramp torque
to zero and are disabled — and ends the run as failed with an event naming the limit.
The profile's pass/fail limits (core.profiles.Limits) are judged afterwards, on the trace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from core.bench_interface import BenchSample
from core.validation import finite


@dataclass(frozen=True)
class SafetyLimits:
    """Trip limits of one bench (SI, at the sprocket). Defaults suit the paper's bench:
    5-30 kN·m load motors, vehicles up to ~60 km/h (r = 0.286 m)."""

    max_speed: float = 60.0  # rad/s, |ω| per side (≈ 62 km/h)
    max_torque: float = 40_000.0  # N·m, |T_e| per side at the torque flange
    max_sync_error: float = 5.0  # rad/s, |(ω_l − ω_l*) − (ω_r − ω_r*)|: the sides have parted
    max_sample_age: float = 0.05  # s, a sample older than this on the loop's clock is stale

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_torque", "max_sync_error", "max_sample_age"):
            if finite(f"SafetyLimits.{name}", getattr(self, name)) <= 0:
                raise ValueError(f"SafetyLimits.{name}: must be > 0, got {getattr(self, name)!r}")


def check_sample(
    sample: BenchSample, limits: SafetyLimits, sync_error: float, now: float | None = None
) -> tuple[str, str] | None:
    """(event kind, message) of the first limit the sample breaks, or None if it is safe.

    ``sync_error`` is the lower layer's last one; ``now`` (the loop's time) checks the sample's
    age, a watchdog on the bench's feedback. Non-finite readings trip too: a NaN from a sensor
    must not reach a motor.
    """
    (speed_l, speed_r), (torque_l, torque_r) = sample.sprocket_speed, sample.sprocket_torque
    max_speed, max_torque = limits.max_speed, limits.max_torque
    # the normal case in one expression (it runs every period); NaN fails every comparison
    if not sample.faults and (now is None or now - sample.time <= limits.max_sample_age) and (
        -max_speed <= speed_l <= max_speed and -max_speed <= speed_r <= max_speed
        and -max_torque <= torque_l <= max_torque and -max_torque <= torque_r <= max_torque
        and -limits.max_sync_error <= sync_error <= limits.max_sync_error
    ):  # fmt: skip
        return None
    return _first_problem(sample, limits, sync_error, now)


def _first_problem(
    sample: BenchSample, limits: SafetyLimits, sync_error: float, now: float | None
) -> tuple[str, str] | None:
    if sample.faults:
        return "fault", "bench fault: " + "; ".join(sample.faults)
    if now is not None and now - sample.time > limits.max_sample_age:
        return "fault", f"stale feedback: sample is {1000 * (now - sample.time):.1f} ms old"
    for side, speed, torque in zip(
        ("left", "right"), sample.sprocket_speed, sample.sprocket_torque, strict=True
    ):
        if not (math.isfinite(speed) and math.isfinite(torque)):
            return "fault", f"{side} sensor reading is not finite (speed {speed}, torque {torque})"
        if abs(speed) > limits.max_speed:
            return "limit_trip", (
                f"{side} speed {speed:.2f} rad/s beyond the limit ±{limits.max_speed:g} rad/s"
            )
        if abs(torque) > limits.max_torque:
            return "limit_trip", (
                f"{side} torque {torque:.0f} N·m beyond the limit ±{limits.max_torque:g} N·m"
            )
    if not abs(sync_error) <= limits.max_sync_error:  # NaN too
        return "limit_trip", (
            f"sync error {sync_error:.2f} rad/s beyond the limit ±{limits.max_sync_error:g} rad/s"
        )
    return None

"""Steering input: steering-wheel angle → yaw-rate demand → turn curvature (paper §5, Eqs. 49-50).

Conventions (DESIGN.md): angles in rad, yaw rate in rad/s, curvature in 1/m; a positive wheel
angle, yaw rate and curvature all mean a left turn.

Decisions where the paper is silent:

- Eq. 49 is printed for the positive side only; it is applied to |θ| and the sign of θ restored,
  so the map is odd: ω(−θ) = −ω(θ).
- The map saturates *at* ``max_angle`` (a reading exactly on the end stop is fine). A reading
  more than ``END_STOP_TOLERANCE`` (1 %) of ``max_angle`` beyond the end stop cannot come from
  the mechanism and is rejected as a sensor error; readings in that 1 % band saturate.
- Standing still, Eq. 50 (κ = ω/v) has no meaning; below ``STANDSTILL_SPEED`` the curvature is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from core.validation import finite

END_STOP_TOLERANCE = 0.01  # fraction of max_angle a sensor may read past the end stop
STANDSTILL_SPEED = 0.05  # m/s; below this |speed| the vehicle is standing still (κ = 0)


def _check_map(free_travel: float, max_angle: float, max_yaw_rate: float) -> None:
    finite("free_travel", free_travel)
    finite("max_angle", max_angle)
    finite("max_yaw_rate", max_yaw_rate)
    if free_travel < 0:
        raise ValueError(f"free_travel: must be >= 0, got {free_travel!r}")
    if max_angle <= free_travel:
        raise ValueError(
            f"max_angle: must be > free_travel ({free_travel!r} rad), got {max_angle!r}"
        )
    if max_yaw_rate <= 0:
        raise ValueError(f"max_yaw_rate: must be > 0, got {max_yaw_rate!r}")


def yaw_rate_demand(
    wheel_angle: float, *, free_travel: float, max_angle: float, max_yaw_rate: float
) -> float:
    """Yaw-rate demand (rad/s, + = left) for a steering-wheel angle (rad, + = left).

    Zero inside the free travel |θ| <= θ0, linear up to θmax (Eq. 49, applied to |θ| with the
    sign of θ), ±max_yaw_rate from θmax on. Raises ValueError for bad map parameters or for a
    reading more than 1 % beyond the end stop.
    """
    _check_map(free_travel, max_angle, max_yaw_rate)
    angle = finite("wheel_angle", wheel_angle)
    limit = max_angle * (1.0 + END_STOP_TOLERANCE)
    if abs(angle) > limit:
        raise ValueError(
            f"wheel_angle: must be within ±{limit!r} rad (end stop {max_angle!r} rad + 1 %), "
            f"got {wheel_angle!r}"
        )
    magnitude = min(abs(angle), max_angle)
    if magnitude <= free_travel:
        return 0.0
    fraction = (magnitude - free_travel) / (max_angle - free_travel)  # Eq. 49
    return math.copysign(fraction * max_yaw_rate, angle)


def curvature(speed: float, yaw_rate: float) -> float:
    """Turn curvature κ (1/m, + = left) from vehicle speed (m/s) and yaw rate (rad/s).

    Eq. 50, v/R = ω, so κ = 1/R = ω/v. Below ``STANDSTILL_SPEED`` the vehicle is standing
    still and κ = 0 (straight) instead of blowing up. Reversing (v < 0) keeps κ = ω/v: then
    Ω = κ·v and the track speeds v(1 ∓ κB/2) stay right, and κ < 0 for a left yaw means the
    left track is the outer one, as it is when backing a left-yawing vehicle.
    """
    v = finite("speed", speed)
    omega = finite("yaw_rate", yaw_rate)
    if abs(v) < STANDSTILL_SPEED:
        return 0.0
    return omega / v  # Eq. 50


@dataclass(frozen=True)
class SteeringMap:
    """The steering-wheel map of one vehicle (Eq. 49), validated on construction.

    free_travel θ0 and max_angle θmax in rad (θ0 >= 0, θmax > θ0), max_yaw_rate in rad/s (> 0).
    """

    free_travel: float
    max_angle: float
    max_yaw_rate: float

    def __post_init__(self) -> None:
        _check_map(self.free_travel, self.max_angle, self.max_yaw_rate)

    def yaw_rate(self, wheel_angle: float) -> float:
        """Yaw-rate demand in rad/s for a wheel angle in rad (see ``yaw_rate_demand``)."""
        return yaw_rate_demand(
            wheel_angle,
            free_travel=self.free_travel,
            max_angle=self.max_angle,
            max_yaw_rate=self.max_yaw_rate,
        )

    def wheel_angle_for(self, yaw_rate: float) -> float:
        """The wheel angle (rad) that demands ``yaw_rate`` (inverse of Eq. 49).

        0 gives the wheel centre; |yaw_rate| > max_yaw_rate cannot be demanded → ValueError.
        """
        omega = finite("yaw_rate", yaw_rate)
        if abs(omega) > self.max_yaw_rate:
            raise ValueError(
                f"yaw_rate: must be within ±{self.max_yaw_rate!r} rad/s, got {yaw_rate!r}"
            )
        if omega == 0.0:
            return 0.0
        span = self.max_angle - self.free_travel
        return math.copysign(self.free_travel + abs(omega) / self.max_yaw_rate * span, omega)


# Defaults for the paper's 38 t vehicle — NOT paper values (the paper gives none):
# a 3° dead band (typical free play of a steering wheel), ±120° lock to lock on each side, and
# 0.5 rad/s (~29°/s) full-lock yaw rate, about what a 38 t tracked vehicle reaches in a
# pivot-like turn. The §5.2 turn (5 m/s on 50 m, 0.1 rad/s) then sits at 20 % of the range.
DEFAULT_STEERING_MAP = SteeringMap(
    free_travel=math.radians(3.0), max_angle=math.radians(120.0), max_yaw_rate=0.5
)

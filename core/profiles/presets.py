"""Preset test profiles: the paper's cases (Figures 10A, 10B, 12, 14 / Table 1) and a plain run.

Timings the paper does not print are chosen so that what it does print happens inside the run:

- ``pulse-disturbance`` (Figure 10A): straight at 5 m/s; the 500 N·m pulse on the left lasts
  0.5 s centred on t = 14 s, where the paper reads its deviations.
- ``delay-disturbance`` (Figure 10B): a 0.1 s delay on the left from t = 10 s, and at t = 10 s
  an acceleration (2 → 8 m/s at 1 m/s²) — the "change of driving torque" after which the
  paper's deviation appears. While the ramp lasts, a side lagging 0.1 s lags a·τ/r =
  1·0.1/0.286 ≈ 0.35 rad/s in speed, the size of the paper's lasting 0.38 rad/s.
- ``ramp-steering`` (Figure 12): 50 m radius left turn (κ = +0.02 1/m) on a 10° slope with the
  heading following the yaw (a circular ramp), start-up to 5 m/s in 10 s, 60 s in all; the
  2000 N·m pulse is on the inner (left) side at t = 30 s for 0.5 s.
- ``load-steering-test`` (Figure 14, Table 1): ``VEHICLE_30T`` turning left on a 50 m radius
  on level ground at 18.5 km/h (the measured stable speed), after a 10 s start-up from rest;
  the stable phase for Table 1 metrics is 20-40 s, once the start-up transient has settled.
- ``cold-start`` (the chamber, paper §6): the paper vehicle soaked at −30 °C (the chamber air
  within 2 K for 30 min), then a straight drive-away to 5 m/s and a cruise.
- ``load-steering-hot``: ``load-steering-test`` in a hot, humid chamber, 40 °C and 60 % RH
  (within 1 K and 5 % for 10 min before the drive, held during it).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from core.profiles.schema import TestProfile, VehicleSpec

KMH = 1 / 3.6  # m/s per km/h
LEFT_TURN_50M = 1 / 50.0  # curvature, 1/m (+ = left)

# The paper's 30 t vehicle of Figure 14 / Table 1. Only the mass (30 t) is in the paper; the
# rest is a guess: the 38 t vehicle of §3 scaled geometrically at equal density, lengths by
# (30/38)^(1/3) = 0.924, areas by its square, masses by 30/38, inertias by mass·length².
VEHICLE_30T = VehicleSpec(
    mass=30_000.0,  # paper §6
    track_gauge=3.2,  # guess: 3.5 m × 0.924
    sprocket_radius=0.265,  # guess: 0.286 m × 0.924
    cg_height=1.15,  # guess: 1.25 m × 0.924
    contact_length=4.6,  # guess: 5 m × 0.924 (keeps the paper's L/B ≈ 1.43)
    track_width=0.37,  # guess: 0.4 m × 0.924
    frontal_area=6.8,  # guess: 8 m² × 0.924²
    track_mass=1600.0,  # guess: 2000 kg × 30/38
    rotating_inertia=40.0,  # guess: 60 kg·m² × 30/38 × 0.924²
)


def _segment(start: float, end: float, **fields: Any) -> dict[str, Any]:
    return {"start": start, "end": end, **fields}


def _straight() -> dict[str, Any]:
    return {
        "name": "straight",
        "description": "Paper vehicle, straight on level ground: start-up to 5 m/s, then cruise.",
        "duration": 20.0,
        "segments": [_segment(0.0, 5.0, speed=5.0), _segment(5.0, 20.0, speed=5.0)],
        "stable_phase": {"start": 10.0, "end": 20.0},
    }


def _pulse_disturbance() -> dict[str, Any]:
    return {
        "name": "pulse-disturbance",
        "description": "Figure 10A: straight at 5 m/s, 500 N·m torque pulse on the left at 14 s.",
        "duration": 20.0,
        "segments": [_segment(0.0, 5.0, speed=5.0), _segment(5.0, 20.0, speed=5.0)],
        "disturbances": [
            {"type": "torque-pulse", "side": "left", "amplitude": 500.0, "start": 13.75,
             "duration": 0.5},
        ],
        # the paper's claim (Figure 10A): without cross-coupling the sides part by ~0.3 rad/s
        # at the pulse, with it by 0.04 rad/s; a bench that holds 0.15 rad/s shows the CCC works
        "limits": {"max_sync_error": 0.15},
    }


def _delay_disturbance() -> dict[str, Any]:
    return {
        "name": "delay-disturbance",
        "description": (
            "Figure 10B: straight; 0.1 s delay on the left command path from 10 s, when the "
            "vehicle starts accelerating at 1 m/s² (the change of driving torque)."
        ),
        "duration": 20.0,
        "segments": [
            _segment(0.0, 4.0, speed=2.0),
            _segment(4.0, 10.0, speed=2.0),
            _segment(10.0, 16.0, acceleration=1.0),
            _segment(16.0, 20.0, speed=8.0),
        ],
        "disturbances": [{"type": "delay", "side": "left", "delay": 0.1, "start": 10.0}],
        # the paper's claim (Figure 10B): the largest deviation drops from 1.20 rad/s without
        # cross-coupling to 0.24 rad/s with it
        "limits": {"max_sync_error": 0.24},
    }


def _ramp_steering() -> dict[str, Any]:
    turn = {"curvature": LEFT_TURN_50M, "slope_deg": 10.0, "heading_mode": "follow-yaw"}
    return {
        "name": "ramp-steering",
        "description": (
            "Figure 12: left turn on a 50 m radius on a 10° circular ramp at 5 m/s, "
            "2000 N·m torque pulse on the inner (left) side at 30 s."
        ),
        "duration": 60.0,
        "segments": [
            _segment(0.0, 10.0, speed=5.0, heading_deg=0.0, **turn),
            _segment(10.0, 60.0, speed=5.0, **turn),  # heading carries on turning
        ],
        "disturbances": [
            {"type": "torque-pulse", "side": "left", "amplitude": 2000.0, "start": 30.0,
             "duration": 0.5},
        ],
    }


def _load_steering_test() -> dict[str, Any]:
    speed = 18.5 * KMH
    return {
        "name": "load-steering-test",
        "description": (
            "Figure 14 / Table 1: 30 t vehicle turning left on a 50 m radius on level ground "
            "at 18.5 km/h after a 10 s start-up; stable phase 20-40 s."
        ),
        "duration": 40.0,
        "vehicle": VEHICLE_30T.model_dump(),
        "segments": [
            _segment(0.0, 10.0, speed=speed, curvature=LEFT_TURN_50M),
            _segment(10.0, 40.0, speed=speed, curvature=LEFT_TURN_50M),
        ],
        "stable_phase": {"start": 20.0, "end": 40.0},
    }


def _cold_start() -> dict[str, Any]:
    return {
        "name": "cold-start",
        "description": (
            "Chamber soak at −30 °C (within 2 K for 30 min), then a straight drive-away: "
            "start-up to 5 m/s in 10 s and a cruise."
        ),
        "duration": 30.0,
        "segments": [_segment(0.0, 10.0, speed=5.0), _segment(10.0, 30.0, speed=5.0)],
        "environment": {
            "conditioning": {"temperature_c": -30.0, "temperature_tolerance_c": 2.0,
                             "hold_time": 1800.0, "timeout": 10_800.0},
        },
        "stable_phase": {"start": 15.0, "end": 30.0},
    }


def _load_steering_hot() -> dict[str, Any]:
    hot = {"temperature_c": 40.0, "humidity_pct": 60.0}
    return {
        **_load_steering_test(),
        "name": "load-steering-hot",
        "description": (
            "Figure 14 / Table 1 in a hot, humid chamber: 40 °C and 60 % RH (within 1 K and 5 % "
            "for 10 min before the drive); 30 t vehicle, left turn on a 50 m radius at "
            "18.5 km/h; stable phase 20-40 s."
        ),
        "environment": {
            "conditioning": {**hot, "hold_time": 600.0, "timeout": 3600.0},
            "segments": [{"start": 0.0, **hot}],
        },
    }


_BUILDERS = {
    "straight": _straight,
    "pulse-disturbance": _pulse_disturbance,
    "delay-disturbance": _delay_disturbance,
    "ramp-steering": _ramp_steering,
    "load-steering-test": _load_steering_test,
    "cold-start": _cold_start,
    "load-steering-hot": _load_steering_hot,
}

PRESETS: Mapping[str, TestProfile] = MappingProxyType(
    {name: TestProfile.model_validate(build()) for name, build in _BUILDERS.items()}
)


def preset_names() -> list[str]:
    return list(PRESETS)


def preset(name: str) -> TestProfile:
    """A preset profile by name (frozen, so the shared instance is safe to hand out)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"preset: must be one of {preset_names()}, got {name!r}") from None

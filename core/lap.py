"""One lap of a steady circle on a circular ramp (paper §5.2, Figure 12B).

On a circular ramp the heading relative to the fall line turns with the vehicle, so one lap
sweeps the heading through 360° and the load moves from side to side and back. This computes,
heading by heading, what the upper layer asks of each side at steady state — with load
distribution and slip, and without (half the vehicle per side, sprockets at the no-slip speed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from core.pair import Pair
from core.params import SoilParams, VehicleParams
from core.road_load import solve_steady_turn
from core.upper import inertia_split, road_load


@dataclass(frozen=True)
class LapPoint:
    heading: float  # rad, relative to the fall line
    converged: bool
    target_speed: Pair  # rad/s at the sprockets
    road_load: Pair  # N·m
    inertia: Pair  # kg·m²
    normal_load: Pair  # N


def circular_ramp_lap(
    vehicle: VehicleParams,
    soil: SoilParams,
    *,
    speed: float,
    curvature: float,
    slope: float,
    points: int = 73,
    load_distribution: bool = True,
) -> list[LapPoint]:
    """Steady-state targets, road load and J_equ per side at ``points`` headings over one lap."""
    if points < 2:
        raise ValueError(f"points: must be >= 2, got {points}")
    r, half_gauge = vehicle.sprocket_radius, vehicle.track_gauge / 2
    kinematic = Pair(
        speed * (1 - curvature * half_gauge) / r, speed * (1 + curvature * half_gauge) / r
    )
    lap, turn = [], None
    for k in range(points):
        heading = 2 * math.pi * k / (points - 1)
        turn = solve_steady_turn(
            vehicle,
            soil,
            slope=slope,
            heading=heading,
            speed=speed,
            curvature=curvature,
            initial=turn,
        )
        load = road_load(turn, load_distribution)
        sprockets = turn.sprocket_speed if load_distribution else kinematic
        split = inertia_split(
            vehicle,
            turn,
            load,
            drive_torque=load,
            speed=speed,
            acceleration=0.0,
            curvature=curvature,
            sprocket_speed=sprockets,
            slope=slope,
            heading=heading,
            load_distribution=load_distribution,
        )
        lap.append(
            LapPoint(heading, turn.converged, sprockets, load, split.inertia, turn.normal_load)
        )
    return lap

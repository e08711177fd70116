"""An emulated bench set up for a test profile: its vehicle, driver, start state and disturbances.

The profile's torque pulses and sensor biases are injected into the emulated plant as they are
(drivers/emulated.py takes core.profiles' disturbance types; a real bench would meet them as a
real disturbance). Its command delays are not: the loop applies them on the speed-reference
path (core/loop.py), the same on any bench; adhesion changes are the upper layer's terrain.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from core.bench_interface import Clock
from core.pair import Pair
from core.profiles import ProfileState, SensorBias, TestProfile, TorquePulse
from core.road_load import WarmTurn, max_model_curvature, solve_steady_turn, solve_warm
from core.upper import MIN_MODEL_SPEED
from drivers.emulated import EmulatedBench, EmulatorParams

PLANT_DISTURBANCES = (TorquePulse, SensorBias)
"""The profile disturbances a bench meets physically, in its plant (see the module docstring)."""


def emulator_params(profile: TestProfile, base: EmulatorParams | None = None) -> EmulatorParams:
    """The emulator with the profile's vehicle geometry and load-motor torque limit."""
    base = base if base is not None else EmulatorParams()
    # steer_ki = 0: the speed difference is the bench's (the model's) to hold, so an integral
    # on it would only wind the torque split away from the road's (see ProfileDriver)
    vehicle = replace(
        base.vehicle,
        sprocket_radius=profile.vehicle.sprocket_radius,
        track_gauge=profile.vehicle.track_gauge,
        steer_ki=0.0,
    )
    sides = [
        replace(side, motor=replace(side.motor, max_torque=profile.control.max_torque))
        for side in (base.left, base.right)
    ]
    return replace(base, vehicle=vehicle, left=sides[0], right=sides[1])


class ProfileDriver:
    """The stand-in vehicle's driver and drive unit, following the profile.

    A well-tuned vehicle: its drive unit knows the steady road load of the state the profile
    asks for (the road-load model at the profile's target speed, curvature, slope and heading)
    and puts that torque on each sprocket as feedforward, with the sprocket speed difference of
    that steady turn as its steering target. The emulator's PI on speed and P on the speed
    difference correct around it. Why: on a bench both sides are speed-controlled (the load
    motors track the model), so nothing in the loop fixes how the vehicle splits its torque
    between the sides in a steady turn; a real vehicle's steering transmission does, and this
    stand-in does it the way the road would. The torque errors of a run then measure the
    bench's sensors and dynamics, not a driver.

    The heading on a follow-yaw segment is the driver's own estimate: the profile's heading
    plus its target yaw rate integrated since the segment began. The steady turn is solved
    again only when the state moved (speed by 0.5 %, heading by 0.5°, a new segment): on a 10°
    ramp a 0.5° step changes the road load by at most ~80 N·m, which the driver's PI takes.
    """

    def __init__(self, profile: TestProfile) -> None:
        self.profile = profile
        self._steering = profile.steering.to_map()
        self._vehicle = profile.vehicle.to_params()
        self._soil = profile.soil.to_params()
        self._turn: WarmTurn | None = None  # the last converged steady turn
        self._key: tuple[int, float, float] | None = None
        self._yaw, self._yaw_at_since, self._since = 0.0, 0.0, math.nan
        self._last_t = 0.0
        self._state_time, self._state = math.nan, self.profile.state_at(0.0)

    def _state_at(self, t: float) -> ProfileState:
        if t != self._state_time:  # feedforward and __call__ ask for the same t in turn
            self._state_time = t
            self._state = self.profile.state_at(min(max(t, 0.0), self.profile.duration))
        return self._state

    def _curvature_and_heading(self, t: float, state: ProfileState) -> tuple[float, float]:
        """The state's curvature and heading at t; advances the driver's yaw estimate."""
        speed = max(state.speed, MIN_MODEL_SPEED)
        if state.curvature is not None:
            curvature = state.curvature
        else:
            curvature = self._steering.yaw_rate(state.steering_wheel_angle or 0.0) / speed
            limit = max_model_curvature(self._vehicle)  # full lock at a crawl: the tightest turn
            curvature = max(min(curvature, limit), -limit)
        self._yaw += curvature * state.speed * (t - self._last_t)
        self._last_t = t
        heading = state.heading
        if state.heading_mode == "follow-yaw":
            if state.heading_since != self._since:
                self._since, self._yaw_at_since = state.heading_since, self._yaw
            heading += self._yaw - self._yaw_at_since
        return curvature, heading

    def _moved(self, key: tuple[int, float, float]) -> bool:
        old = self._key
        return (
            old is None
            or old[0] != key[0]
            or abs(key[1] - old[1]) > 0.005 * old[1]
            or abs(key[2] - old[2]) > math.radians(0.5)
        )

    def feedforward(self, t: float) -> Pair:
        """Drive torque per side (N·m): the steady road load of the profile's state at t."""
        state = self._state_at(t)
        curvature, heading = self._curvature_and_heading(t, state)
        speed = max(state.speed, MIN_MODEL_SPEED)
        key = (state.segment_index, speed, heading)
        if self._moved(key):
            turn = self._solve(state.slope, heading, speed, curvature)
            if turn is not None:
                self._turn, self._key = turn, key
        return self._turn.sprocket_torque if self._turn is not None else Pair(0.0, 0.0)

    def _solve(
        self, slope: float, heading: float, speed: float, curvature: float
    ) -> WarmTurn | None:
        """The steady turn warm-started from the last one (numbers only, the common case), else
        solve_steady_turn as it would go on from there; None when it does not converge."""
        last, state = self._turn, dict(slope=slope, heading=heading, speed=speed,
                                       curvature=curvature)  # fmt: skip
        if last is not None:
            turn = solve_warm(self._vehicle, self._soil, **state, unknowns=last.unknowns,
                              jacobian=last.jacobian)  # fmt: skip
            if turn is not None:
                return turn
        initial = tuple(last.unknowns.tolist()) if last is not None else None
        full = solve_steady_turn(self._vehicle, self._soil, **state, initial=initial)
        if not full.converged:
            return None
        unknowns = np.array(full.unknowns, dtype=float)
        jacobian = np.ascontiguousarray(full.jacobian, dtype=float)
        return WarmTurn(full.sprocket_torque, full.sprocket_speed, unknowns, jacobian)

    def __call__(self, t: float, vehicle_speed: float) -> tuple[float, float, float]:
        """DriverInput: target speed, steering-wheel angle, target ω_r − ω_l."""
        state = self._state_at(t)
        if state.steering_wheel_angle is not None:
            angle = state.steering_wheel_angle
        else:  # a curvature segment is driven like a path: steer for curvature × speed
            limit = self._steering.max_yaw_rate
            yaw_rate = max(min(state.curvature * max(vehicle_speed, 0.0), limit), -limit)
            angle = self._steering.wheel_angle_for(yaw_rate)
        difference = 0.0
        if self._turn is not None:  # scaled from the solved speed to the target speed
            solved = self._turn.sprocket_speed
            difference = (solved.right - solved.left) * state.speed / max(state.speed,
                                                                          MIN_MODEL_SPEED)
        return state.speed, angle, difference


def emulated_bench_for(
    profile: TestProfile,
    clock: Clock,
    params: EmulatorParams | None = None,
    seed: int | None = None,
) -> EmulatedBench:
    """An emulated bench ready to run ``profile`` from t = 0 (seed None: the profile's seed);
    its plant starts at 0 whatever ``clock`` reads now (a real-time run restarts it at 0)."""
    driver = ProfileDriver(profile)
    speed = profile.initial_speed / profile.vehicle.sprocket_radius
    return EmulatedBench(
        clock,
        emulator_params(profile, params),
        driver_input=driver,
        feedforward=driver.feedforward,
        disturbances=[d for d in profile.disturbances if isinstance(d, PLANT_DISTURBANCES)],
        initial_speed=speed,
        seed=profile.seed if seed is None else seed,
        start_time=0.0,
    )

"""The upper layer's warm step compiled end to end (issue 18): one numba call per 100 Hz step.

``core.upper.UpperLayer._advance`` in Python costs ~25 µs around a ~25 µs warm solve. This
kernel does the same arithmetic in the same order (steering map Eq. 49, curvature Eq. 50, the
warm-started Broyden solve of Eq. 30, the physical-root checks, road load Eq. 6, the inertia
split Eqs. 42-48, Eq. 7 and the kinematic tie) and returns 0 when it could finish the step. In
every other case — a bad sample or terrain, a Broyden start that does not contract, a root
that is not physical, an invalid adhesion — it returns 1 without touching the state, and the
caller runs the Python path, which then does exactly what it always did (the hybrid solve, the
hold, the flags). So the two paths differ only in floating-point details of compiled versus
interpreted code; tests/test_loop_reference.py holds them to a tolerance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from core.inertia import (
    DRAG_ACCEL_SCALE,
    EQUAL_LOAD_TOLERANCE,
    STANDSTILL_SPEED,
    STEADY_MASS_TOLERANCE,
)
from core.params import G
from core.road_load import (
    _BELT,
    _FY,
    _LOAD,
    _W_LIMIT,
    MAX_SIDE_SLIP,
    _broyden,
    max_model_curvature,
    max_slope,
)
from core.steering_input import STANDSTILL_SPEED as STEERING_STANDSTILL

# the model's constants, in this order (``model_constants``)
MODEL_FIELDS = (
    "sprocket_radius", "dt", "free_travel", "max_angle", "max_yaw_rate", "max_curvature",
    "max_slope", "mass", "track_gauge", "yaw_inertia", "track_mass", "rotating_inertia",
    "bench_left", "bench_right", "load_distribution", "contact_length", "min_model_speed",
    "kinematic_time_constant", "acceleration_filter",
)  # fmt: skip
# the state between steps: targets (rad/s), the model's acceleration (m/s²), how far the
# heading has followed the yaw (rad), the last turn's slip ratios
STATE_FIELDS = ("target_l", "target_r", "acceleration", "heading_turned", "slip_l", "slip_r")
# what one step gives (``out``), in this order, then the turn's per-track table (2 x 7)
OUTPUT_FIELDS = (
    "target_l", "target_r", "road_load_l", "road_load_r", "inertia_l", "inertia_r",
    "compensation_l", "compensation_r", "transfer_force", "case", "speed", "yaw_rate",
    "curvature", "heading", "slip_l", "slip_r", "normal_load_l", "normal_load_r",
    "model_speed", "slope", "y0", "drag", "norm",
)  # fmt: skip
_DRAG_SCALE2 = DRAG_ACCEL_SCALE**2
_STANDSTILL2 = STANDSTILL_SPEED**2


def model_constants(
    config, min_model_speed: float, kinematic_time_constant: float, acceleration_filter: float
) -> np.ndarray:
    """The float array of MODEL_FIELDS for an UpperConfig (``core.upper``'s constants passed
    in, so that this module does not import the one that imports it)."""
    vehicle, steering = config.vehicle, config.steering
    values = (
        vehicle.sprocket_radius, config.dt, steering.free_travel, steering.max_angle,
        steering.max_yaw_rate, max_model_curvature(vehicle), max_slope(config.soil),
        vehicle.mass, vehicle.track_gauge, vehicle.yaw_inertia, vehicle.track_mass,
        vehicle.rotating_inertia, config.bench_inertia[0], config.bench_inertia[1],
        float(config.load_distribution), vehicle.contact_length, min_model_speed,
        kinematic_time_constant, acceleration_filter,
    )  # fmt: skip
    return np.array(values, dtype=float)


@njit(cache=True)
def _yaw_rate_demand(angle, free_travel, max_angle, max_yaw_rate):
    magnitude = min(abs(angle), max_angle)  # Eq. 49, odd in the angle
    if magnitude <= free_travel:
        return 0.0
    fraction = (magnitude - free_travel) / (max_angle - free_travel)
    return math.copysign(fraction * max_yaw_rate, angle)


@njit(cache=True)
def _speed_ratio_squared(speed, sprocket_speed, radius):
    belt = radius * sprocket_speed  # core.inertia._speed_ratio_squared
    if belt * belt >= _STANDSTILL2:
        return speed * speed / (sprocket_speed * sprocket_speed)
    return radius * radius * (speed * speed + _STANDSTILL2 - belt * belt) / _STANDSTILL2


@njit(cache=True)
def _physical(tracks, z, tipping, speed, curvature, contact_length):
    """core.road_load._unphysical(...) == ''."""
    if tipping:
        return False
    beta, omega = z[2], curvature * speed
    d = speed * math.sin(beta) / omega if omega != 0 else math.copysign(math.inf, beta)
    if abs(d) > contact_length / 2 and abs(beta) > MAX_SIDE_SLIP:
        return False
    if omega != 0:
        left, right = tracks[0, _BELT], tracks[1, _BELT]
        outer, inner = (right, left) if curvature > 0 else (left, right)
        if outer <= inner:
            return False
    return True


@njit(cache=True)
def _limited(demand, load, phi):
    grip = phi * load  # F_φ,i = φ_i·F_n,i
    return math.copysign(min(abs(demand), grip), demand), abs(demand) > grip


@njit(cache=True)
def upper_step(packed, model, state, warm, jacobian, sample, terrain, out):
    """One warm upper step: 0 done (state, warm, jacobian and out updated), 1 not done.

    sample: (speed_l, speed_r, torque_l, torque_r, steering angle); terrain: (slope, heading,
    follow_yaw 0/1, adhesion given 0/1, adhesion_l, adhesion_r); warm: the last turn's unknowns.
    """
    r, dt = model[0], model[1]
    torque_l, torque_r, angle = sample[2], sample[3], sample[4]
    slope, heading0 = terrain[0], terrain[1]
    for value in sample:
        if not np.isfinite(value):
            return 1
    if abs(angle) > model[3] * 1.01 or not (0.0 <= slope <= model[6]):
        return 1
    if not np.isfinite(heading0):
        return 1
    load_distribution = model[14] != 0.0
    slip_l, slip_r = (state[4], state[5]) if load_distribution else (0.0, 0.0)
    speed = r * (state[0] * (1 - slip_l) + state[1] * (1 - slip_r)) / 2
    yaw_rate = _yaw_rate_demand(angle, model[2], model[3], model[4])  # Eq. 49
    if not np.isfinite(speed):
        return 1
    kappa = 0.0 if abs(speed) < STEERING_STANDSTILL else yaw_rate / speed  # Eq. 50
    kappa = max(min(kappa, model[5]), -model[5])
    heading = heading0 + (state[3] if terrain[2] != 0.0 else 0.0)
    if not np.isfinite(speed + kappa + heading):
        return 1
    model_speed = max(speed, model[16])
    p = packed[()]
    p.slope, p.heading, p.speed, p.curvature = slope, heading, model_speed, kappa
    z, jac, success, _, norm, tracks, y0, drag, tipping = _broyden(packed, warm, jacobian)
    if not success or norm > 1e-6:  # core.road_load._result's check
        return 1
    if not _physical(tracks, z, tipping, model_speed, kappa, model[15]):
        return 1
    limit, adhesion_l, adhesion_r = terrain[3] != 0.0, terrain[4], terrain[5]
    if limit and not (adhesion_l >= 0.0 and adhesion_r >= 0.0 and np.isfinite(adhesion_l)
                      and np.isfinite(adhesion_r)):  # fmt: skip
        return 1  # the Python path raises and flags it

    new_slip_l = 1 - math.exp(-min(max(z[0], -_W_LIMIT), _W_LIMIT))  # Eq. 15
    new_slip_r = 1 - math.exp(-min(max(z[1], -_W_LIMIT), _W_LIMIT))
    normal_l, normal_r = tracks[0, _LOAD], tracks[1, _LOAD]
    load_l, load_r = tracks[0, _FY] * r, tracks[1, _FY] * r  # Eq. 6
    sprocket_l, sprocket_r = tracks[0, _BELT] / r, tracks[1, _BELT] / r
    if not load_distribution:
        half = (load_l + load_r) / 2
        load_l = load_r = half

    # the inertia split (core.upper._split_forces, core.inertia._split)
    mass, gauge = model[7], model[8]
    omega_l, omega_r = state[0], state[1]
    loads_l, loads_r = normal_l, normal_r
    if not load_distribution:
        omega_l = omega_r = speed / r
        loads_l = loads_r = 1.0
    total = loads_l + loads_r
    mass_l, mass_r = mass * loads_l / total, mass * loads_r / total  # Eq. 42
    grade = G * math.sin(slope) * math.cos(heading)
    thrust_l, thrust_r = torque_l / r, torque_r / r
    resist_l, resist_r = load_l / r - mass_l * grade, load_r / r - mass_r * grade
    limited_l = limited_r = False
    if limit:
        thrust_l, limited_l = _limited(thrust_l, loads_l, adhesion_l)
        thrust_r, limited_r = _limited(thrust_r, loads_r, adhesion_r)
    a = state[2]
    half_turn = kappa * gauge / 2.0
    accel_l, accel_r = (1.0 - half_turn) * a, (1.0 + half_turn) * a  # Eqs. 36-37
    f_drag = 0.5 * (  # Eq. 45
        (thrust_l - thrust_r)
        - (resist_l - resist_r)
        - (mass_l - mass_r) * grade
        - (mass_l * accel_l - mass_r * accel_r)
    )
    raw = f_drag * a / (a * a + _DRAG_SCALE2)  # Eq. 47 regularised
    m_drag = min(max(raw, -mass_l), mass_r)
    body = mass + model[9] * kappa * kappa
    share_l, share_r = (mass_l + m_drag) / mass, (mass_r - m_drag) / mass  # Eqs. 41/48
    inertia_l = share_l * body * _speed_ratio_squared(speed, omega_l, r) + model[10] * r * r
    inertia_l += model[11]
    inertia_r = share_r * body * _speed_ratio_squared(speed, omega_r, r) + model[10] * r * r
    inertia_r += model[11]
    equal = abs(loads_l - loads_r) <= EQUAL_LOAD_TOLERANCE * total
    steady = not (limited_l or limited_r) and abs(m_drag) <= STEADY_MASS_TOLERANCE * mass
    case = (0 if steady else 1) + (0 if equal else 2)  # index into core.inertia.CASES

    # Eq. 7 per side, the residual transfer force acting as a force
    transfer = r * (f_drag - m_drag * a)
    target_accel_l = (torque_l - load_l - transfer) / inertia_l
    target_accel_r = (torque_r - load_r + transfer) / inertia_r
    left, right = state[0] + target_accel_l * dt, state[1] + target_accel_r * dt
    if load_distribution:  # core.upper.UpperLayer._tie_to_turn
        want = (sprocket_r - sprocket_l) * speed / max(speed, model[16])
    else:
        want = kappa * speed * gauge / r
    mean, difference = (left + right) / 2, right - left
    difference += (want - difference) * dt / (model[17] + dt)
    new_l, new_r = max(mean - difference / 2, 0.0), max(mean + difference / 2, 0.0)
    raw_accel = r * ((new_l - state[0]) + (new_r - state[1])) / (2 * dt)
    state[2] += dt / (model[18] + dt) * (raw_accel - state[2])
    state[0], state[1] = new_l, new_r
    state[3] += yaw_rate * dt if speed > 0 else 0.0
    state[4], state[5] = new_slip_l, new_slip_r
    warm[:] = z
    jacobian[:, :] = jac

    values = (
        new_l, new_r, load_l, load_r, inertia_l, inertia_r,
        load_l + (inertia_l - model[12]) * target_accel_l,  # Eq. 9
        load_r + (inertia_r - model[13]) * target_accel_r,
        f_drag, float(case), speed, kappa * speed, kappa, heading, new_slip_l, new_slip_r,
        normal_l, normal_r, model_speed, slope, y0, drag, norm,
    )  # fmt: skip
    for i in range(len(values)):
        out[i] = values[i]
    out[len(values):len(values) + 14] = tracks.ravel()
    return 0


@njit(cache=True)
def upper_step_scalars(packed, model, state, warm, jacobian, speed_l, speed_r, torque_l, torque_r,
                       angle, slope, heading, follow_yaw, limit, adhesion_l, adhesion_r, out):
    """``upper_step`` with the sample and the terrain as numbers (no arrays to fill from
    Python for each step)."""
    sample = np.array((speed_l, speed_r, torque_l, torque_r, angle))
    terrain = np.array((slope, heading, follow_yaw, limit, adhesion_l, adhesion_r))
    return upper_step(packed, model, state, warm, jacobian, sample, terrain, out)

"""Whole-vehicle road-load model of a tracked vehicle steering on a slope (paper §2).

Body frame: origin at the middle of the ground contact, x to the right, y forward, z up.
Left track at x = −B/2 (side 1 of the paper), right track at x = +B/2 (side 2). Yaw rate
Omega = curvature·speed, positive = left turn. Heading theta on a slope gamma: theta = 0 faces
uphill, theta grows counter-clockwise, so at theta = +90° the right side is uphill.

The steady turn (Eq. 30) is solved for three unknowns that stay finite from straight driving to
tight turns: the two tracks' slip ratios delta_i (written as w_i = −ln(1 − delta_i), so that the
sprocket speed r·omega_i = V_i·exp(w_i) stays positive) and the side-slip angle beta of the
centre of mass. The paper's offsets follow from them: the turning centre lies d = v·sin(beta)/Omega
ahead of the centre of mass, each track's instantaneous centre A_i outboard of its track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.optimize import root

from core.pair import Pair
from core.params import G, SoilParams, VehicleParams
from core.terramechanics import (
    compaction_resistance,
    friction_coefficient,
    loaded_range,
    pressure_at,
)

MAX_SLOPE = math.radians(45.0)
FRICTION_LAWS = ("element", "track")
_NODES_Y, _WEIGHTS_Y = np.polynomial.legendre.leggauss(12)  # per piece, along the track
_NODES_X, _WEIGHTS_X = np.polynomial.legendre.leggauss(6)  # per piece, across the track
_TOLERANCE = 1e-9  # on the scaled residual (force / m·g, moment / m·g·L)
_FD_STEP = 1e-7
_WARM_STEPS = 8
# Largest side slip of a vehicle that still drives its line with the turning centre off the
# patch (see _unphysical); about 80 % of the peak friction E1 is mobilised sideways there.
MAX_SIDE_SLIP = math.radians(5.0)


@dataclass(frozen=True)
class Posture:
    """Attitude of the hull on the slope (Eqs. 10–12)."""

    roll: float  # rad, positive = right side up  # Eq. 10
    pitch: float  # rad, positive = nose up  # Eq. 11
    gravity: tuple[float, float, float]  # per unit weight m·g, body frame (x, y, z)  # Eq. 12


def posture(slope: float, heading: float) -> Posture:
    """Roll, pitch and the weight's components in the body frame."""
    sg, cg = math.sin(slope), math.cos(slope)
    roll = math.asin(sg * math.sin(heading))  # Eq. 10
    pitch = math.atan(math.tan(slope) * math.cos(heading))  # Eq. 11
    gravity = (-sg * math.sin(heading), -sg * math.cos(heading), -cg)  # Eq. 12
    return Posture(roll, pitch, gravity)


def _lateral_load(vehicle: VehicleParams, slope, heading, speed, curvature, side_slip):
    """Lateral force at the centre of mass, N, positive to the right: centrifugal minus weight."""
    m = vehicle.mass
    centrifugal = m * speed**2 * curvature * np.cos(side_slip)
    return centrifugal - m * G * np.sin(slope) * np.sin(heading)


def normal_loads(
    vehicle: VehicleParams,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    side_slip: float = 0.0,
) -> Pair:
    """Normal load on the (left, right) track, N.  # Eq. 19

    With signed curvature: F_l,r = m·g·cos(gamma)/2 ∓ (h_c/B)·(m·v²·kappa·cos(beta)
    − m·g·sin(gamma)·sin(theta)). A left turn (kappa > 0) loads the right (outer) track.
    """
    _check_finite(
        slope=slope, heading=heading, speed=speed, curvature=curvature, side_slip=side_slip
    )
    left, right = _normal_loads(vehicle, slope, heading, speed, curvature, side_slip)
    return Pair(float(left), float(right))


def _normal_loads(vehicle, slope, heading, speed, curvature, side_slip):
    half_weight = vehicle.mass * G * math.cos(slope) / 2.0
    shift = (
        vehicle.cg_height
        / vehicle.track_gauge
        * _lateral_load(vehicle, slope, heading, speed, curvature, side_slip)
    )
    return half_weight - shift, half_weight + shift


def lateral_pressure_offset(
    vehicle: VehicleParams,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    side_slip: float = 0.0,
) -> float:
    """x0 of Eq. 20: how far the resultant normal force lies left of the middle, m."""
    lateral = _lateral_load(vehicle, slope, heading, speed, curvature, side_slip)
    return float(-vehicle.cg_height * lateral / (vehicle.mass * G * math.cos(slope)))  # Eq. 20


def longitudinal_pressure_offset(
    vehicle: VehicleParams,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    side_slip: float = 0.0,
) -> float:
    """y0 of Eq. 22: how far the centre of pressure lies behind the middle of the track, m.

    Solving Eq. 21 for y0 gives h_c in both terms; the print drops it from the second.
    """
    return float(_longitudinal_offset(vehicle, slope, heading, speed, curvature, side_slip))


def _longitudinal_offset(vehicle, slope, heading, speed, curvature, side_slip):
    along = G * math.sin(slope) * math.cos(heading) + speed**2 * curvature * np.sin(side_slip)
    return vehicle.cg_height * along / (G * math.cos(slope))  # Eq. 22


def slip_ratio(
    instant_centre_offset: float, turn_radius: float, track_gauge: float, outer: bool
) -> float:
    """Slip ratio of a track from its instantaneous-centre offset A (outboard positive).  # Eq. 17

    delta = A/(R + B/2 + A) for the outer track and −A/(R − B/2 − A) for the inner one, the
    signed form of the print: a braked inner track (A > 0) skids, delta < 0.
    """
    if outer:
        return instant_centre_offset / (turn_radius + track_gauge / 2 + instant_centre_offset)
    return -instant_centre_offset / (turn_radius - track_gauge / 2 - instant_centre_offset)


@dataclass(frozen=True)
class SteadyTurn:
    """Solution of the steady-turn balance (Eq. 30) at one operating point."""

    slope: float
    heading: float
    speed: float
    curvature: float
    normal_load: Pair  # N  # Eq. 19
    slip_ratio: Pair  # 1, > 0 driving, < 0 skidding  # Eq. 15
    instant_centre_offset: Pair  # A_i, m, outboard positive; inf when driving straight
    turn_centre_offset: float  # d, m, turning centre ahead of the centre of mass
    side_slip: float  # beta, rad, centre-of-mass velocity to the right of the heading
    pressure_centre_offset: float  # y0, m, behind mid-track  # Eq. 22
    thrust: Pair  # N, the ground's longitudinal force on each track
    lateral_force: Pair  # N, the ground's lateral force on each track (to the right)
    steering_moment: Pair  # N·m, yaw moment of each track's ground forces about the CG
    compaction_resistance: Pair  # N  # Eq. 31
    air_drag: float  # N
    sprocket_torque: Pair  # N·m, thrust × sprocket radius
    sprocket_speed: Pair  # rad/s
    converged: bool
    residual: float  # largest scaled residual of Eq. 30 (force / m·g, moment / m·g·L)
    reason: str  # why converged is False, empty otherwise
    unknowns: tuple[float, float, float]  # (w_left, w_right, beta): pass as initial= to warm-start
    jacobian: np.ndarray = field(repr=False, compare=False)  # of the residual, for warm starts

    @property
    def turn_radius(self) -> float:
        return math.inf if self.curvature == 0 else 1.0 / abs(self.curvature)


@dataclass(frozen=True)
class _Problem:
    """One operating point, with everything the residual needs precomputed."""

    vehicle: VehicleParams
    soil: SoilParams
    slope: float
    heading: float
    speed: float
    curvature: float
    friction: str

    @property
    def yaw_rate(self) -> float:
        return self.curvature * self.speed


def _check_finite(**values: float) -> None:
    for name, value in values.items():
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name}: must be a finite number, got {value!r}")


def _validate(vehicle, soil, slope, heading, speed, curvature, friction) -> None:
    if not isinstance(vehicle, VehicleParams):
        raise ValueError(f"vehicle: must be a VehicleParams, got {type(vehicle).__name__}")
    if not isinstance(soil, SoilParams):
        raise ValueError(f"soil: must be a SoilParams, got {type(soil).__name__}")
    _check_finite(slope=slope, heading=heading, speed=speed, curvature=curvature)
    if speed <= 0:
        raise ValueError(f"speed: must be > 0 m/s (forward driving), got {speed}")
    limit = min(MAX_SLOPE, soil.max_slope)
    if not 0 <= slope <= limit:
        raise ValueError(
            f"slope: must be within [0, {math.degrees(limit):.1f}°] (45° or the steepest slope "
            f"the soil's peak friction E1 = {soil.E1} can hold), got {math.degrees(slope):.2f}°"
        )
    max_curvature = 2.0 / vehicle.track_gauge
    if abs(curvature) >= max_curvature:
        raise ValueError(
            f"curvature: |curvature| must be < 2/track_gauge = {max_curvature:.4f} 1/m (a radius "
            f"outside the vehicle's half-gauge), got {curvature}"
        )
    if friction not in FRICTION_LAWS:
        raise ValueError(f"friction: must be one of {FRICTION_LAWS}, got {friction!r}")


@njit(cache=True)
def _patch_integrals(
    side_x, load, y0, vx, yaw_rate, slip_speed, belt_speed, length, width, E1, E2, per_element
):
    """Ground forces on one track: (F_x, F_y, M_z about the centre of mass).  # Eq. 29

    A contact element at (side_x + xi, y) slides over the ground at
    v_s = (v_x − Omega·y, Omega·xi − u), u the track's slip speed; the ground pushes back with
    mu·q against the sliding direction (Eq. 27). The x-limits span the track width b (the print
    has L there). Fixed-order Gauss–Legendre, each direction split at the instantaneous centre
    where the sliding direction turns fastest.
    """
    rear, front = loaded_range(y0, length)
    half_b = width / 2.0
    if yaw_rate != 0.0:
        y_split = min(max(vx / yaw_rate, rear), front)  # turning centre, d
        x_split = min(max(slip_speed / yaw_rate, -half_b), half_b)  # instantaneous centre
    else:
        y_split, x_split = 0.5 * (rear + front), 0.0
    track_slip = slip_speed / belt_speed  # delta = u / (r·omega)  # Eq. 15
    fx = fy = mz = 0.0
    for y_lo, y_hi in ((rear, y_split), (y_split, front)):
        y_half = 0.5 * (y_hi - y_lo)
        for i in range(_NODES_Y.size):
            y = y_lo + y_half * (_NODES_Y[i] + 1.0)
            wy = y_half * _WEIGHTS_Y[i] * pressure_at(y, load, y0, length, width)
            sx = vx - yaw_rate * y
            for x_lo, x_hi in ((-half_b, x_split), (x_split, half_b)):
                x_half = 0.5 * (x_hi - x_lo)
                for j in range(_NODES_X.size):
                    xi = x_lo + x_half * (_NODES_X[j] + 1.0)
                    sy = yaw_rate * xi - slip_speed
                    sliding = np.sqrt(sx * sx + sy * sy) + 1e-12
                    slip = sliding / belt_speed if per_element else track_slip
                    mu = friction_coefficient(slip, E1, E2)  # Eq. 28
                    f = wy * x_half * _WEIGHTS_X[j] * mu / sliding
                    fx -= f * sx
                    fy -= f * sy
                    mz -= f * ((side_x + xi) * sy - y * sx)
    return fx, fy, mz


def _balance(p: _Problem, z: np.ndarray) -> tuple[np.ndarray, dict]:
    """Scaled residuals of Eq. 30 for the unknowns z = (w_left, w_right, beta), and the forces."""
    w_left, w_right, beta = float(z[0]), float(z[1]), float(z[2])
    vehicle, m, v, omega = p.vehicle, p.vehicle.mass, p.speed, p.yaw_rate
    half_gauge, length = vehicle.track_gauge / 2.0, vehicle.contact_length
    load_left, load_right = _normal_loads(vehicle, p.slope, p.heading, v, p.curvature, beta)
    y0 = float(_longitudinal_offset(vehicle, p.slope, p.heading, v, p.curvature, beta))
    y0 = min(max(y0, -0.499 * length), 0.499 * length)
    loads = (max(load_left, 0.0), max(load_right, 0.0))

    sin_b, cos_b = math.sin(beta), math.cos(beta)
    vx, vy = v * sin_b, v * cos_b
    tracks = []
    for side_x, load, w in ((-half_gauge, loads[0], w_left), (half_gauge, loads[1], w_right)):
        ground_speed = vy + omega * side_x  # of the track's centreline
        belt_speed = ground_speed * math.exp(w)  # r·omega_sprocket
        tracks.append(
            _patch_integrals(
                side_x,
                load,
                y0,
                vx,
                omega,
                belt_speed - ground_speed,
                belt_speed,
                length,
                vehicle.track_width,
                p.soil.E1,
                p.soil.E2,
                p.friction == "element",
            )
        )
    left, right = tracks
    resist = [compaction_resistance(load, length, vehicle.track_width, p.soil) for load in loads]
    drag = 0.5 * vehicle.air_density * vehicle.drag_area * v * v  # Eq. 30 (½·rho·C_D·A·v²)
    weight = m * G * math.sin(p.slope)

    # Eq. 30 in the body frame; d'Alembert: the centripetal acceleration is Omega × v.
    lateral = left[0] + right[0] - weight * math.sin(p.heading) - drag * sin_b + m * omega * vy
    longitudinal = (
        left[1]
        + right[1]
        - resist[0]
        - resist[1]
        - weight * math.cos(p.heading)
        - drag * cos_b
        - m * omega * vx
    )
    yaw = left[2] + right[2] + half_gauge * (resist[0] - resist[1])
    scale = m * G
    residual = np.array([lateral / scale, longitudinal / scale, yaw / (scale * length)])
    details = dict(loads=loads, y0=y0, left=left, right=right, resist=resist, drag=drag)
    return residual, details


def _jacobian(p: _Problem, z: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Forward-difference Jacobian of the scaled residual."""
    columns = [(_balance(p, z + _FD_STEP * e)[0] - base) / _FD_STEP for e in np.eye(3)]
    return np.column_stack(columns)


def _solve_from(p: _Problem, start: np.ndarray) -> tuple[np.ndarray, bool]:
    """MINPACK's hybrid Powell method (scipy) from a starting point: (unknowns, success)."""

    def fun(z):
        return _balance(p, z)[0]

    def jac(z):
        return _jacobian(p, z, fun(z))

    sol = root(fun, start, jac=jac, method="hybr", options={"xtol": 1e-10})
    return sol.x, bool(sol.success)


def _broyden_from(
    p: _Problem, start: np.ndarray, jacobian: np.ndarray
) -> tuple[np.ndarray, np.ndarray, bool, tuple]:
    """Broyden's method from the previous operating point's Jacobian (the loop's warm start).

    Neighbouring operating points share nearly the same Jacobian, so each step costs one
    residual and the rank-one update keeps the Jacobian current along the run. When the steps
    stop contracting, the caller falls back to the hybrid method. Returns (z, Jacobian, success,
    the evaluation of the balance at z).
    """
    z, jac = start, jacobian.copy()
    evaluation = _balance(p, z)
    residual = evaluation[0]
    norm = float(np.max(np.abs(residual)))
    for _ in range(_WARM_STEPS):
        if norm < _TOLERANCE:
            return z, jac, True, evaluation
        step = -np.linalg.solve(jac, residual)
        z = z + step
        evaluation = _balance(p, z)
        new_residual = evaluation[0]
        new_norm = float(np.max(np.abs(new_residual)))
        if not new_norm < 0.9 * norm:
            return z, jac, False, evaluation  # not contracting: the Jacobian is too far off
        change = new_residual - residual
        jac += np.outer(change - jac @ step, step) / (step @ step)  # Broyden's rank-one update
        residual, norm = new_residual, new_norm
    return z, jac, norm < _TOLERANCE, evaluation


def _initial_guess(p: _Problem) -> np.ndarray:
    """Unknowns of a skid turn on flat ground: each instantaneous centre about L/5 outboard."""
    vehicle = p.vehicle
    kappa, half_gauge = abs(p.curvature), vehicle.track_gauge / 2.0
    offset = vehicle.contact_length / 5.0
    base = 1e-3  # a little driving slip against the compaction resistance
    outer = base + offset * kappa / (1 + kappa * half_gauge)
    inner = base - offset * kappa / (1 - kappa * half_gauge)
    left, right = (inner, outer) if p.curvature >= 0 else (outer, inner)
    return np.array([-math.log(1 - left), -math.log(1 - right), 0.0])


def _tipping(p: _Problem, beta: float) -> bool:
    """A track, or one end of the tracks, lifts off the ground."""
    vehicle = p.vehicle
    loads = _normal_loads(vehicle, p.slope, p.heading, p.speed, p.curvature, beta)
    y0 = _longitudinal_offset(vehicle, p.slope, p.heading, p.speed, p.curvature, beta)
    return min(loads) <= 0 or abs(y0) >= 0.499 * vehicle.contact_length


def _unphysical(p: _Problem, z: np.ndarray) -> str:
    """Why a root is not the physical one ('' when it is).

    A skid turn keeps its turning centre on the contact patch. At large radii and in straight
    driving across a slope the turning centre lies far away by nature, and the vehicle crabs
    with a small side slip instead; beyond MAX_SIDE_SLIP it is sliding down the slope.
    """
    if _tipping(p, z[2]):
        return "the vehicle tips: a track or an end of the tracks lifts off"
    omega, beta = p.yaw_rate, z[2]
    d = p.speed * math.sin(beta) / omega if omega != 0 else math.copysign(math.inf, beta)
    if abs(d) > p.vehicle.contact_length / 2 and abs(beta) > MAX_SIDE_SLIP:
        return (
            f"the turning centre runs off the contact patch (d = {d:+.2f} m) with a side slip of "
            f"{math.degrees(beta):+.1f}°: the vehicle slides sideways"
        )
    if omega != 0:
        # skid steering: the outer sprocket turns faster than the inner one
        speeds = _sprocket_speeds(p, z)
        outer, inner = (speeds[1], speeds[0]) if p.curvature > 0 else (speeds[0], speeds[1])
        if outer <= inner:
            return "the outer track does not run faster than the inner one"
    return ""


def _sprocket_speeds(p: _Problem, z) -> tuple[float, float]:
    v, omega, beta = p.speed, p.yaw_rate, z[2]
    half_gauge = p.vehicle.track_gauge / 2.0
    r = p.vehicle.sprocket_radius
    vy = v * math.cos(beta)
    return (
        (vy - omega * half_gauge) * math.exp(z[0]) / r,
        (vy + omega * half_gauge) * math.exp(z[1]) / r,
    )


def _continuation(p: _Problem, start: np.ndarray, steps: int):
    """Walk slope and curvature up from straight driving on flat ground, warm-starting each step."""
    z, success = start, False
    for fraction in np.linspace(1.0 / steps, 1.0, steps):
        step = _Problem(
            p.vehicle,
            p.soil,
            p.slope * fraction,
            p.heading,
            p.speed,
            p.curvature * fraction,
            p.friction,
        )
        z, success = _solve_from(step, z)
        if not success:
            break
    return z, success


def solve_steady_turn(
    vehicle: VehicleParams,
    soil: SoilParams,
    *,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    initial: SteadyTurn | tuple[float, float, float] | None = None,
    friction: str = "element",
) -> SteadyTurn:
    """Solve the steady-turn balance (Eq. 30) for slips, side slip and the forces on each track.

    slope, heading in rad; speed of the centre of mass in m/s (> 0); curvature in 1/m
    (+ = left, 0 = straight). ``initial`` warm-starts from a previous result (or its
    ``unknowns``). ``friction="element"`` (default) gives each contact element the friction of
    Eq. 28 at its own slip (sliding speed over belt speed); ``"track"`` uses the track's slip
    ratio for the whole track, as printed — it cannot hold a side slope (see docs/equations.md).
    Returns ``converged=False`` with the reason when no physical steady state is found.
    """
    _validate(vehicle, soil, slope, heading, speed, curvature, friction)
    p = _Problem(
        vehicle, soil, float(slope), float(heading), float(speed), float(curvature), friction
    )
    if initial is not None:
        start = np.asarray(initial.unknowns if isinstance(initial, SteadyTurn) else initial, float)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"initial: must be a SteadyTurn or 3 finite unknowns, got {initial!r}")
        jacobian = getattr(initial, "jacobian", None)
        if jacobian is not None:
            z, jacobian, success, evaluation = _broyden_from(p, start, jacobian)
            if success and not _unphysical(p, z):
                return _result(p, z, "", jacobian, evaluation)
        z, success = _solve_from(p, start)
        if success and not _unphysical(p, z):
            return _result(p, z, "")
    guess = _initial_guess(p)
    for steps in (1, 4, 12):  # cold start: direct, then continuation from flat straight driving
        z, success = _solve_from(p, guess) if steps == 1 else _continuation(p, guess, steps)
        reason = _unphysical(p, z) if success else "the solver did not converge"
        if not reason:
            break
    return _result(p, z, reason)


def _result(
    p: _Problem,
    z: np.ndarray,
    reason: str,
    jacobian: np.ndarray | None = None,
    evaluation: tuple | None = None,
) -> SteadyTurn:
    residual, details = evaluation if evaluation is not None else _balance(p, z)
    if jacobian is None:
        jacobian = _jacobian(p, z, residual)
    residual_max = float(np.max(np.abs(residual)))
    if not reason and residual_max > 1e-6:
        reason = f"residual {residual_max:.2e} too large"
    vehicle = p.vehicle
    w_left, w_right, beta = (float(value) for value in z)
    slips = Pair(1 - math.exp(-w_left), 1 - math.exp(-w_right))
    speeds = _sprocket_speeds(p, z)
    omega, v = p.yaw_rate, p.speed
    half_gauge = vehicle.track_gauge / 2.0
    if omega != 0:
        vy = v * math.cos(beta)
        slip_speeds = (
            (vy - omega * half_gauge) * (math.exp(w_left) - 1),
            (vy + omega * half_gauge) * (math.exp(w_right) - 1),
        )
        offsets = Pair(-slip_speeds[0] / omega, slip_speeds[1] / omega)
        d = v * math.sin(beta) / omega
    else:
        offsets = Pair(math.inf, math.inf)
        d = 0.0 if abs(beta) < 1e-12 else math.copysign(math.inf, beta)  # no turning centre
    left, right = details["left"], details["right"]
    thrust = Pair(left[1], right[1])
    return SteadyTurn(
        slope=p.slope,
        heading=p.heading,
        speed=p.speed,
        curvature=p.curvature,
        normal_load=Pair(*(float(load) for load in details["loads"])),
        slip_ratio=slips,
        instant_centre_offset=offsets,
        turn_centre_offset=d,
        side_slip=beta,
        pressure_centre_offset=details["y0"],
        thrust=thrust,
        lateral_force=Pair(left[0], right[0]),
        steering_moment=Pair(left[2], right[2]),
        compaction_resistance=Pair(*details["resist"]),
        air_drag=float(details["drag"]),
        sprocket_torque=Pair(
            thrust.left * vehicle.sprocket_radius, thrust.right * vehicle.sprocket_radius
        ),
        sprocket_speed=Pair(*speeds),
        converged=not reason,
        residual=residual_max,
        reason=reason,
        unknowns=(w_left, w_right, beta),
        jacobian=jacobian,
    )

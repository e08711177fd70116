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

The balance is compiled with numba (``cache=True``) and is the only implementation of Eq. 30:
a warm start (the control loop's case) runs its whole Broyden iteration in one compiled call,
and a cold start hands the same compiled residual and Jacobian to scipy's hybrid method.

One piece, though long: the residual, its Jacobian and the solver that drives them are one
numerical method (Eqs. 13-31); splitting them would put the equations on one side and the
quantities they solve for on the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.optimize import root

from core.pair import Pair
from core.params import G, SoilParams, VehicleParams
from core.terramechanics import (
    compaction_resistance_at,
    friction_coefficient,
    loaded_range,
    pressure_at,
)
from core.validation import finite, in_range, one_of

MAX_SLOPE = math.radians(45.0)
FRICTION_LAWS = ("element", "track")
_NODES_Y, _WEIGHTS_Y = np.polynomial.legendre.leggauss(12)  # per piece, along the track
_NODES_X, _WEIGHTS_X = np.polynomial.legendre.leggauss(4)  # per piece, across the track
# |w| beyond which a track is taken as locked (w -> -inf) or spinning (w -> +inf): a solver
# step out there must not divide by a belt speed of exp(-1000) = 0 or overflow
_W_LIMIT = 30.0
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


@njit(cache=True)
def _lateral_load(mass, slope, heading, speed, curvature, side_slip):
    """Lateral force at the centre of mass, N, positive to the right: centrifugal minus weight."""
    centrifugal = mass * speed**2 * curvature * math.cos(side_slip)
    return centrifugal - mass * G * math.sin(slope) * math.sin(heading)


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
    state = (slope, heading, speed, curvature, side_slip)
    names = ("slope", "heading", "speed", "curvature", "side_slip")
    checked = [finite(name, value) for name, value in zip(names, state, strict=True)]
    geometry = (vehicle.mass, vehicle.cg_height, vehicle.track_gauge)
    left, right = _normal_loads(*geometry, *checked)
    return Pair(left, right)


@njit(cache=True)
def _normal_loads(mass, cg_height, track_gauge, slope, heading, speed, curvature, side_slip):
    half_weight = mass * G * math.cos(slope) / 2.0  # Eq. 19
    lateral = _lateral_load(mass, slope, heading, speed, curvature, side_slip)
    shift = cg_height / track_gauge * lateral
    return half_weight - shift, half_weight + shift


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
    values = (vehicle.cg_height, slope, heading, speed, curvature, side_slip)
    return _longitudinal_offset(*(float(x) for x in values))


@njit(cache=True)
def _longitudinal_offset(cg_height, slope, heading, speed, curvature, side_slip):
    along = G * math.sin(slope) * math.cos(heading) + speed**2 * curvature * math.sin(side_slip)
    return cg_height * along / (G * math.cos(slope))  # Eq. 22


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


# One operating point as the compiled balance reads it (a 0-d record: one cheap argument).
_PROBLEM = np.dtype(
    [
        (name, np.float64)
        for name in (
            "mass",
            "track_gauge",
            "cg_height",
            "contact_length",
            "track_width",
            "air_density",
            "drag_area",
            "k_c",
            "k_phi",
            "n",
            "E1",
            "E2",
            "slope",
            "heading",
            "speed",
            "curvature",
        )
    ]
    + [("per_element", np.bool_)]
)
# Columns of the per-track table of an evaluation (rows: left, right track).
_FX, _FY, _MZ, _LOAD, _RESIST, _BELT, _SLIP = range(7)


class _Problem(NamedTuple):
    """One operating point: the inputs, and the same packed for the compiled balance."""

    vehicle: VehicleParams
    soil: SoilParams
    slope: float
    heading: float
    speed: float
    curvature: float
    friction: str
    packed: np.ndarray  # 0-d record of _PROBLEM

    @property
    def yaw_rate(self) -> float:
        return self.curvature * self.speed


def _problem(vehicle, soil, slope, heading, speed, curvature, friction) -> _Problem:
    values = (
        vehicle.mass,
        vehicle.track_gauge,
        vehicle.cg_height,
        vehicle.contact_length,
        vehicle.track_width,
        vehicle.air_density,
        vehicle.drag_area,
        soil.k_c,
        soil.k_phi,
        soil.n,
        soil.E1,
        soil.E2,
        slope,
        heading,
        speed,
        curvature,
        friction == "element",
    )
    packed = np.array(values, dtype=_PROBLEM)
    return _Problem(vehicle, soil, slope, heading, speed, curvature, friction, packed)


class _Evaluation(NamedTuple):
    """The balance (Eq. 30) evaluated at one set of unknowns."""

    residual: np.ndarray  # scaled: force / m·g, moment / m·g·L
    norm: float  # largest |residual|, NaN if any is NaN
    tracks: np.ndarray  # per track (rows left, right): columns _FX … _SLIP
    y0: float  # m, centre of pressure behind mid-track, kept on the track  # Eq. 22
    drag: float  # N
    tipping: bool  # a track, or one end of the tracks, lifts off the ground


def check_model(vehicle: VehicleParams, soil: SoilParams, friction: str = "element") -> None:
    """ValueError unless the solver can use these: a VehicleParams, a SoilParams and one of
    FRICTION_LAWS (the upper layer checks them once, at its construction)."""
    if not isinstance(vehicle, VehicleParams):
        raise ValueError(f"vehicle: must be a VehicleParams, got {type(vehicle).__name__}")
    if not isinstance(soil, SoilParams):
        raise ValueError(f"soil: must be a SoilParams, got {type(soil).__name__}")
    one_of("friction", friction, FRICTION_LAWS)


def max_model_curvature(vehicle: VehicleParams) -> float:
    """Largest |curvature| (1/m) a driven model asks the solver for: 95 % of the 2/B it accepts
    (a turn radius inside the half-gauge has no steady state), so a steering demand beyond it
    (full lock at a crawl) drives the tightest turn instead of failing."""
    return 0.95 * 2.0 / vehicle.track_gauge


def max_slope(soil: SoilParams) -> float:
    """Steepest slope (rad) the solver takes: 45° or what the soil's peak friction E1 holds."""
    return min(MAX_SLOPE, soil.max_slope)


def _validate(vehicle, soil, slope, heading, speed, curvature, friction) -> None:
    check_model(vehicle, soil, friction)
    finite("heading", heading)
    in_range("speed", speed, 0.0, low_open=True, unit="m/s (forward driving)")
    limit = max_slope(soil)
    if not 0 <= finite("slope", slope) <= limit:
        raise ValueError(
            f"slope: must be within [0, {math.degrees(limit):.1f}°] (45° or the steepest slope "
            f"the soil's peak friction E1 = {soil.E1} can hold), got {math.degrees(slope):.2f}°"
        )
    max_curvature = 2.0 / vehicle.track_gauge
    if abs(finite("curvature", curvature)) >= max_curvature:
        raise ValueError(
            f"curvature: |curvature| must be < 2/track_gauge = {max_curvature:.4f} 1/m (a radius "
            f"outside the vehicle's half-gauge), got {curvature}"
        )


# Fused multiply-adds and reciprocals (not the NaN/inf shortcuts of full fastmath): ~20 % faster,
# results change in the last bits only.
@njit(cache=True, fastmath={"contract", "arcp"})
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


@njit(cache=True)
def _max_abs(values):
    """Largest |value|, NaN if any value is NaN (as np.max(np.abs(values)))."""
    largest = 0.0
    for value in values:
        if np.isnan(value):
            return value
        largest = max(largest, abs(value))
    return largest


@njit(cache=True)
def _evaluate(packed, z):
    """Eq. 30 at the unknowns z = (w_left, w_right, beta): the fields of an _Evaluation."""
    p = packed[()]
    m, v, beta = p.mass, p.speed, z[2]
    omega = p.curvature * v  # yaw rate
    half_gauge, length = p.track_gauge / 2.0, p.contact_length
    loads = _normal_loads(m, p.cg_height, p.track_gauge, p.slope, p.heading, v, p.curvature, beta)
    y0 = _longitudinal_offset(p.cg_height, p.slope, p.heading, v, p.curvature, beta)
    tipping = min(loads) <= 0.0 or abs(y0) >= 0.499 * length
    y0 = min(max(y0, -0.499 * length), 0.499 * length)

    sin_b, cos_b = math.sin(beta), math.cos(beta)
    vx, vy = v * sin_b, v * cos_b
    tracks = np.empty((2, 7))
    for k in range(2):  # left, right
        side_x = half_gauge if k else -half_gauge
        load = max(loads[k], 0.0)
        ground_speed = vy + omega * side_x  # of the track's centreline
        w = min(max(z[k], -_W_LIMIT), _W_LIMIT)
        belt_speed = ground_speed * math.exp(w)  # r·omega_sprocket
        slip_speed = belt_speed - ground_speed
        forces = _patch_integrals(
            side_x,
            load,
            y0,
            vx,
            omega,
            slip_speed,
            belt_speed,
            length,
            p.track_width,
            p.E1,
            p.E2,
            p.per_element,
        )
        resist = compaction_resistance_at(load, length, p.track_width, p.k_c, p.k_phi, p.n)
        row = (forces[0], forces[1], forces[2], load, resist, belt_speed, slip_speed)
        for column in range(7):
            tracks[k, column] = row[column]
    left, right = tracks[0], tracks[1]
    drag = 0.5 * p.air_density * p.drag_area * v * v  # Eq. 30 (½·rho·C_D·A·v²)
    weight = m * G * math.sin(p.slope)

    # Eq. 30 in the body frame; d'Alembert: the centripetal acceleration is Omega × v.
    lateral = left[_FX] + right[_FX] - weight * math.sin(p.heading) - drag * sin_b + m * omega * vy
    longitudinal = (
        left[_FY]
        + right[_FY]
        - left[_RESIST]
        - right[_RESIST]
        - weight * math.cos(p.heading)
        - drag * cos_b
        - m * omega * vx
    )
    yaw = left[_MZ] + right[_MZ] + half_gauge * (left[_RESIST] - right[_RESIST])
    scale = m * G
    residual = np.array([lateral / scale, longitudinal / scale, yaw / (scale * length)])
    return residual, _max_abs(residual), tracks, y0, drag, tipping


@njit(cache=True)
def _jacobian(packed, z, base):
    """Forward-difference Jacobian of the scaled residual; ``base`` is the residual at z."""
    jacobian = np.empty((3, 3))
    for k in range(3):
        shifted = z.copy()
        shifted[k] += _FD_STEP
        column = _evaluate(packed, shifted)[0]
        for i in range(3):
            jacobian[i, k] = (column[i] - base[i]) / _FD_STEP
    return jacobian


# The warm start's small linear algebra is written out: numba's np.linalg and array expressions
# would add seconds to the first (uncached) compile for 3×3 systems.
@njit(cache=True)
def _newton_step(jacobian, residual):
    """s solving J·s = −r by Gaussian elimination with partial pivoting (LAPACK's gesv
    algorithm); (s, False) when J is singular."""
    a, b, n = jacobian.copy(), -residual, residual.size
    for col in range(n):
        pivot = col
        for row in range(col + 1, n):
            if abs(a[row, col]) > abs(a[pivot, col]):
                pivot = row
        if a[pivot, col] == 0.0 or not np.isfinite(a[pivot, col]):
            return b, False
        if pivot != col:
            for j in range(n):
                a[col, j], a[pivot, j] = a[pivot, j], a[col, j]
            b[col], b[pivot] = b[pivot], b[col]
        for row in range(col + 1, n):
            factor = a[row, col] / a[col, col]
            for j in range(col, n):
                a[row, j] -= factor * a[col, j]
            b[row] -= factor * b[col]
    for row in range(n - 1, -1, -1):
        for j in range(row + 1, n):
            b[row] -= a[row, j] * b[j]
        b[row] /= a[row, row]
    return b, True


@njit(cache=True)
def _broyden_update(jacobian, step, change):
    """Broyden's rank-one update in place: J += (Δr − J·s)·sᵀ / (sᵀ·s)."""
    n = step.size
    length2 = 0.0
    for j in range(n):
        length2 += step[j] * step[j]
    for i in range(n):
        miss = change[i]
        for j in range(n):
            miss -= jacobian[i, j] * step[j]
        for j in range(n):
            jacobian[i, j] += miss * step[j] / length2


@njit(cache=True)
def _broyden(packed, start, jacobian):
    """Broyden's method from the previous operating point's Jacobian (the loop's warm start).

    Neighbouring operating points share nearly the same Jacobian, so each step costs one
    residual and the rank-one update keeps the Jacobian current along the run. When the steps
    stop contracting, the caller falls back to the hybrid method. Returns (z, Jacobian, success,
    then the fields of the _Evaluation at z).
    """
    z, jac = start.copy(), jacobian.copy()
    evaluation = _evaluate(packed, z)
    residual, norm = evaluation[0], evaluation[1]
    for _ in range(_WARM_STEPS):
        if norm < _TOLERANCE:
            return (z, jac, True) + evaluation
        step, regular = _newton_step(jac, residual)
        if not regular:
            return (z, jac, False) + evaluation
        z = z + step
        evaluation = _evaluate(packed, z)
        new_residual, new_norm = evaluation[0], evaluation[1]
        if not new_norm < 0.9 * norm:
            return (z, jac, False) + evaluation  # not contracting: the Jacobian is too far off
        _broyden_update(jac, step, new_residual - residual)
        residual, norm = new_residual, new_norm
    return (z, jac, norm < _TOLERANCE) + evaluation


def _evaluation(p: _Problem, z: np.ndarray) -> _Evaluation:
    return _Evaluation(*_evaluate(p.packed, z))


def _solve_from(p: _Problem, start: np.ndarray) -> tuple[np.ndarray, bool]:
    """MINPACK's hybrid Powell method (scipy) from a starting point: (unknowns, success)."""

    def fun(z):
        return _evaluate(p.packed, z)[0]

    def jac(z):
        return _jacobian(p.packed, z, fun(z))

    sol = root(fun, start, jac=jac, method="hybr", options={"xtol": 1e-10})
    return sol.x, bool(sol.success)


def _broyden_from(
    p: _Problem, start: np.ndarray, jacobian: np.ndarray
) -> tuple[np.ndarray, np.ndarray, bool, _Evaluation]:
    """``_broyden``: (z, Jacobian, success, the evaluation at z)."""
    z, jacobian, success, *evaluation = _broyden(p.packed, start, jacobian)
    return z, jacobian, success, _Evaluation(*evaluation)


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


def _turn_centre_offset(p: _Problem, beta: float) -> float:
    """d = v·sin(beta)/Omega, m ahead of the centre of mass (infinite when driving straight)."""
    omega = p.yaw_rate
    return p.speed * math.sin(beta) / omega if omega != 0 else math.copysign(math.inf, beta)


def _unphysical(p: _Problem, z: np.ndarray, evaluation: _Evaluation) -> str:
    """Why a root is not the physical one ('' when it is).

    A skid turn keeps its turning centre on the contact patch. At large radii and in straight
    driving across a slope the turning centre lies far away by nature, and the vehicle crabs
    with a small side slip instead; beyond MAX_SIDE_SLIP it is sliding down the slope.
    """
    if evaluation.tipping:
        return "the vehicle tips: a track or an end of the tracks lifts off"
    beta = float(z[2])
    d = _turn_centre_offset(p, beta)
    if abs(d) > p.vehicle.contact_length / 2 and abs(beta) > MAX_SIDE_SLIP:
        return (
            f"the turning centre runs off the contact patch (d = {d:+.2f} m) with a side slip of "
            f"{math.degrees(beta):+.1f}°: the vehicle slides sideways"
        )
    if p.yaw_rate != 0:
        # skid steering: the outer track's belt (and sprocket) runs faster than the inner one's
        left, right = evaluation.tracks[0, _BELT], evaluation.tracks[1, _BELT]
        outer, inner = (right, left) if p.curvature > 0 else (left, right)
        if outer <= inner:
            return "the outer track does not run faster than the inner one"
    return ""


def _continuation(p: _Problem, start: np.ndarray, steps: int):
    """Walk slope and curvature up from straight driving on flat ground, warm-starting each step."""
    z, success = start, False
    for fraction in np.linspace(1.0 / steps, 1.0, steps):
        step = _problem(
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
    state = (float(slope), float(heading), float(speed), float(curvature))
    return solve_checked(vehicle, soil, *state, initial, friction)


def solve_checked(
    vehicle: VehicleParams,
    soil: SoilParams,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    initial: SteadyTurn | tuple[float, float, float] | None = None,
    friction: str = "element",
) -> SteadyTurn:
    """``solve_steady_turn`` without its input checks, for a caller that made them once (the
    upper layer: ``check_model`` at construction, the terrain and the state every step). Floats
    only; inputs outside ``solve_steady_turn``'s ranges give garbage or no convergence."""
    p = _problem(vehicle, soil, slope, heading, speed, curvature, friction)
    if initial is not None:
        start = np.array(initial.unknowns if isinstance(initial, SteadyTurn) else initial, float)
        if start.shape != (3,) or not math.isfinite(_max_abs(start)):
            raise ValueError(f"initial: must be a SteadyTurn or 3 finite unknowns, got {initial!r}")
        jacobian = getattr(initial, "jacobian", None)
        if jacobian is not None and np.shape(jacobian) == (3, 3):
            jacobian = np.ascontiguousarray(jacobian, dtype=float)
            z, jacobian, success, evaluation = _broyden_from(p, start, jacobian)
            if success and not _unphysical(p, z, evaluation):
                return _result(p, z, "", evaluation, jacobian)
        z, success = _solve_from(p, start)
        if success:
            evaluation = _evaluation(p, z)
            if not _unphysical(p, z, evaluation):
                return _result(p, z, "", evaluation)
    guess = _initial_guess(p)
    for steps in (1, 4, 12):  # cold start: direct, then continuation from flat straight driving
        z, success = _solve_from(p, guess) if steps == 1 else _continuation(p, guess, steps)
        evaluation = _evaluation(p, z)
        reason = _unphysical(p, z, evaluation) if success else "the solver did not converge"
        if not reason:
            break
    return _result(p, z, reason, evaluation)


class WarmTurn(NamedTuple):
    """What a warm-started steady turn gives a driver: the numbers of its SteadyTurn."""

    sprocket_torque: Pair  # N·m, as SteadyTurn.sprocket_torque
    sprocket_speed: Pair  # rad/s, as SteadyTurn.sprocket_speed
    unknowns: np.ndarray  # (w_left, w_right, beta): pass on to the next solve_warm
    jacobian: np.ndarray  # of the residual, for the next warm start


def solve_warm(
    vehicle: VehicleParams,
    soil: SoilParams,
    *,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    unknowns: np.ndarray,
    jacobian: np.ndarray,
    friction: str = "element",
) -> WarmTurn | None:
    """``solve_steady_turn``'s warm start alone, numbers only (a driver's hot path: no
    SteadyTurn built). From ``unknowns`` and ``jacobian`` of a converged solve (a WarmTurn's,
    or a SteadyTurn's as float arrays, shapes (3,) and (3, 3)); the same numbers as
    ``solve_steady_turn(..., initial=that)``. None when the warm start does not reach the
    physical root: ``solve_steady_turn`` with ``initial=tuple(unknowns)`` then goes on as it
    would have (from the same start, without the Jacobian)."""
    _validate(vehicle, soil, slope, heading, speed, curvature, friction)
    p = _problem(vehicle, soil, float(slope), float(heading), float(speed), float(curvature),
                 friction)  # fmt: skip
    z, jacobian, success, *fields = _broyden(p.packed, unknowns, jacobian)
    if not success:
        return None
    evaluation = _Evaluation(*fields)
    if _unphysical(p, z, evaluation):
        return None
    left, right = evaluation.tracks.tolist()
    r = p.vehicle.sprocket_radius
    torque = Pair(left[_FY] * r, right[_FY] * r)
    return WarmTurn(torque, Pair(left[_BELT] / r, right[_BELT] / r), z, jacobian)


def _result(
    p: _Problem,
    z: np.ndarray,
    reason: str,
    evaluation: _Evaluation,
    jacobian: np.ndarray | None = None,
) -> SteadyTurn:
    if jacobian is None:
        jacobian = _jacobian(p.packed, z, evaluation.residual)
    residual_max = evaluation.norm
    if not reason and residual_max > 1e-6:
        reason = f"residual {residual_max:.2e} too large"
    w_left, w_right, beta = z.tolist()
    left, right = evaluation.tracks.tolist()
    slips = (1 - math.exp(-min(max(w, -_W_LIMIT), _W_LIMIT)) for w in (w_left, w_right))
    r, omega = p.vehicle.sprocket_radius, p.yaw_rate
    if omega != 0:
        offsets = Pair(-left[_SLIP] / omega, right[_SLIP] / omega)
        d = _turn_centre_offset(p, beta)
    else:
        offsets = Pair(math.inf, math.inf)
        d = 0.0 if abs(beta) < 1e-12 else math.copysign(math.inf, beta)  # no turning centre
    return SteadyTurn(
        slope=p.slope,
        heading=p.heading,
        speed=p.speed,
        curvature=p.curvature,
        normal_load=Pair(left[_LOAD], right[_LOAD]),
        slip_ratio=Pair(*slips),  # Eq. 15, w = −ln(1 − δ)
        instant_centre_offset=offsets,
        turn_centre_offset=d,
        side_slip=beta,
        pressure_centre_offset=evaluation.y0,
        thrust=Pair(left[_FY], right[_FY]),
        lateral_force=Pair(left[_FX], right[_FX]),
        steering_moment=Pair(left[_MZ], right[_MZ]),
        compaction_resistance=Pair(left[_RESIST], right[_RESIST]),
        air_drag=evaluation.drag,
        sprocket_torque=Pair(left[_FY] * r, right[_FY] * r),
        sprocket_speed=Pair(left[_BELT] / r, right[_BELT] / r),
        converged=not reason,
        residual=residual_max,
        reason=reason,
        unknowns=(w_left, w_right, beta),
        jacobian=jacobian,
    )

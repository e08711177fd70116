"""Independent reference of the steady-turn balance (Eq. 30), for checking core.road_load.

Written again from the physics, sharing only the parameter classes with core: adaptive
``scipy.integrate.dblquad`` for the contact integrals (Eq. 29) instead of fixed-order
Gauss–Legendre, ``scipy.optimize.fsolve`` instead of core's hybrid/Newton solver, and its own
pressure shape, sinkage-based compaction resistance and friction law. A slip in one of core's
formulas shows up as a torque difference here. Slow (0.1–1.5 s per solve): a yardstick.

Same body frame and signs as core.road_load: origin at the middle of the ground contact, X to
the right, Y forward; left track at X = −B/2, right at +B/2; yaw rate Omega = curvature·speed
(+ = left turn); heading 0 faces uphill and grows counter-clockwise. Same unknowns
z = (w_left, w_right, beta): the belt speed r·omega_i = V_i·exp(w_i), V_i the ground speed of
the track's centreline, so the slip ratio is delta_i = 1 − exp(−w_i) (Eq. 15), and beta is the
angle of the centre of mass's velocity to the right of the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import dblquad
from scipy.optimize import fsolve

from core.params import G, SoilParams, VehicleParams

QUAD_TOLERANCE = 1e-9  # relative, and absolute on the natural scale of each integral
SOLVE_TOLERANCE = 1e-8  # largest scaled residual (force / m·g, moment / m·g·L) accepted
_JACOBIAN_STEP = 1e-6  # central differences: far above the quadrature noise (~1e-9)


@dataclass(frozen=True)
class _Point:
    """An operating point: the vehicle, the soil and the state of Eq. 30."""

    vehicle: VehicleParams
    soil: SoilParams
    slope: float
    heading: float
    speed: float
    curvature: float
    per_element: bool


def _support(p: _Point, beta: float) -> tuple[float, float, float]:
    """(F_left, F_right, y0): normal loads (Eq. 19) and pressure-centre offset (Eqs. 21–22).

    The in-plane loads at the centre of mass, height h_c: the weight's components and the
    d'Alembert force −m·(Omega × v). Moments about the track contacts give the load transfer;
    y0 > 0 puts the centre of pressure behind mid-track (h_c kept in both terms of Eq. 22).
    """
    vehicle = p.vehicle
    m, h = vehicle.mass, vehicle.cg_height
    omega = p.curvature * p.speed
    vx, vy = p.speed * math.sin(beta), p.speed * math.cos(beta)
    pull_right = -m * G * math.sin(p.slope) * math.sin(p.heading) + m * omega * vy
    pull_forward = -m * G * math.sin(p.slope) * math.cos(p.heading) - m * omega * vx
    pressing = m * G * math.cos(p.slope)
    # a force to the right, h_c above ground, unloads the left track by h_c/B per newton
    left = pressing / 2 - h / vehicle.track_gauge * pull_right  # Eq. 19
    right = pressing / 2 + h / vehicle.track_gauge * pull_right
    y0 = -h * pull_forward / pressing  # Eq. 22
    return left, right, y0


def _pressure(y: float, load: float, y0: float, length: float, width: float) -> float:
    """Pressure at Y under a track carrying ``load`` with its centre of pressure at −y0, Pa.

    Linear along the track with resultant ``load`` at Y = −y0 (Eqs. 25–26) while both ends stay
    loaded (|y0| ≤ L/6); beyond, the unloaded end lifts and the load spreads as a triangle
    from the loaded end over three times the distance from that end to the centre.
    """
    half = length / 2
    centre = -y0
    if abs(centre) <= length / 6:
        # q = q_a + slope·Y with ∫q = F/b and ∫Y·q = −y0·F/b over [−L/2, L/2]
        gradient = 12 * load * centre / (width * length**3)
        return load / (width * length) + gradient * y
    end = half if centre > 0 else -half  # the loaded end
    span = 3 * abs(end - centre)
    distance = abs(y - end)
    if distance >= span:
        return 0.0
    return 2 * load / (width * span) * (1 - distance / span)


def _loaded_interval(y0: float, length: float) -> tuple[float, float]:
    half = length / 2
    if abs(y0) <= length / 6:
        return -half, half
    span = 3 * (half - abs(y0))
    return (-half, -half + span) if y0 > 0 else (half - span, half)


def _friction(slip: float, E1: float, E2: float) -> float:
    """mu = E1·(1 − exp(−E2·|slip|)), the same law in every direction (Eq. 28)."""
    return E1 * -math.expm1(-E2 * abs(slip))


def _cuts(low: float, high: float, at: float) -> list[tuple[float, float]]:
    """[low, high] split at ``at`` when it lies strictly inside."""
    if low < at < high:
        return [(low, at), (at, high)]
    return [(low, high)]


def _track_forces(
    p: _Point, centre_x: float, load: float, y0: float, belt_speed: float, beta: float
) -> tuple[float, float, float]:
    """Ground's (F_x, F_y, M_z about the centre of mass) on one track (Eqs. 27, 29).

    The belt element at (X, Y) slides over the ground at (v_x − Omega·Y, v_y + Omega·X − r·w):
    hull velocity at that point minus the belt speed; friction mu·q opposes it. The sliding
    speed vanishes at one point, where the direction of friction turns round: the contact
    patch is cut along its lines X = instantaneous centre, Y = turning centre, so that the
    point sits at a corner of the adaptive sub-domains.
    """
    vehicle, soil = p.vehicle, p.soil
    length, width = vehicle.contact_length, vehicle.track_width
    omega = p.curvature * p.speed
    vx, vy = p.speed * math.sin(beta), p.speed * math.cos(beta)
    track_slip = 1 - (vy + omega * centre_x) / belt_speed  # Eq. 15

    def traction(y: float, x: float) -> tuple[float, float, float]:
        slide_x = vx - omega * y
        slide_y = vy + omega * x - belt_speed
        slide = math.hypot(slide_x, slide_y)
        if slide == 0.0:
            return 0.0, 0.0, 0.0
        slip = slide / belt_speed if p.per_element else track_slip
        mu_q = _friction(slip, soil.E1, soil.E2) * _pressure(y, load, y0, length, width)
        fx, fy = -mu_q * slide_x / slide, -mu_q * slide_y / slide
        return fx, fy, x * fy - y * fx

    rear, front = _loaded_interval(y0, length)
    left_edge, right_edge = centre_x - width / 2, centre_x + width / 2
    x_cut = (belt_speed - vy) / omega if omega else math.nan  # sliding_y = 0
    y_cut = vx / omega if omega else math.nan  # sliding_x = 0
    scales = (load, load, load * length)
    totals = [0.0, 0.0, 0.0]
    for x_lo, x_hi in _cuts(left_edge, right_edge, x_cut):
        for y_lo, y_hi in _cuts(rear, front, y_cut):
            for k in range(3):
                value, _ = dblquad(
                    lambda y, x, k=k: traction(y, x)[k],
                    x_lo,
                    x_hi,
                    y_lo,
                    y_hi,
                    epsabs=QUAD_TOLERANCE * scales[k],
                    epsrel=QUAD_TOLERANCE,
                )
                totals[k] += value
    return totals[0], totals[1], totals[2]


def _compaction_resistance(load: float, vehicle: VehicleParams, soil: SoilParams) -> float:
    """Work of pressing a rut per metre travelled, Bekker's sinkage law (Eq. 31, Wong's form).

    Sinkage z0 under the mean pressure p = W/(b·l) with p = (k_c/b + k_phi)·z^n; the
    resistance is b·∫0^z0 (k_c/b + k_phi)·z^n dz.
    """
    width = vehicle.track_width
    modulus = soil.k_c / width + soil.k_phi
    sinkage = (load / (width * vehicle.contact_length) / modulus) ** (1 / soil.n)
    return width * modulus * sinkage ** (soil.n + 1) / (soil.n + 1)


def _forces(p: _Point, z: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """Scaled residuals of Eq. 30 at z = (w_left, w_right, beta), and the two tracks' F_y."""
    w_left, w_right, beta = (float(value) for value in z)
    vehicle = p.vehicle
    m, half_gauge, length = vehicle.mass, vehicle.track_gauge / 2, vehicle.contact_length
    load_left, load_right, y0 = _support(p, beta)
    if min(load_left, load_right) <= 0 or abs(y0) >= length / 2:
        raise ValueError(
            f"state: beta = {beta:.4f} rad tips the vehicle (loads {load_left:.0f}, "
            f"{load_right:.0f} N, y0 = {y0:.3f} m, limit |y0| < L/2 = {length / 2} m)"
        )
    omega = p.curvature * p.speed
    vx, vy = p.speed * math.sin(beta), p.speed * math.cos(beta)
    tracks = []
    for centre_x, load, w in ((-half_gauge, load_left, w_left), (half_gauge, load_right, w_right)):
        belt_speed = (vy + omega * centre_x) * math.exp(w)
        tracks.append(_track_forces(p, centre_x, load, y0, belt_speed, beta))
    resistances = [
        _compaction_resistance(load, vehicle, p.soil) for load in (load_left, load_right)
    ]
    drag = 0.5 * vehicle.air_density * vehicle.drag_area * p.speed**2
    weight = m * G * math.sin(p.slope)

    # Eq. 30, steady (no acceleration), with the d'Alembert force −m·(Omega × v) at the CG;
    # compaction resistance acts backwards on each track's centreline, drag against v.
    sum_x = (
        tracks[0][0]
        + tracks[1][0]
        - weight * math.sin(p.heading)
        - drag * math.sin(beta)
        + m * omega * vy
    )
    sum_y = (
        tracks[0][1]
        + tracks[1][1]
        - sum(resistances)
        - weight * math.cos(p.heading)
        - drag * math.cos(beta)
        - m * omega * vx
    )
    sum_m = tracks[0][2] + tracks[1][2] + half_gauge * (resistances[0] - resistances[1])
    residual = np.array([sum_x, sum_y, sum_m / length]) / (m * G)
    return residual, (tracks[0][1], tracks[1][1])


def _jacobian(p: _Point, z: np.ndarray) -> np.ndarray:
    columns = []
    for step in np.eye(3) * _JACOBIAN_STEP:
        ahead, behind = _forces(p, z + step)[0], _forces(p, z - step)[0]
        columns.append((ahead - behind) / (2 * _JACOBIAN_STEP))
    return np.column_stack(columns)


def reference_solve(
    vehicle: VehicleParams,
    soil: SoilParams,
    slope: float,
    heading: float,
    speed: float,
    curvature: float,
    initial: tuple[float, float, float],
    *,
    friction: str = "element",
) -> tuple[tuple[float, float, float], float, float]:
    """Solve Eq. 30 with adaptive quadrature and fsolve from ``initial`` (core's unknowns).

    Returns ((w_left, w_right, beta), sprocket torque left, right in N·m); the torque is the
    ground's longitudinal force on the track times the sprocket radius, as in core. Raises
    RuntimeError when fsolve does not converge.
    """
    if friction not in ("element", "track"):
        raise ValueError(f"friction: must be 'element' or 'track', got {friction!r}")
    if speed <= 0:
        raise ValueError(f"speed: must be > 0 m/s, got {speed}")
    start = np.asarray(initial, dtype=float)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"initial: must be 3 finite unknowns, got {initial!r}")
    p = _Point(vehicle, soil, slope, heading, speed, curvature, friction == "element")
    z, _, _, message = fsolve(
        lambda u: _forces(p, u)[0],
        start,
        fprime=lambda u: _jacobian(p, u),
        xtol=1e-12,
        full_output=True,
    )
    residual, (thrust_left, thrust_right) = _forces(p, z)
    worst = float(np.max(np.abs(residual)))
    if worst > SOLVE_TOLERANCE:
        raise RuntimeError(f"reference: fsolve did not converge (residual {worst:.1e}): {message}")
    r = vehicle.sprocket_radius
    return (float(z[0]), float(z[1]), float(z[2])), thrust_left * r, thrust_right * r

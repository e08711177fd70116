"""Equivalent inertia per side: the whole vehicle's inertia split between the sprockets (paper §4).

Side 1 of the paper is ``left``, side 2 is ``right``. The paper's four cases (§4.1-4.4: steady or
unsteady, equal or unequal load) are one model here: Eq. 45 with the load-shared masses of
Eq. 42 covers them all (with m_1 = m_2 = m/2 it is Eq. 38), so the case is only a label for the
state, not a separate code path.

How a state becomes two inertias:

1. Load-shared masses, Eq. 42: m_i = m·F_n,i / (F_n,l + F_n,r).
2. Adhesion limit (note after Eq. 38): |F_y,i| <= φ_i·F_n,i, sign kept (drive and brake alike).
3. Side accelerations, Eqs. 36-37 with signed curvature κ (left turn → left inner):
   a_l = (1 − κB/2)·a, a_r = (1 + κB/2)·a.
4. Transfer force, Eq. 45: F_drag = ½[(F_y,l − F_y,r) − (F_r,l − F_r,r)
   − (m_l − m_r)·g·sinγ·cosθ − (m_l·a_l − m_r·a_r)]. It acts as in Eq. 44: −F_drag on the
   left half, +F_drag on the right half, so F_drag > 0 means the left half pushes the right half
   forward ("from left to right").
5. Drag mass, Eq. 47 made regular: m_drag = F_drag·a / (a² + a_s²), clamped to [−m_l, m_r].
   Eq. 47 (F_drag/a) is singular in steady state; with the scale a_s = ``DRAG_ACCEL_SCALE`` it
   is F_drag/a within 10 % for |a| >= 3·a_s, goes smoothly to 0 as a → 0 (no jump when a changes
   sign) and stays below |F_drag|/(2·a_s) in magnitude. The clamp keeps both effective masses
   m_l + m_drag and m_r − m_drag in [0, m] (a side cannot carry more than the whole vehicle or
   less than nothing). The part of
   F_drag not carried as inertia, ``residual_transfer_force`` = F_drag − m_drag·a, must be
   applied as a force (−left, +right) by the caller; inertia part + force part = F_drag, so the
   split between them does not change Eq. 44.
6. Energy equivalence, Eqs. 41/43/48: J_equ,i·ω_i² = twice the kinetic energy side i carries:
   (m_eff,i/m)·(m·v² + J_z·Ω²) + m_track·(r·ω_i)² + J_rot·ω_i², Ω = κ·v.
   The hull's translation and yaw (the tracks' mass included in m and J_z) are shared in
   proportion to the effective masses; 2E_track,i = m_track·(rω_i)² is the belt's motion
   relative to the hull; 2E_other,i = J_rot·ω_i² the sprocket, idler and road wheels referred to
   the sprocket. Summed over both sides this is the whole vehicle's 2E, whatever the split.
   Slip enters through v/ω_i ≠ r. Standing still (|r·ω_i| < ``STANDSTILL_SPEED``), v²/ω_i² is
   replaced by r²·(v² + v_0² − u_i²)/v_0² (u_i = r·ω_i), which joins the exact ratio
   continuously at |u_i| = v_0 and is r² (the no-slip ratio) at rest and whenever v = u_i.

Departures from the print:

- Eq. 35 writes m·g·sinγ for each half; each half carries its own share, m_i·g·sinγ·cosθ as in
  Eq. 44 (with m_i = m/2 in the equal-load case).
- Eq. 38 (and with it Eq. 40) prints −(ΣF_y − ΣF_r − m·g·sinγ)·B/(4R). Subtracting the two lines
  of Eq. 35 with Eqs. 36-37 gives +m·a·B/(4R), which is also what Eq. 45 reduces to with
  m_1 = m_2 = m/2: the inner half needs less force to follow, so its surplus goes to the outer
  half. Eq. 45 is implemented; Eq. 38 is only its equal-load special case.
- The acceleration a is an input (measured or from the model), not eliminated through Eq. 33;
  Eq. 45 uses only the difference of the two Eq. 44 lines, so it holds however a was obtained.

Thresholds (module constants, all decisions of this module, not paper values) are documented
where they are defined.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from core.pair import Pair
from core.params import G, VehicleParams
from core.validation import finite, in_range

# Loads are "equal" when they differ by at most 1 % of their sum: below that the split differs
# from ½ by under 0.5 %, less than the normal-load model's own accuracy.
EQUAL_LOAD_TOLERANCE = 0.01
# "Steady" = no inertia is transferred: no adhesion limit active and |m_drag| <= 0.5 % of m.
STEADY_MASS_TOLERANCE = 0.005
# m/s²: below about this acceleration (≈ 0.02 g, the noise floor of an acceleration taken from
# sprocket speeds) the sign of a is not trustworthy, so F_drag stays a force rather than a mass.
DRAG_ACCEL_SCALE = 0.2
# m/s of belt speed r·ω below which a sprocket counts as standing still (see step 6).
STANDSTILL_SPEED = 0.05

CASES = ("steady-equal", "unsteady-equal", "steady-unequal", "unsteady-unequal")
_NOT_LIMITED = Pair(False, False)


@dataclass(frozen=True)
class InertiaSplit:
    """The equivalent inertia each sprocket must simulate, and how it came about.

    left, right: J_equ per side in kg·m² at the sprocket (Eqs. 41/43/48).
    transfer_force: F_drag in N (Eq. 45). Positive "from left to right": the hull takes F_drag
        off the left half (Eq. 44, −F_drag on side 1) and hands it to the right half (+F_drag).
    case: one of CASES.
    mass: effective masses (m_l + m_drag, m_r − m_drag) in kg, each in [0, m], sum m.
    limited: per side, True when the adhesion limit |F_y| <= φ·F_n cut the thrust.
    load_mass: m_i of Eq. 42 in kg.
    drag_mass: m_drag in kg (regular form of Eqs. 40/47, see the module docstring).
    residual_transfer_force: F_drag − m_drag·a in N, the part of the transfer not carried as
        inertia; the caller applies it as a force, −left, +right.
    side_acceleration: (a_l, a_r) in m/s² (Eqs. 36-37).
    thrust: the thrust used, after the adhesion limit, in N.
    """

    left: float
    right: float
    transfer_force: float
    case: str
    mass: Pair
    limited: Pair
    load_mass: Pair
    drag_mass: float
    residual_transfer_force: float
    side_acceleration: Pair
    thrust: Pair

    @property
    def inertia(self) -> Pair:
        """(J_left, J_right) in kg·m²."""
        return Pair(self.left, self.right)

    @property
    def steady(self) -> bool:
        return self.case.startswith("steady")

    @property
    def equal_load(self) -> bool:
        return self.case.endswith("-equal")


def _pair(name: str, value: Sequence[float]) -> Pair:
    try:
        left, right = value
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a (left, right) pair, got {value!r}") from None
    return Pair(finite(f"{name}.left", left), finite(f"{name}.right", right))


def _non_negative_pair(name: str, value: Sequence[float]) -> Pair:
    left, right = _pair(name, value)
    return Pair(in_range(f"{name}.left", left, 0.0), in_range(f"{name}.right", right, 0.0))


def _load_masses(mass: float, normal_load: Pair) -> Pair:
    total = normal_load.left + normal_load.right
    return Pair(mass * normal_load.left / total, mass * normal_load.right / total)  # Eq. 42


def _limited_thrust(thrust: Pair, normal_load: Pair, adhesion: Pair | None) -> tuple[Pair, Pair]:
    if adhesion is None:
        return thrust, _NOT_LIMITED
    used, limited = [], []
    for demand, load, phi in zip(thrust, normal_load, adhesion, strict=True):
        grip = phi * load  # F_φ,i = φ_i·F_n,i
        limited.append(abs(demand) > grip)
        used.append(math.copysign(min(abs(demand), grip), demand))  # F_y = min(F_y, F_φ)
    return Pair(*used), Pair(*limited)


def _side_accelerations(acceleration: float, curvature: float, gauge: float) -> Pair:
    half_turn = curvature * gauge / 2.0
    return Pair((1.0 - half_turn) * acceleration, (1.0 + half_turn) * acceleration)  # Eqs. 36-37


def _transfer_force(
    thrust: Pair, resistance: Pair, masses: Pair, accel: Pair, grade: float
) -> float:
    # Eq. 45; grade = g·sinγ·cosθ, the downhill pull per kg along the vehicle (Eq. 44)
    return 0.5 * (
        (thrust.left - thrust.right)
        - (resistance.left - resistance.right)
        - (masses.left - masses.right) * grade
        - (masses.left * accel.left - masses.right * accel.right)
    )


def _drag_mass(transfer_force: float, acceleration: float, masses: Pair) -> float:
    # Eq. 47 regularised: F_drag/a for |a| >> DRAG_ACCEL_SCALE, 0 at a = 0
    raw = transfer_force * acceleration / (acceleration**2 + DRAG_ACCEL_SCALE**2)
    return min(max(raw, -masses.left), masses.right)


def _speed_ratio_squared(speed: float, sprocket_speed: float, radius: float) -> float:
    """(v/ω)² in m², continued through standstill by the no-slip ratio r² (module step 6)."""
    belt = radius * sprocket_speed
    floor = STANDSTILL_SPEED**2
    if belt * belt >= floor:
        return speed * speed / (sprocket_speed * sprocket_speed)
    return radius * radius * (speed * speed + floor - belt * belt) / floor


def _equivalent_inertia(
    vehicle: VehicleParams, share: float, body: float, speed: float, sprocket_speed: float
) -> float:
    # Eqs. 41/43/48: J = (share·2E_body + 2E_track + 2E_other)/ω², 2E_body = (m + J_z κ²)·v²
    r = vehicle.sprocket_radius
    ratio2 = _speed_ratio_squared(speed, sprocket_speed, r)
    return share * body * ratio2 + vehicle.track_mass * r * r + vehicle.rotating_inertia


def _classify(normal_load: Pair, limited: Pair, drag_mass: float, mass: float) -> str:
    total = normal_load.left + normal_load.right
    equal = abs(normal_load.left - normal_load.right) <= EQUAL_LOAD_TOLERANCE * total
    steady = not (limited.left or limited.right) and abs(drag_mass) <= STEADY_MASS_TOLERANCE * mass
    return f"{'steady' if steady else 'unsteady'}-{'equal' if equal else 'unequal'}"


def split_inertia(
    vehicle: VehicleParams,
    *,
    speed: float,
    acceleration: float,
    curvature: float,
    slope: float,
    heading: float,
    normal_load: Sequence[float],
    thrust: Sequence[float],
    resistance: Sequence[float],
    sprocket_speed: Sequence[float],
    adhesion: Sequence[float] | None = None,
) -> InertiaSplit:
    """Split the whole vehicle's equivalent inertia between the two sprockets (paper §4).

    speed: vehicle CG speed v (m/s; < 0 reversing). acceleration: longitudinal a (m/s²).
    curvature: κ (1/m, + = left). slope γ, heading θ: rad, DESIGN.md convention (θ = 0 uphill).
    Pairs, (left, right): normal_load F_n,i (N, >= 0, sum > 0); thrust F_y,i, the ground's
    longitudinal force on each track (N, + forward); resistance F_r,i (N, + opposing forward
    motion): compaction/rolling resistance, plus — if the caller wants the steering couple kept
    out of F_drag — each track's longitudinal share of the steering-resistance moment (without
    it, F_drag in a turn also carries ≈ M_r/B, the couple the hull transmits); sprocket_speed
    ω_i (rad/s); adhesion φ_i (>= 0) or None for no adhesion limit.

    Only the ratio of the normal loads is used (Eq. 42), so they need not sum to m·g·cosγ.
    Raises ValueError naming the argument for non-finite or out-of-range input.
    """
    v = finite("speed", speed)
    a = finite("acceleration", acceleration)
    kappa = finite("curvature", curvature)
    gamma = finite("slope", slope)
    theta = finite("heading", heading)
    if abs(gamma) >= math.pi / 2:
        raise ValueError(f"slope: must be within ±π/2 rad, got {slope!r}")
    loads = _non_negative_pair("normal_load", normal_load)
    if loads.left + loads.right <= 0:
        raise ValueError(f"normal_load: must sum to > 0 N, got {normal_load!r}")
    demanded = _pair("thrust", thrust)
    resist = _pair("resistance", resistance)
    omega = _pair("sprocket_speed", sprocket_speed)
    return _split(vehicle, v, a, kappa, gamma, theta, loads, demanded, resist, omega, adhesion)


def _split(
    vehicle: VehicleParams,
    v: float,
    a: float,
    kappa: float,
    gamma: float,
    theta: float,
    loads: Pair,
    demanded: Pair,
    resist: Pair,
    omega: Pair,
    adhesion: Sequence[float] | None,
) -> InertiaSplit:
    """``split_inertia`` with every input but the adhesion already checked: floats, and Pairs of
    floats (loads >= 0 summing to > 0). The upper layer's step calls it directly, since its
    state was checked where it entered the step (the checks would cost as much as the split)."""
    phi = None if adhesion is None else _non_negative_pair("adhesion", adhesion)
    m = vehicle.mass
    masses = _load_masses(m, loads)
    used, limited = _limited_thrust(demanded, loads, phi)
    accel = _side_accelerations(a, kappa, vehicle.track_gauge)
    grade = G * math.sin(gamma) * math.cos(theta)
    f_drag = _transfer_force(used, resist, masses, accel, grade)
    m_drag = _drag_mass(f_drag, a, masses)
    effective = Pair(masses.left + m_drag, masses.right - m_drag)  # Eqs. 41/48

    body = m + vehicle.yaw_inertia * kappa * kappa  # (m v² + J_z Ω²)/v², Ω = κ v
    j_left = _equivalent_inertia(vehicle, effective.left / m, body, v, omega.left)
    j_right = _equivalent_inertia(vehicle, effective.right / m, body, v, omega.right)
    return InertiaSplit(
        left=j_left,
        right=j_right,
        transfer_force=f_drag,
        case=_classify(loads, limited, m_drag, m),
        mass=effective,
        limited=limited,
        load_mass=masses,
        drag_mass=m_drag,
        residual_transfer_force=f_drag - m_drag * a,
        side_acceleration=accel,
        thrust=used,
    )

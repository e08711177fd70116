"""Equivalent inertia per side (paper §4, Eqs. 32, 35-48)."""

import math

import numpy as np
import pytest

from core.inertia import CASES, DRAG_ACCEL_SCALE, STANDSTILL_SPEED, split_inertia
from core.params import PAPER_VEHICLE, G

pytestmark = pytest.mark.unit

V = PAPER_VEHICLE
M = V.mass
R = V.sprocket_radius
WEIGHT = M * G
FIXED = V.track_mass * R**2 + V.rotating_inertia  # track belt + rotating parts, per side
HALF = M * R**2 / 2 + FIXED  # Eq. 32: half the whole-vehicle equivalent
ROLL = 500.0  # N, compaction resistance per track


def state(**changes):
    """5 m/s straight on flat ground, symmetric, no slip, steady."""
    base = {
        "speed": 5.0,
        "acceleration": 0.0,
        "curvature": 0.0,
        "slope": 0.0,
        "heading": 0.0,
        "normal_load": (WEIGHT / 2, WEIGHT / 2),
        "thrust": (ROLL, ROLL),
        "resistance": (ROLL, ROLL),
        "sprocket_speed": (5.0 / R, 5.0 / R),
    }
    base.update(changes)
    return base


def accelerating_straight(a, adhesion=None):
    """Straight on flat, each track pulling its half: F_y = m/2·a + F_r."""
    pull = M / 2 * a + ROLL
    return split_inertia(V, **state(acceleration=a, thrust=(pull, pull), adhesion=adhesion))


def two_kinetic_energies(s):
    """Twice the whole vehicle's kinetic energy: hull (with tracks) translation and yaw, belts
    relative to the hull, rotating parts."""
    v, kappa = s["speed"], s["curvature"]
    wl, wr = s["sprocket_speed"]
    return M * v**2 + V.yaw_inertia * (kappa * v) ** 2 + FIXED * (wl**2 + wr**2)


def test_paper_vehicle_half_inertia_number():
    # 19 000·0.286² + 2 000·0.286² + 60 kg·m²
    assert HALF == pytest.approx(1554.124 + 163.592 + 60.0, rel=1e-9)


def test_symmetric_straight_driving_splits_half_and_half():
    result = split_inertia(V, **state())
    assert result.left == result.right == pytest.approx(HALF, rel=1e-12)  # Eq. 32
    assert result.left + result.right == pytest.approx(M * R**2 + 2 * FIXED, rel=1e-12)
    assert result.transfer_force == 0.0
    assert result.case == "steady-equal"


def test_accelerating_straight_is_still_half_and_half():
    # §4.1: a_1 = a_2 and T_e1 = T_e2 give J_1 = J_2 = J/2 — acceleration alone moves nothing
    result = accelerating_straight(1.5)
    assert result.left == result.right == pytest.approx(HALF, rel=1e-12)
    assert result.transfer_force == pytest.approx(0.0, abs=1e-9)
    assert result.case == "steady-equal"


def test_more_normal_load_gives_more_inertia():
    loads = (0.6 * WEIGHT, 0.4 * WEIGHT)
    result = split_inertia(V, **state(normal_load=loads))
    assert result.load_mass == pytest.approx((0.6 * M, 0.4 * M), rel=1e-12)  # Eq. 42
    assert result.left > HALF > result.right
    assert result.left - result.right == pytest.approx(0.2 * M * R**2, rel=1e-12)
    assert result.case == "steady-unequal"


def test_normal_load_scale_does_not_matter_only_ratio():
    a = split_inertia(V, **state(normal_load=(3.0, 1.0)))
    b = split_inertia(V, **state(normal_load=(0.75 * WEIGHT, 0.25 * WEIGHT)))
    assert a.left == pytest.approx(b.left, rel=1e-12)
    assert a.right == pytest.approx(b.right, rel=1e-12)


def random_state(rng):
    speed = rng.uniform(0.5, 15.0) * rng.choice([1.0, 1.0, -1.0])
    kappa = rng.uniform(-0.1, 0.1)
    share = rng.uniform(0.1, 0.9)
    half_turn = kappa * V.track_gauge / 2
    slip = rng.uniform(-0.3, 0.3, size=2)
    omega = tuple(
        float(speed * (1 + s) * f / R)
        for s, f in zip(slip, (1 - half_turn, 1 + half_turn), strict=True)
    )
    adhesion = None if rng.random() < 0.3 else tuple(rng.uniform(0.0, 0.9, size=2))
    return state(
        speed=speed,
        acceleration=rng.uniform(-3.0, 3.0),
        curvature=kappa,
        slope=rng.uniform(-0.35, 0.35),
        heading=rng.uniform(-math.pi, math.pi),
        normal_load=(share * WEIGHT, (1 - share) * WEIGHT),
        thrust=tuple(rng.uniform(-60e3, 60e3, size=2)),
        resistance=tuple(rng.uniform(0.0, 3e3, size=2)),
        sprocket_speed=omega,
        adhesion=adhesion,
    )


def test_energies_add_up_to_the_whole_vehicle_whatever_the_split():
    rng = np.random.default_rng(20240513)
    for _ in range(300):
        s = random_state(rng)
        result = split_inertia(V, **s)
        wl, wr = s["sprocket_speed"]
        assert result.left * wl**2 + result.right * wr**2 == pytest.approx(
            two_kinetic_energies(s), rel=1e-9
        )
        assert sum(result.mass) == pytest.approx(M, rel=1e-12)
        assert 0.0 <= min(result.mass) and max(result.mass) <= M * (1 + 1e-12)
        assert result.left >= FIXED * (1 - 1e-12) and result.right >= FIXED * (1 - 1e-12)
        assert result.case in CASES


def test_turn_adds_yaw_energy():
    s = state(curvature=0.02, sprocket_speed=(5 * (1 - 0.035) / R, 5 * (1 + 0.035) / R))
    result = split_inertia(V, **s)
    wl, wr = s["sprocket_speed"]
    yaw_part = V.yaw_inertia * (0.02 * 5.0) ** 2
    assert result.left * wl**2 + result.right * wr**2 == pytest.approx(
        M * 25.0 + yaw_part + FIXED * (wl**2 + wr**2), rel=1e-12
    )


def test_slip_changes_the_inertia_by_the_speed_ratio():
    # drive slip 10 %: the belt runs 10 % faster than the hull, v/ω = 0.9 r
    omega = 5.0 / (0.9 * R)
    result = split_inertia(V, **state(sprocket_speed=(omega, omega)))
    assert result.left == pytest.approx(M / 2 * (0.9 * R) ** 2 + FIXED, rel=1e-12)
    assert result.left < HALF


def test_side_accelerations_follow_eqs_36_37():
    kappa = 0.02
    result = split_inertia(V, **state(acceleration=1.0, curvature=kappa))
    assert result.side_acceleration == pytest.approx((1 - kappa * 1.75, 1 + kappa * 1.75))
    right_turn = split_inertia(V, **state(acceleration=1.0, curvature=-kappa))
    assert right_turn.side_acceleration == pytest.approx((1 + kappa * 1.75, 1 - kappa * 1.75))


def test_equal_loads_reduce_eq_45_to_eq_38_with_the_corrected_sign():
    # left turn, equal thrust, accelerating: the inner (left) half needs less force, so the
    # surplus goes from left to right: F_drag = ½ΔF_y − ½ΔF_r + m·κ·B·a/4 > 0
    kappa, a = 0.02, 1.0
    thrusts, resist = (21e3, 18e3), (600.0, 450.0)
    result = split_inertia(
        V, **state(acceleration=a, curvature=kappa, thrust=thrusts, resistance=resist)
    )
    expected = 0.5 * (21e3 - 18e3) - 0.5 * (600.0 - 450.0) + M * kappa * V.track_gauge * a / 4
    assert result.transfer_force == pytest.approx(expected, rel=1e-12)
    only_turn = split_inertia(V, **state(acceleration=a, curvature=kappa, thrust=(9e3, 9e3)))
    assert only_turn.transfer_force == pytest.approx(M * kappa * V.track_gauge * a / 4)
    assert only_turn.transfer_force > 0


def test_grade_term_uses_each_halfs_own_mass():
    # 10° uphill, heavier left half: it needs more pull, the right half hands it force (F_drag<0)
    slope = math.radians(10.0)
    loads = (0.55 * WEIGHT, 0.45 * WEIGHT)
    result = split_inertia(V, **state(slope=slope, normal_load=loads, thrust=(40e3, 40e3)))
    expected = -0.5 * (0.1 * M) * G * math.sin(slope)
    assert result.transfer_force == pytest.approx(expected, rel=1e-12)
    sideways = split_inertia(
        V, **state(slope=slope, heading=math.pi / 2, normal_load=loads, thrust=(40e3, 40e3))
    )
    assert sideways.transfer_force == pytest.approx(0.0, abs=1e-9)  # cos 90° = 0


@pytest.mark.parametrize("a", [1.0, -1.0])
def test_low_adhesion_side_hands_inertia_to_the_other(a):
    # left track on ice (φ = 0.05), right on good ground: accelerating or braking, the left
    # thrust is cut and the right side carries part of the left half's mass
    result = accelerating_straight(a, adhesion=(0.05, 0.8))
    grip = 0.05 * WEIGHT / 2
    pull = M / 2 * a + ROLL
    assert result.limited == (True, False)
    assert result.thrust == pytest.approx((math.copysign(grip, pull), pull), rel=1e-12)
    assert result.transfer_force == pytest.approx(0.5 * (result.thrust.left - pull), rel=1e-12)
    assert math.copysign(1.0, result.transfer_force) == -math.copysign(1.0, a)  # Eq. 45 sign
    assert result.drag_mass < 0
    assert result.right > HALF > result.left
    assert result.left + result.right == pytest.approx(2 * HALF, rel=1e-12)
    assert result.case == "unsteady-equal"


def test_inertia_plus_residual_force_reproduce_eq_44():
    # straight (a_i = a), the left track held at 18.6 kN (its grip at φ = 0.1), the right one
    # making up the rest so that Eq. 33 holds: each half obeys Eq. 44,
    # F_y − F_r − m_i·g·sinγ ∓ F_drag = m_i·a, whatever share of F_drag is carried as inertia
    # (m_drag·a) and as the residual force — clamped or not
    slope = math.radians(2.0)
    grade = G * math.sin(slope)
    grip = 0.1 * WEIGHT / 2
    clamped = []
    for a in (0.05, 0.3, 1.0, 2.5, -0.5):
        needed = M * (a + grade) + 2 * ROLL
        result = split_inertia(
            V, **state(acceleration=a, slope=slope, thrust=(grip, needed - grip))
        )
        left_net = grip - ROLL - result.load_mass.left * grade
        right_net = needed - grip - ROLL - result.load_mass.right * grade
        residual = result.residual_transfer_force
        assert left_net - residual == pytest.approx(result.mass.left * a, rel=1e-9, abs=1e-6)
        assert right_net + residual == pytest.approx(result.mass.right * a, rel=1e-9, abs=1e-6)
        clamped.append(result.mass.left in (0.0, M))
    assert not all(clamped)


def test_drag_mass_approaches_eq_47_at_large_acceleration():
    a = 10 * DRAG_ACCEL_SCALE
    resist = (ROLL + 2000.0, ROLL)  # softer ground on the left: a force-only imbalance
    pull = M / 2 * a + ROLL
    result = split_inertia(V, **state(acceleration=a, thrust=(pull, pull), resistance=resist))
    assert result.transfer_force == pytest.approx(-1000.0, rel=1e-12)
    assert result.drag_mass == pytest.approx(-1000.0 / a, rel=0.011)  # Eq. 47 within 1 %


def test_inertia_is_continuous_as_acceleration_goes_to_zero():
    zero = accelerating_straight(0.0, adhesion=(0.0, 0.8))  # left has no grip at all
    assert zero.drag_mass == 0.0
    assert zero.left == pytest.approx(HALF, rel=1e-12)  # no acceleration: nothing to transfer
    assert zero.residual_transfer_force == zero.transfer_force  # all of it acts as a force
    for a in (1e-3, 1e-5, 1e-8, -1e-8, -1e-5, -1e-3):
        near = accelerating_straight(a, adhesion=(0.0, 0.8))
        assert math.isfinite(near.left) and math.isfinite(near.right)
        assert abs(near.left - zero.left) <= 20.0 * abs(a) / 1e-3
        assert abs(near.right - zero.right) <= 20.0 * abs(a) / 1e-3


def test_effective_masses_stay_within_zero_and_m():
    # a 60 kN imbalance at 0.2 m/s² would be 300 t by Eq. 47: clamped to the whole left half
    result = split_inertia(V, **state(acceleration=0.2, thrust=(0.0, 60e3), adhesion=(0.0, 0.8)))
    assert result.mass == (0.0, M)
    assert result.left == pytest.approx(FIXED, rel=1e-12)
    assert result.right == pytest.approx(M * R**2 + FIXED, rel=1e-12)
    assert result.residual_transfer_force == pytest.approx(
        result.transfer_force - result.drag_mass * 0.2, rel=1e-12
    )


def test_four_cases():
    side = {
        "slope": math.radians(10.0),
        "heading": math.pi / 2,
        "normal_load": (0.6 * WEIGHT, 0.4 * WEIGHT),
    }
    slip = {"acceleration": 1.0, "thrust": (19e3, 19e3), "adhesion": (0.02, 0.8)}
    assert split_inertia(V, **state()).case == "steady-equal"
    assert split_inertia(V, **state(**slip)).case == "unsteady-equal"
    assert split_inertia(V, **state(**side)).case == "steady-unequal"
    assert split_inertia(V, **state(**side, **slip)).case == "unsteady-unequal"
    # loads within 1 % of the total count as equal
    near = (0.504 * WEIGHT, 0.496 * WEIGHT)
    assert split_inertia(V, **state(normal_load=near)).case == "steady-equal"
    # a steady turn (a = 0) transfers force but no inertia: still steady
    turn = split_inertia(V, **state(curvature=0.02, thrust=(-10e3, 11e3)))
    assert turn.transfer_force < 0 and turn.drag_mass == 0.0
    assert turn.steady and turn.equal_load


def test_mirror_image_swaps_the_sides():
    rng = np.random.default_rng(7)
    for _ in range(100):
        s = random_state(rng)
        mirror = dict(s)
        for key in ("normal_load", "thrust", "resistance", "sprocket_speed", "adhesion"):
            if s[key] is not None:
                mirror[key] = tuple(reversed(s[key]))
        mirror["curvature"] = -s["curvature"]
        mirror["heading"] = -s["heading"]
        a, b = split_inertia(V, **s), split_inertia(V, **mirror)
        assert b.left == pytest.approx(a.right, rel=1e-9)
        assert b.right == pytest.approx(a.left, rel=1e-9)
        assert b.transfer_force == pytest.approx(-a.transfer_force, rel=1e-9, abs=1e-6)
        assert b.limited == a.limited.swapped()
        assert b.case == a.case


def test_standing_still_uses_the_no_slip_ratio():
    result = split_inertia(V, **state(speed=0.0, sprocket_speed=(0.0, 0.0)))
    assert result.left == result.right == pytest.approx(HALF, rel=1e-12)
    creeping = split_inertia(V, **state(speed=0.01, sprocket_speed=(0.01 / R, 0.01 / R)))
    assert creeping.left == pytest.approx(HALF, rel=1e-12)


def test_standstill_guard_is_continuous_and_finite():
    # belt speed just above and just below the standstill threshold, with 20 % slip
    u = STANDSTILL_SPEED
    above = split_inertia(V, **state(speed=0.8 * u, sprocket_speed=(u * (1 + 1e-9) / R,) * 2))
    below = split_inertia(V, **state(speed=0.8 * u, sprocket_speed=(u * (1 - 1e-9) / R,) * 2))
    assert above.left == pytest.approx(below.left, rel=1e-6)
    locked = split_inertia(V, **state(speed=5.0, sprocket_speed=(0.0, 5.0 / R)))
    assert math.isfinite(locked.left) and locked.left > HALF
    spinning = split_inertia(V, **state(speed=0.0, sprocket_speed=(3.0, 0.0)))
    assert spinning.left == pytest.approx(FIXED, rel=1e-12)  # a spinning belt moves no hull


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"speed": math.nan}, "speed"),
        ({"acceleration": math.inf}, "acceleration"),
        ({"curvature": math.nan}, "curvature"),
        ({"slope": math.pi / 2}, "slope"),
        ({"heading": -math.inf}, "heading"),
        ({"normal_load": (-1.0, WEIGHT)}, "normal_load.left"),
        ({"normal_load": (0.0, 0.0)}, "normal_load"),
        ({"normal_load": (WEIGHT, math.nan)}, "normal_load.right"),
        ({"thrust": (1.0,)}, "thrust"),
        ({"resistance": None}, "resistance"),
        ({"sprocket_speed": (1.0, math.inf)}, "sprocket_speed.right"),
        ({"adhesion": (-0.1, 0.5)}, r"adhesion\.left: must be >= 0, got -0\.1"),
        ({"adhesion": (0.5, math.nan)}, "adhesion.right"),
    ],
)
def test_bad_input_names_the_quantity(changes, name):
    with pytest.raises(ValueError, match=name):
        split_inertia(V, **state(**changes))

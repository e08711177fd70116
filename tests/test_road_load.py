"""The steady-turn road-load model (paper §2): physics, symmetry, limits and bad input."""

import math

import numpy as np
import pytest

from core.params import PAPER_SOIL, PAPER_VEHICLE, G, SoilParams
from core.road_load import (
    longitudinal_pressure_offset,
    normal_loads,
    posture,
    slip_ratio,
    solve_steady_turn,
    solve_warm,
)
from core.terramechanics import compaction_resistance, friction_coefficient, pressure

pytestmark = pytest.mark.unit

V, S = PAPER_VEHICLE, PAPER_SOIL
DEG = math.radians(1)


def solve(**state):
    state.setdefault("slope", 0.0)
    state.setdefault("heading", 0.0)
    state.setdefault("speed", 3.0)
    state.setdefault("curvature", 0.0)
    return solve_steady_turn(V, S, **state)


def test_posture_of_eqs_10_to_12():
    p = posture(10 * DEG, 90 * DEG)
    assert p.roll == pytest.approx(10 * DEG)  # across the slope: all of it is roll
    assert p.pitch == pytest.approx(0.0, abs=1e-12)
    assert posture(10 * DEG, 0.0).pitch == pytest.approx(10 * DEG)  # facing uphill: pitch
    gx, gy, gz = posture(10 * DEG, 30 * DEG).gravity
    assert math.hypot(gx, gy, gz) == pytest.approx(1.0)
    assert gx < 0 and gy < 0  # pulls to the left (right side uphill) and backwards


def test_normal_loads_eq_19():
    weight = V.mass * G
    left, right = normal_loads(V, 0.0, 0.0, 3.0, 0.0)
    assert left == right == pytest.approx(weight / 2)
    # θ = +90°: the right side is uphill, the left track carries more (DESIGN.md convention)
    left, right = normal_loads(V, 10 * DEG, 90 * DEG, 1e-6, 0.0)
    assert left + right == pytest.approx(weight * math.cos(10 * DEG))
    assert left - right == pytest.approx(
        2 * V.cg_height / V.track_gauge * weight * math.sin(10 * DEG)
    )
    # a left turn throws load onto the right (outer) track: m v² / R · h_c / B
    left, right = normal_loads(V, 0.0, 0.0, 5.0, 1 / 50)
    assert right - left == pytest.approx(2 * V.cg_height / V.track_gauge * V.mass * 25 / 50)


def test_pressure_centre_offset_keeps_h_c_in_both_terms():
    """Eq. 22 as derived from Eq. 21: y0 = h_c·(g sinγ cosθ + v² sinβ / R) / (g cosγ)."""
    beta, speed, radius = 0.05, 5.0, 50.0
    y0 = longitudinal_pressure_offset(V, 10 * DEG, 0.0, speed, 1 / radius, beta)
    expected = V.cg_height * (G * math.sin(10 * DEG) + speed**2 * math.sin(beta) / radius)
    assert y0 == pytest.approx(expected / (G * math.cos(10 * DEG)))


@pytest.mark.parametrize("y0", [0.0, 0.5, -0.7, 1.2, -2.0])
def test_pressure_distribution_carries_the_load_at_the_offset_centre(y0):
    """Eqs. 23–26: the pressure integrates to the normal load, centred y0 behind mid-track."""
    load, length, width = 180e3, V.contact_length, V.track_width
    y = np.linspace(-length / 2, length / 2, 20001)
    q = pressure(y, load, y0, length, width)
    assert np.all(q >= 0)
    force = np.trapezoid(q, y) * width
    centre = np.trapezoid(q * y, y) * width / force
    assert force == pytest.approx(load, rel=1e-4)
    assert centre == pytest.approx(-y0, abs=2e-3)
    if abs(y0) > length / 6:  # triangular: one end of the track carries nothing
        assert min(q[0], q[-1]) == 0.0


def test_pressure_refuses_a_centre_off_the_track():
    with pytest.raises(ValueError, match="centre_offset"):
        pressure(0.0, 1e5, 2.6, 5.0, 0.4)


def test_compaction_resistance_is_wongs_bekker_formula():
    load = V.mass * G / 2
    n, b, length = S.n, V.track_width, V.contact_length
    sinkage = (load / (b * length) / (S.k_c / b + S.k_phi)) ** (1 / n)  # Bekker sinkage
    work = b * (S.k_c / b + S.k_phi) * sinkage ** (n + 1) / (n + 1)  # ∫ p dz over the width
    resistance = compaction_resistance(load, length, b, S)
    assert resistance == pytest.approx(work)
    assert 300 < resistance < 1000  # DESIGN.md: well under 1 kN per track
    with pytest.raises(ValueError, match="normal_load"):
        compaction_resistance(-1.0, length, b, S)


def test_friction_grows_with_slip_to_E1():
    assert friction_coefficient(0.0, S.E1, S.E2) == 0.0
    assert friction_coefficient(-0.05, S.E1, S.E2) == friction_coefficient(0.05, S.E1, S.E2)
    assert friction_coefficient(0.05, S.E1, S.E2) == pytest.approx(0.44 * (1 - math.exp(-1)))
    assert friction_coefficient(10.0, S.E1, S.E2) == pytest.approx(S.E1)


def test_straight_on_flat_ground_balances_resistance_with_equal_tracks():
    r = solve()
    assert r.converged and r.residual < 1e-9
    assert r.slip_ratio.left == pytest.approx(r.slip_ratio.right)
    assert r.side_slip == pytest.approx(0.0, abs=1e-12)
    assert r.turn_centre_offset == 0.0
    drag = 0.5 * V.air_density * V.drag_area * 9.0
    expected = r.compaction_resistance.left + drag / 2
    assert r.thrust.left == pytest.approx(expected, rel=1e-6)
    assert r.sprocket_torque.right == pytest.approx(expected * V.sprocket_radius, rel=1e-6)
    # a driving track slips a little: its sprocket turns faster than v/r
    assert r.sprocket_speed.left > 3.0 / V.sprocket_radius


def test_climbing_straight_needs_the_grade_force():
    r = solve(slope=10 * DEG)
    total = r.thrust.left + r.thrust.right
    grade = V.mass * G * math.sin(10 * DEG)
    assert total == pytest.approx(grade + sum(r.compaction_resistance) + r.air_drag, rel=1e-6)
    assert r.sprocket_torque.left == pytest.approx(9.3e3, rel=0.05)  # DESIGN.md: ≈ 9.3 kN·m


def test_skid_turn_on_flat_ground():
    r = solve(curvature=1 / 30)
    assert r.converged
    inner, outer = r.slip_ratio
    assert inner < 0 < outer  # the inner track is braked (skids), the outer one drives
    assert min(r.instant_centre_offset) > 0  # both instantaneous centres outboard
    assert 0 < r.turn_centre_offset < V.contact_length / 2  # centrifugal force: centre ahead
    assert r.sprocket_torque.left < 0 < r.sprocket_torque.right
    assert r.sprocket_speed.right > r.sprocket_speed.left
    # the tracks' yaw moments cancel in a steady turn
    assert sum(r.steering_moment) == pytest.approx(
        -V.track_gauge / 2 * (r.compaction_resistance.left - r.compaction_resistance.right),
        abs=1.0,
    )


def test_slips_agree_with_the_instantaneous_centres_eq_17():
    r = solve(curvature=1 / 30, slope=5 * DEG, heading=40 * DEG)
    radius = 1 / r.curvature * math.cos(r.side_slip)  # lateral distance of the turning centre
    assert slip_ratio(r.instant_centre_offset.right, radius, V.track_gauge, outer=True) == (
        pytest.approx(r.slip_ratio.right, rel=1e-9)
    )
    assert slip_ratio(r.instant_centre_offset.left, radius, V.track_gauge, outer=False) == (
        pytest.approx(r.slip_ratio.left, rel=1e-9)
    )


def test_slip_ratios_agree_with_sprocket_and_ground_speeds_eq_15():
    r = solve(curvature=1 / 50, speed=5.0, slope=10 * DEG, heading=120 * DEG)
    omega = r.curvature * r.speed
    forward = r.speed * math.cos(r.side_slip)
    for side, x in ((0, -V.track_gauge / 2), (1, V.track_gauge / 2)):
        belt = r.sprocket_speed[side] * V.sprocket_radius
        assert r.slip_ratio[side] == pytest.approx((belt - (forward + omega * x)) / belt)


@pytest.mark.parametrize(
    "state",
    [
        dict(curvature=1 / 30, slope=10 * DEG, heading=30 * DEG),
        dict(curvature=1 / 80, slope=5 * DEG, heading=150 * DEG, speed=6.0),
        dict(curvature=0.0, slope=8 * DEG, heading=60 * DEG),
    ],
)
def test_a_right_turn_is_a_mirrored_left_turn(state):
    left_turn = solve(**state)
    mirrored = dict(state, curvature=-state["curvature"], heading=-state["heading"])
    right_turn = solve(**mirrored)
    assert left_turn.converged and right_turn.converged
    for name in ("normal_load", "slip_ratio", "thrust", "sprocket_torque", "sprocket_speed"):
        a, b = getattr(left_turn, name), getattr(right_turn, name).swapped()
        assert a == pytest.approx(b, rel=1e-7, abs=1e-6), name
    assert right_turn.side_slip == pytest.approx(-left_turn.side_slip, abs=1e-10)


def test_large_radius_tends_to_straight_driving():
    straight = solve(slope=5 * DEG, heading=20 * DEG)
    radii = [100.0, 1e3, 1e4, 1e5]
    gaps = [
        max(
            abs(a - b)
            for a, b in zip(
                solve(slope=5 * DEG, heading=20 * DEG, curvature=1 / r).sprocket_torque,
                straight.sprocket_torque,
                strict=True,
            )
        )
        for r in radii
    ]
    assert all(later < earlier for earlier, later in zip(gaps, gaps[1:], strict=False))
    assert gaps[-1] < 0.01 * max(abs(t) for t in straight.sprocket_torque)


def test_flat_ground_ignores_heading():
    a = solve(curvature=1 / 40, heading=0.0)
    b = solve(curvature=1 / 40, heading=123 * DEG)
    assert a.sprocket_torque == pytest.approx(b.sprocket_torque, rel=1e-9)


def test_inner_slip_grows_as_the_radius_shrinks():
    slips = [abs(solve(curvature=1 / r).slip_ratio.left) for r in (200, 100, 50, 30, 20)]
    assert all(b > a for a, b in zip(slips, slips[1:], strict=False))


def test_warm_start_finds_the_same_root():
    state = dict(curvature=1 / 30, slope=10 * DEG, heading=45 * DEG, speed=3.0)
    cold = solve(**state)
    near = solve(**dict(state, heading=46 * DEG))
    warm = solve_steady_turn(V, S, **state, initial=near)
    warm_tuple = solve_steady_turn(V, S, **state, initial=near.unknowns)
    assert warm.unknowns == pytest.approx(cold.unknowns, abs=1e-8)
    assert warm_tuple.sprocket_torque == pytest.approx(cold.sprocket_torque, rel=1e-6)


def test_numbers_only_warm_start_gives_the_steady_turns_numbers():
    state = dict(curvature=1 / 30, slope=10 * DEG, heading=45 * DEG, speed=3.0)
    near = solve(**dict(state, heading=46 * DEG))
    arrays = dict(unknowns=np.array(near.unknowns), jacobian=near.jacobian)
    warm, full = solve_warm(V, S, **state, **arrays), solve_steady_turn(V, S, **state, initial=near)
    assert warm is not None and full.converged
    assert warm.sprocket_torque == full.sprocket_torque
    assert warm.sprocket_speed == full.sprocket_speed
    assert tuple(warm.unknowns.tolist()) == full.unknowns
    assert np.array_equal(warm.jacobian, full.jacobian)
    # a start the warm steps cannot take to the root: left to solve_steady_turn
    far = solve(**dict(state, curvature=-1 / 30, heading=-45 * DEG))
    far_arrays = dict(unknowns=np.array(far.unknowns), jacobian=far.jacobian)
    assert solve_warm(V, S, **state, **far_arrays) is None
    with pytest.raises(ValueError, match="slope"):
        solve_warm(V, S, **dict(state, slope=-DEG), **arrays)


def test_no_steady_state_on_a_steep_side_slope():
    """Across a 20° slope the turning centre would have to sit off the track: it slides."""
    r = solve(curvature=1 / 30, slope=20 * DEG, heading=90 * DEG)
    assert not r.converged
    assert "turning centre" in r.reason
    assert math.isfinite(r.residual)


@pytest.mark.parametrize("speed", [2.0, 5.0])
def test_a_solver_step_to_a_locked_track_ends_unconverged_not_in_an_exception(speed):
    """Down a 20° slope in a 20 m turn the hybrid solver's continuation steps out to the inner
    track's w = −1070 (belt speed exp(−1070) = 0): that must give an answer with its reason,
    not a division by zero (a loop would lose the run to it)."""
    r = solve(curvature=0.05, slope=20 * DEG, heading=3.1, speed=speed)
    assert not r.converged and r.reason == "the solver did not converge"
    assert all(math.isfinite(v) for v in (*r.slip_ratio, *r.sprocket_torque, r.residual))


def test_the_printed_per_track_friction_cannot_hold_a_side_slope():
    """Departure from Eq. 28 (docs/equations.md): with one friction coefficient per track from
    its longitudinal slip, lateral friction only comes with longitudinal slip. Turning across
    the paper's own 10° slope then has no steady state, and driving straight across 5° needs
    a 23° side slip; friction evaluated per contact element holds both with a few degrees."""
    turn = dict(curvature=1 / 30, slope=10 * DEG, heading=90 * DEG)
    assert solve(**turn).converged
    assert not solve(**turn, friction="track").converged
    straight = dict(slope=5 * DEG, heading=90 * DEG)
    assert abs(solve(**straight).side_slip) < 1 * DEG
    assert abs(solve(**straight, friction="track").side_slip) > 15 * DEG
    # on flat ground both readings of Eq. 28 give a steady turn
    assert solve(curvature=1 / 30, friction="track").converged


@pytest.mark.parametrize(
    "state, field",
    [
        (dict(slope=30 * DEG), "slope"),  # steeper than atan(E1) = 23.7°
        (dict(slope=-1 * DEG), "slope"),
        (dict(speed=0.0), "speed"),
        (dict(speed=float("nan")), "speed"),
        (dict(curvature=1 / 1.5), "curvature"),  # radius inside the half-gauge (1.75 m)
        (dict(heading=float("inf")), "heading"),
        (dict(friction="coulomb"), "friction"),
        (dict(initial=(0.0, float("nan"), 0.0)), "initial"),
    ],
)
def test_bad_input_names_the_field(state, field):
    with pytest.raises(ValueError, match=field):
        solve(**state)


def test_slope_limit_follows_the_soil():
    soft = SoilParams(k_c=S.k_c, k_phi=S.k_phi, n=S.n, E1=0.2, E2=S.E2)
    with pytest.raises(ValueError, match="slope"):
        solve_steady_turn(V, soft, slope=15 * DEG, heading=0.0, speed=3.0, curvature=0.0)


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(mass=-1.0), "mass"),
        (dict(mass=float("nan")), "mass"),
        (dict(track_width=4.0), "track_width"),  # wider than the gauge
        (dict(cg_height=0.0), "cg_height"),
        (dict(track_mass=-5.0), "track_mass"),
    ],
)
def test_vehicle_params_are_validated(changes, field):
    with pytest.raises(ValueError, match=field):
        V.replace(**changes)


def test_soil_params_are_validated():
    with pytest.raises(ValueError, match="k_phi"):
        SoilParams(k_c=1.0, k_phi=0.0, n=0.5, E1=0.4, E2=20)
    with pytest.raises(ValueError, match="E1"):
        SoilParams(k_c=1.0, k_phi=1.0, n=0.5, E1=3.0, E2=20)


def test_paper_parameters():
    assert (V.mass, V.track_gauge, V.sprocket_radius) == (38_000.0, 3.5, 0.286)
    assert (V.cg_height, V.contact_length, V.track_width) == (1.25, 5.0, 0.4)
    assert (S.k_c, S.k_phi, S.n, S.E1, S.E2) == (13.19e3, 692.5e3, 0.5, 0.44, 20.0)
    # DESIGN.md order of magnitude: m·r²/2 ≈ 1.55·10³ kg·m² per side
    assert V.mass * V.sprocket_radius**2 / 2 == pytest.approx(1.55e3, rel=0.01)
    assert V.yaw_inertia == pytest.approx(V.mass * (5.0**2 + 3.5**2) / 12)

"""core.road_load's fixed-order quadrature against the adaptive reference (bench.reference_model).

The reference solves the same equations with scipy's adaptive dblquad and fsolve, its own
pressure shape, compaction resistance and friction law; agreement checks core's quadrature and
its formulas at once.
"""

import math

import pytest
from scipy.integrate import quad

from bench.reference_model import _compaction_resistance, _pressure, reference_solve
from core.params import PAPER_SOIL, PAPER_VEHICLE, SoilParams
from core.road_load import solve_steady_turn

pytestmark = pytest.mark.unit

V, S = PAPER_VEHICLE, PAPER_SOIL
DEG = math.radians(1)
TORQUE_TOLERANCE = 0.005  # of the larger side's torque: the benchmark's target
UNKNOWNS_TOLERANCE = 1e-6  # on w_left, w_right (≈ slip ratios) and beta in rad


def torque_difference(core, reference) -> float:
    """Largest |T_core − T_ref| over the sides, relative to the larger reference torque."""
    scale = max(abs(reference[0]), abs(reference[1]))
    return max(abs(c - r) for c, r in zip(core, reference, strict=True)) / scale


def compare(friction="element", **state):
    core = solve_steady_turn(V, S, friction=friction, **state)
    assert core.converged, core.reason
    unknowns, left, right = reference_solve(V, S, initial=core.unknowns, friction=friction, **state)
    return core, unknowns, (left, right)


@pytest.mark.parametrize(
    "state",
    [
        # paper §3.1: 10° slope, 10° heading, 3 m/s, 30 m left turn; the inner track's
        # sliding speed vanishes on its contact patch, where the friction direction turns
        dict(slope=10 * DEG, heading=10 * DEG, speed=3.0, curvature=1 / 30),
        dict(slope=0.0, heading=0.0, speed=8.0, curvature=-1 / 20),  # fast, tight, right
        dict(slope=10 * DEG, heading=90 * DEG, speed=3.0, curvature=0.0),  # crabbing across
    ],
    ids=["slope-left-turn", "flat-right-turn", "side-slope-straight"],
)
def test_core_agrees_with_the_adaptive_reference(state):
    core, unknowns, torque = compare(**state)
    assert torque_difference(core.sprocket_torque, torque) < TORQUE_TOLERANCE
    assert core.unknowns == pytest.approx(unknowns, abs=UNKNOWNS_TOLERANCE)
    assert min(abs(t) for t in torque) > 50.0  # not a trivially zero comparison


def test_printed_per_track_friction_agrees_too():
    state = dict(slope=0.0, heading=0.0, speed=3.0, curvature=1 / 30)
    core, unknowns, torque = compare(friction="track", **state)
    assert torque_difference(core.sprocket_torque, torque) < TORQUE_TOLERANCE
    assert core.unknowns == pytest.approx(unknowns, abs=UNKNOWNS_TOLERANCE)


def test_the_comparison_sees_a_two_percent_change_in_friction():
    """A 2 % slip in a friction constant moves the torques by more than the tolerance."""
    state = dict(slope=10 * DEG, heading=10 * DEG, speed=3.0, curvature=1 / 30)
    core = solve_steady_turn(V, S, **state)
    wrong_soil = SoilParams(k_c=S.k_c, k_phi=S.k_phi, n=S.n, E1=S.E1 * 1.02, E2=S.E2)
    _, left, right = reference_solve(V, wrong_soil, initial=core.unknowns, **state)
    assert torque_difference(core.sprocket_torque, (left, right)) > TORQUE_TOLERANCE


@pytest.mark.parametrize("y0", [0.0, 0.4, -0.8, 1.2, -2.0])  # trapezoid, and triangles
def test_reference_pressure_carries_the_load_at_the_offset_centre(y0):
    load, length, width = 180e3, V.contact_length, V.track_width
    half = length / 2

    def per_length(y):
        return width * _pressure(y, load, y0, length, width)

    span = 3 * (half - abs(y0))  # loaded length once an end lifts (|y0| > L/6)
    breaks = [y for y in (half - span, span - half) if -half < y < half]
    resultant = quad(per_length, -half, half, points=breaks)[0]
    moment = quad(lambda y: y * per_length(y), -half, half, points=breaks)[0]
    assert resultant == pytest.approx(load, rel=1e-9)
    assert moment / resultant == pytest.approx(-y0, abs=1e-9)  # y0 > 0: centre behind
    assert min(per_length(y) for y in (-half, 0.0, half)) >= 0.0


def test_reference_compaction_resistance_is_wongs_closed_form():
    load = 186e3
    n, b, length = S.n, V.track_width, V.contact_length
    wong = (load / length) ** ((n + 1) / n) / ((n + 1) * (S.k_c + b * S.k_phi) ** (1 / n))
    assert _compaction_resistance(load, V, S) == pytest.approx(wong, rel=1e-12)
    assert 100.0 < wong < 1000.0  # DESIGN.md: well under 1 kN per track for the 38 t vehicle

"""The upper layer: Eq. 7 targets, road load and inertia per side, flags instead of NaN."""

import math

import pytest

from core.bench_interface import BenchSample
from core.lap import circular_ramp_lap
from core.pair import Pair
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.road_load import solve_steady_turn
from core.upper import (
    FLAG_BAD_SAMPLE,
    FLAG_NO_STEADY_STATE,
    Terrain,
    UpperConfig,
    UpperLayer,
)

pytestmark = pytest.mark.unit

V, S = PAPER_VEHICLE, PAPER_SOIL
DEG = math.radians(1)
CONFIG = UpperConfig(V, S)


def sample(t, torque, angle=0.0, speed=(17.5, 17.5)):
    return BenchSample(t, Pair(*speed), Pair(*torque), angle)


def cruise(layer, terrain, steps, angle=0.0, extra=(0.0, 0.0)):
    """Drive with torques equal to the last road load (plus ``extra``) for ``steps`` steps."""
    out = layer.step(sample(0.0, (0.0, 0.0), angle), terrain)
    outputs = [out]
    for k in range(1, steps):
        torque = (out.road_load.left + extra[0], out.road_load.right + extra[1])
        out = layer.step(sample(k * CONFIG.dt, torque, angle), terrain)
        outputs.append(out)
    return outputs


def straight_start():
    turn = solve_steady_turn(V, S, slope=0.0, heading=0.0, speed=5.0, curvature=0.0)
    return turn, UpperLayer(CONFIG, initial_speed=turn.sprocket_speed)


def test_road_load_torques_hold_the_speed_and_the_split_is_even():
    turn, layer = straight_start()
    outputs = cruise(layer, Terrain(), 50)
    last = outputs[-1]
    assert not last.flags
    assert last.target_speed.left == pytest.approx(turn.sprocket_speed.left, rel=1e-3)
    assert last.inertia.left == pytest.approx(last.inertia.right, rel=1e-9)  # Eq. 32
    assert last.case == "steady-equal"
    assert last.road_load.left == pytest.approx(turn.sprocket_torque.left, rel=1e-3)


def test_eq_7_excess_torque_accelerates_each_side_by_torque_over_inertia():
    turn, layer = straight_start()
    out = cruise(layer, Terrain(), 5)[-1]
    excess = 2000.0
    before = out.target_speed
    nxt = layer.step(
        sample(0.05, (out.road_load.left + excess, out.road_load.right + excess)), Terrain()
    )
    for side in (0, 1):
        gain = (nxt.target_speed[side] - before[side]) / CONFIG.dt
        assert gain == pytest.approx(excess / nxt.inertia[side], rel=0.02)


def test_more_drive_on_one_side_moves_inertia_to_it():
    """A side that pushes harder carries more of the vehicle (Eqs. 45/48)."""
    turn, layer = straight_start()
    outputs = cruise(layer, Terrain(), 60, extra=(4000.0, 0.0))
    last = outputs[-1]
    assert last.inertia.left > last.inertia.right
    assert last.transfer_force > 0  # the left half pushes the right half
    assert last.case.startswith("unsteady")


def test_bad_samples_are_flagged_and_the_last_good_output_is_held():
    turn, layer = straight_start()
    good = cruise(layer, Terrain(), 5)[-1]
    nan = layer.step(sample(0.06, (float("nan"), 100.0)), Terrain())
    assert nan.flags == (FLAG_BAD_SAMPLE,)
    assert nan.target_speed == good.target_speed and nan.time == 0.06
    beyond = layer.step(sample(0.07, (100.0, 100.0), angle=math.radians(200)), Terrain())
    assert beyond.flags == (FLAG_BAD_SAMPLE,)
    assert all(math.isfinite(v) for v in (*beyond.target_speed, *beyond.road_load))


def test_no_steady_state_is_flagged_and_the_last_road_load_held():
    turn, layer = straight_start()
    good = cruise(layer, Terrain(), 3, angle=math.radians(30))[-1]
    steep = Terrain(slope=23.5 * DEG, heading=90 * DEG)
    out = layer.step(sample(0.1, good.road_load, angle=math.radians(30)), steep)
    assert FLAG_NO_STEADY_STATE in out.flags
    assert out.road_load == good.road_load
    assert all(math.isfinite(v) for v in out.target_speed)


def test_heading_follows_yaw_on_a_circular_ramp():
    turn, layer = straight_start()
    angle = CONFIG.steering.wheel_angle_for(0.1)  # 0.1 rad/s: 5 m/s on a 50 m radius
    ramp = Terrain(slope=10 * DEG, heading=0.0, follow_yaw=True)
    outputs = cruise(layer, ramp, 400, angle=angle)
    headings = [o.heading for o in outputs]
    assert headings[-1] == pytest.approx(0.1 * 399 * CONFIG.dt, rel=1e-6)
    fixed = cruise(UpperLayer(CONFIG, turn.sprocket_speed), Terrain(slope=10 * DEG), 50, angle)
    assert fixed[-1].heading == 0.0


def test_a_lap_on_the_ramp_transfers_load_periodically():
    lap = circular_ramp_lap(V, S, speed=5.0, curvature=1 / 50, slope=10 * DEG, points=37)
    assert all(p.converged for p in lap)
    left = [p.road_load.left for p in lap]
    assert left[0] == pytest.approx(left[-1], rel=1e-6)  # one lap: back where it started
    assert max(left) - min(left) > 10e3  # the slope moves > 10 kN·m from side to side
    inertia = [p.inertia.left for p in lap]
    assert max(inertia) > 1.1 * min(inertia)


def test_load_distribution_and_slip_spread_the_sprocket_speeds():
    """§5.2: with slip the inner sprocket runs slower and the outer faster than kinematics."""
    kwargs = dict(speed=5.0, curvature=1 / 50, slope=10 * DEG, points=19)
    with_ = circular_ramp_lap(V, S, **kwargs)
    without = circular_ramp_lap(V, S, **kwargs, load_distribution=False)
    mean = [sum(p.target_speed[i] for p in with_) / len(with_) for i in (0, 1)]
    assert without[0].target_speed.left == pytest.approx(5 * (1 - 3.5 / 100) / 0.286)
    assert mean[0] < without[0].target_speed.left
    assert mean[1] > without[0].target_speed.right


def test_eq_9_compensation_torque():
    turn, layer = straight_start()
    out = cruise(layer, Terrain(), 3, extra=(1000.0, 1000.0))[-1]
    alpha = 1000.0 / out.inertia.left
    expected = out.road_load.left + (out.inertia.left - CONFIG.bench_inertia.left) * alpha
    assert out.compensation_torque.left == pytest.approx(expected, rel=0.02)


def test_config_is_validated():
    with pytest.raises(ValueError, match="dt"):
        UpperConfig(V, S, dt=0.0)
    with pytest.raises(ValueError, match="bench_inertia"):
        UpperConfig(V, S, bench_inertia=Pair(-1.0, 1.0))


def test_a_left_right_difference_left_by_a_transient_relaxes_to_the_turns_kinematics():
    """One rigid vehicle has one pair of sprocket speeds per speed and curvature: a difference
    Eq. 7 alone would keep for good (its sides only see torques) relaxes to the turn's."""
    turn, _ = straight_start()
    mean = sum(turn.sprocket_speed) / 2
    layer = UpperLayer(CONFIG, initial_speed=Pair(mean + 0.3, mean - 0.3))
    last = cruise(layer, Terrain(), 200)[-1]  # 2 s, ten time constants
    assert abs(last.target_speed.right - last.target_speed.left) < 0.01
    assert sum(last.target_speed) / 2 == pytest.approx(mean, rel=2e-3)

    angle = 20 * DEG  # a left turn: the right (outer) sprocket runs faster, slip included
    outputs = cruise(UpperLayer(CONFIG, initial_speed=Pair(mean, mean)), Terrain(), 300, angle)
    last = outputs[-1]
    steady = solve_steady_turn(V, S, slope=0.0, heading=0.0, speed=last.speed,
                               curvature=last.curvature)
    difference = last.target_speed.right - last.target_speed.left
    assert difference == pytest.approx(
        steady.sprocket_speed.right - steady.sprocket_speed.left, rel=0.02)

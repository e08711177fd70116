"""Steering map (Eq. 49) and curvature (Eq. 50)."""

import math

import pytest

from core.steering_input import (
    DEFAULT_STEERING_MAP,
    STANDSTILL_SPEED,
    SteeringMap,
    curvature,
    yaw_rate_demand,
)

pytestmark = pytest.mark.unit

MAP = {"free_travel": 0.1, "max_angle": 2.1, "max_yaw_rate": 0.5}


def demand(angle: float) -> float:
    return yaw_rate_demand(angle, **MAP)


@pytest.mark.parametrize("angle", [0.0, 0.05, -0.05, 0.1, -0.1])
def test_dead_band_gives_no_yaw(angle):
    assert demand(angle) == 0.0


def test_just_outside_dead_band_turns_a_little():
    assert demand(0.1 + 0.02) == pytest.approx(0.02 / 2.0 * 0.5, rel=1e-12)
    assert demand(0.1 + 1e-9) > 0.0


def test_linear_range_follows_eq_49():
    midpoint = 0.1 + (2.1 - 0.1) / 2
    assert demand(midpoint) == pytest.approx(0.25, rel=1e-12)  # half of max_yaw_rate
    quarter = 0.1 + (2.1 - 0.1) / 4
    assert demand(quarter) == pytest.approx(0.125, rel=1e-12)
    # equal steps of angle give equal steps of yaw rate
    steps = [demand(0.1 + k * 0.4) for k in range(6)]
    diffs = [b - a for a, b in zip(steps, steps[1:], strict=False)]
    assert diffs == pytest.approx([0.1] * 5, rel=1e-12)


@pytest.mark.parametrize("angle", [0.05, 0.3, 1.1, 2.0, 2.1, 2.11])
def test_map_is_odd(angle):
    assert demand(-angle) == -demand(angle)


def test_positive_angle_is_left_turn():
    assert demand(1.0) > 0.0 and demand(-1.0) < 0.0


def test_saturates_at_end_stop_and_rejects_beyond_tolerance():
    assert demand(2.1) == pytest.approx(0.5, rel=1e-12)
    assert demand(2.1 * 1.005) == 0.5  # within 1 % past the end stop: saturated
    assert demand(-2.1 * 1.01) == -0.5
    with pytest.raises(ValueError, match="wheel_angle"):
        demand(2.1 * 1.02)
    with pytest.raises(ValueError, match="wheel_angle"):
        demand(-2.5)


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"free_travel": -0.01}, "free_travel"),
        ({"free_travel": math.nan}, "free_travel"),
        ({"max_angle": 0.1}, "max_angle"),
        ({"max_angle": 0.05}, "max_angle"),
        ({"max_yaw_rate": 0.0}, "max_yaw_rate"),
        ({"max_yaw_rate": math.inf}, "max_yaw_rate"),
    ],
)
def test_bad_map_parameters_name_the_field(changes, name):
    with pytest.raises(ValueError, match=name):
        yaw_rate_demand(0.5, **{**MAP, **changes})
    with pytest.raises(ValueError, match=name):
        SteeringMap(**{**MAP, **changes})


@pytest.mark.parametrize("angle", [math.nan, math.inf, "0.3", None])
def test_bad_wheel_angle_is_rejected(angle):
    with pytest.raises(ValueError, match="wheel_angle"):
        demand(angle)


def test_zero_free_travel_is_a_plain_linear_map():
    assert yaw_rate_demand(1.0, free_travel=0.0, max_angle=2.0, max_yaw_rate=0.4) == 0.2


def test_curvature_is_eq_50():
    assert curvature(5.0, 0.1) == pytest.approx(1 / 50, rel=1e-12)  # 50 m radius at 5 m/s
    assert curvature(5.0, -0.1) == pytest.approx(-1 / 50, rel=1e-12)
    assert curvature(10.0, 0.0) == 0.0


def test_curvature_is_zero_standing_still():
    assert curvature(0.0, 0.4) == 0.0
    assert curvature(STANDSTILL_SPEED * 0.99, 0.4) == 0.0
    assert curvature(-STANDSTILL_SPEED * 0.99, -0.4) == 0.0
    assert curvature(STANDSTILL_SPEED, 0.4) == pytest.approx(0.4 / STANDSTILL_SPEED)


def test_reversing_keeps_yaw_rate_equal_to_curvature_times_speed():
    kappa = curvature(-2.0, 0.1)
    assert kappa == pytest.approx(-0.05)
    assert kappa * -2.0 == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("speed", "yaw", "name"), [(math.nan, 0.1, "speed"), (1.0, math.inf, "yaw_rate")]
)
def test_curvature_rejects_non_finite(speed, yaw, name):
    with pytest.raises(ValueError, match=name):
        curvature(speed, yaw)


def test_steering_map_matches_function_and_inverts():
    steering = SteeringMap(**MAP)
    for angle in (-2.1, -1.0, -0.1, 0.0, 0.3, 1.7, 2.1):
        assert steering.yaw_rate(angle) == demand(angle)
    for yaw in (-0.5, -0.2, 0.01, 0.25, 0.5):
        assert steering.yaw_rate(steering.wheel_angle_for(yaw)) == pytest.approx(yaw, rel=1e-12)
    assert steering.wheel_angle_for(0.0) == 0.0
    with pytest.raises(ValueError, match="yaw_rate"):
        steering.wheel_angle_for(0.6)


def test_default_map_reaches_the_papers_turn():
    # §5.2: 5 m/s on a 50 m radius needs 0.1 rad/s, well inside the default range
    angle = DEFAULT_STEERING_MAP.wheel_angle_for(5.0 / 50.0)
    assert DEFAULT_STEERING_MAP.free_travel < angle < DEFAULT_STEERING_MAP.max_angle
    assert curvature(5.0, DEFAULT_STEERING_MAP.yaw_rate(angle)) == pytest.approx(0.02)

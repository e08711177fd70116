"""Safety limits: every limit trips with a message naming it; a safe sample passes."""

from __future__ import annotations

import math

import pytest

from core.bench_interface import BenchSample
from core.pair import Pair
from core.safety import SafetyLimits, check_sample

pytestmark = pytest.mark.unit

LIMITS = SafetyLimits()


def sample(speed=(17.5, 17.5), torque=(5_000.0, 5_000.0), time=1.0, faults=()) -> BenchSample:
    return BenchSample(time, Pair(*speed), Pair(*torque), 0.0, faults)


def test_a_normal_sample_passes() -> None:
    assert check_sample(sample(), LIMITS, 0.3, now=1.0) is None
    assert check_sample(sample(speed=(-60.0, 60.0)), LIMITS, -5.0, now=1.04) is None  # edges


@pytest.mark.parametrize(
    ("changes", "sync", "now", "kind", "words"),
    [
        ({"faults": ("drive_fault:left",)}, 0.0, 1.0, "fault", "drive_fault:left"),
        ({"time": 0.9}, 0.0, 1.0, "fault", "stale feedback: sample is 100.0 ms old"),
        ({"speed": (17.5, math.nan)}, 0.0, 1.0, "fault", "right sensor reading is not finite"),
        ({"torque": (math.inf, 0.0)}, 0.0, 1.0, "fault", "left sensor reading is not finite"),
        ({"speed": (61.0, 17.5)}, 0.0, 1.0, "limit_trip", "left speed 61.00 rad/s beyond"),
        ({"torque": (0.0, -40_001.0)}, 0.0, 1.0, "limit_trip", "right torque -40001 N·m"),
        ({}, 5.01, 1.0, "limit_trip", "sync error 5.01 rad/s beyond the limit ±5 rad/s"),
        ({}, math.nan, 1.0, "limit_trip", "sync error nan"),
    ],
)
def test_each_limit_trips_and_says_which(changes, sync, now, kind, words) -> None:
    trip = check_sample(sample(**changes), LIMITS, sync, now=now)
    assert trip is not None and trip[0] == kind and words in trip[1]


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="SafetyLimits.max_speed: must be > 0"):
        SafetyLimits(max_speed=0.0)
    with pytest.raises(ValueError, match="max_torque"):
        SafetyLimits(max_torque=math.nan)

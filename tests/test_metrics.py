"""Run metrics on traces whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.metrics import (
    limit_failures,
    relative_error_pct,
    response_lags,
    run_metrics,
    step_response_times,
    sync_deviation,
)
from core.profiles import preset

pytestmark = pytest.mark.unit

DT = 0.001


def synthetic_trace(seconds: float = 6.0, lag: float = 0.025) -> dict[str, np.ndarray]:
    """Targets that start ramping at 1 s and then curve; measured = target delayed by ``lag``."""
    t = np.arange(0.0, seconds, DT)
    def target(x):
        return 10.0 + 2.0 * np.clip(x - 1.0, 0, None) ** 1.5
    trace = {"time": t}
    for side, scale in (("_l", 1.0), ("_r", 1.1)):
        trace["target_speed" + side] = scale * target(t)
        trace["speed" + side] = scale * target(t - lag)
        trace["road_load" + side] = np.full_like(t, 1000.0 * scale)
        trace["torque" + side] = np.full_like(t, 1010.0 * scale)  # 1 % above the road load
    trace["sync_error"] = np.where(t > t[-1] - 1.0, 0.01, 0.2 * np.sin(t))
    return trace


def test_sync_deviation_is_the_max_and_the_mean_over_the_last_second() -> None:
    peak, final = sync_deviation(synthetic_trace())
    assert peak == pytest.approx(0.2, abs=1e-3)
    assert final == pytest.approx(0.01)


def test_table_1_error_compares_the_means() -> None:
    assert relative_error_pct(np.array([17.77]), np.array([18.03])) == pytest.approx(1.442, 1e-3)
    assert math.isnan(relative_error_pct(np.array([]), np.array([])))


def test_response_lag_finds_a_known_delay() -> None:
    lags = response_lags(synthetic_trace(lag=0.025), DT)
    assert lags.size > 10
    np.testing.assert_allclose(lags, 0.025, atol=0.0011)


def test_step_response_time_of_a_first_order_lag_is_its_time_constant() -> None:
    t = np.arange(0.0, 2.0, DT)
    reference = np.where(t < 0.5, 0.0, np.where(t < 1.25, 1.0, -0.5))
    measured = np.zeros_like(t)
    for k in range(1, t.size):  # exact discretisation of tau = 30 ms
        measured[k] = reference[k - 1] + (measured[k - 1] - reference[k - 1]) * math.exp(-DT / 0.03)
    times = step_response_times(t, reference, measured)
    np.testing.assert_allclose(times, 0.030, atol=0.0015)


def test_metrics_judge_the_profiles_limits() -> None:
    profile = preset("straight").replace(stable_phase={"start": 2.0, "end": 6.0},
                                         limits={"max_torque_error_pct": 0.5})
    metrics = run_metrics(synthetic_trace(), profile)
    assert metrics["torque_error_pct"]["left"] == pytest.approx(1.0)
    assert metrics["speed_error_pct"]["right"] > 0
    assert not metrics["passed"]
    assert metrics["failures"] == [
        "torque_error_pct.left = 1 % exceeds the limit 0.5 %",
        "torque_error_pct.right = 1 % exceeds the limit 0.5 %",
    ]  # speed (0.6 %) within 2.5 %, sync 0.2 within 0.5, response 25 ms within 100
    relaxed = profile.replace(limits={"max_torque_error_pct": None, "max_speed_error_pct": None,
                                      "max_sync_error": None, "max_response_time_ms": None})
    assert limit_failures(metrics, relaxed) == []

"""Run metrics on traces whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.measurements import Measurement, judged, verdict
from core.metrics import (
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


def outcomes(metrics: dict) -> dict[str, tuple[str, str | None]]:
    return {m["name"]: (m["outcome"], m["reason"]) for m in metrics["measurements"]}


def test_metrics_judge_the_profiles_limits() -> None:
    profile = preset("straight").replace(
        stable_phase={"start": 2.0, "end": 6.0},
        limits={"max_torque_error_pct": 0.5, "max_torque_error_fs_pct": 0.03,
                "max_speed_error_fs_pct": 0.5,  # the 25 ms lag on a ramp: 0.21 % FS
                "full_scale_torque": 1000.0 / 0.2},  # road load 1000 N·m = 20 % of full scale
    )
    metrics = run_metrics(synthetic_trace(), profile)
    assert metrics["torque_error_pct"]["left"] == pytest.approx(1.0)
    assert metrics["torque_error_fs_pct"]["left"] == pytest.approx(10 / 5000 * 100)  # 0.2 % FS
    assert metrics["speed_error_pct"]["right"] > 0
    assert metrics["verdict"] == "fail" and not metrics["passed"]
    assert metrics["failures"] == [
        "torque_accuracy_fs.left = 0.2 % FS > 0.03 % FS",
        "torque_accuracy_fs.right = 0.22 % FS > 0.03 % FS",
        "torque_error_table1.left = 1 % > 0.5 %",
        "torque_error_table1.right = 1 % > 0.5 %",
    ]  # speed within its limits, sync 0.2 within 0.5, response 25 ms within 100
    for m in metrics["measurements"]:
        assert set(m) == {"name", "value", "unit", "low", "high", "outcome", "reason"}
    off = {key: None for key in ("max_torque_error_pct", "max_speed_error_pct",
                                 "max_speed_error_fs_pct", "max_torque_error_fs_pct",
                                 "max_sync_error", "max_response_time_ms",
                                 "max_overruns", "max_lateness_p99_ms")}
    relaxed = run_metrics(synthetic_trace(), profile.replace(limits=off))
    assert relaxed["verdict"] == "not judged" and relaxed["failures"] == []
    assert {reason for _, reason in outcomes(relaxed).values()} == {"switched off"}


def test_table_1_error_is_not_judged_on_a_signal_near_zero() -> None:
    profile = preset("straight").replace(stable_phase={"start": 2.0, "end": 6.0},
                                         limits={"max_torque_error_pct": 0.5,
                                                 "max_speed_error_fs_pct": 0.5})
    metrics = run_metrics(synthetic_trace(), profile)  # 1000 N·m of a 30 kN·m full scale
    outcome, reason = outcomes(metrics)["torque_error_table1.left"]
    assert outcome == "not judged" and reason.startswith("signal too small to judge")
    assert outcomes(metrics)["torque_accuracy_fs.left"][0] == "pass"  # 10 N·m = 0.03 % FS
    assert metrics["verdict"] == "pass"


def test_an_aborted_run_is_judged_on_what_it_reached() -> None:
    trace = {name: values[:3000] for name, values in synthetic_trace().items()}  # 3 s of 6
    trace["speed_l"] = trace["speed_l"].copy()
    trace["speed_l"][-100:] = math.nan  # the sensor died before the abort
    profile = preset("straight").replace(stable_phase={"start": 2.0, "end": 6.0})
    metrics = run_metrics(trace, profile, "aborted")
    got = outcomes(metrics)
    for name in ("speed_accuracy_fs.left", "torque_error_table1.right", "speed_error_table1.left"):
        assert got[name] == ("not judged", "phase not reached")
    assert got["sync_deviation_max"][0] == "pass"
    assert metrics["status"] == "aborted"
    assert metrics["verdict"] == "pass" and metrics["failures"] == []  # no fail from NaN
    assert metrics["passed"] is False  # the verdict is on what it reached; it never completed


def test_an_empty_run_is_not_judged() -> None:
    empty = {name: values[:0] for name, values in synthetic_trace().items()}
    metrics = run_metrics(empty, preset("straight"), "failed")
    assert metrics["verdict"] == "not judged"
    assert all(m["outcome"] == "not judged" for m in metrics["measurements"])


def test_response_time_counts_only_windows_inside_a_commanded_ramp() -> None:
    trace = synthetic_trace(lag=0.025)
    commanded = trace["time"] < 3.0
    lags = response_lags(trace, DT, commanded)
    assert 0 < lags.size < response_lags(trace, DT).size
    assert response_lags(trace, DT, np.zeros_like(commanded)).size == 0


def test_verdict_rule() -> None:
    ok, bad = judged("a", 1.0, "m", high=2.0), judged("b", 3.0, "m", high=2.0)
    missing = judged("c", math.nan, "m", high=2.0)
    assert (ok.outcome, bad.outcome, missing.outcome) == ("pass", "fail", "not judged")
    assert missing.reason == "no data"
    assert verdict([ok, missing]) == "pass"
    assert verdict([ok, bad, missing]) == "fail"
    assert verdict([missing]) == verdict([]) == "not judged"
    assert judged("d", 1.0, "m", low=2.0).outcome == "fail"
    assert bad.failure_text() == "b = 3 m > 2 m"
    assert Measurement("e", math.nan, "m").to_dict()["value"] is None
    with pytest.raises(ValueError, match="f.low"):
        judged("f", 1.0, "m", low=3.0, high=2.0)


def test_a_limit_on_an_unknown_measurement_is_refused_with_its_path() -> None:
    with pytest.raises(ValueError, match="limits.max_sync_err"):
        preset("straight").replace(limits={"max_sync_err": 0.5})
    with pytest.raises(ValueError, match="limits.table1_min_share_pct"):
        preset("straight").replace(limits={"table1_min_share_pct": 120})


def lateness(p99_s: float, overruns: int) -> dict:
    """A real-time run's clock statistics, as the worker sends them (seconds, counts)."""
    return {"lateness_p50": p99_s / 4, "lateness_p99": p99_s, "lateness_p999": p99_s * 2,
            "lateness_max": p99_s * 5, "overruns": overruns, "cycles": 6000}


def test_loop_timing_is_judged_on_real_time_runs_only() -> None:
    profile = preset("straight").replace(limits={"max_overruns": 3, "max_lateness_p99_ms": 0.5})
    virtual = outcomes(run_metrics(synthetic_trace(), profile))
    assert virtual["loop_overruns"] == ("not judged", "virtual clock")
    assert virtual["loop_lateness_p99"] == ("not judged", "virtual clock")

    kept = run_metrics(synthetic_trace(), profile, timing=lateness(0.0002, 3))
    assert outcomes(kept)["loop_overruns"] == ("pass", None)  # 3 <= 3
    assert outcomes(kept)["loop_lateness_p99"] == ("pass", None)  # 0.2 ms <= 0.5 ms

    late = run_metrics(synthetic_trace(), profile, timing=lateness(0.0008, 4))
    assert late["verdict"] == "fail"
    assert "loop_overruns = 4 periods > 3 periods" in late["failures"]
    assert "loop_lateness_p99 = 0.8 ms > 0.5 ms" in late["failures"]


def test_default_timing_limits_judge_lateness_and_leave_overruns_off() -> None:
    metrics = run_metrics(synthetic_trace(), preset("straight"), timing=lateness(0.003, 50))
    assert outcomes(metrics)["loop_overruns"] == ("not judged", "switched off")
    assert outcomes(metrics)["loop_lateness_p99"] == ("fail", None)  # 3 ms > 2 ms

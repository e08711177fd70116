"""The two-layer loop closed over the emulated bench in virtual time: behaviour, not shapes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.bench_interface import VirtualClock
from core.loop import TRACE_COLUMNS, LoopResult, lower_layer_config, run_loop
from core.metrics import run_metrics
from core.profiles import TestProfile, preset
from core.safety import SafetyLimits
from drivers.emulated import DriveFault
from drivers.profile_bench import emulated_bench_for

pytestmark = pytest.mark.unit


def run(profile: TestProfile, **options) -> LoopResult:
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    return run_loop(profile, bench, clock, **options)


def window(trace: dict, start: float, end: float) -> np.ndarray:
    return (trace["time"] >= start) & (trace["time"] < end)


def tracking_error(trace: dict, side: str) -> np.ndarray:
    return trace[f"speed_{side}"] - trace[f"target_speed_{side}"]


PULSE = preset("pulse-disturbance").replace(duration=16.0, segments=[
    {"start": 0.0, "end": 5.0, "speed": 5.0}, {"start": 5.0, "end": 16.0, "speed": 5.0}])
DELAY = preset("delay-disturbance").replace(duration=14.0, segments=[
    {"start": 0.0, "end": 10.0, "speed": 2.0}, {"start": 10.0, "end": 14.0, "acceleration": 1.0}])


@pytest.fixture(scope="module")
def pulse_runs() -> dict[bool, LoopResult]:
    return {ccc: run(PULSE, cross_coupling=ccc) for ccc in (False, True)}


@pytest.fixture(scope="module")
def delay_runs() -> dict[bool, LoopResult]:
    return {ccc: run(DELAY, cross_coupling=ccc) for ccc in (False, True)}


def test_the_trace_records_every_channel_at_the_lower_rate(pulse_runs) -> None:
    trace = pulse_runs[True].trace
    assert set(trace) == set(TRACE_COLUMNS)
    assert trace["time"].size == 16_000
    np.testing.assert_allclose(np.diff(trace["time"]), 0.001, atol=1e-9)
    # the upper layer's channels are held between its 10 ms steps
    changes = np.flatnonzero(np.diff(trace["road_load_l"]) != 0) + 1
    assert changes.size > 100 and np.all(changes % 10 == 0)


def test_cross_coupling_shrinks_the_sync_error_of_a_torque_pulse(pulse_runs) -> None:
    during = window(pulse_runs[True].trace, 13.7, 15.5)
    peak = {ccc: np.abs(r.trace["sync_error"][during]).max() for ccc, r in pulse_runs.items()}
    assert peak[False] > 0.15  # paper, Figure 10A: about 0.3 rad/s
    assert peak[True] < peak[False] / 2.5  # paper: 0.04 rad/s


def test_cross_coupling_removes_the_lasting_sync_error_of_a_delay(delay_runs) -> None:
    lasting = window(delay_runs[True].trace, 12.0, 14.0)
    mean = {ccc: np.abs(r.trace["sync_error"][lasting]).mean() for ccc, r in delay_runs.items()}
    # a side that tracks 0.1 s late on a 1 m/s² ramp lags a·τ/r = 0.35 rad/s (paper: 0.38)
    assert mean[False] == pytest.approx(0.35, abs=0.06)
    assert mean[True] < mean[False] / 5  # paper: converges to 0


def test_a_pulse_on_one_side_reaches_the_other_only_through_the_coupling(pulse_runs) -> None:
    during = window(pulse_runs[True].trace, 13.7, 15.5)
    deviation = {
        (ccc, side): np.abs(tracking_error(r.trace, side)[during]).max()
        for ccc, r in pulse_runs.items() for side in ("l", "r")
    }
    quiet = window(pulse_runs[True].trace, 10.0, 13.0)
    noise = np.abs(tracking_error(pulse_runs[False].trace, "r")[quiet]).max()
    assert deviation[(False, "l")] > 0.15
    assert deviation[(False, "r")] < 1.5 * noise  # the right side does not notice
    assert deviation[(True, "r")] > 3 * deviation[(False, "r")]  # it follows the left


def test_tracking_converges_after_the_start_up_step(pulse_runs) -> None:
    trace = pulse_runs[True].trace
    for side in ("l", "r"):
        error = np.abs(tracking_error(trace, side))
        assert error[window(trace, 0.0, 2.0)].max() > 0.05  # the start-up is a real step
        assert error[window(trace, 10.0, 13.0)].mean() < 0.01


def test_the_same_seed_gives_the_same_trace_and_another_seed_another() -> None:
    short = PULSE.replace(duration=3.0, segments=[{"start": 0.0, "end": 3.0, "speed": 3.0}],
                          disturbances=[])
    first, again = run(short).trace, run(short).trace
    other = run(short.replace(seed=1)).trace
    for name in TRACE_COLUMNS:
        np.testing.assert_array_equal(first[name], again[name])
    assert np.mean(first["speed_l"] != other["speed_l"]) > 0.9


def saturating_pulse() -> TestProfile:
    """A pulse that pushes the shaft forward harder than the controller's 4 kN·m clip (below)
    can hold; a profile's pulse stays within its own control.max_torque."""
    return PULSE.replace(
        duration=12.0,
        segments=[{"start": 0.0, "end": 12.0, "speed": 5.0}],
        initial_speed=5.0,
        disturbances=[{"type": "torque-pulse", "side": "left", "amplitude": -6_000.0,
                       "start": 8.0, "duration": 1.0}],
    )


def test_anti_windup_holds_under_torque_saturation() -> None:
    profile = saturating_pulse()
    config = lower_layer_config(profile)
    held = replace(config, bench=replace(config.bench, max_torque=4_000.0))
    wound = replace(held, tracking=replace(config.tracking, anti_windup=False))
    results = {"held": run(profile, lower_config=held).trace,
               "wound": run(profile, lower_config=wound).trace}
    after = window(results["held"], 9.5, 10.5)  # from 0.5 s after the pulse
    undershoot = {}
    for name, trace in results.items():
        saturated = window(trace, 8.3, 9.0)
        assert np.all(trace["command_l"][saturated] == 4_000.0)  # braking as hard as it can
        undershoot[name] = -tracking_error(trace, "l")[after].min()  # below target after
    # measured: 0.13 rad/s held, 0.39 rad/s with the integrator wound up during the clip
    assert undershoot["held"] < 0.2
    assert undershoot["wound"] > 2 * undershoot["held"]


def test_a_safety_trip_stops_the_bench_and_keeps_the_data(pulse_runs) -> None:
    events = []
    clock = VirtualClock()
    bench = emulated_bench_for(PULSE, clock)
    result = run_loop(PULSE, bench, clock, cross_coupling=False,
                      safety=SafetyLimits(max_sync_error=0.1), on_event=events.append)
    assert result.status == "failed"
    trip = [e for e in result.events if e.kind == "limit_trip"]
    assert len(trip) == 1 and "sync error" in trip[0].message
    assert 13.75 < trip[0].time < 14.5
    assert result.trace["time"][-1] == pytest.approx(trip[0].time - 0.001)
    assert bench.stopped and events == result.events
    # nothing recorded before the trip is lost: it equals the full run's first part
    full = pulse_runs[False].trace
    n = result.trace["time"].size
    np.testing.assert_array_equal(result.trace["speed_l"], full["speed_l"][:n])


def test_a_drive_fault_and_a_stop_request_end_the_run() -> None:
    profile = PULSE.replace(duration=3.0, segments=[{"start": 0.0, "end": 3.0, "speed": 3.0}],
                            disturbances=[])
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    bench.inject(DriveFault("right", 1.0))
    result = run_loop(profile, bench, clock)
    assert result.status == "failed"
    assert any(e.kind == "fault" and "drive_fault:right" in e.message for e in result.events)

    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    stop = {"reason": None}

    def progress(t: float) -> None:
        if t >= 2.0:
            stop["reason"] = "estop: operator"

    result = run_loop(profile, bench, clock, stop_request=lambda: stop["reason"],
                      progress=progress)
    assert result.status == "aborted" and bench.stopped
    assert [e.kind for e in result.events][-2:] == ["estop", "end"]
    assert result.trace["time"][-1] == pytest.approx(2.0, abs=0.011)


def test_blocks_stream_every_row_once_and_metrics_judge_the_limits(pulse_runs) -> None:
    profile = PULSE.replace(duration=2.0, segments=[{"start": 0.0, "end": 2.0, "speed": 3.0}],
                            disturbances=[])
    blocks: list[list[tuple]] = []
    result = run(profile, on_block=blocks.append, block_steps=300)
    rows = [row for block in blocks for row in block]
    assert [len(b) for b in blocks] == [300] * 6 + [200]
    np.testing.assert_array_equal(np.array(rows)[:, 0], result.trace["time"])

    metrics = run_metrics(pulse_runs[False].trace, PULSE.replace(
        limits={"max_sync_error": 0.1}), "completed")
    assert not metrics["passed"]
    assert any(f.startswith("sync_deviation_max") for f in metrics["failures"])


def test_torque_mode_runs_the_eq_9_commands() -> None:
    profile = PULSE.replace(duration=6.0, segments=[{"start": 0.0, "end": 6.0, "speed": 3.0}],
                            initial_speed=3.0, disturbances=[],
                            control=PULSE.control.replace(mode="torque"))
    trace = run(profile).trace
    late = window(trace, 4.0, 6.0)
    # torque mode: no cross-coupling correction; the command follows Eq. 9 around T_l
    assert np.all(trace["correction"] == 0.0)
    assert np.mean(trace["command_l"][late]) == pytest.approx(
        np.mean(trace["road_load_l"][late]), abs=200.0)
    assert np.abs(tracking_error(trace, "l")[late]).mean() < 0.5

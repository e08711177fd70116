"""The compiled lower-layer periods (issue 18, core/lower_periods.py with the emulated bench's
``period_runner``) give the runs of the per-period path: every period through read() and
write(), as on any bench (``run_loop(compiled_periods=False)``).

Tolerance: the tests/test_loop_reference.py one, 1e-9 of each channel's largest magnitude. The
compiled periods run core.control's and the plant's own kernels in the loop's order, so today
the traces are bit-identical; the tolerance only leaves room for a compiler that rounds the
same expression differently inside a bigger function. Events (kind, time, message) and the rows
handed to ``on_block`` must be the same.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.bench_interface import VirtualClock
from core.loop import TRACE_COLUMNS, LoopResult, run_loop
from core.profiles import SensorBias, TestProfile, preset
from core.safety import SafetyLimits
from drivers.emulated import DriveFault, EmulatedBench, EmulatorParams
from drivers.profile_bench import emulated_bench_for
from tests.test_loop_reference import _assert_close

pytestmark = pytest.mark.unit

SHORT_RAMP = preset("ramp-steering").replace(duration=4.0, segments=[
    {"start": 0.0, "end": 4.0, "speed": 5.0, "curvature": 0.02, "slope_deg": 10.0,
     "heading_mode": "follow-yaw"}], disturbances=[
    {"type": "torque-pulse", "side": "left", "amplitude": 2000.0, "start": 1.0034,
     "duration": 0.5}])  # fmt: skip


def _run(profile: TestProfile, compiled: bool, inject=(), params=None,
         **options) -> tuple[LoopResult, list]:
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock, params)
    for disturbance in inject:
        bench.inject(disturbance)
    blocks: list = []
    result = run_loop(profile, bench, clock, compiled_periods=compiled,
                      on_block=blocks.append, **options)
    return result, blocks


def _table(result: LoopResult) -> np.ndarray:
    return np.column_stack([result.trace[column] for column in TRACE_COLUMNS])


def _assert_same_runs(profile: TestProfile, inject=(), params=None, **options) -> LoopResult:
    (compiled, compiled_blocks), (python, python_blocks) = (
        _run(profile, flag, inject, params, block_steps=7, **options) for flag in (True, False))
    assert compiled.status == python.status
    assert compiled.end_time == python.end_time
    assert compiled.events == python.events
    _assert_close(_table(compiled), _table(python))
    assert [len(b) for b in compiled_blocks] == [len(b) for b in python_blocks]
    _assert_close(np.array(sum(compiled_blocks, []), dtype=float),
                  np.array(sum(python_blocks, []), dtype=float))
    return compiled


@pytest.mark.parametrize("name", ["delay-disturbance", "pulse-disturbance"])
def test_compiled_periods_give_the_per_period_runs_of_the_presets(name):
    assert _assert_same_runs(preset(name)).status == "completed"


def test_a_turn_with_a_pulse_edge_inside_a_block_and_sensor_bias_runs_the_same():
    # on the substep grid where a period ends (read at 2.005 s sees it) and off it (the pulse)
    bias = SensorBias(channel="torque", side="right", value=300.0, start=2.005)
    _assert_same_runs(SHORT_RAMP, inject=[bias])


def test_a_driver_off_the_upper_step_grid_and_a_500_hz_lower_layer_run_the_same():
    # the driver's updates fall inside blocks (the runner hands those periods back), and each
    # period integrates four substeps
    profile = SHORT_RAMP.replace(control=SHORT_RAMP.control.replace(lower_rate_hz=500.0))
    base = EmulatorParams()
    params = replace(base, vehicle=replace(base.vehicle, driver_period=0.0035))
    assert _assert_same_runs(profile, params=params).status == "completed"


def test_a_safety_trip_inside_a_block_ends_the_run_at_the_same_period():
    result = _assert_same_runs(SHORT_RAMP, safety=SafetyLimits(max_torque=17_800.0))
    assert result.status == "failed"
    assert [e.kind for e in result.events][-2:] == ["limit_trip", "end"]
    assert round(result.end_time * 1000) % 10 != 0  # inside a block, not at an upper step


def test_a_safety_trip_at_an_upper_step_ends_the_run_at_that_step():
    # the runner reads an upper step's sample ahead only within the limits: a sample beyond
    # one is read again in Python, and check_sample words the trip before the upper step runs.
    # The limit: between the largest flange torque before an upper step's period and its own.
    free, _ = _run(SHORT_RAMP, False)
    torque = np.maximum(np.abs(free.trace["torque_l"]), np.abs(free.trace["torque_r"]))
    record = np.maximum.accumulate(torque)
    k = next(k for k in range(1010, len(torque), 10) if torque[k] > record[k - 1])
    limit = (record[k - 1] + torque[k]) / 2
    result = _assert_same_runs(SHORT_RAMP, safety=SafetyLimits(max_torque=limit))
    assert result.status == "failed"
    assert [e.kind for e in result.events][-2:] == ["limit_trip", "end"]
    assert round(result.end_time * 1000) == k  # the upper step's period


def test_a_drive_fault_inside_a_block_ends_the_run_at_the_same_period():
    result = _assert_same_runs(SHORT_RAMP, inject=[DriveFault(side="left", start=1.5063)])
    assert result.status == "failed" and result.end_time == pytest.approx(1.507)


def test_a_stop_request_and_keep_trace_false_give_the_same_blocks():
    def stop_at_2s():
        return "abort: operator" if clock_time[0] >= 2.0 else None

    clock_time = [0.0]
    results = []
    for compiled in (True, False):
        clock = VirtualClock()
        bench = emulated_bench_for(SHORT_RAMP, clock)
        blocks: list = []
        result = run_loop(SHORT_RAMP, bench, clock, compiled_periods=compiled,
                          on_block=blocks.append, block_steps=13, keep_trace=False,
                          stop_request=stop_at_2s,
                          progress=lambda t: clock_time.__setitem__(0, t))
        assert result.trace is None and result.status == "aborted"
        results.append((result.events, np.array(sum(blocks, []), dtype=float)))
        clock_time[0] = 0.0
    assert results[0][0] == results[1][0]
    assert len(results[0][1]) == 2010  # polled before progress: the step at 2.01 s stops
    _assert_close(results[0][1], results[1][1])


def test_a_halt_at_an_upper_step_stops_both_paths_alike():
    results = []
    for compiled in (True, False):
        clock = VirtualClock()
        bench = emulated_bench_for(SHORT_RAMP, clock)

        def halt_at_1s(t, bench=bench):
            if t >= 1.0:
                bench.halt()

        results.append(run_loop(SHORT_RAMP, bench, clock, compiled_periods=compiled,
                                progress=halt_at_1s))
        assert bench.stopped and bench.stop_time == pytest.approx(1.0)
    _assert_close(_table(results[0]), _table(results[1]))


def test_the_runner_is_offered_only_on_the_benchs_own_virtual_clock():
    clock = VirtualClock()
    bench = EmulatedBench(clock)
    assert bench.period_runner(clock) is not None
    assert bench.period_runner(VirtualClock()) is None  # not the clock the plant runs on

    class OtherClock(VirtualClock):  # e.g. a clock that also sleeps: not known to be virtual
        pass

    other = OtherClock()
    assert EmulatedBench(other).period_runner(other) is None

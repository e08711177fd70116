"""The compiled upper step and the compiled lower-layer periods (issue 18) keep the loop's
traces: against the recorded traces (tests/data/loop_reference.npz, see tests/trace_reference.py)
and against the upper layer's Python path run now, step for step in the upper layer's own terms
too. (tests/test_lower_periods.py holds the compiled periods to the per-period path.)

Tolerance: relative 1e-9 of each channel's largest magnitude (absolute 1e-9 for channels that are
all zero). The compiled step does the same IEEE operations in the same order, so today the
traces are bit-identical; the tolerance leaves room for a libm or LLVM that rounds a sin/exp
differently in the last bit, which a closed loop may amplify, but not for any change of model.
That happened once: in the venv as reinstalled on 16 Dec 2026 at 21:57 (numpy 2.4.6, scipy
1.17.1, numba 0.68.1; the first recording was made at 19:46, most likely with other builds) the
unchanged code of that day no longer matched the first recording of ramp-steering (the driver's
steering angle differed in its last bit from 0.388 s on, grown by the closed loop to 1.3e-4 of
range in 60 s; delay-disturbance still matched bit for bit), so the reference was recorded
again with the code just before the compiled periods (commit 5e3fa09) in this venv.
"""

import math

import numpy as np
import pytest

from core.bench_interface import BenchSample, VirtualClock
from core.loop import TRACE_COLUMNS, run_loop
from core.pair import Pair
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.profiles import preset
from core.upper import FLAG_BAD_SAMPLE, Terrain, UpperConfig, UpperLayer
from drivers.profile_bench import emulated_bench_for
from tests.trace_reference import REFERENCE_FILE, REFERENCE_PRESETS, STRIDE

pytestmark = pytest.mark.unit

RELATIVE = 1e-9


def _table(name: str, compiled: bool, columns=TRACE_COLUMNS) -> np.ndarray:
    profile = preset(name)
    clock = VirtualClock()
    result = run_loop(profile, emulated_bench_for(profile, clock), clock, compiled_upper=compiled)
    assert result.status == "completed"
    return np.column_stack([result.trace[column] for column in columns])


def _assert_close(actual: np.ndarray, expected: np.ndarray, columns=TRACE_COLUMNS) -> None:
    scale = np.maximum(np.nan_to_num(np.abs(expected)).max(axis=0), 1.0)
    worst = np.nan_to_num(np.abs(actual - expected) / scale).max(axis=0)
    same_nan = np.isnan(actual) == np.isnan(expected)
    bad = [f"{columns[i]}: {worst[i]:.2e}" for i in np.flatnonzero(worst > RELATIVE)]
    bad += [f"{columns[i]}: NaN where the other is a number"
            for i in np.flatnonzero(~same_nan.all(axis=0))]
    assert not bad, bad


@pytest.mark.parametrize("name", REFERENCE_PRESETS)
def test_the_compiled_loop_reproduces_the_recorded_reference_trace(name):
    reference = np.load(REFERENCE_FILE)
    # recorded before the chamber channels (NaN without a chamber) joined the trace
    columns = [str(c) for c in reference["columns"]]
    assert set(columns) <= set(TRACE_COLUMNS)
    table = _table(name, compiled=True, columns=columns)
    _assert_close(table[::STRIDE], reference[f"{name}/rows"], columns)
    sums, expected = table.sum(axis=0), reference[f"{name}/sums"]
    # equal_nan: the chamber channels, NaN without a chamber, stay NaN
    assert np.allclose(sums, expected, rtol=RELATIVE, atol=RELATIVE * len(table), equal_nan=True)


def test_the_compiled_and_the_python_upper_path_give_the_same_trace():
    _assert_close(_table("ramp-steering", True), _table("ramp-steering", False))


def _drive(layer: UpperLayer, terrain: Terrain, angles, bad_at=()) -> list:
    """Steps with torques equal to the last road load (+5 % left), a NaN sample at ``bad_at``."""
    out = layer.step(BenchSample(0.0, Pair(17.5, 17.5), Pair(0.0, 0.0), 0.0), terrain)
    outputs = [out]
    for k, angle in enumerate(angles, start=1):
        torque = Pair(out.road_load.left * 1.05, out.road_load.right)
        if k in bad_at:
            torque = Pair(math.nan, torque.right)
        out = layer.step(BenchSample(k * 0.01, Pair(17.5, 17.5), torque, angle), terrain)
        outputs.append(out)
    return outputs


@pytest.mark.parametrize("load_distribution", [True, False])
def test_compiled_steps_equal_python_steps_through_turns_bad_samples_and_adhesion(
    load_distribution,
):
    config = UpperConfig(PAPER_VEHICLE, PAPER_SOIL, load_distribution=load_distribution)
    terrain = Terrain(slope=math.radians(8.0), heading=math.radians(60.0),
                      adhesion=Pair(0.5, 0.45))  # fmt: skip
    angles = np.concatenate([np.linspace(0, 1.5, 60), np.full(40, 1.5), np.linspace(1.5, -1, 50)])
    start = Pair(17.0, 17.0)
    compiled = _drive(UpperLayer(config, start), terrain, angles, bad_at=(30, 31, 90))
    python = _drive(UpperLayer(config, start, compiled=False), terrain, angles, (30, 31, 90))
    assert [o.flags for o in compiled] == [o.flags for o in python]
    assert compiled[30].flags == (FLAG_BAD_SAMPLE,)
    for mine, theirs in zip(compiled, python, strict=True):
        assert mine.case == theirs.case
        for name in ("target_speed", "road_load", "inertia", "compensation_torque",
                     "slip_ratio", "normal_load"):  # fmt: skip
            assert getattr(mine, name) == pytest.approx(getattr(theirs, name), rel=RELATIVE)
        assert mine.transfer_force == pytest.approx(theirs.transfer_force, rel=1e-7, abs=1e-6)
        assert mine.curvature == pytest.approx(theirs.curvature, rel=RELATIVE, abs=1e-15)

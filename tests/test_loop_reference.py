"""The compiled upper step and the compiled lower-layer periods (issue 18) keep the loop's
traces: against the recorded traces (tests/data/loop_reference.npz, see tests/trace_reference.py)
and against the upper layer's Python path run now, step for step in the upper layer's own terms
too. (tests/test_lower_periods.py holds the compiled periods to the per-period path.)

Tolerances, relative to each channel's largest magnitude (absolute for channels that are all
zero). Within one process, compiled against Python: 1e-9. The compiled step does the same IEEE
operations in the same order, so the traces are bit-identical today; 1e-9 leaves room for a
rounding in the last bit, not for any change of model. Against the recording: 1e-2. A recording
is made on one machine with one set of builds, and a last-bit difference elsewhere (numba
compiles for the host's CPU; libm's sin/exp) grows in a closed loop: on 16 Dec 2026 the first
recording (made at 19:46) and the unchanged code of that day on a newly installed venv on an AMD
EPYC host differed in the driver's steering angle in its last bit from 0.388 s on, grown to
1.3e-4 of range in the speeds and torques in 60 s of ramp-steering, 1.0e-3 in the sync error,
2.3e-3 in the small cross-coupling correction (delay-disturbance still matched bit for bit).
The reference was recorded again on that host with the code just before the compiled periods
(commit 5e3fa09). Against a recording the test catches a change of model, not of rounding; that
the compiled paths change nothing is the in-process comparison's job.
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

RELATIVE = 1e-9  # compiled against Python, in this process
RECORDED = 1e-2  # against the recording, made on another host (see above)


def _table(name: str, compiled: bool, columns=TRACE_COLUMNS) -> np.ndarray:
    profile = preset(name)
    clock = VirtualClock()
    result = run_loop(profile, emulated_bench_for(profile, clock), clock, compiled_upper=compiled)
    assert result.status == "completed"
    return np.column_stack([result.trace[column] for column in columns])


def _assert_close(actual: np.ndarray, expected: np.ndarray, columns=TRACE_COLUMNS,
                  relative: float = RELATIVE) -> None:
    scale = np.maximum(np.nan_to_num(np.abs(expected)).max(axis=0), 1.0)
    worst = np.nan_to_num(np.abs(actual - expected) / scale).max(axis=0)
    same_nan = np.isnan(actual) == np.isnan(expected)
    bad = [f"{columns[i]}: {worst[i]:.2e}" for i in np.flatnonzero(worst > relative)]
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
    _assert_close(table[::STRIDE], reference[f"{name}/rows"], columns, RECORDED)
    sums, expected = table.sum(axis=0), reference[f"{name}/sums"]
    # equal_nan: the chamber channels, NaN without a chamber, stay NaN
    assert np.allclose(sums, expected, rtol=RECORDED, atol=RECORDED * len(table), equal_nan=True)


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

"""The loop's part of a lower-layer period as one compiled function (issue 18).

A bench that can run several lower-layer periods in one compiled call (the emulated plant in
virtual time: drivers/emulated.py, ``EmulatedBench.period_runner``) calls ``lower_period``
after each of its reads: the safety limits' normal case (core.safety.check_sample), the lower
layer in speed mode (core.control's kernels, with a profile's command delay between its two
stages, as core/loop.py applies it) and the row's per-period values written into the trace table.
The loop's Python runs the rest at the edges of each block of periods (the upper step, stop
requests, events) and every period the bench hands back (a limit broken, a fault, a disturbance
edge). A runner also reads the next upper step's sample when it can (``read_next``): the loop's
upper step then takes it from ``LowerPeriods.read_sample`` instead of the bench's read(), and the
next call runs that period's lower layer and write with the periods after it, so an upper step
costs Python only its own layer (issue 18). The arithmetic is core.control's own kernels in the
loop's order, so both paths give the same numbers.

``LowerPeriods`` carries the arrays; core does not know the bench behind the runner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numba import njit

from core.bench_interface import BenchSample
from core.control import _commands, _cycle, _references
from core.pair import Pair, tuple_new
from core.profiles import MAX_DELAY_SAMPLES
from core.safety import SafetyLimits

# the loop's variables (LowerPeriods.variables): the upper layer's held targets, the delay in
# periods per side, whether the profile delays at all, the table row of period 0, the safety
# limits, each delay line's write index, the period whose sample was read but not yet run (-1:
# none) and that sample (speeds, torques, steering angle), then the upper step's held channels
# (the rest of a row)
(_TARGET_L, _TARGET_R, _DELAY_L, _DELAY_R, _DELAYED, _ROW0, _MAX_SPEED, _MAX_TORQUE, _MAX_SYNC,
 _INDEX_L, _INDEX_R, _READ, _SAMPLE) = range(13)  # fmt: skip
_HELD = _SAMPLE + 5  # after the sample's five values
ROW_VALUES = 14  # what lower_period computes of a row: time, sample (5), CYCLE_OUTPUTS (8)


@dataclass
class LowerPeriods:
    """The state a compiled run of lower-layer periods shares with the loop (all arrays, so
    that Python periods and compiled ones take turns on the same numbers)."""

    dt: float  # s, the lower-layer period: period k is at k·dt
    control_state: np.ndarray  # LowerLayer's state (rows: outputs, left, right tracker, coupler)
    control_gains: np.ndarray  # LowerLayer's gains (rows: tracker, coupler)
    variables: np.ndarray  # the loop's floats, layout above
    delay_lines: np.ndarray  # (2, MAX_DELAY_SAMPLES + 1): the last speed references per side
    rows: np.ndarray  # the trace table; period k writes row k − variables[_ROW0]

    @classmethod
    def create(cls, dt: float, control_state: np.ndarray, control_gains: np.ndarray,
               safety: SafetyLimits, delayed: bool, rows: np.ndarray) -> LowerPeriods:
        variables = np.zeros(_HELD + rows.shape[1] - ROW_VALUES)
        variables[_DELAYED] = float(delayed)
        variables[_READ] = -1.0
        variables[[_MAX_SPEED, _MAX_TORQUE, _MAX_SYNC]] = (
            safety.max_speed, safety.max_torque, safety.max_sync_error)  # fmt: skip
        delay_lines = np.full((2, MAX_DELAY_SAMPLES + 1), math.nan)
        return cls(dt, control_state, control_gains, variables, delay_lines, rows)

    def hold(self, target: tuple[float, float], delay_steps: tuple[int, int],
             held: tuple[float, ...]) -> None:
        """The upper step's targets, delays and held channels (each row's values after
        ROW_VALUES) for the periods until the next one."""
        variables = self.variables  # element by element: a fancy index costs more than all four
        variables[_TARGET_L], variables[_TARGET_R] = target
        variables[_DELAY_L], variables[_DELAY_R] = delay_steps
        variables[_HELD:] = held

    def read_sample(self, k: int) -> BenchSample | None:
        """The sample of period k if it was read but not yet run (by a runner's ``read_next`` or
        ``store_sample``), as the bench's read() gave it; else None."""
        variables = self.variables
        if variables[_READ] != k:
            return None
        speed_l, speed_r, torque_l, torque_r, angle = variables[_SAMPLE:_HELD].tolist()
        # faults: none (a runner does not run while the bench reports one)
        return tuple_new(BenchSample, (k * self.dt, tuple_new(Pair, (speed_l, speed_r)),
                                       tuple_new(Pair, (torque_l, torque_r)), angle, ()))

    def store_sample(self, k: int, sample: BenchSample) -> None:
        """Period k's sample, read (and checked) by the loop: the runner's next call runs that
        period from it instead of reading the bench again."""
        self.variables[_READ:_HELD] = (k, *sample.sprocket_speed, *sample.sprocket_torque,
                                       sample.steering_angle)  # fmt: skip

    def start_rows(self, first_period: int) -> None:
        """Period ``first_period`` writes row 0 of ``rows`` from now on."""
        self.variables[_ROW0] = first_period

    @property
    def sync_error(self) -> float:
        """The last period's sync error (the safety check's input in the next period)."""
        return float(self.control_state[0, 4])

    @property
    def commands(self) -> tuple[float, float]:
        """The last period's load-motor commands (N·m)."""
        return float(self.control_state[0, 2]), float(self.control_state[0, 3])


class PeriodRunner(Protocol):
    """A bench's compiled run of lower-layer periods (an optional capability, see
    core.bench_interface.Bench): periods ``first`` .. ``first + count − 1``, each a read of the
    bench (none for a period whose sample ``LowerPeriods.read_sample`` holds), ``lower_period``
    and a write. Returns how many ran; period ``first + done`` (when done < count) has not been
    run: the loop takes it in Python. With ``read_next`` and all ``count`` done, it also reads
    period ``first + count`` when it can do so without the loop's Python (that sample within the
    safety limits) and leaves the sample to ``read_sample``."""

    def __call__(self, periods: LowerPeriods, first: int, count: int,
                 read_next: bool) -> int: ...


@njit(cache=True)
def _delayed(line, variables, index, value, steps):
    """core.loop._DelayLine.push on a row of LowerPeriods.delay_lines."""
    size = line.size
    i = (int(variables[index]) + 1) % size
    variables[index] = i
    line[i] = value
    if steps <= 0:
        return value
    late = line[(i - steps + size) % size]
    return value if math.isnan(late) else late


@njit(cache=True)
def within_limits(state, variables, speed_l, speed_r, torque_l, torque_r):
    """core.safety.check_sample's normal case (no fault, a fresh sample): every reading and
    the last period's sync error within the limits (NaN fails every comparison)."""
    max_speed, max_torque, max_sync = (variables[_MAX_SPEED], variables[_MAX_TORQUE],
                                       variables[_MAX_SYNC])  # fmt: skip
    sync = state[0, 4]  # the last period's, as check_sample is given it
    return (-max_speed <= speed_l <= max_speed and -max_speed <= speed_r <= max_speed
            and -max_torque <= torque_l <= max_torque and -max_torque <= torque_r <= max_torque
            and -max_sync <= sync <= max_sync)  # fmt: skip


@njit(cache=True)
def store_sample(variables, k, speed_l, speed_r, torque_l, torque_r, angle):
    """LowerPeriods.store_sample in a kernel."""
    variables[_READ] = k
    variables[_SAMPLE], variables[_SAMPLE + 1] = speed_l, speed_r
    variables[_SAMPLE + 2], variables[_SAMPLE + 3] = torque_l, torque_r
    variables[_SAMPLE + 4] = angle


@njit(cache=True)
def stored_sample(variables):
    """The stored sample's values (speed l, r, torque l, r, steering angle)."""
    return (variables[_SAMPLE], variables[_SAMPLE + 1], variables[_SAMPLE + 2],
            variables[_SAMPLE + 3], variables[_SAMPLE + 4])


@njit(cache=True)
def is_stored(variables, k):
    """Whether period k's sample is stored (read, not yet run)."""
    return variables[_READ] == k


@njit(cache=True)
def lower_period(state, gains, variables, delay_lines, rows, k, t, speed_l, speed_r, torque_l,
                 torque_r, angle):
    """Period k (at time t) after the bench's read: False, and nothing changed, when the
    sample breaks a safety limit (the loop then finds which, core.safety); else the lower
    layer's step (its commands in state[0, 2:4]) and the row: its first ROW_VALUES values,
    then the upper step's held channels."""
    if not within_limits(state, variables, speed_l, speed_r, torque_l, torque_r):
        return False
    target_l, target_r = variables[_TARGET_L], variables[_TARGET_R]
    out = state[0]
    row = rows[k - int(variables[_ROW0])]
    if variables[_DELAYED] != 0.0:  # the delay between the two stages, as core/loop.py has it
        _references(out, state[3], gains[1], True, target_l, target_r, speed_l, speed_r)
        reference_l = _delayed(delay_lines[0], variables, _INDEX_L, out[0],
                               int(variables[_DELAY_L]))
        reference_r = _delayed(delay_lines[1], variables, _INDEX_R, out[1],
                               int(variables[_DELAY_R]))
        _commands(out, state[1], state[2], gains[0], reference_l, reference_r, speed_l, speed_r,
                  torque_l, torque_r)
        row[6], row[7] = reference_l, reference_r  # the references the trackers were given
    else:
        _cycle(state, gains, target_l, target_r, speed_l, speed_r, torque_l, torque_r)
        row[6], row[7] = out[0], out[1]
    row[0], row[1], row[2], row[3], row[4], row[5] = t, speed_l, speed_r, torque_l, torque_r, angle
    for i in range(2, 8):
        row[6 + i] = out[i]
    for i in range(ROW_VALUES, row.size):
        row[i] = variables[_HELD + i - ROW_VALUES]
    return True

"""Emulated dual-side bench: an in-process plant that runs on the loop's clock.

Per side (left, right) the plant is

- the load motor: torque command -> actual torque through a transport delay (the command path,
  about one CAN cycle) and a first-order lag (the drive's torque loop), limited to +-max_torque;
- the shaft and transmission referred to the sprocket (Eq. 8):
  ``J_b dω/dt = T_e - T_r - T_d - T_dist`` with ``T_d = b·ω + T_c·tanh(ω/ω_s)`` (viscous and
  smoothed Coulomb friction), T_e the vehicle's drive torque, T_r the load motor's torque and
  T_dist an injected TorquePulse;
- sensors: speed and flange torque with Gaussian noise, bias and quantisation;

and both sides share the vehicle under test: a driver model and a drive unit. **The vehicle model
is a stand-in** for the real vehicle's engine and transmission so that the loop can be closed in
virtual time; on a real bench the drive torque is whatever the vehicle does. The driver holds a
PI on vehicle speed (total torque) and a PI on the sprocket speed difference (steering torque
difference), updated every ``driver_period``; the drive unit clamps each side to its torque and
power limits and answers through a first-order lag.

Sign conventions: speeds are positive for forward sprocket rotation; the drive torque T_e is
positive when it drives forward; a load-motor command and a TorquePulse amplitude are positive
when they oppose forward rotation (they brake a forward-turning shaft). The torque flange
measures T_e.

Time advances only through the clock: each read(), write(), stop() or true_state() first
integrates the plant from its last time to ``clock.now()`` in fixed substeps, with all inputs held
(zero-order hold). Within a substep the linear part (motor lag, drive lag, inertia and viscous
friction) is integrated exactly (matrix exponential, computed once); the Coulomb term is taken
linearly implicit, so the step is stable for any smoothing speed. The state lives on the substep
grid: a read between grid points reports the state at the last grid point (at most one substep
old). Delays and event times are rounded to the substep. The substeps and the sensor model are
compiled with numba (``cache=True``: compiled once per machine, then loaded from ``__pycache__``);
the driver and the events stay in Python. In virtual time the loop can run whole stretches of
lower-layer periods in one compiled call (``period_runner``: the plant's substeps and sensors
with core.lower_periods' period and the write in between), bit-identical to read() and write().
One file: the kernels and the class share the column layout of the plant's state array
(``_sides``), which must not drift apart. numba's cache does not notice a change in a kernel
from another module (``_periods_kernel`` inlines core.lower_periods and core.control):
core.kernel_cache drops the cached kernels whenever one of their sources changed.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.linalg import expm

from core.bench_interface import BenchSample, Clock, VirtualClock
from core.lower_periods import (
    LowerPeriods,
    PeriodRunner,
    is_stored,
    lower_period,
    store_sample,
    stored_sample,
    within_limits,
)
from core.pair import Pair, tuple_new
from core.profiles import CommandDelay, SensorBias, TorquePulse
from core.validation import check_fields, finite, in_range, one_of

SIDES = ("left", "right")
_NOISE_BLOCK = 4096  # normals drawn at a time; four are used per read()

DriverInput = Callable[[float, float], tuple[float, float, float]]
"""(t, vehicle speed m/s) -> (target vehicle speed m/s, steering-wheel angle rad, target sprocket
speed difference ω_r − ω_l rad/s). The vehicle speed is the sprockets' mean r·ω, what the
driver's dashboard shows. The steering-wheel angle is only reported (the bench's angle sensor);
the drive unit steers by the speed difference (a steering transmission's job)."""

TorqueEstimate = float | Pair | tuple[float, float]
Feedforward = TorqueEstimate | Callable[[float], TorqueEstimate]
"""The drive torque the driver expects to need: a total (split equally) or a per-side Pair."""


def _check(obj: object, **fields: tuple[str, ...]) -> None:
    """core.validation.check_fields with the class name as the field prefix (``Owner.field``)."""
    check_fields(obj, prefix=f"{type(obj).__name__}.", **fields)


# --- configuration ---------------------------------------------------------------------------


@dataclass(frozen=True)
class LoadMotorParams:
    """Load motor and its drive, referred to the sprocket."""

    time_constant: float = 0.003  # s: a servo drive's torque loop settles in a few ms
    transport_delay: float = 0.001  # s: one CAN cycle at 1 kHz from write() to the drive
    max_torque: float = 30_000.0  # N·m: top of the 5-30 kN·m range the bench must load

    def __post_init__(self) -> None:
        _check(self, positive=("time_constant", "max_torque"), non_negative=("transport_delay",))


@dataclass(frozen=True)
class ShaftParams:
    """Bench inertia and losses referred to the sprocket: the J and T_d of Eq. 8."""

    # kg·m²: a ~1 kg·m² low-inertia rotor through a 1:6 gearbox (36) plus gearbox, couplings
    # and through-wall shaft (~14): about 3 % of the 38 t vehicle's J_equ per side.
    inertia: float = 50.0
    viscous_friction: float = 5.0  # N·m·s/rad: bearings and gearbox churning, 87 N·m at 17.5 rad/s
    coulomb_friction: float = 80.0  # N·m: seals of the through-wall shaft and bearings
    coulomb_smoothing_speed: float = 0.05  # rad/s: tanh(ω/ω_s) instead of sign(ω)

    def __post_init__(self) -> None:
        _check(self, positive=("inertia", "coulomb_smoothing_speed"),
               non_negative=("viscous_friction", "coulomb_friction"))


@dataclass(frozen=True)
class SensorParams:
    """Speed and torque-flange sensors of one side. A quantum of 0 means no quantisation."""

    speed_noise: float = 0.005  # rad/s, 1σ: interpolated sin/cos encoder at 1 kHz
    speed_bias: float = 0.0  # rad/s
    speed_quantum: float = 0.001  # rad/s: speed sent over CAN as an integer in mrad/s
    torque_noise: float = 15.0  # N·m, 1σ: 0.03 % of a 50 kN·m flange
    torque_bias: float = 0.0  # N·m
    torque_quantum: float = 1.5  # N·m: 16 bits over +-50 kN·m

    def __post_init__(self) -> None:
        _check(self, non_negative=("speed_noise", "speed_quantum", "torque_noise",
                                   "torque_quantum"),
               finite_fields=("speed_bias", "torque_bias"))


@dataclass(frozen=True)
class SideParams:
    """Everything of one side of the bench."""

    motor: LoadMotorParams = field(default_factory=LoadMotorParams)
    shaft: ShaftParams = field(default_factory=ShaftParams)
    sensors: SensorParams = field(default_factory=SensorParams)


@dataclass(frozen=True)
class VehicleUnderTestParams:
    """The stand-in vehicle: driver model and drive unit (engine + transmission).

    The gains are sized for the closed bench, where the load simulation makes each shaft behave
    like the vehicle's J_equ (~2·10³ kg·m² per side for the 38 t vehicle): the speed loop then
    answers in about a second and the steering loop in under a second, like a driver. On the bare
    bench (J_b only, ~40× lighter) the same gains are much faster and less damped.
    """

    sprocket_radius: float = 0.286  # m, r (paper §3)
    track_gauge: float = 3.5  # m, B (paper §3)
    max_torque: float = 30_000.0  # N·m per sprocket, driving
    max_brake_torque: float = 30_000.0  # N·m per sprocket, braking (negative drive torque)
    max_power: float | None = None  # W per sprocket; None: no power limit
    time_constant: float = 0.05  # s: engine + transmission torque build-up (50-200 ms typical)
    driver_period: float = 0.01  # s: the driver / vehicle ECU updates at 100 Hz
    speed_kp: float = 20_000.0  # N·m of total drive torque per m/s of speed error
    speed_ki: float = 10_000.0  # N·m per m of integrated speed error
    steer_kp: float = 5_000.0  # N·m of (right - left) torque per rad/s of Δω error
    steer_ki: float = 5_000.0  # N·m per rad of integrated Δω error

    def __post_init__(self) -> None:
        _check(self, positive=("sprocket_radius", "track_gauge", "max_torque", "time_constant",
                               "driver_period"),
               non_negative=("max_brake_torque", "speed_kp", "speed_ki", "steer_kp", "steer_ki"))
        if self.max_power is not None:
            _check(self, positive=("max_power",))


@dataclass(frozen=True)
class EmulatorParams:
    """The whole emulated bench."""

    left: SideParams = field(default_factory=SideParams)
    right: SideParams = field(default_factory=SideParams)
    vehicle: VehicleUnderTestParams = field(default_factory=VehicleUnderTestParams)
    substep: float = 0.0005  # s: 2 per 1 kHz loop period; delays resolve to this
    max_command_delay: float = 0.5  # s: longest CommandDelay the command buffer holds
    stop_ramp_time: float = 0.05  # s: stop() ramps torque to zero within this, then disables

    def __post_init__(self) -> None:
        _check(self, positive=("stop_ramp_time",), non_negative=("max_command_delay",))
        in_range("EmulatorParams.substep", self.substep, 0.0, 0.01, low_open=True, unit="s")
        if self.vehicle.driver_period < self.substep:
            raise ValueError(
                f"VehicleUnderTestParams.driver_period: must be >= substep ({self.substep} s), "
                f"got {self.vehicle.driver_period}"
            )

    def side(self, index: int) -> SideParams:
        return self.right if index else self.left


# --- disturbances ----------------------------------------------------------------------------


# The profile's disturbance types (core.profiles) act on the plant directly: a TorquePulse on
# the shaft, a SensorBias on a reading, a CommandDelay on the command path. (Run from a profile,
# the command delay is the loop's to apply, see drivers/profile_bench.py.) A DriveFault has no
# profile counterpart: it is a drive's report, injected to test the reaction to it.


@dataclass(frozen=True)
class DriveFault:
    """From ``start`` on, read() reports ``drive_fault:<side>`` in BenchSample.faults.

    Only reported: the motor keeps following its commands, so safety logic can be tested on
    its reaction to the report.
    """

    side: str
    start: float  # s

    def __post_init__(self) -> None:
        one_of("DriveFault.side", self.side, SIDES)
        _check(self, non_negative=("start",))


Disturbance = TorquePulse | CommandDelay | SensorBias | DriveFault


# --- recording extras ------------------------------------------------------------------------


class TrueState(NamedTuple):
    """The plant's noiseless state, for recording next to the measured samples.

    A NamedTuple rather than a dataclass: the loop may record one every millisecond.
    """

    time: float  # s, on the substep grid (at most one substep before clock.now())
    speed: Pair  # rad/s
    motor_torque: Pair  # N·m, actual load-motor torque T_r
    drive_torque: Pair  # N·m, the vehicle's drive torque T_e (what the flange measures)
    motor_input: Pair  # N·m, the command as it reaches the motor (after the command path)
    disturbance_torque: Pair  # N·m, sum of active TorquePulses
    stopped: bool


# --- the plant -------------------------------------------------------------------------------


def _step_coefficients(side: SideParams, drive_time_constant: float, h: float) -> np.ndarray:
    """Exact zero-order-hold discretisation of one side's linear dynamics over a substep h.

    States x = (T_m, T_e, ω), inputs (u, T_e command, T_ext); Eq. 8 with T_d's viscous part:
    dT_m/dt = (u - T_m)/τ_m, dT_e/dt = (T_ec - T_e)/τ_e, J dω/dt = T_e - T_m - T_ext - b·ω.
    Also returns the Coulomb constants used by the linearly implicit friction step; the order
    is the one ``_shaft_substep`` unpacks.
    """
    tau_m, tau_e = side.motor.time_constant, drive_time_constant
    inertia, b = side.shaft.inertia, side.shaft.viscous_friction
    inv_j = 1.0 / inertia
    a = np.array([[-1 / tau_m, 0, 0], [0, -1 / tau_e, 0], [-inv_j, inv_j, -b * inv_j]])
    bm = np.array([[1 / tau_m, 0, 0], [0, 1 / tau_e, 0], [0, 0, -inv_j]])
    aug = np.zeros((6, 6))
    aug[:3, :3], aug[:3, 3:] = a * h, bm * h
    e = expm(aug)
    phi, gam = e[:3, :3], e[:3, 3:]
    t_c, inv_ws = side.shaft.coulomb_friction, 1.0 / side.shaft.coulomb_smoothing_speed
    gain_ext = -float(gam[2, 2])  # dω per N·m of T_ext held over the substep (> 0)
    return np.array([
        phi[0, 0], gam[0, 0],  # T_m row
        phi[1, 1], gam[1, 1],  # T_e row
        phi[2, 0], phi[2, 1], phi[2, 2], gam[2, 0], gam[2, 1], gam[2, 2],  # ω row
        t_c, inv_ws, gain_ext * t_c * inv_ws,
    ])  # fmt: skip


# The substeps run compiled: at two substeps per loop period, the Python loop cost more than all
# the rest of read() and write(). The driver and the events change inputs and stay in Python;
# the kernel runs the stretches between them with every input held. Without fastmath numba
# evaluates each expression in the written order, so the results are the plain-Python ones.
#
# Everything the kernels touch lives in one array, EmulatedBench._sides, one row per side,
# because each array argument adds ~0.1 µs to a numba call. Its columns:
_TM, _TE, _W, _TEC, _U, _EXT, _U_STOP = range(7)  # T_m, T_e, ω, T_e command, u, T_ext, u at stop
_COEF = 7  # the 13 coefficients of _step_coefficients
_SPEED_SENSOR, _TORQUE_SENSOR = 20, 23  # (offset, σ, step) of each sensor
_BUF = 26  # from here to the row's end: the ring buffer of commands (the command path)


@njit(cache=True)
def _clamped(value, low, high):
    """max(low, min(high, value)) as Python's min and max pick (the first of equal values)."""
    below = value if value < high else high
    return below if below > low else low


@njit(cache=True)
def _drive_unit(ff_l, ff_r, w_l, w_r, speed, target_speed, target_difference, unit, integrals):
    """The drive unit's update: feedforward plus PI on the speed and on ω_r − ω_l, clamped to
    its limits, with conditional integration (anti-windup): an integrator whose error would
    push a clamped side further into its limit is frozen. unit: (speed_kp, speed_ki, steer_kp,
    steer_ki, low, high, max_power or 0 for none, dt); integrals: (speed, Δω), updated.
    Returns the drive torque per side."""
    speed_kp, speed_ki, steer_kp, steer_ki, low, high, max_power, dt = unit
    speed_err = target_speed - speed
    dw_err = target_difference - (w_r - w_l)
    total = ff_l + ff_r + speed_kp * speed_err + speed_ki * integrals[0]
    diff = ff_r - ff_l + steer_kp * dw_err + steer_ki * integrals[1]
    want_l, want_r = (total - diff) / 2, (total + diff) / 2
    lo_l, hi_l, lo_r, hi_r = low, high, low, high
    if max_power > 0.0:  # the power limit, per side at its speed
        if w_l != 0.0:
            by_power = max_power / abs(w_l)
            lo_l, hi_l = _clamped(-by_power, low, math.inf), _clamped(by_power, -math.inf, high)
        if w_r != 0.0:
            by_power = max_power / abs(w_r)
            lo_r, hi_r = _clamped(-by_power, low, math.inf), _clamped(by_power, -math.inf, high)
    t_l, t_r = _clamped(want_l, lo_l, hi_l), _clamped(want_r, lo_r, hi_r)
    cut_l, cut_r = want_l - t_l, want_r - t_r  # > 0: that side is at its upper limit
    at_high, at_low = cut_l > 0 or cut_r > 0, cut_l < 0 or cut_r < 0
    if not ((speed_err > 0 and at_high) or (speed_err < 0 and at_low)):
        integrals[0] += speed_err * dt
    # a positive Δω error raises the right side's torque and lowers the left's
    widening, narrowing = cut_r > 0 or cut_l < 0, cut_r < 0 or cut_l > 0
    if not ((dw_err > 0 and widening) or (dw_err < 0 and narrowing)):
        integrals[1] += dw_err * dt
    return t_l, t_r


@njit(cache=True)
def _shaft_substep(row, u):
    """One substep of one side's row with motor input u: Eq. 8, exact for the linear part, the
    Coulomb term linearly implicit."""
    mm, mu, ee, ec, wm, we, ww, wu, wc, wx, t_c, inv_ws, gain = row[_COEF:_SPEED_SENSOR]
    tm, te, w, tec = row[_TM], row[_TE], row[_W], row[_TEC]
    th = math.tanh(w * inv_ws)
    wn = wm * tm + we * te + ww * w + wu * u + wc * tec + wx * (row[_EXT] + t_c * th)
    row[_TM] = mm * tm + mu * u
    row[_TE] = ee * te + ec * tec
    row[_W] = w + (wn - w) / (1.0 + gain * (1.0 - th * th))
    row[_U] = u


@njit(cache=True)
def _substeps(k, k_end, cmd_l, cmd_r, delay_l, delay_r, stop_k, ramp_steps, sides):
    """Substeps k .. k_end - 1 of both sides with the commands and all other inputs held.

    delay_x: that side's command path in substeps; stop_k: the substep of stop(), -1 while
    running; ramp_steps: the stop ramp's length.
    """
    n = sides.shape[1] - _BUF
    while k < k_end:
        i = _BUF + k % n
        sides[0, i] = cmd_l
        sides[1, i] = cmd_r
        if stop_k < 0:
            u_l = sides[0, _BUF + (k - delay_l) % n]
            u_r = sides[1, _BUF + (k - delay_r) % n]
        else:  # quick stop in the drives: linear ramp of the setpoint, then disabled
            frac = max(0.0, 1.0 - (k - stop_k) / ramp_steps)
            u_l, u_r = sides[0, _U_STOP] * frac, sides[1, _U_STOP] * frac
        _shaft_substep(sides[0], u_l)
        _shaft_substep(sides[1], u_r)
        k += 1
        if stop_k >= 0 and k - stop_k >= ramp_steps:
            sides[0, _TM] = 0.0  # drives disabled: no torque at all
            sides[1, _TM] = 0.0


@njit(cache=True)
def _reading(value, sensor, z):
    """value + offset + σ·z of a sensor (offset, σ, step), rounded to the nearest step (a step
    of 0: no rounding)."""
    raw = value + sensor[0] + sensor[1] * z
    step = sensor[2]
    return np.floor(raw / step + 0.5) * step if step > 0 else raw


@njit(cache=True)
def _measure(sides, noise, j):
    """((speed l, r), (torque l, r)) as the sensors read them, with the normals noise[j .. j+3]."""
    left, right = sides[0], sides[1]
    speed = (_reading(left[_W], left[_SPEED_SENSOR:], noise[j]),
             _reading(right[_W], right[_SPEED_SENSOR:], noise[j + 1]))
    torque = (_reading(left[_TE], left[_TORQUE_SENSOR:], noise[j + 2]),
              _reading(right[_TE], right[_TORQUE_SENSOR:], noise[j + 3]))
    return speed, torque


@njit(cache=True)
def _periods_kernel(sides, noise, j, k, cmd_l, cmd_r, delay_l, delay_r, ramp_steps, inv_h, k_limit,
                 angle, motor_l, motor_r, first, count, read_next, dt, state, gains, variables,
                 delay_lines, rows):
    """Lower-layer periods first .. first + count − 1 in one call, each as the loop would run
    it through read() and write() (drivers/emulated.py's plant, core.lower_periods' period), as
    long as no period's integration reaches substep k_limit (the driver's next update or the
    next event, Python's). A period whose sample is stored (read already) runs from it. Stops
    before a period whose sample breaks a safety limit, its noise not drawn. With read_next
    and every period done, reads period first + count as read() would and stores its sample
    if it is within the limits. Returns (periods done, whether the next was read, substeps
    integrated, commands, the noise index). (numba's cache does not see a change in
    core.lower_periods: change this file with it.)"""
    done = 0
    while done < count:
        p = first + done
        t = p * dt
        read = is_stored(variables, p)
        if read:  # the loop's upper step used this sample: its noise is drawn
            speed_l, speed_r, torque_l, torque_r, sample_angle = stored_sample(variables)
        else:
            k_end = math.floor(t * inv_h + 1e-6)
            if k_end > k_limit or j + 4 > noise.size:
                break
            if k_end > k:
                _substeps(k, k_end, cmd_l, cmd_r, delay_l, delay_r, -1, ramp_steps, sides)
                k = k_end
            (speed_l, speed_r), (torque_l, torque_r) = _measure(sides, noise, j)
            sample_angle = angle
        if not lower_period(state, gains, variables, delay_lines, rows, p, t, speed_l, speed_r,
                            torque_l, torque_r, sample_angle):
            break  # the loop reads this period again (same state, same noise) and trips
        if not read:
            j += 4
        left, right = state[0, 2], state[0, 3]  # write(): the commands, clamped
        cmd_l = motor_l if left > motor_l else -motor_l if left < -motor_l else left
        cmd_r = motor_r if right > motor_r else -motor_r if right < -motor_r else right
        done += 1
    ahead = False
    if read_next and done == count:  # the next upper step's read, as read() makes it
        p = first + count
        k_end = math.floor(p * dt * inv_h + 1e-6)
        if k_end <= k_limit and j + 4 <= noise.size:
            if k_end > k:
                _substeps(k, k_end, cmd_l, cmd_r, delay_l, delay_r, -1, ramp_steps, sides)
                k = k_end
            (speed_l, speed_r), (torque_l, torque_r) = _measure(sides, noise, j)
            # a sample beyond a limit is the loop's to read again (same state, same noise)
            if within_limits(state, variables, speed_l, speed_r, torque_l, torque_r):
                store_sample(variables, p, speed_l, speed_r, torque_l, torque_r, angle)
                j += 4
                ahead = True
    return done, ahead, k, cmd_l, cmd_r, j


def _side_row(side: SideParams, drive_time_constant: float, h: float, speed: float,
              drive_torque: float, command: float, nbuf: int) -> np.ndarray:
    """A side's row of EmulatedBench._sides: at ``speed`` with the drive torque settled, the motor
    torque at ``command`` and the command path (``nbuf`` substeps) full of it."""
    row = np.zeros(_BUF + nbuf)
    row[_TM] = row[_U] = command
    row[_TE] = row[_TEC] = drive_torque
    row[_W] = speed
    row[_COEF:_SPEED_SENSOR] = _step_coefficients(side, drive_time_constant, h)
    s = side.sensors
    row[_SPEED_SENSOR:_TORQUE_SENSOR] = s.speed_bias, s.speed_noise, s.speed_quantum
    row[_TORQUE_SENSOR:_BUF] = s.torque_bias, s.torque_noise, s.torque_quantum
    row[_BUF:] = command
    return row


def _as_pair(value: float | Pair | tuple[float, float], name: str) -> Pair:
    """A per-side value (a Pair, a tuple, or one number for both) of finite floats."""
    if isinstance(value, tuple):
        return Pair(finite(f"{name}.left", value[0]), finite(f"{name}.right", value[1]))
    return Pair(finite(name, value), finite(name, value))


def _split_torque(value: TorqueEstimate) -> tuple[float, float]:
    """A per-side Pair as is; a total split equally between the sides."""
    if isinstance(value, tuple):
        return float(value[0]), float(value[1])
    return 0.5 * value, 0.5 * value




class EmulatedBench:
    """An emulated dual-side bench satisfying core.bench_interface.Bench on a given clock.

    ``driver_input`` (see DriverInput) drives the stand-in vehicle; with None the drive unit
    produces exactly ``feedforward`` (open loop, for tests of the plant). ``feedforward`` is the
    driver's torque estimate: a constant or a function of t, a total (split equally) or a
    per-side Pair. ``initial_motor_torque`` None starts the bench in equilibrium at
    ``initial_speed`` (motor torque = drive torque - friction), so a run can start at speed; the
    command path is pre-filled with it. ``seed`` makes noise repeatable. ``start_time`` is
    where the plant's time starts (None: the clock's time now); a plant built on a clock that is
    restarted at 0 before the run (a RealTimeClock's ``start_run(reset_time=True)``) starts at 0.

    Lifecycle (core.bench_interface.Bench): nothing to bring up, so ``activate()`` only marks the
    bench active (read and write work before it too); ``deactivate()`` and ``close()`` stop it.
    """

    def __init__(
        self,
        clock: Clock,
        params: EmulatorParams | None = None,
        *,
        driver_input: DriverInput | None = None,
        feedforward: Feedforward = 0.0,
        disturbances: Sequence[Disturbance] = (),
        initial_speed: float | Pair = 0.0,
        initial_motor_torque: float | Pair | None = None,
        seed: int | None = 0,
        start_time: float | None = None,
    ) -> None:
        self._clock = clock
        self.params = params if params is not None else EmulatorParams()
        veh = self.params.vehicle  # the drive unit's constants, looked up once
        self._drive_low, self._drive_high = -veh.max_brake_torque, veh.max_torque
        self._max_power = veh.max_power
        self._sprocket_radius = veh.sprocket_radius
        self._driver_input = driver_input
        self._feedforward = feedforward
        self._h = self.params.substep
        self._inv_h = 1.0 / self._h
        start = clock.now() if start_time is None else in_range("start_time", start_time, 0.0)
        self._k = math.floor(start * self._inv_h + 1e-6)  # substeps integrated so far
        self.active = False
        self._advanced_to = math.nan  # the clock time of the last _advance_to
        self._init_plant(_as_pair(initial_speed, "initial_speed"), initial_motor_torque)
        self._init_sensors(seed)
        self._events: list[tuple] = []  # heap of (step, seq, kind, side, value)
        self._next_event_k: float = math.inf  # step of the first event, inf if none
        self._seq = 0
        for disturbance in disturbances:
            self.inject(disturbance)
        # compile or load the kernels now rather than in the first period of a real-time run
        _substeps(self._k, self._k, self._cmd_l, self._cmd_r, self._delay_l, self._delay_r,
                  self._stop_k, self._ramp_steps, self._sides)
        _measure(self._sides, np.zeros(4), 0)

    # construction helpers

    def _init_plant(self, speed: Pair, initial_motor_torque: float | Pair | None) -> None:
        veh = self.params.vehicle
        t0 = self._k * self._h
        tec = self._clamp_drive(*_split_torque(self._feedforward_at(t0)), *speed)
        if initial_motor_torque is None:
            motor = [tec[i] - self._friction(i, speed[i]) for i in (0, 1)]
        else:
            motor = list(_as_pair(initial_motor_torque, "initial_motor_torque"))
        # floats: the kernel takes the commands, and an int would make numba compile again
        self._motor_limits = tuple(float(self.params.side(i).motor.max_torque) for i in (0, 1))
        self._cmd_l, self._cmd_r = (max(-lim, min(lim, m)) for m, lim in
                                    zip(motor, self._motor_limits, strict=True))
        self._transport_steps = [
            round(self.params.side(i).motor.transport_delay * self._inv_h) for i in (0, 1)
        ]
        self._max_extra_steps = round(self.params.max_command_delay * self._inv_h)
        nbuf = max(self._transport_steps) + self._max_extra_steps + 1
        commands = (self._cmd_l, self._cmd_r)
        self._sides = np.array([
            _side_row(self.params.side(i), veh.time_constant, self._h, speed[i], tec[i],
                      commands[i], nbuf)
            for i in (0, 1)
        ])  # fmt: skip
        self._delay_l, self._delay_r = self._transport_steps
        self._stop_k = -1  # substep at which stop() was called, -1 while running
        self._halted = False  # halt() from another thread: the next write() stops instead
        self._ramp_steps = max(1, round(self.params.stop_ramp_time * self._inv_h))
        self.stop_time: float | None = None
        self._steering_angle = 0.0
        self._driver_steps = max(1, round(veh.driver_period * self._inv_h))
        # _drive_unit's constants and its integrated speed error (m) and Δω error (rad)
        power = veh.max_power if veh.max_power is not None else 0.0
        self._drive_unit = (veh.speed_kp, veh.speed_ki, veh.steer_kp, veh.steer_ki,
                            self._drive_low, self._drive_high, power,
                            self._driver_steps * self._h)  # fmt: skip
        self._driver_integrals = np.zeros(2)
        self._next_driver_k = self._k

    def _init_sensors(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._noise = np.empty(0)  # a block of normals, four used per read()
        self._noise_i = 0
        self._faults: tuple[str, ...] = ()

    # disturbances

    def inject(self, disturbance: Disturbance) -> None:
        """Schedule a disturbance (also during a run; one whose start has passed acts now)."""
        if not isinstance(disturbance, (TorquePulse, CommandDelay, SensorBias, DriveFault)):
            raise ValueError(f"disturbance: unknown type {type(disturbance).__name__}")
        side = SIDES.index(disturbance.side)
        start = self._step_of(disturbance.start)
        if isinstance(disturbance, TorquePulse):
            end = max(start + 1, self._step_of(disturbance.start + disturbance.duration))
            self._schedule(start, "pulse", side, float(disturbance.amplitude))
            self._schedule(end, "pulse", side, -float(disturbance.amplitude))
        elif isinstance(disturbance, CommandDelay):
            steps = round(disturbance.delay * self._inv_h)
            if steps > self._max_extra_steps:
                raise ValueError(
                    f"delay: {disturbance.delay} s exceeds the command buffer "
                    f"(max_command_delay = {self.params.max_command_delay} s)"
                )
            self._schedule(start, "delay", side, steps)
        elif isinstance(disturbance, SensorBias):
            self._schedule(start, disturbance.channel, side, float(disturbance.value))
        else:
            self._schedule(start, "fault", side, f"drive_fault:{disturbance.side}")

    def _step_of(self, t: float) -> int:
        return round(t * self._inv_h)

    def _schedule(self, step: int, kind: str, side: int, value: object) -> None:
        self._seq += 1  # ties at one step keep injection order; values are never compared
        heapq.heappush(self._events, (step, self._seq, kind, side, value))
        self._next_event_k = self._events[0][0]

    def _apply_events(self, k: int) -> None:
        while self._events and self._events[0][0] <= k:
            _, _, kind, side, value = heapq.heappop(self._events)
            if kind == "pulse":
                self._sides[side, _EXT] += value
            elif kind == "delay":
                if side:
                    self._delay_r = self._transport_steps[1] + value
                else:
                    self._delay_l = self._transport_steps[0] + value
            elif kind == "fault":
                if value not in self._faults:
                    self._faults = self._faults + (value,)
            else:  # a SensorBias adds to the configured bias (offset) of its channel
                sensor = _SPEED_SENSOR if kind == "speed" else _TORQUE_SENSOR
                self._sides[side, sensor] += value
        self._next_event_k = self._events[0][0] if self._events else math.inf

    # the vehicle under test

    def _feedforward_at(self, t: float) -> TorqueEstimate:
        ff = self._feedforward
        return ff(t) if callable(ff) else ff

    def _friction(self, i: int, speed: float) -> float:
        shaft = self.params.side(i).shaft
        return shaft.viscous_friction * speed + shaft.coulomb_friction * math.tanh(
            speed / shaft.coulomb_smoothing_speed
        )

    def _drive_limits(self, speed: float) -> tuple[float, float]:
        low, high = self._drive_low, self._drive_high
        if self._max_power is not None and speed != 0.0:
            by_power = self._max_power / abs(speed)
            low, high = max(low, -by_power), min(high, by_power)
        return low, high

    def _clamp_drive(self, left: float, right: float, w_l: float, w_r: float) -> tuple:
        if self._max_power is None:  # the limits do not depend on the speeds
            low, high = self._drive_low, self._drive_high
            return max(low, min(high, left)), max(low, min(high, right))
        lo_l, hi_l = self._drive_limits(w_l)
        lo_r, hi_r = self._drive_limits(w_r)
        return max(lo_l, min(hi_l, left)), max(lo_r, min(hi_r, right))

    def _drive(self, t: float, w_l: float, w_r: float) -> tuple[float, float]:
        """Driver + drive unit: the drive-torque command per side at time t."""
        ff_l, ff_r = _split_torque(self._feedforward_at(t))
        if self._driver_input is None:
            return self._clamp_drive(ff_l, ff_r, w_l, w_r)
        speed = self._sprocket_radius * (w_l + w_r) / 2
        target_speed, self._steering_angle, target_difference = self._driver_input(t, speed)
        targets = float(target_speed), float(target_difference)
        return _drive_unit(ff_l, ff_r, w_l, w_r, speed, *targets, self._drive_unit,
                           self._driver_integrals)  # fmt: skip

    def _update_driver(self, k: int) -> None:
        """The driver's update at substep k: drive-torque commands from the speeds now."""
        sides = self._sides
        w_l, w_r = sides[0, _W], sides[1, _W]
        sides[0, _TEC], sides[1, _TEC] = self._drive(k * self._h, float(w_l), float(w_r))
        self._next_driver_k += self._driver_steps

    # integration

    def _advance_to(self, t: float) -> None:
        """Integrate from the last substep to the last grid point <= t (inputs held): in Python
        at the driver's updates and the events, compiled in between (in a 1 kHz loop, one
        stretch of two substeps per period)."""
        if t == self._advanced_to and self._next_event_k > self._k:
            return  # write() right after read(): nothing to integrate or apply
        self._advanced_to = t
        k_end = math.floor(t * self._inv_h + 1e-6)
        k = self._k
        while k < k_end:
            if k >= self._next_event_k:
                self._apply_events(k)
            if k >= self._next_driver_k:
                self._update_driver(k)
            stretch_end = min(k_end, self._next_event_k, self._next_driver_k)
            _substeps(k, stretch_end, self._cmd_l, self._cmd_r, self._delay_l, self._delay_r,
                      self._stop_k, self._ramp_steps, self._sides)
            k = self._k = stretch_end
        if self._next_event_k <= k:
            self._apply_events(k)

    # the Bench protocol

    def read(self) -> BenchSample:
        """Sensors at clock.now(): speed and flange torque per side, steering-wheel angle."""
        now = self._clock.now()
        self._advance_to(now)
        j = self._noise_i
        if j + 4 > len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK)
            j = 0
        self._noise_i = j + 4
        speed, torque = _measure(self._sides, self._noise, j)
        return tuple_new(BenchSample, (now, tuple_new(Pair, speed), tuple_new(Pair, torque),
                                        self._steering_angle, self._faults))

    def write(self, torque_command: Pair) -> None:
        """Load-motor commands (N·m at the sprocket, > 0 opposes forward rotation), held from
        clock.now() on and clamped to each motor's max_torque. Ignored after stop()."""
        self._advance_to(self._clock.now())
        if self._stop_k >= 0:
            return
        if self._halted:  # the ramp starts on the loop's thread: the plant is not thread-safe
            self.stop()
            return
        left, right = torque_command
        if not math.isfinite(left + right):  # one test for both; then find the culprit
            for name, value in (("left", left), ("right", right)):
                if not math.isfinite(value):
                    raise ValueError(f"torque_command.{name}: must be finite, got {value!r}")
        lim_l, lim_r = self._motor_limits
        left, right = float(left), float(right)  # see _motor_limits
        self._cmd_l = lim_l if left > lim_l else -lim_l if left < -lim_l else left
        self._cmd_r = lim_r if right > lim_r else -lim_r if right < -lim_r else right

    def stop(self) -> None:
        """Quick stop: each drive ramps its torque setpoint linearly to zero within
        stop_ramp_time, then is disabled (zero torque); later writes are ignored."""
        self._advance_to(self._clock.now())
        if self._stop_k >= 0:
            return
        self._stop_k = self._k
        self._sides[:, _U_STOP] = self._sides[:, _U]
        self.stop_time = self._k * self._h

    def halt(self) -> str:
        """The stop from another thread (an e-stop that must not wait for the loop): a flag
        the next write() obeys by stopping (the ramp to zero); thread-safe, idempotent."""
        self._halted = True
        return "emulated bench: torque commands blocked, ramp to zero from the next cycle"

    # the loop's fast path (issue 18)

    def period_runner(self, clock: Clock) -> PeriodRunner | None:
        """Several lower-layer periods per compiled call (core.lower_periods), offered to a loop
        on this bench's own virtual clock (the runner moves that clock on to its last period);
        None otherwise."""
        if clock is not self._clock or type(clock) is not VirtualClock:
            return None
        return self._run_periods

    def _run_periods(self, periods: LowerPeriods, first: int, count: int,
                     read_next: bool) -> int:
        """PeriodRunner: the periods as read(), the loop's lower_period and write() would run
        them, compiled up to the next event or driver update that falls inside a period's
        integration (the driver's update due at the start is made here, as _advance_to would
        make it first; the sample of a period read before it is the stored one). A fault, a
        stop or a halt leaves every period to the loop's Python; a halt() that lands during a
        call acts at the loop's next Python period (at most one upper step later in virtual
        time, microseconds of wall time) instead of at the next write. The read of the next
        period (``read_next``) moves the clock to it, as the loop's wait and read() would."""
        if self._faults or self._halted or self._stop_k >= 0 or self._next_event_k <= self._k:
            return 0
        if self._k == self._next_driver_k:
            self._update_driver(self._k)
        j = self._noise_i
        if j + 4 * (count + 1) > len(self._noise):  # the same normals in the same order as read()
            self._noise = np.concatenate((self._noise[j:], self._rng.standard_normal(_NOISE_BLOCK)))
            j = 0
        k_limit = min(self._next_driver_k, self._next_event_k - 1, 2**62)
        done, ahead, self._k, self._cmd_l, self._cmd_r, self._noise_i = _periods_kernel(
            self._sides, self._noise, j, self._k, self._cmd_l, self._cmd_r, self._delay_l,
            self._delay_r, self._ramp_steps, self._inv_h, int(k_limit), self._steering_angle,
            *self._motor_limits, first, count, read_next, periods.dt, periods.control_state,
            periods.control_gains, periods.variables, periods.delay_lines, periods.rows)
        if done:
            t = (first + done if ahead else first + done - 1) * periods.dt
            self._advanced_to = t
            self._clock.wait_until(t)
        return done

    # the lifecycle

    def activate(self) -> None:
        """Nothing to bring up: an emulated plant is live from construction."""
        self.active = True

    def deactivate(self) -> None:
        """Stop (torque ramped to zero, drives disabled); idempotent."""
        self.stop()
        self.active = False

    def close(self) -> None:
        """Deactivate; the plant holds no resources."""
        self.deactivate()

    def __enter__(self) -> EmulatedBench:
        self.activate()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def integrated_time(self) -> float:
        """The substep grid time the plant has been integrated to: a write() acts from here."""
        return self._k * self._h

    @property
    def stopped(self) -> bool:
        return self._stop_k >= 0

    def true_state(self) -> TrueState:
        """The noiseless state at clock.now() (on the substep grid)."""
        self._advance_to(self._clock.now())
        left, right = self._sides[:, :_COEF].tolist()  # the state columns
        # speed, motor torque, drive torque, motor input, disturbance: TrueState's field order
        pairs = [tuple_new(Pair, (left[c], right[c])) for c in (_W, _TM, _TE, _U, _EXT)]
        # straight from a tuple, like read(): the CAN emulation takes one every period
        return tuple_new(TrueState, (self._k * self._h, *pairs, self.stopped))

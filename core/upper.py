"""The upper layer of the two-layer loop (paper §5, Figure 8): what each load motor must simulate.

Every upper step takes what the bench measures — sprocket speeds and drive torques per side, the
steering-wheel angle — and the terrain (slope, heading, adhesion per side, soil), and returns
the next target sprocket speed per side (Eq. 7) with the road load and equivalent inertia behind
it. The upper layer keeps its own model of the vehicle: the target speeds it integrates are the
sprocket speeds of a virtual vehicle driven by the measured torques, which the bench tracks.

Inside the running loop ``step`` never raises and never returns NaN: a bad sample, or a road-load
solve that does not converge, is flagged and the last good values are held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from core import upper_compiled
from core.bench_interface import BenchSample
from core.control import inertia_compensation_torque
from core.inertia import CASES, InertiaSplit, split_inertia
from core.inertia import _split as _split_inertia  # no input checks: see UpperLayer._split
from core.pair import Pair, tuple_new
from core.params import G, SoilParams, VehicleParams
from core.road_load import (
    SteadyTurn,
    _Evaluation,
    _problem,
    _result,
    check_model,
    max_model_curvature,
    max_slope,
    solve_checked,
)
from core.steering_input import DEFAULT_STEERING_MAP, SteeringMap, curvature
from core.validation import check_flag, in_range

# Below this speed the steady-turn model (a slip model, singular at standstill) is evaluated at
# this speed instead: road load varies little with speed at crawling pace.
MIN_MODEL_SPEED = 0.5  # m/s
# Time constant of the low-pass on the model's own acceleration fed to the inertia split.
ACCELERATION_FILTER = 0.05  # s
# Time constant with which the targets' left-right difference follows the turn's kinematics.
KINEMATIC_TIME_CONSTANT = 0.2  # s
FLAG_BAD_SAMPLE = "bad-sample"
FLAG_NO_STEADY_STATE = "no-steady-state"
STANDING = Pair(0.0, 0.0)
_EQUAL_LOADS = Pair(1.0, 1.0)  # without load distribution: half the vehicle per side (Eq. 32)


@dataclass(frozen=True)
class Terrain:
    """Where the virtual vehicle drives at this step (SI: rad)."""

    slope: float = 0.0
    heading: float = 0.0  # fixed heading, or the initial one when follow_yaw
    follow_yaw: bool = False  # circular ramp: the heading turns with the vehicle's yaw
    adhesion: Pair | None = None  # φ per side; None: no limit beyond the soil's friction


@dataclass(frozen=True)
class UpperConfig:
    vehicle: VehicleParams
    soil: SoilParams
    steering: SteeringMap = DEFAULT_STEERING_MAP
    dt: float = 0.01  # s, upper-layer period (100 Hz)
    bench_inertia: Pair = Pair(40.0, 40.0)  # kg·m² at the sprocket, for Eq. 9
    load_distribution: bool = True  # False: half the vehicle per side, no slip (§5.2 "without")

    def __post_init__(self) -> None:
        # everything the steps rely on, checked once here (the solver's own checks are skipped)
        check_model(self.vehicle, self.soil)
        in_range("dt", self.dt, 0.0, low_open=True, unit="s")
        for side, value in zip(("left", "right"), self.bench_inertia, strict=True):
            in_range(f"bench_inertia.{side}", value, 0.0)
        check_flag("load_distribution", self.load_distribution)


@dataclass(frozen=True)
class UpperOutput:
    """One upper-layer step: targets for the lower layer and the channels a test engineer reads."""

    time: float
    target_speed: Pair  # rad/s, ω* for the next step  # Eq. 7
    road_load: Pair  # N·m at the sprocket, T_l = T_s + T_w + T_f per side  # Eq. 6
    inertia: Pair  # kg·m², J_equ per side  # Eqs. 41/43/48
    compensation_torque: Pair  # N·m, the torque-mode command of Eq. 9
    transfer_force: float  # N, F_drag  # Eq. 45
    case: str
    speed: float  # m/s, the virtual vehicle's speed
    yaw_rate: float  # rad/s
    curvature: float  # 1/m
    heading: float  # rad
    slip_ratio: Pair
    normal_load: Pair  # N
    flags: tuple[str, ...] = field(default_factory=tuple)


# the numbers of an UpperOutput in the order the compiled step gives them (its first outputs)
VALUE_FIELDS = upper_compiled.OUTPUT_FIELDS[:18]


def output_values(out: UpperOutput) -> list[float]:
    """An UpperOutput's numbers in VALUE_FIELDS order (case as its index in CASES)."""
    return [
        *out.target_speed, *out.road_load, *out.inertia, *out.compensation_torque,
        out.transfer_force, float(CASES.index(out.case)), out.speed, out.yaw_rate, out.curvature,
        out.heading, *out.slip_ratio, *out.normal_load,
    ]  # fmt: skip


def _sample_problem(sample: BenchSample, steering: SteeringMap) -> str:
    """What is wrong with a sample ('' if nothing)."""
    values = (*sample.sprocket_speed, *sample.sprocket_torque, sample.steering_angle)
    if not all(math.isfinite(v) for v in values):
        return "non-finite sensor value"
    if abs(sample.steering_angle) > steering.max_angle * 1.01:
        return "steering angle beyond the wheel's end stop"
    return ""


class UpperLayer:
    """The upper layer's state between steps: the virtual vehicle and the last good outputs.

    With ``compiled`` (the default) a step whose solve can warm-start runs as one numba call
    (core.upper_compiled); every other step, and every step with ``compiled=False``, runs the
    Python path below. Both compute the same (to rounding; tests/test_loop_reference.py).
    """

    def __init__(
        self, config: UpperConfig, initial_speed: Pair = STANDING, *, compiled: bool = True
    ) -> None:
        self.config = config
        self._target = Pair(*(float(v) for v in initial_speed))
        self._acceleration = 0.0
        self._heading_turned = 0.0  # how far the heading has followed the yaw
        self._turn_value: SteadyTurn | None = None
        self._turn_pending: list | None = None  # a compiled step's outputs: its turn, lazily
        self._last_value: UpperOutput | None = None
        self._last_pending: tuple | None = None  # a compiled step's (time, outputs), built lazily
        self._kernel_ahead = False  # a compiled step moved the state: the kernel's is newer
        self._max_slope = max_slope(config.soil)
        self._max_curvature = max_model_curvature(config.vehicle)
        self._kernel = _Kernel(config) if compiled else None
        self._kernel_synced = False  # the kernel's state is the Python path's

    @property
    def _turn(self) -> SteadyTurn | None:
        """The last converged steady turn (the warm start, and what a failed solve holds)."""
        if self._turn_pending is not None:  # the kernel's warm start is still that step's
            kernel = self._kernel
            self._turn_value = kernel.turn(self._turn_pending, kernel.warm.copy(),
                                           kernel.jacobian.copy())
            self._turn_pending = None
        return self._turn_value

    @_turn.setter
    def _turn(self, turn: SteadyTurn | None) -> None:
        self._turn_value, self._turn_pending = turn, None

    @property
    def _last(self) -> UpperOutput | None:
        """The last good output (what a flagged step holds)."""
        if self._last_pending is not None:
            time, o = self._last_pending
            self._last_value = UpperOutput(
                time, tuple_new(Pair, o[0:2]), tuple_new(Pair, o[2:4]), tuple_new(Pair, o[4:6]),
                tuple_new(Pair, o[6:8]), o[8], CASES[int(o[9])], o[10], o[11], o[12], o[13],
                tuple_new(Pair, o[14:16]), tuple_new(Pair, o[16:18]), (),
            )  # fmt: skip
            self._last_pending = None
        return self._last_value

    @_last.setter
    def _last(self, out: UpperOutput | None) -> None:
        self._last_value, self._last_pending = out, None

    def step(self, sample: BenchSample, terrain: Terrain) -> UpperOutput:
        """Next target speeds from a bench sample. Never raises inside the loop; flags instead."""
        values = self._compiled_values(sample, terrain.slope, terrain.heading,
                                       terrain.follow_yaw, terrain.adhesion)
        if values is not None:
            return self._last
        return self._python_step(sample, terrain)

    def step_values(self, sample: BenchSample, slope: float, heading: float,
                    adhesion: Pair | None) -> tuple[list[float], tuple]:
        """``step`` on Terrain(slope, heading, adhesion=adhesion) as the loop takes it: the
        output's numbers (VALUE_FIELDS order) and flags; a compiled step builds no Terrain and
        no UpperOutput."""
        values = self._compiled_values(sample, slope, heading, False, adhesion)
        if values is not None:
            return values, ()
        out = self._python_step(sample, Terrain(slope, heading, adhesion=adhesion))
        return output_values(out), out.flags

    def _python_step(self, sample: BenchSample, terrain: Terrain) -> UpperOutput:
        if self._kernel_ahead:  # take the compiled steps' state back
            state = self._kernel.state.tolist()
            self._target = tuple_new(Pair, state[0:2])
            self._acceleration, self._heading_turned = state[2], state[3]
            self._kernel_ahead = False
        self._kernel_synced = False
        problem = _sample_problem(sample, self.config.steering)
        # the solver's range checks on the terrain, inline (NaN fails both comparisons)
        if problem or not (0.0 <= terrain.slope <= self._max_slope and -math.inf < terrain.heading
                           < math.inf):  # fmt: skip
            return self._hold(sample.time, FLAG_BAD_SAMPLE)
        try:
            return self._advance(sample, terrain)
        except ValueError:
            return self._hold(sample.time, FLAG_BAD_SAMPLE)

    def _compiled_values(self, sample: BenchSample, slope: float, heading: float,
                         follow_yaw: bool, adhesion: Pair | None) -> list[float] | None:
        """The step as one compiled call (its outputs, OUTPUT_FIELDS order then the track
        table), or None (nothing changed) where it cannot finish or there is no kernel."""
        kernel = self._kernel
        if kernel is None or (self._turn_pending or self._turn_value) is None:
            return None
        if not self._kernel_synced:
            kernel.load(self._target, self._acceleration, self._heading_turned, self._turn)
            self._kernel_synced = True
        out = kernel.step(sample, slope, heading, follow_yaw, adhesion)
        if out is None:
            return None
        self._kernel_ahead = True
        # the turn is built from out and the kernel's warm start when asked for: only a step
        # that finishes changes that start, and it replaces the pending turn
        self._turn_pending = out
        self._last_pending = (sample.time, out)
        return out

    def _hold(self, time: float, flag: str) -> UpperOutput:
        if self._last is None:  # nothing good yet: stand still at the current targets
            zero = Pair(0.0, 0.0)
            self._last = UpperOutput(
                time,
                self._target,
                zero,
                zero,
                zero,
                0.0,
                "steady-equal",
                0.0,
                0.0,
                0.0,
                0.0,
                zero,
                zero,
            )
        return replace(self._last, time=time, flags=(flag,))

    def _advance(self, sample: BenchSample, terrain: Terrain) -> UpperOutput:
        cfg, vehicle = self.config, self.config.vehicle
        r = vehicle.sprocket_radius
        slips = self._turn.slip_ratio if self._turn and cfg.load_distribution else Pair(0.0, 0.0)
        # the virtual vehicle's speed: mean ground speed of the two tracks' centrelines
        speed = (
            r * (self._target.left * (1 - slips.left) + self._target.right * (1 - slips.right)) / 2
        )
        yaw_rate = cfg.steering.yaw_rate(sample.steering_angle)  # Eq. 49
        kappa = curvature(speed, yaw_rate)  # Eq. 50
        kappa = max(min(kappa, self._max_curvature), -self._max_curvature)
        heading = terrain.heading + (self._heading_turned if terrain.follow_yaw else 0.0)
        if not -math.inf < speed + kappa + heading < math.inf:
            return self._hold(sample.time, FLAG_BAD_SAMPLE)

        flags: tuple[str, ...] = ()
        model_speed = max(speed, MIN_MODEL_SPEED)
        turn = solve_checked(
            vehicle, cfg.soil, float(terrain.slope), heading, model_speed, kappa, self._turn
        )
        if turn.converged:
            self._turn = turn
        else:
            flags = (FLAG_NO_STEADY_STATE,)
            if self._turn is None:
                return self._hold(sample.time, FLAG_NO_STEADY_STATE)
        turn = self._turn
        load = road_load(turn, cfg.load_distribution)
        split = self._split(turn, sample, load, speed, kappa, terrain, heading)

        # Eq. 7 per side; the part of the transfer force not carried as inertia acts as a force
        transfer = r * split.residual_transfer_force
        drive = sample.sprocket_torque
        inertia = Pair(split.left, split.right)
        accel = Pair(
            (drive.left - load.left - transfer) / inertia.left,
            (drive.right - load.right + transfer) / inertia.right,
        )
        target = self._tie_to_turn(
            self._target.left + accel.left * cfg.dt,
            self._target.right + accel.right * cfg.dt,
            turn,
            speed,
        )
        self._update_acceleration(target)
        self._target = target
        self._heading_turned += yaw_rate * cfg.dt if speed > 0 else 0.0
        bench = cfg.bench_inertia
        compensation = Pair(  # Eq. 9
            inertia_compensation_torque(load.left, inertia.left, bench.left, accel.left),
            inertia_compensation_torque(load.right, inertia.right, bench.right, accel.right),
        )
        self._last = UpperOutput(
            time=sample.time,
            target_speed=target,
            road_load=load,
            inertia=inertia,
            compensation_torque=compensation,
            transfer_force=split.transfer_force,
            case=split.case,
            speed=speed,
            yaw_rate=kappa * speed,
            curvature=kappa,
            heading=heading,
            slip_ratio=turn.slip_ratio,
            normal_load=turn.normal_load,
            flags=flags,
        )
        return self._last

    def _split(self, turn, sample, road_load, speed, kappa, terrain, heading) -> InertiaSplit:
        cfg = self.config
        sprocket = self._target
        if not cfg.load_distribution:
            sprocket = Pair(*[speed / cfg.vehicle.sprocket_radius] * 2)
        forces = _split_forces(
            cfg.vehicle,
            turn,
            road_load,
            sample.sprocket_torque,
            terrain.slope,
            heading,
            cfg.load_distribution,
        )
        # What split_inertia would check was checked on entry: the sample (_sample_problem),
        # slope and heading (the solver); the state comes from the solver and Eq. 7. Only the
        # terrain's adhesion is still checked (a bad one raises ValueError: a flagged step).
        return _split_inertia(
            cfg.vehicle,
            speed,
            self._acceleration,
            kappa,
            terrain.slope,
            heading,
            *forces,
            sprocket,
            terrain.adhesion,
        )

    def _tie_to_turn(self, left: float, right: float, turn: SteadyTurn, speed: float) -> Pair:
        """Pull the targets' difference to the steady turn's, keeping their mean (Eq. 7's).

        One rigid vehicle whose yaw follows the steering (Eq. 49) has one pair of sprocket
        speeds per speed: the turn's, slips included (Eqs. 11-12; without load distribution
        the no-slip pair). Eq. 7 per side with the Eq. 45 transfer keeps the two accelerations
        consistent (Eqs. 36-37) but not the speeds, so a difference left by a transient would
        stay for good; it relaxes with KINEMATIC_TIME_CONSTANT instead.
        """
        cfg = self.config
        if cfg.load_distribution:
            solved = turn.sprocket_speed
            want = (solved.right - solved.left) * speed / max(speed, MIN_MODEL_SPEED)
        else:
            want = turn.curvature * speed * cfg.vehicle.track_gauge / cfg.vehicle.sprocket_radius
        mean, difference = (left + right) / 2, right - left
        difference += (want - difference) * cfg.dt / (KINEMATIC_TIME_CONSTANT + cfg.dt)
        return Pair(max(mean - difference / 2, 0.0), max(mean + difference / 2, 0.0))

    def _update_acceleration(self, target: Pair) -> None:
        r, dt = self.config.vehicle.sprocket_radius, self.config.dt
        raw = (
            r * ((target.left - self._target.left) + (target.right - self._target.right)) / (2 * dt)
        )
        blend = dt / (ACCELERATION_FILTER + dt)
        self._acceleration += blend * (raw - self._acceleration)


class _Kernel:
    """The compiled step's arrays (core.upper_compiled) for one UpperLayer."""

    def __init__(self, config: UpperConfig) -> None:
        self.config = config
        self.model = upper_compiled.model_constants(
            config, MIN_MODEL_SPEED, KINEMATIC_TIME_CONSTANT, ACCELERATION_FILTER
        )
        self.packed = _problem(config.vehicle, config.soil, 0.0, 0.0, 1.0, 0.0, "element").packed
        self.state = np.zeros(len(upper_compiled.STATE_FIELDS))
        self.warm = np.zeros(3)
        self.jacobian = np.eye(3)
        self.out = np.zeros(len(upper_compiled.OUTPUT_FIELDS) + 14)

    def load(self, target: Pair, acceleration: float, heading_turned: float,
             turn: SteadyTurn) -> None:
        """Take over the Python path's state."""
        self.state[:] = (*target, acceleration, heading_turned, *turn.slip_ratio)
        self.warm[:] = turn.unknowns
        self.jacobian[:, :] = turn.jacobian

    def step(self, sample: BenchSample, slope: float, heading: float, follow_yaw: bool,
             adhesion: Pair | None) -> list[float] | None:
        """The outputs (OUTPUT_FIELDS, then the track table) of a compiled step on that terrain
        (Terrain's fields), or None."""
        speed, torque = sample.sprocket_speed, sample.sprocket_torque
        limit = adhesion is not None
        adhesion_l, adhesion_r = adhesion if limit else (0.0, 0.0)
        # floats throughout (an int or a bool would make numba compile it again)
        failed = upper_compiled.upper_step_scalars(
            self.packed, self.model, self.state, self.warm, self.jacobian, float(speed[0]),
            float(speed[1]), float(torque[0]), float(torque[1]), float(sample.steering_angle),
            float(slope), float(heading), 1.0 if follow_yaw else 0.0, 1.0 if limit else 0.0,
            float(adhesion_l), float(adhesion_r), self.out)  # fmt: skip
        return None if failed else self.out.tolist()

    def turn(self, out: list[float], warm: np.ndarray, jacobian: np.ndarray) -> SteadyTurn:
        """The SteadyTurn a compiled step solved, as core.road_load.solve_checked returns it."""
        fields = dict(zip(upper_compiled.OUTPUT_FIELDS, out, strict=False))
        p = _problem(self.config.vehicle, self.config.soil, fields["slope"], fields["heading"],
                     fields["model_speed"], fields["curvature"], "element")
        tracks = np.array(out[len(upper_compiled.OUTPUT_FIELDS):]).reshape(2, 7)
        evaluation = _Evaluation(np.zeros(3), fields["norm"], tracks, fields["y0"],
                                 fields["drag"], False)  # fmt: skip
        return _result(p, warm, "", evaluation, jacobian)


def road_load(turn: SteadyTurn, load_distribution: bool = True) -> Pair:
    """T_l per side: the steady-turn sprocket torques (slope, soil, steering, drag).  # Eq. 6

    Without load distribution the whole vehicle's road load is halved between the sides.
    """
    if load_distribution:
        return turn.sprocket_torque
    half = (turn.sprocket_torque.left + turn.sprocket_torque.right) / 2
    return Pair(half, half)


def inertia_split(
    vehicle: VehicleParams,
    turn: SteadyTurn,
    road_load: Pair,
    *,
    drive_torque: Pair,
    speed: float,
    acceleration: float,
    curvature: float,
    sprocket_speed: Pair,
    slope: float,
    heading: float,
    adhesion: Pair | None = None,
    load_distribution: bool = True,
) -> InertiaSplit:
    """The inertia split at an operating point, with the road load as each side's resistance.

    F_r,i = T_l,i/r − m_i·g·sinγ·cosθ, so a vehicle whose drive torques equal the road loads
    transfers nothing (F_drag = 0, Eq. 45): the steering couple inside T_l is not inertia.
    Without load distribution the loads count as equal (Eq. 32: half the vehicle per side).
    """
    loads, thrust, resistance = _split_forces(
        vehicle, turn, road_load, drive_torque, slope, heading, load_distribution
    )
    return split_inertia(
        vehicle,
        speed=speed,
        acceleration=acceleration,
        curvature=curvature,
        slope=slope,
        heading=heading,
        normal_load=loads,
        thrust=thrust,
        resistance=resistance,
        sprocket_speed=sprocket_speed,
        adhesion=adhesion,
    )


def _split_forces(
    vehicle: VehicleParams,
    turn: SteadyTurn,
    road_load: Pair,
    drive_torque: Pair,
    slope: float,
    heading: float,
    load_distribution: bool,
) -> tuple[Pair, Pair, Pair]:
    """(normal load, thrust, resistance) per side for the split; see ``inertia_split``."""
    r = vehicle.sprocket_radius
    loads = turn.normal_load if load_distribution else _EQUAL_LOADS
    total = loads.left + loads.right
    masses = (vehicle.mass * loads.left / total, vehicle.mass * loads.right / total)  # Eq. 42
    grade = G * math.sin(slope) * math.cos(heading)  # downhill pull per kg along the vehicle
    thrust = Pair(drive_torque[0] / r, drive_torque[1] / r)
    resistance = Pair(road_load[0] / r - masses[0] * grade, road_load[1] / r - masses[1] * grade)
    return loads, thrust, resistance

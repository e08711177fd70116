"""The emulated bench: plant physics, command path, sensors, disturbances, driver, stop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from core.bench_interface import BenchSample, VirtualClock
from core.pair import Pair
from core.profiles import CommandDelay, SensorBias, TorquePulse
from drivers.emulated import (
    DriveFault,
    EmulatedBench,
    EmulatorParams,
    LoadMotorParams,
    SensorParams,
    ShaftParams,
    SideParams,
    VehicleUnderTestParams,
)

pytestmark = pytest.mark.unit

QUIET = SensorParams(speed_noise=0.0, speed_quantum=0.0, torque_noise=0.0, torque_quantum=0.0)
FRICTIONLESS = ShaftParams(inertia=50.0, viscous_friction=0.0, coulomb_friction=0.0)


def params(shaft: ShaftParams = FRICTIONLESS, sensors: SensorParams = QUIET,
           motor: LoadMotorParams | None = None, **kwargs: object) -> EmulatorParams:
    side = SideParams(motor=motor or LoadMotorParams(), shaft=shaft, sensors=sensors)
    return EmulatorParams(left=side, right=side, **kwargs)


def drive_loop(bench: EmulatedBench, clock: VirtualClock, until: float,
               command: Pair | None = None, dt: float = 0.001) -> list:
    """A 1 kHz loop: read, write the command, advance; returns the true states."""
    states = []
    n0 = round(clock.now() / dt)
    for n in range(n0, round(until / dt)):
        clock.wait_until((n + 1) * dt)
        bench.read()
        if command is not None:
            bench.write(command)
        states.append(bench.true_state())
    return states


# --- shaft physics (Eq. 8) -------------------------------------------------------------------


def test_balanced_torques_hold_speed_without_friction() -> None:
    clock = VirtualClock()
    torques = Pair(9_000.0, 13_000.0)
    bench = EmulatedBench(clock, params(), feedforward=torques, initial_speed=17.5)
    states = drive_loop(bench, clock, 5.0, command=torques)
    assert states[-1].drive_torque == pytest.approx(torques, abs=1e-9)
    assert states[-1].speed == pytest.approx((17.5, 17.5), abs=1e-9)


def test_bench_starts_in_equilibrium_at_speed_with_friction() -> None:
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(shaft=ShaftParams()), feedforward=Pair(9e3, 13e3),
                          initial_speed=17.5)
    state = drive_loop(bench, clock, 2.0)[-1]
    # motor torque = T_e - b·ω - T_c (Eq. 8 with no acceleration)
    assert state.motor_torque.left == pytest.approx(9e3 - 5.0 * 17.5 - 80.0, rel=1e-9)
    assert state.speed == pytest.approx((17.5, 17.5), abs=1e-9)


def test_viscous_spin_down_is_exponential() -> None:
    clock = VirtualClock()
    shaft = ShaftParams(inertia=50.0, viscous_friction=5.0, coulomb_friction=0.0)
    bench = EmulatedBench(clock, params(shaft=shaft), initial_speed=20.0, initial_motor_torque=0.0)
    for t in (1.0, 5.0, 10.0):
        clock.wait_until(t)
        assert bench.true_state().speed.left == pytest.approx(20.0 * math.exp(-5.0 * t / 50.0),
                                                              rel=1e-9)


def test_coulomb_spin_down_is_linear_and_settles_at_rest() -> None:
    clock = VirtualClock()
    shaft = ShaftParams(inertia=50.0, viscous_friction=0.0, coulomb_friction=100.0,
                        coulomb_smoothing_speed=1e-6)  # very stiff: needs the implicit step
    bench = EmulatedBench(clock, params(shaft=shaft), initial_speed=10.0, initial_motor_torque=0.0)
    clock.wait_until(2.0)
    assert bench.true_state().speed.left == pytest.approx(10.0 - 100.0 / 50.0 * 2.0, abs=1e-6)
    speeds = [s.speed.left for s in drive_loop(bench, clock, 8.0)]
    assert min(speeds) > -1e-6  # no chattering through zero
    assert abs(speeds[-1]) < 1e-6


def test_torque_pulse_is_an_impulse_on_its_side_only() -> None:
    clock = VirtualClock()
    pulse = TorquePulse(side="left", amplitude=500.0, start=1.0, duration=0.1)
    bench = EmulatedBench(clock, params(), initial_speed=10.0, disturbances=[pulse])
    states = drive_loop(bench, clock, 2.0, command=Pair(0.0, 0.0))
    peak = max(s.disturbance_torque.left for s in states)
    assert peak == 500.0
    assert states[-1].disturbance_torque.left == 0.0
    assert states[-1].speed.left == pytest.approx(10.0 - 500.0 * 0.1 / 50.0, abs=1e-9)
    assert states[-1].speed.right == pytest.approx(10.0, abs=1e-12)
    assert max(abs(s.motor_torque.left) for s in states) == 0.0  # open loop: motor unmoved


# --- load motor and command path -------------------------------------------------------------


def test_motor_step_reaches_63_percent_after_delay_plus_time_constant() -> None:
    clock = VirtualClock()
    motor = LoadMotorParams(time_constant=0.003, transport_delay=0.001)
    bench = EmulatedBench(clock, params(motor=motor))
    clock.wait_until(0.1)
    bench.write(Pair(10_000.0, -10_000.0))
    clock.wait_until(0.1 + 0.001)
    assert bench.true_state().motor_torque == (0.0, 0.0)  # still in the command path
    clock.wait_until(0.1 + 0.001 + 0.003)
    torque = bench.true_state().motor_torque
    assert torque.left == pytest.approx(10_000.0 * (1 - math.exp(-1)), rel=0.01)
    assert torque.right == pytest.approx(-torque.left)


def test_motor_command_is_clamped_to_its_limit() -> None:
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(motor=LoadMotorParams(max_torque=20_000.0)))
    bench.write(Pair(50_000.0, -50_000.0))
    clock.wait_until(0.5)
    assert bench.true_state().motor_torque == pytest.approx((20_000.0, -20_000.0), rel=1e-9)


def test_command_delay_shifts_the_motor_response_by_exactly_the_delay() -> None:
    runs = []
    for disturbances in ((), (CommandDelay(side="left", delay=0.1, start=0.5),)):
        clock = VirtualClock()
        bench = EmulatedBench(clock, params(), disturbances=disturbances)
        drive_loop(bench, clock, 1.0, command=Pair(0.0, 0.0))
        runs.append(drive_loop(bench, clock, 1.5, command=Pair(5_000.0, 5_000.0)))
    plain = np.array([s.motor_torque for s in runs[0]])
    delayed = np.array([s.motor_torque for s in runs[1]])
    shift = 100  # 0.1 s at 1 kHz
    assert plain[50, 0] > 4_000.0  # the response itself is fast
    np.testing.assert_allclose(delayed[shift:, 0], plain[:-shift, 0], rtol=0, atol=1e-9)
    assert np.all(delayed[:shift, 0] == 0.0)
    np.testing.assert_array_equal(delayed[:, 1], plain[:, 1])  # the other side is untouched


def test_delay_longer_than_the_buffer_is_refused() -> None:
    emulator = params(max_command_delay=0.5)
    with pytest.raises(ValueError, match=r"delay: 0\.6 s exceeds .*max_command_delay = 0\.5"):
        EmulatedBench(VirtualClock(), emulator,
                      disturbances=[CommandDelay(side="left", delay=0.6, start=1.0)])
    bench = EmulatedBench(VirtualClock(), emulator)
    bench.inject(CommandDelay(side="right", delay=0.5, start=1.0))  # the limit itself fits
    with pytest.raises(ValueError, match="delay"):
        bench.inject(CommandDelay(side="right", delay=0.75, start=1.0))


# --- sensors ---------------------------------------------------------------------------------


def test_sensor_noise_bias_and_quantisation_statistics() -> None:
    sensors = SensorParams(speed_noise=0.02, speed_bias=0.05, speed_quantum=0.001,
                           torque_noise=20.0, torque_bias=-30.0, torque_quantum=2.0)
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(sensors=sensors), feedforward=Pair(5e3, 5e3),
                          initial_speed=10.0)
    samples = []
    for n in range(1, 20_001):
        clock.wait_until(n * 0.001)
        samples.append(bench.read())
    speed = np.array([s.sprocket_speed for s in samples])
    torque = np.array([s.sprocket_torque for s in samples])
    n = len(samples)
    assert speed.mean(axis=0) == pytest.approx((10.05, 10.05), abs=4 * 0.02 / math.sqrt(n))
    assert torque.mean(axis=0) == pytest.approx((4_970.0, 4_970.0), abs=4 * 20.0 / math.sqrt(n))
    # quantisation adds q²/12 to the variance
    assert speed.std(axis=0) == pytest.approx([math.hypot(0.02, 0.001 / math.sqrt(12))] * 2,
                                              rel=0.03)
    assert torque.std(axis=0) == pytest.approx([math.hypot(20.0, 2.0 / math.sqrt(12))] * 2,
                                               rel=0.03)
    for values, quantum in ((speed, 0.001), (torque, 2.0)):
        steps = values / quantum
        assert np.max(np.abs(steps - np.round(steps))) < 1e-6
    assert np.corrcoef(speed[:, 0], speed[:, 1])[0, 1] == pytest.approx(0.0, abs=0.05)


def test_sensor_bias_disturbance_shifts_one_channel_from_its_start() -> None:
    clock = VirtualClock()
    bias = SensorBias(side="right", channel="torque", value=250.0, start=1.0)
    bench = EmulatedBench(clock, params(), feedforward=Pair(4e3, 6e3), disturbances=[bias])
    clock.wait_until(0.999)
    before = bench.read()
    clock.wait_until(1.0)
    after = bench.read()
    assert before.sprocket_torque == pytest.approx((4e3, 6e3), abs=1e-9)
    assert after.sprocket_torque == pytest.approx((4e3, 6e3 + 250.0), abs=1e-9)
    assert after.sprocket_speed == pytest.approx(before.sprocket_speed, abs=1e-12)


def test_drive_fault_is_reported_from_its_start() -> None:
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(), disturbances=[DriveFault("left", start=0.5)])
    clock.wait_until(0.499)
    assert bench.read().faults == ()
    clock.wait_until(0.5)
    assert bench.read().faults == ("drive_fault:left",)


def test_same_seed_same_samples_other_seed_other_noise() -> None:
    def run(seed: int) -> list:
        clock = VirtualClock()
        bench = EmulatedBench(clock, driver_input=lambda t, v: (3.0, 0.0, 0.05), seed=seed)
        out = []
        for n in range(1, 2_001):
            clock.wait_until(n * 0.001)
            out.append(bench.read())
            bench.write(Pair(1_000.0, 1_000.0))
        return out

    first, again, other = run(7), run(7), run(8)
    assert first == again
    speeds = np.array([s.sprocket_speed for s in first])
    other_speeds = np.array([s.sprocket_speed for s in other])
    assert np.mean(speeds != other_speeds) > 0.9


def test_samples_are_bench_samples_of_pairs() -> None:
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(), feedforward=Pair(4e3, 6e3), initial_speed=10.0,
                          disturbances=[DriveFault("left", start=0.0)])
    clock.wait_until(0.001)
    sample = bench.read()
    assert type(sample) is BenchSample
    assert type(sample.sprocket_speed) is Pair and type(sample.sprocket_torque) is Pair
    assert sample.time == 0.001 and sample.steering_angle == 0.0
    assert sample.faults == ("drive_fault:left",)
    assert sample.sprocket_speed == pytest.approx((10.0, 10.0), abs=1e-9)
    assert sample.sprocket_torque.right == pytest.approx(6e3, abs=1e-9)
    assert BenchSample(time=0.0, sprocket_speed=Pair(0.0, 0.0), sprocket_torque=Pair(0.0, 0.0),
                       steering_angle=0.0).faults == ()


# --- vehicle under test ----------------------------------------------------------------------


def test_driver_reaches_target_speed_and_speed_difference_against_constant_load() -> None:
    dw_target = 0.1 * 3.5 / 0.286  # Δω* of a 0.1 rad/s yaw rate without slip
    clock = VirtualClock()
    bench = EmulatedBench(clock, driver_input=lambda t, v: (5.0, 0.2, dw_target),
                          feedforward=3_000.0)
    load = Pair(2_000.0, 2_000.0)
    final = drive_loop(bench, clock, 20.0, command=load)[-1]
    speed = 0.286 * (final.speed.left + final.speed.right) / 2
    assert speed == pytest.approx(5.0, abs=0.01)
    assert final.speed.right - final.speed.left == pytest.approx(dw_target, rel=0.01)
    # steady state of Eq. 8: drive torque = load + viscous + Coulomb friction
    for side in (0, 1):
        expected = load[side] + 5.0 * final.speed[side] + 80.0
        assert final.drive_torque[side] == pytest.approx(expected, rel=1e-3)
    assert bench.read().steering_angle == 0.2


def test_drive_unit_limits_and_anti_windup() -> None:
    # a shaft as heavy as a vehicle's J_equ keeps the drive unit at its limits for seconds
    vehicle = VehicleUnderTestParams(max_torque=3_000.0, max_power=30_000.0)
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(shaft=replace(FRICTIONLESS, inertia=1_500.0),
                                        vehicle=vehicle),
                          driver_input=lambda t, v: (5.0, 0.0, 0.0))
    states = drive_loop(bench, clock, 30.0, command=Pair(500.0, 500.0))
    drive = np.array([s.drive_torque.left for s in states])
    omega = np.array([s.speed.left for s in states])
    assert drive.max() == pytest.approx(3_000.0, abs=1e-6)
    # the limit is applied to the command at 100 Hz and T_e lags it: a hair over at most
    assert (drive * omega).max() == pytest.approx(30_000.0, rel=0.01)
    speed = 0.286 * omega
    assert np.argmax(speed > 4.9) > 10_000  # saturated for more than 10 s
    # without anti-windup the integrator would carry it to ~7.2 m/s
    assert speed.max() < 5.0 * 1.005
    assert speed[-1] == pytest.approx(5.0, abs=0.005)


def test_extra_reads_between_writes_leave_the_plant_unchanged() -> None:
    """The plant lives on the substep grid: how often it is read (and so how the time is cut
    into stretches between the driver's updates and the events) changes nothing."""
    rng = np.random.default_rng(3)

    def run(extra_reads: bool) -> list:
        clock = VirtualClock()
        bench = EmulatedBench(  # near its targets: the driver's PI is active, not clamped
            clock, driver_input=lambda t, v: (4.0, 0.1, 0.3), feedforward=Pair(1_000.0, 1_200.0),
            disturbances=[TorquePulse(side="left", amplitude=800.0, start=0.2013, duration=0.1),
                          CommandDelay(side="right", delay=0.02, start=0.3071)],  # off-grid
            initial_speed=Pair(13.8, 14.2),
        )  # fmt: skip
        states = []
        for n in range(1, 151):  # a new command every 3 ms, off the driver's 10 ms grid
            if extra_reads:
                for t in np.sort(rng.uniform((n - 1) * 0.003, n * 0.003, 3)):
                    clock.wait_until(float(t))
                    bench.read()
            clock.wait_until(n * 0.003)
            bench.write(Pair(1_000.0 + 10.0 * n, 1_200.0 - 5.0 * n))
            states.append(bench.true_state())
        return states

    states = run(extra_reads=False)
    assert run(extra_reads=True) == states
    drive = np.array([s.drive_torque for s in states])
    assert np.ptp(drive, axis=0).min() > 100.0  # the driver moved the drive torques
    assert np.abs(drive).max() < 20_000.0  # and not into a limit


def test_integer_commands_and_limits_act_like_floats() -> None:
    def final_state(command: Pair, max_torque: float) -> object:
        clock = VirtualClock()
        bench = EmulatedBench(clock, params(motor=LoadMotorParams(max_torque=max_torque)))
        for n in range(1, 101):
            clock.wait_until(n * 0.001)
            bench.read()
            bench.write(command)
        return bench.true_state()

    as_ints = final_state(Pair(5_000, 30_000), 20_000)  # type: ignore[arg-type]
    assert as_ints == final_state(Pair(5_000.0, 30_000.0), 20_000.0)
    assert as_ints.motor_input == (5_000.0, 20_000.0)


# --- stop ------------------------------------------------------------------------------------


def test_stop_ramps_torque_to_zero_and_ignores_later_writes() -> None:
    clock = VirtualClock()
    bench = EmulatedBench(clock, params(stop_ramp_time=0.05), feedforward=Pair(8e3, 8e3))
    drive_loop(bench, clock, 1.0, command=Pair(8e3, -6e3))
    bench.stop()
    assert bench.stopped and bench.stop_time == pytest.approx(1.0)
    clock.wait_until(1.025)
    half = bench.true_state()
    assert half.motor_input == pytest.approx((4e3, -3e3), rel=0.02)
    clock.wait_until(1.05)
    assert bench.true_state().motor_torque == (0.0, 0.0)
    states = drive_loop(bench, clock, 2.0, command=Pair(9e3, 9e3))
    assert all(s.motor_torque == (0.0, 0.0) and s.stopped for s in states)


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: ShaftParams(inertia=-1.0), "inertia"),
        (lambda: ShaftParams(viscous_friction=math.nan), "viscous_friction"),
        (lambda: LoadMotorParams(time_constant=math.inf), "time_constant"),
        (lambda: LoadMotorParams(transport_delay=-0.001), "transport_delay"),
        (lambda: SensorParams(torque_noise=-1.0), "torque_noise"),
        (lambda: SensorParams(speed_bias=math.nan), "speed_bias"),
        (lambda: VehicleUnderTestParams(max_power=0.0), "max_power"),
        (lambda: EmulatorParams(substep=0.0), "substep"),
        (lambda: EmulatorParams(vehicle=VehicleUnderTestParams(driver_period=1e-4)),
         "driver_period"),
        (lambda: TorquePulse(side="middle", amplitude=500.0, start=1.0, duration=0.1), "side"),
        (lambda: TorquePulse(side="left", amplitude=500.0, start=1.0, duration=0.0), "duration"),
        (lambda: SensorBias(side="left", channel="pressure", value=1.0, start=0.0), "channel"),
        (lambda: CommandDelay(side="left", delay=-0.1, start=0.0), "delay"),
    ],
)
def test_invalid_configuration_names_the_field(build, field: str) -> None:
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        build()


def test_non_finite_command_and_initial_speed_are_refused() -> None:
    bench = EmulatedBench(VirtualClock())
    with pytest.raises(ValueError, match=r"torque_command\.right"):
        bench.write(Pair(0.0, math.nan))
    with pytest.raises(ValueError, match="initial_speed"):
        EmulatedBench(VirtualClock(), initial_speed=math.inf)


def test_frozen_configs_can_be_varied_per_side() -> None:
    left = SideParams(shaft=replace(FRICTIONLESS, inertia=25.0), sensors=QUIET)
    right = SideParams(shaft=FRICTIONLESS, sensors=QUIET)
    clock = VirtualClock()
    bench = EmulatedBench(clock, EmulatorParams(left=left, right=right),
                          feedforward=Pair(1_000.0, 1_000.0), initial_motor_torque=0.0)
    clock.wait_until(1.0)
    speed = bench.true_state().speed
    assert speed.left == pytest.approx(2 * speed.right, rel=1e-9)  # half the inertia


def test_unknown_disturbance_type_is_refused() -> None:
    with pytest.raises(ValueError, match="disturbance: unknown type str"):
        EmulatedBench(VirtualClock(), disturbances=["pulse"])  # type: ignore[list-item]

"""Lower-layer control (core/control.py) in closed loop against a small simulated bench.

The plant, per side: J_b·ω̇ = T_e − T_m − T_ext − T_d(ω) (Eq. 8), T_d = viscous + Coulomb
friction; the load-motor torque T_m follows the command through a 1 ms transport delay and a
2 ms first-order lag; integrated with 10 substeps per 1 ms controller step. The vehicle's drive
torque T_e is prescribed and measured exactly by the torque flange; T_ext is an unmeasured torque
disturbance on the load side (the paper's "pulse on the left load simulation system").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from core.control import (
    BenchModel,
    CrossCoupler,
    CrossCouplingGains,
    LowerLayer,
    LowerLayerConfig,
    SpeedTracker,
    SpeedTrackingGains,
    TorqueModeController,
    TorqueModeGains,
    inertia_compensation_torque,
    sync_error,
)
from core.pair import Pair

pytestmark = pytest.mark.unit

DT = 0.001
SPEED = 17.5  # rad/s, 5 m/s on the paper's 0.286 m sprockets
DRIVE = 9000.0  # N·m, the order of Table 1's sprocket torques
VISCOUS = 4.0  # N·m·s/rad, plant friction
COULOMB = 150.0  # N·m
KNOWN_FRICTION = BenchModel(viscous_friction=VISCOUS, coulomb_friction=COULOMB)


# --- the simulated bench ------------------------------------------------------------------------


@dataclass
class Shaft:
    """One side of the bench: shaft + load motor (lag and transport delay), friction."""

    speed: float
    motor_torque: float
    inertia: float = 40.0  # kg·m²
    viscous: float = VISCOUS
    coulomb: float = COULOMB
    lag: float = 0.002  # s
    delay_steps: int = 1  # transport delay of the torque command, in controller steps
    substeps: int = 10
    commands: list[float] = field(default_factory=list)

    def friction(self, speed: float) -> float:
        return self.viscous * speed + self.coulomb * math.tanh(speed / 0.01)

    def advance(self, command: float, drive: float, external: float = 0.0) -> None:
        """One controller step of DT: the command takes effect after ``delay_steps``."""
        self.commands.append(command)
        applied = self.commands[max(len(self.commands) - 1 - self.delay_steps, 0)]
        h = DT / self.substeps
        follow = 1.0 - math.exp(-h / self.lag)
        for _ in range(self.substeps):
            self.motor_torque += follow * (applied - self.motor_torque)
            net = drive - self.motor_torque - external - self.friction(self.speed)
            self.speed += h * net / self.inertia


def steady_shaft(speed: float = SPEED, drive: float = DRIVE) -> Shaft:
    """A shaft already turning at ``speed`` with the motor holding it there."""
    shaft = Shaft(speed=speed, motor_torque=0.0)
    shaft.motor_torque = drive - shaft.friction(speed)
    shaft.commands.append(shaft.motor_torque)
    return shaft


PairFn = Callable[[float], tuple[float, float]]


def constant_speed(t: float) -> tuple[float, float]:
    return (SPEED, SPEED)


def constant_drive(t: float) -> tuple[float, float]:
    return (DRIVE, DRIVE)


def no_disturbance(t: float) -> tuple[float, float]:
    return (0.0, 0.0)


def left_pulse(amplitude: float = 500.0, start: float = 0.5, duration: float = 0.5) -> PairFn:
    def disturbance(t: float) -> tuple[float, float]:
        return (amplitude if start <= t < start + duration else 0.0, 0.0)

    return disturbance


def simulate(
    config: LowerLayerConfig,
    duration: float,
    target: PairFn = constant_speed,
    drive: PairFn = constant_drive,
    disturbance: PairFn = no_disturbance,
    left_reference_delay: Callable[[float], int] | None = None,
    road_load: tuple[Pair, Pair] | None = None,
) -> dict[str, np.ndarray]:
    """Run the lower layer against two simulated shafts; the trace as arrays per channel.

    ``left_reference_delay(t)`` (steps) delays the left side's speed reference between the
    cross-coupler and the left tracker: the left subsystem receives its command late.
    """
    lower = LowerLayer(config)
    if road_load is not None:
        lower.set_road_load(*road_load)
    shafts = (
        steady_shaft(target(0.0)[0], drive(0.0)[0]),
        steady_shaft(target(0.0)[1], drive(0.0)[1]),
    )
    left_references: list[float] = []
    rows = []
    for n in range(round(duration / DT)):
        t = n * DT
        goal, torque = Pair(*target(t)), Pair(*drive(t))
        speed = Pair(shafts[0].speed, shafts[1].speed)
        reference = lower.speed_references(goal, speed)
        if left_reference_delay is not None:
            left_references.append(reference.left)
            delayed = left_references[max(len(left_references) - 1 - left_reference_delay(t), 0)]
            reference = Pair(delayed, reference.right)
        command = lower.torque_commands(reference, speed, torque)
        rows.append((t, *goal, *speed, *command, lower.sync_error, lower.correction))
        external = disturbance(t)
        for side in (0, 1):
            shafts[side].advance(command[side], torque[side], external[side])
    names = ("t", "target_l", "target_r", "speed_l", "speed_r", "command_l", "command_r",
             "sync_error", "correction")  # fmt: skip
    return dict(zip(names, np.array(rows).T, strict=True))


def with_ccc(enabled: bool, base: LowerLayerConfig | None = None) -> LowerLayerConfig:
    base = base if base is not None else LowerLayerConfig(bench=KNOWN_FRICTION)
    return replace(base, cross_coupling=replace(base.cross_coupling, enabled=enabled))


def peak(values: np.ndarray) -> float:
    return float(np.max(np.abs(values)))


# --- speed tracking -----------------------------------------------------------------------------


def test_feedforward_is_eq8_solved_for_the_load_torque() -> None:
    """First step (no history yet): u = T_e − J_b·(ω* − ω)/Δt − T_d,model(ω) − kp·e."""
    bench = BenchModel(inertia=50.0, viscous_friction=3.0, coulomb_friction=100.0)
    gains = SpeedTrackingGains(reach_time=0.02, kp=200.0)
    u = SpeedTracker(gains, bench).step(target_next=18.0, speed=17.5, sprocket_torque=9000.0)
    expected = 9000.0 - 50.0 * 0.5 / 0.02 - (3.0 * 17.5 + 100.0) - 200.0 * 0.5
    assert u == pytest.approx(expected, abs=1e-9)  # 9000 − 1250 − 152.5 − 100 = 7497.5


@pytest.mark.parametrize(("viscous", "coulomb"), [(3.0, 0.0), (0.0, 100.0), (0.0, 0.0)])
def test_feedforward_subtracts_whichever_friction_the_model_has(
    viscous: float, coulomb: float
) -> None:
    bench = BenchModel(inertia=50.0, viscous_friction=viscous, coulomb_friction=coulomb)
    u = SpeedTracker(SpeedTrackingGains(reach_time=0.02), bench).step(18.0, 17.5, 9000.0)
    assert u == pytest.approx(9000.0 - 50.0 * 0.5 / 0.02 - (viscous * 17.5 + coulomb), abs=1e-9)


def test_tracking_converges_after_a_target_step() -> None:
    """Step 17.5 → 18.5 rad/s: within 1 % of the step (0.01 rad/s) 0.12 s after it, and stays;
    the speed rises like a first-order lag with time constant ≈ reach_time (25 ms)."""
    step_time, step = 0.2, 1.0
    trace = simulate(with_ccc(True), 1.2, target=lambda t: (SPEED + step * (t >= step_time),) * 2)
    t, error = trace["t"], trace["speed_l"] - trace["target_l"]
    assert peak(error[t >= step_time + 0.12]) < 0.01 * step  # measured: 0.0067, from 0.09 s
    rise = trace["speed_l"][np.searchsorted(t, step_time + 0.025)] - SPEED
    assert 0.5 * step < rise < 0.75 * step  # 1 − e⁻¹ = 0.63 for a pure 25 ms lag
    assert np.max(trace["speed_l"]) - (SPEED + step) < 0.02 * step  # overshoot under 2 %
    assert np.array_equal(trace["speed_l"], trace["speed_r"])  # equal sides: ε stays 0


def test_disturbance_observer_removes_the_steady_error_of_unmodelled_friction() -> None:
    """The bench model knows no friction (220 N·m at 17.5 rad/s). Without the integrator, only
    the observer can remove the resulting offset: off, it is T_d/(J_b/Δt) = 220/1600 rad/s."""
    base = LowerLayerConfig(cross_coupling=CrossCouplingGains(enabled=False))
    friction = VISCOUS * SPEED + COULOMB
    results = {}
    for dob in (True, False):
        tracking = replace(base.tracking, ki=0.0, dob_enabled=dob)
        trace = simulate(replace(base, tracking=tracking), 2.0)
        results[dob] = float(np.mean(trace["speed_l"][-200:] - SPEED))
    assert results[False] == pytest.approx(-friction / 1600.0, rel=0.02)  # −0.1375 rad/s
    assert abs(results[True]) < 0.01 * abs(results[False])

    lower = LowerLayer(replace(base, tracking=replace(base.tracking, ki=0.0)))
    shaft = steady_shaft()
    for _ in range(2000):
        command = lower.step(Pair(SPEED, SPEED), Pair(shaft.speed, shaft.speed), Pair(DRIVE, DRIVE))
        shaft.advance(command.left, DRIVE)
    assert lower.disturbance_estimate.left == pytest.approx(friction, rel=0.01)


def test_disturbance_observer_with_the_default_integrator_still_converges_faster() -> None:
    """With the default PI the integrator alone also gets there, but slowly (3.2 s)."""
    base = LowerLayerConfig(cross_coupling=CrossCouplingGains(enabled=False))
    mean_error = {}
    for dob in (True, False):
        trace = simulate(replace(base, tracking=replace(base.tracking, dob_enabled=dob)), 1.5)
        late = trace["t"] >= 0.5
        mean_error[dob] = float(np.mean(np.abs(trace["speed_l"][late] - SPEED)))
    assert mean_error[False] > 10.0 * mean_error[True]  # measured: 0.102 vs 0.0043 rad/s


def test_anti_windup_limits_the_overshoot_after_a_long_saturation() -> None:
    """The vehicle pushes 10.4 kN·m for 1 s against a 10 kN·m load motor: the command clips and
    the shaft runs away by ~4 rad/s. Once the push ends, a wound-up integrator over-brakes."""
    push_start, push_end = 0.2, 1.2

    def drive(t: float) -> tuple[float, float]:
        return (10_400.0 if push_start <= t < push_end else DRIVE,) * 2

    undershoot, recovered = {}, {}
    for anti_windup in (True, False):
        config = LowerLayerConfig(
            bench=replace(KNOWN_FRICTION, max_torque=10_000.0),
            tracking=SpeedTrackingGains(anti_windup=anti_windup),
        )
        trace = simulate(config, 6.0, drive=drive)
        assert np.max(trace["command_l"]) == 10_000.0  # it did clip
        assert np.max(trace["speed_l"]) - SPEED > 3.0  # and ran away
        after = trace["t"] >= push_end
        undershoot[anti_windup] = float(SPEED - np.min(trace["speed_l"][after]))
        recovered[anti_windup] = peak(trace["speed_l"][trace["t"] >= push_end + 0.3] - SPEED)
    assert undershoot[True] < 0.02  # measured: 0.0045 rad/s
    assert undershoot[False] > 5.0 * undershoot[True]  # measured: 0.77 rad/s
    assert recovered[True] < 0.01  # measured: 0.0045 rad/s
    assert recovered[False] > 0.5  # measured: 0.77 rad/s, still 0.26 rad/s 3.8 s later


def test_saturated_command_never_exceeds_the_limit() -> None:
    tracker = SpeedTracker(SpeedTrackingGains(), BenchModel(max_torque=5000.0))
    commands = [tracker.step(0.0, 30.0 * (k % 2), 9000.0) for k in range(100)]
    assert max(abs(u) for u in commands) == 5000.0


# --- cross-coupling -----------------------------------------------------------------------------


def test_equal_targets_give_the_figure_9_form() -> None:
    """ε with equal targets is ω_l − ω_r (Figure 9): the general coupler fed any common target
    gives the same corrections as one fed zero targets, whose ε is literally ω_l − ω_r."""
    rng = np.random.default_rng(4)
    general, figure_9 = CrossCoupler(CrossCouplingGains()), CrossCoupler(CrossCouplingGains())
    for common, left, right in rng.normal([17.5, 17.5, 17.5], [2.0, 0.1, 0.1], (500, 3)):
        speed = Pair(left, right)
        assert sync_error(Pair(common, common), speed) == pytest.approx(left - right, abs=1e-12)
        c_general = general.step(Pair(common, common), speed)
        c_figure_9 = figure_9.step(Pair(0.0, 0.0), speed)
        assert c_general == pytest.approx(c_figure_9, abs=1e-9)


def test_sync_error_is_relative_to_each_sides_target() -> None:
    """Figure 11: different targets, both sides on target → no sync error."""
    assert sync_error(Pair(16.81, 18.24), Pair(16.81, 18.24)) == 0.0
    assert sync_error(Pair(16.8, 18.2), Pair(16.9, 18.2)) == pytest.approx(0.1)
    assert sync_error(Pair(16.8, 18.2), Pair(16.9, 18.3)) == pytest.approx(0.0, abs=1e-12)


def test_left_ahead_gets_negative_compensation() -> None:
    """§5.1: ε > 0 (left ahead) → left reference lowered, right raised, by the same c."""
    lower = LowerLayer()
    reference = lower.speed_references(Pair(17.5, 17.5), Pair(17.6, 17.5))
    assert lower.sync_error == pytest.approx(0.1)
    c = 2.2 * 0.1 + 15.0 * DT * 0.1  # backward Euler: the first step integrates already
    assert lower.correction == pytest.approx(c)
    assert reference == pytest.approx((17.5 - c, 17.5 + c))


def test_cross_coupler_is_eq51_discretised_with_backward_euler() -> None:
    coupler = CrossCoupler(CrossCouplingGains(kp=2.2, ki=15.0, max_correction=10.0), dt=DT)
    outputs = [coupler.step(Pair(0.0, 0.0), Pair(0.1, 0.0)) for _ in range(1000)]
    for n in (1, 10, 1000):
        assert outputs[n - 1] == pytest.approx(0.1 * (2.2 + 15.0 * DT * n), rel=1e-9)


def test_cross_coupler_anti_windup_when_the_output_clamps() -> None:
    """10 s of ε = +1 rad/s, then ε = −0.1: with anti-windup the clamped integrator has not
    grown and the correction turns at once; without it, 150 rad/s of integral hold it."""
    results = {}
    for anti_windup in (True, False):
        gains = CrossCouplingGains(max_correction=0.5, anti_windup=anti_windup)
        coupler = CrossCoupler(gains, dt=DT)
        for _ in range(10_000):
            assert coupler.step(Pair(0.0, 0.0), Pair(1.0, 0.0)) == 0.5
        after = [coupler.step(Pair(0.0, 0.0), Pair(-0.1, 0.0)) for _ in range(1000)]
        results[anti_windup] = (coupler.integrator, after)
    integrator, after = results[True]
    assert after[0] == pytest.approx(-0.1 * (2.2 + 15.0 * DT))
    assert abs(integrator) < 0.5
    integrator, after = results[False]
    assert integrator == pytest.approx(150.0 - 1.5, rel=1e-6)
    assert after[-1] == 0.5  # still clamped a second later


def test_cross_coupler_integrator_stops_at_the_clamp() -> None:
    """A small lasting ε: the integrator grows only until kp·ε + I reaches the clamp."""
    coupler = CrossCoupler(CrossCouplingGains(max_correction=0.5), dt=DT)
    for _ in range(5000):
        c = coupler.step(Pair(0.0, 0.0), Pair(0.1, 0.0))
    assert c == pytest.approx(0.5, abs=1e-12)
    assert coupler.integrator == pytest.approx(0.5 - 0.22, abs=1e-12)
    assert coupler.step(Pair(0.0, 0.0), Pair(0.0, 0.0)) == pytest.approx(0.28)  # at once


def test_cross_coupler_correct_is_step_for_the_same_sync_error() -> None:
    gains = CrossCouplingGains(max_correction=0.3)
    by_speeds, by_error = CrossCoupler(gains), CrossCoupler(gains)
    for error in np.concatenate([np.full(300, 0.2), np.linspace(0.2, -0.4, 200)]):
        c = by_speeds.step(Pair(0.0, 0.0), Pair(float(error), 0.0))
        assert by_error.correct(float(error)) == c
    assert by_error.integrator == by_speeds.integrator != 0.0


def test_cross_coupler_switched_off_does_nothing() -> None:
    coupler = CrossCoupler(CrossCouplingGains(enabled=False))
    assert all(coupler.step(Pair(0.0, 0.0), Pair(1.0, 0.0)) == 0.0 for _ in range(100))
    assert coupler.integrator == 0.0


def test_cross_coupling_shrinks_the_sync_error_of_a_left_pulse() -> None:
    """Figure 10A: 500 N·m for 0.5 s on the left load system only (paper: 0.3 → 0.04 rad/s)."""
    peaks = {}
    for ccc in (False, True):
        trace = simulate(with_ccc(ccc), 1.5, disturbance=left_pulse())
        peaks[ccc] = peak(trace["sync_error"])
    assert peaks[False] > 0.15  # measured: 0.23 rad/s
    assert peaks[True] < 0.1  # measured: 0.074 rad/s
    assert peaks[False] > 3.0 * peaks[True]  # measured: 3.1×


def test_a_left_disturbance_reaches_the_right_only_through_the_coupling() -> None:
    quiet = simulate(with_ccc(False), 1.5)
    for ccc in (False, True):
        pulsed = simulate(with_ccc(ccc), 1.5, disturbance=left_pulse())
        assert peak(pulsed["speed_l"] - quiet["speed_l"]) > 0.1
        right_moved = peak(pulsed["speed_r"] - quiet["speed_r"])
        if ccc:
            assert right_moved > 0.05  # it follows the left (measured: 0.10 rad/s)
        else:
            assert np.array_equal(pulsed["speed_r"], quiet["speed_r"])  # bit for bit


def test_cross_coupling_removes_the_lasting_sync_error_of_a_delayed_side() -> None:
    """Figure 10B: from t = 0.5 s the left subsystem gets its speed command 0.1 s late; the
    targets then ramp at 2 rad/s² for 2 s. Without coupling the left lags by 2 × 0.1 =
    0.2 rad/s for as long as the ramp lasts; with it the error peaks lower and converges to 0.

    The delay sits on the left's speed-reference path (after the coupler), not on its torque
    command: a 0.1 s delay inside a torque loop of useful bandwidth makes the loop unstable.
    """

    def target(t: float) -> tuple[float, float]:
        return (SPEED + 2.0 * min(max(t - 1.0, 0.0), 2.0),) * 2

    def delay(t: float) -> int:
        return 100 if t >= 0.5 else 0

    traces = {
        ccc: simulate(with_ccc(ccc), 4.5, target=target, left_reference_delay=delay)
        for ccc in (False, True)
    }
    t = traces[False]["t"]
    late_in_ramp = (t >= 2.5) & (t < 3.0)
    lasting = {ccc: float(np.mean(tr["sync_error"][late_in_ramp])) for ccc, tr in traces.items()}
    peaks = {ccc: peak(tr["sync_error"]) for ccc, tr in traces.items()}
    assert lasting[False] == pytest.approx(-0.2, rel=0.02)
    assert abs(lasting[True]) < 0.005  # measured: 0.0003 rad/s
    assert peaks[False] > 3.0 * peaks[True]  # measured: 0.20 vs 0.051 rad/s
    assert peak(traces[True]["sync_error"][t >= 4.0]) < 0.01


# --- torque mode (Eq. 9) ------------------------------------------------------------------------


def test_inertia_compensation_torque_numbers() -> None:
    """Eq. 9: T_r = T_l + (J_equ − J_b)·a."""
    assert inertia_compensation_torque(8000.0, 1550.0, 40.0, 0.5) == pytest.approx(8755.0)
    assert inertia_compensation_torque(8000.0, 1550.0, 40.0, 0.0) == 8000.0
    assert inertia_compensation_torque(-2000.0, 1550.0, 40.0, -1.0) == pytest.approx(-3510.0)
    assert inertia_compensation_torque(0.0, 40.0, 40.0, 3.0) == 0.0  # bench is the vehicle


def test_torque_mode_makes_the_shaft_feel_the_equivalent_inertia() -> None:
    """T_e exceeds the road load by 1550 N·m: the shaft must accelerate at 1550/J_equ =
    1 rad/s², not at 1550/J_b = 39 rad/s² (after the acceleration filter has caught up)."""
    road_load, j_equ = 8000.0, 1550.0
    config = LowerLayerConfig(mode="torque", bench=KNOWN_FRICTION)
    trace = simulate(
        config, 5.0,
        drive=lambda t: (road_load + 1550.0 * (t >= 1.0),) * 2,
        road_load=(Pair(road_load, road_load), Pair(j_equ, j_equ)),
    )  # fmt: skip
    t, speed = trace["t"], trace["speed_l"]
    before = speed[t < 1.0]
    assert peak(before - SPEED) < 1e-6  # balanced: nothing moves
    window = (t >= 3.0) & (t < 5.0)
    acceleration = np.polyfit(t[window], speed[window], 1)[0]
    assert acceleration == pytest.approx(1.0, rel=0.01)
    assert np.all(trace["correction"] == 0.0)


def test_torque_mode_needs_the_road_load() -> None:
    lower = LowerLayer(LowerLayerConfig(mode="torque"))
    with pytest.raises(RuntimeError, match="set_road_load"):
        lower.step(Pair(1.0, 1.0), Pair(1.0, 1.0), Pair(0.0, 0.0))
    with pytest.raises(ValueError, match="equivalent_inertia"):
        lower.set_road_load(Pair(0.0, 0.0), Pair(1500.0, 0.0))


def test_torque_mode_controller_subtracts_the_modelled_bench_losses() -> None:
    bench = BenchModel(inertia=40.0, viscous_friction=4.0, coulomb_friction=150.0)
    controller = TorqueModeController(TorqueModeGains(), bench)
    u = controller.step(road_load_torque=8000.0, equivalent_inertia=1550.0, speed=17.5)
    assert u == pytest.approx(8000.0 - (4.0 * 17.5 + 150.0))  # no acceleration yet


# --- configuration and inputs -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "name"),
    [
        (lambda: BenchModel(inertia=0.0), "inertia"),
        (lambda: BenchModel(inertia=math.nan), "inertia"),
        (lambda: BenchModel(viscous_friction=-1.0), "viscous_friction"),
        (lambda: BenchModel(max_torque=math.inf), "max_torque"),
        (lambda: SpeedTrackingGains(kp=-1.0), "kp"),
        (lambda: SpeedTrackingGains(ki=math.nan), "ki"),
        (lambda: SpeedTrackingGains(reach_time=0.0), "reach_time"),
        (lambda: SpeedTrackingGains(dob_cutoff_hz=-5.0), "dob_cutoff_hz"),
        (lambda: SpeedTrackingGains(dob_enabled=1), "dob_enabled"),  # type: ignore[arg-type]
        (lambda: TorqueModeGains(acceleration_cutoff_hz=0.0), "acceleration_cutoff_hz"),
        (lambda: CrossCouplingGains(kp=-2.2), "kp"),
        (lambda: CrossCouplingGains(ki=math.inf), "ki"),
        (lambda: CrossCouplingGains(max_correction=0.0), "max_correction"),
        (lambda: LowerLayerConfig(dt=0.0), "dt"),
        (lambda: LowerLayerConfig(dt=-0.001), "dt"),
        (lambda: LowerLayerConfig(dt=math.nan), "dt"),
        (lambda: LowerLayerConfig(mode="position"), "mode"),  # type: ignore[arg-type]
        (lambda: BenchModel(friction_smoothing_speed=0.0), "friction_smoothing_speed"),
        (lambda: CrossCouplingGains(anti_windup="yes"), "anti_windup"),  # type: ignore[arg-type]
        (lambda: SpeedTracker(SpeedTrackingGains(), BenchModel(), dt=0.0), "dt"),
        (lambda: CrossCoupler(CrossCouplingGains(), dt=-1.0), "dt"),
    ],
)
def test_bad_configuration_is_rejected_naming_the_field(
    build: Callable[[], object], name: str
) -> None:
    with pytest.raises(ValueError, match=name):
        build()


def test_non_finite_measurements_are_rejected_naming_the_input() -> None:
    lower = LowerLayer()
    with pytest.raises(ValueError, match="measured_speed"):
        lower.step(Pair(17.5, 17.5), Pair(math.nan, 17.5), Pair(DRIVE, DRIVE))
    with pytest.raises(ValueError, match="measured_torque"):
        lower.step(Pair(17.5, 17.5), Pair(17.5, 17.5), Pair(DRIVE, math.inf))


def test_same_inputs_give_the_same_trace_and_reset_starts_over() -> None:
    config = with_ccc(True)
    first = simulate(config, 0.8, disturbance=left_pulse(start=0.2))
    second = simulate(config, 0.8, disturbance=left_pulse(start=0.2))
    for channel in first:
        assert np.array_equal(first[channel], second[channel])

    lower = LowerLayer(config)
    inputs = [(Pair(SPEED, SPEED), Pair(SPEED + 0.01 * k, SPEED), Pair(DRIVE, DRIVE))
              for k in range(50)]  # fmt: skip
    once = [lower.step(*args) for args in inputs]
    lower.reset()
    assert [lower.step(*args) for args in inputs] == once

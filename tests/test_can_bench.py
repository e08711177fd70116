"""The CAN bench over emulated CiA 402 drives and sensor node on python-can's virtual bus:
bring-up, commands and feedback in real time, CSV, and the stop ramp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.bench_interface import VirtualClock
from core.pair import Pair
from core.realtime_clock import RealTimeClock
from drivers.can import CanBench, CanBenchConfig, CanVelocityBench
from drivers.can import protocol as p
from drivers.can.emulated_nodes import EmulatedCanNodes, emulated_can_bench
from drivers.emulated import EmulatedBench, EmulatorParams, SensorParams, SideParams

pytestmark = pytest.mark.integration

RATE = 500.0  # Hz: half the loop's default, kind to a busy 2-core CI machine
PERIOD = 1.0 / RATE
QUIET = SensorParams(speed_noise=0.0, speed_quantum=0.0, torque_noise=0.0, torque_quantum=0.0)
PARAMS = EmulatorParams(left=SideParams(sensors=QUIET), right=SideParams(sensors=QUIET))
# generous timeouts: these tests are about the data path, test_can_faults about the watchdog
CONFIG = CanBenchConfig(interface="virtual", channel="", loop_rate=RATE, heartbeat_timeout=0.5,
                        feedback_timeout=0.2)
RATED = 15_000.0  # N·m per 1000 per mille, the emulated drives' 0x6076


def cycles(bench: CanBench, clock: RealTimeClock, n: int, command) -> list:
    """n loop cycles (read, then write command(sample, t)); returns the samples."""
    samples = []
    t0 = deadline = clock.now()
    for _ in range(n):
        deadline = max(deadline + PERIOD, clock.now())  # late: skip ahead, never catch up
        clock.wait_until(deadline)
        sample = bench.read()
        samples.append(sample)
        out = command(sample, clock.now() - t0)
        if bench.config.mode == "CST":
            bench.write(out)
        else:
            bench.write_velocity(out)
    return samples


@pytest.fixture
def clock() -> RealTimeClock:
    return RealTimeClock(PERIOD, realtime=False)


def test_bring_up_to_operation_enabled(clock: RealTimeClock) -> None:
    plant = EmulatedBench(clock, PARAMS)
    with emulated_can_bench(plant, clock, CONFIG) as (bench, nodes):
        assert [nodes.drive_state(s) for s in p.SIDES] == ["OPERATION ENABLED"] * 2
        for drive, node_id in zip(nodes.drives, (1, 2), strict=True):
            assert drive.operational
            assert drive.value(p.MODES_OF_OPERATION) == p.MODES["CST"]
            assert drive.value(p.HEARTBEAT_PRODUCER) == 20  # ms
            assert drive.value(p.CYCLE_PERIOD) == 2000  # µs
            assert (drive.value(p.INTERPOLATION_PERIOD, 1),
                    drive.value(p.INTERPOLATION_PERIOD, 2)) == (2, -3)
            assert drive.value(p.MAX_TORQUE) == 2000  # 30 kN·m / 15 kN·m per 1000
            assert drive.value(0x1400, 1) == 0x200 + node_id
            assert drive.value(0x1400, 2) == 1  # synchronous
            assert [drive.value(0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60710010]
            assert [drive.value(0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x60770010]
            assert all(drive.value(0x1401 + n, 1) & 0x80000000 for n in range(3))  # disabled
        sample = bench.read()
        assert sample.faults == ()
        assert sample.sprocket_speed == (0.0, 0.0)
        assert bench.bus_load == pytest.approx(0.3485)  # 665 bit x 500 Hz + 16 kbit/s
        # between bring-up and the first write the bench holds zero torque with SYNC going
        held = nodes.sync_count
        clock.wait_until(clock.now() + 0.05)
        assert nodes.sync_count > held
        assert [nodes.drive_torque(s) for s in p.SIDES] == [0.0, 0.0]


def test_constant_command_reaches_the_plant_as_sent(clock: RealTimeClock) -> None:
    """Every SYNC applies the written torque (in 15 N·m steps of the per-mille unit), and the
    plant fed through CAN moves exactly like an in-process plant given the same torques at the
    same instants."""
    plant = EmulatedBench(clock, PARAMS)
    with emulated_can_bench(plant, clock, CONFIG) as (bench, nodes):
        samples = cycles(bench, clock, 250, lambda s, t: Pair(-600.0, -310.0))
        final = nodes.true_state()
        commands = list(nodes.history)  # before close() adds the stop ramp
        sample = bench.read()
    # a SYNC still on its way when ``final`` was taken may be in the history: not in ``final``
    commands = [h for h in commands if h[1] <= final.time]
    first = next(i for i, h in enumerate(commands) if h[2] != 0.0)  # the first write's SYNC
    history = commands[first:]
    assert len(history) >= 249  # the last SYNC may still be on its way
    assert len(samples) == 250 and all(s.faults == () for s in samples)
    # load -600 N·m (motoring) is drive torque +600 = 40 per mille; -310 rounds to 21 = 315
    assert {(h[2], h[3]) for h in history} == {(600.0, 315.0)}
    replay_clock = VirtualClock(commands[0][1])
    replay = EmulatedBench(replay_clock, PARAMS)
    for _, t, left, right in commands:
        replay_clock.wait_until(t)
        replay.write(Pair(-left, -right))
    replay_clock.wait_until(final.time)
    replayed = replay.true_state()
    assert replayed.speed == pytest.approx(final.speed, abs=1e-9), (
        replayed, final, commands[:3], commands[-3:])
    assert final.speed.left > 2.0  # (600 - 80 N·m Coulomb) / 50 kg·m² over ~0.5 s
    # what read() reports is the sensor frame of the last SYNC: DBC quantum 0.001 rad/s
    accel = (600.0 - 80.0) / 50.0
    assert sample.sprocket_speed.left == pytest.approx(final.speed.left, abs=accel * 0.01)


def reference_run(n: int, gain: float, target) -> tuple[np.ndarray, np.ndarray]:
    """The same loop on the in-process emulated bench in virtual time. As over CAN, each cycle
    acts on the sample taken at the previous cycle's SYNC. Returns (times, speed) per cycle."""
    clock = VirtualClock()
    bench = EmulatedBench(clock, PARAMS)
    previous = bench.read()
    times, speeds = [], []
    for k in range(n):
        clock.wait_until(k * PERIOD)
        sample = bench.read()
        times.append(clock.now())
        speeds.append(sample.sprocket_speed)
        goal = target(clock.now())
        bench.write(Pair(*(gain * (w - g) for w, g in zip(previous.sprocket_speed, goal,
                                                           strict=True))))
        previous = sample
    return np.array(times), np.array(speeds)


def test_closed_loop_over_can_matches_the_in_process_bench(clock: RealTimeClock) -> None:
    """A speed loop of our own (load torque = K (ω - ω*), ω* ramping to 10 and 6 rad/s in 1 s)
    for 2 s in real time over CAN, against the same loop on the in-process bench. Stated
    tolerance: 0.1 rad/s (1 % of the top speed) at every sample, 0.05 rad/s at the end; the
    per-mille torque steps (15 N·m) alone account for ~0.02 rad/s at K = 400 N·m·s/rad."""
    gain, n = 400.0, round(2.0 * RATE)

    def target(t: float) -> Pair:
        return Pair(min(10.0, 10.0 * t), min(6.0, 6.0 * t))

    def control(sample, t: float) -> Pair:
        goal = target(t)
        return Pair(*(gain * (w - g) for w, g in zip(sample.sprocket_speed, goal, strict=True)))

    plant = EmulatedBench(clock, PARAMS)
    with emulated_can_bench(plant, clock, CONFIG) as (bench, _):
        start = clock.now()
        samples = cycles(bench, clock, n, control)
    assert all(s.faults == () for s in samples)
    ref_t, ref_w = reference_run(n + 50, gain, target)
    # the sample's time is when its feedback arrived, ~0.5 ms after the SYNC that sampled it
    times = np.array([s.time for s in samples[1:]]) - start
    speeds = np.array([s.sprocket_speed for s in samples[1:]])
    for side in (0, 1):
        expected = np.interp(times, ref_t, ref_w[:, side])
        assert np.max(np.abs(speeds[:, side] - expected)) < 0.1
        assert abs(speeds[-1, side] - expected[-1]) < 0.05
    # the steady state of the loop: K (ω* - ω) = b ω + T_c
    assert speeds[-1, 0] == pytest.approx((gain * 10.0 - 80.0) / (gain + 5.0), abs=0.05)


def test_csv_mode_tracks_speed_in_the_drive(clock: RealTimeClock) -> None:
    plant = EmulatedBench(clock, PARAMS)
    config = CanBenchConfig(**{**CONFIG.__dict__, "mode": "CSV"})
    with emulated_can_bench(plant, clock, config) as (bench, nodes):
        for drive in nodes.drives:
            assert drive.value(p.MODES_OF_OPERATION) == p.MODES["CSV"]
            assert [drive.value(0x1600, s) for s in range(4)] == [
                3, 0x60400010, 0x60FF0020, 0x60720010]
        assert isinstance(bench, CanVelocityBench)
        assert not hasattr(bench, "write")  # commanded by speed: never a torque Bench
        samples = cycles(bench, clock, round(1.0 * RATE), lambda s, t: Pair(5.0, 3.0))
        assert all(s.faults == () for s in samples)
        assert samples[-1].sprocket_speed == pytest.approx((5.0, 3.0), abs=0.05)
        bench.stop()
        assert bench.stop_report is not None and all(bench.stop_report.disabled)
        assert [nodes.drive_state(s) for s in p.SIDES] == ["READY TO SWITCH ON"] * 2


def test_stop_ramps_to_zero_then_disables(clock: RealTimeClock) -> None:
    plant = EmulatedBench(clock, PARAMS)
    with emulated_can_bench(plant, clock, CONFIG) as (bench, nodes):
        cycles(bench, clock, 50, lambda s, t: Pair(-3000.0, 1500.0))
        bench.stop()
        report = bench.stop_report
        history = list(nodes.history)
        bench.write(Pair(-3000.0, 1500.0))  # ignored after stop
        clock.wait_until(clock.now() + 0.02)
        assert nodes.sync_count == history[-1][0]
        last = bench.read()
        clock.wait_until(clock.now() + 0.05)  # the motors' torque lag (3 ms) settles
        state = nodes.true_state()
    assert report is not None
    assert report.reason == ()
    assert report.ramp_cycles == math.ceil(0.05 * RATE)
    assert report.disabled == (True, True)
    assert report.drive_states == ("READY TO SWITCH ON", "READY TO SWITCH ON")
    # the ramp: |torque| falls linearly from 3000 to 0 over ramp_cycles, then stays 0
    last_full = max(i for i, h in enumerate(history) if h[2] == 3000.0)
    after = history[last_full + 1:]
    ramp = [h[2] for h in after[:report.ramp_cycles]]
    expected = [3000.0 * (1 - k / report.ramp_cycles) for k in range(1, report.ramp_cycles + 1)]
    assert ramp == pytest.approx(expected, abs=15.0)  # one per-mille step
    assert all(h[2:] == (0.0, 0.0) for h in after[report.ramp_cycles:])
    assert report.disable_cycles <= math.ceil(0.1 * RATE)
    assert state.motor_torque == pytest.approx((0.0, 0.0), abs=1.0)
    assert last.faults == ()


def test_loop_clock_restarted_at_zero(clock: RealTimeClock) -> None:
    """As core/loop.py runs: deadlines from t = 0 on a clock restarted when the run begins;
    the emulated plant keeps a clock of its own."""
    plant = EmulatedBench(RealTimeClock(realtime=False), PARAMS)
    with emulated_can_bench(plant, clock, CONFIG) as (bench, _):
        clock.wait_until(clock.now() + 0.1)
        with clock.run(reset_time=True):
            samples = []
            for k in range(100):
                clock.wait_until(k * PERIOD)
                samples.append(bench.read())
                bench.write(Pair(-600.0, -300.0))
            bench.stop()
    assert all(s.faults == () for s in samples)
    assert samples[-1].time <= 100 * PERIOD
    assert samples[-1].sprocket_speed.left > 0.5  # it moved: (600 - 80) / 50 rad/s² for 0.2 s
    assert bench.stop_report is not None and all(bench.stop_report.disabled)


def test_sample_time_is_when_the_feedback_arrived(clock: RealTimeClock) -> None:
    plant = EmulatedBench(clock, PARAMS)
    with emulated_can_bench(plant, clock, CONFIG) as (bench, _):
        samples = cycles(bench, clock, 20, lambda s, t: Pair(0.0, 0.0))
        now = clock.now()
        last = bench.read()
    times = [s.time for s in samples]
    assert times == sorted(times)
    assert last.time <= now


def test_virtual_bus_nodes_need_a_channel() -> None:
    with pytest.raises(ValueError, match="config.interface"):
        with emulated_can_bench(EmulatedBench(VirtualClock()), VirtualClock(),
                                CanBenchConfig(interface="socketcan")):
            pass
    with pytest.raises(ValueError, match="rated_torque"):
        EmulatedCanNodes(EmulatedBench(VirtualClock()), channel="x", rated_torque=0.0)

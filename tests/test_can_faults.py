"""Fault injection on the emulated CAN nodes: each ends in the safe state (torque zero, drives
disabled) with the right fault text, one sample per cycle up to the trip and the data kept."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import replace

import can
import pytest

from core.bench_interface import BenchSample
from core.pair import Pair
from core.realtime_clock import RealTimeClock
from drivers.can import CanBench, CanBenchConfig
from drivers.can import protocol as p
from drivers.can.emulated_nodes import SYNC_LOSS_CODE, EmulatedCanNodes, emulated_can_bench
from drivers.emulated import EmulatedBench
from tests.helpers import eventually

pytestmark = pytest.mark.integration

RATE = 500.0
PERIOD = 1.0 / RATE
CONFIG = CanBenchConfig(interface="virtual", channel="", loop_rate=RATE, heartbeat_timeout=0.5,
                        feedback_timeout=0.2)
COMMAND = Pair(-800.0, -500.0)  # motoring a little: the drives carry torque when the fault hits
INJECT_AT = 50  # cycles after the first write


def run_until_trip(bench: CanBench, clock: RealTimeClock, inject: Callable[[], None],
                   seconds: float = 3.0) -> list[BenchSample]:
    """The loop as core/loop.py runs it: read, trip on any fault (stop), else write."""
    samples = []
    deadline = clock.now()
    for k in range(round(seconds * RATE)):
        deadline = max(deadline + PERIOD, clock.now())
        clock.wait_until(deadline)
        sample = bench.read()
        samples.append(sample)
        if sample.faults:
            bench.stop()
            return samples
        if k == INJECT_AT:
            inject()
        bench.write(COMMAND)
    raise AssertionError(f"no trip within {seconds} s")


def assert_safe(bench: CanBench, nodes: EmulatedCanNodes, samples: list[BenchSample],
                pattern: str, injected: bool = True) -> tuple[str, ...]:
    """The first fault matches; the trip and the safe state; nothing lost. Returns faults."""
    faults = samples[-1].faults
    assert re.fullmatch(pattern, faults[0]), faults
    assert all(s.faults == () for s in samples[:-1])  # no fault went unreported before the trip
    assert len(samples) > INJECT_AT or not injected  # one sample per cycle, the trip's too
    report = bench.stop_report
    assert report is not None and report.reason[:len(faults)] == faults
    # safe state: the drives make no torque and are out of OPERATION ENABLED
    eventually(lambda: all(nodes.drive_state(s) not in ("OPERATION ENABLED", "QUICK STOP ACTIVE")
                           for s in p.SIDES), 1.0, interval=0.005,
               message=lambda: [nodes.drive_state(s) for s in p.SIDES])
    assert [nodes.drive_torque(s) for s in p.SIDES] == [0.0, 0.0]
    time.sleep(0.03)  # the motors' torque lag (3 ms) settles
    state = nodes.true_state()
    assert state.motor_input == (0.0, 0.0)
    assert state.motor_torque == pytest.approx((0.0, 0.0), abs=1.0)
    # the data is kept: read() after the stop still has the faults and the last values
    after = bench.read()
    assert after.faults[:len(faults)] == faults
    return faults


def make(clock: RealTimeClock, config: CanBenchConfig = CONFIG, **node_options: object):
    return emulated_can_bench(EmulatedBench(clock), clock, config, **node_options)


@pytest.fixture
def clock() -> RealTimeClock:
    return RealTimeClock(PERIOD, realtime=False)


def test_silent_drive_heartbeat_lost(clock: RealTimeClock) -> None:
    config = replace(CONFIG, heartbeat_timeout=0.1, feedback_timeout=0.4)
    with make(clock, config) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: nodes.silence("left"))
        assert_safe(bench, nodes, samples,
                    r"drive left \(node 1\): heartbeat lost \(none for \d+ ms, timeout 100 ms\)")
        report = bench.stop_report
        # the silent drive still obeyed the shutdown, but could not confirm it
        assert report.disabled == (False, True)
        assert nodes.drive_state("left") == "READY TO SWITCH ON"


def test_silent_drive_no_feedback(clock: RealTimeClock) -> None:
    config = replace(CONFIG, heartbeat_timeout=1.0, feedback_timeout=0.1)
    with make(clock, config) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: nodes.silence("right"))
        assert_safe(bench, nodes, samples,
                    r"drive right \(node 2\): no TPDO1 for 51 SYNC cycles \(timeout 50\)")


def test_drive_fault_is_read_and_reported(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: nodes.inject_fault("right", 0x2310))
        assert_safe(bench, nodes, samples,
                    r"drive right \(node 2\): FAULT, emergency 0x2310 \(Current\)")
        report = bench.stop_report
        assert report.error_codes == (None, 0x2310)
        assert report.disabled == (True, True)  # a drive in FAULT makes no torque
        assert report.drive_states == ("READY TO SWITCH ON", "FAULT")
        assert bench.read_error_code("right") == 0x2310  # 0x603F over SDO


def test_stale_sensor_frame(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: nodes.freeze_sensor("SprocketLeft"))
        assert_safe(bench, nodes, samples, r"sensor SprocketLeft \(0x110\): stale, counter "
                                           r"stuck at \d+ for 3 frames")


def test_out_of_range_sensor_value(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        samples = run_until_trip(
            bench, clock, lambda: nodes.override_sensor("SprocketRight", "Torque", 49_050.0))
        assert_safe(bench, nodes, samples, r"sensor SprocketRight \(0x111\): Torque 49050 N.m "
                                           r"out of range \[-48000, 48000\]")


def test_sensor_flags_invalid(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        samples = run_until_trip(
            bench, clock, lambda: nodes.override_sensor("SteeringWheel", "Valid", 0))
        assert_safe(bench, nodes, samples, r"sensor SteeringWheel \(0x120\): the sensor flags "
                                           r"its reading invalid \(Valid = 0\)")


def test_silent_sensor_node(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: nodes.silence("sensors"))
        assert_safe(bench, nodes, samples,
                    r"sensor (SteeringWheel \(0x120\)|SprocketLeft \(0x110\)): no frame for "
                    r"101 SYNC cycles \(timeout 100\)")


def test_speed_limit(clock: RealTimeClock) -> None:
    with make(clock, replace(CONFIG, speed_limit=1.0)) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: None)
        assert_safe(bench, nodes, samples,
                    r"sprocket left: speed 1\.\d\d rad/s above the limit 1 rad/s", False)


def test_bus_off(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        samples = run_until_trip(bench, clock, lambda: nodes.bus_error("bus_off"))
        assert_safe(bench, nodes, samples, r"CAN bus: bus off \(error frame class 0x040\)")


def test_error_frames_beyond_the_limit(clock: RealTimeClock) -> None:
    with make(clock) as (bench, nodes):
        nodes.bus_error("frame", count=10)  # at the limit: tolerated
        samples = run_until_trip(bench, clock, lambda: nodes.bus_error("frame"))
        assert_safe(bench, nodes, samples,
                    r"CAN bus: 11 error frames within 1 s \(limit 10\)")
        assert bench.stats().error_frames == 11


def test_send_failure_trips_and_the_drives_protect_themselves(
        clock: RealTimeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    with make(clock) as (bench, nodes):
        def broken(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full")

        samples = run_until_trip(
            bench, clock, lambda: monkeypatch.setattr(bench._network.bus, "send", broken))
        # the commands cannot reach the drives: their own SYNC watchdog takes the torque off
        eventually(lambda: nodes.drive_state("left") == "FAULT", 1.0, interval=0.005,
                   message=lambda: nodes.drive_state("left"))
        assert_safe(bench, nodes, samples, r"CAN bus: send failed \(CanOperationError: "
                                           r"Transmit buffer full\)")
        assert bench.stop_report.disabled == (False, False)  # nothing could confirm it
        assert nodes.drives[0].error_code == SYNC_LOSS_CODE

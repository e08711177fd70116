"""Rehearsal with the user's own EDS and DBC: the emulated nodes are built from the configured
files, so what would fail on the real bench fails the same way; and a drive that is not the one
its EDS describes is refused at bring-up, before any torque."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import cantools
import pytest

from core.loop import run_loop
from core.pair import Pair
from core.realtime_clock import RealTimeClock
from drivers.can import CanBenchConfig, CanBenchError, CanVelocityBench
from drivers.can import protocol as p
from drivers.can.bench import can_metrics
from drivers.can.emulated_nodes import emulated_can_bench
from drivers.can.file_check import FileCheckError
from drivers.can.rehearsal import can_bench_for
from drivers.emulated import EmulatedBench
from drivers.registry import BenchSpec
from tests.can_files import dbc_text, eds_text, with_frame_id, with_value, write
from tests.test_registry import PROFILE

pytestmark = pytest.mark.integration

CONFIG = CanBenchConfig(interface="virtual", channel="", loop_rate=500.0,
                        heartbeat_timeout=0.5, feedback_timeout=0.2, bringup_timeout=1.0)


def own_files(directory: Path) -> tuple[Path, Path]:
    """A DBC with the steering frame at 0x121 and another speed scaling, an EDS with another
    rated torque."""
    dbc = with_frame_id(dbc_text(), 0x120, 0x121)
    dbc = dbc.replace("SG_ Speed : 0|20@1- (0.001,0)", "SG_ Speed : 0|20@1- (0.002,0)")
    eds = with_value(eds_text(), "6076", "DefaultValue", "20000000")  # 20 kN·m
    return write(directory, "own.eds", eds), write(directory, "own.dbc", dbc)


def test_a_run_rehearses_with_the_users_files(tmp_path: Path) -> None:
    eds, dbc = own_files(tmp_path)
    spec = BenchSpec("emulated-can", {"eds": str(eds), "dbc": str(dbc), "heartbeat_timeout": 0.5,
                                      "feedback_timeout": 0.2})
    clock = RealTimeClock(PROFILE.control.lower_period, realtime=False)
    # the kind's rehearsal (drivers/registry.py opens it so), without the emulated drives' SYNC
    # watchdog, which a loaded test machine can trip
    with can_bench_for(PROFILE, clock, spec.settings(), sync_timeout=None) as (bench, _):
        assert 0x121 in bench._frames and 0x120 not in bench._frames  # the user's DBC
        assert [d.rated for d in bench._drives] == [20_000.0, 20_000.0]  # the user's EDS
        with clock.run(reset_time=True):
            result = run_loop(PROFILE, bench, clock)
    assert result.status == "completed", result.events


def test_the_nodes_send_what_the_dbc_says(tmp_path: Path) -> None:
    eds, dbc = own_files(tmp_path)
    config = replace(CONFIG, eds=eds, dbc=dbc)
    clock = RealTimeClock(config.period, realtime=False)
    with emulated_can_bench(EmulatedBench(clock), clock, config,
                            sync_timeout=None) as (bench, nodes):
        for _ in range(20):
            bench.write(Pair(2_000.0, -2_000.0))
            time.sleep(config.period)
        time.sleep(0.05)  # no more SYNC: the last frames have arrived
        sample = bench.read()
        frame = nodes.sensors._last[p.SPROCKET_FRAMES["left"]]
    assert sample.faults == ()
    assert nodes.sensors.db.get_message_by_name(p.STEERING_FRAME).frame_id == 0x121
    # the sensor node encodes with the user's scaling (0.002 rad/s a bit), the bench decodes so
    own = cantools.database.load_file(str(dbc)).decode_message("SprocketLeft", frame)
    shipped = cantools.database.load_file(str(p.DEFAULT_DBC)).decode_message(0x110, frame)
    assert sample.sprocket_torque.left == pytest.approx(own["Torque"])
    assert sample.sprocket_speed.left == pytest.approx(own["Speed"])
    assert abs(own["Speed"]) > 0.1 and shipped["Speed"] == pytest.approx(0.5 * own["Speed"])


def test_an_eds_without_cst_is_refused_as_on_the_real_bench(tmp_path: Path) -> None:
    no_cst = write(tmp_path, "csv_only.eds", with_value(eds_text(), "6502", "DefaultValue",
                                                        "0x00000100"))
    for kind in ("emulated-can", "can"):  # the rehearsal refuses it as the real bench does
        with pytest.raises(FileCheckError, match="lacks cyclic synchronous torque"):
            BenchSpec(kind, {"eds": str(no_cst)})
    # the emulated drive itself reports what its EDS says, as the real drive would
    clock = RealTimeClock(CONFIG.period, realtime=False)
    with pytest.raises(CanBenchError) as info, emulated_can_bench(
            EmulatedBench(clock), clock, CONFIG, eds=no_cst):
        pass
    assert str(info.value) == ("drive left (node 1): does not support cyclic synchronous "
                               "torque (CST): 0x6502 supported drive modes = 0x00000100")


@pytest.mark.parametrize(("options", "message"), [
    ({"identity": (0x0000ABCD, 0x402)},
     "0x1018:01 vendor-ID 0x0000ABCD, the EDS says 0x00000000"),
    ({"identity": (0, 0x999)}, "0x1018:02 product code 0x00000999, the EDS says 0x00000402"),
    ({"device_type": 0x00040192}, "0x1000 device type 0x00040192, the EDS says 0x00020192"),
])
def test_a_drive_that_is_not_the_one_of_the_eds_fails_before_torque(
        options: dict, message: str) -> None:
    clock = RealTimeClock(CONFIG.period, realtime=False)
    nodes_seen = []
    with pytest.raises(CanBenchError) as info:
        with emulated_can_bench(EmulatedBench(clock), clock, CONFIG, activate=False,
                                **options) as (bench, nodes):
            nodes_seen.append(nodes)
            bench.activate()
    text = str(info.value)
    assert text.startswith("drive left (node 1): not the drive the EDS ")
    assert text.endswith(message)
    nodes = nodes_seen[0]
    assert nodes.sync_count == 0  # no SYNC, so no set-point was ever applied
    assert [d.state for d in nodes.drives] == ["SWITCH ON DISABLED"] * 2
    assert all(d.torque == 0.0 for d in nodes.drives)


def test_a_profile_torque_drive_runs_end_to_end(tmp_path: Path) -> None:
    """A drive without CST (0x6502 offers profile torque only) runs in PT: the same target
    torque in the same synchronous RPDO1."""
    eds = write(tmp_path, "pt_only.eds", with_value(eds_text(), "6502", "DefaultValue",
                                                    "0x00000008"))
    with pytest.raises(FileCheckError, match=r"lacks cyclic synchronous torque .*offered: PT"):
        BenchSpec("emulated-can", {"eds": str(eds)})
    spec = BenchSpec("emulated-can", {"eds": str(eds), "mode": "PT", "heartbeat_timeout": 0.5,
                                      "feedback_timeout": 0.2,
                                      "interface": "virtual"})  # nodes here: inspected
    clock = RealTimeClock(PROFILE.control.lower_period, realtime=False)
    with can_bench_for(PROFILE, clock, spec.settings(), sync_timeout=None) as (bench, nodes):
        assert [d.value(p.MODES_OF_OPERATION) for d in nodes.drives] == [4, 4]
        with clock.run(reset_time=True):
            result = run_loop(PROFILE, bench, clock)
        torques = [abs(left) + abs(right) for _, _, left, right in nodes.history]
    assert result.status == "completed", result.events
    assert max(torques) > 100.0  # the drives made the loop's torque


def pt_by_sdo_eds(directory: Path) -> Path:
    """Profile torque only, and a target torque that cannot be mapped into a PDO."""
    text = with_value(eds_text(), "6502", "DefaultValue", "0x00000008")
    return write(directory, "pt_sdo.eds", with_value(text, "6071", "PDOMapping", "0"))


def test_profile_torque_by_sdo_runs_at_a_rate_it_holds(tmp_path: Path) -> None:
    config = replace(BenchSpec("emulated-can", {"eds": str(pt_by_sdo_eds(tmp_path)),
                                                "mode": "PT", "interface": "virtual"}).settings(),
                     heartbeat_timeout=0.5, feedback_timeout=0.2)
    profile = PROFILE.replace(control={"lower_rate_hz": 100.0, "upper_rate_hz": 100.0})
    clock = RealTimeClock(profile.control.lower_period, realtime=False)
    with can_bench_for(profile, clock, config, sync_timeout=None) as (bench, nodes):
        assert [len(d.vars) for d in bench._drives] == [1, 1]  # RPDO1: the controlword only
        with clock.run(reset_time=True):
            result = run_loop(profile, bench, clock)
        torques = [abs(left) + abs(right) for _, _, left, right in nodes.history]
        metrics = can_metrics(bench)
    assert result.status == "completed", result.events
    assert max(torques) > 100.0  # the SDO set-points reached the drives
    assert metrics["can_set_point_rate"] >= 100.0


def test_profile_torque_by_sdo_refuses_a_loop_the_drive_cannot_follow(tmp_path: Path) -> None:
    config = replace(CONFIG, eds=pt_by_sdo_eds(tmp_path), mode="PT", loop_rate=1000.0)
    clock = RealTimeClock(config.period, realtime=False)
    with pytest.raises(CanBenchError) as info, emulated_can_bench(
            EmulatedBench(clock), clock, config, sdo_delay=0.002) as (_, nodes):
        pass
    text = str(info.value)
    assert text.startswith("drive left (node 1), drive right (node 2): profile torque with the "
                           "target torque by SDO (0x6071 cannot be mapped into RPDO1): a "
                           "cycle's set-points take ")
    assert "the profile's lower loop runs at 1000 Hz, which the drive cannot follow" in text
    held = float(text.split("so the bench holds ")[1].split(" updates")[0])
    assert held <= 1000 / 8  # 2 x 2 ms answers a cycle, half the period for them: <= 125 Hz


def pv_eds(directory: Path, *, mappable: bool = True) -> Path:
    """Profile velocity only (0x6502 bit 2); a target velocity mappable into a PDO or not."""
    text = with_value(eds_text(), "6502", "DefaultValue", "0x00000004")
    if not mappable:
        text = with_value(text, "60FF", "PDOMapping", "0")
    return write(directory, "pv.eds" if mappable else "pv_sdo.eds", text)


@pytest.mark.parametrize(("mappable", "rate"), [(True, 500.0), (False, 100.0)])
def test_a_profile_velocity_drive_runs_end_to_end(tmp_path: Path, mappable: bool,
                                                   rate: float) -> None:
    """A drive without CSV (0x6502 offers profile velocity only) runs the velocity bench in PV:
    the target velocity in RPDO1 on SYNC, or by SDO before each SYNC where 0x60FF cannot be
    mapped; the drives' speed loops reach the commanded speeds, the stop disables them."""
    config = replace(CONFIG, eds=pv_eds(tmp_path, mappable=mappable), mode="PV",
                     loop_rate=rate)
    clock = RealTimeClock(config.period, realtime=False)
    with emulated_can_bench(EmulatedBench(clock), clock, config,
                            sync_timeout=None) as (bench, nodes):
        assert isinstance(bench, CanVelocityBench)
        assert [d.value(p.MODES_OF_OPERATION) for d in nodes.drives] == [3, 3]
        left = nodes.drives[0]
        mapped = [left.value(0x1600, s) for s in range(1, left.value(0x1600, 0) + 1)]
        assert (0x60FF0020 in mapped) == mappable
        assert 0x60720010 in mapped  # the max torque rides along: the stop ramps it
        deadline = clock.now()
        for _ in range(round(1.5 * rate)):
            deadline = max(deadline + config.period, clock.now())
            clock.wait_until(deadline)
            sample = bench.read()
            bench.write_velocity(Pair(5.0, 3.0))
        metrics = can_metrics(bench)
        bench.stop()
        states = [nodes.drive_state(s) for s in p.SIDES]
    assert sample.faults == ()
    assert sample.sprocket_speed == pytest.approx((5.0, 3.0), abs=0.1)
    assert bench.stop_report is not None and all(bench.stop_report.disabled)
    assert states == ["READY TO SWITCH ON"] * 2
    if mappable:
        assert "can_set_point_rate" not in metrics
    else:
        assert metrics["can_set_point_rate"] >= rate  # measured at bring-up, held by the loop


def test_profile_velocity_by_sdo_refuses_a_loop_the_drive_cannot_follow(tmp_path: Path) -> None:
    config = replace(CONFIG, eds=pv_eds(tmp_path, mappable=False), mode="PV", loop_rate=1000.0)
    clock = RealTimeClock(config.period, realtime=False)
    nodes_seen = []
    with pytest.raises(CanBenchError) as info:
        with emulated_can_bench(EmulatedBench(clock), clock, config, activate=False,
                                sdo_delay=0.002) as (bench, nodes):
            nodes_seen.append(nodes)
            bench.activate()
    text = str(info.value)
    assert text.startswith("drive left (node 1), drive right (node 2): profile velocity with "
                           "the target velocity by SDO (0x60FF cannot be mapped into RPDO1): a "
                           "cycle's set-points take ")
    assert "the profile's lower loop runs at 1000 Hz, which the drive cannot follow" in text
    assert text.endswith("or use a drive that maps 0x60FF")
    held = float(text.split("so the bench holds ")[1].split(" updates")[0])
    assert held <= 1000 / 8  # 2 x 2 ms answers a cycle, half the period for them: <= 125 Hz
    nodes = nodes_seen[0]
    assert nodes.sync_count == 0  # refused before any motion: no SYNC, no drive enabled
    assert [d.state for d in nodes.drives] == ["SWITCH ON DISABLED"] * 2

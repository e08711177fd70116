"""The drivers registry (one table of bench kinds) and the bench lifecycle (activate, deactivate,
close, ``with``) of the emulated and the CAN bench."""

from __future__ import annotations

import math
import uuid
from dataclasses import replace

import pytest

from app.api.schemas import BenchIn
from app.worker import BENCH_KINDS
from core.bench_interface import VirtualClock
from core.pair import Pair
from core.profiles import preset
from core.realtime_clock import RealTimeClock
from drivers import registry
from drivers.can import CanBench, CanBenchConfig, CanBenchError, CanVelocityBench
from drivers.can import protocol as p
from drivers.can.bench import RoundTrips
from drivers.can.config import config_from_dict
from drivers.can.emulated_nodes import EmulatedCanNodes
from drivers.emulated import EmulatedBench
from drivers.registry import (
    KINDS,
    BenchKind,
    BenchSpec,
    bench_kind,
    executes_runs,
    runs_local_worker,
    worker_kind_names,
)

pytestmark = pytest.mark.integration

PROFILE = preset("straight").replace(
    duration=0.05, segments=[{"start": 0.0, "end": 0.05, "speed": 5.0}], stable_phase=None)
CAN_CONFIG = CanBenchConfig(interface="virtual", channel="", loop_rate=500.0,
                            heartbeat_timeout=0.5, feedback_timeout=0.2)


# --- the registry ----------------------------------------------------------------------------


def test_every_kind_comes_from_the_one_table() -> None:
    names = tuple(KINDS)
    assert names == ("emulated", "can", "emulated-can", "virtual")
    assert BENCH_KINDS == names[:-1]  # the worker's --kind choices: the kinds that run
    assert tuple(BenchIn.model_json_schema()["properties"]["kind"]["enum"]) == names  # the API
    # the scheduler's rule: a local worker for what needs no hardware
    assert [n for n in names if runs_local_worker(n)] == ["emulated", "emulated-can"]
    assert not runs_local_worker("no-such-kind")
    assert [n for n in names if not executes_runs(n)] == ["virtual"]


def test_a_virtual_bench_takes_no_config_and_opens_nothing() -> None:
    with pytest.raises(ValueError, match="a virtual bench takes none, got 'bitrate'"):
        BenchSpec("virtual", {"bitrate": 1})
    clock = RealTimeClock(PROFILE.control.lower_period, realtime=False)
    with pytest.raises(ValueError, match="a virtual bench runs nothing"):
        BenchSpec("virtual").open(PROFILE, clock)


@pytest.mark.parametrize("kind", worker_kind_names())
def test_each_kind_opens_a_configured_bench_that_closes(kind: str) -> None:
    """Opening touches no hardware: a "can" bench on a bus that does not exist opens, and only
    activating it would fail."""
    config = {"interface": "no-such-bus"} if kind == "can" else {}
    clock = RealTimeClock(PROFILE.control.lower_period, realtime=False)
    with BenchSpec(kind, config).open(PROFILE, clock) as bench:
        assert not getattr(bench, "active", False)
        if kind == "can":
            with pytest.raises(CanBenchError, match="cannot open interface 'no-such-bus'"):
                bench.activate()
    if isinstance(bench, EmulatedBench):
        assert bench.stopped  # closed
    else:
        assert not bench.active and bench._network.bus is None  # closed: off the bus


def test_unknown_kind_is_refused_with_the_kinds() -> None:
    with pytest.raises(ValueError, match=r"bench kind: must be one of emulated, can, "
                                         r"emulated-can, virtual, got 'plc'"):
        BenchSpec("plc")
    with pytest.raises(ValueError, match="bench kind"):
        bench_kind(None)


@pytest.mark.parametrize(("kind", "config", "field"), [
    ("emulated", {"bitrate": 1}, "the emulated bench takes none, got 'bitrate'"),
    ("can", {"bitrate": -5}, r"CanBenchConfig\.bitrate: must be >= 1"),
    ("can", {"speed_limit": math.inf}, r"CanBenchConfig\.speed_limit: must be a finite number"),
    ("can", {"mode": "CSV"}, r"CanBenchConfig\.mode: a run's loop commands torque"),
    ("can", {"mode": "PV"}, r"CanBenchConfig\.mode: a run's loop commands torque, so must be "
                            r"'CST' or 'PT', got 'PV' \(CanVelocityBench drives CSV or PV"),
    ("emulated-can", {"left_node_id": 200}, r"CanBenchConfig\.left_node_id: must be <= 127"),
    ("emulated-can", {"chanel": "x"}, r"unknown field 'chanel'"),
])  # fmt: skip
def test_bad_config_is_refused_naming_the_field(kind: str, config: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        BenchSpec(kind, config)


def test_a_new_kind_is_one_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    emulated = KINDS["emulated"]
    monkeypatch.setitem(KINDS, "twin", replace(emulated, name="twin", local_worker=False,
                                               realtime_only=True))
    spec = BenchSpec("twin")
    assert isinstance(spec.entry, BenchKind) and not runs_local_worker("twin")
    assert spec.notes(PROFILE, realtime=False) == [
        "twin bench: runs in real time only, not as fast as possible"]
    assert "twin" in registry.kind_names()


# --- the lifecycle ---------------------------------------------------------------------------


def test_emulated_bench_context_activates_then_closes() -> None:
    clock = VirtualClock()
    with EmulatedBench(clock, initial_speed=10.0, feedforward=500.0) as bench:
        assert bench.active and not bench.stopped
        bench.write(Pair(400.0, 400.0))
        clock.wait_until(0.1)
        assert bench.read().sprocket_speed.left > 0
    assert bench.stopped and not bench.active  # close() stopped the drives
    bench.close()  # idempotent


def test_emulated_start_time_pins_the_plant_to_a_restarted_clock() -> None:
    clock = VirtualClock(t=0.3)  # a clock that will read 0 again when the run starts
    bench = EmulatedBench(clock, start_time=0.0)
    assert bench.integrated_time == 0.0
    assert EmulatedBench(clock).integrated_time == pytest.approx(0.3)


def test_can_bench_constructs_without_touching_the_bus() -> None:
    bench = CanBench(replace(CAN_CONFIG, interface="no-such-bus"), VirtualClock())
    assert not bench.active and bench._network.bus is None
    for call in (bench.read, lambda: bench.write(Pair(0.0, 0.0))):
        with pytest.raises(RuntimeError, match="not active; call activate"):
            call()
    bench.stop()  # before activation nothing is enabled: nothing to stop
    assert bench.stop_report is None
    bench.close()


def test_can_bench_lifecycle_order() -> None:
    clock = RealTimeClock(CAN_CONFIG.period, realtime=False)
    channel = f"test-registry-{uuid.uuid4().hex[:8]}"
    nodes = EmulatedCanNodes(EmulatedBench(clock), channel=channel)
    with nodes:
        bench = CanBench(replace(CAN_CONFIG, channel=channel), clock)
        assert [nodes.drive_state(s) for s in p.SIDES] != ["OPERATION ENABLED"] * 2
        bench.activate()
        bench.activate()  # idempotent while active
        assert bench.active
        assert [nodes.drive_state(s) for s in p.SIDES] == ["OPERATION ENABLED"] * 2
        bench.write(Pair(0.0, 0.0))
        assert bench.first_command_sync == bench.syncs_sent  # that write's SYNC
        bench.deactivate()  # stops first: ramp, then disabled
        assert bench.stop_report is not None and all(bench.stop_report.disabled)
        assert not bench.active and bench._network.bus is not None  # still on the bus
        with pytest.raises(RuntimeError, match="activated once"):
            bench.activate()
        bench.close()
        assert bench._network.bus is None


def test_can_bench_context_closes_and_velocity_bench_is_its_own_class() -> None:
    clock = RealTimeClock(CAN_CONFIG.period, realtime=False)
    channel = f"test-registry-{uuid.uuid4().hex[:8]}"
    with EmulatedCanNodes(EmulatedBench(clock), channel=channel) as nodes:
        with CanBench(replace(CAN_CONFIG, channel=channel), clock) as bench:
            assert bench.active
        assert bench.stop_report is not None and bench._network.bus is None
        assert [nodes.drive_state(s) for s in p.SIDES] == ["READY TO SWITCH ON"] * 2
    with pytest.raises(ValueError, match=r"CanBenchConfig\.mode: CanBench runs in CST, got "
                                         r"'CSV' \(use CanVelocityBench\)"):
        CanBench(replace(CAN_CONFIG, mode="CSV"), clock)
    with pytest.raises(ValueError, match=r"CanBench runs in CST, got 'PV' \(use CanVelocityBench"):
        CanBench(replace(CAN_CONFIG, mode="PV"), clock)
    with pytest.raises(ValueError, match=r"CanVelocityBench runs in CSV"):
        CanVelocityBench(CAN_CONFIG, clock)
    assert config_from_dict({"mode": "PV"}).mode == "PV"  # the velocity bench's fallback
    assert not issubclass(CanVelocityBench, CanBench)  # a speed-commanded bench is no Bench


def test_round_trips_are_kept_in_bounded_memory() -> None:
    trips = RoundTrips(window=4)
    for value in (9.0, 1.0, 2.0, 3.0, 4.0, 5.0):
        trips.add(value)
    assert trips.count == 6 and trips.max == 9.0  # over all
    assert sorted(trips.recent().tolist()) == [2.0, 3.0, 4.0, 5.0]  # the last window only
    assert trips.percentiles([50]) == [3.5]
    assert RoundTrips().percentiles([50, 99]) == [0.0, 0.0]
    with pytest.raises(ValueError, match="window: must be >= 1"):
        RoundTrips(window=0)

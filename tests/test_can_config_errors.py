"""Bring-up and configuration errors: each says which node, which object and what is wrong."""

from __future__ import annotations

from dataclasses import replace

import pytest

from core.realtime_clock import RealTimeClock
from drivers.can import CanBench, CanBenchConfig, CanBenchError
from drivers.can import protocol as p
from drivers.can.emulated_nodes import EmulatedCanNodes, emulated_can_bench
from drivers.emulated import EmulatedBench

pytestmark = pytest.mark.integration

CONFIG = CanBenchConfig(interface="virtual", channel="", loop_rate=500.0,
                        heartbeat_timeout=0.5, feedback_timeout=0.2, bringup_timeout=0.5)


def bring_up(config: CanBenchConfig = CONFIG, **node_options: object):
    clock = RealTimeClock(config.period, realtime=False)
    return emulated_can_bench(EmulatedBench(clock), clock, config, **node_options)


def test_object_not_mappable() -> None:
    with pytest.raises(CanBenchError) as info, bring_up(not_mappable={p.TARGET_TORQUE}):
        pass
    assert str(info.value) == (
        "drive left (node 1): SDO configure RPDO1 mapping (0x6040 Controlword, 0x6071 Target "
        "torque) at COB-ID 0x201 aborted by the drive: Code 0x06040041, Object cannot be mapped "
        "to the PDO")


def test_mode_not_supported() -> None:
    with pytest.raises(CanBenchError) as info, bring_up(
            replace(CONFIG, mode="CSV"), supported_modes=p.MODE_SUPPORT_BIT["CST"]):
        pass
    assert str(info.value) == (
        "drive left (node 1): does not support cyclic synchronous velocity (CSV): 0x6502 "
        "supported drive modes = 0x00000200")


def test_no_drive_at_the_node_id() -> None:
    with pytest.raises(CanBenchError) as info, bring_up(replace(CONFIG, right_node_id=9),
                                                         node_ids=(1, 2)):
        pass
    text = str(info.value)
    assert text.startswith("drive right (node 9): no boot-up message within 0.5 s after NMT "
                           "reset communication; is the drive powered, on this bus")
    assert "node id 9?" in text


def nodes_with_fault(side: str, code: int, persistent: bool = False):
    """Emulated nodes whose drive is in FAULT before the bench comes up, and their channel."""
    clock = RealTimeClock(CONFIG.period, realtime=False)
    channel = f"trackbench-{side}-{code:04x}-{persistent}"
    nodes = EmulatedCanNodes(EmulatedBench(clock), channel=channel)
    nodes.inject_fault(side, code, persistent)
    return nodes, replace(CONFIG, channel=channel), clock


def test_drive_in_fault_is_reset_at_bring_up() -> None:
    nodes, config, clock = nodes_with_fault("left", 0x4310)  # over temperature, now gone
    with nodes, CanBench(config, clock) as bench:
        assert nodes.drive_state("left") == "OPERATION ENABLED"
        assert bench.read_error_code("left") == 0
        assert bench.read().faults == ()


def test_persistent_fault_fails_bring_up() -> None:
    nodes, config, clock = nodes_with_fault("right", 0x2310, persistent=True)
    with nodes, pytest.raises(CanBenchError) as info:
        CanBench(config, clock).activate()
    text = str(info.value)
    assert text.startswith("drive right (node 2): could not reach OPERATION ENABLED (")
    assert text.endswith("state FAULT, error code 0x2310 (the fault persists after fault reset)")


def test_fault_without_reset_is_refused() -> None:
    nodes, config, clock = nodes_with_fault("left", 0x2310)
    with nodes, pytest.raises(CanBenchError) as info:
        CanBench(replace(config, reset_faults=False), clock).activate()
    assert str(info.value) == ("drive left (node 1): in FAULT (0x603F error code 0x2310) and "
                               "reset_faults is off")


def test_unknown_interface() -> None:
    with pytest.raises(CanBenchError, match="CAN bus: cannot open interface 'no-such-bus' "
                                            "channel 'can0'"):
        CanBench(CanBenchConfig(interface="no-such-bus"), RealTimeClock(realtime=False)).activate()


@pytest.mark.parametrize(("field", "value", "message"), [
    ("mode", "CSP", "CanBenchConfig.mode: must be one of 'CST', 'CSV', 'PT', 'PV', got 'CSP'"),
    ("right_node_id", 1, "CanBenchConfig.right_node_id: must differ from left_node_id"),
    ("left_node_id", 128, "CanBenchConfig.left_node_id: must be <= 127, got 128"),
    ("bitrate", 0, "CanBenchConfig.bitrate: must be >= 1, got 0"),
    ("bitrate", 1e6, "CanBenchConfig.bitrate: must be an integer, got 1000000.0"),
    ("loop_rate", float("nan"), "CanBenchConfig.loop_rate: must be a finite number, got nan"),
    ("loop_rate", -1.0, "CanBenchConfig.loop_rate: must be > 0, got -1.0"),
    ("heartbeat_period", 70.0, "CanBenchConfig.heartbeat_period: must be <= 65.535 s"),
    ("loop_rate", 300.0, "CanBenchConfig.loop_rate: the period .* cannot be written to 0x60C2"),
    ("heartbeat_timeout", 0.01, "CanBenchConfig.heartbeat_timeout: must exceed heartbeat_period"),
    ("dbc", "/nonexistent.dbc", "CanBenchConfig.dbc: cannot load /nonexistent.dbc"),
])
def test_config_validation(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CanBench(replace(CanBenchConfig(), **{field: value}), RealTimeClock(realtime=False))

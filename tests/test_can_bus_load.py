"""The CAN bus-load check: frame lengths, the bench's frames, accept and refuse."""

from __future__ import annotations

import pytest

from drivers.can import CanBench, CanBenchConfig, FrameLoad, bus_load, check_bus_load, frame_bits
from drivers.can.config import expected_bus_load, expected_frames

pytestmark = pytest.mark.unit


def test_standard_frame_bits_with_worst_case_stuffing() -> None:
    # 47 + 8n bits, plus one stuff bit per 4 of the 34 + 8n stuffed bits (Davis et al. 2007)
    assert [frame_bits(n) for n in (0, 1, 4, 6, 8)] == [55, 65, 95, 115, 135]
    with pytest.raises(ValueError, match="dlc"):
        frame_bits(9)


def test_load_adds_cycle_frames_and_periodic_frames() -> None:
    frames = [FrameLoad("a", 8, per_cycle=2), FrameLoad("hb", 1, rate=100.0)]
    assert bus_load(frames, 1000.0, 1_000_000) == pytest.approx((2 * 135 * 1000 + 65 * 100) / 1e6)


def test_default_bench_frames() -> None:
    frames = {f.name: f for f in expected_frames(CanBenchConfig())}
    assert (frames["SYNC"].dlc, frames["SYNC"].per_cycle) == (0, 1)
    assert (frames["RPDO1"].dlc, frames["RPDO1"].per_cycle) == (4, 2)  # controlword + torque
    assert (frames["TPDO1"].dlc, frames["TPDO1"].per_cycle) == (4, 2)  # statusword + torque
    assert (frames["SprocketLeft"].dlc, frames["SprocketLeft"].per_cycle) == (6, 1)
    assert (frames["SteeringWheel"].dlc, frames["SteeringWheel"].rate) == (4, 100.0)  # 10 ms
    assert frames["heartbeat"].rate == pytest.approx(2 / 0.02)
    csv = {f.name: f for f in expected_frames(CanBenchConfig(mode="CSV"))}
    assert csv["RPDO1"].dlc == 8  # controlword + target velocity + max torque


def test_accepts_the_default_bench_at_1khz_and_1mbit() -> None:
    # per cycle 55 + 2*95 + 2*95 + 2*115 = 665 bit; steering 9500 + heartbeats 6500 bit/s
    assert expected_bus_load(CanBenchConfig()) == pytest.approx(0.681)
    assert expected_bus_load(CanBenchConfig(mode="CSV")) == pytest.approx(0.761)


def test_refuses_500_kbit_and_says_what_to_change() -> None:
    with pytest.raises(ValueError) as info:
        expected_bus_load(CanBenchConfig(bitrate=500_000))
    text = str(info.value)
    assert "CAN bus load 136.2 % at 1000 Hz and 500 kbit/s exceeds the 80 % limit" in text
    assert "lower the loop rate to <= 577 Hz" in text  # (0.8 * 500k - 16k) / 665
    assert "raise the bitrate to 1000 kbit/s" in text
    assert "fewer or shorter frames" in text
    assert "2x RPDO1 (4 B, 95 bit)" in text


def test_refuses_a_rate_no_classic_can_bitrate_carries() -> None:
    with pytest.raises(ValueError) as info:
        expected_bus_load(CanBenchConfig(loop_rate=2000.0))
    text = str(info.value)
    assert "134.6 %" in text
    assert "above classic CAN's 1000 kbit/s" in text
    assert "<= 1178 Hz" in text


def test_limit_is_configurable() -> None:
    frames = [FrameLoad("a", 8, per_cycle=1)]
    assert check_bus_load(frames, 1000.0, 250_000, limit=0.6) == pytest.approx(0.54)
    with pytest.raises(ValueError, match="exceeds the 50 % limit"):
        check_bus_load(frames, 1000.0, 250_000, limit=0.5)


def test_can_bench_refuses_before_touching_the_bus() -> None:
    # an interface that does not exist: the load check must fail first, with its own message
    config = CanBenchConfig(interface="no-such-interface", bitrate=250_000)
    with pytest.raises(ValueError, match="CAN bus load"):
        CanBench(config, clock=None)  # type: ignore[arg-type]


def test_frame_load_validation() -> None:
    with pytest.raises(ValueError, match="dlc of x"):
        FrameLoad("x", 9, per_cycle=1)
    with pytest.raises(ValueError, match="rate of x"):
        FrameLoad("x", 1, rate=-1.0)

"""The environmental chamber: register map, Modbus TCP client, emulated PLC (real TCP, loopback)."""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from pymodbus.client import ModbusTcpClient

from drivers.chamber.client import (
    ChamberClient,
    ChamberConnectionError,
    ChamberProtocolError,
    ChamberSetpoints,
    HeartbeatLost,
)
from drivers.chamber.emulated_plc import ChamberDynamics, ChamberModel, EmulatedChamberPlc
from drivers.chamber.register_map import (
    DEFAULT_MAP_PATH,
    RegisterMapError,
    load_register_map,
    parse_register_map,
)

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "chamber.md"


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def plc():
    """The emulated PLC in virtual time (the model moves only when the test advances it)."""
    with EmulatedChamberPlc(port=0, realtime=False) as server:
        yield server


def client_for(plc: EmulatedChamberPlc, **options) -> ChamberClient:
    return ChamberClient("127.0.0.1", plc.port, **options).connect()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- the register map ---------------------------------------------------------------------------


def default_map_data() -> dict:
    return yaml.safe_load(DEFAULT_MAP_PATH.read_text())


def test_every_map_problem_is_listed_at_once(tmp_path):
    data = default_map_data()
    signals = {s["name"]: s for s in data["signals"]}
    signals["humidity_setpoint"]["address"] = 0  # overlaps temperature_setpoint
    signals["salt_spray"]["type"] = "uint8"  # unknown type
    signals["temperature_setpoint"]["min"] = 200.0  # min above max
    signals["humidity_setpoint"]["max"] = 7000.0  # beyond a uint16 at scale 0.1
    data["signals"].remove(signals["heartbeat"])  # required signal missing
    data["signals"].append(dict(signals["run"], address=30))  # name given twice
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))

    with pytest.raises(RegisterMapError) as caught:
        load_register_map(path)
    assert isinstance(caught.value, ValueError)
    problems = "\n".join(caught.value.problems)
    assert len(caught.value.problems) == 6, problems
    assert "'temperature_setpoint' and 'humidity_setpoint' overlap at register(s) 0-0" in problems
    assert "(salt_spray): type: unknown type 'uint8'" in problems
    assert "(temperature_setpoint): range: min (200) must be below max (180)" in problems
    assert "(humidity_setpoint): range: 0..7000 % does not fit a uint16 at scale 0.1" in problems
    assert "missing required signal 'heartbeat'" in problems
    assert "signal 'run' defined 2 times" in problems
    assert str(path) in str(caught.value)


def test_wrong_kind_and_typo_keys_are_problems():
    data = default_map_data()
    signals = {s["name"]: s for s in data["signals"]}
    signals["temperature"]["access"] = "rw"  # a read-back must be read-only
    signals["state"]["adress"] = 14  # typo
    with pytest.raises(RegisterMapError) as caught:
        parse_register_map(data)
    problems = caught.value.problems
    assert any("signal 'temperature': must be number, access r" in p for p in problems)
    assert any("(state): unknown key 'adress'" in p for p in problems)


def test_32_bit_word_order_is_honoured():
    data = default_map_data()
    big = parse_register_map(data)["temperature"]
    data["word_order"] = "little"
    little = parse_register_map(data)["temperature"]
    assert big.encode(-30.5) == [0xC1F4, 0x0000]  # IEEE 754 -30.5 = 0xC1F40000
    assert little.encode(-30.5) == [0x0000, 0xC1F4]
    assert little.decode([0x0000, 0xC1F4]) == -30.5


def test_garbage_register_values_are_refused_naming_the_signal():
    register_map = load_register_map()
    with pytest.raises(ValueError, match=r"temperature: register 10 reads nan"):
        register_map["temperature"].decode([0x7FC0, 0x0000])  # NaN
    with pytest.raises(ValueError, match=r"state: register 14 reads 9, not a state"):
        register_map["state"].decode([9])
    assert register_map["alarms"].decode([0b100010]) == {"door_open", "bit5"}


# --- the chamber model (virtual time, no network) ------------------------------------------------


def test_a_large_step_moves_at_the_rate_limit_then_settles_first_order():
    model = ChamberModel(ChamberDynamics(max_step_s=0.1))
    model.setpoints = ChamberSetpoints(-30.0, 45.0)
    model.advance(600.0)
    assert model.temperature_c == pytest.approx(23.0 - 2.0 * 10, abs=1e-6)  # 2 K/min cooling

    model.setpoints = ChamberSetpoints(80.0, 45.0)
    model.advance(300.0)
    assert model.temperature_c == pytest.approx(3.0 + 3.0 * 5, abs=1e-6)  # 3 K/min heating

    # Within rate * tau (6 K) of the set-point the lag takes over: the error falls by 1/e per
    # time constant (120 s), and never overshoots.
    model.advance(60.0 * (80.0 - 18.0 - 6.0) / 3.0)
    error = 80.0 - model.temperature_c
    assert error == pytest.approx(6.0, abs=0.1)
    model.advance(120.0)
    assert 80.0 - model.temperature_c == pytest.approx(error / math.e, rel=0.01)
    model.advance(3600.0)
    assert 0.0 <= 80.0 - model.temperature_c < 1e-6


def test_humidity_follows_and_an_alarm_stops_regulation():
    model = ChamberModel(ChamberDynamics(max_step_s=0.1))
    model.setpoints = ChamberSetpoints(23.0, 60.0)
    model.advance(60.0)
    assert model.humidity_pct == pytest.approx(45.0 + 6.0, abs=1e-6)  # 6 %/min
    model.inject_alarm("door_open")
    assert model.state == "alarm" and not model.regulating
    before = model.humidity_pct
    model.advance(60.0)  # drifts back toward ambient 45 % with the 1800 s idle time constant
    assert model.humidity_pct == pytest.approx(45.0 + (before - 45.0) * math.exp(-60 / 1800),
                                               abs=1e-6)


# --- client and emulated PLC over TCP -----------------------------------------------------------


def test_setpoints_are_written_and_read_back(plc):
    with client_for(plc) as chamber:
        chamber.write_setpoints(ChamberSetpoints(-30.0, 20.5, salt_spray=True, run=True))
        reading = chamber.read()
    assert reading.setpoints == ChamberSetpoints(-30.0, 20.5, salt_spray=True, sand_dust=False,
                                                 run=True)
    assert plc.model.setpoints == reading.setpoints  # the PLC took them, not only the registers
    assert reading.state == "running"
    assert reading.temperature_c == 23.0 and reading.humidity_pct == 45.0  # no time passed

    plc.advance(60.0)
    with client_for(plc) as chamber:
        assert chamber.read().temperature_c == pytest.approx(21.0, abs=1e-4)  # float32


def test_a_setpoint_outside_the_map_is_refused_and_nothing_is_sent(plc):
    with client_for(plc) as chamber:
        chamber.write_setpoints({"run": True})
        with pytest.raises(ValueError, match=r"temperature_setpoint: must be >= -70 degC"):
            chamber.write_setpoints(ChamberSetpoints(-80.0, 20.0, run=False))
        with pytest.raises(ValueError, match=r"temperature: read-only"):
            chamber.write_setpoints({"temperature": 10.0})
        assert chamber.read().setpoints.run is True  # the refused write sent nothing


def test_temperature_moves_at_the_configured_rate_in_real_time():
    # 60 K/min, and a short time constant so that the 127 K step is rate-limited throughout:
    # 1 K per second of wall time.
    model = ChamberModel(ChamberDynamics(heating_rate_k_per_min=60.0,
                                         temperature_time_constant_s=1.0))
    with EmulatedChamberPlc(port=0, model=model, tick_s=0.02) as plc, \
            client_for(plc, clock=time.monotonic) as chamber:
        chamber.write_setpoints(ChamberSetpoints(150.0, 45.0))
        first = chamber.read()
        time.sleep(0.5)
        second = chamber.read()
    rise = second.temperature_c - first.temperature_c
    elapsed = second.time_s - first.time_s
    assert rise <= 1.0 * (elapsed + 0.05)  # never faster than the rate (one tick of slack)
    assert rise >= 0.5 * elapsed  # and it does heat in real time


def test_an_injected_alarm_is_read(plc):
    with client_for(plc) as chamber:
        chamber.write_setpoints({"run": True})
        assert chamber.read().alarms == frozenset()
        plc.inject_alarm("door_open")
        plc.inject_alarm("over_temperature")
        reading = chamber.read()
        assert reading.alarms == {"door_open", "over_temperature"}
        assert reading.state == "alarm" and reading.alarm_active
        plc.inject_alarm("plc_fault")
        assert chamber.read().state == "fault"
        for name in ("door_open", "over_temperature", "plc_fault"):
            plc.clear_alarm(name)
        assert chamber.read().state == "running"


def test_a_stopped_heartbeat_is_reported_lost(plc):
    clock = FakeClock()
    with client_for(plc, clock=clock, heartbeat_timeout=2.0) as chamber:
        for _ in range(5):  # counting: fine however long it runs
            clock.now += 1.5
            plc.advance(1.5)
            chamber.read()
        plc.stop_heartbeat()
        clock.now += 1.5
        plc.advance(1.5)
        stuck_at = chamber.read().heartbeat  # unchanged for 1.5 s: still within 2 s
        clock.now += 1.0
        plc.advance(1.0)
        with pytest.raises(HeartbeatLost, match=rf"heartbeat lost: .* stayed at {stuck_at} "
                                                r"for 2.5 s \(limit 2 s\)") as caught:
            chamber.read()
        assert caught.value.reading.heartbeat == stuck_at


def test_the_client_reconnects_after_the_plc_restarts():
    port = free_port()
    first = EmulatedChamberPlc(port=port, realtime=False).start()
    chamber = ChamberClient("127.0.0.1", port, reconnect_delay=0.05).connect()
    try:
        assert chamber.read().temperature_c == 23.0
        first.stop()
        with pytest.raises(ChamberConnectionError):
            chamber.read()
        restarted = ChamberModel(temperature_c=-5.0)
        with EmulatedChamberPlc(port=port, model=restarted, realtime=False):
            for _ in range(100):  # the back-off delays the attempt, never blocks
                try:
                    reading = chamber.read()
                    break
                except ChamberConnectionError:
                    time.sleep(0.02)
            assert reading.temperature_c == -5.0
            assert chamber.reconnects == 1
    finally:
        chamber.close()


def test_no_plc_fails_fast_within_the_back_off():
    chamber = ChamberClient("127.0.0.1", free_port(), reconnect_delay=30.0,
                            reconnect_delay_max=60.0)
    with pytest.raises(ChamberConnectionError, match=r"cannot connect to 127.0.0.1:\d+"):
        chamber.connect()
    with pytest.raises(ChamberConnectionError,
                       match=r"not connected, next attempt in (29\.\d\d|30\.00) s"):
        chamber.read()


def test_a_modbus_exception_is_a_clear_error(plc):
    with client_for(plc) as chamber:
        plc.answer_with_exception(4)
        with pytest.raises(ChamberProtocolError,
                           match=r"read of registers 0-4 \(temperature_setpoint, .*\): the PLC "
                                 r"answered Modbus exception 4 \(device failure\)"):
            chamber.read()
        plc.answer_with_exception(None)
        assert chamber.read().state == "stopped"


def test_a_map_naming_registers_the_plc_lacks_gets_illegal_address(plc):
    data = default_map_data()
    data["signals"].append({"name": "door_sensor", "address": 40, "type": "uint16",
                            "kind": "switch", "access": "r"})
    with ChamberClient("127.0.0.1", plc.port, register_map=parse_register_map(data)) as chamber:
        with pytest.raises(ChamberProtocolError, match=r"registers 40-40 \(door_sensor\): .*"
                                                       r"exception 2 \(illegal address\)"):
            chamber.read()


def serve_once(reply: bytes | None) -> tuple[int, threading.Thread]:
    """A TCP server on loopback that answers its first request with ``reply`` (None: silence)."""
    listener = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        with listener, listener.accept()[0] as conn:
            conn.recv(256)
            if reply is not None:
                conn.sendall(reply)
            conn.recv(256)  # hold the connection until the client drops it

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return listener.getsockname()[1], thread


def test_garbage_from_the_plc_is_a_protocol_error():
    port, thread = serve_once(b"HTTP/1.1 400 Bad Request\r\n\r\n")
    chamber = ChamberClient("127.0.0.1", port, timeout=0.3).connect()
    with pytest.raises(ChamberProtocolError, match=r"byte\(s\) that are no Modbus TCP answer"):
        chamber.read()
    assert not chamber.connected  # dropped: a late answer must not be taken for the next one
    thread.join(5)


def test_a_silent_plc_times_out():
    port, thread = serve_once(None)
    chamber = ChamberClient("127.0.0.1", port, timeout=0.2).connect()
    with pytest.raises(ChamberConnectionError, match=r"no answer within 0.2 s"):
        chamber.read()
    thread.join(5)


# --- any Modbus client, at the addresses docs/chamber.md lists -----------------------------------


def documented_registers() -> dict[str, tuple[int, str, float]]:
    """name -> (address, type, scale) from the register table in docs/chamber.md."""
    rows = re.findall(r"^\| `(\w+)` \| (\d+)(?:-\d+)? \| (\w+) \| ([\d.]+|-) \|",
                      DOC.read_text(), re.MULTILINE)
    return {name: (int(address), kind, 1.0 if scale == "-" else float(scale))
            for name, address, kind, scale in rows}


def test_the_docs_list_the_default_map():
    register_map = load_register_map()
    documented = documented_registers()
    assert set(documented) == {s.name for s in register_map.signals}
    for name, (address, type_name, scale) in documented.items():
        signal = register_map[name]
        assert (signal.address, signal.type, signal.scale) == (address, type_name, scale), name


def test_a_plain_pymodbus_client_reads_the_documented_registers(plc):
    plc.model.setpoints = ChamberSetpoints(-30.0, 55.0, run=True)
    plc.advance(90.0)  # 3 K down
    plc.inject_alarm("door_open")
    registers = documented_registers()
    with ModbusTcpClient("127.0.0.1", port=plc.port) as modbus:
        def read(name: str, datatype) -> float:
            address = registers[name][0]
            answer = modbus.read_holding_registers(address, count=datatype.value[1])  # code 3
            assert not answer.isError(), answer
            return modbus.convert_from_registers(answer.registers, datatype)

        dt = modbus.DATATYPE
        assert read("temperature_setpoint", dt.INT16) * registers["temperature_setpoint"][2] \
            == pytest.approx(-30.0)
        assert read("humidity_setpoint", dt.UINT16) * 0.1 == pytest.approx(55.0)
        assert read("temperature", dt.FLOAT32) == pytest.approx(20.0, abs=1e-4)
        assert read("state", dt.UINT16) == 2  # alarm
        assert read("alarms", dt.UINT16) == 0b10  # bit 1: door open
        # the emulator refuses what a PLC refuses
        assert modbus.write_register(registers["temperature"][0], 1).exception_code == 2
        assert modbus.write_register(registers["humidity_setpoint"][0], 990).exception_code == 3
    assert plc.model.setpoints.humidity_pct == 55.0  # the refused write changed nothing


def test_chamber_emulate_serves_until_ctrl_c():
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "chamber", "emulate", "--port", str(port),
         "--cooling-rate", "4"], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        banner = process.stderr.readline()
        assert f"Modbus TCP on 127.0.0.1:{port}" in banner
        with ModbusTcpClient("127.0.0.1", port=port) as modbus:
            answer = modbus.read_holding_registers(0, count=5)
            assert answer.registers == [230, 450, 0, 0, 0]  # ambient set-points, stopped
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=10) == 0
        assert "stopped" in process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()

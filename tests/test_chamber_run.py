"""The chamber in runs: conditioning, recorded channels, interlocks (drivers/chamber/session.py,
app/chamber_run.py, the worker's run_test). Every PLC here is the emulated one, a real Modbus TCP
server on loopback; virtual-time runs advance its model through the session."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.chamber_run import chamber_record, default_chamber, start_emulator, stop_emulator
from app.worker import run_test
from core.bench_interface import VirtualClock
from core.loop import CHAMBER_STATE_CODES, ENVIRONMENT_CHANNELS, TRACE_COLUMNS, run_loop
from core.profiles import CHAMBER_HUMIDITY_PCT, CHAMBER_TEMPERATURE_C, preset, profile_from_dict
from drivers.chamber import DEFAULT_MAP_PATH, EmulatedChamberPlc, load_register_map
from drivers.chamber.client import ChamberError
from drivers.chamber.session import (
    ChamberRunError,
    ChamberSession,
    chamber_config,
    check_connection,
)
from drivers.profile_bench import emulated_bench_for
from drivers.registry import BenchSpec

pytestmark = pytest.mark.integration


def short(duration: float = 10.0, environment: dict | None = None):
    """A straight drive of ``duration`` s with the given environment section."""
    data = preset("straight").to_dict()
    data.update(duration=duration, stable_phase=None,
                segments=[{"start": 0.0, "end": duration, "speed": 3.0}],
                environment=environment)
    return profile_from_dict(data)


COLD = {"conditioning": {"temperature_c": -10.0, "temperature_tolerance_c": 1.0,
                         "hold_time": 300.0, "timeout": 3600.0}}


def no_events(kind, message):  # conditioning's events, when a test does not look at them
    pass


# --- profiles ---------------------------------------------------------------------------------


def test_environment_set_points_outside_the_range_are_refused_with_their_path() -> None:
    data = preset("straight").to_dict()
    data["environment"] = {
        "conditioning": {"temperature_c": -75.0, "hold_time": 100.0, "timeout": 50.0},
        "segments": [{"start": 1.0, "temperature_c": 20.0, "humidity_pct": 99.0}],
    }
    with pytest.raises(ValueError) as caught:
        profile_from_dict(data)
    text = str(caught.value)
    assert "environment.conditioning.temperature_c" in text
    assert "environment.segments.0.humidity_pct" in text
    data["environment"] = {"conditioning": {"temperature_c": 20.0, "hold_time": 100.0,
                                            "timeout": 50.0},
                           "segments": [{"start": 5.0, "temperature_c": 20.0},
                                        {"start": 3.0, "temperature_c": 30.0},
                                        {"start": 25.0, "temperature_c": 30.0}]}
    with pytest.raises(ValueError) as caught:
        profile_from_dict(data)
    text = str(caught.value)
    assert "environment.conditioning.timeout" in text and "longer than hold_time" in text


def test_segment_order_and_end_are_checked() -> None:
    data = preset("straight").to_dict()  # 20 s
    data["environment"] = {"segments": [{"start": 5.0, "temperature_c": 20.0},
                                        {"start": 3.0, "temperature_c": 30.0}]}
    with pytest.raises(ValueError, match=r"environment.segments.1.start"):
        profile_from_dict(data)
    data["environment"] = {"segments": [{"start": 25.0, "temperature_c": 20.0}]}
    with pytest.raises(ValueError, match=r"environment.segments.0.start.*before the test's end"):
        profile_from_dict(data)


def test_the_default_map_covers_the_ranges_profiles_may_ask_for() -> None:
    m = load_register_map()
    t, h = m["temperature_setpoint"], m["humidity_setpoint"]
    assert (t.min, t.max) == CHAMBER_TEMPERATURE_C and (h.min, h.max) == CHAMBER_HUMIDITY_PCT


def test_a_bench_config_names_its_chamber_and_every_problem_is_listed(tmp_path) -> None:
    spec = BenchSpec("emulated", {"chamber": {"host": "127.0.0.1", "port": 5020}})
    assert (spec.chamber.host, spec.chamber.port, spec.chamber.unit) == ("127.0.0.1", 5020, 1)
    narrow = tmp_path / "narrow.yaml"
    narrow.write_text(DEFAULT_MAP_PATH.read_text().replace("min: -70.0", "min: -40.0"))
    with pytest.raises(ValueError) as caught:
        BenchSpec("emulated", {"chamber": {"port": 0, "unit": 300, "map": str(narrow),
                                           "speed": 1}})
    text = str(caught.value)
    for problem in ("unknown key 'speed'", "chamber.host", "chamber.port", "chamber.unit",
                    "does not cover the profiles' -70..180"):
        assert problem in text, problem


# --- conditioning (virtual time, real Modbus TCP) -------------------------------------------


def test_conditioning_completes_once_inside_the_tolerance_for_the_hold_time() -> None:
    events = []
    session = ChamberSession.virtual(short(environment=COLD).environment)
    try:
        session.check_ready()
        took = session.condition(None, lambda kind, message: events.append((kind, message)))
        reading = session.client.read()
    finally:
        session.close()
    # 23 → −10 °C at 2 K/min ≈ 990 s until within ~4 K, then the lag closes in; plus the hold
    assert 990.0 + 300.0 < took < 2400.0
    assert abs(reading.temperature_c + 10.0) <= 1.0 and reading.setpoints.temperature_c == -10.0
    assert [kind for kind, _ in events] == ["conditioning", "conditioned"]


def test_conditioning_times_out_with_the_reason() -> None:
    environment = dict(COLD, conditioning={**COLD["conditioning"], "timeout": 600.0})
    session = ChamberSession.virtual(short(environment=environment).environment)
    try:
        with pytest.raises(ChamberRunError) as caught:
            session.condition(None, no_events)
    finally:
        session.close()
    assert caught.value.status == "failed"
    assert "conditioning timed out after 600 s" in caught.value.reason
    assert "wanted -10 ± 1 °C" in caught.value.reason
    assert session.time == pytest.approx(600.0, abs=2.5)


def test_a_worker_run_conditions_first_and_records_the_chamber_channels() -> None:
    sent = []
    status, _ = run_test(short(2.0, COLD), False, sent.append)
    assert status == "completed"
    kinds = [m[2] for m in sent if m[0] == "event"]
    assert kinds[:3] == ["conditioning", "conditioned", "start"]
    rows = np.array([row for m in sent if m[0] == "frames" for row in m[1]])
    assert rows.shape[1] == len(TRACE_COLUMNS)
    env = {name: rows[:, TRACE_COLUMNS.index(name)] for name in ENVIRONMENT_CHANNELS}
    assert np.all(np.abs(env["chamber_temperature"] + 10.0) <= 1.0)
    assert np.all(env["chamber_temperature_setpoint"] == -10.0)
    assert np.all(env["chamber_state"] == CHAMBER_STATE_CODES["running"])


def test_a_run_without_a_chamber_records_nan_channels() -> None:
    sent = []
    assert run_test(short(0.5), False, sent.append)[0] == "completed"
    rows = np.array([row for m in sent if m[0] == "frames" for row in m[1]])
    for name in ENVIRONMENT_CHANNELS:
        assert np.isnan(rows[:, TRACE_COLUMNS.index(name)]).all()
    assert np.isfinite(rows[:, TRACE_COLUMNS.index("speed_l")]).all()


def test_set_point_segments_reach_the_chamber_during_the_run() -> None:
    environment = {"segments": [{"start": 0.0, "temperature_c": 30.0, "humidity_pct": 50.0},
                                {"start": 4.0, "temperature_c": 35.0, "humidity_pct": 60.0,
                                 "salt_spray": True}]}
    profile = short(6.0, environment)
    result, session = run_with_session(profile, lambda t, plc: None)
    trace = result.trace
    setpoint = trace["chamber_temperature_setpoint"]
    early, late = trace["time"] < 3.9, trace["time"] > 5.1
    assert np.all(setpoint[early] == 30.0) and np.all(setpoint[late] == 35.0)
    assert np.all(trace["chamber_humidity_setpoint"][late] == 60.0)
    assert session.plc.model.setpoints.salt_spray
    # heating from 23 °C at up to 3 K/min: ≈ 0.3 K in 6 s
    assert 23.0 < trace["chamber_temperature"][-1] < 23.0 + 3.0 / 60.0 * 6.0 + 1e-6


# --- interlocks -------------------------------------------------------------------------------


def run_with_session(profile, act):
    """``profile`` on the emulated bench with a virtual-time chamber session; ``act(t, plc)``
    at every upper step (to inject faults)."""
    session = ChamberSession.virtual(profile.environment)
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    try:
        session.check_ready()
        session.condition(None, no_events)
        session.start_run()
        result = run_loop(profile, bench, clock, stop_request=session.stop_reason,
                          environment=session.channels, progress=lambda t: act(t, session.plc))
    finally:
        session.close()
    result.bench = bench
    return result, session


def fault_at(t0, fault):
    def act(t, plc):
        if t >= t0:
            fault(plc)

    return act


def test_an_alarm_mid_run_stops_the_bench_and_aborts_naming_the_alarm() -> None:
    result, _ = run_with_session(short(6.0), fault_at(2.0, lambda p: p.inject_alarm("door_open")))
    assert result.status == "aborted" and result.bench.stopped
    abort = [e for e in result.events if e.kind == "abort"]
    assert abort and "chamber alarm: door_open" in abort[0].message
    assert 2.0 <= abort[0].time <= 3.1  # within one chamber poll (1 s)
    assert result.trace["time"][-1] < 3.1


def test_a_lost_heartbeat_mid_run_stops_the_bench_and_aborts() -> None:
    result, _ = run_with_session(short(12.0), fault_at(2.0, lambda p: p.stop_heartbeat()))
    assert result.status == "aborted" and result.bench.stopped
    abort = [e for e in result.events if e.kind == "abort"][0]
    assert "heartbeat lost" in abort.message
    assert 2.0 + 5.0 <= abort.time <= 2.0 + 5.0 + 1.1  # the client's 5 s, one poll late at most


def test_modbus_exceptions_mid_run_end_the_run_failed_with_the_reason() -> None:
    result, _ = run_with_session(short(6.0), fault_at(2.0, lambda p: p.answer_with_exception(4)))
    assert result.status == "failed" and result.bench.stopped
    fault = [e for e in result.events if e.kind == "fault"][0]
    assert "Modbus exception 4" in fault.message and fault.message.startswith("fault: chamber")
    assert not math.isnan(result.trace["chamber_temperature"][-1])  # the data so far is kept


# --- a bench's own chamber (real time, the PLC on its wall clock) -----------------------------


@pytest.fixture
def plc():
    server = EmulatedChamberPlc("127.0.0.1", 0).start()
    yield server
    server.stop()


def bench_with(plc) -> BenchSpec:
    return BenchSpec("emulated", {"chamber": {"host": "127.0.0.1", "port": plc.port}})


def test_a_run_cannot_start_while_its_chamber_reports_an_alarm(plc) -> None:
    plc.inject_alarm("over_temperature")
    sent = []
    status, _ = run_test(short(0.2), True, sent.append, bench=bench_with(plc))
    assert status == "failed"
    assert not [m for m in sent if m[0] == "frames"]  # the bench never moved
    faults = [m[3] for m in sent if m[0] == "event" and m[2] == "fault"]
    assert faults == ["cannot start: chamber alarm: over_temperature (state alarm)"]


def test_runs_reconnect_to_a_plc_that_restarted_between_them(plc) -> None:
    bench, port = bench_with(plc), plc.port
    sent = []
    assert run_test(short(0.3), True, sent.append, bench=bench)[0] == "completed"
    plc.stop()
    sent.clear()
    assert run_test(short(0.3), True, sent.append, bench=bench)[0] == "failed"  # PLC down
    assert any("chamber not ready" in m[3] for m in sent if m[0] == "event")
    again = EmulatedChamberPlc("127.0.0.1", port).start()
    try:
        sent.clear()
        assert run_test(short(1.5), True, sent.append, bench=bench)[0] == "completed"
    finally:
        again.stop()
    rows = np.array([row for m in sent if m[0] == "frames" for row in m[1]])
    temperature = rows[:, TRACE_COLUMNS.index("chamber_temperature")]
    assert np.nanmax(np.abs(temperature - 23.0)) < 0.5  # ambient, read over Modbus TCP


def test_a_real_time_environment_run_needs_a_chamber() -> None:
    sent = []
    assert run_test(short(0.2, COLD), True, sent.append)[0] == "failed"
    assert any("names no chamber" in m[3] for m in sent if m[0] == "event")


def test_the_run_record_names_the_chamber_and_its_map_hash(plc) -> None:
    config = {"chamber": {"host": "127.0.0.1", "port": plc.port}}
    default = load_register_map()
    real = chamber_record(config, {"name": "x"}, True)
    assert real == {"host": "127.0.0.1", "port": plc.port, "unit": 1, "map": default.source,
                    "map_sha256": default.sha256, "emulated": False}
    virtual = chamber_record({}, preset("cold-start").to_dict(), False)
    assert virtual["emulated"] and virtual["map_sha256"] == default.sha256
    assert chamber_record({}, preset("straight").to_dict(), True) is None
    assert chamber_config(config["chamber"]).describe()["map_sha256"] == default.sha256


# --- the server's emulated chamber (TRACKBENCH_CHAMBER) --------------------------------------


def test_trackbench_chamber_names_the_default_benchs_chamber() -> None:
    from app.settings import load_settings

    assert default_chamber(None) is None
    assert default_chamber("emulate") == {"host": "127.0.0.1", "port": 5020}
    assert default_chamber("plc.lab:502") == {"host": "plc.lab", "port": 502}
    assert load_settings({"TRACKBENCH_CHAMBER": "emulate:5021"}).chamber == "emulate:5021"
    with pytest.raises(ValueError, match="TRACKBENCH_CHAMBER"):
        load_settings({"TRACKBENCH_CHAMBER": "emulate:99999"})
    with pytest.raises(ValueError, match="TRACKBENCH_CHAMBER: expected HOST:PORT"):
        load_settings({"TRACKBENCH_CHAMBER": "plc.lab"})


def test_the_emulated_plc_process_answers_modbus_until_stopped() -> None:
    import socket
    import time

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = start_emulator(f"emulate:{port}")
    config = chamber_config(default_chamber(f"emulate:{port}"))
    try:
        for _ in range(100):  # the process imports pymodbus first
            try:
                reading = check_connection(config)
                break
            except ChamberError:
                time.sleep(0.2)
        assert reading.state == "stopped" and abs(reading.temperature_c - 23.0) < 0.5
    finally:
        stop_emulator(process)
    assert process.poll() is not None
    with pytest.raises(ChamberError, match="cannot connect"):
        check_connection(config)

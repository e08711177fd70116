"""A CAN run's bus traffic recorded (drivers/can/bus_log.py) and decoded back with cantools."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import can
import cantools
import pytest

from app.storage import CanLogChunk, make_sessionmaker, session_scope
from core.loop import run_loop
from core.realtime_clock import RealTimeClock
from drivers.can import CanBenchConfig
from drivers.can import protocol as p
from drivers.can.bus_log import BusLog
from drivers.can.rehearsal import can_bench_for
from tests.test_api import Api, api, api_database  # noqa: F401 - the API fixture
from tests.test_registry import PROFILE

pytestmark = pytest.mark.integration

CONFIG = CanBenchConfig(interface="virtual", channel="", heartbeat_timeout=0.5,
                        feedback_timeout=0.2)


def decoded(path: Path, db: cantools.database.can.Database, frame: str) -> list[dict]:
    frame_id = db.get_message_by_name(frame).frame_id
    return [db.decode_message(frame_id, m.data, decode_choices=False)
            for m in can.LogReader(str(path))
            if m.arbitration_id == frame_id and not m.is_error_frame]


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_run_is_recorded_and_decodes_with_the_dbc(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    clock = RealTimeClock(PROFILE.control.lower_period, realtime=False)
    with can_bench_for(PROFILE, clock, CONFIG, activate=False, sync_timeout=None) as (bench, _):
        log = bench.record_bus(path)
        bench.activate()
        with clock.run(reset_time=True):
            result = run_loop(PROFILE, bench, clock)
        last = bench.read()
        syncs = bench.syncs_sent
    assert result.status == "completed"
    frames = list(can.LogReader(str(path)))
    assert len(frames) == log.frames
    sent = Counter(m.arbitration_id for m in frames if not m.is_rx)
    received = Counter(m.arbitration_id for m in frames if m.is_rx)
    # what the bench sent: a SYNC and both RPDO1s every cycle, SDO requests, NMT
    assert sent[p.SYNC_COB_ID] == syncs
    assert sent[0x201] == sent[0x202] == syncs
    assert sent[0x601] > 10 and sent[0x000] >= 2
    # what came back: TPDO1s, SDO answers, heartbeats and the sensor frames
    assert received[0x181] > 0 and received[0x581] == sent[0x601] and received[0x701] > 0
    db = cantools.database.load_file(str(p.DEFAULT_DBC))
    left = decoded(path, db, "SprocketLeft")
    assert abs(len(left) - syncs) <= 2  # one a SYNC (the last may be after the bench left)
    counters = [frame["Counter"] for frame in left]
    assert all((b - a) % 256 == 1 for a, b in zip(counters, counters[1:], strict=False))
    # the last speed the loop read is in the log: the log is what the bench saw
    assert any(frame["Speed"] == pytest.approx(last.sprocket_speed.left) for frame in left[-3:])
    assert all(frame["Valid"] == 1 for frame in left)


def test_only_blf_or_asc(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"CAN log .*x.csv: must end in .blf or .asc"):
        BusLog(tmp_path / "x.csv")


def test_any_channel_name_is_logged(tmp_path: Path) -> None:
    """A virtual channel's name may end in digits that are no BLF channel number."""
    log = BusLog(tmp_path / "x.blf")
    log.on_message_received(can.Message(arbitration_id=0x110, data=b"\x01" * 6,
                                        channel="trackbench-9f3c1d782345", is_extended_id=False))
    log.sent(0x080, b"")
    log.stop()
    assert [(m.arbitration_id, m.is_rx) for m in can.LogReader(str(tmp_path / "x.blf"))] == [
        (0x110, True), (0x080, False)]


def test_the_api_serves_a_runs_can_log(api: Api, tmp_path: Path) -> None:  # noqa: F811
    run_id = api.ok("POST", "/api/runs", "operator", json={"preset": "straight",
                                                             "hold": True})["id"]
    api.refused("GET", f"/api/runs/{run_id}/canlog", 404, f"CAN log of run {run_id} not found",
                role="viewer")
    api.refused("GET", "/api/runs/999999/canlog", 404, "run 999999 not found", role="viewer")
    log = BusLog(tmp_path / "x.blf")
    for counter in range(300):
        log.sent(0x110, bytes([counter % 256] * 6))
    log.stop()
    blf = (tmp_path / "x.blf").read_bytes()
    with session_scope(make_sessionmaker(api.engine)) as session:  # as the worker sends it
        session.add_all([CanLogChunk(run_id=run_id, seq=1, data=blf[100:]),
                         CanLogChunk(run_id=run_id, seq=0, data=blf[:100])])
    answer = api.call("GET", f"/api/runs/{run_id}/canlog", "viewer")
    assert answer.status_code == 200
    assert answer.headers["content-disposition"] == f'attachment; filename="run-{run_id}.blf"'
    assert answer.content == blf
    (tmp_path / "down.blf").write_bytes(answer.content)
    assert [m.data[0] for m in can.LogReader(str(tmp_path / "down.blf"))] == [
        c % 256 for c in range(300)]

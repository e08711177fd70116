"""The scheduler with a real worker subprocess: runs in queue order with traces, metrics and live
frames; held runs; abort of a queued and a running run; the e-stop latch; a worker killed
mid-run; a server killed mid-run and the next one marking the run interrupted.

On SQLite and on PostgreSQL: every test that stores through the scheduler (queue order, traces,
metrics and verdicts, the chamber record, events of aborts and stops, the e-stop latch and the
pause across restarts, the data an interrupted or failed run keeps). On SQLite only
(``sqlite_only``): the tests of the worker link's handshake and message checks, which read and
write nothing the backend could change, and the emulated CAN bench's real-time run over the
virtual bus, whose subject is the bus (its log's storage on PostgreSQL is test_can_bus_log's
API test); each of those would only add time on PostgreSQL.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from sqlalchemy import Engine, select

from app import protocol
from app.protocol import Heartbeat, Hello, Reject, Started, Welcome
from app.scheduler import TRACE_CHANNELS, BenchBusy, Scheduler
from app.storage import (
    BenchRow,
    CanLogChunk,
    EventKind,
    EventRow,
    Run,
    RunState,
    create_profile,
    create_user,
    make_engine,
    make_sessionmaker,
    read_full_trace,
    session_scope,
    trace_info,
)
from app.storage.engine import REPO_ROOT
from app.worker import main as worker_main
from core.loop import TRACE_COLUMNS
from core.profiles import TestProfile, preset
from drivers.can.protocol import DEFAULT_DBC
from tests.conftest import BACKENDS, Databases
from tests.helpers import eventually

pytestmark = pytest.mark.integration

BENCH = "emulated"
TIMEOUT = 60.0  # s: generous, for a loaded machine; nothing is timed


def short(duration: float) -> TestProfile:
    return preset("straight").replace(
        name=f"straight-{duration:g}s", duration=duration,
        segments=[{"start": 0.0, "end": duration, "speed": 5.0}], stable_phase=None,
    )  # fmt: skip


def add_runs(engine: Engine, *specs: tuple[TestProfile, bool, dict]) -> list[int]:
    """Store queued runs on the emulated bench: (profile, realtime, parameters) each."""
    sessions = make_sessionmaker(engine)
    with session_scope(sessions) as session:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == BENCH))
        runs = []
        for profile, realtime, parameters in specs:
            name = f"{profile.name}-{time.monotonic_ns()}"
            version = create_profile(session, name, profile)
            runs.append(Run(profile_version=version, bench=bench, realtime=realtime,
                            parameters=parameters))
        session.add_all(runs)
        session.flush()
        return [run.id for run in runs]


def get_run(engine: Engine, run_id: int) -> Run:
    with make_sessionmaker(engine)() as session:
        run = session.get(Run, run_id)
        _ = run.events, [e.user for e in run.events]  # loaded while the session is open
        _ = run.bench, run.profile_version
        return run


def wait_samples(engine: Engine, run_id: int, n: int) -> None:
    """Until at least n samples of the run are stored (flushed)."""

    def stored() -> bool:
        try:
            return trace_info(engine, run_id).n_samples >= n
        except ValueError:  # no trace yet
            return False

    eventually(stored, TIMEOUT, message=f"run {run_id}: {n} samples stored")


@pytest.fixture(scope="module", params=BACKENDS)
def scheduler_database(request: pytest.FixtureRequest, databases: Databases) -> Iterator[str]:
    """One fresh migrated database per backend for this module's scheduler."""
    with databases.new(request.param) as url:
        yield url


# tests of what no backend changes (see the docstring): on the SQLite scheduler only
sqlite_only = pytest.mark.parametrize("scheduler_database", ["sqlite"], indirect=True)


@pytest.fixture(scope="module")
def engine(scheduler_database: str) -> Iterator[Engine]:
    engine = make_engine(scheduler_database)
    with session_scope(make_sessionmaker(engine)) as session:
        create_user(session, "alice", "operator", "alice-password")
    yield engine
    engine.dispose()


@pytest.fixture(scope="module")
def scheduler(engine: Engine) -> Iterator[Scheduler]:
    scheduler = Scheduler(engine)
    scheduler.start()
    assert scheduler.wait_ready(BENCH, TIMEOUT)
    yield scheduler
    scheduler.stop()


@pytest.fixture
def ready(scheduler: Scheduler) -> Scheduler:
    """The module's scheduler, its bench idle with a worker (a test may have killed it)."""
    assert scheduler.wait_ready(BENCH, TIMEOUT)
    assert scheduler.bench_status(BENCH)["state"] == "idle"
    return scheduler


def collect_live(scheduler: Scheduler, run_id: int) -> tuple[threading.Thread, list[dict]]:
    """Subscribe before the run starts and gather everything in a thread of its own."""
    sub = scheduler.hub.subscribe(run_id, max_queue=100_000)
    messages: list[dict] = []

    async def consume() -> None:
        async for message in sub:
            messages.append(message)

    thread = threading.Thread(target=asyncio.run, args=(consume(),))
    thread.start()
    return thread, messages


def test_runs_complete_in_queue_order_with_traces_metrics_and_live_frames(
    ready: Scheduler, engine: Engine
) -> None:
    ids = add_runs(engine, (short(1.5), False, {}), (short(1.0), True, {}),
                   (short(0.5), False, {}))
    thread, live = collect_live(ready, ids[0])
    for run_id in ids:
        ready.queue(run_id)
    states = [ready.wait_for(run_id, TIMEOUT) for run_id in ids]
    assert states == [RunState.COMPLETED] * 3

    runs = [get_run(engine, run_id) for run_id in ids]
    for earlier, later in zip(runs, runs[1:], strict=False):
        assert earlier.finished_at <= later.started_at
    for run, duration in zip(runs, (1.5, 1.0, 0.5), strict=True):
        info = trace_info(engine, run.id)
        assert info.complete and info.n_samples == round(duration * 1000)
        assert info.channels == TRACE_CHANNELS
        assert run.metrics["samples"] == info.n_samples
        assert run.metrics["status"] == "completed" and run.passed is run.metrics["passed"]
        assert run.metrics["wall_time_s"] > 0 and "sync_deviation_max" in run.metrics
        assert run.verdict == run.metrics["verdict"] in ("pass", "fail", "not judged")
        record = run.record  # taken at the start: the worker's process, the exact spec
        assert record["worker"]["pid"] not in (None, os.getpid())
        assert record["bench"]["name"] == run.bench.name and record["clock"] == (
            "real time" if run.realtime else "virtual")
        assert record["profile"]["spec_sha256"] == run.profile_version.spec_hash
        kinds = [(e.kind, e.message) for e in run.events]
        assert kinds[0][0] is EventKind.STATE and kinds[-1] == (EventKind.STATE,
                                                                "running → completed")
    trace = read_full_trace(engine, ids[0])
    assert np.allclose(trace.time, np.arange(1500) / 1000)
    assert runs[1].metrics["cycles"] == 1000  # the real-time run's lateness statistics
    assert runs[1].metrics["lateness_p99"] >= 0 and "lateness_p99" not in runs[0].metrics

    # live: the first run's frames, all of them, then its end
    thread.join(TIMEOUT)
    frames = [m for m in live if m["type"] == "frame"]
    assert np.allclose(np.concatenate([f["time"] for f in frames]), trace.time)
    assert np.allclose(np.concatenate([f["channels"]["speed_l"] for f in frames]),
                       trace.channels["speed_l"], rtol=1e-6)
    # "queued" comes from queue(), unless the bench's own once-a-second look for queued runs
    # took the run between add_runs and queue(); never after "running" (the slot's lock)
    live_states = [m["state"] for m in live if m["type"] == "state"]
    assert live_states in (["queued", "running", "completed"], ["running", "completed"]), \
        live_states
    assert live[-1]["type"] == "end" and live[-1]["state"] == "completed"


def conditioned(duration: float, timeout: float = 3600.0) -> TestProfile:
    """A short run after conditioning an emulated chamber to −10 °C (virtual time)."""
    return short(duration).replace(name=f"cold-{timeout:g}", environment={"conditioning": {
        "temperature_c": -10.0, "hold_time": 300.0, "timeout": timeout}})


def test_a_run_waits_conditioning_then_runs_with_the_chamber_recorded(
    ready: Scheduler, engine: Engine
) -> None:
    done, timed_out = add_runs(engine, (conditioned(0.5), False, {}),
                               (conditioned(0.5, 600.0), False, {}))
    thread, live = collect_live(ready, done)
    ready.queue(done)
    assert ready.wait_for(done, TIMEOUT) is RunState.COMPLETED
    thread.join(TIMEOUT)
    states = [m["state"] for m in live if m["type"] == "state"]
    assert states[-3:] == ["conditioning", "running", "completed"], states
    run = get_run(engine, done)
    moves = [e.message for e in run.events if e.kind is EventKind.STATE]
    assert moves[0].startswith("queued → conditioning") and "conditioning → running" in moves
    assert run.record["chamber"]["emulated"] is True
    trace = read_full_trace(engine, done)
    assert np.all(np.abs(trace.channels["chamber_temperature"] + 10.0) <= 1.0)
    assert run.metrics["status"] == "completed"
    chamber = ready.bench_status(BENCH)["chamber"]  # the run's last reading, kept after it
    assert chamber["run_id"] == done and chamber["state"] == "running"
    assert abs(chamber["temperature_c"] + 10.0) <= 1.0 and chamber["alarms"] == []
    assert chamber["setpoints"]["temperature_c"] == -10.0
    assert chamber["temperature_c"] == trace.channels["chamber_temperature"][-1]

    ready.queue(timed_out)
    assert ready.wait_for(timed_out, TIMEOUT) is RunState.FAILED
    run = get_run(engine, timed_out)
    assert any("conditioning timed out after 600 s" in e.message for e in run.events)
    last = [e for e in run.events if e.kind is EventKind.STATE][-1]
    assert last.data == {"from": "conditioning", "to": "failed"}
    assert last.message.startswith("conditioning timed out after 600 s")


def test_a_held_run_waits_for_start_and_start_checks_the_run_and_the_bench(
    ready: Scheduler, engine: Engine
) -> None:
    held, other = add_runs(engine, (short(0.5), False, {"hold": True}), (short(0.5), False, {}))
    ready.queue(held)
    ready.queue(other)
    assert ready.wait_for(other, TIMEOUT) is RunState.COMPLETED
    assert get_run(engine, held).state is RunState.QUEUED  # queued first, but held
    with pytest.raises(ValueError, match="not queued"):
        ready.start_run(other)
    with pytest.raises(KeyError):
        ready.start_run(10**9)
    ready.start_run(held, "alice")
    assert ready.wait_for(held, TIMEOUT) is RunState.COMPLETED
    assert "started by alice" in get_run(engine, held).events[0].message


def test_abort_of_a_queued_and_of_a_running_run(ready: Scheduler, engine: Engine) -> None:
    running, queued = add_runs(engine, (short(30.0), True, {}), (short(0.5), False, {}))
    ready.queue(running)
    ready.queue(queued)
    wait_samples(engine, running, 1000)
    with pytest.raises(BenchBusy, match=f"running run {running}"):
        ready.start_run(queued)

    ready.abort(queued, "alice")
    assert get_run(engine, queued).state is RunState.ABORTED  # at once
    with pytest.raises(ValueError):
        trace_info(engine, queued)  # it never ran: no trace
    ready.abort(running, "alice")
    assert ready.wait_for(running, TIMEOUT) is RunState.ABORTED

    run = get_run(engine, running)
    actions = [e for e in run.events if e.kind is EventKind.OPERATOR_ACTION]
    assert len(actions) == 1 and "alice" in actions[0].message
    assert actions[0].user.name == "alice" and actions[0].run_time > 0
    assert run.message == actions[0].message and run.passed is False
    info = trace_info(engine, running)
    assert 1000 <= info.n_samples < 30_000 and run.metrics["samples"] == info.n_samples
    with pytest.raises(ValueError, match="already aborted"):
        ready.abort(running, "alice")


def stop_notes(engine: Engine, run_id: int | None = None) -> list[EventRow]:
    """The events that say which path stopped a bench (of one run, or of every run)."""
    with make_sessionmaker(engine)() as session:
        events = session.scalars(select(EventRow).order_by(EventRow.id)).all()
    return [e for e in events if (e.data or {}).get("stop_path")
            and (run_id is None or e.run_id == run_id)]


def profile_name(engine: Engine, run_id: int) -> str:
    with make_sessionmaker(engine)() as session:
        return session.get(Run, run_id).profile_version.profile.name


def test_estop_latches_the_bench_until_reset_and_resume(ready: Scheduler,
                                                        engine: Engine) -> None:
    running, waiting = add_runs(engine, (short(30.0), True, {}), (short(0.5), False, {}))
    ready.queue(running)
    wait_samples(engine, running, 1)
    ready.estop(BENCH, "alice")
    assert ready.wait_for(running, TIMEOUT) is RunState.ABORTED
    assert "estop" in get_run(engine, running).message
    # the worker stopped the bench from its reader thread and said so
    eventually(lambda: stop_notes(engine, running), TIMEOUT, message="the stop's event")
    (note,) = stop_notes(engine, running)
    assert note.data["stop_path"] == "worker" and note.kind is EventKind.INFO
    assert "emulated bench: torque commands blocked" in note.data["detail"]
    assert note.message.startswith("e-stop by alice: bench stopped by its worker")

    ready.queue(waiting)
    status = ready.bench_status(BENCH)
    assert status["state"] == "estopped" and status["worker_alive"]
    with pytest.raises(BenchBusy, match="e-stopped"):
        ready.start_run(waiting)
    assert ready.wait_for(waiting, 1.5) is None  # the latch holds it back

    # a reset never starts motion: the queue stays paused, naming the run that would start
    ready.reset(BENCH, "alice")
    status = ready.bench_status(BENCH)
    assert status["state"] == "idle" and status["paused"]
    assert status["next_run"] == {"id": waiting, "profile": profile_name(engine, waiting)}
    with pytest.raises(BenchBusy, match="paused; resume it first"):
        ready.start_run(waiting)
    assert ready.wait_for(waiting, 1.5) is None
    assert get_run(engine, waiting).state is RunState.QUEUED
    ready.resume(BENCH, "alice")
    assert ready.wait_for(waiting, TIMEOUT) is RunState.COMPLETED
    assert not ready.bench_status(BENCH)["paused"] and ready.bench_status(BENCH)["next_run"] \
        is None
    with make_sessionmaker(engine)() as session:
        bench_events = session.scalars(
            select(EventRow.message).where(EventRow.run_id.is_(None),
                                           EventRow.bench_id.is_not(None))
        ).all()
    assert bench_events[-3:] == ["e-stop by alice", "e-stop reset by alice; the queue stays "
                                 "paused until an operator resumes it", "queue resumed by alice"]
    with pytest.raises(KeyError):
        ready.estop("no-such-bench", "alice")


def bench_latch(engine: Engine) -> tuple[str | None, datetime | None]:
    """The e-stop latch stored in the bench's row."""
    with make_sessionmaker(engine)() as session:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == BENCH))
        return bench.estop_reason, bench.estopped_at


def bench_paused(engine: Engine) -> bool:
    with make_sessionmaker(engine)() as session:
        return session.scalar(select(BenchRow.paused).where(BenchRow.name == BENCH))


def test_the_estop_latch_and_the_pause_survive_a_server_restart(
    database_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    engine = make_engine(database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        session.add(BenchRow(name=BENCH))
        create_user(session, "alice", "operator", "alice-password")
    first = Scheduler(engine, spawn_local_workers=False)
    first.start()
    try:
        first.estop(BENCH, "alice")
        latched = first.bench_status(BENCH)
    finally:
        first.stop()
    assert latched["estop_reason"] == "e-stopped by alice"
    reason, at = bench_latch(engine)
    assert reason == latched["estop_reason"] and at.isoformat() == latched["estopped_at"]

    # A new server, with a worker: only the restored latch holds the queued run back.
    (run_id,) = add_runs(engine, (short(0.5), False, {}))
    second = Scheduler(engine)
    with caplog.at_level(logging.WARNING, logger="app.scheduler"):
        second.start()
    try:
        assert f"bench {BENCH}: still latched (e-stopped by alice" in caplog.text
        assert second.wait_ready(BENCH, TIMEOUT)
        status = second.bench_status(BENCH)
        assert status["state"] == "estopped" and status["worker_alive"]
        assert (status["estop_reason"], status["estopped_at"]) == (
            latched["estop_reason"], latched["estopped_at"])
        with pytest.raises(BenchBusy, match="e-stopped by alice; reset it first"):
            second.start_run(run_id)
        second.queue(run_id)
        assert second.wait_for(run_id, 1.5) is None  # the latch holds it back
        second.reset(BENCH, "alice")
        assert bench_latch(engine) == (None, None)
        assert second.bench_status(BENCH)["paused"]
    finally:
        second.stop()

    # the pause survives a restart too: only a resume starts the queue
    assert bench_paused(engine)
    fourth = Scheduler(engine)
    fourth.start()
    try:
        assert fourth.wait_ready(BENCH, TIMEOUT)
        assert fourth.bench_status(BENCH)["paused"]
        assert fourth.wait_for(run_id, 1.5) is None
        fourth.resume(BENCH, "alice")
        assert fourth.wait_for(run_id, TIMEOUT) is RunState.COMPLETED
        assert not bench_paused(engine)
    finally:
        fourth.stop()

    third = Scheduler(engine, spawn_local_workers=False)
    third.start()
    try:
        status = third.bench_status(BENCH)
        assert status["state"] == "offline" and not status["estopped"]
        assert status["estop_reason"] is status["estopped_at"] is None
    finally:
        third.stop()
    with make_sessionmaker(engine)() as session:
        actions = session.scalars(select(EventRow.message).where(
            EventRow.kind == EventKind.OPERATOR_ACTION, EventRow.run_id.is_(None))).all()
    assert actions == ["e-stop by alice", "e-stop reset by alice; the queue stays paused until "
                       "an operator resumes it", "queue resumed by alice"]
    engine.dispose()


def test_a_worker_killed_mid_run_fails_the_run_with_its_data_and_is_respawned(
    ready: Scheduler, engine: Engine
) -> None:
    victim, after = add_runs(engine, (short(30.0), True, {}), (short(0.5), False, {}))
    ready.queue(victim)
    wait_samples(engine, victim, 1000)
    pid = ready.worker_pid(BENCH)
    os.kill(pid, signal.SIGKILL)
    assert ready.wait_for(victim, TIMEOUT) is RunState.FAILED

    run = get_run(engine, victim)
    faults = [e.message for e in run.events if e.kind is EventKind.FAULT]
    assert any("worker lost" in m and "-9" in m for m in faults)
    assert "worker lost" in run.message and run.metrics["samples"] >= 1000
    assert trace_info(engine, victim).n_samples >= 1000

    assert ready.wait_ready(BENCH, TIMEOUT)
    assert ready.worker_pid(BENCH) not in (None, pid)
    ready.queue(after)
    assert ready.wait_for(after, TIMEOUT) is RunState.COMPLETED


SERVER = textwrap.dedent("""
    import sys, time
    from app.scheduler import Scheduler
    from app.storage import make_engine
    scheduler = Scheduler(make_engine(sys.argv[1]))
    scheduler.start()
    scheduler.wait_ready("emulated", 60)
    scheduler.queue(int(sys.argv[2]))
    print(scheduler.worker_pid("emulated"), flush=True)
    time.sleep(600)
""")


def test_a_server_killed_mid_run_leaves_the_run_interrupted_with_its_data(
    database_url: str,
) -> None:
    engine = make_engine(database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        session.add(BenchRow(name=BENCH))
    (run_id,) = add_runs(engine, (short(30.0), True, {}))
    server = subprocess.Popen([sys.executable, "-c", SERVER, database_url, str(run_id)],
                              cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True)
    try:
        worker_pid = int(server.stdout.readline())
        wait_samples(engine, run_id, 1000)
        server.send_signal(signal.SIGKILL)
        server.wait(TIMEOUT)
    finally:
        server.kill()
        server.stdout.close()
    assert get_run(engine, run_id).state is RunState.RUNNING  # nobody was left to say otherwise

    kept = trace_info(engine, run_id).n_samples
    scheduler = Scheduler(engine, spawn_local_workers=False)
    scheduler.start()
    try:
        run = get_run(engine, run_id)
        assert run.state is RunState.INTERRUPTED and f"{kept} samples kept" in run.message
        assert trace_info(engine, run_id).n_samples == kept >= 1000
        assert scheduler.bench_status(BENCH)["state"] == "offline"
    finally:
        scheduler.stop()
    # the orphaned worker noticed the server was gone and exited
    eventually(lambda: not _alive(worker_pid), TIMEOUT, message=f"worker {worker_pid} exited")
    engine.dispose()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie has exited
        return stat.read().split(") ")[-1][0] != "Z"


@sqlite_only
def test_workers_need_the_key_and_a_known_bench(ready: Scheduler) -> None:
    with pytest.raises(AuthenticationError):
        Client(ready.address, authkey=b"not the key")
    assert worker_main("no-such-bench", ready.address, ready.authkey) == 2  # rejected
    assert worker_main(BENCH, ready.address, ready.authkey) == 2  # it has a worker already
    assert ready.bench_status(BENCH)["state"] == "idle"


@sqlite_only
def test_a_worker_recording_other_channels_is_rejected(ready: Scheduler) -> None:
    conn = Client(ready.address, authkey=ready.authkey)
    protocol.send(conn, Hello(BENCH, ("time", "speed_r", "speed_l")))
    reply = protocol.receive(conn, (Welcome, Reject))
    conn.close()
    assert isinstance(reply, Reject) and "other channels" in reply.reason


@sqlite_only
def test_a_malformed_hello_is_rejected_and_a_bad_message_does_not_end_the_reader(
    ready: Scheduler, engine: Engine, caplog: pytest.LogCaptureFixture
) -> None:
    conn = Client(ready.address, authkey=ready.authkey)
    conn.send(("hello", BENCH, {}))  # the tuples of an older version
    reply = protocol.receive(conn, (Welcome, Reject))
    conn.close()
    assert isinstance(reply, Reject) and "expected a Hello" in reply.reason

    # A worker of its own that sends garbage, then a message of the wrong kind, then runs.
    with session_scope(make_sessionmaker(engine)) as session:
        session.add(BenchRow(name="remote", kind="can", config={}))
    conn = Client(ready.address, authkey=ready.authkey)
    protocol.send(conn, Hello("remote", TRACE_COLUMNS))
    assert isinstance(protocol.receive(conn, (Welcome, Reject)), Welcome)
    with caplog.at_level(logging.WARNING, logger="app.scheduler"):
        conn.send_bytes(b"not a pickle")
        conn.send(Welcome("remote"))  # a server's message, not a worker's
        conn.send(Started("one", None))  # a field of the wrong type
        protocol.send(conn, Heartbeat())
        deadline = time.monotonic() + TIMEOUT
        while caplog.text.count("bench remote: ignoring a worker message") < 3:
            assert time.monotonic() < deadline, caplog.text
            time.sleep(0.02)
    assert "undecodable message" in caplog.text
    assert "unexpected message Welcome(" in caplog.text
    assert "Started.run_id: expected int, got 'one'" in caplog.text
    assert ready.bench_status("remote")["worker_alive"]  # the reader goes on
    conn.close()
    deadline = time.monotonic() + TIMEOUT
    while ready.bench_status("remote")["worker_alive"]:
        assert time.monotonic() < deadline
        time.sleep(0.02)


@sqlite_only
def test_an_emulated_can_bench_runs_its_test_over_the_virtual_can_bus(
    ready: Scheduler, engine: Engine, tmp_path: Path
) -> None:
    with session_scope(make_sessionmaker(engine)) as session:
        session.add(BenchRow(name="can-demo", kind="emulated-can", config={"bitrate": 1_000_000}))
    ready.refresh_benches()
    assert ready.wait_ready("can-demo", TIMEOUT)
    profile = short(1.5).replace(initial_speed=5.0, control={"lower_rate_hz": 500.0})
    with session_scope(make_sessionmaker(engine)) as session:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == "can-demo"))
        run = Run(profile_version=create_profile(session, "over-can", profile), bench=bench,
                  realtime=True, parameters={})
        session.add(run)
        session.flush()
        run_id = run.id
    ready.queue(run_id)
    assert ready.wait_for(run_id, TIMEOUT) == RunState.COMPLETED
    run = get_run(engine, run_id)
    assert run.metrics["can_bus_load"] > 0  # the run went over the (virtual) CAN bus
    trace = read_full_trace(engine, run_id, ["speed_l"])
    assert trace.time.size == 750  # 1.5 s at 500 Hz
    assert np.abs(trace.channels["speed_l"] - 5.0 / 0.286).max() < 0.5
    # its bus log came with it: the same speeds, decoded with the bench's DBC
    with session_scope(make_sessionmaker(engine)) as session:
        pieces = session.scalars(select(CanLogChunk.data).where(CanLogChunk.run_id == run_id)
                                 .order_by(CanLogChunk.seq)).all()
    log = tmp_path / "run.blf"
    log.write_bytes(b"".join(pieces))
    db = cantools.database.load_file(str(DEFAULT_DBC))
    speeds = np.array([db.decode_message(0x110, m.data)["Speed"]
                       for m in can.LogReader(str(log)) if m.arbitration_id == 0x110])
    assert speeds.size >= 750  # one a SYNC: the run's and the bring-up's
    logged = set(np.round(speeds, 3))
    assert np.mean([round(float(v), 3) in logged for v in trace.channels["speed_l"]]) > 0.99

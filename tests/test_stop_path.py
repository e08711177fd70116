"""The stop path that does not depend on the loop (issue 12): Bench.halt() from another thread
(emulated and CAN), the server's own CAN safe state, the worker's reader stopping the bench and
confirming it, the supervisor killing a worker that does not confirm (a real worker subprocess
stopped with SIGSTOP), the worker memory cap and an abort that meets the end of its run."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from multiprocessing import Pipe
from pathlib import Path

import pytest
from sqlalchemy import Engine, select

from app.protocol import Abort, EStop, Stopped
from app.scheduler import Scheduler
from app.scheduler.slot import StopNote, StopWatch
from app.scheduler.supervisor import KILL_WAIT
from app.storage import (
    BenchRow,
    EventKind,
    EventRow,
    Run,
    RunState,
    create_user,
    make_engine,
    make_sessionmaker,
    session_scope,
    trace_info,
    upgrade,
)
from app.worker import _Worker
from core.bench_interface import VirtualClock
from core.pair import Pair
from core.realtime_clock import RealTimeClock
from drivers.can import CanBenchConfig
from drivers.can.emulated_nodes import emulated_can_bench
from drivers.can.safe_state import disable_drives
from drivers.emulated import EmulatedBench, EmulatorParams
from tests.helpers import eventually
from tests.test_scheduler import (
    BENCH,
    TIMEOUT,
    add_runs,
    get_run,
    short,
    wait_samples,
)

pytestmark = pytest.mark.integration

RATE = 500.0
CONFIG = CanBenchConfig(interface="virtual", channel="", loop_rate=RATE, heartbeat_timeout=0.5,
                        feedback_timeout=0.2)
GRACE = 0.5  # s: the stop grace the scheduler tests run with (the default)
RIG = "rig"  # an emulated-can bench
# the stop path is the subject, not the drives' timing: the module's heartbeat timeout (at the
# kind's 100 ms, a nodes process starved for 134 ms on a loaded 2-core machine ended the run,
# heartbeat lost, before the test could stop it)
RIG_CONFIG = {"heartbeat_timeout": 0.5, "feedback_timeout": 0.2}


def new_database(path: Path) -> Engine:
    """A migrated SQLite database (the stop path does not depend on the backend)."""
    url = f"sqlite:///{path}"
    upgrade(url)
    return make_engine(url)


# --- Bench.halt() from another thread ----------------------------------------------------------


def test_the_emulated_bench_halts_from_another_thread_at_its_next_write() -> None:
    clock = VirtualClock()
    bench = EmulatedBench(clock, EmulatorParams())
    bench.write(Pair(500.0, 500.0))
    thread = threading.Thread(target=bench.halt)
    thread.start()
    thread.join()
    assert not bench.stopped  # the plant is the loop thread's: the flag waits for it
    clock.wait_until(0.01)
    bench.write(Pair(900.0, 900.0))
    assert bench.stopped and bench.stop_time == pytest.approx(0.01)
    clock.wait_until(1.0)
    assert bench.true_state().motor_torque == pytest.approx((0.0, 0.0), abs=1e-6)


def cycles(bench, clock: RealTimeClock, n: int, torque: Pair) -> None:
    deadline = clock.now()
    for _ in range(n):
        deadline = max(deadline + 1 / RATE, clock.now())
        clock.wait_until(deadline)
        bench.read()
        bench.write(torque)


def test_the_can_bench_halts_from_another_thread_and_the_loop_cannot_enable_it_again() -> None:
    clock = RealTimeClock(1 / RATE, realtime=False)
    plant = EmulatedBench(clock, EmulatorParams())
    with emulated_can_bench(plant, clock, CONFIG) as (bench, nodes):
        cycles(bench, clock, 30, Pair(-3000.0, 1500.0))
        answer: list[str] = []
        halting = threading.Thread(target=lambda: answer.append(bench.halt()))
        halting.start()
        cycles(bench, clock, 20, Pair(-3000.0, 1500.0))  # the loop goes on meanwhile
        halting.join()
        sent = nodes.sync_count
        cycles(bench, clock, 20, Pair(-3000.0, 1500.0))
        bench.stop()  # the loop's own stop after the halt: nothing more to send
        time.sleep(0.05)
        states = [drive.state for drive in nodes.drives]
        after = nodes.sync_count
        sample = bench.read()
    assert answer == ["CAN bench: drives disabled after " + answer[0].split("after ")[1]]
    assert "OPERATION ENABLED" not in states and states == ["READY TO SWITCH ON"] * 2
    assert after == sent  # no cycle went out after the halt
    assert bench.stop_report.disabled == (True, True)
    assert sample.faults == ()  # disabled as asked is no fault
    assert bench.halt() == "CAN bench: already halted"


def test_the_servers_safe_state_disables_the_drives_over_its_own_bus() -> None:
    clock = RealTimeClock(1 / RATE, realtime=False)
    plant = EmulatedBench(clock, EmulatorParams())
    channel = f"safe-state-{os.getpid()}"
    config = CanBenchConfig(interface="virtual", channel=channel, loop_rate=RATE,
                            heartbeat_timeout=0.5, feedback_timeout=0.2)
    with emulated_can_bench(plant, clock, config) as (bench, nodes):
        cycles(bench, clock, 30, Pair(-3000.0, 1500.0))
        assert [d.state for d in nodes.drives] == ["OPERATION ENABLED"] * 2
        # the worker is gone (stuck, killed): its bench sends nothing more
        report = disable_drives(config)
        eventually(lambda: all(not d.operational for d in nodes.drives), 5.0,
                   message="the drives leave NMT OPERATIONAL")
        states = [d.state for d in nodes.drives]
        bench.halt()  # the test's own bench: quiet before it closes
    assert report.startswith("CAN safe state: disable voltage and NMT stop sent to nodes")
    assert states == ["SWITCH ON DISABLED"] * 2


def test_the_safe_state_of_a_bus_that_cannot_be_opened_says_so() -> None:
    config = CanBenchConfig(interface="socketcan", channel="no-such-can-9")
    assert disable_drives(config).startswith("CAN safe state NOT reached: cannot open socketcan")


# --- the worker's reader stops the bench --------------------------------------------------------


class HaltRecorder:
    def __init__(self) -> None:
        self.halts = 0

    def halt(self) -> str:
        self.halts += 1
        return "halted"


def worker_with_run(run_id: int | None, device: object | None) -> _Worker:
    ours, _ = Pipe()
    worker = _Worker(ours, "rig")
    worker._running, worker._device = run_id, device  # as execute() and run_test set them
    return worker


def sent(worker: _Worker) -> list:
    return [worker.outbox.get_nowait() for _ in range(worker.outbox.qsize())]


def test_the_reader_stops_the_running_bench_and_confirms_whatever_the_loop_does() -> None:
    device = HaltRecorder()
    worker = worker_with_run(7, device)
    worker._command(EStop("alice"))
    (stopped,) = sent(worker)
    assert isinstance(stopped, Stopped) and device.halts == 1
    assert (stopped.run_id, stopped.reason, stopped.detail) == (7, "estop: by alice", "halted")
    assert stopped.at == pytest.approx(time.time(), abs=5.0)
    assert worker.stop_request(1, 7)() is None  # started after the e-stop: not stopped
    assert worker.stop_request(0, 7)() == "estop: by alice"  # the loop's own stop follows

    worker._command(Abort(7, "bob"))
    assert sent(worker)[0].detail == "halted" and device.halts == 2


def test_an_abort_of_a_run_the_worker_no_longer_runs_is_answered_so() -> None:
    device = HaltRecorder()
    worker = worker_with_run(8, device)
    worker._command(Abort(7, "alice"))  # run 7 ended; 8 runs: it is not stopped
    (stopped,) = sent(worker)
    assert (stopped.run_id, stopped.detail) == (7, "the run was not running on the worker")
    assert device.halts == 0
    idle = worker_with_run(None, None)
    idle._command(EStop("alice"))
    assert [(m.run_id, m.detail) for m in sent(idle)] == [(None, "no run was running")]


def test_the_memory_watch_ends_the_run_above_the_cap() -> None:
    device = HaltRecorder()
    worker = worker_with_run(7, device)
    worker.memory_cap = 1 << 20  # 1 MiB: any Python process is above it
    watcher = threading.Thread(target=worker.watch_memory, daemon=True)
    watcher.start()
    eventually(lambda: 7 in worker._aborts, 5.0, message="the cap's reason")
    with worker._lock:
        worker._running = None  # the loop saw the reason and ended the run
    worker.shutdown = True
    watcher.join(5.0)
    reason = worker.stop_request(0, 7)()
    assert reason.startswith("fault: worker memory ") and "above its cap of 1 MiB" in reason
    assert device.halts == 1


# --- the supervisor's path, with real worker subprocesses --------------------------------------


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    engine = new_database(tmp_path_factory.mktemp("stop") / "trackbench.db")
    with session_scope(make_sessionmaker(engine)) as session:
        create_user(session, "alice", "operator", "alice-password")
        session.add_all([BenchRow(name=BENCH),
                         BenchRow(name=RIG, kind="emulated-can", config=RIG_CONFIG)])
    yield engine
    engine.dispose()


@pytest.fixture(scope="module")
def scheduler(engine: Engine) -> Iterator[Scheduler]:
    scheduler = Scheduler(engine, stop_grace=GRACE)
    scheduler.start()
    yield scheduler
    scheduler.stop()


@pytest.fixture
def ready(scheduler: Scheduler) -> Scheduler:
    """The bench idle with a worker, not latched and not paused."""
    assert scheduler.wait_ready(BENCH, TIMEOUT)
    scheduler.reset(BENCH, "alice")
    scheduler.resume(BENCH, "alice")
    eventually(lambda: scheduler.bench_status(BENCH)["state"] == "idle", TIMEOUT,
               message="the bench idle")
    return scheduler


def events(engine: Engine, run_id: int) -> list[EventRow]:
    with make_sessionmaker(engine)() as session:
        return list(session.scalars(select(EventRow).where(EventRow.run_id == run_id)
                                    .order_by(EventRow.id)).all())


def stop_note(engine: Engine, run_id: int) -> list[EventRow]:
    """The run's stop event (stored just after the run ended, when the safe state is done)."""
    def notes() -> list[EventRow]:
        return [e for e in events(engine, run_id) if (e.data or {}).get("stop_path")]

    eventually(notes, TIMEOUT, message=f"run {run_id}: the stop's event")
    return notes()


def test_a_stuck_worker_is_killed_and_the_run_ends_aborted_with_its_data(
    ready: Scheduler, engine: Engine
) -> None:
    (run_id,) = add_runs(engine, (short(30.0), True, {}))
    ready.queue(run_id)
    wait_samples(engine, run_id, 500)
    pid = ready.worker_pid(BENCH)
    os.kill(pid, signal.SIGSTOP)  # the loop, its reader and its sender: all stuck
    try:
        ready.estop(BENCH, "alice")
        assert ready.wait_for(run_id, TIMEOUT) is RunState.ABORTED
    finally:
        if ready.worker_pid(BENCH) == pid:
            os.kill(pid, signal.SIGCONT)
    run = get_run(engine, run_id)
    assert run.message.startswith("e-stop by alice: the server stopped the bench (no "
                                  "confirmation from the worker within 0.5 s)")
    (note,) = stop_note(engine, run_id)
    assert note.kind is EventKind.FAULT and note.data["stop_path"] == "server"
    assert f"worker process {pid} killed (SIGKILL)" in note.message
    assert "emulated bench: no drives outside the worker" in note.message
    assert GRACE <= note.data["stop_s"] <= GRACE + KILL_WAIT  # the documented bound
    info = trace_info(engine, run_id)
    assert 500 <= info.n_samples < 30_000 and not info.complete
    # a new worker takes the bench up; it stays latched until reset
    eventually(lambda: ready.worker_pid(BENCH) not in (None, pid), TIMEOUT,
               message="a new worker")
    assert ready.bench_status(BENCH)["state"] == "estopped"


def node_processes(pid: int) -> list[int]:
    """The emulated CAN nodes' processes among ``pid``'s children: every process whose parent
    is ``pid`` (any of its threads; /proc/PID/task/*/children missed one once under load, as
    proc(5) warns it may while the process tree changes)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue  # ended while we looked
        if ppid == pid and b"drivers.can.node_process" in cmdline:
            found.append(int(stat.parent.name))
    return found


def process_state(pid: int) -> str | None:
    """The process's state letter (Z: ended, not yet reaped), None if there is none."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return None


def queue_on(engine: Engine, scheduler: Scheduler, bench: str, seconds: float) -> int:
    (run_id,) = add_runs(engine, (short(seconds), True, {}))
    with session_scope(make_sessionmaker(engine)) as session:
        session.get(Run, run_id).bench = session.scalar(
            select(BenchRow).where(BenchRow.name == bench))
    scheduler.queue(run_id)
    return run_id


def test_a_stuck_can_worker_is_killed_and_the_server_reports_its_nodes_gone(
    scheduler: Scheduler, engine: Engine
) -> None:
    assert scheduler.wait_ready(RIG, TIMEOUT)
    run_id = queue_on(engine, scheduler, RIG, 30.0)
    wait_samples(engine, run_id, 200)
    pid = scheduler.worker_pid(RIG)
    (nodes,) = eventually(lambda: node_processes(pid), TIMEOUT,  # the worker's child
                          message=lambda: f"the nodes process; run {run_id}: "
                          f"{get_run(engine, run_id).state}, {events(engine, run_id)}")
    os.kill(pid, signal.SIGSTOP)
    try:
        scheduler.estop(RIG, "alice")
        assert scheduler.wait_for(run_id, TIMEOUT) is RunState.ABORTED
    finally:
        if scheduler.worker_pid(RIG) == pid:
            os.kill(pid, signal.SIGCONT)
    (note,) = stop_note(engine, run_id)
    assert note.data["stop_path"] == "server" and note.kind is EventKind.FAULT
    assert f"worker process {pid} killed (SIGKILL)" in note.message
    # its emulated nodes were the worker's child, on the worker's own channel: gone with it
    assert ("emulated-can bench: its nodes ended with the worker (their channel is the "
            "worker's own)") in note.message
    eventually(lambda: process_state(nodes) in (None, "Z"), TIMEOUT,
               message="the nodes' process ended with its worker")
    assert note.data["stop_s"] <= GRACE + KILL_WAIT + 0.5  # + the safe state's bus and frames
    scheduler.reset(RIG, "alice")
    scheduler.resume(RIG, "alice")


def test_an_abort_of_a_completed_run_is_recorded_and_answered(ready: Scheduler,
                                                              engine: Engine) -> None:
    (run_id,) = add_runs(engine, (short(0.2), False, {}))
    ready.queue(run_id)
    assert ready.wait_for(run_id, TIMEOUT) is RunState.COMPLETED
    with pytest.raises(ValueError, match="had already completed .* nothing to abort"):
        ready.abort(run_id, "alice")
    late = [e for e in events(engine, run_id) if e.message.startswith("abort by alice")]
    assert len(late) == 1 and late[0].kind is EventKind.INFO
    assert "after the run had completed" in late[0].message
    assert get_run(engine, run_id).state is RunState.COMPLETED


def test_a_stop_the_worker_answers_after_its_run_ended_is_recorded(ready: Scheduler) -> None:
    slot = ready._slot(BENCH)
    supervisor = ready._supervisor

    watch = StopWatch("abort by alice", 41, slot.link)
    supervisor.watch_stop(slot, watch)
    supervisor.confirm_stop(slot, Stopped(41, "abort: by alice", time.time(),
                                          "the run was not running on the worker"))
    assert watch.confirmed.is_set() and watch.confirmed_after < GRACE
    note = next(item for item in list(slot.inbox.queue) if isinstance(item, StopNote))
    assert note.message == "abort by alice reached the worker after the run had ended: " \
                           "nothing to stop" and note.data["late"]


def test_a_worker_above_its_memory_cap_fails_its_run_with_the_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine = new_database(tmp_path / "trackbench.db")
    monkeypatch.setenv("TRACKBENCH_WORKER_MEMORY_MB", "1")  # the worker reads it
    with Scheduler(engine) as capped:
        assert capped.wait_ready(BENCH, TIMEOUT)
        (run_id,) = add_runs(engine, (short(5.0), True, {}))
        capped.queue(run_id)
        assert capped.wait_for(run_id, TIMEOUT) is RunState.FAILED
    run = get_run(engine, run_id)
    assert "worker memory" in run.message and "above its cap of 1 MiB" in run.message
    assert any(e.kind is EventKind.FAULT and "TRACKBENCH_WORKER_MEMORY_MB" in e.message
               for e in events(engine, run_id))
    engine.dispose()


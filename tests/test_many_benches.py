"""Many benches: two emulated benches, each with its own queue and a `trackbench worker`
process that connects over TCP on loopback (the server spawns none), running at once; a worker
whose connection is cut mid-run connects again: its run ends interrupted with its data kept and
the next queued run starts on it. On SQLite and on PostgreSQL."""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from sqlalchemy import Engine, select

from app.scheduler import Scheduler
from app.storage import (
    BenchRow,
    EventKind,
    Run,
    RunState,
    create_profile,
    make_engine,
    make_sessionmaker,
    read_full_trace,
    session_scope,
    trace_info,
)
from app.storage.engine import REPO_ROOT
from core.profiles import TestProfile, preset
from tests.helpers import eventually

pytestmark = pytest.mark.integration

BENCHES = ("bench-a", "bench-b")
TIMEOUT = 60.0  # s: a hang's bound on a loaded machine; nothing is timed


def straight(duration: float, speed: float) -> TestProfile:
    return preset("straight").replace(
        name=f"straight-{duration:g}s-{speed:g}", duration=duration, stable_phase=None,
        segments=[{"start": 0.0, "end": duration, "speed": speed}])


def add_run(engine: Engine, bench: str, profile: TestProfile, realtime: bool) -> int:
    with session_scope(make_sessionmaker(engine)) as session:
        row = session.scalar(select(BenchRow).where(BenchRow.name == bench))
        version = create_profile(session, f"{profile.name}-{secrets.token_hex(4)}", profile)
        run = Run(profile_version=version, bench=row, realtime=realtime, parameters={})
        session.add(run)
        session.flush()
        return run.id


def get_run(engine: Engine, run_id: int) -> Run:
    with make_sessionmaker(engine)() as session:
        run = session.get(Run, run_id)
        _ = run.events
        return run


def samples(engine: Engine, run_id: int) -> int:
    try:
        return trace_info(engine, run_id).n_samples
    except ValueError:  # no trace yet
        return 0


class CuttableProxy:
    """A TCP proxy on loopback in front of ``target``: ``cut()`` closes every connection it
    carries (a network cut as both ends see it) and it goes on taking new ones."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self._server = socket.create_server(("127.0.0.1", 0))
        self.address = self._server.getsockname()[:2]
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        self.connections = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self._lock:
                self._sockets += [client, upstream]
                self.connections += 1
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        for sock in (source, sink):
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self._lock:
            sockets, self._sockets = self._sockets, []
        for sock in sockets:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def close(self) -> None:
        self.cut()
        self._server.close()


@contextmanager
def worker(bench: str, address: tuple[str, int], key: bytes) -> Iterator[subprocess.Popen]:
    """`trackbench worker --bench BENCH --connect HOST:PORT --kind emulated`, stopped after."""
    env = {**os.environ, "TRACKBENCH_WORKER_KEY": key.decode(), "PYTHONPATH": str(REPO_ROOT)}
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "worker", "--bench", bench, "--connect",
         f"{address[0]}:{address[1]}", "--kind", "emulated"],
        cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield process
    finally:
        process.kill()
        process.wait(TIMEOUT)


@pytest.fixture
def engine(database_url: str) -> Iterator[Engine]:
    engine = make_engine(database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        session.add_all([BenchRow(name=name, kind="emulated") for name in BENCHES])
    yield engine
    engine.dispose()


@pytest.fixture
def scheduler(engine: Engine) -> Iterator[Scheduler]:
    """A server's scheduler listening for workers on loopback TCP, spawning none."""
    scheduler = Scheduler(engine, worker_address=("127.0.0.1", 0),
                          authkey=secrets.token_hex(16).encode(), spawn_local_workers=False)
    scheduler.start()
    yield scheduler
    scheduler.stop()


def test_two_benches_run_at_once_each_queue_in_order(engine: Engine,
                                                     scheduler: Scheduler) -> None:
    with worker("bench-a", scheduler.address, scheduler.authkey), \
            worker("bench-b", scheduler.address, scheduler.authkey):
        for bench in BENCHES:
            assert scheduler.wait_ready(bench, TIMEOUT), f"{bench}: no worker connected"
        # real time, so that both are surely running together; different speeds per bench
        runs = {"bench-a": [add_run(engine, "bench-a", straight(3.0, 2.0), True),
                            add_run(engine, "bench-a", straight(0.5, 2.0), False)],
                "bench-b": [add_run(engine, "bench-b", straight(3.0, 4.0), True),
                            add_run(engine, "bench-b", straight(0.5, 4.0), False)]}
        for bench in BENCHES:
            for run_id in runs[bench]:
                scheduler.queue(run_id)
        eventually(lambda: all(scheduler.bench_status(b)["state"] == "running"
                               for b in BENCHES), TIMEOUT, interval=0.02,
                   message="both benches running at the same time")
        for bench in BENCHES:
            for run_id in runs[bench]:
                assert scheduler.wait_for(run_id, TIMEOUT) is RunState.COMPLETED

    for bench, speed in (("bench-a", 2.0), ("bench-b", 4.0)):
        first, second = (get_run(engine, run_id) for run_id in runs[bench])
        assert first.finished_at <= second.started_at  # its queue in order, one at a time
        for run, duration in ((first, 3.0), (second, 0.5)):
            trace = read_full_trace(engine, run.id)
            assert trace.time[-1] == pytest.approx(duration, abs=0.01)
            # each bench's trace is its own: the speed its own profile asked for
            assert trace.channels["profile_speed"].max() == pytest.approx(speed, rel=0.02)
    a_first, b_first = get_run(engine, runs["bench-a"][0]), get_run(engine, runs["bench-b"][0])
    assert a_first.started_at < b_first.finished_at and b_first.started_at < a_first.finished_at


def test_a_worker_reconnects_after_a_network_cut(engine: Engine, scheduler: Scheduler) -> None:
    proxy = CuttableProxy(scheduler.address)
    try:
        with worker("bench-a", proxy.address, scheduler.authkey) as process:
            assert scheduler.wait_ready("bench-a", TIMEOUT)
            victim = add_run(engine, "bench-a", straight(30.0, 3.0), True)
            after = add_run(engine, "bench-a", straight(0.5, 3.0), False)
            scheduler.queue(victim)
            scheduler.queue(after)
            eventually(lambda: samples(engine, victim) >= 500, TIMEOUT,
                       message="the first run's samples stored")
            proxy.cut()
            assert scheduler.wait_for(victim, TIMEOUT) is RunState.INTERRUPTED
            assert scheduler.wait_for(after, TIMEOUT) is RunState.COMPLETED
            assert process.poll() is None  # the same worker process, connected again
            assert proxy.connections == 2
    finally:
        proxy.close()

    run = get_run(engine, victim)
    assert "worker lost mid-run" in run.message and "data is kept" in run.message
    assert any(e.kind is EventKind.FAULT and "worker lost" in e.message for e in run.events)
    kept = trace_info(engine, victim)
    assert kept.n_samples >= 500 and kept.t_last < 30.0
    assert read_full_trace(engine, victim).time.size == kept.n_samples
    assert read_full_trace(engine, after).time[-1] == pytest.approx(0.5, abs=0.01)

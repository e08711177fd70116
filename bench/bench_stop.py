"""Benchmark: the stop time of an e-stop, from the command accepted by the scheduler to the bench
stopped and confirmed, on each path (docs/server.md, "Stopping").

Run from the repository root::

    .venv/bin/python -m bench.bench_stop                 # 10 normal, 3 stuck, 5 over CAN
    .venv/bin/python -m bench.bench_stop --repeats 3     # quicker

Three cases, each a real-time run on a Scheduler with spawned worker processes:

1. *normal loop, emulated bench*: the worker's reader halts the bench and answers ``Stopped``;
   the time is the scheduler's, from ``estop()`` to the confirmation's arrival;
2. *normal loop, emulated-can bench*: the same over python-can's virtual bus, where the halt
   sends shutdown cycles until both emulated drives confirm they are disabled;
3. *stuck worker*: the worker process is stopped with SIGSTOP (loop, reader and sender alike)
   before the e-stop; the supervisor waits the grace (TRACKBENCH_STOP_GRACE, 0.5 s), kills the
   worker (SIGKILL, waited for) and puts the bench in its safe state; the time is until that is
   done.

The numbers come from the stop events the scheduler stores (``data.stop_s``).
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import tempfile
import time
from pathlib import Path

from sqlalchemy import select

from app.scheduler import Scheduler
from app.storage import (
    BenchRow,
    EventRow,
    Run,
    RunState,
    create_profile,
    make_engine,
    make_sessionmaker,
    session_scope,
    trace_info,
    upgrade,
)
from core.profiles import preset

TIMEOUT = 60.0


def queue_run(scheduler: Scheduler, bench: str, seconds: float = 30.0) -> int:
    profile = preset("straight").replace(
        name=f"stop-{time.monotonic_ns()}", duration=seconds, stable_phase=None,
        segments=[{"start": 0.0, "end": seconds, "speed": 5.0}])
    with session_scope(scheduler.sessions) as session:
        row = session.scalar(select(BenchRow).where(BenchRow.name == bench))
        run = Run(profile_version=create_profile(session, profile.name, profile), bench=row,
                  realtime=True, parameters={})
        session.add(run)
        session.flush()
        run_id = run.id
    scheduler.queue(run_id)
    return run_id


def wait_running(scheduler: Scheduler, run_id: int) -> None:
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline:
        try:
            if trace_info(scheduler.engine, run_id).n_samples >= 200:
                return
        except ValueError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"run {run_id} did not start")


def stop_note(scheduler: Scheduler, run_id: int) -> dict:
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline:
        with scheduler.sessions() as session:
            for event in session.scalars(select(EventRow).where(EventRow.run_id == run_id)):
                if (event.data or {}).get("stop_path"):
                    return event.data
        time.sleep(0.05)
    raise TimeoutError(f"run {run_id}: no stop event")


def one_stop(scheduler: Scheduler, bench: str, stuck: bool) -> dict:
    assert scheduler.wait_ready(bench, TIMEOUT)
    run_id = queue_run(scheduler, bench)
    wait_running(scheduler, run_id)
    pid = scheduler.worker_pid(bench)
    if stuck:
        os.kill(pid, signal.SIGSTOP)
    scheduler.estop(bench, "bench")
    state = scheduler.wait_for(run_id, TIMEOUT)
    note = stop_note(scheduler, run_id)
    scheduler.reset(bench, "bench")
    scheduler.resume(bench, "bench")
    if stuck and scheduler.worker_pid(bench) == pid:
        os.kill(pid, signal.SIGCONT)
    assert state is RunState.ABORTED, state
    return note


def report(name: str, notes: list[dict]) -> None:
    times = [1000 * n["stop_s"] for n in notes]
    paths = sorted({n["stop_path"] for n in notes})
    print(f"{name:32s} n={len(times):2d}  path={','.join(paths):7s} "
          f"median {statistics.median(times):7.1f} ms  max {max(times):7.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10, help="normal-loop stops per case")
    parser.add_argument("--stuck", type=int, default=3, help="stuck-worker stops")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'stop.db'}"
        upgrade(url)
        engine = make_engine(url)
        with session_scope(make_sessionmaker(engine)) as session:
            session.add(BenchRow(name="emulated"))
            session.add(BenchRow(name="rig", kind="emulated-can"))
        with Scheduler(engine) as scheduler:
            report("normal loop, emulated", [one_stop(scheduler, "emulated", False)
                                             for _ in range(args.repeats)])
            report("normal loop, emulated-can", [one_stop(scheduler, "rig", False)
                                                 for _ in range(max(1, args.repeats // 2))])
            report("stuck worker (SIGSTOP), emulated", [one_stop(scheduler, "emulated", True)
                                                        for _ in range(args.stuck)])
        engine.dispose()


if __name__ == "__main__":
    main()

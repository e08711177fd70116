"""The emulated CAN nodes in a process of their own: the unix bus between processes
(drivers/can/unix_bus.py), the nodes' process and its end (drivers/can/node_process.py).

Frames cross between processes both ways, in order; a run over the unix bus matches the
in-process run (tests/test_can_loop.py, the comparison test, parametrized by interface); the
nodes' process dying mid-run ends the run failed with an event naming it, the bench stopped;
no process is left after close; a bring-up that cannot start the nodes says why.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import can
import pytest

from app.worker import BenchSpec, run_test
from core.realtime_clock import RealTimeClock
from drivers.can import CanBenchError
from drivers.can.node_process import NodesProcess, NodesSpec
from drivers.can.rehearsal import can_bench_for
from drivers.can.unix_bus import UnixBus, channel_directory, open_bus
from tests.helpers import eventually
from tests.test_can_loop import (
    CONFIG,
    CONFIG_JSON,
    INJECT_AT,
    check_worker_run,
    run_over_can,
    steering_profile,
)

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
UNIX = CONFIG.__class__(**{**CONFIG.__dict__, "interface": "unix"})
FRAMES = 80  # each way; the third bus, read only at the end, holds 3 x 80 (< 278)

# the other process: echoes every frame it gets (id + 0x100) and then sends FRAMES of its own
PEER = textwrap.dedent("""
    import sys
    import can
    from drivers.can.unix_bus import open_bus
    bus = open_bus("unix", sys.argv[1], 1_000_000)
    print("ready", flush=True)
    for _ in range(int(sys.argv[2])):
        msg = bus.recv(10)
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 0x100, data=msg.data,
                             is_extended_id=False))
    for n in range(int(sys.argv[2])):
        bus.send(can.Message(arbitration_id=0x300, data=n.to_bytes(2, "little"),
                             is_extended_id=False))
    sys.stdin.read()  # until the test is done
    bus.shutdown()
""")


def channel() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


def children() -> set[int]:
    """This process's live children (a zombie is not alive: it has ended)."""
    me = os.getpid()
    pids = {int(p) for p in Path(f"/proc/{me}/task/{me}/children").read_text().split()}
    return {pid for pid in pids if _state(pid) not in (None, "Z")}


def _state(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return None


def test_the_unix_bus_carries_frames_both_ways_between_processes_in_order() -> None:
    name = channel()
    peer = subprocess.Popen([sys.executable, "-c", PEER, name, str(FRAMES)], text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert peer.stdout.readline() == "ready\n"
        bus = open_bus("unix", name, 1_000_000)
        listener = UnixBus(name)  # a third bus hears both sides, as on a real bus
        try:
            eventually(lambda: bus.peers == 2, 10, message="connected to both")
            for n in range(FRAMES):
                bus.send(can.Message(arbitration_id=0x181, data=n.to_bytes(2, "little"),
                                     is_extended_id=False))
            got = [bus.recv(10) for _ in range(2 * FRAMES)]
            heard = [listener.recv(10) for _ in range(3 * FRAMES)]
            assert bus.recv(0.05) is None  # nothing more, and not its own frames
        finally:
            listener.shutdown()
            bus.shutdown()
    finally:
        peer.communicate("", timeout=10)
    numbers = [int.from_bytes(m.data, "little") for m in got]
    assert [m.arbitration_id for m in got] == [0x281] * FRAMES + [0x300] * FRAMES
    assert numbers == list(range(FRAMES)) * 2  # each sender's frames in its order
    sent_here = [int.from_bytes(m.data, "little") for m in heard if m.arbitration_id == 0x181]
    echoed = [int.from_bytes(m.data, "little") for m in heard if m.arbitration_id == 0x281]
    assert sent_here == echoed == list(range(FRAMES))
    assert not channel_directory(name).exists()  # the last bus out removes the channel


def test_a_bus_that_died_drops_out_and_sending_goes_on() -> None:
    name = channel()
    peer = subprocess.Popen([sys.executable, "-c", PEER, name, "1"], text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert peer.stdout.readline() == "ready\n"
    bus = UnixBus(name)
    try:
        eventually(lambda: bus.peers == 1, 10, message="connected")
        peer.kill()
        peer.wait(10)
        for _ in range(3):  # the dead peer's connection fails once, then it is gone
            bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert bus.peers == 0
    finally:
        bus.shutdown()
        peer.communicate(timeout=10)


@pytest.mark.parametrize("bad", ["", "a/b", "."])
def test_a_channel_must_name_the_bus(bad: str) -> None:
    with pytest.raises(can.CanInitializationError, match="channel: "):
        UnixBus(bad)


def test_the_nodes_process_dying_mid_run_ends_the_run_failed_and_leaves_no_process() -> None:
    before = children()
    killed: list[int] = []

    def kill(nodes: NodesProcess) -> None:
        killed.append(nodes.pid)
        os.kill(nodes.pid, signal.SIGKILL)

    run = run_over_can(steering_profile(2.0), inject=kill, interface="unix",
                       collect_nodes=False)
    result = run.result
    assert result.status == "failed", result.events
    faults = [e for e in result.events if e.kind == "fault"]
    assert len(faults) == 1 and faults[0].time > INJECT_AT
    # the process's end is the cause named (the heartbeat timeout would come 0.5 s later)
    assert faults[0].message.startswith(
        f"bench fault: emulated CAN nodes: process {killed[0]} ended (killed by SIGKILL)")
    report = run.report
    assert report is not None and report.reason[0].startswith("emulated CAN nodes: process")
    assert report.disabled == (False, False)  # no drive left to confirm it
    assert children() == before and _state(killed[0]) is None  # reaped


def test_a_run_leaves_no_process_and_no_channel_behind() -> None:
    before = children()
    clock = RealTimeClock(steering_profile(1.0).control.lower_period, realtime=False)
    with can_bench_for(steering_profile(1.0), clock, UNIX) as (bench, nodes):
        assert nodes.pid in children()
        assert [nodes.drive_state(s) for s in ("left", "right")] == ["OPERATION ENABLED"] * 2
        directory = channel_directory(bench.config.channel)
        assert directory.exists()
    assert not nodes.alive and children() == before
    assert not directory.exists()


def spec() -> NodesSpec:
    return NodesSpec(steering_profile(1.0).model_dump(mode="json"), channel())


@pytest.mark.parametrize(("make", "reason"), [
    (lambda: NodesProcess(NodesSpec(**{**spec().__dict__, "options": {"rated_torque": -1.0}})),
     r"emulated CAN nodes: could not start: ValueError: rated_torque: must be a finite number "
     r"> 0, got -1.0"),
    (lambda: NodesProcess(spec(), python="/nonexistent/python3"),
     r"emulated CAN nodes: cannot start /nonexistent/python3: .*No such file"),
    (lambda: NodesProcess(spec(), python="/bin/false"),
     r"emulated CAN nodes: the process exited \(exit code 1\) before it was ready"),
])  # fmt: skip
def test_a_nodes_process_that_cannot_start_says_why(make, reason: str) -> None:
    before = children()
    with pytest.raises(CanBenchError, match=reason):
        make()
    assert children() == before


def test_a_bench_whose_nodes_cannot_start_names_the_reason() -> None:
    clock = RealTimeClock(steering_profile(1.0).control.lower_period, realtime=False)
    with pytest.raises(CanBenchError, match=r"could not start: ValueError: sync_timeout: "):
        with can_bench_for(steering_profile(1.0), clock, UNIX, sync_timeout=-1.0):
            pass


def test_a_can_bench_runs_against_nodes_started_from_the_command_line(tmp_path: Path) -> None:
    """``trackbench can emulate-nodes``: the nodes on a unix channel, a ``can`` bench on it; the
    plant starts at the first SYNC after the loop's first command (no parent tells it)."""
    profile = steering_profile(1.0)
    path = tmp_path / "profile.json"
    path.write_text(json.dumps(profile.model_dump(mode="json")))
    name = channel()
    nodes = subprocess.Popen([sys.executable, "-m", "app.cli", "can", "emulate-nodes",
                              "--channel", name, "--profile", str(path)], text=True,
                             stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert nodes.stderr.readline().startswith(
            f"emulated CAN nodes: drives 1 and 2 and the sensor node on unix channel {name!r}")
        messages: list[tuple] = []
        status, metrics = run_test(profile, True, messages.append, bench=BenchSpec(
            "can", {"interface": "unix", "channel": name, **CONFIG_JSON}))
    finally:
        nodes.send_signal(signal.SIGINT)
        _, rest = nodes.communicate(timeout=10)
    check_worker_run(messages, status, metrics, profile)
    assert nodes.returncode == 0 and rest.strip().endswith("emulated CAN nodes stopped")

"""The emulated CAN nodes in a process of their own, as the real drives and sensor node are
hardware of their own: they do not share the loop's GIL, and talk to it only over a bus that
crosses processes (drivers/can/unix_bus.py).

The parent (the loop's process) starts the child, ``python -m drivers.can.node_process``, and
keeps a control connection to it (a socket pair, pickled messages; not the bus)::

    with NodesProcess(NodesSpec(profile_json, channel="bench-1")) as nodes:  # nodes on the bus
        nodes.drive_state("left")  # EmulatedCanNodes' inspection and fault injection, by call
        nodes.tell("start_plant_at_sync", 7)  # no answer awaited: from the loop's thread

The child builds the same plant as the in-process rehearsal (drivers/can/rehearsal.py:
``emulated_bench_for(profile, PlantClock, params, seed)``) behind EmulatedCanNodes, says
"ready" (or why it could not: the construction's exception), then serves calls until told to
close or until the control connection ends, which it does when the parent dies: the child
never outlives its parent. It ignores Ctrl-C (its parent's to handle). Its threads ask for
SCHED_FIFO below the loop's (``NodesSpec.priority``), as a real node does not wait for a CPU.

Bring-up failure raises CanBenchError naming the reason (the child's exception, or its exit
code and the last lines of its standard error). A child that exits while it should be running
is reported to ``on_exit`` with its exit code (the CAN bench latches it as a fault, so the
loop stops at once, before the drives' heartbeat timeout says the same less clearly).
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from drivers.can import protocol as p
from drivers.can.bringup import CanBenchError
from drivers.can.emulated_nodes import EmulatedCanNodes
from drivers.can.plant_clock import PlantClock, PlantTiming
from drivers.emulated import EmulatorParams, TrueState

logger = logging.getLogger(__name__)

START_TIMEOUT = 60.0  # s: a cold start imports numpy, canopen and the plant's kernels
CLOSE_TIMEOUT = 5.0  # s: then the child is killed
NODES_PRIORITY = 45  # SCHED_FIFO, below the loop's threads (50 and 49)
_ROOT = Path(__file__).resolve().parents[2]  # the repository: the child imports this code


@dataclass(frozen=True)
class NodesSpec:
    """What the child needs to build the nodes: the profile (its JSON form) whose plant they
    play, the bus, the plant's options and EmulatedCanNodes' keyword options (plain values:
    they are pickled, so no callables)."""

    profile: dict[str, Any]
    channel: str
    interface: str = "unix"
    bitrate: int = 1_000_000
    params: EmulatorParams | None = None
    seed: int | None = None
    plant_timing: PlantTiming = "realtime"
    options: dict[str, Any] = field(default_factory=dict)
    priority: int | None = NODES_PRIORITY  # SCHED_FIFO for the nodes' threads (None: normal)
    # the plant starts at the SYNC the parent names ("told"), or at the first SYNC after a
    # drive asked for torque ("first-torque": no parent knows the loop's first command)
    plant_start: str = "told"


class NodesProcess:
    """The parent's side (see the module docstring); started on construction."""

    def __init__(self, spec: NodesSpec, *, start_timeout: float = START_TIMEOUT,
                 on_exit: Callable[[str], None] | None = None,
                 python: str = sys.executable) -> None:
        self.on_exit = on_exit
        self._closing = False
        self._lock = threading.Lock()  # one call and its answer at a time
        self._stderr = tempfile.TemporaryFile()
        ours, theirs = socket.socketpair()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
        command = [python, "-m", __name__, "--control-fd", str(theirs.fileno())]
        try:
            self._process = subprocess.Popen(command, pass_fds=[theirs.fileno()], env=env,
                                             stdin=subprocess.DEVNULL, stdout=self._stderr,
                                             stderr=self._stderr)
        except OSError as exc:
            ours.close()
            self._stderr.close()
            raise CanBenchError(f"emulated CAN nodes: cannot start {python}: {exc}") from exc
        finally:
            theirs.close()
        self.pid = self._process.pid
        self._conn = Connection(ours.detach())
        try:
            try:
                self._conn.send(spec)
            except OSError:  # it has exited already (BrokenPipeError): _await_ready says why
                pass
            self._await_ready(start_timeout)
        except BaseException:
            self._stop()
            raise
        self._monitor = threading.Thread(target=self._watch, daemon=True,
                                         name="emulated CAN nodes process monitor")
        self._monitor.start()

    def _await_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self._conn.poll(0.05):
            if self._process.poll() is not None:
                raise CanBenchError(f"emulated CAN nodes: the process exited "
                                    f"({self._exit_text()}) before it was ready{self._tail()}")
            if time.monotonic() > deadline:
                raise CanBenchError(f"emulated CAN nodes: the process was not ready within "
                                    f"{timeout:g} s{self._tail()}")
        try:
            kind, detail = self._conn.recv()
        except (EOFError, OSError):
            self._process.wait(CLOSE_TIMEOUT)
            raise CanBenchError(f"emulated CAN nodes: the process exited "
                                f"({self._exit_text()}) before it was ready{self._tail()}"
                                ) from None
        if kind != "ready":
            raise CanBenchError(f"emulated CAN nodes: could not start: {detail}")

    def _exit_text(self) -> str:
        code = self._process.returncode
        if code is not None and code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}"

    def _tail(self, lines: int = 5) -> str:
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace").strip().splitlines()[-lines:]
        return "; its last output: " + " | ".join(text) if text else ""

    def _watch(self) -> None:
        self._process.wait()
        if self._closing:
            return
        message = f"emulated CAN nodes: process {self.pid} ended ({self._exit_text()})"
        logger.error("%s", message)
        if self.on_exit is not None:
            self.on_exit(message)

    @property
    def alive(self) -> bool:
        return self._process.poll() is None

    # --- calls ------------------------------------------------------------------------------

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """EmulatedCanNodes' ``name`` in the child: a method called with the arguments, or an
        attribute's value; its exception is raised here."""
        with self._lock:
            try:
                self._conn.send(("call", name, args, kwargs))
                kind, value = self._conn.recv()
            except (EOFError, OSError):
                raise CanBenchError(f"emulated CAN nodes: process {self.pid} is gone "
                                    f"({self._exit_text() if not self.alive else 'running'})"
                                    ) from None
        if kind == "error":
            raise value
        return value

    def tell(self, name: str, *args: Any) -> None:
        """Like call, with no answer awaited (a dead child is the monitor's to report)."""
        try:
            self._conn.send(("tell", name, args, {}))
        except OSError:
            pass

    def drive_state(self, side: str) -> str:
        return self.call("drive_state", side)

    def drive_torque(self, side: str) -> float:
        return self.call("drive_torque", side)

    def true_state(self) -> TrueState:
        return self.call("true_state")

    @property
    def sync_count(self) -> int:
        return self.call("sync_count")

    def silence(self, node: str) -> None:
        self.call("silence", node)

    def inject_fault(self, side: str, code: int = 0x2310, persistent: bool = False) -> None:
        self.call("inject_fault", side, code, persistent)

    def freeze_sensor(self, frame: str) -> None:
        self.call("freeze_sensor", frame)

    def override_sensor(self, frame: str, signal_name: str, value: float) -> None:
        self.call("override_sensor", frame, signal_name, value)

    def bus_error(self, kind: str = "frame", count: int = 1) -> None:
        self.call("bus_error", kind, count)

    # --- the end ------------------------------------------------------------------------------

    def close(self) -> None:
        """Tell the child to take its nodes off the bus and exit; kill it if it does not."""
        if self._closing:
            return
        self._stop()
        self._monitor.join()

    def _stop(self) -> None:
        self._closing = True
        with self._lock:
            try:
                self._conn.send(("close", "", (), {}))
            except OSError:
                pass
            self._conn.close()
        try:
            self._process.wait(CLOSE_TIMEOUT)
        except subprocess.TimeoutExpired:
            logger.warning("emulated CAN nodes: process %d did not exit, killed", self.pid)
            self._process.kill()
            self._process.wait()
        self._stderr.close()

    def __enter__(self) -> NodesProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the child -------------------------------------------------------------------------------


def build_nodes(spec: NodesSpec) -> tuple[EmulatedCanNodes, PlantClock]:
    """The nodes and their plant, as drivers/can/rehearsal.py builds them in-process; the
    plant starts as ``spec.plant_start`` says."""
    from core.profiles import TestProfile  # the child's: the parent sends the profile as JSON
    from drivers.profile_bench import emulated_bench_for

    profile = TestProfile.model_validate(spec.profile)
    plant_clock = PlantClock(profile.control.lower_period if spec.plant_timing == "sync"
                             else None)
    plant = emulated_bench_for(profile, plant_clock, spec.params, spec.seed)
    nodes = EmulatedCanNodes(plant, channel=spec.channel, interface=spec.interface,
                             bitrate=spec.bitrate, on_sync=plant_clock.on_sync, **spec.options)
    if spec.plant_start == "first-torque":  # a drive's torque is that of the SYNC before
        plant_clock.start_sync = lambda: (nodes.sync_count if any(
            nodes.drive_torque(side) for side in p.SIDES) else None)
    return nodes, plant_clock


def run_nodes(spec: NodesSpec, ready: Callable[[EmulatedCanNodes], None]) -> None:
    """The nodes in this process's foreground (``trackbench can emulate-nodes``) until
    Ctrl-C; ``ready`` is called once they are on the bus."""
    _real_time(spec.priority)
    nodes, _ = build_nodes(spec)
    gc.collect()
    gc.freeze()
    try:
        ready(nodes)
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        nodes.close()


def serve(conn: Connection, nodes: EmulatedCanNodes, plant_clock: PlantClock) -> None:
    """Answer the parent's calls until it says close or goes away."""
    extra = {"start_plant_at_sync": plant_clock.start_at_sync}
    while True:
        try:
            kind, name, args, kwargs = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if kind == "close":
            return
        try:
            if name.startswith("_"):
                raise AttributeError(f"EmulatedCanNodes.{name}: not served")
            target = extra[name] if name in extra else getattr(nodes, name)
            value = target(*args, **kwargs) if callable(target) else target
            answer = ("ok", value)
        except Exception as exc:  # noqa: BLE001 - the caller's to handle
            answer = ("error", exc)
        if kind == "call":
            conn.send(answer)


def _real_time(priority: int | None) -> None:
    """SCHED_FIFO at ``priority`` for this thread and so every thread the nodes start (the
    loop's thread has 50, its other threads 49, see core/realtime_clock.py): a real node is
    hardware of its own, not a process a busy machine may leave waiting. Logged if refused."""
    if priority is None:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        logger.warning("emulated CAN nodes: SCHED_FIFO not granted (%s: %s); normal "
                       "scheduling", type(exc).__name__, exc)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="emulated CAN nodes for a parent process")
    parser.add_argument("--control-fd", type=int, required=True)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    conn = Connection(args.control_fd)
    try:
        spec = conn.recv()
        _real_time(spec.priority)
        nodes, plant_clock = build_nodes(spec)
    except Exception as exc:  # noqa: BLE001 - the reason goes to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return 1
    # what the imports and the build left is never scanned again: a full collection of it
    # would stall the nodes for tens of ms (the real-time clock does the same in the loop's)
    gc.collect()
    gc.freeze()
    try:
        conn.send(("ready", os.getpid()))
        serve(conn, nodes, plant_clock)
    finally:
        nodes.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The bench worker: the paper's real-time control computer, one process per bench.

It connects to the server (``multiprocessing.connection``, authenticated with a shared key, so
it can run on another machine), says hello with its bench name and runs one test at a time:
the two-layer loop (core/loop.py) against the bench's drives on a ``RealTimeClock`` for a
real-time run, else on a ``VirtualClock`` (as fast as possible). The bench's kind and config
(BenchSpec) are looked up in drivers/registry.py, which opens the bench; the worker activates
it, starts the run's clock and runs the loop:

- ``emulated``: the in-process emulated bench (drivers/profile_bench.py), either clock;
- ``can``: CiA 402 drives and DBC sensors on a real bus (drivers/can/), configured by the bench's
  config JSON (CanBenchConfig's fields: interface, channel, bitrate, node ids, ...);
- ``emulated-can``: the same CAN bench against emulated nodes in a child process of the
  worker's on the unix bus (or in its own process on python-can's virtual bus;
  drivers/can/rehearsal.py), for demos and CI.

A CAN bench runs in real time only (a run asked for as fast as possible runs in real time, and
an event says so). The kind and config come from the server — the ``Welcome``'s ``kind`` and
``config``, or a ``Start``'s ``bench``, ``{"kind": ..., "config": {...}}`` — or, for a server
that sends neither, from the worker's command line (``--kind``, ``--config``); the default is
``emulated``.

The messages are app/protocol.py's (Hello, Started, Frames, RunEvent, CanLog, Done, Heartbeat
one way; Welcome, Reject, Start, Abort, EStop, Shutdown the other). A CAN run's bus log is
written to a temporary file during the run (drivers/can/bus_log.py) and sent in ``CanLog``
pieces after it, before its ``Done``; the server stores it with the run. ``Done.metrics``
holds a real-time run's lateness (RealTimeClock's ``as_metrics()``) and on a CAN bench the
``can_*`` counters of drivers/can/bench.can_metrics. Before a real-time run, and once when it
starts, the worker checks its computer for real-time operation (app/realtime_host.py:
PREEMPT_RT, isolated CPUs, SCHED_FIFO and memory-lock permission, the CPU governor) and logs
what is missing; a run gets the same lines as ``start`` events. ``run_test`` itself reports
through an in-process callback of tuples without the run id (``("started", t0)``,
``("frames", rows)``, ``("event", time, kind, message)``), which ``_Worker.send_for`` turns
into those messages.

Two threads keep the loop away from the network: a reader sets what the loop's
``stop_request`` returns (polled every upper step, 10 ms), a sender pickles and sends what the
loop queues (the loop never waits on a socket). If the connection breaks, the running test is
stopped (the bench ramps its torque down) and the worker exits.

The stop does not depend on the loop: on an ``EStop`` or ``Abort`` the reader also stops the
bench itself (``Bench.halt()``, thread-safe: the emulated bench's flag, the CAN drives' shutdown
sent from the reader's thread) and answers ``Stopped``; the server kills a worker that does not
answer in time (app/scheduler/supervisor.py). A *memory* thread reads the worker's resident
size (/proc/self/statm) every MEMORY_PERIOD; above the cap (TRACKBENCH_WORKER_MEMORY_MB) the
run ends failed with the reason, and a loop that does not end then is ended with the process.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from multiprocessing.connection import Client, Connection
from pathlib import Path
from typing import Any

from app import protocol
from app.chamber_run import chamber_for_run
from app.protocol import (
    Abort,
    CanLog,
    Done,
    EStop,
    Frames,
    Heartbeat,
    Hello,
    Reject,
    RunEvent,
    Shutdown,
    Start,
    Started,
    Stopped,
    Welcome,
)
from app.realtime_host import host_warnings, read_host_facts
from app.settings import Settings, load_settings
from core.bench_interface import Bench, VirtualClock
from core.loop import TRACE_COLUMNS, LoopEvent, run_loop
from core.profiles import TestProfile, preset, profile_from_dict
from core.realtime_clock import RealTimeClock
from drivers.can.bench import CanDrives
from drivers.profile_bench import emulated_bench_for
from drivers.registry import BenchSpec, worker_kind_names

logger = logging.getLogger(__name__)

FRAME_INTERVAL = 0.05  # s of loop time per frames message
HEARTBEAT_INTERVAL = 1.0  # s without anything to send before a heartbeat
CONNECT_TIMEOUT = 30.0  # s to keep retrying a refused connection (the server starting up)
HELLO_TIMEOUT = 10.0  # s to wait for the server's answer to the hello
CAN_LOG_PIECE = 1 << 20  # bytes of the bus log per CanLog message
RECONNECT_BACKOFF = (1.0, 30.0)  # s: first and longest wait before reconnecting after a loss
BENCH_KINDS = worker_kind_names()  # drivers/registry.py: the kinds a worker can drive
MEMORY_PERIOD = 0.25  # s between looks at the worker's resident size
MEMORY_END_GRACE = 2.0  # s a loop has to end after the cap stopped it, before the process does
PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")


def resident_bytes() -> int:
    """This process's resident set size (Linux /proc/self/statm: pages, the second field)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * PAGE_SIZE


class _Worker:
    """One connection's worth of worker: the reader and sender threads and the run loop."""

    def __init__(self, conn: Connection, bench_name: str, bench: BenchSpec | None = None,
                 bench_info: Mapping[str, Any] | None = None,
                 memory_cap: int | None = None) -> None:
        self.conn = conn
        self.bench_name = bench_name
        self.bench = bench  # from the command line, if the server does not say
        self.bench_info = bench_info  # the server's welcome info
        self.commands: queue.Queue[tuple[int, Start] | None] = queue.Queue()
        self.outbox: queue.Queue[protocol.WorkerMessage | None] = queue.Queue()
        self.lost = threading.Event()
        self.shutdown = False
        self._lock = threading.Lock()
        self._starts = 0  # start commands received so far (each run's sequence number)
        self._estop: tuple[int, str] | None = None  # (runs it stops: seq <= this, reason)
        self._aborts: dict[int, str] = {}  # run id -> reason
        self.memory_cap = memory_cap  # bytes of resident memory (None: no cap)
        self._running: int | None = None  # the run the loop executes
        self._device: Bench | None = None  # its bench, once activated (halt() target)

    # threads

    def read_commands(self) -> None:
        while True:
            try:
                message = protocol.receive(self.conn, protocol.SERVER_MESSAGES)
            except (EOFError, OSError) as exc:
                self._lose(f"connection to the server closed ({type(exc).__name__})")
                return
            except protocol.ProtocolError as exc:
                logger.warning("ignoring a message from the server: %s", exc)
                continue
            if not self._command(message):
                return

    def _command(self, message: protocol.ServerMessage) -> bool:
        with self._lock:
            if isinstance(message, Start):
                self._starts += 1
                self.commands.put((self._starts, message))
            elif isinstance(message, Abort):
                self._aborts[message.run_id] = f"abort: by {message.user}"
            elif isinstance(message, EStop):
                self._estop = (self._starts, f"estop: by {message.user}")
            elif isinstance(message, Shutdown):
                self._estop = (self._starts, "abort: worker shutting down")
                self.shutdown = True
                self.commands.put(None)
                return False
            else:
                logger.warning("ignoring a %s outside the hello", type(message).__name__)
                return True
        if isinstance(message, Abort):
            self._stop_now(message.run_id, f"abort: by {message.user}")
        elif isinstance(message, EStop):
            self._stop_now(None, f"estop: by {message.user}")
        return True

    def _stop_now(self, run_id: int | None, reason: str) -> None:
        """Stop the bench from this thread, not the loop's (which may be stuck), and confirm
        it with ``Stopped``: an e-stop stops whatever runs, an abort only its run."""
        with self._lock:
            running, device = self._running, self._device
        if run_id is not None and run_id != running:
            detail = "the run was not running on the worker"
        elif device is None:
            detail = "no bench active (the run stops before its first step)" \
                if running is not None else "no run was running"
        else:
            try:
                detail = device.halt()
            except Exception as exc:  # the loop's own stop still follows
                logger.exception("stopping the bench from the reader failed")
                detail = f"halt failed ({type(exc).__name__}: {exc})"
        stopped = running if run_id is None or run_id == running else run_id
        self.send(Stopped(stopped, reason, time.time(), detail))

    def watch_memory(self) -> None:
        """End the run whose worker grew above the cap (see the module docstring)."""
        while not self.lost.is_set() and not self.shutdown:
            time.sleep(MEMORY_PERIOD)
            with self._lock:
                run_id = self._running
            if run_id is None or self.memory_cap is None:
                continue
            rss = resident_bytes()
            if rss > self.memory_cap:
                self._over_memory(run_id, rss)

    def _over_memory(self, run_id: int, rss: int) -> None:
        reason = (f"fault: worker memory {rss / 2**20:.0f} MiB above its cap of "
                  f"{self.memory_cap / 2**20:.0f} MiB (TRACKBENCH_WORKER_MEMORY_MB)")
        logger.error("run %d: %s", run_id, reason)
        with self._lock:
            self._aborts[run_id] = reason
            device = self._device
        if device is not None:
            try:
                device.halt()
            except Exception:  # the loop's own stop still follows
                logger.exception("stopping the bench above the memory cap failed")
        deadline = time.monotonic() + MEMORY_END_GRACE
        while time.monotonic() < deadline:
            with self._lock:
                if self._running != run_id:
                    return  # the loop saw the reason and ended the run
            time.sleep(0.05)
        # the loop is stuck (allocating, computing): the run ends here, with the process
        self.send(RunEvent(run_id, 0.0, "fault", f"{reason}; the loop did not end, the worker "
                                                 f"exits"))
        self.send(Done(run_id, "failed", None))
        self.outbox.put(None)
        time.sleep(1.0)  # the sender's last messages
        os._exit(3)

    def send_messages(self) -> None:
        while True:
            try:
                message = self.outbox.get(timeout=HEARTBEAT_INTERVAL)
            except queue.Empty:
                message = Heartbeat()
            if message is None:
                return
            try:
                protocol.send(self.conn, message)
            except (OSError, ValueError) as exc:
                self._lose(f"sending to the server failed ({type(exc).__name__}: {exc})")
                return

    def _lose(self, reason: str) -> None:
        if not self.lost.is_set():
            if not self.shutdown:
                logger.error("%s", reason)
            self.lost.set()
            self.commands.put(None)

    def send(self, message: protocol.WorkerMessage) -> None:
        if not self.lost.is_set():
            self.outbox.put(message)

    def stop_request(self, seq: int, run_id: int) -> Callable[[], str | None]:
        def why() -> str | None:
            if self.lost.is_set():
                return "abort: connection to the server lost"
            estop = self._estop
            if estop is not None and seq <= estop[0]:
                return estop[1]
            return self._aborts.get(run_id)

        return why

    # runs

    def serve(self) -> int:
        threads = [threading.Thread(target=self.read_commands, name="worker-reader", daemon=True),
                   threading.Thread(target=self.send_messages, name="worker-sender", daemon=True),
                   threading.Thread(target=self.watch_memory, name="worker-memory", daemon=True)]
        for thread in threads:
            thread.start()
        while True:
            command = self.commands.get()
            if command is None:
                break
            self.execute(*command)
        self.outbox.put(None)
        threads[1].join(timeout=5.0)
        return 0 if self.shutdown else 1

    def execute(self, seq: int, start: Start) -> None:
        run_id = start.run_id
        try:
            profile = profile_from_dict(start.profile)
        except ValueError as exc:
            self._fail(run_id, f"invalid profile: {exc}")
            return
        try:
            bench = BenchSpec.from_info(start.bench or self.bench_info, self.bench)
        except ValueError as exc:
            self._fail(run_id, f"invalid bench configuration: {exc}")
            return
        if self.memory_cap is not None and (rss := resident_bytes()) > self.memory_cap:
            self._fail(run_id, f"worker memory {rss / 2**20:.0f} MiB above its cap of "
                               f"{self.memory_cap / 2**20:.0f} MiB (TRACKBENCH_WORKER_MEMORY_MB)")
            return
        frame_interval = FRAME_INTERVAL if start.frame_interval is None else start.frame_interval
        with self._lock:
            self._running = run_id
        try:  # a CAN bench's bus log: written here during the run, sent to the server after it
            with tempfile.TemporaryDirectory(prefix="trackbench-canlog-") as directory:
                can_log = Path(directory) / f"run-{run_id}.blf"
                status, lateness = run_test(
                    profile, start.realtime, self.send_for(run_id),
                    self.stop_request(seq, run_id), frame_interval=frame_interval, bench=bench,
                    can_log=can_log, on_bench=self._bench_active,
                )
                self.send_can_log(run_id, can_log)
        finally:
            with self._lock:
                self._running = self._device = None
        self.send(Done(run_id, status, lateness))
        with self._lock:
            self._aborts.pop(run_id, None)

    def send_can_log(self, run_id: int, path: Path) -> None:
        """The run's bus log (if its bench wrote one) in CanLog pieces."""
        if not path.exists():
            return
        with path.open("rb") as file:
            for seq, piece in enumerate(iter(lambda: file.read(CAN_LOG_PIECE), b"")):
                self.send(CanLog(run_id, seq, piece))

    def _bench_active(self, device: Bench | None) -> None:
        with self._lock:
            self._device = device

    def _fail(self, run_id: int, message: str) -> None:
        self.send(RunEvent(run_id, 0.0, "fault", message))
        self.send(Done(run_id, "failed", None))

    def send_for(self, run_id: int) -> Callable[[tuple], None]:
        """run_test's callback: its tuples as the messages of run ``run_id``."""
        def send(message: tuple) -> None:
            kind = message[0]
            if kind == "started":
                self.send(Started(run_id, message[1]))
            elif kind == "frames":
                self.send(Frames(run_id, message[1]))
            else:  # "event"
                self.send(RunEvent(run_id, *message[1:]))

        return send


def run_test(
    profile: TestProfile,
    realtime: bool,
    send: Callable[[tuple], None],
    stop_request: Callable[[], str | None] | None = None,
    *,
    frame_interval: float = FRAME_INTERVAL,
    bench: BenchSpec | None = None,
    can_log: Path | None = None,
    on_bench: Callable[[Bench | None], None] | None = None,
) -> tuple[str, dict[str, Any] | None]:
    """Run ``profile`` on a fresh ``bench`` (default: emulated); return (status, metrics or
    None): a real-time run's lateness, and on a CAN bench its ``can_*`` counters. A CAN bench
    records its bus traffic to ``can_log`` (.blf or .asc; complete when this returns).

    ``send`` gets ``("started", t0)``, ``("frames", rows)`` and ``("event", time, kind,
    message)`` tuples as they happen (the run id is the caller's to add). ``on_bench`` gets
    the bench once it is active and None before it is closed (the worker's stop path).
    """
    spec = bench or BenchSpec()
    dt = profile.control.lower_period
    block_steps = max(1, round(frame_interval / dt))
    notes = spec.notes(profile, realtime)
    realtime = realtime or spec.entry.realtime_only
    clock: RealTimeClock | VirtualClock
    if realtime:
        clock = RealTimeClock(period=dt)
        for warning in host_warnings(read_host_facts()):  # kept with the run as start events
            logger.warning("real-time host: %s", warning)
            send(("event", 0.0, "start", f"real-time host: {warning}"))
    else:
        clock = VirtualClock()
        send(("started", None))
    for note in notes:
        send(("event", 0.0, "start", note))

    def event(e: LoopEvent) -> None:
        send(("event", e.time, e.kind, e.message))

    with ExitStack() as stack:  # the chamber first: conditioning may take hours
        chamber = stack.enter_context(chamber_for_run(
            spec.chamber, profile, realtime, stop_request,
            lambda kind, message: send(("event", 0.0, kind, message))))
        if chamber.ended is not None:
            return chamber.ended[0], None
        try:  # configure, then activate (a CAN bench's bring-up): not counted as lateness
            device = stack.enter_context(spec.open(profile, clock))
            if can_log is not None and isinstance(device, CanDrives):
                device.record_bus(can_log)
            device.activate()
            if on_bench is not None:
                on_bench(device)
                stack.callback(on_bench, None)
        except Exception as exc:
            logger.exception("could not set up the %s bench", spec.kind)
            send(("event", 0.0, "fault", f"bench setup failed: {type(exc).__name__}: {exc}"))
            return "failed", None
        started = False  # the real-time clock's run, started by the loop before its first wait

        def start_clock() -> None:  # the run's time 0, for the loop and the plant
            nonlocal started
            clock.start_run(reset_time=True)
            started = True
            send(("started", time.time() - clock.now()))

        try:
            chamber.start()
            result = run_loop(
                profile, device, clock, stop_request=chamber.stop_request,
                environment=chamber.environment,
                on_block=lambda rows: send(("frames", rows)), block_steps=block_steps,
                on_event=event, keep_trace=False,
                on_start=start_clock if isinstance(clock, RealTimeClock) else None,
            )  # fmt: skip
            status = result.status
        except Exception:  # run_loop stopped the bench and sent a fault event already
            logger.exception("run failed")
            status = "failed"
        finally:
            lateness = clock.end_run().as_metrics() if started else None  # type: ignore[union-attr]
        metrics = spec.entry.metrics(device)
    return status, None if lateness is None else {**lateness, **metrics}


def warm_up() -> None:
    """Two 50 ms runs in virtual time: numba's cache load and first-call costs before a real run.

    Once with the emulated bench's compiled periods, once every period through read() and
    write(), as on a CAN bench or any bench in real time: that path's kernels (LowerLayer.cycle)
    would otherwise load from numba's cache in the run's first period (3-7 ms, two or three
    overruns at the start of every real-time run at 500 Hz).
    """
    profile = preset("straight").replace(
        duration=0.05, segments=[{"start": 0.0, "end": 0.05, "speed": 5.0}], stable_phase=None
    )
    for compiled_periods in (True, False):
        clock = VirtualClock()
        run_loop(profile, emulated_bench_for(profile, clock), clock, keep_trace=False,
                 compiled_periods=compiled_periods)


def connect(address: tuple[str, int], authkey: bytes, timeout: float) -> Connection:
    """Connect, retrying a refused connection for ``timeout`` s (the server may be starting)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return Client(address, authkey=authkey)
        except (ConnectionRefusedError, FileNotFoundError):
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.5)


def main(
    bench_name: str,
    address: tuple[str, int],
    authkey: bytes,
    *,
    connect_timeout: float = CONNECT_TIMEOUT,
    bench: BenchSpec | None = None,
    memory_cap: int | None = None,
) -> int:
    """Serve ``bench_name`` for the server at ``address`` until it says shutdown (exit 0) or
    the connection is lost (1); 2 if it cannot connect or is rejected. The worker warms up
    first, so that it is ready for a run when it says hello. ``bench`` is the bench's kind
    and config if the server's welcome does not say (default: emulated); ``memory_cap`` the
    bytes of resident memory above which a run ends failed."""
    warm_up()
    try:
        conn = connect(address, authkey, connect_timeout)
    except OSError as exc:
        logger.error("cannot connect to %s:%d: %s", *address, exc)
        return 2
    except Exception as exc:  # multiprocessing.AuthenticationError: a wrong key
        logger.error("server at %s:%d refused the connection: %s", *address, exc)
        return 2
    with conn:
        protocol.send(conn, Hello(bench_name, tuple(TRACE_COLUMNS), os.getpid(),
                                  os.uname().nodename, (bench or BenchSpec()).kind))
        reply = _answer_to_hello(conn)
        if not isinstance(reply, Welcome):
            logger.error("server did not take bench %r: %s", bench_name, reply)
            return 2
        info = reply.bench_info()
        try:
            kind = BenchSpec.from_info(info, bench).kind
        except ValueError as exc:  # each run then fails with this reason
            logger.error("bench %r: invalid bench configuration: %s", bench_name, exc)
            kind = "invalid"
        logger.info("bench %r (%s): connected to %s:%d", bench_name, kind, *address)
        return _Worker(conn, bench_name, bench, info, memory_cap).serve()


def _answer_to_hello(conn: Connection) -> Welcome | str:
    """The server's Welcome, else why not (its Reject's reason, a timeout, a broken link)."""
    try:
        if not conn.poll(HELLO_TIMEOUT):
            return "no answer to the hello"
        reply = protocol.receive(conn, (Welcome, Reject))
    except (EOFError, OSError) as exc:
        return f"connection closed ({type(exc).__name__})"
    except protocol.ProtocolError as exc:
        return str(exc)
    return reply if isinstance(reply, Welcome) else f"rejected: {reply.reason}"


def bench_spec_from_args(kind: str | None, config: str | None) -> BenchSpec | None:
    """``--kind`` and ``--config`` (JSON text or ``@FILE``) as a BenchSpec; None if neither."""
    if kind is None and config is None:
        return None
    data: Any = {}
    if config is not None:
        text = config
        if config.startswith("@"):
            try:
                text = Path(config[1:]).read_text()
            except OSError as exc:
                raise ValueError(f"--config: cannot read {config[1:]}: {exc}") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--config: not valid JSON ({exc})") from exc
    kind = kind or "emulated"
    if kind not in BENCH_KINDS:  # a virtual bench runs nothing: no worker drives one
        raise ValueError(f"bench kind: must be one of {', '.join(BENCH_KINDS)}, got {kind!r}")
    return BenchSpec(kind, data)


def run_worker(bench_name: str | None, address: tuple[str, int] | None, *,
               kind: str | None = None, config: str | None = None,
               settings: Settings | None = None, reconnect: bool = True) -> int:
    """The one worker entry point, behind ``trackbench worker`` and ``python -m app.worker``:
    serve ``bench_name`` for the server at ``address`` (see ``main``), the shared key from
    $TRACKBENCH_WORKER_KEY; ``kind`` and ``config`` as ``--kind``/``--config`` take them
    (``bench_spec_from_args``). ValueError naming what is missing or bad.

    With ``reconnect`` (``trackbench worker`` without ``--no-reconnect``), a worker that lost
    its server (a network cut, a server restart) connects again, waiting RECONNECT_BACKOFF
    between attempts, until the server tells it to shut down; one that never got in (no
    server, a wrong key, an unknown bench) still exits 2. The server's own local workers are
    started with ``--no-reconnect``: the server respawns those."""
    settings = settings if settings is not None else load_settings()
    if not bench_name or address is None:
        raise ValueError("--bench and --connect are needed (or $TRACKBENCH_BENCH, "
                         "$TRACKBENCH_CONNECT)")
    key = settings.worker_key_bytes
    if key is None:
        raise ValueError("the environment variable TRACKBENCH_WORKER_KEY (the shared key) is "
                         "not set")
    bench = bench_spec_from_args(kind, config)
    logging.basicConfig(level=logging.INFO,
                        format=f"worker {bench_name}: %(levelname)s %(message)s")
    for warning in host_warnings(read_host_facts()):  # once at start; again with each run
        logger.warning("real-time host: %s", warning)
    memory_cap = settings.worker_memory_mb * 2**20
    code = main(bench_name, address, key, bench=bench, memory_cap=memory_cap)
    losses = 0
    while reconnect and code != 0 and (code == 1 or losses):  # 1: it was connected and lost it
        first, longest = RECONNECT_BACKOFF
        wait = min(longest, first * 2 ** losses)
        losses += 1
        logger.info("reconnecting to %s:%d in %.0f s", *address, wait)
        time.sleep(wait)
        code = main(bench_name, address, key, bench=bench, memory_cap=memory_cap)
        if code == 1:
            losses = 0  # it was connected again: the next loss starts the backoff afresh
    return code


def cli(argv: Sequence[str] | None = None) -> int:
    """``python -m app.worker ARGS``: exactly ``trackbench worker ARGS`` (the same parser)."""
    from app.cli import main as trackbench  # the command line's top; imported when run

    return trackbench(["worker", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(cli())

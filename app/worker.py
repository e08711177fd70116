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
- ``emulated-can``: the same CAN bench against emulated nodes on python-can's virtual bus
  (drivers/can/rehearsal.py), for demos and CI.

A CAN bench runs in real time only (a run asked for as fast as possible runs in real time, and
an event says so). The kind and config come from the server — the welcome's info or a start's
options, ``{"kind": ..., "config": {...}}`` — or, for a server that sends neither, from the
worker's command line (``--kind``, ``--config``); the default is ``emulated``.

Protocol (pickled tuples):

- worker → server: ``("hello", bench, info)`` (info: pid, host and the kind it was started
  with); ``("heartbeat",)`` after a second with nothing else to send; per run
  ``("started", run_id, t0)`` (t0: ``time.time()`` at loop time 0 of a real-time run, else
  None), ``("frames", run_id, rows)`` every ``frame_interval`` s of loop time (rows in
  ``CHANNEL_NAMES`` order), ``("event", run_id, time, kind, message)``, and
  ``("done", run_id, status, metrics_or_None)`` (a real-time run's lateness, RealTimeClock's
  ``as_metrics()``, and on a CAN bench the ``can_*`` counters of drivers/can/bench.can_metrics).
- server → worker: ``("start", run_id, profile_dict, realtime[, options])`` (options:
  ``{"frame_interval": s, "bench": {"kind": ..., "config": {...}}}``, each optional),
  ``("abort", run_id, user)``, ``("estop", user)``, ``("shutdown",)``. The server answers the
  hello with ``("welcome", info)`` (info: ``{"bench": name}``, optionally ``"kind"`` and
  ``"config"``) or ``("reject", reason)``.

Two threads keep the loop away from the network: a reader sets what the loop's
``stop_request`` returns (polled every upper step, 10 ms), a sender pickles and sends what the
loop queues (the loop never waits on a socket). If the connection breaks, the running test is
stopped (the bench ramps its torque down) and the worker exits.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from multiprocessing.connection import Client, Connection
from pathlib import Path
from typing import Any

from core.bench_interface import VirtualClock
from core.loop import CHANNEL_NAMES, Event, run_loop
from core.profiles import TestProfile, preset, profile_from_dict
from core.realtime_clock import RealTimeClock
from drivers.profile_bench import emulated_bench_for
from drivers.registry import BenchSpec, kind_names

logger = logging.getLogger(__name__)

WORKER_KEY_ENV = "TRACKBENCH_WORKER_KEY"
FRAME_INTERVAL = 0.05  # s of loop time per frames message
HEARTBEAT_INTERVAL = 1.0  # s without anything to send before a heartbeat
CONNECT_TIMEOUT = 30.0  # s to keep retrying a refused connection (the server starting up)
HELLO_TIMEOUT = 10.0  # s to wait for the server's answer to the hello
BENCH_KINDS = kind_names()  # drivers/registry.py: BenchSpec, how each kind is opened


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` as a (host, port) tuple; ValueError naming the problem."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--connect: expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


class _Worker:
    """One connection's worth of worker: the reader and sender threads and the run loop."""

    def __init__(self, conn: Connection, bench_name: str, bench: BenchSpec | None = None,
                 bench_info: Mapping[str, Any] | None = None) -> None:
        self.conn = conn
        self.bench_name = bench_name
        self.bench = bench  # from the command line, if the server does not say
        self.bench_info = bench_info  # the server's welcome info
        self.commands: queue.Queue[tuple | None] = queue.Queue()
        self.outbox: queue.Queue[tuple | None] = queue.Queue()
        self.lost = threading.Event()
        self.shutdown = False
        self._lock = threading.Lock()
        self._starts = 0  # start commands received so far (each run's sequence number)
        self._estop: tuple[int, str] | None = None  # (runs it stops: seq <= this, reason)
        self._aborts: dict[int, str] = {}  # run id -> reason

    # threads

    def read_commands(self) -> None:
        while True:
            try:
                message = self.conn.recv()
            except (EOFError, OSError) as exc:
                self._lose(f"connection to the server closed ({type(exc).__name__})")
                return
            if not self._command(message):
                return

    def _command(self, message: tuple) -> bool:
        kind = message[0] if isinstance(message, tuple) and message else None
        with self._lock:
            if kind == "start":
                self._starts += 1
                self.commands.put((self._starts, *message[1:]))
            elif kind == "abort":
                self._aborts[message[1]] = f"abort: by {message[2]}"
            elif kind == "estop":
                self._estop = (self._starts, f"estop: by {message[1]}")
            elif kind == "shutdown":
                self.shutdown = True
                self._estop = (self._starts, "abort: worker shutting down")
                self.commands.put(None)
                return False
            else:
                logger.warning("ignoring an unknown command %r", kind)
        return True

    def send_messages(self) -> None:
        while True:
            try:
                message = self.outbox.get(timeout=HEARTBEAT_INTERVAL)
            except queue.Empty:
                message = ("heartbeat",)
            if message is None:
                return
            try:
                self.conn.send(message)
            except (OSError, ValueError) as exc:
                self._lose(f"sending to the server failed ({type(exc).__name__}: {exc})")
                return

    def _lose(self, reason: str) -> None:
        if not self.lost.is_set():
            if not self.shutdown:
                logger.error("%s", reason)
            self.lost.set()
            self.commands.put(None)

    def send(self, message: tuple) -> None:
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
                   threading.Thread(target=self.send_messages, name="worker-sender", daemon=True)]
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

    def execute(self, seq: int, run_id: int, spec: dict, realtime: bool,
                options: dict | None = None) -> None:
        options = options or {}
        try:
            profile = profile_from_dict(spec)
        except ValueError as exc:
            self.send(("event", run_id, 0.0, "fault", f"invalid profile: {exc}"))
            self.send(("done", run_id, "failed", None))
            return
        try:
            bench = BenchSpec.from_info(options.get("bench") or self.bench_info, self.bench)
        except ValueError as exc:
            self.send(("event", run_id, 0.0, "fault", f"invalid bench configuration: {exc}"))
            self.send(("done", run_id, "failed", None))
            return
        frame_interval = float(options.get("frame_interval", FRAME_INTERVAL))
        status, lateness = run_test(
            profile, realtime, self.send_for(run_id), self.stop_request(seq, run_id),
            frame_interval=frame_interval, bench=bench,
        )
        self.send(("done", run_id, status, lateness))
        with self._lock:
            self._aborts.pop(run_id, None)

    def send_for(self, run_id: int) -> Callable[[tuple], None]:
        def send(message: tuple) -> None:
            self.send((message[0], run_id, *message[1:]))

        return send


def run_test(
    profile: TestProfile,
    realtime: bool,
    send: Callable[[tuple], None],
    stop_request: Callable[[], str | None] | None = None,
    *,
    frame_interval: float = FRAME_INTERVAL,
    bench: BenchSpec | None = None,
) -> tuple[str, dict[str, Any] | None]:
    """Run ``profile`` on a fresh ``bench`` (default: emulated); return (status, metrics or
    None): a real-time run's lateness, and on a CAN bench its ``can_*`` counters.

    ``send`` gets ``("started", t0)``, ``("frames", rows)`` and ``("event", time, kind,
    message)`` tuples as they happen (the run id is the caller's to add).
    """
    spec = bench or BenchSpec()
    dt = profile.control.lower_period
    block_steps = max(1, round(frame_interval / dt))
    notes = spec.notes(profile, realtime)
    realtime = realtime or spec.entry.realtime_only
    clock: RealTimeClock | VirtualClock
    if realtime:
        clock = RealTimeClock(period=dt)
    else:
        clock = VirtualClock()
        send(("started", None))
    for note in notes:
        send(("event", 0.0, "start", note))

    def event(e: Event) -> None:
        send(("event", e.time, e.kind, e.message))

    with ExitStack() as stack:
        try:  # configure, then activate (a CAN bench's bring-up): not counted as lateness
            device = stack.enter_context(spec.open(profile, clock))
            device.activate()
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
            result = run_loop(
                profile, device, clock, stop_request=stop_request,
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
    """A 50 ms run in virtual time: numba's cache load and first-call costs before a real run."""
    profile = preset("straight").replace(
        duration=0.05, segments=[{"start": 0.0, "end": 0.05, "speed": 5.0}], stable_phase=None
    )
    clock = VirtualClock()
    run_loop(profile, emulated_bench_for(profile, clock), clock, keep_trace=False)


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
) -> int:
    """Serve ``bench_name`` for the server at ``address`` until it says shutdown (exit 0) or
    the connection is lost (1); 2 if it cannot connect or is rejected. The worker warms up
    first, so that it is ready for a run when it says hello. ``bench`` is the bench's kind
    and config if the server's welcome does not say (default: emulated)."""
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
        conn.send(("hello", bench_name, {"pid": os.getpid(), "host": os.uname().nodename,
                                         "kind": (bench or BenchSpec()).kind,
                                         "channels": list(CHANNEL_NAMES)}))
        try:
            reply = conn.recv() if conn.poll(HELLO_TIMEOUT) else ("no answer to the hello",)
        except (EOFError, OSError) as exc:
            reply = (f"connection closed ({type(exc).__name__})",)
        if reply[0] != "welcome":
            logger.error("server did not take bench %r: %s", bench_name, reply)
            return 2
        info = reply[1] if len(reply) > 1 and isinstance(reply[1], Mapping) else None
        try:
            kind = BenchSpec.from_info(info, bench).kind
        except ValueError as exc:  # each run then fails with this reason
            logger.error("bench %r: invalid bench configuration: %s", bench_name, exc)
            kind = "invalid"
        logger.info("bench %r (%s): connected to %s:%d", bench_name, kind, *address)
        return _Worker(conn, bench_name, bench, info).serve()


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
    return BenchSpec(kind or "emulated", data)


def cli(argv: Sequence[str] | None = None) -> int:
    """``python -m app.worker --bench NAME --connect HOST:PORT``; the key from the env."""
    parser = argparse.ArgumentParser(prog="app.worker", description=__doc__.splitlines()[0])
    parser.add_argument("--bench", required=True, help="the bench this worker drives")
    parser.add_argument("--connect", required=True, help="the server's worker port, HOST:PORT")
    parser.add_argument("--kind", choices=BENCH_KINDS,
                        help="the bench's kind if the server does not say (default emulated)")
    parser.add_argument("--config", default=None,
                        help="the bench's config: a JSON object, or @FILE holding one")
    args = parser.parse_args(argv)
    key = os.environ.get(WORKER_KEY_ENV)
    if not key:
        parser.error(f"the environment variable {WORKER_KEY_ENV} (the shared key) is not set")
    try:
        address = parse_address(args.connect)
        bench = bench_spec_from_args(args.kind, args.config)
    except ValueError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=logging.INFO,
                        format=f"worker {args.bench}: %(levelname)s %(message)s")
    return main(args.bench, address, key.encode(), bench=bench)


if __name__ == "__main__":
    sys.exit(cli())

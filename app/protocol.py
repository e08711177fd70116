"""The messages between the server's scheduler and a bench worker, and how they cross the wire.

The link is a ``multiprocessing.connection`` (authenticated with the shared worker key, so a
worker may run on another machine); each message is one of the frozen dataclasses below,
pickled. Pickle is kept because both ends are the same trackbench version behind the key and a
block of frames (a list of float tuples) pickles fast; ``decode`` still checks that what
arrived is a message of the expected direction with fields of the declared types, so a peer of
another version gets a clear log line, not a crash of the thread that reads it.

Worker → server: ``Hello`` (first), then ``Heartbeat`` after a second with nothing else to
send, and per run ``Started``, ``Frames`` (every ``frame_interval`` s of loop time), ``RunEvent``,
on a CAN bench ``CanLog`` (the bus log, in pieces, once the run ended) and ``Done``. Server →
worker: ``Welcome`` or ``Reject`` (the answer to the hello), then
``Start``, ``Abort``, ``EStop`` and ``Shutdown``.
"""

from __future__ import annotations

import pickle
import types
import typing
from dataclasses import dataclass, fields
from multiprocessing.connection import Connection
from typing import Any, Union

# -- worker → server ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """The worker's first message: the bench it drives and what it records."""

    bench: str
    channels: tuple[str, ...]  # the trace's columns in order (core.loop.TRACE_COLUMNS)
    pid: int = 0
    host: str = ""
    kind: str = "emulated"  # the kind it was started with (the server's welcome may override)

    def info(self) -> dict[str, Any]:
        """What the server shows of this worker (a bench's status)."""
        return {"pid": self.pid, "host": self.host, "kind": self.kind,
                "channels": list(self.channels)}


@dataclass(frozen=True)
class Heartbeat:
    """Sent after a second with nothing else to send: the worker is alive."""


@dataclass(frozen=True)
class Started:
    """A run's loop started; ``t0`` is ``time.time()`` at loop time 0 of a real-time run."""

    run_id: int
    t0: float | None


@dataclass(frozen=True)
class Frames:
    """Recorded rows (one per lower period, in ``core.loop.TRACE_COLUMNS`` order)."""

    run_id: int
    rows: list


@dataclass(frozen=True)
class RunEvent:
    """A loop event (``core.loop.LoopEvent``) of a run: start notes, trips, faults, stops."""

    run_id: int
    time: float  # s, on the loop's clock
    kind: str  # the loop's kind: "start", "end", "limit_trip", "fault", "abort", ...
    message: str


@dataclass(frozen=True)
class Done:
    """A run ended: its status and the worker's metrics (real-time lateness, ``can_*``)."""

    run_id: int
    status: str  # "completed", "aborted" or "failed"
    metrics: dict | None = None


@dataclass(frozen=True)
class CanLog:
    """A piece (``seq`` 0, 1, ...) of a CAN run's bus log, a BLF file (drivers/can/bus_log.py),
    sent after the run ends and before its ``Done``."""

    run_id: int
    seq: int
    data: bytes


# -- server → worker ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Welcome:
    """The server took the worker for ``bench``; ``kind`` and ``config`` say which bench it is
    (None: the worker's own command line decides)."""

    bench: str
    kind: str | None = None
    config: dict | None = None

    def bench_info(self) -> dict[str, Any] | None:
        """``{"kind": ..., "config": ...}`` as the worker's BenchSpec.from_info reads it."""
        return None if self.kind is None else {"kind": self.kind, "config": self.config or {}}


@dataclass(frozen=True)
class Reject:
    """The server did not take the worker, and why."""

    reason: str


@dataclass(frozen=True)
class Start:
    """Run ``profile`` (a TestProfile as JSON) now, in real time or as fast as possible."""

    run_id: int
    profile: dict
    realtime: bool
    frame_interval: float | None = None  # s of loop time per Frames (None: the worker's)
    bench: dict | None = None  # {"kind": ..., "config": ...} for this run (None: the welcome's)


@dataclass(frozen=True)
class Abort:
    """Stop that run (it ends aborted, its data kept)."""

    run_id: int
    user: str


@dataclass(frozen=True)
class EStop:
    """Emergency stop: the running run (and any started before this) ends aborted."""

    user: str


@dataclass(frozen=True)
class Shutdown:
    """Stop the running run and exit."""


WorkerMessage = Hello | Heartbeat | Started | Frames | RunEvent | CanLog | Done
ServerMessage = Welcome | Reject | Start | Abort | EStop | Shutdown
WORKER_MESSAGES: tuple[type, ...] = typing.get_args(WorkerMessage)
SERVER_MESSAGES: tuple[type, ...] = typing.get_args(ServerMessage)


# Each message's field types, resolved once (the annotations are strings here).
_FIELD_TYPES = {kind: typing.get_type_hints(kind) for kind in (*WORKER_MESSAGES, *SERVER_MESSAGES)}


class ProtocolError(ValueError):
    """What arrived is not a message of the expected kinds (another version, garbage)."""


# -- the wire -----------------------------------------------------------------------------------


def encode(message: WorkerMessage | ServerMessage) -> bytes:
    return pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)


def decode(data: bytes, expected: tuple[type, ...]) -> Any:
    """The message in ``data``; ProtocolError naming what is wrong if it is not one of
    ``expected`` with fields of their declared types."""
    try:
        message = pickle.loads(data)  # noqa: S301 # an authenticated peer (see the docstring)
    except Exception as exc:  # a class this version lacks, truncated data, garbage
        raise ProtocolError(f"undecodable message ({type(exc).__name__}: {exc})") from None
    if not isinstance(message, expected):
        names = ", ".join(kind.__name__ for kind in expected)
        raise ProtocolError(f"unexpected message {_short(message)} (expected one of {names})")
    check_fields(message)
    return message


def send(conn: Connection, message: WorkerMessage | ServerMessage) -> None:
    conn.send_bytes(encode(message))


def receive(conn: Connection, expected: tuple[type, ...]) -> Any:
    """The next message; EOFError/OSError if the connection is gone, ProtocolError if what
    came is not a message (the connection stays usable: the next one may be fine)."""
    return decode(conn.recv_bytes(), expected)


def check_fields(message: Any) -> None:
    """ProtocolError naming the first field whose value is not of its declared type."""
    hints = _FIELD_TYPES[type(message)]
    for item in fields(message):
        value = getattr(message, item.name, None)
        if not _conforms(value, hints[item.name]):
            raise ProtocolError(f"{type(message).__name__}.{item.name}: expected "
                                f"{_type_name(hints[item.name])}, got {_short(value)}")


def _conforms(value: Any, hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if origin in (Union, types.UnionType):
        return any(_conforms(value, arg) for arg in typing.get_args(hint))
    if origin is tuple:  # tuple[str, ...]
        (item, *_) = typing.get_args(hint)
        return isinstance(value, tuple) and all(_conforms(v, item) for v in value)
    if origin is not None:
        return isinstance(value, origin)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint)


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


__all__ = [item.__name__ for item in (*WORKER_MESSAGES, *SERVER_MESSAGES)] + [
    "SERVER_MESSAGES", "WORKER_MESSAGES", "ProtocolError", "ServerMessage", "WorkerMessage",
    "check_fields", "decode", "encode", "receive", "send",
]

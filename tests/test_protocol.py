"""app/protocol.py: every message survives the wire as it was sent, and what is not a message
of the expected direction (garbage, another version's tuples, a field of the wrong type) is
refused with a ProtocolError that says what is wrong."""

from __future__ import annotations

from multiprocessing import Pipe

import pytest

from app import protocol
from app.protocol import (
    SERVER_MESSAGES,
    WORKER_MESSAGES,
    Abort,
    CanLog,
    Done,
    EStop,
    Frames,
    Heartbeat,
    Hello,
    ProtocolError,
    Reject,
    RunEvent,
    Shutdown,
    Start,
    Started,
    Welcome,
)
from core.loop import TRACE_COLUMNS

pytestmark = pytest.mark.unit

WORKER_SAMPLES = [
    Hello("rig", TRACE_COLUMNS, pid=42, host="bench-pc", kind="can"),
    Heartbeat(),
    Started(7, 1.7e9),
    Started(7, None),
    Frames(7, [(t, *[1.5] * (len(TRACE_COLUMNS) - 1)) for t in (0.0, 0.001)]),
    RunEvent(7, 0.25, "limit_trip", "speed_l above 30 rad/s"),
    CanLog(7, 0, b"LOGG\x00\x01"),
    Done(7, "completed", {"lateness_p99": 1e-4, "can_bus_load": 0.35}),
    Done(7, "failed"),
]
SERVER_SAMPLES = [
    Welcome("rig", "emulated-can", {"bitrate": 1_000_000}),
    Welcome("rig"),
    Reject("unknown bench 'rig'"),
    Start(7, {"name": "straight", "duration": 1.0}, True, frame_interval=0.05,
          bench={"kind": "can", "config": {"channel": "can0"}}),
    Start(7, {"name": "straight"}, False),
    Abort(7, "alice"),
    EStop("alice"),
    Shutdown(),
]


def test_the_samples_cover_every_message() -> None:
    assert {type(m) for m in WORKER_SAMPLES} == set(WORKER_MESSAGES)
    assert {type(m) for m in SERVER_SAMPLES} == set(SERVER_MESSAGES)


@pytest.mark.parametrize("message", WORKER_SAMPLES + SERVER_SAMPLES, ids=repr)
def test_each_message_round_trips_over_a_connection(message: object) -> None:
    expected = WORKER_MESSAGES if type(message) in WORKER_MESSAGES else SERVER_MESSAGES
    ours, theirs = Pipe()
    protocol.send(ours, message)
    received = protocol.receive(theirs, expected)
    assert received == message and type(received) is type(message)


def test_a_message_of_the_other_direction_is_refused() -> None:
    with pytest.raises(ProtocolError, match=r"unexpected message Start\(.*expected one of "
                                            r"Hello, Heartbeat, Started, Frames, RunEvent, CanLog, "
                                            r"Done"):
        protocol.decode(protocol.encode(Start(1, {}, False)), WORKER_MESSAGES)
    with pytest.raises(ProtocolError, match="unexpected message Done"):
        protocol.decode(protocol.encode(Done(1, "completed")), SERVER_MESSAGES)


def test_an_older_versions_tuple_is_refused() -> None:
    ours, theirs = Pipe()
    ours.send(("frames", 7, [(0.0,)]))
    with pytest.raises(ProtocolError, match=r"unexpected message \('frames', 7"):
        protocol.receive(theirs, WORKER_MESSAGES)


def test_garbage_is_refused_and_the_connection_stays_usable() -> None:
    ours, theirs = Pipe()
    ours.send_bytes(b"\x80\x05 not a pickle")
    protocol.send(ours, Heartbeat())
    with pytest.raises(ProtocolError, match="undecodable message"):
        protocol.receive(theirs, WORKER_MESSAGES)
    assert protocol.receive(theirs, WORKER_MESSAGES) == Heartbeat()


@pytest.mark.parametrize(("message", "error"), [
    (Started("7", None), "Started.run_id: expected int, got '7'"),
    (Started(True, None), "Started.run_id: expected int, got True"),
    (RunEvent(7, "soon", "fault", "x"), "RunEvent.time: expected float, got 'soon'"),
    (Frames(7, "rows"), "Frames.rows: expected list, got 'rows'"),
    (Hello("rig", ["time"]), "Hello.channels: expected "),
    (Hello("rig", ("time", 3)), "Hello.channels: expected "),
    (Done(7, "completed", ["not", "a", "dict"]), "Done.metrics: expected "),
])  # fmt: skip
def test_a_field_of_the_wrong_type_is_named(message: object, error: str) -> None:
    with pytest.raises(ProtocolError, match=error.replace("(", r"\(")):
        protocol.decode(protocol.encode(message), WORKER_MESSAGES)


def test_an_int_is_a_float_but_not_the_other_way() -> None:
    assert protocol.decode(protocol.encode(RunEvent(7, 0, "start", "")), WORKER_MESSAGES)
    with pytest.raises(ProtocolError, match="Done.run_id"):
        protocol.decode(protocol.encode(Done(7.0, "completed")), WORKER_MESSAGES)

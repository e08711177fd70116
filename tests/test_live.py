"""The live hub: history for late joiners, decimation, slow subscribers dropped and told while
fast ones get everything, the end of a run, and bad arguments."""

from __future__ import annotations

import asyncio
import json
import threading

import numpy as np
import pytest

from app.live import HISTORY_CHUNK_SAMPLES, LiveHub, Subscription

pytestmark = pytest.mark.unit

RATE = 1000.0
RUN = 7


def frame(first: int, n: int) -> dict:
    """A frame of samples first..first+n-1 at 1 kHz; channel "x" is the sample index."""
    index = np.arange(first, first + n)
    return {"type": "frame", "run_id": RUN, "time": index / RATE,
            "channels": {"x": index.astype(float), "y": -index.astype(float)}, "t0": 123.0}


def publish_frames(hub: LiveHub, count: int, n: int = 100, first: int = 0) -> int:
    for k in range(count):
        hub.publish(RUN, frame(first + k * n, n))
    return first + count * n


def drain(sub: Subscription) -> list[dict]:
    """Everything queued for ``sub`` now (the run must have ended, or this waits)."""

    async def take() -> list[dict]:
        return [message async for message in sub]

    return asyncio.run(take())


def frames_of(messages: list[dict]) -> list[dict]:
    return [m for m in messages if m["type"] == "frame"]


def test_late_joiner_gets_state_events_and_the_last_seconds_then_live() -> None:
    hub = LiveHub(history_seconds=10.0)
    hub.publish(RUN, {"type": "state", "run_id": RUN, "state": "running"})
    hub.publish(RUN, {"type": "event", "run_id": RUN, "time": 0.0, "kind": "info",
                      "message": "start"})
    end = publish_frames(hub, 150)  # 15 s
    sub = hub.subscribe(RUN, max_queue=1000)
    publish_frames(hub, 2, first=end)
    hub.publish(RUN, {"type": "end", "run_id": RUN, "state": "completed"})

    messages = drain(sub)
    assert [m["type"] for m in messages[:2]] == ["state", "event"]
    history = [m for m in frames_of(messages) if m.get("history")]
    live = [m for m in frames_of(messages) if not m.get("history")]
    history_x = np.concatenate([m["channels"]["x"] for m in history])
    # the last ~10 s, contiguous up to the newest sample, in chunks that stay small
    assert history_x[-1] == end - 1
    assert np.all(np.diff(history_x) == 1)
    assert 10.0 <= len(history_x) / RATE <= 10.1
    assert max(len(m["time"]) for m in history) <= HISTORY_CHUNK_SAMPLES
    # then live, continuing where the history stopped, then the end
    live_x = np.concatenate([m["channels"]["x"] for m in live])
    assert np.array_equal(live_x, np.arange(end, end + 200))
    assert live[0]["t0"] == 123.0 and isinstance(live[0]["time"], list)
    assert messages[-1] == {"type": "end", "run_id": RUN, "state": "completed"}
    assert sub.done


def test_decimation_takes_every_kth_sample_of_the_run_across_frames() -> None:
    hub = LiveHub()
    sub = hub.subscribe(RUN, rate_hz=10.0, max_queue=1000, channels=["x"])
    first = 0
    for n in (30, 45, 7, 120, 98):  # frame sizes unrelated to the step of 100
        hub.publish(RUN, frame(first, n))
        first += n
    late = hub.subscribe(RUN, rate_hz=10.0, max_queue=1000)  # history decimated the same way
    hub.publish(RUN, {"type": "end", "run_id": RUN, "state": "completed"})

    for s in (sub, late):
        x = np.concatenate([m["channels"]["x"] for m in frames_of(drain(s))])
        assert np.array_equal(x, np.arange(0, first, 100))
    # channel selection: only the channels asked for
    assert set(frames_of(drain(hub.subscribe(RUN, channels=["x"])))[0]["channels"]) == {"x"}


def test_a_slow_subscriber_is_dropped_and_told_while_a_fast_one_gets_everything() -> None:
    hub = LiveHub()
    fast = hub.subscribe(RUN, max_queue=4)
    slow = hub.subscribe(RUN, max_queue=4)  # never read until the end
    received: list[dict] = []
    count = 200
    acks = threading.Semaphore(0)  # the fast consumer took one message

    def publisher() -> None:
        for k in range(count):
            hub.publish(RUN, frame(k * 10, 10))
            assert acks.acquire(timeout=10)  # paced by the fast consumer only
        hub.publish(RUN, {"type": "end", "run_id": RUN, "state": "completed"})

    async def consume() -> None:
        thread = threading.Thread(target=publisher)
        thread.start()
        async for message in fast:
            received.append(message)
            acks.release()
        thread.join(timeout=10)
        assert not thread.is_alive()

    asyncio.run(consume())
    x = np.concatenate([m["channels"]["x"] for m in frames_of(received)])
    assert np.array_equal(x, np.arange(count * 10))
    assert received[-1]["type"] == "end" and fast.dropped_total == 0

    # the slow one: told how many it lost, then the newest frames, then the end
    messages = drain(slow)
    assert messages[0] == {"type": "dropped", "run_id": RUN, "count": count - 3}
    assert [m["channels"]["x"][0] for m in messages[1:4]] == [(count - k) * 10 for k in (3, 2, 1)]
    assert messages[-1]["type"] == "end"


def test_the_publisher_never_waits_for_subscribers_that_do_not_read() -> None:
    hub = LiveHub()
    subs = [hub.subscribe(RUN, max_queue=8) for _ in range(20)]
    thread = threading.Thread(target=publish_frames, args=(hub, 2000))
    thread.start()
    thread.join(timeout=30)
    assert not thread.is_alive()
    assert all(s.dropped_total == 2000 - 8 for s in subs)
    assert all(s.get_nowait()["type"] == "dropped" for s in subs)


def test_close_ends_a_waiting_get_and_unknown_runs_wait_for_their_start() -> None:
    hub = LiveHub()
    sub = hub.subscribe(99)  # a run that has not started: nothing yet

    async def wait_then_close() -> dict | None:
        getter = asyncio.create_task(sub.get())
        await asyncio.sleep(0.01)
        assert not getter.done()
        sub.close()
        return await getter

    assert asyncio.run(wait_then_close()) is None
    assert hub.subscriber_count(99) == 0
    assert sub.done


def test_a_joiner_after_the_end_gets_the_history_and_the_end() -> None:
    hub = LiveHub()
    publish_frames(hub, 3)
    hub.publish(RUN, {"type": "end", "run_id": RUN, "state": "aborted"})
    publish_frames(hub, 1, first=300)  # after the end: ignored
    messages = drain(hub.subscribe(RUN))
    assert sum(len(m["time"]) for m in frames_of(messages)) == 300
    assert messages[-1]["state"] == "aborted"


def test_messages_carry_their_json_text_encoded_once_and_strict() -> None:
    hub = LiveHub()
    subs = [hub.subscribe(RUN) for _ in range(2)]
    message = frame(0, 3)
    message["channels"]["x"] = [0.0, float("nan"), float("inf")]
    hub.publish(RUN, message)
    got = [s.get_nowait() for s in subs]
    assert got[0] is got[1]  # one message object for both, so one encoding
    assert json.loads(got[0].json())["channels"]["x"] == [0.0, None, None]
    assert got[0].json() is got[1].json()


@pytest.mark.parametrize(
    ("options", "field"),
    [({"rate_hz": 0}, "rate_hz"), ({"rate_hz": float("nan")}, "rate_hz"),
     ({"max_queue": 0}, "max_queue")],
)
def test_bad_subscription_arguments_name_the_field(options: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LiveHub().subscribe(RUN, **options)


def history_samples(hub: LiveHub, run_id: int = RUN) -> list[float]:
    """The "x" values a late joiner gets as history."""
    sub = hub.subscribe(run_id)
    values: list[float] = []
    while (message := sub.get_nowait()) is not None:
        if message["type"] == "frame":
            values += message["channels"]["x"]
    sub.close()
    return values


def test_history_is_bounded_in_samples_whatever_the_times() -> None:
    hub = LiveHub(history_seconds=10.0, max_history_samples=1000)
    index = np.arange(5000)
    for k in range(0, 5000, 100):  # a publisher whose clock stands still: time never grows
        hub.publish(RUN, {"type": "frame", "run_id": RUN, "time": np.zeros(100),
                          "channels": {"x": index[k:k + 100].astype(float)}})
    kept = history_samples(hub)
    assert 1000 <= len(kept) <= 1100 and kept[-1] == 4999  # the newest, about the cap
    hub.publish(RUN, {"type": "frame", "run_id": RUN, "time": np.arange(3000) / RATE,
                      "channels": {"x": np.arange(3000.0) + 10_000}})  # one frame over the cap
    kept = history_samples(hub)
    assert len(kept) == 1000 and kept[0] == 12_000 and kept[-1] == 12_999


def test_runs_that_never_end_are_forgotten_beyond_a_bound() -> None:
    from app.live import OPEN_RUNS_KEPT

    hub = LiveHub()
    watched = hub.subscribe(1)  # watched runs are kept, however old
    for run_id in range(1, OPEN_RUNS_KEPT + 50):
        hub.publish(run_id, {"type": "state", "state": "running"})
    assert len(hub._topics) == OPEN_RUNS_KEPT  # the memory bound itself

    def backlog(run_id: int) -> list[dict]:
        sub = hub.subscribe(run_id)
        messages = [sub.get_nowait()]
        sub.close()
        return [m for m in messages if m is not None]

    assert backlog(2) == []  # among the oldest, nobody watching: forgotten
    assert backlog(OPEN_RUNS_KEPT + 49)[0]["state"] == "running"
    assert hub.subscriber_count(1) == 1 and watched.get_nowait()["state"] == "running"
    watched.close()

"""Live traces: a hub that fans each run's frames out to any number of subscribers.

The scheduler publishes from its threads; WebSocket handlers consume in an asyncio event loop.
``publish`` never blocks on a subscriber: each subscription has a bounded queue, and when it is
full the oldest frame is dropped and the subscriber is told (``{"type": "dropped", "count": n}``
comes before the next message it gets). A late joiner first gets the run's last state, its
events so far and the last ``history_seconds`` of frames (at most ``max_history_samples``
samples), then everything new. What the hub keeps is bounded: history per run, events per run
(``MAX_EVENTS_KEPT``), ended runs (``ENDED_RUNS_KEPT``), runs that never ended
(``OPEN_RUNS_KEPT``) and each subscriber's queue.

Messages are dicts:

- ``{"type": "frame", "run_id", "time": [...], "channels": {name: [...]}}``, decimated to the
  subscription's ``rate_hz`` by taking every k-th sample of the run (k = ceil(rate / rate_hz),
  counted from the run's first sample, so all subscribers at one rate see the same samples).
  Frames from the scheduler also carry ``"t0"``: the wall-clock time (``time.time()``) of loop
  time 0 for a real-time run (None otherwise), so ``time.time() - (t0 + time[i])`` is how late
  sample i arrived. History frames carry ``"history": True``.
- ``{"type": "event", ...}``, ``{"type": "state", "state": ...}``, and
  ``{"type": "end", "state": ...}``, after which the subscription ends.

A publisher may give a frame's ``time`` and channels as lists or numpy arrays; subscribers
always get lists. Every message a subscriber gets is a ``Message``: a dict whose ``json()``
text is encoded once however many subscribers send it (encoding 1000 floats costs ~1 ms, so
20 WebSocket clients encoding their own copy would cost the server 20 times that).
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
from collections import OrderedDict, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.metrics import json_safe

HISTORY_SECONDS = 10.0
# The history's bound whatever the sample rate or the times a publisher sends: twice 10 s at
# the loop's 1 kHz, ~5 MB per run with 33 channels of float64.
MAX_HISTORY_SAMPLES = 20_000
HISTORY_CHUNK_SAMPLES = 1000  # samples per history message: keeps messages well under 1 MiB
MAX_EVENTS_KEPT = 200
ENDED_RUNS_KEPT = 8  # ended runs whose history a late joiner can still get
# Runs that published but never ended (a worker lost before its end message): the oldest
# without subscribers is forgotten beyond this many.
OPEN_RUNS_KEPT = 64


class Message(dict):
    """A hub message: a plain dict, plus its JSON text, encoded once and shared."""

    __slots__ = ("_text",)

    def json(self) -> str:
        """The message as strict JSON text (what a WebSocket handler sends); a non-finite
        number becomes null."""
        try:
            return self._text
        except AttributeError:
            pass
        try:
            text = json.dumps(self, separators=(",", ":"), allow_nan=False)
        except ValueError:  # NaN or infinity somewhere: the slow way, once
            text = json.dumps(json_safe(self), separators=(",", ":"), allow_nan=False)
        self._text = text
        return text


@dataclass(frozen=True)
class _Frame:
    """One published frame: its first sample's index in the run, times and channel arrays."""

    index: int
    time: np.ndarray
    channels: dict[str, np.ndarray]

    def select(self, step: int, names: Sequence[str] | None) -> tuple[list, dict[str, list]]:
        """Every ``step``-th sample of the run that falls in this frame, as lists."""
        start = (-self.index) % step
        names = self.channels if names is None else names
        time = self.time[start::step].tolist()
        return time, {n: self.channels[n][start::step].tolist() for n in names
                      if n in self.channels}


def _join(frames: Sequence[_Frame]) -> _Frame:
    """Consecutive frames as one."""
    names = frames[0].channels
    return _Frame(
        frames[0].index,
        np.concatenate([f.time for f in frames]),
        {n: np.concatenate([f.channels[n] for f in frames]) for n in names},
    )


class Subscription:
    """A subscriber's view of one run: ``await get()`` or ``async for message in sub``.

    ``get`` returns None once the run has ended (after its ``end`` message) or the subscription
    was closed. Not shared between event loops.
    """

    def __init__(
        self,
        hub: LiveHub,
        run_id: int,
        rate_hz: float | None,
        max_queue: int,
        channels: Sequence[str] | None,
    ) -> None:
        self.hub = hub
        self.run_id = run_id
        self.rate_hz = rate_hz
        self.max_queue = max_queue
        self.channels = tuple(channels) if channels is not None else None
        self.dropped_total = 0  # messages dropped over the subscription's life
        self._lock = threading.Lock()
        self._queue: deque[dict[str, Any]] = deque()
        self._dropped = 0  # dropped since the last notice
        self._ended = False  # no more messages will be queued
        self._closed = False
        self._waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future] | None = None

    # consumer side

    async def get(self) -> Message | None:
        """The next message (waiting for it), or None when the subscription is over."""
        while True:
            with self._lock:
                message = self._take()
                if message is not None or self._closed or (self._ended and not self._queue):
                    return message
                loop = asyncio.get_running_loop()
                future = loop.create_future()
                self._waiter = (loop, future)
            try:
                await future
            finally:
                with self._lock:
                    self._waiter = None

    def get_nowait(self) -> Message | None:
        """The next message if one is queued, else None (see ``done``)."""
        with self._lock:
            return self._take()

    @property
    def done(self) -> bool:
        """True once nothing more will come: ended and drained, or closed."""
        with self._lock:
            return self._closed or (self._ended and not self._queue and not self._dropped)

    def close(self) -> None:
        """Stop receiving; a pending ``get`` returns None. Idempotent."""
        self.hub._unsubscribe(self)
        with self._lock:
            self._closed = True
            self._queue.clear()
            self._wake()

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Message:
        message = await self.get()
        if message is None:
            raise StopAsyncIteration
        return message

    def _take(self) -> Message | None:
        if self._closed:
            return None
        if self._dropped:
            count, self._dropped = self._dropped, 0
            return Message(type="dropped", run_id=self.run_id, count=count)
        return self._queue.popleft() if self._queue else None

    # publisher side (called with the hub's lock held)

    def step(self, sample_rate: float | None) -> int:
        """Take every k-th sample: the smallest k that keeps the rate at or under rate_hz."""
        if self.rate_hz is None or not sample_rate:
            return 1
        return max(1, math.ceil(sample_rate / self.rate_hz - 1e-9))

    def _put(self, message: dict[str, Any], *, last: bool = False) -> None:
        with self._lock:
            if self._closed or self._ended:
                return
            if len(self._queue) >= self.max_queue:
                self._drop_oldest()
            self._queue.append(message)
            if last:
                self._ended = True
            self._wake()

    def _drop_oldest(self) -> None:
        """Drop the oldest frame (events and states are rarer and worth more), else the oldest."""
        for i, queued in enumerate(self._queue):
            if queued.get("type") == "frame":
                del self._queue[i]
                break
        else:
            self._queue.popleft()
        self._dropped += 1
        self.dropped_total += 1

    def _wake(self) -> None:
        if self._waiter is None:
            return
        loop, future = self._waiter
        try:
            loop.call_soon_threadsafe(_resolve, future)
        except RuntimeError:  # the consumer's loop is closed: nobody to wake
            self._waiter = None


def _resolve(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


@dataclass
class _Topic:
    """What the hub keeps of one run."""

    subscribers: list[Subscription] = field(default_factory=list)
    history: deque[_Frame] = field(default_factory=deque)
    history_samples: int = 0
    n_samples: int = 0
    sample_rate: float | None = None
    events: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=MAX_EVENTS_KEPT))
    state: dict[str, Any] | None = None
    end: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # frame keys besides the data (t0, ...)


class LiveHub:
    """Thread-safe fan-out of run messages to subscriptions (see the module docstring)."""

    def __init__(self, history_seconds: float = HISTORY_SECONDS,
                 max_history_samples: int = MAX_HISTORY_SAMPLES) -> None:
        if not (math.isfinite(history_seconds) and history_seconds >= 0):
            raise ValueError(f"history_seconds: must be a number >= 0, got {history_seconds!r}")
        if max_history_samples < 1:
            raise ValueError(f"max_history_samples: must be >= 1, got {max_history_samples!r}")
        self.history_seconds = history_seconds
        self.max_history_samples = max_history_samples
        self._lock = threading.Lock()
        self._topics: dict[int, _Topic] = {}
        self._ended: OrderedDict[int, None] = OrderedDict()

    def subscribe(
        self,
        run_id: int,
        *,
        rate_hz: float | None = None,
        max_queue: int = 64,
        channels: Sequence[str] | None = None,
    ) -> Subscription:
        """A subscription to ``run_id`` (which may not have started yet), primed with history.

        ``rate_hz`` None: every sample. ``channels`` None: all of them; unknown names are left
        out of the frames. ValueError for a bad rate or queue size.
        """
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: must be a number > 0, got {rate_hz!r}")
        if not isinstance(max_queue, int) or max_queue < 1:
            raise ValueError(f"max_queue: must be an integer >= 1, got {max_queue!r}")
        sub = Subscription(self, run_id, rate_hz, max_queue, channels)
        with self._lock:
            topic = self._topic(run_id)
            for message in self._backlog(run_id, topic, sub):
                sub._put(message)
            if topic.end is not None:
                sub._put(topic.end, last=True)
            else:
                topic.subscribers.append(sub)
        return sub

    def publish(self, run_id: int, message: dict[str, Any]) -> None:
        """Hand ``message`` to every subscriber of ``run_id``; never waits for one."""
        kind = message.get("type")
        if kind != "frame":
            message = Message(message)  # a copy: the publisher may reuse its dict
        with self._lock:
            topic = self._topic(run_id)
            if topic.end is not None:
                return  # the run is over; nothing more goes out
            if kind == "frame":
                self._publish_frame(run_id, topic, message)
                return
            if kind == "event":
                topic.events.append(message)
            elif kind == "state":
                topic.state = message
            for sub in topic.subscribers:
                sub._put(message, last=kind == "end")
            if kind == "end":
                topic.end = message
                topic.subscribers.clear()
                self._retire(run_id)

    def subscriber_count(self, run_id: int) -> int:
        with self._lock:
            topic = self._topics.get(run_id)
            return len(topic.subscribers) if topic else 0

    # internals

    def _topic(self, run_id: int) -> _Topic:
        """The run's topic, made if new; a new one may retire the oldest open run nobody
        watches (OPEN_RUNS_KEPT)."""
        topic = self._topics.get(run_id)
        if topic is not None:
            return topic
        topic = self._topics[run_id] = _Topic()
        open_runs = [r for r, t in self._topics.items() if t.end is None]
        if len(open_runs) > OPEN_RUNS_KEPT:
            for old in open_runs:
                if not self._topics[old].subscribers and old != run_id:
                    del self._topics[old]
                    break
        return topic

    def _publish_frame(self, run_id: int, topic: _Topic, message: dict[str, Any]) -> None:
        frame = _Frame(
            topic.n_samples,
            np.asarray(message["time"], dtype=float).reshape(-1),
            {n: np.asarray(v, dtype=float).reshape(-1) for n, v in message["channels"].items()},
        )
        if len(frame.time) == 0:
            return
        topic.n_samples += len(frame.time)
        topic.extra = {k: v for k, v in message.items()
                       if k not in ("type", "run_id", "time", "channels", "sample_rate")}
        topic.sample_rate = message.get("sample_rate") or topic.sample_rate or _rate(frame.time)
        topic.history.append(frame)
        topic.history_samples += len(frame.time)
        while len(topic.history) > 1 and (
                frame.time[-1] - topic.history[0].time[-1] > self.history_seconds
                or topic.history_samples - len(topic.history[0].time)
                >= self.max_history_samples):
            topic.history_samples -= len(topic.history.popleft().time)
        if len(topic.history) == 1 and topic.history_samples > self.max_history_samples:
            keep = self.max_history_samples
            only = topic.history[0]
            topic.history[0] = _Frame(only.index + len(only.time) - keep, only.time[-keep:],
                                      {n: v[-keep:] for n, v in only.channels.items()})
            topic.history_samples = keep
        cache: dict[tuple, dict[str, Any] | None] = {}  # one conversion per (step, channels)
        for sub in topic.subscribers:
            key = (sub.step(topic.sample_rate), sub.channels)
            if key not in cache:
                cache[key] = self._frame_message(run_id, topic, frame, *key)
            if cache[key] is not None:
                sub._put(cache[key])

    @staticmethod
    def _frame_message(
        run_id: int, topic: _Topic, frame: _Frame, step: int, names: Sequence[str] | None,
        **extra: Any,
    ) -> dict[str, Any] | None:
        time, channels = frame.select(step, names)
        if not time:
            return None
        return Message(type="frame", run_id=run_id, time=time, channels=channels,
                       **topic.extra, **extra)

    def _backlog(self, run_id: int, topic: _Topic, sub: Subscription) -> Iterable[dict]:
        """What a late joiner gets first: state, events, then the history in chunks."""
        if topic.state is not None:
            yield topic.state
        yield from topic.events
        if not topic.history:
            return
        step = sub.step(topic.sample_rate)
        joined = _join(list(topic.history))
        chunk = HISTORY_CHUNK_SAMPLES * step
        for offset in range(0, len(joined.time), chunk):
            piece = _Frame(joined.index + offset, joined.time[offset:offset + chunk],
                           {n: v[offset:offset + chunk] for n, v in joined.channels.items()})
            message = self._frame_message(run_id, topic, piece, step, sub.channels, history=True)
            if message is not None:
                yield message

    def _retire(self, run_id: int) -> None:
        """Keep an ended run for late joiners, but only the last ENDED_RUNS_KEPT of them."""
        self._ended[run_id] = None
        while len(self._ended) > ENDED_RUNS_KEPT:
            old, _ = self._ended.popitem(last=False)
            self._topics.pop(old, None)

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            topic = self._topics.get(sub.run_id)
            if topic is None:
                return
            if sub in topic.subscribers:
                topic.subscribers.remove(sub)
            empty = topic.state is None and not topic.history and not topic.events
            if empty and not topic.subscribers and topic.end is None:
                del self._topics[sub.run_id]  # subscribed to a run that never showed up


def _rate(time: np.ndarray) -> float | None:
    """Samples per second of a frame, None if it cannot tell."""
    if len(time) < 2 or time[-1] <= time[0]:
        return None
    return (len(time) - 1) / float(time[-1] - time[0])

"""A bounded cache of encoded trace answers, by trace and committed sample count.

A trace only grows: the writer commits samples and the min/max pyramid that covers exactly
them together (app/storage/traces.py), and nothing rewrites committed samples (``trackbench
runs archive`` prunes a trace only after marking the run archived, which the route checks
before it looks here). So the same query of a trace with the same ``n_samples`` has the same
answer, finished run or running. Consoles and scripts ask the same few queries again and
again (a finished run at the chart's width; a running run between two flushes, ~1 s apart,
by every client that watches it), and the query plus its JSON encoding is most of a trace
request's CPU (issue 18: 12 ms of ~16 ms for a 10 s run, all channels, 2000 points). Bounded
by bytes, least recently used first out (a running run's older answers age out). An answer
not kept is made once: the clients that ask for it meanwhile (all of a running run's watchers
just after a flush) wait for it instead of each making their own under the one interpreter.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable

DEFAULT_MAX_BYTES = 64 * 2**20


class AnswerCache:
    """Encoded answers by key, at most ``max_bytes`` in all; thread-safe (routes run in a
    thread pool)."""

    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes: must be >= 0, got {max_bytes}")
        self.max_bytes = max_bytes
        self._answers: OrderedDict[Hashable, bytes] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._making: dict[Hashable, _Making] = {}  # answers being made, by key
        self.hits = self.misses = 0

    def get(self, key: Hashable) -> bytes | None:
        with self._lock:
            answer = self._answers.get(key)
            if answer is None:
                self.misses += 1
                return None
            self._answers.move_to_end(key)
            self.hits += 1
            return answer

    def get_or_make(self, key: Hashable, make: Callable[[], bytes]) -> bytes:
        """The kept answer of ``key``, else ``make()``'s, kept. While one caller makes it,
        the others with the same key wait for it; if ``make`` raises (its caller gets the
        error), one of the waiting makes it again for the rest."""
        with self._lock:
            answer = self._answers.get(key)
            if answer is not None:
                self._answers.move_to_end(key)
                self.hits += 1
                return answer
            making = self._making.get(key)
            mine = making is None
            if mine:
                making = self._making[key] = _Making()
                self.misses += 1
        if not mine:
            making.done.wait()
            if making.answer is not None:
                with self._lock:
                    self.hits += 1
                return making.answer
            return self.get_or_make(key, make)  # it failed: make it again, one for all
        try:
            making.answer = make()
            self.put(key, making.answer)
            return making.answer
        finally:
            with self._lock:
                del self._making[key]
            making.done.set()

    def put(self, key: Hashable, answer: bytes) -> None:
        """Keep ``answer`` (an answer larger than the whole cache is not kept)."""
        if len(answer) > self.max_bytes:
            return
        with self._lock:
            old = self._answers.pop(key, None)
            self._bytes += len(answer) - (len(old) if old is not None else 0)
            self._answers[key] = answer
            while self._bytes > self.max_bytes:
                _, dropped = self._answers.popitem(last=False)
                self._bytes -= len(dropped)

    @property
    def size_bytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._answers)


class _Making:
    """An answer being made: set ``done`` when ``answer`` is there (or None: make failed)."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.answer: bytes | None = None

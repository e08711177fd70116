"""A bounded cache of encoded trace answers, by trace and committed sample count.

A trace only grows: the writer commits samples and the min/max pyramid that covers exactly
them together (app/storage/traces.py), and nothing rewrites committed samples (``trackbench
runs archive`` prunes a trace only after marking the run archived, which the route checks
before it looks here). So the same query of a trace with the same ``n_samples`` has the same
answer, finished run or running. Consoles and scripts ask the same few queries again and
again (a finished run at the chart's width; a running run between two flushes, ~1 s apart,
by every client that watches it), and the query plus its JSON encoding is most of a trace
request's CPU (issue 18: 12 ms of ~16 ms for a 10 s run, all channels, 2000 points). Bounded
by bytes, least recently used first out (a running run's older answers age out).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable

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

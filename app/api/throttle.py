"""Log-in rate limiting: exponential backoff per user name and per client address.

Each key (``user:NAME``, ``addr:HOST``) may fail ``free`` times; every further failure locks
it for ``base_s · 2^(failures - free - 1)`` seconds, at most ``max_s``. A success clears the
user's key (not the address's: one good password must not unlock guessing at the others). A key
that has not failed for ``forget_s`` is forgotten. The state lives in this process's memory:
right for one server; several servers behind a balancer each count on their own (docs/server.md).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

USER_FREE_FAILURES = 5
ADDRESS_FREE_FAILURES = 20  # one lab PC may serve many people
MAX_KEYS = 10_000  # bounded memory whatever names an attacker tries


@dataclass
class _Failures:
    count: int = 0
    last: float = 0.0
    locked_until: float = 0.0


class LoginThrottle:
    """Thread-safe; ``clock`` is monotonic seconds (a test passes its own)."""

    def __init__(self, base_s: float = 1.0, max_s: float = 900.0, forget_s: float = 3600.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.base_s, self.max_s, self.forget_s, self.clock = base_s, max_s, forget_s, clock
        self._keys: OrderedDict[str, _Failures] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def keys(user: str, address: str | None) -> dict[str, int]:
        """The keys a log-in counts against, each with its number of free failures."""
        keys = {f"user:{user}": USER_FREE_FAILURES}
        if address:
            keys[f"addr:{address}"] = ADDRESS_FREE_FAILURES
        return keys

    def retry_after(self, user: str, address: str | None) -> int:
        """Whole seconds until this log-in may be tried (0: now)."""
        now = self.clock()
        with self._lock:
            waits = [self._get(key, now).locked_until - now for key in self.keys(user, address)]
        return max(0, math.ceil(max(waits)))

    def failed(self, user: str, address: str | None) -> None:
        now = self.clock()
        with self._lock:
            for key, free in self.keys(user, address).items():
                entry = self._get(key, now)
                entry.count += 1
                entry.last = now
                excess = entry.count - free
                if excess > 0:
                    entry.locked_until = now + min(self.max_s, self.base_s * 2 ** (excess - 1))
                self._keys[key] = entry
                self._keys.move_to_end(key)
            while len(self._keys) > MAX_KEYS:
                self._keys.popitem(last=False)

    def succeeded(self, user: str) -> None:
        with self._lock:
            self._keys.pop(f"user:{user}", None)

    def _get(self, key: str, now: float) -> _Failures:
        entry = self._keys.get(key)
        if entry is None or now - entry.last > self.forget_s:
            return _Failures()
        return entry

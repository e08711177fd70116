"""The read routes' token checks, kept for a second (issue 18).

Every request of a viewer route (the run list, a run, a trace, the benches: what the console
polls and what 20 clients beside a real-time run ask) checked its token in the database, in a
worker thread of its own: a query and a thread hop before the route's own. ``TokenChecks``
keeps a passed check (the token's user and expiry, by the token's SHA-256) for ``ttl_s``, so a
repeated token is checked on the event loop without the database.

What still holds at once:

- an expired token is refused from its expiry on (the kept expiry is compared every time);
- a log-out, and any change of a user through this server's API (role, active flag,
  password), clear the kept checks (``clear``; app/api/auth.py), so the next request is
  checked in the database again;
- operator and admin routes always check in the database (app.api.deps.require).

What takes up to ``ttl_s``: a token revoked or a user changed behind this server's back (by
another server process on the same database, or by hand in SQL).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime

from app.storage import User, utcnow
from app.storage.auth import hash_token

TTL_S = 1.0
MAX_KEPT = 4096


@dataclass
class TokenChecks:
    ttl_s: float = TTL_S
    max_kept: int = MAX_KEPT
    clock: Callable[[], float] = time.monotonic
    now: Callable[[], datetime] = utcnow
    _kept: dict[str, tuple[User, datetime, float]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.ttl_s < 0:
            raise ValueError(f"ttl_s: must be >= 0, got {self.ttl_s}")
        if self.max_kept < 1:
            raise ValueError(f"max_kept: must be >= 1, got {self.max_kept}")

    def get(self, token: str) -> User | None:
        """The user of a check of ``token`` passed less than ``ttl_s`` ago and not yet
        expired, else None (check in the database)."""
        key = hash_token(token)
        kept = self._kept.get(key)
        if kept is None:
            return None
        user, expires_at, until = kept
        if self.clock() >= until or expires_at <= self.now():
            self._kept.pop(key, None)
            return None
        return user

    def put(self, token: str, user: User, expires_at: datetime) -> None:
        """Keep a passed check: ``user`` (loaded, detached), the token's ``expires_at``."""
        if len(self._kept) >= self.max_kept:
            self._kept.clear()  # tokens are few; many at once is not worth keeping order for
        self._kept[hash_token(token)] = (user, expires_at, self.clock() + self.ttl_s)

    def clear(self) -> None:
        """Forget every kept check (a token was revoked or a user changed)."""
        self._kept.clear()

    def __len__(self) -> int:
        return len(self._kept)

"""The read routes' kept token checks (app.api.token_checks): kept for ``ttl_s``, never past
the token's expiry, all forgotten by ``clear``; the server clears them on a log-out and on any
change of a user, so those hold from the next request on (tests/test_api.py,
tests/test_security.py)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from app.api.token_checks import TokenChecks
from app.storage import User

pytestmark = pytest.mark.unit

NOW = datetime(2026, 12, 24, 3, 0, tzinfo=UTC)


class Clocks:
    def __init__(self) -> None:
        self.t, self.wall = 100.0, NOW

    def checks(self, **kw: object) -> TokenChecks:
        return TokenChecks(clock=lambda: self.t, now=lambda: self.wall, **kw)


def test_a_passed_check_is_kept_for_ttl_then_checked_again() -> None:
    clocks, user = Clocks(), User(name="viewer")
    checks = clocks.checks(ttl_s=1.0)
    assert checks.get("token") is None
    checks.put("token", user, NOW + timedelta(hours=12))
    assert checks.get("token") is user
    assert checks.get("other token") is None
    clocks.t += 0.99
    assert checks.get("token") is user
    clocks.t += 0.02
    assert checks.get("token") is None and len(checks) == 0


def test_a_kept_check_never_outlives_its_tokens_expiry() -> None:
    clocks, user = Clocks(), User(name="viewer")
    checks = clocks.checks(ttl_s=60.0)
    checks.put("token", user, NOW + timedelta(seconds=0.5))
    assert checks.get("token") is user
    clocks.wall += timedelta(seconds=0.5)
    assert checks.get("token") is None


def test_clear_forgets_every_check_and_the_number_kept_is_bounded() -> None:
    clocks, user = Clocks(), User(name="viewer")
    checks = clocks.checks(max_kept=3)
    for i in range(3):
        checks.put(f"token {i}", user, NOW + timedelta(hours=1))
    assert len(checks) == 3
    checks.put("token 3", user, NOW + timedelta(hours=1))
    assert len(checks) <= 3 and checks.get("token 3") is user
    checks.clear()
    assert len(checks) == 0 and checks.get("token 3") is None


def test_keeps_no_raw_token_and_refuses_bad_limits() -> None:
    checks = Clocks().checks()
    checks.put("secret token", User(name="viewer"), NOW + timedelta(hours=1))
    assert "secret token" not in repr(checks._kept)
    with pytest.raises(ValueError, match="ttl_s"):
        TokenChecks(ttl_s=-1)
    with pytest.raises(ValueError, match="max_kept"):
        TokenChecks(max_kept=0)

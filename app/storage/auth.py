"""Users, password hashes (argon2id via argon2-cffi) and API tokens (stored as SHA-256 only).

A password is slow-hashed with a per-user salt, because people reuse weak passwords. A token is
32 random bytes, so a fast SHA-256 is enough to make a stolen table useless, and it lets a
request find its token by an indexed lookup.
"""

from __future__ import annotations

import hashlib
import secrets
from datetime import datetime, timedelta
from functools import cache

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload

from app.storage.models import NAME_LENGTH, ApiToken, Role, User, utcnow

DEFAULT_TOKEN_LIFETIME = timedelta(hours=12)
# The one password rule, for the API and `trackbench users add` alike.
PASSWORD_MIN, PASSWORD_MAX = 8, 1024
_HASHER = PasswordHasher()  # argon2-cffi's defaults (RFC 9106 low-memory profile)


@cache
def _dummy_hash() -> str:
    # Verified against when the user does not exist, so that a login takes as long either way.
    return _HASHER.hash("not a password")


def hash_password(password: str) -> str:
    """An argon2id hash of ``password`` (salted; the parameters are in the string)."""
    if not password:
        raise ValueError("password: must not be empty")
    return _HASHER.hash(password)


def check_password(password: str) -> str:
    """``password`` if it follows the password rule; ValueError naming the rule otherwise."""
    if not PASSWORD_MIN <= len(password) <= PASSWORD_MAX:
        raise ValueError(f"password: must have at least {PASSWORD_MIN} characters and at most "
                         f"{PASSWORD_MAX} (got {len(password)})")
    return password


def verify_password(password_hash: str, password: str) -> bool:
    """True if ``password`` matches ``password_hash``; False for a mismatch or a broken hash."""
    try:
        return _HASHER.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def as_role(value: Role | str) -> Role:
    try:
        return Role(value)
    except ValueError:
        valid = ", ".join(role.value for role in Role)
        raise ValueError(f"role: unknown role {value!r} (valid: {valid})") from None


def create_user(session: Session, name: str, role: Role | str, password: str) -> User:
    """Add a user (not committed). ValueError for an empty or taken name, a bad role."""
    name = name.strip()
    if not name or len(name) > NAME_LENGTH:
        raise ValueError(f"name: must be 1 to {NAME_LENGTH} characters")
    if session.scalar(select(User.id).where(User.name == name)) is not None:
        raise ValueError(f"name: a user named {name!r} already exists")
    user = User(name=name, role=as_role(role), password_hash=hash_password(password))
    session.add(user)
    return user


def authenticate(session: Session, name: str, password: str) -> User | None:
    """The active user with this name and password, or None.

    Re-hashes the password when argon2-cffi's recommended parameters have changed since.
    """
    user = session.scalar(select(User).where(User.name == name))
    if user is None:
        verify_password(_dummy_hash(), password)
        return None
    if not verify_password(user.password_hash, password) or not user.active:
        return None
    if _HASHER.check_needs_rehash(user.password_hash):
        user.password_hash = hash_password(password)
    return user


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def issue_token(
    session: Session,
    user: User,
    lifetime: timedelta = DEFAULT_TOKEN_LIFETIME,
    now: datetime | None = None,
) -> str:
    """Create a token for ``user`` (not committed) and return it; only its hash is stored."""
    if lifetime <= timedelta(0):
        raise ValueError(f"lifetime: must be positive, got {lifetime}")
    token = secrets.token_urlsafe(32)
    now = now or utcnow()
    user.tokens.append(
        ApiToken(token_hash=hash_token(token), created_at=now, expires_at=now + lifetime)
    )
    session.add(user)
    return token


def valid_token(session: Session, token: str, now: datetime | None = None) -> ApiToken | None:
    """The token's row (its user loaded) if it is valid (known, unexpired, unrevoked) and its
    user active, else None."""
    row = session.scalar(select(ApiToken).where(ApiToken.token_hash == hash_token(token))
                         .options(joinedload(ApiToken.user)))  # one query per request, not two
    if row is None or row.revoked or row.expires_at <= (now or utcnow()):
        return None
    return row if row.user.active else None


def user_for_token(session: Session, token: str, now: datetime | None = None) -> User | None:
    """The active user a valid (known, unexpired, unrevoked) token belongs to, or None."""
    row = valid_token(session, token, now)
    return None if row is None else row.user


def revoke_user_tokens(session: Session, user: User, keep: str | None = None) -> int:
    """Revoke every token of ``user`` but ``keep`` (not committed); how many were revoked."""
    kept = hash_token(keep) if keep else None
    count = 0
    for row in user.tokens:
        if not row.revoked and row.token_hash != kept:
            row.revoked = True
            count += 1
    return count


def revoke_token(session: Session, token: str) -> bool:
    """Revoke a token (not committed). False if it was not known."""
    row = session.scalar(select(ApiToken).where(ApiToken.token_hash == hash_token(token)))
    if row is None:
        return False
    row.revoked = True
    return True

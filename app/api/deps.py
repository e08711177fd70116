"""Request dependencies: the database session, the scheduler, the current user and roles.

A request gets one session; routes commit explicitly once everything succeeded, and the session
is closed (uncommitted work rolled back) when the request ends, so an error stores nothing.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from datetime import datetime
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api.errors import forbidden, unauthorized
from app.api.token_checks import TokenChecks
from app.storage import ApiToken, Role, User
from app.storage.auth import valid_token

TOKEN_URL = "/api/auth/token"
ROLE_RANK = {Role.VIEWER: 0, Role.OPERATOR: 1, Role.ADMIN: 2}

# auto_error=False: a missing token gets our 401 message, not FastAPI's generic one.
oauth2_scheme = OAuth2PasswordBearer(tokenUrl=TOKEN_URL, auto_error=False)


async def get_session(request: Request) -> AsyncIterator[Session]:
    # async: opening a Session touches no database (it connects at its first query, in the
    # route's worker thread) and closing one returns its connection to the pool, so both run
    # on the event loop; a sync generator here cost two thread hops per request (issue 18)
    with request.app.state.sessions() as session:
        yield session


def get_scheduler(request: Request) -> Any:
    return request.app.state.scheduler


SessionDep = Annotated[Session, Depends(get_session)]
SchedulerDep = Annotated[Any, Depends(get_scheduler)]


def checked_token(session: Session, token: str | None) -> ApiToken:
    """The token's row (its user loaded); 401 (with the reason) if there is no token or it is
    not valid."""
    if not token:
        unauthorized(f"not authenticated: send 'Authorization: Bearer <token>' (from {TOKEN_URL})")
    row = valid_token(session, token)
    if row is None:
        unauthorized("invalid token: unknown, expired or revoked (log in again)")
    return row


def user_from_token(session: Session, token: str | None) -> User:
    """The token's user; 401 (with the reason) if there is no token or it is not valid."""
    return checked_token(session, token).user


def has_role(user: User, role: Role) -> bool:
    return ROLE_RANK[user.role] >= ROLE_RANK[role]


def require(role: Role) -> Callable[..., User]:
    """A dependency that returns the current user if their role is at least ``role``."""

    def dependency(
        session: SessionDep, token: Annotated[str | None, Depends(oauth2_scheme)]
    ) -> User:
        user = user_from_token(session, token)
        # end the read so the connection goes back to the pool (the user stays loaded): the
        # route runs in another worker thread, and a request holding a connection while it
        # waits for a thread, beside requests holding threads while they wait for a
        # connection, stalled the server for the pool's 30 s timeout under 60 clients
        session.commit()
        if not has_role(user, role):
            forbidden(f"forbidden: this needs the {role.value} role (user {user.name!r} is "
                      f"{user.role.value})")
        return user

    dependency.__name__ = f"require_{role.value}"
    return dependency


def _viewer_in_database(sessions: Callable[[], Session],
                        token: str | None) -> tuple[User, datetime]:
    with sessions() as session:  # its own short session: the route's may not be opened yet
        row = checked_token(session, token)
        if not has_role(row.user, Role.VIEWER):
            forbidden(f"forbidden: this needs the {Role.VIEWER.value} role (user "
                      f"{row.user.name!r} is {row.user.role.value})")
        return row.user, row.expires_at  # loaded: usable detached (expire_on_commit=False)


async def require_viewer(
    request: Request, token: Annotated[str | None, Depends(oauth2_scheme)]
) -> User:
    """``require(Role.VIEWER)`` with a passed check kept for a second (app.api.token_checks):
    a repeated token costs no query and no thread hop; a failed check is never kept."""
    checks: TokenChecks = request.app.state.token_checks
    user = checks.get(token) if token else None
    if user is None:
        user, expires_at = await run_in_threadpool(
            _viewer_in_database, request.app.state.sessions, token)
        checks.put(token, user, expires_at)
    return user


# A viewer's user may be a kept check's, shared by requests and detached from their sessions:
# read it, never attach it to new rows (the operator and admin routes that do get their own).
Viewer = Annotated[User, Depends(require_viewer)]
Operator = Annotated[User, Depends(require(Role.OPERATOR))]
Admin = Annotated[User, Depends(require(Role.ADMIN))]

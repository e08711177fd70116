"""Log-in (OAuth2 password form → bearer token), the current user, and user admin."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Form, HTTPException, Request, status
from pydantic import SecretStr
from sqlalchemy import select

from app.api.deps import Admin, SessionDep, Viewer, oauth2_scheme
from app.api.errors import (
    AUTHED,
    CONFLICT,
    NOT_FOUND,
    TOO_MANY,
    UNAUTHORIZED,
    conflict,
    invalid,
    not_found,
    unauthorized,
    unique_name,
)
from app.api.schemas import Id, TokenOut, UserCreate, UserOut, UserUpdate
from app.api.throttle import LoginThrottle
from app.storage import (
    DEFAULT_TOKEN_LIFETIME,
    User,
    authenticate,
    hash_password,
    issue_token,
    revoke_token,
    utcnow,
)
from app.storage import create_user as store_user
from app.storage.auth import PASSWORD_MAX, revoke_user_tokens
from app.storage.models import NAME_LENGTH

router = APIRouter()


@router.post(
    "/auth/token", response_model=TokenOut, tags=["auth"],
    summary="Log in: a bearer token for a user", responses=UNAUTHORIZED | TOO_MANY,
)
def login(
    request: Request, session: SessionDep,
    username: Annotated[str, Form(max_length=NAME_LENGTH)],
    password: Annotated[SecretStr, Form(max_length=PASSWORD_MAX)],
    grant_type: Annotated[str | None, Form(pattern="^password$")] = None,
) -> TokenOut:
    """OAuth2 password flow: form fields ``username`` and ``password``. The token goes in
    ``Authorization: Bearer ...`` (on the WebSocket see docs/server.md); it lasts 12 hours.
    Failed log-ins back off per user and per client address: 429 with ``Retry-After``."""
    throttle: LoginThrottle = request.app.state.login_throttle
    address = request.client.host if request.client else None
    wait = throttle.retry_after(username, address)
    if wait:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"too many failed log-ins: try again in {wait} s",
                            headers={"Retry-After": str(wait)})
    user = authenticate(session, username, password.get_secret_value())
    if user is None:
        throttle.failed(username, address)
        unauthorized("incorrect username or password")
    throttle.succeeded(username)
    token = issue_token(session, user)
    session.commit()
    return TokenOut(access_token=SecretStr(token),
                    expires_at=utcnow() + DEFAULT_TOKEN_LIFETIME)


@router.post(
    "/auth/revoke", status_code=status.HTTP_204_NO_CONTENT, tags=["auth"],
    summary="Log out: revoke this token", responses=AUTHED,
)
def logout(
    request: Request, user: Viewer, session: SessionDep,
    token: Annotated[str | None, Depends(oauth2_scheme)],
) -> None:
    revoke_token(session, token or "")
    session.commit()
    request.app.state.token_checks.clear()  # refused from the next request on


@router.get("/auth/me", response_model=UserOut, tags=["auth"], summary="The logged-in user",
            responses=AUTHED)
def get_current_user(user: Viewer) -> User:
    return user


@router.get("/users", response_model=list[UserOut], tags=["users"], summary="List users",
            responses=AUTHED)
def list_users(user: Admin, session: SessionDep) -> list[User]:
    return list(session.scalars(select(User).order_by(User.id)))


@router.post(
    "/users", response_model=UserOut, status_code=status.HTTP_201_CREATED, tags=["users"],
    summary="Add a user", responses=AUTHED | CONFLICT,
)
def create_user(body: UserCreate, user: Admin, session: SessionDep) -> User:
    with unique_name(session, "user", body.name):
        try:
            new = store_user(session, body.name, body.role, body.password.get_secret_value())
        except ValueError:  # the one thing a valid body can still be refused for: the name
            conflict(f"a user named {body.name!r} already exists")
        session.commit()
    return new


@router.patch(
    "/users/{user_id}", response_model=UserOut, tags=["users"],
    summary="Change a user's role, password or active flag", responses=AUTHED | NOT_FOUND,
)
def update_user(user_id: Id, body: UserUpdate, user: Admin, session: SessionDep,
                token: Annotated[str | None, Depends(oauth2_scheme)], request: Request) -> User:
    """A new password ends the user's other tokens (all of them but the one making this
    request); their open live sockets close within a second of any change."""
    target = session.get(User, user_id)
    if target is None:
        not_found(f"user {user_id}")
    if target.id == user.id and (body.active is False or body.role not in (None, user.role)):
        invalid(("body", "role" if body.role else "active"),
                "you cannot demote or deactivate yourself (ask another admin)")
    if body.role is not None:
        target.role = body.role
    if body.active is not None:
        target.active = body.active
    if body.password is not None:
        target.password_hash = hash_password(body.password.get_secret_value())
        revoke_user_tokens(session, target, keep=token)
    session.commit()
    request.app.state.token_checks.clear()  # the new role, flag or tokens hold at once
    return target

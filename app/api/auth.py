"""Log-in (OAuth2 password form → bearer token), the current user, and user admin."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, status
from fastapi.security import OAuth2PasswordRequestForm
from sqlalchemy import select

from app.api.deps import Admin, SessionDep, Viewer, oauth2_scheme
from app.api.errors import AUTHED, NOT_FOUND, UNAUTHORIZED, invalid, not_found, unauthorized
from app.api.schemas import Id, TokenOut, UserCreate, UserOut, UserUpdate
from app.storage import (
    DEFAULT_TOKEN_LIFETIME,
    User,
    authenticate,
    create_user,
    hash_password,
    issue_token,
    revoke_token,
    utcnow,
)

router = APIRouter(tags=["auth"])


@router.post(
    "/auth/token", response_model=TokenOut, summary="Log in: a bearer token for a user",
    responses=UNAUTHORIZED,
)
def login(form: Annotated[OAuth2PasswordRequestForm, Depends()], session: SessionDep) -> TokenOut:
    """OAuth2 password flow: form fields ``username`` and ``password``. The token goes in
    ``Authorization: Bearer ...`` (or ``?token=`` on the WebSocket); it lasts 12 hours."""
    user = authenticate(session, form.username, form.password)
    if user is None:
        unauthorized("incorrect username or password")
    token = issue_token(session, user)
    session.commit()
    return TokenOut(access_token=token, expires_at=utcnow() + DEFAULT_TOKEN_LIFETIME)


@router.post(
    "/auth/revoke", status_code=status.HTTP_204_NO_CONTENT, summary="Log out: revoke this token",
    responses=AUTHED,
)
def logout(
    user: Viewer, session: SessionDep, token: Annotated[str | None, Depends(oauth2_scheme)]
) -> None:
    revoke_token(session, token or "")
    session.commit()


@router.get("/auth/me", response_model=UserOut, summary="The logged-in user", responses=AUTHED)
def me(user: Viewer) -> User:
    return user


@router.get("/users", response_model=list[UserOut], summary="List users", responses=AUTHED)
def list_users(user: Admin, session: SessionDep) -> list[User]:
    return list(session.scalars(select(User).order_by(User.id)))


@router.post(
    "/users", response_model=UserOut, status_code=status.HTTP_201_CREATED,
    summary="Add a user", responses=AUTHED,
)
def add_user(body: UserCreate, user: Admin, session: SessionDep) -> User:
    try:
        new = create_user(session, body.name, body.role, body.password)
    except ValueError as exc:
        invalid(("body", "name"), str(exc).removeprefix("name: "), body.name)
    session.commit()
    return new


@router.patch(
    "/users/{user_id}", response_model=UserOut,
    summary="Change a user's role, password or active flag", responses=AUTHED | NOT_FOUND,
)
def update_user(user_id: Id, body: UserUpdate, user: Admin, session: SessionDep) -> User:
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
        target.password_hash = hash_password(body.password)
    session.commit()
    return target

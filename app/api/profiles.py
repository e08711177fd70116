"""Presets, versioned profiles and the profile preview (what the editor draws)."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from fastapi import APIRouter, Query, Response, status
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.deps import Operator, SessionDep, Viewer
from app.api.errors import (
    AUTHED,
    CONFLICT,
    NOT_FOUND,
    conflict,
    invalid,
    invalid_many,
    not_found,
    profile_errors,
    unique_name,
)
from app.api.schemas import (
    DESCRIPTION_LENGTH,
    LABEL_PATTERN,
    Id,
    PresetOut,
    PreviewIn,
    PreviewOut,
    ProfileCreate,
    ProfileOut,
    VersionCreate,
    VersionOut,
)
from app.storage import (
    Profile,
    ProfileVersion,
    latest_version,
    profile_version,
)
from app.storage import create_profile as store_profile
from app.storage.models import NAME_LENGTH
from core.profiles import ProfileError, TestProfile, preset, preset_names, profile_from_dict
from core.steering_input import curvature as curvature_from_yaw

router = APIRouter(tags=["profiles"])

PRESET_PREFIX = "preset:"
T = TypeVar("T")  # stored profiles that hold the presets a run used


def validated_spec(spec: Any, loc: tuple[str, ...] = ("body", "spec")) -> TestProfile:
    """The profile a JSON object describes; 422 listing every error under ``loc``."""
    try:
        return profile_from_dict(spec)
    except ProfileError as exc:
        invalid_many(profile_errors(loc, exc.errors))


def preset_profile(name: str, loc: tuple[str, ...] = ("body", "preset")) -> TestProfile:
    if name not in preset_names():
        invalid(loc, f"unknown preset {name!r} (presets: {', '.join(preset_names())})", name)
    return preset(name)


def find_profile(session: Session, profile_id: int) -> Profile:
    profile = session.get(Profile, profile_id)
    if profile is None:
        not_found(f"profile {profile_id}")
    return profile


def get_version(session: Session, profile: Profile, version: int | None) -> ProfileVersion:
    """The given version of ``profile`` (the latest when None); 404 if it has no such one."""
    if version is None:
        return latest_version(session, profile)
    found = session.scalar(
        select(ProfileVersion).where(
            ProfileVersion.profile_id == profile.id, ProfileVersion.version == version
        )
    )
    if found is None:
        latest = latest_version(session, profile).version
        not_found(f"version {version} of profile {profile.id} (it has versions 1 to {latest})")
    return found


def resolve_version(
    session: Session, preset_name: str | None, profile_id: int | None, version: int | None
) -> ProfileVersion:
    """The exact profile version a run or campaign will use: of a stored profile, or of the
    stored copy of a preset (profile ``preset:NAME``, one version per distinct content)."""
    if preset_name is not None:
        spec = preset_profile(preset_name)
        name = PRESET_PREFIX + preset_name
        profile = session.scalar(select(Profile).where(Profile.name == name))
        if profile is None:
            try:
                return store_profile(session, name, spec, description=spec.description)
            except ValueError:  # a parallel request stored the preset's copy since the look-up
                profile = session.scalar(select(Profile).where(Profile.name == name))
                if profile is None:
                    raise
        return profile_version(session, profile, spec)
    assert profile_id is not None  # the request model asks for exactly one
    return get_version(session, find_profile(session, profile_id), version)


def with_retry(session: Session, store: Callable[[], T], attempts: int = 3) -> T:
    """``store()`` (which commits), run again after a rollback when a parallel request stored
    the same preset copy or profile version first (IntegrityError): the next try finds it."""
    for attempt in range(attempts):
        try:
            return store()
        except IntegrityError:
            session.rollback()
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


def version_out(version: ProfileVersion) -> VersionOut:
    return VersionOut(
        id=version.id, version=version.version, spec=version.spec, spec_hash=version.spec_hash,
        created_at=version.created_at,
        created_by=version.created_by.name if version.created_by else None,
    )


def profile_out(session: Session, profile: Profile) -> ProfileOut:
    numbers = session.scalars(
        select(ProfileVersion.version)
        .where(ProfileVersion.profile_id == profile.id)
        .order_by(ProfileVersion.version)
    )
    return ProfileOut(
        id=profile.id, name=profile.name, description=profile.description,
        created_at=profile.created_at, versions=list(numbers),
        latest=version_out(latest_version(session, profile)),
    )


@router.get("/presets", response_model=list[PresetOut], summary="The built-in test profiles",
            responses=AUTHED)
def list_presets(user: Viewer) -> list[PresetOut]:
    out = []
    for name in preset_names():
        profile = preset(name)
        out.append(PresetOut(name=name, description=profile.description,
                             duration=profile.duration, spec=profile.to_dict()))
    return out


@router.get("/profiles", response_model=list[ProfileOut], summary="List profiles",
            responses=AUTHED)
def list_profiles(
    user: Viewer, session: SessionDep,
    name: str | None = Query(None, description="only the profile with this exact name"),
) -> list[ProfileOut]:
    query = select(Profile).order_by(Profile.id)
    if name is not None:
        query = query.where(Profile.name == name)
    return [profile_out(session, p) for p in session.scalars(query)]


@router.post("/profiles", response_model=ProfileOut, status_code=status.HTTP_201_CREATED,
             summary="Create a profile (version 1) from a spec or a preset",
             responses=AUTHED | CONFLICT)
def create_profile(body: ProfileCreate, user: Operator, session: SessionDep) -> ProfileOut:
    if body.spec is not None:
        spec = validated_spec(body.spec)
    else:
        spec = preset_profile(body.preset or "")
    name = (body.name or spec.name).strip()
    loc = ("body", "name") if body.name else ("body", "spec", "name")
    if name.startswith(PRESET_PREFIX):
        invalid(loc, f"names starting with {PRESET_PREFIX!r} are kept for presets", name)
    if not re.match(LABEL_PATTERN, name) or len(name) > NAME_LENGTH:
        invalid(loc, f"a profile name is 1 to {NAME_LENGTH} characters on one line, without "
                     "'/' or '\\'", name)
    description = body.description or spec.description
    if len(description) > DESCRIPTION_LENGTH:
        invalid(("body", "spec", "description"),
                f"at most {DESCRIPTION_LENGTH} characters", len(description))
    with unique_name(session, "profile", name):
        try:
            version = store_profile(session, name, spec, description, user)
        except ValueError:  # the name was checked above: what is left is that it is taken
            conflict(f"a profile named {name!r} already exists")
        session.commit()
    return profile_out(session, version.profile)


@router.get("/profiles/{profile_id}", response_model=ProfileOut,
            summary="A profile with its latest version", responses=AUTHED | NOT_FOUND)
def get_profile(profile_id: Id, user: Viewer, session: SessionDep) -> ProfileOut:
    return profile_out(session, find_profile(session, profile_id))


@router.post("/profiles/{profile_id}/versions", response_model=VersionOut,
             status_code=status.HTTP_201_CREATED,
             summary="Save a new version (201; identical content: the existing version, 200)",
             responses=AUTHED | NOT_FOUND | {200: {
                 "model": VersionOut, "description": "a version with this content exists"}})
def create_profile_version(profile_id: Id, body: VersionCreate, user: Operator,
                           session: SessionDep, response: Response) -> VersionOut:
    profile = find_profile(session, profile_id)
    if profile.name.startswith(PRESET_PREFIX):
        invalid(("path", "profile_id"), f"profile {profile_id} holds a preset; copy it first")
    spec = validated_spec(body.spec)
    newest = latest_version(session, profile).version
    version = profile_version(session, profile, spec, user)
    session.commit()
    if version.version <= newest:  # nothing was created
        response.status_code = status.HTTP_200_OK
    return version_out(version)


@router.get("/profiles/{profile_id}/versions/{version}", response_model=VersionOut,
            summary="One version of a profile", responses=AUTHED | NOT_FOUND)
def get_profile_version(profile_id: Id, version: Id, user: Viewer,
                        session: SessionDep) -> VersionOut:
    return version_out(get_version(session, find_profile(session, profile_id), version))


@router.post("/profiles/preview", response_model=PreviewOut,
             summary="Target speed, curvature, yaw rate, slope and heading over time",
             responses=AUTHED | NOT_FOUND)
def preview_profile(body: PreviewIn, user: Viewer, session: SessionDep) -> PreviewOut:
    """Computed by the profile model (``TestProfile.state_at``, steering map Eq. 49-50) on
    ``points`` evenly spaced instants; nothing is stored."""
    if body.spec is not None:
        profile = validated_spec(body.spec)
    elif body.preset is not None:
        profile = preset_profile(body.preset)
    else:
        assert body.profile_id is not None
        stored = get_version(session, find_profile(session, body.profile_id), body.version)
        profile = validated_spec(stored.spec, ("stored", "spec"))
    return profile_preview(profile, body.points)


def profile_preview(profile: TestProfile, points: int) -> PreviewOut:
    times = np.linspace(0.0, profile.duration, points)
    steering = profile.steering.to_map()
    out: dict[str, list[Any]] = {k: [] for k in PreviewOut.model_fields}
    yaw, since, yaw_at_since, last_t, last_rate = 0.0, None, 0.0, 0.0, 0.0
    for t in times.tolist():
        state = profile.state_at(t)
        if state.curvature is not None:
            kappa = state.curvature
            yaw_rate = kappa * state.speed
        else:
            yaw_rate = steering.yaw_rate(state.steering_wheel_angle or 0.0)
            kappa = curvature_from_yaw(state.speed, yaw_rate)
        # the yaw angle by the trapezoid rule: a follow-yaw heading turns with it
        yaw += 0.5 * (yaw_rate + last_rate) * (t - last_t)
        last_t, last_rate = t, yaw_rate
        heading = state.heading
        if state.heading_mode == "follow-yaw":
            if state.heading_since != since:
                since, yaw_at_since = state.heading_since, yaw
            heading += yaw - yaw_at_since
        for key, value in (("time", t), ("speed", state.speed), ("curvature", kappa),
                           ("yaw_rate", yaw_rate), ("slope", state.slope),
                           ("heading", heading), ("segment", state.segment_index)):
            out[key].append(value)
    return PreviewOut(**out)

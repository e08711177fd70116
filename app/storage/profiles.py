"""Versioned test profiles: a profile is a name; its content is in immutable numbered versions.

A run references the exact version it ran. A campaign that varies parameters gets one version
per distinct point from ``profile_version``, which reuses a version with identical content.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.storage.models import NAME_LENGTH, Profile, ProfileVersion, User
from core.profiles.schema import TestProfile

Spec = Mapping[str, Any] | TestProfile


def _as_dict(spec: Spec) -> dict[str, Any]:
    if isinstance(spec, TestProfile):
        return spec.to_dict()
    if not isinstance(spec, Mapping):
        raise ValueError(f"spec: expected a profile or a JSON object, got {type(spec).__name__}")
    return dict(spec)


def spec_hash(spec: Spec) -> str:
    """SHA-256 of the canonical JSON (sorted keys, no spaces) of a profile."""
    text = json.dumps(_as_dict(spec), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def create_profile(
    session: Session, name: str, spec: Spec, description: str = "", user: User | None = None
) -> ProfileVersion:
    """A new profile with ``spec`` as version 1 (flushed, not committed).

    ValueError if the name is empty or taken. ``spec`` should already be valid
    (``core.profiles.profile_from_dict``); it is stored as given.
    """
    name = name.strip()
    if not name or len(name) > NAME_LENGTH:
        raise ValueError(f"name: must be 1 to {NAME_LENGTH} characters")
    if session.scalar(select(Profile.id).where(Profile.name == name)) is not None:
        raise ValueError(f"name: a profile named {name!r} already exists")
    profile = Profile(name=name, description=description)
    return add_version(session, profile, spec, user)


def add_version(
    session: Session, profile: Profile, spec: Spec, user: User | None = None
) -> ProfileVersion:
    """Append a new version (the next number) holding ``spec`` (flushed, not committed)."""
    data = _as_dict(spec)
    session.add(profile)
    session.flush()  # gives a new profile its id and writes versions added before
    last = session.scalar(
        select(func.max(ProfileVersion.version)).where(ProfileVersion.profile_id == profile.id)
    )
    version = ProfileVersion(
        version=(last or 0) + 1, spec=data, spec_hash=spec_hash(data), created_by=user
    )
    profile.versions.append(version)
    session.flush()
    return version


def profile_version(
    session: Session, profile: Profile, spec: Spec, user: User | None = None
) -> ProfileVersion:
    """The version of ``profile`` with exactly this content: an existing one, else a new one."""
    session.add(profile)
    session.flush()
    existing = session.scalar(
        select(ProfileVersion)
        .where(ProfileVersion.profile_id == profile.id)
        .where(ProfileVersion.spec_hash == spec_hash(spec))
        .order_by(ProfileVersion.version)
        .limit(1)
    )
    return existing if existing is not None else add_version(session, profile, spec, user)


def latest_version(session: Session, profile: Profile) -> ProfileVersion:
    """The newest version of ``profile``."""
    session.flush()
    version = session.scalar(
        select(ProfileVersion)
        .where(ProfileVersion.profile_id == profile.id)
        .order_by(ProfileVersion.version.desc())
        .limit(1)
    )
    if version is None:
        raise ValueError(f"profile {profile.name!r} has no versions")
    return version

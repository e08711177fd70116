"""Loading profiles from dicts, JSON or YAML, with every error listed by field path.

``load_profile`` reads one file when given a path: the only I/O in core/, kept here so a profile
file can be checked with one call from the CLI, the server and notebooks alike.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from core.profiles.schema import DISTURBANCE_TYPES, TestProfile

SUFFIXES = (".json", ".yaml", ".yml")
DOCUMENT = "(document)"  # path of errors about the document as a whole


class ProfileError(ValueError):
    """An invalid profile. ``errors`` lists (field path, message), one per mistake."""

    def __init__(self, errors: Sequence[tuple[str, str]]) -> None:
        self.errors = list(errors)
        super().__init__(str(self))

    def __str__(self) -> str:
        return "\n".join(f"{path}: {message}" for path, message in self.errors)

    @classmethod
    def from_validation_error(cls, exc: ValidationError) -> ProfileError:
        return cls([(field_path(err["loc"]), err["msg"]) for err in exc.errors()])


def field_path(loc: Sequence[str | int]) -> str:
    """``("segments", 1, "start")`` → ``"segments.1.start"``, without union tags."""
    parts = [
        str(part)
        for position, part in enumerate(loc)
        if not _is_union_tag(loc, position)
    ]
    return ".".join(parts) or DOCUMENT


def _is_union_tag(loc: Sequence[str | int], position: int) -> bool:
    # pydantic puts the discriminator's value after the list index: disturbances.0.delay.start
    return (
        position == 2
        and loc[0] == "disturbances"
        and isinstance(loc[1], int)
        and loc[position] in DISTURBANCE_TYPES
        and len(loc) > 3
    )


def profile_from_dict(data: Mapping[str, Any]) -> TestProfile:
    """Validate a profile given as plain data; raises ProfileError listing every error."""
    if not isinstance(data, Mapping):
        kind = type(data).__name__
        raise ProfileError([(DOCUMENT, f"must be a mapping of profile fields, got {kind}")])
    try:
        return TestProfile.model_validate(dict(data))
    except ValidationError as exc:
        raise ProfileError.from_validation_error(exc) from exc


def load_profile(source: str | os.PathLike[str]) -> TestProfile:
    """A profile from a .json/.yaml/.yml file (by suffix) or from JSON or YAML text.

    A str without a newline that ends in one of those suffixes is a path; any other str is
    text (JSON if it starts with ``{``, else YAML).
    """
    if isinstance(source, os.PathLike) or _looks_like_path(source):
        path = Path(source)
        suffix = path.suffix.lower()
        if suffix not in SUFFIXES:
            raise ProfileError([(DOCUMENT, f"file suffix must be one of {SUFFIXES}, got {path}")])
        return profile_from_dict(_parse(path.read_text(encoding="utf-8"), suffix == ".json"))
    return profile_from_dict(_parse(source, source.lstrip().startswith("{")))


def _looks_like_path(text: str) -> bool:
    return "\n" not in text and text.strip().lower().endswith(SUFFIXES)


def _parse(text: str, is_json: bool) -> Any:
    try:
        return json.loads(text) if is_json else yaml.safe_load(text)
    except json.JSONDecodeError as exc:
        raise ProfileError([(DOCUMENT, f"invalid JSON: {exc}")]) from exc
    except yaml.YAMLError as exc:
        detail = " ".join(str(exc).split())
        raise ProfileError([(DOCUMENT, f"invalid YAML: {detail}")]) from exc

"""Campaigns: a base profile and a parameter sweep, one queued run per point of the product.

A sweep maps dotted field paths of the profile (``vehicle.mass``, ``segments.1.speed``,
``control.cross_coupling``) to lists of values. Every point is applied to the base profile and
validated before anything is stored; a point that makes an invalid profile is a 422 naming the
path and the point.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import APIRouter, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.api.deps import Operator, SchedulerDep, SessionDep, Viewer
from app.api.errors import AUTHED, CONFLICT, NOT_FOUND, error_item, invalid_many, not_found
from app.api.profiles import resolve_version, with_retry
from app.api.runs import choose_bench, new_run, run_out
from app.api.schemas import CampaignCreate, CampaignOut, Id
from app.storage import FINAL_STATES, Campaign, profile_version
from core.profiles import ProfileError, TestProfile, profile_from_dict

router = APIRouter(tags=["campaigns"])
MAX_RUNS = 1000  # per campaign: a typo in a sweep should not queue a week of tests


class SweepError(ValueError):
    """A bad sweep; ``path`` is the offending sweep key ("" for the sweep as a whole)."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path}: {message}" if path else message)
        self.path, self.message = path, message


def sweep_points(sweep: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """The cartesian product of the sweep as one {path: value} dict per point, in order
    (the last path varies fastest). No sweep is one point: the base profile."""
    for path, values in sweep.items():
        if not isinstance(values, Sequence) or isinstance(values, str) or not values:
            raise SweepError(path, "must be a non-empty list of values")
    count = 1
    for values in sweep.values():
        count *= len(values)
    if count > MAX_RUNS:
        raise SweepError("", f"the sweep makes {count} runs; at most {MAX_RUNS} per campaign")
    paths = list(sweep)
    return [dict(zip(paths, combo, strict=True))
            for combo in itertools.product(*(sweep[p] for p in paths))]


def set_path(spec: dict[str, Any], path: str, value: Any) -> None:
    """Set the field at dotted ``path`` (list items by index) in place; it must exist."""
    parts = path.split(".")
    node: Any = spec
    for depth, part in enumerate(parts):
        where = ".".join(parts[:depth]) or "the profile"
        last = depth == len(parts) - 1
        if isinstance(node, dict):
            if part not in node:
                fields = ", ".join(sorted(node)) or "none"
                raise SweepError(path, f"{where} has no field {part!r} (fields: {fields})")
            key: Any = part
        elif isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise SweepError(path, f"{where} is a list of {len(node)}: {part!r} is not an "
                                       "index in it")
            key = int(part)
        else:
            raise SweepError(path, f"{where} is a value, not an object or list")
        if last:
            node[key] = value
        else:
            node = node[key]


def point_profiles(base: TestProfile, points: list[dict[str, Any]]) -> list[TestProfile]:
    """Each point applied to ``base`` and validated; SweepError for the first bad one."""
    profiles = []
    for index, point in enumerate(points):
        spec = copy.deepcopy(base.to_dict())
        for path, value in point.items():
            set_path(spec, path, value)
        try:
            profiles.append(profile_from_dict(spec))
        except ProfileError as exc:
            problems = "; ".join(f"{p}: {m}" for p, m in exc.errors)
            shown = ", ".join(f"{p}={v!r}" for p, v in point.items())
            raise SweepError(next(iter(point)), f"point {index} ({shown}) makes an invalid "
                                                f"profile: {problems}") from exc
    return profiles


def campaign_out(session: Session, campaign: Campaign) -> CampaignOut:
    runs = [run_out(session, run) for run in campaign.runs]
    states: dict[str, int] = {}
    for run in runs:
        states[run.state.value] = states.get(run.state.value, 0) + 1
    version = campaign.profile_version
    return CampaignOut(
        id=campaign.id, name=campaign.name, description=campaign.description,
        profile_id=version.profile_id if version else None,
        profile_version=version.version if version else None, sweep=campaign.sweep,
        created_at=campaign.created_at,
        created_by=campaign.created_by.name if campaign.created_by else None,
        states=states, done=all(run.state in FINAL_STATES for run in runs), runs=runs,
    )


def _store_campaign(session: Session, body: CampaignCreate, user: Any) -> Campaign:
    """The campaign and its runs, committed (not yet queued)."""
    bench = choose_bench(session, body.bench)
    base_version = resolve_version(session, body.preset, body.profile_id, body.version)
    try:
        points = sweep_points(body.sweep)
        profiles = point_profiles(profile_from_dict(base_version.spec), points)
    except SweepError as exc:
        loc = ("body", "sweep", exc.path) if exc.path else ("body", "sweep")
        invalid_many([error_item(loc, exc.message)])
    campaign = Campaign(name=body.name, description=body.description,
                        profile_version=base_version, sweep=body.sweep, created_by=user)
    session.add(campaign)
    profile = base_version.profile
    for point, spec in zip(points, profiles, strict=True):
        version = profile_version(session, profile, spec, user)
        run = new_run(version, bench, user, realtime=body.realtime, hold=body.hold,
                      parameters=point)
        campaign.runs.append(run)
    session.commit()
    return campaign


@router.post("/campaigns", response_model=CampaignOut, status_code=status.HTTP_201_CREATED,
             summary="Create a campaign: one queued run per point of a parameter sweep",
             responses=AUTHED | NOT_FOUND | CONFLICT)
def create_campaign(body: CampaignCreate, user: Operator, session: SessionDep,
                    scheduler: SchedulerDep) -> CampaignOut:
    campaign = with_retry(session, lambda: _store_campaign(session, body, user))
    for run in campaign.runs:
        scheduler.queue(run.id)
    session.commit()
    session.refresh(campaign)
    return campaign_out(session, campaign)


@router.get("/campaigns", response_model=list[CampaignOut], summary="List campaigns",
            responses=AUTHED)
def list_campaigns(user: Viewer, session: SessionDep) -> list[CampaignOut]:
    campaigns = session.scalars(select(Campaign).order_by(Campaign.id.desc()).limit(200))
    return [campaign_out(session, c) for c in campaigns]


@router.get("/campaigns/{campaign_id}", response_model=CampaignOut,
            summary="A campaign with its runs' states and metrics", responses=AUTHED | NOT_FOUND)
def get_campaign(campaign_id: Id, user: Viewer, session: SessionDep) -> CampaignOut:
    campaign = session.get(Campaign, campaign_id)
    if campaign is None:
        not_found(f"campaign {campaign_id}")
    return campaign_out(session, campaign)

"""Request and response bodies of the REST API (pydantic models; they make the OpenAPI schema).

Request models forbid unknown fields, so a typo in a field name is a 422 that names it instead
of being ignored. Profile content (``spec``) is a free JSON object here and validated by
``core.profiles.profile_from_dict``, whose errors come back located under the field.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    WithJsonSchema,
    field_serializer,
    model_validator,
)

from app.storage.auth import PASSWORD_MAX, PASSWORD_MIN, check_password
from app.storage.models import NAME_LENGTH, EventKind, Role, RunState
from drivers.registry import kind_names

BenchKindName = Literal[kind_names()]  # type: ignore[valid-type] # drivers/registry.py's kinds

# A name that refers to something stored: anything a stored name may be (names stored before
# the stricter rules below must stay reachable).
Name = Annotated[str, Field(min_length=1, max_length=NAME_LENGTH, pattern=r"\S")]
# A new bench or user name: it goes into URL paths and logs, so a safe set of characters only.
SAFE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
SafeName = Annotated[str, Field(min_length=1, max_length=64, pattern=SAFE_NAME_PATTERN,
                                description="letters, digits, '.', '_', '-'; 64 at most, "
                                            "starting with a letter or digit")]
# A new profile, vehicle, soil or campaign name: free text, but one line without slashes.
_LABEL_CHAR = r"[^\x00-\x1f\x7f/\\]"
LABEL_PATTERN = rf"^{_LABEL_CHAR}*[^\s\x00-\x1f\x7f/\\]{_LABEL_CHAR}*$"
Label = Annotated[str, Field(min_length=1, max_length=NAME_LENGTH, pattern=LABEL_PATTERN,
                             description="one line, no '/' or '\\', not only spaces")]
DESCRIPTION_LENGTH = 10_000
Description = Annotated[str, Field(max_length=DESCRIPTION_LENGTH)]


def _password_rule(password: SecretStr) -> SecretStr:
    check_password(password.get_secret_value())  # the CLI's rule too; says how long it was
    return password


Password = Annotated[SecretStr, AfterValidator(_password_rule), WithJsonSchema(
    {"type": "string", "format": "password", "writeOnly": True,
     "minLength": PASSWORD_MIN, "maxLength": PASSWORD_MAX})]
Id = Annotated[int, Field(ge=1, le=2**31 - 1)]
Json = dict[str, Any]
Verdict = Literal["pass", "fail", "not judged"]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


def _one_source(model: Any, fields: tuple[str, ...]) -> Any:
    given = [name for name in fields if getattr(model, name) is not None]
    if len(given) != 1:
        raise ValueError(
            f"give exactly one of {', '.join(fields)} (got {', '.join(given) or 'none'})"
        )
    return model


# --- health and auth -------------------------------------------------------------------------


class HealthOut(BaseModel):
    status: Literal["ok"]
    version: str
    database_revision: str | None
    benches: dict[str, str] = Field(description="bench name → state")


class TokenOut(BaseModel):
    # A secret inside the server (never in a repr or log); revealed only in the JSON answer.
    access_token: Annotated[SecretStr, WithJsonSchema({"type": "string"})]
    token_type: Literal["bearer"] = "bearer"
    expires_at: datetime

    @field_serializer("access_token", when_used="json")
    def _reveal(self, token: SecretStr) -> str:
        return token.get_secret_value()


class UserOut(_Out):
    id: int
    name: str
    role: Role
    active: bool
    created_at: datetime


class UserCreate(_In):
    name: SafeName
    role: Role
    password: Password


class UserUpdate(_In):
    role: Role | None = None
    active: bool | None = None
    password: Password | None = None


# --- library: vehicles, soils, benches -----------------------------------------------------


class VehicleIn(_In):
    name: Label
    description: Description = ""
    params: Json = Field(description="the profile schema's `vehicle` object (SI units)")


class SoilIn(_In):
    name: Label
    description: Description = ""
    params: Json = Field(description="the profile schema's `soil` object (Bekker-Wong)")


class LibraryOut(_Out):
    id: int
    name: str
    description: str
    params: Json
    created_at: datetime


class NextRunOut(BaseModel):
    id: int
    profile: str


class BenchStatusOut(BaseModel):
    state: Literal["idle", "running", "estopped", "offline"]
    run_id: int | None = None
    worker_alive: bool = False
    estop_reason: str | None = None
    estopped_at: datetime | None = Field(None, description="when the e-stop latch was set")
    paused: bool = Field(False, description="the queue starts nothing until resumed (a reset "
                                            "pauses it: a reset never starts motion)")
    next_run: NextRunOut | None = Field(None, description="the queued run that starts next "
                                                          "(held runs aside), or null")
    worker: Json | None = Field(None, description="what its worker reported (pid, host)")


class BenchIn(_In):
    name: SafeName
    kind: BenchKindName = "emulated"
    config: Json = Field(default_factory=dict)
    description: Description = ""
    enabled: bool = True


class BenchUpdate(_In):
    config: Json | None = None
    description: Description | None = None
    enabled: bool | None = None


class BenchOut(_Out):
    id: int
    name: str
    kind: str
    config: Json
    description: str
    enabled: bool
    created_at: datetime
    status: BenchStatusOut


# --- profiles ----------------------------------------------------------------------------------


class PresetOut(BaseModel):
    name: str
    description: str
    duration: float
    spec: Json


class ProfileCreate(_In):
    """A new profile from a full spec or a copy of a preset; its name defaults to the spec's."""

    name: Label | None = None
    description: Description = ""
    spec: Json | None = None
    preset: Annotated[str, Field(max_length=NAME_LENGTH)] | None = None

    @model_validator(mode="after")
    def _check_source(self) -> Any:
        return _one_source(self, ("spec", "preset"))


class VersionCreate(_In):
    spec: Json


class VersionOut(_Out):
    id: int
    version: int
    spec: Json
    spec_hash: str
    created_at: datetime
    created_by: str | None = None


class ProfileOut(_Out):
    id: int
    name: str
    description: str
    created_at: datetime
    versions: list[int] = Field(description="the version numbers, oldest first")
    latest: VersionOut


class PreviewIn(_In):
    """What to preview: an unsaved spec, a preset or a stored profile (version)."""

    spec: Json | None = None
    preset: Annotated[str, Field(max_length=NAME_LENGTH)] | None = None
    profile_id: Id | None = None
    version: Annotated[int, Field(ge=1)] | None = None
    points: Annotated[int, Field(ge=2, le=20000)] = 500

    @model_validator(mode="after")
    def _check_source(self) -> Any:
        return _one_source(self, ("spec", "preset", "profile_id"))


class PreviewOut(BaseModel):
    """The profile's demands over time, as the model turns them into a turn and a slope."""

    time: list[float] = Field(description="s")
    speed: list[float] = Field(description="target vehicle speed, m/s")
    curvature: list[float] = Field(description="target curvature, 1/m (+ = left)")
    yaw_rate: list[float] = Field(description="rad/s (+ = left)")
    slope: list[float] = Field(description="rad")
    heading: list[float] = Field(description="heading against the fall line, rad")
    segment: list[int] = Field(description="index of the segment in force")


# --- runs, events, campaigns -----------------------------------------------------------------


class RunCreate(_In):
    """A run of a preset or of a stored profile (its latest version unless ``version``)."""

    preset: Annotated[str, Field(max_length=NAME_LENGTH)] | None = None
    profile_id: Id | None = None
    version: Annotated[int, Field(ge=1)] | None = None
    bench: Name | None = Field(None, description="bench name (default: the only/first bench)")
    realtime: bool = Field(True, description="false runs the emulated bench as fast as possible")
    hold: bool = Field(False, description="queue but do not start until POST .../start")

    @model_validator(mode="after")
    def _check_source(self) -> Any:
        return _one_source(self, ("preset", "profile_id"))


class TraceSummaryOut(BaseModel):
    channels: list[str]
    n_samples: int
    t_first: float | None
    t_last: float | None
    complete: bool


class RunOut(BaseModel):
    id: int
    state: RunState
    bench: str
    profile_id: int
    profile_name: str
    profile_version: int
    campaign_id: int | None
    realtime: bool
    hold: bool
    parameters: Json
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    created_by: str | None
    passed: bool | None
    verdict: str | None = Field(description="pass, fail or not judged; null until judged")
    measurements: list[Json] = Field(
        description="each {name, value, unit, low, high, outcome, reason}; empty until judged")
    message: str
    metrics: Json | None
    record: Json | None = Field(description="the run record (null before the run started)")
    notes: list[Json] = Field(description="operator notes: {user, time, text}")
    trace: TraceSummaryOut | None
    waiting: str | None = Field(None, description="why a queued run waits for its bench "
                                                  "(\"bench paused\", \"bench e-stopped\", "
                                                  "\"bench disabled\"), else null")


class NoteCreate(BaseModel):
    text: str = Field(min_length=1, max_length=10_000)


class RunPage(BaseModel):
    total: int
    items: list[RunOut]


class EventOut(BaseModel):
    id: int
    run_id: int | None
    bench: str | None
    time: datetime
    run_time: float | None
    kind: EventKind
    message: str
    user: str | None
    data: Json | None


class CampaignCreate(_In):
    """A campaign: a base profile and a parameter sweep, one run per point of the product."""

    name: Label
    description: Description = ""
    preset: Annotated[str, Field(max_length=NAME_LENGTH)] | None = None
    profile_id: Id | None = None
    version: Annotated[int, Field(ge=1)] | None = None
    sweep: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="dotted field path → values, e.g. {\"control.cross_coupling\": [true, "
        "false], \"segments.1.speed\": [3, 5]}; the runs are the cartesian product",
    )
    bench: Name | None = None
    realtime: bool = True
    hold: bool = False

    @model_validator(mode="after")
    def _check_source(self) -> Any:
        return _one_source(self, ("preset", "profile_id"))


class CampaignOut(BaseModel):
    id: int
    name: str
    description: str
    profile_id: int | None
    profile_version: int | None
    sweep: Json
    created_at: datetime
    created_by: str | None
    states: dict[str, int] = Field(description="run state → number of runs")
    done: bool = Field(description="every run has ended")
    runs: list[RunOut]


# --- traces ------------------------------------------------------------------------------------


class TraceOut(BaseModel):
    run_id: int
    time: list[float] = Field(description="s since the run started")
    channels: dict[str, list[float | None]] = Field(description="non-finite values are null")
    units: dict[str, str]
    downsampled: bool = Field(description="min/max decimated (peaks kept)")
    n_samples: int = Field(description="samples stored for the whole run")


ExportFormat = Literal["csv", "parquet", "mat", "mf4"]

"""Request and response bodies of the REST API (pydantic models; they make the OpenAPI schema).

Request models forbid unknown fields, so a typo in a field name is a 422 that names it instead
of being ignored. Profile content (``spec``), vehicle and soil ``params`` and bench ``config``
are documented with their own models' JSON schemas (``core.profiles``' pydantic models, the
CAN bench's config) but arrive here as JSON objects: the routes validate them with those
models, whose errors come back located under the field, and answer them as stored.
The app is built with ``separate_input_output_schemas=False`` (app.server), so that one
schema per model serves requests and answers alike.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SecretStr,
    WithJsonSchema,
    field_serializer,
    model_validator,
)

from app.storage.auth import PASSWORD_MAX, PASSWORD_MIN, check_password
from app.storage.models import NAME_LENGTH, EventKind, Role, RunState
from core.measurements import Outcome
from core.profiles import SoilSpec, TestProfile, VehicleSpec
from drivers.can.config import CanBenchConfig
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


def _as_given(value: Any) -> Any:
    return value


def shaped(model: Any) -> Any:
    """A JSON object as it is given, documented with ``model``'s JSON schema: the route checks
    it with the model itself (errors located under the field) and answers it as stored."""
    return Annotated[Json, BeforeValidator(_as_given, json_schema_input_type=model)]


ProfileSpec = shaped(TestProfile)
VehicleParams = shaped(VehicleSpec)
SoilParams = shaped(SoilSpec)
# The CAN kinds' config (drivers/registry.py's CanBenchConfig); the emulated kind takes {}.
BenchConfig = shaped(CanBenchConfig)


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
    params: VehicleParams = Field(description="the profile schema's `vehicle` object (SI units)")


class SoilIn(_In):
    name: Label
    description: Description = ""
    params: SoilParams = Field(description="the profile schema's `soil` object (Bekker-Wong)")


class VehicleOut(_Out):
    id: int
    name: str
    description: str
    params: VehicleParams
    created_at: datetime


class SoilOut(_Out):
    id: int
    name: str
    description: str
    params: SoilParams
    created_at: datetime


class WorkerInfo(BaseModel):
    """What a bench's worker reported when it connected."""

    model_config = ConfigDict(extra="allow")
    host: str | None = None
    pid: int | None = None


class NextRunOut(BaseModel):
    id: int
    profile: str


class ChamberSetpointsOut(BaseModel):
    temperature_c: float | None = None
    humidity_pct: float | None = None


class ChamberReadingOut(BaseModel):
    """The last chamber reading in a run's frames (kept after the run ends)."""

    run_id: int = Field(description="the run whose frames carried it")
    time: float = Field(description="its run time, s")
    temperature_c: float
    humidity_pct: float | None = None
    state: str | None = Field(None, description="stopped, running, alarm or fault")
    alarms: list[str] = Field(default_factory=list,
                              description="the alarms a chamber interlock of that run named")
    setpoints: ChamberSetpointsOut = Field(default_factory=ChamberSetpointsOut)


class BenchStatusOut(BaseModel):
    state: Literal["idle", "running", "estopped", "offline", "virtual"] = Field(
        description="virtual: a bench that runs nothing and holds runs simulated elsewhere")
    run_id: int | None = None
    worker_alive: bool = False
    estop_reason: str | None = None
    estopped_at: datetime | None = Field(None, description="when the e-stop latch was set")
    paused: bool = Field(False, description="the queue starts nothing until resumed (a reset "
                                            "pauses it: a reset never starts motion)")
    next_run: NextRunOut | None = Field(None, description="the queued run that starts next "
                                                          "(held runs aside), or null")
    worker: shaped(WorkerInfo) | None = Field(  # type: ignore[valid-type]
        None, description="what its worker reported (pid, host)")
    chamber: ChamberReadingOut | None = Field(
        None, description="the last chamber reading of a run on this bench, or null")


BENCH_CONFIG = "the CAN kinds' bus and bench settings (docs/can.md); {} for emulated"


class BenchIn(_In):
    name: SafeName
    kind: BenchKindName = "emulated"
    config: BenchConfig = Field(default_factory=dict, description=BENCH_CONFIG)
    description: Description = ""
    enabled: bool = True


class BenchUpdate(_In):
    config: BenchConfig | None = Field(None, description=BENCH_CONFIG)
    description: Description | None = None
    enabled: bool | None = None


class BenchOut(_Out):
    id: int
    name: str
    kind: str
    config: BenchConfig
    description: str
    enabled: bool
    created_at: datetime
    status: BenchStatusOut


# --- profiles ----------------------------------------------------------------------------------


class PresetOut(BaseModel):
    name: str
    description: str
    duration: float
    spec: ProfileSpec


class ProfileCreate(_In):
    """A new profile from a full spec or a copy of a preset; its name defaults to the spec's."""

    name: Label | None = None
    description: Description = ""
    spec: ProfileSpec | None = None
    preset: Annotated[str, Field(max_length=NAME_LENGTH)] | None = None

    @model_validator(mode="after")
    def _check_source(self) -> Any:
        return _one_source(self, ("spec", "preset"))


class VersionCreate(_In):
    spec: ProfileSpec


class VersionOut(_Out):
    id: int
    version: int
    spec: ProfileSpec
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

    spec: ProfileSpec | None = None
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


class MeasurementOut(BaseModel):
    """A measurement with its limits and outcome (core.measurements)."""

    name: str
    value: float | None = Field(description="null: no data")
    unit: str
    low: float | None = None
    high: float | None = None
    outcome: Outcome
    reason: str | None = Field(None, description="why it was not judged")


class ResponseTimeOut(BaseModel):
    mean: float | None = None
    max: float | None = None
    windows: int | None = None


class RunMetrics(BaseModel):
    """A run's metrics (core.metrics.run_metrics, the recorder's additions); a bench kind
    may add its own (a CAN bench its bus figures), hence further fields."""

    model_config = ConfigDict(extra="allow")
    status: str | None = Field(None, description="the run's end state")
    passed: bool | None = None
    verdict: Verdict | None = None
    failures: list[str] | None = Field(None, description="the failed measurements in words")
    measurements: list[shaped(MeasurementOut)] | None = None  # type: ignore[valid-type]
    samples: int | None = None
    wall_time_s: float | None = None
    simulated_time_s: float | None = None
    sync_deviation_max: float | None = Field(None, description="rad/s")
    sync_deviation_final: float | None = Field(None, description="rad/s")
    response_time_ms: ResponseTimeOut | None = None


class SoftwareRecord(BaseModel):
    name: str
    version: str
    git_commit: str | None


class FileRecord(BaseModel):
    path: str
    sha256: str | None


class BenchRecord(BaseModel):
    name: str | None
    kind: str
    config: BenchConfig
    files: dict[str, FileRecord] = Field(description="eds, dbc: the files a CAN bench used")


class ProfileRecord(BaseModel):
    name: str | None
    version: int | None
    spec_sha256: str


class RunRecord(BaseModel):
    """What ran, where, on what, by whom, when (app.run_record)."""

    model_config = ConfigDict(extra="allow")
    software: SoftwareRecord
    worker: WorkerInfo
    bench: BenchRecord
    profile: ProfileRecord
    operator: str | None
    queued_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    clock: Literal["real time", "virtual"]
    seed: int


class NoteOut(BaseModel):
    user: str
    time: datetime
    text: str


class TraceSummaryOut(BaseModel):
    channels: list[str]
    n_samples: int
    t_first: float | None
    t_last: float | None
    complete: bool


class ArchivedOut(BaseModel):
    path: str = Field(description="the directory `trackbench runs archive` wrote the run's MF4 "
                                  "and report to")
    at: datetime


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
    verdict: Verdict | None = Field(description="pass, fail or not judged; null until judged")
    measurements: list[shaped(MeasurementOut)] = Field(  # type: ignore[valid-type]
        description="each {name, value, unit, low, high, outcome, reason}; empty until judged")
    message: str
    metrics: shaped(RunMetrics) | None  # type: ignore[valid-type]
    record: shaped(RunRecord) | None = Field(  # type: ignore[valid-type]
        description="the run record (null before the run started)")
    notes: list[shaped(NoteOut)] = Field(  # type: ignore[valid-type]
        description="operator notes: {user, time, text}")
    trace: TraceSummaryOut | None
    archived: ArchivedOut | None = Field(
        None, description="where the run's trace went; null unless archived (its trace and "
                          "export then answer 410)")

    waiting: str | None = Field(None, description="why a queued run waits for its bench "
                                                  "(\"bench paused\", \"bench e-stopped\", "
                                                  "\"bench disabled\"), else null")

class RunMetricsOut(BaseModel):
    run_id: int
    state: RunState
    passed: bool | None
    metrics: shaped(RunMetrics) | None  # type: ignore[valid-type]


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
    sweep: dict[str, list[Any]] = Field(description="dotted field path → values")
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


# --- runs simulated elsewhere (app/api/run_import.py) --------------------------------------


class SoftwareIn(_In):
    """The software that simulated the run (app.run_record.software() of the client)."""

    name: Annotated[str, Field(min_length=1, max_length=64)] = "trackbench"
    version: Annotated[str, Field(min_length=1, max_length=64)]
    git_commit: Annotated[str, Field(max_length=64)] | None = None


class RunImportCreate(_In):
    """A run simulated elsewhere (a headless run of ``trackbench sweep --server``), stored on a
    virtual bench: its profile is a preset, a stored profile (version), or an inline ``spec``
    (stored as a version of the profile of the spec's name: an existing version with the same
    content, else a new one). Its clock is virtual; its seed is the profile's."""

    bench: Name = Field("virtual", description="a bench of kind virtual")
    preset: Annotated[str, Field(max_length=NAME_LENGTH)] | None = None
    profile_id: Id | None = None
    version: Annotated[int, Field(ge=1)] | None = None
    spec: ProfileSpec | None = None
    parameters: dict[str, str | int | float | bool | None] = Field(
        default_factory=dict, description="e.g. the sweep point's parameters")
    software: SoftwareIn | None = Field(None, description="default: the server's own")
    host: Annotated[str, Field(max_length=255)] | None = Field(
        None, description="the machine that simulated it (the record's worker.host)")
    pid: Annotated[int, Field(ge=0)] | None = None

    @model_validator(mode="after")
    def _check_source(self) -> Any:
        return _one_source(self, ("preset", "profile_id", "spec"))


class TraceBlockOut(BaseModel):
    """The imported run's trace as stored after the block."""

    run_id: int
    n_samples: int = Field(description="samples stored so far")
    t_last: float | None = Field(description="time of the last stored sample, s")


class ImportEventIn(_In):
    """An event of the run as its loop emitted it (core.loop.LoopEvent)."""

    time: Annotated[float, Field(allow_inf_nan=False)] | None = Field(
        None, description="run time, s")
    kind: Annotated[str, Field(min_length=1, max_length=32, pattern=r"^[a-z_]+$")] = Field(
        description="the loop's kind: start, end, limit_trip, fault, abort, ...")
    message: Annotated[str, Field(max_length=DESCRIPTION_LENGTH)]


ImportEndState = Literal["completed", "aborted", "failed", "interrupted"]


class RunImportFinish(_In):
    """The imported run's end: its state and events; the server computes its metrics,
    measurements and verdict from the stored trace, as for a run it executed."""

    state: ImportEndState
    message: Annotated[str, Field(max_length=DESCRIPTION_LENGTH)] = Field(
        "", description="why it ended (default: the last event that says why)")
    events: Annotated[list[ImportEventIn], Field(max_length=10_000)] = Field(
        default_factory=list)
    wall_time_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = Field(
        None, description="the simulation's wall-clock time")
    realtime_factor: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None

"""The database schema as SQLAlchemy 2 declarative models.

Portable by construction: only generic types (no SQLite-only or PostgreSQL-only SQL), so the
same models run on SQLite (the default) and PostgreSQL by changing the URL. Enumerations are
stored as short strings with a CHECK constraint (``native_enum=False``), timestamps as UTC.
The schema is created and changed only by the Alembic migrations in ``migrations/``; a test
checks that the migrations and these models agree.
"""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    event,
    inspect,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, validates
from sqlalchemy.types import TypeDecorator

from app.storage.run_states import RunState, as_state, check_transition

# Deterministic constraint names, so that later migrations can drop or alter them by name
# (SQLite batch migrations need names too).
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

NAME_LENGTH = 200


def utcnow() -> datetime:
    """The current time, timezone-aware in UTC (the only kind of time the database holds)."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp stored in UTC and always read back timezone-aware.

    SQLite has no timezone type and returns naive datetimes, PostgreSQL returns aware ones; this
    makes both behave the same. Naive datetimes are refused: their meaning is ambiguous.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"timestamp {value!r} has no timezone; use an aware datetime (UTC)")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Role(enum.StrEnum):
    VIEWER = "viewer"
    OPERATOR = "operator"
    ADMIN = "admin"


class EventKind(enum.StrEnum):
    STATE = "state"  # a run changed state (written by app.storage.runs.transition)
    LIMIT_TRIP = "limit_trip"
    FAULT = "fault"
    OPERATOR_ACTION = "operator_action"  # start, abort, e-stop, ... with the user who did it
    INFO = "info"


def _string_enum(cls: type[enum.Enum], name: str) -> Enum:
    # Store the lower-case values (not the member names) as VARCHAR + CHECK on every database.
    return Enum(
        cls,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=16,
        validate_strings=True,
        values_callable=lambda members: [member.value for member in members],
    )


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}


# SQLite only aliases the rowid for INTEGER PRIMARY KEY; big tables get BIGINT elsewhere.
BigId = BigInteger().with_variant(Integer(), "sqlite")


class Vehicle(Base):
    """A vehicle in the library: its parameters as the profile schema's ``vehicle`` JSON."""

    __tablename__ = "vehicles"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    params: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Soil(Base):
    """A soil in the library: Bekker-Wong parameters as the profile schema's ``soil`` JSON."""

    __tablename__ = "soils"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    params: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class BenchRow(Base):
    """A test bench: ``kind`` says which driver runs it (``emulated``, ``can``).

    ``estop_reason`` is the e-stop latch (``"e-stopped by alice"``; NULL = not latched), kept
    here so that it survives a server restart; only a reset clears it (see ``app.scheduler``).
    """

    __tablename__ = "benches"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    kind: Mapped[str] = mapped_column(String(32), default="emulated")
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    description: Mapped[str] = mapped_column(Text, default="")
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    estop_reason: Mapped[str | None] = mapped_column(Text)
    estopped_at: Mapped[datetime | None]


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    role: Mapped[Role] = mapped_column(_string_enum(Role, "role"))
    password_hash: Mapped[str] = mapped_column(String(255))  # argon2id, see app.storage.auth
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    tokens: Mapped[list[ApiToken]] = relationship(
        back_populates="user", cascade="all, delete-orphan", passive_deletes=True
    )


class ApiToken(Base):
    """A bearer token. Only its SHA-256 is stored: a database leak does not leak tokens."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)

    user: Mapped[User] = relationship(back_populates="tokens")


class Profile(Base):
    """A named test profile; its content lives in immutable, numbered versions."""

    __tablename__ = "profiles"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    versions: Mapped[list[ProfileVersion]] = relationship(
        back_populates="profile", order_by="ProfileVersion.version", cascade="all"
    )


class ProfileVersion(Base):
    """One immutable version: the full profile JSON (``TestProfile.to_dict()``).

    ``spec_hash`` is the SHA-256 of the canonical JSON, so identical content is found again
    instead of stored twice (see ``app.storage.profiles.profile_version``).
    """

    __tablename__ = "profile_versions"
    __table_args__ = (UniqueConstraint("profile_id", "version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    profile_id: Mapped[int] = mapped_column(ForeignKey("profiles.id"), index=True)
    version: Mapped[int]
    spec: Mapped[dict[str, Any]]
    spec_hash: Mapped[str] = mapped_column(String(64), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))

    profile: Mapped[Profile] = relationship(back_populates="versions")
    created_by: Mapped[User | None] = relationship()


@event.listens_for(ProfileVersion, "before_update")
def _versions_are_immutable(_mapper: Any, _connection: Any, target: ProfileVersion) -> None:
    state = inspect(target)
    changed = [a.key for a in state.mapper.column_attrs if state.attrs[a.key].history.has_changes()]
    if changed:
        raise ValueError(
            f"profile version {target.id} is immutable (tried to change {', '.join(changed)}); "
            "add a new version instead"
        )


class Campaign(Base):
    """A named set of runs, e.g. a parameter sweep over a base profile version."""

    __tablename__ = "campaigns"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), index=True)
    description: Mapped[str] = mapped_column(Text, default="")
    profile_version_id: Mapped[int | None] = mapped_column(ForeignKey("profile_versions.id"))
    sweep: Mapped[dict[str, Any]] = mapped_column(default=dict)  # the sweep spec as given
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))

    profile_version: Mapped[ProfileVersion | None] = relationship()
    created_by: Mapped[User | None] = relationship()
    runs: Mapped[list[Run]] = relationship(back_populates="campaign", order_by="Run.id")


class Run(Base):
    """One test run on one bench, of one exact profile version.

    ``state`` follows the state machine in ``app.storage.run_states`` (checked on every assignment);
    use ``transition`` to change it, which also sets the timestamps and logs a state event.
    ``parameters`` holds the sweep point of a campaign run (already applied in the version).
    """

    __tablename__ = "runs"
    __table_args__ = (Index("ix_runs_bench_id_state", "bench_id", "state"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    profile_version_id: Mapped[int] = mapped_column(ForeignKey("profile_versions.id"), index=True)
    bench_id: Mapped[int] = mapped_column(ForeignKey("benches.id"))
    campaign_id: Mapped[int | None] = mapped_column(ForeignKey("campaigns.id"), index=True)
    state: Mapped[RunState] = mapped_column(_string_enum(RunState, "run_state"))
    realtime: Mapped[bool] = mapped_column(Boolean, default=True)
    parameters: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)  # = queued at
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    metrics: Mapped[dict[str, Any] | None]
    passed: Mapped[bool | None] = mapped_column(Boolean)
    message: Mapped[str] = mapped_column(Text, default="")  # why it failed / was aborted
    verdict: Mapped[str | None] = mapped_column(String(16))  # pass, fail, not judged
    record: Mapped[dict[str, Any] | None]  # the run record at its start (app.run_record)
    notes: Mapped[list[Any] | None]  # operator notes: {"user", "time", "text"}
    archive_path: Mapped[str | None] = mapped_column(Text)  # `trackbench runs archive` wrote
    archived_at: Mapped[datetime | None]  # its MF4 and report there; its trace is pruned

    profile_version: Mapped[ProfileVersion] = relationship()
    bench: Mapped[BenchRow] = relationship()
    campaign: Mapped[Campaign | None] = relationship(back_populates="runs")
    created_by: Mapped[User | None] = relationship()
    events: Mapped[list[EventRow]] = relationship(
        back_populates="run", order_by="EventRow.id", cascade="all, delete-orphan"
    )
    trace: Mapped[TraceRow | None] = relationship(
        back_populates="run", cascade="all, delete-orphan", passive_deletes=True
    )

    def __init__(self, **fields: Any) -> None:
        fields.setdefault("state", RunState.QUEUED)
        super().__init__(**fields)

    @validates("state")
    def _check_state(self, _key: str, new: RunState | str) -> RunState:
        if self.state is not None and as_state(new) is self.state:
            return self.state  # setting the same state again (e.g. session.merge) changes nothing
        return check_transition(self.state, new, run_id=self.id)


class EventRow(Base):
    """Something that happened on a bench or in a run, with who and when."""

    __tablename__ = "events"
    __table_args__ = (
        Index("ix_events_run_id_time", "run_id", "time"),
        Index("ix_events_bench_id_time", "bench_id", "time"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    bench_id: Mapped[int | None] = mapped_column(ForeignKey("benches.id"))
    time: Mapped[datetime] = mapped_column(default=utcnow)
    run_time: Mapped[float | None] = mapped_column(Float)  # s since the run's trace started
    kind: Mapped[EventKind] = mapped_column(_string_enum(EventKind, "event_kind"))
    message: Mapped[str] = mapped_column(Text, default="")
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    data: Mapped[dict[str, Any] | None]

    run: Mapped[Run | None] = relationship(back_populates="events")
    bench: Mapped[BenchRow | None] = relationship()
    user: Mapped[User | None] = relationship()


# --- traces: see app.storage.traces for the layout and the algorithms -------------------------


class TraceRow(Base):
    """The header of one run's trace; ``n_samples``/``t_last`` grow with every flush."""

    __tablename__ = "traces"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), unique=True)
    channels: Mapped[list[Any]]  # channel names, in storage order
    dtype: Mapped[str] = mapped_column(String(8))  # numpy dtype of the channel data, e.g. "<f4"
    bucket_samples: Mapped[int]  # samples per bucket of summary level 1
    fanout: Mapped[int]  # level k+1 buckets are this many level k buckets
    block_buckets: Mapped[int]  # buckets per stored summary block
    n_samples: Mapped[int] = mapped_column(BigInteger, default=0)
    n_chunks: Mapped[int] = mapped_column(default=0)
    t_first: Mapped[float | None] = mapped_column(Float)
    t_last: Mapped[float | None] = mapped_column(Float)
    complete: Mapped[bool] = mapped_column(Boolean, default=False)  # closed normally
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    run: Mapped[Run] = relationship(back_populates="trace")


class TraceChunk(Base):
    """One flushed chunk: its sample range and its time stamps (float64 bytes)."""

    __tablename__ = "trace_chunks"
    __table_args__ = (
        Index("ix_trace_chunks_trace_id_first_sample", "trace_id", "first_sample", unique=True),
        Index("ix_trace_chunks_trace_id_t_last", "trace_id", "t_last"),
    )

    trace_id: Mapped[int] = mapped_column(
        ForeignKey("traces.id", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    first_sample: Mapped[int] = mapped_column(BigInteger)  # index of the chunk's first sample
    n: Mapped[int]
    t_first: Mapped[float] = mapped_column(Float)
    t_last: Mapped[float] = mapped_column(Float)
    time: Mapped[bytes] = mapped_column(LargeBinary)


class CanLogChunk(Base):
    """A piece of a CAN run's bus log (BLF, python-can's BLFWriter), in the order the worker
    sent it: the file is the pieces joined by ``seq``. Deleted with its run."""

    __tablename__ = "can_log_chunks"

    run_id: Mapped[int] = mapped_column(
        ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class TraceChunkChannel(Base):
    """One channel of one chunk: ``n`` values as the trace's dtype, little-endian bytes."""

    __tablename__ = "trace_chunk_channels"

    trace_id: Mapped[int] = mapped_column(
        ForeignKey("traces.id", ondelete="CASCADE"), primary_key=True
    )
    channel: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    seq: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class TraceSummary(Base):
    """A block of min/max buckets of one pyramid level, all channels.

    ``time`` is (n, 2) float64: each bucket's first and last sample time. ``data`` is (n, 2, C)
    in the trace's dtype: per bucket and channel the two extremes in the order they occurred.
    """

    __tablename__ = "trace_summaries"

    trace_id: Mapped[int] = mapped_column(
        ForeignKey("traces.id", ondelete="CASCADE"), primary_key=True
    )
    level: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    block: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    n: Mapped[int]
    time: Mapped[bytes] = mapped_column(LargeBinary)
    data: Mapped[bytes] = mapped_column(LargeBinary)

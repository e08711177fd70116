"""Storage: migrations, models, the run state machine, versioned profiles, passwords and tokens."""

from __future__ import annotations

import io
import subprocess
import sys
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, inspect, select, text
from sqlalchemy.exc import IntegrityError, StatementError
from sqlalchemy.orm import Session

from app.storage import (
    ApiToken,
    Base,
    BenchRow,
    Campaign,
    EventKind,
    EventRow,
    Profile,
    ProfileVersion,
    Role,
    Run,
    RunState,
    Soil,
    User,
    Vehicle,
    add_version,
    authenticate,
    check_transition,
    create_profile,
    create_user,
    current_revision,
    downgrade,
    hash_password,
    hash_token,
    head_revision,
    issue_token,
    latest_version,
    make_engine,
    make_sessionmaker,
    profile_version,
    revoke_token,
    transition,
    upgrade,
    user_for_token,
    utcnow,
    verify_password,
)
from app.storage.engine import REPO_ROOT, alembic_config
from core.profiles.presets import preset, preset_names
from tests.conftest import Databases

pytestmark = pytest.mark.integration

TABLES = {
    "vehicles", "soils", "benches", "users", "api_tokens", "profiles", "profile_versions",
    "campaigns", "runs", "events", "traces", "trace_chunks", "trace_chunk_channels",
    "trace_summaries", "can_log_chunks",
}  # fmt: skip


@pytest.fixture
def engine(database_url: str) -> Iterator[Engine]:
    """An engine on a fresh migrated database, SQLite and PostgreSQL in turn (conftest.py)."""
    engine = make_engine(database_url)
    yield engine
    engine.dispose()


@pytest.fixture
def session(engine: Engine) -> Session:
    with make_sessionmaker(engine)() as session:
        yield session
        session.rollback()


def tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


# --- migrations and engine ------------------------------------------------------------------


def test_migrations_upgrade_downgrade_and_upgrade_again(empty_database_url: str) -> None:
    url = empty_database_url
    assert current_revision(url) is None
    upgrade(url)
    assert current_revision(url) == head_revision()
    assert tables(url) == TABLES
    downgrade(url, "base")
    assert current_revision(url) is None
    assert tables(url) == set()
    upgrade(url)
    assert tables(url) == TABLES


def columns(url: str, table: str) -> set[str]:
    engine = make_engine(url)
    try:
        return {column["name"] for column in inspect(engine).get_columns(table)}
    finally:
        engine.dispose()


def test_migration_0002_adds_the_estop_latch_and_its_downgrade_keeps_the_benches(
    empty_database_url: str,
) -> None:
    url = empty_database_url
    upgrade(url)
    latch = {"estop_reason", "estopped_at"}
    assert latch <= columns(url, "benches")
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session, session.begin():
            bench = BenchRow(name="rig", estop_reason="e-stopped by alice", estopped_at=utcnow())
            # a run on it: the downgrade must not drop and copy the table its runs reference
            session.add(Run(bench=bench, profile_version=create_profile(
                session, "straight", preset("straight"))))
        downgrade(url, "0001")
        assert current_revision(url) == "0001"
        assert not latch & columns(url, "benches")
        with engine.connect() as connection:
            assert connection.execute(text("SELECT name FROM benches")).scalars().all() == ["rig"]
            assert connection.execute(text("SELECT count(*) FROM runs")).scalar() == 1
            if engine.dialect.name == "sqlite":  # PostgreSQL never lets a foreign key dangle
                assert connection.exec_driver_sql("PRAGMA foreign_key_check").all() == []
        upgrade(url)
        with make_sessionmaker(engine)() as session:
            bench = session.scalar(select(BenchRow))
            assert bench.name == "rig" and bench.estop_reason is bench.estopped_at is None
    finally:
        engine.dispose()


def test_migration_0003_adds_verdict_record_and_notes_and_its_downgrade_keeps_the_runs(
    empty_database_url: str,
) -> None:
    url = empty_database_url
    upgrade(url)
    added = {"verdict", "record", "notes"}
    assert added <= columns(url, "runs")
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session, session.begin():
            session.add(Run(bench=BenchRow(name="rig"), verdict="pass", record={"seed": 3},
                            notes=[{"user": "alice", "text": "ok"}],
                            profile_version=create_profile(session, "straight",
                                                           preset("straight"))))
        downgrade(url, "0002")
        assert not added & columns(url, "runs")
        with engine.connect() as connection:
            assert connection.execute(text("SELECT count(*) FROM runs")).scalar() == 1
        upgrade(url)
        with make_sessionmaker(engine)() as session:
            run = session.scalar(select(Run))
            assert run.verdict is run.record is run.notes is None
    finally:
        engine.dispose()


def test_migration_0005_adds_the_conditioning_state_and_keeps_runs_and_events(
    empty_database_url: str,
) -> None:
    url = empty_database_url
    upgrade(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session, session.begin():
            run = Run(bench=BenchRow(name="rig"), profile_version=create_profile(
                session, "cold", preset("cold-start")))
            session.add(run)
            session.flush()
            transition(run, RunState.RUNNING)  # an event that references the run
        downgrade(url, "0004")  # below 0005: no conditioning state
        upgrade(url)  # through 0005 again, with a run and its event stored
        with make_sessionmaker(engine)() as session, session.begin():
            fresh = Run(bench=session.scalar(select(BenchRow)),
                        profile_version=session.scalar(select(Run)).profile_version)
            session.add(fresh)
            session.flush()
            transition(fresh, RunState.CONDITIONING)
        with engine.connect() as connection:  # nothing copied away, the CHECK still holds
            assert connection.execute(text("SELECT count(*) FROM events")).scalar() == 2
            if engine.dialect.name == "sqlite":  # the CHECK text was edited in place
                assert connection.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
            with pytest.raises(IntegrityError):
                connection.execute(text("UPDATE runs SET state = 'paused'"))
        downgrade(url, "0004")
        with engine.connect() as connection:
            states = connection.execute(text("SELECT state FROM runs ORDER BY id")).scalars()
            assert states.all() == ["running", "interrupted"]
            assert connection.execute(text("SELECT count(*) FROM events")).scalar() == 2
    finally:
        engine.dispose()


def test_migrated_schema_matches_the_models(engine: Engine) -> None:
    with engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    assert differences == []


def test_alembic_command_line_from_the_repository_root(empty_database_url: str) -> None:
    url = empty_database_url
    alembic = Path(sys.executable).with_name("alembic")
    result = subprocess.run(
        [str(alembic), "-x", f"url={url}", "upgrade", "head"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert current_revision(url) == head_revision()


def test_migrations_render_for_postgresql_offline() -> None:
    # Offline mode writes the SQL without a server: the migration must not need SQLite.
    config = alembic_config("postgresql://user@localhost/trackbench")
    config.output_buffer = io.StringIO()
    command.upgrade(config, "head", sql=True)
    sql = config.output_buffer.getvalue()
    assert "CREATE TABLE trace_summaries" in sql
    assert "BYTEA" in sql and "TIMESTAMP WITH TIME ZONE" in sql
    assert "AUTOINCREMENT" not in sql and "PRAGMA" not in sql


def test_sqlite_connections_use_wal(databases: Databases) -> None:
    with databases.new("sqlite") as url:
        engine = make_engine(url)
        with engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
        engine.dispose()


def test_foreign_keys_are_enforced(engine: Engine) -> None:
    with pytest.raises(IntegrityError):
        with engine.begin() as connection:
            connection.execute(
                EventRow.__table__.insert().values(run_id=999_999, kind="info", message="")
            )


def test_database_rejects_a_state_outside_the_enum(engine: Engine, session: Session) -> None:
    run = new_run(session)
    session.commit()
    with pytest.raises(IntegrityError):
        with engine.begin() as connection:
            connection.execute(
                text("UPDATE runs SET state = 'exploded' WHERE id = :id"), {"id": run.id}
            )


# --- models ---------------------------------------------------------------------------------


def new_run(session: Session, bench: BenchRow | None = None, **fields: object) -> Run:
    if bench is None:
        bench = session.scalar(select(BenchRow).where(BenchRow.name == "bench-a")) or BenchRow(
            name="bench-a"
        )
    profile = session.scalar(select(Profile).where(Profile.name == "straight"))
    if profile is None:
        version = create_profile(session, "straight", preset("straight"))
    else:
        version = latest_version(session, profile)
    run = Run(bench=bench, profile_version=version, **fields)
    session.add(run)
    session.flush()
    return run


def test_models_round_trip(engine: Engine) -> None:
    factory = make_sessionmaker(engine)
    when = datetime(2024, 5, 1, 12, 30, tzinfo=UTC)
    with factory() as session:
        user = create_user(session, "ada", "operator", "s3cret")
        session.add_all([
            Vehicle(name="38 t", params={"mass": 38000.0}, description="paper"),
            Soil(name="clayey", params={"n": 0.5, "k_c": 1.0}),
        ])  # fmt: skip
        bench = BenchRow(name="round-trip", kind="emulated", config={"realtime": True})
        version = create_profile(session, "ramp", {"name": "ramp", "duration": 10.0}, user=user)
        campaign = Campaign(
            name="sweep", profile_version=version, sweep={"slope_deg": [0, 5, 10]}, created_by=user
        )
        run = Run(
            bench=bench,
            profile_version=version,
            campaign=campaign,
            realtime=False,
            parameters={"slope_deg": 5},
            created_by=user,
        )
        session.add(run)
        session.flush()
        transition(run, "running", at=when, user=user)
        transition(run, RunState.COMPLETED, at=when + timedelta(seconds=10))
        run.metrics, run.passed = {"speed_error_pct": 1.2}, True
        run.events.append(
            EventRow(
                bench=bench,
                kind=EventKind.LIMIT_TRIP,
                message="torque",
                user=user,
                run_time=3.25,
                data={"limit": 5000.0},
            )
        )
        session.commit()
        ids = run.id, campaign.id, user.id

    with factory() as session:
        run = session.get(Run, ids[0])
        assert run.state is RunState.COMPLETED and run.state == "completed"
        assert run.started_at == when and run.started_at.tzinfo is not None
        assert run.finished_at == when + timedelta(seconds=10)
        assert run.created_at.tzinfo is not None
        assert (run.realtime, run.parameters, run.passed) == (False, {"slope_deg": 5}, True)
        assert run.metrics == {"speed_error_pct": 1.2}
        assert run.bench.name == "round-trip" and run.bench.config == {"realtime": True}
        assert run.profile_version.spec == {"name": "ramp", "duration": 10.0}
        assert run.profile_version.created_by.name == "ada"
        assert run.campaign.sweep == {"slope_deg": [0, 5, 10]}
        assert [r.id for r in session.get(Campaign, ids[1]).runs] == [run.id]
        kinds = [(e.kind, e.message) for e in run.events]
        assert kinds == [
            (EventKind.STATE, "queued → running"),
            (EventKind.STATE, "running → completed"),
            (EventKind.LIMIT_TRIP, "torque"),
        ]
        assert run.events[0].user.name == "ada" and run.events[0].bench.name == "round-trip"
        assert run.events[2].run_time == 3.25 and run.events[2].data == {"limit": 5000.0}
        assert session.scalar(select(Vehicle.params).where(Vehicle.name == "38 t")) == {
            "mass": 38000.0
        }
        assert session.scalar(select(Soil.params).where(Soil.name == "clayey"))["n"] == 0.5
        assert session.get(User, ids[2]).role is Role.OPERATOR


def test_naive_timestamps_are_refused(session: Session) -> None:
    session.add(BenchRow(name="naive", created_at=datetime(2024, 1, 1)))
    with pytest.raises(StatementError, match="no timezone"):
        session.flush()


# --- the run state machine ------------------------------------------------------------------

LEGAL = {
    ("queued", "running"), ("queued", "aborted"), ("running", "completed"),
    ("running", "aborted"), ("running", "failed"), ("running", "interrupted"),
}  # fmt: skip
PATH_TO = {
    "queued": [], "running": ["running"], "completed": ["running", "completed"],
    "aborted": ["aborted"], "failed": ["running", "failed"],
    "interrupted": ["running", "interrupted"],
}  # fmt: skip
PAIRS = [(old, new) for old in PATH_TO for new in PATH_TO]


def run_in(state: str) -> Run:
    run = Run(bench=BenchRow(name="sm"), realtime=True)
    for step in PATH_TO[state]:
        transition(run, step)
    assert run.state == state
    return run


@pytest.mark.parametrize(("old", "new"), PAIRS, ids=[f"{a}-{b}" for a, b in PAIRS])
def test_every_transition(old: str, new: str) -> None:
    run = run_in(old)
    events_before = len(run.events)
    if (old, new) in LEGAL:
        event = transition(run, new, message="because")
        assert run.state is RunState(new)
        assert event.kind is EventKind.STATE and event.data == {"from": old, "to": new}
        assert run.events[-1] is event and run.message == "because"
        assert (run.started_at is not None) == (new != "aborted" or old == "running")
        assert (run.finished_at is not None) == (new != "running")
    else:
        with pytest.raises(ValueError, match=f"illegal state transition {old} → {new}"):
            transition(run, new)
        assert run.state == old and len(run.events) == events_before
        if old != new:  # assigning the same state again is a no-op, not a transition
            with pytest.raises(ValueError, match="illegal"):
                run.state = RunState(new)  # no way around the state machine


def test_new_runs_start_queued_and_states_must_exist() -> None:
    assert Run().state is RunState.QUEUED
    with pytest.raises(ValueError, match="starts queued, not running"):
        Run(state="running")
    with pytest.raises(ValueError, match="unknown run state 'paused'"):
        check_transition("queued", "paused")
    with pytest.raises(ValueError, match="unknown run state"):
        check_transition("paused", "queued")


def test_a_stored_final_run_cannot_restart(engine: Engine) -> None:
    factory = make_sessionmaker(engine)
    with factory() as session:
        run = new_run(session)
        transition(run, "aborted", message="operator")
        session.commit()
        run_id = run.id
    with factory() as session:
        run = session.get(Run, run_id)
        assert run.started_at is None and run.finished_at is not None
        with pytest.raises(ValueError, match=f"run {run_id}: illegal state transition aborted"):
            transition(run, "running")


# --- versioned profiles ---------------------------------------------------------------------


def test_profile_versions_are_numbered_deduplicated_and_immutable(session: Session) -> None:
    first = create_profile(session, "versioned", preset("straight"))
    profile = first.profile
    assert first.version == 1 and first.spec == preset("straight").to_dict()
    assert profile_version(session, profile, preset("straight")) is first
    changed = {**first.spec, "description": "slower"}
    second = profile_version(session, profile, changed)
    third = add_version(session, profile, changed)  # an explicit new version is always new
    assert (second.version, third.version) == (2, 3)
    assert latest_version(session, profile) is third
    assert [v.version for v in profile.versions] == [1, 2, 3]
    with pytest.raises(ValueError, match="already exists"):
        create_profile(session, "versioned", {})
    session.commit()
    first.spec = {"name": "edited"}
    with pytest.raises(ValueError, match="immutable"):
        session.flush()


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_round_trips_as_a_version(session: Session, name: str) -> None:
    version = create_profile(session, f"preset {name}", preset(name))
    session.flush()
    session.expire(version)
    assert session.get(ProfileVersion, version.id).spec == preset(name).to_dict()


# --- users, passwords, tokens ---------------------------------------------------------------


def test_password_hashing_verifies_and_rejects() -> None:
    hashed = hash_password("correct horse")
    assert hashed.startswith("$argon2id$") and "correct horse" not in hashed
    assert hashed != hash_password("correct horse")  # salted
    assert verify_password(hashed, "correct horse")
    assert not verify_password(hashed, "correct horse ")
    assert not verify_password(hashed, "")
    assert not verify_password("not a hash", "correct horse")
    with pytest.raises(ValueError, match="password"):
        hash_password("")


def test_users_and_authentication(session: Session) -> None:
    user = create_user(session, "grace", Role.ADMIN, "pw-1")
    session.flush()
    assert authenticate(session, "grace", "pw-1") is user
    assert authenticate(session, "grace", "pw-2") is None
    assert authenticate(session, "nobody", "pw-1") is None
    user.active = False
    assert authenticate(session, "grace", "pw-1") is None
    with pytest.raises(ValueError, match="already exists"):
        create_user(session, "grace", "viewer", "x")
    with pytest.raises(ValueError, match="unknown role 'root'"):
        create_user(session, "linus", "root", "x")
    with pytest.raises(ValueError, match="name"):
        create_user(session, "  ", "viewer", "x")


def test_tokens_store_only_a_hash_and_expire(session: Session) -> None:
    user = create_user(session, "tok", "viewer", "pw")
    now = datetime(2030, 1, 1, tzinfo=UTC)
    token = issue_token(session, user, timedelta(hours=1), now=now)
    session.flush()
    stored = session.scalars(select(ApiToken).where(ApiToken.user_id == user.id)).one()
    assert stored.token_hash == hash_token(token) and token not in stored.token_hash
    assert user_for_token(session, token, now=now + timedelta(minutes=59)) is user
    assert user_for_token(session, token, now=now + timedelta(hours=1)) is None  # expired
    assert user_for_token(session, token + "x", now=now) is None
    assert revoke_token(session, token) and not revoke_token(session, "unknown")
    assert user_for_token(session, token, now=now) is None
    with pytest.raises(ValueError, match="lifetime"):
        issue_token(session, user, timedelta(0))

"""Runs: the state ``conditioning`` (queued -> conditioning -> running: the environmental
chamber is brought to the profile's conditions before the drive test). Only the CHECK constraint
of ``runs.state`` (``ck_runs_run_state``) changes; the column is VARCHAR(16) already.

SQLite cannot alter a CHECK constraint, and the usual batch copy of ``runs`` would drop the
table its events and traces reference (their ON DELETE CASCADE would delete them). Loosening a
CHECK does not change what is stored, so on SQLite the table's recorded SQL is edited in place
(PRAGMA writable_schema, the method SQLite documents for such changes); PostgreSQL drops and
recreates the constraint.

Revision ID: 0005
Revises: 0003 (the bench ``paused`` flag, 0004, is written in parallel: re-chain after it)
Create Date: 2027-02-03 10:00:00.000000
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OLD = ("queued", "running", "completed", "aborted", "failed", "interrupted")
NEW = (*OLD, "conditioning")
CONSTRAINT = "ck_runs_run_state"


def _check(states: Sequence[str]) -> str:
    return "state IN (" + ", ".join(f"'{s}'" for s in states) + ")"


def _sqlite_replace_check(old: Sequence[str], new: Sequence[str]) -> None:
    connection = op.get_bind()
    sql = connection.exec_driver_sql(
        "SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'runs'").scalar()
    if _check(old) not in sql:
        raise RuntimeError(f"runs: the CHECK {_check(old)} is not in the table's SQL")
    version = connection.exec_driver_sql("PRAGMA schema_version").scalar()
    connection.exec_driver_sql("PRAGMA writable_schema = ON")
    connection.exec_driver_sql(
        "UPDATE sqlite_master SET sql = ? WHERE type = 'table' AND name = 'runs'",
        (sql.replace(_check(old), _check(new)),))
    connection.exec_driver_sql(f"PRAGMA schema_version = {int(version) + 1}")
    connection.exec_driver_sql("PRAGMA writable_schema = OFF")


def _replace_check(old: Sequence[str], new: Sequence[str]) -> None:
    if op.get_context().dialect.name == "sqlite":
        _sqlite_replace_check(old, new)
        return
    op.drop_constraint(op.f(CONSTRAINT), "runs", type_="check")  # op.f: the name as stored
    op.create_check_constraint(op.f(CONSTRAINT), "runs", _check(new))


def upgrade() -> None:
    _replace_check(OLD, NEW)


def downgrade() -> None:
    # a run cannot be conditioning while the server is down (a restart interrupts it)
    op.execute("UPDATE runs SET state = 'interrupted' WHERE state = 'conditioning'")
    _replace_check(NEW, OLD)

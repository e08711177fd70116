"""Runs: the verdict (``verdict``: pass, fail or not judged; NULL until judged), the run
record (``record``: software, worker, bench with file hashes, profile hash, operator, clock,
seed; see app.run_record) and operator notes (``notes``: a list of ``{"user", "time",
"text"}``), the last two JSON. All NULL on runs stored before this revision.

Revision ID: 0003
Revises: 0002
Create Date: 2027-01-20 10:00:00.000000
"""

import sqlite3
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("verdict", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("record", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("notes", sa.JSON(), nullable=True))


def downgrade() -> None:
    # In place, as in 0002: a batch copy of runs would drop the table its events and traces
    # reference, which SQLite's enforced foreign keys refuse.
    if op.get_context().dialect.name == "sqlite" and sqlite3.sqlite_version_info < (3, 35):
        raise RuntimeError(f"downgrading 0003 needs SQLite >= 3.35 (DROP COLUMN); this is "
                           f"{sqlite3.sqlite_version}")
    with op.batch_alter_table("runs", recreate="never") as batch:
        batch.drop_column("notes")
        batch.drop_column("record")
        batch.drop_column("verdict")

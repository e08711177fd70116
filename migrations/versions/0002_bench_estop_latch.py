"""Benches: a durable e-stop latch (``estop_reason``, ``estopped_at``; NULL = not latched), so
that a bench e-stopped before a server restart stays e-stopped until an operator resets it.

Revision ID: 0002
Revises: 0001
Create Date: 2027-01-08 10:00:00.000000
"""

import sqlite3
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("benches") as batch:
        batch.add_column(sa.Column("estop_reason", sa.Text(), nullable=True))
        batch.add_column(sa.Column("estopped_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    # Dropped in place (plain ALTER TABLE ... DROP COLUMN, SQLite >= 3.35): a batch copy of
    # benches would drop the old table, which runs and events reference, and SQLite's enforced
    # foreign keys refuse that as soon as a bench has a run.
    if op.get_context().dialect.name == "sqlite" and sqlite3.sqlite_version_info < (3, 35):
        raise RuntimeError(f"downgrading 0002 needs SQLite >= 3.35 (DROP COLUMN); this is "
                           f"{sqlite3.sqlite_version}")
    with op.batch_alter_table("benches", recreate="never") as batch:
        batch.drop_column("estopped_at")
        batch.drop_column("estop_reason")

"""Runs: where an archived run went (``archive_path``: the directory holding its MF4 and its
report, written by ``trackbench runs archive``) and when (``archived_at``). Its trace chunks
are pruned then; its record, measurements and events stay. NULL for a run not archived.

Revision ID: 0006
Revises: 0003
Create Date: 2027-02-10 10:00:00.000000
"""

import sqlite3
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("archive_path", sa.Text(), nullable=True))
        batch.add_column(sa.Column("archived_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    # In place, as in 0002 and 0003 (a batch copy of runs would drop the table its events and
    # traces reference, which SQLite's enforced foreign keys refuse).
    if op.get_context().dialect.name == "sqlite" and sqlite3.sqlite_version_info < (3, 35):
        raise RuntimeError(f"downgrading 0006 needs SQLite >= 3.35 (DROP COLUMN); this is "
                           f"{sqlite3.sqlite_version}")
    with op.batch_alter_table("runs", recreate="never") as batch:
        batch.drop_column("archived_at")
        batch.drop_column("archive_path")

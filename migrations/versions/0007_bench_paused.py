"""Benches: ``paused``, the queue's pause (a reset sets it, so that resetting an e-stop never
starts motion; an operator resumes the queue), stored so that a restarted server stays paused.
Existing benches are not paused.

Revision ID: 0007
Revises: 0006
Create Date: 2027-02-01 10:00:00.000000
"""

import sqlite3
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | Sequence[str] | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # a constant server default: a plain ADD COLUMN on SQLite and PostgreSQL alike
    with op.batch_alter_table("benches", recreate="never") as batch:
        batch.add_column(sa.Column("paused", sa.Boolean(), nullable=False,
                                   server_default=sa.false()))


def downgrade() -> None:
    # In place, as in 0002: a batch copy of benches would drop the table its runs reference.
    if op.get_context().dialect.name == "sqlite" and sqlite3.sqlite_version_info < (3, 35):
        raise RuntimeError(f"downgrading 0007 needs SQLite >= 3.35 (DROP COLUMN); this is "
                           f"{sqlite3.sqlite_version}")
    with op.batch_alter_table("benches", recreate="never") as batch:
        batch.drop_column("paused")

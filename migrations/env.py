"""Alembic environment: migrates the trackbench database (see alembic.ini for the URL order).

Uses ``app.storage.make_engine`` so that migrations see the same SQLite settings as the app
(WAL, foreign keys). ``render_as_batch`` lets later migrations alter tables on SQLite, which
cannot ALTER most things in place; on PostgreSQL batch mode is plain ALTER TABLE.
"""

from __future__ import annotations

from logging.config import fileConfig
from typing import Any

from alembic import context

from app.storage.engine import database_url, make_engine
from app.storage.models import Base, UTCDateTime

config = context.config
if config.config_file_name is not None and not config.attributes.get("url"):
    fileConfig(config.config_file_name)  # the CLI's logging; programs keep their own


def _url() -> str:
    given = config.attributes.get("url") or context.get_x_argument(as_dictionary=True).get("url")
    return database_url(given or config.get_main_option("sqlalchemy.url"))


def _render_item(kind: str, item: Any, _context: Any) -> str | bool:
    # Migrations must not import app code that may change later; UTCDateTime only converts
    # values in Python, its column type is a plain timezone-aware DATETIME.
    if kind == "type" and isinstance(item, UTCDateTime):
        return "sa.DateTime(timezone=True)"
    return False


def run_migrations_offline() -> None:
    context.configure(
        url=_url(),
        target_metadata=Base.metadata,
        literal_binds=True,
        render_as_batch=True,
        render_item=_render_item,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(_url())
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection,
                target_metadata=Base.metadata,
                render_as_batch=True,
                render_item=_render_item,
            )
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()

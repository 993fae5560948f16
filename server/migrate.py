"""Bring the database schema up to date: ``alembic upgrade head`` with the packaged migrations.

The start script calls :func:`upgrade` before serving; it is a no-op on a database that is
already at the newest revision, so every process may call it at start.

    from trifinger_cluster.server.migrate import current, upgrade

    upgrade("postgresql+psycopg://trifinger@db/trifinger")
    assert current("postgresql+psycopg://trifinger@db/trifinger") == head()
"""

from __future__ import annotations

import threading
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, pool

_HERE = Path(__file__).resolve().parent
ALEMBIC_INI = _HERE / "alembic.ini"
MIGRATIONS_DIR = _HERE / "migrations"
#: Alembic's ``context`` and ``op`` are module globals: one migration at a time per process.
#: (Across processes, PostgreSQL migrations take an advisory lock; see migrations/env.py.)
_LOCK = threading.Lock()


def alembic_config(database_url: str | None = None) -> Config:
    """The Alembic config of the packaged migrations, pointed at ``database_url``.

    It leaves the caller's logging alone (``alembic.ini``'s loggers are only for the
    ``alembic`` command line).
    """
    config = Config(str(ALEMBIC_INI))
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if database_url is not None:
        # ConfigParser interpolates "%": a password like "p%40ss" must survive.
        config.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    config.attributes["configure_logging"] = False
    return config


def upgrade(database_url: str, revision: str = "head") -> None:
    """Migrate the database at ``database_url`` to ``revision`` (the newest by default)."""
    with _LOCK:
        command.upgrade(alembic_config(database_url), revision)


def downgrade(database_url: str, revision: str) -> None:
    """Migrate down to ``revision`` (``"base"`` drops every table). For tests and rescues."""
    with _LOCK:
        command.downgrade(alembic_config(database_url), revision)


def head() -> str:
    """The newest revision id of the packaged migrations."""
    heads = ScriptDirectory.from_config(alembic_config()).get_heads()
    if len(heads) != 1:
        raise RuntimeError(f"the migrations have {len(heads)} heads ({heads}); merge them")
    return heads[0]


def current(database_url: str) -> str | None:
    """The revision the database is at, or None if it was never migrated."""
    engine = create_engine(database_url, poolclass=pool.NullPool)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()

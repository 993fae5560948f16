"""Alembic environment of the server database.

The URL comes from the Alembic config: ``sqlalchemy.url``, which
``trifinger_cluster.server.migrate`` sets, or ``-x url=...`` on the ``alembic`` command
line. A caller may instead hand an open connection in ``config.attributes["connection"]``.

SQLite cannot ALTER most things, so migrations run with ``render_as_batch=True`` there
(autogenerate then writes ``batch_alter_table`` blocks that recreate the table). On
PostgreSQL the whole upgrade runs in one transaction that first takes an advisory lock, so
two processes starting at once (API server, dispatcher) migrate one after the other
instead of both creating the same tables.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy import Connection, create_engine, pool, text

from trifinger_cluster.server.models import Base

#: pg_advisory_xact_lock key held while migrating ("trifmigr" as an int64).
MIGRATION_LOCK_KEY = 0x7472_6966_6D69_6772

config = context.config
target_metadata = Base.metadata

if config.config_file_name is not None and config.attributes.get("configure_logging", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)


def _url() -> str:
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option(
        "sqlalchemy.url"
    )
    if not url:
        raise RuntimeError(
            "no database URL for the migrations; call "
            "trifinger_cluster.server.migrate.upgrade(url) or pass `-x url=...` to alembic"
        )
    return url


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
        compare_server_default=True,
    )


def _run_on(connection: Connection) -> None:
    with connection.begin():
        if connection.dialect.name == "postgresql":
            connection.execute(
                text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY}
            )
        _configure(connection)
        context.run_migrations()


def run_migrations_offline() -> None:
    """Write the SQL to stdout (``alembic upgrade head --sql``)."""
    url = _url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    given = config.attributes.get("connection")
    if given is not None:
        if given.in_transaction():
            # The caller owns the transaction (and commits it).
            _configure(given)
            context.run_migrations()
        else:
            _run_on(given)
        return
    engine = create_engine(_url(), poolclass=pool.NullPool)
    try:
        with engine.connect() as connection:
            _run_on(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()

"""Databases at the newest schema for tests, without running every migration each time.

The migrations run once per test process into a template (a SQLite file; a PostgreSQL
database per server), and each test's fresh database becomes a copy of it: SQLite's
backup API, PostgreSQL's ``CREATE DATABASE ... TEMPLATE``. Running the migrations takes
0.2-0.4 s, a copy a few milliseconds, and some 600 tests start from an empty database.
The copy is the migrations' own result, ``alembic_version`` included, so the code under
test cannot tell the two apart. A database that is not empty is migrated as it is.
``test_migrations.py`` runs the migrations themselves, on both databases.
"""

from __future__ import annotations

import atexit
import shutil
import sqlite3
import tempfile
import threading
import uuid
from pathlib import Path

import psycopg
from sqlalchemy.engine import URL, make_url

from trifinger_cluster.server.migrate import upgrade

_LOCK = threading.Lock()
#: the template of each kind of database, made on first use: a file, or (per server
#: port) a database name
_sqlite_template: Path | None = None
_postgres_templates: dict[int, str] = {}


def migrate(url: str) -> None:
    """Bring the database at ``url`` to the newest schema: a copy of the template if it
    is empty (a SQLite file not yet there or of 0 bytes, a database without tables),
    else the migrations."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        _migrate_sqlite(url, parsed)
    elif parsed.get_backend_name() == "postgresql":
        _migrate_postgres(url, parsed)
    else:
        upgrade(url)


def _migrate_sqlite(url: str, parsed: URL) -> None:
    path = Path(parsed.database or "")
    if not parsed.database or (path.exists() and path.stat().st_size > 0):
        upgrade(url)
        return
    source = sqlite3.connect(_sqlite_template_file())
    target = sqlite3.connect(path)
    try:
        source.backup(target)
    finally:
        source.close()
        target.close()


def _sqlite_template_file() -> Path:
    global _sqlite_template
    with _LOCK:
        if _sqlite_template is None:
            folder = Path(tempfile.mkdtemp(prefix="trifinger-migrated-"))
            atexit.register(shutil.rmtree, folder, True)
            path = folder / "template.db"
            upgrade(f"sqlite:///{path}")
            _sqlite_template = path
        return _sqlite_template


def _admin(parsed: URL, dbname: str = "postgres") -> psycopg.Connection[tuple[object, ...]]:
    return psycopg.connect(
        host=parsed.host,
        port=parsed.port,
        user=parsed.username,
        password=parsed.password,
        dbname=dbname,
        autocommit=True,
    )


def _migrate_postgres(url: str, parsed: URL) -> None:
    name = parsed.database
    assert name is not None and name.replace("_", "").isalnum(), name
    with _admin(parsed, name) as connection:
        tables = connection.execute(
            "SELECT count(*) FROM pg_tables WHERE schemaname = 'public'"
        ).fetchone()
    if tables is None or tables[0] != 0:
        upgrade(url)
        return
    template = _postgres_template(parsed)
    # one copy at a time: a template takes none while another copy reads it
    with _LOCK, _admin(parsed) as connection:
        connection.execute(f'DROP DATABASE "{name}" WITH (FORCE)'.encode())
        connection.execute(f'CREATE DATABASE "{name}" TEMPLATE "{template}"'.encode())


def _postgres_template(parsed: URL) -> str:
    port = parsed.port or 5432
    with _LOCK:
        if port not in _postgres_templates:
            name = f"template_migrated_{uuid.uuid4().hex[:12]}"
            with _admin(parsed) as connection:
                connection.execute(f'CREATE DATABASE "{name}"'.encode())
            upgrade(parsed.set(database=name).render_as_string(hide_password=False))
            with _admin(parsed) as connection:
                # a template takes no copies while anyone is connected to it
                connection.execute(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = %s AND pid <> pg_backend_pid()",
                    (name,),
                )
            _postgres_templates[port] = name
        return _postgres_templates[port]

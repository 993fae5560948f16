"""Backup and restore of the cluster's database, and its integrity check on start.

``backup(url, path)`` copies the database while the cluster runs:

- SQLite: SQLite's online backup API (``sqlite3.Connection.backup``), in one step, so the
  copy is one consistent snapshot (WAL: writers go on meanwhile). The copy is a
  self-contained file (no ``-wal`` beside it), checked with ``PRAGMA quick_check``, and
  appears at ``path`` only when complete (temporary file, fsync, rename).
- PostgreSQL: ``pg_dump --format=custom`` (one snapshot of one transaction), also to a
  temporary file renamed when complete.

``restore(url, path)`` puts a backup back. The API and the dispatcher must be stopped:

- SQLite: the backup must pass ``quick_check`` and hold the cluster's tables; it is copied
  next to the database, checked again, and renamed over it (a crash leaves the old file or
  the new one, never half of each). Refused while another process has the database open
  (a running API or dispatcher keeps it open).
- PostgreSQL: ``pg_restore --clean --if-exists --single-transaction`` (all or nothing).
  Refused while another session is connected to the database.

The PostgreSQL binaries are found like the tests find them: ``$TRIFINGER_POSTGRES_BIN``,
else the newest ``/usr/lib/postgresql/<version>/bin``, else ``PATH``.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import sqlite3
import subprocess
from pathlib import Path

from sqlalchemy import create_engine, make_url, text

from .db import is_sqlite, quick_check, sqlite_file

BIN_DIR_ENV = "TRIFINGER_POSTGRES_BIN"
DEFAULT_PG_SEARCH = ("/usr/lib/postgresql/*/bin",)
PG_INSTALL_HINT = (
    "install the PostgreSQL client programs (Debian: apt-get install postgresql-client), "
    f"or set {BIN_DIR_ENV} to the directory holding pg_dump and pg_restore"
)
RESTORE_HINT = (
    "restore the last good backup: stop the API and the dispatcher, then run "
    "`trifinger-cluster db restore BACKUP_FILE` (docs/database.md)"
)
#: tables every cluster database has (a backup without them is not one of ours)
CLUSTER_TABLES = ("alembic_version", "users", "api_tokens", "robots", "jobs", "job_events")
SQLITE_HEADER = b"SQLite format 3\x00"


class BackupError(RuntimeError):
    """A backup or restore that did not happen; the message says why and what to do."""


class CorruptDatabase(BackupError):
    """The SQLite file fails ``PRAGMA quick_check``."""


# -- the check on start ------------------------------------------------------------------------


def corrupt_message(path: Path, problems: list[str]) -> str:
    return (
        f"the SQLite database {path.resolve()} is corrupt (PRAGMA quick_check: "
        f"{'; '.join(problems)[:500]}). Refusing to serve it; {RESTORE_HINT}"
    )


def check_on_start(url: str) -> None:
    """Raise :class:`CorruptDatabase` if ``url`` is a SQLite file that fails quick_check
    (a file that does not exist yet, an in-memory or a PostgreSQL database pass), and
    :class:`BackupError` if it cannot be checked at all (locked, no permission)."""
    path = sqlite_file(url)
    if path is None or not path.exists():
        return
    try:
        problems = quick_check(path)
    except sqlite3.Error as error:
        raise BackupError(f"cannot check the SQLite database {path.resolve()}: {error}") from None
    if problems:
        raise CorruptDatabase(corrupt_message(path, problems))


# -- entry points ------------------------------------------------------------------------------


def backup(url: str, destination: Path) -> str:
    """Copy the database of ``url`` to ``destination`` (a new file, mode 0600); returns a
    one-line summary. Safe while the cluster runs."""
    destination = destination.expanduser()
    if destination.is_dir():
        raise BackupError(f"{destination} is a directory; give the backup file's path")
    if not destination.parent.is_dir():
        raise BackupError(f"the folder {destination.parent} does not exist")
    if is_sqlite(url):
        return _sqlite_backup(_sqlite_path(url), destination)
    return _pg_backup(url, destination)


def restore(url: str, source: Path) -> str:
    """Replace the database of ``url`` by the backup ``source``; returns a summary. The
    API and the dispatcher must be stopped (refused while they hold the database)."""
    source = source.expanduser()
    if not source.is_file():
        raise BackupError(f"the backup {source} does not exist (or is not a file)")
    if is_sqlite(url):
        return _sqlite_restore(_sqlite_path(url), source)
    return _pg_restore(url, source)


def _sqlite_path(url: str) -> Path:
    path = sqlite_file(url)
    if path is None:
        raise BackupError(f"{url} is an in-memory database: there is nothing to back up")
    return path


# -- SQLite ------------------------------------------------------------------------------------


def _connect(path: Path, mode: str = "rw") -> sqlite3.Connection:
    connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode={mode}", uri=True, timeout=30)
    connection.isolation_level = None
    return connection


def _temporary(beside: Path, purpose: str) -> Path:
    """A new, empty file (mode 0600) in ``beside``'s folder: renamed onto ``beside`` on the
    same filesystem, so the rename is atomic."""
    path = beside.with_name(f".{beside.name}.{purpose}-{os.getpid()}.tmp")
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    return path


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _replace(temporary: Path, destination: Path) -> None:
    _fsync(temporary)
    os.replace(temporary, destination)
    _fsync(destination.parent)


def _remove(path: Path) -> None:
    for leftover in (path, Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
        with contextlib.suppress(FileNotFoundError):
            leftover.unlink()


def _tables(connection: sqlite3.Connection) -> set[str]:
    rows = connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    return {row[0] for row in rows}


def _summary(connection: sqlite3.Connection) -> str:
    revision = connection.execute("SELECT version_num FROM alembic_version").fetchone()
    counts = {
        table: connection.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
        for table in ("users", "robots", "jobs", "job_events")
    }
    numbers = ", ".join(f"{count} {table}" for table, count in counts.items())
    return f"schema {revision[0] if revision else 'unknown'}; {numbers}"


def _sqlite_backup(path: Path, destination: Path) -> str:
    if not path.exists():
        raise BackupError(f"the SQLite database {path} does not exist")
    if destination.exists() and destination.resolve() == path.resolve():
        raise BackupError(f"{destination} is the database itself; give another path")
    temporary = _temporary(destination, "backup")
    try:
        source = _connect(path)
        try:
            target = _connect(temporary)
            try:
                # pages=-1: everything in one step, one read transaction, one snapshot
                source.backup(target, pages=-1)
                # a single file, readable without the -wal and -shm files
                target.execute("PRAGMA journal_mode=DELETE")
            finally:
                target.close()
        finally:
            source.close()
        problems = quick_check(temporary)
        if problems:
            raise CorruptDatabase(
                f"{corrupt_message(path, problems)} (no backup written: a copy of a corrupt "
                "file is no backup)"
            )
        copy = _connect(temporary, "ro")
        try:
            summary = _summary(copy) if "alembic_version" in _tables(copy) else "not migrated"
        finally:
            copy.close()
        _replace(temporary, destination)
    except sqlite3.Error as error:
        raise BackupError(f"backup of {path} failed: {error}") from None
    finally:
        _remove(temporary)
    size = destination.stat().st_size
    return f"backed up {path} to {destination} ({size} bytes; {summary})"


def _in_use(path: Path) -> sqlite3.Connection | None:
    """An exclusive hold on ``path``, or None if another connection has it open.

    A WAL database cannot leave WAL mode while any other connection has it open (each
    holds a shared lock as long as it is open, idle or not): switching to DELETE mode
    both tests that and checkpoints the -wal file into the database. The connection
    returned holds an exclusive lock until it is closed."""
    connection = sqlite3.connect(path, timeout=0, isolation_level=None)
    try:
        connection.execute("PRAGMA journal_mode=DELETE").fetchall()
        connection.execute("BEGIN EXCLUSIVE")
    except sqlite3.OperationalError as error:
        connection.close()
        if "locked" in str(error) or "busy" in str(error):
            return None
        raise
    return connection


def _sqlite_restore(path: Path, source: Path) -> str:
    if path.exists() and source.resolve() == path.resolve():
        raise BackupError(f"{source} is the database itself; give a backup file")
    with source.open("rb") as handle:
        if handle.read(len(SQLITE_HEADER)) != SQLITE_HEADER:
            raise BackupError(f"{source} is not a SQLite database (not a backup of this cluster)")
    try:
        problems = quick_check(source)
    except sqlite3.Error as error:
        raise BackupError(f"cannot read the backup {source}: {error}") from None
    if problems:
        raise CorruptDatabase(
            f"the backup {source} is corrupt (PRAGMA quick_check: "
            f"{'; '.join(problems)[:500]}); nothing was restored, try an older backup"
        )
    temporary = _temporary(path, "restore")
    hold: sqlite3.Connection | None = None
    try:
        backup_file = _connect(source, "ro")
        try:
            missing = [t for t in CLUSTER_TABLES if t not in _tables(backup_file)]
            if missing:
                raise BackupError(
                    f"{source} is not a backup of a trifinger-cluster database (no table "
                    f"{', '.join(missing)}); nothing was restored"
                )
            target = _connect(temporary)
            try:
                backup_file.backup(target, pages=-1)
                target.execute("PRAGMA journal_mode=WAL")  # the server's mode
                summary = _summary(target)
            finally:
                target.close()
        finally:
            backup_file.close()
        problems = quick_check(temporary)
        if problems:
            raise BackupError(f"the copy of {source} fails quick_check: {'; '.join(problems)}")
        if path.exists():
            with contextlib.suppress(OSError):
                status = path.stat()
                os.chown(temporary, status.st_uid, status.st_gid)  # the server's file
                os.chmod(temporary, status.st_mode & 0o777)
            try:
                hold = _in_use(path)
            except sqlite3.Error:
                # the file is beyond opening (corrupt): nobody serves from it either
                hold = None
                _remove(Path(f"{path}-wal"))
                _remove(Path(f"{path}-shm"))
            else:
                if hold is None:
                    raise BackupError(
                        f"{path} is in use by another process (a running API or dispatcher?): "
                        "stop them first, then restore; nothing was restored"
                    )
        _replace(temporary, path)
    except sqlite3.Error as error:
        raise BackupError(f"restore of {source} into {path} failed: {error}") from None
    finally:
        if hold is not None:
            hold.close()
        _remove(temporary)
    return f"restored {path} from {source} ({summary}); start the API and the dispatcher again"


# -- PostgreSQL --------------------------------------------------------------------------------


def _version_key(bin_dir: str) -> tuple[int, ...]:
    return tuple(int(n) for n in re.findall(r"\d+", Path(bin_dir).parent.name))


def find_pg_program(name: str, search: tuple[str, ...] = DEFAULT_PG_SEARCH) -> Path:
    """``name`` (pg_dump, pg_restore) in ``$TRIFINGER_POSTGRES_BIN``, else in the newest
    ``/usr/lib/postgresql/<version>/bin``, else on ``PATH``."""
    override = os.environ.get(BIN_DIR_ENV)
    if override:
        program = Path(override) / name
        if not os.access(program, os.X_OK):
            raise BackupError(
                f"{BIN_DIR_ENV}={override} holds no executable {name}; {PG_INSTALL_HINT}"
            )
        return program
    candidates = sorted(
        (d for pattern in search for d in glob.glob(pattern)), key=_version_key, reverse=True
    )
    for candidate in candidates:
        if os.access(Path(candidate) / name, os.X_OK):
            return Path(candidate) / name
    on_path = shutil.which(name)
    if on_path:
        return Path(on_path)
    raise BackupError(
        f"{name} not found (looked in {', '.join(search)} and PATH); {PG_INSTALL_HINT}"
    )


def _libpq(url: str) -> tuple[str, dict[str, str]]:
    """The libpq URI of a SQLAlchemy URL, and the environment that carries its password
    (not on the command line, where every user of the host could read it)."""
    parsed = make_url(url)
    env = {k: v for k, v in os.environ.items() if k not in ("PGPASSWORD", "PGDATABASE")}
    if parsed.password is not None:
        env["PGPASSWORD"] = str(parsed.password)
    uri = parsed.set(drivername="postgresql", password=None).render_as_string(hide_password=False)
    return uri, env


def _run(command: list[str], env: dict[str, str], what: str) -> str:
    result = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        output = (result.stderr or result.stdout).strip()
        raise BackupError(
            f"{what} failed ({Path(command[0]).name} exit {result.returncode}): {output}"
        )
    return result.stdout


def _archive_tables(listing: str) -> set[str]:
    """Table names in ``pg_restore --list`` output (``; ... TABLE public jobs owner``)."""
    tables = set()
    for line in listing.splitlines():
        match = re.match(r"^\d+;\s+\d+\s+\d+\s+TABLE\s+(\S+)\s+(\S+)\s", line)
        if match:
            tables.add(match.group(2))
    return tables


def _pg_backup(url: str, destination: Path) -> str:
    pg_dump = find_pg_program("pg_dump")
    pg_restore = find_pg_program("pg_restore")
    uri, env = _libpq(url)
    temporary = _temporary(destination, "backup")
    try:
        _run(
            [
                str(pg_dump),
                "--format=custom",
                "--no-password",
                f"--file={temporary}",
                f"--dbname={uri}",
            ],
            env,
            "pg_dump",
        )
        listing = _run([str(pg_restore), "--list", str(temporary)], env, "reading the new backup")
        tables = _archive_tables(listing)
        _replace(temporary, destination)
    finally:
        _remove(temporary)
    size = destination.stat().st_size
    database = make_url(url).database
    return f"backed up database {database} to {destination} ({size} bytes; {len(tables)} tables)"


def _pg_restore(url: str, source: Path) -> str:
    pg_restore = find_pg_program("pg_restore")
    uri, env = _libpq(url)
    listing = _run([str(pg_restore), "--list", str(source)], env, f"reading the backup {source}")
    tables = _archive_tables(listing)
    missing = [t for t in CLUSTER_TABLES if t not in tables]
    if missing:
        raise BackupError(
            f"{source} is not a backup of a trifinger-cluster database (no table "
            f"{', '.join(missing)}); nothing was restored"
        )
    engine = create_engine(url)
    try:
        with engine.connect() as connection:
            others = connection.execute(
                text(
                    "SELECT COUNT(*) FROM pg_stat_activity "
                    "WHERE datname = current_database() AND pid <> pg_backend_pid()"
                )
            ).scalar_one()
            present = set(
                connection.execute(
                    text("SELECT tablename FROM pg_tables WHERE schemaname = 'public'")
                ).scalars()
            )
    finally:
        engine.dispose()
    database = make_url(url).database
    if others:
        raise BackupError(
            f"database {database} is in use: {others} other session(s) connected (a running "
            "API or dispatcher?); stop them first, then restore; nothing was restored"
        )
    extra = sorted(present - tables)
    if extra:
        raise BackupError(
            f"database {database} has tables the backup does not ({', '.join(extra)}: a newer "
            "schema?); restore into a new, empty database instead (createdb, then point "
            "TRIFINGER_DATABASE_URL at it); nothing was restored"
        )
    _run(
        [
            str(pg_restore),
            "--clean",
            "--if-exists",
            "--single-transaction",
            "--exit-on-error",
            "--no-owner",
            "--no-privileges",
            "--no-password",
            f"--dbname={uri}",
            str(source),
        ],
        env,
        f"pg_restore of {source} (nothing was restored: it runs in one transaction)",
    )
    return (
        f"restored database {database} from {source} ({len(tables)} tables); start the API "
        "and the dispatcher again"
    )

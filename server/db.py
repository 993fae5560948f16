"""Engine and sessions.

SQLite (the embedded default) gets WAL, so readers never block the writer, and a busy
timeout, so a locked database waits instead of failing. Sessions that write take the
write lock at BEGIN (``BEGIN IMMEDIATE``): a deferred transaction that reads first and
writes later can fail at once with "database is locked" when another writer got in
between, which would surface as a 500. Read-only sessions stay deferred and concurrent.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, make_url, text
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

SQLITE_BUSY_TIMEOUT_MS = 30_000
logger = logging.getLogger(__name__)
_IMMEDIATE = "trifinger_immediate"


def is_sqlite(url: str) -> bool:
    return url.startswith("sqlite")


def sqlite_file(url: str) -> Path | None:
    """The file of a SQLite database URL; None for an in-memory one or another database."""
    if not is_sqlite(url):
        return None
    database = make_url(url).database
    if not database or database == ":memory:" or database.startswith("file:"):
        return None
    return Path(database)


def quick_check(path: Path, max_errors: int = 5) -> list[str]:
    """SQLite's ``PRAGMA quick_check`` of the file: [] if it is sound, else up to
    ``max_errors`` problems. A fresh connection of its own: the server's pooled ones keep
    pages in their caches, and a page overwritten on disk would go unnoticed through them.
    O(size of the file): about a second per few hundred MB. A file that cannot be read
    at all (locked, no permission) is no verdict: ``sqlite3.OperationalError``."""
    connection = sqlite3.connect(
        f"{path.resolve().as_uri()}?mode=rw", uri=True, timeout=SQLITE_BUSY_TIMEOUT_MS / 1000
    )
    try:
        rows = connection.execute(f"PRAGMA quick_check({int(max_errors)})").fetchall()
    except sqlite3.OperationalError:
        raise
    except sqlite3.DatabaseError as error:  # SQLITE_CORRUPT, SQLITE_NOTADB
        return [str(error)]
    finally:
        connection.close()
    problems = [str(row[0]) for row in rows]
    return [] if problems == ["ok"] else problems


def error_text(error: BaseException) -> str:
    """The driver's own message (first line), without SQLAlchemy's SQL and help link."""
    cause = error.orig if isinstance(error, DBAPIError) and error.orig is not None else error
    lines = str(cause).strip().splitlines()
    message = lines[0] if lines else ""
    return f"{type(cause).__name__}: {message}"[:300]


#: what /readyz does, in order: the reads and the write transaction of the hot path
#: (submitting and claiming jobs, events, heartbeats, token checks). The writes change
#: nothing and are rolled back.
_READY_PROBES = (
    ("reading jobs", "SELECT MAX(id) FROM jobs"),
    ("reading job_events", "SELECT MAX(id) FROM job_events"),
    ("reading robots", "SELECT MAX(id) FROM robots"),
    ("reading api_tokens", "SELECT MAX(id) FROM api_tokens"),
)
#: SQLite's words for a damaged file
_CORRUPT = ("malformed", "not a database", "disk I/O error")
_RESTORE = "restore it from a backup (trifinger-cluster db restore, docs/database.md)"
_WRITE_PROBES = (
    (
        "a write transaction on robots (heartbeats)",
        "UPDATE robots SET last_heartbeat_at = last_heartbeat_at "
        "WHERE id = (SELECT MIN(id) FROM robots)",
    ),
    (
        "a write transaction on jobs",
        "UPDATE jobs SET state = state WHERE id = (SELECT MAX(id) FROM jobs)",
    ),
)


def make_engine(url: str, **kwargs: Any) -> Engine:
    if not is_sqlite(url):
        return create_engine(url, pool_pre_ping=True, **kwargs)
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000},
        **kwargs,
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Let SQLAlchemy (below) emit BEGIN instead of the driver's own transaction logic.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        immediate = connection.get_execution_options().get(_IMMEDIATE, False)
        connection.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


class Database:
    """The engine and its two session factories (read-only and writing)."""

    #: how long /readyz reuses the result of SQLite's quick_check (it reads the whole file)
    integrity_max_age_s = 15.0

    def __init__(self, url: str, **kwargs: Any) -> None:
        self.url = url
        self.engine = make_engine(url, **kwargs)
        self.reader = sessionmaker(self.engine, expire_on_commit=False)
        writer_bind = self.engine.execution_options(**{_IMMEDIATE: True})
        self.writer = sessionmaker(writer_bind, expire_on_commit=False)
        self._integrity: tuple[float, list[str]] | None = None
        self._integrity_lock = threading.Lock()

    def not_ready(self) -> str | None:
        """Why the hot path would fail now (None: it would not): the reads and a write
        transaction it needs, and for SQLite an integrity check of the file (cached for
        ``integrity_max_age_s``)."""
        step = "connecting"
        session = self.writer()
        try:
            for what, sql in (*_READY_PROBES, *_WRITE_PROBES):
                step = what
                session.execute(text(sql))
        except Exception as error:
            failure = f"{step} failed: {error_text(error)}"
            if not (is_sqlite(self.url) and any(sign in failure for sign in _CORRUPT)):
                return failure
            # Remembered as the integrity verdict: the next probe may be served by a
            # pooled connection whose cache still holds the old pages and pass, and
            # readiness must not flap back to ready. Only a later quick_check on a
            # fresh connection (a restored file) clears it.
            self._integrity = (time.monotonic(), [failure])
            return f"{failure}; the SQLite file is corrupt: {_RESTORE}"
        finally:
            session.rollback()
            session.close()
        try:
            problems = self.integrity_problems()
        except sqlite3.Error as error:
            return f"the SQLite integrity check could not run: {error_text(error)}"
        if problems:
            return (
                f"the SQLite file failed its integrity check (PRAGMA quick_check): "
                f"{'; '.join(problems)[:300]}; {_RESTORE}"
            )
        return None

    def integrity_problems(self) -> list[str]:
        """``quick_check`` of the SQLite file, at most once per ``integrity_max_age_s``
        (while one runs, callers that have an earlier result get that one); [] for
        PostgreSQL."""
        path = sqlite_file(self.url)
        if path is None or not path.exists():
            return []
        cached = self._integrity
        if cached is not None and time.monotonic() - cached[0] < self.integrity_max_age_s:
            return cached[1]
        if not self._integrity_lock.acquire(blocking=cached is None):
            assert cached is not None
            return cached[1]
        try:
            cached = self._integrity
            if cached is not None and time.monotonic() - cached[0] < self.integrity_max_age_s:
                return cached[1]
            problems = quick_check(path)
            if problems:
                logger.error(
                    "event=database_corrupt file=%s quick_check=%s", path, "; ".join(problems)
                )
            self._integrity = (time.monotonic(), problems)
            return problems
        finally:
            self._integrity_lock.release()

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A writing session: commits on success, rolls back on error."""
        session = self.writer()
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise
        finally:
            session.close()

    @contextmanager
    def read(self) -> Iterator[Session]:
        session = self.reader()
        try:
            yield session
        finally:
            session.rollback()
            session.close()

    def dispose(self) -> None:
        self.engine.dispose()

"""``/readyz`` tells the truth, and a corrupt SQLite file is refused on start.

Reproduction (issue 10, part 3): pages 2-41 of ``cluster.db`` overwritten with garbage.
Every data route failed with "database disk image is malformed", yet ``/readyz`` answered
200: it only read one robot id, through a pooled connection whose page cache still held
the old pages. Now it runs the hot path's reads and a write transaction, and SQLite's
``PRAGMA quick_check`` on a fresh connection (cached for ``integrity_max_age_s``); the
server refuses to start on such a file, naming it and ``trifinger-cluster db restore``.
"""

from __future__ import annotations

import os
import random
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pg
import pytest
import server_fixtures as sf
from fastapi.testclient import TestClient
from server_fixtures import API, Cluster

from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.backup import CorruptDatabase
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.migrate import upgrade
from trifinger_cluster.server.models import Job, JobEvent, JobStatus

PAGE = 4096


def fill(db: Database, user_id: int, jobs: int = 40, events_per_job: int = 12) -> None:
    """Enough rows that the file has well over 41 pages."""
    with db.write() as session:
        for index in range(jobs):
            job = Job(
                user_id=user_id,
                state=JobStatus.QUEUED,
                task="push",
                repository=f"https://github.com/someone/policy-{index}",
                ref="main",
                n_episodes=1,
            )
            session.add(job)
            session.flush()
            for line in range(events_per_job):
                session.add(
                    JobEvent(job_id=job.id, kind="log", data={"line": f"{line:04d} " + "x" * 300})
                )


def checkpoint(path: Path) -> None:
    """Move every page of the -wal into the file (and empty the -wal)."""
    connection = sqlite3.connect(path)
    connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    connection.close()


def corrupt_pages(path: Path, first: int = 2, last: int = 41) -> None:
    """Garbage over pages ``first``..``last`` (1-based) of the file, as the issue did.
    Pages with a newer copy in the -wal are still read from there."""
    assert path.stat().st_size > last * PAGE, "the database is too small to corrupt"
    garbage = random.Random(10).randbytes((last - first + 1) * PAGE)
    with path.open("r+b") as handle:
        handle.seek((first - 1) * PAGE)
        handle.write(garbage)
        handle.flush()
        os.fsync(handle.fileno())


def sqlite_path(cluster: Cluster) -> Path:
    return Path(cluster.settings.database_url.removeprefix("sqlite:///"))


@pytest.fixture
def sqlite_cluster(tmp_path: Path) -> Cluster:
    url = f"sqlite:///{tmp_path / 'cluster.db'}"
    settings = sf.test_settings(url, tmp_path / "artifacts")
    upgrade(url)
    db = Database(url)
    client = TestClient(create_app(settings, db), raise_server_exceptions=False)
    return Cluster(settings, db, client)


def test_readyz_is_503_when_pages_of_the_sqlite_file_are_garbage(sqlite_cluster: Cluster) -> None:
    cluster = sqlite_cluster
    with cluster.client:
        alice = cluster.user("alice")
        worker = cluster.robot("r1")
        fill(cluster.db, alice.id)
        checkpoint(sqlite_path(cluster))  # the jobs' pages are in the file, not the -wal
        cluster.db.integrity_max_age_s = 1.0  # the default (15 s) would only slow the test
        assert cluster.client.get("/readyz").status_code == 200
        assert cluster.client.get(f"{API}/jobs", headers=alice.headers).status_code == 200
        worker.heartbeat()  # the robot's page is in the -wal now, as on a live cluster

        corrupt_pages(sqlite_path(cluster))

        # the reproduction: the file is broken for every new connection (the pooled ones
        # may still serve some pages from their caches, until those are invalidated)
        fresh = sqlite3.connect(sqlite_path(cluster))
        with pytest.raises(sqlite3.DatabaseError, match="malformed"):
            fresh.execute("SELECT COUNT(*), MAX(LENGTH(data)) FROM job_events").fetchall()
        fresh.close()
        deadline = time.monotonic() + 30
        response = cluster.client.get("/readyz")
        while response.status_code == 200 and time.monotonic() < deadline:
            time.sleep(0.2)
            response = cluster.client.get("/readyz")
        assert response.status_code == 503, response.text
        detail = response.json()["detail"]
        assert detail.startswith("database not ready: "), detail
        assert "malformed" in detail or "quick_check" in detail, detail
        assert "restore it from a backup (trifinger-cluster db restore" in detail, detail
        # it stays 503 (a cached bad result is not forgotten)
        assert cluster.client.get("/readyz").status_code == 503
        cluster.db.dispose()


def test_a_corruption_a_probe_saw_is_not_forgotten_while_a_good_check_is_fresh(
    sqlite_cluster: Cluster,
) -> None:
    """Seen on a CI machine: /readyz said 503 (a probe read a garbage page), then 200 on
    the next call, whose probes a pooled connection with the old pages in its cache
    served, while the quick_check from before the damage was still fresh."""
    cluster = sqlite_cluster
    with cluster.client:
        alice = cluster.user("alice")
        fill(cluster.db, alice.id)
        checkpoint(sqlite_path(cluster))
        cluster.db.integrity_max_age_s = 3600.0  # the good verdict below stays fresh
        assert cluster.db.not_ready() is None
        corrupt_pages(sqlite_path(cluster))
        first = cluster.db.not_ready()
        assert first is not None and "malformed" in first, first
        # whatever the next probes are served from, the verdict now holds the corruption
        problems = cluster.db.integrity_problems()
        assert problems and "malformed" in problems[0], problems
        second = cluster.db.not_ready()
        assert second is not None and "restore it from a backup" in second, second
        cluster.db.dispose()


def test_the_app_refuses_a_corrupt_sqlite_file_on_start(sqlite_cluster: Cluster) -> None:
    cluster = sqlite_cluster
    alice = cluster.user("alice")
    fill(cluster.db, alice.id)
    cluster.db.dispose()
    path = sqlite_path(cluster)
    checkpoint(path)
    corrupt_pages(path)

    with pytest.raises(CorruptDatabase) as refused:
        create_app(cluster.settings)
    message = str(refused.value)
    assert str(path.resolve()) in message
    assert "is corrupt" in message
    assert "trifinger-cluster db restore" in message


def test_serve_refuses_a_corrupt_sqlite_file_with_what_to_do(
    sqlite_cluster: Cluster, tmp_path: Path
) -> None:
    cluster = sqlite_cluster
    alice = cluster.user("alice")
    fill(cluster.db, alice.id)
    cluster.db.dispose()
    path = sqlite_path(cluster)
    checkpoint(path)
    corrupt_pages(path)
    env = {
        **os.environ,
        "TRIFINGER_DATABASE_URL": cluster.settings.database_url,
        "TRIFINGER_ARTIFACT_DIR": str(tmp_path / "artifacts"),
        "TRIFINGER_TOKEN_PEPPER": sf.PEPPER,
    }
    result = subprocess.run(
        [sys.executable, "-m", "trifinger_cluster.server.cli", "serve", "--port", "0"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 2, result.stderr
    stderr = " ".join(result.stderr.split())
    assert f"the SQLite database {path.resolve()} is corrupt" in stderr, stderr
    assert "trifinger-cluster db restore" in stderr, stderr
    assert "Uvicorn running" not in result.stderr


def test_readyz_is_503_when_postgresql_refuses_writes(
    postgres_server: pg.PostgresServer, postgres_url: str, tmp_path: Path
) -> None:
    """Reads work, writes do not: a read-only database (as a standby is). The old check
    only read, and answered 200."""
    upgrade(postgres_url)
    settings = sf.test_settings(postgres_url, tmp_path / "artifacts")
    db = Database(postgres_url)
    cluster = Cluster(settings, db, TestClient(create_app(settings, db)))
    cluster.robot("r1")
    assert cluster.client.get("/readyz").status_code == 200
    name = pg.database_name(postgres_url)
    postgres_server.execute(f'ALTER DATABASE "{name}" SET default_transaction_read_only = on')
    db.engine.dispose()  # new sessions get the database's new default
    try:
        response = cluster.client.get("/readyz")
        assert response.status_code == 503, response.text
        detail = response.json()["detail"]
        assert "a write transaction on robots (heartbeats) failed" in detail, detail
        assert "read-only" in detail, detail
        assert cluster.client.get("/healthz").status_code == 200
    finally:
        postgres_server.execute(f'ALTER DATABASE "{name}" RESET default_transaction_read_only')
        db.dispose()

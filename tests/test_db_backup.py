"""``trifinger-cluster db backup`` and ``db restore``, on a live cluster (see
``live_cluster``: real redis, API, dispatcher and a ``trifinger-worker serve`` process on
the kinematic backend), on SQLite and PostgreSQL.

The backup is taken while a job runs (its progress events are being written) and another
waits in the queue; restoring it loses nothing that was committed before the backup
began (users, tokens, jobs, events, artifacts), and the restored database serves the
old tokens. A restore is refused while the cluster holds the database, and a backup
that is not sound is refused before anything is touched.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pg
import pytest
from fastapi.testclient import TestClient
from live_cluster import ADMIN, KINEMATIC, RedisServer, make_policy_repo, start_cluster, wait_for
from sqlalchemy import select

from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.migrate import upgrade
from trifinger_cluster.server.models import ApiToken, Artifact, Job, JobEvent, Role, User
from trifinger_cluster.server.settings import ServerSettings

R1 = "kin-1"
#: ~0.1 s a step: 1500 steps last far longer than the test waits (it cancels the job)
SLOW = "time.sleep(0.1)\nreturn np.zeros(9)"


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        (tmp_path / "cluster").mkdir()
        return f"sqlite:///{tmp_path / 'cluster' / 'cluster.db'}"
    server = request.getfixturevalue("postgres_server")
    return pg.fresh_database_url(server)


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    with RedisServer(tmp_path / "redis") as server:
        yield server


def cli(settings: ServerSettings, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """``trifinger-cluster ARGS`` with the cluster's settings in the environment, as an
    operator runs it (the same variables as the API's)."""
    full_env = {
        **os.environ,
        "TRIFINGER_DATABASE_URL": settings.database_url,
        "TRIFINGER_BROKER_URL": settings.broker_url,
        "TRIFINGER_ARTIFACT_DIR": str(settings.artifact_dir),
        "TRIFINGER_TOKEN_PEPPER": settings.token_pepper,
        **env,
    }
    return subprocess.run(
        [sys.executable, "-m", "trifinger_cluster.server.cli", *args],
        env=full_env,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )


def one_line(text: str) -> str:
    return " ".join(text.split())


#: what must survive, per table: the columns that do not change once committed
STABLE = {
    User: ("id", "name", "role", "email", "created_at"),
    ApiToken: ("id", "token_hash", "prefix", "user_id", "robot_id", "created_at"),
    Job: ("id", "user_id", "task", "repository", "ref", "n_episodes", "created_at"),
    JobEvent: ("id", "job_id", "created_at", "kind", "data"),
    Artifact: ("id", "job_id", "attempt", "name", "size", "sha256", "created_at"),
}


def committed(url: str) -> dict[str, set[tuple[Any, ...]]]:
    """The stable columns of every row of the tables in ``STABLE``."""
    db = Database(url)
    try:
        with db.read() as session:
            rows = {}
            for model, columns in STABLE.items():
                query = select(*(getattr(model, c) for c in columns))
                rows[model.__tablename__] = {
                    tuple(repr(v) for v in row) for row in session.execute(query).all()
                }
            return rows
    finally:
        db.dispose()


def test_backup_while_jobs_run_and_restore_loses_nothing(
    tmp_path: Path, redis: RedisServer, database_url: str
) -> None:
    backup_file = tmp_path / "backups" / "cluster.backup"
    backup_file.parent.mkdir()
    with start_cluster(
        tmp_path / "cluster",
        redis.url,
        database_url=database_url,
        robots=[R1],
        users=["anna"],
        worker_env=KINEMATIC,
    ) as cluster:
        settings = cluster.settings
        done = cluster.submit(make_policy_repo(tmp_path / "fast"), user="anna")
        cluster.wait_state(done, {"succeeded"}, timeout=120, user="anna")
        running = cluster.submit(
            make_policy_repo(tmp_path / "slow", SLOW), user="anna", episode_length=1500
        )
        wait_for(
            lambda: cluster.wait_state(running, {"running"}, timeout=90)["progress"]["step"] > 0,
            60,
            "the slow job's first steps",
            0.1,
        )
        waiting = cluster.submit(make_policy_repo(tmp_path / "fast2"), user="anna")
        before = committed(database_url)
        assert len(before["artifacts"]) >= 4 and len(before["job_events"]) >= 5, before

        result = cli(settings, "db", "backup", str(backup_file))
        assert result.returncode == 0, result.stderr
        assert "backed up" in result.stderr, result.stderr
        assert backup_file.stat().st_mode & 0o777 == 0o600

        # the backup disturbed nothing: the job is still running, making progress
        step = cluster.job(running)["progress"]["step"]
        wait_for(lambda: cluster.job(running)["progress"]["step"] > step, 30, "more steps", 0.1)
        assert cluster.job(running)["state"] == "running"

        # no restore under a running cluster
        refused = cli(settings, "db", "restore", str(backup_file))
        assert refused.returncode == 1, refused.stderr
        assert "in use" in refused.stderr and "nothing was restored" in refused.stderr
        assert "stop them first" in one_line(refused.stderr), refused.stderr

        # committed after the backup: both jobs are cancelled, a user is added
        for job_id in (waiting, running):
            response = cluster.client("anna").post(f"/api/v1/jobs/{job_id}/cancel")
            assert response.status_code == 200, response.text
            cluster.wait_state(job_id, {"cancelled"}, timeout=60, user="anna")
        added = cli(settings, "users", "add", "bert")
        assert added.returncode == 0, added.stderr
        tokens = dict(cluster.user_tokens)
    after = committed(database_url)

    result = cli(settings, "db", "restore", str(backup_file))
    assert result.returncode == 0, result.stderr
    assert "restored" in result.stderr, result.stderr
    restored = committed(database_url)
    for table, rows in before.items():
        assert rows <= restored[table], f"{table}: {sorted(rows - restored[table])[:3]}"
        # and it is the backup's state, not the database's of the end
        assert restored[table] <= after[table], table
    assert len(restored["job_events"]) < len(after["job_events"])
    assert "'bert'" in str(after["users"]) and "'bert'" not in str(restored["users"])

    # the restored database serves: the old tokens, the finished job and its files
    upgrade(database_url)  # already at head: a no-op
    db = Database(database_url)
    try:
        with TestClient(create_app(settings, db)) as client:
            assert client.get("/readyz").status_code == 200
            anna = {"Authorization": f"Bearer {tokens['anna']}"}
            job = client.get(f"/api/v1/jobs/{done}", headers=anna)
            assert job.status_code == 200 and job.json()["state"] == "succeeded", job.text
            files = client.get(f"/api/v1/jobs/{done}/artifacts", headers=anna).json()["data"]
            assert "report.json" in {f["name"] for f in files}
            admin = {"Authorization": f"Bearer {tokens[ADMIN]}"}
            assert client.get(f"/api/v1/jobs/{running}", headers=admin).status_code == 200
    finally:
        db.dispose()


def test_restore_refuses_a_backup_that_is_not_sound(tmp_path: Path, database_url: str) -> None:
    """A corrupt or foreign file is refused before the database is touched."""
    upgrade(database_url)
    settings = ServerSettings(
        database_url=database_url,
        artifact_dir=tmp_path / "artifacts",
        token_pepper=os.urandom(24).hex(),
    )
    db = Database(database_url)
    with db.write() as session:
        session.add(User(name="anna", role=Role.RESEARCHER))
    db.dispose()
    good = tmp_path / "good.backup"
    assert cli(settings, "db", "backup", str(good)).returncode == 0
    bad = tmp_path / "bad.backup"
    content = good.read_bytes()
    # SQLite: garbage over pages 2..; PostgreSQL: a truncated archive
    bad.write_bytes(content[:4096] + os.urandom(len(content) - 4096))
    foreign = tmp_path / "foreign.backup"
    foreign.write_text("not a backup\n")
    before = committed(database_url)

    messages = {}
    for path in (bad, foreign, tmp_path / "missing.backup"):
        result = cli(settings, "db", "restore", str(path))
        assert result.returncode == 1, (path, result.stderr)
        message = messages[path] = one_line(result.stderr)
        assert message.startswith("error: "), message
        assert str(path) in message, message
    corrupt = messages[bad]
    if database_url.startswith("sqlite"):
        assert "is corrupt" in corrupt and "quick_check" in corrupt, corrupt
    else:
        assert "pg_restore" in corrupt, corrupt
    assert committed(database_url) == before


def test_backup_refuses_a_corrupt_sqlite_file(tmp_path: Path) -> None:
    """A copy of a corrupt file is no backup: nothing is written, and the message says
    which file is corrupt and what to do."""
    url = f"sqlite:///{tmp_path / 'cluster.db'}"
    upgrade(url)
    path = tmp_path / "cluster.db"
    content = bytearray(path.read_bytes())
    content[4096 : 4096 * 8] = os.urandom(4096 * 7)
    path.write_bytes(bytes(content))
    settings = ServerSettings(
        database_url=url, artifact_dir=tmp_path / "artifacts", token_pepper=os.urandom(24).hex()
    )
    target = tmp_path / "cluster.backup"
    result = cli(settings, "db", "backup", str(target))
    assert result.returncode == 1, result.stderr
    message = one_line(result.stderr)
    assert f"the SQLite database {path.resolve()} is corrupt" in message, message
    assert "trifinger-cluster db restore" in message, message
    assert not target.exists()
    assert list(tmp_path.glob(".cluster.backup*")) == []


def test_backup_without_pg_dump_says_what_to_install(tmp_path: Path) -> None:
    empty = tmp_path / "no-binaries"
    empty.mkdir()
    settings = ServerSettings(
        database_url="postgresql+psycopg://trifinger@127.0.0.1:1/trifinger",
        artifact_dir=tmp_path / "artifacts",
        token_pepper=os.urandom(24).hex(),
    )
    result = cli(settings, "db", "backup", str(tmp_path / "x"), TRIFINGER_POSTGRES_BIN=str(empty))
    assert result.returncode == 1, result.stderr
    message = one_line(result.stderr)
    assert f"TRIFINGER_POSTGRES_BIN={empty} holds no executable pg_dump" in message, message
    assert "postgresql-client" in message, message
    assert not (tmp_path / "x").exists()


def test_restore_replaces_a_corrupt_file_and_the_wal_of_a_crashed_server(tmp_path: Path) -> None:
    """The case a restore is for: the server died (``kill -9``: its -wal still holds
    frames) and the file is corrupt. The stale -wal must not be replayed onto the
    restored file: afterwards the database is exactly the backup, and sound."""
    url = f"sqlite:///{tmp_path / 'cluster.db'}"
    path = tmp_path / "cluster.db"
    upgrade(url)
    settings = ServerSettings(
        database_url=url, artifact_dir=tmp_path / "artifacts", token_pepper=os.urandom(24).hex()
    )
    assert cli(settings, "users", "add", "anna").returncode == 0
    backup_file = tmp_path / "good.backup"
    assert cli(settings, "db", "backup", str(backup_file)).returncode == 0
    in_backup = committed(url)
    # a server that writes and dies without closing: the -wal keeps its frames
    crash = (
        "import os, sqlite3\n"
        f"c = sqlite3.connect({str(path)!r}, isolation_level=None)\n"
        "c.execute('PRAGMA journal_mode=WAL'); c.execute('PRAGMA wal_autocheckpoint=0')\n"
        "for i in range(200):\n"
        "    c.execute(\"INSERT INTO users (name, role, created_at) VALUES (?, 'RESEARCHER', "
        "'2026-01-01 00:00:00')\", (f'late{i}',))\n"
        "os._exit(9)\n"
    )
    assert subprocess.run([sys.executable, "-c", crash], check=False).returncode == 9
    wal = Path(f"{path}-wal")
    assert wal.stat().st_size > 4096, "the crashed writer left no -wal"
    content = bytearray(path.read_bytes())
    content[4096 * 2 : 4096 * 6] = os.urandom(4096 * 4)
    path.write_bytes(bytes(content))

    result = cli(settings, "db", "restore", str(backup_file))
    assert result.returncode == 0, result.stderr
    assert not wal.exists() or wal.stat().st_size == 0
    connection = sqlite3.connect(path)
    assert connection.execute("PRAGMA quick_check").fetchall() == [("ok",)]
    connection.close()
    assert committed(url) == in_backup

"""The packaged Alembic migrations, on SQLite and on a real PostgreSQL server."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pg
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, create_engine, event, inspect, pool, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.migrate import current, downgrade, head, upgrade
from trifinger_cluster.server.models import Base, Job, Robot, Role, User

# The session-scoped server and a fresh database per test (see tests/pg.py).

HEAD = "0009_collection_tallies"


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'trifinger.db'}"
    url: str = request.getfixturevalue("postgres_url")
    return url


@pytest.fixture
def engine(database_url: str) -> Iterator[Engine]:
    engine = create_engine(database_url, poolclass=pool.NullPool)
    if engine.dialect.name == "sqlite":

        @event.listens_for(engine, "connect")
        def _foreign_keys(dbapi_connection: Any, _record: Any) -> None:
            dbapi_connection.execute("PRAGMA foreign_keys=ON")

    yield engine
    engine.dispose()


def schema_differences(engine: Engine) -> list[Any]:
    with engine.connect() as connection:
        context = MigrationContext.configure(
            connection, opts={"compare_type": True, "compare_server_default": True}
        )
        # Nothing is ignored: every table, column, type, nullability, index, unique
        # constraint and foreign key of the models must be in the database as declared.
        return list(compare_metadata(context, Base.metadata))


def test_head_is_the_newest_revision() -> None:
    assert head() == HEAD


def test_upgrade_creates_every_table(database_url: str, engine: Engine) -> None:
    assert current(database_url) is None
    upgrade(database_url)
    tables = set(inspect(engine).get_table_names())
    assert tables == set(Base.metadata.tables) | {"alembic_version"}
    assert current(database_url) == HEAD


def test_schema_matches_models(database_url: str, engine: Engine) -> None:
    upgrade(database_url)
    assert schema_differences(engine) == []


def test_comparison_sees_drift(database_url: str, engine: Engine) -> None:
    """The check above is not vacuous: a missing index is reported."""
    upgrade(database_url)
    with engine.begin() as connection:
        connection.execute(text("DROP INDEX ix_jobs_user_state"))
    differences = schema_differences(engine)
    assert [d[0] for d in differences] == ["add_index"]
    assert differences[0][1].name == "ix_jobs_user_state"


def test_upgrade_twice_is_harmless(database_url: str, engine: Engine) -> None:
    upgrade(database_url)
    with Session(engine) as session:
        session.add(User(name="alice", role=Role.RESEARCHER))
        session.commit()
    upgrade(database_url)
    assert current(database_url) == HEAD
    assert schema_differences(engine) == []
    with Session(engine) as session:
        assert session.scalars(select(User.name)).all() == ["alice"]


def test_orm_round_trip_and_circular_foreign_key(database_url: str, engine: Engine) -> None:
    upgrade(database_url)
    with Session(engine) as session:
        user = User(name="bob", role=Role.OPERATOR)
        robot = Robot(name="roboch1")
        session.add_all([user, robot])
        session.flush()
        job = Job(
            user_id=user.id,
            state=JobStatus.QUEUED,
            task="push",
            repository="https://github.com/x/y",
            ref="main",
            n_episodes=2,
            robot_id=robot.id,
        )
        session.add(job)
        session.flush()
        robot.current_job_id = job.id
        session.commit()
        assert session.get(Robot, robot.id) is not None
        assert job.excluded_robot_ids == []
    fks = inspect(engine).get_foreign_keys("robots")
    by_column = {tuple(fk["constrained_columns"]): fk for fk in fks}
    assert sorted(by_column) == [("current_job_id",), ("next_job_id",)]
    assert {fk["referred_table"] for fk in fks} == {"jobs"}
    assert by_column[("current_job_id",)]["name"] == "fk_robot_current_job"
    assert by_column[("next_job_id",)]["name"] == "fk_robot_next_job"
    with Session(engine) as session, pytest.raises(IntegrityError):
        session.add(Robot(name="roboch2", current_job_id=10_000))
        session.commit()


def test_downgrade_to_base_and_up_again(database_url: str, engine: Engine) -> None:
    upgrade(database_url)
    downgrade(database_url, "base")
    assert set(inspect(engine).get_table_names()) == {"alembic_version"}
    assert current(database_url) is None
    upgrade(database_url)
    assert schema_differences(engine) == []


def test_concurrent_upgrades_on_postgresql(postgres_url: str) -> None:
    """Processes starting together (API server, dispatcher) migrate one after the other."""
    script = (
        "import sys; from trifinger_cluster.server.migrate import upgrade; upgrade(sys.argv[1])"
    )
    processes = [
        subprocess.Popen([sys.executable, "-c", script, postgres_url], stderr=subprocess.PIPE)
        for _ in range(4)
    ]
    outcomes = [(p.wait(120), p.stderr.read().decode() if p.stderr else "") for p in processes]
    assert [code for code, _ in outcomes] == [0] * 4, outcomes
    assert current(postgres_url) == HEAD


def test_concurrent_upgrades_in_one_process(database_url: str) -> None:
    """Alembic's globals are not thread-safe; migrate.py serialises calls in a process."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            upgrade(database_url)
        except BaseException as error:
            errors.append(error)

    threads = [threading.Thread(target=run) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert errors == []
    assert current(database_url) == HEAD


def test_url_with_percent_escapes(postgres_server: pg.PostgresServer) -> None:
    """A password like "p@ss" is "p%40ss" in a URL; Alembic's ConfigParser must not choke."""
    name = pg.database_name(pg.fresh_database_url(postgres_server))
    url = f"postgresql+psycopg://postgres:p%40ss@127.0.0.1:{postgres_server.port}/{name}"
    upgrade(url)  # trust auth: the password is not checked, only carried
    assert current(url) == HEAD


# -- the throwaway PostgreSQL server itself ---------------------------------------------------


def _children(pid: int) -> set[int]:
    found = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ...; comm may hold spaces and parentheses
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid:
            found.add(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_postgres_server_starts_and_stops_cleanly() -> None:
    server = pg.PostgresServer()
    try:
        pid = server.pid
        assert pid is not None and _alive(pid)
        base_dir = server.base_dir
        assert base_dir is not None
        url = pg.fresh_database_url(server)
        assert url.startswith(f"postgresql+psycopg://postgres@127.0.0.1:{server.port}/test_")
        engine = create_engine(url, poolclass=pool.NullPool)
        with engine.connect() as connection:
            assert connection.execute(text("SELECT current_user")).scalar() == "postgres"
            backends = _children(pid)  # checkpointer, walwriter, ..., our backend
            assert backends
        engine.dispose()
    finally:
        server.stop()
    assert not _alive(pid)
    assert not any(_alive(child) for child in backends)
    assert not base_dir.exists()
    with socket.socket() as sock:
        assert sock.connect_ex(("127.0.0.1", server.port)) != 0
    server.stop()  # twice is fine


def test_missing_postgres_fails_loudly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(pg.BIN_DIR_ENV, raising=False)
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(pg.PostgresNotInstalled, match=r"scripts/install-system-deps\.sh"):
        pg.find_postgres_bin(search=("/nonexistent/postgresql/*/bin",))
    with pytest.raises(pg.PostgresNotInstalled, match=r"scripts/install-system-deps\.sh"):
        pg.PostgresServer(Path("/nonexistent/bin"))


def test_finds_the_installed_binaries() -> None:
    bin_dir = pg.find_postgres_bin()
    assert (bin_dir / "initdb").exists()
    assert (bin_dir / "postgres").exists()


def test_0009_counts_the_sums_of_existing_collections(database_url: str, engine: Engine) -> None:
    """A database of 0008 with a collection's history: the upgrade counts its sums by the
    rule the server keeps them by (``collection_tally.use_of``)."""
    upgrade(database_url, "0008_videos")
    now = "2026-12-20 10:00:00"
    done = {"n_episodes": 2, "n_completed": 2}
    with engine.begin() as connection:
        connection.execute(
            text(
                "INSERT INTO users (id, name, role, created_at) VALUES (1, 'ann', 'researcher', :t)"
            ),
            {"t": now},
        )
        connection.execute(
            text(
                "INSERT INTO robots (id, name, backend, state, state_changed_at) "
                "VALUES (1, 'r1', 'sim', 'idle', :t)"
            ),
            {"t": now},
        )
        connection.execute(
            text(
                "INSERT INTO collections (id, name, user_id, task, repository, ref, "
                "target_episodes, robots, episodes_per_job, clock, record_images, created_at) "
                "VALUES (1, 'old', 1, 'push', 'https://example.org/p', 'main', 100, '[\"r1\"]', "
                "2, 'fast', false, :t)"
            ),
            {"t": now},
        )
        # counted, counted then a failed self-test, ended by a host error, empty, running
        jobs = [
            (1, "succeeded", done, 0),
            (2, "succeeded", done, 0),
            (3, "failed", {"n_episodes": 2, "n_completed": 1}, 1),
            (4, "failed", {"n_episodes": 2, "n_completed": 0}, 0),
            (5, "running", None, 0),
        ]
        for job_id, state, results, host_errors in jobs:
            connection.execute(
                text(
                    "INSERT INTO jobs (id, user_id, state, task, repository, ref, n_episodes, "
                    "clock, excluded_robot_ids, attempt, host_errors, cancel_requested, "
                    "progress_episode, progress_step, progress_episode_length, created_at, "
                    "state_changed_at, wall_time_s, collection_id, results_summary) VALUES "
                    "(:id, 1, :state, 'push', 'https://example.org/p', 'main', 2, 'fast', '[]', "
                    "1, :host_errors, false, 0, 0, 0, :t, :t, 3600, 1, :results)"
                ),
                {
                    "id": job_id,
                    "state": state,
                    "host_errors": host_errors,
                    "t": now,
                    "results": None if results is None else json.dumps(results),
                },
            )
        for job_id, passed in ((1, True), (2, True), (2, False)):
            connection.execute(
                text(
                    "INSERT INTO self_tests (robot_id, job_id, created_at, passed, summary, "
                    "checks) VALUES (1, :job, :t, :passed, 's', '[]')"
                ),
                {"job": job_id, "t": now, "passed": passed},
            )

    upgrade(database_url)

    with engine.connect() as connection:
        sums = connection.execute(
            text(
                "SELECT tally_episodes_counted, tally_jobs_counted, tally_episodes_host_error, "
                "tally_episodes_self_test_failed FROM collections WHERE id = 1"
            )
        ).one()
        uses = dict(connection.execute(text("SELECT id, collection_use FROM jobs")).all())
    assert tuple(sums) == (2, 1, 1, 2)
    assert uses == {1: "counted", 2: "self_test_failed", 3: "host_error", 4: "empty", 5: None}

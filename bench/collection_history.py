"""A data collection with a long history: what a dispatcher round and its listings cost
once a collection has 20,000 ended jobs (issue 31, finding 9: a round took 2.0-3.0 s
under the write lock, ``GET /collections/NAME`` 2.9 s and 2.6 MB).

The collection is created by the server's own service on robots of the simulated
backend, with its first jobs pending; its history is bulk-inserted: ``--jobs`` ended
jobs of 8 completed episodes, each with its robot's post-job self-test, as months of
recording leave them. Its sums are then counted by ``collection_tally.recount`` (what
migration 0009 does), when the code has them.

Measured, each ``--reps`` times, p50 and max: one dispatcher round's top-up under the
round's lock (``data_collection.top_up``, what every round runs), ``GET
/collections/NAME`` and ``GET /collections`` in-process through the real app
(TestClient), with the size of each answer.

    python bench/collection_history.py [--jobs 20000] [--reps 7] [--database postgresql]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from sqlalchemy import insert, select

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
from api_throughput import PEPPER, Backend, analyze, create_tables, make_users

from trifinger_cluster.policy_interface.protocol.collection_api import CollectionCreate
from trifinger_cluster.policy_interface.protocol.names import API_PREFIX, JobStatus
from trifinger_cluster.server import data_collection
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatch import lock_round
from trifinger_cluster.server.models import (
    Collection,
    Job,
    Robot,
    RobotState,
    SelfTestRecord,
    User,
    utcnow,
)
from trifinger_cluster.server.settings import ServerSettings

ROBOTS = 4
EPISODES_PER_JOB = 8


def make_sim_robots(db: Database) -> list[int]:
    now = utcnow()
    with db.write() as session:
        for i in range(ROBOTS):
            session.add(
                Robot(
                    name=f"bench-sim-{i}",
                    backend="sim",
                    state=RobotState.IDLE,
                    state_changed_at=now,
                    last_heartbeat_at=now,
                )
            )
        session.flush()
        return list(session.scalars(select(Robot.id).order_by(Robot.id)).all())


def make_history(db: Database, settings: ServerSettings, n_jobs: int) -> None:
    with db.write() as session:
        user = session.scalars(select(User)).one()
        request = CollectionCreate(
            name="months",
            repository="https://github.com/someone/expert-policy",
            ref="main",
            task="push",
            target_episodes=100_000,  # the most a collection may ask for: it keeps running
            episodes_per_job=EPISODES_PER_JOB,
            clock="fast",
        )
        collection = data_collection.create_collection(session, user, request, settings)
        session.flush()
        lock_round(session)
        data_collection.top_up_one(session, collection, settings)
        robot_ids = list(session.scalars(select(Robot.id).order_by(Robot.id)))
        now = utcnow()
        results = {"n_episodes": EPISODES_PER_JOB, "n_completed": EPISODES_PER_JOB}
        rows = [
            {
                "user_id": user.id,
                "state": JobStatus.SUCCEEDED,
                "task": "push",
                "repository": request.repository,
                "ref": "main",
                "commit": "0" * 40,
                "n_episodes": EPISODES_PER_JOB,
                "clock": "fast",
                "requested_robot_id": robot_ids[i % len(robot_ids)],
                "robot_id": robot_ids[i % len(robot_ids)],
                "collection_id": collection.id,
                "results_summary": results,
                "created_at": now,
                "started_at": now,
                "finished_at": now,
                "state_changed_at": now,
            }
            for i in range(n_jobs)
        ]
        session.execute(insert(Job), rows)
        job_ids = session.scalars(
            select(Job.id).where(
                Job.collection_id == collection.id, Job.state == JobStatus.SUCCEEDED
            )
        ).all()
        session.execute(
            insert(SelfTestRecord),
            [
                {
                    "robot_id": robot_ids[i % len(robot_ids)],
                    "job_id": job_id,
                    "passed": True,
                    "summary": "all checks passed",
                    "checks": [{"name": "joints", "passed": True}],
                    "created_at": now,
                }
                for i, job_id in enumerate(job_ids)
            ],
        )
        try:
            from trifinger_cluster.server.collection_tally import recount
        except ImportError:  # the code before the sums: nothing to count
            return
        recount(session, collection)


def timed(reps: int, act) -> list[float]:  # type: ignore[no-untyped-def]
    seconds = []
    for _ in range(reps):
        start = time.perf_counter()
        act()
        seconds.append(time.perf_counter() - start)
    return seconds


def describe(name: str, seconds: list[float], extra: str = "") -> None:
    print(
        f"{name}: p50 {statistics.median(seconds) * 1000:.1f} ms, "
        f"max {max(seconds) * 1000:.1f} ms{extra}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=20_000)
    parser.add_argument("--reps", type=int, default=7)
    parser.add_argument("--database", choices=["sqlite", "postgresql"], default="sqlite")
    args = parser.parse_args()

    from fastapi.testclient import TestClient

    from trifinger_cluster.server.app import create_app

    backend = Backend(args.database)
    url = backend.new_url("history")
    print(f"database: {backend.describe()}; schema by {create_tables(url)}")
    db = Database(url)
    settings = ServerSettings(
        database_url=url, token_pepper=PEPPER, artifact_dir=backend.tmp / "artifacts"
    )
    token = next(iter(make_users(db, 1).values()))
    make_sim_robots(db)
    start = time.perf_counter()
    make_history(db, settings, args.jobs)
    analyze(db)
    if db.engine.dialect.name == "sqlite":
        # as months of auto-checkpoints would have left it: not one -wal of the bulk insert
        with db.engine.connect() as connection:
            connection.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
    print(f"history: {args.jobs} ended jobs, inserted in {time.perf_counter() - start:.1f} s")
    load = _common.MachineLoad()

    def round_() -> None:
        with db.write() as session:
            lock_round(session)
            data_collection.top_up(session, settings)

    describe("dispatcher round's top-up (under the round's lock)", timed(args.reps, round_))
    with db.read() as session:
        collection = session.scalars(select(Collection)).one()
        pending = session.scalars(
            select(Job.id).where(Job.collection_id == collection.id, Job.state == JobStatus.QUEUED)
        ).all()
    print(f"pending jobs of the collection: {len(pending)} (one per robot)")

    client = TestClient(create_app(settings, db))
    headers = {"Authorization": f"Bearer {token}"}
    sizes: dict[str, int] = {}

    def get(path: str) -> None:
        response = client.get(f"{API_PREFIX}{path}", headers=headers)
        assert response.status_code == 200, response.text
        sizes[path] = len(response.content)

    for path in ("/collections/months", "/collections"):
        seconds = timed(args.reps, lambda path=path: get(path))
        describe(f"GET {path}", seconds, f", {sizes[path] / 1000:.1f} kB")
    print(load.report())
    _common.print_footer()
    db.dispose()
    backend.close()


if __name__ == "__main__":
    main()

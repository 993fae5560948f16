"""Redis down for two minutes, with real parts only (see ``live_cluster``): a real
``redis-server`` that is stopped (its port closed) and started again on the same port
and append-only file, the API and the dispatcher, two robots on the kinematic backend
with a real ``trifinger-worker serve`` process each.

The rule (docs/job-outcomes.md, "When the broker is down"): a broker outage loses no
job and runs none twice; every job ends with the results of its one attempt; the robots
are not blamed (no ``host_error``, no robot ``offline``), since their heartbeats and
reports go to the API, not through the broker. The API keeps accepting jobs (they are
queued in the database) and the dispatcher sends them once the broker is back.
"""

from __future__ import annotations

import json
import logging
import re
import secrets
import time
from collections.abc import Iterator
from pathlib import Path

import pg
import pytest
import redis as redis_client
from live_cluster import (
    ADMIN,
    Cluster,
    RedisServer,
    make_policy_repo,
    start_cluster,
    states_of,
    wait_for,
)
from sqlalchemy import select

from trifinger_cluster.server.dispatch import RESEND_AFTER_S, Assignment
from trifinger_cluster.server.dispatcher import celery_sender
from trifinger_cluster.server.models import RobotEvent
from trifinger_cluster.server.settings import ServerSettings
from trifinger_cluster.worker.celery_app import app as worker_app

R1, R2 = "kin-1", "kin-2"
KINEMATIC = {"TRIFINGER_WORKER_ROBOT_BACKEND": "kinematic"}
#: How long redis-server stays down: real, not shortened.
OUTAGE_S = 120.0
#: ~0.1 s a step. The long job's 1450 steps outlast the outage; the medium job's 150
#: steps end during it (its robot then frees up while the broker is still down).
SLOW = "time.sleep(0.1)\nreturn np.zeros(9)"
LONG_STEPS = 1450
MEDIUM_STEPS = 150

postgres_server = pg.postgres_server


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest) -> str | None:
    """None: the cluster's own SQLite file; else a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return None
    server = request.getfixturevalue("postgres_server")
    return pg.fresh_database_url(server)


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    with RedisServer(tmp_path / "redis") as server:
        yield server


class _Records(logging.Handler):
    """The messages of one logger (the dispatcher's, a thread of this process)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []
        #: (wall-clock time, message)
        self.records: list[tuple[float, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())
        self.records.append((record.created, record.getMessage()))


@pytest.fixture
def dispatcher_log() -> Iterator[_Records]:
    logger = logging.getLogger("trifinger_cluster.server.dispatcher")
    handler = _Records()
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _claims(cluster: Cluster, job_id: int) -> int:
    return len(re.findall(rf"event=claimed job={job_id} ", cluster.worker_log_text()))


def _running(cluster: Cluster, job_id: int) -> bool:
    job = cluster.job(job_id, ADMIN)
    assert job["state"] in {"queued", "preparing", "running"}, job
    return bool(job["state"] == "running" and job["progress"]["step"] > 0)


def test_redis_down_two_minutes_while_jobs_queue_and_one_runs(
    tmp_path: Path, redis: RedisServer, database_url: str | None, dispatcher_log: _Records
) -> None:
    """Robot A runs a long job through the whole outage; robot B's job ends during it
    (the worker cannot acknowledge its message; the dispatcher gives B the next job but
    cannot send it); three jobs wait in the database when Redis stops and two more are
    submitted while it is down. Redis comes back on the same port after 120 s: every job
    succeeds, each claimed once, attempt 1, without a host error; no robot went offline."""
    with start_cluster(
        tmp_path / "cluster",
        redis.url,
        database_url=database_url,
        robots=[R1, R2],
        users=["anna", "bert"],
        worker_env=KINEMATIC,
    ) as cluster:
        started = time.monotonic()
        repo = make_policy_repo(tmp_path / "repo", SLOW)
        short = make_policy_repo(tmp_path / "short")

        long_job = cluster.submit(repo, user="anna", episode_length=LONG_STEPS)
        first = wait_for(
            lambda: cluster.job(long_job, ADMIN)["robot"], 30, "the long job to be dispatched"
        )
        medium_job = cluster.submit(repo, user="bert", episode_length=MEDIUM_STEPS)
        queued_before = [cluster.submit(short, user=user) for user in ["anna", "bert", "anna"]]
        wait_for(lambda: _running(cluster, long_job), 60, "the long job's first steps")
        wait_for(lambda: _running(cluster, medium_job), 60, "the medium job's first steps")
        other = cluster.job(medium_job, ADMIN)["robot"]
        assert {first, other} == {R1, R2}
        for job_id in queued_before:  # both robots are busy: these wait in the database
            job = cluster.job(job_id, ADMIN)
            assert job["state"] == "queued" and job["robot"] is None, job

        # -- the outage ------------------------------------------------------------------
        redis.stop()
        down_at = time.monotonic()
        assert not redis.answers()
        queued_during = [cluster.submit(short, user=user) for user in ["bert", "anna"]]
        # the medium job ends while the broker is down: its results reach the API
        cluster.wait_state(medium_job, {"succeeded"}, timeout=OUTAGE_S - 20, user="bert")
        # its robot is given the next job, which cannot be sent yet
        next_job = wait_for(
            lambda: next(
                (j for j in queued_before if cluster.job(j, ADMIN)["robot"] == other),
                None,
            ),
            30,
            "the freed robot to be given the next job",
        )
        wait_for(
            lambda: any(f"event=send_failed job={next_job} " in m for m in dispatcher_log.messages),
            30,
            "the dispatcher to fail sending the next job",
        )
        for job_id in [*queued_before, *queued_during]:
            assert cluster.job(job_id, ADMIN)["state"] == "queued"
        assert cluster.job(long_job, ADMIN)["state"] == "running"
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - down_at)))
        assert not redis.answers()
        # the long job ran through the whole outage, on its first attempt
        job = cluster.job(long_job, ADMIN)
        assert job["state"] == "running" and job["attempt"] == 1, job
        for name in (R1, R2):
            assert cluster.robot(name)["state"] != "offline", cluster.robot(name)
        redis.start()
        up_at = time.monotonic()
        up_wall = time.time()
        # the unsent job goes out within seconds of the broker's return (the sender's
        # retry), not at the dispatcher's next resend of unclaimed jobs (30 s)
        sent_at = wait_for(
            lambda: next(
                (
                    t
                    for t, m in dispatcher_log.records
                    if t >= up_wall and m.startswith(f"event=dispatched job={next_job} ")
                ),
                None,
            ),
            RESEND_AFTER_S + 10,
            f"job {next_job} to be sent",
        )
        assert sent_at - up_wall < RESEND_AFTER_S / 3, (sent_at - up_wall, next_job)

        # -- after it ------------------------------------------------------------------
        owners = {
            long_job: "anna",
            medium_job: "bert",
            **dict(zip(queued_before, ["anna", "bert", "anna"], strict=True)),
            **dict(zip(queued_during, ["bert", "anna"], strict=True)),
        }
        done_at: dict[int, float] = {}
        for job_id in [*queued_before, *queued_during, long_job]:
            cluster.wait_state(job_id, {"succeeded"}, timeout=180, user=owners[job_id])
            done_at[job_id] = time.monotonic() - up_at
        for job_id, user in owners.items():
            job = cluster.job(job_id, user)
            assert job["state"] == "succeeded" and job["attempt"] == 1, job
            assert job["results"] is not None, job
            events = cluster.events(job_id, user=user)
            states = states_of(events)
            assert "host_error" not in states, (job_id, states)
            assert states == ["queued", "preparing", "running", "succeeded"], (job_id, states)
            assert _claims(cluster, job_id) == 1, (job_id, cluster.worker_tail())

        # the long job's results are its single attempt's
        artifacts = cluster.artifacts(long_job, user="anna")
        names = {a["name"] for a in artifacts}
        assert {"info.json", "results.json", "episodes.hdf5", "report.json"} <= names, names
        assert all(a["attempt"] == 1 for a in artifacts), artifacts
        anna = cluster.client("anna")
        info = json.loads(anna.get(f"/api/v1/jobs/{long_job}/artifacts/info.json").content)
        assert info["attempt"] == 1 and info["job_id"] == long_job, info
        report = json.loads(anna.get(f"/api/v1/jobs/{long_job}/artifacts/report.json").content)
        assert report["status"] == "succeeded", report
        results = json.loads(anna.get(f"/api/v1/jobs/{long_job}/artifacts/results.json").content)
        assert results["aggregate"] == cluster.job(long_job, "anna")["results"], results
        assert [e["n_steps"] for e in results["episodes"]] == [LONG_STEPS], results
        assert cluster.job(long_job, ADMIN)["robot"] == first

        # the robots were not blamed: no host error, never offline
        with cluster.db.read() as session:
            robot_events = session.scalars(select(RobotEvent)).all()
            blamed = [
                (e.kind, e.reason, e.data)
                for e in robot_events
                if e.kind == "host_error" or (e.kind == "state" and e.data.get("to") == "offline")
            ]
        assert blamed == [], blamed
        for robot in (R1, R2):
            cluster.wait_idle(robot, timeout=30)
        # no claim of any of the test's jobs more than once, also not after the end
        time.sleep(2)
        for job_id in owners:
            assert _claims(cluster, job_id) == 1, (job_id, cluster.worker_tail())

        print(
            f"\nbroker outage ({database_url or 'sqlite'}): down {up_at - down_at:.0f} s, "
            f"started {down_at - started:.0f} s after the cluster; after Redis came back: "
            + ", ".join(f"job {j} succeeded at +{t:.1f} s" for j, t in done_at.items())
            + f"; job {next_job} sent at +{sent_at - up_wall:.1f} s"
            + f"; total {time.monotonic() - started:.0f} s"
        )


def test_worker_retries_the_broker_forever() -> None:
    """Celery's default (100 retries, some 45 minutes) would make a worker exit in a long
    broker outage, and its robot go offline for it: the worker retries forever."""
    assert worker_app.conf.broker_connection_retry is True
    assert worker_app.conf.broker_connection_retry_on_startup is True
    assert worker_app.conf.broker_connection_max_retries is None


def test_a_send_the_broker_refused_goes_out_once_it_is_back(tmp_path: Path) -> None:
    """The dispatcher's sender, with redis-server down: the send raises (the job stays
    assigned but unsent); once redis-server is back on its port, the sender's own retry
    puts the message in the robot's queue within seconds, not at the dispatcher's next
    resend of unclaimed jobs (``RESEND_AFTER_S``, 30 s)."""
    server = RedisServer(tmp_path / "redis")  # not started: its port is closed
    settings = ServerSettings(
        broker_url=server.url,
        database_url=f"sqlite:///{tmp_path / 'unused.db'}",
        token_pepper=secrets.token_urlsafe(32),
    )
    send = celery_sender(settings, retry_unsent_s=0.5)
    with pytest.raises(Exception, match=r"(?i)connect"):
        send(Assignment(job_id=7, robot_name="kin-1"))
    time.sleep(2.0)  # retries fail meanwhile
    server.start()
    try:
        client = redis_client.Redis.from_url(server.url)
        back = time.monotonic()
        wait_for(lambda: client.llen("robot.kin-1") > 0, 10, "the message in robot.kin-1")
        assert time.monotonic() - back < RESEND_AFTER_S / 3
        (raw,) = client.lrange("robot.kin-1", 0, -1)
        message = json.loads(raw)
        assert message["headers"]["task"] == "trifinger.run_job", message
        assert message["headers"]["argsrepr"] == "[7]", message
        time.sleep(2.0)  # sent once: the retries stop
        assert client.llen("robot.kin-1") == 1
        client.close()
    finally:
        server.stop()

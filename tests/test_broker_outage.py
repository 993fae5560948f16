"""Redis down for two minutes, with real parts only (see ``live_cluster``): a real
``redis-server`` that is stopped (its port closed) and started again on the same port
and append-only file, the API and the dispatcher, two robots on the kinematic backend
with a real ``trifinger-worker serve`` process each. One outage serves two such
clusters side by side on the same redis-server, one on SQLite and one on PostgreSQL
(robot names differ between them: the queues are ``robot.<name>``).

The rule (docs/job-outcomes.md, "When the broker is down"): a broker outage loses no
job and runs none twice; every job ends with the results of its one attempt; the robots
are not blamed (no ``host_error``, no robot ``offline``), since their heartbeats and
reports go to the API, not through the broker. The API keeps accepting jobs (they are
queued in the database) and the dispatcher sends them once the broker is back.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pg
import pytest
import redis as redis_client
from live_cluster import (
    ADMIN,
    FINAL,
    KINEMATIC,
    Cluster,
    GitRepo,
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

#: label -> that cluster's robots: both clusters share one redis-server, and a robot's
#: Celery queue is ``robot.<name>``, so no name is in both
CLUSTER_ROBOTS = {"sqlite": ("lite-1", "lite-2"), "postgresql": ("pg-1", "pg-2")}
#: How long redis-server stays down: real, not shortened.
OUTAGE_S = 120.0
#: ~0.1 s a step. The long job's 1450 steps outlast the outage; the medium job's 150
#: steps end during it (its robot then frees up while the broker is still down).
SLOW = "time.sleep(0.1)\nreturn np.zeros(9)"
LONG_STEPS = 1450
MEDIUM_STEPS = 150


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
    """How often a worker claimed the job: from its message, or ahead of a running job."""
    return len(re.findall(rf"event=claimed(_ahead)? job={job_id} ", cluster.worker_log_text()))


def _running(cluster: Cluster, job_id: int) -> bool:
    job = cluster.job(job_id, ADMIN)
    assert job["state"] in {"queued", "preparing", "running"}, job
    return bool(job["state"] == "running" and job["progress"]["step"] > 0)


@dataclass
class _Scenario:
    """One cluster's part of the outage test: its robots, its jobs and what was seen."""

    label: str
    cluster: Cluster
    robots: tuple[str, str]
    #: the slow policy (the long and the medium job) and the quick one (all others)
    repo: GitRepo
    short: GitRepo
    started: float = field(default_factory=time.monotonic)
    long_job: int = 0
    medium_job: int = 0
    #: the long job's robot, and the medium job's (which frees up during the outage)
    first: str = ""
    other: str = ""
    queued_before: list[int] = field(default_factory=list)
    queued_during: list[int] = field(default_factory=list)
    #: the job given to ``other`` during the outage, and when it was sent (wall clock)
    next_job: int = 0
    sent_at: float = 0.0
    #: job id -> seconds after Redis came back when the test saw it succeeded
    done_at: dict[int, float] = field(default_factory=dict)

    @property
    def owners(self) -> dict[int, str]:
        return {
            self.long_job: "anna",
            self.medium_job: "bert",
            **dict(zip(self.queued_before, ["anna", "bert", "anna"], strict=True)),
            **dict(zip(self.queued_during, ["bert", "anna"], strict=True)),
        }


def _submit_before_outage(s: _Scenario) -> None:
    """The long job (dispatched first), the medium job and three that will have to wait."""
    cluster = s.cluster
    s.long_job = cluster.submit(s.repo, user="anna", episode_length=LONG_STEPS)
    s.first = wait_for(
        lambda: cluster.job(s.long_job, ADMIN)["robot"],
        30,
        f"the long job to be dispatched ({s.label})",
    )
    s.medium_job = cluster.submit(s.repo, user="bert", episode_length=MEDIUM_STEPS)
    s.queued_before = [cluster.submit(s.short, user=user) for user in ["anna", "bert", "anna"]]


def _both_robots_busy(s: _Scenario) -> None:
    cluster = s.cluster
    wait_for(lambda: _running(cluster, s.long_job), 60, f"the long job's first steps ({s.label})")
    wait_for(
        lambda: _running(cluster, s.medium_job), 60, f"the medium job's first steps ({s.label})"
    )
    s.other = cluster.job(s.medium_job, ADMIN)["robot"]
    assert {s.first, s.other} == set(s.robots), (s.label, s.first, s.other)
    for job_id in s.queued_before:  # both robots are busy: these wait in the database
        job = cluster.job(job_id, ADMIN)
        assert job["state"] == "queued" and job["robot"] is None, (s.label, job)


def _submit_during_outage(s: _Scenario) -> None:
    s.queued_during = [s.cluster.submit(s.short, user=user) for user in ["bert", "anna"]]


def _during_outage(s: _Scenario, down_at: float, log: _Records) -> None:
    """The medium job ends while the broker is down: its results reach the API; its robot
    is given the next job, which cannot be sent yet. The long job runs on."""
    cluster = s.cluster
    # ends with 20 s of the outage left at least (the same deadline for both clusters)
    left = down_at + OUTAGE_S - 20 - time.monotonic()
    cluster.wait_state(s.medium_job, {"succeeded"}, timeout=max(left, 0.1), user="bert")
    s.next_job = wait_for(
        lambda: next(
            (j for j in s.queued_before if cluster.job(j, ADMIN)["robot"] == s.other),
            None,
        ),
        30,
        f"the freed robot to be given the next job ({s.label})",
    )
    # job ids repeat between the clusters, robot names do not
    failed = re.compile(rf"event=send_failed job={s.next_job} robot={re.escape(s.other)}( |$)")
    wait_for(
        lambda: any(failed.match(m) for m in log.messages),
        30,
        f"the dispatcher to fail sending the next job ({s.label})",
    )
    for job_id in [*s.queued_before, *s.queued_during]:
        assert cluster.job(job_id, ADMIN)["state"] == "queued", (s.label, job_id)
    assert cluster.job(s.long_job, ADMIN)["state"] == "running", s.label


def _at_the_end_of_the_outage(s: _Scenario) -> None:
    # the long job ran through the whole outage, on its first attempt
    job = s.cluster.job(s.long_job, ADMIN)
    assert job["state"] == "running" and job["attempt"] == 1, (s.label, job)
    for name in s.robots:
        assert s.cluster.robot(name)["state"] != "offline", (s.label, s.cluster.robot(name))


def _sent_once_redis_is_back(s: _Scenario, up_wall: float, log: _Records) -> None:
    """The unsent job goes out within seconds of the broker's return (the sender's retry),
    not at the dispatcher's next resend of unclaimed jobs (30 s)."""
    dispatched = re.compile(rf"event=dispatched job={s.next_job} robot={re.escape(s.other)}( |$)")
    s.sent_at = wait_for(
        lambda: next((t for t, m in log.records if t >= up_wall and dispatched.match(m)), None),
        RESEND_AFTER_S + 10,
        f"job {s.next_job} to be sent ({s.label})",
    )
    assert s.sent_at - up_wall < RESEND_AFTER_S / 3, (s.label, s.sent_at - up_wall, s.next_job)


def _all_succeed(scenarios: list[_Scenario], up_at: float) -> None:
    """Every job of every cluster succeeds; polled together, so that ``done_at`` says
    when each was seen to (not when the test got round to that cluster)."""

    def all_done() -> bool:
        done = True
        for s in scenarios:
            for job_id in [*s.queued_before, *s.queued_during, s.long_job]:
                if job_id in s.done_at:
                    continue
                job = s.cluster.job(job_id, s.owners[job_id])
                if job["state"] == "succeeded":
                    s.done_at[job_id] = time.monotonic() - up_at
                    continue
                assert job["state"] not in FINAL, (s.label, job, s.cluster.worker_tail())
                done = False
        return done

    try:
        wait_for(all_done, 180, "every job to succeed", 0.3)
    except AssertionError as error:
        if "timed out" not in str(error):
            raise
        tails = "\n".join(f"{s.label}:\n{s.cluster.worker_tail()}" for s in scenarios)
        raise AssertionError(f"{error}\n{tails}") from None


def _check_outcomes(s: _Scenario) -> None:
    """Every job succeeded on attempt 1, claimed once, without a host error; the long
    job's results are its single attempt's; the robots were not blamed."""
    cluster = s.cluster
    for job_id, user in s.owners.items():
        job = cluster.job(job_id, user)
        assert job["state"] == "succeeded" and job["attempt"] == 1, (s.label, job)
        assert job["results"] is not None, (s.label, job)
        events = cluster.events(job_id, user=user)
        states = states_of(events)
        assert "host_error" not in states, (s.label, job_id, states)
        assert states == ["queued", "preparing", "running", "succeeded"], (s.label, job_id, states)
        assert _claims(cluster, job_id) == 1, (s.label, job_id, cluster.worker_tail())

    # the long job's results are its single attempt's
    long_job = s.long_job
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
    assert cluster.job(long_job, ADMIN)["robot"] == s.first

    # the robots were not blamed: no host error, never offline
    with cluster.db.read() as session:
        robot_events = session.scalars(select(RobotEvent)).all()
        blamed = [
            (e.kind, e.reason, e.data)
            for e in robot_events
            if e.kind == "host_error" or (e.kind == "state" and e.data.get("to") == "offline")
        ]
    assert blamed == [], (s.label, blamed)
    for robot in s.robots:
        cluster.wait_idle(robot, timeout=30)


def _claimed_once(s: _Scenario) -> None:
    for job_id in s.owners:
        assert _claims(s.cluster, job_id) == 1, (s.label, job_id, s.cluster.worker_tail())


def test_redis_down_two_minutes_while_jobs_queue_and_one_runs(
    tmp_path: Path,
    redis: RedisServer,
    postgres_server: pg.PostgresServer,
    dispatcher_log: _Records,
) -> None:
    """One redis-server, two clusters on it, side by side: one on its own SQLite file,
    one on a fresh PostgreSQL database, each with two robots of its own (the queues are
    ``robot.<name>``: the names differ between the clusters). In each, robot A runs a
    long job through the whole outage; robot B's job ends during it (the worker cannot
    acknowledge its message; the dispatcher gives B the next job but cannot send it);
    three jobs wait in the database when Redis stops and two more are submitted while it
    is down. Redis comes back on the same port after 120 s: in both clusters every job
    succeeds, each claimed once, attempt 1, without a host error; no robot went offline.
    The workers claim no job ahead (which goes over HTTP, without the broker), so the
    queued jobs wait for the dispatcher and its messages."""
    repo = make_policy_repo(tmp_path / "repo", SLOW)
    short = make_policy_repo(tmp_path / "short")
    with contextlib.ExitStack() as stack:
        scenarios = []
        for label, robots in CLUSTER_ROBOTS.items():
            database_url = None  # the cluster's own SQLite file
            if label == "postgresql":
                database_url = pg.fresh_database_url(postgres_server)
                # dropped once the cluster (its connections) is gone
                stack.callback(postgres_server.drop_database, pg.database_name(database_url))
            cluster = stack.enter_context(
                start_cluster(
                    tmp_path / label,
                    redis.url,
                    database_url=database_url,
                    robots=list(robots),
                    users=["anna", "bert"],
                    # jobs that wait in the database for a robot, to be sent through
                    # the broker: no robot claims them ahead (over HTTP, no broker)
                    worker_env={**KINEMATIC, "TRIFINGER_WORKER_CLAIM_AHEAD": "false"},
                )
            )
            scenarios.append(_Scenario(label, cluster, robots, repo, short))

        for s in scenarios:
            _submit_before_outage(s)
        for s in scenarios:
            _both_robots_busy(s)

        # -- the outage: one for both clusters -----------------------------------------
        redis.stop()
        down_at = time.monotonic()
        assert not redis.answers()
        for s in scenarios:
            _submit_during_outage(s)
        for s in scenarios:
            _during_outage(s, down_at, dispatcher_log)
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - down_at)))
        assert not redis.answers()
        for s in scenarios:
            _at_the_end_of_the_outage(s)
        # taken before start() returns: a sender's retry can get through between
        # redis-server's first answer and then, and its record must still count
        up_wall = time.time()
        redis.start()
        up_at = time.monotonic()
        for s in scenarios:
            _sent_once_redis_is_back(s, up_wall, dispatcher_log)

        # -- after it --------------------------------------------------------------------
        _all_succeed(scenarios, up_at)
        for s in scenarios:
            _check_outcomes(s)
        # no claim of any of the test's jobs more than once, also not after the end
        time.sleep(2)
        for s in scenarios:
            _claimed_once(s)

        for s in scenarios:
            print(
                f"\nbroker outage ({s.label}): down {up_at - down_at:.0f} s, "
                f"started {down_at - s.started:.0f} s after the cluster; after Redis came "
                "back: "
                + ", ".join(f"job {j} succeeded at +{t:.1f} s" for j, t in s.done_at.items())
                + f"; job {s.next_job} sent at +{s.sent_at - up_wall:.1f} s"
                + f"; total {time.monotonic() - s.started:.0f} s"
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

"""An outage of the API never changes a job's outcome, with real parts only (see
``live_cluster``): the API in its own process, killed with SIGKILL and started again on
the same port; the dispatcher (which needs no API) and a real ``trifinger-worker serve``
process on the simulated robot; a policy that really pushes the cube.

The rule (docs/job-outcomes.md): a job that ran ends with the results of its one
attempt. The reaper counts a robot's silence only while an API process was serving, so
no robot is blamed, no job is retried and none is run twice for an outage of the API; the
worker keeps its reports and files until the API is back.

The short outages stand for long ones, with shortened timeouts: the heartbeat timeout is
4 s (the API stays down twice as long: a reaper that counted the outage as
silence would have taken the robot as lost), and the worker gives up passing reports (step
progress, log lines) after 2 s, as it does 60 s into an outage of minutes; its lasting
reports (states, files, self-test, final state) wait for the API. One test keeps the
default heartbeat timeout (30 s) and stays down 35 s.

The phases run on SQLite and PostgreSQL, side by side (a cluster each, at the same
time). The 35 s outage, the restarted worker and the outage longer than the worker's
patience run on SQLite only, to spare the suite's time: the reaper and the worker do the
same on both.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pg
import pytest
from live_cluster import KINEMATIC, Cluster, RedisServer, start_cluster, wait_for
from policies import scripted_push_repo
from sqlalchemy import select

from trifinger_cluster.server.models import RobotEvent

#: the simulated robot (with its self-test), and one on the kinematic backend, which
#: has no self-test and no physics but the same reports: quicker for the other phases
SIM_ROBOT, KIN_ROBOT = "sim-outage-1", "kin-outage-1"
#: a short heartbeat timeout, and an outage twice as long
SHORT_HEARTBEAT_TIMEOUT_S = 4.0
SHORT_OUTAGE_S = 2 * SHORT_HEARTBEAT_TIMEOUT_S
#: passing reports given up long before the API is back (60 s by default)
SHORT_LIVE_REPORT_PATIENCE = {"TRIFINGER_WORKER_LIVE_REPORT_PATIENCE_S": "2"}
#: the report's reproduction: the default heartbeat timeout (30 s), down 35 s
LONG_OUTAGE_S = 35.0

#: the worker's log line that shows the job has reached each phase
PHASE_LOG_LINES = {
    "preparing": r"event=claimed job={job} ",
    "running": r"event=state job={job} robot=\S+ state=running",
    "self_test": r"event=state job={job} robot=\S+ state=self_test",
    # the first file is up; the others, the self-test and the final state are not
    "uploading": r"event=artifact_uploaded job={job} ",
    # all reported: the robot is idle when the API dies, and must not be blamed
    "ended": r"event=job_done job={job} ",
}
#: whether each phase is tried on the simulated robot (only it has a self-test) or on
#: the kinematic one
PHASE_ON_SIM = {phase: phase == "self_test" for phase in PHASE_LOG_LINES}


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    with RedisServer(tmp_path / "redis") as server:
        yield server


def _outage_cluster(
    tmp_path: Path,
    redis: RedisServer,
    heartbeat_timeout_s: float = SHORT_HEARTBEAT_TIMEOUT_S,
    **options: Any,
) -> contextlib.AbstractContextManager[Cluster]:
    """The two robots, the API in its own process (``cluster.api``); workers started by
    :func:`_start_workers`."""
    return start_cluster(
        tmp_path / "cluster",
        redis.url,
        robots=[SIM_ROBOT, KIN_ROBOT],
        start_workers=False,
        api_process=True,
        heartbeat_timeout_s=heartbeat_timeout_s,
        **options,
    )


def _start_workers(cluster: Cluster, env: dict[str, str] | None = None) -> None:
    cluster.start_worker(SIM_ROBOT, env=env, wait=False)
    cluster.start_worker(KIN_ROBOT, env={**KINEMATIC, **(env or {})}, wait=False)
    for robot in (SIM_ROBOT, KIN_ROBOT):
        cluster.wait_worker_ready(robot)


def _wait_log(cluster: Cluster, robot: str, pattern: str, what: str) -> None:
    found = re.compile(pattern)
    wait_for(lambda: found.search(cluster.worker_log_text(robot)), 240, what, 0.05)


def _kill_api_at(cluster: Cluster, job_id: int, robot: str, phase: str, down_s: float) -> None:
    """SIGKILL the API once the job reaches ``phase``; start it again ``down_s`` later."""
    assert cluster.api is not None
    pattern = PHASE_LOG_LINES[phase].format(job=job_id)
    _wait_log(cluster, robot, pattern, f"job {job_id} in {phase}")
    cluster.api.kill()
    time.sleep(down_s)
    cluster.api.start()


def _kill_api_once_running(cluster: Cluster, robot: str, job_id: int) -> None:
    assert cluster.api is not None
    running = PHASE_LOG_LINES["running"].format(job=job_id)
    _wait_log(cluster, robot, running, f"job {job_id} to run")
    cluster.api.kill()


def _assert_one_attempt_succeeded(cluster: Cluster, job_id: int, robot_name: str) -> None:
    job = cluster.wait_state(job_id, {"succeeded"}, timeout=300)
    assert job["robot"] == robot_name, job
    log = cluster.worker_log_text(robot_name)
    assert len(re.findall(rf"event=claimed job={job_id} ", log)) == 1, "the job ran twice"
    assert job["attempt"] == 1, job
    assert job["results"] is not None, "the results of the attempt that ran were lost"
    assert "final_state_lost" not in log
    transitions = [e for e in cluster.events(job_id) if e.get("kind") == "state"]
    states = [e["data"]["to"] for e in transitions]
    assert "host_error" not in states, states
    names = {a["name"] for a in cluster.artifacts(job_id)}
    assert {"report.json", "results.json"} <= names, names
    robot = cluster.robot(robot_name)
    assert robot["state"] == "idle", robot


def _times_offline(cluster: Cluster) -> int:
    """How often any robot of the cluster was taken offline."""
    with cluster.db.read() as session:
        events = session.scalars(select(RobotEvent).where(RobotEvent.kind == "state")).all()
        return sum(1 for event in events if event.data.get("to") == "offline")


def _phases_on(
    label: str, folder: Path, redis: RedisServer, repo: Path, database_url: str | None
) -> None:
    """Every phase on one database's cluster, its own robots (``*-<label>``) and API."""
    sim, kin = f"sim-outage-{label}", f"kin-outage-{label}"
    with start_cluster(
        folder,
        redis.url,
        robots=[sim, kin],
        start_workers=False,
        api_process=True,
        heartbeat_timeout_s=SHORT_HEARTBEAT_TIMEOUT_S,
        worker_env=SHORT_LIVE_REPORT_PATIENCE,
        database_url=database_url,
    ) as cluster:
        cluster.start_worker(sim, env=SHORT_LIVE_REPORT_PATIENCE, wait=False)
        cluster.start_worker(kin, env={**KINEMATIC, **SHORT_LIVE_REPORT_PATIENCE}, wait=False)
        for robot in (sim, kin):
            cluster.wait_worker_ready(robot)
        for phase, on_sim in PHASE_ON_SIM.items():
            robot = sim if on_sim else kin
            job_id = cluster.submit(f"file://{repo}", episode_length=30, robot=robot)
            _kill_api_at(cluster, job_id, robot, phase, SHORT_OUTAGE_S)
            _assert_one_attempt_succeeded(cluster, job_id, robot)
        assert _times_offline(cluster) == 0, "the robot was blamed for the API's outage"


@pytest.mark.timeout(900)
def test_api_killed_in_every_phase_of_a_job_changes_no_outcome(
    tmp_path: Path, redis: RedisServer, postgres_server: pg.PostgresServer
) -> None:
    """On SQLite and on PostgreSQL side by side: a cluster each (its database, API
    process and robots; one redis-server), each running the phases one after the other
    in a thread of its own. Their outages overlap, which they spend waiting; the checks
    are each cluster's."""
    repo = scripted_push_repo(tmp_path / "repo")
    databases = {"sqlite": None, "postgresql": pg.fresh_database_url(postgres_server)}
    failures: dict[str, BaseException] = {}

    def run(label: str, database_url: str | None) -> None:
        try:
            _phases_on(label, tmp_path / label, redis, repo, database_url)
        except BaseException as error:  # reported below, with the database's name
            failures[label] = error

    threads = [
        threading.Thread(target=run, args=item, name=f"phases-{item[0]}")
        for item in databases.items()
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for label, error in failures.items():
        raise AssertionError(f"on {label}: {error}") from error


@pytest.mark.timeout(600)
def test_api_down_35_s_during_the_uploads_keeps_the_results(
    tmp_path: Path, redis: RedisServer
) -> None:
    """The report's reproduction: kill -9 of the API while the job's files go up, 35 s
    down, with the default heartbeat timeout of 30 s. Before, the reaper took the robot
    as lost: a host error, and the job ran a second time."""
    repo = scripted_push_repo(tmp_path / "repo")
    with _outage_cluster(tmp_path, redis, heartbeat_timeout_s=30.0) as cluster:
        _start_workers(cluster)
        job_id = cluster.submit(f"file://{repo}", episode_length=30, robot=SIM_ROBOT)
        _kill_api_at(cluster, job_id, SIM_ROBOT, "uploading", LONG_OUTAGE_S)
        _assert_one_attempt_succeeded(cluster, job_id, SIM_ROBOT)
        assert _times_offline(cluster) == 0, "the robot was blamed for the API's outage"


@pytest.mark.timeout(600)
def test_worker_restarted_during_the_outage_sends_the_report_it_kept(
    tmp_path: Path, redis: RedisServer
) -> None:
    """The job ends while the API is down; the worker is killed with its files and
    report unsent. Restarted, it finds the report it kept on the robot PC and sends it:
    the job succeeds on its one attempt instead of being handed back as a host error."""
    repo = scripted_push_repo(tmp_path / "repo")
    with _outage_cluster(tmp_path, redis) as cluster:
        assert cluster.api is not None
        _start_workers(cluster)
        job_id = cluster.submit(f"file://{repo}", episode_length=30, robot=SIM_ROBOT)
        _kill_api_once_running(cluster, SIM_ROBOT, job_id)
        _wait_log(
            cluster,
            SIM_ROBOT,
            rf"event=final_report_kept job={job_id} ",
            "the worker to keep the job's end on the robot PC",
        )
        cluster.kill_worker(SIM_ROBOT)
        cluster.start_worker(SIM_ROBOT, wait=False)
        time.sleep(SHORT_OUTAGE_S)
        cluster.api.start()
        _assert_one_attempt_succeeded(cluster, job_id, SIM_ROBOT)
        assert "event=final_report_resumed" in cluster.worker_log_text(SIM_ROBOT)
        leftovers = list(cluster.work_dir(SIM_ROBOT).glob(f"job-{job_id}-*"))
        assert leftovers == [], "the job's folder was left behind"


@pytest.mark.timeout(600)
def test_an_outage_longer_than_the_report_patience_ends_the_job_without_a_restart(
    tmp_path: Path, redis: RedisServer
) -> None:
    """The worker gives up sending the job's end 3 s into the outage and keeps it; it
    is not restarted. Once the API is back, the next heartbeat says the server still
    counts the job as the robot's, and the worker sends the kept end then: the job
    succeeds on its one attempt. Before, it stayed ``running`` until someone restarted
    the worker."""
    repo = scripted_push_repo(tmp_path / "repo")
    patience = {**SHORT_LIVE_REPORT_PATIENCE, "TRIFINGER_WORKER_REPORT_PATIENCE_S": "3"}
    with _outage_cluster(tmp_path, redis, worker_env=patience) as cluster:
        assert cluster.api is not None
        cluster.start_worker(KIN_ROBOT, env={**KINEMATIC, **patience})
        job_id = cluster.submit(f"file://{repo}", episode_length=30, robot=KIN_ROBOT)
        _kill_api_once_running(cluster, KIN_ROBOT, job_id)
        _wait_log(
            cluster,
            KIN_ROBOT,
            rf"event=final_state_lost job={job_id} ",
            "the worker to give up sending the job's end",
        )
        cluster.api.start()
        job = cluster.wait_state(job_id, {"succeeded"}, timeout=120)
        assert (job["attempt"], job["robot"]) == (1, KIN_ROBOT), job
        assert job["results"] is not None
        log = cluster.worker_log_text(KIN_ROBOT)
        assert "event=final_report_resumed" in log
        assert len(re.findall(rf"event=claimed job={job_id} ", log)) == 1, "the job ran twice"
        assert len(re.findall(r"event=registered ", log)) == 1, "the worker registered again"
        assert {"report.json", "results.json"} <= {a["name"] for a in cluster.artifacts(job_id)}
        wait_for(
            lambda: not list(cluster.work_dir(KIN_ROBOT).glob(f"job-{job_id}-*")),
            30,
            "the job's folder to go once the server has the end",
            0.1,
        )

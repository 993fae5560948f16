"""Evaluations whose robot is out of service: the job says what it waits for, the
dispatcher gives up after ``evaluation_robot_wait_s`` (the trial is missing, the job is
cancelled with a message), and the aggregate counts only succeeded trials, saying how
many robots it is over.

The real app on SQLite and PostgreSQL, the real dispatcher (its Celery send recorded),
workers as the internal API sees them (``server_fixtures``).
"""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import server_fixtures as sf
from server_fixtures import API, Cluster, UserHandle, Worker

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.evaluations import missing_trials
from trifinger_cluster.server.models import Job, Robot

#: the evaluation's wait for a robot in these tests (time is moved, not waited for)
WAIT_S = 60.0
SELF_TEST_SUMMARY = "self-test failed: joint 3 did not reach its pose"


def results(success: float) -> dict[str, Any]:
    return {
        "success": {"mean": success, "std": 0.0},
        "transient_success": {"mean": success, "std": 0.0},
        "mean_momentary_success": {"mean": success / 2, "std": 0.0},
        "return": {"mean": -10.0 * success, "std": 0.0},
        "n_episodes": 8,
    }


def evaluate(cluster: Cluster, user: UserHandle, n_robots: int) -> dict[str, Any]:
    response = cluster.client.post(
        f"{API}/evaluations",
        json={"repository": sf.REPOSITORY, "ref": "v1", "task": "push", "n_robots": n_robots},
        headers=user.headers,
    )
    assert response.status_code == 202, response.text
    evaluation: dict[str, Any] = response.json()
    return evaluation


def get_evaluation(cluster: Cluster, user: UserHandle, evaluation_id: int) -> dict[str, Any]:
    response = cluster.client.get(f"{API}/evaluations/{evaluation_id}", headers=user.headers)
    assert response.status_code == 200, response.text
    evaluation: dict[str, Any] = response.json()
    return evaluation


def dispatched(cluster: Cluster) -> dict[str, int]:
    """One dispatcher round: robot name -> the job it was sent."""
    return {a.robot_name: a.job_id for a in cluster.dispatch()}


def host_error_with_failed_self_test(worker: Worker, job_id: int) -> None:
    """What a worker reports when the self-test after a job fails: the robot is
    deactivated (out of service) and the job is a host error, retried on that robot (an
    evaluation's job is pinned to it)."""
    assert worker.claim(job_id).status_code == 200
    assert worker.report(job_id, JobStatus.RUNNING).status_code == 204
    assert worker.self_test(False, SELF_TEST_SUMMARY, job_id=job_id).status_code == 204
    response = worker.report(job_id, JobStatus.HOST_ERROR, message=SELF_TEST_SUMMARY)
    assert response.status_code == 204, response.text


def age_wait(cluster: Cluster, job_id: int, seconds: float) -> None:
    """Move the job's (re)queueing and its robot's last change of state into the past."""
    with cluster.db.write() as session:
        job = session.get(Job, job_id)
        assert job is not None and job.requested_robot_id is not None
        robot = session.get(Robot, job.requested_robot_id)
        assert robot is not None and job.queued_at is not None
        job.queued_at -= timedelta(seconds=seconds)
        robot.state_changed_at -= timedelta(seconds=seconds)


def test_waiting_job_says_why_and_the_trial_goes_missing_after_the_wait(
    make_cluster: sf.ClusterFactory,
) -> None:
    cluster = make_cluster(evaluation_robot_wait_s=WAIT_S)
    alice = cluster.user("alice")
    workers = {w.name: w for w in (cluster.robot("sim-1"), cluster.robot("sim-2"))}
    evaluation = evaluate(cluster, alice, 2)
    sent = dispatched(cluster)
    assert set(sent) == {"sim-1", "sim-2"}
    workers["sim-1"].run_to(sent["sim-1"], results=results(0.75))
    host_error_with_failed_self_test(workers["sim-2"], sent["sim-2"])
    waiting_id = sent["sim-2"]

    # queued at position 1 with no robot, and now it says what it waits for
    job = cluster.get_job(alice, waiting_id)
    assert job["state"] == "queued" and job["robot"] is None
    assert job["requested_robot"] == "sim-2"
    reason = job["waiting_reason"]
    assert reason.startswith(
        f"waiting for sim-2, out of service (deactivated: {SELF_TEST_SUMMARY})"
    )
    assert " since " in reason and f"evaluation e{evaluation['id']} counts this trial" in reason
    current = get_evaluation(cluster, alice, evaluation["id"])
    assert current["state"] == "running"
    assert current["waiting_reason"] == reason
    assert [t["status"] for t in current["trials"]] == ["succeeded", "waiting"]

    # within the wait nothing happens; a job pinned to sim-2 by its user (not an
    # evaluation's) says why it waits too, but is never given up
    pinned = cluster.submit_ok(alice, robot="sim-2")
    assert cluster.get_job(alice, pinned)["waiting_reason"].startswith("waiting for sim-2")
    age_wait(cluster, waiting_id, WAIT_S / 2)
    age_wait(cluster, pinned, 2 * WAIT_S)
    assert cluster.dispatch() == []
    assert cluster.job_row(waiting_id).state is JobStatus.QUEUED

    # past it, a dispatcher of its own (no API involved) gives up on the trial
    age_wait(cluster, waiting_id, WAIT_S)
    sent_by_lone_dispatcher: list[object] = []
    lone_db = Database(cluster.settings.database_url)
    try:
        Dispatcher(lone_db, cluster.settings, sent_by_lone_dispatcher.append).run_once()
    finally:
        lone_db.dispose()
    assert sent_by_lone_dispatcher == []
    ended = cluster.job_row(waiting_id)
    assert ended.state is JobStatus.CANCELLED and ended.robot_wait_expired_at is not None
    assert "sim-2 stayed out of service" in (ended.error or "")
    assert "counts this trial as missing" in (ended.error or "")
    assert cluster.job_row(pinned).state is JobStatus.QUEUED

    finished = get_evaluation(cluster, alice, evaluation["id"])
    assert finished["state"] == "finished" and finished["waiting_reason"] is None
    trials = {t["robot"]: t for t in finished["trials"]}
    assert trials["sim-1"]["status"] == "succeeded"
    assert trials["sim-2"]["status"] == "missing"
    assert trials["sim-2"]["reason"] == ended.error
    assert finished["n_counted"] == 1 and finished["n_trials"] == 8
    assert finished["aggregate"]["success"] == {"mean": 0.75, "std": 0.0}
    # "missing" is a plain query too, for what builds on evaluations
    with cluster.db.read() as session:
        missing = session.scalars(missing_trials(finished["id"])).all()
        assert [j.id for j in missing] == [waiting_id]


def test_a_robot_back_in_service_ends_the_wait(make_cluster: sf.ClusterFactory) -> None:
    cluster = make_cluster(evaluation_robot_wait_s=WAIT_S)
    alice = cluster.user("alice")
    sim1 = cluster.robot("sim-1")
    evaluation = evaluate(cluster, alice, 1)
    (job_id,) = dispatched(cluster).values()
    cluster.age_heartbeat(sim1.id, cluster.settings.heartbeat_timeout_s + 1)
    cluster.dispatch()  # the reaper: sim-1 offline, its dispatched job back in the queue
    assert cluster.get_job(alice, job_id)["waiting_reason"].startswith(
        "waiting for sim-1, out of service (offline: no heartbeat)"
    )
    sim1.heartbeat()
    age_wait(cluster, job_id, 2 * WAIT_S)  # long ago, but the robot is back in service
    assert cluster.get_job(alice, job_id)["waiting_reason"] is None
    assert dispatched(cluster) == {"sim-1": job_id}
    sim1.run_to(job_id, results=results(1.0))
    finished = get_evaluation(cluster, alice, evaluation["id"])
    assert [t["status"] for t in finished["trials"]] == ["succeeded"]


def test_failed_trials_are_shown_but_not_in_the_aggregate(make_cluster: sf.ClusterFactory) -> None:
    cluster = make_cluster()
    alice = cluster.user("alice")
    workers = {w.name: w for w in (cluster.robot(f"sim-{i}") for i in (1, 2, 3))}
    evaluation = evaluate(cluster, alice, 3)
    sent = dispatched(cluster)
    workers["sim-1"].run_to(sent["sim-1"], results=results(1.0))
    # the policy crashed in episode 3: the episodes so far have results, but the trial
    # failed and must not pull the mean down
    workers["sim-2"].run_to(
        sent["sim-2"],
        JobStatus.FAILED,
        message="episode 2: get_action raised KeyError",
        results=results(0.0),
    )
    workers["sim-3"].run_to(sent["sim-3"], results=results(0.5))

    finished = get_evaluation(cluster, alice, evaluation["id"])
    assert finished["state"] == "finished"
    assert [(t["robot"], t["status"]) for t in finished["trials"]] == [
        ("sim-1", "succeeded"),
        ("sim-2", "failed"),
        ("sim-3", "succeeded"),
    ]
    assert finished["trials"][1]["reason"] == "episode 2: get_action raised KeyError"
    assert finished["n_counted"] == 2 and finished["n_trials"] == 16
    assert finished["aggregate"]["success"] == {"mean": 0.75, "std": 0.25}

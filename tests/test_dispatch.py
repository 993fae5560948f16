"""The dispatcher, the reaper and the worker's side of a job, on SQLite and PostgreSQL.

The real :class:`Dispatcher` runs its rounds; its Celery send is a list that records what
would have gone to each robot's queue. Robots are workers talking to the internal API.
"""

from __future__ import annotations

from datetime import timedelta

import server_fixtures as sf
from server_fixtures import API, Cluster, ClusterFactory, UserHandle, Worker

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.dispatch import RESEND_AFTER_S, Assignment
from trifinger_cluster.server.models import Job, RobotState, Role, User, utcnow


def _owners(cluster: Cluster, sent: list[Assignment]) -> list[str]:
    names = []
    for assignment in sent:
        job = cluster.job_row(assignment.job_id)
        with cluster.db.read() as session:
            user = session.get(User, job.user_id)
            assert user is not None
            names.append(user.name)
    return names


def _finish_all(cluster: Cluster, workers: dict[str, Worker], sent: list[Assignment]) -> None:
    for assignment in sent:
        workers[assignment.robot_name].run_to(assignment.job_id)


# -- fair share ------------------------------------------------------------------------


def test_fair_share_alternates_users_on_two_robots(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=10)
    alice, bob = cluster.user("alice"), cluster.user("bob")
    workers = {w.name: w for w in (cluster.robot("r1"), cluster.robot("r2"))}
    alice_jobs = [cluster.submit_ok(alice) for _ in range(6)]
    bob_jobs = [cluster.submit_ok(bob) for _ in range(2)]

    order: list[Assignment] = []
    for _round in range(5):
        sent = cluster.dispatch()
        assert len(sent) <= 2
        order += sent
        _finish_all(cluster, workers, sent)
    assert cluster.dispatch() == []

    assert _owners(cluster, order) == ["alice", "bob", "alice", "bob"] + ["alice"] * 4
    # each user's own jobs go in submission order, each job exactly once
    assert [a.job_id for a in order if a.job_id in alice_jobs] == alice_jobs
    assert [a.job_id for a in order if a.job_id in bob_jobs] == bob_jobs
    assert {a.robot_name for a in order[:2]} == {"r1", "r2"}
    for job_id in alice_jobs + bob_jobs:
        assert cluster.job_row(job_id).state is JobStatus.SUCCEEDED


def test_fair_share_on_one_robot_serves_the_least_recently_served(
    make_cluster: ClusterFactory,
) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=10)
    alice, bob, carol = cluster.user("alice"), cluster.user("bob"), cluster.user("carol")
    worker = cluster.robot("r1")
    for _ in range(4):
        cluster.submit_ok(alice)
    for _ in range(2):
        cluster.submit_ok(bob)
    order: list[Assignment] = []
    for step in range(7):
        if step == 2:
            cluster.submit_ok(carol)  # a newcomer has never been served: next in line
        sent = cluster.dispatch()
        assert len(sent) == 1
        order += sent
        worker.run_to(sent[0].job_id)
    assert _owners(cluster, order) == ["alice", "bob", "carol", "alice", "bob", "alice", "alice"]


def test_queue_position_follows_fair_share(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=10)
    alice, bob = cluster.user("alice"), cluster.user("bob")
    alice_jobs = [cluster.submit_ok(alice) for _ in range(3)]
    bob_job = cluster.submit_ok(bob)
    positions = [cluster.get_job(alice, j)["queue_position"] for j in alice_jobs]
    assert positions == [1, 3, 4]
    assert cluster.get_job(bob, bob_job)["queue_position"] == 2


def test_per_user_running_limit(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=10, max_running_jobs_per_user=1)
    alice, bob = cluster.user("alice"), cluster.user("bob")
    workers = {w.name: w for w in (cluster.robot("r1"), cluster.robot("r2"), cluster.robot("r3"))}
    alice_jobs = [cluster.submit_ok(alice) for _ in range(3)]
    bob_job = cluster.submit_ok(bob)

    first = cluster.dispatch()
    assert sorted(a.job_id for a in first) == sorted([alice_jobs[0], bob_job])
    assert cluster.dispatch() == []  # a robot idles rather than break the limit
    # claimed and running still counts
    for assignment in first:
        assert workers[assignment.robot_name].claim(assignment.job_id).status_code == 200
    assert cluster.dispatch() == []
    alice_on = next(a for a in first if a.job_id == alice_jobs[0])
    workers[alice_on.robot_name].finish(alice_on.job_id)
    assert [a.job_id for a in cluster.dispatch()] == [alice_jobs[1]]


def test_requested_robot_is_respected(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    pinned = cluster.submit_ok(alice, robot="r2")
    assert cluster.dispatch() == [Assignment(pinned, "r2")]
    later = cluster.submit_ok(alice, robot="r2")
    assert cluster.dispatch() == []  # r1 is idle, but the job wants r2
    r2.run_to(pinned)
    assert cluster.dispatch() == [Assignment(later, "r2")]
    assert cluster.robot_row(r1.id).state is RobotState.IDLE
    claimed = r2.claim(later).json()
    assert claimed["id"] == later and claimed["repository"] == sf.REPOSITORY


# -- host errors, the reaper, lost messages -------------------------------------------


def test_host_error_retries_once_elsewhere_then_fails(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    workers = {w.name: w for w in (cluster.robot("r1"), cluster.robot("r2"))}
    job_id = cluster.submit_ok(alice)
    (first,) = cluster.dispatch()
    first_robot = workers[first.robot_name]
    assert first_robot.claim(job_id).status_code == 200
    assert first_robot.report(job_id, "running").status_code == 204
    assert first_robot.report(job_id, "host_error", message="camera lost").status_code == 204

    row = cluster.job_row(job_id)
    assert row.state is JobStatus.QUEUED
    assert row.attempt == 2
    assert row.host_errors == 1
    assert row.excluded_robot_ids == [first_robot.id]
    assert row.robot_id is None
    assert cluster.robot_row(first_robot.id).state is RobotState.IDLE
    transitions = [(e.get("from"), e["to"]) for e in cluster.events(job_id, "state")]
    assert transitions[-2:] == [("running", "host_error"), ("host_error", "queued")]
    assert cluster.get_job(alice, job_id)["attempt"] == 2

    (second,) = cluster.dispatch()
    assert second.job_id == job_id
    assert second.robot_name != first.robot_name  # not on the robot it failed on
    other = workers[second.robot_name]
    claimed = other.claim(job_id).json()
    assert claimed["attempt"] == 2
    assert other.report(job_id, "host_error", message="joint 3 fault").status_code == 204

    row = cluster.job_row(job_id)
    assert row.state is JobStatus.FAILED
    assert row.host_errors == 2
    assert "2 host errors" in (row.error or "") and "joint 3 fault" in (row.error or "")
    assert cluster.dispatch() == []
    assert all(cluster.robot_row(w.id).state is RobotState.IDLE for w in workers.values())


def test_excluded_robot_alone_leaves_the_job_waiting(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.claim(job_id)
    r1.report(job_id, "host_error", message="fault")
    assert cluster.dispatch() == []
    assert cluster.job_row(job_id).state is JobStatus.QUEUED
    r2 = cluster.robot("r2")
    assert cluster.dispatch() == [Assignment(job_id, "r2")]
    assert r2.claim(job_id).status_code == 200


def test_reaper_takes_silent_robots_offline_and_requeues_their_jobs(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    running = cluster.submit_ok(alice, robot="r1")
    cluster.dispatch()
    assert r1.claim(running).status_code == 200
    assert r1.report(running, "running").status_code == 204
    cluster.age_heartbeat(r1.id, cluster.settings.heartbeat_timeout_s - 5)
    cluster.dispatch()
    assert cluster.robot_row(r1.id).state is RobotState.BUSY  # not silent long enough

    cluster.age_heartbeat(r1.id, cluster.settings.heartbeat_timeout_s + 1)
    cluster.dispatch()
    robot = cluster.robot_row(r1.id)
    assert robot.state is RobotState.OFFLINE
    assert robot.state_reason == "no heartbeat"
    assert robot.current_job_id is None
    job = cluster.job_row(running)
    assert job.state is JobStatus.QUEUED
    assert job.attempt == 2 and job.host_errors == 1
    assert "stopped sending heartbeats" in (job.error or "")
    assert [e["to"] for e in cluster.events(running, "state")][-2:] == ["host_error", "queued"]
    assert cluster.robot_row(r2.id).state is RobotState.IDLE

    # a job pinned to r1 (as an evaluation's are: its goals belong to r1) is not moved
    # elsewhere; it waits for r1, and a heartbeat brings r1 back
    assert cluster.job_row(running).excluded_robot_ids == []
    r1.heartbeat()
    assert cluster.robot_row(r1.id).state is RobotState.IDLE
    assert cluster.dispatch() == [Assignment(running, "r1")]
    # the old run, back from a power cut, may still report: the job is a new attempt now
    assert r1.report(running, "succeeded").status_code == 409


def _age_start(cluster: Cluster, job_id: int, seconds: float) -> None:
    with cluster.db.write() as session:
        job = session.get(Job, job_id)
        assert job is not None and job.started_at is not None
        job.started_at = utcnow() - timedelta(seconds=seconds)


def test_a_job_whose_robot_sends_no_end_is_ended_by_the_servers_clock(cluster: Cluster) -> None:
    """The robot heartbeats, but its job's end never comes (lost with the PC's disk, a
    wedged worker): past its wall time and the grace, the server ends it as a host error,
    retries it elsewhere, takes the robot out of service and tells the operators."""
    alice = cluster.user("alice")
    operator = cluster.user("olga", Role.OPERATOR)
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    job_id = cluster.submit_ok(alice)
    (sent,) = cluster.dispatch()
    worker, other = (r1, r2) if sent.robot_name == "r1" else (r2, r1)
    assert worker.claim(job_id).status_code == 200
    assert worker.report(job_id, "running").status_code == 204
    wall_s, grace_s = cluster.job_row(job_id).wall_time_s, cluster.settings.job_end_grace_s
    cluster.age_api(wall_s + 2 * grace_s)
    _age_start(cluster, job_id, wall_s + grace_s - 30)
    worker.heartbeat()
    cluster.dispatch()
    assert cluster.job_row(job_id).state is JobStatus.RUNNING  # still within the grace

    _age_start(cluster, job_id, wall_s + grace_s + 30)
    worker.heartbeat()  # alive: it is the job's end that is missing
    assert [a.job_id for a in cluster.dispatch()] == [job_id]
    job = cluster.job_row(job_id)
    assert (job.state, job.attempt, job.robot_id) == (JobStatus.QUEUED, 2, other.id)
    assert "sent no end of the job within its wall time" in (job.error or "")
    robot = cluster.robot_row(worker.id)
    assert robot.state is RobotState.DEACTIVATED and robot.current_job_id is None
    alerts = cluster.client.get(f"{API}/alerts", headers=operator.headers).json()["data"]
    (overdue,) = [a for a in alerts if a["kind"] == "job_overdue"]
    assert overdue["robot"] == worker.name and overdue["job_id"] == job_id
    assert "takes no new job until an operator resumes it" in overdue["message"]
    # the late end, should it come, is refused: the job is the other robot's now
    assert worker.report(job_id, "succeeded").status_code == 404


def test_no_job_is_ended_for_the_time_no_api_served(cluster: Cluster) -> None:
    """A worker cannot send an end while no API serves: after an outage it has the whole
    grace again."""
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, robot="r1")
    cluster.dispatch()
    assert worker.claim(job_id).status_code == 200
    wall_s, grace_s = cluster.job_row(job_id).wall_time_s, cluster.settings.job_end_grace_s
    _age_start(cluster, job_id, wall_s + 10 * grace_s)
    cluster.age_api(grace_s - 60)  # serving again for less than the grace
    cluster.dispatch()
    assert cluster.job_row(job_id).state is JobStatus.PREPARING
    assert cluster.robot_row(worker.id).state is RobotState.BUSY


def test_reaper_releases_dispatched_jobs_of_a_silent_robot(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    assert cluster.dispatch() == [Assignment(job_id, "r1")]
    cluster.age_heartbeat(r1.id, 3600)
    r2 = cluster.robot("r2")
    assert cluster.dispatch() == [Assignment(job_id, "r2")]
    assert cluster.robot_row(r1.id).state is RobotState.OFFLINE
    assert cluster.job_row(job_id).attempt == 1  # never started: not a host error
    assert r1.claim(job_id).status_code == 409
    assert r2.claim(job_id).status_code == 200


def test_unclaimed_dispatch_is_sent_again(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    assert cluster.dispatch() == [Assignment(job_id, "r1")]
    assert cluster.dispatch() == []  # not yet
    cluster.age_dispatch(job_id, RESEND_AFTER_S - 5)
    assert cluster.dispatch() == []
    cluster.age_dispatch(job_id, RESEND_AFTER_S + 1)
    assert cluster.dispatch() == [Assignment(job_id, "r1")]
    assert cluster.dispatch() == []  # the resend resets the clock
    assert r1.claim(job_id).status_code == 200
    cluster.age_dispatch(job_id, RESEND_AFTER_S + 1)
    assert cluster.dispatch() == []  # claimed jobs are never re-sent


def test_claim_is_idempotent(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    job_id = cluster.submit_ok(alice, robot="r1")
    cluster.dispatch()
    assert r2.claim(job_id).status_code == 409  # not this robot's
    first = r1.claim(job_id)
    assert first.status_code == 200
    assert first.json()["robot_id"] == r1.id
    again = r1.claim(job_id)
    assert again.status_code == 409
    assert "not starting it again" in again.json()["detail"]
    assert [e["to"] for e in cluster.events(job_id, "state")] == ["queued", "preparing"]
    assert r1.claim(999_999).status_code == 409
    assert r1.heartbeat()["job_id"] == job_id


# -- cancellation ----------------------------------------------------------------------


def test_cancel_queued_before_dispatch(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    response = cluster.cancel(alice, job_id)
    assert response.status_code == 200
    assert response.json()["state"] == "cancelled"
    assert response.json()["finished_at"] is not None
    assert cluster.dispatch() == []
    assert cluster.cancel(alice, job_id).status_code == 200  # cancelling twice is fine


def test_cancel_after_dispatch_frees_the_robot(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    assert cluster.dispatch() == [Assignment(job_id, "r1")]
    assert cluster.robot_row(r1.id).state is RobotState.BUSY
    assert cluster.cancel(alice, job_id).json()["state"] == "cancelled"
    robot = cluster.robot_row(r1.id)
    assert robot.state is RobotState.IDLE
    assert robot.current_job_id is None
    # the message already sent to r1's queue arrives: nothing runs
    assert r1.claim(job_id).status_code == 409
    assert cluster.job_row(job_id).state is JobStatus.CANCELLED
    # and r1 takes the next job
    next_job = cluster.submit_ok(alice)
    assert cluster.dispatch() == [Assignment(next_job, "r1")]


def test_cancel_running_goes_through_the_worker(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.claim(job_id)
    r1.report(job_id, "running")
    assert r1.heartbeat() == {
        "robot": "r1",
        "state": "busy",
        "job_id": job_id,
        "cancel_requested": False,
        "next_job_id": None,
        "next_cancel_requested": False,
        "commands": [],
    }
    response = cluster.cancel(alice, job_id)
    assert response.status_code == 200
    assert response.json()["state"] == "running"  # the worker stops it safely
    assert r1.heartbeat()["cancel_requested"] is True
    assert any("cancel requested by alice" in e.get("line", "") for e in cluster.events(job_id))

    assert r1.report(job_id, "cancelled", message="cancelled by the user").status_code == 204
    job = cluster.get_job(alice, job_id)
    assert job["state"] == "cancelled"
    assert job["finished_at"] is not None
    assert r1.heartbeat() == {
        "robot": "r1",
        "state": "idle",
        "job_id": None,
        "cancel_requested": False,
        "next_job_id": None,
        "next_cancel_requested": False,
        "commands": [],
    }
    assert r1.report(job_id, "running").status_code == 409  # no more reports
    assert cluster.cancel(alice, job_id).status_code == 200


def test_cancel_finished_job_is_409(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.run_to(job_id)
    response = cluster.cancel(alice, job_id)
    assert response.status_code == 409
    assert "already succeeded" in response.json()["detail"]


# -- robots out of service -------------------------------------------------------------


def test_draining_deactivated_offline_and_silent_robots_get_no_jobs(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    draining = cluster.robot("draining")
    deactivated = cluster.robot("deactivated")
    offline = cluster.robot("offline")
    silent = cluster.robot("silent")
    cluster.robot("never-seen", online=False)
    cluster.update_robot(draining.id, state=RobotState.DRAINING)
    cluster.update_robot(deactivated.id, state=RobotState.DEACTIVATED)
    cluster.update_robot(offline.id, state=RobotState.OFFLINE)
    # idle, but its heartbeat is stale: not given a job (the reaper takes it offline)
    cluster.age_heartbeat(silent.id, cluster.settings.heartbeat_timeout_s + 1)
    cluster.submit_ok(alice)
    assert cluster.dispatch() == []
    assert cluster.robot_row(silent.id).state is RobotState.OFFLINE
    # heartbeats do not bring a draining or deactivated robot back
    draining.heartbeat()
    deactivated.heartbeat()
    assert cluster.dispatch() == []
    assert cluster.robot_row(draining.id).state is RobotState.DRAINING
    assert cluster.robot_row(deactivated.id).state is RobotState.DEACTIVATED
    fresh = cluster.robot("fresh")
    assert [a.robot_name for a in cluster.dispatch()] == [fresh.name]


def test_failed_self_test_deactivates_the_robot(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    operator = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    assert r1.self_test(True, "all good").status_code == 204
    assert cluster.robot_row(r1.id).state is RobotState.IDLE

    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.claim(job_id)
    r1.report(job_id, "running")
    r1.report(job_id, "self_test")
    failed = r1.self_test(False, "camera 2: no frames", job_id=job_id)
    assert failed.status_code == 204
    r1.report(job_id, "succeeded")  # the user's run itself was fine

    robot = cluster.robot_row(r1.id)
    assert robot.state is RobotState.DEACTIVATED
    assert robot.state_reason == "camera 2: no frames"
    assert robot.state_changed_by == "self-test"
    assert cluster.job_row(job_id).state is JobStatus.SUCCEEDED
    listed = cluster.client.get(f"{API}/robots", headers=operator.headers).json()["data"]
    (entry,) = listed
    assert entry["state"] == "deactivated"
    assert entry["last_self_test"]["passed"] is False
    assert entry["last_self_test"]["job_id"] == job_id

    cluster.submit_ok(alice)
    r1.heartbeat()
    assert cluster.dispatch() == []
    # a robot may only attach a self-test to its own job
    other = cluster.robot("r2")
    assert other.self_test(True, job_id=job_id).status_code == 404


# -- evaluations -----------------------------------------------------------------------


def _evaluate(cluster: Cluster, user: UserHandle, n_robots: int) -> dict[str, object]:
    response = cluster.client.post(
        f"{API}/evaluations",
        json={"repository": sf.REPOSITORY, "ref": "v1", "task": "push", "n_robots": n_robots},
        headers=user.headers,
    )
    assert response.status_code == 202, response.text
    evaluation: dict[str, object] = response.json()
    return evaluation


def test_evaluation_runs_on_distinct_robots_and_aggregates(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    workers = {w.name: w for w in (cluster.robot(f"r{i}") for i in (1, 2, 3))}
    evaluation = _evaluate(cluster, alice, 3)
    jobs = evaluation["jobs"]
    assert isinstance(jobs, list) and len(jobs) == 3
    assert evaluation["state"] == "running"
    assert all(j["evaluation_id"] == evaluation["id"] for j in jobs)

    sent = cluster.dispatch()
    assert sorted(a.robot_name for a in sent) == ["r1", "r2", "r3"]
    assert sorted(a.job_id for a in sent) == sorted(j["id"] for j in jobs)
    success = {"r1": 0.5, "r2": 0.7, "r3": 0.9}
    for assignment in sent:
        mean = success[assignment.robot_name]
        results = {
            "success": {"mean": mean, "std": 0.1},
            "transient_success": {"mean": 1.0, "std": 0.0},
            "mean_momentary_success": {"mean": mean / 2, "std": 0.05},
            "return": {"mean": -10.0 * mean, "std": 1.0},
            "n_episodes": 8,
        }
        workers[assignment.robot_name].run_to(assignment.job_id, results=results)

    response = cluster.client.get(f"{API}/evaluations/{evaluation['id']}", headers=alice.headers)
    assert response.status_code == 200
    body = response.json()
    assert body["state"] == "finished"
    assert body["n_trials"] == 24
    assert {j["robot"] for j in body["jobs"]} == {"r1", "r2", "r3"}
    aggregate = body["aggregate"]
    assert abs(aggregate["success"]["mean"] - 0.7) < 1e-9
    assert abs(aggregate["success"]["std"] - 0.163299316) < 1e-6  # population std of means
    assert aggregate["transient_success"] == {"mean": 1.0, "std": 0.0}
    assert abs(aggregate["return"]["mean"] + 7.0) < 1e-9
    assert abs(aggregate["mean_momentary_success"]["mean"] - 0.35) < 1e-9
    # another researcher does not see it
    other = cluster.client.get(f"{API}/evaluations/{evaluation['id']}", headers=bob.headers)
    assert other.status_code == 404


def test_evaluation_on_more_robots_than_exist_is_422(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    cluster.robot("r2")
    response = cluster.client.post(
        f"{API}/evaluations",
        json={"repository": sf.REPOSITORY, "ref": "v1", "task": "push", "n_robots": 3},
        headers=alice.headers,
    )
    assert response.status_code == 422
    assert "3 robots" in response.json()["detail"] and "has 2" in response.json()["detail"]
    bad = cluster.client.post(
        f"{API}/evaluations",
        json={"repository": "https://gitlab.com/x/y", "ref": "v1", "task": "push", "n_robots": 2},
        headers=alice.headers,
    )
    assert bad.status_code == 422
    assert cluster.client.get(f"{API}/jobs", headers=alice.headers).json()["count"] == 0

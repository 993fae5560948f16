"""Claim ahead, the server's side: a busy robot claims the job it runs next
(``POST /internal/robots/{name}/claim-next``), which becomes its current job when the
current one ends, or goes back to the queue when the robot left service meanwhile (a
failed self-test, a drain, a deactivation, the reaper), and which may end first.

On a real app and database (SQLite and PostgreSQL, see server_fixtures); API calls only,
no episodes."""

from __future__ import annotations

from datetime import timedelta

import pytest
from httpx import Response
from server_fixtures import API, Cluster, UserHandle, Worker
from sqlalchemy import select

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.protocol.robot_api import (
    ExpectedJobs,
    HeartbeatAnswer,
    NextJobClaimed,
)
from trifinger_cluster.server.claim_ahead import claim_next
from trifinger_cluster.server.dispatch import Assignment
from trifinger_cluster.server.models import Job, Robot, RobotEvent, RobotState, Role, utcnow

# -- helpers ---------------------------------------------------------------------------


def _claim_next(robot: Worker, name: str | None = None) -> Response:
    return robot._post(f"/robots/{name or robot.name}/claim-next")


def _claimed_next(robot: Worker) -> NextJobClaimed:
    response = _claim_next(robot)
    assert response.status_code == 200, response.text
    return NextJobClaimed.model_validate(response.json())


def _next_id(robot: Worker) -> int:
    """The job ``robot`` claims ahead (there must be one)."""
    answer = _claimed_next(robot)
    assert answer.job is not None, answer.reason
    return answer.job.id


def _heartbeat(robot: Worker) -> HeartbeatAnswer:
    return HeartbeatAnswer.model_validate(robot.heartbeat())


def _expected(cluster: Cluster, robot: Worker) -> list[int]:
    response = cluster.client.get(
        f"{API}/internal/robots/{robot.name}/next", headers=robot.headers, params={"limit": 3}
    )
    assert response.status_code == 200, response.text
    return [job.id for job in ExpectedJobs.model_validate(response.json()).jobs]


def _start(cluster: Cluster, robot: Worker, user: UserHandle, pin: bool = True) -> int:
    """A job of ``user`` running on ``robot`` (pinned there unless ``pin`` is False, then
    ``robot`` must be the only idle one)."""
    job_id = cluster.submit_ok(user, **({"robot": robot.name} if pin else {}))
    assert cluster.dispatch() == [Assignment(job_id, robot.name)]
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, "running").status_code == 204
    return job_id


def _operator_action(cluster: Cluster, robot: Worker, action: str) -> None:
    olga = cluster.user("olga", Role.OPERATOR)
    response = cluster.client.post(f"{API}/robots/{robot.name}/{action}", headers=olga.headers)
    assert response.status_code == 200, response.text


def _take_out_of_service(cluster: Cluster, robot: Worker, current: int, how: str) -> None:
    if how == "self_test":
        # a failed self-test deactivates the robot (robots.record_self_test)
        assert robot.self_test(False, "reach_pose_0: 0.5", job_id=current).status_code == 204
    else:
        _operator_action(cluster, robot, how)


def _assert_handed_back(cluster: Cluster, job_id: int) -> None:
    """Back in the queue as if never claimed: the same attempt (it has not run), no host
    error, for any robot."""
    job = cluster.job_row(job_id)
    assert job.state is JobStatus.QUEUED
    assert job.attempt == 1
    assert job.robot_id is None and job.dispatched_at is None
    assert job.host_errors == 0
    assert job.excluded_robot_ids == []
    last = cluster.events(job_id, "state")[-1]
    assert (last["from"], last["to"]) == ("preparing", "queued")
    assert "handed back" in last["reason"]


def _robot(cluster: Cluster, robot: Worker) -> tuple[RobotState, int | None, int | None]:
    row = cluster.robot_row(robot.id)
    return row.state, row.current_job_id, row.next_job_id


# -- claiming --------------------------------------------------------------------------


def test_a_busy_robot_claims_its_next_job_once(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = cluster.submit_ok(alice)

    answer = _claimed_next(r1)
    assert answer.job is not None and answer.reason == "claimed"
    assert answer.job.id == following
    assert answer.job.attempt == 1 and answer.job.robot_id == r1.id
    job = cluster.job_row(following)
    assert job.state is JobStatus.PREPARING and job.robot_id == r1.id
    assert job.dispatched_at is not None
    state_events = cluster.events(following, "state")
    assert state_events[-1] == {
        "from": "queued",
        "to": "preparing",
        "robot": "r1",
        "claimed_ahead": True,
    }
    assert _robot(cluster, r1) == (RobotState.BUSY, current, following)
    beat = _heartbeat(r1)
    assert (beat.job_id, beat.next_job_id) == (current, following)
    assert not beat.cancel_requested and not beat.next_cancel_requested
    assert cluster.get_job(alice, following)["robot"] == "r1"
    # claimed: a robot coming online is not given it, nor can claim it
    r2 = cluster.robot("r2")
    assert cluster.dispatch() == []
    assert r2.claim(following).status_code == 409
    assert r1.claim(following).status_code == 409  # not started a second time either

    # asking again (a lost answer) returns the same job, and claims nothing more
    another = cluster.submit_ok(alice)
    again = _claimed_next(r1)
    assert again.job is not None and again.job.id == following
    assert again.reason == "claimed before"
    assert cluster.events(following, "state") == state_events
    assert cluster.job_row(another).state is JobStatus.QUEUED
    with cluster.db.read() as session:
        robot_events = session.scalars(
            select(RobotEvent.data).where(
                RobotEvent.robot_id == r1.id, RobotEvent.kind == "claimed_ahead"
            )
        ).all()
    assert robot_events == [{"job": following, "after": current}]


def test_an_idle_robot_claims_nothing_and_only_its_own_name(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    _start(cluster, r1, alice)
    queued = cluster.submit_ok(alice, robot="r1")
    idle = _claimed_next(r2)
    assert idle.job is None
    assert "idle" in idle.reason
    # r2 may not claim r1's next job with its own token
    assert _claim_next(r2, name="r1").status_code == 403
    assert cluster.client.post(f"{API}/internal/robots/r1/claim-next").status_code == 401
    assert cluster.job_row(queued).state is JobStatus.QUEUED
    assert _robot(cluster, r1)[2] is None
    assert _robot(cluster, r2) == (RobotState.IDLE, None, None)


def test_nothing_queued_nothing_claimed(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    _start(cluster, r1, alice)
    answer = _claimed_next(r1)
    assert answer.job is None and answer.reason.startswith("no queued job")
    assert _robot(cluster, r1)[2] is None


def test_the_claimed_job_follows_fair_share(cluster: Cluster) -> None:
    alice, bob = cluster.user("alice"), cluster.user("bob")
    r1 = cluster.robot("r1")
    _start(cluster, r1, alice)
    alices = cluster.submit_ok(alice)
    bobs = cluster.submit_ok(bob)  # submitted later, but bob was never served
    expected = _expected(cluster, r1)
    assert expected[:2] == [bobs, alices]
    assert _next_id(r1) == expected[0]
    assert _expected(cluster, r1) == [alices]  # claimed: no longer queued


# -- what is left to an idle robot -----------------------------------------------------


def test_a_job_an_idle_robot_may_run_is_left_to_it(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    _start(cluster, r1, alice)
    free = cluster.submit_ok(alice)
    answer = _claimed_next(r1)
    assert answer.job is None, answer
    assert cluster.job_row(free).state is JobStatus.QUEUED
    assert cluster.dispatch() == [Assignment(free, "r2")]
    assert r2.claim(free).status_code == 200


def test_a_job_pinned_to_the_busy_robot_is_claimed_ahead(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    _start(cluster, r1, alice)
    pinned = cluster.submit_ok(alice, robot="r1")
    assert _next_id(r1) == pinned
    assert cluster.dispatch() == []
    assert _robot(cluster, r2) == (RobotState.IDLE, None, None)


def test_a_job_excluded_from_the_idle_robot_is_claimed_ahead(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    _start(cluster, r1, alice)
    # r1 is busy: the job goes to r2, which has a host error with it: r2 is excluded
    excluded = _start(cluster, r2, alice, pin=False)
    assert r2.report(excluded, "host_error", message="camera lost").status_code == 204
    assert cluster.job_row(excluded).excluded_robot_ids == [r2.id]
    assert _robot(cluster, r2) == (RobotState.IDLE, None, None)
    assert _next_id(r1) == excluded
    job = cluster.job_row(excluded)
    assert job.state is JobStatus.PREPARING and job.robot_id == r1.id and job.attempt == 2


def test_a_job_for_a_silent_idle_robot_is_claimed_ahead(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    _start(cluster, r1, alice)
    # r2 is idle but not heard from within the timeout: the dispatcher would not use it
    silent_s = cluster.settings.heartbeat_timeout_s + 1
    cluster.update_robot(r2.id, last_heartbeat_at=utcnow() - timedelta(seconds=silent_s))
    free = cluster.submit_ok(alice)
    assert _next_id(r1) == free


# -- the current job ends --------------------------------------------------------------


def test_the_next_job_becomes_current_when_the_current_one_ends(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    r1.finish(current, JobStatus.SUCCEEDED)

    assert cluster.job_row(current).state is JobStatus.SUCCEEDED
    assert _robot(cluster, r1) == (RobotState.BUSY, following, None)
    beat = _heartbeat(r1)
    assert (beat.state, beat.job_id, beat.next_job_id) == ("busy", following, None)
    assert cluster.job_row(following).state is JobStatus.PREPARING
    waiting = cluster.submit_ok(alice)
    assert cluster.dispatch() == []  # r1 is busy with it

    # the promoted job claims its own follower in turn
    assert _next_id(r1) == waiting
    assert _robot(cluster, r1) == (RobotState.BUSY, following, waiting)

    r1.finish(following, JobStatus.SUCCEEDED)
    assert cluster.job_row(following).state is JobStatus.SUCCEEDED
    assert _robot(cluster, r1) == (RobotState.BUSY, waiting, None)
    r1.finish(waiting, JobStatus.SUCCEEDED)
    assert _robot(cluster, r1) == (RobotState.IDLE, None, None)
    assert cluster.dispatch() == []


def _next_id_after_submit(cluster: Cluster, robot: Worker, user: UserHandle) -> int:
    """A job of ``user``, claimed ahead by ``robot`` (the only robot: none is idle)."""
    following = cluster.submit_ok(user)
    assert _next_id(robot) == following
    return following


def test_a_host_error_of_the_current_job_promotes_the_next(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    assert r1.report(current, "host_error", message="joint 3 fault").status_code == 204
    retried = cluster.job_row(current)
    assert retried.state is JobStatus.QUEUED and retried.host_errors == 1
    assert _robot(cluster, r1) == (RobotState.BUSY, following, None)
    assert cluster.job_row(following).state is JobStatus.PREPARING
    assert _heartbeat(r1).job_id == following


def test_a_host_error_of_the_next_job_leaves_the_current_one(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    assert r1.report(following, "host_error", message="sandbox lost").status_code == 204
    retried = cluster.job_row(following)
    assert retried.state is JobStatus.QUEUED and retried.robot_id is None
    assert (retried.attempt, retried.host_errors, retried.excluded_robot_ids) == (2, 1, [r1.id])
    assert _robot(cluster, r1) == (RobotState.BUSY, current, None)
    assert cluster.job_row(current).state is JobStatus.RUNNING
    r1.finish(current, JobStatus.SUCCEEDED)
    assert _robot(cluster, r1) == (RobotState.IDLE, None, None)


@pytest.mark.parametrize("how", ["drain", "deactivate"])
def test_a_robot_out_of_service_claims_nothing(cluster: Cluster, how: str) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    _operator_action(cluster, r1, how)
    queued = cluster.submit_ok(alice, robot="r1")
    answer = _claimed_next(r1)
    assert answer.job is None and "without a job to follow" in answer.reason
    assert cluster.job_row(queued).state is JobStatus.QUEUED
    assert _robot(cluster, r1)[1:] == (current, None)


@pytest.mark.parametrize("how", ["self_test", "drain", "deactivate"])
def test_out_of_service_at_the_current_jobs_end_hands_the_next_back(
    cluster: Cluster, how: str
) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    _take_out_of_service(cluster, r1, current, how)
    assert cluster.job_row(following).state is JobStatus.PREPARING  # waits for the end
    r1.finish(current, JobStatus.SUCCEEDED)

    _assert_handed_back(cluster, following)
    out = RobotState.DRAINING if how == "drain" else RobotState.DEACTIVATED
    assert _robot(cluster, r1) == (out, None, None)
    assert _heartbeat(r1).next_job_id is None
    # what the worker might still send of it is refused: the job is not the robot's
    assert r1.report(following, "running").status_code == 404
    assert r1.upload(following, "log.txt", b"from r1", attempt=1).status_code == 404
    assert cluster.job_row(following).state is JobStatus.QUEUED
    # another robot runs it; r1's uploads stay refused
    r2 = cluster.robot("r2")
    assert cluster.dispatch() == [Assignment(following, "r2")]
    assert r2.claim(following).json()["attempt"] == 1
    assert r1.upload(following, "log.txt", b"from r1", attempt=1).status_code == 404
    assert r2.upload(following, "log.txt", b"from r2", attempt=1).status_code == 200


def _handed_back_job(cluster: Cluster, user: UserHandle) -> tuple[Worker, int]:
    """r1 claimed a job ahead, was drained, and its current job ended: the job is back."""
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, user)
    following = _next_id_after_submit(cluster, r1, user)
    _operator_action(cluster, r1, "drain")
    r1.finish(current, JobStatus.SUCCEEDED)
    return r1, following


def test_a_hand_back_leaves_no_attempt_in_the_jobs_history(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    _, following = _handed_back_job(cluster, alice)
    public = cluster.get_job(alice, following)
    assert public["state"] == "queued" and public["attempt"] == 1
    assert public["attempts"] == [
        {
            "attempt": 1,
            "robot": None,
            "state": "queued",
            "error": None,
            "started_at": None,
            "ended_at": None,
        }
    ]
    r2 = cluster.robot("r2")
    assert cluster.dispatch() == [Assignment(following, "r2")]
    r2.run_to(following)
    (attempt,) = cluster.get_job(alice, following)["attempts"]
    assert (attempt["attempt"], attempt["robot"], attempt["state"]) == (1, "r2", "succeeded")


def test_a_handed_back_job_shows_no_start(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    _, following = _handed_back_job(cluster, alice)
    assert cluster.get_job(alice, following)["started_at"] is None


# -- the next job ends first, or is cancelled ------------------------------------------


@pytest.mark.parametrize("end", [JobStatus.FAILED, JobStatus.CANCELLED])
def test_the_next_job_ending_first_leaves_the_current_one(cluster: Cluster, end: JobStatus) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    if end is JobStatus.CANCELLED:
        assert cluster.cancel(alice, following).status_code == 200
    assert r1.report(following, end, message="build failed").status_code == 204

    assert cluster.job_row(following).state is end
    assert _robot(cluster, r1) == (RobotState.BUSY, current, None)
    beat = _heartbeat(r1)
    assert (beat.job_id, beat.next_job_id) == (current, None)
    assert cluster.job_row(current).state is JobStatus.RUNNING
    r1.finish(current, JobStatus.SUCCEEDED)
    assert _robot(cluster, r1) == (RobotState.IDLE, None, None)
    assert cluster.job_row(following).state is end


def test_a_cancelled_next_job_is_not_handed_back(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    assert cluster.cancel(alice, following).status_code == 200
    beat = _heartbeat(r1)
    assert beat.next_job_id == following and beat.next_cancel_requested
    assert not beat.cancel_requested  # the current job goes on
    _operator_action(cluster, r1, "drain")
    r1.finish(current, JobStatus.SUCCEEDED)

    job = cluster.job_row(following)
    assert job.state is JobStatus.CANCELLED and job.attempt == 1
    assert _robot(cluster, r1) == (RobotState.DRAINING, None, None)


def test_a_cancelled_next_job_in_service_is_the_current_ones_cancel(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    following = _next_id_after_submit(cluster, r1, alice)
    assert cluster.cancel(alice, following).status_code == 200
    r1.finish(current, JobStatus.SUCCEEDED)
    # the robot's current job now, cancelled: the worker stops it as any other
    beat = _heartbeat(r1)
    assert (beat.job_id, beat.cancel_requested, beat.next_job_id) == (following, True, None)
    assert r1.report(following, "cancelled").status_code == 204
    assert _robot(cluster, r1) == (RobotState.IDLE, None, None)


# -- the reaper ------------------------------------------------------------------------


def test_a_silent_robots_current_job_is_a_host_error_its_next_handed_back(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice, pin=False)
    following = cluster.submit_ok(alice)
    assert _next_id(r1) == following
    cluster.age_heartbeat(r1.id, cluster.settings.heartbeat_timeout_s + 1)
    assert cluster.dispatch() == []

    assert _robot(cluster, r1) == (RobotState.OFFLINE, None, None)
    lost = cluster.job_row(current)
    assert lost.state is JobStatus.QUEUED
    assert (lost.attempt, lost.host_errors, lost.excluded_robot_ids) == (2, 1, [r1.id])
    _assert_handed_back(cluster, following)
    # back online, r1 may run the handed-back job (not the one it lost)
    assert _heartbeat(r1).state == "idle"
    assert cluster.dispatch() == [Assignment(following, "r1")]


# -- two claims at once ----------------------------------------------------------------


def test_two_claims_at_once_claim_one_job(cluster: Cluster) -> None:
    """A retry while the first claim waits for the round lock (its answer is late)."""
    if cluster.db.engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock (BEGIN IMMEDIATE) serialises the two sessions")
    alice, bob = cluster.user("alice"), cluster.user("bob")
    r1 = cluster.robot("r1")
    _start(cluster, r1, alice)
    first_job = cluster.submit_ok(alice, robot="r1")
    second_job = cluster.submit_ok(bob, robot="r1")
    with cluster.db.write() as first, cluster.db.write() as second:
        robot_first = first.get(Robot, r1.id)
        robot_second = second.get(Robot, r1.id)
        assert robot_first is not None and robot_second is not None
        claimed_first, _ = claim_next(first, cluster.settings, robot_first)
        first.commit()
        claimed_second, _ = claim_next(second, cluster.settings, robot_second)
        assert claimed_first is not None and claimed_second is not None
        ids = (claimed_first.id, claimed_second.id)
    assert ids[0] == ids[1]
    states = {cluster.job_row(j).state for j in (first_job, second_job)}
    assert states == {JobStatus.PREPARING, JobStatus.QUEUED}
    assert _robot(cluster, r1)[2] == ids[0]


def test_a_claim_racing_the_current_jobs_end_claims_nothing(cluster: Cluster) -> None:
    """The claim read the robot and its current job, then waited for the round lock
    (a dispatch round held it) while the current job's end was reported: the robot is
    idle by then, and a job it may run is left to the dispatcher."""
    if cluster.db.engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock (BEGIN IMMEDIATE) serialises the claim and the end")
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    current = _start(cluster, r1, alice)
    queued = cluster.submit_ok(alice, robot="r1")
    with cluster.db.write() as session:
        robot = session.get(Robot, r1.id)
        assert robot is not None and session.get(Job, current) is not None
        r1.finish(current, JobStatus.SUCCEEDED)  # its own request, committed
        claimed, _ = claim_next(session, cluster.settings, robot)
    assert claimed is None
    assert _robot(cluster, r1) == (RobotState.IDLE, None, None)
    assert cluster.job_row(queued).state is JobStatus.QUEUED

"""The robot lifecycle: the transition table, drain, deactivate, resume only after a
passing self-test, operator commands in heartbeat answers, self-test history.

On a real app and database (SQLite and PostgreSQL, see server_fixtures)."""

from __future__ import annotations

from typing import Any

import pytest
from server_fixtures import API, Cluster, UserHandle, Worker
from sqlalchemy import select

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import Robot, RobotEvent, RobotState, Role
from trifinger_cluster.server.robot_states import (
    ALLOWED_TRANSITIONS,
    IllegalRobotTransition,
    can_transition,
    set_state,
)

IDLE, BUSY, DRAIN, DEACT, OFF = (
    RobotState.IDLE,
    RobotState.BUSY,
    RobotState.DRAINING,
    RobotState.DEACTIVATED,
    RobotState.OFFLINE,
)
#: the specification, written out again: (from, to) -> allowed
ALLOWED = {
    (OFF, IDLE), (OFF, BUSY), (OFF, DRAIN), (OFF, DEACT),
    (IDLE, BUSY), (IDLE, DRAIN), (IDLE, DEACT), (IDLE, OFF),
    (BUSY, IDLE), (BUSY, DRAIN), (BUSY, DEACT), (BUSY, OFF),
    (DRAIN, IDLE), (DRAIN, BUSY), (DRAIN, DEACT), (DRAIN, OFF),
    (DEACT, IDLE), (DEACT, BUSY), (DEACT, DEACT),
}  # fmt: skip
PAIRS = [(a, b) for a in RobotState for b in RobotState]


def test_every_state_has_an_entry() -> None:
    assert set(ALLOWED_TRANSITIONS) == set(RobotState)


@pytest.mark.parametrize(("current", "target"), PAIRS, ids=[f"{a}->{b}" for a, b in PAIRS])
def test_transition_table(current: RobotState, target: RobotState) -> None:
    assert can_transition(current, target) is ((current, target) in ALLOWED)
    robot = Robot(name="r", state=current)
    if (current, target) in ALLOWED:
        set_state(robot, target, reason="why", by="test")
        assert robot.state is target
        assert robot.state_reason == "why"
        assert robot.state_changed_by == "test"
    else:
        with pytest.raises(IllegalRobotTransition, match=f"{current.value} -> {target.value}"):
            set_state(robot, target, reason="why", by="test")
        assert robot.state is current


def test_the_writer_records_an_event(cluster: Cluster) -> None:
    worker = cluster.robot("r1")  # offline -> idle by its first heartbeat
    with cluster.db.write() as session:
        robot = session.get(Robot, worker.id)
        assert robot is not None
        set_state(robot, RobotState.DEACTIVATED, reason="camera loose", by="operator:olga")
    with cluster.db.read() as session:
        events = session.scalars(
            select(RobotEvent).where(RobotEvent.robot_id == worker.id).order_by(RobotEvent.id)
        ).all()
        assert [(e.data["from"], e.data["to"], e.by) for e in events] == [
            ("offline", "idle", "worker"),
            ("idle", "deactivated", "operator:olga"),
        ]
        assert events[-1].reason == "camera loose"


# -- over the operator API ---------------------------------------------------------------------


def _post(cluster: Cluster, user: UserHandle, path: str, **kwargs: Any) -> Any:
    return cluster.client.post(f"{API}{path}", headers=user.headers, **kwargs)


def _get(cluster: Cluster, user: UserHandle, path: str, **kwargs: Any) -> Any:
    return cluster.client.get(f"{API}{path}", headers=user.headers, **kwargs)


def _checks(passed: bool, reach_error: float) -> list[dict[str, Any]]:
    return [
        {"name": "robot_driver", "passed": True, "value": 0.0, "threshold": 0.0, "bound": "max"},
        {
            "name": "reach_pose_0",
            "passed": passed,
            "value": reach_error,
            "threshold": 0.2,
            "bound": "max",
            "detail": "per-joint error [...] rad",
        },
    ]


def _report_self_test(worker: Worker, passed: bool, reach_error: float, **params: int) -> None:
    response = worker._post(
        "/robots/self-test",
        params=params,
        json={
            "passed": passed,
            "summary": "self-test passed" if passed else f"reach_pose_0: {reach_error}",
            "checks": _checks(passed, reach_error),
        },
    )
    assert response.status_code == 204, response.text


def test_researchers_get_403(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    for method, path in [
        ("GET", "/operators/robots"),
        ("POST", "/robots/r1/drain"),
        ("POST", "/robots/r1/resume"),
        ("POST", "/robots/r1/deactivate"),
        ("POST", "/robots/r1/selftest"),
        ("POST", "/robots/r1/inject-fault"),
        ("GET", "/robots/r1/self-tests"),
        ("GET", "/alerts"),
        ("POST", "/alerts/1/ack"),
    ]:
        kwargs = {"json": {"clear": True}} if path.endswith("inject-fault") else {}
        response = cluster.client.request(method, f"{API}{path}", headers=alice.headers, **kwargs)
        assert response.status_code == 403, (method, path, response.text)
    assert cluster.client.get(f"{API}/operators/robots").status_code == 401


def test_drain_finishes_the_current_job_and_takes_no_new_one(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    first = cluster.submit_ok(alice)
    assert [a.job_id for a in cluster.dispatch()] == [first]
    assert r1.claim(first).status_code == 200
    assert r1.report(first, "running").status_code == 204
    done = _post(cluster, olga, "/robots/r1/drain", json={"reason": "new cable"})
    assert done.status_code == 200, done.text
    assert done.json()["state"] == "draining"
    second = cluster.submit_ok(alice)
    assert cluster.dispatch() == []
    # the running job goes on to the end
    r1.finish(first, JobStatus.SUCCEEDED)
    assert cluster.job_row(first).state is JobStatus.SUCCEEDED
    robot = cluster.robot_row(r1.id)
    assert robot.state is RobotState.DRAINING
    assert robot.current_job_id is None
    assert robot.state_reason == "new cable"
    assert robot.state_changed_by == "operator:olga"
    r1.heartbeat()
    assert cluster.dispatch() == []
    assert cluster.job_row(second).state is JobStatus.QUEUED
    # resume: at once for a drained robot
    resumed = _post(cluster, olga, "/robots/r1/resume").json()
    assert resumed["state"] == "idle" and resumed["command_id"] is None
    assert [a.job_id for a in cluster.dispatch()] == [second]


def test_drain_gives_back_a_dispatched_unclaimed_job(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    assert _post(cluster, olga, "/robots/r1/drain").status_code == 200
    assert r1.claim(job_id).status_code == 409
    r2 = cluster.robot("r2")
    assert [a.robot_name for a in cluster.dispatch()] == [r2.name]


def test_resume_of_a_deactivated_robot_needs_a_passing_self_test(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    done = _post(cluster, olga, "/robots/r1/deactivate", json={"reason": "finger 2 rattles"})
    assert done.json()["state"] == "deactivated"
    robot = cluster.robot_row(r1.id)
    assert (robot.state_reason, robot.state_changed_by) == ("finger 2 rattles", "operator:olga")
    job_id = cluster.submit_ok(alice)
    assert cluster.dispatch() == []

    resumed = _post(cluster, olga, "/robots/r1/resume").json()
    assert resumed["state"] == "deactivated"
    command_id = resumed["command_id"]
    assert command_id is not None
    # the worker gets the self-test in its heartbeat answers until it reports it
    for _ in range(2):
        commands = r1.heartbeat()["commands"]
        assert [(c["id"], c["kind"]) for c in commands] == [(command_id, "selftest")]
        assert commands[0]["robot_id"] == r1.id
    _report_self_test(r1, False, 0.81, command_id=command_id)
    assert r1.heartbeat()["commands"] == []
    robot = cluster.robot_row(r1.id)
    assert robot.state is RobotState.DEACTIVATED
    assert robot.state_reason == "reach_pose_0: 0.81"  # the new values
    assert cluster.dispatch() == []

    second = _post(cluster, olga, "/robots/r1/resume").json()["command_id"]
    assert second != command_id
    # a passing self-test that was not asked for by a resume does not reactivate
    _report_self_test(r1, True, 0.01)
    assert cluster.robot_row(r1.id).state is RobotState.DEACTIVATED
    _report_self_test(r1, True, 0.02, command_id=second)
    robot = cluster.robot_row(r1.id)
    assert robot.state is RobotState.IDLE
    assert robot.state_changed_by == "operator:olga"
    assert [a.job_id for a in cluster.dispatch()] == [job_id]

    commands = _get(cluster, olga, "/robots/r1/commands").json()["data"]
    assert [(c["id"], c["result"]["passed"]) for c in commands] == [
        (second, True),
        (command_id, False),
    ]
    # every self-test is kept with its values, newest first
    history = _get(cluster, olga, "/robots/r1/self-tests").json()
    assert history["count"] == 3
    assert [r["checks"][1]["value"] for r in history["data"]] == [0.02, 0.01, 0.81]
    assert history["data"][2]["checks"][1]["threshold"] == 0.2
    # a robot cannot report for another robot's command
    r2 = cluster.robot("r2")
    refused = r2._post(
        "/robots/self-test",
        params={"command_id": second},
        json={"passed": True, "summary": "x", "checks": []},
    )
    assert refused.status_code == 404


def test_inject_fault_is_for_sim_robots_only(cluster: Cluster) -> None:
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    cluster.robot("real-1")
    with cluster.db.write() as session:
        real = session.scalar(select(Robot).where(Robot.name == "real-1"))
        assert real is not None
        real.backend = "real"
    refused = _post(cluster, olga, "/robots/real-1/inject-fault", json={"fault": "stuck_joint:4"})
    assert refused.status_code == 409
    assert "only into simulated robots" in refused.json()["detail"]
    bad = _post(cluster, olga, "/robots/r1/inject-fault", json={"fault": "stuck_joint:42"})
    assert bad.status_code == 422
    assert _post(cluster, olga, "/robots/nope/drain").status_code == 404

    injected = _post(cluster, olga, "/robots/r1/inject-fault", json={"fault": "stuck_joint:4"})
    assert injected.status_code == 200, injected.text
    cleared = _post(cluster, olga, "/robots/r1/inject-fault", json={"clear": True}).json()
    commands = r1.heartbeat()["commands"]
    assert [(c["kind"], c.get("fault")) for c in commands] == [
        ("inject_fault", "stuck_joint:4"),
        ("clear_faults", None),
    ]
    for command in commands:
        ack = r1._post(f"/robots/commands/{command['id']}/ack", json={"result": {"ok": True}})
        assert ack.status_code == 204
    assert r1.heartbeat()["commands"] == []
    assert cleared["command_id"] == commands[1]["id"]


def test_fleet_view(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    cluster.robot("r2", online=False)
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.claim(job_id)
    r1.progress(job_id, 1, 5, 10)
    fleet = {r["name"]: r for r in _get(cluster, olga, "/operators/robots").json()["data"]}
    assert fleet["r1"]["state"] == "busy"
    assert fleet["r1"]["current_job"]["id"] == job_id
    assert fleet["r1"]["current_job"]["step"] == 5
    assert fleet["r2"]["state"] == "offline"
    assert fleet["r2"]["current_job"] is None

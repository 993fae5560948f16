"""Operator routes: the fleet, robot actions, robot history, alerts. Operators and
admins only (403 for researchers). Thin: what changes a robot is in ``robots.py`` and
``alerts.py``, what reads the fleet in ``fleet.py``; every answer is a class of
``policy_interface.protocol.operator_api`` (the table of routes is there).
"""

from __future__ import annotations

from fastapi import APIRouter, Query

from trifinger_cluster.policy_interface.protocol.operator_api import (
    AlertPublic,
    AlertsPublic,
    CommandsPublic,
    CurrentJob,
    FaultRequest,
    FleetPublic,
    FleetRobot,
    RobotAction,
    RobotActionDone,
    RobotEventsPublic,
    SelfTestsPublic,
)

from .. import alerts as alert_service
from .. import fleet
from .. import robots as robot_service
from ..errors import refusals
from ..models import Job, Robot, RobotCommand, User
from .deps import OperatorUser, SessionDep, WriteSessionDep
from .inputs import Id, StrictJSONRoute

router = APIRouter(tags=["operators"], route_class=StrictJSONRoute, responses=refusals(401, 403))


def _by(user: User) -> str:
    return f"operator:{user.name}"


def _done(robot: Robot, command: RobotCommand | None, message: str) -> RobotActionDone:
    return RobotActionDone(
        robot=robot.name,
        state=robot.state.value,
        command_id=None if command is None else command.id,
        message=message,
    )


# -- the fleet -----------------------------------------------------------------------------


def _current_job(job: Job) -> CurrentJob:
    return CurrentJob(
        id=job.id,
        state=job.state.value,
        user=job.user.name,
        episode=job.progress_episode,
        n_episodes=job.n_episodes,
        step=job.progress_step,
        episode_length=job.progress_episode_length,
    )


def _fleet_robot(row: fleet.FleetRow) -> FleetRobot:
    robot, last = row.robot, row.last_self_test
    return FleetRobot(
        name=robot.name,
        backend=robot.backend,
        state=robot.state.value,
        state_reason=robot.state_reason,
        state_changed_at=robot.state_changed_at,
        state_changed_by=robot.state_changed_by,
        last_heartbeat_at=robot.last_heartbeat_at,
        current_job=None if row.current_job is None else _current_job(row.current_job),
        last_self_test=None if last is None else fleet.self_test_public(last),
        pending_commands=[fleet.command_public(c) for c in row.pending_commands],
        open_alerts=row.open_alerts,
    )


@router.get("/operators/robots", response_model=FleetPublic, operation_id="list_fleet")
def list_fleet(session: SessionDep, _user: OperatorUser) -> FleetPublic:
    rows = fleet.load_fleet(session, pending_commands=True, open_alerts=True)
    data = [_fleet_robot(row) for row in rows]
    return FleetPublic(data=data, count=len(data))


# -- actions -------------------------------------------------------------------------------


@router.post(
    "/robots/{name}/drain",
    response_model=RobotActionDone,
    operation_id="drain_robot",
    responses=refusals(404, 409, 413, 422),
)
def drain(
    name: str, session: WriteSessionDep, user: OperatorUser, body: RobotAction | None = None
) -> RobotActionDone:
    robot = robot_service.by_name(session, name)
    robot_service.drain(session, robot, _by(user), None if body is None else body.reason)
    return _done(robot, None, "finishes its current job, takes no new one")


@router.post(
    "/robots/{name}/resume",
    response_model=RobotActionDone,
    operation_id="resume_robot",
    responses=refusals(404, 409, 422),
)
def resume(name: str, session: WriteSessionDep, user: OperatorUser) -> RobotActionDone:
    robot = robot_service.by_name(session, name)
    command = robot_service.resume(session, robot, _by(user))
    if command is not None:
        message = (
            f"self-test queued (command {command.id}); the robot is back in service only "
            "if it passes"
        )
    else:
        message = f"robot is {robot.state.value}"
    return _done(robot, command, message)


@router.post(
    "/robots/{name}/deactivate",
    response_model=RobotActionDone,
    operation_id="deactivate_robot",
    responses=refusals(404, 409, 413, 422),
)
def deactivate(
    name: str, session: WriteSessionDep, user: OperatorUser, body: RobotAction | None = None
) -> RobotActionDone:
    robot = robot_service.by_name(session, name)
    robot_service.deactivate(session, robot, _by(user), None if body is None else body.reason)
    return _done(robot, None, "out of service; resume runs its self-test first")


@router.post(
    "/robots/{name}/selftest",
    response_model=RobotActionDone,
    operation_id="self_test_robot",
    responses=refusals(404, 409, 422),
)
def self_test(name: str, session: WriteSessionDep, user: OperatorUser) -> RobotActionDone:
    robot = robot_service.by_name(session, name)
    command = robot_service.request_self_test(session, robot, _by(user))
    return _done(robot, command, f"self-test queued (command {command.id}); runs when idle")


@router.post(
    "/robots/{name}/inject-fault",
    response_model=RobotActionDone,
    operation_id="inject_fault",
    responses=refusals(404, 409, 413, 422),
)
def inject_fault(
    name: str, body: FaultRequest, session: WriteSessionDep, user: OperatorUser
) -> RobotActionDone:
    robot = robot_service.by_name(session, name)
    command = robot_service.inject_fault(session, robot, _by(user), body.fault, body.clear)
    what = "faults cleared" if body.clear else f"fault {body.fault} injected"
    return _done(robot, command, f"{what} from the next simulated robot on (command {command.id})")


# -- history -------------------------------------------------------------------------------


@router.get(
    "/robots/{name}/self-tests",
    response_model=SelfTestsPublic,
    operation_id="robot_self_tests",
    responses=refusals(404, 422),
)
def self_tests(
    name: str,
    session: SessionDep,
    _user: OperatorUser,
    limit: int = Query(default=100, ge=1, le=10_000),
) -> SelfTestsPublic:
    """Newest first, each with every check's value and threshold."""
    robot = robot_service.by_name(session, name)
    data = [fleet.self_test_public(r) for r in fleet.self_test_history(session, robot, limit)]
    return SelfTestsPublic(robot=robot.name, data=data, count=len(data))


@router.get(
    "/robots/{name}/events",
    response_model=RobotEventsPublic,
    operation_id="robot_events",
    responses=refusals(404, 422),
)
def robot_events(
    name: str,
    session: SessionDep,
    _user: OperatorUser,
    limit: int = Query(default=200, ge=1, le=10_000),
) -> RobotEventsPublic:
    robot = robot_service.by_name(session, name)
    data = [fleet.robot_event_public(e) for e in fleet.robot_events(session, robot, limit)]
    return RobotEventsPublic(data=data, count=len(data))


@router.get(
    "/robots/{name}/commands",
    response_model=CommandsPublic,
    operation_id="robot_commands",
    responses=refusals(404, 422),
)
def robot_commands(
    name: str,
    session: SessionDep,
    _user: OperatorUser,
    limit: int = Query(default=50, ge=1, le=1000),
) -> CommandsPublic:
    robot = robot_service.by_name(session, name)
    data = [fleet.command_public(c) for c in fleet.robot_commands(session, robot, limit)]
    return CommandsPublic(data=data, count=len(data))


# -- alerts --------------------------------------------------------------------------------


@router.get(
    "/alerts", response_model=AlertsPublic, operation_id="list_alerts", responses=refusals(422)
)
def list_alerts(
    session: SessionDep,
    _user: OperatorUser,
    open: bool | None = Query(default=None, description="true: unacknowledged only"),
    limit: int = Query(default=200, ge=1, le=5000),
) -> AlertsPublic:
    data = fleet.alerts_public(session, open, limit)
    return AlertsPublic(data=data, count=len(data))


@router.post(
    "/alerts/{alert_id}/ack",
    response_model=AlertPublic,
    operation_id="ack_alert",
    responses=refusals(404, 409, 422),
)
def ack_alert(alert_id: Id, session: WriteSessionDep, user: OperatorUser) -> AlertPublic:
    alert = alert_service.acknowledge(session, alert_id, _by(user))
    session.flush()
    (public,) = fleet.alerts_public_of(session, [alert])
    return public

"""Operator routes: the fleet, robot actions, self-test history, alerts. Operators and
admins only (403 for researchers). Thin: every action is a service in ``robots.py`` or
``alerts.py``; what a route answers is one of the schemas below.

::

    GET  /operators/robots                   the fleet, with state, job, self-test, alerts
    POST /robots/{name}/drain                finish the current job, take no new one
    POST /robots/{name}/resume               drained: at once; deactivated: self-test first
    POST /robots/{name}/deactivate           out of service now
    POST /robots/{name}/selftest             run the self-test when the robot is idle
    POST /robots/{name}/inject-fault         sim only: {"fault": "stuck_joint:4"} | {"clear": true}
    GET  /robots/{name}/self-tests           history, every check's value and threshold
    GET  /robots/{name}/events               state changes, commands, host errors
    GET  /robots/{name}/commands             commands and their outcome (a resume's self-test)
    GET  /alerts?open=true                   alerts with each channel's delivery status
    POST /alerts/{id}/ack
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, select

from .. import alerts as alert_service
from .. import robots as robot_service
from ..errors import refusals
from ..models import Alert, Job, Robot, RobotCommand, RobotEvent, SelfTestRecord, User
from ..schemas import StoredText
from .deps import OperatorUser, SessionDep, WriteSessionDep
from .inputs import Id, StrictJSONRoute

router = APIRouter(tags=["operators"], route_class=StrictJSONRoute, responses=refusals(401, 403))


def _by(user: User) -> str:
    return f"operator:{user.name}"


# -- schemas -------------------------------------------------------------------------------


class SelfTestPublic(BaseModel):
    id: int
    job_id: int | None
    created_at: datetime
    passed: bool
    summary: str
    checks: list[dict[str, Any]]


class SelfTestsPublic(BaseModel):
    robot: str
    data: list[SelfTestPublic]
    count: int


class CommandPublic(BaseModel):
    id: int
    kind: str
    payload: dict[str, Any]
    purpose: str | None
    created_at: datetime
    created_by: str
    delivered_at: datetime | None
    acked_at: datetime | None
    result: dict[str, Any] | None


class CommandsPublic(BaseModel):
    data: list[CommandPublic]
    count: int


class RobotEventPublic(BaseModel):
    id: int
    kind: str
    created_at: datetime
    by: str | None
    reason: str | None
    data: dict[str, Any]


class RobotEventsPublic(BaseModel):
    data: list[RobotEventPublic]
    count: int


class CurrentJob(BaseModel):
    id: int
    state: str
    user: str
    episode: int
    n_episodes: int
    step: int
    episode_length: int


class FleetRobot(BaseModel):
    name: str
    backend: str
    state: str
    state_reason: str | None
    state_changed_at: datetime
    state_changed_by: str | None
    last_heartbeat_at: datetime | None
    current_job: CurrentJob | None
    last_self_test: SelfTestPublic | None
    pending_commands: list[CommandPublic]
    open_alerts: int


class FleetPublic(BaseModel):
    data: list[FleetRobot]
    count: int


class RobotAction(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: StoredText | None = Field(default=None, max_length=2000)


class FaultRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fault: StoredText | None = Field(default=None, max_length=64, examples=["stuck_joint:4"])
    clear: bool = False


class RobotActionDone(BaseModel):
    robot: str
    state: str
    #: the command queued for the worker (resume of a deactivated robot: its self-test)
    command_id: int | None
    message: str


class DeliveryPublic(BaseModel):
    channel: str
    status: str
    attempts: int
    last_error: str | None
    next_attempt_at: datetime
    sent_at: datetime | None


class AlertPublic(BaseModel):
    id: int
    robot: str
    kind: str
    title: str
    message: str
    details: dict[str, Any]
    job_id: int | None
    count: int
    first_seen_at: datetime
    last_seen_at: datetime
    resolved_at: datetime | None
    acknowledged_at: datetime | None
    acknowledged_by: str | None
    deliveries: list[DeliveryPublic]


class AlertsPublic(BaseModel):
    data: list[AlertPublic]
    count: int


# -- converters ----------------------------------------------------------------------------


def self_test_public(record: SelfTestRecord) -> SelfTestPublic:
    return SelfTestPublic(
        id=record.id,
        job_id=record.job_id,
        created_at=record.created_at,
        passed=record.passed,
        summary=record.summary,
        checks=record.checks,
    )


def command_public(command: RobotCommand) -> CommandPublic:
    return CommandPublic(
        id=command.id,
        kind=command.kind,
        payload=command.payload,
        purpose=command.purpose,
        created_at=command.created_at,
        created_by=command.created_by,
        delivered_at=command.delivered_at,
        acked_at=command.acked_at,
        result=command.result,
    )


def alert_public(alert: Alert) -> AlertPublic:
    return AlertPublic(
        id=alert.id,
        robot=alert.robot.name,
        kind=alert.kind,
        title=alert.title,
        message=alert.message,
        details=alert.details,
        job_id=alert.job_id,
        count=alert.count,
        first_seen_at=alert.first_seen_at,
        last_seen_at=alert.last_seen_at,
        resolved_at=alert.resolved_at,
        acknowledged_at=alert.acknowledged_at,
        acknowledged_by=alert.acknowledged_by,
        deliveries=[
            DeliveryPublic(
                channel=d.channel,
                status=d.status,
                attempts=d.attempts,
                last_error=d.last_error,
                next_attempt_at=d.next_attempt_at,
                sent_at=d.sent_at,
            )
            for d in alert.deliveries
        ],
    )


def _done(robot: Robot, command: RobotCommand | None, message: str) -> RobotActionDone:
    return RobotActionDone(
        robot=robot.name,
        state=robot.state.value,
        command_id=None if command is None else command.id,
        message=message,
    )


# -- the fleet -----------------------------------------------------------------------------


@router.get("/operators/robots", response_model=FleetPublic, operation_id="list_fleet")
def list_fleet(session: SessionDep, _user: OperatorUser) -> FleetPublic:
    robots = session.scalars(select(Robot).order_by(Robot.name)).all()
    open_alerts = dict(
        session.execute(
            select(Alert.robot_id, func.count())
            .where(Alert.acknowledged_at.is_(None))
            .group_by(Alert.robot_id)
        ).all()
    )
    data = []
    for robot in robots:
        last = session.scalar(
            select(SelfTestRecord)
            .where(SelfTestRecord.robot_id == robot.id)
            .order_by(SelfTestRecord.id.desc())
            .limit(1)
        )
        job = None if robot.current_job_id is None else session.get(Job, robot.current_job_id)
        pending = session.scalars(
            select(RobotCommand)
            .where(RobotCommand.robot_id == robot.id, RobotCommand.acked_at.is_(None))
            .order_by(RobotCommand.id)
        ).all()
        data.append(
            FleetRobot(
                name=robot.name,
                backend=robot.backend,
                state=robot.state.value,
                state_reason=robot.state_reason,
                state_changed_at=robot.state_changed_at,
                state_changed_by=robot.state_changed_by,
                last_heartbeat_at=robot.last_heartbeat_at,
                current_job=None
                if job is None
                else CurrentJob(
                    id=job.id,
                    state=job.state.value,
                    user=job.user.name,
                    episode=job.progress_episode,
                    n_episodes=job.n_episodes,
                    step=job.progress_step,
                    episode_length=job.progress_episode_length,
                ),
                last_self_test=None if last is None else self_test_public(last),
                pending_commands=[command_public(c) for c in pending],
                open_alerts=int(open_alerts.get(robot.id, 0)),
            )
        )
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
    records = session.scalars(
        select(SelfTestRecord)
        .where(SelfTestRecord.robot_id == robot.id)
        .order_by(SelfTestRecord.id.desc())
        .limit(limit)
    ).all()
    data = [self_test_public(r) for r in records]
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
    events = session.scalars(
        select(RobotEvent)
        .where(RobotEvent.robot_id == robot.id)
        .order_by(RobotEvent.id.desc())
        .limit(limit)
    ).all()
    data = [
        RobotEventPublic(
            id=e.id, kind=e.kind, created_at=e.created_at, by=e.by, reason=e.reason, data=e.data
        )
        for e in events
    ]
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
    commands = session.scalars(
        select(RobotCommand)
        .where(RobotCommand.robot_id == robot.id)
        .order_by(RobotCommand.id.desc())
        .limit(limit)
    ).all()
    data = [command_public(c) for c in commands]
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
    found = alert_service.list_alerts(session, open, limit)
    data = [alert_public(a) for a in found]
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
    return alert_public(alert)

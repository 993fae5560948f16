"""The fleet as the views read it: every robot with its job, self-tests, commands and
alerts, loaded with a fixed number of queries however many robots there are.

Three views show the fleet: ``GET /robots`` (everyone), ``GET /operators/robots`` and
the dashboard's snapshots. Each asks :func:`load_fleet` for what it shows and formats
the :class:`FleetRow` objects it gets back; none queries per robot. Read here too: a
robot's history (self-tests, events, commands), the alerts in their public form
(``policy_interface.protocol.operator_api``), and the work the dashboard shows beside
the robots (the queue per user, the latest jobs). What changes a robot is in
``robots.py``, what changes a job in ``jobs.py``.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select, union_all
from sqlalchemy.orm import Session, joinedload

from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, JobStatus
from trifinger_cluster.policy_interface.protocol.operator_api import (
    AlertPublic,
    CommandPublic,
    DeliveryPublic,
    RobotEventPublic,
    SelfTestPublic,
)

from . import alerts as alert_service
from .models import (
    Alert,
    AlertDelivery,
    Job,
    Robot,
    RobotCommand,
    RobotEvent,
    SelfTestRecord,
    User,
)

#: Robots per statement that reads their latest self-tests: one UNION ALL arm each, and
#: SQLite allows at most 500 arms in one compound select.
_ROBOTS_PER_STATEMENT = 200


@dataclass(frozen=True)
class FleetRow:
    """One robot and what the views show beside it."""

    robot: Robot
    #: the job it works on, its user and robot loaded; None when it has none
    current_job: Job | None
    #: its latest self-tests, newest first, as many as asked for
    self_tests: tuple[SelfTestRecord, ...]
    #: commands its worker has not acknowledged, oldest first (if asked for)
    pending_commands: tuple[RobotCommand, ...]
    #: alerts about it that no operator acknowledged (if asked for)
    open_alerts: int

    @property
    def last_self_test(self) -> SelfTestRecord | None:
        return self.self_tests[0] if self.self_tests else None


def load_fleet(
    session: Session,
    self_tests: int = 1,
    pending_commands: bool = False,
    open_alerts: bool = False,
) -> list[FleetRow]:
    """Every robot, by name, with its current job and its latest ``self_tests``
    self-tests; with its unacknowledged commands and its open alert count if asked.

    At most five queries for up to ``_ROBOTS_PER_STATEMENT`` robots, whatever is asked."""
    robots = list(session.scalars(select(Robot).order_by(Robot.name)).all())
    ids = [robot.id for robot in robots]
    jobs = _current_jobs(session, robots)
    tests = _latest_self_tests(session, ids, self_tests)
    commands = _pending_commands(session, ids) if pending_commands else {}
    alerts = _open_alert_counts(session) if open_alerts else {}
    return [
        FleetRow(
            robot=robot,
            current_job=None if robot.current_job_id is None else jobs.get(robot.current_job_id),
            self_tests=tuple(tests.get(robot.id, ())),
            pending_commands=tuple(commands.get(robot.id, ())),
            open_alerts=alerts.get(robot.id, 0),
        )
        for robot in robots
    ]


def _current_jobs(session: Session, robots: Sequence[Robot]) -> dict[int, Job]:
    job_ids = [robot.current_job_id for robot in robots if robot.current_job_id is not None]
    if not job_ids:
        return {}
    query = (
        select(Job).options(joinedload(Job.user), joinedload(Job.robot)).where(Job.id.in_(job_ids))
    )
    return {job.id: job for job in session.scalars(query).all()}


def _latest_self_tests(
    session: Session, robot_ids: Sequence[int], n: int
) -> dict[int, list[SelfTestRecord]]:
    """The ``n`` latest self-tests of each robot, newest first.

    One indexed top-``n`` lookup per robot, all in one statement (UNION ALL): a window
    function (``row_number() OVER (PARTITION BY robot_id)``) would read every self-test
    ever recorded, once a second for the dashboard."""
    found: dict[int, list[SelfTestRecord]] = {}
    if n < 1:
        return found
    for start in range(0, len(robot_ids), _ROBOTS_PER_STATEMENT):
        arms = [
            select(
                select(SelfTestRecord.id)
                .where(SelfTestRecord.robot_id == robot_id)
                .order_by(SelfTestRecord.id.desc())
                .limit(n)
                .subquery()
            )
            for robot_id in robot_ids[start : start + _ROBOTS_PER_STATEMENT]
        ]
        query = (
            select(SelfTestRecord)
            .where(SelfTestRecord.id.in_(union_all(*arms)))
            .order_by(SelfTestRecord.id.desc())
        )
        for record in session.scalars(query).all():
            found.setdefault(record.robot_id, []).append(record)
    return found


def _pending_commands(session: Session, robot_ids: Sequence[int]) -> dict[int, list[RobotCommand]]:
    found: dict[int, list[RobotCommand]] = {}
    if not robot_ids:
        return found
    query = (
        select(RobotCommand)
        .where(RobotCommand.robot_id.in_(robot_ids), RobotCommand.acked_at.is_(None))
        .order_by(RobotCommand.id)
    )
    for command in session.scalars(query).all():
        found.setdefault(command.robot_id, []).append(command)
    return found


def _open_alert_counts(session: Session) -> dict[int, int]:
    query = (
        select(Alert.robot_id, func.count())
        .where(Alert.acknowledged_at.is_(None))
        .group_by(Alert.robot_id)
    )
    return {robot_id: int(count) for robot_id, count in session.execute(query).all()}


# -- the work beside the robots ------------------------------------------------------------


def latest_jobs(
    session: Session, states: Collection[JobStatus], user_id: int | None, limit: int
) -> list[Job]:
    """The jobs in ``states`` (only ``user_id``'s, if given) whose state changed last,
    with their user and robot."""
    query = (
        select(Job)
        .options(joinedload(Job.user), joinedload(Job.robot))
        .where(Job.state.in_(list(states)))
    )
    if user_id is not None:
        query = query.where(Job.user_id == user_id)
    return list(session.scalars(query.order_by(Job.state_changed_at.desc()).limit(limit)))


@dataclass
class UserQueue:
    """One user's open jobs, counted by where they stand."""

    user_id: int
    user: str
    #: waiting for a robot
    queued: int = 0
    #: sent to a robot that has not claimed them yet
    dispatched: int = 0
    #: on a robot (preparing, running, self-test)
    running: int = 0
    #: the user's oldest job waiting for a robot: the next one their turn starts
    next_job: Job | None = None


def queues_by_user(session: Session, user_id: int | None = None) -> list[UserQueue]:
    """Every user with open jobs (only ``user_id``, if given), most waiting first: two
    queries, whatever the number of users."""
    dispatched = Job.robot_id.is_not(None)
    query = (
        select(User.id, User.name, Job.state, dispatched, func.count())
        .join(User, Job.user_id == User.id)
        .where(Job.state.in_([JobStatus.QUEUED, *ACTIVE_STATES]))
        .group_by(User.id, User.name, Job.state, dispatched)
    )
    if user_id is not None:
        query = query.where(Job.user_id == user_id)
    queues: dict[int, UserQueue] = {}
    for owner, name, state, sent, count in session.execute(query).all():
        entry = queues.setdefault(owner, UserQueue(owner, name))
        if state is not JobStatus.QUEUED:
            entry.running += int(count)
        elif sent:
            entry.dispatched += int(count)
        else:
            entry.queued += int(count)
    waiting = [owner for owner, entry in queues.items() if entry.queued]
    if waiting:
        oldest = (
            select(func.min(Job.id))
            .where(Job.user_id.in_(waiting), Job.state == JobStatus.QUEUED, Job.robot_id.is_(None))
            .group_by(Job.user_id)
        )
        for job in session.scalars(select(Job).where(Job.id.in_(oldest))).all():
            queues[job.user_id].next_job = job
    return sorted(queues.values(), key=lambda q: (-q.queued - q.dispatched, q.user))


# -- a robot's history --------------------------------------------------------------------


def self_test_history(session: Session, robot: Robot, limit: int) -> list[SelfTestRecord]:
    """Newest first."""
    query = (
        select(SelfTestRecord)
        .where(SelfTestRecord.robot_id == robot.id)
        .order_by(SelfTestRecord.id.desc())
        .limit(limit)
    )
    return list(session.scalars(query).all())


def robot_events(session: Session, robot: Robot, limit: int) -> list[RobotEvent]:
    """State changes, commands and host errors, newest first."""
    query = (
        select(RobotEvent)
        .where(RobotEvent.robot_id == robot.id)
        .order_by(RobotEvent.id.desc())
        .limit(limit)
    )
    return list(session.scalars(query).all())


def robot_commands(session: Session, robot: Robot, limit: int) -> list[RobotCommand]:
    """Every command, acknowledged or not, newest first."""
    query = (
        select(RobotCommand)
        .where(RobotCommand.robot_id == robot.id)
        .order_by(RobotCommand.id.desc())
        .limit(limit)
    )
    return list(session.scalars(query).all())


# -- public forms ---------------------------------------------------------------------------


def self_test_brief(record: SelfTestRecord) -> dict[str, Any]:
    """A robot's last self-test as everyone may see it (no check values)."""
    return {
        "passed": record.passed,
        "summary": record.summary,
        "at": record.created_at.isoformat(),
        "job_id": record.job_id,
    }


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


def robot_event_public(event: RobotEvent) -> RobotEventPublic:
    return RobotEventPublic(
        id=event.id,
        kind=event.kind,
        created_at=event.created_at,
        by=event.by,
        reason=event.reason,
        data=event.data,
    )


def alerts_public(session: Session, open_only: bool | None, limit: int) -> list[AlertPublic]:
    """The latest alerts (``open_only``: unacknowledged only; False: acknowledged only),
    newest first, with their deliveries: three queries however many there are."""
    return alerts_public_of(session, alert_service.list_alerts(session, open_only, limit))


def alerts_public_of(session: Session, alerts: Sequence[Alert]) -> list[AlertPublic]:
    """``alerts`` in their public form, their robots' names and deliveries read in two
    queries (not two per alert)."""
    if not alerts:
        return []
    names = dict(
        session.execute(
            select(Robot.id, Robot.name).where(Robot.id.in_({a.robot_id for a in alerts}))
        ).all()
    )
    deliveries: dict[int, list[AlertDelivery]] = {}
    for delivery in session.scalars(
        select(AlertDelivery)
        .where(AlertDelivery.alert_id.in_([a.id for a in alerts]))
        .order_by(AlertDelivery.id)
    ).all():
        deliveries.setdefault(delivery.alert_id, []).append(delivery)
    return [_alert_public(a, names[a.robot_id], deliveries.get(a.id, ())) for a in alerts]


def _alert_public(alert: Alert, robot: str, deliveries: Iterable[AlertDelivery]) -> AlertPublic:
    return AlertPublic(
        id=alert.id,
        robot=robot,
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
            for d in deliveries
        ],
    )

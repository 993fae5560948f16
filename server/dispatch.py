"""The scheduler: which queued job goes to which idle robot, and when an evaluation's
job stops waiting for its robot.

Fair share: users take turns, least recently served first; each user's own jobs go in
submission order. A user at the running-jobs limit waits for a turn until one ends.
The dispatcher only writes the assignment; sending ``run_job(job_id)`` to the robot's
Celery queue happens after the commit, and a job dispatched but never claimed (a lost
message) is sent again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import func, or_, select, text
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .job_states import ACTIVE_STATES, transition
from .jobs import robot_wait
from .models import Job, Robot, RobotState, User, utcnow
from .robot_states import UNAVAILABLE, set_state
from .settings import ServerSettings

#: A dispatched job not claimed within this time is sent again.
RESEND_AFTER_S = 30.0
#: the PostgreSQL advisory lock that one dispatch round holds ("tfdisp")
_ROUND_LOCK = 0x7466_6469_7370


@dataclass(frozen=True)
class Assignment:
    job_id: int
    robot_name: str


#: Sorts before any real time: a user never served goes first.
_NEVER = datetime.min.replace(tzinfo=UTC)


def _fresh(robot: Robot, now: datetime, settings: ServerSettings) -> bool:
    seen = robot.last_heartbeat_at
    return seen is not None and now - seen <= timedelta(seconds=settings.heartbeat_timeout_s)


def lock_round(session: Session) -> None:
    """One scheduling decision at a time, until the caller's commit: two dispatch rounds
    (or a round and a robot's claim ahead) that both see a job queued would both give it
    away. SQLite's write lock (BEGIN IMMEDIATE) serialises them already; on PostgreSQL
    this advisory transaction lock does."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _ROUND_LOCK})


def idle_robots(session: Session, settings: ServerSettings) -> list[Robot]:
    """Robots that can take a job now: idle, heard from recently, and not dispatched a
    job they have yet to claim."""
    now = utcnow()
    idle = [
        r
        for r in session.scalars(
            select(Robot).where(Robot.state == RobotState.IDLE, Robot.current_job_id.is_(None))
        ).all()
        if _fresh(r, now, settings)
    ]
    pending = set(
        session.scalars(
            select(Job.robot_id).where(Job.state == JobStatus.QUEUED, Job.robot_id.is_not(None))
        ).all()
    )
    return [r for r in idle if r.id not in pending]


def may_run(job: Job, robot: Robot) -> bool:
    """Whether ``robot`` may run ``job``: not pinned to another robot, not excluded."""
    if job.requested_robot_id is not None and job.requested_robot_id != robot.id:
        return False
    return robot.id not in (job.excluded_robot_ids or [])


#: A user's jobs that count against the running-jobs limit: active ones, and queued ones
#: already given to a robot.
COUNTS_AS_RUNNING = Job.state.in_(list(ACTIVE_STATES)) | (
    (Job.state == JobStatus.QUEUED) & Job.robot_id.is_not(None)
)
#: Fair share: least recently served first (never served before anyone), ties by id.
FAIR_SHARE_ORDER = (User.last_served_at.asc().nulls_first(), User.id)


def running_counts(session: Session, user_ids: list[int] | None = None) -> dict[int, int]:
    """user id -> jobs counted against the running-jobs limit (all users, or these)."""
    query = select(Job.user_id, func.count()).where(COUNTS_AS_RUNNING)
    if user_ids is not None:
        query = query.where(Job.user_id.in_(user_ids))
    return {user_id: count for user_id, count in session.execute(query.group_by(Job.user_id))}


def assign(
    session: Session, settings: ServerSettings, max_assignments: int | None = None
) -> list[Assignment]:
    """Give queued jobs to idle robots, fairly. Takes the caller's session; no commit."""
    now = utcnow()
    idle = idle_robots(session, settings)
    if not idle:
        return []
    running = running_counts(session)
    waiting_users: list[User] = list(
        session.execute(
            select(User)
            .join(Job, Job.user_id == User.id)
            .where(Job.state == JobStatus.QUEUED, Job.robot_id.is_(None))
            .group_by(User.id)
            .order_by(*FAIR_SHARE_ORDER)
        )
        .scalars()
        .all()
    )
    assignments: list[Assignment] = []
    #: each user's oldest queued jobs, fetched once per call (not once per assignment)
    candidates: dict[int, list[Job]] = {}
    progress = True
    while idle and progress and (max_assignments is None or len(assignments) < max_assignments):
        progress = False
        for user in list(waiting_users):
            if not idle:
                break
            if running.get(user.id, 0) >= settings.max_running_jobs_per_user:
                continue
            match = _next_job_for(session, user, idle, candidates)
            if match is None:
                waiting_users.remove(user)
                continue
            job, robot = match
            job.robot_id = robot.id
            job.dispatched_at = now
            robot.current_job_id = None  # set when the worker claims it
            set_state(robot, RobotState.BUSY, reason=f"job {job.id} dispatched", by="dispatcher")
            user.last_served_at = now
            running[user.id] = running.get(user.id, 0) + 1
            idle.remove(robot)
            assignments.append(Assignment(job.id, robot.name))
            progress = True
        # users served this round move to the back, in the order they were served
        waiting_users = sorted(waiting_users, key=lambda u: (u.last_served_at or _NEVER, u.id))
    return assignments


def _next_job_for(
    session: Session,
    user: User,
    idle: list[Robot],
    candidates: dict[int, list[Job]] | None = None,
) -> tuple[Job, Robot] | None:
    """The user's oldest queued job that one of the idle robots may run.

    ``candidates`` caches the user's 50 oldest unassigned jobs across calls; the jobs it
    returns are taken out of it. Without a match in a partly used cache it queries again,
    so the answer is the same as querying on every call. Jobs pinned to a robot that is
    not idle are left out of the query: 50 trials waiting for a robot out of service
    would otherwise hide the user's later jobs from every idle robot."""
    cache: dict[int, list[Job]] = {} if candidates is None else candidates
    fresh = user.id not in cache or not cache[user.id]
    idle_ids = [robot.id for robot in idle]
    while True:
        if fresh:
            cache[user.id] = list(
                session.scalars(
                    select(Job)
                    .where(
                        Job.user_id == user.id,
                        Job.state == JobStatus.QUEUED,
                        Job.robot_id.is_(None),
                        or_(
                            Job.requested_robot_id.is_(None),
                            Job.requested_robot_id.in_(idle_ids),
                        ),
                    )
                    .order_by(Job.id)
                    .limit(50)
                ).all()
            )
        jobs = cache[user.id]
        for job in jobs:
            for robot in idle:
                if not may_run(job, robot):
                    continue
                jobs.remove(job)
                return job, robot
        if fresh:
            return None
        fresh = True


def unclaimed(session: Session) -> list[Assignment]:
    """Dispatched jobs nobody claimed in time (the message may be lost): send again."""
    cutoff = utcnow() - timedelta(seconds=RESEND_AFTER_S)
    rows = session.execute(
        select(Job, Robot)
        .join(Robot, Job.robot_id == Robot.id)
        .where(Job.state == JobStatus.QUEUED, Job.dispatched_at < cutoff)
    ).all()
    resend = []
    for job, robot in rows:
        job.dispatched_at = utcnow()
        resend.append(Assignment(job.id, robot.name))
    return resend


def expire_robot_waits(session: Session, settings: ServerSettings) -> list[Job]:
    """Evaluation jobs that waited for their out-of-service robot longer than
    ``evaluation_robot_wait_s`` are cancelled, so the evaluation finishes with that
    robot's trial missing instead of hanging. Takes the caller's session; no commit."""
    now = utcnow()
    waiting = session.scalars(
        select(Job)
        .join(Robot, Job.requested_robot_id == Robot.id)
        .where(
            Job.state == JobStatus.QUEUED,
            Job.robot_id.is_(None),
            Job.evaluation_id.is_not(None),
            Robot.state.in_(list(UNAVAILABLE)),
        )
        .with_for_update(of=Job)
    ).all()
    expired = []
    for job in waiting:
        wait = robot_wait(job)
        if wait is None or now < wait.deadline(settings):
            continue
        # cancelled, not failed: nothing of the user's went wrong (failed is theirs), and
        # nothing ran (timed_out is a run over its wall time); the message says why
        transition(session, job, JobStatus.CANCELLED, reason=wait.expired_message(settings))
        job.robot_wait_expired_at = now
        expired.append(job)
    return expired


Sender = Callable[[Assignment], None]

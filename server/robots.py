"""Robots: registration, heartbeats, the reaper, and what workers report about jobs.

Workers never touch the database; every call here comes from an internal API route
authenticated with the robot's own token, and acts only on that robot's jobs.
"""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.job_status import JobStatus

from .errors import Conflict, NotFound
from .job_states import ACTIVE_STATES, FINAL_STATES, transition
from .models import Job, JobEvent, Robot, RobotState, SelfTestRecord, utcnow
from .settings import ServerSettings

#: Robot states in which a robot accepts no new job.
UNAVAILABLE = frozenset({RobotState.DRAINING, RobotState.DEACTIVATED, RobotState.OFFLINE})


def set_robot_state(robot: Robot, state: RobotState, reason: str | None, by: str) -> None:
    robot.state = state
    robot.state_reason = reason
    robot.state_changed_at = utcnow()
    robot.state_changed_by = by


def heartbeat(session: Session, robot: Robot) -> Job | None:
    """Record a sign of life; returns the robot's current job (to pass on a cancel)."""
    robot.last_heartbeat_at = utcnow()
    if robot.state is RobotState.OFFLINE:
        busy = robot.current_job_id is not None
        set_robot_state(robot, RobotState.BUSY if busy else RobotState.IDLE, "heartbeat", "worker")
    if robot.current_job_id is None:
        return None
    return session.get(Job, robot.current_job_id)


def own_job(session: Session, robot: Robot, job_id: int) -> Job:
    """The job, if it is assigned to ``robot``; otherwise 404 (a robot sees no other job)."""
    job = session.get(Job, job_id)
    if job is None or job.robot_id != robot.id:
        raise NotFound(f"job {job_id} is not assigned to robot {robot.name}")
    return job


def claim(session: Session, robot: Robot, job_id: int) -> Job:
    """Idempotent start: only a queued job dispatched to this robot can be claimed, so a
    redelivered message never runs a job twice."""
    job = session.get(Job, job_id, with_for_update=True)
    if job is None or job.robot_id != robot.id:
        raise Conflict(f"job {job_id} is not dispatched to robot {robot.name}")
    if job.state is not JobStatus.QUEUED:
        raise Conflict(f"job {job_id} is {job.state.value}, not queued; not starting it again")
    if job.cancel_requested:
        transition(session, job, JobStatus.CANCELLED, reason="cancelled before it started")
        free_robot(robot, job)
        raise Conflict(f"job {job_id} was cancelled")
    transition(session, job, JobStatus.PREPARING, data={"robot": robot.name})
    job.progress_episode = 0
    job.progress_step = 0
    robot.current_job_id = job.id
    if robot.state is RobotState.IDLE:
        set_robot_state(robot, RobotState.BUSY, None, "dispatcher")
    return job


def free_robot(robot: Robot, job: Job) -> None:
    if robot.current_job_id == job.id:
        robot.current_job_id = None
    if robot.state is RobotState.BUSY:
        set_robot_state(robot, RobotState.IDLE, None, "worker")


def record_host_error(
    session: Session, job: Job, robot: Robot | None, reason: str, settings: ServerSettings
) -> None:
    """Ours, not the user's: retry once on another robot; a second host error fails it."""
    transition(session, job, JobStatus.HOST_ERROR, reason=reason)
    job.host_errors += 1
    if robot is not None:
        # A job pinned to this robot (an evaluation's: its goals belong to the robot)
        # waits for the robot to be back in service; any other job avoids it.
        if job.requested_robot_id != robot.id:
            job.excluded_robot_ids = sorted({*job.excluded_robot_ids, robot.id})
        free_robot(robot, job)
    if job.host_errors >= settings.max_host_errors:
        transition(
            session,
            job,
            JobStatus.FAILED,
            reason=f"{job.host_errors} host errors, the last: {reason}",
        )
        return
    job.attempt += 1
    job.robot_id = None
    job.dispatched_at = None
    job.cancel_requested = False
    transition(session, job, JobStatus.QUEUED, reason="retried on another robot after a host error")


def report_state(
    session: Session,
    robot: Robot,
    job_id: int,
    state: JobStatus,
    message: str | None,
    commit: str | None,
    results: dict[str, Any] | None,
    settings: ServerSettings,
) -> Job:
    job = own_job(session, robot, job_id)
    if job.state is state:
        return job  # a retried report
    if job.state not in ACTIVE_STATES:
        raise Conflict(f"job {job_id} is {job.state.value}; it takes no more reports")
    if commit is not None:
        job.commit = commit
    if results is not None:
        job.results_summary = results
    if state is JobStatus.HOST_ERROR:
        record_host_error(session, job, robot, message or "host error", settings)
        return job
    transition(session, job, state, reason=message)
    if state in FINAL_STATES:
        free_robot(robot, job)
    return job


def report_progress(session: Session, robot: Robot, job_id: int, data: dict[str, Any]) -> Job:
    job = own_job(session, robot, job_id)
    job.progress_episode = int(data["episode"])
    job.progress_step = int(data["step"])
    job.progress_episode_length = int(data["episode_length"])
    session.add(JobEvent(job_id=job.id, kind="progress", data=data))
    return job


def report_logs(session: Session, robot: Robot, job_id: int, lines: list[str]) -> None:
    job = own_job(session, robot, job_id)
    for line in lines:
        session.add(JobEvent(job_id=job.id, kind="log", data={"line": line[:2000]}))


def record_self_test(
    session: Session,
    robot: Robot,
    job_id: int | None,
    passed: bool,
    summary: str,
    checks: list[dict[str, Any]],
) -> SelfTestRecord:
    record = SelfTestRecord(
        robot_id=robot.id, job_id=job_id, passed=passed, summary=summary, checks=checks
    )
    session.add(record)
    if not passed:
        # A failed self-test takes the robot out of service until an operator acts.
        set_robot_state(robot, RobotState.DEACTIVATED, summary, "self-test")
    return record


def reap(session: Session, settings: ServerSettings) -> list[Robot]:
    """Robots silent past the heartbeat timeout go offline; their jobs are host errors."""
    deadline = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s)
    silent = session.scalars(
        select(Robot).where(
            Robot.state.notin_([RobotState.OFFLINE]),
            Robot.last_heartbeat_at.is_not(None),
            Robot.last_heartbeat_at < deadline,
        )
    ).all()
    for robot in silent:
        job = None if robot.current_job_id is None else session.get(Job, robot.current_job_id)
        dispatched = session.scalars(
            select(Job).where(Job.robot_id == robot.id, Job.state == JobStatus.QUEUED)
        ).all()
        if robot.state is not RobotState.DEACTIVATED:
            set_robot_state(robot, RobotState.OFFLINE, "no heartbeat", "reaper")
        if job is not None and job.state in ACTIVE_STATES:
            record_host_error(
                session, job, robot, f"robot {robot.name} stopped sending heartbeats", settings
            )
        robot.current_job_id = None
        for queued in dispatched:
            # sent to the robot's queue but never claimed: give it to another robot
            queued.robot_id = None
            queued.dispatched_at = None
    return list(silent)

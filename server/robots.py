"""Robots: registration, heartbeats, the reaper, and what workers report about jobs.

Workers never touch the database; every call here comes from an internal API route
authenticated with the robot's own token, and acts only on that robot's jobs.
"""

from __future__ import annotations

import re
from datetime import timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import JobStatus, RobotBackendName

from . import alerts, api_liveness, claim_ahead, collection_tally, videos
from .errors import Conflict, Invalid, NotFound
from .job_states import ACTIVE_STATES, FINAL_STATES, transition
from .models import (
    Job,
    JobEvent,
    Robot,
    RobotCommand,
    RobotEvent,
    RobotState,
    SelfTestRecord,
    utcnow,
)
from .robot_states import UNAVAILABLE as UNAVAILABLE
from .robot_states import record_event, set_state
from .settings import ServerSettings

#: Commands a worker understands (see ``worker/commands.py``).
SELFTEST = "selftest"
INJECT_FAULT = "inject_fault"
CLEAR_FAULTS = "clear_faults"
#: The sim faults of ``worker/faults.py`` (the server imports no worker code).
_FAULT = re.compile(
    r"^(weak_joint:[0-8](:\d+(\.\d+)?)?|stuck_joint:[0-8]|camera_dropout|lost_tracking)$"
)


def set_robot_state(robot: Robot, state: RobotState, reason: str | None, by: str) -> None:
    """Through the state machine (``robot_states.set_state``): refuses an illegal move and
    records an event in the robot's session."""
    set_state(robot, state, reason=reason, by=by)


def heartbeat(session: Session, robot: Robot) -> Job | None:
    """Record a sign of life; returns the robot's current job (to pass on a cancel)."""
    robot.last_heartbeat_at = utcnow()
    if robot.state is RobotState.OFFLINE:
        busy = robot.current_job_id is not None
        set_robot_state(robot, RobotState.BUSY if busy else RobotState.IDLE, "heartbeat", "worker")
        alerts.resolve(session, robot.id, alerts.ROBOT_OFFLINE)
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
        free_robot(session, robot, job)
        raise Conflict(f"job {job_id} was cancelled")
    transition(session, job, JobStatus.PREPARING, data={"robot": robot.name})
    job.progress_episode = 0
    job.progress_step = 0
    robot.current_job_id = job.id
    if robot.state is RobotState.IDLE:
        set_robot_state(robot, RobotState.BUSY, None, "dispatcher")
    return job


def free_robot(session: Session, robot: Robot, job: Job) -> None:
    """``job`` has ended (or never started) on ``robot``: the robot goes on with the job
    it claimed ahead (``claim_ahead.py``), or becomes idle."""
    if robot.next_job_id == job.id:
        robot.next_job_id = None  # the next job ended first: the current one goes on
        return
    if robot.current_job_id == job.id:
        robot.current_job_id = None
        if claim_ahead.end_of_current(session, robot):
            return
    if robot.state is RobotState.BUSY:
        set_robot_state(robot, RobotState.IDLE, None, "worker")


def record_host_error(
    session: Session, job: Job, robot: Robot | None, reason: str, settings: ServerSettings
) -> None:
    """Ours, not the user's: retry once on another robot; a second host error fails it.
    A collection's job is not retried (its collection records the episodes again)."""
    transition(session, job, JobStatus.HOST_ERROR, reason=reason)
    job.host_errors += 1
    if robot is not None:
        _count_host_error(session, robot, job, reason, settings)
        # A job pinned to this robot (an evaluation's: its goals belong to the robot)
        # waits for the robot to be back in service; any other job avoids it.
        if job.requested_robot_id != robot.id:
            job.excluded_robot_ids = sorted({*job.excluded_robot_ids, robot.id})
        free_robot(session, robot, job)
    if job.collection_id is not None:
        # not retried: its collection records the episodes again, and this attempt's
        # episodes stay with it, left out or (a failed self-test) flagged
        transition(
            session,
            job,
            JobStatus.FAILED,
            reason=f"host error: {reason}; the collection records these episodes again",
        )
        return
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
    # the failed attempt's numbers are not the job's: the next attempt reports its own
    job.results_summary = None
    videos.restart_for_retry(job)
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
        free_robot(session, robot, job)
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


def _count_host_error(
    session: Session, robot: Robot, job: Job, reason: str, settings: ServerSettings
) -> None:
    """Every host error goes into the robot's history; N within the window alert."""
    record_event(session, robot, "host_error", by="server", reason=reason, data={"job": job.id})
    session.flush()
    since = utcnow() - timedelta(seconds=settings.host_error_alert_window_s)
    recent = session.scalars(
        select(RobotEvent)
        .where(
            RobotEvent.robot_id == robot.id,
            RobotEvent.kind == "host_error",
            RobotEvent.created_at >= since,
        )
        .order_by(RobotEvent.id.desc())
    ).all()
    if len(recent) >= settings.host_error_alert_count:
        reasons = [e.reason or "?" for e in recent[:10]]
        alerts.host_errors(session, robot, job.id, len(recent), reasons, settings)


def record_self_test(
    session: Session,
    robot: Robot,
    job_id: int | None,
    passed: bool,
    summary: str,
    checks: list[dict[str, Any]],
    settings: ServerSettings | None = None,
    command_id: int | None = None,
) -> SelfTestRecord:
    """Keep the self-test with all its check values. A failed one deactivates the robot
    (again, with the new values, if it already was) and alerts the operators; a passing
    one run for a ``resume`` brings a deactivated robot back to idle."""
    settings = settings or ServerSettings()
    command = None if command_id is None else _own_command(session, robot, command_id)
    record = SelfTestRecord(
        robot_id=robot.id, job_id=job_id, passed=passed, summary=summary, checks=checks
    )
    session.add(record)
    if job_id is not None:
        # a self-test that comes after its job ended may change what the job contributes
        ended = session.get(Job, job_id)
        if ended is not None:
            collection_tally.count_job(session, ended)
    if command is not None and command.acked_at is None:
        command.acked_at = utcnow()
        command.result = {"passed": passed, "summary": summary}
    if not passed:
        # A failed self-test takes the robot out of service until an operator acts.
        set_robot_state(robot, RobotState.DEACTIVATED, summary, "self-test")
        alerts.self_test_failed(
            session, robot, job_id or robot.current_job_id, summary, checks, settings
        )
        return record
    alerts.resolve(session, robot.id, alerts.SELF_TEST_FAILED)
    if (
        command is not None
        and command.purpose == "resume"
        and robot.state is RobotState.DEACTIVATED
    ):
        busy = robot.current_job_id is not None
        set_state(
            robot,
            RobotState.BUSY if busy else RobotState.IDLE,
            reason=f"resumed: {summary}",
            by=command.created_by,
            data={"command": command.id},
        )
    return record


# -- operators' actions ----------------------------------------------------------------


def by_name(session: Session, name: str) -> Robot:
    robot = session.scalar(select(Robot).where(Robot.name == name))
    if robot is None:
        raise NotFound(f"no robot {name!r}; see 'trifinger-cluster robots list'")
    return robot


def drain(session: Session, robot: Robot, by: str, reason: str | None) -> None:
    """Finish the current job, take no new one. A job dispatched but not yet claimed
    goes back to the queue (it has not started)."""
    if robot.state is RobotState.DRAINING:
        return
    if robot.state is RobotState.DEACTIVATED:
        raise Conflict(f"robot {robot.name} is deactivated; it takes no jobs anyway")
    set_state(robot, RobotState.DRAINING, reason=reason or "drained by an operator", by=by)
    for queued in session.scalars(
        select(Job).where(Job.robot_id == robot.id, Job.state == JobStatus.QUEUED)
    ).all():
        queued.robot_id = None
        queued.dispatched_at = None


def deactivate(session: Session, robot: Robot, by: str, reason: str | None) -> None:
    """Out of service at once (a running job still ends on its own; no new one)."""
    set_state(robot, RobotState.DEACTIVATED, reason=reason or "deactivated by an operator", by=by)
    for queued in session.scalars(
        select(Job).where(Job.robot_id == robot.id, Job.state == JobStatus.QUEUED)
    ).all():
        queued.robot_id = None
        queued.dispatched_at = None


def resume(session: Session, robot: Robot, by: str) -> RobotCommand | None:
    """Back into service. A drained robot returns at once; a deactivated one only after
    a passing self-test: this queues the self-test (None when nothing was needed)."""
    if robot.state is RobotState.DRAINING:
        busy = robot.current_job_id is not None
        set_state(robot, RobotState.BUSY if busy else RobotState.IDLE, reason="resumed", by=by)
        return None
    if robot.state is RobotState.DEACTIVATED:
        return add_command(session, robot, SELFTEST, {}, by, purpose="resume")
    if robot.state is RobotState.OFFLINE:
        raise Conflict(f"robot {robot.name} is offline; start its worker first")
    return None


def request_self_test(session: Session, robot: Robot, by: str) -> RobotCommand:
    return add_command(session, robot, SELFTEST, {}, by)


def inject_fault(
    session: Session, robot: Robot, by: str, fault: str | None, clear: bool
) -> RobotCommand:
    """Drills and tests: sim robots only."""
    if robot.backend != RobotBackendName.SIM:
        raise Conflict(
            f"robot {robot.name} has backend {robot.backend!r}; faults can be injected "
            f"only into simulated robots (backend {RobotBackendName.SIM.value!r})"
        )
    if clear:
        return add_command(session, robot, CLEAR_FAULTS, {}, by)
    if fault is None or not _FAULT.match(fault):
        raise Invalid(
            f"bad fault {fault!r}; use weak_joint:J[:SCALE], stuck_joint:J, camera_dropout "
            'or lost_tracking (J = joint 0..8), or {"clear": true}'
        )
    return add_command(session, robot, INJECT_FAULT, {"fault": fault}, by)


def add_command(
    session: Session,
    robot: Robot,
    kind: str,
    payload: dict[str, Any],
    by: str,
    purpose: str | None = None,
) -> RobotCommand:
    command = RobotCommand(
        robot_id=robot.id,
        kind=kind,
        payload={**payload, "robot_id": robot.id},
        purpose=purpose,
        created_by=by,
    )
    session.add(command)
    session.flush()
    record_event(
        session, robot, "command", by=by, data={"command": command.id, "kind": kind, **payload}
    )
    return command


def pending_commands(session: Session, robot: Robot) -> list[dict[str, Any]]:
    """The robot's commands not yet acknowledged, oldest first, for a heartbeat answer.
    Repeated in every answer until acknowledged (the worker runs each id once)."""
    commands = session.scalars(
        select(RobotCommand)
        .where(RobotCommand.robot_id == robot.id, RobotCommand.acked_at.is_(None))
        .order_by(RobotCommand.id)
        .limit(20)
    ).all()
    now = utcnow()
    answer = []
    for command in commands:
        if command.delivered_at is None:
            command.delivered_at = now
        answer.append({**command.payload, "id": command.id, "kind": command.kind})
    return answer


def _own_command(session: Session, robot: Robot, command_id: int) -> RobotCommand:
    command = session.get(RobotCommand, command_id)
    if command is None or command.robot_id != robot.id:
        raise NotFound(f"command {command_id} is not robot {robot.name}'s")
    return command


def ack_command(
    session: Session, robot: Robot, command_id: int, result: dict[str, Any] | None
) -> RobotCommand:
    command = _own_command(session, robot, command_id)
    if command.acked_at is None:
        command.acked_at = utcnow()
        command.result = result
    return command


def reap(session: Session, settings: ServerSettings) -> list[Robot]:
    """Robots silent past the heartbeat timeout go offline; their jobs are host errors.

    Silence counts only while an API process was serving: a robot cannot be heard
    while no API is up, so an API outage blames no robot and loses no job
    (``api_liveness``). After an outage, every robot gets a full timeout to be heard.
    """
    deadline = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s)
    serving = api_liveness.serving_since(session, settings)
    if serving is None or serving > deadline:
        return []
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
            assert robot.last_heartbeat_at is not None
            silent_s = (utcnow() - robot.last_heartbeat_at).total_seconds()
            alerts.robot_offline(session, robot, robot.current_job_id, silent_s, settings)
        if job is not None and job.state in ACTIVE_STATES:
            # offline by now: its job claimed ahead goes back to the queue
            record_host_error(
                session, job, robot, f"robot {robot.name} stopped sending heartbeats", settings
            )
        robot.current_job_id = None
        claim_ahead.end_of_current(session, robot)
        for queued in dispatched:
            # sent to the robot's queue but never claimed: give it to another robot
            queued.robot_id = None
            queued.dispatched_at = None
    return list(silent)

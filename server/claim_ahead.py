"""Claim ahead: a busy robot's next job, claimed while its current job ends, so that the
robot goes from one job's end to the next one's first action without waiting for a
fetch, a build or a policy start (docs/architecture.md, "Claim ahead").

::

    job N's last episode runs      -> POST /internal/robots/NAME/claim-next  (claim_next)
      the scheduler's pick for this robot (prefetch.expected_jobs: dispatch's rules),
      skipping a job that an idle robot could start now
      -> job N+1: queued -> preparing, robot.next_job_id = N+1; the worker prepares it
         and starts its policy, but the robot waits for N's end
    job N ends (its final state)   -> robots.free_robot -> end_of_current:
      robot still in service       -> N+1 is the robot's current job; the robot stays busy
      draining, deactivated (a failed self-test), offline
                                   -> N+1 handed back: preparing -> queued, the same
                                      attempt, no host error (it never touched the robot)
    N+1 ends while N runs          -> next_job_id cleared (a failed build, a cancel)

The worker asks (a heartbeat) whether N+1 is its current job before it moves the robot
for it, so that a hand-back is never run by mistake.
"""

from __future__ import annotations

from typing import TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, JobStatus

from .dispatch import idle_robots, lock_round, may_run, running_counts
from .job_states import transition
from .models import Job, Robot, RobotState, User, utcnow
from .prefetch import expected_jobs
from .robot_states import record_event
from .settings import ServerSettings

#: queued jobs looked at per claim: the first expected ones an idle robot cannot take
_LOOK_AHEAD = 5

_Row = TypeVar("_Row", Job, Robot)


def claim_next(session: Session, settings: ServerSettings, robot: Robot) -> tuple[Job | None, str]:
    """The job ``robot`` runs after its current one, claimed now; or None and why not.
    Asking again returns the same job (a retry after a lost answer)."""
    lock_round(session)
    # read again under the lock: a claim answered meanwhile (a retry racing the first
    # try) has set next_job_id
    robot = _locked(session, Robot, robot.id)
    if robot.next_job_id is not None:
        claimed = session.get(Job, robot.next_job_id)
        if claimed is not None and claimed.state in ACTIVE_STATES:
            return claimed, "claimed before"
    if robot.state is not RobotState.BUSY or robot.current_job_id is None:
        return None, f"robot {robot.name} is {robot.state.value}, without a job to follow"
    current = session.get(Job, robot.current_job_id)
    if current is None or current.state not in ACTIVE_STATES:
        return None, f"robot {robot.name}'s current job has ended"
    idle = idle_robots(session, settings)
    running = running_counts(session)
    for candidate in expected_jobs(session, settings, robot, _LOOK_AHEAD):
        startable_now = running.get(candidate.user_id, 0) < settings.max_running_jobs_per_user
        if (
            startable_now
            and candidate.robot_id is None
            and any(may_run(candidate, r) for r in idle)
        ):
            continue  # it can start now elsewhere; the dispatcher gives it there
        job = _locked(session, Job, candidate.id)
        if (
            job.state is not JobStatus.QUEUED
            or job.robot_id not in (None, robot.id)
            or job.cancel_requested
        ):
            continue
        now = utcnow()
        transition(
            session, job, JobStatus.PREPARING, data={"robot": robot.name, "claimed_ahead": True}
        )
        job.robot_id = robot.id
        job.dispatched_at = now
        job.progress_episode = 0
        job.progress_step = 0
        robot.next_job_id = job.id
        user = session.get(User, job.user_id)
        if user is not None:
            user.last_served_at = now
        record_event(
            session, robot, "claimed_ahead", by="worker", data={"job": job.id, "after": current.id}
        )
        return job, "claimed"
    return None, "no queued job for this robot that an idle robot could not start now"


def _locked(session: Session, model: type[_Row], row_id: int) -> _Row:
    """The row as the database has it now, locked until the commit (PostgreSQL)."""
    return session.scalars(
        select(model)
        .where(model.id == row_id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).one()


def end_of_current(session: Session, robot: Robot) -> bool:
    """``robot``'s current job has just ended (its ``current_job_id`` cleared): its next
    job becomes the current one, if the robot is still in service; otherwise the next
    job goes back to the queue. True when the robot has a current job again."""
    if robot.next_job_id is None:
        return False
    follower = session.get(Job, robot.next_job_id)
    robot.next_job_id = None
    if follower is None or follower.state not in ACTIVE_STATES:
        return False
    if robot.state is RobotState.BUSY:
        robot.current_job_id = follower.id
        return True
    reason = f"robot {robot.name} went {robot.state.value} before it started"
    if follower.cancel_requested:
        transition(session, follower, JobStatus.CANCELLED, reason=f"cancelled; {reason}")
    else:
        hand_back(session, follower, reason)
    return False


def hand_back(session: Session, job: Job, reason: str) -> None:
    """A job claimed ahead that never reached its robot goes back to the queue, as if
    never claimed: the same attempt (it has not run), no host error counted, any robot
    may take it. Its worker sends nothing more of it (``worker/claim_ahead.py``)."""
    transition(session, job, JobStatus.QUEUED, reason=f"handed back: {reason}")
    job.robot_id = None
    job.started_at = None
    job.dispatched_at = None

"""The job state machine: the allowed transitions, and the one function that writes
a job's state.

::

    queued -> preparing -> running -> self_test -> succeeded | failed | cancelled | timed_out
       |          \\___________\\___________\\-> failed | host_error | cancelled | timed_out
       \\-> cancelled                           host_error -> queued (retry) | failed
              preparing -> queued: claimed ahead, handed back before it reached its robot

``failed`` is the user's (build error, crash, bad action); ``host_error`` is ours
(robot, self-test, sandbox, worker lost) and is retried on another robot. A job
claimed ahead goes back to ``queued`` when its robot left service first (claim_ahead.py).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, FINAL_STATES, JobStatus

from . import collection_tally, videos
from .models import Job, JobEvent, utcnow

S = JobStatus
ALLOWED_TRANSITIONS: dict[JobStatus, frozenset[JobStatus]] = {
    S.QUEUED: frozenset({S.PREPARING, S.CANCELLED}),
    # preparing -> queued: a job claimed ahead handed back before it reached its robot
    S.PREPARING: frozenset({S.QUEUED, S.RUNNING, S.FAILED, S.HOST_ERROR, S.CANCELLED, S.TIMED_OUT}),
    S.RUNNING: frozenset(
        {S.SELF_TEST, S.SUCCEEDED, S.FAILED, S.HOST_ERROR, S.CANCELLED, S.TIMED_OUT}
    ),
    S.SELF_TEST: frozenset({S.SUCCEEDED, S.FAILED, S.HOST_ERROR, S.CANCELLED, S.TIMED_OUT}),
    S.HOST_ERROR: frozenset({S.QUEUED, S.FAILED}),
    S.SUCCEEDED: frozenset(),
    S.FAILED: frozenset(),
    S.CANCELLED: frozenset(),
    S.TIMED_OUT: frozenset(),
}
__all__ = ["ACTIVE_STATES", "ALLOWED_TRANSITIONS", "FINAL_STATES", "can_transition", "transition"]


class IllegalTransition(ValueError):
    def __init__(self, job_id: int, current: JobStatus, target: JobStatus) -> None:
        super().__init__(f"job {job_id}: {current.value} -> {target.value} is not allowed")
        self.current = current
        self.target = target


def can_transition(current: JobStatus, target: JobStatus) -> bool:
    return target in ALLOWED_TRANSITIONS[current]


def transition(
    session: Session,
    job: Job,
    target: JobStatus,
    *,
    reason: str | None = None,
    data: dict[str, Any] | None = None,
) -> None:
    """Move ``job`` to ``target``: state, timestamps and a state event, together.

    The only writer of ``Job.state``. Refuses a move the map does not allow. Takes the
    caller's session and does not commit it.
    """
    current = job.state
    if not can_transition(current, target):
        raise IllegalTransition(job.id, current, target)
    now = utcnow()
    job.state = target
    job.state_changed_at = now
    if target is S.QUEUED:
        job.queued_at = now
    elif target is S.PREPARING:
        job.started_at = now
    elif target in FINAL_STATES:
        job.finished_at = now
        videos.settle_at_job_end(job, current)
    if reason is not None and target in (S.FAILED, S.HOST_ERROR, S.CANCELLED, S.TIMED_OUT):
        job.error = reason
    event = {"from": current.value, "to": target.value}
    if reason is not None:
        event["reason"] = reason
    if data:
        event.update(data)
    session.add(JobEvent(job_id=job.id, kind="state", data=event))
    if target in FINAL_STATES:
        collection_tally.count_job(session, job)

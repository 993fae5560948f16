"""Which queued jobs a busy robot will most likely run next, so that its worker can fetch
and build them while its current job runs (the worker's prefetch).

Read-only and advisory: nothing is reserved, and the scheduler (``dispatch.assign``,
whose rules ``may_run``, ``running_counts`` and ``FAIR_SHARE_ORDER`` are shared here) still
decides. The guess follows those rules as they would apply when this
robot becomes idle: first a job already dispatched to it but not yet claimed, then the
users in fair-share order (least recently served first, each user's jobs in submission
order, one job per user per round), skipping jobs pinned to another robot or excluded
from this one, and users at the running-jobs limit (not counting this robot's current
job, which will have ended). Another robot may become idle first and take a job
guessed here: the worker's build then simply stays in its cache.
"""

from __future__ import annotations

from collections import defaultdict

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .dispatch import FAIR_SHARE_ORDER, may_run, running_counts
from .models import Job, Robot, User
from .settings import ServerSettings

#: queued jobs looked at per question; beyond them a guess is worth nothing anyway
_SCAN = 200


def expected_jobs(
    session: Session, settings: ServerSettings, robot: Robot, limit: int
) -> list[Job]:
    """Up to ``limit`` queued jobs, in the order ``robot`` is expected to run them."""
    mine = list(
        session.scalars(
            select(Job)
            .where(Job.state == JobStatus.QUEUED, Job.robot_id == robot.id)
            .order_by(Job.id)
            .limit(limit)
        ).all()
    )
    if len(mine) >= limit:
        return mine
    queued = session.scalars(
        select(Job)
        .where(Job.state == JobStatus.QUEUED, Job.robot_id.is_(None))
        .order_by(Job.id)
        .limit(_SCAN)
    ).all()
    by_user: dict[int, list[Job]] = defaultdict(list)
    for job in queued:
        if may_run(job, robot):
            by_user[job.user_id].append(job)
    if not by_user:
        return mine
    running = running_counts(session, list(by_user))
    if robot.current_job_id is not None:
        current = session.get(Job, robot.current_job_id)
        if current is not None and current.user_id in running:
            running[current.user_id] -= 1
    users = session.execute(
        select(User.id).where(User.id.in_(list(by_user))).order_by(*FAIR_SHARE_ORDER)
    ).scalars()
    order = list(users)
    expected = list(mine)
    while order and len(expected) < limit:
        for user_id in list(order):
            if len(expected) >= limit:
                break
            if (
                running.get(user_id, 0) >= settings.max_running_jobs_per_user
                or not by_user[user_id]
            ):
                order.remove(user_id)
                continue
            # not counted as running: this robot runs its expected jobs one after another
            expected.append(by_user[user_id].pop(0))
    return expected

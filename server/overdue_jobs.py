"""A running job whose robot never sends its end: the server ends it by its own clock.

The worker stops a job at its wall time and sends the end, and keeps it on the robot PC
until the server has it (``worker/job_end.py``): resent while it runs, and at its next
start. A robot that keeps its heartbeat but never delivers (the end lost with the PC's
disk, a worker wedged after the episode) would otherwise hold its job ``running`` and the
robot busy forever, with nobody told. So the dispatcher's round ends a job that is active
``job_end_grace_s`` past its wall time as a host error (retried elsewhere, as any host
error), takes its robot out of service and alerts the operators: a robot that lost track
of a job is looked at before it gets another.

Time counts only while an API process serves, as the reaper's does (``api_liveness``): a
worker cannot deliver while no API is up, and after an outage it gets the whole grace.
"""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, RobotState

from . import alerts, api_liveness
from .models import Job, Robot, utcnow
from .robot_states import set_state
from .robots import record_host_error
from .settings import ServerSettings


def end_overdue(session: Session, settings: ServerSettings) -> list[Job]:
    """End every active job past its wall time and the grace (a host error); returns
    them."""
    now = utcnow()
    serving = api_liveness.serving_since(session, settings)
    if serving is None or serving > now - timedelta(seconds=settings.job_end_grace_s):
        return []
    active = session.scalars(
        select(Job).where(Job.state.in_(ACTIVE_STATES), Job.started_at.is_not(None))
    ).all()
    ended = []
    for job in active:
        assert job.started_at is not None
        grace = timedelta(seconds=job.wall_time_s + settings.job_end_grace_s)
        if job.started_at + grace > now:
            continue
        robot = None if job.robot_id is None else session.get(Robot, job.robot_id)
        name = "its robot" if robot is None else f"robot {robot.name}"
        reason = (
            f"{name} sent no end of the job within its wall time ({job.wall_time_s:g} s) "
            f"and {settings.job_end_grace_s:g} s more"
        )
        record_host_error(session, job, robot, reason, settings)
        if robot is not None:
            if robot.state not in (RobotState.OFFLINE, RobotState.DEACTIVATED):
                set_state(robot, RobotState.DEACTIVATED, reason=reason, by="server")
            alerts.job_overdue(session, robot, job, reason, settings)
        ended.append(job)
    return ended

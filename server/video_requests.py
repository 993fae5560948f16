"""Videos asked for an old job: the robot that ran it renders them from the job's
episode log, which it downloads from the server (``worker/commands.py``,
``render_videos``), as it would have after the job.

The job must be final and have its log (``episodes.hdf5``) among its last attempt's
artifacts; a job whose videos are on their way, or there, is refused. The request is a
robot command: it waits for the robot to be online, like an operator's self-test.
"""

from __future__ import annotations

from sqlalchemy import ColumnElement, func, select
from sqlalchemy.orm import Session

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.policy_interface.protocol.names import FINAL_STATES, VideoState

from . import videos
from .artifacts import list_artifacts
from .errors import Conflict, QuotaExceeded
from .models import Job, JobEvent, Robot, User
from .robots import add_command
from .settings import ServerSettings

RENDER_VIDEOS = "render_videos"


def _videos_to_come(session: Session, *where: ColumnElement[bool]) -> int:
    """Ended jobs (matching ``where``) whose videos are still to come."""
    count: int = (
        session.scalar(
            select(func.count()).where(
                Job.state.in_(FINAL_STATES),
                Job.video_state.in_([VideoState.PENDING.value, VideoState.RENDERING.value]),
                *where,
            )
        )
        or 0
    )
    return count


def _check_backlog(session: Session, job: Job, robot: Robot, settings: ServerSettings) -> None:
    """A request beyond the owner's or the robot's videos still to come is refused (429):
    rendering takes a robot PC's idle time, and the next user's videos wait behind."""
    mine = _videos_to_come(session, Job.user_id == job.user_id)
    if mine >= settings.max_video_requests_per_user:
        raise QuotaExceeded(
            f"{mine} of your jobs' videos are still to come (at most "
            f"{settings.max_video_requests_per_user}); ask again once some are ready"
        )
    backlog = _videos_to_come(session, Job.robot_id == robot.id)
    if backlog >= settings.max_video_backlog_per_robot:
        raise QuotaExceeded(
            f"robot {robot.name} has {backlog} jobs' videos to render already (at most "
            f"{settings.max_video_backlog_per_robot}); ask again later"
        )


def request_videos(session: Session, job: Job, user: User, settings: ServerSettings) -> None:
    """Ask the robot that ran ``job`` (the user may see it) to render its videos.

    The job's row is locked first: of requests at the same moment one asks the robot,
    the others see its ``pending`` and are refused."""
    session.execute(select(Job.id).where(Job.id == job.id).with_for_update())
    session.refresh(job)
    if not job.state.is_final:
        raise Conflict(
            f"job {job.id} is {job.state.value}: its videos are rendered after its end "
            "(jobs of at most 8 episodes get them unless submitted with --no-video)"
        )
    current = videos.state_of(job)
    if current in (VideoState.PENDING, VideoState.RENDERING):
        raise Conflict(f"job {job.id}'s videos are {current.value} already")
    if current is VideoState.READY:
        raise Conflict(f"job {job.id} has its videos already (episode-000.mp4, ...)")
    robot = None if job.robot_id is None else session.get(Robot, job.robot_id)
    logs = [a for a in list_artifacts(session, job) if a.name == EPISODE_LOG_FILE]
    if robot is None or not logs or logs[0].attempt != job.attempt:
        raise Conflict(f"job {job.id} has no episode log ({EPISODE_LOG_FILE}): nothing to render")
    _check_backlog(session, job, robot, settings)
    job.video_state = VideoState.PENDING.value
    job.video_message = f"asked for by {user.name}; robot {robot.name} renders them"
    session.add(
        JobEvent(
            job_id=job.id,
            kind="video",
            data={"state": job.video_state, "message": job.video_message, "attempt": job.attempt},
        )
    )
    add_command(
        session, robot, RENDER_VIDEOS, {"job_id": job.id, "attempt": job.attempt}, by=user.name
    )

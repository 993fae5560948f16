"""Videos asked for an old job: the robot that ran it renders them from the job's
episode log, which it downloads from the server (``worker/commands.py``,
``render_videos``), as it would have after the job.

The job must be final and have its log (``episodes.hdf5``) among its last attempt's
artifacts; a job whose videos are on their way, or there, is refused. The request is a
robot command: it waits for the robot to be online, like an operator's self-test.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.policy_interface.protocol.names import VideoState

from . import videos
from .artifacts import list_artifacts
from .errors import Conflict
from .models import Job, JobEvent, Robot, User
from .robots import add_command

RENDER_VIDEOS = "render_videos"


def request_videos(session: Session, job: Job, user: User) -> None:
    """Ask the robot that ran ``job`` (the user may see it) to render its videos."""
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

"""A job's episode videos on the server: whether they were asked for, and where the
robot's rendering of them stands (``VideoState``).

The robot's worker renders them from the job's episode log after the job has ended, at
idle priority and never beside a realtime episode (``worker/video_spool.py``), so the
job is final before its videos exist. The videos themselves are ordinary artifacts of
the job's attempt (``episode-000.mp4``, ...), uploaded through the artifact route; this
module keeps the state the job page and ``trifinger-submit`` show.

::

    off                                  not asked for (the job says so, or it is big)
    pending -> rendering -> ready        the robot renders, then uploads every video
           \\-> unavailable <-/           no steps, the robot renders none, or it failed

A host-error retry starts again at ``pending``: the videos belong to the attempt whose
log they show. Videos a robot leaves without news for ``video_wait_s`` after the job's
end (the robot is gone, or its spool was lost) become ``unavailable`` too, so no job
shows "rendering" forever; the robot's late delivery still counts, and the researcher
may ask again (``video_requests.py``).
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.job_options import wants_videos
from trifinger_cluster.policy_interface.protocol.names import (
    FINAL_STATES,
    JobStatus,
    VideoState,
)

from .errors import Conflict, Invalid
from .models import Job, JobEvent, Robot, utcnow
from .settings import ServerSettings

#: the states in which the server waits for the robot's next report
_AWAITED = (VideoState.PENDING.value, VideoState.RENDERING.value)

#: the moves a robot's report may make
_NEXT: dict[VideoState, frozenset[VideoState]] = {
    VideoState.PENDING: frozenset({VideoState.RENDERING, VideoState.READY, VideoState.UNAVAILABLE}),
    VideoState.RENDERING: frozenset(
        {VideoState.RENDERING, VideoState.READY, VideoState.UNAVAILABLE}
    ),
    # the server gave up waiting (``expire_overdue``), but the robot's videos still came
    VideoState.UNAVAILABLE: frozenset({VideoState.RENDERING, VideoState.READY}),
}


def initial_state(requested: bool | None, n_episodes: int) -> VideoState:
    return VideoState.PENDING if wants_videos(requested, n_episodes) else VideoState.OFF


def state_of(job: Job) -> VideoState:
    return VideoState(job.video_state)


def renders_videos(job: Job) -> bool:
    """What the robot's claim says: render this job's videos after it."""
    return state_of(job) is not VideoState.OFF


def restart_for_retry(job: Job) -> None:
    """A host error's retry: the next attempt's log gets videos of its own."""
    if renders_videos(job):
        job.video_state = VideoState.PENDING.value
        job.video_message = None


def settle_at_job_end(job: Job, previous: JobStatus) -> None:
    """The job has just become final: videos no robot will render are unavailable now,
    with why (never ran; or its last attempt ended in a host error, whose log is not
    rendered). Otherwise the robot that ran it renders them."""
    if state_of(job) is not VideoState.PENDING:
        return
    if job.started_at is None:
        why = "the job never ran"
    elif previous is JobStatus.HOST_ERROR:
        why = "the job's last attempt ended in a host error"
    else:
        return
    job.video_state = VideoState.UNAVAILABLE.value
    job.video_message = why


def record_report(
    session: Session, job: Job, attempt: int, state: VideoState, message: str
) -> None:
    """A robot's report on the videos of ``job`` (already checked to be its own).
    Repeating the last report is a no-op, so a worker may resend after a lost answer."""
    if attempt != job.attempt:
        raise Conflict(
            f"job {job.id} is at attempt {job.attempt}, not {attempt}: the videos of an "
            "attempt that was retried are not kept"
        )
    if not job.state.is_final:
        raise Conflict(
            f"job {job.id} is {job.state.value}: videos are reported after the job's end"
        )
    if state is VideoState.PENDING or state is VideoState.OFF:
        raise Invalid(f"a robot reports rendering, ready or unavailable, not {state.value}")
    current = state_of(job)
    if current is state and (job.video_message or "") == message:
        return
    if state not in _NEXT.get(current, frozenset()):
        if current is VideoState.OFF:
            raise Conflict(f"job {job.id} asked for no videos")
        raise Conflict(
            f"job {job.id}'s videos are {current.value}; a report of {state.value} comes too late"
        )
    job.video_state = state.value
    job.video_message = message or None
    session.add(
        JobEvent(
            job_id=job.id,
            kind="video",
            data={"state": state.value, "message": message, "attempt": attempt},
        )
    )


def expire_overdue(
    session: Session, settings: ServerSettings, now: datetime | None = None
) -> list[Job]:
    """Ended jobs whose videos had no news from their robot for ``video_wait_s`` (since
    the job's end, or the robot's last report or the last request) are ``unavailable``
    now, with why and what to do. Takes the caller's session; no commit."""
    now = utcnow() if now is None else now
    cutoff = now - timedelta(seconds=settings.video_wait_s)
    last_news = (
        select(JobEvent.job_id, func.max(JobEvent.created_at).label("at"))
        .where(JobEvent.kind == "video")
        .group_by(JobEvent.job_id)
        .subquery()
    )
    overdue = session.scalars(
        select(Job)
        .outerjoin(last_news, last_news.c.job_id == Job.id)
        .where(
            Job.video_state.in_(_AWAITED),
            Job.state.in_(list(FINAL_STATES)),
            func.coalesce(last_news.c.at, Job.finished_at) < cutoff,
        )
        .with_for_update(of=Job)
    ).all()
    for job in overdue:
        robot = None if job.robot_id is None else session.get(Robot, job.robot_id)
        who = "its robot" if robot is None else f"robot {robot.name}"
        hours = settings.video_wait_s / 3600
        message = (
            f"{who} sent no news of the videos for {hours:g} h; they may still come, "
            f"or ask again with `trifinger-submit videos {job.id}`"
        )
        job.video_state = VideoState.UNAVAILABLE.value
        job.video_message = message
        session.add(
            JobEvent(
                job_id=job.id,
                kind="video",
                data={"state": job.video_state, "message": message, "attempt": job.attempt},
            )
        )
    return list(overdue)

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
log they show.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.job_options import wants_videos
from trifinger_cluster.policy_interface.protocol.names import JobStatus, VideoState

from .errors import Conflict, Invalid
from .models import Job, JobEvent

#: the moves a robot's report may make
_NEXT: dict[VideoState, frozenset[VideoState]] = {
    VideoState.PENDING: frozenset({VideoState.RENDERING, VideoState.READY, VideoState.UNAVAILABLE}),
    VideoState.RENDERING: frozenset(
        {VideoState.RENDERING, VideoState.READY, VideoState.UNAVAILABLE}
    ),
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

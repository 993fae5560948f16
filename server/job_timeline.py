"""A job's timeline: the states it went through with how long it spent in each, and
the steps of its videos after its end; read from the job's state and video events,
the one record of what happened."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import VideoState
from trifinger_cluster.policy_interface.protocol.researcher_api import (
    JobTimeline,
    TimelineEntry,
)

from .jobs import starts_attempt
from .models import Job, JobEvent, utcnow

_KINDS = ("state", "video")


def job_timeline(session: Session, job: Job, now: datetime | None = None) -> JobTimeline:
    now = now or utcnow()
    events = session.scalars(
        select(JobEvent)
        .where(JobEvent.job_id == job.id, JobEvent.kind.in_(_KINDS))
        .order_by(JobEvent.id)
    ).all()
    attempt = 1
    states: list[TimelineEntry] = []
    videos: list[TimelineEntry] = []
    for event in events:
        data = event.data
        if event.kind == "video":
            videos.append(
                TimelineEntry(
                    kind="video",
                    state=str(data.get("state")),
                    attempt=int(data.get("attempt", attempt)),
                    at=event.created_at,
                    duration_s=None,
                    message=_text(data.get("message")),
                )
            )
            continue
        if starts_attempt(data):
            attempt += 1
        states.append(
            TimelineEntry(
                kind="state",
                state=str(data.get("to")),
                attempt=attempt,
                at=event.created_at,
                duration_s=None,
                message=_text(data.get("reason")),
                robot=_text(data.get("robot")),
            )
        )
    videos_going_on = bool(videos) and not VideoState(videos[-1].state).is_settled
    entries = _timed(states, not job.state.is_final, now) + _timed(videos, videos_going_on, now)
    return JobTimeline(job_id=job.id, state=job.state, entries=entries)


def _timed(steps: list[TimelineEntry], going_on: bool, now: datetime) -> list[TimelineEntry]:
    """Each step lasts until the next one; the last one until ``now`` while it is
    ``going_on`` (then it is the current one), else it has no duration."""
    timed = []
    for i, step in enumerate(steps):
        last = i == len(steps) - 1
        end = (now if going_on else None) if last else steps[i + 1].at
        duration = None if end is None else max(0.0, (end - step.at).total_seconds())
        timed.append(step.model_copy(update={"duration_s": duration, "current": last and going_on}))
    return timed


def _text(value: object) -> str | None:
    return value if isinstance(value, str) and value else None

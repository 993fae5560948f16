"""A job's timeline: the states it went through with how long it spent in each, and
the steps of its videos after its end; read from the job's state and video events,
the one record of what happened."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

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
    states: list[dict[str, object]] = []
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
                    message=data.get("message") or None,
                )
            )
            continue
        if starts_attempt(data):
            attempt += 1
        states.append(
            {
                "state": str(data.get("to")),
                "attempt": attempt,
                "at": event.created_at,
                "message": data.get("reason"),
                "robot": data.get("robot"),
            }
        )
    entries: list[TimelineEntry] = []
    for i, entry in enumerate(states):
        at = entry["at"]
        assert isinstance(at, datetime)
        last = i == len(states) - 1
        if not last:
            following = states[i + 1]["at"]
            assert isinstance(following, datetime)
            duration: float | None = (following - at).total_seconds()
        else:
            duration = None if job.state.is_final else (now - at).total_seconds()
        entries.append(
            TimelineEntry(
                kind="state",
                state=str(entry["state"]),
                attempt=int(entry["attempt"]),  # type: ignore[call-overload]
                at=at,
                duration_s=None if duration is None else max(0.0, duration),
                current=last and not job.state.is_final,
                message=entry["message"] if isinstance(entry["message"], str) else None,
                robot=entry["robot"] if isinstance(entry["robot"], str) else None,
            )
        )
    # video steps: each lasts until the next one
    for i, video in enumerate(videos):
        end = videos[i + 1].at if i + 1 < len(videos) else None
        settled = video.state in ("ready", "unavailable")
        duration = (end - video.at).total_seconds() if end else None
        if end is None and not settled:
            duration = (now - video.at).total_seconds()
        entries.append(
            video.model_copy(
                update={"duration_s": duration, "current": end is None and not settled}
            )
        )
    return JobTimeline(job_id=job.id, state=job.state, entries=entries)

"""Public job routes: submit, list, read, cancel, live events, artifacts."""

from __future__ import annotations

import functools
import json
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Query, Request, status
from fastapi.responses import FileResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .. import artifacts as artifact_service
from .. import jobs as job_service
from ..errors import refusals
from ..event_hub import JobEventHub
from ..job_states import FINAL_STATES
from ..job_timeline import job_timeline
from ..models import JobEvent, User
from ..schemas import (
    ArtifactPublic,
    ArtifactsPublic,
    EventPublic,
    JobCreate,
    JobPublic,
    JobsPublic,
    JobSubmitted,
    JobTimeline,
)
from ..video_requests import request_videos
from .deps import (
    BearerDep,
    CurrentUser,
    DatabaseDep,
    SessionDep,
    SettingsDep,
    StoreDep,
    WriteSessionDep,
    user_of,
)
from .inputs import BeforeId, Id, LastEventId, Offset, OptionalIdQuery, StrictJSONRoute

router = APIRouter(
    prefix="/jobs", tags=["jobs"], route_class=StrictJSONRoute, responses=refusals(401)
)

#: A stream sleeps until the job has news (server/event_hub.py), at most this long: then
#: it sends a keep-alive comment (and reads anyway).
_EVENT_KEEPALIVE_S = 15.0
#: At most this many events are read at a time.
_EVENTS_PER_POLL = 500


def _user_in(session: SessionDep | WriteSessionDep, user: User) -> User:
    merged = session.get(User, user.id)
    assert merged is not None
    return merged


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobSubmitted,
    operation_id="submit_job",
    responses=refusals(413, 422, 429),
)
def submit_job(
    body: JobCreate, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> JobSubmitted:
    job = job_service.submit_job(session, _user_in(session, user), body, settings)
    session.flush()
    position = job_service.QueueSnapshot(session).position(job)
    return JobSubmitted(id=job.id, state=job.state, queue_position=position or 0)


@router.get("", response_model=JobsPublic, operation_id="list_jobs", responses=refusals(422))
def list_jobs(
    session: SessionDep,
    user: CurrentUser,
    settings: SettingsDep,
    state: JobStatus | None = None,
    user_name: str | None = Query(default=None, alias="user"),
    before_id: BeforeId = None,
    offset: Annotated[Offset, Query(description="Rows to skip; not with before_id")] = 0,
    limit: int = Query(default=50, ge=1, le=500),
) -> JobsPublic:
    """Newest first. The next page: ``before_id`` = this page's ``next_before_id``, which
    neither repeats nor misses a job while new ones arrive (an ``offset`` shifts)."""
    page = job_service.list_jobs(session, user, state, user_name, limit, before_id, offset)
    queue = job_service.QueueSnapshot(session)
    return JobsPublic(
        data=job_service.jobs_public(session, page.jobs, queue, settings),
        count=page.count,
        next_before_id=page.next_before_id,
    )


@router.get(
    "/{job_id}", response_model=JobPublic, operation_id="get_job", responses=refusals(404, 422)
)
async def get_job(
    job_id: Id, credentials: BearerDep, db: DatabaseDep, settings: SettingsDep
) -> JobPublic:
    # the hottest GET: the token check and the job in one session and one thread hop
    def read() -> JobPublic:
        with db.read() as session:
            user = user_of(session, credentials, settings)
            job = job_service.get_job(session, user, job_id)
            return job_service.job_public(job, job_service.QueueSnapshot(session), settings)

    return await run_in_threadpool(read)


@router.get(
    "/{job_id}/timeline",
    response_model=JobTimeline,
    operation_id="job_timeline",
    responses=refusals(404, 422),
)
def get_job_timeline(job_id: Id, session: SessionDep, user: CurrentUser) -> JobTimeline:
    """The states the job went through, with how long it was in each, and its videos'."""
    return job_timeline(session, job_service.get_job(session, user, job_id))


@router.post(
    "/{job_id}/videos",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    operation_id="request_job_videos",
    responses=refusals(404, 409, 422, 429),
)
def request_job_videos(
    job_id: Id, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> JobPublic:
    """Render an ended job's episode videos now (it had none: too many episodes,
    ``--no-video``, or they failed): the robot that ran it renders them from its log.
    429 while too many of the user's or the robot's videos are still to come."""
    job = job_service.get_job(session, _user_in(session, user), job_id)
    request_videos(session, job, user, settings)
    return job_service.job_public(job)


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    operation_id="cancel_job",
    responses=refusals(404, 409, 422),
)
def cancel_job(job_id: Id, session: WriteSessionDep, user: CurrentUser) -> JobPublic:
    job = job_service.cancel_job(session, _user_in(session, user), job_id)
    return job_service.job_public(job)


@router.get("/{job_id}/events", operation_id="job_events", responses=refusals(404, 422))
async def job_events(
    job_id: Id,
    request: Request,
    db: DatabaseDep,
    user: CurrentUser,
    after: Annotated[Offset, Query(description="Only events with a larger id")] = 0,
    last_event_id: LastEventId = None,
) -> StreamingResponse:
    """Server-sent events: state changes (with the attempt they belong to), progress and
    log lines, until the job ends."""
    last_id = after if last_event_id is None else last_event_id
    with db.read() as session:
        job_service.get_job(session, user, job_id)
        attempts = job_service.AttemptCounter(session, job_id, last_id)

    hub: JobEventHub = request.app.state.event_hub

    async def stream() -> AsyncIterator[str]:
        nonlocal last_id
        with hub.subscribe(job_id) as news:  # before the first read: no event slips by
            while True:
                events, state = await hub.read_shared(
                    job_id, last_id, functools.partial(run_in_threadpool, read, last_id)
                )
                payloads = [
                    EventPublic(
                        id=e.id,
                        kind=e.kind,
                        created_at=e.created_at,
                        data=attempts.label(e.kind, e.data),
                    )
                    for e in events
                ]
                for event in payloads:
                    last_id = event.id
                    data = event.model_dump_json()
                    yield f"id: {event.id}\nevent: {event.kind}\ndata: {data}\n\n"
                if state in FINAL_STATES and not payloads:
                    yield f"event: end\ndata: {json.dumps({'state': state.value})}\n\n"
                    return
                if len(payloads) == _EVENTS_PER_POLL or state in FINAL_STATES:
                    continue  # more are waiting, or only the "end" is
                if await request.is_disconnected():
                    return
                # the hub wakes us when the job has events; the keep-alive re-reads anyway
                if not await news.wait(_EVENT_KEEPALIVE_S):
                    yield ": keep-alive\n\n"

    def read(after_id: int) -> tuple[list[JobEvent], JobStatus]:
        # shared by the streams of this job that read from the same id (read_shared):
        # the rows are detached and each stream labels them with its own attempt count
        with db.read() as session:
            events = job_service.events_after(session, job_id, after_id, _EVENTS_PER_POLL)
            job = job_service.get_job(session, user, job_id)
            session.expunge_all()
            return events, job.state

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


@router.get(
    "/{job_id}/artifacts",
    response_model=ArtifactsPublic,
    operation_id="list_artifacts",
    responses=refusals(404, 422),
)
def list_artifacts(
    job_id: Id,
    request: Request,
    session: SessionDep,
    user: CurrentUser,
    attempt: OptionalIdQuery = None,
) -> ArtifactsPublic:
    job = job_service.get_job(session, user, job_id)
    rows = artifact_service.list_artifacts(session, job, attempt)
    data = [
        ArtifactPublic(
            name=a.name,
            size=a.size,
            sha256=a.sha256,
            attempt=a.attempt,
            url=request.app.url_path_for("download_artifact", job_id=str(job_id), name=a.name)
            + f"?attempt={a.attempt}",
        )
        for a in rows
    ]
    return ArtifactsPublic(data=data, count=len(data))


@router.get(
    "/{job_id}/artifacts/{name}",
    name="download_artifact",
    operation_id="download_artifact",
    responses=refusals(404, 422),
)
def download_artifact(
    job_id: Id,
    name: str,
    session: SessionDep,
    user: CurrentUser,
    store: StoreDep,
    attempt: OptionalIdQuery = None,
) -> FileResponse:
    """The file; supports Range requests; its sha256 in the X-Checksum-Sha256 header."""
    job = job_service.get_job(session, user, job_id)
    artifact = artifact_service.get_artifact(session, job, name, attempt)
    path = store.path(job.id, artifact.attempt, artifact.name)
    return FileResponse(
        path,
        filename=artifact.name,
        headers={"X-Checksum-Sha256": artifact.sha256, "Accept-Ranges": "bytes"},
    )

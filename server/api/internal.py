"""Internal routes for robot workers, authenticated with a robot's own token.

A robot can act only on jobs dispatched to it; it holds no database credentials.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, status
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from sqlalchemy.exc import DBAPIError

from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import ClockMode, TaskName
from trifinger_cluster.policy_interface.protocol.robot_api import (
    ExpectedJob,
    ExpectedJobs,
    NextJobClaimed,
)

from .. import claim_ahead, prefetch, videos
from .. import robots as robot_service
from ..artifacts import (
    check_artifact_name,
    check_upload,
    database_full_error,
    get_artifact,
    record_artifact,
    storage_full,
    stored_artifact,
)
from ..data_collection import goal_offset
from ..errors import Forbidden, Invalid, refusals
from ..models import Job, Robot, RobotState
from ..schemas import (
    ArtifactStored,
    CommandAck,
    HeartbeatAnswer,
    JobClaimed,
    LogReport,
    ProgressReport,
    RobotRegister,
    SelfTestReportIn,
    StateReport,
    VideoReport,
)
from .deps import (
    CurrentRobot,
    DatabaseDep,
    SessionDep,
    SettingsDep,
    StoreDep,
    WriteSessionDep,
)
from .inputs import Id, IdQuery, OptionalIdQuery, StrictJSONRoute

router = APIRouter(
    prefix="/internal", tags=["internal"], route_class=StrictJSONRoute, responses=refusals(401)
)


#: a robot's name in a route's path
RobotName = Annotated[str, PathParam(max_length=64)]


def _robot_in(session: WriteSessionDep, robot: Robot) -> Robot:
    merged = session.get(Robot, robot.id)
    assert merged is not None
    return merged


@router.post(
    "/robots/register",
    response_model=HeartbeatAnswer,
    operation_id="register_robot",
    responses=refusals(413, 422),
)
def register(body: RobotRegister, session: WriteSessionDep, robot: CurrentRobot) -> HeartbeatAnswer:
    row = _robot_in(session, robot)
    row.backend = body.backend
    return _heartbeat_answer(session, row)


@router.post("/robots/heartbeat", response_model=HeartbeatAnswer, operation_id="robot_heartbeat")
def heartbeat(session: WriteSessionDep, robot: CurrentRobot) -> HeartbeatAnswer:
    return _heartbeat_answer(session, _robot_in(session, robot))


def _heartbeat_answer(session: WriteSessionDep, row: Robot) -> HeartbeatAnswer:
    """A sign of life recorded; the robot's current and next job, and its commands."""
    job = robot_service.heartbeat(session, row)
    follower = None if row.next_job_id is None else session.get(Job, row.next_job_id)
    return HeartbeatAnswer(
        robot=row.name,
        state=row.state.value,
        job_id=None if job is None else job.id,
        cancel_requested=bool(job is not None and job.cancel_requested),
        next_job_id=None if follower is None else follower.id,
        next_cancel_requested=bool(follower is not None and follower.cancel_requested),
        commands=robot_service.pending_commands(session, row),
    )


@router.get(
    "/robots/{name}/next",
    response_model=ExpectedJobs,
    operation_id="expected_jobs",
    responses=refusals(403, 422),
)
def expected_jobs(
    name: RobotName,
    session: SessionDep,
    settings: SettingsDep,
    robot: CurrentRobot,
    limit: Annotated[int, Query(ge=1, le=10)] = 2,
) -> ExpectedJobs:
    """The queued jobs this robot is expected to run next (read-only, a guess): its
    worker fetches and builds them while its current job runs."""
    if name != robot.name:
        raise Forbidden("a robot may ask only for its own next jobs")
    row = session.get(type(robot), robot.id)
    assert row is not None
    jobs = prefetch.expected_jobs(session, settings, row, limit)
    return ExpectedJobs(
        jobs=[
            ExpectedJob(id=j.id, task=TaskName(j.task), repository=j.repository, ref=j.ref)
            for j in jobs
        ]
    )


@router.post(
    "/robots/commands/{command_id}/ack",
    status_code=status.HTTP_204_NO_CONTENT,
    operation_id="ack_robot_command",
    responses=refusals(404, 413, 422),
)
def ack_command(
    command_id: Id, body: CommandAck, session: WriteSessionDep, robot: CurrentRobot
) -> None:
    """The worker ran (or refused) a command: it is not handed out again."""
    robot_service.ack_command(session, _robot_in(session, robot), command_id, body.result)


@router.post(
    "/jobs/{job_id}/claim",
    response_model=JobClaimed,
    operation_id="claim_job",
    responses=refusals(409, 422),
)
def claim(job_id: Id, session: WriteSessionDep, robot: CurrentRobot) -> JobClaimed:
    row = _robot_in(session, robot)
    return _claimed(robot_service.claim(session, row, job_id), row)


@router.post(
    "/robots/{name}/claim-next",
    response_model=NextJobClaimed,
    operation_id="claim_next_job",
    responses=refusals(403, 422),
)
def claim_next(
    name: RobotName,
    session: WriteSessionDep,
    settings: SettingsDep,
    robot: CurrentRobot,
) -> NextJobClaimed:
    """The job this busy robot runs after its current one, claimed now (queued ->
    preparing), so that its worker prepares it while the current job ends; asking again
    returns the same job. None while nothing is queued for it that an idle robot could
    not start now, or when the robot is not busy."""
    if name != robot.name:
        raise Forbidden("a robot may claim only its own next job")
    row = _robot_in(session, robot)
    job, reason = claim_ahead.claim_next(session, settings, row)
    return NextJobClaimed(job=None if job is None else _claimed(job, row), reason=reason)


def _claimed(job: Job, robot: Robot) -> JobClaimed:
    return JobClaimed(
        id=job.id,
        task=TaskName(job.task),
        repository=job.repository,
        ref=job.ref,
        n_episodes=job.n_episodes,
        episode_length=job.episode_length,
        clock=ClockMode(job.clock),
        attempt=job.attempt,
        wall_time_s=job.wall_time_s,
        robot_id=robot.id,
        goal_offset=goal_offset(job),
        action_noise=None if job.action_noise is None else ActionNoise(**job.action_noise),
        record_images=job.record_images,
        render_videos=videos.renders_videos(job),
    )


@router.post(
    "/jobs/{job_id}/state",
    status_code=status.HTTP_204_NO_CONTENT,
    operation_id="report_state",
    responses=refusals(404, 409, 413, 422),
)
def report_state(
    job_id: Id,
    body: StateReport,
    session: WriteSessionDep,
    robot: CurrentRobot,
    settings: SettingsDep,
) -> None:
    robot_service.report_state(
        session,
        _robot_in(session, robot),
        job_id,
        body.state,
        body.message,
        body.commit,
        body.results,
        settings,
    )


@router.post(
    "/jobs/{job_id}/progress",
    status_code=status.HTTP_204_NO_CONTENT,
    operation_id="report_progress",
    responses=refusals(404, 413, 422),
)
def report_progress(
    job_id: Id, body: ProgressReport, session: WriteSessionDep, robot: CurrentRobot
) -> None:
    robot_service.report_progress(session, _robot_in(session, robot), job_id, body.model_dump())


@router.post(
    "/jobs/{job_id}/logs",
    status_code=status.HTTP_204_NO_CONTENT,
    operation_id="report_logs",
    responses=refusals(404, 413, 422),
)
def report_logs(job_id: Id, body: LogReport, session: WriteSessionDep, robot: CurrentRobot) -> None:
    robot_service.report_logs(session, _robot_in(session, robot), job_id, body.lines)


@router.post(
    "/robots/self-test",
    status_code=status.HTTP_204_NO_CONTENT,
    operation_id="report_self_test",
    responses=refusals(404, 409, 413, 422),
)
def report_self_test(
    body: SelfTestReportIn,
    session: WriteSessionDep,
    robot: CurrentRobot,
    settings: SettingsDep,
    job_id: OptionalIdQuery = None,
    command_id: OptionalIdQuery = None,
) -> None:
    """A self-test after a job (``job_id``) or for an operator's command (``command_id``:
    a passing one run for a ``resume`` brings a deactivated robot back)."""
    row = _robot_in(session, robot)
    if job_id is not None:
        robot_service.own_job(session, row, job_id)
    robot_service.record_self_test(
        session,
        row,
        job_id,
        body.passed,
        body.summary,
        [check.model_dump(exclude_unset=True) for check in body.checks],
        settings=settings,
        command_id=command_id,
    )


@router.post(
    "/jobs/{job_id}/video",
    status_code=status.HTTP_204_NO_CONTENT,
    operation_id="report_video",
    responses=refusals(404, 409, 413, 422),
)
def report_video(
    job_id: Id, body: VideoReport, session: WriteSessionDep, robot: CurrentRobot
) -> None:
    """Where the rendering of an ended job's episode videos stands; the videos are the
    attempt's artifacts, uploaded before ``ready`` is reported."""
    job = robot_service.own_job(session, _robot_in(session, robot), job_id)
    videos.record_report(session, job, body.attempt, body.state, body.message)


@router.get(
    "/jobs/{job_id}/artifacts/{name}",
    operation_id="robot_download_artifact",
    response_class=FileResponse,
    responses={
        **refusals(404, 422),
        200: {"content": {"application/octet-stream": {}}, "description": "the file's bytes"},
    },
)
def robot_download_artifact(
    job_id: Id,
    name: str,
    attempt: IdQuery,
    session: SessionDep,
    robot: CurrentRobot,
    store: StoreDep,
) -> FileResponse:
    """A file of one of this robot's jobs (the episode log of an old job whose videos
    were asked for)."""
    job = robot_service.own_job(session, session.get(Robot, robot.id) or robot, job_id)
    artifact = get_artifact(session, job, name, attempt)
    return FileResponse(
        store.path(job.id, artifact.attempt, artifact.name),
        media_type="application/octet-stream",
        filename=artifact.name,
        headers={"X-Checksum-Sha256": artifact.sha256},
    )


@router.put(
    "/jobs/{job_id}/artifacts/{name}",
    response_model=ArtifactStored,
    operation_id="upload_artifact",
    responses={
        **refusals(404, 409, 422),
        507: {
            "description": "The artifact store is full (or its disk failed): "
            "nothing was kept; send the file again later."
        },
    },
)
async def upload_artifact(
    job_id: Id,
    name: str,
    attempt: IdQuery,
    request: Request,
    db: DatabaseDep,
    robot: CurrentRobot,
    store: StoreDep,
    settings: SettingsDep,
    x_checksum_sha256: str | None = Header(default=None),
) -> ArtifactStored:
    """A file of the job's current attempt, checked against its sha256. Once stored it is
    never replaced (the same bytes again are a no-op, other bytes 409); after the attempt
    is over, only the videos the job waits for are taken (409)."""
    check_artifact_name(name)

    # The database work runs in the thread pool, never on the event loop: a write waits
    # for SQLite's lock (up to its busy timeout), and the transaction holding it may need
    # the loop to finish (its request commits after the response is sent): a deadlock
    # that froze the whole API for the busy timeout.
    def check_attempt() -> str | None:
        """The stored artifact's sha256, if it is stored already."""
        with db.read() as session:
            job = robot_service.own_job(session, session.get(Robot, robot.id) or robot, job_id)
            if attempt != job.attempt:
                raise Invalid(f"job {job_id} is at attempt {job.attempt}, not {attempt}")
            stored = stored_artifact(session, job, attempt, name)
            check_upload(job, name, stored, x_checksum_sha256)
            return None if stored is None else stored.sha256

    def record(size: int, sha256: str) -> None:
        try:
            with db.write() as session:
                job = robot_service.own_job(session, session.get(Robot, robot.id) or robot, job_id)
                record_artifact(session, job, attempt, name, size, sha256)
        except DBAPIError as error:
            if storage_full(error):
                raise database_full_error(name) from None
            raise

    stored_sha256 = await run_in_threadpool(check_attempt)
    declared = request.headers.get("content-length", "")
    # checked before the file replaces a stored one (a mismatch keeps the old file); a full
    # disk is a 507 (retry later) and leaves nothing behind; listed only once complete
    size, sha256 = await store.save(
        job_id,
        attempt,
        name,
        request.stream(),
        settings.max_artifact_bytes,
        x_checksum_sha256,
        expected_size=int(declared) if declared.isdigit() and len(declared) < 19 else None,
        stored_sha256=stored_sha256,
    )
    await run_in_threadpool(record, size, sha256)
    return ArtifactStored(name=name, size=size, sha256=sha256)


__all__ = ["RobotState", "router"]

"""Job services: submit, read, list, cancel. Routes call these; they take the caller's
session and never commit it."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session, joinedload

from trifinger_cluster.policy_interface.job_status import JobStatus
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_ref,
    check_repository_url,
)
from trifinger_cluster.policy_interface.tasks import get_task

from .auth import may_see_all_jobs
from .errors import Conflict, Invalid, NotFound, QuotaExceeded
from .job_states import ACTIVE_STATES, transition
from .models import Job, JobEvent, Robot, RobotState, User
from .robots import set_robot_state
from .schemas import JobCreate, JobPublic, Progress
from .settings import ServerSettings


def submit_job(
    session: Session,
    user: User,
    request: JobCreate,
    settings: ServerSettings,
    evaluation_id: int | None = None,
    robot: Robot | None = None,
    check_quota: bool = True,
) -> Job:
    try:
        repository = check_repository_url(request.repository, settings.repository_policy())
        ref = check_ref(request.ref)
    except RepositoryUrlError as error:
        raise Invalid(str(error)) from None
    task = get_task(request.task)
    if check_quota:
        enforce_quota(session, user, settings)
    if robot is None and request.robot is not None:
        robot = session.scalar(select(Robot).where(Robot.name == request.robot))
        if robot is None:
            raise Invalid(f"robot {request.robot!r} does not exist; GET /api/v1/robots lists them")
    job = Job(
        user_id=user.id,
        state=JobStatus.QUEUED,
        task=task.name.value,
        repository=repository,
        ref=ref,
        n_episodes=request.n_episodes or task.default_episodes_per_job,
        episode_length=request.episode_length,
        clock=request.clock,
        requested_robot_id=None if robot is None else robot.id,
        evaluation_id=evaluation_id,
        wall_time_s=settings.job_wall_time_s,
        excluded_robot_ids=[],
    )
    session.add(job)
    session.flush()
    job.queued_at = job.created_at
    session.add(JobEvent(job_id=job.id, kind="state", data={"to": JobStatus.QUEUED.value}))
    return job


def enforce_quota(session: Session, user: User, settings: ServerSettings) -> None:
    counts: dict[JobStatus, int] = dict(
        session.execute(
            select(Job.state, func.count())
            .where(Job.user_id == user.id, Job.state.in_([JobStatus.QUEUED, *ACTIVE_STATES]))
            .group_by(Job.state)
        ).all()
    )
    queued = counts.get(JobStatus.QUEUED, 0)
    running = sum(counts.get(s, 0) for s in ACTIVE_STATES)
    if queued >= settings.max_queued_jobs_per_user:
        raise QuotaExceeded(
            f"you have {queued} queued jobs, the limit is {settings.max_queued_jobs_per_user} "
            f"({running} running); wait for some to start or cancel one"
        )


def get_job(session: Session, user: User, job_id: int) -> Job:
    """The job, if ``user`` may see it; another researcher's job is 404, not 403."""
    # owner and robot in the same query (job_public reads both): 1 query instead of 3
    job = session.get(Job, job_id, options=[joinedload(Job.user), joinedload(Job.robot)])
    if job is None or (job.user_id != user.id and not may_see_all_jobs(user)):
        raise NotFound(f"job {job_id} not found")
    return job


def list_jobs(
    session: Session,
    user: User,
    state: JobStatus | None,
    user_name: str | None,
    offset: int,
    limit: int,
) -> tuple[list[Job], int]:
    query = select(Job)
    if not may_see_all_jobs(user):
        query = query.where(Job.user_id == user.id)
    elif user_name is not None:
        query = query.join(User, Job.user_id == User.id).where(User.name == user_name)
    if state is not None:
        query = query.where(Job.state == state)
    count = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Job.id.desc()).offset(offset).limit(limit)).all()
    return list(rows), int(count)


def cancel_job(session: Session, user: User, job_id: int) -> Job:
    job = get_job(session, user, job_id)
    if job.state is JobStatus.QUEUED:
        _release_robot(session, job)
        transition(session, job, JobStatus.CANCELLED, reason=f"cancelled by {user.name}")
    elif job.state in ACTIVE_STATES:
        # The worker sees this in its next heartbeat answer, stops the policy, brings
        # the robot to zero torque, runs the self-test and reports "cancelled".
        job.cancel_requested = True
        session.add(
            JobEvent(job_id=job.id, kind="log", data={"line": f"cancel requested by {user.name}"})
        )
    elif job.state is not JobStatus.CANCELLED:
        raise Conflict(f"job {job_id} is already {job.state.value}")
    return job


def _release_robot(session: Session, job: Job) -> None:
    """A queued job dispatched but not claimed yet gives its robot back."""
    if job.robot_id is None:
        return
    robot = session.get(Robot, job.robot_id)
    # The dispatcher marks the robot busy but sets current_job_id only at the claim, so an
    # unclaimed job's robot has current_job_id None.
    if robot is not None and robot.current_job_id in (None, job.id):
        robot.current_job_id = None
        if robot.state is RobotState.BUSY:
            set_robot_state(robot, RobotState.IDLE, f"job {job.id} cancelled", "dispatcher")
    job.robot_id = None
    job.dispatched_at = None


class QueueSnapshot:
    """Estimates where a queued job stands, as the fair-share dispatcher serves them:
    one job per user in turn, least recently served user first. Costs one grouped query
    per snapshot and one indexed count per job, whatever the length of the queue. The
    grouped query runs on the first job that needs it (a queued, undispatched one), so a
    snapshot of finished jobs costs nothing."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self._loaded = False
        self.queued: dict[int, int] = {}
        self.rotation: list[int] = []

    def _load(self) -> None:
        self._loaded = True
        rows = self.session.execute(
            select(Job.user_id, func.count(), User.last_served_at)
            .join(User, Job.user_id == User.id)
            .where(Job.state == JobStatus.QUEUED, Job.robot_id.is_(None))
            .group_by(Job.user_id, User.last_served_at)
        ).all()
        self.queued = {user_id: int(n) for user_id, n, _ in rows}
        served = {u: (t.timestamp() if t is not None else 0.0) for u, _, t in rows}
        self.rotation = sorted(self.queued, key=lambda u: (served[u], u))

    def position(self, job: Job) -> int | None:
        if job.state is not JobStatus.QUEUED:
            return None
        if job.robot_id is not None:
            return 0  # dispatched: waiting for its robot to pick it up
        if not self._loaded:
            self._load()
        rank = (
            self.session.scalar(
                select(func.count()).where(
                    Job.user_id == job.user_id,
                    Job.state == JobStatus.QUEUED,
                    Job.robot_id.is_(None),
                    Job.id < job.id,
                )
            )
            or 0
        )
        if job.user_id not in self.queued:
            return 1
        turn = self.rotation.index(job.user_id)
        # Before this job: the user's own earlier jobs, and from every other user as many
        # jobs as turns come first (one more for those ahead in the rotation).
        ahead = sum(
            min(self.queued[u], rank + (1 if i < turn else 0))
            for i, u in enumerate(self.rotation)
            if u != job.user_id
        )
        return 1 + int(rank) + ahead


def job_public(job: Job, queue: QueueSnapshot | None = None) -> JobPublic:
    position = None if queue is None else queue.position(job)
    return JobPublic(
        id=job.id,
        user=job.user.name,
        state=job.state,
        task=job.task,
        repository=job.repository,
        ref=job.ref,
        commit=job.commit,
        robot=None if job.robot is None else job.robot.name,
        n_episodes=job.n_episodes,
        episode_length=job.episode_length,
        clock=job.clock,
        attempt=job.attempt,
        progress=Progress(
            episode=job.progress_episode,
            n_episodes=job.n_episodes,
            step=job.progress_step,
            episode_length=job.progress_episode_length,
        ),
        queue_position=position,
        error=job.error,
        results=job.results_summary,
        evaluation_id=job.evaluation_id,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )

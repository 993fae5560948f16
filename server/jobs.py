"""Job services: submit, read, list, cancel. Routes call these; they take the caller's
session and never commit it."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import bindparam, func, select
from sqlalchemy.orm import Session, joinedload, object_session

from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import API_PREFIX, ClockMode, JobStatus
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_ref,
    check_repository_url,
)
from trifinger_cluster.policy_interface.tasks import get_task

from . import videos
from .auth import may_see_all_jobs
from .errors import Conflict, Invalid, NotFound, QuotaExceeded
from .job_states import ACTIVE_STATES, transition
from .models import Job, JobEvent, Robot, RobotState, User
from .robot_states import UNAVAILABLE, set_state
from .schemas import AttemptPublic, JobCreate, JobPublic, Progress
from .settings import ServerSettings

#: States that end an attempt badly, and whose reason is the job's error while it is in them.
_ENDS_BADLY = frozenset(
    {JobStatus.FAILED, JobStatus.HOST_ERROR, JobStatus.CANCELLED, JobStatus.TIMED_OUT}
)
#: Characters of a robot's state reason quoted in a waiting reason (a self-test summary
#: can be long).
_ROBOT_REASON_CHARS = 200
RECORD_IMAGES_NEEDS_FAST_CLOCK = (
    "recording camera images needs the fast clock (clock: fast): rendering the three "
    "cameras takes longer than a realtime step has"
)


def submit_job(
    session: Session,
    user: User,
    request: JobCreate,
    settings: ServerSettings,
    evaluation_id: int | None = None,
    robot: Robot | None = None,
    check_quota: bool = True,
    collection_id: int | None = None,
) -> Job:
    try:
        repository = check_repository_url(request.repository, settings.repository_policy())
        ref = check_ref(request.ref)
    except RepositoryUrlError as error:
        raise Invalid(str(error)) from None
    task = get_task(request.task)
    if request.record_images and request.clock is not ClockMode.FAST:
        raise Invalid(RECORD_IMAGES_NEEDS_FAST_CLOCK)
    if check_quota:
        enforce_quota(session, user, settings)
    if robot is None and request.robot is not None:
        robot = session.scalar(select(Robot).where(Robot.name == request.robot))
        if robot is None:
            raise Invalid(
                f"robot {request.robot!r} does not exist; GET {API_PREFIX}/robots lists them"
            )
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
        action_noise=None if request.action_noise is None else request.action_noise.model_dump(),
        record_images=request.record_images,
        collection_id=collection_id,
        video_state=videos.initial_state(
            request.video, request.n_episodes or task.default_episodes_per_job
        ).value,
    )
    session.add(job)
    session.flush()
    job.queued_at = job.created_at
    session.add(JobEvent(job_id=job.id, kind="state", data={"to": JobStatus.QUEUED.value}))
    return job


def _queued_and_running(session: Session, user: User) -> tuple[int, int]:
    counts: dict[JobStatus, int] = dict(
        session.execute(
            select(Job.state, func.count())
            .where(Job.user_id == user.id, Job.state.in_([JobStatus.QUEUED, *ACTIVE_STATES]))
            .group_by(Job.state)
        ).all()
    )
    return counts.get(JobStatus.QUEUED, 0), sum(counts.get(s, 0) for s in ACTIVE_STATES)


def queue_room(session: Session, user: User, settings: ServerSettings) -> int:
    """How many more jobs ``user`` may have queued now (``max_queued_jobs_per_user``); a
    collection's jobs count as the user's own."""
    queued, _ = _queued_and_running(session, user)
    return max(0, settings.max_queued_jobs_per_user - queued)


def enforce_quota(session: Session, user: User, settings: ServerSettings) -> None:
    queued, running = _queued_and_running(session, user)
    if queued >= settings.max_queued_jobs_per_user:
        raise QuotaExceeded(
            f"you have {queued} queued jobs, the limit is {settings.max_queued_jobs_per_user} "
            f"({running} running); wait for some to start or cancel one"
        )


_JOB_WITH_OWNER_AND_ROBOT = (joinedload(Job.user), joinedload(Job.robot))


def get_job(session: Session, user: User, job_id: int) -> Job:
    """The job, if ``user`` may see it; another researcher's job is 404, not 403."""
    # owner and robot in the same query (job_public reads both): 1 query instead of 3
    job = session.get(Job, job_id, options=_JOB_WITH_OWNER_AND_ROBOT)
    if job is None or (job.user_id != user.id and not may_see_all_jobs(user)):
        raise NotFound(f"job {job_id} not found")
    return job


@dataclass(frozen=True)
class JobsPage:
    jobs: list[Job]
    #: the jobs that match the filters, on all pages together
    count: int
    #: the ``before_id`` of the next page; None on the last one
    next_before_id: int | None


def list_jobs(
    session: Session,
    user: User,
    state: JobStatus | None,
    user_name: str | None,
    limit: int,
    before_id: int | None = None,
    offset: int = 0,
) -> JobsPage:
    """Newest first. Page with ``before_id`` (keyset: jobs with a smaller id, so that a
    job submitted meanwhile never pushes one of the next page onto this one), or with
    ``offset`` (rows to skip), not both."""
    if before_id is not None and offset:
        raise Invalid(
            "page with before_id or with offset, not both: before_id (the next_before_id "
            "of the page before) neither repeats nor misses a job while new ones arrive"
        )
    query = select(Job)
    if not may_see_all_jobs(user):
        query = query.where(Job.user_id == user.id)
    elif user_name is not None:
        query = query.join(User, Job.user_id == User.id).where(User.name == user_name)
    if state is not None:
        query = query.where(Job.state == state)
    count = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    if before_id is not None:
        query = query.where(Job.id < before_id)
    # one row more than the page: whether there is a next page, without another count
    rows = list(session.scalars(query.order_by(Job.id.desc()).offset(offset).limit(limit + 1)))
    page = rows[:limit]
    return JobsPage(page, int(count), page[-1].id if len(rows) > limit else None)


def events_after(session: Session, job_id: int, after_id: int, limit: int) -> list[JobEvent]:
    """The job's events with an id above ``after_id``, oldest first."""
    query = (
        select(JobEvent)
        .where(JobEvent.job_id == job_id, JobEvent.id > after_id)
        .order_by(JobEvent.id)
        .limit(limit)
    )
    return list(session.scalars(query).all())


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
            set_state(robot, RobotState.IDLE, reason=f"job {job.id} cancelled", by="dispatcher")
    job.robot_id = None
    job.dispatched_at = None


#: built once (see _STATE_EVENTS below)
_QUEUED_PER_USER = (
    select(Job.user_id, func.count(), User.last_served_at)
    .join(User, Job.user_id == User.id)
    .where(Job.state == JobStatus.QUEUED, Job.robot_id.is_(None))
    .group_by(Job.user_id, User.last_served_at)
)
_QUEUED_BEFORE = select(func.count()).where(
    Job.user_id == bindparam("user_id"),
    Job.state == JobStatus.QUEUED,
    Job.robot_id.is_(None),
    Job.id < bindparam("job_id"),
)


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
        rows = self.session.execute(_QUEUED_PER_USER).all()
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
        rank = self.session.scalar(_QUEUED_BEFORE, {"user_id": job.user_id, "job_id": job.id}) or 0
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


# -- waiting for a robot out of service -----------------------------------------------------


def _stamp(value: datetime) -> str:
    return value.strftime("%Y-%m-%d %H:%M:%S UTC")


@dataclass(frozen=True)
class RobotWait:
    """A queued job that must run on one robot (an evaluation's: the goals are the
    robot's) while that robot is out of service."""

    job: Job
    robot: Robot

    @property
    def out_since(self) -> datetime:
        return self.robot.state_changed_at

    @property
    def since(self) -> datetime:
        """Since when the job has waited for the robot: the later of the job's (re)queueing
        and the robot's last change of state (a robot going from deactivated to offline
        restarts the clock: this never gives up early)."""
        queued = self.job.queued_at or self.job.created_at
        return max(queued, self.out_since)

    def deadline(self, settings: ServerSettings) -> datetime:
        return self.since + timedelta(seconds=settings.evaluation_robot_wait_s)

    def _robot_state(self) -> str:
        reason = (self.robot.state_reason or "").strip()
        if len(reason) > _ROBOT_REASON_CHARS:
            reason = reason[: _ROBOT_REASON_CHARS - 3] + "..."
        return f"{self.robot.state.value}: {reason}" if reason else f"{self.robot.state.value}"

    def reason(self, settings: ServerSettings | None) -> str:
        text = (
            f"waiting for {self.robot.name}, out of service ({self._robot_state()}) since "
            f"{_stamp(self.out_since)}"
        )
        if settings is not None and self.job.evaluation_id is not None:
            text += (
                f"; evaluation e{self.job.evaluation_id} counts this trial as missing if it "
                f"is not back by {_stamp(self.deadline(settings))}"
            )
        return text

    def expired_message(self, settings: ServerSettings) -> str:
        return (
            f"{self.robot.name} stayed out of service ({self._robot_state()}) since "
            f"{_stamp(self.out_since)}, longer than the {settings.evaluation_robot_wait_s:g} s "
            f"an evaluation waits for a robot; not run, evaluation e{self.job.evaluation_id} "
            "counts this trial as missing"
        )


def robot_wait(job: Job) -> RobotWait | None:
    """The robot the queued ``job`` waits for, if it may run only there and that robot is
    out of service; None otherwise (a job on the normal queue, or one already sent)."""
    if job.state is not JobStatus.QUEUED or job.robot_id is not None:
        return None
    robot = None if job.requested_robot_id is None else job.requested_robot
    if robot is None or robot.state not in UNAVAILABLE:
        return None
    return RobotWait(job, robot)


# -- attempts -----------------------------------------------------------------------------


def starts_attempt(data: dict[str, Any]) -> bool:
    """Whether a state event begins another attempt: the re-queue after a host error."""
    retry: bool = data.get("from") == JobStatus.HOST_ERROR.value
    return retry and data.get("to") == JobStatus.QUEUED.value


def current_error(job: Job) -> str | None:
    """The error of the job's current (or final) attempt: ``Job.error`` keeps the last
    reason written, which after a retry is an earlier attempt's."""
    return job.error if job.state in _ENDS_BADLY else None


@dataclass
class _Attempt:
    number: int
    state: JobStatus = JobStatus.QUEUED
    robot: str | None = None
    error: str | None = None
    started_at: datetime | None = None
    ended_at: datetime | None = None

    def public(self) -> AttemptPublic:
        return AttemptPublic(
            attempt=self.number,
            robot=self.robot,
            state=self.state,
            error=self.error,
            started_at=self.started_at,
            ended_at=self.ended_at,
        )


def attempt_history(events: Iterable[JobEvent]) -> list[AttemptPublic]:
    """A job's attempts from its state events (in order): the state events are the one
    record of what happened, so the history is read from them, not stored twice."""
    attempts = [_Attempt(1)]
    for event in events:
        if event.kind != "state":
            continue
        data = event.data
        if starts_attempt(data):
            attempts.append(_Attempt(attempts[-1].number + 1))
            continue
        if data.get("from") == JobStatus.HOST_ERROR.value:
            continue  # host_error -> failed is the job's end, not the attempt's
        current = attempts[-1]
        if data.get("to") == JobStatus.QUEUED.value:
            # a job claimed ahead, handed back before it reached its robot: not started
            current.robot, current.started_at = None, None
        current.state = JobStatus(data["to"])
        if current.state is JobStatus.PREPARING:
            current.robot = data.get("robot", current.robot)
            current.started_at = event.created_at
        if current.state in _ENDS_BADLY:
            current.error = data.get("reason")
        if current.state in _ENDS_BADLY or current.state is JobStatus.SUCCEEDED:
            current.ended_at = event.created_at
    return [a.public() for a in attempts]


# The hot GET's statements, built once: building a select() (coercing each clause) costs
# more CPU than SQLite takes to run it; SQLAlchemy caches only the compiled form.
_STATE_EVENTS = (
    select(JobEvent)
    .where(JobEvent.job_id.in_(bindparam("job_ids", expanding=True)), JobEvent.kind == "state")
    .order_by(JobEvent.id)
)


def _state_events(session: Session, job_ids: Sequence[int]) -> dict[int, list[JobEvent]]:
    found: dict[int, list[JobEvent]] = {job_id: [] for job_id in job_ids}
    if not job_ids:
        return found
    rows = session.scalars(_STATE_EVENTS, {"job_ids": list(job_ids)}).all()
    for event in rows:
        found[event.job_id].append(event)
    return found


class AttemptCounter:
    """Numbers a job's state events by attempt as they are streamed from ``after_id``
    on (the stream may start in the middle of the job's history)."""

    def __init__(self, session: Session, job_id: int, after_id: int) -> None:
        earlier = session.scalars(
            select(JobEvent.data).where(
                JobEvent.job_id == job_id, JobEvent.kind == "state", JobEvent.id <= after_id
            )
        ).all()
        self.attempt = 1 + sum(1 for data in earlier if starts_attempt(data))

    def label(self, kind: str, data: dict[str, Any]) -> dict[str, Any]:
        """The event's data, with ``attempt`` added to a state event."""
        if kind != "state":
            return data
        if starts_attempt(data):
            self.attempt += 1
        return {**data, "attempt": self.attempt}


# -- the public view ----------------------------------------------------------------------


def jobs_public(
    session: Session,
    jobs: Sequence[Job],
    queue: QueueSnapshot | None = None,
    settings: ServerSettings | None = None,
) -> list[JobPublic]:
    """``job_public`` of many jobs, with their attempts read in one query."""
    events = _state_events(session, [j.id for j in jobs])
    return [job_public(j, queue, settings, attempt_history(events[j.id])) for j in jobs]


def job_public(
    job: Job,
    queue: QueueSnapshot | None = None,
    settings: ServerSettings | None = None,
    attempts: list[AttemptPublic] | None = None,
) -> JobPublic:
    """The API's view of a job. ``settings`` add when an evaluation stops waiting for an
    out-of-service robot to the waiting reason; ``attempts`` are read if not given."""
    position = None if queue is None else queue.position(job)
    if attempts is None:
        session = object_session(job)
        assert session is not None, "job_public needs a job attached to a session"
        attempts = attempt_history(_state_events(session, [job.id])[job.id])
    wait = robot_wait(job)
    requested = None if job.requested_robot_id is None else job.requested_robot
    return JobPublic(
        id=job.id,
        user=job.user.name,
        state=job.state,
        task=job.task,
        repository=job.repository,
        ref=job.ref,
        commit=job.commit,
        robot=None if job.robot is None else job.robot.name,
        requested_robot=None if requested is None else requested.name,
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
        waiting_reason=None if wait is None else wait.reason(settings),
        error=current_error(job),
        attempts=attempts,
        results=job.results_summary,
        evaluation_id=job.evaluation_id,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        action_noise=None if job.action_noise is None else ActionNoise(**job.action_noise),
        record_images=job.record_images,
        collection_id=job.collection_id,
        video_state=videos.state_of(job),
        video_message=job.video_message,
    )

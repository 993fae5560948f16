"""Evaluations: one submission on K robots with each robot's fixed goals, as the
benchmark's protocol does (Push 6 robots x 8 goals = 48 trials, Lift 6 x 6 = 36)."""

from __future__ import annotations

import statistics

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import JobStatus, RobotBackendName
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_repository_url,
)
from trifinger_cluster.policy_interface.tasks import get_task

from .auth import may_see_all_jobs
from .errors import Invalid, NotFound
from .job_states import FINAL_STATES
from .jobs import QueueSnapshot, enforce_quota, jobs_public, robot_wait, submit_job
from .models import Evaluation, Job, Robot, RobotState, User
from .schemas import (
    EvaluationCreate,
    EvaluationPublic,
    EvaluationState,
    JobCreate,
    JobPublic,
    MetricSummary,
    TrialPublic,
    TrialStatus,
)
from .settings import ServerSettings

METRICS = ("success", "transient_success", "mean_momentary_success", "return")


#: robot states that count as in service: a campaign or evaluation on "every robot"
#: includes them (an offline robot's trials wait for it, as a drained one's would)
IN_SERVICE = (RobotState.IDLE, RobotState.BUSY, RobotState.OFFLINE)


def robots_in_service(session: Session) -> list[Robot]:
    return list(
        session.scalars(select(Robot).where(Robot.state.in_(IN_SERVICE)).order_by(Robot.name)).all()
    )


def measuring_robots_in_service(session: Session) -> list[Robot]:
    """The robots in service whose results say something about a policy: every one but
    the kinematic backend's (no physics), for a campaign or a collection by default."""
    return [r for r in robots_in_service(session) if r.backend != RobotBackendName.KINEMATIC]


def refuse_kinematic(robots: list[Robot], what: str) -> None:
    """A campaign's or a collection's robots must measure: refuse kinematic ones."""
    kinematic = [r.name for r in robots if r.backend == RobotBackendName.KINEMATIC]
    if kinematic:
        raise Invalid(
            f"robot {', '.join(map(repr, kinematic))} runs the kinematic backend (no physics, "
            f"no self-test): its results say nothing about a policy, so no {what} may use "
            "it; name robots on the simulator or real ones"
        )


def create_evaluation(
    session: Session, user: User, request: EvaluationCreate, settings: ServerSettings
) -> Evaluation:
    robots = robots_in_service(session)
    if len(robots) < request.n_robots:
        raise Invalid(
            f"an evaluation on {request.n_robots} robots needs {request.n_robots} robots in "
            f"service; the cluster has {len(robots)}"
        )
    try:
        repository = check_repository_url(request.repository, settings.repository_policy())
    except RepositoryUrlError as error:
        raise Invalid(str(error)) from None
    enforce_quota(session, user, settings)
    task = get_task(request.task)
    evaluation = Evaluation(
        user_id=user.id,
        task=task.name.value,
        repository=repository,
        ref=request.ref,
        n_robots=request.n_robots,
    )
    session.add(evaluation)
    session.flush()
    job = JobCreate(
        repository=request.repository,
        ref=request.ref,
        task=request.task,
        episode_length=request.episode_length,
        clock=request.clock,
    )
    for robot in robots[: request.n_robots]:
        submit_trial(session, user, evaluation, job, robot, settings)
    return evaluation


def submit_trial(
    session: Session,
    user: User,
    evaluation: Evaluation,
    request: JobCreate,
    robot: Robot,
    settings: ServerSettings,
) -> Job:
    """One robot's trial of ``evaluation``: a job that runs only on ``robot`` (its goals
    are the robot's) and is retried there after a host error. The quota was checked once
    for the whole evaluation."""
    return submit_job(
        session,
        user,
        request,
        settings,
        evaluation_id=evaluation.id,
        robot=robot,
        check_quota=False,
    )


def get_evaluation(session: Session, user: User, evaluation_id: int) -> Evaluation:
    evaluation = session.get(Evaluation, evaluation_id)
    if evaluation is None or (evaluation.user_id != user.id and not may_see_all_jobs(user)):
        raise NotFound(f"evaluation {evaluation_id} not found")
    return evaluation


def ended_by_host_errors(job: Job) -> bool:
    """Failed because every attempt ended in a host error: the last attempt is not
    followed by another (``robots.record_host_error``), so attempts == host errors."""
    return job.state is JobStatus.FAILED and job.host_errors >= job.attempt


def trial_status(job: Job) -> TrialStatus:
    """One robot's trial, from its job: only a succeeded job counts in the aggregate."""
    if job.robot_wait_expired_at is not None:
        return TrialStatus.MISSING
    if job.state is JobStatus.SUCCEEDED:
        return TrialStatus.SUCCEEDED
    if job.state is JobStatus.CANCELLED:
        return TrialStatus.CANCELLED
    if ended_by_host_errors(job):
        return TrialStatus.HOST_ERROR
    if job.state in FINAL_STATES:
        return TrialStatus.FAILED
    if job.state is JobStatus.QUEUED:
        return TrialStatus.WAITING if robot_wait(job) is not None else TrialStatus.QUEUED
    return TrialStatus.RUNNING


def missing_trials(evaluation_id: int) -> Select[Job]:
    """The jobs of an evaluation whose trial is missing, as a query."""
    return select(Job).where(
        Job.evaluation_id == evaluation_id, Job.robot_wait_expired_at.is_not(None)
    )


def _trial(job: Job, public: JobPublic) -> TrialPublic:
    robot = public.robot or public.requested_robot or "-"
    status = trial_status(job)
    reason = public.waiting_reason if status is TrialStatus.WAITING else public.error
    return TrialPublic(robot=robot, job_id=job.id, status=status, reason=reason)


def _aggregate(jobs: list[Job]) -> tuple[dict[str, MetricSummary], int]:
    """Mean ± std across the succeeded trials' robots, and their number of episodes."""
    per_robot: dict[str, list[float]] = {m: [] for m in METRICS}
    episodes = 0
    for job in jobs:
        summary = job.results_summary or {}
        if trial_status(job) is not TrialStatus.SUCCEEDED or not summary:
            continue
        episodes += int(summary.get("n_episodes", 0))
        for metric in METRICS:
            value = summary.get(metric)
            if isinstance(value, dict) and value.get("mean") is not None:
                per_robot[metric].append(float(value["mean"]))
    aggregate = {
        m: MetricSummary(
            mean=statistics.fmean(v) if v else None,
            std=statistics.pstdev(v) if len(v) > 1 else (0.0 if v else None),
        )
        for m, v in per_robot.items()
    }
    return aggregate, episodes


def evaluation_public(
    session: Session, evaluation: Evaluation, settings: ServerSettings | None = None
) -> EvaluationPublic:
    # one trial per robot: its newest job (a campaign's resume replaces a cancelled or
    # missing trial's job with a new one on the same robot)
    newest: dict[int | None, Job] = {}
    for job in session.scalars(
        select(Job).where(Job.evaluation_id == evaluation.id).order_by(Job.id)
    ):
        newest[job.requested_robot_id] = job
    jobs = sorted(newest.values(), key=lambda j: j.id)
    done = [j for j in jobs if j.state in FINAL_STATES]
    state = EvaluationState.FINISHED if len(done) == len(jobs) else EvaluationState.RUNNING
    public = jobs_public(session, jobs, QueueSnapshot(session), settings)
    trials = [_trial(job, view) for job, view in zip(jobs, public, strict=True)]
    aggregate, episodes = _aggregate(jobs)
    waiting = [t.reason for t in trials if t.status is TrialStatus.WAITING and t.reason]
    return EvaluationPublic(
        id=evaluation.id,
        task=evaluation.task,
        repository=evaluation.repository,
        ref=evaluation.ref,
        n_robots=evaluation.n_robots,
        jobs=public,
        trials=trials,
        state=state,
        n_trials=episodes,
        n_counted=sum(1 for t in trials if t.status is TrialStatus.SUCCEEDED),
        aggregate=aggregate,
        waiting_reason="; ".join(waiting) if waiting else None,
    )

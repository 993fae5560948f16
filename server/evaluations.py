"""Evaluations: one submission on K robots with each robot's fixed goals, as the
benchmark's protocol does (Push 6 robots x 8 goals = 48 trials, Lift 6 x 6 = 36)."""

from __future__ import annotations

import statistics

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_repository_url,
)
from trifinger_cluster.policy_interface.tasks import get_task

from .auth import may_see_all_jobs
from .errors import Invalid, NotFound
from .job_states import FINAL_STATES
from .jobs import QueueSnapshot, enforce_quota, job_public, submit_job
from .models import Evaluation, Job, Robot, RobotState, User
from .schemas import EvaluationCreate, EvaluationPublic, JobCreate, MetricSummary
from .settings import ServerSettings

METRICS = ("success", "transient_success", "mean_momentary_success", "return")


def create_evaluation(
    session: Session, user: User, request: EvaluationCreate, settings: ServerSettings
) -> Evaluation:
    robots = session.scalars(
        select(Robot)
        .where(Robot.state.in_([RobotState.IDLE, RobotState.BUSY, RobotState.OFFLINE]))
        .order_by(Robot.name)
    ).all()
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
    for robot in robots[: request.n_robots]:
        submit_job(
            session,
            user,
            JobCreate(
                repository=request.repository,
                ref=request.ref,
                task=request.task,
                episode_length=request.episode_length,
                clock=request.clock,
            ),
            settings,
            evaluation_id=evaluation.id,
            robot=robot,
            check_quota=False,
        )
    return evaluation


def get_evaluation(session: Session, user: User, evaluation_id: int) -> Evaluation:
    evaluation = session.get(Evaluation, evaluation_id)
    if evaluation is None or (evaluation.user_id != user.id and not may_see_all_jobs(user)):
        raise NotFound(f"evaluation {evaluation_id} not found")
    return evaluation


def evaluation_public(session: Session, evaluation: Evaluation) -> EvaluationPublic:
    jobs = session.scalars(
        select(Job).where(Job.evaluation_id == evaluation.id).order_by(Job.id)
    ).all()
    done = [j for j in jobs if j.state in FINAL_STATES]
    state = "finished" if len(done) == len(jobs) else "running"
    per_robot: dict[str, list[float]] = {m: [] for m in METRICS}
    trials = 0
    for job in jobs:
        summary = job.results_summary or {}
        if not summary:
            continue
        trials += int(summary.get("n_episodes", 0))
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
    queue = QueueSnapshot(session)
    return EvaluationPublic(
        id=evaluation.id,
        task=evaluation.task,
        repository=evaluation.repository,
        ref=evaluation.ref,
        n_robots=evaluation.n_robots,
        jobs=[job_public(j, queue) for j in jobs],
        state=state,
        n_trials=trials,
        aggregate=aggregate,
    )

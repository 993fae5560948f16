"""Benchmark campaigns: one algorithm's seeds, each evaluated on the same robots.

A campaign fixes its robots when it is created (a named robot set, the robots it names,
or every robot in service) and never changes them: each seed is an evaluation with one
trial per robot, a job that runs only on that robot because the robot's goals are part
of the protocol. A host error retries the job on the same robot (``robots.py``); a robot
that stays out of service longer than ``evaluation_robot_wait_s`` makes its trial
*missing* (``dispatcher.py``). Trials are ordinary jobs of the campaign's owner, so they
share the queue with everybody's jobs by the dispatcher's fair share.

A trial's current job is the newest job of its seed on its robot: ``resume`` submits a
new job for every cancelled or missing trial, and the older job stays in the history.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    STANDARD_ROBOT_SET,
    CampaignCreate,
    CampaignProgress,
    CampaignPublic,
    CampaignSeed,
    CampaignState,
    CampaignSummary,
    CampaignTrial,
)
from trifinger_cluster.policy_interface.protocol.names import (
    ACTIVE_STATES,
    API_PREFIX,
    JobStatus,
)
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_ref,
    check_repository_url,
)
from trifinger_cluster.policy_interface.tasks import get_task

from .auth import owned_by_name, owned_rows
from .errors import Conflict, Invalid
from .evaluations import (
    ended_by_host_errors,
    measuring_robots_in_service,
    refuse_kinematic,
    submit_trial,
    trial_status,
)
from .jobs import cancel_job, enforce_quota, robot_wait
from .models import Campaign, Evaluation, Job, Robot, RobotSet, User, utcnow
from .schemas import JobCreate, TrialStatus
from .settings import ServerSettings

#: trial statuses that ``resume`` runs again: nothing was measured
RERUN_ON_RESUME = frozenset({TrialStatus.CANCELLED, TrialStatus.MISSING, TrialStatus.HOST_ERROR})
#: trial statuses that are over (a campaign whose trials all are is finished)
ENDED = RERUN_ON_RESUME | {TrialStatus.SUCCEEDED, TrialStatus.FAILED}


# -- creating -----------------------------------------------------------------------


def _campaign_robots(session: Session, request: CampaignCreate) -> tuple[str, list[Robot]]:
    """The robot-set label and the robots of a new campaign, checked."""
    if request.robots is not None and request.robot_set is not None:
        raise Invalid("give either robots or robot_set, not both")
    names: list[str]
    label = STANDARD_ROBOT_SET
    if request.robot_set is not None:
        robot_set = session.get(RobotSet, request.robot_set)
        if robot_set is None:
            known = session.scalars(select(RobotSet.name).order_by(RobotSet.name)).all()
            raise Invalid(
                f"robot set {request.robot_set!r} does not exist; the operators defined: "
                f"{', '.join(known) or 'none'} (GET {API_PREFIX}/robot-sets)"
            )
        names, label = list(robot_set.robots), robot_set.name
    elif request.robots is not None:
        names = list(request.robots)
    else:
        robots = measuring_robots_in_service(session)
        if not robots:
            raise Invalid(
                "no robot is in service (but for kinematic ones, which measure nothing): "
                "a campaign needs at least one"
            )
        return label, robots
    if len(set(names)) != len(names):
        raise Invalid(f"a robot is named twice in {names}: each robot is one trial per seed")
    found = {r.name: r for r in session.scalars(select(Robot).where(Robot.name.in_(names)))}
    unknown = [n for n in names if n not in found]
    if unknown:
        raise Invalid(
            f"robot {', '.join(map(repr, unknown))} does not exist; "
            f"GET {API_PREFIX}/robots lists them"
        )
    refuse_kinematic(list(found.values()), "campaign")
    return label, sorted((found[n] for n in names), key=lambda r: r.name)


def create_campaign(
    session: Session, user: User, request: CampaignCreate, settings: ServerSettings
) -> Campaign:
    if session.scalar(select(Campaign.id).where(Campaign.name == request.name)) is not None:
        raise Conflict(f"a campaign named {request.name!r} exists already; choose another name")
    label, robots = _campaign_robots(session, request)
    repositories = []
    for seed, submission in enumerate(request.seeds):
        try:
            repositories.append(
                check_repository_url(submission.repository, settings.repository_policy())
            )
            check_ref(submission.ref)
        except RepositoryUrlError as error:
            raise Invalid(f"seed {seed}: {error}") from None
    enforce_quota(session, user, settings)
    task = get_task(request.task)
    campaign = Campaign(
        name=request.name,
        user_id=user.id,
        task=task.name.value,
        dataset=request.dataset,
        algorithm=request.algorithm,
        robot_set=label,
        robots=[r.name for r in robots],
        n_episodes=request.n_episodes or task.default_episodes_per_job,
        episode_length=request.episode_length,
        clock=request.clock.value,
    )
    try:
        # a savepoint: a concurrent creation of the same name that committed first makes
        # this insert fail on the unique index (PostgreSQL waits for it), a 409 not a 500
        with session.begin_nested():
            session.add(campaign)
    except IntegrityError:
        raise Conflict(
            f"a campaign named {request.name!r} exists already; choose another name"
        ) from None
    for seed, (submission, repository) in enumerate(zip(request.seeds, repositories, strict=True)):
        evaluation = Evaluation(
            user_id=user.id,
            task=task.name.value,
            repository=repository,
            ref=submission.ref,
            n_robots=len(robots),
            campaign_id=campaign.id,
            seed=seed,
        )
        session.add(evaluation)
        session.flush()
        for robot in robots:
            submit_trial(
                session, user, evaluation, _job_request(campaign, evaluation), robot, settings
            )
    return campaign


def _job_request(campaign: Campaign, evaluation: Evaluation) -> JobCreate:
    return JobCreate(
        repository=evaluation.repository,
        ref=evaluation.ref,
        task=campaign.task,
        n_episodes=campaign.n_episodes,
        episode_length=campaign.episode_length,
        clock=campaign.clock,
        # a campaign's many trials render no videos; a single job or evaluation does
        video=False,
    )


# -- reading ------------------------------------------------------------------------


def get_campaign(session: Session, user: User, name: str) -> Campaign:
    """The campaign, if ``user`` owns it or may see every job; 404 otherwise."""
    return owned_by_name(session, user, Campaign, name, "campaign")


def list_campaigns(session: Session, user: User) -> list[Campaign]:
    return owned_rows(session, user, Campaign)


def decides_its_trial(job: Job) -> bool:
    """A trial's first run that started (its robot claimed it) decides the trial, unless
    host errors ended it (the robot's fault, not the policy's): no later run replaces it.
    So a run cancelled once its first episodes were seen cannot be re-rolled; it counts
    as the trial's result (failed, without values)."""
    return job.started_at is not None and not ended_by_host_errors(job)


@dataclass(frozen=True)
class Trial:
    """One seed on one robot, with the job that decides it (:func:`decides_its_trial`),
    or, before any job did, the newest."""

    evaluation: Evaluation
    robot: str
    job: Job

    @property
    def status(self) -> TrialStatus:
        return trial_status(self.job)


def campaign_trials(session: Session, campaigns: list[Campaign]) -> dict[int, list[Trial]]:
    """Campaign id -> its trials, seed by seed and robot by robot: one query for all."""
    by_id = {c.id: c for c in campaigns}
    evaluations = session.scalars(
        select(Evaluation)
        .where(Evaluation.campaign_id.in_(by_id))
        .order_by(Evaluation.campaign_id, Evaluation.seed)
    ).all()
    chosen: dict[tuple[int, str], Job] = {}
    jobs = session.execute(
        select(Job, Robot.name)
        .join(Robot, Job.requested_robot_id == Robot.id)
        .where(Job.evaluation_id.in_([e.id for e in evaluations]))
        .order_by(Job.id)
    ).all()
    for job, robot_name in jobs:  # oldest first
        assert job.evaluation_id is not None
        key = (job.evaluation_id, robot_name)
        kept = chosen.get(key)
        if kept is None or not decides_its_trial(kept):
            chosen[key] = job
    trials: dict[int, list[Trial]] = defaultdict(list)
    for evaluation in evaluations:
        assert evaluation.campaign_id is not None
        for robot in by_id[evaluation.campaign_id].robots:
            current = chosen.get((evaluation.id, robot))
            if current is not None:
                trials[evaluation.campaign_id].append(Trial(evaluation, robot, current))
    return trials


def _progress(trials: list[Trial]) -> CampaignProgress:
    counts = defaultdict(int, {s: 0 for s in TrialStatus})
    for trial in trials:
        counts[trial.status] += 1
    return CampaignProgress(
        n_trials=len(trials),
        succeeded=counts[TrialStatus.SUCCEEDED],
        running=counts[TrialStatus.RUNNING],
        queued=counts[TrialStatus.QUEUED],
        waiting=counts[TrialStatus.WAITING],
        failed=counts[TrialStatus.FAILED],
        missing=counts[TrialStatus.MISSING],
        cancelled=counts[TrialStatus.CANCELLED],
        host_error=counts[TrialStatus.HOST_ERROR],
    )


def campaign_state(campaign: Campaign, trials: list[Trial]) -> CampaignState:
    if campaign.cancelled_at is not None:
        return CampaignState.CANCELLED
    if all(t.status in ENDED for t in trials):
        return CampaignState.FINISHED
    return CampaignState.RUNNING


def trial_metric(job: Job, metric: str) -> float | None:
    """The mean of ``metric`` over a succeeded trial's episodes (None otherwise)."""
    if job.state is not JobStatus.SUCCEEDED:
        return None
    value = (job.results_summary or {}).get(metric)
    if isinstance(value, dict) and isinstance(value.get("mean"), int | float):
        return float(value["mean"])
    return None


def trial_episodes(job: Job) -> int:
    if job.state is not JobStatus.SUCCEEDED:
        return 0
    return int((job.results_summary or {}).get("n_episodes", 0))


def _trial_public(trial: Trial, settings: ServerSettings | None) -> CampaignTrial:
    status = trial.status
    wait = robot_wait(trial.job)
    if status is TrialStatus.WAITING and wait is not None:
        reason: str | None = wait.reason(settings)
    elif status is TrialStatus.MISSING:
        reason = trial.job.error
    else:
        reason = trial.job.error if status in ENDED - {TrialStatus.SUCCEEDED} else None
    assert trial.evaluation.seed is not None
    return CampaignTrial(
        seed=trial.evaluation.seed,
        robot=trial.robot,
        job_id=trial.job.id,
        status=status,
        reason=reason,
        success=trial_metric(trial.job, "success"),
        return_=trial_metric(trial.job, "return"),
        n_episodes=trial_episodes(trial.job),
    )


def campaign_summary(campaign: Campaign, trials: list[Trial]) -> CampaignSummary:
    return CampaignSummary(
        id=campaign.id,
        name=campaign.name,
        owner=campaign.user.name,
        task=campaign.task,
        dataset=campaign.dataset,
        algorithm=campaign.algorithm,
        robot_set=campaign.robot_set,
        state=campaign_state(campaign, trials),
        created_at=campaign.created_at,
        progress=_progress(trials),
    )


def campaign_public(
    session: Session, campaign: Campaign, settings: ServerSettings | None = None
) -> CampaignPublic:
    trials = campaign_trials(session, [campaign]).get(campaign.id, [])
    seeds: dict[int, CampaignSeed] = {}
    for trial in trials:
        evaluation = trial.evaluation
        assert evaluation.seed is not None
        commit = seeds[evaluation.seed].commit if evaluation.seed in seeds else None
        seeds[evaluation.seed] = CampaignSeed(
            seed=evaluation.seed,
            repository=evaluation.repository,
            ref=evaluation.ref,
            commit=commit or trial.job.commit,
            evaluation_id=evaluation.id,
        )
    public_trials = [_trial_public(t, settings) for t in trials]
    waiting = [t.reason for t in public_trials if t.status is TrialStatus.WAITING and t.reason]
    summary = campaign_summary(campaign, trials)
    return CampaignPublic(
        **summary.model_dump(),
        robots=list(campaign.robots),
        clock=campaign.clock,
        n_episodes=campaign.n_episodes,
        episode_length=campaign.episode_length,
        cancelled_at=campaign.cancelled_at,
        seeds=[seeds[k] for k in sorted(seeds)],
        trials=public_trials,
        waiting_reason="; ".join(waiting) if waiting else None,
    )


# -- cancel and resume ----------------------------------------------------------------


def cancel_campaign(session: Session, user: User, name: str) -> Campaign:
    """Cancel every trial that has not ended; a running one stops at its worker's next
    heartbeat, runs its self-test and ends ``cancelled``. Succeeded trials keep their
    results."""
    campaign = get_campaign(session, user, name)
    if campaign.cancelled_at is not None:
        raise Conflict(f"campaign {name!r} is cancelled already; resume runs it again")
    campaign.cancelled_at = utcnow()
    for trial in campaign_trials(session, [campaign]).get(campaign.id, []):
        if trial.job.state is JobStatus.QUEUED or trial.job.state in ACTIVE_STATES:
            cancel_job(session, user, trial.job.id)
    return campaign


def resume_campaign(session: Session, user: User, name: str, settings: ServerSettings) -> Campaign:
    """Queue a new job for every trial cancelled before its run started, every missing
    trial, and every trial that host errors ended, on the trial's own robot.

    A failed trial is the policy's own result and is not run again, nor is a trial whose
    run started and was then cancelled (:func:`decides_its_trial`); a robot still out of
    service makes its trial wait again, for another ``evaluation_robot_wait_s``."""
    campaign = get_campaign(session, user, name)
    # locked: of resumes at the same moment one queues the new jobs, and the others see
    # them (a trial gets one new job, not one per request)
    session.execute(select(Campaign.id).where(Campaign.id == campaign.id).with_for_update())
    session.refresh(campaign)
    trials = campaign_trials(session, [campaign]).get(campaign.id, [])
    rerun = [t for t in trials if t.status in RERUN_ON_RESUME and not decides_its_trial(t.job)]
    if campaign.cancelled_at is None and not rerun:
        raise Conflict(
            f"campaign {name!r} has no trial to run again: none is missing, ended in host "
            "errors or was cancelled before its run started (a run that started is its "
            "trial's result)"
        )
    owner = session.get(User, campaign.user_id)
    assert owner is not None
    robots = {
        r.name: r for r in session.scalars(select(Robot).where(Robot.name.in_(campaign.robots)))
    }
    campaign.cancelled_at = None
    for trial in rerun:
        robot = robots.get(trial.robot)
        if robot is None:
            raise Invalid(f"robot {trial.robot!r} of campaign {name!r} no longer exists")
        submit_trial(
            session,
            owner,
            trial.evaluation,
            _job_request(campaign, trial.evaluation),
            robot,
            settings,
        )
    return campaign

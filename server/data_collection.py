"""Data-collection campaigns: one policy recorded job after job until a target is reached.

The paper's datasets were made this way: jobs of 8 Push (or 6 Lift) episodes run across
the robots, the robots self-test after every job, and a robot that fails is taken out of
service. Here a collection keeps at most one job queued or running per robot; each
dispatcher round (``top_up``, called under the round's lock) submits a job for every
robot of the collection that is in service and has none, until the episodes recorded
and pending reach the target. The jobs are ordinary jobs of the owner, pinned to their
robot, so the dispatcher's fair share between users applies to them, and so does the
owner's queue quota (``max_queued_jobs_per_user``): a collection whose owner's queue is
full submits nothing that round, so several collections never queue past it.

What a job contributes (``CollectionJobUse``):

- its completed episodes are *counted*, whatever ended the job afterwards (a policy error
  in episode 5 keeps episodes 0-4);
- a job ended by host errors is left out, and its episodes are collected again;
- a job whose robot failed the self-test after it is flagged *self_test_failed*: the
  robot may have been broken while it recorded, so its episodes are dropped from the
  dataset by default and collected again;
- a job that completed nothing is *empty*. After ``MAX_EMPTY_FAILURES_IN_A_ROW`` failed
  empty jobs in a row the collection stops as *failed*: that policy records nothing.

A round reads what is active, not what is past: the sums of what the ended jobs
contributed (``collection_tally.py``), the pending jobs and the last few that ended;
``GET /collections/{name}`` shows the newest jobs and pages the rest.

Every collection job meets fresh goals: job ``j`` starts at goal ``j × GOAL_STRIDE`` of
its robot's goal sequence, where a benchmark starts at 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Select, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, joinedload

from trifinger_cluster.policy_interface.protocol.collection_api import (
    CollectionCreate,
    CollectionJob,
    CollectionJobUse,
    CollectionProgress,
    CollectionPublic,
    CollectionState,
    CollectionSummary,
)
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import (
    ACTIVE_STATES,
    API_PREFIX,
    ClockMode,
    JobStatus,
)
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_ref,
    check_repository_url,
)
from trifinger_cluster.policy_interface.tasks import STEP_SECONDS, get_task

from .auth import owned_by_name, owned_rows
from .collection_tally import PENDING_STATES, Tally, completed_episodes, job_use
from .dispatch import lock_round
from .errors import Conflict, Invalid
from .evaluations import measuring_robots_in_service, refuse_kinematic
from .jobs import RECORD_IMAGES_NEEDS_FAST_CLOCK, cancel_job, queue_room, submit_job
from .models import Collection, Job, Robot, SelfTestRecord, User, utcnow
from .robot_states import UNAVAILABLE
from .schemas import JobCreate
from .settings import ServerSettings

#: goals per collection job on the robot's goal sequence (the most episodes a job has)
GOAL_STRIDE = 100
#: failed jobs in a row without a completed episode, or ended in host errors, that stop a
#: collection
MAX_EMPTY_FAILURES_IN_A_ROW = 3
#: the newest jobs ``GET /collections/{name}`` shows; older ones are paged
#: (``GET /collections/{name}/jobs?before_id=``)
COLLECTION_JOBS_SHOWN = 100


def goal_offset(job: Job) -> int:
    """Where the job's goals start on its robot's goal sequence."""
    return 0 if job.collection_id is None else job.id * GOAL_STRIDE


# -- creating -----------------------------------------------------------------------


def _collection_robots(session: Session, names: list[str] | None) -> list[Robot]:
    if names is None:
        robots = measuring_robots_in_service(session)
        if not robots:
            raise Invalid(
                "no robot is in service (but for kinematic ones, which measure nothing): "
                "a collection needs at least one"
            )
        return robots
    if len(set(names)) != len(names):
        raise Invalid(f"a robot is named twice in {names}")
    found = {r.name: r for r in session.scalars(select(Robot).where(Robot.name.in_(names)))}
    unknown = [n for n in names if n not in found]
    if unknown:
        raise Invalid(
            f"robot {', '.join(map(repr, unknown))} does not exist; "
            f"GET {API_PREFIX}/robots lists them"
        )
    refuse_kinematic(list(found.values()), "collection")
    return sorted(found.values(), key=lambda r: r.name)


def target_episodes(request: CollectionCreate, episode_steps: int) -> int:
    """The target in episodes; hours of robot time are rounded up to whole episodes."""
    if request.target_episodes is not None:
        return int(request.target_episodes)
    episodes = float(request.target_hours) * 3600.0 / (episode_steps * float(STEP_SECONDS))
    # rounded first: 1.1 h of 15 s episodes is 264 episodes, not ceil(264.00000000000003)
    return max(1, math.ceil(round(episodes, 6)))


def _name_taken(name: str) -> Conflict:
    return Conflict(f"a collection named {name!r} exists already; choose another name")


def create_collection(
    session: Session, user: User, request: CollectionCreate, settings: ServerSettings
) -> Collection:
    if session.scalar(select(Collection.id).where(Collection.name == request.name)) is not None:
        raise _name_taken(request.name)
    if request.record_images and request.clock is not ClockMode.FAST:
        raise Invalid(RECORD_IMAGES_NEEDS_FAST_CLOCK)
    try:
        repository = check_repository_url(request.repository, settings.repository_policy())
        ref = check_ref(request.ref)
    except RepositoryUrlError as error:
        raise Invalid(str(error)) from None
    robots = _collection_robots(session, request.robots)
    task = get_task(request.task)
    collection = Collection(
        name=request.name,
        user_id=user.id,
        task=task.name.value,
        repository=repository,
        ref=ref,
        target_episodes=target_episodes(request, request.episode_length or task.episode_length),
        target_hours=request.target_hours,
        robots=[r.name for r in robots],
        episodes_per_job=request.episodes_per_job or task.default_episodes_per_job,
        episode_length=request.episode_length,
        clock=request.clock.value,
        action_noise=None if request.action_noise is None else request.action_noise.model_dump(),
        record_images=request.record_images,
    )
    try:
        # a savepoint: a concurrent creation of the same name that committed first makes
        # this insert fail on the unique index, a 409 and not a 500
        with session.begin_nested():
            session.add(collection)
    except IntegrityError:
        raise _name_taken(request.name) from None
    return collection


# -- reading ------------------------------------------------------------------------


def get_collection(session: Session, user: User, name: str) -> Collection:
    """The collection, if ``user`` owns it or may see every job; 404 otherwise."""
    return owned_by_name(session, user, Collection, name, "collection")


def list_collections(session: Session, user: User) -> list[Collection]:
    return owned_rows(session, user, Collection)


@dataclass(frozen=True)
class CollectedJob:
    """One job of a collection, with what it contributes."""

    job: Job
    robot: str | None
    self_test_passed: bool | None

    @property
    def n_completed(self) -> int:
        return completed_episodes(self.job)

    @property
    def use(self) -> CollectionJobUse:
        return job_use(self.job, self.self_test_passed)

    def public(self) -> CollectionJob:
        return CollectionJob(
            job_id=self.job.id,
            robot=self.robot,
            state=self.job.state,
            commit=self.job.commit,
            use=self.use,
            n_completed=self.n_completed,
            self_test_passed=self.self_test_passed,
            error=self.job.error,
        )


def _collected(session: Session, query: Select[Job, str]) -> list[CollectedJob]:
    """The jobs ``query`` selects (with their robot's name), each with its robot's
    self-test after it: the newest one recorded for the job (a later operator self-test
    has no job)."""
    rows = session.execute(query).all()
    passed: dict[int, bool] = {}
    job_ids = [job.id for job, _ in rows]
    if job_ids:
        for job_id, result in session.execute(
            select(SelfTestRecord.job_id, SelfTestRecord.passed)
            .where(SelfTestRecord.job_id.in_(job_ids))
            .order_by(SelfTestRecord.id)
        ).all():
            if job_id is not None:
                passed[job_id] = result
    return [CollectedJob(job, robot, passed.get(job.id)) for job, robot in rows]


def _jobs_of(collection: Collection) -> Select[Job, str]:
    return (
        select(Job, Robot.name)
        .outerjoin(Robot, Job.requested_robot_id == Robot.id)
        .where(Job.collection_id == collection.id)
    )


def collected_jobs(session: Session, collection: Collection) -> list[CollectedJob]:
    """All the collection's jobs, oldest first. O(its history): for building its dataset,
    not for a dispatcher round or a listing."""
    return _collected(session, _jobs_of(collection).order_by(Job.id))


def pending_jobs(session: Session, collection: Collection) -> list[CollectedJob]:
    """Its queued and running jobs (at most one per robot), oldest first."""
    # sorted here, not by the query: an ORDER BY id would lead SQLite's planner to walk
    # the collection's whole history in id order instead of its (collection, state) index
    query = _jobs_of(collection).where(Job.state.in_(PENDING_STATES))
    return sorted(_collected(session, query), key=lambda collected: collected.job.id)


def newest_jobs(
    session: Session, collection: Collection, limit: int, before_id: int | None = None
) -> list[CollectedJob]:
    """Its newest ``limit`` jobs (older than job ``before_id``), newest first."""
    query = _jobs_of(collection)
    if before_id is not None:
        query = query.where(Job.id < before_id)
    return _collected(session, query.order_by(Job.id.desc()).limit(limit))


def _last_ended(session: Session, collection: Collection, count: int) -> list[CollectedJob]:
    """Its last ``count`` jobs that ended (by job id), oldest first."""
    query = (
        _jobs_of(collection)
        .where(Job.state.not_in(PENDING_STATES))
        .order_by(Job.id.desc())
        .limit(count)
    )
    return list(reversed(_collected(session, query)))


def _jobs_total(session: Session, collection: Collection) -> int:
    return session.scalar(select(func.count(Job.id)).where(Job.collection_id == collection.id)) or 0


def _first_started_at(session: Session, collection: Collection) -> datetime | None:
    """When its first job started (the rate of its episodes is taken since then)."""
    return session.scalar(
        select(Job.started_at)
        .where(Job.collection_id == collection.id, Job.started_at.is_not(None))
        .order_by(Job.id)
        .limit(1)
    )


def _pending_episodes(jobs: list[CollectedJob]) -> int:
    return sum(j.job.n_episodes for j in jobs if j.use is CollectionJobUse.PENDING)


def failure_reason(session: Session, collection: Collection) -> str | None:
    """Why the collection must stop on its own: its last jobs all failed empty, or all
    ended in host errors. A host error is the robots' fault, not the policy's, but a job
    of a collection is not retried: without this rule, robots that fail every job would
    get a new one in every dispatcher round, hundreds a minute."""
    last = _last_ended(session, collection, MAX_EMPTY_FAILURES_IN_A_ROW)
    if len(last) < MAX_EMPTY_FAILURES_IN_A_ROW:
        return None
    final = f"the last one (job {last[-1].job.id}): {last[-1].job.error or 'no error'}"
    if all(j.use is CollectionJobUse.HOST_ERROR for j in last):
        robots = ", ".join(sorted({j.robot or "?" for j in last}))
        return (
            f"the last {MAX_EMPTY_FAILURES_IN_A_ROW} jobs ended in host errors (robots "
            f"{robots}): the robots' fault, not the policy's, and the operators are alerted; "
            f"create the collection again once they are fixed; {final}"
        )
    if all(
        j.use is CollectionJobUse.EMPTY and j.job.state is not JobStatus.CANCELLED for j in last
    ):
        return (
            f"the policy's last {MAX_EMPTY_FAILURES_IN_A_ROW} jobs ended without a completed "
            f"episode; {final}"
        )
    return None


def collection_state(collection: Collection) -> CollectionState:
    if collection.cancelled_at is not None:
        return CollectionState.CANCELLED
    if collection.failure is not None:
        return CollectionState.FAILED
    if collection.finished_at is not None:
        return CollectionState.FINISHED
    return CollectionState.RUNNING


def _episode_steps(collection: Collection) -> int:
    return collection.episode_length or get_task(collection.task).episode_length


def _eta_s(collection: Collection, first_started: datetime | None, episodes: int) -> float | None:
    """The rest of the target at the rate of episodes recorded since the first job
    started; None before an episode was recorded, and once the collection stopped."""
    remaining = collection.target_episodes - episodes
    if remaining <= 0 or episodes == 0 or first_started is None:
        return None
    if collection_state(collection) is not CollectionState.RUNNING:
        return None
    elapsed = (utcnow() - first_started).total_seconds()
    return remaining * elapsed / episodes if elapsed > 0 else None


def progress(session: Session, collection: Collection) -> CollectionProgress:
    """From its sums (``collection_tally.py``) and its pending jobs: O(active work)."""
    tally = Tally.of(collection)
    pending = pending_jobs(session, collection)
    transitions = tally.episodes_counted * _episode_steps(collection)
    return CollectionProgress(
        target_episodes=collection.target_episodes,
        episodes=tally.episodes_counted,
        transitions=transitions,
        hours=transitions * STEP_SECONDS / 3600.0,
        episodes_pending=_pending_episodes(pending),
        episodes_host_error=tally.episodes_host_error,
        episodes_self_test_failed=tally.episodes_self_test_failed,
        jobs_counted=tally.jobs_counted,
        jobs_pending=len(pending),
        eta_s=_eta_s(collection, _first_started_at(session, collection), tally.episodes_counted),
    )


def collection_summary(session: Session, collection: Collection) -> CollectionSummary:
    return CollectionSummary(
        name=collection.name,
        owner=collection.user.name,
        task=collection.task,
        state=collection_state(collection),
        created_at=collection.created_at,
        progress=progress(session, collection),
    )


def collection_public(session: Session, collection: Collection) -> CollectionPublic:
    noise = collection.action_noise
    shown = newest_jobs(session, collection, COLLECTION_JOBS_SHOWN)
    return CollectionPublic(
        **collection_summary(session, collection).model_dump(),
        repository=collection.repository,
        ref=collection.ref,
        robots=list(collection.robots),
        episodes_per_job=collection.episodes_per_job,
        episode_length=collection.episode_length,
        clock=collection.clock,
        action_noise=None if noise is None else ActionNoise(**noise),
        record_images=collection.record_images,
        target_hours=collection.target_hours,
        finished_at=collection.finished_at,
        cancelled_at=collection.cancelled_at,
        reason=collection.failure,
        jobs=[j.public() for j in reversed(shown)],
        jobs_total=_jobs_total(session, collection),
    )


# -- dispatching ----------------------------------------------------------------------


def _job_request(collection: Collection, n_episodes: int) -> JobCreate:
    noise = collection.action_noise
    return JobCreate(
        repository=collection.repository,
        ref=collection.ref,
        task=collection.task,
        n_episodes=n_episodes,
        episode_length=collection.episode_length,
        clock=collection.clock,
        action_noise=None if noise is None else ActionNoise(**noise),
        record_images=collection.record_images,
        # bulk data: the robots' idle time renders no videos nobody asked for
        video=False,
    )


def top_up_one(session: Session, collection: Collection, settings: ServerSettings) -> list[Job]:
    """Submit the jobs one collection needs now; mark it finished once its target is
    recorded and nothing is pending. Returns the new jobs. Reads its sums, its pending
    jobs and its last ended ones: O(active work), whatever its history."""
    if collection_state(collection) is not CollectionState.RUNNING:
        return []
    failure = failure_reason(session, collection)
    if failure is not None:
        # final: a job of it that ends well later does not bring it back
        collection.failure = failure
        return []
    robots = {
        r.name: r for r in session.scalars(select(Robot).where(Robot.name.in_(collection.robots)))
    }
    owner = collection.user
    for pending in pending_jobs(session, collection):
        robot = robots.get(pending.robot or "")
        # a job not started on a robot that went out of service is recorded elsewhere
        if pending.job.state is JobStatus.QUEUED and (robot is None or robot.state in UNAVAILABLE):
            cancel_job(session, owner, pending.job.id)
            pending.job.error = (
                f"robot {pending.robot} went out of service before the job started; "
                "its episodes are collected on the collection's other robots"
            )
    session.flush()
    pending_now = pending_jobs(session, collection)
    recorded = Tally.of(collection).episodes_counted
    if recorded >= collection.target_episodes and not pending_now:
        collection.finished_at = utcnow()
        return []
    needed = collection.target_episodes - recorded - _pending_episodes(pending_now)
    busy = {j.robot for j in pending_now}
    # the owner's queue quota holds for a collection's jobs as for any: the collection
    # waits for room, it does not queue past it
    room = queue_room(session, owner, settings)
    submitted: list[Job] = []
    for name in collection.robots:
        robot = robots.get(name)
        if needed <= 0 or len(submitted) >= room:
            break
        if robot is None or robot.state in UNAVAILABLE or name in busy:
            continue
        n_episodes = min(collection.episodes_per_job, needed)
        submitted.append(
            submit_job(
                session,
                owner,
                _job_request(collection, n_episodes),
                settings,
                robot=robot,
                check_quota=False,
                collection_id=collection.id,
            )
        )
        needed -= n_episodes
    return submitted


def top_up(session: Session, settings: ServerSettings) -> list[Job]:
    """Every running collection's new jobs; the dispatcher calls this in its round."""
    running = session.scalars(
        select(Collection)
        .where(
            Collection.cancelled_at.is_(None),
            Collection.finished_at.is_(None),
            Collection.failure.is_(None),
        )
        .options(joinedload(Collection.user))
        .order_by(Collection.id)
    ).all()
    return [job for collection in running for job in top_up_one(session, collection, settings)]


def cancel_collection(session: Session, user: User, name: str) -> Collection:
    """No further jobs; queued ones end now, running ones at their next heartbeat (their
    completed episodes still count)."""
    # in the dispatch round's lock: a round's top-up must not add a job the cancel misses
    lock_round(session)
    collection = get_collection(session, user, name)
    if collection.cancelled_at is not None:
        raise Conflict(f"collection {name!r} is cancelled already")
    if collection.finished_at is not None:
        raise Conflict(f"collection {name!r} has finished: its target is recorded")
    collection.cancelled_at = utcnow()
    for collected in pending_jobs(session, collection):
        job = collected.job
        if job.state is JobStatus.QUEUED or (
            job.state in ACTIVE_STATES and not job.cancel_requested
        ):
            cancel_job(session, user, job.id)
    return collection

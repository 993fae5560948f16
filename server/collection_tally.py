"""A collection's running totals, so that a dispatcher round and a listing cost what is
active, not what is past.

A job's contribution to its collection (``CollectionJobUse``) is fixed once the job has
ended, except that its robot's post-job self-test may still arrive after the end. Each
job of a collection keeps the use it was counted with (``Job.collection_use``), and the
collection keeps the sums (``Collection.tally_*``). :func:`count_job` moves a job's
episodes from its old use to its new one: it is called where a job ends
(``job_states.transition``) and where a self-test of an ended job arrives
(``robots.record_self_test``), and it does nothing when the use has not changed, so
calling it twice counts nothing twice. The sums are changed with ``UPDATE ... SET x = x
+ n``: two robots ending jobs of one collection at once both count.

:func:`recount` sums a collection's whole history again, the way :func:`count_job` does
one job; the tests check that both agree. (Migration 0009 counts existing collections by
the same :func:`use_of` and :func:`tally_changes`, in Core over its own revision's columns.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session
from sqlalchemy.orm.util import identity_key

from trifinger_cluster.policy_interface.protocol.collection_api import CollectionJobUse
from trifinger_cluster.policy_interface.protocol.names import (
    ACTIVE_STATES,
    FINAL_STATES,
    JobStatus,
)

from .models import Collection, Job, SelfTestRecord

#: job states that may still record episodes (``host_error`` is retried)
PENDING_STATES = frozenset({JobStatus.QUEUED, JobStatus.HOST_ERROR, *ACTIVE_STATES})


def completed_episodes(job: Job) -> int:
    """The episodes a job completed, as its results say; 0 before it ended."""
    return episodes_in(job.state, job.results_summary)


def episodes_in(state: JobStatus, results_summary: dict[str, Any] | None) -> int:
    if state not in FINAL_STATES:
        return 0
    return int((results_summary or {}).get("n_completed", 0))


def job_use(job: Job, self_test_passed: bool | None) -> CollectionJobUse:
    """What ``job`` contributes, given its robot's post-job self-test (None: none yet)."""
    return use_of(
        job.state, completed_episodes(job), job.host_errors, job.attempt, self_test_passed
    )


def use_of(
    state: JobStatus,
    n_completed: int,
    host_errors: int,
    attempt: int,
    self_test_passed: bool | None,
) -> CollectionJobUse:
    """The rule of :func:`job_use`, on a job's values."""
    if state in PENDING_STATES:
        return CollectionJobUse.PENDING
    # before host errors: the worker reports a failed post-job self-test as one
    if self_test_passed is False and n_completed > 0:
        return CollectionJobUse.SELF_TEST_FAILED
    # ended by host errors: every attempt ended in one (``robots.record_host_error``)
    if state is JobStatus.FAILED and host_errors >= attempt:
        return CollectionJobUse.HOST_ERROR
    if n_completed == 0:
        return CollectionJobUse.EMPTY
    return CollectionJobUse.COUNTED


def post_job_self_test(session: Session, job_id: int) -> bool | None:
    """The newest self-test recorded for the job (its robot's post-job one), or None."""
    return session.scalar(
        select(SelfTestRecord.passed)
        .where(SelfTestRecord.job_id == job_id)
        .order_by(SelfTestRecord.id.desc())
        .limit(1)
    )


@dataclass(frozen=True)
class Tally:
    """A collection's sums over its ended jobs."""

    episodes_counted: int = 0
    jobs_counted: int = 0
    episodes_host_error: int = 0
    episodes_self_test_failed: int = 0

    @classmethod
    def of(cls, collection: Collection) -> Tally:
        return cls(
            collection.tally_episodes_counted,
            collection.tally_jobs_counted,
            collection.tally_episodes_host_error,
            collection.tally_episodes_self_test_failed,
        )


def tally_changes(use: CollectionJobUse, episodes: int, sign: int) -> dict[str, Any]:
    """The sums ``episodes`` of a job of ``use`` adds to (sign 1) or leaves (sign -1)."""
    if use is CollectionJobUse.COUNTED:
        return {
            "tally_episodes_counted": sign * episodes,
            "tally_jobs_counted": sign,
        }
    if use is CollectionJobUse.HOST_ERROR:
        return {"tally_episodes_host_error": sign * episodes}
    if use is CollectionJobUse.SELF_TEST_FAILED:
        return {"tally_episodes_self_test_failed": sign * episodes}
    return {}


def count_job(session: Session, job: Job) -> None:
    """Count an ended job of a collection in its collection's sums, or move it to its
    new use (a self-test that came after the end); nothing if its use is unchanged."""
    if job.collection_id is None or job.state not in FINAL_STATES:
        return
    session.flush()  # the self-test or results just added are seen by the query below
    use = job_use(job, post_job_self_test(session, job.id))
    before = None if job.collection_use is None else CollectionJobUse(job.collection_use)
    if use is before:
        return
    episodes = completed_episodes(job)
    deltas: dict[str, int] = {}
    for part in (
        tally_changes(before, episodes, -1) if before is not None else {},
        tally_changes(use, episodes, 1),
    ):
        for name, value in part.items():
            deltas[name] = deltas.get(name, 0) + value
    job.collection_use = use.value
    changed = {name: value for name, value in deltas.items() if value}
    if changed:
        column = Collection.__table__.c
        session.execute(
            update(Collection)
            .where(Collection.id == job.collection_id)
            .values({name: column[name] + value for name, value in changed.items()})
            .execution_options(synchronize_session=False)
        )
        # the round's own copy of the row, if loaded, reads the new sums
        loaded = session.identity_map.get(identity_key(Collection, job.collection_id))
        if loaded is not None:
            session.expire(loaded, list(changed))


def recount(session: Session, collection: Collection) -> Tally:
    """Every ended job of the collection counted again, as :func:`count_job` counts one;
    sets each job's ``collection_use`` and the collection's sums. O(its history): for the
    tests and the benchmark, not for a dispatcher round."""
    newest = (
        select(SelfTestRecord.job_id, func.max(SelfTestRecord.id).label("id"))
        .where(SelfTestRecord.job_id.is_not(None))
        .group_by(SelfTestRecord.job_id)
        .subquery()
    )
    rows = session.execute(
        select(Job, SelfTestRecord.passed)
        .outerjoin(newest, newest.c.job_id == Job.id)
        .outerjoin(SelfTestRecord, SelfTestRecord.id == newest.c.id)
        .where(Job.collection_id == collection.id)
    ).all()
    sums = {
        "tally_episodes_counted": 0,
        "tally_jobs_counted": 0,
        "tally_episodes_host_error": 0,
        "tally_episodes_self_test_failed": 0,
    }
    for job, passed in rows:
        use = job_use(job, passed)
        job.collection_use = None if use is CollectionJobUse.PENDING else use.value
        for name, value in tally_changes(use, completed_episodes(job), 1).items():
            sums[name] += value
    for name, value in sums.items():
        setattr(collection, name, value)
    return Tally.of(collection)

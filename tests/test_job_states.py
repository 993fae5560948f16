"""The job state machine: every allowed move works and is recorded, every other move is
refused, final states have no exits. Table-driven over all pairs of states.

One SQLite database per module (created from the models); every test works in its own
transaction, rolled back after it.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import ATTEMPT_OVER_STATES, JobStatus
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.job_states import (
    ACTIVE_STATES,
    ALLOWED_TRANSITIONS,
    FINAL_STATES,
    IllegalTransition,
    can_transition,
    transition,
)
from trifinger_cluster.server.models import Base, Job, JobEvent, Role, User, utcnow

S = JobStatus
ALL_PAIRS = list(itertools.product(S, S))
ALLOWED = [(a, b) for a, b in ALL_PAIRS if b in ALLOWED_TRANSITIONS[a]]
REFUSED = [(a, b) for a, b in ALL_PAIRS if b not in ALLOWED_TRANSITIONS[a]]


def _pair_id(pair: tuple[JobStatus, JobStatus]) -> str:
    return f"{pair[0].value}->{pair[1].value}"


@pytest.fixture(scope="module")
def database(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Database]:
    path: Path = tmp_path_factory.mktemp("job-states") / "states.db"
    db = Database(f"sqlite:///{path}")
    Base.metadata.create_all(db.engine)
    yield db
    db.dispose()


@pytest.fixture
def session(database: Database) -> Iterator[Session]:
    session = database.writer()
    try:
        yield session
    finally:
        session.rollback()
        session.close()


def _job_in(session: Session, state: JobStatus) -> Job:
    user = session.scalar(select(User).where(User.name == "states"))
    if user is None:
        user = User(name="states", role=Role.RESEARCHER)
        session.add(user)
        session.flush()
    past = utcnow() - timedelta(hours=1)
    job = Job(
        user_id=user.id,
        state=state,  # test set-up: a job already in ``state``
        task="push",
        repository="https://github.com/someone/policy",
        ref="main",
        n_episodes=8,
        excluded_robot_ids=[],
        created_at=past,
        queued_at=past,
        state_changed_at=past,
    )
    session.add(job)
    session.flush()
    return job


def _events(session: Session, job: Job) -> list[JobEvent]:
    session.flush()
    return list(
        session.scalars(select(JobEvent).where(JobEvent.job_id == job.id).order_by(JobEvent.id))
    )


def test_the_map_covers_every_state_and_the_tables_are_consistent() -> None:
    assert set(ALLOWED_TRANSITIONS) == set(S)
    assert {S.PREPARING, S.RUNNING, S.SELF_TEST} == ACTIVE_STATES
    assert {S.SUCCEEDED, S.FAILED, S.CANCELLED, S.TIMED_OUT} == FINAL_STATES
    # host_error is finished for the worker, but not final: it is retried or failed
    assert FINAL_STATES | {S.HOST_ERROR} == ATTEMPT_OVER_STATES
    assert len(ALLOWED) + len(REFUSED) == len(S) ** 2
    for state in S:
        assert state not in ALLOWED_TRANSITIONS[state], f"{state} -> itself"


@pytest.mark.parametrize("final", sorted(FINAL_STATES), ids=str)
def test_final_states_have_no_exits(final: JobStatus) -> None:
    assert ALLOWED_TRANSITIONS[final] == frozenset()
    assert not any(can_transition(final, target) for target in S)


def test_every_state_is_reachable_from_queued_and_can_end() -> None:
    reached = {S.QUEUED}
    frontier = [S.QUEUED]
    while frontier:
        for target in ALLOWED_TRANSITIONS[frontier.pop()]:
            if target not in reached:
                reached.add(target)
                frontier.append(target)
    assert reached == set(S)
    for state in set(S) - FINAL_STATES:
        # from every non-final state some path leads to a final one
        assert ALLOWED_TRANSITIONS[state], state


@pytest.mark.parametrize("pair", ALLOWED, ids=_pair_id)
def test_allowed_transition_writes_state_timestamps_and_event(
    session: Session, pair: tuple[JobStatus, JobStatus]
) -> None:
    current, target = pair
    job = _job_in(session, current)
    before = job.state_changed_at
    started, finished, queued = job.started_at, job.finished_at, job.queued_at

    transition(session, job, target, reason="because", data={"robot": "r1"})

    assert job.state is target
    assert job.state_changed_at > before
    if target is S.QUEUED:
        assert job.queued_at == job.state_changed_at
    else:
        assert job.queued_at == queued
    if target is S.PREPARING:
        assert job.started_at == job.state_changed_at
    else:
        assert job.started_at == started
    if target in FINAL_STATES:
        assert job.finished_at == job.state_changed_at
    else:
        assert job.finished_at == finished
    if target in (S.FAILED, S.HOST_ERROR, S.CANCELLED, S.TIMED_OUT):
        assert job.error == "because"
    else:
        assert job.error is None

    (event,) = _events(session, job)
    assert event.kind == "state"
    assert event.data == {
        "from": current.value,
        "to": target.value,
        "reason": "because",
        "robot": "r1",
    }
    assert event.created_at is not None
    # it is stored: read back from the database
    session.expire_all()
    assert session.get(Job, job.id).state is target  # type: ignore[union-attr]


@pytest.mark.parametrize("pair", REFUSED, ids=_pair_id)
def test_refused_transition_raises_and_changes_nothing(
    session: Session, pair: tuple[JobStatus, JobStatus]
) -> None:
    current, target = pair
    job = _job_in(session, current)
    before = job.state_changed_at
    assert not can_transition(current, target)

    with pytest.raises(IllegalTransition) as raised:
        transition(session, job, target, reason="nope")

    assert raised.value.current is current
    assert raised.value.target is target
    assert f"{current.value} -> {target.value} is not allowed" in str(raised.value)
    assert isinstance(raised.value, ValueError)
    assert job.state is current
    assert job.state_changed_at == before
    assert job.error is None
    assert _events(session, job) == []


def test_a_whole_run_records_each_step_in_order(session: Session) -> None:
    job = _job_in(session, S.QUEUED)
    path = [S.PREPARING, S.RUNNING, S.HOST_ERROR, S.QUEUED, S.PREPARING, S.RUNNING]
    path += [S.SELF_TEST, S.SUCCEEDED]
    for target in path:
        transition(session, job, target)
    events = _events(session, job)
    assert [(e.data["from"], e.data["to"]) for e in events] == [
        (a.value, b.value) for a, b in itertools.pairwise([S.QUEUED, *path])
    ]
    assert all("reason" not in e.data for e in events)
    assert job.finished_at is not None and job.started_at is not None
    assert job.started_at <= job.finished_at
    with pytest.raises(IllegalTransition):
        transition(session, job, S.QUEUED)

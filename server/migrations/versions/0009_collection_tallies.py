"""A collection's running totals, and indexes that find its active and newest jobs and
a job's self-tests.

Revision ID: 0009_collection_tallies
Revises: 0008_videos
Create Date: 2026-12-25

A dispatcher round used to load every job a collection ever had, twice, to sum what was
recorded (``collection_tally.py`` says how the sums are kept now). The sums of the
collections that exist are counted here once, from their jobs, by the same rule.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009_collection_tallies"
down_revision: str | Sequence[str] | None = "0008_videos"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TALLIES = (
    "tally_episodes_counted",
    "tally_jobs_counted",
    "tally_episodes_host_error",
    "tally_episodes_self_test_failed",
)


def upgrade() -> None:
    with op.batch_alter_table("collections") as batch_op:
        for name in _TALLIES:
            batch_op.add_column(sa.Column(name, sa.Integer(), nullable=False, server_default="0"))
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.add_column(sa.Column("collection_use", sa.String(32), nullable=True))
        batch_op.drop_index("ix_jobs_collection_id")
        batch_op.create_index("ix_jobs_collection_state", ["collection_id", "state"])
        batch_op.create_index("ix_jobs_collection_newest", ["collection_id", "id"])
    with op.batch_alter_table("self_tests") as batch_op:
        batch_op.create_index("ix_self_tests_job", ["job_id", "id"])
    _count_existing_collections()


def _count_existing_collections() -> None:
    """The sums of each existing collection, by the rule of ``collection_tally.use_of``
    (in Core over this revision's columns: the ORM models follow the newest schema)."""
    from trifinger_cluster.policy_interface.protocol.collection_api import CollectionJobUse
    from trifinger_cluster.policy_interface.protocol.names import JobStatus
    from trifinger_cluster.server.collection_tally import episodes_in, tally_changes, use_of

    bind = op.get_bind()
    jobs = sa.table(
        "jobs",
        sa.column("id", sa.Integer),
        sa.column("collection_id", sa.Integer),
        sa.column("state", sa.String),
        sa.column("results_summary", sa.JSON),
        sa.column("host_errors", sa.Integer),
        sa.column("attempt", sa.Integer),
        sa.column("collection_use", sa.String),
    )
    self_tests = sa.table(
        "self_tests", sa.column("id", sa.Integer), sa.column("job_id", sa.Integer),
        sa.column("passed", sa.Boolean),
    )  # fmt: skip
    collections = sa.table("collections", *(sa.column(name, sa.Integer) for name in _TALLIES))
    collections.append_column(sa.column("id", sa.Integer))
    newest = (
        sa.select(self_tests.c.job_id, sa.func.max(self_tests.c.id).label("id"))
        .where(self_tests.c.job_id.is_not(None))
        .group_by(self_tests.c.job_id)
        .subquery()
    )
    rows = bind.execute(
        sa.select(
            jobs.c.id, jobs.c.collection_id, jobs.c.state, jobs.c.results_summary,
            jobs.c.host_errors, jobs.c.attempt, self_tests.c.passed,
        )
        .outerjoin(newest, newest.c.job_id == jobs.c.id)
        .outerjoin(self_tests, self_tests.c.id == newest.c.id)
        .where(jobs.c.collection_id.is_not(None))
    ).all()  # fmt: skip
    sums: dict[int, dict[str, int]] = {}
    for job_id, collection_id, state, results, host_errors, attempt, passed in rows:
        status = JobStatus(state)
        use = use_of(status, episodes_in(status, results), host_errors, attempt, passed)
        if use is CollectionJobUse.PENDING:
            continue
        bind.execute(jobs.update().where(jobs.c.id == job_id).values(collection_use=use.value))
        totals = sums.setdefault(collection_id, dict.fromkeys(_TALLIES, 0))
        for name, value in tally_changes(use, episodes_in(status, results), 1).items():
            totals[name] += value
    for collection_id, totals in sums.items():
        bind.execute(collections.update().where(collections.c.id == collection_id).values(**totals))


def downgrade() -> None:
    with op.batch_alter_table("self_tests") as batch_op:
        batch_op.drop_index("ix_self_tests_job")
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.drop_index("ix_jobs_collection_newest")
        batch_op.drop_index("ix_jobs_collection_state")
        batch_op.create_index("ix_jobs_collection_id", ["collection_id"])
        batch_op.drop_column("collection_use")
    with op.batch_alter_table("collections") as batch_op:
        for name in reversed(_TALLIES):
            batch_op.drop_column(name)

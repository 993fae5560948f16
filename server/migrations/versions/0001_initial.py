"""Initial schema: every table of ``server/models.py``.

Revision ID: 0001_initial
Revises:
Create Date: 2026-12-12

Generated with autogenerate against an empty SQLite database, then reviewed by hand:

- ``robots.current_job_id -> jobs.id`` closes a cycle (jobs reference robots), so the
  foreign key ``fk_robot_current_job`` is added after ``jobs`` exists. The batch block is
  an ``ALTER TABLE ... ADD CONSTRAINT`` on PostgreSQL and a table copy on SQLite (which
  cannot ALTER constraints); ``robots`` is empty at that point.
- Enums are plain ``VARCHAR(32)`` (``native_enum=False``) holding the values, with no CHECK
  constraint (``create_constraint`` is off by default): adding a state needs no migration
  of the column, and the ORM validates values.
- Column defaults are Python-side (``default=utcnow``, ...), so there are no server
  defaults: rows written outside the ORM must give every NOT NULL column.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001_initial"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

ROLES = ("researcher", "operator", "admin")
ROBOT_STATES = ("idle", "busy", "draining", "deactivated", "offline")
JOB_STATES = (
    "queued",
    "preparing",
    "running",
    "self_test",
    "succeeded",
    "failed",
    "host_error",
    "cancelled",
    "timed_out",
)


def _enum(values: tuple[str, ...], name: str) -> sa.Enum:
    return sa.Enum(*values, name=name, native_enum=False, length=32)


def _tz() -> sa.DateTime:
    return sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "users",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("role", _enum(ROLES, "role"), nullable=False),
        sa.Column("email", sa.String(length=256), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("last_served_at", _tz(), nullable=True),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("name"),
    )

    # current_job_id's foreign key comes after "jobs" (below).
    op.create_table(
        "robots",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("backend", sa.String(length=16), nullable=False),
        sa.Column("state", _enum(ROBOT_STATES, "robot_state"), nullable=False),
        sa.Column("state_reason", sa.Text(), nullable=True),
        sa.Column("state_changed_at", _tz(), nullable=False),
        sa.Column("state_changed_by", sa.String(length=64), nullable=True),
        sa.Column("last_heartbeat_at", _tz(), nullable=True),
        sa.Column("current_job_id", sa.Integer(), nullable=True),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("name"),
    )
    op.create_index("ix_robots_state", "robots", ["state"], unique=False)

    op.create_table(
        "api_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(length=128), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=True),
        sa.Column("robot_id", sa.Integer(), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("revoked_at", _tz(), nullable=True),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"]),
        sa.ForeignKeyConstraint(["user_id"], ["users.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    # unique=True with index=True on the column: one unique index, no separate constraint.
    op.create_index("ix_api_tokens_token_hash", "api_tokens", ["token_hash"], unique=True)
    op.create_index("ix_api_tokens_user_id", "api_tokens", ["user_id"], unique=False)
    op.create_index("ix_api_tokens_robot_id", "api_tokens", ["robot_id"], unique=False)

    op.create_table(
        "evaluations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("task", sa.String(length=16), nullable=False),
        sa.Column("repository", sa.Text(), nullable=False),
        sa.Column("ref", sa.String(length=256), nullable=False),
        sa.Column("n_robots", sa.Integer(), nullable=False),
        sa.Column("created_at", _tz(), nullable=False),
        sa.ForeignKeyConstraint(["user_id"], ["users.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_evaluations_user_id", "evaluations", ["user_id"], unique=False)

    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("state", _enum(JOB_STATES, "job_status"), nullable=False),
        sa.Column("task", sa.String(length=16), nullable=False),
        sa.Column("repository", sa.Text(), nullable=False),
        sa.Column("ref", sa.String(length=256), nullable=False),
        sa.Column("commit", sa.String(length=64), nullable=True),
        sa.Column("n_episodes", sa.Integer(), nullable=False),
        sa.Column("episode_length", sa.Integer(), nullable=True),
        sa.Column("clock", sa.String(length=16), nullable=False),
        sa.Column("requested_robot_id", sa.Integer(), nullable=True),
        sa.Column("robot_id", sa.Integer(), nullable=True),
        sa.Column("excluded_robot_ids", sa.JSON(), nullable=False),
        sa.Column("dispatched_at", _tz(), nullable=True),
        sa.Column("evaluation_id", sa.Integer(), nullable=True),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("host_errors", sa.Integer(), nullable=False),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("progress_episode", sa.Integer(), nullable=False),
        sa.Column("progress_step", sa.Integer(), nullable=False),
        sa.Column("progress_episode_length", sa.Integer(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("results_summary", sa.JSON(), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("queued_at", _tz(), nullable=True),
        sa.Column("started_at", _tz(), nullable=True),
        sa.Column("finished_at", _tz(), nullable=True),
        sa.Column("state_changed_at", _tz(), nullable=False),
        sa.Column("wall_time_s", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(["evaluation_id"], ["evaluations.id"]),
        sa.ForeignKeyConstraint(["requested_robot_id"], ["robots.id"]),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"]),
        sa.ForeignKeyConstraint(["user_id"], ["users.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_jobs_evaluation_id", "jobs", ["evaluation_id"], unique=False)
    op.create_index("ix_jobs_robot_id", "jobs", ["robot_id"], unique=False)
    op.create_index("ix_jobs_state_created", "jobs", ["state", "created_at"], unique=False)
    op.create_index("ix_jobs_user_state", "jobs", ["user_id", "state"], unique=False)

    # The cycle's second half (use_alter=True in the model).
    with op.batch_alter_table("robots") as batch_op:
        batch_op.create_foreign_key("fk_robot_current_job", "jobs", ["current_job_id"], ["id"])

    op.create_table(
        "job_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_job_events_job_id", "job_events", ["job_id"], unique=False)

    op.create_table(
        "self_tests",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("robot_id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("passed", sa.Boolean(), nullable=False),
        sa.Column("summary", sa.Text(), nullable=False),
        sa.Column("checks", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"]),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_self_tests_robot_id", "self_tests", ["robot_id"], unique=False)

    op.create_table(
        "artifacts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", _tz(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("job_id", "attempt", "name"),
    )
    op.create_index("ix_artifacts_job_id", "artifacts", ["job_id"], unique=False)


def downgrade() -> None:
    op.drop_table("artifacts")
    op.drop_table("self_tests")
    op.drop_table("job_events")
    with op.batch_alter_table("robots") as batch_op:
        batch_op.drop_constraint("fk_robot_current_job", type_="foreignkey")
    op.drop_table("jobs")
    op.drop_table("evaluations")
    op.drop_table("api_tokens")
    op.drop_table("robots")
    op.drop_table("users")

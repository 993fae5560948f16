"""Evaluation trials: when the dispatcher gave up waiting for a job's robot.

Revision ID: 0003_evaluation_trials
Revises: 0002_alerts
Create Date: 2027-01-10

One nullable column on ``jobs``: an evaluation's job whose robot stayed out of service
longer than ``evaluation_robot_wait_s`` is cancelled, and this records when, so that the
evaluation's missing trials are a plain query (``robot_wait_expired_at IS NOT NULL``).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003_evaluation_trials"
down_revision: str | Sequence[str] | None = "0002_alerts"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column(
        "jobs", sa.Column("robot_wait_expired_at", sa.DateTime(timezone=True), nullable=True)
    )


def downgrade() -> None:
    # batch mode: SQLite rebuilds the table (older SQLite versions cannot drop a column)
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("robot_wait_expired_at")

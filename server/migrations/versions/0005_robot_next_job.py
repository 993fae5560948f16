"""A robot's next job: the job it claimed ahead, prepared while its current job ends.

Revision ID: 0005_robot_next_job
Revises: 0004_api_instances
Create Date: 2026-12-17

One nullable column. A worker claims the next job during its current job's last
episode (``server/claim_ahead.py``), so that the robot goes from one job's end to the
next job's first action without waiting for a fetch, a build or a policy start.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005_robot_next_job"
down_revision: str | Sequence[str] | None = "0004_api_instances"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # batch mode: SQLite rebuilds the table to add the foreign key
    with op.batch_alter_table("robots") as batch_op:
        batch_op.add_column(sa.Column("next_job_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key("fk_robot_next_job", "jobs", ["next_job_id"], ["id"])


def downgrade() -> None:
    with op.batch_alter_table("robots") as batch_op:
        batch_op.drop_constraint("fk_robot_next_job", type_="foreignkey")
        batch_op.drop_column("next_job_id")

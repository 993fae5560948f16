"""API instances: which API processes serve, and since when without a break.

Revision ID: 0004_api_instances
Revises: 0003_evaluation_trials
Create Date: 2026-12-17

A new table only. The dispatcher's reaper reads it to tell a robot that went silent
from an API that was not there to hear the robot (``server/api_liveness.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_api_instances"
down_revision: str | Sequence[str] | None = "0003_evaluation_trials"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "api_instances",
        sa.Column("id", sa.String(length=64), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("available_since", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_seen_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_api_instances_last_seen_at", "api_instances", ["last_seen_at"])


def downgrade() -> None:
    op.drop_index("ix_api_instances_last_seen_at", table_name="api_instances")
    op.drop_table("api_instances")

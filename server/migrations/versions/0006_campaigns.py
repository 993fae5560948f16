"""Benchmark campaigns, named robot sets and the datasets' reference values.

Revision ID: 0006_campaigns
Revises: 0005_robot_next_job
Create Date: 2026-12-18

A campaign is one algorithm's seeds, each an evaluation on the same robots
(``server/campaigns.py``); ``evaluations`` gains the campaign and seed it belongs to.
Robot sets name the robots of a hold-out evaluation; dataset references hold the
leaderboard's 'data' column.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006_campaigns"
down_revision: str | Sequence[str] | None = "0005_robot_next_job"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "campaigns",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(64), nullable=False, unique=True),
        sa.Column("user_id", sa.Integer(), sa.ForeignKey("users.id"), nullable=False),
        sa.Column("task", sa.String(16), nullable=False),
        sa.Column("dataset", sa.String(64), nullable=False),
        sa.Column("algorithm", sa.String(64), nullable=False),
        sa.Column("robot_set", sa.String(64), nullable=False),
        sa.Column("robots", sa.JSON(), nullable=False),
        sa.Column("n_episodes", sa.Integer(), nullable=False),
        sa.Column("episode_length", sa.Integer(), nullable=True),
        sa.Column("clock", sa.String(16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("cancelled_at", sa.DateTime(timezone=True), nullable=True),
    )
    op.create_index("ix_campaigns_user_id", "campaigns", ["user_id"])
    op.create_index("ix_campaigns_board", "campaigns", ["task", "dataset", "robot_set"])
    op.create_table(
        "robot_sets",
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("robots", sa.JSON(), nullable=False),
        sa.Column("description", sa.Text(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "dataset_references",
        sa.Column("task", sa.String(16), primary_key=True),
        sa.Column("dataset", sa.String(64), primary_key=True),
        sa.Column("values", sa.JSON(), nullable=False),
        sa.Column("source", sa.String(128), nullable=False),
        sa.Column("note", sa.Text(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
    )
    # batch mode: SQLite rebuilds the table to add the foreign key
    with op.batch_alter_table("evaluations") as batch_op:
        batch_op.add_column(sa.Column("campaign_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("seed", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            "fk_evaluations_campaign_id", "campaigns", ["campaign_id"], ["id"]
        )
        batch_op.create_index("ix_evaluations_campaign_id", ["campaign_id"])


def downgrade() -> None:
    with op.batch_alter_table("evaluations") as batch_op:
        batch_op.drop_index("ix_evaluations_campaign_id")
        batch_op.drop_constraint("fk_evaluations_campaign_id", type_="foreignkey")
        batch_op.drop_column("seed")
        batch_op.drop_column("campaign_id")
    op.drop_table("dataset_references")
    op.drop_table("robot_sets")
    op.drop_index("ix_campaigns_board", table_name="campaigns")
    op.drop_index("ix_campaigns_user_id", table_name="campaigns")
    op.drop_table("campaigns")

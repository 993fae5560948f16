"""Data-collection campaigns, and the job options they set.

Revision ID: 0007_collections
Revises: 0006_campaigns
Create Date: 2026-12-18

A collection runs one policy on a set of robots until a target number of episodes is
recorded (``server/data_collection.py``), and ``dataset_builds`` its last merge into a
dataset (``server/collection_dataset.py``). ``jobs`` gains the collection it collects for and
two options any job may have: action noise added by the worker, and camera images
recorded in the episode log.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007_collections"
down_revision: str | Sequence[str] | None = "0006_campaigns"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "collections",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(64), nullable=False, unique=True),
        sa.Column("user_id", sa.Integer(), sa.ForeignKey("users.id"), nullable=False),
        sa.Column("task", sa.String(16), nullable=False),
        sa.Column("repository", sa.Text(), nullable=False),
        sa.Column("ref", sa.String(256), nullable=False),
        sa.Column("target_episodes", sa.Integer(), nullable=False),
        sa.Column("target_hours", sa.Float(), nullable=True),
        sa.Column("robots", sa.JSON(), nullable=False),
        sa.Column("episodes_per_job", sa.Integer(), nullable=False),
        sa.Column("episode_length", sa.Integer(), nullable=True),
        sa.Column("clock", sa.String(16), nullable=False),
        sa.Column("action_noise", sa.JSON(), nullable=True),
        sa.Column("record_images", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("cancelled_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("failure", sa.Text(), nullable=True),
    )
    op.create_index("ix_collections_user_id", "collections", ["user_id"])
    op.create_table(
        "dataset_builds",
        sa.Column("collection_id", sa.Integer(), sa.ForeignKey("collections.id"), primary_key=True),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("ready_number", sa.Integer(), nullable=True),
        sa.Column("include_failed_self_test", sa.Boolean(), nullable=False),
        sa.Column("minari", sa.Boolean(), nullable=False),
        sa.Column("requested_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("builder", sa.String(64), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("n_episodes", sa.Integer(), nullable=False),
        sa.Column("n_transitions", sa.Integer(), nullable=False),
        sa.Column("files", sa.JSON(), nullable=False),
        sa.Column("statistics", sa.JSON(), nullable=False),
    )
    # batch mode: SQLite rebuilds the table to add the foreign key
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.add_column(sa.Column("action_noise", sa.JSON(), nullable=True))
        batch_op.add_column(
            sa.Column("record_images", sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch_op.add_column(sa.Column("collection_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            "fk_jobs_collection_id", "collections", ["collection_id"], ["id"]
        )
        batch_op.create_index("ix_jobs_collection_id", ["collection_id"])


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.drop_index("ix_jobs_collection_id")
        batch_op.drop_constraint("fk_jobs_collection_id", type_="foreignkey")
        batch_op.drop_column("collection_id")
        batch_op.drop_column("record_images")
        batch_op.drop_column("action_noise")
    op.drop_table("dataset_builds")
    op.drop_index("ix_collections_user_id", table_name="collections")
    op.drop_table("collections")

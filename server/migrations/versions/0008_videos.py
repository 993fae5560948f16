"""Episode videos of a job: asked for or not, and where their rendering stands.

Revision ID: 0008_videos
Revises: 0007_collections
Create Date: 2026-12-18

The robot's worker renders a job's episode videos after the job has ended
(``worker/video_spool.py``) and uploads them as artifacts; ``video_state`` is
``policy_interface.protocol.names.VideoState``. Jobs from before have none: ``off``.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008_videos"
down_revision: str | Sequence[str] | None = "0007_collections"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.add_column(
            sa.Column("video_state", sa.String(16), nullable=False, server_default="off")
        )
        batch_op.add_column(sa.Column("video_message", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.drop_column("video_message")
        batch_op.drop_column("video_state")

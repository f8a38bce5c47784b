"""writer fencing: the one-row writer_lease table (owner, epoch, last batch marker)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17 09:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    lease = op.create_table(
        "writer_lease",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("owner", sa.String(length=200), nullable=True),
        sa.Column("epoch", sa.BigInteger(), nullable=False),
        sa.Column("last_batch", sa.String(length=64), nullable=True),
        sa.Column("acquired_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_writer_lease")),
    )
    # The row exists from the start: commits only ever UPDATE it (epoch 0: nobody yet).
    op.bulk_insert(lease, [{"id": 1, "epoch": 0}])


def downgrade() -> None:
    op.drop_table("writer_lease")

"""the default learner: label confidence, query priority, the stream's controller state

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-17 08:50:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # NULL for rows written before this revision: their labels come from center copy,
    # whose confidence the service reports as 1 for a labelled object.
    with op.batch_alter_table("objects", schema=None) as batch_op:
        batch_op.add_column(sa.Column("label_confidence", sa.Float(), nullable=True))
    # The queue's order (expected gain of an answer); NULL: order by cluster_size.
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.add_column(sa.Column("priority", sa.Float(), nullable=True))
    # What a learner keeps besides graph, labels and queries (its query controller), JSON.
    with op.batch_alter_table("streams", schema=None) as batch_op:
        batch_op.add_column(sa.Column("learner_state", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("streams", schema=None) as batch_op:
        batch_op.drop_column("learner_state")
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.drop_column("priority")
    with op.batch_alter_table("objects", schema=None) as batch_op:
        batch_op.drop_column("label_confidence")

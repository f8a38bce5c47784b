"""label confidence: how sure the learner is of an object's current label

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


def downgrade() -> None:
    with op.batch_alter_table("objects", schema=None) as batch_op:
        batch_op.drop_column("label_confidence")

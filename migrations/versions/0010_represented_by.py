"""objects.represented_by: the default learner's queue weight (issue 12)

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-17 23:35:00

The default learner orders its questions by how far each is from the answers times
√(1 + m), where m counts the later objects whose nearest asked object it was when they
came. Each object keeps that asked object's id, written once with the object, so that a
restart counts m again without measuring a distance. NULL: asked itself, the first of
its stream, a stream of the paper's method, or stored before this column (its question
then weighs as if it stood for itself alone).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None

_ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    # A plain ADD COLUMN on both databases: a batch copy of objects would trip the
    # foreign keys of the tables that reference it (SQLite) and rewrite every row.
    op.add_column("objects", sa.Column("represented_by", _ID, nullable=True))


def downgrade() -> None:
    op.drop_column("objects", "represented_by")  # (SQLite ≥ 3.35 drops a column in place)

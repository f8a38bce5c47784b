"""robot keys scoped to streams

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17 16:00:00

``api_keys.streams`` is the names of the streams a key may post to and read, as one
JSON list (a scope is small and read whole with the key). NULL is every stream, as
before: existing keys keep working unchanged.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("api_keys", schema=None) as batch_op:
        batch_op.add_column(sa.Column("streams", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("api_keys", schema=None) as batch_op:
        batch_op.drop_column("streams")

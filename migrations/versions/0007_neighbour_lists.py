"""neighbour lists: each object's k nearest answers, kept for restarts (issue 12)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17 18:40:00

The default learner labels every object from its k nearest human answers. Without
these rows a restart recomputes every list from every answer (n · answers · d L1
work: about an hour at the paper's scale); with them it reads n rows. One row per
object of a default-learner stream: ``answer_ids`` the k answers' object ids and
``distances`` their L1 distances, each as k little-endian 8-byte values (int64,
float64: the distances bit for bit as computed; −1 / inf pad a list of fewer than k).
The writer writes a row in the transaction of the change that moves it.

Streams stored before this revision have no rows: their lists are recomputed at
the next start, as before, and written with the stream's next change. Nothing is
computed here (that needs the learner and every vector).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "object_neighbours",
        sa.Column(
            "object_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False
        ),
        sa.Column("answer_ids", sa.LargeBinary(), nullable=False),
        sa.Column("distances", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["object_id"],
            ["objects.id"],
            name=op.f("fk_object_neighbours_object_id_objects"),
        ),
        sa.PrimaryKeyConstraint("object_id", name=op.f("pk_object_neighbours")),
    )


def downgrade() -> None:
    # The lists are a cache of what the answers and vectors determine: 0006 recomputes them.
    op.drop_table("object_neighbours")

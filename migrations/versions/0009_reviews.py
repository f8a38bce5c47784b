"""reviews: the review queue's verdicts (issue 16)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17 18:40:00

One row per verdict a supervisor gave on a label no human gave (``propagated`` or
``predicted``): who, when, which object, the label as it was shown (its source and
confidence), why it was shown (``uncertain``: the queue's head; ``sampled``: drawn at
random among the rest), the verdict (``agree``, ``correct``, ``skip``) and the
corrected label. Append-only; existing stores start with none.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

_ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    op.create_table(
        "reviews",
        sa.Column("id", _ID, nullable=False),
        sa.Column("stream_id", _ID, nullable=False),
        sa.Column("object_id", _ID, nullable=False),
        sa.Column("user_id", _ID, nullable=True),
        sa.Column("verdict", sa.String(length=16), nullable=False),
        sa.Column("reason", sa.String(length=16), nullable=False),
        sa.Column("shown_label", sa.String(length=200), nullable=True),
        sa.Column("shown_source", sa.String(length=16), nullable=False),
        sa.Column("shown_confidence", sa.Float(), nullable=True),
        sa.Column("label", sa.String(length=200), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["stream_id"], ["streams.id"], name=op.f("fk_reviews_stream_id_streams")
        ),
        sa.ForeignKeyConstraint(
            ["object_id"], ["objects.id"], name=op.f("fk_reviews_object_id_objects")
        ),
        sa.ForeignKeyConstraint(["user_id"], ["users.id"], name=op.f("fk_reviews_user_id_users")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_reviews")),
    )
    with op.batch_alter_table("reviews", schema=None) as batch_op:
        batch_op.create_index("ix_reviews_stream_verdict", ["stream_id", "verdict"], unique=False)
        batch_op.create_index(batch_op.f("ix_reviews_object_id"), ["object_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("reviews", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_reviews_object_id"))
        batch_op.drop_index("ix_reviews_stream_verdict")
    op.drop_table("reviews")

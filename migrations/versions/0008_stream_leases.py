"""stream leases: one fenced owner per stream: the lease table of the writer role (issue 14)

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-17 18:40:00

``stream_leases``: which ``oscl serve --role writer`` owns a stream, at which epoch,
until when (``app.db.leases``). ``inbox``: the writes an ``--role api`` process
forwards to a stream's owner, with the owner's answer written in the commit that
applied them (``app.db.inbox``). Created on every store (they stay empty under the
single process, role ``all``); the partial index is PostgreSQL's only.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

Id = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    op.create_table(
        "stream_leases",
        sa.Column("stream", sa.String(length=200), nullable=False),
        sa.Column("owner", sa.String(length=200), nullable=False),
        sa.Column("epoch", sa.BigInteger(), nullable=False),
        sa.Column("expires", sa.DateTime(timezone=True), nullable=False),
        # The marker of the owner's last group commit on the stream.
        sa.Column("last_batch", sa.String(length=64), nullable=True),
        sa.PrimaryKeyConstraint("stream", name=op.f("pk_stream_leases")),
    )
    op.create_table(
        "inbox",
        sa.Column("id", Id, autoincrement=True, nullable=False),
        sa.Column("stream", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),  # JSON
        sa.Column("blob", sa.LargeBinary(), nullable=True),  # feature vectors, media
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("done_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("ok", sa.Boolean(), nullable=True),
        sa.Column("result", sa.Text(), nullable=True),  # JSON: the result, or the error
        sa.Column("batch", sa.String(length=64), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_inbox")),
    )
    op.create_index(
        "ix_inbox_pending",
        "inbox",
        ["stream", "id"],
        postgresql_where=sa.text("done_at IS NULL"),
    )


def downgrade() -> None:
    op.drop_index("ix_inbox_pending", table_name="inbox")
    op.drop_table("inbox")
    op.drop_table("stream_leases")

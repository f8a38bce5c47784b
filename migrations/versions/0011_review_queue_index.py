"""the review queue's indexes (issue 16)

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-18 01:45:00

``GET /review/next`` read every object of the stream and sorted the machine labels per
request. ``ix_objects_review_queue`` holds only the labels no human gave (a partial
index on both databases) by stream and confidence, with their cluster: the least sure
labels are one end of a stream's range (those without a confidence, then the lowest),
and the clusters at one confidence are one range of it. The predicate must read exactly
as :mod:`app.db.reads.review` writes it.
``ix_reviews_user`` serves a reviewer's count of verdicts in a stream and their skips.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

_WHERE = "label_source IN ('propagated', 'predicted') AND label IS NOT NULL"


def upgrade() -> None:
    op.create_index(
        "ix_objects_review_queue",
        "objects",
        ["stream_id", "label_confidence", "center_id"],
        sqlite_where=sa.text(_WHERE),
        postgresql_where=sa.text(_WHERE),
    )
    op.create_index("ix_reviews_user", "reviews", ["user_id", "stream_id", "verdict", "object_id"])


def downgrade() -> None:
    op.drop_index("ix_reviews_user", table_name="reviews")
    op.drop_index("ix_objects_review_queue", table_name="objects")

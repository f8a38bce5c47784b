"""reviews: the review queue's verdicts (issue 16)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17 18:40:00

Reserved in the migration chain; filled in by the change that needs it (until
then it changes nothing).
"""

from __future__ import annotations

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass

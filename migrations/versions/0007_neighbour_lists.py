"""neighbour lists: each object's k nearest answers, kept for restarts (issue 12)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17 18:40:00

Reserved in the migration chain; filled in by the change that needs it (until
then it changes nothing).
"""

from __future__ import annotations

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass

"""stream leases: one fenced owner per stream: the lease table of the writer role (issue 14)

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-17 18:40:00

Reserved in the migration chain; filled in by the change that needs it (until
then it changes nothing).
"""

from __future__ import annotations

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass

"""id sequences: the writer's ids come from PostgreSQL sequences, past every stored id

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17 16:15:00

The writer reserves its stream, object, query, answer and event ids in blocks from
``<table>_id_seq`` (``app.db.ids``). The tables' BIGSERIAL columns already own such
a sequence, never advanced since the writer wrote explicit ids: each is created if
missing and set so that its next value is ``max(id) + 1`` of the stored rows (1 on
an empty table). SQLite keeps ``max(id) + 1`` under its lock file: nothing to do.
"""

from __future__ import annotations

from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

TABLES = ("streams", "objects", "queries", "answers", "events")


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    for t in TABLES:
        op.execute(f"CREATE SEQUENCE IF NOT EXISTS {t}_id_seq OWNED BY {t}.id")
        # is_called false: the next nextval returns exactly this value.
        op.execute(
            f"SELECT setval('{t}_id_seq', (SELECT coalesce(max(id), 0) + 1 FROM {t}), false)"
        )


def downgrade() -> None:
    # The sequences stay (they are the columns' own); the writer of 0005 ignores them.
    pass

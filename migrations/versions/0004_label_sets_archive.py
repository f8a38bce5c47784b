"""label sets per stream, archived streams

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17 12:00:00

``streams.label_set`` is the stream's label set as one JSON document (the labels with
their aliases, hotkey and colour, and whether the set is closed): a set is small, is
read and written whole, and changes in the same group commit as the objects a rename
relabels. ``streams.archived_at`` marks a stream that takes no new objects.

Existing streams get a set grown from their human labels, most frequent first (keys
1–9 to the first nine); a label that differs from an earlier one only in case becomes
that one's alias, and the service relabels its objects to that label's name when it
starts (``Writer.start``).
"""

from __future__ import annotations

import json

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

# The colours a grown set hands out (app.services.labelset.PALETTE, copied: a migration
# must not change when the service does).
_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def upgrade() -> None:
    with op.batch_alter_table("streams", schema=None) as batch_op:
        batch_op.add_column(sa.Column("label_set", sa.Text(), nullable=True))
        batch_op.add_column(sa.Column("archived_at", sa.DateTime(timezone=True), nullable=True))
    conn = op.get_bind()
    streams = sa.table("streams", sa.column("id", sa.Integer), sa.column("label_set", sa.Text))
    objects = sa.table(
        "objects",
        sa.column("stream_id", sa.Integer),
        sa.column("label", sa.String),
        sa.column("label_source", sa.String),
    )
    rows = conn.execute(
        sa.select(objects.c.stream_id, objects.c.label, sa.func.count())
        .where(objects.c.label_source == "human")
        .group_by(objects.c.stream_id, objects.c.label)
    ).all()
    used: dict[int, list[tuple[str, int]]] = {}
    for stream_id, label, n in rows:
        used.setdefault(int(stream_id), []).append((str(label), int(n)))
    for stream_id, counts in used.items():
        labels: list[dict[str, object]] = []
        by_fold: dict[str, dict[str, object]] = {}
        for label, _ in sorted(counts, key=lambda c: (-c[1], c[0])):
            entry = by_fold.get(label.casefold())
            if entry is not None:
                aliases = entry["aliases"]
                assert isinstance(aliases, list)
                aliases.append(label)
                continue
            i = len(labels)
            entry = {
                "name": label,
                "aliases": [],
                "key": i + 1 if i < 9 else None,
                "colour": _PALETTE[i % len(_PALETTE)],
            }
            labels.append(entry)
            by_fold[label.casefold()] = entry
        doc = json.dumps({"closed": False, "labels": labels}, sort_keys=True)
        conn.execute(streams.update().where(streams.c.id == stream_id).values(label_set=doc))


def downgrade() -> None:
    with op.batch_alter_table("streams", schema=None) as batch_op:
        batch_op.drop_column("archived_at")
        batch_op.drop_column("label_set")

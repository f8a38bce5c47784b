"""The tables (SQLAlchemy 2 declarative). API schemas live in ``app.api.schemas``.

The persisted graph is the source of truth: ``objects`` holds each vertex's role,
center and stored dissimilarity, ``features`` its vector, and together they rebuild
the clusterer exactly (``StreamGraph.from_state``) without re-running insertions.
The writer gives rows their ids before the commit, so that a batch is written in one
``executemany``; it takes them from the database (:mod:`app.db.ids`: PostgreSQL
sequences reserved in blocks; on SQLite, whose lock file admits one writer,
``max(id) + 1`` read at each load).
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import (
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = [
    "Answer",
    "ApiKey",
    "Base",
    "Event",
    "Feature",
    "Media",
    "Object",
    "ObjectNeighbours",
    "Query",
    "Review",
    "Stream",
    "Token",
    "User",
    "WriterLease",
]

# BIGINT on PostgreSQL, INTEGER (the rowid alias) on SQLite.
Id = BigInteger().with_variant(Integer(), "sqlite")

_NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


# The labels no human gave: the rows of the review queue's partial index.
_MACHINE_LABELS = "label_source IN ('propagated', 'predicted') AND label IS NOT NULL"


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=_NAMING)


class Stream(Base):
    """One object stream: one clusterer, its parameters, the dimension of its vectors."""

    __tablename__ = "streams"
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    # JSON: the clusterer's get_params(), and under "learner" the learner's kind and params.
    params: Mapped[str] = mapped_column(Text)
    learner_state: Mapped[str | None] = mapped_column(Text)  # JSON: e.g. the query controller
    dim: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    # JSON: the label set (app.services.labelset.LabelSet.to_json); NULL: empty and open.
    label_set: Mapped[str | None] = mapped_column(Text)
    archived_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class Object(Base):
    """A posted object = a vertex of its stream's graph, with its current label."""

    __tablename__ = "objects"
    __table_args__ = (
        UniqueConstraint("stream_id", "vertex", name="uq_objects_stream_vertex"),
        Index("ix_objects_center", "center_id"),
        # The review queue's (migration 0011; app.db.reads.review writes its terms alike).
        Index(
            "ix_objects_review_queue",
            "stream_id",
            "label_confidence",
            "center_id",
            sqlite_where=text(_MACHINE_LABELS),
            postgresql_where=text(_MACHINE_LABELS),
        ),
    )
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    stream_id: Mapped[int] = mapped_column(ForeignKey("streams.id"))
    vertex: Mapped[int] = mapped_column(Integer)  # insertion index within the stream
    kind: Mapped[str] = mapped_column(String(16))  # features | rgbd | points
    role: Mapped[int] = mapped_column(Integer)  # oscl_core.cluster.events.Role
    center_id: Mapped[int] = mapped_column(Id)  # object id of its center (itself if a center)
    # δ = 1/s to its center as the clusterer stored it (NULL for a center).
    stored_delta: Mapped[float | None] = mapped_column(Float(precision=53))
    queried: Mapped[bool] = mapped_column(Boolean, default=False)
    # The default learner: the object asked about that was nearest when this one came,
    # whose question this one adds weight to (NULL: asked itself, the first, or exemplar).
    represented_by: Mapped[int | None] = mapped_column(Id)
    label: Mapped[str | None] = mapped_column(String(200))
    label_source: Mapped[str] = mapped_column(String(16))  # human|propagated|predicted|pending
    # How sure the learner is of ``label`` (0–1); NULL where it was written without one.
    label_confidence: Mapped[float | None] = mapped_column(Float)
    labelled_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    source_ref: Mapped[str | None] = mapped_column(String(200))
    ground_truth: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class Feature(Base):
    """An object's feature vector (raw little-endian bytes of ``dtype``)."""

    __tablename__ = "features"
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id"), primary_key=True)
    dtype: Mapped[str] = mapped_column(String(16))
    data: Mapped[bytes] = mapped_column(LargeBinary)


class ObjectNeighbours(Base):
    """An object's k nearest human answers (the default learner's), kept for restarts.

    ``answer_ids``: their object ids, ``distances``: their L1 distances, nearest first,
    each k little-endian 8-byte values (int64, float64 bit for bit; −1 / inf pad a list
    of fewer than k). Written with the change that moves the list (migration 0007); an
    object without a row has its list recomputed at load.
    """

    __tablename__ = "object_neighbours"
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id"), primary_key=True)
    answer_ids: Mapped[bytes] = mapped_column(LargeBinary)
    distances: Mapped[bytes] = mapped_column(LargeBinary)


class Media(Base):
    """What the robot sent besides the vector (PNG crops, points), for the supervisor's view."""

    __tablename__ = "media"
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(16), primary_key=True)  # rgb | depth | mask | points
    content_type: Mapped[str] = mapped_column(String(64))
    data: Mapped[bytes] = mapped_column(LargeBinary)


class Query(Base):
    """A label query about a center; most valuable (largest unlabelled cluster) first."""

    __tablename__ = "queries"
    __table_args__ = (Index("ix_queries_queue", "status", "cluster_size"),)
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    stream_id: Mapped[int] = mapped_column(ForeignKey("streams.id"))
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id"), index=True)
    status: Mapped[str] = mapped_column(String(16))  # pending | answered | withdrawn
    cluster_size: Mapped[int] = mapped_column(Integer)
    priority: Mapped[float | None] = mapped_column(Float)  # expected gain; NULL: cluster_size
    suggested_label: Mapped[str | None] = mapped_column(String(200))
    suggested_similarity: Mapped[float | None] = mapped_column(Float(precision=53))
    suggested_from: Mapped[int | None] = mapped_column(Id)  # object id of that center
    leased_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    answer: Mapped[str | None] = mapped_column(String(200))
    answered_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    answered_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class Answer(Base):
    """Append-only record of every human input: answers, relabels and undos."""

    __tablename__ = "answers"
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id"), index=True)
    query_id: Mapped[int | None] = mapped_column(ForeignKey("queries.id"))
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    action: Mapped[str] = mapped_column(String(16))  # answer | relabel | undo
    label: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class Review(Base):
    """A supervisor's second look at a label no human gave (the review queue, issue 16).

    Written by :class:`app.db.reviews.ReviewStore`, not by the writer: a verdict is a
    record about the graph, never a change of it (an agreement or a correction goes to
    the writer as a human label first, and is recorded here once that is stored).
    """

    __tablename__ = "reviews"
    __table_args__ = (
        Index("ix_reviews_stream_verdict", "stream_id", "verdict"),
        Index("ix_reviews_user", "user_id", "stream_id", "verdict", "object_id"),
    )
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    stream_id: Mapped[int] = mapped_column(ForeignKey("streams.id"))
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id"), index=True)
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    verdict: Mapped[str] = mapped_column(String(16))  # agree | correct | skip
    reason: Mapped[str] = mapped_column(String(16))  # uncertain | sampled: why it was shown
    # The label as the reviewer saw it.
    shown_label: Mapped[str | None] = mapped_column(String(200))
    shown_source: Mapped[str] = mapped_column(String(16))  # propagated | predicted
    shown_confidence: Mapped[float | None] = mapped_column(Float)
    label: Mapped[str | None] = mapped_column(String(200))  # the correction, as stored
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class User(Base):
    __tablename__ = "users"
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    role: Mapped[str] = mapped_column(String(16))  # admin | supervisor
    password_hash: Mapped[str] = mapped_column(String(200))
    disabled: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class ApiKey(Base):
    """A robot's key; only its SHA-256 is stored (keys are 256-bit random strings)."""

    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))  # first characters, to tell keys apart
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # The streams it may post to and read, a JSON list; NULL: every stream.
    streams: Mapped[str | None] = mapped_column(Text)


class Token(Base):
    """A supervisor's bearer token or browser session; only its SHA-256 is stored."""

    __tablename__ = "tokens"
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(16))  # bearer | session
    csrf_hash: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class Event(Base):
    """The append-only event log; its ids are the WebSocket event ids."""

    __tablename__ = "events"
    id: Mapped[int] = mapped_column(Id, primary_key=True)
    stream_id: Mapped[int | None] = mapped_column(ForeignKey("streams.id"))
    type: Mapped[str] = mapped_column(String(32))
    data: Mapped[str] = mapped_column(Text)  # JSON
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class WriterLease(Base):
    """Who may write the store (one row, ``id = 1``): the fence of ``app.db.ownership``.

    Each process that takes the store increments ``epoch``; each of its group commits
    updates the row ``WHERE epoch = <its own>`` in the commit's transaction and sets
    ``last_batch``, the marker by which recovery tells a stored batch from a lost one.
    """

    __tablename__ = "writer_lease"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    owner: Mapped[str | None] = mapped_column(String(200))  # "oscl serve pid … on host"
    epoch: Mapped[int] = mapped_column(BigInteger)
    last_batch: Mapped[str | None] = mapped_column(String(64))
    acquired_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

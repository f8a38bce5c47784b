"""Per-stream leases of the writer role: one fenced owner per stream (PostgreSQL).

``oscl serve --role writer`` processes share one database; each stream has at most
one owner at a time, named by its row of ``stream_leases`` (migration 0008):
``(stream, owner, epoch, expires)``. Every rule runs on the database's clock
(``clock_timestamp()``), so that the writers' own clocks never matter.

* **Claim** (:meth:`StreamLeases.claim`): one ``INSERT … ON CONFLICT DO UPDATE …
  WHERE expires <= clock_timestamp() RETURNING epoch``: a stream never leased gets
  epoch 1, an expired lease (its owner died, stopped, or let go) passes to the
  claimant with its epoch + 1, a live one is left alone (not returned). Two writers
  claiming at once serialize on the row: one of them gets it.
* **Renew** (:meth:`StreamLeases.renew`, the heartbeat): moves ``expires`` on for the
  leases this writer holds *at their epoch and not yet expired*. An expired lease is
  lost even if nobody took it yet: the writer drops the stream from memory, and
  claims it again (a new epoch, the graph read from the store) if it still wants it.
* **Fence** (:meth:`StreamLeases.fence`): inside each group commit's transaction,
  the same three conditions (owner, epoch, ``expires > clock_timestamp()``) on every
  stream the commit touches, as an ``UPDATE … RETURNING``. A stream missing from the
  answer raises :class:`StreamsLost` (a :class:`~app.errors.NotOwner`) and the
  transaction rolls back. The update holds those rows until the commit, so a claim
  waits for it: a claim sees the lease after this commit (which the claimant then
  loads) or this commit sees the claim (and matches nothing). A writer that was
  paused (SIGSTOP) past its expiry can commit nothing on its streams, whether or
  not another writer took them meanwhile.

A session of a writer that stops *inside* a transaction would hold those rows (and
block the claim) forever; the writer's connections set
``idle_in_transaction_session_timeout`` so that the server ends such a session.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from sqlalchemy import Connection, Engine, text

from ..errors import NotOwner

__all__ = ["StreamLeases", "StreamsLost"]


class StreamsLost(NotOwner):
    """A group commit touched streams this writer no longer holds (``streams``)."""

    def __init__(self, streams: Iterable[str], owner: str) -> None:
        self.streams = sorted(set(streams))
        names = ", ".join(repr(s) for s in self.streams)
        super().__init__(f"{owner} no longer holds the lease of stream(s) {names}", retry_after=1)


_CLAIM = text(
    "INSERT INTO stream_leases (stream, owner, epoch, expires) "
    "SELECT s, :owner, 1, clock_timestamp() + make_interval(secs => :ttl) "
    "FROM unnest(CAST(:names AS text[])) AS s "
    # A live lease is left out before the upsert, which would lock its row for nothing.
    "WHERE NOT EXISTS (SELECT 1 FROM stream_leases l "
    "WHERE l.stream = s AND l.expires > clock_timestamp()) "
    "ON CONFLICT (stream) DO UPDATE SET owner = EXCLUDED.owner, "
    "epoch = stream_leases.epoch + 1, expires = EXCLUDED.expires, last_batch = NULL "
    "WHERE stream_leases.expires <= clock_timestamp() "
    "RETURNING stream, epoch"
)
_HELD = (
    "owner = :owner AND expires > clock_timestamp() AND (stream, epoch) IN "
    "(SELECT * FROM unnest(CAST(:names AS text[]), CAST(:epochs AS bigint[])))"
)
_RENEW = text(
    "UPDATE stream_leases SET expires = clock_timestamp() + make_interval(secs => :ttl) "
    f"WHERE {_HELD} RETURNING stream"
)
_FENCE = text(f"UPDATE stream_leases SET last_batch = :marker WHERE {_HELD} RETURNING stream")
_RELEASE = text(
    "UPDATE stream_leases SET expires = clock_timestamp() "
    f"WHERE {_HELD.replace('expires > clock_timestamp() AND ', '')}"
)
_EXPIRED = text(
    "SELECT stream FROM stream_leases WHERE expires <= clock_timestamp() "
    "AND owner <> :owner ORDER BY stream"
)


class StreamLeases:
    """The leases one writer process holds (``owner``), ``ttl_s`` seconds each.

    The held leases (``held``: stream → epoch) are this object's record of what the
    store granted; it does no locking of its own (the writer calls it from its
    heartbeat thread and its writer thread, see :mod:`app.services.owner`).
    """

    def __init__(self, engine: Engine, owner: str, ttl_s: float) -> None:
        self.engine = engine
        self.owner = owner
        self.ttl_s = ttl_s

    def claim(self, names: Iterable[str]) -> dict[str, int]:
        """Take the streams among ``names`` that are free or expired: stream → epoch."""
        wanted = sorted(set(names))
        if not wanted:
            return {}
        with self.engine.begin() as conn:
            rows = conn.execute(
                _CLAIM, {"owner": self.owner, "ttl": self.ttl_s, "names": wanted}
            ).all()
        return {str(r[0]): int(r[1]) for r in rows}

    def renew(self, held: Mapping[str, int]) -> set[str]:
        """Renew the ``held`` leases; the streams whose lease is lost (not renewed)."""
        if not held:
            return set()
        with self.engine.begin() as conn:
            kept = conn.execute(_RENEW, {"ttl": self.ttl_s, **self._held(held)}).scalars().all()
        return set(held) - {str(s) for s in kept}

    def fence(self, conn: Connection, held: Mapping[str, int], marker: str) -> None:
        """In a group commit's transaction: raise :class:`StreamsLost` unless this writer
        still holds every stream of ``held`` at its epoch (and marks them with ``marker``)."""
        if not held:
            return
        kept = conn.execute(_FENCE, {"marker": marker, **self._held(held)}).scalars().all()
        lost = set(held) - {str(s) for s in kept}
        if lost:
            raise StreamsLost(lost, self.owner)

    def release(self, held: Mapping[str, int]) -> None:
        """Let the ``held`` leases expire now (a clean stop): others may take them at once."""
        if not held:
            return
        with self.engine.begin() as conn:
            conn.execute(_RELEASE, self._held(held))

    def expired(self) -> list[str]:
        """Streams whose lease (another writer's) has expired: a dead writer's, to take over."""
        with self.engine.connect() as conn:
            return [str(s) for s in conn.execute(_EXPIRED, {"owner": self.owner}).scalars()]

    def _held(self, held: Mapping[str, int]) -> dict[str, object]:
        names = sorted(held)
        return {"owner": self.owner, "names": names, "epochs": [held[n] for n in names]}

"""The ids the writer assigns, drawn from the store: :class:`StoreIds`.

The writer numbers the rows of a group commit before it writes them (a batch of
rows is one ``executemany``, and a command's result names its ids before the
commit): stream, object, query, answer and event ids. They come from the store:

* **PostgreSQL**: one sequence per table (``<table>_id_seq``, brought past every
  stored id by migration 0006). The writer reserves a block of ``BLOCK`` ids at a
  time (``SELECT nextval(...) FROM generate_series(1, n)``, one round trip) and
  hands them out in order: two holders of the sequence are never handed one id
  (the fenced owner's rewind at each load aside, see Recovery).
* **SQLite**: ``max(id) + 1``, read at each load, then counted on in memory. This is
  safe because the lock file (:mod:`app.db.ownership`) lets one writer at a time
  serve a SQLite store, the writer never deletes a row of these tables, and every
  failed commit reloads (so reads ``max`` again). A counter row updated in each
  group commit would hold the same number one more write per commit, so the
  simpler one is kept.

Recovery: after a failed commit the writer reloads, which calls :meth:`StoreIds.reset`:
SQLite reads ``max(id) + 1`` again, and PostgreSQL drops the blocks in hand and
rewinds each sequence to ``max(id) + 1`` of the stored rows
(:meth:`~app.db.repository.Repository.rewind_ids`; the start's load does the same).
If the commit landed after all (its marker is stored), ``max`` includes its rows:
no id is reused. If it did not, its ids are handed out again (nothing holds them),
so a store that failed a while numbers its rows as one that never failed, and a
restart continues the ids without the gap of an unused block. Rewinding is safe
only because the owner is fenced: a predecessor can commit nothing more (its last
commit is finished or rolled back before the takeover's claim returns) and no other
process reserves, so no one holds an id past ``max``. A rewind that fails (a
read-only database) is skipped: the sequence is past every id anyway, and the ids
then have a gap, which nothing relies on. ``--role writer`` processes, which will
share the sequences, must not rewind (``StoreIds(rewind=False)``): they keep the
gaps of what they reserved and never committed.

Event order: ``WS /api/v1/events?after=<id>`` replays the events stored after an
id, so event ids must increase in commit order, globally (one cursor for every
stream) and so per stream across owners and takeovers. On SQLite one fenced owner
numbers them (``max(id) + 1``) and commits its batches one after another. On
PostgreSQL several writers commit at once (``--role writer``), and ids drawn ahead
from blocks would interleave (A holds 1-256, B 257-512; B commits 257, a reader
replays ``after=257``, then A commits 3, which is never replayed). So event ids are
not drawn ahead: :class:`StoreIds` hands the writer placeholders (negative, unique
in the process) and :meth:`~app.db.repository.Repository.write` numbers the batch's
events inside its transaction, as it inserts them (one statement, the last of the
commit): it takes ``pg_advisory_xact_lock`` on one key for the event log, then
``nextval`` of ``events_id_seq`` for each event, and holds the lock until the
transaction ends.
PostgreSQL makes a commit visible before it releases the transaction's locks, so the
next commit (of any writer) draws its ids only once every smaller id is visible: ids
become visible in id order, and a reader that has seen id *n* will never see a
smaller one appear (the relay, :mod:`app.services.relay`, relies on it too). A
takeover changes nothing: the new owner draws from the same sequence, under the
same lock. The cost is that the tails of commits that write events (that statement
and the COMMIT's flush) run one at a time across writers; ``benchmarks/event_order.py``
measures it against ids drawn ahead (with and without the NOTIFY, which PostgreSQL
also serializes at commit). A rewind at a load
sets ``events_id_seq`` to ``max(id) + 1`` as for the other tables (one fenced owner
only).
"""

from __future__ import annotations

import logging
from collections import deque
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .repository import Repository

__all__ = ["BLOCK", "TABLES", "IdsUnavailable", "StoreIds"]

log = logging.getLogger("oscl.writer")

# Ids reserved per round trip to a sequence (per table).
BLOCK = 256
# The tables whose ids the writer assigns.
TABLES = ("streams", "objects", "queries", "answers", "events")


class IdsUnavailable(RuntimeError):
    """The store could not hand out ids (its error is the ``__cause__``).

    Not a refusal: it can arrive halfway through a command, so the writer recovers
    from it as from a failed commit (reload, the batch fails with 503).
    """


class StoreIds:
    """Hands out the next id of a table (an :class:`~oscl_core.session.IdSource`)."""

    def __init__(self, repo: Repository, block: int = BLOCK, rewind: bool = True) -> None:
        self.repo = repo
        self.block = block
        self.sequences = repo.has_sequences
        self.rewind = rewind and self.sequences
        self._held: dict[str, deque[int]] = {t: deque() for t in TABLES}
        self._next: dict[str, int] = {}
        self._placeholder = 0  # the last event placeholder handed out (PostgreSQL)

    def reset(self) -> None:
        """Forget every id in hand (at each load): SQLite reads ``max(id) + 1`` again,
        PostgreSQL drops its blocks and rewinds its sequences (if it can)."""
        for held in self._held.values():
            held.clear()
        if self.rewind:
            try:
                self.repo.rewind_ids()
            except Exception:  # (read-only): the sequences are past every id anyway
                log.debug("rewinding the id sequences failed; their next ids skip", exc_info=True)
        self._next = {} if self.sequences else self.repo.next_ids()

    def __call__(self, table: str) -> int:
        if not self.sequences:
            i = self._next[table]
            self._next[table] = i + 1
            return i
        if table == "events":
            # A placeholder: the commit numbers its events itself (see Event order).
            self._placeholder -= 1
            return self._placeholder
        held = self._held[table]
        if not held:
            try:
                held.extend(self.repo.reserve_ids(table, self.block))
            except Exception as exc:
                raise IdsUnavailable(f"the store could not hand out {table} ids: {exc}") from exc
        return held.popleft()

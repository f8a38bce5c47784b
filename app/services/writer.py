"""The single writer: every mutation of the learning loop, in order, with group commit.

One thread owns the streams' sessions (a clusterer is not thread-safe) and applies
the commands the routes submit (:mod:`app.services.commands`) strictly in
submission order. It drains whatever is queued (up to ``commit_batch`` commands),
applies each to the sessions (:class:`~app.services.apply.Sessions`), stages the
typed changes they return as rows (:func:`app.db.writes.stage`), writes those in
one transaction, and only then resolves the commands' futures and publishes their
events: a robot is acknowledged once its object is durably stored, and one fsync
serves many objects (group commit).

If the commit fails (disk full, read-only file, database unreachable), the
in-memory sessions are ahead of the store: they are rebuilt from the store, which
still holds the last committed graph, and every command of the batch fails with
:class:`~app.errors.Unavailable` naming the fault (:mod:`app.db.faults`). If the
store cannot even be read back, the writer keeps no sessions and marks itself
stale: each later batch first tries the reload again, and fails whole (503) while
it cannot, so a command never runs on sessions that differ from the store. The
thread itself never ends on an error; :attr:`Writer.health` tells ``/healthz`` and
the log (one line when a fault episode begins, one when it ends) how writes go.
A command that is refused (bad dimension, answered query) changes nothing: the
sessions validate before they mutate.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from oscl_core.exceptions import InvalidInputError, OsclError
from oscl_core.session import StreamSession

from ..clock import utcnow
from ..db.faults import StoreFault, StoreHealth, classify, sqlite_folder
from ..db.ids import IdsUnavailable
from ..db.repository import Repository, WriteSet
from ..db.writes import stage
from ..errors import ServiceError, Unavailable
from ..settings import Settings
from . import commands as c
from .apply import Sessions
from .commands import NewObject, Queued
from .labelset import LabelSet

__all__ = ["NewObject", "Writer"]

log = logging.getLogger("oscl.writer")
# While writes fail and nothing is queued, the store is tried this often (seconds).
PROBE_EVERY_S = 5.0

_Result = tuple[Queued, Any, BaseException | None]


class Writer(c.Commands):
    """The one thread that mutates the sessions and writes the learning loop's rows.

    Parameters
    ----------
    repo : the store.
    settings : learning parameters for new streams, lease time, batch size.
    publish : called (from the writer thread) with each committed batch's events.
    """

    def __init__(
        self,
        repo: Repository,
        settings: Settings,
        publish: Callable[[list[dict[str, Any]]], None] | None = None,
    ) -> None:
        self.repo = repo
        self.settings = settings
        self.publish = publish or (lambda events: None)
        self._queue: queue.Queue[Queued | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self.sessions = Sessions(repo, settings)
        self.loaded_s = 0.0
        self.health = StoreHealth("writes to the database", log)
        self._folder = sqlite_folder(repo.engine)
        # Set while memory may differ from the store (a failed reload): the error to answer.
        self._stale: Unavailable | None = None
        # Set once another writer took the store over (app.db.ownership): every later
        # command fails with it, and /healthz reports the writer down.
        self.fenced: Unavailable | None = None
        self.probe_s = PROBE_EVERY_S

    @property
    def _streams(self) -> dict[str, StreamSession]:
        return self.sessions.by_name

    # ------------------------------------------------------------ lifecycle
    def load(self) -> None:
        """Rebuild every stream's session from the store (no insertion is re-run)."""
        t0 = time.perf_counter()
        self.sessions.load()
        self.loaded_s = time.perf_counter() - t0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="oscl-writer", daemon=True)
        self._thread.start()
        # Streams from before label sets (migration 0004) may carry several spellings of
        # one label: the first command relabels them to their label's name, as a set edit.
        for st in list(self._streams.values()):
            if st.labels.mapping(st.learner.human_labels().values()):
                assert isinstance(st.labels, LabelSet)
                self.configure(st.name, labels=st.labels)

    def stop(self, timeout: float = 30.0) -> None:
        """Finish what is queued, then stop the thread."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout)
        self._thread = None

    @property
    def backlog(self) -> int:
        return self._queue.qsize()

    @property
    def running(self) -> bool:
        """Whether the writer thread is alive (it ends only by :meth:`stop`)."""
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------- submit
    def submit(self, command: c.Command) -> Future[Any]:
        """Queue a command; its future resolves once the commit that holds it is stored."""
        queued = Queued(command)
        if self._thread is None:
            queued.future.set_exception(Unavailable("the service is shutting down"))
        else:
            self._queue.put(queued)
        return queued.future

    # -------------------------------------------------------------- reading
    def stream_names(self) -> list[str]:
        return list(self._streams)

    def object_record(self, object_id: int) -> dict[str, Any]:
        """The in-memory view of one object (writer thread only)."""
        return self.sessions.of_object(object_id).object_record(object_id)

    def snapshot(self, stream: str) -> dict[str, Any]:
        """The in-memory graph of a stream as plain lists (compare with a reload)."""
        return self._streams[stream].snapshot()

    # ------------------------------------------------------------ the loop
    def _run(self) -> None:
        import numba

        most = int(getattr(numba.config, "NUMBA_NUM_THREADS", 1))
        numba.set_num_threads(min(self.settings.writer_threads, most))
        while True:
            faulty = self._stale is not None or self.health.fault is not None
            try:
                first = self._queue.get(timeout=self.probe_s if faulty else None)
            except queue.Empty:
                self._probe()
                continue
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.settings.commit_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
            try:
                self._apply_batch(batch)
            except Exception as exc:  # a bug in the failure path itself: keep the thread
                log.exception("the writer could not finish a batch")
                self._stale = Unavailable(f"internal error in the writer: {exc!r}")
                self._fail(batch, self._stale)
            if stop:
                return

    def _probe(self) -> None:
        """With a fault episode on and no command coming, try the store unasked, so that
        ``/healthz`` and the log see the fault end without waiting for the next write
        (and a stale writer has its sessions back before the next command)."""
        try:
            if self._stale is not None and not self._reload():
                return
            self.repo.probe_write()
        except Exception as exc:
            self.health.failed(classify(exc, self._folder))
        else:
            self.health.succeeded()

    def _apply_batch(self, batch: list[Queued]) -> None:
        if self.fenced is not None:
            self._fail(batch, self.fenced)
            return
        if self._stale is not None and not self._reload():
            self._fail(batch, self._stale)
            return
        staged = self._stage(batch)
        if staged is None:
            return
        ws, results, touched = staged
        if ws:
            try:
                self.repo.write(ws)
            except Exception as exc:
                log.debug("group commit of %d commands failed", len(batch), exc_info=True)
                fault = classify(exc, self._folder)
                if fault.kind == "content":
                    self._isolate(batch, touched, fault)
                    return
                if not self._store_failed(batch, ws, fault):
                    return
            else:
                self.health.succeeded()
        self._settle(results, ws)

    def _stage(self, batch: list[Queued]) -> tuple[WriteSet, list[_Result], set[int]] | None:
        """Apply ``batch`` to the sessions, staging its rows; ``None`` after a bug (failed).

        Also returns the ids of the streams the batch touched: those its changes are
        about and those its commands name."""
        ws = WriteSet()
        results: list[_Result] = []
        touched: set[int] = set()
        try:
            self.sessions.prepare([q.command for q in batch])
        except Exception:  # a hint only: the batch goes on without it
            log.exception("could not measure a batch's insertions ahead")
        for q in batch:
            try:
                result, changes = self.sessions.apply(q.command, utcnow())
            except (ServiceError, OsclError) as exc:
                results.append((q, None, exc))  # refused: nothing changed, nothing staged
                continue
            except IdsUnavailable as exc:  # halfway through: recover as from a failed commit
                self._no_ids(batch, ws, exc)
                return None
            except BaseException as exc:  # a bug: the sessions may be half-updated
                self._bug(batch, q, exc)
                return None
            try:
                stage(ws, changes, self.sessions.alloc)
            except IdsUnavailable as exc:
                self._no_ids(batch, ws, exc)
                return None
            except BaseException as exc:  # (a value the store cannot hold: a bug too)
                self._bug(batch, q, exc)
                return None
            touched.update(ch.stream_id for ch in changes)
            results.append((q, result, None))
        for q in batch:
            for name in q.command.streams():
                if name in self._streams:
                    touched.add(self._streams[name].id)
        return ws, results, touched

    def _no_ids(self, batch: list[Queued], ws: WriteSet, exc: IdsUnavailable) -> None:
        """The store handed out no ids (it is unreachable): a store fault, the batch
        fails and the sessions reload, as after a failed commit (nothing was written)."""
        log.debug("reserving ids failed", exc_info=True)
        cause = exc.__cause__ if isinstance(exc.__cause__, Exception) else exc
        self._store_failed(batch, ws, classify(cause, self._folder))

    def _bug(self, batch: list[Queued], q: Queued, exc: BaseException) -> None:
        log.exception("writer command %s failed", _kind(q), exc_info=exc)
        self._recover(batch, Unavailable(f"internal error in {_kind(q)}: {exc!r}"))

    def _settle(self, results: list[_Result], ws: WriteSet) -> None:
        """Resolve the futures of a stored batch, then publish its events."""
        for q, result, err in results:
            if err is None:
                q.future.set_result(result)
            else:
                q.future.set_exception(err)
        if ws.pushed:
            try:
                self.publish(ws.pushed)
            except Exception:  # pushing is best effort; the log holds every event
                log.exception("publishing events failed")

    def _store_failed(self, batch: list[Queued], ws: WriteSet, fault: StoreFault) -> bool:
        """A commit failed on the store itself: recover; whether the store holds it anyway."""
        self.health.failed(fault)
        error = Unavailable(fault.describe(), retry_after=fault.retry_after)
        if fault.kind == "taken-over":
            # Fenced: nothing of the batch is stored, and no later one may be.
            self.fenced = Unavailable(
                f"{fault.describe()}; this server takes no more writes",
                retry_after=fault.retry_after,
            )
            error = self.fenced
        if not self._recover(batch, error, ws.marker):
            return False
        log.warning(
            "a group commit of %d commands reported failure but the store holds it; acknowledged",
            len(batch),
        )
        self.health.succeeded()
        return True

    def _isolate(self, batch: list[Queued], touched: set[int], fault: StoreFault) -> None:
        """A group commit the database refused for the values of one of its commands (a
        constraint, a value out of range): that command fails alone, the others go through.

        A statement refused for its values rolls its transaction back (a deferred
        constraint fails the COMMIT itself), so nothing of the batch is stored, and only
        the streams the batch touched ran ahead of the store: those are reloaded. Then
        each command is applied and committed again on its own, in submission order; one
        the database refuses again fails with a 422 naming what was refused, and its
        streams are reloaded once more. A command is acknowledged only once its own
        transaction is stored, and memory equals the store after each. A storage fault
        on the way fails the rest as it fails a batch. This is not a store fault: the
        health of writes does not change.
        """
        log.warning(
            "the database refused the content of a group commit of %d commands (%s); "
            "committing them one by one",
            len(batch),
            fault.cause,
        )
        if not self._reload_streams(touched):
            self._fail(batch, self._stale or Unavailable(fault.describe()))
            return
        if len(batch) == 1:
            batch[0].future.set_exception(_refusal(batch[0], fault))
            return
        for i, q in enumerate(batch):
            if self.fenced is not None or self._stale is not None:
                self._fail(batch[i:], self.fenced or self._stale or Unavailable("stale"))
                return
            staged = self._stage([q])
            if staged is None:  # a bug: that command failed, memory was reloaded
                continue
            one, results, touched_one = staged
            if one:
                try:
                    self.repo.write(one)
                except Exception as exc:
                    log.debug("the commit of one %s command failed", _kind(q), exc_info=True)
                    again = classify(exc, self._folder)
                    if again.kind == "content":
                        if not self._reload_streams(touched_one):
                            self._fail(batch[i:], self._stale or Unavailable(again.describe()))
                            return
                        q.future.set_exception(_refusal(q, again))
                        continue
                    if not self._store_failed(batch[i:], one, again):
                        return
                else:
                    self.health.succeeded()
            self._settle(results, one)

    def _reload_streams(self, ids: set[int]) -> bool:
        """Rebuild these streams' sessions from the store (and the next ids); the others
        are as stored. A stream the store does not hold goes. False (stale) as
        :meth:`_reload` if the store cannot be read."""
        try:
            self.sessions.load(only=ids)
        except Exception as exc:
            log.debug("reloading %d streams failed", len(ids), exc_info=True)
            self._went_stale(exc)
            return False
        return True

    def _recover(self, batch: list[Queued], error: Unavailable, marker: str | None = None) -> bool:
        """After a failed batch, make memory equal to the store; fail the batch unless it is there.

        The futures fail only once the reload is done: a caller that sees the error
        (and retries, or reads the state) finds memory equal to the store again. A
        commit may fail after the database made it durable (the connection cut while
        COMMIT was answered): if the store holds ``marker``, which the batch wrote in
        its own transaction, it holds the whole transaction, and the batch succeeded
        (True). Counts prove nothing: another writer's rows advance them too. A marker
        that cannot be read leaves the outcome unknown, and the batch fails.
        """
        self._stale = error
        if self._reload() and marker is not None:
            try:
                if self.repo.committed(marker):
                    return True
            except Exception as exc:
                log.debug("reading the commit marker failed", exc_info=True)
                self.health.failed(classify(exc, self._folder))
        self._fail(batch, error)
        return False

    def _reload(self) -> bool:
        """Rebuild the sessions from the store; if it cannot be read, keep none (stale)."""
        # Drop the sessions that ran ahead of the store before building their successors.
        self.sessions.clear()
        try:
            self.load()
        except Exception as exc:
            log.debug("reloading the graph failed", exc_info=True)
            self._went_stale(exc)
            return False
        self._stale = None
        return True

    def _went_stale(self, exc: Exception) -> None:
        self.sessions.clear()
        fault = classify(exc, self._folder)
        self.health.failed(fault)
        self._stale = Unavailable(fault.describe(), retry_after=fault.retry_after)

    @staticmethod
    def _fail(batch: list[Queued], error: ServiceError) -> None:
        for q in batch:
            if not q.future.done():
                q.future.set_exception(error)


def _kind(q: Queued) -> str:
    """A command's kind as the log and errors name it (``set_label``)."""
    name = type(q.command).__name__
    return "".join(f"_{ch.lower()}" if ch.isupper() else ch for ch in name).lstrip("_")


def _refusal(q: Queued, fault: StoreFault) -> InvalidInputError:
    """The 422 of a command whose values the database refused, in the database's words."""
    return InvalidInputError(f"the database refused {q.command.what}: {fault.cause}")

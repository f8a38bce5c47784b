"""One stream's labelling session, free of threads, databases, HTTP and clocks.

:class:`StreamSession` holds what a service keeps per stream besides plumbing — the
learner, the query queue with its guesses and leases, the answers, the label set —
and answers every command with a :class:`Step`: a result and the typed changes
(:mod:`~oscl_core.session.changes`) that a store persists and a notifier pushes.
:func:`restore_session` builds one back from what a store keeps.

Modules: :mod:`.queue` (queries and leases as values), :mod:`.suggest` (label
guesses), :mod:`.changes` (what a step changed), :mod:`.session` (the rules),
:mod:`.params` and :mod:`.restore` (the stored form), :mod:`.labels` (the default
label set), :mod:`.errors` (what a session refuses).
"""

from __future__ import annotations

from . import changes
from .changes import Change, LabelVocabulary
from .errors import SessionConflict, UnknownItemError
from .labels import PlainLabels
from .params import learner_from_params, split_params, stored_params
from .queue import Query, Suggested, Suggestion, check_lease, held_by_other
from .restore import StoredGraph, StoredNeighbours, StoredQuery, restore_learner, restore_session
from .session import StreamSession
from .state import IdSource, Step

__all__ = [
    "Change",
    "IdSource",
    "LabelVocabulary",
    "PlainLabels",
    "Query",
    "SessionConflict",
    "Step",
    "StoredGraph",
    "StoredNeighbours",
    "StoredQuery",
    "StreamSession",
    "Suggested",
    "Suggestion",
    "UnknownItemError",
    "changes",
    "check_lease",
    "held_by_other",
    "learner_from_params",
    "restore_learner",
    "restore_session",
    "split_params",
    "stored_params",
]

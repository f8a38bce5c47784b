"""The records a clusterer returns from every insertion.

A clusterer never calls out to notify anyone: each mutating call returns an
:class:`InsertEvent` that says everything that changed, and the caller (the
learner, the service) decides what to do with it (STYLE: asking for a label is
a return value, not a side effect).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

__all__ = ["Dissolved", "InsertEvent", "Move", "Promoted", "Role"]


class Role(IntEnum):
    """A vertex is a center (an exemplar) or a satellite of exactly one center."""

    SATELLITE = 0
    CENTER = 1

    def __str__(self) -> str:
        return self.name.lower()


@dataclass(frozen=True, slots=True)
class Move:
    """Satellite ``vertex`` now belongs to ``target`` (it belonged to ``source``).

    ``similarity`` is the kernel similarity to the new center, the value the
    clusterer stores on the satellite (``+inf`` for identical vectors with ξ = 0).
    ``source`` is -1 for a vertex that had no center before.
    """

    vertex: int
    source: int
    target: int
    similarity: float


@dataclass(frozen=True, slots=True)
class Dissolved:
    """Center ``center`` stopped being a center and is now a satellite of ``target``."""

    center: int
    target: int
    similarity: float


@dataclass(frozen=True, slots=True)
class Promoted:
    """Vertex ``vertex`` became a center; it was a satellite of ``source`` (-1: of none)."""

    vertex: int
    source: int


@dataclass(frozen=True, slots=True)
class InsertEvent:
    """What one insertion did to the graph.

    Attributes
    ----------
    vertex : the id of the inserted vertex (its stream index).
    role : its role right after the insertion.
    center : its center (itself when it is a center).
    moved : satellites that changed center — net over the insertion: one record per
        vertex, from its center before the insertion to its center after it (a
        Recluster cascade may have moved it twice), dissolution moves included.
    dissolved : centers that became satellites (Recluster, or a broken star in OSC),
        with the center they belong to after the insertion.
    promoted : vertices other than ``vertex`` that became centers (OSC only).
    queries : vertices the supervisor should now be asked to label, in order.
    selected : how many centers the insertion examined (the C++ ``center_check_num``).
    """

    vertex: int
    role: Role
    center: int
    moved: tuple[Move, ...] = ()
    dissolved: tuple[Dissolved, ...] = ()
    promoted: tuple[Promoted, ...] = ()
    queries: tuple[int, ...] = ()
    selected: int = 0

    @property
    def ask(self) -> bool:
        """True when this insertion asks for at least one label."""
        return bool(self.queries)

"""oscl_core — the algorithms of oscl, free of web and database code.

Online exemplar clustering (Tao, Triebel, Cremers, IROS 2015), its Online Star
Clustering baseline, label propagation, the paper's labelling learner and the
default one (:class:`ActiveLearner`: novelty queries under a label budget, labels
from the nearest answers), metrics and the experiment runner. Imports numpy, scipy,
scikit-learn and numba only (matplotlib lazily, for plots).

``__all__`` is the online-learning API: the learners and clusterers, their
propagation rules, the events and labels they return, the kernels, and every
error and warning the library raises on purpose. The feature pipeline, the file
readers, the metrics and the experiment runner are used as modules
(``oscl_core.features``, ``oscl_core.readers``, ``oscl_core.metrics``, ...).
Modules whose name starts with ``_`` (the row store, the validation tables) are
internal.
"""

from __future__ import annotations

from . import exemplar as _exemplar
from . import kernels as _kernels
from .active import ActiveLearner
from .events import Dissolved, InsertEvent, Move, Promoted, Role
from .exceptions import (
    ConvergenceWarning,
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    MalformedFileError,
    NonFiniteInputError,
    OsclError,
    OsclWarning,
    StateError,
    UnknownVertexError,
)
from .exemplar import ExemplarClusterer
from .kernels import Cosine, Gaussian, InverseCityBlock, make_kernel
from .learner import (
    PENDING,
    CenterCopy,
    GraphPropagation,
    Insertion,
    Label,
    LabelChange,
    Learner,
    Propagation,
)
from .propagation import LabelPropagation, affinity_from_edges
from .star import OnlineStarClustering

__all__ = [
    "PENDING",
    "ActiveLearner",
    "CenterCopy",
    "ConvergenceWarning",
    "Cosine",
    "DimensionMismatchError",
    "Dissolved",
    "ExemplarClusterer",
    "Gaussian",
    "GraphPropagation",
    "InsertEvent",
    "Insertion",
    "InvalidInputError",
    "InvalidParameterError",
    "InverseCityBlock",
    "Label",
    "LabelChange",
    "LabelPropagation",
    "Learner",
    "MalformedFileError",
    "Move",
    "NonFiniteInputError",
    "OnlineStarClustering",
    "OsclError",
    "OsclWarning",
    "Promoted",
    "Propagation",
    "Role",
    "StateError",
    "UnknownVertexError",
    "affinity_from_edges",
    "make_kernel",
    "warm_up",
]

__version__ = "0.1.0"


def warm_up() -> None:
    """Compile every numba kernel now (a few seconds the first time, then cached)."""
    _kernels.warm_up()
    _exemplar.warm_up()

"""oscl_core — the algorithms of oscl, free of web and database code.

Online exemplar clustering (Tao, Triebel, Cremers, IROS 2015), its Online Star
Clustering baseline, label propagation, the paper's labelling learner and the
default one (:class:`ActiveLearner`: novelty queries under a label budget, labels
from the nearest answers), metrics and the experiment runner. Imports numpy, scipy,
scikit-learn and numba only (matplotlib lazily, for plots).

The package is laid out as the system is:

* :mod:`oscl_core.cluster` — online clustering of the stream (the paper's exemplar
  clustering, Online Star Clustering, kernels, the events an insertion returns);
* :mod:`oscl_core.labelling` — from clusters and a few answers to labels (the paper's
  learner, label propagation, the default :class:`ActiveLearner`);
* :mod:`oscl_core.session` — one stream's labelling session as a service holds it
  (queue, leases, suggestions, label changes), without threads, storage or HTTP;
* :mod:`oscl_core.features` — from depth images and LiDAR crops to HMP features;
* :mod:`oscl_core.readers` — the raw data formats (KITTI, Washington RGB-D);
* :mod:`oscl_core.evaluation` — experiments, metrics, reports, synthetic streams.

``__all__`` is the online-learning API: the learners and clusterers, their
propagation rules, the events and labels they return, the kernels, and every
error and warning the library raises on purpose. The other subpackages are used as
modules (``oscl_core.features.pipeline``, ``oscl_core.evaluation.metrics``, ...).
Modules whose name starts with ``_`` (the row store, the validation tables) are
internal.
"""

from __future__ import annotations

from .cluster import exemplar as _exemplar
from .cluster import kernels as _kernels
from .cluster.events import Dissolved, InsertEvent, Move, Promoted, Role
from .cluster.exemplar import ExemplarClusterer
from .cluster.kernels import Cosine, Gaussian, InverseCityBlock, make_kernel
from .cluster.star import OnlineStarClustering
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
from .labelling.active import ActiveLearner
from .labelling.learner import (
    PENDING,
    CenterCopy,
    GraphPropagation,
    Insertion,
    Label,
    LabelChange,
    Learner,
    Propagation,
)
from .labelling.propagation import LabelPropagation, affinity_from_edges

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

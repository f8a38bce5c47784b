"""Online clustering of a stream of feature vectors: centers and their satellites.

:mod:`.exemplar` is the paper's online exemplar clustering (Algorithm 1), :mod:`.star`
its Online Star Clustering baseline; both keep the stream in a :mod:`._store` row
store and a star-shaped partition (:mod:`._graph`), score pairs with the kernels of
:mod:`.kernels` and return the records of :mod:`.events` from every insertion.
"""

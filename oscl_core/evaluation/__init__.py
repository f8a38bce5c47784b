"""Reproducing and measuring: the paper's experiments and their metrics.

:mod:`.experiment` streams a labelled dataset (:mod:`.datasets`, or a
:mod:`.synthetic` one) through a method, :mod:`.metrics` scores the partition and
the labelling, :mod:`.report` writes the run to disk and
:mod:`.similarity_analysis` is the paper's kernel analysis (Sec. VI-A).
"""

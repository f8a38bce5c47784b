"""From a clustered stream and a few human answers to a label for every object.

:mod:`.learner` is the paper's labelling loop (a clusterer, a supervisor who answers
late, labels derived by copying or propagating), :mod:`.propagation` its label
propagation (Eqs. 5-6), :mod:`.active` the default learner (novelty questions under a
label budget, labels from the nearest answers).
"""

"""From what a robot sees to one HMP feature vector.

:mod:`.geometry` turns depth images and LiDAR crops into the channels HMP reads,
:mod:`.pipeline` computes one object's feature, :mod:`.hmp` the two-layer
Hierarchical Matching Pursuit on top of :mod:`.omp` (batch OMP), :mod:`.ksvd` and
:mod:`.dictionaries` learn and ship the dictionaries, :mod:`.extraction` streams a
whole dataset folder through worker processes.
"""

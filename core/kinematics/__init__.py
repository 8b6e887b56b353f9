"""Kinematic structure and motion of the sequence (paper sec. 2.3-2.5, steps 5-7).

Per coherent interval: the initial model (the pERG most similar to the others, :mod:`.similarity`),
its deformation onto every frame (Eq. 2-4, :mod:`.deform`) and the clustering of its nodes by
the cross-correlation of their velocities into rigid parts and joints (Eq. 5-6,
:mod:`.clustering`); the integration of the piecewise structures (sec. 2.4, :mod:`.integrate`);
and one skeleton fitted to every frame, self-contact frames included (sec. 2.5, :mod:`.motion`).
"""

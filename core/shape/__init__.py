"""Per-frame shape structure (paper sec. 2.1 and 2.2, steps 3-4).

For every frame on its own: the integral geodesic function mu (Eq. 1, :mod:`.geodesic`), the
multiresolution Reeb graph of mu (Hilaga et al. 2001, :mod:`.reeb`), the pseudo endoskeleton
Reeb graph whose nodes and edges lie inside the body (sec. 2.1, :mod:`.perg`), and its topology
(end points, branch points, cycles); then, over the sequence, the topologically coherent
intervals (sec. 2.2, :mod:`.topology`). :mod:`.frames` runs the per-frame stages in worker
processes and caches their summaries.
"""

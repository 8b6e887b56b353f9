"""Synthetic captures with ground truth, for tests and benchmarks (the paper's CG
experiment, sec. 3.1).

A body of tapered capsules (:mod:`.body`) posed by BVH clips (:mod:`.bvh`) or procedural
motions, written as mesh sequences and multi-view silhouettes with ``ground_truth.json``
(:mod:`.captures`). ``python -m core.synthetic OUT_DIR --motion walk`` writes one.
"""

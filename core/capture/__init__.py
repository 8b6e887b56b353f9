"""Captures and their surfaces (paper sec. 2, steps 1-2).

A capture is read frame by frame, lazily: a mesh sequence (:mod:`.meshes`, any format trimesh
reads, no vertex correspondence between frames), or multi-view silhouettes with calibrated
cameras (:mod:`.multiview`, :mod:`.cameras`, :mod:`.silhouette`) carved into a visual hull
(:mod:`.visual_hull`, Laurentini 1994, the paper's step 1) whose surface is extracted by
marching cubes (:mod:`.surface`, the paper's step 2). Every frame comes out as one closed
surface, Z up, in metres.
"""

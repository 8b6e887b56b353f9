"""Handles of a carved visual hull cut at their thinnest cross-section.

A visual hull is the largest shape its silhouettes allow, so it holds *phantom volume* the
cameras cannot carve away: where two limbs (or a limb and the trunk) pass close, some views
see no gap between them and the cones leave a web across it. A web that joins two parts at
both ends makes a handle (a tunnel through the solid), and so do parts closer than a voxel
on a coarse grid. A handle is a loop of the Reeb graph: a frame whose body has no contact is
then not topologically coherent (paper section 2.2); the corpus's 15-view walk had one to
three handles in most frames and no coherent interval.

:func:`cut_handles` makes each 6-connected piece of the occupancy a topological ball by
region growing with simple points (Kriegeskorte & Goebel, "An efficient algorithm for
topologically correct segmentation of the cortical sheet in anatomical MR volumes",
NeuroImage 14, 2001): starting from the piece's deepest voxel, voxels are added in order of
decreasing depth (Euclidean distance to the outside), each only when it is *simple* -- adding
it changes neither the number of components nor of tunnels nor of cavities (the local test of
Bertrand & Malandain, "A new characterization of three-dimensional simple points", Pattern
Recognition Letters 15, 1994, for 6-connected object and 26-connected background). The thick
parts are grown first, so a handle is closed last where it is thinnest, and the voxels left
out are a one-voxel membrane across the handle there. A piece that is already a ball loses no
voxel, so a hull without handles comes back unchanged.

Connectivity: the object is 6-connected (voxels that share a face), the background
26-connected. ``core.capture.visual_hull.hull_mesh(connectivity=6)`` meshes the repaired grid at a level
just above 0.5, where marching cubes joins only face neighbours, so the surface has the grid's
topology. A cavity (which a visual hull cannot have: every cone reaches the outside) would be
opened to the outside the same way.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

__all__ = ["HandleCut", "cut_handles", "tunnels", "is_simple"]

# The 26 neighbours of a voxel as (dx, dy, dz), and their index in a 26-bit configuration.
_OFFSETS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
            if (dx, dy, dz) != (0, 0, 0)]
_NORM1 = [abs(a) + abs(b) + abs(c) for a, b, c in _OFFSETS]
_FACE = [k for k, n in enumerate(_NORM1) if n == 1]          # the 6 face neighbours
_N18 = [k for k, n in enumerate(_NORM1) if n <= 2]           # face and edge neighbours


def _adjacency(members, max_norm1):
    """Neighbour lists among ``members`` (indices into _OFFSETS): 6-adjacency for
    ``max_norm1`` 1, 26-adjacency for 3."""
    out = {}
    for a in members:
        pa = _OFFSETS[a]
        out[a] = [b for b in members if b != a and
                  max(abs(pa[i] - _OFFSETS[b][i]) for i in range(3)) == 1 and
                  sum(abs(pa[i] - _OFFSETS[b][i]) for i in range(3)) <= max_norm1]
    return out


_ADJ6_IN_N18 = _adjacency(_N18, 1)
_ADJ26 = _adjacency(list(range(26)), 3)


def _components(present, adjacency, seeds=None) -> int:
    """Connected components of the set ``present`` (neighbour indices) under ``adjacency``;
    with ``seeds``, only those that contain a seed are counted."""
    left = set(present)
    count = 0
    for start in (seeds if seeds is not None else list(present)):
        if start not in left:
            continue
        count += 1
        stack = [start]
        left.discard(start)
        while stack:
            a = stack.pop()
            for b in adjacency[a]:
                if b in left:
                    left.discard(b)
                    stack.append(b)
    return count


def is_simple(config: int, connectivity: int = 6) -> bool:
    """Whether the centre of a 3x3x3 neighbourhood is a simple point for a 6-connected object
    with 26-connected background.

    ``config`` has bit k set when neighbour ``_OFFSETS[k]`` is in the object. Simple: the
    object voxels of the 18-neighbourhood that are 6-connected (within it) to a face neighbour
    of the centre form exactly one component, and the background voxels of the
    26-neighbourhood form exactly one 26-component (T6 = T26 = 1).
    """
    if connectivity == 26:
        config = ~config & ((1 << 26) - 1)   # the same test with object and background swapped
    obj = [k for k in _N18 if config >> k & 1]
    if _components(obj, _ADJ6_IN_N18, seeds=[k for k in _FACE if config >> k & 1]) != 1:
        return False
    bg = [k for k in range(26) if not config >> k & 1]
    return _components(bg, _ADJ26) == 1


_SIMPLE: dict = {6: {}, 26: {}}


def tunnels(grid: np.ndarray, connectivity: int = 6) -> int:
    """Tunnels (first Betti number) of an occupancy, 6-connected with 26-connected background
    (or ``connectivity=26`` with 6-connected background): components + cavities - Euler
    characteristic."""
    from scipy import ndimage
    from skimage.measure import euler_number

    g = np.pad(np.asarray(grid, dtype=bool), 1)
    if not g.any():
        return 0
    full = np.ones((3, 3, 3))
    if connectivity == 6:
        b0 = ndimage.label(g)[1]
        b2 = ndimage.label(~g, structure=full)[1] - 1          # enclosed background
        return int(b0 + b2 - euler_number(g, connectivity=1))
    b0 = ndimage.label(g, structure=full)[1]
    b2 = ndimage.label(~g)[1] - 1
    return int(b0 + b2 - euler_number(g, connectivity=3))


@dataclass
class HandleCut:
    """What :func:`cut_handles` did: ``removed`` voxels left out in ``cuts`` membranes (their
    26-connected groups), the deepest of them ``depth`` voxels from the outside (the thickness
    at the cut, as a distance-transform radius), and the tunnels before (``genus``)."""

    genus: int = 0
    removed: int = 0
    cuts: int = 0
    depth: float = 0.0


def cut_handles(grid: np.ndarray, connectivity: int = 6):
    """Each 6-connected piece of ``grid`` made a topological ball, cutting its handles where
    they are thinnest (module docstring).

    Parameters
    ----------
    grid : (nx, ny, nz) bool array

    Returns
    -------
    grid : (nx, ny, nz) bool array
        ``grid`` itself when it has no tunnel and no cavity, else a copy with the membranes
        removed.
    HandleCut
    """
    from scipy import ndimage

    grid = np.asarray(grid, dtype=bool)
    full = np.ones((3, 3, 3))
    obj_s, bg_s = (None, full) if connectivity == 6 else (full, None)
    genus = tunnels(grid, connectivity) if grid.any() else 0
    cavities = ndimage.label(~np.pad(grid, 1), structure=bg_s)[1] - 1 if grid.any() else 0
    if genus == 0 and cavities == 0:
        return grid, HandleCut()
    g = np.pad(grid, 1)
    depth = ndimage.distance_transform_edt(g)
    shape = g.shape
    strides = (shape[1] * shape[2], shape[2], 1)
    offs = [dx * strides[0] + dy * strides[1] + dz * strides[2] for dx, dy, dz in _OFFSETS]
    bits = [(o, 1 << k) for k, o in enumerate(offs)]
    # One byte per voxel (bytearray indexing is several times faster than numpy's from
    # Python): 0 outside, 1 inside and waiting, 2 queued, 3 grown.
    state = bytearray(g.ravel().view(np.uint8).tobytes())
    inside = np.flatnonzero(g.ravel())
    depth_of = dict(zip(inside.tolist(), (-depth.ravel()[inside]).tolist()))
    # Seeds: the deepest voxel of each piece (first in raster order among equals).
    labels = ndimage.label(g, structure=obj_s)[0].ravel()[inside]
    order = np.lexsort((depth.ravel()[inside] * -1.0, labels))
    first = order[np.r_[True, np.diff(labels[order]) != 0]]
    heap = [(depth_of[int(i)], c, int(i)) for c, i in enumerate(inside[first])]
    counter = len(heap)
    heapq.heapify(heap)
    seeded = {h[2] for h in heap}
    for h in heap:
        state[h[2]] = 2
    simple = _SIMPLE[connectivity]
    while heap:
        _, _, i = heapq.heappop(heap)
        state[i] = 1
        if i not in seeded:
            config = 0
            for o, bit in bits:
                if state[i + o] == 3:
                    config |= bit
            ok = simple.get(config)
            if ok is None:
                ok = simple[config] = is_simple(config, connectivity)
            if not ok:
                continue
        state[i] = 3
        for o in offs:
            j = i + o
            if state[j] == 1:
                state[j] = 2
                counter += 1
                heapq.heappush(heap, (depth_of[j], counter, j))
    added = np.frombuffer(bytes(state), dtype=np.uint8) == 3
    out = added.reshape(shape)[1:-1, 1:-1, 1:-1]
    left = grid & ~out
    cuts = ndimage.label(left, structure=full)[1]     # a membrane is a 26-connected sheet
    info = HandleCut(genus=int(genus), removed=int(left.sum()), cuts=int(cuts),
                     depth=float(depth[1:-1, 1:-1, 1:-1][left].max()) if left.any() else 0.0)
    return np.ascontiguousarray(out), info

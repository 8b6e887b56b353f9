"""Pseudo-endoskeleton Reeb graph, pERG (paper section 2.1, Fig. 1).

The nodes of a Reeb graph of the integral geodesic function sit on the surface and its edges
cut corners, so the paper revises it with the multiresolution Reeb graph: where a node or an edge
of a coarse graph leaves the volume, that part is replaced by its finer-resolution nodes,
recursively, until everything lies inside. Here:

* a node's position is a point inside the body on its region's axis: the mean of the centroids of
  the region's boundary loops (iso-lines of mu); a tip region (one loop) takes the first inside
  point among its surface centroid, the midpoint of surface and loop centroids, the loop centroid;
* the graph is a *cut* through the hierarchy of regions (every finest region belongs to exactly one
  node of the cut); two cut nodes are adjacent when their regions share boundary loops;
* starting from the base resolution, a cut node is replaced by its children when it or one of its
  edges leaves the volume (the paper's rule), and also, beyond the paper, when the replacement only
  subdivides a limb (the children form a chain attached like the parent), so limbs end up at the
  finest resolution (short, evenly spaced nodes for the skeleton fit) while the torso's branch
  points stay coarse and stable;
* nodes still outside at the finest resolution are pushed inside along the distance gradient.

Inside tests use :class:`Occupancy`, a voxel grid of the closed mesh (ray parity along z), with a
signed distance from scipy.ndimage's Euclidean distance transform.
"""

from __future__ import annotations

import zlib

import networkx as nx
import numpy as np
import trimesh
from scipy import ndimage

from .reeb import MultiResolutionReeb

__all__ = ["Occupancy", "occupancy_from_mesh", "build_perg", "segment_inside", "segments_inside"]


class Occupancy:
    """Boolean voxel grid of a body: voxel (i, j, k) has its centre at origin + pitch * (i, j, k).

    Parameters
    ----------
    origin : 3-vector
        Centre of voxel (0, 0, 0).
    pitch : float
        Voxel size.
    grid : (nx, ny, nz) bool array
        True inside the body.

    Notes
    -----
    The grid is stored bit-packed (``grid`` unpacks it). The distance field behind
    :meth:`signed_distance` is computed on first use and then also kept compressed (the
    transform's squared voxel distances, differenced and zlib-compressed: about a quarter of
    the float16 field: 0.15-0.3 MB for samba's 0.6-1.3 MB fields): :meth:`release` drops
    the unpacked grid and field, the compressed copy is pickled with the grid, and the next use
    rebuilds the same field from it (a few milliseconds) instead of running the distance
    transform again (tens of milliseconds). Each frame's field is thus computed once, in the
    per-frame stage's worker, and the later stages that test every frame (deformation, end
    extension, motion fit) hold only the frames they are working on unpacked.
    """

    def __init__(self, origin, pitch: float, grid: np.ndarray):
        grid = np.asarray(grid, dtype=bool)
        self.origin = np.asarray(origin, dtype=float)
        self.pitch = float(pitch)
        self.shape = tuple(int(s) for s in grid.shape)
        self._bits = np.packbits(grid.ravel())
        self._grid = None
        self._sdf = None
        self._sdf32 = None
        self._edtz = None

    def __getstate__(self):
        return {"origin": self.origin, "pitch": self.pitch, "shape": self.shape,
                "_bits": self._bits, "_edtz": self._edtz}

    def __setstate__(self, state):
        self._edtz = None
        self.__dict__.update(state)
        self._grid = None
        self._sdf = None
        self._sdf32 = None

    @property
    def grid(self) -> np.ndarray:
        """The (nx, ny, nz) bool occupancy."""
        if self._grid is None:
            n = int(np.prod(self.shape))
            self._grid = np.unpackbits(self._bits, count=n).astype(bool).reshape(self.shape)
        return self._grid

    def release(self):
        """Drop the unpacked grid and distance field (rebuilt on demand; the field from its
        compressed copy)."""
        self._grid = None
        self._sdf = None
        self._sdf32 = None

    def _index(self, points):
        return (np.asarray(points, dtype=float).reshape(-1, 3) - self.origin) / self.pitch

    def inside_points(self) -> np.ndarray:
        """Centres (N, 3) of the inside voxels."""
        return self.origin + self.pitch * np.argwhere(self.grid)

    def inside_points_near(self, centre, radius: float) -> np.ndarray:
        """Centres (N, 3) of the inside voxels within the axis-aligned cube of half-side
        ``radius`` about ``centre``: :meth:`inside_points` of the grid cropped to it."""
        lo = np.floor((centre - radius - self.origin) / self.pitch).astype(int)
        hi = np.ceil((centre + radius - self.origin) / self.pitch).astype(int) + 1
        lo, hi = np.clip(lo, 0, self.shape), np.clip(hi, 0, self.shape)
        grid = self.grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        return self.origin + self.pitch * (np.argwhere(grid) + lo)

    def contains(self, points) -> np.ndarray:
        """True for points whose nearest voxel centre is inside (False outside the grid)."""
        idx = np.round(self._index(points)).astype(np.int64)
        shape = np.array(self.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(idx), dtype=bool)
        i = idx[ok]
        out[ok] = self.grid[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def distance_field(self) -> np.ndarray:
        """Signed distance at the voxel centres (negative inside), from one distance transform.

        The nearest inside voxel of an outside voxel, and the nearest outside voxel of an inside
        one, are next to the inside boundary layer, so one Euclidean distance transform to that
        layer gives both signs: d - 1/2 voxel outside, -(d + 1/2) inside."""
        if self._sdf is None and self._edtz is not None:
            self._sdf = self._signed(self._stored_k())
        if self._sdf is None:
            g = np.pad(self.grid, 1)
            layer = g & ~ndimage.binary_erosion(g)
            # The nearest layer voxel of every voxel (the transform's feature transform); the
            # distances are square roots of whole squared voxel distances k, summed here in
            # integers on the unpadded grid (the transform sums the same squares in float64,
            # exactly, and takes the same square root).
            ft = ndimage.distance_transform_edt(~layer, return_distances=False,
                                                return_indices=True)[:, 1:-1, 1:-1, 1:-1]
            k = np.zeros(self.shape, dtype=np.int32)
            for axis in range(3):
                at = np.arange(1, self.shape[axis] + 1, dtype=np.int32)
                step = ft[axis] - at.reshape([-1 if a == axis else 1 for a in range(3)])
                k += step * step
            del ft
            self._sdf = self._signed(k)
            # k (differenced along z, where it changes slowly) compresses to about a quarter of
            # the float16 field, and gives the field back to the bit.
            if k.max() < 2 ** 16:
                dk = np.diff(k.astype(np.uint16), axis=2, prepend=np.uint16(0))
                # Level 1: most of the size gain of higher levels for a fraction of their time.
                self._edtz = zlib.compress(dk.tobytes(), 1)
        return self._sdf

    def _stored_k(self) -> np.ndarray:
        """The squared voxel distances k from their compressed copy."""
        k = np.frombuffer(zlib.decompress(self._edtz), dtype=np.uint16).reshape(self.shape)
        # uint16 sums wrap like the differences did: exact for k < 2**16.
        return np.cumsum(k, axis=2, dtype=np.uint16)

    def _signed(self, k: np.ndarray, dtype=np.float16) -> np.ndarray:
        """The float16 signed field from the squared voxel distances ``k`` to the inside
        boundary layer: (d - 1/2) pitch outside, -(d + 1/2) pitch inside, d = sqrt(k); with
        ``dtype`` float32 the same float16 values, held in float32.

        Each voxel's value depends only on its k and side, so it is read from a table of every
        k up to the largest (the same float64 arithmetic and float16 rounding per entry)."""
        r = np.sqrt(np.arange(int(k.max()) + 1, dtype=np.float64))
        # Kept as float16 (half the memory; ~1e-3 relative precision is plenty here).
        table = np.stack([(r - 0.5) * self.pitch, -(r + 0.5) * self.pitch], 1).astype(np.float16)
        return table.astype(dtype).reshape(-1)[2 * k.astype(np.int64) + self.grid]

    def signed_distance(self, points) -> np.ndarray:
        """Approximate signed distance (negative inside), trilinear in the voxel distance field;
        points off the grid get their distance to the grid's box added."""
        idx = self._index(points)
        flat_sdf = self.distance_field().reshape(-1)
        shape = np.array(self.shape) - 1
        clipped = np.clip(idx, 0, shape)
        # Trilinear interpolation, gathering only the 8 corners of each point (by flat index;
        # the weights multiplied and the corners summed in the order x, y, z as always).
        i0 = np.minimum(np.floor(clipped).astype(np.int64), np.maximum(shape - 1, 0))
        f = clipped - i0
        ny, nz = self.shape[1], self.shape[2]
        wx = (1 - f[:, 0], f[:, 0])
        wy = (1 - f[:, 1], f[:, 1])
        wz = (1 - f[:, 2], f[:, 2])
        ix = (i0[:, 0], np.minimum(i0[:, 0] + 1, shape[0]))
        iy = (i0[:, 1], np.minimum(i0[:, 1] + 1, shape[1]))
        iz = (i0[:, 2], np.minimum(i0[:, 2] + 1, shape[2]))
        d = np.zeros(len(idx))
        for dx in (0, 1):
            row = ix[dx] * ny
            for dy in (0, 1):
                wxy = wx[dx] * wy[dy]
                col = (row + iy[dy]) * nz
                for dz in (0, 1):
                    d += wxy * wz[dz] * flat_sdf[col + iz[dz]]
        off = np.linalg.norm(idx - clipped, axis=1) * self.pitch
        return d + off

    def sampled_distance(self, points) -> np.ndarray:
        """:meth:`signed_distance` by ``scipy.ndimage.map_coordinates`` (linear, in one call):
        the same trilinear interpolation of the same field up to round-off (5e-17 m measured
        on samba), in half the time on the hundred-odd points a graph deformation step asks
        for. Keeps a float32 copy of the field (float16 values are exact in it) until
        :meth:`release`; the per-frame shape stage keeps :meth:`signed_distance`."""
        if self._sdf32 is None:
            if self._sdf is None and self._edtz is not None:
                # straight from the stored squared distances: the float16 table's entries in
                # float32 (the same values as the float16 field converted, without converting
                # every voxel)
                self._sdf32 = self._signed(self._stored_k(), np.float32)
            else:
                self._sdf32 = self.distance_field().astype(np.float32)
        idx = self._index(points)
        clipped = np.minimum(np.maximum(idx, 0), np.array(self.shape) - 1)   # np.clip's values
        d = ndimage.map_coordinates(self._sdf32, clipped.T, output=np.float64, order=1,
                                    mode="nearest", prefilter=False)
        off = idx - clipped
        return d + np.sqrt((off * off).sum(axis=1)) * self.pitch

    def gradient(self, points) -> np.ndarray:
        """Unit gradient of the signed distance (outward), by central differences."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        h = self.pitch
        # The six probes in one call (the same values as six calls).
        probes = np.concatenate([p + h * e for e in np.eye(3)] + [p - h * e for e in np.eye(3)])
        sd = self.signed_distance(probes).reshape(6, len(p))
        g = (sd[:3] - sd[3:]).T
        n = np.linalg.norm(g, axis=1, keepdims=True)
        return g / np.maximum(n, 1e-12)


def occupancy_from_mesh(mesh: trimesh.Trimesh, pitch: float, margin: int = 2) -> Occupancy:
    """Voxelise a closed mesh: a voxel is inside when its centre is (parity of z-ray crossings).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed (watertight) surface.
    pitch : float
        Voxel size.
    margin : int
        Empty voxels around the bounding box.
    """
    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.faces)
    # A small fixed offset keeps the z-rays off vertices and edges of meshes built on grids.
    lo = v.min(0) - (margin + np.array([0.0137, 0.0291, 0.0])) * pitch
    shape = np.ceil((v.max(0) + margin * pitch - lo) / pitch).astype(int) + 1
    tri = v[f]  # (F, 3, 3)
    # Column (i, j) through voxel centres x = lo + i*pitch, y = lo + j*pitch, parallel to z.
    txy = (tri[:, :, :2] - lo[:2]) / pitch
    i0 = np.ceil(txy[:, :, 0].min(1)).astype(int)
    i1 = np.floor(txy[:, :, 0].max(1)).astype(int)
    j0 = np.ceil(txy[:, :, 1].min(1)).astype(int)
    j1 = np.floor(txy[:, :, 1].max(1)).astype(int)
    ni = np.maximum(i1 - i0 + 1, 0)
    nj = np.maximum(j1 - j0 + 1, 0)
    cnt = ni * nj
    owner = np.repeat(np.arange(len(f)), cnt)
    first = np.cumsum(cnt) - cnt
    local = np.arange(int(cnt.sum())) - np.repeat(first, cnt)
    ci = i0[owner] + local // np.maximum(nj[owner], 1)
    cj = j0[owner] + local % np.maximum(nj[owner], 1)
    a, b, c = txy[owner, 0], txy[owner, 1], txy[owner, 2]
    px, py = ci.astype(float), cj.astype(float)
    # Barycentric coordinates of the column in the projected triangle; half-open edge rule so a
    # column through a shared edge is counted once.
    d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / d
        l2 = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / d
        l3 = 1 - l1 - l2
    hit = (d != 0) & (l1 >= 0) & (l2 >= 0) & (l3 > 0) | (d != 0) & (l1 > 0) & (l2 > 0) & (l3 >= 0)
    hit &= np.isfinite(l1) & np.isfinite(l2)
    with np.errstate(invalid="ignore"):
        z = (l1 * tri[owner, 0, 2] + l2 * tri[owner, 1, 2] + l3 * tri[owner, 2, 2])[hit]
    col = (ci * shape[1] + cj)[hit]
    order = np.lexsort((z, col))
    col, z = col[order], z[order]
    grid = np.zeros(shape, dtype=bool)
    if len(col):
        # Pair up the crossings of each column (entry, exit, entry, ...).
        starts = np.r_[0, np.flatnonzero(np.diff(col)) + 1]
        rank = np.arange(len(col)) - np.repeat(starts, np.diff(np.r_[starts, len(col)]))
        ends_col = np.r_[starts[1:], len(col)]
        even = np.repeat((ends_col - starts) % 2 == 0, ends_col - starts)
        zin = z[(rank % 2 == 0) & even]
        zout = z[(rank % 2 == 1) & even]
        cc = col[(rank % 2 == 0) & even]
        k0 = np.ceil((zin - lo[2]) / pitch).astype(int)
        k1 = np.floor((zout - lo[2]) / pitch).astype(int)
        okp = k1 >= k0
        k0, k1, cc = k0[okp], k1[okp], cc[okp]
        acc = np.zeros((shape[0] * shape[1], shape[2] + 1), dtype=np.int32)
        np.add.at(acc, (cc, np.clip(k0, 0, shape[2])), 1)
        np.add.at(acc, (cc, np.clip(k1 + 1, 0, shape[2])), -1)
        grid = (np.cumsum(acc, axis=1)[:, :shape[2]] > 0).reshape(shape)
    return Occupancy(lo, pitch, grid)


def segments_inside(occ: Occupancy, a, b, step: float | None = None, tol: float = 0.0):
    """Vectorised :func:`segment_inside` for (M, 3) arrays of segment ends -> (M,) bool."""
    a = np.asarray(a, dtype=float).reshape(-1, 3)
    b = np.asarray(b, dtype=float).reshape(-1, 3)
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    step = step or occ.pitch * 0.5
    n = np.maximum(2, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(int) + 1)
    owner = np.repeat(np.arange(len(a)), n)
    first = np.cumsum(n) - n
    t = (np.arange(int(n.sum())) - np.repeat(first, n)) / np.repeat(n - 1, n)
    pts = a[owner] + t[:, None] * (b - a)[owner]
    bad = occ.signed_distance(pts) >= tol
    return np.bincount(owner, weights=bad, minlength=len(a)) == 0


def segment_inside(occ: Occupancy, a, b, step: float | None = None, tol: float = 0.0) -> bool:
    """True when sampled points of the segment a-b all have signed distance below ``tol``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    step = step or occ.pitch * 0.5
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return bool(np.all(occ.signed_distance(a + t * (b - a)) < tol))


class _Hierarchy:
    """Positions, parents and children of the regions of every level of an MRG."""

    def __init__(self, mrg: MultiResolutionReeb, occ: Occupancy, margin: float):
        self.mrg = mrg
        self.occ = occ
        self.margin = margin
        self.children = {}
        for lvl in mrg.levels:
            self._positions(lvl)
            if lvl.r > 0:
                for i, p in enumerate(lvl.parent):
                    self.children.setdefault((lvl.r - 1, int(p)), []).append((lvl.r, i))
        # Finest region -> its ancestor at every level.
        R = mrg.R
        self.anc = [None] * (R + 1)
        self.anc[R] = np.arange(mrg.levels[R].n_regions)
        for r in range(R, 0, -1):
            self.anc[r - 1] = mrg.levels[r].parent[self.anc[r]]
        fine = mrg.levels[R]
        self.fine_edges = [(a, b, m) for (a, b), m in fine.edges.items()]
        # The fine edges at each finest region (indices into fine_edges, ascending).
        self.incident = {}
        for e, (a, b, _) in enumerate(self.fine_edges):
            self.incident.setdefault(a, []).append(e)
            self.incident.setdefault(b, []).append(e)
        # Finest regions under every node, as ascending lists (what np.flatnonzero(anc == i)
        # gives), grouped once per level instead of one scan of the level per question.
        self.fine_under = {}
        for r in range(R + 1):
            order = np.argsort(self.anc[r], kind="stable")
            owners = self.anc[r][order]
            cuts = np.flatnonzero(np.diff(owners)) + 1
            for grp in np.split(order, cuts):
                if len(grp):
                    self.fine_under[(r, int(self.anc[r][grp[0]]))] = grp.tolist()

    def _positions(self, lvl):
        loops = self.mrg.region_loops(lvl)
        pos = lvl.centroid.copy()
        tips = []
        for i, li in enumerate(loops):
            if len(li) >= 2:
                pos[i] = lvl.loop_centroid[li].mean(0)
            elif len(li) == 1:
                tips.append((i, li[0]))
        if tips:
            # Tip regions: the first inside point of surface centroid, midpoint, loop centroid.
            ti = np.array([t[0] for t in tips])
            lc = lvl.loop_centroid[[t[1] for t in tips]]
            c = lvl.centroid[ti]
            cands = np.stack([c, 0.5 * (c + lc), lc], 1)  # (T, 3, 3)
            sd = self.occ.signed_distance(cands.reshape(-1, 3)).reshape(-1, 3)
            inside = sd < -self.margin
            pick = np.where(inside.any(1), np.argmax(inside, 1), np.argmin(sd, 1))
            pos[ti] = cands[np.arange(len(ti)), pick]
        lvl.pos = pos
        lvl.radius = self.mrg.region_radius(lvl, pos)
        lvl.n_loops_of = np.array([len(li) for li in loops])

    def pos(self, key):
        return self.mrg.levels[key[0]].pos[key[1]]


def _quotient(h: _Hierarchy, cut: dict) -> nx.Graph:
    """Graph of the cut: finest regions grouped by their cut node, edges counting shared loops.

    ``cut`` maps each finest region index to its cut node key (r, i)."""
    g = nx.Graph()
    g.add_nodes_from(sorted(set(cut.values())))
    # Loops summed per node pair first (keyed as first met, so the graph's adjacency order is
    # the one edge-by-edge insertion gives), then added at once.
    loops, first = {}, {}
    for a, b, m in h.fine_edges:
        ka, kb = cut[a], cut[b]
        if ka == kb:
            continue
        key = (ka, kb) if ka < kb else (kb, ka)
        if key in loops:
            loops[key] += m
        else:
            loops[key] = m
            first[key] = (ka, kb)
    g.add_edges_from((*first[k], {"loops": m}) for k, m in loops.items())
    return g


def _descendants_fine(h: _Hierarchy, key):
    """Finest regions under ``key`` (ascending)."""
    return h.fine_under.get((key[0], int(key[1])), [])


def _connected(nodes, pairs) -> bool:
    """True when the graph of ``nodes`` and edge ``pairs`` is connected (one node or more)."""
    nbrs = {n: [] for n in nodes}
    for a, b in pairs:
        nbrs[a].append(b)
        nbrs[b].append(a)
    start = next(iter(nbrs))
    seen, stack = {start}, [start]
    while stack:
        for m in nbrs[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == len(nbrs)


def _is_subdivision(g: nx.Graph, node, children, h: _Hierarchy, cut: dict) -> bool:
    """Would replacing ``node`` by ``children`` only subdivide a path (no new ends/branches)?"""
    nbrs = list(g.neighbors(node))
    if len(nbrs) > 2 or any(g[node][m]["loops"] != 1 for m in nbrs):
        return False
    if len(children) == 1:
        return True
    # The cut with ``node`` replaced by its children: only fine edges at ``node``'s regions
    # can touch a child, so only those are visited (in the same order as all of them).
    moved = {}
    for c in children:
        for f in _descendants_fine(h, c):
            moved[int(f)] = c
    # The children's own graph, as plain sets (the path test below is networkx's
    # is_connected + is_tree + degrees <= 2 on it).
    pairs = set()
    degree = dict.fromkeys(children, 0)
    attach = {m: [] for m in nbrs}
    cs = set(children)
    for e in sorted({e for f in moved for e in h.incident.get(f, ())}):
        a, b, mult = h.fine_edges[e]
        ka, kb = moved.get(a, cut[a]), moved.get(b, cut[b])
        if ka == kb:
            continue
        if ka in cs and kb in cs:
            pair = (ka, kb) if ka < kb else (kb, ka)
            if pair in pairs:
                return False
            pairs.add(pair)
            degree[ka] += 1
            degree[kb] += 1
        elif ka in cs or kb in cs:
            c, m = (ka, kb) if ka in cs else (kb, ka)
            if m in attach:
                attach[m].append(c)
            else:
                return False
    if (len(pairs) != len(degree) - 1 or any(d > 2 for d in degree.values())
            or not _connected(degree, pairs)):
        return False
    ends = [c for c, d in degree.items() if d <= 1]
    if any(len(v) != 1 for v in attach.values()):
        return False
    points = [v[0] for v in attach.values()]
    if any(p not in ends for p in points):
        return False
    return len(set(points)) == len(points)


#: The 13 forward neighbour offsets, ascending (so by ascending flat index and cell id).
_FORWARD = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)])


def _voxel_graph(occ: Occupancy, inside: np.ndarray, sdf: np.ndarray):
    """Cells (C, 3), cell ids over the grid (-1 outside) and the 26-neighbour graph of the
    ``inside`` voxels, steps weighted by length over depth (deep voxels are preferred).

    The graph is a float64 CSR matrix holding both directions of every step, each row
    ordered as scipy's undirected search scans a voxel's steps when each is stored once, from
    the lower to the higher cell id: the forward steps by ascending neighbour, then the
    transposed ones by ascending neighbour. Searched with ``directed=True`` it makes the same
    steps in the same order (the same distances and predecessors, to the bit) without the
    transposition every undirected search makes."""
    from scipy.sparse import csr_matrix

    shape = np.array(occ.shape)
    ids = -np.ones(occ.shape, dtype=np.int64)
    cells = np.argwhere(inside)
    ids[tuple(cells.T)] = np.arange(len(cells))
    flat_ids = ids.ravel()
    flat_sdf = sdf.ravel()
    flat = np.ravel_multi_index(tuple(cells.T), occ.shape)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    cell_sdf = flat_sdf[flat]
    m = len(cells)
    steps = []
    for off in _FORWARD:
        # In-grid neighbours by axis (a flat offset alone would wrap around the grid's faces).
        ok = np.ones(m, dtype=bool)
        for axis in range(3):
            if off[axis] < 0:
                ok &= cells[:, axis] > 0
            elif off[axis] > 0:
                ok &= cells[:, axis] < shape[axis] - 1
        src = np.flatnonzero(ok)
        nflat = flat[src] + int(off @ strides)
        nid = flat_ids[nflat]
        hit = nid >= 0
        src, nid, nflat = src[hit], nid[hit], nflat[hit]
        # Prefer deep voxels: weight by step length over depth.
        depth = -cell_sdf[src] - flat_sdf[nflat]
        steps.append((src, nid, np.linalg.norm(off) / np.maximum(depth, 1e-3 * occ.pitch)
                      * occ.pitch))
    # The steps back (offsets -o, ascending: the forward ones reversed), with their weights.
    steps += [(nid, src, w) for src, nid, w in steps[::-1]]
    # Rows in offset order: each offset gives a row at most one step, put in its next place.
    count = np.zeros(m, dtype=np.int64)
    for src, _, _ in steps:
        count[src] += 1
    indptr = np.concatenate([[0], np.cumsum(count)])
    fill = indptr[:-1].copy()
    indices = np.empty(indptr[-1], dtype=np.int32)
    data = np.empty(indptr[-1], dtype=np.float64)
    for src, nid, w in steps:
        at = fill[src]
        indices[at] = nid
        data[at] = w
        fill[src] += 1
    graph = csr_matrix((data, indices, indptr.astype(np.int32)), shape=(m, m))
    return cells, ids, graph


#: The bounded searches of :func:`_tree_path` start at this multiple of the lower bound of the
#: path's cost (straight length over the deepest step) and grow by ``_LIMIT_GROWTH``, at most
#: ``_LIMIT_TRIES`` times before the full search. Measured on samba's 43 routed segments of
#: every 10th frame: the cost is 2.6-19 times the bound (median about 5) and the voxels within
#: it are mostly 3-30% of the deep voxels (0-70%), all of which a full search visits; over
#: every 7th frame's 67 segments these values took 0.38 s of search against 0.95 s for full
#: searches (3/1.3: 0.53 s, 3/2: 0.46 s, 5/1.5: 0.39 s).
_LIMIT_START, _LIMIT_GROWTH, _LIMIT_TRIES = 3.0, 1.6, 6


def _tree_path(graph, sa: int, sb: int, lower: float):
    """Vertices sb, ..., sa of the path in scipy's shortest-path tree from ``sa`` on the
    undirected ``graph`` (``dijkstra(graph, directed=False, indices=sa)``'s predecessors), or
    None when ``sb`` is unreachable; ``lower`` is a lower bound of the path's cost.

    The search is bounded (``limit``) to about the path's cost instead of covering the whole
    body. Distances within the bound are the full search's (the same sums, each vertex's the
    smallest over its neighbours, whatever the order of the search). A vertex's predecessor
    is the first vertex scanned that gives its distance: the one of smallest distance among
    those (the scan goes by increasing distance), unless two of them have the same distance,
    when the heap's order decides and a bounded search may choose otherwise. So the bounded
    path is kept only when every vertex on it has one such predecessor; else (and when the
    bounded searches do not reach ``sb``) the full search gives it."""
    from scipy.sparse.csgraph import dijkstra

    limit = max(lower, 1e-12) * _LIMIT_START
    for _ in range(_LIMIT_TRIES):
        dist, pred = dijkstra(graph, directed=True, indices=sa, return_predecessors=True,
                              limit=limit)
        if np.isfinite(dist[sb]):
            path = _pred_path(pred, sa, sb)
            if _unique_predecessors(graph, dist, pred, path):
                return path
            break
        limit *= _LIMIT_GROWTH
    _, pred = dijkstra(graph, directed=True, indices=sa, return_predecessors=True)
    if pred[sb] < 0 and sa != sb:
        return None
    return _pred_path(pred, sa, sb)


def _pred_path(pred, sa, sb) -> list:
    path = [sb]
    while path[-1] != sa:
        path.append(pred[path[-1]])
    return path


def _unique_predecessors(graph, dist, pred, path) -> bool:
    """True when every vertex of ``path`` but its source has exactly one neighbour of smallest
    distance among those through which its distance is reached, and it is its predecessor."""
    for x in path[:-1]:
        lo, hi = graph.indptr[x], graph.indptr[x + 1]
        nb, w = graph.indices[lo:hi], graph.data[lo:hi]
        du = dist[nb]
        via = (du + w == dist[x]) & (du < dist[x])
        if not via.any():
            return False
        best = du[via].min()
        first = nb[via][du[via] == best]
        if len(first) != 1 or first[0] != pred[x]:
            return False
    return True


def _inside_path(occ: Occupancy, a, b, margin: float, cache: dict | None = None):
    """Shortest path between two inside points through voxels deeper than ``margin``.

    ``cache`` keeps the voxel graph of the deep voxels between calls on one occupancy: it serves
    every segment whose two end voxels are deep already (the graph is then exactly the one this
    segment would build); other segments build their own with their ends added."""
    if cache is not None and "sdf" in cache:
        sdf, deep = cache["sdf"]
    else:
        sdf = occ.distance_field().astype(np.float32)
        deep = sdf < -margin
        if cache is not None:
            cache["sdf"] = (sdf, deep)
    inside = deep.copy()
    ia = np.round((np.asarray(a) - occ.origin) / occ.pitch).astype(int)
    ib = np.round((np.asarray(b) - occ.origin) / occ.pitch).astype(int)
    shape = np.array(occ.shape)
    ia, ib = np.clip(ia, 0, shape - 1), np.clip(ib, 0, shape - 1)
    if cache is not None and deep[tuple(ia)] and deep[tuple(ib)]:
        if "graph" not in cache:
            cache["graph"] = _voxel_graph(occ, inside, sdf)
        cells, ids, graph = cache["graph"]
    else:
        inside[tuple(ia)] = inside[tuple(ib)] = True
        cells, ids, graph = _voxel_graph(occ, inside, sdf)
    sa, sb = ids[tuple(ia)], ids[tuple(ib)]
    # A step's cost is its length over its depth (two voxels' depths): at least the straight
    # length over the deepest pair.
    lower = float(np.linalg.norm(ia - ib)) * occ.pitch / max(-2.0 * float(sdf.min()), 1e-12)
    path = _tree_path(graph, int(sa), int(sb), lower)
    if path is None:
        return None
    pts = occ.origin + cells[path[::-1]] * occ.pitch
    pts[0], pts[-1] = a, b
    # Keep only the waypoints needed for straight inside segments: from each kept waypoint,
    # the farthest one reachable in a straight inside segment (all candidates tested at once).
    keep = [0]
    while keep[-1] < len(pts) - 1:
        k = keep[-1]
        far = np.arange(k + 2, len(pts))
        ok = _segments_inside_exact(occ, pts[k], pts[far], tol=-0.25 * margin)
        keep.append(int(far[ok][-1]) if ok.any() else k + 1)
    return pts[keep]


def _segments_inside_exact(occ: Occupancy, a, ends, tol: float) -> np.ndarray:
    """:func:`segment_inside` from ``a`` to each of ``ends`` in one signed-distance call, with
    the same sample points (``np.linspace``'s: i * (1 / (n - 1)), the last exactly 1)."""
    a = np.asarray(a, dtype=float)
    ends = np.asarray(ends, dtype=float).reshape(-1, 3)
    if len(ends) == 0:
        return np.zeros(0, dtype=bool)
    step = occ.pitch * 0.5
    n = np.maximum(2, np.ceil(np.linalg.norm(ends - a, axis=1) / step).astype(int) + 1)
    owner = np.repeat(np.arange(len(ends)), n)
    first = np.cumsum(n) - n
    i = np.arange(int(n.sum())) - first[owner]
    t = i * (1.0 / (n[owner] - 1))
    t[first + n - 1] = 1.0
    pts = a + t[:, None] * (ends[owner] - a)
    bad = ~(occ.signed_distance(pts) < tol)
    return np.bincount(owner, weights=bad, minlength=len(ends)) == 0


def _route_inside(perg: nx.Graph, occ: Occupancy, margin: float, n_fine: int, R: int):
    """Replace edges that still leave the volume by paths of waypoint nodes through the inside.

    Waypoints are keyed (R, n_fine + k), have ``via=True``, no area and the interpolated mu."""
    extra = 0
    cache = {}
    edges = sorted(perg.edges(data=True))
    ok = segments_inside(occ, np.array([perg.nodes[a]["pos"] for a, _, _ in edges]).reshape(-1, 3),
                         np.array([perg.nodes[b]["pos"] for _, b, _ in edges]).reshape(-1, 3),
                         tol=-0.25 * margin)
    for (a, b, d), good in zip(edges, ok):
        if good:
            continue
        pa, pb = perg.nodes[a]["pos"], perg.nodes[b]["pos"]
        pts = _inside_path(occ, pa, pb, margin, cache)
        if pts is None or len(pts) <= 2:
            continue
        perg.remove_edge(a, b)
        prev = a
        mua, mub = np.mean(perg.nodes[a]["mu"]), np.mean(perg.nodes[b]["mu"])
        for k, p in enumerate(pts[1:-1], 1):
            key = (R, n_fine + extra)
            extra += 1
            t = k / (len(pts) - 1)
            m = float((1 - t) * mua + t * mub)
            perg.add_node(key, pos=np.asarray(p, dtype=float), area=0.0, mu=(m, m), level=R,
                          radius=float(-occ.signed_distance(p[None])[0]), parent=None, via=True)
            perg.add_edge(prev, key, loops=1)
            prev = key
        perg.add_edge(prev, b, loops=int(d["loops"]))


def build_perg(mrg: MultiResolutionReeb, occ: Occupancy, base_level: int = 3,
               refine_limbs: bool = True, margin: float | None = None):
    """The pERG: a cut through the multiresolution Reeb graph whose nodes and edges stay inside.

    Parameters
    ----------
    mrg : MultiResolutionReeb
    occ : Occupancy
        Inside tests.
    base_level : int
        Resolution the cut starts from.
    refine_limbs : bool
        Also refine nodes whose children only subdivide a chain (limbs at the finest resolution).
    margin : float, optional
        Required depth inside the body for node positions (default a quarter voxel).

    Returns
    -------
    perg : nx.Graph
        Nodes keyed (r, i) with ``pos``, ``area``, ``mu``, ``level``, ``radius``, ``parent``;
        edges with ``loops`` (number of boundary loops shared; > 1 is a cycle).
    labels : (N,) int array
        Index into ``nodes`` of the pERG node whose region holds each vertex.
    nodes : list
        Node keys, in the order of ``list(perg.nodes)``.
    """
    if margin is None:
        margin = 0.25 * occ.pitch
    h = _Hierarchy(mrg, occ, margin)
    R = mrg.R
    r0 = min(base_level, R)
    cut = {int(f): (r0, int(h.anc[r0][f])) for f in range(mrg.levels[R].n_regions)}
    g = _quotient(h, cut)
    pending = sorted(g.nodes)
    rounds = 0
    while pending and rounds < 4 * (R + 1):
        rounds += 1
        replaced = False
        # Inside tests of this round's nodes and edges, all at once.
        keys = sorted(g.nodes)
        sd = occ.signed_distance(np.array([h.pos(k) for k in keys]))
        node_out = dict(zip(keys, sd >= -margin))
        elist = sorted(g.edges)
        ok = segments_inside(occ, np.array([h.pos(a) for a, _ in elist]).reshape(-1, 3),
                             np.array([h.pos(b) for _, b in elist]).reshape(-1, 3),
                             tol=-0.25 * margin)
        edge_out = {x for (a, b), good in zip(elist, ok) if not good for x in (a, b)}
        for node in pending:
            if node not in g or node[0] >= R:
                continue
            children = h.children.get(node, [])
            if not children:
                continue
            must = bool(node_out[node]) or node in edge_out
            if must or (refine_limbs and _is_subdivision(g, node, children, h, cut)):
                for c in children:
                    for f in _descendants_fine(h, c):
                        cut[int(f)] = c
                replaced = True
        g = _quotient(h, cut)
        pending = sorted(n for n in g.nodes if n[0] < R) if replaced else []
    # Nodes still outside at the finest level: push them inside along the distance gradient.
    keys = sorted(g.nodes)
    sd = occ.signed_distance(np.array([h.pos(k) for k in keys]))
    for node in (k for k, d in zip(keys, sd) if d >= -margin):
        lvl = mrg.levels[node[0]]
        p = lvl.pos[node[1]].copy()
        for _ in range(8):
            sd = occ.signed_distance(p[None])[0]
            if sd < -margin:
                break
            p = p - occ.gradient(p[None])[0] * (sd + 2 * margin)
        lvl.pos[node[1]] = p
    perg = nx.Graph()
    for node in sorted(g.nodes):
        r, i = node
        lvl = mrg.levels[r]
        perg.add_node(node, pos=lvl.pos[i].copy(), area=float(lvl.area[i]),
                      mu=(float(lvl.mu[i, 0]), float(lvl.mu[i, 1])), level=int(r),
                      radius=float(lvl.radius[i]),
                      parent=(r - 1, int(lvl.parent[i])) if r > 0 else None)
    for a, b, d in sorted(g.edges(data=True)):
        perg.add_edge(a, b, loops=int(d["loops"]))
    _route_inside(perg, occ, margin, mrg.levels[R].n_regions, R)
    nodes = list(perg.nodes)
    index = {k: n for n, k in enumerate(nodes)}
    fine_to_node = np.array([index[cut[f]] for f in range(mrg.levels[R].n_regions)])
    vr = mrg.levels[R].vertex_region
    labels = np.where(vr >= 0, fine_to_node[np.maximum(vr, 0)], -1)
    return perg, labels, nodes

"""Multiresolution Reeb graph of the integral geodesic function (paper section 2.1, step 3).

For every resolution r = 0..R the range [0, 1] of the normalised function mu (Eq. 1, see
:mod:`core.shape.geodesic`) is cut into 2**r equal intervals. A node of the level-r Reeb graph is a
connected surface region whose mu lies in one interval; two nodes are joined by one edge per
boundary loop (iso-line of mu at an interval border) they share. Each node is linked to its parent,
the node of resolution r - 1 that contains it (Hilaga et al.'s multiresolution Reeb graph, the
paper's references [10, 11]).

Regions are exact: mu is linear on every triangle, so a triangle that straddles interval borders is
split (implicitly) into *pieces*, one per interval it meets; the piece areas come from the exact
area distribution of a linear function on a triangle, and two pieces of one interval are connected
when their triangles share an edge whose mu range meets that interval. No vertex is ever a
region of its own, and a finer region always lies inside exactly one coarser region.

Boundary loops are the connected iso-lines of mu at the interval borders (mesh-edge crossings
joined through the triangles that straddle the border); their centroids place the nodes of the
pseudo-endoskeleton Reeb graph (:mod:`core.shape.perg`). Tiny tip branches (a run of nodes from an end
to the first branch point holding less than ``prune_area`` of the surface or spanning less than
``prune_mu``), and branches that descend to a minimum of mu (the middle of the torso, never a
tip), are merged into their branch point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..capture.limits import check_graph

__all__ = ["Level", "MultiResolutionReeb", "MultiResolutionSummary", "build_mrg",
           "area_below"]


def area_below(values: np.ndarray, t: float, presorted: bool = False) -> np.ndarray:
    """Fraction of each triangle's area where the linear function is below ``t``.

    Parameters
    ----------
    values : (F, 3) array
        Function values at the triangle corners.
    t : float or (F,) array
        Threshold.
    presorted : bool
        ``values`` are sorted along each row already.
    """
    v = values if presorted else np.sort(values, axis=1)
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    out = np.zeros(len(v))
    ca = c - a
    with np.errstate(divide="ignore", invalid="ignore"):
        low = (t > a) & (t <= b)
        f_low = (t - a) ** 2 / ((b - a) * ca)
        high = (t > b) & (t < c)
        f_high = 1.0 - (c - t) ** 2 / (ca * (c - b))
    out = np.where(low, np.nan_to_num(f_low, nan=0.0, posinf=0.0), out)
    out = np.where(high, np.nan_to_num(f_high, nan=1.0, posinf=1.0), out)
    out = np.where(t >= c, 1.0, out)
    return np.clip(out, 0.0, 1.0)


def _interval_range(lo, hi, n):
    """First and last interval (of n) that a closed range [lo, hi] meets with positive length."""
    kmin = np.clip(np.floor(lo * n), 0, n - 1).astype(np.int64)
    kmax = np.clip(np.ceil(hi * n) - 1, 0, n - 1).astype(np.int64)
    return kmin, np.maximum(kmin, kmax)


def _expand(start, count):
    """Owner index and offset of every item of concatenated runs of ``count`` items."""
    owner = np.repeat(np.arange(len(count)), count)
    first = np.cumsum(count) - count
    offset = np.arange(int(count.sum())) - np.repeat(first, count)
    return owner, offset + np.repeat(start, count)


@dataclass
class Level:
    """Regions of one resolution.

    Attributes
    ----------
    r : int
        Resolution (2**r intervals).
    piece_face, piece_k, piece_region : (P,) int arrays
        The triangle pieces: triangle, interval and region of each.
    n_regions : int
    interval, area, mu, centroid, parent, pos, radius : arrays over regions
        Interval k, share of the total area, (lo, hi) of mu, surface centroid, region at r - 1
        (-1 at r = 0), inside position and radius (set by :mod:`core.shape.perg`).
    vertex_region : (N,) int array
        Region of every vertex.
    edges : dict
        (a, b) with a < b -> number of boundary loops between regions a and b.
    loop_below, loop_above, loop_centroid : arrays over this level's boundary loops
        Regions on both sides of each loop and its centroid.
    """

    r: int
    piece_face: np.ndarray
    piece_k: np.ndarray
    piece_region: np.ndarray
    n_regions: int
    interval: np.ndarray
    area: np.ndarray
    mu: np.ndarray
    centroid: np.ndarray
    parent: np.ndarray
    vertex_region: np.ndarray
    edges: dict = field(default_factory=dict)
    loop_below: np.ndarray = None
    loop_above: np.ndarray = None
    loop_centroid: np.ndarray = None
    pos: np.ndarray = None
    radius: np.ndarray = None

    def graph(self) -> nx.Graph:
        """The level's Reeb graph; edge attribute ``loops`` counts the shared boundary loops."""
        g = nx.Graph()
        for i in range(self.n_regions):
            g.add_node(i)
        for (a, b), m in sorted(self.edges.items()):
            g.add_edge(a, b, loops=m)
        return g


class MultiResolutionSummary:
    """What later stages keep of the multiresolution Reeb graph: compact per-level arrays.

    ``graphs[r]`` (built on access) is the level-r Reeb graph with nodes keyed ``(r, i)`` and
    attributes ``area`` (share of surface area), ``mu`` (lo, hi), ``centroid`` (surface
    centroid), ``pos`` (inside point on the region's axis), ``radius`` (mean distance of the
    region's vertices to ``pos``), ``level`` and ``parent`` (key at r - 1 or None); edges carry
    ``loops``. ``levels[r]`` holds the same as arrays (``area, mu, centroid, pos, radius, parent,
    edges, loops``).
    """

    def __init__(self, levels: list):
        self.levels = levels

    @property
    def resolution(self) -> int:
        """The finest resolution R."""
        return len(self.levels) - 1

    def graph(self, r: int) -> nx.Graph:
        """The level-r Reeb graph with its node attributes."""
        lv = self.levels[r]
        g = nx.Graph()
        for i in range(len(lv["area"])):
            attrs = dict(level=r, area=float(lv["area"][i]),
                         mu=(float(lv["mu"][i, 0]), float(lv["mu"][i, 1])),
                         centroid=lv["centroid"][i].astype(float),
                         parent=(r - 1, int(lv["parent"][i])) if r > 0 else None)
            if lv.get("pos") is not None:
                attrs["pos"] = lv["pos"][i].astype(float)
                attrs["radius"] = float(lv["radius"][i])
            g.add_node((r, i), **attrs)
        for (a, b), m in zip(lv["edges"], lv["loops"]):
            g.add_edge((r, int(a)), (r, int(b)), loops=int(m))
        return g

    @property
    def graphs(self) -> list:
        """Every level's graph (see :meth:`graph`)."""
        return [self.graph(r) for r in range(len(self.levels))]

    def children(self, key) -> list:
        """Keys of the nodes one level finer whose parent is ``key``."""
        r, i = key
        if r + 1 >= len(self.levels):
            return []
        par = self.levels[r + 1]["parent"]
        return [(r + 1, int(j)) for j in np.flatnonzero(par == i)]


class MultiResolutionReeb:
    """Multiresolution Reeb graph of a closed triangle mesh and a function mu in [0, 1].

    Parameters
    ----------
    mesh : trimesh.Trimesh
    mu : (N,) array
        Normalised integral geodesic function.
    resolution : int
        Finest resolution R (2**R intervals).
    prune_area : float
        Tip branches with less than this share of the surface area are merged into their branch
        point.
    prune_mu : float
        Tip branches spanning less than this range of mu (a bump, not a limb: mu grows about as
        fast as the geodesic distance along a limb) are merged too. Both 0 disables pruning.
    prune_minima : bool
        Merge branches that descend from their branch point to a minimum of mu (patches around
        the middle of the torso), whatever their size.
    max_regions : int, optional
        Size guard (:mod:`core.capture.limits`): more regions at the finest level stop the
        build with an InputError naming ``source``, before the pruning.
    source : str
        Named in that message.
    """

    def __init__(self, mesh: trimesh.Trimesh, mu: np.ndarray, resolution: int = 5,
                 prune_area: float = 0.002, prune_mu: float = 0.08, prune_minima: bool = True,
                 max_regions: int | None = None, source: str = "mesh"):
        self.mesh = mesh
        self.R = int(resolution)
        n_fine = 2 ** self.R
        mu = np.clip(np.asarray(mu, dtype=float), 0.0, 1.0)
        # Keep vertices off the interval borders so every border crossing is a proper one.
        on = (np.abs(mu * n_fine - np.round(mu * n_fine)) < 1e-9) & (mu > 0) & (mu < 1)
        mu = np.where(on, mu + 1e-8, mu)
        self.mu = mu
        self.prune_area = float(prune_area)
        self.prune_mu = float(prune_mu)
        self.prune_minima = bool(prune_minima)
        faces = np.asarray(mesh.faces)
        self.faces = faces
        self.vertices = np.asarray(mesh.vertices, dtype=float)
        self.face_area = np.asarray(mesh.area_faces, dtype=float)
        self.total_area = float(self.face_area.sum())
        self.face_centroid = self.vertices[faces].mean(axis=1)
        self.fmu = mu[faces]
        self.fmin = self.fmu.min(axis=1)
        self.fmax = self.fmu.max(axis=1)
        self.fmu_sorted = np.sort(self.fmu, axis=1)
        self.adj = np.asarray(mesh.face_adjacency)
        adj_edges = np.asarray(mesh.face_adjacency_edges)
        emu = mu[adj_edges]
        self.adj_min, self.adj_max = emu.min(axis=1), emu.max(axis=1)
        self._crossings()
        self.levels = []
        for r in range(self.R + 1):
            lvl = self._level(r)
            if r > 0:
                lvl.parent = self._parents(lvl, self.levels[r - 1])
            self.levels.append(lvl)
        # The pruning's cost grows faster than quadratically with the regions: guard it.
        check_graph(self.levels[-1].n_regions, self.R, max_regions, source)
        if self.prune_area > 0 or self.prune_mu > 0 or self.prune_minima:
            for lvl in self.levels:
                self._prune(lvl)
            for r in range(1, self.R + 1):
                self.levels[r].parent = self._parents(self.levels[r], self.levels[r - 1])

    # ------------------------------------------------------------------ boundary loops
    def _crossings(self):
        """Iso-lines of mu at every finest border j / 2**R, as connected loops of edge crossings."""
        n = 2 ** self.R
        edges = np.asarray(self.mesh.edges_unique)
        emu = self.mu[edges]
        lo, hi = emu.min(axis=1), emu.max(axis=1)
        jlo = np.floor(lo * n).astype(np.int64) + 1
        jhi = np.ceil(hi * n).astype(np.int64) - 1
        count = np.maximum(jhi - jlo + 1, 0)
        cross_edge, cross_j = _expand(jlo, count)
        start = np.cumsum(count) - count
        c = cross_j / n
        u, v = edges[cross_edge, 0], edges[cross_edge, 1]
        t = (c - self.mu[u]) / (self.mu[v] - self.mu[u])
        self.cross_point = self.vertices[u] + t[:, None] * (self.vertices[v] - self.vertices[u])
        self.cross_j = cross_j
        # Faces straddling border j: their two crossing edges are one segment of the iso-line.
        fj_lo = np.floor(self.fmin * n).astype(np.int64) + 1
        fj_hi = np.ceil(self.fmax * n).astype(np.int64) - 1
        fcount = np.maximum(fj_hi - fj_lo + 1, 0)
        seg_face, seg_j = _expand(fj_lo, fcount)
        fe = np.asarray(self.mesh.faces_unique_edges)[seg_face]  # (S, 3) unique-edge indices
        cj = seg_j / n
        crosses = (lo[fe] < cj[:, None]) & (hi[fe] > cj[:, None])
        # Exactly two edges cross (no vertex lies on a border); pick them in order.
        order = np.argsort(~crosses, axis=1, kind="stable")[:, :2]
        ea = fe[np.arange(len(fe)), order[:, 0]]
        eb = fe[np.arange(len(fe)), order[:, 1]]
        ok = crosses.sum(axis=1) == 2
        ia = start[ea] + (seg_j - jlo[ea])
        ib = start[eb] + (seg_j - jlo[eb])
        ia, ib = ia[ok], ib[ok]
        self.seg_face, self.seg_j = seg_face[ok], seg_j[ok]
        self.seg_cross = ia
        m = len(cross_j)
        if m:
            g = coo_matrix((np.ones(len(ia)), (ia, ib)), shape=(m, m))
            n_loops, loop_of_cross = connected_components(g, directed=False)
        else:
            n_loops, loop_of_cross = 0, np.zeros(0, dtype=np.int64)
        self.n_loops = n_loops
        self.loop_of_cross = loop_of_cross
        self.loop_j = np.zeros(n_loops, dtype=np.int64)
        self.loop_j[loop_of_cross] = cross_j
        cnt = np.bincount(loop_of_cross, minlength=n_loops).astype(float)
        self.loop_centroid = np.stack([np.bincount(loop_of_cross, weights=self.cross_point[:, d],
                                                   minlength=n_loops) for d in range(3)], 1)
        self.loop_centroid /= np.maximum(cnt, 1)[:, None]
        # A face of each loop (to find the regions on both sides at any level).
        self.loop_face = np.full(n_loops, -1, dtype=np.int64)
        self.loop_face[loop_of_cross[self.seg_cross]] = self.seg_face

    # ------------------------------------------------------------------ regions
    def _level(self, r: int) -> Level:
        n = 2 ** r
        kmin, kmax = _interval_range(self.fmin, self.fmax, n)
        count = kmax - kmin + 1
        piece_face, piece_k = _expand(kmin, count)
        start = np.cumsum(count) - count
        # Links between pieces of one interval across shared triangle edges.
        f1, f2 = self.adj[:, 0], self.adj[:, 1]
        ekmin, ekmax = _interval_range(self.adj_min, self.adj_max, n)
        ecount = ekmax - ekmin + 1
        link, k = _expand(ekmin, ecount)
        a, b = f1[link], f2[link]
        ok = (k >= kmin[a]) & (k <= kmax[a]) & (k >= kmin[b]) & (k <= kmax[b])
        pa = start[a[ok]] + k[ok] - kmin[a[ok]]
        pb = start[b[ok]] + k[ok] - kmin[b[ok]]
        m = len(piece_face)
        g = coo_matrix((np.ones(len(pa)), (pa, pb)), shape=(m, m))
        n_regions, piece_region = connected_components(g, directed=False)
        # Exact piece areas: area of the triangle where mu lies in [k/n, (k+1)/n].
        # A triangle in one interval is one whole piece; the others' pieces are cut exactly.
        frac = np.ones(len(piece_face))
        multi = np.flatnonzero(count[piece_face] > 1)
        fm = self.fmu_sorted[piece_face[multi]]
        km = piece_k[multi]
        frac[multi] = (area_below(fm, (km + 1) / n, presorted=True)
                       - area_below(fm, km / n, presorted=True))
        parea = frac * self.face_area[piece_face]
        area = np.bincount(piece_region, weights=parea, minlength=n_regions)
        cen = np.stack([np.bincount(piece_region, weights=parea * self.face_centroid[piece_face, d],
                                    minlength=n_regions) for d in range(3)], 1)
        cen /= np.maximum(area, 1e-300)[:, None]
        interval = np.zeros(n_regions, dtype=np.int64)
        interval[piece_region] = piece_k
        pmin = np.maximum(self.fmin[piece_face], piece_k / n)
        pmax = np.minimum(self.fmax[piece_face], (piece_k + 1) / n)
        mu_lo = np.full(n_regions, np.inf)
        mu_hi = np.full(n_regions, -np.inf)
        np.minimum.at(mu_lo, piece_region, pmin)
        np.maximum.at(mu_hi, piece_region, pmax)
        # Region of every vertex: the piece of an incident face in the vertex's interval.
        kv = np.clip(np.floor(self.mu * n), 0, n - 1).astype(np.int64)
        fidx = np.repeat(np.arange(len(self.faces)), 3)
        vert = self.faces.ravel()
        kk = kv[vert]
        valid = (kk >= kmin[fidx]) & (kk <= kmax[fidx])
        vreg = np.full(len(self.vertices), -1, dtype=np.int64)
        vreg[vert[valid]] = piece_region[start[fidx[valid]] + kk[valid] - kmin[fidx[valid]]]
        lvl = Level(r=r, piece_face=piece_face, piece_k=piece_k, piece_region=piece_region,
                    n_regions=n_regions, interval=interval, area=area / self.total_area,
                    mu=np.stack([mu_lo, mu_hi], 1), centroid=cen,
                    parent=np.full(n_regions, -1, dtype=np.int64), vertex_region=vreg)
        lvl._start, lvl._kmin, lvl._kmax = start, kmin, kmax
        self._level_loops(lvl)
        return lvl

    def _region_of(self, lvl: Level, face, k):
        """Region of the piece (face, interval k) at a level (-1 where the face misses k)."""
        face = np.asarray(face)
        k = np.asarray(k)
        ok = (k >= lvl._kmin[face]) & (k <= lvl._kmax[face])
        idx = lvl._start[face] + np.clip(k - lvl._kmin[face], 0, None)
        idx = np.clip(idx, 0, len(lvl.piece_region) - 1)
        return np.where(ok, lvl.piece_region[idx], -1)

    def _level_loops(self, lvl: Level):
        step = 2 ** (self.R - lvl.r)
        sel = np.flatnonzero(self.loop_j % step == 0)
        f = self.loop_face[sel]
        jr = self.loop_j[sel] // step
        below = self._region_of(lvl, f, jr - 1)
        above = self._region_of(lvl, f, jr)
        ok = (below >= 0) & (above >= 0) & (below != above)
        lvl.loop_below, lvl.loop_above = below[ok], above[ok]
        lvl.loop_centroid = self.loop_centroid[sel[ok]]
        lvl._loop_ids = sel[ok]
        lvl.edges = {}
        for a, b in zip(np.minimum(below[ok], above[ok]), np.maximum(below[ok], above[ok])):
            key = (int(a), int(b))
            lvl.edges[key] = lvl.edges.get(key, 0) + 1

    def _parents(self, lvl: Level, coarse: Level) -> np.ndarray:
        """Coarser region containing each region (through any of its pieces)."""
        parent = np.full(lvl.n_regions, -1, dtype=np.int64)
        pr = self._region_of(coarse, lvl.piece_face, lvl.piece_k // 2)
        parent[lvl.piece_region] = pr
        return parent

    # ------------------------------------------------------------------ pruning
    def _prune(self, lvl: Level):
        """Merge small tip branches into their branch point, the smallest (by mu span) first, so
        of two small branches at one junction (heel and toes) the larger one stays."""
        # Plain adjacency dicts (node -> {neighbour: loops}): the same walk as on the level's
        # networkx graph, without its per-call overhead (this loop runs once per merge).
        adj = {i: {} for i in range(lvl.n_regions)}
        for (a, b), m in lvl.edges.items():
            adj[a][b] = m
            adj[b][a] = m
        mu_lo, mu_hi, region_area = lvl.mu[:, 0], lvl.mu[:, 1], lvl.area
        mapping = np.arange(lvl.n_regions)

        def walk(leaf):
            """The leaf's branch point and, when its branch may be pruned, ((span, area,
            leaf), chain): the order of the merges (smallest span, then area, then leaf)."""
            chain = [leaf]
            prev, cur = leaf, next(iter(adj[leaf]))
            while len(adj[cur]) == 2 and sum(adj[cur].values()) == 2:
                chain.append(cur)
                prev, cur = cur, next(n for n in adj[cur] if n != prev)
            if len(adj[cur]) < 3 or adj[chain[-1]][cur] != 1:
                return cur, None  # a path (nothing to prune) or part of a loop
            span = float(mu_hi[chain].max() - mu_lo[chain].min())
            area = float(region_area[chain].sum())
            # A branch that descends from its branch point ends at a minimum of mu (the
            # middle of the body), not at a tip: it is never an end of the structure.
            descending = self.prune_minima and mu_lo[leaf] < mu_lo[cur]
            if area >= self.prune_area and span >= self.prune_mu and not descending:
                return cur, None
            if descending:
                span = -1.0
            return cur, ((span, area, leaf), chain)

        # A merge changes only its branch point's neighbours (which had three or more, so no
        # other branch passed through it): only the branches ending there are walked again.
        # No leaf appears (the branch point keeps two neighbours or more).
        state = {leaf: walk(leaf) for leaf in sorted(n for n, nb in adj.items() if len(nb) == 1)}
        while True:
            cands = [v[1] for v in state.values() if v[1] is not None]
            if not cands:
                break
            (_, _, leaf), chain = min(cands, key=lambda c: c[0])
            cur = state.pop(leaf)[0]
            for c in chain:
                mapping[mapping == c] = cur
                for nb in adj.pop(c):
                    if nb in adj:
                        del adj[nb][c]
            for other in [o for o, v in state.items() if v[0] == cur]:
                state[other] = walk(other)
        if np.all(mapping == np.arange(lvl.n_regions)):
            return
        self._relabel(lvl, mapping)

    def _relabel(self, lvl: Level, mapping: np.ndarray):
        """Merge regions by ``mapping`` (old -> kept old label) and renumber them compactly."""
        keep, new = np.unique(mapping, return_inverse=True)
        m = new  # old label -> new label
        old_area = lvl.area
        lvl.piece_region = m[lvl.piece_region]
        lvl.vertex_region = np.where(lvl.vertex_region >= 0, m[np.maximum(lvl.vertex_region, 0)], -1)
        n = len(keep)
        area = np.bincount(m, weights=old_area, minlength=n)
        cen = np.stack([np.bincount(m, weights=old_area * lvl.centroid[:, d], minlength=n)
                        for d in range(3)], 1) / np.maximum(area, 1e-300)[:, None]
        mu_lo = np.full(n, np.inf)
        mu_hi = np.full(n, -np.inf)
        np.minimum.at(mu_lo, m, lvl.mu[:, 0])
        np.maximum.at(mu_hi, m, lvl.mu[:, 1])
        lvl.interval = lvl.interval[keep]
        lvl.area, lvl.centroid, lvl.mu = area, cen, np.stack([mu_lo, mu_hi], 1)
        lvl.n_regions = n
        lvl.parent = np.full(n, -1, dtype=np.int64)
        below, above = m[lvl.loop_below], m[lvl.loop_above]
        ok = below != above
        lvl.loop_below, lvl.loop_above = below[ok], above[ok]
        lvl.loop_centroid = lvl.loop_centroid[ok]
        lvl._loop_ids = lvl._loop_ids[ok]
        lvl.edges = {}
        for a, b in zip(np.minimum(lvl.loop_below, lvl.loop_above),
                        np.maximum(lvl.loop_below, lvl.loop_above)):
            key = (int(a), int(b))
            lvl.edges[key] = lvl.edges.get(key, 0) + 1

    # ------------------------------------------------------------------ summaries
    def region_loops(self, lvl: Level):
        """For each region, the indices (into the level's loop arrays) of its boundary loops."""
        out = [[] for _ in range(lvl.n_regions)]
        for i, (a, b) in enumerate(zip(lvl.loop_below, lvl.loop_above)):
            out[a].append(i)
            out[b].append(i)
        return out

    def region_radius(self, lvl: Level, pos: np.ndarray) -> np.ndarray:
        """Mean distance to ``pos`` of each region's vertices and boundary-loop points."""
        n = lvl.n_regions
        vr = lvl.vertex_region
        ok = vr >= 0
        d = np.linalg.norm(self.vertices[ok] - pos[vr[ok]], axis=1)
        s = np.bincount(vr[ok], weights=d, minlength=n)
        c = np.bincount(vr[ok], minlength=n).astype(float)
        # Crossing points of each boundary loop, counted for both regions it separates.
        loop_ids = lvl._loop_ids
        lookup = np.full(self.n_loops, -1, dtype=np.int64)
        lookup[loop_ids] = np.arange(len(loop_ids))
        li = lookup[self.loop_of_cross]
        okc = li >= 0
        pts = self.cross_point[okc]
        for side in (lvl.loop_below, lvl.loop_above):
            reg = side[li[okc]]
            dd = np.linalg.norm(pts - pos[reg], axis=1)
            s += np.bincount(reg, weights=dd, minlength=n)
            c += np.bincount(reg, minlength=n)
        return s / np.maximum(c, 1)

    def summary(self) -> MultiResolutionSummary:
        """Compact per-level arrays (see :class:`MultiResolutionSummary`)."""
        levels = []
        for lvl in self.levels:
            keys = sorted(lvl.edges)
            levels.append(dict(
                area=lvl.area.astype(np.float32), mu=lvl.mu.astype(np.float32),
                centroid=lvl.centroid.astype(np.float32),
                pos=None if lvl.pos is None else lvl.pos.astype(np.float32),
                radius=None if lvl.radius is None else lvl.radius.astype(np.float32),
                parent=lvl.parent.astype(np.int32),
                edges=np.array(keys, dtype=np.int32).reshape(-1, 2),
                loops=np.array([lvl.edges[k] for k in keys], dtype=np.int32)))
        return MultiResolutionSummary(levels)


def build_mrg(mesh: trimesh.Trimesh, mu: np.ndarray, resolution: int = 5,
              prune_area: float = 0.002, prune_mu: float = 0.08,
              prune_minima: bool = True, max_regions: int | None = None,
              source: str = "mesh") -> MultiResolutionReeb:
    """Build the multiresolution Reeb graph (see :class:`MultiResolutionReeb`); an InputError
    naming ``source`` when the finest level has more than ``max_regions`` regions."""
    return MultiResolutionReeb(mesh, mu, resolution=resolution, prune_area=prune_area,
                               prune_mu=prune_mu, prune_minima=prune_minima,
                               max_regions=max_regions, source=source)

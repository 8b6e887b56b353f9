"""The per-frame and deformation speed-ups give the same numbers as the plain computations they
replace (issue 14: accuracy must not move): each is checked against a straightforward reference,
to the bit."""

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix, triu
from scipy.sparse.csgraph import dijkstra

from core.kinematics import deform
from core.shape import perg
from core.shape.reeb import MultiResolutionReeb


@pytest.fixture(scope="module")
def capsule_occ():
    mesh = trimesh.creation.capsule(height=0.6, radius=0.08)
    return perg.occupancy_from_mesh(mesh, 0.01)


def _segment_distance(p, a, b):
    t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1)


@pytest.fixture(scope="module")
def body_occ():
    """Two capsules meeting at a right angle (an arm bent at the elbow), voxelised: a bend
    the inside routing has to go round."""
    pitch = 0.012
    origin = np.array([-0.12, -0.12, -0.4])
    shape = (60, 20, 70)
    p = origin + np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1) * pitch
    upper = _segment_distance(p, np.array([0.0, 0, -0.25]), np.array([0.0, 0, 0.3])) < 0.07
    lower = _segment_distance(p, np.array([0.0, 0, 0.3]), np.array([0.5, 0, 0.3])) < 0.06
    return perg.Occupancy(origin, pitch, upper | lower)


def _reference_field(occ):
    """The field as one distance transform gives it (the code before the speed-up)."""
    g = np.pad(occ.grid, 1)
    layer = g & ~ndimage.binary_erosion(g)
    d = ndimage.distance_transform_edt(~layer)[1:-1, 1:-1, 1:-1]
    sdf = np.where(occ.grid, -(d + 0.5), d - 0.5) * occ.pitch
    return np.ascontiguousarray(sdf, dtype=np.float16)


def test_distance_field_is_the_transforms_to_the_bit(body_occ):
    ref = _reference_field(body_occ)
    body_occ.release()
    body_occ._sdf = body_occ._edtz = None
    field = body_occ.distance_field()
    assert field.dtype == np.float16 and field.tobytes() == ref.tobytes()
    body_occ.release()  # rebuilt from the compressed copy
    assert body_occ.distance_field().tobytes() == ref.tobytes()
    assert (ref < 0).any() and (ref > 0).any()


def _reference_signed_distance(occ, points):
    idx = (np.asarray(points, float).reshape(-1, 3) - occ.origin) / occ.pitch
    sdf = occ.distance_field()
    shape = np.array(occ.shape) - 1
    clipped = np.clip(idx, 0, shape)
    i0 = np.minimum(np.floor(clipped).astype(np.int64), np.maximum(shape - 1, 0))
    f = clipped - i0
    d = np.zeros(len(idx))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        ix = np.minimum(i0[:, 0] + dx, shape[0])
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            iy = np.minimum(i0[:, 1] + dy, shape[1])
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                iz = np.minimum(i0[:, 2] + dz, shape[2])
                d += wx * wy * wz * sdf[ix, iy, iz]
    return d + np.linalg.norm(idx - clipped, axis=1) * occ.pitch


def test_signed_distance_is_the_trilinear_loops_to_the_bit(body_occ):
    rng = np.random.default_rng(3)
    lo = body_occ.origin - 0.05
    hi = body_occ.origin + np.array(body_occ.shape) * body_occ.pitch + 0.05
    pts = rng.uniform(lo, hi, (3000, 3))
    got = body_occ.signed_distance(pts)
    want = _reference_signed_distance(body_occ, pts)
    assert np.array_equal(got, want)
    assert (got < 0).any() and (got > 0).any()
    # The gradient's six probes in one call: the same as one call per probe.
    p = pts[:20]
    h = body_occ.pitch
    g = np.stack([body_occ.signed_distance(p + h * e) - body_occ.signed_distance(p - h * e)
                  for e in np.eye(3)], 1)
    g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    assert np.array_equal(body_occ.gradient(p), g)


def _deep_graph(occ):
    sdf = occ.distance_field().astype(np.float32)
    deep = sdf < -0.25 * occ.pitch
    return perg._voxel_graph(occ, deep, sdf)


def test_voxel_graph_directed_search_is_the_undirected_one(body_occ):
    cells, ids, graph = _deep_graph(body_occ)
    # Both directions of every step, with one weight.
    assert (graph != graph.T).nnz == 0
    # The same search as scipy's undirected one on the graph stored once (lower -> higher id).
    once = triu(graph, k=1).tocsr()
    once.sort_indices()
    for sa in np.random.default_rng(0).choice(len(cells), 4, replace=False):
        d1, p1 = dijkstra(once, directed=False, indices=sa, return_predecessors=True)
        d2, p2 = dijkstra(graph, directed=True, indices=sa, return_predecessors=True)
        assert np.array_equal(d1, d2) and np.array_equal(p1, p2)


def _full_path(graph, sa, sb):
    _, pred = dijkstra(graph, directed=True, indices=sa, return_predecessors=True)
    if pred[sb] < 0 and sa != sb:
        return None
    return perg._pred_path(pred, sa, sb)


def test_bounded_tree_path_is_the_full_searchs(body_occ, monkeypatch):
    cells, ids, graph = _deep_graph(body_occ)
    kept = []
    real = perg._unique_predecessors
    monkeypatch.setattr(perg, "_unique_predecessors", lambda *a: kept.append(real(*a)) or kept[-1])
    deepest = -2.0 * float(body_occ.distance_field().min())
    rng = np.random.default_rng(5)
    for sa, sb in rng.choice(len(cells), (12, 2)):
        # As _inside_path bounds it: straight length over the deepest step.
        lower = float(np.linalg.norm(cells[sa] - cells[sb])) * body_occ.pitch / deepest
        assert perg._tree_path(graph, int(sa), int(sb), lower) == _full_path(graph, sa, sb)
    assert any(kept)  # bounded searches were kept (not only full ones)


def test_tree_path_with_ties_falls_back_to_the_full_search(monkeypatch):
    # A unit grid: many paths of one length, so equal-distance predecessors everywhere.
    n = 12
    idx = np.arange(n * n).reshape(n, n)
    a = np.r_[idx[:, :-1].ravel(), idx[:-1, :].ravel()]
    b = np.r_[idx[:, 1:].ravel(), idx[1:, :].ravel()]
    g = coo_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])), shape=(n * n,) * 2).tocsr()
    calls = []
    real = perg._unique_predecessors

    def spy(*args):
        calls.append(real(*args))
        return calls[-1]

    monkeypatch.setattr(perg, "_unique_predecessors", spy)
    sa, sb = int(idx[1, 1]), int(idx[9, 10])
    assert perg._tree_path(g, sa, sb, 1.0) == _full_path(g, sa, sb)
    assert calls == [False]  # the tie was seen, and the full search decided
    # An unreachable vertex: None, as the full search says.
    g2 = coo_matrix((np.ones(2), ([0, 1], [1, 0])), shape=(3, 3)).tocsr()
    assert perg._tree_path(g2, 0, 2, 0.5) is None


def test_inside_path_routes_round_the_bend(body_occ):
    a = np.array([0.0, 0.0, -0.2])
    b = np.array([0.45, 0.0, 0.3])
    margin = 0.25 * body_occ.pitch
    assert not perg.segment_inside(body_occ, a, b)  # the straight segment leaves the body
    cache = {}
    pts = perg._inside_path(body_occ, a, b, margin, cache)
    assert "graph" in cache  # both ends deep: the frame's graph served
    assert pts is not None and len(pts) >= 3 and np.allclose(pts[[0, -1]], [a, b])
    # The waypoints are deep voxels, and the path goes round the elbow (near its corner).
    assert (body_occ.signed_distance(pts[1:-1]) < -margin).all()
    corner = np.array([0.0, 0.0, 0.3])
    assert np.linalg.norm(pts[1:-1] - corner, axis=1).min() < 0.1


def _reference_prune(self, lvl):
    """The pruning loop as first written: every leaf walked again after each merge."""
    adj = {i: {} for i in range(lvl.n_regions)}
    for (a, b), m in lvl.edges.items():
        adj[a][b] = m
        adj[b][a] = m
    mu_lo, mu_hi, region_area = lvl.mu[:, 0], lvl.mu[:, 1], lvl.area
    mapping = np.arange(lvl.n_regions)
    while True:
        best = None
        for leaf in sorted(n for n, nb in adj.items() if len(nb) == 1):
            chain = [leaf]
            prev, cur = leaf, next(iter(adj[leaf]))
            while len(adj[cur]) == 2 and sum(adj[cur].values()) == 2:
                chain.append(cur)
                prev, cur = cur, next(n for n in adj[cur] if n != prev)
            if len(adj[cur]) < 3 or adj[chain[-1]][cur] != 1:
                continue
            span = float(mu_hi[chain].max() - mu_lo[chain].min())
            area = float(region_area[chain].sum())
            descending = self.prune_minima and mu_lo[leaf] < mu_lo[cur]
            if area >= self.prune_area and span >= self.prune_mu and not descending:
                continue
            if descending:
                span = -1.0
            if best is None or (span, area) < best[0]:
                best = ((span, area), chain, cur)
        if best is None:
            break
        _, chain, cur = best
        for c in chain:
            mapping[mapping == c] = cur
            for nb in adj.pop(c):
                if nb in adj:
                    del adj[nb][c]
    return mapping


def _random_level(rng, n):
    """A random tree of regions (with a few loops and double edges) and its attributes."""
    edges = {}
    for v in range(1, n):
        u = int(rng.integers(0, v))
        edges[(u, v)] = 1
    for _ in range(n // 10):
        u, v = sorted(rng.choice(n, 2, replace=False))
        edges[(int(u), int(v))] = int(rng.integers(1, 3))
    lo = rng.uniform(0, 1, n)
    # Coarse values make equal spans and areas (ties) likely.
    mu = np.stack([np.round(lo, 1), np.round(lo, 1) + rng.choice([0.0, 0.05, 0.1], n)], 1)
    area = rng.choice([0.0005, 0.001, 0.003], n)
    return SimpleNamespace(n_regions=n, edges=edges, mu=mu, area=area)


@pytest.mark.parametrize("minima", [True, False])
def test_incremental_pruning_merges_as_the_full_rescan(minima):
    rng = np.random.default_rng(11)
    merged = 0
    for trial in range(40):
        lvl = _random_level(rng, int(rng.integers(5, 60)))
        got = {}
        fake = SimpleNamespace(prune_area=0.002, prune_mu=0.08, prune_minima=minima,
                               _relabel=lambda _lvl, mapping: got.setdefault("m", mapping))
        MultiResolutionReeb._prune(fake, lvl)
        want = _reference_prune(fake, lvl)
        assert np.array_equal(got.get("m", np.arange(lvl.n_regions)), want), trial
        merged += int((want != np.arange(lvl.n_regions)).sum())
    assert merged > 0  # merges happened


def test_external_force_spread_by_columns_is_the_plain_spread():
    rng = np.random.default_rng(2)
    model = rng.normal(size=(40, 3))
    cols = rng.integers(0, 40, 150)
    drifts = rng.normal(size=(150, 3))
    d = deform._distances(model, model)
    diff = model[:, None, :] - model[None, :, :]
    sq = diff * diff
    assert np.array_equal(d, np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2]))
    for sigma in (0.05, 0.5, 5.0):
        got = deform._spread_columns(d, cols, drifts, sigma)
        want = deform._spread(model, model[cols], drifts, sigma, d[:, cols])
        assert np.array_equal(got, want)

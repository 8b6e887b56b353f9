"""Multiresolution Reeb graph: exact regions, parents, attributes, pruning."""

import networkx as nx
import numpy as np
import pytest
import trimesh

from core.shape import geodesic
from core.shape import reeb
from core.synthetic import captures as synthetic
from core.synthetic.body import Body


def test_area_below_linear_triangle():
    v = np.array([[0.0, 0.5, 1.0], [0.0, 0.0, 1.0], [2.0, 2.0, 2.0]])
    assert reeb.area_below(v, 0.5)[0] == pytest.approx(0.5)
    assert reeb.area_below(v, 0.25)[0] == pytest.approx(0.25 ** 2 / 0.5)
    assert reeb.area_below(v, 0.5)[1] == pytest.approx(1 - 0.5 ** 2)
    assert reeb.area_below(v, 1.0)[2] == 0.0 and reeb.area_below(v, 3.0)[2] == 1.0
    # Monte Carlo check on a random triangle.
    rng = np.random.default_rng(0)
    vals = rng.random(3)
    w = rng.dirichlet([1, 1, 1], 200000)
    assert reeb.area_below(vals[None], 0.4)[0] == pytest.approx(np.mean(w @ vals < 0.4), abs=0.01)


@pytest.fixture(scope="module")
def body_mrg():
    motion = synthetic.walk(frames=8)
    mesh = Body(motion.height, voxel=motion.height / 90).mesh(motion.positions[2])
    mu = geodesic.integral_geodesic(mesh)
    return mesh, mu, reeb.build_mrg(mesh, mu, resolution=5)


def test_levels_partition_the_surface(body_mrg):
    mesh, mu, mrg = body_mrg
    assert len(mrg.levels) == 6
    for lvl in mrg.levels:
        assert lvl.area.sum() == pytest.approx(1.0, abs=1e-9)
        # No empty regions and no one-vertex islands: every region has real surface area.
        assert lvl.area.min() > 1e-6
        assert np.all(lvl.vertex_region >= 0)
        assert set(np.unique(lvl.piece_region)) == set(range(lvl.n_regions))


def test_regions_nest_in_their_parents(body_mrg):
    mesh, mu, mrg = body_mrg
    for r in range(1, len(mrg.levels)):
        fine, coarse = mrg.levels[r], mrg.levels[r - 1]
        assert np.all(fine.parent >= 0)
        # Every vertex's region at r lies in the vertex's region at r - 1.
        assert np.array_equal(fine.parent[fine.vertex_region], coarse.vertex_region)
        # Children's areas add up to the parent's.
        sums = np.bincount(fine.parent, weights=fine.area, minlength=coarse.n_regions)
        assert np.allclose(sums, coarse.area, atol=1e-9)


def test_region_mu_ranges_and_edges(body_mrg):
    mesh, mu, _ = body_mrg
    mrg = reeb.build_mrg(mesh, mu, resolution=5, prune_area=0, prune_mu=0, prune_minima=False)
    for lvl in mrg.levels:
        n = 2 ** lvl.r
        k = lvl.interval
        assert np.all(lvl.mu[:, 0] >= k / n - 1e-6)
        assert np.all(lvl.mu[:, 1] <= (k + 1) / n + 1e-6)
        for (a, b) in lvl.edges:
            assert abs(lvl.interval[a] - lvl.interval[b]) == 1


def test_body_graph_has_five_ends(body_mrg):
    mesh, mu, mrg = body_mrg
    for r in (3, 4, 5):
        g = mrg.levels[r].graph()
        assert nx.is_tree(g)
        assert sum(1 for _, d in g.degree() if d == 1) == 5
    # Every end is a tip (a maximum of mu), none a patch around the minimum.
    lvl = mrg.levels[5]
    g = lvl.graph()
    for n in (n for n, d in g.degree() if d == 1):
        assert lvl.mu[n, 1] > 0.3


def test_tube_is_a_path():
    from test_geodesic import tube
    mesh = tube(0.02)
    mu = geodesic.integral_geodesic(mesh)
    mrg = reeb.build_mrg(mesh, mu, resolution=4)
    for lvl in mrg.levels[1:]:
        g = lvl.graph()
        assert nx.is_tree(g)
        assert max(d for _, d in g.degree()) <= 2
        assert sum(1 for _, d in g.degree() if d == 1) == 2


def test_prunes_small_bump():
    tube = trimesh.creation.capsule(height=1.0, radius=0.1, count=[32, 32])
    bump = trimesh.creation.icosphere(3, radius=0.04).apply_translation([0.1, 0, 0.25])
    mesh = trimesh.boolean.union([tube, bump], engine="manifold") \
        if "manifold" in trimesh.boolean.engines_available else None
    if mesh is None:
        from core.capture.surface import mesh_from_field
        pitch = 0.01
        ax = [np.arange(-0.2, 0.2, pitch), np.arange(-0.2, 0.2, pitch), np.arange(-0.7, 0.7, pitch)]
        p = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
        d1 = np.linalg.norm(p - np.c_[0 * p[:, 0], 0 * p[:, 0], np.clip(p[:, 2], -0.5, 0.5)], axis=1) - 0.1
        d2 = np.linalg.norm(p - [0.1, 0, 0.25], axis=1) - 0.04
        mesh = mesh_from_field(np.minimum(d1, d2).reshape([len(a) for a in ax]), [a[0] for a in ax], pitch)
    mu = geodesic.integral_geodesic(mesh)
    raw = reeb.build_mrg(mesh, mu, resolution=5, prune_area=0, prune_mu=0, prune_minima=False)
    pruned = reeb.build_mrg(mesh, mu, resolution=5)
    ends = lambda g: sum(1 for _, d in g.degree() if d == 1)
    assert max(ends(l.graph()) for l in raw.levels) >= 3
    assert all(ends(l.graph()) <= 2 for l in pruned.levels[1:])


def test_summary_attributes(body_mrg):
    mesh, mu, mrg = body_mrg
    s = mrg.summary()
    assert s.resolution == 5
    graphs = s.graphs                      # built once: the property rebuilds every level
    for r, g in enumerate(graphs):
        for key, d in g.nodes(data=True):
            assert key[0] == r and d["level"] == r
            assert 0 < d["area"] <= 1 + 1e-9 and d["mu"][0] <= d["mu"][1]
            assert (d["parent"] is None) == (r == 0)
            if r:
                assert d["parent"] in graphs[r - 1]
    kids = s.children((0, 0))
    assert sum(graphs[1].nodes[k]["area"] for k in kids) == pytest.approx(1.0)

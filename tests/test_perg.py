"""pERG: occupancy, node placement inside the body, refinement (sec. 2.1, Fig. 1)."""

import pickle

import networkx as nx
import numpy as np
import pytest
import trimesh

from core.shape import geodesic
from core.shape import perg
from core.shape import reeb
from core.synthetic import captures as synthetic
from core.synthetic.body import Body


def test_occupancy_of_sphere():
    mesh = trimesh.creation.icosphere(4, radius=0.5)
    occ = perg.occupancy_from_mesh(mesh, 0.02)
    vol = occ.grid.sum() * occ.pitch ** 3
    assert vol == pytest.approx(mesh.volume, rel=0.03)
    inside = occ.contains([[0, 0, 0], [0.3, 0.1, 0.1], [0.6, 0, 0], [5, 5, 5]])
    assert inside.tolist() == [True, True, False, False]
    sd = occ.signed_distance([[0, 0, 0], [0.45, 0, 0], [0.7, 0, 0], [3, 0, 0]])
    assert sd[0] == pytest.approx(-0.5, abs=0.03)
    assert sd[1] == pytest.approx(-0.05, abs=0.02)
    assert sd[2] == pytest.approx(0.2, abs=0.03)
    assert sd[3] > 2.0
    g = occ.gradient([[0.3, 0, 0]])[0]
    assert g[0] > 0.95


def test_occupancy_pickles_packed():
    mesh = trimesh.creation.box(extents=[0.4, 0.3, 0.2])
    occ = perg.occupancy_from_mesh(mesh, 0.01)
    assert len(pickle.dumps(occ)) < occ.grid.size / 4  # bit-packed, no distance field yet
    pts = np.random.default_rng(0).uniform(-0.3, 0.3, (200, 3))
    sd = occ.signed_distance(pts)
    data = pickle.dumps(occ)
    # with its distance field compressed: well under the float16 field's own size
    assert len(data) < occ.distance_field().nbytes / 2
    back = pickle.loads(data)
    assert np.array_equal(back.grid, occ.grid) and back.pitch == occ.pitch
    assert np.allclose(back.origin, occ.origin)
    # the field comes back from its compressed copy, the same to the bit
    assert np.array_equal(back.signed_distance(pts), sd)
    occ.release()
    assert occ._sdf is None and occ._grid is None
    assert np.array_equal(occ.signed_distance(pts), sd)


def test_segments_inside_exact_matches_segment_inside():
    mesh = trimesh.creation.icosphere(3, radius=0.5)
    occ = perg.occupancy_from_mesh(mesh, 0.02)
    rng = np.random.default_rng(1)
    a = np.array([0.1, -0.05, 0.0])
    ends = rng.uniform(-0.6, 0.6, (300, 3))
    for tol in (0.0, -0.01):
        got = perg._segments_inside_exact(occ, a, ends, tol=tol)
        want = [perg.segment_inside(occ, a, b, tol=tol) for b in ends]
        assert got.tolist() == want
        assert 0 < got.sum() < len(ends)  # both outcomes are exercised


def test_inside_path_cache_gives_the_same_path():
    occ = perg.occupancy_from_mesh(trimesh.creation.capsule(height=0.6, radius=0.08), 0.01)
    a, b = np.array([0.0, 0.0, -0.25]), np.array([0.03, 0.0, 0.25])
    cache = {}
    first = perg._inside_path(occ, a, b, 0.0025, cache)
    again = perg._inside_path(occ, a, b, 0.0025, cache)
    plain = perg._inside_path(occ, a, b, 0.0025)
    assert "graph" in cache  # both ends deep: the cached graph served
    assert len(plain) >= 2 and np.allclose(plain[[0, -1]], [a, b])
    assert np.array_equal(first, plain) and np.array_equal(again, plain)


def _frame(motion, f, voxel=None):
    body = Body(motion.height, voxel=voxel)
    pose = motion.positions[f]
    mesh = body.mesh(pose)
    mu = geodesic.integral_geodesic(mesh)
    mrg = reeb.build_mrg(mesh, mu, resolution=5)
    occ = perg.occupancy_from_mesh(mesh, float(np.max(mesh.extents)) / 128)
    g, labels, nodes = perg.build_perg(mrg, occ)
    return body, pose, mesh, g, labels, nodes


@pytest.fixture(scope="module")
def walk_frame():
    return _frame(synthetic.walk(frames=20), 7)


@pytest.fixture(scope="module")
def contact_frame():
    motion = synthetic.self_contact(frames=30)
    body = Body(motion.height)
    f = next(i for i in range(len(motion.positions)) if body.contact(motion.positions[i]))
    return _frame(motion, f)


@pytest.mark.parametrize("which", ["walk_frame", "contact_frame"])
def test_nodes_and_edges_inside_the_body(which, request):
    body, pose, mesh, g, _, _ = request.getfixturevalue(which)
    tol = 0.5 * body.voxel  # marching cubes of the sampled distance
    pos = np.array([g.nodes[n]["pos"] for n in g])
    assert np.all(body.sdf(pos, pose) < tol)
    for a, b in g.edges:
        t = np.linspace(0, 1, 25)[:, None]
        pts = g.nodes[a]["pos"] + t * (g.nodes[b]["pos"] - g.nodes[a]["pos"])
        assert np.all(body.sdf(pts, pose) < tol), (a, b)


def test_walk_frame_structure(walk_frame):
    body, pose, mesh, g, labels, nodes = walk_frame
    assert nx.is_tree(g)
    ends = [n for n, d in g.degree() if d == 1]
    assert len(ends) == 5
    H = body.height
    ext = body.extremities(pose)
    P = np.array([g.nodes[n]["pos"] for n in ends])
    for name, x in ext.items():
        assert np.linalg.norm(P - x, axis=1).min() < 0.05 * H, name
    # Limbs at the finest resolution: short, even steps along them.
    chain = [np.linalg.norm(g.nodes[a]["pos"] - g.nodes[b]["pos"])
             for a, b in g.edges if g.degree(a) == 2 and g.degree(b) == 2]
    assert 0.015 < np.median(chain) < 0.06
    for n, d in g.nodes(data=True):
        assert set(d) >= {"pos", "area", "mu", "level", "radius", "parent"}
        assert d["radius"] > 0 and d["mu"][0] <= d["mu"][1]
    assert sum(d["area"] for _, d in g.nodes(data=True)) == pytest.approx(1.0, abs=1e-6)


def test_labels_cover_vertices(walk_frame):
    body, pose, mesh, g, labels, nodes = walk_frame
    assert labels.shape == (len(mesh.vertices),) and labels.min() >= 0
    assert nodes == list(g.nodes)
    # A vertex's node is near it: within a few radii.
    pos = np.array([g.nodes[k]["pos"] for k in nodes])
    d = np.linalg.norm(mesh.vertices - pos[labels], axis=1)
    assert np.median(d) < 0.15


def test_contact_frame_has_loop(contact_frame):
    g = contact_frame[3]
    cycles = sum(d["loops"] for *_, d in g.edges(data=True)) - g.number_of_nodes() + 1
    assert cycles >= 1


def test_coarse_outside_nodes_are_refined():
    # A U-shaped tube: the coarse node of the bend lies outside, so it must be refined.
    from core.capture.surface import mesh_from_field
    pitch = 0.015
    ax = [np.arange(-0.45, 0.45, pitch), np.arange(-0.15, 0.15, pitch), np.arange(-0.2, 0.9, pitch)]
    p = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)

    def seg(a, b, r):
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(p - a - t[:, None] * (b - a), axis=1) - r

    d = np.minimum.reduce([seg([-0.3, 0, 0.7], [-0.3, 0, 0], 0.07), seg([-0.3, 0, 0], [0.3, 0, 0], 0.07),
                           seg([0.3, 0, 0], [0.3, 0, 0.7], 0.07)])
    mesh = mesh_from_field(d.reshape([len(a) for a in ax]), [a[0] for a in ax], pitch)
    mu = geodesic.integral_geodesic(mesh)
    mrg = reeb.build_mrg(mesh, mu, resolution=4)
    occ = perg.occupancy_from_mesh(mesh, 0.01)
    g, _, _ = perg.build_perg(mrg, occ, base_level=1, refine_limbs=False)
    # The level-1 node of the bottom (all of the U below mu = 0.5) has its centre outside.
    assert not occ.contains(mrg.levels[1].pos[[mrg.levels[1].interval.argmin()]])[0]
    assert nx.is_connected(g)
    assert min(d["level"] for _, d in g.nodes(data=True)) >= 2
    for a, b in g.edges:
        assert perg.segment_inside(occ, g.nodes[a]["pos"], g.nodes[b]["pos"])

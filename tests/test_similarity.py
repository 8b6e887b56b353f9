"""Tests of core.similarity: multiresolution Reeb graph description, matching, initial model."""

from types import SimpleNamespace

import numpy as np
import pytest

from core.errors import InputError
from core.similarity import (MRGDescriptor, describe, initial_model_frame, similarity,
                             similarity_matrix)

# --- stick-figure pERG-like graphs (same helper in test_deform/test_similarity/test_clustering) ---
import networkx as nx  # noqa: E402

# joint: (rest position, parent, radius of the bone ending at this joint)
STICK = {
    "hips": ((0.0, 0.0, 1.00), None, 0.12),
    "chest": ((0.0, 0.0, 1.38), "hips", 0.12),
    "neck": ((0.0, 0.0, 1.50), "chest", 0.05),
    "head": ((0.0, 0.0, 1.75), "neck", 0.09),
    "shoulder.L": ((0.18, 0.0, 1.44), "chest", 0.05),
    "elbow.L": ((0.46, 0.0, 1.44), "shoulder.L", 0.04),
    "wrist.L": ((0.72, 0.0, 1.44), "elbow.L", 0.035),
    "hand.L": ((0.88, 0.0, 1.44), "wrist.L", 0.03),
    "shoulder.R": ((-0.18, 0.0, 1.44), "chest", 0.05),
    "elbow.R": ((-0.46, 0.0, 1.44), "shoulder.R", 0.04),
    "wrist.R": ((-0.72, 0.0, 1.44), "elbow.R", 0.035),
    "hand.R": ((-0.88, 0.0, 1.44), "wrist.R", 0.03),
    "hip.L": ((0.10, 0.0, 0.95), "hips", 0.07),
    "knee.L": ((0.10, 0.0, 0.52), "hip.L", 0.06),
    "ankle.L": ((0.10, 0.0, 0.08), "knee.L", 0.05),
    "hip.R": ((-0.10, 0.0, 0.95), "hips", 0.07),
    "knee.R": ((-0.10, 0.0, 0.52), "hip.R", 0.06),
    "ankle.R": ((-0.10, 0.0, 0.08), "knee.R", 0.05),
}
NAMES = list(STICK)


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * k + (1 - c) * k @ k


def pose_joints(angles=None, yaw=0.0, shift=(0.0, 0.0, 0.0), limb_scale=1.0):
    """World joint positions; ``angles[name] = (axis, angle)`` rotates the bones below ``name``.

    ``limb_scale`` scales the arm and leg bones (shoulder/hip onwards)."""
    angles = angles or {}
    world, rot = {}, {}
    root_r = _rot((0, 0, 1), yaw)
    for name in NAMES:
        rest, parent, _ = STICK[name]
        if parent is None:
            world[name] = root_r @ np.array(rest) + np.asarray(shift, float)
            rot[name] = root_r
            continue
        off = np.array(rest) - np.array(STICK[parent][0])
        if parent.split(".")[0] in ("shoulder", "elbow", "wrist", "hip", "knee"):
            off = off * limb_scale
        world[name] = world[parent] + rot[parent] @ off
        r = rot[parent]
        if name in angles:
            ax, ang = angles[name]
            r = r @ _rot(ax, ang)
        rot[name] = r
    return world


def stick_graph(joints, spacing=0.04, noise=0.0, rng=None, jitter=True, names=None):
    """pERG-like graph: nodes every ~``spacing`` along the bones with pos/area/mu/level/radius.

    Returns (graph, bone label per node, fraction along the bone per node).
    """
    rng = np.random.default_rng(rng)
    names = names or NAMES
    g = nx.Graph()
    last = {}
    labels, fracs = [], []
    nid = 0
    for name in names:
        rest, parent, radius = STICK[name]
        if parent is None:
            g.add_node(nid, pos=np.array(joints[name]), radius=0.12)
            labels.append(name)
            fracs.append(1.0)
            last[name] = nid
            nid += 1
            continue
        a, b = np.asarray(joints[parent]), np.asarray(joints[name])
        length = np.linalg.norm(b - a)
        count = max(1, int(round(length / spacing)))
        ts = (np.arange(1, count + 1) - (rng.uniform(0.0, 0.8) if jitter else 0.0)) / count
        ts = np.clip(ts, 0.02, 1.0)
        prev = last[parent]
        for t in ts:
            g.add_node(nid, pos=a + t * (b - a) + rng.normal(0, noise, 3), radius=radius)
            g.add_edge(prev, nid)
            labels.append(name)
            fracs.append(t)
            prev = nid
            nid += 1
        last[name] = prev
    pos = np.array([g.nodes[i]["pos"] for i in g])
    for u, v in g.edges:
        g.edges[u, v]["length"] = float(np.linalg.norm(pos[u] - pos[v]))
    dist = dict(nx.all_pairs_dijkstra_path_length(g, weight="length"))
    mu = np.array([sum(dist[i].values()) for i in g])
    mu = (mu - mu.min()) / (mu.max() - mu.min())
    rad = np.array([g.nodes[i]["radius"] for i in g])
    area = rad * spacing
    area /= area.sum()
    for i in g:
        g.nodes[i].update(area=float(area[i]), mu=(float(mu[i]) - 0.01, float(mu[i]) + 0.01),
                          level=4, parent=None)
    return g, np.array(labels), np.array(fracs)


def graph_arrays(g):
    pos = np.array([g.nodes[i]["pos"] for i in sorted(g)])
    edges = np.array(sorted(g.edges), dtype=int)
    return pos, edges


def body_sdf(joints, scale=1.0):
    """Signed distance of the union of bone capsules (negative inside)."""
    segs = [(np.asarray(joints[STICK[n][1]]), np.asarray(joints[n]), STICK[n][2] * scale)
            for n in NAMES if STICK[n][1] is not None]
    a = np.array([s[0] for s in segs])
    b = np.array([s[1] for s in segs])
    r = np.array([s[2] for s in segs])

    def sdf(p):
        p = np.atleast_2d(p)
        ab = b - a
        t = np.clip(((p[:, None, :] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
        q = a + t[..., None] * ab
        return (np.linalg.norm(p[:, None, :] - q, axis=-1) - r).min(axis=1)

    return sdf


def bone_points(labels, fracs, joints):
    """Positions, in the pose ``joints``, of the bone points that nodes were sampled at."""
    out = []
    for lab, f in zip(labels, fracs):
        parent = STICK[lab][1]
        if parent is None:
            out.append(np.asarray(joints[lab], float))
        else:
            a, b = np.asarray(joints[parent], float), np.asarray(joints[lab], float)
            out.append(a + f * (b - a))
    return np.array(out)


X_AXIS, Y_AXIS, Z_AXIS = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def motion_angles(phase):
    """A walk-like motion: elbows, knees, shoulders, hips and neck bend by known angles."""
    s, c = np.sin(phase), np.cos(phase)
    return {"elbow.L": (Y_AXIS, -0.5 - 0.5 * s), "elbow.R": (Y_AXIS, 0.5 + 0.5 * c),
            "shoulder.L": (Y_AXIS, 0.3 * c), "shoulder.R": (Y_AXIS, 0.4 * s),
            "knee.L": (X_AXIS, 0.4 + 0.4 * s), "knee.R": (X_AXIS, 0.4 - 0.4 * s),
            "hip.L": (X_AXIS, -0.4 * s), "hip.R": (X_AXIS, 0.4 * s), "neck": (Y_AXIS, 0.3 * np.sin(2 * phase))}


def motion_sequence(frames, cycles=1.0):
    """Joint positions per frame of :func:`motion_angles` with a drifting, turning body."""
    t = np.linspace(0, 2 * np.pi * cycles, frames)
    return [pose_joints(motion_angles(tk), yaw=0.3 * np.sin(tk / 2),
                        shift=(0.05 * tk, 0.0, 0.02 * np.sin(2 * tk))) for tk in t]

# --- end of helper ---------------------------------------------------------------------------


def _graph(scale=1.0, seed=0, angles=None, spacing=0.04):
    return stick_graph(pose_joints(angles or {}, limb_scale=scale), spacing=spacing,
                       noise=0.003, rng=seed)[0]


def test_describe_builds_a_consistent_hierarchy():
    d = describe(_graph(), levels=5)
    assert isinstance(d, MRGDescriptor) and len(d.levels) == 5
    assert len(d.levels[0].bin) == 1                       # one connected body at r = 0
    for r, lev in enumerate(d.levels):
        assert lev.bin.max() < 2 ** r
        assert lev.attrs.sum(axis=0) == pytest.approx(np.ones(3))
        if r:
            prev = d.levels[r - 1]
            assert (lev.parent >= 0).all() and (lev.parent < len(prev.bin)).all()
            assert (lev.bin // 2 == prev.bin[lev.parent]).all()   # nested mu intervals
    # at the finest resolution the five limbs give separate nodes in the same mu interval
    fine = d.levels[-1]
    assert np.bincount(fine.bin).max() >= 4


def test_similarity_bounds_symmetry_and_identity():
    a, b = _graph(seed=1), _graph(seed=2, angles={"elbow.L": (Y_AXIS, -1.0)})
    assert similarity(a, a) == pytest.approx(1.0)
    s_ab = similarity(a, b)
    assert 0.0 <= s_ab <= 1.0
    assert s_ab == pytest.approx(similarity(b, a), abs=0.02)
    # frame structures (anything with .perg) and descriptors are accepted
    assert similarity(SimpleNamespace(perg=a), describe(b)) == pytest.approx(s_ab)
    with pytest.raises(InputError):
        similarity(a, object())


def test_pose_changes_matter_less_than_shape_changes():
    base = _graph(seed=1)
    posed = _graph(seed=2, angles={"elbow.L": (Y_AXIS, -1.2), "knee.R": (X_AXIS, 0.9),
                                   "shoulder.R": (Y_AXIS, 0.6)})
    longer = _graph(scale=1.35, seed=3)
    assert similarity(base, posed) > similarity(base, longer) + 0.01
    # a frame with a limb missing (a topology change) is less similar still
    g = _graph(seed=4)
    g.remove_nodes_from([n for n in list(g) if n > 0 and g.degree(n) <= 2 and
                         g.nodes[n]["pos"][0] > 0.5])
    g = g.subgraph(max(nx.connected_components(g), key=len)).copy()
    assert similarity(base, g) < similarity(base, posed)


def _without_left_arm(g):
    g = g.copy()
    g.remove_nodes_from([n for n in list(g) if g.nodes[n]["pos"][0] > 0.3])
    return g.subgraph(max(nx.connected_components(g), key=len)).copy()


def _thick_legs(g, factor=2.0):
    g = g.copy()
    for n in g:
        if g.nodes[n]["pos"][2] < 0.9:
            g.nodes[n]["radius"] *= factor
            g.nodes[n]["area"] *= factor
    return g


def test_initial_model_is_the_most_typical_frame():
    # a star of frames: each variant differs from the typical frame in one way, from the other
    # variants in two; the typical frame (index 2) has the highest sum of similarities
    graphs = [_graph(scale=1.3, seed=11), _graph(scale=0.75, seed=12),
              _graph(seed=13, angles={"elbow.L": (Y_AXIS, -0.6)}),
              _without_left_arm(_graph(seed=14)), _thick_legs(_graph(seed=15)),
              _graph(seed=16, spacing=0.03, angles={"knee.R": (X_AXIS, 0.8)})]
    s = similarity_matrix(graphs)
    assert s == pytest.approx(s.T, abs=0.02)
    assert np.diag(s) == pytest.approx(np.ones(len(graphs)))
    assert initial_model_frame(graphs, s) in (2, 5)        # the two unmodified shapes
    assert initial_model_frame(graphs[:5]) == 2


def test_subsampled_pairs_for_long_intervals():
    graphs = [_graph(scale=1.0 + 0.02 * (k % 5), seed=k) for k in range(12)]
    s = similarity_matrix(graphs, max_pairs=30, seed=1)
    iu = np.triu_indices(12, 1)
    assert np.isfinite(s[iu]).sum() == 30
    assert np.isfinite(np.diag(s)).all()
    k = initial_model_frame(graphs, s)
    assert 0 <= k < 12
    with pytest.raises(InputError):
        initial_model_frame([], np.zeros((0, 0)))

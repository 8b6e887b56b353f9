"""Tests of core.deform: Burr's external force, springs, backward Euler, inside projection, order."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core.clustering import ClusterParams, piecewise_structure
from core.deform import (DeformParams, deform_graph, deform_interval, deformation_order,
                         external_force, pose_similarity, project_inside, spring_pairs)
from core.errors import InputError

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


def _edge_lengths(pos, edges):
    return np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)


def _to_curve(points, nodes, edges):
    """Distance of each point to the polyline graph (nodes, edges)."""
    a, b = nodes[edges[:, 0]], nodes[edges[:, 1]]
    ab = b - a
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    q = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - q, axis=2).min(axis=1)


def test_spring_pairs_reach_two_hops():
    pairs, hops = spring_pairs(5, [(0, 1), (1, 2), (2, 3), (3, 4)], 2, return_hops=True)
    assert sorted(map(tuple, pairs.tolist())) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3),
                                                   (2, 4), (3, 4)]
    assert sorted(hops.tolist()) == [1, 1, 1, 1, 2, 2, 2]
    assert len(spring_pairs(3, np.zeros((0, 2), int))) == 0


def test_external_force_is_both_drifts():
    g, _, _ = stick_graph(pose_joints({}), rng=0)
    model, _ = graph_arrays(g)
    d = np.array([0.001, -0.002, 0.0015])
    f = external_force(model, model + d, sigma=0.05)
    assert f == pytest.approx(np.tile(2 * d, (len(model), 1)), abs=1e-12)
    assert np.abs(external_force(model, model, 0.05)).max() == 0.0


POSE = {"elbow.L": (Y_AXIS, -0.7), "shoulder.L": (Y_AXIS, 0.5), "shoulder.R": (Y_AXIS, 0.4),
        "knee.L": (X_AXIS, 0.7), "hip.L": (X_AXIS, -0.5), "neck": (X_AXIS, 0.3)}


@pytest.fixture(scope="module")
def fitted():
    j0 = pose_joints({})
    j1 = pose_joints(POSE, yaw=0.2, shift=(0.05, 0.02, 0.0))
    g0, labels, fracs = stick_graph(j0, rng=1)
    g1, _, _ = stick_graph(j1, spacing=0.035, noise=0.001, rng=2)
    p0, e0 = graph_arrays(g0)
    p1, e1 = graph_arrays(g1)
    sdf = body_sdf(j1)
    x, info = deform_graph(p0, e0, p1, inside=sdf, target_edges=e1, return_info=True)
    return dict(p0=p0, e0=e0, p1=p1, e1=e1, x=x, info=info, sdf=sdf, truth=bone_points(labels, fracs, j1))


def test_deformation_reaches_target_and_keeps_structure(fitted):
    p0, e0, p1, x = fitted["p0"], fitted["e0"], fitted["p1"], fitted["x"]
    e1 = fitted["e1"]
    assert len(p1) != len(p0)                       # different node counts
    assert x.shape == p0.shape                      # node count kept
    ratio = _edge_lengths(x, e0) / _edge_lengths(p0, e0)
    assert np.abs(ratio - 1).max() < 0.10           # neighbour distances within 10 %
    assert _to_curve(x, p1, e1).mean() < 0.006      # on the target's centre curve
    assert cKDTree(p1).query(x)[0].mean() < 0.015   # near its nodes
    assert cKDTree(x).query(p1)[0].mean() < 0.015   # covering the target
    err = np.linalg.norm(x - fitted["truth"], axis=1)
    assert err.mean() < 0.02 and err.max() < 0.05   # nodes land on their own body part
    assert fitted["info"]["iterations"] <= DeformParams().max_iter


def test_deformed_nodes_and_edges_stay_inside(fitted):
    x, e0, sdf = fitted["x"], fitted["e0"], fitted["sdf"]
    assert sdf(x).max() <= 1e-3
    assert sdf(0.5 * (x[e0[:, 0]] + x[e0[:, 1]])).max() <= 2e-3


def test_project_inside_with_containment_only():
    j = pose_joints({})
    sdf = body_sdf(j)
    g, _, _ = stick_graph(j, rng=3)
    anchors, edges = graph_arrays(g)
    rng = np.random.default_rng(0)
    pts = anchors + rng.normal(0, 0.05, anchors.shape)
    assert (sdf(pts) > 0).any()
    out = project_inside(pts, edges, lambda q: sdf(q) < 0, anchors)
    assert (sdf(out) < 1e-9).all()
    moved = np.linalg.norm(out - pts, axis=1)
    assert moved[sdf(pts) < -0.005].max() < 0.05    # inside nodes barely move (edge fixes only)
    out_sd = project_inside(pts, edges, sdf, anchors)
    assert sdf(out_sd).max() < 1e-3


def test_deformation_order_follows_similarity():
    s = np.array([[1.0, 0.9, 0.1, 0.7],
                  [0.9, 1.0, 0.8, 0.2],
                  [0.1, 0.8, 1.0, 0.95],
                  [0.7, 0.2, 0.95, 1.0]])
    assert deformation_order(s, 0) == [(1, 0), (2, 1), (3, 2)]
    assert deformation_order(s, 3) == [(2, 3), (1, 2), (0, 1)]
    with pytest.raises(InputError):
        deformation_order(s, 4)


def test_pose_similarity_and_input_checks():
    a = np.zeros((3, 3))
    p = pose_similarity([a, a + 0.01, a + 0.5])
    assert p == pytest.approx(p.T) and np.diag(p) == pytest.approx(np.ones(3))
    assert p[0, 1] > p[0, 2]
    with pytest.raises(InputError):
        deform_graph(np.zeros((4, 2)), [(0, 1)], np.zeros((3, 3)))
    with pytest.raises(InputError):
        deform_graph(np.zeros((4, 3)), [(0, 7)], np.zeros((3, 3)))


def _arm_frames(frames=30, seed=0):
    rng = np.random.default_rng(seed)
    l1, l2 = 0.30, 0.26
    out, elbows = [], []
    for i in range(frames):
        ph = 2 * np.pi * i / frames
        r1 = _rot((0, 1, 0), 0.4 * np.sin(ph)) @ _rot((0, 0, 1), 0.3 * np.cos(ph))
        sh = np.array([0.02 * i / frames, 0.0, 1.4])
        el = sh + r1 @ np.array([l1, 0, 0])
        wr = el + r1 @ _rot((0, 0, 1), 0.8 + 0.6 * np.sin(1.5 * ph + 1)) @ np.array([l2, 0, 0])
        sp = 0.04 + 0.006 * rng.uniform(-1, 1)
        jit = rng.uniform(0, 0.5)
        n1, n2 = int(round(l1 / sp)), int(round(l2 / sp))
        pts = [sh + t * (el - sh) for t in (np.arange(n1 + 1) + jit) / n1 if t <= 1]
        pts += [el + t * (wr - el) for t in (np.arange(1, n2 + 1) - jit) / n2]
        pts = np.array(pts) + rng.normal(0, 0.001, (len(pts), 3))
        out.append(pts)
        elbows.append(el)
    edges = [np.array([(k, k + 1) for k in range(len(p) - 1)]) for p in out]
    return out, edges, np.array(elbows), l1 + l2


def test_deform_interval_then_clustering_finds_the_elbow():
    frames, edges, elbow, length = _arm_frames()
    s = pose_similarity(frames)
    traj = deform_interval(frames[0], edges[0], frames, s, 0, target_edges=edges)
    assert traj.shape == (len(frames), len(frames[0]), 3)
    assert traj[0] == pytest.approx(frames[0])
    for k in range(len(frames)):
        assert cKDTree(frames[k]).query(traj[k])[0].mean() < 0.02
        ratio = _edge_lengths(traj[k], edges[0]) / _edge_lengths(frames[0], edges[0])
        assert np.abs(ratio - 1).max() < 0.25
    ps = piecewise_structure(traj, edges[0])
    joints = [j for j, k in enumerate(ps.kind) if k == "joint"]
    assert len(joints) == 1
    err = np.linalg.norm(ps.positions[:, joints[0]] - elbow, axis=1).mean() / length
    assert err < 0.03


def test_stick_figure_interval_end_to_end():
    """Resampled noisy pERGs per frame -> deform_interval -> clustering: joints near the truth."""
    f = 24
    seq = motion_sequence(f)
    rng = np.random.default_rng(0)
    graphs = [stick_graph(j, spacing=0.04 * rng.uniform(0.9, 1.1), noise=0.003, rng=k)[0]
              for k, j in enumerate(seq)]
    arrs = [graph_arrays(g) for g in graphs]
    start = 0
    traj = deform_interval(arrs[start][0], arrs[start][1], [a[0] for a in arrs],
                           pose_similarity([a[0] for a in arrs]), start,
                           inside=[body_sdf(j) for j in seq], target_edges=[a[1] for a in arrs])
    assert max(body_sdf(seq[k])(traj[k]).max() for k in range(f)) < 2e-3
    ps = piecewise_structure(traj, arrs[start][1], ClusterParams(reference=start))
    art = [j for j, k in enumerate(ps.kind) if k == "joint"]
    moving = ["shoulder.L", "elbow.L", "shoulder.R", "elbow.R", "hip.L", "knee.L", "hip.R",
              "knee.R", "neck"]
    errs = []
    for name in moving:
        true = np.array([j[name] for j in seq])
        errs.append(min(np.linalg.norm(ps.positions[:, j] - true, axis=1).mean() for j in art))
    errs = np.array(errs)
    assert (errs < 0.035).all(), dict(zip(moving, errs.round(3)))
    assert np.median(errs) < 0.015

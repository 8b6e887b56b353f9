"""Tests of core.kinematics.deform: Burr's external force, springs, backward Euler, inside projection, order."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core.kinematics.clustering import ClusterParams, piecewise_structure
from core.kinematics.deform import (DeformParams, deform_graph, deform_interval, deformation_order,
                         external_force, pose_similarity, project_inside, spring_pairs)
from core.errors import InputError

from stick_figure import (_rot, pose_joints, stick_graph, graph_arrays, body_sdf, bone_points, X_AXIS, Y_AXIS, motion_sequence)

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


def test_end_reach_keeps_an_end_from_a_far_end():
    """A frame whose hand merged with the body has no end for it: with ``end_reach`` the
    model's end is not pulled to the frame's other, far end."""
    model = np.array([[float(k), 0.0, 0.0] for k in range(7)])
    edges = np.array([(k, k + 1) for k in range(6)])
    # the same chain, but its far end continues into a loop (no end there) and a branch from
    # the middle ends at (3, 5, 0)
    side = np.array([[3.0, float(k), 0.0] for k in range(1, 6)])
    target = np.vstack([model, [[6.0, 1.0, 0.0], [5.0, 1.0, 0.0]], side])
    t_edges = np.vstack([edges, [(6, 7), (7, 8), (8, 5), (3, 9)],
                         [(9 + k, 10 + k) for k in range(4)]])
    free = deform_graph(model, edges, target, target_edges=t_edges)
    gated = deform_graph(model, edges, target, target_edges=t_edges,
                         params=DeformParams(end_reach=3.0))
    far_end = np.array([3.0, 5.0, 0.0])
    assert np.linalg.norm(gated[6] - model[6]) < 0.6
    assert np.linalg.norm(free[6] - far_end) < np.linalg.norm(gated[6] - far_end) - 2.0


def test_an_unseen_end_is_held_where_the_previous_frame_had_it():
    """Deforming on from a previous frame (``start_pos``) onto a frame that shows no end near
    the model's end: with ``end_reach`` that end is held at its previous place, not drawn
    onto the nearest body points."""
    model = np.array([[float(k), 0.0, 0.0] for k in range(7)])
    edges = np.array([(k, k + 1) for k in range(6)])
    previous = model.copy()
    previous[4:] += [[0.0, 0.3 * k, 0.0] for k in range(1, 4)]         # the end raised a little
    # the frame: the chain's first part only, its last nodes merged into a blob below
    target = np.vstack([model[:4], [[4.0, -1.0, 0.0], [5.0, -1.5, 0.0], [4.5, -2.0, 0.0],
                                    [4.0, -1.6, 0.0]]])
    t_edges = np.array([(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7), (7, 4)])
    held = deform_graph(model, edges, target, target_edges=t_edges, start_pos=previous,
                        params=DeformParams(end_reach=3.0))
    free = deform_graph(model, edges, target, target_edges=t_edges, start_pos=previous)
    assert np.linalg.norm(held[6] - previous[6]) < np.linalg.norm(free[6] - previous[6]) - 0.3

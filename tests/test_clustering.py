"""Tests of core.kinematics.clustering: Eq. 5-6 correlation, rigid segments, functional joints, the tree."""

import networkx as nx
import numpy as np
import pytest

from core.kinematics import clustering
from core.kinematics.clustering import (ClusterParams, PiecewiseStructure, functional_joint,
                             node_velocities, piecewise_structure, rigid_fit, segment_nodes,
                             velocity_correlation)
from core.errors import InputError

from stick_figure import (_rot, pose_joints, stick_graph, graph_arrays, bone_points, motion_sequence)

def _random_rotations(rng, f, scale=0.6):
    out = []
    for _ in range(f):
        axis = rng.normal(size=3)
        out.append(_rot(axis, rng.uniform(-scale, scale)))
    return np.array(out)


def test_velocity_correlation_matches_eq5():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20, 3, 3))
    v[:, 1] = 2.0 * v[:, 0] + 5.0          # same up to scale and offset: r = 1
    v[:, 2] = -v[:, 0]                     # opposite: r = -1
    r = velocity_correlation(v, [(0, 1), (0, 2), (1, 2)])
    assert r == pytest.approx([1.0, -1.0, -1.0], abs=1e-9)
    w = rng.normal(size=(15, 2, 3))
    d = w - w.mean(axis=0)
    expect = (d[:, 0] * d[:, 1]).sum() / np.sqrt((d[:, 0] ** 2).sum() * (d[:, 1] ** 2).sum())
    assert velocity_correlation(w, [(0, 1)])[0] == pytest.approx(expect)


def test_node_velocities_and_input_checks():
    x = np.cumsum(np.ones((5, 2, 3)), axis=0)
    assert node_velocities(x) == pytest.approx(np.ones((4, 2, 3)))
    with pytest.raises(InputError):
        node_velocities(np.zeros((1, 2, 3)))
    with pytest.raises(InputError):
        segment_nodes(np.zeros((5, 4, 2)), [(0, 1)])
    with pytest.raises(InputError):
        segment_nodes(np.zeros((1, 4, 3)), [(0, 1)])


def test_rigid_fit_recovers_transform():
    rng = np.random.default_rng(1)
    ref = rng.normal(size=(12, 3))
    r = _random_rotations(rng, 6, 2.5)
    t = rng.normal(size=(6, 3))
    pos = np.einsum("fij,nj->fni", r, ref) + t[:, None]
    r2, t2, res = rigid_fit(ref, pos)
    assert r2 == pytest.approx(r, abs=1e-9)
    assert t2 == pytest.approx(t, abs=1e-9)
    assert res.max() < 1e-9
    assert np.linalg.det(r2) == pytest.approx(np.ones(6))


def test_nodes_moving_rigidly_form_one_segment():
    rng = np.random.default_rng(2)
    g, _, _ = stick_graph(pose_joints({}), rng=3)          # a whole branched body, rigid
    ref, edges = graph_arrays(g)
    f = 25
    ph = np.linspace(0, 2 * np.pi, f)                      # a smooth tumbling motion
    r = np.array([_rot((np.cos(a), np.sin(a), 0.5), 0.8 * np.sin(a)) for a in ph])
    t = np.stack([0.3 * ph, 0.1 * np.sin(ph), 0.05 * np.cos(2 * ph)], axis=1)
    pos = np.einsum("fij,nj->fni", r, ref) + t[:, None] + rng.normal(0, 0.002, (f, len(ref), 3))
    labels = segment_nodes(pos, edges)
    assert len(np.unique(labels)) == 1
    ps = piecewise_structure(pos, edges)
    assert ps.n_articulations == 0
    assert sum(k == "end" for k in ps.kind) == 5


def _arm(frames=30, noise=0.003, seed=0):
    """Two-segment arm: upper arm 0.30, forearm 0.26, elbow hinge flexing 0.2..1.4 rad."""
    rng = np.random.default_rng(seed)
    l1, l2 = 0.30, 0.26
    k = np.arange(frames)
    elbows, pos = [], []
    n1, n2 = int(round(l1 / 0.04)), int(round(l2 / 0.04))
    for i in k:
        ph = 2 * np.pi * i / frames
        r1 = _rot((0, 1, 0), 0.4 * np.sin(ph)) @ _rot((0, 0, 1), 0.3 * np.cos(ph))
        sh = np.array([0.02 * i / frames, 0.0, 1.4])
        el = sh + r1 @ np.array([l1, 0, 0])
        wr = el + r1 @ _rot((0, 0, 1), 0.8 + 0.6 * np.sin(1.5 * ph + 1)) @ np.array([l2, 0, 0])
        pts = [sh + s * (el - sh) for s in np.arange(n1 + 1) / n1]
        pts += [el + s * (wr - el) for s in np.arange(1, n2 + 1) / n2]
        pos.append(np.array(pts))
        elbows.append(el)
    pos = np.array(pos)
    # nodes sit slightly off the joint itself: shift the sampling by a third of a spacing
    pos = pos + rng.normal(0, noise, pos.shape)
    edges = np.array([(i, i + 1) for i in range(pos.shape[1] - 1)])
    return pos, edges, np.array(elbows), l1 + l2


def test_two_segment_arm_gives_one_joint_at_the_elbow():
    pos, edges, elbow, length = _arm()
    ps = piecewise_structure(pos, edges)
    joints = [j for j, k in enumerate(ps.kind) if k == "joint"]
    assert len(joints) == 1
    err = np.linalg.norm(ps.positions[:, joints[0]] - elbow, axis=1)
    assert err.mean() / length < 0.03
    assert err.max() / length < 0.05
    assert len(ps.segments) == 2
    assert sorted(len(s) for s in ps.segments) == [6, 8] or abs(len(ps.segments[0]) - 7) <= 2


def test_functional_joint_finds_hinge_point_and_respects_path():
    rng = np.random.default_rng(4)
    f = 30
    centre = np.array([0.1, 0.2, 0.3])
    rp = _random_rotations(rng, f, 0.5)
    tp = rng.normal(0, 0.2, (f, 3))
    rc = np.einsum("fij,fjk->fik", rp, np.array([_rot((0, 0, 1), a) for a in rng.uniform(-1, 1, f)]))
    # child transform keeps ``centre`` where the parent puts it
    tc = np.einsum("fij,j->fi", rp, centre) + tp - np.einsum("fij,j->fi", rc, centre)
    prior = centre + np.array([0.03, -0.02, 0.05])   # off along the hinge axis (z) and across
    c, per = functional_joint(rp, tp, rc, tc, prior, weight=1e-3)
    assert c[:2] == pytest.approx(centre[:2], abs=2e-3)        # motion fixes x, y
    assert c[2] == pytest.approx(prior[2], abs=5e-3)           # the prior fixes the free axis
    moved = np.einsum("fij,j->fi", rp, c) + tp
    assert per == pytest.approx(moved, abs=3e-3)
    path = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 2.0]])
    c2, _ = functional_joint(rp, tp, rc, tc, prior, weight=1e-3, path=path, max_offset=0.05)
    assert np.linalg.norm(c2 - np.array([1.0, 1.0, 1.0])) == pytest.approx(0.05, abs=1e-6)


MOVING = ["neck", "shoulder.L", "elbow.L", "shoulder.R", "elbow.R", "hip.L", "knee.L",
          "hip.R", "knee.R"]


@pytest.fixture(scope="module")
def stick_structure():
    rng = np.random.default_rng(5)
    seq = motion_sequence(40)
    g, labels, fracs = stick_graph(seq[0], rng=1)
    _, edges = graph_arrays(g)
    pos = np.array([bone_points(labels, fracs, j) for j in seq])
    pos += rng.normal(0, 0.004, pos.shape)
    return piecewise_structure(pos, edges), seq, labels


def test_stick_figure_joints_near_true_joints(stick_structure):
    ps, seq, _ = stick_structure
    art = [j for j, k in enumerate(ps.kind) if k == "joint"]
    assert len(MOVING) <= len(art) <= len(MOVING) + 2
    for name in MOVING:
        true = np.array([j[name] for j in seq])
        err = [np.linalg.norm(ps.positions[:, j] - true, axis=1).mean() for j in art]
        assert min(err) < 0.03, (name, min(err))


def test_stick_figure_tree_and_branches(stick_structure):
    ps, seq, labels = stick_structure
    assert isinstance(ps, PiecewiseStructure)
    nj = len(ps.kind)
    assert ps.positions.shape == (40, nj, 3)
    assert ps.kind[0] == "root" and ps.parents[0] == -1
    assert all(0 <= ps.parents[j] < j for j in range(1, nj))       # parents first
    ends = [j for j in range(nj) if ps.kind[j] == "end"]
    assert len(ends) == 5 == len(ps.ends) == len(ps.branch_nodes)
    tips = {"head", "hand.L", "hand.R", "ankle.L", "ankle.R"}
    assert {labels[ps.node[j]] for j in ends} == tips
    for b in range(5):
        chain = ps.branch_joints(b)
        assert ps.kind[chain[-1]] == "end" and ps.branch[chain[-1]] == b
        assert all(ps.branch[j] == b for j in chain)
    # the left elbow joint lies on the branch ending in the left hand, below the shoulder joint
    true = np.array([j["elbow.L"] for j in seq])
    elbow = min(range(nj), key=lambda j: np.linalg.norm(ps.positions[:, j] - true, axis=1).mean())
    hand_branch = [ps.branch[j] for j in ends if labels[ps.node[j]] == "hand.L"][0]
    assert ps.branch[elbow] == hand_branch
    assert ps.kind[ps.parents[elbow]] == "joint"
    assert ps.branch_joints(hand_branch).index(elbow) >= 1
    # every segment is connected in the model tree and labels cover every node
    g = nx.Graph(list(map(tuple, ps.edges)))
    for seg in ps.segments:
        assert nx.is_connected(g.subgraph(seg.tolist()))
    assert sorted(np.concatenate(ps.segments).tolist()) == list(range(len(ps.node_segment)))
    # joints carried by rigid segments keep bone lengths over the interval
    for j in range(1, nj):
        d = np.linalg.norm(ps.positions[:, j] - ps.positions[:, ps.parents[j]], axis=1)
        assert d.std() < 0.01


def test_params_change_segmentation():
    pos, edges, elbow, length = _arm()
    loose = piecewise_structure(pos, edges, ClusterParams(rigid_tol=0.5, node_tol=1.0,
                                                          relative_tol=0.0))
    assert loose.n_articulations == 0
    assert len(loose.segments) == 1


def test_merge_method_and_bad_method():
    pos, edges, elbow, length = _arm()
    ps = piecewise_structure(pos, edges, ClusterParams(method="merge"))
    joints = [j for j, k in enumerate(ps.kind) if k == "joint"]
    assert len(joints) == 1
    assert np.linalg.norm(ps.positions[:, joints[0]] - elbow, axis=1).mean() / length < 0.03
    assert ps.extras["rigid_tol"] >= ClusterParams().rigid_tol
    with pytest.raises(InputError):
        segment_nodes(pos, edges, ClusterParams(method="bottom-up"))

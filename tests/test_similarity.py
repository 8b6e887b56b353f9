"""Tests of core.kinematics.similarity: multiresolution Reeb graph description, matching, initial model."""

from types import SimpleNamespace

import networkx as nx
import numpy as np
import pytest

from core.errors import InputError
from core.kinematics.similarity import (MRGDescriptor, describe, initial_model_frame, similarity,
                             similarity_matrix)

from stick_figure import (pose_joints, stick_graph, X_AXIS, Y_AXIS)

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

"""core/skinning.py: weights from bone distances or region labels, smoothed, rows summing to 1."""

import numpy as np
import trimesh

from core.output import skinning


def _arm_mesh():
    """A capsule along +X from 0 to 2 (a two-bone limb: 0-1 and 1-2)."""
    mesh = trimesh.creation.capsule(height=2.0, radius=0.15, count=[24, 24])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    mesh.apply_translation([1.0, 0, 0])
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.05)
    mesh = trimesh.Trimesh(v, f)
    heads = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    tails = np.array([[1.0, 0, 0], [2.0, 0, 0]])
    return mesh, heads, tails


def test_segment_distances():
    d = skinning.segment_distances(np.array([[0.5, 1, 0], [3, 0, 0]]),
                                   np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]))
    assert np.allclose(d[:, 0], [1.0, 2.0])


def test_distance_weights_are_smooth_across_the_joint():
    mesh, heads, tails = _arm_mesh()
    w = skinning.skin_weights(mesh.vertices, mesh.faces, heads, tails)
    assert w.shape == (len(mesh.vertices), 2)
    assert np.allclose(w.sum(axis=1), 1.0)
    x = mesh.vertices[:, 0]
    assert np.all(w[x < 0.5, 0] > 0.95) and np.all(w[x > 1.5, 1] > 0.95)
    near = np.abs(x - 1.0) < 0.05
    assert np.all(np.abs(w[near, 0] - 0.5) < 0.3)  # blended at the joint, not a hard cut
    # Monotone blend along the limb.
    order = np.argsort(x)
    assert np.corrcoef(x[order], w[order, 1])[0, 1] > 0.9


def test_labels_win_and_diffusion_softens_them():
    mesh, heads, tails = _arm_mesh()
    labels = (mesh.vertices[:, 0] > 1.0).astype(int)
    hard = skinning.skin_weights(mesh.vertices, mesh.faces, heads, tails, labels=labels,
                                 smooth_steps=0)
    assert np.array_equal(hard.argmax(axis=1), labels)
    assert set(np.unique(hard)) <= {0.0, 1.0}
    soft = skinning.skin_weights(mesh.vertices, mesh.faces, heads, tails, labels=labels,
                                 smooth_steps=6)
    assert np.allclose(soft.sum(axis=1), 1.0)
    boundary = np.abs(mesh.vertices[:, 0] - 1.0) < 0.03
    assert boundary.sum() > 10
    assert np.all(soft[boundary].min(axis=1) > 0.1)
    far = np.abs(mesh.vertices[:, 0] - 1.0) > 0.6
    assert np.array_equal(soft[far].argmax(axis=1), labels[far])

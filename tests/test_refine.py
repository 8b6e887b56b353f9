"""Bind checks and weights refined against captured frames (core/output/refine.py)."""

import numpy as np
import pytest
import trimesh

from core.formats.result import KinematicResult
from core.output import refine, skinning
from core.synthetic import body
from core.synthetic.captures import walk

HEIGHT = 1.75


def test_stretched_face_detector():
    rest = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    posed = rest.copy()
    posed[3] = [4.0, 1.0, 0.0]                  # edge 3-2 grows from 1 to 4, 1-3 to sqrt(10)
    mask, ratio = refine.stretched_faces(faces, rest, posed)
    assert list(mask) == [False, True]
    assert ratio[0] == pytest.approx(1.0) and ratio[1] == pytest.approx(4.0)
    mask, _ = refine.stretched_faces(faces, rest, posed, limit=4.5)
    assert not mask.any()
    # A rigid motion stretches nothing.
    turn = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    assert refine.stretched_faces(faces, rest, rest @ turn.T + 5)[1] == pytest.approx([1, 1])


def _walk_result(frames):
    """The synthetic walk as a rigid result (joints reordered parents-first)."""
    motion = walk(frames=frames)
    parents = [-1 if p is None else body.JOINTS.index(p) for p in body.FK_PARENTS]
    order, todo = [], [parents.index(-1)]
    while todo:
        j = todo.pop(0)
        order.append(j)
        todo = [c for c in range(len(parents)) if parents[c] == j] + todo
    result = KinematicResult(frames=list(range(1, frames + 1)),
                             joint_names=[body.JOINTS[j] for j in order],
                             parents=[-1 if parents[j] < 0 else order.index(parents[j])
                                      for j in order],
                             positions=motion.positions[:, order], extras={"rest_frame": 1})
    return result, motion.positions


def test_skin_is_rigid_for_one_bone():
    rot = np.array([[[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]])
    verts = np.random.default_rng(0).normal(size=(5, 3))
    out = refine.skin(verts, np.ones((5, 1)), rot, np.array([[1.0, 2, 3]]))
    assert np.allclose(out, verts @ rot[0].T + [1, 2, 3])


def test_refinement_fits_a_synthetic_capture_without_correspondence():
    """Blurred starting weights pose the rest mesh badly on a walk; fitted to the frames' own
    surfaces (marching cubes per frame: no vertex correspondence) the chamfer drops."""
    result, canonical = _walk_result(24)
    shape = body.Body(HEIGHT, voxel=HEIGHT / 40)
    rest = shape.mesh(canonical[0])
    fit = list(range(0, 24, 4))
    surfaces = [shape.mesh(canonical[f]) for f in fit]
    pose, rot, trans = refine.bone_motions(result)
    verts = np.asarray(rest.vertices)
    blurred = skinning.skin_weights(verts, rest.faces, pose.rest_head, pose.rest_tail,
                                    sharpness=0.7, smooth_steps=10)

    def score(weights, frames):
        out = []
        for f in frames:
            posed = trimesh.Trimesh(refine.skin(verts, weights, rot[f], trans[f]), rest.faces,
                                    process=False)
            out.append(refine.chamfer(posed, shape.mesh(canonical[f]), samples=4000) / HEIGHT)
        return np.array(out)

    check = [2, 10, 18, 22]                          # frames not among the fitted ones
    before = score(blurred, check)
    refined = refine.refine_weights(
        verts, rest.faces, blurred, rot[fit], trans[fit], surfaces, HEIGHT, samples=8000,
        bone_distance=skinning.segment_distances(verts, pose.rest_head, pose.rest_tail))
    after = score(refined, check)
    assert refined.shape == blurred.shape
    assert np.all(refined >= 0) and np.allclose(refined.sum(axis=1), 1.0)
    assert after.mean() < 0.75 * before.mean(), (before, after)
    assert after.max() < 0.02
    posed = refine.skin(verts, refined, rot[check[0]], trans[check[0]])
    ratio = refine.stretched_faces(rest.faces, verts, posed)[1]
    assert ratio.max() < 3.0


def test_relax_stretch_evens_out_weights_across_a_tear():
    """A strip whose two halves follow two bones that part: the middle faces tear; relaxed,
    the weights blend across the strip and no face stretches beyond 3x."""
    xs = np.linspace(-1.0, 1.0, 21)
    ys = np.array([0.0, 0.1])
    verts = np.array([[x, y, 0.0] for y in ys for x in xs])
    n = len(xs)
    faces = np.array([[i, i + 1, n + i] for i in range(n - 1)]
                     + [[i + 1, n + i + 1, n + i] for i in range(n - 1)])
    weights = np.stack([(verts[:, 0] < 0), (verts[:, 0] >= 0)], axis=1).astype(float)
    rot = np.broadcast_to(np.eye(3), (1, 2, 3, 3)).copy()
    trans = np.array([[[-0.6, 0.0, 0.0], [0.6, 0.0, 0.0]]])       # the halves part by 1.2
    posed = refine.skin(verts, weights, rot[0], trans[0])
    assert refine.stretched_faces(faces, verts, posed)[0].any()
    relaxed = refine.relax_stretch(verts, faces, weights, rot, trans)
    posed = refine.skin(verts, relaxed, rot[0], trans[0])
    assert not refine.stretched_faces(faces, verts, posed)[0].any()
    assert np.all(relaxed >= 0) and np.allclose(relaxed.sum(axis=1), 1.0)
    # Far from the tear the weights are unchanged.
    assert relaxed[0, 0] == pytest.approx(1.0) and relaxed[n - 1, 1] == pytest.approx(1.0)


def _strip():
    """A strip of 2 x 121 vertices (edges 0.05 long) from x = -3 to 3, its faces, and its
    weights: the left half on bone 0, the right half on bone 1."""
    xs = np.linspace(-3.0, 3.0, 121)
    verts = np.array([[x, y, 0.0] for y in (0.0, 0.05) for x in xs])
    n = len(xs)
    faces = np.array([[i, i + 1, n + i] for i in range(n - 1)]
                     + [[i + 1, n + i + 1, n + i] for i in range(n - 1)])
    weights = np.stack([(verts[:, 0] < 0), (verts[:, 0] >= 0)], axis=1).astype(float)
    return verts, faces, weights


def test_harmonic_relaxation_blends_a_wide_tear():
    """Two halves of a long strip that part by more than a few rings can absorb: averaging
    steps spread the weights one ring a step and leave faces torn beyond 3x after all their
    rounds; the harmonic fill blends the growing zone evenly at once and tears none, and the
    strip's far ends keep their bone."""
    verts, faces, weights = _strip()
    n = len(verts) // 2
    rot = np.broadcast_to(np.eye(3), (1, 2, 3, 3)).copy()
    trans = np.array([[[-1.3, 0.0, 0.0], [1.3, 0.0, 0.0]]])       # the halves part by 2.6

    def torn(w):
        return int(refine.stretched_faces(faces, verts, refine.skin(verts, w, rot[0],
                                                                    trans[0]))[0].sum())

    assert torn(refine.relax_stretch(verts, faces, weights, rot, trans)) > 0
    relaxed = refine.relax_stretch(verts, faces, weights, rot, trans, harmonic=True)
    assert torn(relaxed) == 0
    assert np.all(relaxed >= 0) and np.allclose(relaxed.sum(axis=1), 1.0)
    assert relaxed[0, 0] == pytest.approx(1.0) and relaxed[n - 1, 1] == pytest.approx(1.0)


def test_tear_clamp_acts_on_torn_edges_only():
    """The bind's last relaxation (``limit`` = the tear, harmonic, grown where it stays torn):
    a strip stretched to 2.2x at a blend zone is left as it is (the averaging relaxation at 2x
    changes it), and the same strip parted far enough to tear comes back with no face beyond
    3x."""
    from core.output.bind import TEAR
    verts, faces, weights = _strip()
    n = len(verts) // 2
    weights[np.isclose(verts[:, 0], 0.0)] = 0.5            # one blended column of vertices
    rot = np.broadcast_to(np.eye(3), (1, 2, 3, 3)).copy()
    clamp = dict(limit=TEAR, harmonic=True, grow_after=1)

    def posed_ratio(w, trans):
        return refine.stretched_faces(faces, verts, refine.skin(verts, w, rot[0], trans[0]))[1]

    mild = np.array([[[-0.06, 0.0, 0.0], [0.06, 0.0, 0.0]]])       # blend edges 0.05 -> 0.11
    assert 2.0 < posed_ratio(weights, mild).max() < TEAR
    assert np.array_equal(refine.relax_stretch(verts, faces, weights, rot, mild, **clamp),
                          weights)
    assert not np.allclose(refine.relax_stretch(verts, faces, weights, rot, mild), weights)
    far = np.array([[[-0.6, 0.0, 0.0], [0.6, 0.0, 0.0]]])
    assert posed_ratio(weights, far).max() > TEAR
    clamped = refine.relax_stretch(verts, faces, weights, rot, far, **clamp)
    assert posed_ratio(clamped, far).max() <= TEAR
    assert clamped[0, 0] == pytest.approx(1.0) and clamped[n - 1, 1] == pytest.approx(1.0)

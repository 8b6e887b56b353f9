"""The structure stage's speed-ups (issue 14) give the numbers of the plain computations they
replace, to round-off: the external force from one distance matrix, the occupancy's sampled
distance, and a whole interval's deformation on a small synthetic capture against the serial
reference (k-d tree neighbours, per-column weights, the loop's trilinear field)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core.kinematics import deform
from core.kinematics.integrate import graph_arrays
from core.shape import perg
from stick_figure import X_AXIS, Y_AXIS, body_sdf, pose_joints, stick_graph


def _plain_external_force(model, target, sigma, target_tree=None):
    """Eq. 2-3 as the code before the speed-up computed it (k-d tree neighbours, the
    target -> model weights repeated per target point)."""
    tree = target_tree if target_tree is not None else cKDTree(target)
    _, nn_t = tree.query(model)
    f_a = target[nn_t] - model
    _, nn_m = cKDTree(model).query(target)
    f_b = target - model[nn_m]
    d = deform._distances(model, model)
    return deform._spread(model, model, f_a, sigma, d) + deform._spread(
        model, model[nn_m], f_b, sigma, d[:, nn_m])


def test_external_force_is_the_plain_one_to_round_off():
    rng = np.random.default_rng(5)
    for trial in range(5):
        model = rng.normal(size=(60, 3))
        target = model[rng.integers(0, 60, 200)] + rng.normal(0, 0.1, (200, 3))
        for sigma in (0.02, 0.3, 3.0):
            got = deform.external_force(model, target, sigma)
            want = _plain_external_force(model, target, sigma)
            assert np.abs(want).max() > 1e-3
            assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max(), (trial, sigma)


@pytest.fixture(scope="module")
def bent_occ():
    """Two capsules meeting at a right angle, voxelised (an arm bent at the elbow)."""
    pitch = 0.012
    origin = np.array([-0.12, -0.12, -0.4])
    shape = (60, 20, 70)
    p = origin + np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1) * pitch

    def segment(a, b):
        t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1)

    upper = segment(np.array([0.0, 0, -0.25]), np.array([0.0, 0, 0.3])) < 0.07
    lower = segment(np.array([0.0, 0, 0.3]), np.array([0.5, 0, 0.3])) < 0.06
    return perg.Occupancy(origin, pitch, upper | lower)


def test_sampled_distance_is_the_signed_distance_to_round_off(bent_occ):
    rng = np.random.default_rng(8)
    lo = bent_occ.origin - 0.05                      # off the grid too
    hi = bent_occ.origin + np.array(bent_occ.shape) * bent_occ.pitch + 0.05
    pts = rng.uniform(lo, hi, (5000, 3))
    want = bent_occ.signed_distance(pts)
    got = bent_occ.sampled_distance(pts)
    assert (want < 0).any() and (want > 0).any()
    assert np.abs(got - want).max() <= 1e-12
    assert np.array_equal(got < 0, want < 0)
    bent_occ.release()                              # the float32 copy goes with the field
    assert bent_occ._sdf32 is None
    assert np.abs(bent_occ.sampled_distance(pts[:10]) - want[:10]).max() <= 1e-12


class _PlainInside:
    """An occupancy seen only through its plain signed distance (the loop's interpolation)."""

    def __init__(self, occ):
        self.occ = occ

    def signed_distance(self, points):
        return self.occ.signed_distance(points)


POSES = [{}, {"elbow.L": (Y_AXIS, -0.4)}, {"elbow.L": (Y_AXIS, -0.8), "knee.L": (X_AXIS, 0.4)},
         {"elbow.L": (Y_AXIS, -1.1), "knee.L": (X_AXIS, 0.8), "shoulder.R": (Y_AXIS, 0.3)},
         {"elbow.L": (Y_AXIS, -0.9), "knee.L": (X_AXIS, 0.6), "neck": (X_AXIS, 0.3)}]


def _voxel_body(joints, pitch=0.02, scale=0.5):
    """The stick figure's capsules as an occupancy grid."""
    sdf = body_sdf(joints, scale)        # thinner than the graphs: the projection works
    origin = np.array([-1.05, -0.3, -0.1])
    shape = (106, 31, 96)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    inside = sdf((origin + pitch * idx).reshape(-1, 3)) < 0
    return perg.Occupancy(origin, pitch, inside.reshape(shape))


@pytest.fixture(scope="module")
def stick_interval():
    """A short stick-figure capture: pERG-like graphs per frame and the body of each."""
    joints = [pose_joints(pose) for pose in POSES]
    graphs = [graph_arrays(stick_graph(j, noise=0.005, rng=k)[0]) for k, j in enumerate(joints)]
    targets = [g[0] for g in graphs]
    return graphs, targets, deform.pose_similarity(targets), [_voxel_body(j) for j in joints]


def test_interval_deformation_is_the_serial_reference(stick_interval, monkeypatch):
    graphs, targets, similarity, bodies = stick_interval
    model_pos, model_edges = graphs[0]
    kwargs = dict(target_edges=[g[1] for g in graphs])
    fast = deform.deform_interval(model_pos, model_edges, targets, similarity, 0,
                                  inside=bodies, **kwargs)
    with monkeypatch.context() as m:
        m.setattr(deform, "external_force", _plain_external_force)
        plain = deform.deform_interval(model_pos, model_edges, targets, similarity, 0,
                                       inside=[_PlainInside(b) for b in bodies], **kwargs)
    moved = np.abs(plain[1:] - model_pos[None]).max()
    assert moved > 0.05                              # the model did deform
    free = deform.deform_interval(model_pos, model_edges, targets, similarity, 0, **kwargs)
    assert np.abs(free - plain).max() > 1e-3         # and the bodies' projection moved it
    assert np.abs(fast - plain).max() <= 1e-9

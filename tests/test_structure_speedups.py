"""The structure stage's speed-ups (issue 14) give the numbers of the plain computations they
replace, to round-off: the external force from one distance matrix, the occupancy's sampled
distance, and a whole interval's deformation on a small synthetic capture against the serial
reference (k-d tree neighbours, per-column weights, the loop's trilinear field)."""

import numpy as np
import pytest
from scipy import ndimage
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
        # 0.005: the distances span more than _EXP_FLOOR sigmas (the shifted weights)
        for sigma in (0.005, 0.02, 0.3, 3.0):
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


def test_branch_tasks_split_the_order_tree_at_its_heavy_path():
    # frame 5 is the start; 4, 3, 2, 1, 0 hang one after another from it (the heavy path),
    # 6 from 5 and 7, 8 from 6 (a branch of three), 9 from 3 (one frame: stays)
    order = [(4, 5), (6, 5), (3, 4), (7, 6), (2, 3), (9, 3), (8, 7), (1, 2), (0, 1)]
    assert deform._branch_tasks(order, 5, 4) == []
    assert deform._branch_tasks(order, 5, 3) == [(5, [(6, 5), (7, 6), (8, 7)])]
    tasks = deform._branch_tasks(order, 5, 1)
    assert sorted(tasks) == [(3, [(9, 3)]), (5, [(6, 5), (7, 6), (8, 7)])]


def test_interval_deformation_in_workers_is_the_serial_one(stick_interval, monkeypatch):
    from core.workers import LocalExecutor, process_pool

    graphs, targets, similarity, bodies = stick_interval
    model_pos, model_edges = graphs[2]         # the middle pose: the order branches
    kwargs = dict(inside=bodies, target_edges=[g[1] for g in graphs])
    serial = deform.deform_interval(model_pos, model_edges, targets, similarity, 2, **kwargs)
    monkeypatch.setattr(deform, "MIN_TASK_FRAMES", 1)
    order = deform.deformation_order(similarity, 2)
    assert deform._branch_tasks(order, 2, 1)       # some frames go to the worker
    seen = []
    executor = LocalExecutor(process_pool(1))
    try:
        parallel = deform.deform_interval(model_pos, model_edges, targets, similarity, 2,
                                          executor=executor,
                                          progress=lambda done, total: seen.append(done),
                                          **kwargs)
    finally:
        executor.close()
    assert seen == list(range(1, len(targets)))
    assert np.abs(parallel - serial).max() <= 1e-12


def test_split_candidates_sse_all_at_once_is_each_rigid_fit():
    from core.kinematics import clustering
    rng = np.random.default_rng(11)
    ref = rng.normal(size=(40, 3))
    turns = [np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(30)]
    # two rigid halves moving apart (a joint), with noise
    x = np.stack([np.vstack([ref[:20] @ r.T, ref[20:] @ (r @ turns[0]).T + 0.1])
                  + rng.normal(0, 0.01, ref.shape) for r in turns])
    nodes = np.arange(4, 38)
    subsets = [nodes[:16], nodes[16:], nodes[:5], nodes[5:], nodes[::3], nodes[1::3]]
    got = clustering._subset_sses(ref, x, nodes, subsets)
    want = np.array([clustering._sse(ref, x, s) for s in subsets])
    assert want.max() > 100 * want.min()           # good and bad cuts differ
    assert np.allclose(got, want, rtol=1e-9, atol=0)


def test_section_radii_of_many_planes_are_each_planes_radius(bent_occ):
    from core.human import axial
    rng = np.random.default_rng(4)
    for trial in range(6):
        centre = np.array([0.0, 0.0, rng.uniform(-0.2, 0.3)]) + rng.normal(0, 0.01, 3)
        normals = axial.tilted_normals(rng.normal(size=3))
        got = axial.section_radii(bent_occ, centre, normals, 0.12)
        want = []
        for normal in normals:                     # one plane at a time, as before
            u, v = axial._plane_basis(normal)
            spacing = 0.5 * bent_occ.pitch
            g = np.arange(-0.12, 0.12 + 0.5 * spacing, spacing)
            a, b = np.meshgrid(g, g, indexing="ij")
            pts = centre + a[..., None] * u + b[..., None] * v
            inside = bent_occ.signed_distance(pts.reshape(-1, 3)).reshape(a.shape) < 0
            labels, _ = ndimage.label(inside)
            seed = np.unravel_index(np.argmin(np.where(inside, a ** 2 + b ** 2, np.inf)),
                                    a.shape)
            want.append(np.sqrt(np.count_nonzero(labels == labels[seed]) * spacing ** 2
                                / np.pi) if inside.any() else 0.0)
        assert np.array_equal(got, np.array(want)), trial
        assert got.max() > 0.03


class _RecordingExecutor:
    """Runs each call at once in this process and records which ran "in a worker"; calls
    listed in ``fail`` raise its ``lost`` error."""
    lost = (RuntimeError,)

    def __init__(self, slots, fail=()):
        self.slots, self.fail, self.remote = slots, set(fail), []

    def submit(self, fn, *args, key=None):
        from concurrent.futures import Future
        future = Future()
        c = args[0]
        self.remote.append(c)
        if c in self.fail:
            future.set_exception(RuntimeError("worker gone"))
        else:
            future.set_result(fn(*args))
        return future

    def cancel(self, futures):
        pass


@pytest.mark.parametrize("slots, remote", [(1, [1, 3, 5]), (2, [1, 3, 5]), (3, [1, 2, 4, 5])])
def test_share_out_keeps_one_process_a_core_and_the_order(slots, remote):
    """Of every ``slots`` calls (one worker per spare core, at least one) all but one go to the
    workers; the answers come back in order whoever ran them, and without an executor all run
    here."""
    from core.workers import share_out
    here = []

    def local(c):
        here.append(c)
        return c * c

    ex = _RecordingExecutor(slots)
    out = list(share_out(ex, lambda c: c * c, 6, lambda c: (c,), here=local))
    assert out == [c * c for c in range(6)]
    assert ex.remote == remote and sorted(here + remote) == list(range(6))
    assert list(share_out(None, lambda c: c + 1, 3, lambda c: (c,))) == [1, 2, 3]


def test_share_out_finishes_here_when_a_worker_is_lost():
    from core.workers import share_out
    ex = _RecordingExecutor(2, fail={3})
    out = list(share_out(ex, lambda c: -c, 6, lambda c: (c,)))
    assert out == [0, -1, -2, -3, -4, -5]
    assert ex.remote == [1, 3]          # after the loss nothing more is sent

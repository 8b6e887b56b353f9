"""The bind fitted to captured frames (core/output/bind.py and its pieces in refine.py)."""


import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from core.output import bind, refine, skinning
from core.output.bvh_export import bvh_text, check_bvh_text, solve_pose
from tests.test_refine import HEIGHT, _walk_result
from tests.lost_executor import LostExecutor

JOINT_WIDTH = 0.08          # the tube's true blend zone (logistic scale, in tube lengths)


def _tube(n_len, n_round, radius=0.12, length=2.0):
    """Closed tube along x from -length/2 to length/2 (an open grid plus two cap fans)."""
    xs = np.linspace(-length / 2, length / 2, n_len)
    angles = np.linspace(0, 2 * np.pi, n_round, endpoint=False)
    ring = np.stack([np.zeros_like(angles), radius * np.cos(angles), radius * np.sin(angles)], 1)
    verts = np.concatenate([ring + [x, 0, 0] for x in xs]
                           + [[[xs[0], 0, 0], [xs[-1], 0, 0]]])
    faces = []
    for i in range(n_len - 1):
        for j in range(n_round):
            a, b = i * n_round + j, i * n_round + (j + 1) % n_round
            faces += [[a, b, a + n_round], [b, b + n_round, a + n_round]]
    cap0, cap1 = n_len * n_round, n_len * n_round + 1
    last = (n_len - 1) * n_round
    for j in range(n_round):
        faces += [[cap0, (j + 1) % n_round, j], [cap1, last + j, last + (j + 1) % n_round]]
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    mesh.fix_normals()
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _true_weights(verts):
    w1 = 1.0 / (1.0 + np.exp(-verts[:, 0] / JOINT_WIDTH))
    return np.stack([1.0 - w1, w1], axis=1)


def _bends(angles):
    """Motions (F, 2, ...) of two bones meeting at the origin: bone 1 turned by each angle
    (degrees) about z, bone 0 still."""
    rot = np.tile(np.eye(3), (len(angles), 2, 1, 1))
    rot[:, 1] = Rotation.from_euler("z", np.asarray(angles, float)[:, None], degrees=True).as_matrix()
    return rot, np.zeros((len(angles), 2, 3))


def test_bone_fit_recovers_rigid_motions_and_roll():
    """Skinning decomposition's bone update: free rigid motions of blended vertices come back
    exactly; the roll-only fit turns bones about their axes and moves no head."""
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(300, 3))
    weights = np.zeros((300, 2))
    weights[:150, 0] = weights[150:, 1] = 1.0
    weights[130:170] = 0.5
    rot = Rotation.random(2, random_state=1).as_matrix()
    trans = rng.normal(size=(2, 3))
    targets = refine.skin(verts, weights, rot, trans)
    r, t = np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3))
    for _ in range(30):
        r, t = refine.fit_bone_motions(verts, weights, r, t, targets)
    assert np.allclose(r, rot, atol=1e-6) and np.allclose(t, trans, atol=1e-6)

    heads = np.array([[0.0, 0, 0], [1.0, 0.5, 0]])
    axes = np.array([[0.0, 0, 1], [1.0, 0, 0]])
    turn = Rotation.from_rotvec(axes * np.array([[0.4], [-0.7]])).as_matrix()
    targets = refine.skin(verts, weights, turn, heads - np.einsum("bij,bj->bi", turn, heads))
    targets[::7] = np.nan                                   # vertices without a target
    r, t = refine.fit_bone_motions(verts, weights, np.tile(np.eye(3), (2, 1, 1)),
                                   np.zeros((2, 3)), targets, mode="twist", heads=heads,
                                   axes=axes, sweeps=30)
    assert np.allclose(r, turn, atol=1e-6)
    assert np.allclose(np.einsum("bij,bj->bi", r, heads) + t, heads, atol=1e-9)
    angles = bind.twist_angles(r[None], np.tile(np.eye(3), (1, 2, 1, 1)), axes[None], [0, 1])
    assert angles[0] == pytest.approx([0.4, -0.7], abs=1e-6)


def test_refinement_recovers_known_weights_without_correspondence():
    """A tube skinned with known weights across a joint, bent on a few frames; the captured
    surfaces are a differently tessellated tube posed with those weights (no vertex of the
    rest mesh has a counterpart). From a hard split in the wrong place, the refined weights
    come back close to the true ones."""
    verts, faces = _tube(61, 20)
    truth = _true_weights(verts)
    angles = [-70, -40, 40, 70, 90]
    rot, trans = _bends(angles)
    c_verts, c_faces = _tube(83, 27)
    c_truth = _true_weights(c_verts)
    surfaces = [trimesh.Trimesh(refine.skin(c_verts, c_truth, rot[f], trans[f]), c_faces,
                                process=False) for f in range(len(angles))]
    start = np.stack([verts[:, 0] < 0.25, verts[:, 0] >= 0.25], axis=1).astype(float)
    refined = refine.refine_weights(verts, faces, start, rot, trans, surfaces, height=2.0,
                                    iterations=8, samples=20000)
    near = np.abs(verts[:, 0]) < 0.4                       # the joint and the wrong split
    before = np.abs(start - truth)[near, 1].mean()
    after = np.abs(refined - truth)[near, 1].mean()
    assert after < 0.35 * before, (before, after)          # measured 0.32 -> 0.08
    assert after < 0.1
    assert np.all(refined >= 0) and np.allclose(refined.sum(axis=1), 1.0)


def test_segmentation_reads_the_rigid_parts_off_the_surfaces():
    """Each vertex goes to the bone that carries it onto the captured surfaces: on the bent
    tube, the vertices away from the joint land on their true bone whatever the distance rule
    would say (here the rest distances are swapped: the nearest bone is the wrong one)."""
    verts, faces = _tube(61, 20)
    rot, trans = _bends([-60, 45, 80])
    truth = _true_weights(verts)
    surfaces = [trimesh.Trimesh(refine.skin(verts, truth, rot[f], trans[f]), faces,
                                process=False) for f in range(3)]
    clouds = [refine._surface_samples(s, 20000, seed=f) for f, s in enumerate(surfaces)]
    trees = [refine.cKDTree(c[0]) for c in clouds]
    dist = skinning.segment_distances(verts, np.array([[-1.0, 0, 0], [0, 0, 0]]),
                                      np.array([[0.0, 0, 0], [1, 0, 0]]))[:, ::-1]
    weights = bind.segment_by_motion(verts, faces, rot, trans, clouds, trees, 2.0, dist,
                                     steps=0)
    away = np.abs(verts[:, 0]) > 0.15
    assert np.mean(weights[away].argmax(axis=1) == truth[away].argmax(axis=1)) > 0.98
    # Screened: both bones measured on the first frame only, each vertex's best one alone on
    # the others -- the first frame (-60 degrees) already tells the parts apart.
    screened = bind.segment_by_motion(verts, faces, rot, trans, clouds, trees, 2.0, dist,
                                      steps=0, screen=3, keep=1)
    assert np.mean(screened[away].argmax(axis=1) == truth[away].argmax(axis=1)) > 0.98


def test_fitted_roll_is_what_the_exported_armature_carries():
    """The roll the bind fits goes into ``extras['twist']``: solve_pose (the armature's, the
    BVH's and the FBX's rotations) then returns the fitted rotations, the joints stay where
    they were, and the BVH's own check still reproduces them."""
    result, _ = _walk_result(12)
    pose, rot, trans = refine.bone_motions(result)
    bones = refine.twist_bones(result.parents, pose)
    assert len(bones) > 0
    axes = bind.bone_axes(pose, rot)
    angles = np.radians(25.0) * np.sin(np.arange(12)[:, None] * 0.7 + np.arange(len(bones)))
    angles[pose.rest_index] = 0.0
    rot2, trans2 = bind.with_twist(rot, trans, pose.head, axes, angles, bones)
    positions = np.array(result.positions, copy=True)
    result.extras["twist"] = bind.twist_extras(result, pose, rot2, bones)
    again = solve_pose(result)
    assert np.allclose(again.rotation, rot2, atol=1e-9)
    assert np.allclose(again.rest_matrix, pose.rest_matrix, atol=1e-9)
    assert np.array_equal(result.positions, positions)
    check_bvh_text(bvh_text(result), result)                # raises if a joint moves


def test_bind_of_a_synthetic_capture_holds():
    """The whole bind on the synthetic walk (marching cubes per frame: no correspondence):
    the bound mesh stays close to frames it was not fitted to, no face tears, the joints do
    not move and the returned motions are the ones the result with the new twist gives. The
    roll is fitted on every second frame, so the scored frames carry interpolated roll."""
    from core.synthetic import body
    result, canonical = _walk_result(16)
    shape = body.Body(HEIGHT, voxel=HEIGHT / 40)
    rest = shape.mesh(canonical[0])
    positions = np.array(result.positions, copy=True)
    steps = bind.fit_bind(result, rest, lambda f: shape.mesh(canonical[f - 1]),
                          fit_frames=[1, 5, 9, 13], height=HEIGHT, roll_every=2)
    messages = []
    while True:
        try:
            done, total, message = next(steps)
            messages.append(message)
            assert 0 < done <= total
        except StopIteration as stop:
            weights, twist, rot, trans, verts = stop.value
            break
    assert len(messages) >= 16
    assert np.all(weights >= 0) and np.allclose(weights.sum(axis=1), 1.0)
    result.extras["twist"] = twist
    assert np.allclose(refine.bone_motions(result)[1], rot, atol=1e-9)
    assert np.array_equal(result.positions, positions)
    assert verts.shape == np.shape(rest.vertices)
    for f in (3, 7, 11, 15):                                 # frames not among the fitted
        posed = refine.skin(verts, weights, rot[f], trans[f])
        mesh = trimesh.Trimesh(posed, rest.faces, process=False)
        assert refine.chamfer(mesh, shape.mesh(canonical[f]), samples=4000) / HEIGHT < 0.015
        assert refine.stretched_faces(rest.faces, verts, posed)[1].max() < 3.0


def test_roll_fit_of_many_frames_at_once_is_the_per_frame_fit():
    """fit_twists (all frames in one set of array operations) gives what fit_bone_motions'
    roll update gives frame by frame, bones in the same order, including frames where targets
    are missing; with exact targets it recovers the roll."""
    rng = np.random.default_rng(3)
    n_v, n_b, n_f = 400, 3, 4
    verts = rng.normal(size=(n_v, 3))
    weights = rng.random((n_v, n_b))
    weights[weights < 0.4] = 0.0
    weights[weights.sum(axis=1) == 0, 0] = 1.0
    weights /= weights.sum(axis=1, keepdims=True)
    rot = Rotation.random(n_f * n_b, random_state=4).as_matrix().reshape(n_f, n_b, 3, 3)
    trans = rng.normal(size=(n_f, n_b, 3))
    heads = rng.normal(size=(n_f, n_b, 3))
    axes = rng.normal(size=(n_f, n_b, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    targets = rng.normal(size=(n_f, n_v, 3))
    targets[:, ::5] = np.nan
    targets[2] = np.nan                                   # a frame with no target at all
    order = [2, 0, 1]
    r_all, t_all = refine.fit_twists(verts, weights, rot, trans, targets, heads, axes, order)
    for f in range(n_f):
        r, t = refine.fit_bone_motions(verts, weights, rot[f], trans[f], targets[f],
                                       mode="twist", heads=heads[f], axes=axes[f], bones=order)
        assert np.allclose(r_all[f], r, atol=1e-12) and np.allclose(t_all[f], t, atol=1e-12)
    assert np.array_equal(r_all[2], rot[2])

    # Exact targets from a known roll about each bone's axis through its head come back.
    angles = rng.uniform(-0.6, 0.6, size=(n_f, n_b))
    turned, moved = bind.with_twist(rot, trans, heads, axes, angles, range(n_b))
    exact = refine.pose_frames(verts, weights, turned, moved)
    r, t = rot, trans
    for _ in range(40):
        r, t = refine.fit_twists(verts, weights, r, t, exact, heads, axes, range(n_b))
    assert bind.twist_angles(r, rot, axes, np.arange(n_b)) == pytest.approx(angles, abs=1e-6)


def test_posing_and_normals_of_many_frames():
    """pose_frames is skin() frame by frame; _vertex_normals of the posed frames point where
    trimesh's do (the bind uses only their sides)."""
    verts, faces = _tube(21, 12)
    weights = _true_weights(verts)
    rot, trans = _bends([-50, 30, 80])
    trans = trans + [0.3, -0.2, 0.5]
    posed = refine.pose_frames(verts, weights, rot, trans)
    normals = refine._vertex_normals(posed, faces)
    for f in range(3):
        assert np.allclose(posed[f], refine.skin(verts, weights, rot[f], trans[f]), atol=1e-12)
        reference = trimesh.Trimesh(posed[f], faces, process=False).vertex_normals
        assert np.allclose(np.linalg.norm(normals[f], axis=1), 1.0)
        assert np.min(np.einsum("vc,vc->v", normals[f], reference)) > 0.9


def test_batched_nonnegative_least_squares_matches_scipy():
    """nnls_normal (from the normal equations, as the weight fit builds them) gives scipy's
    nnls on nearly collinear columns (a vertex carried by neighbouring bones) with a small
    ridge, active constraints included."""
    from scipy.optimize import nnls
    rng = np.random.default_rng(6)
    n, rows, k = 300, 60, 8
    a = rng.normal(size=(n, rows, 1)) + 0.01 * rng.normal(size=(n, rows, k))
    a = np.concatenate([a, 1e-3 * np.broadcast_to(np.eye(k), (n, k, k))], axis=1)
    b = rng.normal(size=(n, rows + k))
    expected = np.array([nnls(a[i], b[i])[0] for i in range(n)])
    got = refine.nnls_normal(np.matmul(np.swapaxes(a, 1, 2), a), np.einsum("nrk,nr->nk", a, b))
    assert np.count_nonzero(expected == 0) > n              # constraints are active
    assert np.all(got >= 0)
    assert np.allclose(got, expected, atol=1e-8)


def test_point_to_plane_weight_fit_ignores_a_slide_along_the_surface():
    """Targets on the true posed surface but slid along it (the nearest point of a capture
    without correspondence): the point-to-plane fit (``tangential`` 0) recovers the true
    weights, the point-to-point fit is pulled off them by the slide. Checked where the plane
    sees the weights: where the two bones carry a vertex apart across the surface on some
    frame (at the joint's crease they carry it apart along the surface only, and there the
    prior decides)."""
    verts, faces = _tube(31, 12)
    truth = _true_weights(verts)
    rot, trans = _bends([-60, -30, 30, 60, 80])
    posed = refine.pose_frames(verts, truth, rot, trans)                   # (F, V, 3)
    normals = refine._vertex_normals(posed, faces)
    rng = np.random.default_rng(3)
    slide = np.cross(normals, rng.normal(size=normals.shape))
    slide *= 0.05 / np.linalg.norm(slide, axis=-1, keepdims=True)          # 5% of the length
    targets = posed + slide
    start = np.stack([verts[:, 0] < 0.25, verts[:, 0] >= 0.25], axis=1).astype(float)
    cand = np.tile(np.arange(2), (len(verts), 1))
    apart = np.einsum("fbij,vj->fvbi", rot, verts) + trans[:, None]        # (F, V, 2, 3)
    apart = apart[:, :, 1] - apart[:, :, 0]
    across = np.abs(np.sum(apart * normals, axis=-1)) / np.maximum(
        np.linalg.norm(apart, axis=-1), 1e-12)
    near = (np.abs(verts[:, 0]) < 0.3) & (across.max(axis=0) > 0.3)
    errors = {}
    for tangential in (0.0, 1.0):
        fitted = refine._fit_weights(verts, start, cand, rot, trans, targets, 0.02 * 2.0,
                                     3.0, 1e-4, target_normals=normals, tangential=tangential)
        errors[tangential] = np.abs(fitted - truth)[near, 1].mean()
    assert errors[0.0] < 0.01, errors                  # the slide is orthogonal to the normal
    assert errors[1.0] > 5 * errors[0.0], errors


def test_point_to_plane_refinement_converges_in_fewer_rounds():
    """The tube of the test above without correspondence (another tessellation captured): in
    three rounds the point-to-plane fit gets closer to the true weights than point-to-point."""
    verts, faces = _tube(61, 20)
    truth = _true_weights(verts)
    rot, trans = _bends([-70, -40, 40, 70, 90])
    c_verts, c_faces = _tube(83, 27)
    surfaces = [trimesh.Trimesh(refine.skin(c_verts, _true_weights(c_verts), rot[f], trans[f]),
                                c_faces, process=False) for f in range(len(rot))]
    start = np.stack([verts[:, 0] < 0.25, verts[:, 0] >= 0.25], axis=1).astype(float)
    near = np.abs(verts[:, 0]) < 0.4
    errors = {}
    for tangential in (0.0, 1.0):
        refined = refine.refine_weights(verts, faces, start, rot, trans, surfaces, height=2.0,
                                        iterations=3, samples=20000, tangential=tangential)
        errors[tangential] = np.abs(refined - truth)[near, 1].mean()
    assert errors[0.0] < 0.8 * errors[1.0], errors


def test_surface_targets_return_the_normals_of_the_points_they_pick():
    """The point-to-plane fit takes each target's own surface normal: the normal of the cloud
    point picked (agreeing with the vertex's), NaN where no point is within reach."""
    verts, faces = _tube(21, 10)
    cloud = (verts.copy(), refine._vertex_normals(verts, faces))
    tree = cKDTree(cloud[0])
    posed = verts + 0.01 * cloud[1]                                         # pushed outward
    posed[0] += 10.0                                                         # out of reach
    targets, normals = refine.surface_targets(posed, faces, cloud, tree, limit=0.1,
                                              return_normals=True)
    found = np.isfinite(targets[:, 0])
    assert not found[0] and np.isnan(normals[0]).all()
    idx = tree.query(targets[found])[1]
    assert np.allclose(normals[found], cloud[1][idx])
    mesh_normals = refine._vertex_normals(posed, faces)
    assert np.all(np.sum(normals[found] * mesh_normals[found], axis=1) > 0)


def test_rest_shape_fit_brings_back_a_misplaced_rest_surface():
    """fit_rest_shape: frames posed from a rest shape that the given rest mesh misses by a known
    bump along its normals (a sleeve lying out on every frame but the rest one) bring the rest
    shape back to it, each vertex moved along its normal (smoothed with its neighbours') or
    freely; a strong pull toward the given positions keeps them."""
    verts, faces = _tube(40, 24)
    weights = _true_weights(verts)
    normals = refine._vertex_normals(verts, faces)
    bump = 0.03 * np.exp(-((verts[:, 0] - 0.5) / 0.25) ** 2)
    true_rest = verts + bump[:, None] * normals
    rot, trans = _bends([0, 25, 50, 75])
    clouds, trees = [], []
    for f in range(len(rot)):
        posed = refine.skin(true_rest, weights, rot[f], trans[f])
        cloud = refine._surface_samples(trimesh.Trimesh(posed, faces, process=False), 20000, f)
        clouds.append(cloud)
        trees.append(cKDTree(cloud[0]))
    fitted = refine.fit_rest_shape(verts, faces, weights, rot, trans, clouds, trees, height=2.0,
                                   rounds=4, prior=0.1)
    miss_before = np.linalg.norm(true_rest - verts, axis=1)
    miss_after = np.linalg.norm(true_rest - fitted, axis=1)
    on_bump = bump > 0.5 * bump.max()
    assert miss_after[on_bump].mean() < 0.25 * miss_before[on_bump].mean()
    assert miss_after.mean() < 0.35 * miss_before.mean()
    step = fitted - verts
    along = np.abs(np.einsum("vi,vi->v", step, normals))
    across = np.linalg.norm(np.cross(step, normals), axis=1)
    assert across[on_bump].mean() < 0.1 * along[on_bump].mean()        # smoothed normal steps
    free = refine.fit_rest_shape(verts, faces, weights, rot, trans, clouds, trees, height=2.0,
                                 rounds=4, prior=0.1, along_normal=False)
    assert np.linalg.norm(true_rest - free, axis=1)[on_bump].mean() < \
        0.25 * miss_before[on_bump].mean()
    held = refine.fit_rest_shape(verts, faces, weights, rot, trans, clouds, trees, height=2.0,
                                 rounds=4, prior=1e3)
    assert np.linalg.norm(held - verts, axis=1).max() < 0.05 * bump.max()


def _drain(steps):
    while True:
        try:
            next(steps)
        except StopIteration as stop:
            return stop.value


def test_roll_chunks_in_workers_give_the_serial_bind(monkeypatch):
    """The roll's chunks of frames run in a pool's workers, which load their own frames
    (``core.pipeline.FrameLoader`` of an in-memory capture): the serial bind's weights, twist
    and motions; a pool that fails is finished here."""
    from core.capture.meshes import MeshArraysCapture
    from core.pipeline import FrameLoader
    from core.synthetic import body
    from core.workers import LocalExecutor, process_pool

    result, canonical = _walk_result(12)
    shape = body.Body(HEIGHT, voxel=HEIGHT / 40)
    meshes = [shape.mesh(canonical[f - 1]) for f in result.frames]
    capture = MeshArraysCapture(result.frames, [m.vertices for m in meshes],
                                [m.faces for m in meshes])
    load = FrameLoader(capture)
    rest = load(1)
    monkeypatch.setattr(bind, "ROLL_CHUNK", 2)                 # three chunks of roll frames

    def run(executor=None):
        return _drain(bind.fit_bind(result, rest, load, fit_frames=[1, 5, 9], height=HEIGHT,
                                    roll_every=2, iterations=2, executor=executor))

    serial = run()
    pool = LocalExecutor(process_pool(2))
    try:
        pooled = run(pool)
    finally:
        pool.close()
    lost = LostExecutor()
    rescued = run(lost)
    assert lost.submitted == 1             # the first loss: the rest run here
    assert serial[1] is not None
    for got in (pooled, rescued):
        for a, b in zip(got, serial):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    # the roll was fitted: the twist differs from the one the result had before (none)
    assert np.abs(serial[1]).max() > 0

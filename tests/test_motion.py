"""Tests of core.kinematics.motion: one fixed skeleton fitted to every frame (sec. 2.5)."""


import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.kinematics import motion
from core.errors import InputError
from tests.lost_executor import LostExecutor

BVH = "tests/data/cmu_131_01.bvh"
HEIGHT = 1.75


def _parse_bvh(path, start=120, every=4, count=90):
    """Minimal BVH reader (core/bvh.py is another module's job): world joint positions, Z up."""
    tok = open(path).read().split()
    i = 0
    names, parents, offsets, chans, stack = [], [], [], [], []
    cur = -1
    while tok[i] != "MOTION":
        t = tok[i]
        if t in ("ROOT", "JOINT", "End"):
            names.append(tok[i + 1] if t != "End" else names[stack[-1]] + "_end")
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            chans.append([])
            cur = len(names) - 1
            i += 2
        elif t == "{":
            stack.append(cur)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            offsets[stack[-1]] = [float(v) for v in tok[i + 1:i + 4]]
            i += 4
        elif t == "CHANNELS":
            n = int(tok[i + 1])
            chans[stack[-1]] = tok[i + 2:i + 2 + n]
            i += 2 + n
        else:
            i += 1
    nf = int(tok[i + 2])
    data = np.array(tok[i + 6:], float).reshape(nf, -1)[start:start + every * count:every]
    F, J = len(data), len(names)
    pos = np.zeros((F, J, 3))
    rot = [None] * J
    col = 0
    off = np.array(offsets)
    for j in range(J):
        vals = data[:, col:col + len(chans[j])]
        col += len(chans[j])
        tr = np.zeros((F, 3))
        order, ang = "", []
        for k, c in enumerate(chans[j]):
            if c.endswith("position"):
                tr[:, "XYZ".index(c[0])] = vals[:, k]
            else:
                order += c[0]
                ang.append(vals[:, k])
        local = Rotation.from_euler(order, np.stack(ang, 1), degrees=True) if order \
            else Rotation.identity(F)
        p = parents[j]
        if p < 0:
            pos[:, j] = tr + off[j]
            rot[j] = local
        else:
            pos[:, j] = pos[:, p] + rot[p].apply(off[j] + tr)
            rot[j] = rot[p] * local
    pos = np.stack([pos[..., 0], -pos[..., 2], pos[..., 1]], -1)   # Y up -> Z up
    # merge joints that coincide with their parent (zero offsets)
    keep, newpar, mapping = [], [], {}
    for j, p in enumerate(parents):
        if p >= 0 and np.linalg.norm(pos[:, j] - pos[:, p], axis=-1).max() < 1e-6:
            mapping[j] = mapping[p]
            continue
        mapping[j] = len(keep)
        newpar.append(-1 if p < 0 else mapping[p])
        keep.append(j)
    pos = pos[:, keep]
    pos *= HEIGHT / (pos[0, :, 2].max() - pos[0, :, 2].min())
    return [names[k] for k in keep], np.array(newpar), pos


@pytest.fixture(scope="module")
def clip():
    return _parse_bvh(BVH)


def fit_free(*args, **kwargs):
    """The fit with every segment turning on its own: the clip's branching joints are not rigid
    (the BVH's zero-offset helpers it merges, lowerback and the collars, rotate), so a rigid fit
    could not reproduce it exactly."""
    return motion.fit_motion(*args, rigid=False, **kwargs)


@pytest.fixture(scope="module")
def noisy_fit(clip):
    names, parents, truth = clip
    rng = np.random.default_rng(1)
    noisy = truth + rng.normal(0.0, 0.015, truth.shape)
    return noisy, fit_free(parents, noisy), fit_free(parents, noisy,
                                                                        smoothing=0)


def _segment_lengths(parents, pos):
    nr = np.flatnonzero(parents >= 0)
    return nr, np.linalg.norm(pos[:, nr] - pos[:, parents[nr]], axis=-1)


def test_lengths_constant_and_positions_are_forward_kinematics(clip, noisy_fit):
    names, parents, truth = clip
    _, fit, _ = noisy_fit
    nr, seg = _segment_lengths(parents, fit.positions)
    assert np.allclose(seg, fit.lengths[nr][None], atol=1e-9)
    fk = motion.forward_kinematics(parents, fit.root, fit.directions, fit.lengths)
    assert np.array_equal(fk, fit.positions)
    # the lengths are the true ones within a few millimetres despite 1.5 cm noise
    _, true_seg = _segment_lengths(parents, truth)
    assert np.abs(fit.lengths[nr] - true_seg[0]).max() < 0.012
    assert fit.lengths[parents < 0] == 0


def test_noisy_motion_fitted_closer_to_truth(clip, noisy_fit):
    names, parents, truth = clip
    noisy, fit, raw_fit = noisy_fit
    e_raw = np.linalg.norm(noisy - truth, axis=-1).mean()
    e_nosmooth = np.linalg.norm(raw_fit.positions - truth, axis=-1).mean()
    e_fit = np.linalg.norm(fit.positions - truth, axis=-1).mean()
    assert e_fit < 0.7 * e_raw
    assert e_fit < 0.85 * e_nosmooth
    # the noise estimate finds the 1.5 cm per coordinate (fitting removes a little of it)
    assert 0.008 < np.median(fit.noise) < 0.02


def test_smoothing_has_no_lag(clip, noisy_fit):
    names, parents, truth = clip
    _, fit, _ = noisy_fit
    speed = np.linalg.norm(np.diff(truth, axis=0), axis=-1).mean(0)
    fast = np.argsort(speed)[-6:]
    for j in fast:
        vt = np.diff(truth[:, j], axis=0)
        vf = np.diff(fit.positions[:, j], axis=0)
        vt = vt - vt.mean(0)
        vf = vf - vf.mean(0)
        shifts = range(-4, 5)
        cc = [np.sum(vt[max(0, s):len(vt) + min(0, s)] * vf[max(0, -s):len(vf) - max(0, s)])
              for s in shifts]
        assert list(shifts)[int(np.argmax(cc))] == 0, names[j]


def test_clean_motion_left_nearly_untouched(clip):
    names, parents, truth = clip
    fit = fit_free(parents, truth)
    err = np.linalg.norm(fit.positions - truth, axis=-1)
    assert err.mean() < 0.003
    assert np.percentile(err, 99) < 0.01
    exact = fit_free(parents, truth, smoothing=0)
    assert np.abs(exact.positions - truth).max() < 1e-6


def test_noise_in_part_of_the_sequence_only(clip):
    names, parents, truth = clip
    rng = np.random.default_rng(4)
    noisy = truth.copy()
    noisy[45:] += rng.normal(0.0, 0.015, noisy[45:].shape)
    fit = fit_free(parents, noisy)
    err = np.linalg.norm(fit.positions - truth, axis=-1)
    raw = np.linalg.norm(noisy - truth, axis=-1)
    assert err[:40].mean() < 0.004                  # clean part nearly untouched
    assert err[50:].mean() < 0.7 * raw[50:].mean()  # noisy part denoised


def test_missing_joints_filled_plausibly(clip):
    names, parents, truth = clip
    rng = np.random.default_rng(2)
    noisy = truth + rng.normal(0.0, 0.005, truth.shape)
    w = np.ones(truth.shape[:2])
    elbow = names.index("LeftElbow")
    wrist = names.index("LeftWrist")
    knee = names.index("RightKnee")
    w[30:38, elbow] = 0            # elbow unseen while the wrist is seen
    w[50:56, [wrist] + [j for j in range(len(names)) if parents[j] == wrist]] = 0
    w[10:14, knee] = 0
    w[rng.random(w.shape) < 0.05] = 0
    noisy[w == 0] = np.nan
    fit = fit_free(parents, noisy, w)
    assert fit.filled.sum() == (w == 0).sum() + fit.rejected.sum()
    assert fit.rejected.sum() <= 3
    err = np.linalg.norm(fit.positions - truth, axis=-1)
    assert np.all(np.isfinite(fit.positions))
    assert err[w == 0].mean() < 0.03
    assert err[30:38, elbow].max() < 0.05
    assert err[10:14, knee].max() < 0.05
    nr, seg = _segment_lengths(parents, fit.positions)
    assert np.allclose(seg, fit.lengths[nr][None], atol=1e-9)
    assert np.isnan(fit.joint_residuals[w == 0]).all()


def test_outliers_do_not_move_the_skeleton(clip):
    names, parents, truth = clip
    rng = np.random.default_rng(3)
    bad = truth.copy()
    frames = rng.choice(len(truth), 8, replace=False)
    joints = rng.choice(len(names), 8)
    bad[frames, joints] += rng.normal(0.0, 0.3, (8, 3))
    fit = fit_free(parents, bad)
    _, true_seg = _segment_lengths(parents, truth)
    nr = np.flatnonzero(parents >= 0)
    assert np.abs(fit.lengths[nr] - true_seg[0]).max() < 2e-3
    err = np.linalg.norm(fit.positions - truth, axis=-1)
    assert err[frames, joints].mean() < 0.06
    assert np.median(err) < 0.005


def test_one_frame_limb_jumps_are_set_aside(clip, noisy_fit):
    names, parents, truth = clip
    _, fit, _ = noisy_fit
    assert not fit.rejected.any()                   # plain noise is no spike
    # a whole arm jumps 12 cm for one frame, a few times (as a mis-deformed incoherent frame)
    arm = [names.index(n) for n in names if n.startswith(("LeftElbow", "LeftWrist", "LFingers",
                                                         "LThumb"))]
    bad = truth.copy()
    frames = [12, 40, 41 + 20, 77]
    for f in frames:
        bad[f, arm] += (0.0, 0.12, 0.0)
    fit = fit_free(parents, bad)
    assert fit.rejected[frames][:, arm].mean() > 0.7
    assert fit.rejected.sum() <= len(frames) * len(arm)
    err = np.linalg.norm(fit.positions - truth, axis=-1)[frames][:, arm].mean()
    kept = fit_free(parents, bad, despike=None)
    err_kept = np.linalg.norm(kept.positions - truth, axis=-1)[frames][:, arm].mean()
    assert err < 0.01 and err < 0.3 * err_kept


def test_rotations_unit_continuous_and_reproduce_bones(clip, noisy_fit):
    names, parents, truth = clip
    _, fit, _ = noisy_fit
    q = fit.rotations
    F, J = q.shape[:2]
    assert q.shape == (F, J, 4)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    assert np.all(np.sum(q[1:] * q[:-1], -1) > 0)             # no sign flips
    assert np.allclose(q[fit.rest_frame], [1, 0, 0, 0], atol=1e-9)
    rest = fit.rest_positions
    assert np.allclose(rest, fit.positions[fit.rest_frame])
    # each rotation turns the bone's rest offset into its current offset
    for j in range(J):
        kids = np.flatnonzero(parents == j)
        if len(kids) == 0:
            continue
        R = Rotation.from_quat(q[:, j], scalar_first=True)
        cur = fit.positions[:, kids] - fit.positions[:, j:j + 1]
        moved = np.stack([R.apply(rest[c] - rest[j]) for c in kids], 1)
        assert np.allclose(moved[:, 0], cur[:, 0], atol=1e-6)    # exact along the bone
        if len(kids) > 1:
            # the roll follows the other children: better than the bare shortest arc
            err = np.linalg.norm(moved[:, 1:] - cur[:, 1:], axis=-1).mean()
            assert err < 0.05


def test_rotations_without_flip_for_a_spinning_bone():
    parents = np.array([-1, 0, 1])
    t = np.linspace(0, 4 * np.pi, 200)
    d1 = np.stack([np.cos(t), np.sin(t), 0 * t], -1)
    d2 = np.stack([np.cos(2 * t), np.sin(2 * t), 0 * t], -1)
    d = np.stack([np.tile([0, 0, 1.0], (200, 1)), d1, d2], 1)
    pos = motion.forward_kinematics(parents, np.zeros(3), d, [0, 1.0, 0.5])
    q = motion.bone_rotations(parents, pos, pos[0], 0)
    assert np.all(np.sum(q[1:] * q[:-1], -1) > 0)
    R = Rotation.from_quat(q[:, 1], scalar_first=True)
    assert np.allclose(R.apply(pos[0, 2] - pos[0, 1]), pos[:, 2] - pos[:, 1], atol=1e-9)


def _capsule_sdf(a, b, radius):
    """Signed distance of the union of capsules a[k]-b[k] (negative inside)."""
    def sdf(p):
        ab = b - a
        t = np.clip(np.einsum("nka,ka->nk", p[:, None] - a[None], ab) / np.sum(ab * ab, 1), 0, 1)
        c = a[None] + t[..., None] * ab[None]
        return np.linalg.norm(p[:, None] - c, axis=-1).min(1) - radius
    return sdf


def test_bones_kept_inside_the_body():
    # shoulder-elbow-wrist with the wrist still and the bent arm turning about the shoulder-wrist
    # line; the elbow is unseen after frame 10, so only the body tells where it went
    F = 30
    phi = np.linspace(0.0, 1.2, F)
    sh = np.zeros((F, 3))
    wr = np.tile([0.45, 0.0, 0.0], (F, 1))
    cx = (0.3 ** 2 - 0.25 ** 2 + 0.45 ** 2) / (2 * 0.45)
    rad = np.sqrt(0.3 ** 2 - cx ** 2)
    el = np.stack([np.full(F, cx), rad * np.cos(phi), rad * np.sin(phi)], -1)
    truth = np.stack([sh, el, wr], 1)
    parents = np.array([-1, 0, 1])
    w = np.ones((F, 3))
    w[10:, 1] = 0
    targets = truth.copy()
    targets[10:, 1] = np.nan
    inside = [_capsule_sdf(truth[f, :2], truth[f, 1:], 0.03) for f in range(F)]
    free = motion.fit_motion(parents, targets, w, smoothing=0)
    held = motion.fit_motion(parents, targets, w, inside=inside, smoothing=0)
    e_free = np.linalg.norm(free.positions[10:, 1] - truth[10:, 1], axis=-1)
    e_held = np.linalg.norm(held.positions[10:, 1] - truth[10:, 1], axis=-1)
    assert e_free.max() > 0.08           # the prior alone keeps the old elbow
    assert e_held.max() < 0.04          # within the 3 cm body radius of the true elbow
    assert np.nanmax(held.outside) < 0.005
    assert np.all(np.isnan(free.outside))
    nr, seg = _segment_lengths(parents, held.positions)
    assert np.allclose(seg, held.lengths[nr][None], atol=1e-9)
    # with the default smoothing too
    held_s = motion.fit_motion(parents, targets, w, inside=inside)
    assert np.linalg.norm(held_s.positions[10:, 1] - truth[10:, 1], axis=-1).max() < 0.04
    # a voxel occupancy (the pipeline's body test): its distance fields are released after use
    from core.shape.frames import Occupancy
    pitch = 0.01
    origin = np.array([-0.1, -0.25, -0.25])
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in (70, 50, 50)], indexing="ij"), -1)
    pts = origin + pitch * idx.reshape(-1, 3)
    occ = [Occupancy(origin, pitch, (inside[f](pts) < 0).reshape(70, 50, 50)) for f in range(F)]
    held_o = motion.fit_motion(parents, targets, w, inside=occ, smoothing=0)
    assert np.linalg.norm(held_o.positions[10:, 1] - truth[10:, 1], axis=-1).max() < 0.045
    assert all(o._sdf is None for o in occ)
    # a boolean containment test works too (coarser)
    contains = [lambda p, f=f: inside[f](p) < 0 for f in range(F)]
    held_b = motion.fit_motion(parents, targets, w, inside=contains, smoothing=0)
    e_b = np.linalg.norm(held_b.positions[10:, 1] - truth[10:, 1], axis=-1)
    assert e_b.max() < 0.05


def test_bad_input_is_reported():
    with pytest.raises(InputError):
        motion.fit_motion([-1, -1], np.zeros((3, 2, 3)))
    with pytest.raises(InputError):
        motion.fit_motion([-1, 0], np.zeros((3, 3, 3)))
    with pytest.raises(InputError):
        motion.fit_motion([-1, 0], np.zeros((3, 2, 3)), np.zeros((3, 2)))
    with pytest.raises(InputError):
        motion.topological_order([1, 0, -1])


def test_forward_kinematics_single_pose_and_fill():
    parents = [-1, 0, 1, 0]
    d = np.array([[0, 0, 1], [0, 0, 2], [1, 0, 0], [0, -3, 0]], float)
    p = motion.forward_kinematics(parents, [1, 1, 1], d, [0, 0.5, 0.2, 0.1])
    assert np.allclose(p, [[1, 1, 1], [1, 1, 1.5], [1.2, 1, 1.5], [1, 0.9, 1]])
    a = np.array([1.0, 0, 0])
    b = np.array([0, 1.0, 0])
    dirs = np.zeros((5, 1, 3))
    dirs[0, 0] = a
    dirs[4, 0] = b
    known = np.array([[True], [False], [False], [False], [True]])
    out = motion.fill_directions(dirs, known)
    angles = np.arctan2(out[:, 0, 1], out[:, 0, 0])
    assert np.allclose(angles, np.linspace(0, np.pi / 2, 5))


def test_rotations_take_their_roll_from_twist_vectors():
    parents = np.array([-1, 0])
    F = 50
    ang = np.linspace(0, 3 * np.pi, F)                 # the bone rolls about itself
    pos = np.zeros((F, 2, 3))
    pos[:, 1] = (0, 0, 1.0)
    twist = np.zeros((F, 2, 3))
    twist[:, 0] = np.stack([np.cos(ang), np.sin(ang), 0 * ang], -1)
    q = motion.bone_rotations(parents, pos, pos[0], 0, twist=twist)
    R = Rotation.from_quat(q[:, 0], scalar_first=True)
    assert np.allclose(R.apply([1.0, 0, 0]), twist[:, 0], atol=1e-9)
    assert np.allclose(R.apply([0, 0, 1.0]), [0, 0, 1.0], atol=1e-9)
    assert np.all(np.sum(q[1:, 0] * q[:-1, 0], -1) > 0)    # continuous through 3 half-turns


def test_local_rotations_compose_to_the_world_ones(noisy_fit, clip):
    names, parents, truth = clip
    _, fit, _ = noisy_fit
    ql = motion.local_rotations(parents, fit.rotations)
    assert np.all(np.sum(ql[1:] * ql[:-1], -1) > 0)
    for j in range(len(parents)):
        p = parents[j]
        Rw = Rotation.from_quat(fit.rotations[:, j], scalar_first=True)
        Rl = Rotation.from_quat(ql[:, j], scalar_first=True)
        if p >= 0:
            Rl = Rotation.from_quat(fit.rotations[:, p], scalar_first=True) * Rl
        assert np.allclose(Rl.as_matrix(), Rw.as_matrix(), atol=1e-9)
    # in a bone's own axes: B^-1 q B
    B = Rotation.random(len(parents), random_state=0).as_matrix()
    qb = motion.local_rotations(parents, fit.rotations, B)
    j = 3
    Rl = Rotation.from_quat(ql[:, j], scalar_first=True)
    Rb = Rotation.from_quat(qb[:, j], scalar_first=True)
    Bj = Rotation.from_matrix(B[j])
    assert np.allclose((Bj * Rb * Bj.inv()).as_matrix(), Rl.as_matrix(), atol=1e-9)


def test_bend_twist_follows_the_elbow_plane_and_carries_it_through_straight_frames():
    from core.kinematics.motion import bend_twist
    parents = [-1, 0, 1, 2]                       # shoulder -> elbow -> wrist -> hand tip
    frames = 10
    P = np.zeros((frames, 4, 3))
    for f in range(frames):
        bend = np.radians(60.0 if f < 5 else 0.0)
        P[f, 0] = (0.0, 0.0, 1.4)
        P[f, 1] = (0.0, 0.0, 1.1)
        P[f, 2] = P[f, 1] + 0.25 * np.array([0.0, -np.sin(bend), -np.cos(bend)])
        P[f, 3] = P[f, 2] + 0.4 * (P[f, 2] - P[f, 1])
    twist = bend_twist(parents, P)
    np.testing.assert_allclose(twist[:, 0], np.tile([0.0, -1.0, 0.0], (frames, 1)), atol=1e-9)
    bone = P[:, 1] - P[:, 0]
    assert np.allclose(np.sum(twist[:, 0] * bone, axis=1), 0.0)
    assert np.all(twist[:, 1] == 0.0) and np.all(twist[:, 3] == 0.0)


def test_mirrored_bones_take_one_length():
    """Left and right forearms observed 0.26 and 0.30 long (the right one's frames less
    trusted): with ``mirror`` both take the pooled weighted median, the left's length."""
    from core.kinematics.motion import bone_lengths
    parents = [-1, 0, 1, 0, 3]                      # root, elbow.L, hand.L, elbow.R, hand.R
    F = 10
    T = np.zeros((F, 5, 3))
    T[:, 1] = [0.3, 0.0, 0.0]
    T[:, 2] = [0.3, -0.26, 0.0]
    T[:, 3] = [-0.3, 0.0, 0.0]
    T[:, 4] = [-0.3, -0.30, 0.0]
    W = np.ones((F, 5))
    W[:, 4] = 0.5
    plain = bone_lengths(parents, T, W)
    assert np.isclose(plain[2], 0.26) and np.isclose(plain[4], 0.30)
    mirrored = bone_lengths(parents, T, W, mirror=[(2, 4), (1, 3)])
    assert np.isclose(mirrored[2], 0.26) and np.isclose(mirrored[4], 0.26)
    assert np.isclose(mirrored[1], 0.3) and np.isclose(mirrored[3], 0.3)


def test_mirror_pairs_from_names():
    from core.kinematics.integrate import mirror_pairs
    names = ["hips", "thigh.L", "thigh.R", "hand.L_end", "hand.R_end", "limb_0.L", "spine"]
    assert sorted(mirror_pairs(names)) == [(1, 2), (3, 4)]


def _rigid_pelvis_motion(F=40, seed=3):
    """A pelvis (root with a spine and two hips as one rigid part) walking and turning, with
    swinging legs: the truth of a skeleton whose branching joint is rigid."""
    parents = np.array([-1, 0, 0, 0, 2, 3, 1, 6, 6, 6])
    #   0 hips, 1 spine, 2 hip.L, 3 hip.R, 4 knee.L, 5 knee.R, 6 chest, 7 neck, 8/9 shoulders
    offsets = np.array([[0, 0, 0], [0, -0.02, 0.12], [0.09, 0.01, -0.05], [-0.09, 0.01, -0.05],
                        [0, 0, -0.42], [0, 0, -0.42], [0, 0.01, 0.25], [0, 0, 0.12],
                        [0.17, 0, 0.06], [-0.17, 0, 0.06]], float)
    t = np.linspace(0, 2 * np.pi, F)
    hips_rot = Rotation.from_euler("zyx", np.stack([0.6 * np.sin(t), 0.15 * np.sin(2 * t),
                                                    0.1 * np.cos(t)], 1))
    chest_rot = hips_rot * Rotation.from_euler("z", -0.4 * np.sin(t)[:, None])
    swing = [Rotation.from_euler("x", 0.5 * np.sin(t + s)[:, None]) for s in (0.0, np.pi)]
    pos = np.zeros((F, len(parents), 3))
    pos[:, 0] = np.stack([0.3 * t, 0.05 * np.sin(t), 1.0 + 0.02 * np.cos(2 * t)], 1)
    for j in (1, 2, 3):
        pos[:, j] = pos[:, 0] + hips_rot.apply(offsets[j])
    for j, leg in ((4, 0), (5, 1)):
        pos[:, j] = pos[:, parents[j]] + (hips_rot * swing[leg]).apply(offsets[j])
    pos[:, 6] = pos[:, 1] + hips_rot.apply(offsets[6])
    for j in (7, 8, 9):
        pos[:, j] = pos[:, 6] + chest_rot.apply(offsets[j])
    return parents, pos


def _pairwise_spread(positions, joints):
    """Largest standard deviation over frames of a distance between two of ``joints``."""
    worst = 0.0
    for a in joints:
        for b in joints:
            if a < b:
                worst = max(worst, float(np.linalg.norm(positions[:, a] - positions[:, b],
                                                        axis=-1).std()))
    return worst


def test_rigid_groups_are_the_branching_joints():
    parents, _ = _rigid_pelvis_motion()
    assert motion.rigid_groups(parents) == [(0, (1, 2, 3)), (6, (7, 8, 9))]


def test_a_rigid_part_stays_rigid_under_noise_and_gaps():
    parents, truth = _rigid_pelvis_motion()
    rng = np.random.default_rng(5)
    noisy = truth + rng.normal(0.0, 0.01, truth.shape)
    w = np.ones(truth.shape[:2])
    w[10:20, 3] = 0.0                      # a hip joint unseen for ten frames
    noisy[10:20, 3] = np.nan
    fit = motion.fit_motion(parents, noisy, w)
    for p, kids in motion.rigid_groups(parents):
        assert _pairwise_spread(fit.positions, (p,) + kids) < 1e-9
    assert np.linalg.norm(fit.positions - truth, axis=-1).mean() < 0.01
    # the unseen hip follows its part (the spine and the other hip still show where it is)
    assert np.linalg.norm(fit.positions[10:20, 3] - truth[10:20, 3], axis=-1).max() < 0.02
    loose = motion.fit_motion(parents, noisy, w, rigid=False)
    assert _pairwise_spread(loose.positions, (0, 1, 2, 3)) > 1e-3


def test_clean_rigid_motion_is_reproduced_exactly():
    parents, truth = _rigid_pelvis_motion()
    fit = motion.fit_motion(parents, truth, smoothing=0)
    assert np.abs(fit.positions - truth).max() < 1e-6


def test_surface_targets_draw_bone_samples_to_the_middle_of_their_surface():
    # a limb of radius 4 cm along x; its bone samples sit 2 cm off the axis
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    xs = np.linspace(0.0, 0.4, 21)
    surface = np.array([[x, 0.04 * np.cos(a), 0.04 * np.sin(a)] for x in xs for a in ang])
    axis = np.stack([np.linspace(0.05, 0.35, 4), np.zeros(4), np.zeros(4)], 1)
    radii = motion.body_radii(axis, surface)
    # a sample's radius is the median distance of its share of the surface: the limb's radius
    # and a little more (its points lie along the limb, up to half a sample spacing away)
    assert np.all((radii > 0.04) & (radii < 0.065))
    off = axis + [0.0, 0.02, 0.0]
    targets, weights = motion.surface_targets(off, radii, surface, 1.0)
    assert np.all(weights > 0)
    # each target lies towards the axis; taking it again and again (as the solver's iterations
    # do, the surface re-shared at every step) ends on the axis (across it: along it, the
    # limb's ends draw the end samples a little outwards)
    assert np.all(np.abs(targets[:, 1]) < 0.8 * 0.02)
    q = targets
    for _ in range(12):
        q, _ = motion.surface_targets(q, radii, surface, 1.0)
    assert np.abs(q[:, 1:]).max() < 0.003
    # points beyond twice a sample's radius from its surface (loose cloth) are left out
    cloth = np.array([[0.2, 0.0, 0.5]])
    with_cloth, _ = motion.surface_targets(off, radii, np.vstack([surface, cloth]), 1.0)
    assert np.allclose(with_cloth, targets)


def test_body_fit_chunks_in_workers_give_the_serial_fit(monkeypatch):
    """The fit to the body runs its chunks of frames in a pool's workers (each with only its
    frames' occupancies): the serial fit's answer; a pool that fails is finished here."""
    from core.shape.frames import Occupancy
    from core.workers import LocalExecutor, process_pool

    F = 20
    phi = np.linspace(0.0, 1.2, F)
    cx = (0.3 ** 2 - 0.25 ** 2 + 0.45 ** 2) / (2 * 0.45)
    rad = np.sqrt(0.3 ** 2 - cx ** 2)
    el = np.stack([np.full(F, cx), rad * np.cos(phi), rad * np.sin(phi)], -1)
    truth = np.stack([np.zeros((F, 3)), el, np.tile([0.45, 0.0, 0.0], (F, 1))], 1)
    parents = np.array([-1, 0, 1])
    w = np.ones((F, 3))
    w[6:, 1] = 0
    targets = truth.copy()
    targets[6:, 1] = np.nan
    pitch = 0.01
    origin = np.array([-0.1, -0.25, -0.25])
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in (70, 50, 50)], indexing="ij"), -1)
    pts = origin + pitch * idx.reshape(-1, 3)

    def bodies():
        return [Occupancy(origin, pitch, (_capsule_sdf(truth[f, :2], truth[f, 1:], 0.03)(pts)
                                          < 0).reshape(70, 50, 50)) for f in range(F)]

    monkeypatch.setattr(motion, "BODY_CHUNK", 6)          # four chunks
    serial = motion.fit_motion(parents, targets, w, inside=bodies(), surface_weight=0.5)
    pool = LocalExecutor(process_pool(2))
    try:
        pooled = motion.fit_motion(parents, targets, w, inside=bodies(), surface_weight=0.5,
                                   executor=pool)
    finally:
        pool.close()
    np.testing.assert_allclose(pooled.positions, serial.positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pooled.outside, serial.outside, rtol=0, atol=1e-12)
    failing = LostExecutor()
    rescued = motion.fit_motion(parents, targets, w, inside=bodies(), surface_weight=0.5,
                                executor=failing)
    assert failing.submitted == 1          # the first loss: the rest run here
    np.testing.assert_array_equal(rescued.positions, serial.positions)
    # the fit's own accuracy: the unseen elbow held by the body
    assert np.linalg.norm(serial.positions[6:, 1] - truth[6:, 1], axis=-1).max() < 0.045

"""Tests of the shoulders measured on the surface (core.human.limbs.shoulders_from_surface), the
stature measured on the capture, and the head chosen where the arms split off low."""

import numpy as np
import pytest

from core.human import limbs, naming
from core.shape import perg
from core.synthetic import body

NAMES = ["hips", "neck", "head_end", "thigh.L", "thigh.R", "upper_arm.L", "upper_arm.R"]


def _capture(shape, height, pose, names=None):
    """The body's occupancy in ``pose`` and its joints named in ``names`` (default NAMES)."""
    b = body.Body(height=height, shape=body.body_shape(shape))
    mesh = b.mesh(pose)
    occ = perg.occupancy_from_mesh(mesh, height / 128.0)
    joints = {n: pose[body.JOINTS.index(n)] for n in (NAMES if names is None else names)}
    return occ, joints


def _targets(joints, drawn_in=True):
    t = np.array([[joints[n] for n in NAMES]], float)
    if drawn_in:
        # the arm's branch gone into the chest: both shoulders drawn to the neck
        for side in (".L", ".R"):
            t[0, NAMES.index(f"upper_arm{side}")] = joints["neck"] + [0.0, 0.02, -0.08]
    return t, np.ones((1, len(NAMES)))


@pytest.mark.parametrize("shape,height", [("heavy", 1.75), ("slim", 1.75), ("heavy", 1.5),
                                          ("average", 1.95)])
def test_shoulders_from_the_surface_of_arms_against_the_trunk(shape, height):
    pose = body.rest_pose(height, abduction=3.0)      # arms hanging against the trunk
    occ, joints = _capture(shape, height, pose)
    t, w = _targets(joints)
    new, changed = limbs.shoulders_from_surface(NAMES, t, w, [occ], height)
    assert changed == {".L": 1, ".R": 1}
    for side in (".L", ".R"):
        j = NAMES.index(f"upper_arm{side}")
        err = np.linalg.norm(new[0, j] - joints[f"upper_arm{side}"]) / height
        # the upper-arm radius is known to +-0.005 H, the surface to a voxel (0.008 H)
        assert err < 0.02, (side, err)
    # the other joints keep their targets
    others = [NAMES.index(n) for n in NAMES if not n.startswith("upper_arm")]
    assert np.array_equal(new[0, others], t[0, others])


def test_a_raised_arm_keeps_its_target():
    height = 1.75
    pose = body.t_pose(height)                      # arms along the shoulders' line
    occ, joints = _capture("average", height, pose)
    t, w = _targets(joints)
    new, changed = limbs.shoulders_from_surface(NAMES, t, w, [occ], height)
    assert changed == {".L": 0, ".R": 0}
    assert np.array_equal(new, t)


def test_left_and_right_follow_the_legs():
    height = 1.75
    pose = body.rest_pose(height, abduction=3.0)
    occ, joints = _capture("heavy", height, pose)
    t, w = _targets(joints)
    new, _ = limbs.shoulders_from_surface(NAMES, t, w, [occ], height)
    lateral = joints["thigh.L"] - joints["thigh.R"]
    assert (new[0, NAMES.index("upper_arm.L")] - new[0, NAMES.index("upper_arm.R")]) @ lateral > 0


def test_stature_is_the_head_top_above_the_lowest_point():
    for height in (1.5, 1.8):
        pose = body.rest_pose(height)
        occ, joints = _capture("average", height, pose)
        t, w = _targets(joints, drawn_in=False)
        got = limbs.stature(NAMES, t, w, [occ])
        assert abs(got - height) < 0.03 * height


def test_the_head_is_not_a_hand_hanging_from_a_low_split():
    # trunk from the crotch up to the head; both arms split off near the pelvis (the upper arms
    # against the trunk) and hang down: the hands' branches are the short ones there
    X = np.array([[0.0, 0.0, 0.95],     # 0 crotch (root)
                  [0.0, 0.0, 1.05],     # 1 split of the arms
                  [0.0, 0.0, 1.40],     # 2 chest
                  [0.0, 0.0, 1.72],     # 3 head top
                  [0.25, 0.0, 0.95],    # 4 hand L
                  [-0.15, 0.0, 1.00],   # 5 hand R (its branch clearly the shortest)
                  [0.1, 0.0, 0.05],     # 6 foot L
                  [-0.1, 0.0, 0.05]])   # 7 foot R
    parents = [-1, 0, 1, 2, 1, 1, 0, 0]
    adj = naming._adjacency(np.array(parents))
    head, feet, hands = naming._classify_human(adj, X, X[None], np.array([0.0, 0.0, 1.0]),
                                               naming._leaves(adj))
    assert head == 3
    assert sorted(hands) == [4, 5] and sorted(feet) == [6, 7]


def test_a_frame_without_a_visible_shoulder_takes_its_place_in_the_chest():
    height = 1.75
    rest = body.rest_pose(height, abduction=3.0)
    raised = body.t_pose(height)
    frames = [_capture("heavy", height, p) for p in [rest] * limbs.ARM_MIN_FRAMES + [raised]]
    t = np.concatenate([_targets(j)[0] for _, j in frames])
    w = np.ones(t.shape[:2])
    new, changed = limbs.shoulders_from_surface(NAMES, t, w, [o for o, _ in frames], height)
    assert changed == {".L": len(frames), ".R": len(frames)}
    for side in (".L", ".R"):
        j = NAMES.index(f"upper_arm{side}")
        err = np.linalg.norm(new[-1, j] - frames[-1][1][f"upper_arm{side}"]) / height
        assert err < 0.02, (side, err)


ARM = ["hips", "neck", "upper_arm.L", "forearm.L", "hand.L", "hand.L_end",
       "upper_arm.R", "forearm.R", "hand.R", "hand.R_end"]


def _arm_frame():
    return np.array([[0, 0, 1.0], [0, 0, 1.5],
                     [0.2, 0, 1.45], [0.25, 0, 1.15], [0.27, 0, 0.9], [0.28, 0, 0.8],
                     [-0.2, 0, 1.45], [-0.25, 0, 1.15], [-0.27, 0, 0.9], [-0.28, 0, 0.8]])


def test_untangle_gives_each_shoulder_its_nearest_arm():
    good = _arm_frame()
    crossed = good.copy()
    lower_l, lower_r = [3, 4, 5], [7, 8, 9]
    crossed[lower_l], crossed[lower_r] = good[lower_r], good[lower_l]
    t = np.stack([good, crossed, good])
    w = np.ones(t.shape[:2])
    w[1, lower_l] = 0.5                          # weights travel with their joints
    new, new_w, swapped = limbs.untangle_arms(ARM, t, w)
    assert swapped == 1
    assert np.allclose(new, np.stack([good] * 3))
    assert np.allclose(new_w[1, lower_r], 0.5) and np.allclose(new_w[1, lower_l], 1.0)


def test_an_elbow_in_the_trunk_goes_on_the_arm_circle_away_from_it():
    height = 1.75
    pose = body.rest_pose(height, abduction=3.0)
    b = body.Body(height=height, shape=body.body_shape("heavy"))
    occ = perg.occupancy_from_mesh(b.mesh(pose), height / 128.0)
    names = ["hips", "neck", "upper_arm.L", "forearm.L", "hand.L"]
    true = np.array([pose[body.JOINTS.index(n)] for n in names])
    frames = limbs.ARM_MIN_FRAMES + 1
    t = np.repeat(true[None], frames, axis=0)
    w = np.ones(t.shape[:2])
    # the last frame's elbow drawn into the middle of the trunk
    t[-1, 3] = 0.5 * (true[0] + true[1])
    new, changed = limbs.elbows_from_arms(names, t, w, [occ] * frames, height)
    assert changed == {".L": 1}
    assert np.allclose(new[:-1], t[:-1])
    upper = np.linalg.norm(true[3] - true[2])
    lower = np.linalg.norm(true[4] - true[3])
    assert abs(np.linalg.norm(new[-1, 3] - new[-1, 2]) - upper) < 1e-6
    assert abs(np.linalg.norm(new[-1, 4] - new[-1, 3]) - lower) < 1e-6
    # on the side away from the trunk: farther from its axis than the shoulder-wrist line
    mid = 0.5 * (true[2] + true[4])
    assert np.hypot(*new[-1, 3, :2]) >= np.hypot(*mid[:2]) - 1e-6
    assert np.linalg.norm(new[-1, 3] - true[3]) / height < 0.02


@pytest.mark.parametrize("shape", ["average", "heavy"])
def test_shoulders_through_a_neck_target_off_the_neck(shape):
    # the neck's target pulled forward off the neck (a run's deformation): the trunk's axis is
    # 20 degrees off and the slices above the shoulders cut the neck and head obliquely
    height = 1.75
    pose = body.rest_pose(height, abduction=3.0)
    occ, joints = _capture(shape, height, pose)
    t, w = _targets(joints)
    hips, neck = NAMES.index("hips"), NAMES.index("neck")
    span = np.linalg.norm(t[0, neck] - t[0, hips])
    forward = np.cross([0.0, 0.0, 1.0], joints["thigh.L"] - joints["thigh.R"])
    forward /= np.linalg.norm(forward)
    t[0, neck] += np.tan(np.radians(20.0)) * span * forward
    new, changed = limbs.shoulders_from_surface(NAMES, t, w, [occ], height)
    assert changed == {".L": 1, ".R": 1}
    for side in (".L", ".R"):
        err = np.linalg.norm(new[0, NAMES.index(f"upper_arm{side}")]
                             - joints[f"upper_arm{side}"]) / height
        # the upper-arm radius is known to +-0.005 H, the surface to a voxel (0.008 H)
        assert err < 0.013, (side, err)


def _swing(pose, side, degrees):
    """The arm of ``side`` swung forward (positive) about its shoulder, as in a run."""
    pose = pose.copy()
    J = body.J
    lateral = pose[J["thigh.L"]] - pose[J["thigh.R"]]
    lateral /= np.linalg.norm(lateral)
    a = np.radians(degrees)
    k = np.array([[0, -lateral[2], lateral[1]], [lateral[2], 0, -lateral[0]],
                  [-lateral[1], lateral[0], 0]])
    rot = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    pivot = pose[J[f"upper_arm{side}"]]
    for n in ("forearm", "hand", "hand_end"):
        i = J[f"{n}{side}" if n != "hand_end" else f"hand{side}_end"]
        pose[i] = pivot + rot @ (pose[i] - pivot)
    return pose


@pytest.mark.parametrize("shape", ["average", "heavy"])
def test_shoulders_with_the_arms_swung_apart(shape):
    # a run: one arm swung forward, the other back; the slice across the upper chest with both
    # arms in it is turned off the shoulders' line, the trunk's own section is not
    height = 1.75
    pose = body.rest_pose(height, abduction=3.0)
    forward = np.cross(pose[body.J["thigh.L"]] - pose[body.J["thigh.R"]], [0.0, 0.0, 1.0])
    sign = -1.0 if forward @ (pose[body.J["toe.L"]] - pose[body.J["foot.L"]]) > 0 else 1.0
    pose = _swing(_swing(pose, ".L", 45.0 * sign), ".R", -45.0 * sign)
    occ, joints = _capture(shape, height, pose)
    t, w = _targets(joints)
    new, changed = limbs.shoulders_from_surface(NAMES, t, w, [occ], height)
    assert changed == {".L": 1, ".R": 1}
    for side in (".L", ".R"):
        err = np.linalg.norm(new[0, NAMES.index(f"upper_arm{side}")]
                             - joints[f"upper_arm{side}"]) / height
        assert err < 0.02, (side, err)


ARM_NAMES = ["hips", "neck", "upper_arm.L", "forearm.L", "hand.L", "hand.L_end",
             "upper_arm.R", "forearm.R", "hand.R", "hand.R_end"]


def _drawn_in_arms(joints, frames=6):
    """Targets over ``frames`` frames whose last frame has elbows and wrists drawn onto the
    trunk's front (the graph's deformation with no branch for the arm); the others are right."""
    t = np.array([[joints[n] for n in ARM_NAMES]] * frames, float)
    for side in (".L", ".R"):
        for stem in ("forearm", "hand"):
            j = ARM_NAMES.index(f"{stem}{side}")
            t[-1, j] = 0.5 * (joints["hips"] + joints["neck"]) + [0.0, -0.02, -0.05]
    return t, np.ones(t.shape[:2])


@pytest.mark.parametrize("shape", ["heavy", "average"])
def test_arms_hanging_against_the_trunk_from_the_surface(shape):
    height = 1.75
    pose = body.rest_pose(height, abduction=3.0)
    occ, joints = _capture(shape, height, pose, ARM_NAMES)
    t, w = _drawn_in_arms(joints)
    new, changed = limbs.arms_from_surface(ARM_NAMES, t, w, [occ] * len(t), height)
    assert changed == {".L": 1, ".R": 1}
    for side in (".L", ".R"):
        for stem in ("forearm", "hand"):
            j = ARM_NAMES.index(f"{stem}{side}")
            err = np.linalg.norm(new[-1, j] - joints[f"{stem}{side}"]) / height
            # the arm's radius is known to +-0.005 H, the surface to a voxel (0.008 H)
            assert err < 0.03, (stem, side, err)
        # the hand's tip and the frames with the arms in place keep their targets
        tip = ARM_NAMES.index(f"hand{side}_end")
        assert np.array_equal(new[:, tip], t[:, tip])
    assert np.array_equal(new[:-1], t[:-1])


@pytest.mark.parametrize("shape", ["heavy", "average", "slim"])
def test_arms_raised_keep_their_targets(shape):
    height = 1.75
    pose = body.t_pose(height)                      # arms along the shoulders' line
    occ, joints = _capture(shape, height, pose, ARM_NAMES)
    t, w = _drawn_in_arms(joints)
    new, changed = limbs.arms_from_surface(ARM_NAMES, t, w, [occ] * len(t), height)
    assert changed == {".L": 0, ".R": 0}
    assert np.array_equal(new, t)


def test_legs_named_the_other_way_round_from_the_shoulders_are_swapped():
    """A run of frames whose hip joints point left-to-right opposite to the measured shoulders
    gets its legs swapped, targets and weights; a run that agrees keeps them."""
    names = ["hips", "upper_arm.L", "upper_arm.R", "thigh.L", "shin.L", "foot.L", "thigh.R",
             "shin.R", "foot.R"]
    left = np.array([1.0, 0.0, 0.0])
    frame = {"hips": [0, 0, 1.0], "upper_arm.L": [0.2, 0, 1.45], "upper_arm.R": [-0.2, 0, 1.45],
             "thigh.L": [0.09, 0, 0.95], "shin.L": [0.1, -0.2, 0.5], "foot.L": [0.1, -0.1, 0.1],
             "thigh.R": [-0.09, 0, 0.95], "shin.R": [-0.1, 0.2, 0.5], "foot.R": [-0.1, 0.3, 0.1]}
    good = np.array([frame[n] for n in names], float)
    bad = good.copy()
    for stem in ("thigh", "shin", "foot"):
        a, b = names.index(stem + ".L"), names.index(stem + ".R")
        bad[[a, b]] = bad[[b, a]]
    t = np.stack([bad, bad, bad, good, good])
    w = np.ones((5, len(names)))
    w[0, names.index("foot.L")] = 0.5                 # a weight travels with its joint
    measured = np.array([True, True, False, True, True])
    new, nw, swapped = limbs.legs_follow_shoulders(names, t, w, [[0, 1, 2], [3, 4]], measured)
    assert swapped == 1
    assert np.array_equal(new, np.stack([good] * 5))
    assert nw[0, names.index("foot.R")] == 0.5 and nw[0, names.index("foot.L")] == 1.0
    assert left @ (new[0, names.index("thigh.L")] - new[0, names.index("thigh.R")]) > 0
    # with no frame whose shoulders were measured, a run keeps its legs
    same, _, none = limbs.legs_follow_shoulders(names, t, w, [[0, 1, 2], [3, 4]],
                                                np.zeros(5, bool))
    assert none == 0 and np.array_equal(same, t)

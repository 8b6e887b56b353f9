"""Tests of the ankles measured over the heel (core.human.feet): the ankle's height over the sole
in the foot's own frame, for bodies of several builds and sizes and feet turned any way, and the
hip joints and the pelvis moved with the shins."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.human import feet, limbs
from core.shape import perg
from core.synthetic import body

NAMES = ["hips", "thigh.L", "shin.L", "foot.L", "toe.L", "thigh.R", "shin.R", "foot.R", "toe.R"]
J = [body.JOINTS.index(n) for n in NAMES]


def _capture(pose, shape="average", height=1.75):
    b = body.Body(height=height, shape=body.body_shape(shape))
    return perg.occupancy_from_mesh(b.mesh(pose), height / 128.0)


def _raised(pose, by):
    """Targets of ``pose``'s leg joints with each ankle ``by`` (m) up its shin."""
    t = pose[J][None].copy()
    for side in (".L", ".R"):
        knee, ankle = NAMES.index("shin" + side), NAMES.index("foot" + side)
        axis = t[0, knee] - t[0, ankle]
        t[0, ankle] += by * axis / np.linalg.norm(axis)
    return t


def _flexed(pose, degrees):
    """``pose`` with the left foot turned toes-down about the ankle and the leg raised, so the
    foot is off the floor and not at a right angle to its shin."""
    pose = pose.copy()
    ankle = pose[body.J["foot.L"]].copy()
    turn = Rotation.from_euler("x", -degrees, degrees=True)
    for n in ("toe.L", "toe.L_end"):
        pose[body.J[n]] = ankle + turn.apply(pose[body.J[n]] - ankle)
    hip = pose[body.J["thigh.L"]].copy()
    lift = Rotation.from_euler("x", 35.0, degrees=True)
    for n in ("shin.L", "foot.L", "toe.L", "toe.L_end"):
        pose[body.J[n]] = hip + lift.apply(pose[body.J[n]] - hip)
    return pose


@pytest.mark.parametrize("shape,height", [("slim", 1.75), ("heavy", 1.75), ("average", 1.5),
                                          ("athletic", 1.95)])
def test_ankles_come_down_to_their_height_over_the_heel(shape, height):
    pose = body.rest_pose(height)
    occ = _capture(pose, shape, height)
    targets = _raised(pose, 0.04 * height)
    new, measured = feet.ankles_from_heels(NAMES, targets, np.ones((1, len(NAMES))), [occ],
                                           height)
    assert measured == {".L": 1, ".R": 1}
    for side in (".L", ".R"):
        a = NAMES.index("foot" + side)
        before = np.linalg.norm(targets[0, a] - pose[J[a]])
        after = np.linalg.norm(new[0, a] - pose[J[a]])
        assert before > 0.035 * height
        assert after < 0.008 * height, (side, after / height)


def test_a_foot_turned_toes_down_in_the_air_keeps_its_ankle():
    H = 1.75
    pose = _flexed(body.rest_pose(H), 35.0)
    occ = _capture(pose)
    targets = _raised(pose, 0.04 * H)
    new, _ = feet.ankles_from_heels(NAMES, targets, np.ones((1, len(NAMES))), [occ], H)
    a = NAMES.index("foot.L")
    assert pose[J[a], 2] > (feet.ANKLE_HEIGHT + 0.05) * H          # the foot is off the floor
    assert np.linalg.norm(new[0, a] - pose[J[a]]) < 0.01 * H


def test_feet_together_measure_their_own_heels():
    H = 1.75
    pose = body.rest_pose(H)
    for n in ("thigh", "shin", "foot", "toe", "toe.L_end"):
        name = n if n.endswith("_end") else n + ".L"
        pose[body.J[name], 0] -= 0.045 * H      # the left leg in against the right
    occ = _capture(pose)
    targets = _raised(pose, 0.03 * H)
    new, _ = feet.ankles_from_heels(NAMES, targets, np.ones((1, len(NAMES))), [occ], H)
    for side in (".L", ".R"):
        a = NAMES.index("foot" + side)
        assert np.linalg.norm(new[0, a] - pose[J[a]]) < 0.01 * H


def test_hip_joints_and_pelvis_follow_the_lengthened_shins():
    H = 1.75
    pose = body.rest_pose(H)
    occ = _capture(pose)
    targets = np.repeat(_raised(pose, 0.03 * H), 3, axis=0)
    weights = np.ones((3, len(NAMES)))
    weights[2, NAMES.index("foot.R")] = 0.0              # an unseen ankle is not measured
    new, measured = feet.ankles_from_heels(NAMES, targets, weights, [occ] * 3, H)
    assert measured == {".L": 3, ".R": 2}
    assert np.allclose(new[2, NAMES.index("foot.R")], targets[2, NAMES.index("foot.R")])
    shifts = []
    for side in (".L", ".R"):
        th, kn, an = (NAMES.index(n + side) for n in ("thigh", "shin", "foot"))
        grown = (np.linalg.norm(new[0, an] - targets[0, kn])
                 - np.linalg.norm(targets[0, an] - targets[0, kn]))
        assert grown > 0.02 * H
        ratio = limbs.LIMB_ROOTS[("thigh", "shin", ("foot",))]
        thigh_before = np.linalg.norm(targets[:, th] - targets[:, kn], axis=1)
        thigh_after = np.linalg.norm(new[:, th] - targets[:, kn], axis=1)
        assert np.allclose(thigh_after - thigh_before, ratio * grown, atol=1e-9)
        shifts.append(new[0, th] - targets[0, th])
    hips = NAMES.index("hips")
    expected = 0.5 * (1 - limbs.PELVIS_RISE) * 0.5 * (shifts[0] + shifts[1])
    assert np.allclose(new[0, hips] - targets[0, hips], expected)


def test_without_a_surface_nothing_moves():
    H = 1.75
    targets = _raised(body.rest_pose(H), 0.03 * H)
    new, measured = feet.ankles_from_heels(NAMES, targets, np.ones((1, len(NAMES))), None, H)
    assert measured == {} and np.array_equal(new, targets)
    new, measured = feet.ankles_from_heels(NAMES, targets, np.ones((1, len(NAMES))), [None], H)
    assert measured == {".L": 0, ".R": 0} and np.array_equal(new, targets)

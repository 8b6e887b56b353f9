"""Tests of core.human.limbs: the shoulder where the arm's path meets the clavicles' sphere and the
body's arm length over intervals."""

from types import SimpleNamespace

import numpy as np

from core.human import limbs

NAMES = ["neck", "head_end", "upper_arm.L", "forearm.L", "hand.L", "hand.L_end",
         "upper_arm.R", "forearm.R", "hand.R", "hand.R_end"]


def test_sphere_entry_walks_from_the_first_point():
    line = np.array([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    s, p = limbs.sphere_entry(line, np.zeros((1, 3)), 0.5)
    assert np.isclose(s[0], 0.5) and np.allclose(p[0], [0.5, 0.0, 0.0])
    # starts inside, leaves, comes back: the entry from outside counts
    line = np.array([[[0.1, 0, 0], [0.1, 1.0, 0], [1.0, 1.0, 0], [1.0, 0.0, 0], [0.2, 0, 0]]])
    s, p = limbs.sphere_entry(line, np.zeros((1, 3)), 0.5)
    assert np.allclose(p[0], [0.5, 0.0, 0.0]) and np.isclose(s[0], 1.0 + 0.9 + 1.0 + 0.5)
    # never enters
    far = np.array([[[2.0, 0, 0], [3.0, 0, 0]]])
    s, p = limbs.sphere_entry(far, np.zeros((1, 3)), 0.5)
    assert np.isnan(s[0]) and np.isnan(p[0]).all()


def _body(frames=8, height=1.0, arm=0.34, swing=0.6):
    """Stick arms hanging from shoulders 0.12 H either side of the neck, swinging forwards
    and back; the model's nodes run from each hand's tip up the arm, over the shoulder to the
    neck and the head. Returns the named stand-in, joints (F, K, 3), nodes (F, N, 3), the
    node paths from each hand towards the head and the true shoulders."""
    neck = np.array([0.0, 0.0, 0.83]) * height
    head = np.array([0.0, 0.0, 1.0]) * height
    joints = np.zeros((frames, len(NAMES), 3))
    nodes, paths, shoulders = [], {}, {}
    for f, a in enumerate(np.linspace(-swing, swing, frames)):
        ring = []
        for side, x in ((".L", 1.0), (".R", -1.0)):
            shoulder = neck + np.array([0.12 * x, 0.0, -0.015]) * height
            down = np.array([0.0, -np.sin(a), -np.cos(a)])
            tip = shoulder + arm * height * down
            elbow = shoulder + 0.5 * arm * height * down
            along = [tip + t * (shoulder - tip) for t in np.linspace(0.1, 1.0, 10)]
            inwards = [shoulder + t * (neck - shoulder) for t in (0.3, 0.6)]
            ring.append((side, along + inwards, tip, elbow, shoulder))
        trunk = [neck, 0.5 * (neck + head), head]
        frame_nodes = []
        for side, chain, tip, elbow, shoulder in ring:
            paths[side] = list(range(len(frame_nodes), len(frame_nodes) + len(chain)))
            frame_nodes += chain
            joints[f, NAMES.index(f"hand{side}_end")] = tip
            joints[f, NAMES.index(f"forearm{side}")] = elbow
            joints[f, NAMES.index(f"hand{side}")] = tip + 0.25 * (elbow - tip)
            shoulders.setdefault(side, []).append(shoulder)
        base = len(frame_nodes)
        frame_nodes += trunk
        for side in paths:
            paths[side] = paths[side] + [base, base + 1, base + 2]
        joints[f, NAMES.index("neck")] = neck
        joints[f, NAMES.index("head_end")] = head
        nodes.append(frame_nodes)
    named = SimpleNamespace(names=NAMES, height=height, up=np.array([0.0, 0.0, 1.0]))
    return named, joints, np.array(nodes), paths, {k: np.array(v) for k, v in shoulders.items()}


def test_shoulders_at_the_clavicles_length_from_the_neck():
    named, joints, nodes, paths, shoulders = _body()
    # guides: a node well inside each upper arm (for the fallback on the upper arm's axis)
    guides = {("upper_arm", "forearm", ("hand", "hand_end"), side): paths[side][7]
              for side in paths}
    joints[:, NAMES.index("upper_arm.L")] = 0.0
    limbs.place_limb_roots(named, joints, nodes, guides, paths)
    for side in (".L", ".R"):
        err = np.linalg.norm(joints[:, NAMES.index(f"upper_arm{side}")] - shoulders[side], axis=1)
        assert err.max() < 0.015, (side, err)


def test_arm_length_is_the_body_arm_over_intervals():
    for arm in (0.34, 0.44):
        models = []
        for start in (0, 20):
            named, joints, nodes, paths, _ = _body(arm=arm)
            model = SimpleNamespace(named=named, tracks=nodes, shoulder_paths=paths,
                                    named_joints=lambda n, j=joints: j)
            models.append(model)
        length = limbs.arm_length(models)
        # the path enters the clavicles' sphere a little inside the shoulder joint
        assert abs(length - arm) < 0.015, (arm, length)
    # too little to measure
    empty = SimpleNamespace(named=None, tracks=None, shoulder_paths={})
    assert limbs.arm_length([empty]) is None


def test_a_neck_off_the_midline_hardly_changes_the_arm_length():
    """A neck joint 2 cm towards the left shoulder: the left arm's path meets the clavicles'
    sphere 5 cm early (on the upper arm), the right one's 2 cm late (on the clavicle); the
    mean of the two arms moves far less than either."""
    named, joints, nodes, paths, _ = _body(arm=0.4)

    def measure(j):
        model = SimpleNamespace(named=named, tracks=nodes, shoulder_paths=paths,
                                named_joints=lambda n: j)
        sides = {side: np.nanmedian(s) for side, (s, _) in
                 limbs.shoulder_entries(named, j, nodes, paths).items()}
        return limbs.arm_length([model]), sides

    centred, sides = measure(joints)
    shifted = joints.copy()
    shifted[:, NAMES.index("neck")] += [0.02, 0.0, 0.0]
    off, off_sides = measure(shifted)
    worst = max(abs(off_sides[side] - sides[side]) for side in sides)
    assert worst > 0.03
    assert abs(off - centred) < 0.5 * worst


def test_pelvis_between_the_hips_raised_towards_the_neck():
    names = ["hips", "spine", "neck", "thigh.L", "thigh.R"]
    named = SimpleNamespace(names=names)
    crotch = np.array([0.0, 0.0, 0.45])                  # the tree's root, low
    neck = np.array([0.0, 0.0, 0.83])
    thighs = [np.array([0.06, 0.0, 0.53]), np.array([-0.06, 0.0, 0.53])]
    spine = crotch + 0.25 * (neck - crotch)
    joints = np.array([[crotch, spine, neck, *thighs]] * 3)
    limbs.place_pelvis(named, joints)
    raised = np.array([0.0, 0.0, 0.53]) + limbs.PELVIS_RISE * (neck - [0.0, 0.0, 0.53])
    assert np.allclose(joints[:, 0], 0.5 * (crotch + raised))
    # the spine joint moves with the hips by its share of the way down from the neck
    assert np.allclose(joints[:, 1], spine + 0.75 * (joints[0, 0] - crotch))
    assert np.allclose(joints[:, 2], neck) and np.allclose(joints[:, 3], thighs[0])

"""Tests of core.human.naming: retargeting names, facing, human template completion."""

import numpy as np
import pytest

from core.human import naming
from core.errors import InputError

#: A T-pose stick figure of height 1 facing -Y (left at +X), as in core.synthetic.body's proportions.
_FIGURE = {
    "hips": ((0, 0, 0.57), None), "spine": ((0, 0, 0.65), "hips"),
    "spine.001": ((0, 0, 0.74), "spine"), "neck": ((0, 0, 0.83), "spine.001"),
    "head": ((0, 0, 0.88), "neck"), "head_end": ((0, 0, 1.0), "head"),
    "thigh.L": ((0.055, 0, 0.53), "hips"), "shin.L": ((0.055, 0, 0.285), "thigh.L"),
    "foot.L": ((0.055, 0, 0.039), "shin.L"), "toe.L": ((0.055, -0.075, 0.018), "foot.L"),
    "toe.L_end": ((0.055, -0.112, 0.012), "toe.L"),
    "upper_arm.L": ((0.12, 0, 0.815), "spine.001"), "forearm.L": ((0.306, 0, 0.815),
                                                                   "upper_arm.L"),
    "hand.L": ((0.452, 0, 0.815), "forearm.L"), "hand.L_end": ((0.56, 0, 0.815), "hand.L"),
}
for _k in list(_FIGURE):
    if _k.endswith(".L") or ".L_" in _k:
        (x, y, z), par = _FIGURE[_k]
        _FIGURE[_k.replace(".L", ".R")] = ((-x, y, z), par.replace(".L", ".R"))

SCORED = ["hips", "spine", "spine.001", "neck", "head", "head_end"] + [
    f"{b}{s}" for s in (".L", ".R") for b in ("thigh", "shin", "foot", "toe")] + [
    f"{b}{s}" for s in (".L", ".R") for b in ("upper_arm", "forearm", "hand")] + [
    "hand.L_end", "hand.R_end"]


def figure(drop=(), rotate=0.0, root=None, seed=0):
    """Positions, parents and true names of the figure without ``drop`` joints, shuffled."""
    names = [n for n in _FIGURE if n not in drop]

    def parent(n):
        p = _FIGURE[n][1]
        while p in drop:
            p = _FIGURE[p][1]
        return p
    rng = np.random.default_rng(seed)
    order = list(rng.permutation(len(names)))
    names = [names[i] for i in order]
    X = np.array([_FIGURE[n][0] for n in names], float)
    c, s = np.cos(rotate), np.sin(rotate)
    X = X @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    # as a tree rooted at `root` (any joint): re-derive parents by BFS over the undirected edges
    edges = [(names.index(n), names.index(parent(n))) for n in names if parent(n) is not None]
    adj = [[] for _ in names]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    r = names.index(root or "hips")
    parents = np.full(len(names), -2)
    parents[r] = -1
    stack = [r]
    while stack:
        a = stack.pop()
        for b in adj[a]:
            if parents[b] == -2:
                parents[b] = a
                stack.append(b)
    return X, parents, names


def _by_name(sk, X_out):
    return {n: X_out[i] for i, n in enumerate(sk.names)}


def test_tpose_facing_minus_y_gets_left_and_right():
    X, parents, truth = figure(root="hand.R_end")
    sk = naming.name_joints(parents, X)
    assert sk.mode == "human"
    assert sk.facing_cue == "feet"
    assert np.allclose(sk.facing, [0, -1, 0], atol=1e-6)
    assert np.allclose(sk.left, [1, 0, 0], atol=1e-6)
    assert sk.names[0] == "hips" and sk.parents[0] == -1
    assert not sk.inserted.any()
    got = {n: truth[sk.source[i]] for i, n in enumerate(sk.names)}
    for n in SCORED + ["toe.L_end", "toe.R_end"]:
        assert got[n] == n
    # parents come first and the hips' first child is the spine (bone hips -> spine)
    assert np.all(sk.parents[1:] < np.arange(1, len(sk.names)))
    assert sk.names[int(np.flatnonzero(sk.parents == 0)[0])] == "spine"
    assert sk.names[int(np.flatnonzero(sk.parents == sk.index("spine.001"))[0])] == "neck"


def test_facing_plus_y_from_feet_and_from_travel():
    X, parents, truth = figure(rotate=np.pi)          # facing +Y: the body's left is -X
    sk = naming.name_joints(parents, X)
    assert np.allclose(sk.facing, [0, 1, 0], atol=1e-6)
    out = _by_name(sk, sk.positions(X))
    assert out["hand.L"][0] < 0 and out["thigh.L"][0] < 0 and out["upper_arm.R"][0] > 0
    # no feet: a pure T-pose stick figure (legs end at the ankles) walking towards +Y
    X, parents, truth = figure(drop=("toe.L", "toe.L_end", "toe.R", "toe.R_end"),
                               rotate=np.pi, seed=3)
    F = 20
    P = X[None] + np.linspace(0, 1.0, F)[:, None, None] * np.array([0, 1.0, 0])
    sk = naming.name_joints(parents, X, P)
    assert sk.facing_cue == "travel"
    assert np.allclose(sk.facing, [0, 1, 0], atol=1e-6)
    out = _by_name(sk, sk.positions(X))
    assert out["hand.L_end"][0] < 0 and out["foot.L"][0] < 0 and out["hand.R"][0] > 0
    # the same figure walking towards -Y is mirrored in its labels
    sk2 = naming.name_joints(parents, X, X[None] - (P - X[None]))
    out2 = _by_name(sk2, sk2.positions(X))
    assert out2["hand.L_end"][0] > 0 and sk2.facing_cue == "travel"
    # a body that turns around mid-sequence keeps its labels (lateral axis per frame)
    ang = np.linspace(0, np.pi, F)
    Rz = np.stack([np.stack([np.cos(ang), -np.sin(ang), 0 * ang], -1),
                   np.stack([np.sin(ang), np.cos(ang), 0 * ang], -1),
                   np.tile([0, 0, 1.0], (F, 1))], 1)
    Xr, parents_r, _ = figure(rotate=np.pi)
    Pt = np.einsum("fab,jb->fja", Rz, Xr)
    sk3 = naming.name_joints(parents_r, Xr, Pt)
    out3 = _by_name(sk3, sk3.positions(Xr))
    assert out3["hand.L"][0] < 0


def test_feet_beat_travel_for_a_moonwalk():
    X, parents, truth = figure()                      # feet point -Y
    F = 20
    P = X[None] + np.linspace(0, 1.0, F)[:, None, None] * np.array([0, 1.0, 0])  # moves +Y
    sk = naming.name_joints(parents, X, P)
    assert sk.facing_cue == "feet"
    assert np.allclose(sk.facing, [0, -1, 0], atol=1e-6)


def test_classification_by_geometry_with_arms_up():
    # arms raised above the head in the rest pose still come out as arms over a motion
    X, parents, truth = figure()
    F = 30
    P = np.repeat(X[None], F, 0)
    for side in ("L", "R"):
        arm = [truth.index(n) for n in (f"forearm.{side}", f"hand.{side}", f"hand.{side}_end")]
        sh = X[truth.index(f"upper_arm.{side}")]
        ang = np.linspace(0.0, 1.5, F)                # arm swings from horizontal to up
        for j in arm:
            r = X[j] - sh
            P[:, j] = sh + np.stack([r[0] * np.cos(ang), 0 * ang, np.abs(r[0]) * np.sin(ang)], -1)
    sk = naming.name_joints(parents, P[-1], P)
    got = {n: truth[sk.source[i]] for i, n in enumerate(sk.names)}
    assert got["head_end"] == "head_end"
    assert got["hand.L_end"] == "hand.L_end" and got["toe.R_end"] == "toe.R_end"


def test_template_inserts_a_wrist_at_the_right_fraction():
    X, parents, truth = figure(drop=("hand.L",))      # the wrist never bent
    sk = naming.name_joints(parents, X)
    k = sk.index("hand.L")
    assert sk.inserted[k] and sk.inserted.sum() == 1
    out = _by_name(sk, sk.positions(X))
    elbow, tip = out["forearm.L"], out["hand.L_end"]
    frac = np.linalg.norm(out["hand.L"] - elbow) / np.linalg.norm(tip - elbow)
    assert frac == pytest.approx(0.146 / (0.146 + 0.108), abs=0.01)
    assert np.linalg.norm(out["hand.L"] - np.array(_FIGURE["hand.L"][0])) < 0.01
    # inserted joints follow the motion (fixed fraction of their segment)
    P = X[None] + np.array([[0, 0, 0], [0.1, 0.2, 0.3]])[:, None, :]
    assert np.allclose(sk.positions(P)[1] - sk.positions(P)[0], [0.1, 0.2, 0.3])
    W = np.ones((2, len(truth)))
    W[1, truth.index("forearm.L")] = 0
    assert sk.weights(W)[1, k] == 0 and sk.weights(W)[0, k] == 1


def test_sparse_structure_completed_to_the_scored_joints():
    drop = ("spine", "neck", "toe.L", "hand.R", "shin.R", "head")
    X, parents, truth = figure(drop=drop, root="foot.L", seed=5)
    sk = naming.name_joints(parents, X)
    assert set(SCORED) <= set(sk.names)
    assert len(set(sk.names)) == len(sk.names)
    assert sk.inserted.sum() == len(drop)
    out = _by_name(sk, sk.positions(X))
    for n in drop:
        assert np.linalg.norm(out[n] - np.array(_FIGURE[n][0])) < 0.06, n
    # found joints are never moved or renamed by the template
    for i, n in enumerate(sk.names):
        if not sk.inserted[i]:
            assert truth[sk.source[i]] == n


def test_extra_joints_keep_numbered_names():
    # a structure with an extra joint in the forearm and three trunk joints
    names = list(_FIGURE)
    X = np.array([_FIGURE[n][0] for n in names], float)
    parents = np.array([-1 if _FIGURE[n][1] is None else names.index(_FIGURE[n][1])
                        for n in names])
    fa, hd = names.index("forearm.L"), names.index("hand.L")
    X = np.vstack([X, 0.5 * (X[fa] + X[hd])])
    parents = np.append(parents, fa)
    parents[hd] = len(names)
    sk = naming.name_joints(parents, X)
    assert "forearm.L.001" in sk.names
    assert not sk.inserted.any()


def test_six_ends_in_auto_mode_give_limbs():
    # an insect: body along Y (front at -Y), three pairs of legs
    body = [(0, -0.3, 0.2), (0, 0.0, 0.2), (0, 0.3, 0.2)]
    X = list(body)
    parents = [-1, 0, 1]
    for b in range(3):
        for sx in (1, -1):
            knee = (sx * 0.2, body[b][1], 0.3)
            foot = (sx * 0.4, body[b][1] - 0.05, 0.0)
            X += [knee, foot]
            parents += [b, len(X) - 2]
    X = np.array(X, float)
    sk = naming.name_joints(parents, X, mode="auto")
    assert sk.mode == "auto"
    names = set(sk.names)
    for N in range(3):
        for s in (".L", ".R"):
            assert f"limb_{N}{s}" in names and f"limb_{N}{s}_end" in names
    out = _by_name(sk, sk.positions(X))
    assert out["limb_0.L"][0] > 0 and out["limb_0.R"][0] < 0      # facing -Y: left is +X
    assert out["limb_0.L"][1] < out["limb_2.L"][1]                 # numbered front to back
    assert len(set(sk.names)) == len(sk.names)
    # human mode on a non-human body falls back to auto
    assert naming.name_joints(parents, X, mode="human").mode == "auto"


def test_align_to_template_and_errors():
    tpl = naming.TEMPLATES["arm"][:-1][::-1]
    # shoulder (0.44 from the tip), elbow (0.254): the wrist is missing
    assert naming.align_to_template(np.array([0.45, 0.25]), tpl) == [1, 2]
    assert naming.align_to_template(np.array([0.45, 0.35, 0.25]), tpl) == [1, -1, 2]
    with pytest.raises(InputError):
        naming.name_joints([-1, 0], np.zeros((3, 3)))
    with pytest.raises(InputError):
        naming.name_joints([-1, 0], np.zeros((2, 3)), mode="robot")


def test_cmu_walk_labels_follow_the_body_not_the_file():
    from test_motion import _parse_bvh        # minimal reader of tests/test_motion.py
    names, parents, P = _parse_bvh("tests/data/cmu_131_01.bvh")
    sk = naming.name_joints(parents, P[0], P)
    assert sk.mode == "human" and sk.facing_cue == "feet"
    got = {n: names[sk.source[i]] for i, n in enumerate(sk.names) if sk.source[i] >= 0}
    expect = {"hips": "Hips", "thigh.L": "LeftHip", "shin.L": "LeftKnee", "foot.L": "LeftAnkle",
              "toe.L_end": "LeftToe_end", "thigh.R": "RightHip", "shin.R": "RightKnee",
              "upper_arm.L": "LeftShoulder", "forearm.L": "LeftElbow", "hand.L": "LeftWrist",
              "upper_arm.R": "RightShoulder", "forearm.R": "RightElbow",
              "hand.R_end": "RFingers_end", "head_end": "Head_end"}
    for ours, theirs in expect.items():
        assert got[ours] == theirs
    # the thumbs are twigs: named after their joint, never taken for a main branch
    thumb = [n for n, src in got.items() if src == "LThumb_end"]
    assert thumb and thumb[0].startswith("hand.L") and thumb[0].endswith("_end")
    assert len(set(sk.names)) == len(sk.names)
    # a mirror image of the performer swaps the labels (they come from geometry and motion)
    M = P * np.array([-1.0, 1.0, 1.0])
    skm = naming.name_joints(parents, M[0], M)
    gotm = {n: names[skm.source[i]] for i, n in enumerate(skm.names) if skm.source[i] >= 0}
    assert gotm["thigh.R"] == "LeftHip" and gotm["upper_arm.R"] == "LeftShoulder"


@pytest.mark.parametrize("turn", [0.0, np.pi / 2, np.pi])
def test_synthetic_walk_named_as_its_ground_truth(turn):
    from core.synthetic import body
    from core.synthetic import captures as synthetic
    m = synthetic.walk(frames=40)
    c, s = np.cos(turn), np.sin(turn)
    P = m.positions @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    parents = [-1 if p is None else body.JOINTS.index(p) for p in body.FK_PARENTS]
    sk = naming.name_joints(parents, P[0], P)
    assert not sk.inserted.any()
    expect = {n: n for n in body.JOINTS}
    expect["chest"] = "spine.001"
    got = {body.JOINTS[sk.source[i]]: n for i, n in enumerate(sk.names)}
    assert got == expect
    assert sk.height == pytest.approx(m.height, rel=0.05)
    assert np.allclose(sk.facing, [s, -c, 0], atol=0.05)      # walks towards -Y, turned


def test_inserted_joints_measured_from_the_tip_side():
    # the structure's trunk junction (arms attached) sits low, near the hips: the neck, head and
    # chest are placed from the head top by the template, not stretched along the trunk
    X, parents, truth = figure(drop=("spine.001", "neck", "head"), seed=7)
    X[truth.index("spine")] = (0.0, 0.0, 0.58)
    sk = naming.name_joints(parents, X)
    out = _by_name(sk, sk.positions(X))
    for n in ("spine.001", "neck", "head"):
        assert sk.inserted[sk.index(n)]
        assert abs(out[n][2] - _FIGURE[n][0][2]) < 0.015, n


def test_a_joint_at_the_fingertips_is_no_wrist():
    X, parents, truth = figure(drop=("hand.R",), seed=8)
    tip, fore = truth.index("hand.R_end"), truth.index("forearm.R")
    # a spurious node 3 cm before the tip, spliced between the forearm and the tip
    towards = (X[fore] - X[tip]) / np.linalg.norm(X[fore] - X[tip])
    X = np.vstack([X, X[tip] + 0.03 * towards])
    new = len(X) - 1
    if parents[tip] == fore:
        parents = np.append(parents, fore)
        parents[tip] = new
    else:                                            # the tree is rooted on the hand's side
        parents = np.append(parents, tip)
        parents[fore] = new
    sk = naming.name_joints(parents, X)
    out = _by_name(sk, sk.positions(X))
    assert sk.inserted[sk.index("hand.R")]
    assert np.linalg.norm(out["hand.R"] - np.array(_FIGURE["hand.R"][0])) < 0.01
    assert sk.source[sk.index("hand.R.001")] == new


def test_facing_from_bent_knees_when_feet_and_travel_say_nothing():
    # legs end at the ankles, the body stands still, knees bent towards +Y: it faces +Y
    X, parents, truth = figure(drop=("toe.L", "toe.L_end", "toe.R", "toe.R_end"), seed=9)
    for side in ("L", "R"):
        X[truth.index(f"shin.{side}"), 1] = 0.06
    sk = naming.name_joints(parents, X)
    assert sk.facing_cue == "knees"
    assert np.allclose(sk.facing, [0, 1, 0], atol=1e-6)
    out = _by_name(sk, sk.positions(X))
    assert out["thigh.L"][0] < 0 and out["hand.L"][0] < 0


def test_arms_hang_from_the_chest_when_their_junction_is_low():
    # the arms' trunk junction sits at the pelvis (as a Reeb-graph split can): the chest is
    # inserted from the template and the arms hang from it
    X, parents, truth = figure(drop=("spine", "neck", "head"), seed=11)
    X[truth.index("spine.001")] = (0.0, 0.0, 0.59)
    sk = naming.name_joints(parents, X)
    out = _by_name(sk, sk.positions(X))
    for side in ("L", "R"):
        parent = sk.names[sk.parents[sk.index(f"upper_arm.{side}")]]
        assert parent == "spine.001" and sk.inserted[sk.index(parent)]
        assert abs(out[parent][2] - 0.74) < 0.015
    assert not sk.inserted[sk.index("spine")]              # the low junction is kept
    # a junction at the chest keeps its arms
    X, parents, truth = figure(seed=12)
    sk = naming.name_joints(parents, X)
    assert sk.names[sk.parents[sk.index("upper_arm.L")]] == "spine.001"
    assert not sk.inserted.any()


def test_links_measure_a_bent_arm_along_the_body():
    """With a bent arm the straight line from its one found joint to the hand tip is short;
    measured along the body (``links``) the found joint is the shoulder, not the elbow."""
    from core.human.naming import complete_branch
    H = 1.75
    # chest (attachment), the shoulder found by motion, hand tip folded back to the hip
    X = np.array([[0.0, 0.0, 1.30], [0.20, 0.0, 1.42], [0.15, 0.0, 0.95]])
    chain = [0, 1, 2]
    straight = {name: u for name, u, v, t in complete_branch(X, chain, "arm", H, ".L")
                if u == v}
    along = complete_branch(X, chain, "arm", H, ".L", links={(1, 2): 0.44 * H})
    found = {name: u for name, u, v, t in along if u == v}
    assert found.get("upper_arm.L") == 1
    assert straight.get("upper_arm.L") != 1


def _bending_arm(frames=30, hand=0.05):
    """An arm of a body of height 1 with a short hand (as in the CMU skeletons): chest,
    shoulder, elbow, wrist and hand tip; the elbow bends 10-110 degrees, the wrist 0-15."""
    chest, shoulder = np.array([0.0, 0.0, 0.80]), np.array([0.15, 0.0, 0.80])
    P = np.empty((frames, 5, 3))
    for f, s in enumerate(np.linspace(0.0, 1.0, frames)):
        elbow_bend, wrist_bend = np.radians(10 + 100 * s), np.radians(15 * s)
        elbow = shoulder + 0.17 * np.array([0.0, 0.0, -1.0])
        fore = np.array([0.0, -np.sin(elbow_bend), -np.cos(elbow_bend)])
        wrist = elbow + 0.13 * fore
        a = elbow_bend + wrist_bend
        tip = wrist + hand * np.array([0.0, -np.sin(a), -np.cos(a)])
        P[f] = [chest, shoulder, elbow, wrist, tip]
    return P


def test_elbow_is_the_joint_that_bends_most():
    P = _bending_arm()
    assert naming.elbow_of(P, P[0], [0, 1, 2, 3, 4], 1.0) == 2
    # an arm that hardly bends settles nothing
    still = np.repeat(P[:1], 10, axis=0)
    assert naming.elbow_of(still, P[0], [0, 1, 2, 3, 4], 1.0) is None


def test_anchored_elbow_names_a_short_handed_arm():
    """With a short hand the elbow lies nearer the tip than the template's elbow; anchored on
    it, the arm is named in its own proportions (the wrist close to the tip, the shoulder found)."""
    P = _bending_arm()
    X = P[0]
    chain = [0, 1, 2, 4]                               # the wrist was not found by motion
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X[chain], axis=0), axis=1))])
    anchored = naming.complete_branch(X, chain, "arm", 1.0, ".L",
                                      anchors={"forearm": arc[-1] - arc[2]})
    found = {name: u for name, u, v, t in anchored if u == v}
    assert found["forearm.L"] == 2 and found["upper_arm.L"] == 1
    hand = next((u, v, t) for name, u, v, t in anchored if name == "hand.L")
    wrist = (1 - hand[2]) * X[hand[0]] + hand[2] * X[hand[1]]
    # the template's wrist (0.108 H from the tip) scaled by this arm's elbow: within 3 cm
    assert np.linalg.norm(wrist - P[0, 3]) < 0.03


def test_template_warp_through_the_elbow_and_the_shoulder():
    arm = naming.TEMPLATES["arm"]
    warp = naming.template_warp(arm, {"forearm": 0.17, "upper_arm": 0.34}, 1.0)
    assert abs(warp(0.254) - 0.17) < 1e-9 and abs(warp(0.44) - 0.34) < 1e-9
    # the hand at the elbow's scale, the attachment beyond the shoulder at the shoulder's
    assert abs(warp(0.108) - 0.108 * 0.17 / 0.254) < 1e-9
    assert abs(warp(0.6226) - 0.6226 * 0.34 / 0.44) < 1e-9
    # a shoulder just above the elbow would leave no upper arm: the elbow (nearer the tip) rules
    bad = naming.template_warp(arm, {"forearm": 0.20, "upper_arm": 0.27}, 1.0)
    assert abs(bad(0.44) - 0.44 * 0.20 / 0.254) < 1e-9
    # scales are clipped to the anchor range
    far = naming.template_warp(arm, {"upper_arm": 5.0}, 1.0)
    assert abs(far(0.44) - 0.44 * 1.4) < 1e-9


def test_a_short_arm_is_named_in_its_measured_length():
    """A mocap-like arm (tip -> shoulder 0.33 H, not Winter's 0.44 H; a 3 cm hand) with a
    joint found at its elbow, 0.16 H from the tip: in Winter's proportions that joint is nearer
    the template's wrist (0.108 H) than its elbow (0.254 H); in the arm's measured length it is
    the elbow, and the shoulder is the joint above it."""
    P = _bending_arm(hand=0.03)
    X = P[0]
    chain = [0, 1, 2, 4]
    winter = {name: u for name, u, v, t in naming.complete_branch(X, chain, "arm", 1.0, ".L")
              if u == v}
    assert winter.get("hand.L") == 2
    shoulder = float(np.linalg.norm(X[4] - X[2]) + np.linalg.norm(X[2] - X[1]))
    named = naming.complete_branch(X, chain, "arm", 1.0, ".L", anchors={"upper_arm": shoulder})
    found = {name: u for name, u, v, t in named if u == v}
    assert found["forearm.L"] == 2 and found["upper_arm.L"] == 1


def test_a_joint_that_never_bends_is_no_elbow_far_from_the_elbows_place():
    """A cut in the middle of a straight upper arm (the clustering's, bending 2 degrees) is
    left out of the arm's roles unless it lies near a template joint; bending, it is matched."""
    chest, shoulder = np.array([0.0, 0.0, 0.82]), np.array([0.12, 0.0, 0.82])
    down = np.array([0.0, 0.0, -1.0])
    mid_upper = shoulder + 0.10 * down                # 0.34 H from the tip
    tip = shoulder + 0.44 * down
    X = np.array([chest, shoulder, mid_upper, tip])
    chain = [0, 1, 2, 3]
    still = naming.complete_branch(X, chain, "arm", 1.0, ".L", bends=[30.0, 2.0])
    names = {u: name for name, u, v, t in still if u == v}
    assert names[2] not in ("forearm.L", "upper_arm.L", "hand.L")
    assert any(name == "forearm.L" and u != v for name, u, v, t in still)
    bending = naming.complete_branch(X, chain, "arm", 1.0, ".L", bends=[30.0, 40.0])
    assert {u: name for name, u, v, t in bending if u == v}[2] == "forearm.L"


def test_elbow_window_follows_the_measured_arm():
    """A short arm (shoulder 0.28 H from the tip) whose shoulder swings more than its elbow
    bends: within Winter's elbow window both compete and the shoulder wins; with the arm's
    measured length the window holds the elbow only."""
    frames = 30
    chest, shoulder = np.array([0.0, 0.0, 0.80]), np.array([0.12, 0.0, 0.80])
    P = np.empty((frames, 5, 3))
    for f, s in enumerate(np.linspace(0.0, 1.0, frames)):
        swing, bend = np.radians(20 + 120 * s), np.radians(30 + 40 * s)
        upper = np.array([np.cos(swing), 0.0, -np.sin(swing)])
        elbow = shoulder + 0.136 * upper
        fore = np.array([np.cos(swing + bend), 0.0, -np.sin(swing + bend)])
        wrist = elbow + 0.104 * fore
        P[f] = [chest, shoulder, elbow, wrist, wrist + 0.04 * fore]
    chain = [0, 1, 2, 3, 4]
    assert naming.elbow_of(P, P[0], chain, 1.0) == 1
    assert naming.elbow_of(P, P[0], chain, 1.0, arm_length=0.28) == 2


def test_a_cut_in_a_still_forearm_yields_to_the_sequences_elbow():
    """The sequence knows the elbow (0.17 H from the tip); this interval's arm stays straight
    and the clustering cut its forearm 0.13 H from the tip. With ``weak_bend`` that cut takes
    no role and the elbow is inserted at the sequence's distance."""
    chest, shoulder = np.array([0.0, 0.0, 0.82]), np.array([0.12, 0.0, 0.82])
    down = np.array([0.0, 0.0, -1.0])
    tip = shoulder + 0.34 * down
    X = np.array([chest, shoulder, tip - 0.13 * down, tip])
    chain = [0, 1, 2, 3]
    anchors = {"upper_arm": 0.34, "forearm": 0.17}
    plain = naming.complete_branch(X, chain, "arm", 1.0, ".L", anchors=anchors,
                                   bends=[30.0, 12.0])
    assert {u: name for name, u, v, t in plain if u == v}[2] == "forearm.L"
    weak = naming.complete_branch(X, chain, "arm", 1.0, ".L", anchors=anchors,
                                  bends=[30.0, 12.0], weak_bend=25.0)
    roles = {name: (u, v, t) for name, u, v, t in weak}
    assert roles["forearm.L"][0] != roles["forearm.L"][1]            # inserted
    u, v, t = roles["forearm.L"]
    elbow = (1 - t) * X[u] + t * X[v]
    assert abs(np.linalg.norm(tip - elbow) - 0.17) < 0.01
    assert roles["upper_arm.L"][:2] == (1, 1)


def test_given_facing_sides_from_the_hips_in_a_crossed_stride():
    """A runner's stride parts the knees and feet forward and back, and a crossover step
    puts each foot beyond the midline: with the facing given (an interval named from its
    neighbour's), the sides come from the hip joints, not from where the feet are."""
    X, parents, truth = figure()
    by = {n: i for i, n in enumerate(truth)}
    P = X.copy()
    for side, fwd, cross in ((".L", -0.25, -0.09), (".R", 0.25, 0.09)):
        hip = X[by["thigh" + side]]
        for n in ("shin", "foot", "toe", "toe_end"):
            k = by[n.replace("_end", side + "_end") if "_end" in n else n + side]
            drop = hip[2] - X[k, 2]
            # the leg swung forward (-Y) or back and across the midline, proportional to depth
            P[k] = X[k] + np.array([cross, fwd, 0.0]) * drop / 0.5
    # the same body facing -Y, and turned round to face +Y (its left then at -X)
    for facing, turn in (((0.0, -1.0, 0.0), 1.0), ((0.0, 1.0, 0.0), -1.0)):
        Xf = P * np.array([turn, turn, 1.0])
        sk = naming.name_joints(parents, Xf, Xf[None], facing=facing)
        assert sk.facing_cue == "given"
        got = {n: truth[sk.source[i]] for i, n in enumerate(sk.names) if sk.source[i] >= 0}
        for n in ("thigh", "shin", "foot", "upper_arm", "hand"):
            assert got[n + ".L"] == n + ".L"
            assert got[n + ".R"] == n + ".R"


def test_the_knee_is_the_leg_joint_that_bends_most():
    """A leg whose thigh the clustering cut in two (a full thigh deforming as it swings): of the
    joints at a knee's share of the leg, the knee is the one that bends through the widest
    range; a leg that hardly bends settles nothing."""
    F = 30
    flex = np.radians(np.linspace(0.0, 60.0, F))             # the knee bends 0-60 degrees
    # crotch, a cut in the thigh, the knee, the ankle, the toe's tip (rest: straight down)
    X = np.array([[0, 0, 0.48], [0, 0, 0.30], [0, 0, 0.20], [0, 0, 0.04], [0, -0.12, 0.0]])
    P = np.repeat(X[None], F, 0).astype(float)
    for f, a in enumerate(flex):
        knee = X[2]
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        P[f, 3:] = knee + (X[3:] - knee) @ R.T
    chain = [0, 1, 2, 3, 4]
    arc = naming._arc(X, chain)
    share = (arc[-1] - arc) / arc[-1]
    assert all(naming._KNEE_SHARE[0] <= share[i] <= naming._KNEE_SHARE[1] for i in (1, 2))
    assert naming.knee_of(P, X, chain) == 2
    # the same leg bending at the cut instead
    P2 = np.repeat(X[None], F, 0).astype(float)
    for f, a in enumerate(flex):
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        P2[f, 2:] = X[1] + (X[2:] - X[1]) @ R.T
    assert naming.knee_of(P2, X, chain) == 1
    still = np.repeat(X[None], F, 0)
    assert naming.knee_of(still, X, chain) is None

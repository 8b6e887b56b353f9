"""Placement of Rigify's human metarig on a result's rest joints (core/output/rigify_layout.py)."""

import numpy as np
import pytest

from core.output import rigify_layout
from core.output.rigify_layout import metarig_layout
from core.synthetic import captures as synthetic
from core.synthetic.body import SCORED, SCORED_PARENTS

NAMES = list(SCORED)  # the 22 scored joints of DESIGN.md
PARENTS = [-1 if p is None else SCORED.index(p) for p in SCORED_PARENTS]

REST = np.array([
    [0, 0, 1.0], [0, 0.01, 1.12], [0, 0.0, 1.32], [0, 0, 1.5], [0, 0, 1.58], [0, 0, 1.75],
    [0.1, 0, 0.95], [0.1, -0.01, 0.52], [0.1, 0.02, 0.08], [0.1, -0.13, 0.02],
    [-0.1, 0, 0.95], [-0.1, -0.01, 0.52], [-0.1, 0.02, 0.08], [-0.1, -0.13, 0.02],
    [0.2, 0, 1.45], [0.47, 0, 1.44], [0.72, 0, 1.44], [0.9, 0, 1.44],
    [-0.2, 0, 1.45], [-0.47, 0, 1.44], [-0.72, 0, 1.44], [-0.9, 0, 1.44]])


def _at(name):
    return REST[NAMES.index(name)]


def test_scored_skeleton_layout():
    assert list(NAMES[:6]) == ["hips", "spine", "chest", "neck", "head", "head_end"]
    layout, reason = metarig_layout(NAMES, PARENTS, REST)
    assert reason == "" and layout is not None
    # three torso links make four torso bones: the longest (spine -> chest, 0.20 m) is halved
    spine = [layout[b] for b in rigify_layout.TORSO_BONES]
    assert np.allclose(spine[0].head, _at("hips")) and np.allclose(spine[1].head, _at("spine"))
    assert np.allclose(spine[2].head, 0.5 * (_at("spine") + _at("chest")))
    assert np.allclose(spine[3].head, _at("chest")) and np.allclose(spine[3].tail, _at("neck"))
    assert [s.source for s in spine] == ["hips", "spine", "spine", "chest"]
    for a, b in zip(spine[:-1], spine[1:]):
        assert np.allclose(a.tail, b.head)  # a connected chain
    assert layout["spine.006"].source == "head"
    assert np.allclose(layout["spine.006"].tail, _at("head_end"))
    # limbs run joint to joint and follow their own bones
    assert np.allclose(layout["shin.L"].head, _at("shin.L"))
    assert np.allclose(layout["shin.L"].tail, _at("foot.L")) and layout["shin.L"].source == "shin.L"
    assert np.allclose(layout["hand.R"].tail, _at("hand.R_end"))
    # a leaf toe continues the foot's heading, flat, in the template's proportion
    toe = layout["toe.L"]
    assert toe.source == "foot.L" and np.allclose(toe.head, _at("toe.L"))
    foot = _at("toe.L") - _at("foot.L")
    assert abs(toe.tail[2] - toe.head[2]) < 1e-12
    assert np.isclose(np.linalg.norm(toe.tail - toe.head),
                      rigify_layout.TOE_RATIO * np.linalg.norm(foot))
    assert 0.4 < rigify_layout.TOE_RATIO < 0.55 and 0.6 < rigify_layout.HAND_RATIO < 0.85
    # no clavicle joint: the clavicle starts near the chest's midline and follows the chest
    clavicle = layout["shoulder.L"]
    assert clavicle.source == "chest" and np.allclose(clavicle.tail, _at("upper_arm.L"))
    assert np.allclose(clavicle.head, _at("chest") + 0.2 * (_at("upper_arm.L") - _at("chest")))


def test_canonical_skeleton_with_clavicles_and_toe_tips():
    result = synthetic.motion_result(synthetic.walk(frames=3))
    rest = result.positions[0]
    layout, _ = metarig_layout(result.joint_names, result.parents, rest)
    at = {n: rest[j] for j, n in enumerate(result.joint_names)}
    assert layout["shoulder.R"].source == "shoulder.R"
    assert np.allclose(layout["shoulder.R"].head, at["shoulder.R"])
    assert layout["toe.L"].source == "toe.L" and np.allclose(layout["toe.L"].tail, at["toe.L_end"])


def test_equal_torso_links_split_the_lower_one_in_float32_too():
    rest = REST.copy()
    rest[NAMES.index("chest")] = [0, 0, 1.12 + 0.19]
    rest[NAMES.index("neck")] = [0, 0, 1.12 + 0.38]
    for positions in (rest, rest.astype(np.float32).astype(float)):
        layout, _ = metarig_layout(NAMES, PARENTS, positions)
        assert layout["spine.002"].source == "spine", positions.dtype


@pytest.mark.parametrize("change, message", [
    (lambda n, p: ([f"limb_{i}" for i in range(len(n))], p), "no human joint names"),
    (lambda n, p: (n, [p[j] if n[j] != "head" else 0 for j in range(len(n))]),
     "'head' does not hang from 'neck'"),
])
def test_non_human_results_say_why(change, message):
    names, parents = change(list(NAMES), list(PARENTS))
    layout, reason = metarig_layout(names, parents, REST)
    assert layout is None and message in reason


def test_long_torso_is_refused():
    # hips -> spine -> s1 -> s2 -> chest -> neck: five links, Rigify's torso has four bones
    names = list(NAMES) + ["spine.001", "spine.002"]
    parents = list(PARENTS) + [1, 22]
    parents[2] = 23
    rest = np.vstack([REST, [[0, 0, 1.18], [0, 0, 1.25]]])
    order = [0, 1, 22, 23] + [j for j in range(2, 22)]
    new = {j: k for k, j in enumerate(order)}
    layout, reason = metarig_layout([names[j] for j in order],
                                    [-1 if parents[j] < 0 else new[parents[j]] for j in order],
                                    rest[order])
    assert layout is None and "5 link(s)" in reason

"""Eq. 7-9 on hand-made cases: perfect, shifted, a missing arm, and the command line."""

import json

import numpy as np
import pytest

from core.output import evaluate
from core.errors import InputError
from core.formats.result import KinematicResult, write_result

NAMES = ["hips", "spine", "chest", "neck", "head", "head_end",
         "thigh.L", "shin.L", "foot.L", "toe.L", "thigh.R", "shin.R", "foot.R", "toe.R",
         "upper_arm.L", "forearm.L", "hand.L", "hand.L_end",
         "upper_arm.R", "forearm.R", "hand.R", "hand.R_end"]
PARENTS = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 0, 10, 11, 12, 2, 14, 15, 16, 2, 18, 19, 20]
H = 1.75


def t_pose() -> np.ndarray:
    """A T-pose of a 1.75 m body, Z up, facing -Y (left is +X)."""
    p = {
        "hips": (0, 0, 0.95), "spine": (0, 0, 1.12), "chest": (0, 0, 1.30),
        "neck": (0, 0, 1.45), "head": (0, 0, 1.55), "head_end": (0, 0, 1.75),
        "upper_arm.L": (0.19, 0, 1.42), "forearm.L": (0.49, 0, 1.42),
        "hand.L": (0.75, 0, 1.42), "hand.L_end": (0.94, 0, 1.42),
        "thigh.L": (0.09, 0, 0.90), "shin.L": (0.09, 0, 0.50), "foot.L": (0.09, 0, 0.08),
        "toe.L": (0.09, -0.15, 0.02),
    }
    for name in list(p):
        if name.endswith(".L"):
            x, y, z = p[name]
            p[name.replace(".L", ".R")] = (-x, y, z)
    p["hand.R_end"] = (-0.94, 0, 1.42)
    p["hand.L_end"] = (0.94, 0, 1.42)
    return np.array([p[n] for n in NAMES], float)


def truth(frames, positions, contact=None) -> evaluate.GroundTruth:
    return evaluate.GroundTruth(height=H, joint_names=NAMES,
                                parents=[NAMES[p] if p >= 0 else None for p in PARENTS],
                                frames=frames, positions=positions,
                                contact=np.array(contact or [False] * len(frames)),
                                extremities={}, parameters={}, source="test")


def test_perfect_structure_scores_one_and_zero():
    s = evaluate.score_frame(t_pose(), t_pose(), H)
    assert s.r_detection == 1.0 and s.e_dist == 0.0 and s.chamfer == 0.0 and s.n_joints == 22


def test_joints_shifted_by_d_give_d_over_h():
    d = 0.02
    shifted = t_pose() + np.array([0.0, d, 0.0])
    s = evaluate.score_frame(shifted, t_pose(), H)
    assert s.e_dist == pytest.approx(d / H, rel=1e-9)
    assert s.chamfer == pytest.approx(d / H, rel=1e-9)
    assert s.r_detection == 1.0


def test_missing_arm_loses_exactly_that_arms_joints():
    arm = [NAMES.index(n) for n in ("upper_arm.L", "forearm.L", "hand.L", "hand.L_end")]
    structure = np.delete(t_pose(), arm, axis=0)
    s = evaluate.score_frame(structure, t_pose(), H)
    assert s.r_detection == pytest.approx(18 / 22)
    assert s.n_joints == 18
    assert s.e_dist > 0.0


def test_extra_joints_lower_e_dist_but_raise_chamfer():
    gt = t_pose()
    sparse = gt[::2]
    dense = np.concatenate([sparse, gt[1::2] + 0.01, np.array([[0.0, 0.5, 1.0]] * 3)])
    sparse_score = evaluate.score_frame(sparse, gt, H)
    dense_score = evaluate.score_frame(dense, gt, H)
    assert dense_score.e_dist < sparse_score.e_dist
    assert dense_score.chamfer > evaluate.score_frame(gt + 0.01, gt, H).chamfer


def test_sequence_means_and_subsets():
    gt = np.stack([t_pose(), t_pose() + [0, 0, 0.1], t_pose()])
    found = gt.copy()
    found[2] += [0.035, 0, 0]
    result = KinematicResult(frames=[1, 2, 3], joint_names=NAMES, parents=PARENTS,
                             positions=found, extras={"coherent": [True, True, False]})
    score = evaluate.score_sequence(result, truth([1, 2, 3], gt, [False, False, True]))
    assert score.mean()["e_dist"] == pytest.approx(0.035 / H / 3)
    assert score.mean("coherent")["e_dist"] == 0.0
    assert score.mean("contact")["e_dist"] == pytest.approx(0.035 / H)
    assert score.mean("contact")["frames"] == 1


def test_result_missing_a_ground_truth_frame_is_an_input_error():
    result = KinematicResult(frames=[1], joint_names=NAMES, parents=PARENTS,
                             positions=t_pose()[None])
    with pytest.raises(InputError, match="frame 2"):
        evaluate.score_sequence(result, truth([1, 2], np.stack([t_pose()] * 2)))


def _gt_dict(frames):
    return {"format": "reebrig-ground-truth", "version": 1, "height": H, "up": "Z",
            "joints": [{"name": n, "parent": NAMES[p] if p >= 0 else None}
                       for n, p in zip(NAMES, PARENTS)],
            "frames": [{"frame": f, "positions": t_pose().tolist(), "contact": False,
                        "extremities": {k: t_pose()[NAMES.index(j)].tolist() for k, j in (
                            ("head", "head_end"), ("hand.L", "hand.L_end"),
                            ("hand.R", "hand.R_end"), ("foot.L", "toe.L"),
                            ("foot.R", "toe.R"))}} for f in frames]}


def test_ground_truth_validation_names_the_problem(tmp_path):
    bad = _gt_dict([1])
    bad["frames"][0]["positions"] = bad["frames"][0]["positions"][:5]
    path = tmp_path / "ground_truth.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(InputError, match=r"ground_truth.json: frames\[0\].positions has shape"):
        evaluate.read_ground_truth(path)
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        evaluate.read_ground_truth(path)


def test_command_prints_the_figures(tmp_path, capsys):
    gt_path = tmp_path / "ground_truth.json"
    gt_path.write_text(json.dumps(_gt_dict([1, 2])))
    result = KinematicResult(frames=[1, 2], joint_names=NAMES, parents=PARENTS,
                             positions=np.stack([t_pose()] * 2) + [0, 0, 0.0175])
    write_result(result, tmp_path / "result.json")
    assert evaluate.main([str(tmp_path / "result.json"), str(gt_path)]) == 0
    out = capsys.readouterr().out
    assert "R_detection" in out
    all_line = next(line for line in out.splitlines() if line.startswith("all"))
    assert all_line.split()[2:4] == ["1.000", "0.0100"]
    assert evaluate.main([str(tmp_path / "missing.json"), str(gt_path)]) == 2


def test_joint_scores_are_the_frame_scores_terms():
    arm = [NAMES.index(n) for n in ("upper_arm.L", "forearm.L", "hand.L", "hand.L_end")]
    frames = [1, 2]
    gt = np.stack([t_pose(), t_pose() + np.array([0.0, 0.0, 0.05])])
    structure = np.stack([np.delete(t_pose(), arm, axis=0),
                          np.delete(t_pose(), arm, axis=0) + np.array([0.0, 0.01, 0.05])])
    names = [n for k, n in enumerate(NAMES) if k not in arm]
    parents = [names.index(NAMES[PARENTS[k]]) if PARENTS[k] >= 0 else -1
               for k in range(len(NAMES)) if k not in arm]
    result = KinematicResult(frames, names, parents, structure)
    truth_ = truth(frames, gt)
    joints = evaluate.score_joints(result, truth_)
    score = evaluate.score_sequence(result, truth_)
    assert joints.names == NAMES
    for k, s in enumerate(score.per_frame):
        assert joints.e_dist[k].mean() == pytest.approx(s.e_dist, rel=1e-12)
        assert joints.detected[k].sum() == round(s.r_detection * len(NAMES))
    # the missing arm is never detected; every other joint always is
    assert not joints.detected[:, arm].any()
    assert np.delete(joints.detected, arm, axis=1).all()
    assert joints.e_dist[1, NAMES.index("hips")] == pytest.approx(0.01 / H, rel=1e-9)

"""Scoring a kinematic structure against ground truth: the paper's Eq. 7-9 and two companions.

For one frame, with structure joints ``n_j`` and scored ground-truth joints ``m_i``
(``i_max`` of them, 22 for a human) and body height ``H``:

- ``R_detection`` (Eq. 7-8): the number ``S`` of mutual nearest-neighbour pairs ``(m_i, n_j)``
  (``m_i``'s nearest structure joint is ``n_j`` and ``n_j``'s nearest scored joint is ``m_i``),
  divided by the number of scored joints. A ratio; it is not divided by ``H``.
- ``E_dist`` (Eq. 9): the mean distance from each scored joint to its nearest structure joint,
  divided by ``H``.
- ``chamfer``: the symmetric joint chamfer distance, the mean of the two directed mean
  nearest-neighbour distances, divided by ``H``. Extra joints always lower ``E_dist``; they raise
  the chamfer distance, so the two together with the joint count tell the whole story.

Sequence figures are the means over frames, also over the coherent and the contact frames.
Run ``python -m core.output.evaluate RESULT.json GROUND_TRUTH.json`` to print them.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError, ReebRigError
from ..formats.result import KinematicResult, read_result
from ..formats.ground_truth import GroundTruth, read_ground_truth


@dataclass
class FrameScore:
    r_detection: float
    e_dist: float
    chamfer: float
    n_joints: int


def score_frame(structure: np.ndarray, truth: np.ndarray, height: float) -> FrameScore:
    """Eq. 7-9 for one frame: structure joints (N, 3) against scored joints (M, 3)."""
    structure = np.asarray(structure, dtype=float).reshape(-1, 3)
    truth = np.asarray(truth, dtype=float).reshape(-1, 3)
    if len(truth) == 0:
        raise ValueError("no scored ground-truth joints")
    if len(structure) == 0:
        return FrameScore(0.0, float("inf"), float("inf"), 0)
    dist_truth, nearest_structure = cKDTree(structure).query(truth)
    dist_structure, nearest_truth = cKDTree(truth).query(structure)
    mutual = nearest_truth[nearest_structure] == np.arange(len(truth))
    return FrameScore(
        r_detection=float(np.count_nonzero(mutual)) / len(truth),
        e_dist=float(dist_truth.mean()) / height,
        chamfer=0.5 * (float(dist_truth.mean()) + float(dist_structure.mean())) / height,
        n_joints=len(structure),
    )


@dataclass
class SequenceScore:
    """Per-frame scores and their means over all, coherent and contact frames."""

    frames: list
    per_frame: list
    coherent: np.ndarray
    contact: np.ndarray

    def mean(self, subset: str = "all") -> dict:
        mask = {"all": np.ones(len(self.frames), bool), "coherent": self.coherent,
                "contact": self.contact}[subset]
        chosen = [s for s, keep in zip(self.per_frame, mask) if keep]
        if not chosen:
            return {"frames": 0}
        return {
            "frames": len(chosen),
            "r_detection": float(np.mean([s.r_detection for s in chosen])),
            "e_dist": float(np.mean([s.e_dist for s in chosen])),
            "chamfer": float(np.mean([s.chamfer for s in chosen])),
            "joints": float(np.mean([s.n_joints for s in chosen])),
        }

    def report(self) -> str:
        lines = [f"{'frames':<10}{'n':>5}{'R_detection':>13}{'E_dist':>9}{'chamfer':>9}"
                 f"{'joints':>8}"]
        for subset in ("all", "coherent", "contact"):
            m = self.mean(subset)
            if m["frames"] == 0:
                lines.append(f"{subset:<10}{0:>5}{'-':>13}{'-':>9}{'-':>9}{'-':>8}")
                continue
            lines.append(f"{subset:<10}{m['frames']:>5}{m['r_detection']:>13.3f}"
                         f"{m['e_dist']:>9.4f}{m['chamfer']:>9.4f}{m['joints']:>8.1f}")
        return "\n".join(lines)


def score_sequence(result: KinematicResult, truth: GroundTruth) -> SequenceScore:
    """Score every ground-truth frame; the result must have an entry for each of them."""
    missing = [f for f in truth.frames if f not in set(result.frames)]
    if missing:
        raise InputError(f"result: no entry for ground-truth frame {missing[0]} "
                         f"({len(missing)} frames missing)")
    coherent_flags = result.extras.get("coherent")
    scores, coherent = [], []
    for gi, frame in enumerate(truth.frames):
        ri = result.frame_index(frame)
        scores.append(score_frame(result.positions[ri], truth.positions[gi], truth.height))
        coherent.append(bool(coherent_flags[ri]) if coherent_flags is not None
                        else _in_coherent_interval(result.intervals, frame))
    return SequenceScore(frames=list(truth.frames), per_frame=scores,
                         coherent=np.array(coherent, bool), contact=truth.contact.copy())


@dataclass
class JointScores:
    """Per scored ground-truth joint over the frames (the per-joint terms of Eq. 7-9).

    Attributes
    ----------
    names : list of str
        Ground-truth joint names.
    detected : (F, M) bool array
        Whether the joint is in a mutual nearest-neighbour pair on each frame (Eq. 8).
    e_dist : (F, M) array
        Distance to the nearest structure joint over ``H``; the frame's ``E_dist`` is the mean
        of its row.
    """

    names: list
    detected: np.ndarray
    e_dist: np.ndarray


def score_joints(result: KinematicResult, truth: GroundTruth) -> JointScores:
    """Per ground-truth joint and frame: detected (Eq. 8) and distance over ``H`` (Eq. 9)."""
    missing = [f for f in truth.frames if f not in set(result.frames)]
    if missing:
        raise InputError(f"result: no entry for ground-truth frame {missing[0]} "
                         f"({len(missing)} frames missing)")
    n_truth = len(truth.joint_names)
    detected = np.zeros((len(truth.frames), n_truth), bool)
    e_dist = np.zeros((len(truth.frames), n_truth))
    for gi, frame in enumerate(truth.frames):
        structure = result.positions[result.frame_index(frame)]
        dist, nearest_structure = cKDTree(structure).query(truth.positions[gi])
        _, nearest_truth = cKDTree(truth.positions[gi]).query(structure)
        detected[gi] = nearest_truth[nearest_structure] == np.arange(n_truth)
        e_dist[gi] = dist / truth.height
    return JointScores(names=list(truth.joint_names), detected=detected, e_dist=e_dist)


def _in_coherent_interval(intervals, frame) -> bool:
    return any(i["coherent"] and i["start"] <= frame <= i["end"] for i in intervals)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m core.output.evaluate",
        description="Score a ReebRig result JSON against a ground_truth.json (paper Eq. 7-9).")
    parser.add_argument("result", help="result JSON written by batch.py --json")
    parser.add_argument("ground_truth", help="ground_truth.json beside a synthetic capture")
    args = parser.parse_args(argv)
    try:
        score = score_sequence(read_result(args.result), read_ground_truth(args.ground_truth))
    except ReebRigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_status
    print(score.report())
    return 0


if __name__ == "__main__":
    sys.exit(main())

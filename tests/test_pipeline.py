"""The whole pipeline on short synthetic captures: accuracy, one fixed-length skeleton, progress,
and a sequence without any coherent interval (paper steps 1-7)."""

import numpy as np
import pytest
import trimesh

from core.output import evaluate
from core import pipeline
from core.synthetic import captures as synthetic
from core.capture.meshes import MeshArraysCapture
from core.errors import StructureError


@pytest.fixture(scope="module")
def walk_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("walk")
    synthetic.write_capture(out, synthetic.walk(frames=24), jobs=2)
    seen = []
    output = pipeline.run_pipeline(
        pipeline.PipelineOptions(source=str(out / "meshes"), jobs=2), seen.append)
    return output, evaluate.read_ground_truth(out / "ground_truth.json"), seen


def test_walk_reaches_the_accuracy_floor(walk_run):
    output, truth, _ = walk_run
    score = evaluate.score_sequence(output.result, truth).mean()
    assert score["r_detection"] >= 0.8
    assert score["e_dist"] <= 0.04
    assert score["joints"] <= 26


def test_one_skeleton_with_fixed_bone_lengths_on_every_frame(walk_run):
    output, truth, _ = walk_run
    result = output.result
    assert result.frames == truth.frames
    lengths = result.bone_lengths()[:, 1:]
    assert np.all(np.ptp(lengths, axis=0) < 1e-6 * truth.height + 1e-9)
    assert result.joint_names[0] == "hips" and result.parents[0] == -1
    for name in ("head_end", "hand.L_end", "hand.R", "shin.L", "thigh.R"):
        assert name in result.joint_names


def test_progress_covers_every_stage_and_ends_complete(walk_run):
    _, _, seen = walk_run
    stages = [p.stage for p in seen]
    for stage in ("shape", "intervals", "structure", "motion", "skinning"):
        assert stage in stages
    fractions = [p.fraction for p in seen]
    assert all(b >= a - 1e-9 for a, b in zip(fractions, fractions[1:]))
    assert fractions[-1] == pytest.approx(1.0)


def test_skin_weights_cover_the_rest_mesh(walk_run):
    output, _, _ = walk_run
    weights = output.skin_weights
    assert weights.shape == (len(output.rest_mesh.vertices), len(output.bone_names))
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)


def test_no_coherent_interval_is_a_structure_error_with_counts():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    capture = MeshArraysCapture([1, 2, 3, 4, 5, 6], [sphere.vertices] * 6, [sphere.faces] * 6)
    with pytest.raises(StructureError, match=r"no topologically coherent interval.*6 frames") \
            as info:
        pipeline.run_pipeline(pipeline.PipelineOptions(source=capture, jobs=1))
    assert info.value.exit_status == 3

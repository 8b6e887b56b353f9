"""BVH (core/bvh_export.py) and FBX export, checked by re-importing with Blender's importers."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from core.output import bvh_export  # noqa: E402
from test_blender_armature import HEIGHT, walking_result  # noqa: E402


@pytest.fixture
def ctx():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy.context
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _imported_joints(obj, result, names, n_frames, start=1):
    pose = bvh_export.solve_pose(result)
    reader = {}
    for b in range(pose.n_bones):
        reader[int(pose.head_joint[b])] = (names[b], "head")
    for b in range(pose.n_bones):
        t = int(pose.tail_joint[b])
        if t >= 0 and t not in reader:
            reader[t] = (names[b], "tail")
    out = np.full((n_frames, result.n_joints, 3), np.nan)
    scene = bpy.context.scene
    for f in range(n_frames):
        scene.frame_set(start + f)
        world = np.array(obj.matrix_world)
        for j, (bone, end) in reader.items():
            pb = obj.pose.bones[bone]
            p = np.array(pb.head if end == "head" else pb.tail)
            out[f, j] = world[:3, :3] @ p + world[:3, 3]
    return out


def test_bvh_is_y_up_and_reimports_exactly(ctx, tmp_path):
    result = walking_result(n_frames=30, seed=5, big=True)
    path = tmp_path / "walk.bvh"
    bvh_export.write_bvh(result, path, fps=24.0)
    text = path.read_text()
    assert text.startswith("HIERARCHY\nROOT hips")
    assert "Frame Time: 0.04166667" in text
    # Standard Y-up: the head's offset chain climbs in +Y, not +Z.
    first_offset = [float(v) for v in text.splitlines()[3].split()[1:]]
    assert first_offset[1] == pytest.approx(result.rest_positions()[0, 2], abs=1e-5)
    assert not list(tmp_path.glob(".*.tmp"))
    bpy.ops.import_anim.bvh(filepath=str(path))
    obj = ctx.view_layer.objects.active
    assert obj.type == "ARMATURE"
    pose = bvh_export.solve_pose(result)
    got = _imported_joints(obj, result, pose.bone_names, result.n_frames)
    err = np.linalg.norm(got - result.positions, axis=2)
    assert err.max() < 0.005 * HEIGHT, err.max()


def test_naming_presets():
    names = ["root", "hips", "thigh.L", "hand.R_end", "tail"]
    assert bvh_export.preset_names(names, "mixamo") == [
        "mixamorig:Root", "mixamorig:Hips", "mixamorig:LeftUpLeg", "mixamorig:RightHandIndex4",
        "mixamorig:tail"]
    assert bvh_export.preset_names(names, "unreal") == ["root", "pelvis", "thigh_l",
                                                         "hand_r_end", "tail"]
    assert bvh_export.preset_names(names, "blender") == names
    with pytest.raises(Exception, match="naming preset"):
        bvh_export.preset_names(names, "maya")


def test_bvh_with_preset_keeps_positions(ctx, tmp_path):
    result = walking_result(n_frames=10, seed=2)
    path = tmp_path / "ue.bvh"
    bvh_export.write_bvh(result, path, naming="unreal")
    assert "JOINT calf_l" in path.read_text()
    bpy.ops.import_anim.bvh(filepath=str(path))
    obj = ctx.view_layer.objects.active
    pose = bvh_export.solve_pose(result)
    names = bvh_export.preset_names(pose.bone_names, "unreal")
    got = _imported_joints(obj, result, names, result.n_frames)
    assert np.abs(got - result.positions).max() < 0.005 * HEIGHT

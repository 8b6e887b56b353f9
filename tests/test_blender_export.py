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


# --- Rigid fast clips through Blender's own importers at their default options ---------------

from importlib import import_module  # noqa: E402

import batch  # noqa: E402
from rigid_motion import rigid_clip_result  # noqa: E402
from rigid_motion import HEIGHT as CLIP_HEIGHT  # noqa: E402


def _operators(name):
    return import_module(f"{batch.package().__name__}.operators.{name}")


@pytest.mark.parametrize("spin", [0.0, 0.9])
def test_fast_clip_bvh_reimports_in_blender_on_every_frame(ctx, tmp_path, spin):
    result = rigid_clip_result(stride=15, spin=spin)
    path = tmp_path / "clip.bvh"
    bvh_export.write_bvh(result, path)
    bpy.ops.import_anim.bvh(filepath=str(path))
    obj = ctx.view_layer.objects.active
    pose = bvh_export.solve_pose(result)
    got = _imported_joints(obj, result, pose.bone_names, result.n_frames)
    err = np.linalg.norm(got - result.positions, axis=2)
    assert np.isfinite(err).all()
    assert err.max() < 0.005 * CLIP_HEIGHT, err.max()


def _fbx_joints(ctx, path, result, names):
    """Joints of an FBX read back with Blender's importer at its defaults (heads, and the
    exporter's ``_end`` leaf bones for the ends)."""
    before = set(bpy.data.objects)
    bpy.ops.import_scene.fbx(filepath=str(path))
    back = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")
    first = int(back.animation_data.action.frame_range[0])
    pose = bvh_export.solve_pose(result)
    readers = bvh_export.joint_readers(pose, result.positions[pose.rest_index])
    out = np.full(result.positions.shape, np.nan)
    for f in range(result.n_frames):
        ctx.scene.frame_set(first + f)
        world = np.array(back.matrix_world)
        for j, (b, end) in readers.items():
            bone = back.pose.bones[names[b] + ("_end" if end == "tail" else "")]
            out[f, j] = world[:3, :3] @ np.array(bone.head) + world[:3, 3]
    return out


@pytest.mark.parametrize("naming", ["blender", "mixamo"])
def test_fast_clip_fbx_reimports_in_blender_on_every_frame(ctx, tmp_path, naming):
    armature, writers = _operators("armature"), _operators("writers")
    result = rigid_clip_result(stride=15, spin=0.9, first_frame=7)
    arm = armature.build_armature(ctx, result, name="Clip")
    writers.store_result(arm, result)
    path = tmp_path / "clip.fbx"
    n_objects = len(bpy.data.objects)
    worst = writers.write_fbx(str(path), {"armature": arm}, naming=naming, context=ctx)
    assert worst < 1e-4
    assert len(bpy.data.objects) == n_objects and len(bpy.data.actions) == 1  # check cleaned up
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.fbx"]
    names = bvh_export.preset_names(list(arm["reebrig_bone_names"]), naming)
    got = _fbx_joints(ctx, path, result, names)
    err = np.linalg.norm(got - result.positions, axis=2)
    assert np.isfinite(err).all()
    assert err.max() < 0.005 * CLIP_HEIGHT, err.max()


def test_fbx_that_moves_differently_is_refused(ctx, tmp_path):
    """An armature whose keys no longer give its stored result (a rotation key lost) is not
    exported: one line, no file, nothing of the scene changed."""
    armature, writers = _operators("armature"), _operators("writers")
    result = rigid_clip_result(stride=15, frames=20)
    arm = armature.build_armature(ctx, result, name="Clip")
    writers.store_result(arm, result)
    bag = arm.animation_data.action.layers[0].strips[0].channelbag(arm.animation_data.action_slot)
    curve = next(c for c in bag.fcurves if 'thigh.L"].rotation_quaternion' in c.data_path)
    bag.fcurves.remove(curve)
    path = tmp_path / "bad.fbx"
    n_objects = len(bpy.data.objects)
    errors = import_module(f"{batch.package().__name__}.core.errors")
    with pytest.raises(errors.StructureError) as info:
        writers.write_fbx(str(path), {"armature": arm}, context=ctx)
    assert "\n" not in str(info.value) and "not written" in str(info.value)
    assert not list(tmp_path.iterdir())
    assert len(bpy.data.objects) == n_objects


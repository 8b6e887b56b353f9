"""Rigify Rig (operators/rigify_rig.py, op_rigify.py, batch --rigify): a Rigify human rig fitted to
the extracted skeleton whose deform bones follow the result on every frame, in IK and in FK."""

from importlib import import_module

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from test_batch import fake_pipeline  # noqa: E402,F401  (fixture)
from test_blender_armature import HEIGHT, walking_result  # noqa: E402

#: Where each joint of the walking result lies on the generated rig: (deform bone, tail?).
#: The torso's three links hips-spine-chest-neck make Rigify's four torso bones (the longest,
#: spine-chest, is halved), the neck link its two neck bones.
DEFORM_ENDS = {"hips": ("DEF-spine", False), "spine": ("DEF-spine.001", False),
               "chest": ("DEF-spine.003", False), "neck": ("DEF-spine.004", False),
               "head": ("DEF-spine.006", False), "head_end": ("DEF-spine.006", True)}
for _side in (".L", ".R"):
    for _bone in ("thigh", "shin", "foot", "toe", "upper_arm", "forearm", "hand"):
        DEFORM_ENDS[_bone + _side] = ("DEF-" + _bone + _side, False)
    DEFORM_ENDS["hand" + _side + "_end"] = ("DEF-hand" + _side, True)


@pytest.fixture
def ctx():
    pkg = batch.package()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    pkg.register()
    yield bpy.context
    pkg.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _module(name):
    return import_module(f"{batch.package().__name__}.operators.{name}")


def _snapshot():
    return {kind: sorted(x.name for x in getattr(bpy.data, kind))
            for kind in ("objects", "armatures", "meshes", "actions", "texts", "collections")}


def _extracted(context, result, name="Walker"):
    """The armature Extract makes, with its stored result, active."""
    arm = _module("armature").build_armature(context, result, name=name)
    _module("writers").store_result(arm, result)
    context.scene.reebrig.armature = arm
    return arm


def _ends(result) -> dict:
    """DEFORM_ENDS, with the clavicles' starts and the toe tips when the result has them."""
    ends = dict(DEFORM_ENDS)
    for side in (".L", ".R"):
        if "shoulder" + side in result.joint_names:
            ends["shoulder" + side] = ("DEF-shoulder" + side, False)
        if f"toe{side}_end" in result.joint_names:
            ends[f"toe{side}_end"] = ("DEF-toe" + side, True)
    return ends


def _deform_error(context, rig, result) -> np.ndarray:
    """(F, J) distance of each joint of :func:`_ends` to its deform bone's end, in heights."""
    rig.update_tag()  # the IK/FK switches are custom properties read by drivers
    ends = _ends(result)
    names = list(ends)
    err = np.empty((result.n_frames, len(names)))
    world = np.array(rig.matrix_world)
    for f, frame in enumerate(result.frames):
        context.scene.frame_set(frame)
        for k, joint in enumerate(names):
            bone, tail = ends[joint]
            pb = rig.pose.bones[bone]
            p = world[:3, :3] @ np.array(pb.tail if tail else pb.head) + world[:3, 3]
            err[f, k] = np.linalg.norm(p - result.positions[f, result.joint_index(joint)])
    return err / HEIGHT


def _canonical():
    """The synthetic body's whole skeleton (clavicles, toe tips) on a short arm swing."""
    synthetic = import_module(f"{batch.package().__name__}.core.synthetic.captures")
    return synthetic.motion_result(synthetic.arm_swing(frames=12))


def _straight():
    """The walking result with legs and arms straight in the rest pose (a T-pose capture):
    Rigify cannot generate a straight limb, so the metarig bends it by a hair."""
    import test_blender_armature as armature_test
    rest = armature_test.REST.copy()
    for upper in (6, 10, 14, 18):  # thigh -> shin -> foot, upper arm -> forearm -> hand
        a, c = rest[upper], rest[upper + 2]
        rest[upper + 1] = a + (c - a) * np.linalg.norm(rest[upper + 1] - a) / np.linalg.norm(c - a)
    saved, armature_test.REST = armature_test.REST, rest
    try:
        return walking_result(n_frames=10, seed=7, big=True)
    finally:
        armature_test.REST = saved


@pytest.mark.parametrize("make", [lambda: walking_result(n_frames=14, seed=2, big=True),
                                  _canonical, _straight], ids=["walking", "canonical", "straight"])
def test_rigify_rig_follows_the_result_in_ik_and_fk(ctx, make):
    result = make()
    source = _extracted(ctx, result)
    before = _snapshot()
    assert bpy.ops.reebrig.rigify() == {"FINISHED"}
    rig = ctx.view_layer.objects.active
    assert rig.name == "Walker.rig" and "rig_id" in rig.data  # a generated Rigify rig
    metarig = bpy.data.objects["Walker.metarig"]
    assert metarig.data.rigify_target_rig == rig and "face" not in metarig.data.bones
    # the metarig's bones sit on the rest joints (knees and elbows of limbs straight at rest
    # bent by a hair)
    rest = result.rest_positions()
    for bone in ("foot.L", "hand.R", "spine.006", "shin.L", "forearm.R"):
        nudge = 0.0 if bone in ("foot.L", "hand.R", "spine.006") else 0.002 * HEIGHT
        joint = rest[result.joint_index(bone if bone != "spine.006" else "head")]
        assert np.linalg.norm(np.array(metarig.data.bones[bone].head_local) - joint) < nudge + 1e-5
    # nothing temporary is left: the bake's copy, its action, its constraints
    now = _snapshot()
    assert set(now["objects"]) - set(before["objects"]) >= {"Walker.rig", "Walker.metarig"}
    assert not any("rigify_bake" in n for kind in now.values() for n in kind)
    assert not any(c.name == "ReebRig bake" for pb in rig.pose.bones for c in pb.constraints)
    assert source.animation_data.action.name in now["actions"]

    # keys on every frame of the result, on FK and IK controls alike
    from bpy_extras import anim_utils
    bag = anim_utils.animdata_get_channelbag_for_assigned_slot(rig.animation_data)
    keyed = {c.data_path.split('"')[1] for c in bag.fcurves}
    assert {"torso", "thigh_fk.L", "shin_fk.R", "upper_arm_fk.L", "hand_ik.R", "foot_ik.L",
            "thigh_ik_target.L", "neck", "head"} <= keyed
    for curve in bag.fcurves:
        co = np.empty(2 * len(curve.keyframe_points))
        curve.keyframe_points.foreach_get("co", co)
        assert np.array_equal(co[0::2], np.asarray(result.frames, dtype=float)), curve.data_path

    # the deform bones follow the joints on every frame, as generated (IK) and in FK
    parents = [rig.pose.bones[f"{limb}_parent{side}"] for limb in ("thigh", "upper_arm")
               for side in (".L", ".R")]
    assert all(pb["IK_FK"] == 0.0 for pb in parents)
    err_ik = _deform_error(ctx, rig, result)
    for pb in parents:
        pb["IK_FK"] = 1.0
    err_fk = _deform_error(ctx, rig, result)
    assert err_ik.max() < 0.01, err_ik.max()
    assert err_fk.max() < 0.01, err_fk.max()
    # the switch chooses between the two sets of keys: without the keys of its IK foot and
    # hand, the left limbs are lost in IK and still right in FK
    for curve in [c for c in bag.fcurves if '"foot_ik.L"' in c.data_path
                  or '"hand_ik.L"' in c.data_path]:
        bag.fcurves.remove(curve)
    ends = [list(_ends(result)).index(j) for j in ("foot.L", "hand.L")]
    assert _deform_error(ctx, rig, result)[:, ends].max() < 0.01
    for pb in parents:
        pb["IK_FK"] = 0.0
    assert _deform_error(ctx, rig, result)[:, ends].max() > 0.05


def test_non_human_result_keeps_the_plain_armature(ctx):
    base = walking_result(n_frames=10, seed=1)
    names = ["root"] + [f"limb_{j}" for j in range(1, base.n_joints)]
    result_mod = import_module(f"{batch.package().__name__}.core.formats.result")
    result = result_mod.KinematicResult(base.frames, names, base.parents, base.positions,
                                        base.intervals)
    _extracted(ctx, result, name="Creature")
    before = _snapshot()
    assert bpy.ops.reebrig.rigify() == {"CANCELLED"}
    assert _snapshot() == before
    with pytest.raises(_module("rigify_rig").NotHuman, match="no human joint names"):
        _module("rigify_rig").build_rigify(ctx, bpy.data.objects["Creature"], result)
    assert _snapshot() == before


def test_failure_leaves_the_scene_as_it_was(ctx, monkeypatch):
    rigify_rig = _module("rigify_rig")
    result = walking_result(n_frames=6, seed=4)
    source = _extracted(ctx, result)
    before = _snapshot()
    errors = import_module(f"{batch.package().__name__}.core.errors")

    def fail(*args, **kwargs):
        raise errors.ReebRigError("bake failed")

    monkeypatch.setattr(rigify_rig, "bake_motion", fail)  # after the metarig and the rig exist
    with pytest.raises(RuntimeError, match="bake failed"):  # the operator's error report
        bpy.ops.reebrig.rigify()
    assert _snapshot() == before
    assert ctx.view_layer.objects.active == source and source.mode == "OBJECT"


def test_batch_rigify(fake_pipeline, tmp_path, capsys):  # noqa: F811
    _, result, _ = fake_pipeline
    blend = tmp_path / "rig.blend"
    assert batch.main(["batch.py", "--meshes", str(tmp_path), "--rigify"]) == 2
    assert "--rigify" in capsys.readouterr().err
    assert batch.main(["batch.py", "--meshes", str(tmp_path), "--blend", str(blend),
                       "--rigify"]) == 0
    out = capsys.readouterr().out
    assert f"rigify: ReebRig.rig keyed on {result.n_frames} frames" in out
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    try:
        rig = bpy.data.objects["ReebRig.rig"]
        f = result.n_frames // 2
        bpy.context.scene.frame_set(result.frames[f])
        pb = rig.pose.bones["DEF-forearm.R"]
        assert np.linalg.norm(np.array(pb.head) - result.positions[
            f, result.joint_index("forearm.R")]) < 0.01 * HEIGHT
    finally:
        bpy.ops.wm.read_factory_settings(use_empty=True)

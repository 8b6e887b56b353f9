"""Bind Character (operators/op_bind.py, writers.bind_character): the user's own mesh, headless."""

from importlib import import_module

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from core.output.skinning import segment_distances  # noqa: E402
from core.synthetic.body import Body, JOINTS  # noqa: E402
from rigid_motion import HEIGHT, rigid_clip_result  # noqa: E402


def _ops(name):
    return import_module(f"{batch.package().__name__}.operators.{name}")


@pytest.fixture
def scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    batch.package().register()
    yield bpy.context
    batch.package().unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.mark.parametrize("method", ["AUTO", "REEBRIG"])
def test_bind_character_fits_and_follows_the_armature(scene, method):
    armature, writers = _ops("armature"), _ops("writers")
    result = rigid_clip_result(stride=15, frames=12)
    arm = armature.build_armature(scene, result, name="Rig")
    writers.store_result(arm, result)
    # The user's character: a body in the rest pose, modelled at half size somewhere else.
    rest = result.positions[0][[result.joint_names.index(n) for n in JOINTS]]
    mesh = Body(HEIGHT, voxel=HEIGHT / 48).mesh(rest)
    verts = 0.5 * np.asarray(mesh.vertices) + [3.0, -2.0, 0.7]
    obj = bpy.data.objects.new("Hero", writers.mesh_from_arrays("Hero", verts, mesh.faces))
    scene.collection.objects.link(obj)
    scene.view_layer.update()
    obj.select_set(True)
    arm.select_set(True)
    scene.view_layer.objects.active = arm
    assert bpy.ops.reebrig.bind_character(method=method) == {"FINISHED"}
    # Placed on the armature: its height and its soles on the floor under the pelvis.
    placed, _ = writers.mesh_arrays(obj)
    assert np.ptp(placed[:, 2]) == pytest.approx(arm["reebrig_height"], rel=1e-3)
    names, heads, tails = writers.bone_segments(arm)
    assert placed[:, 2].min() == pytest.approx(arm.data.bones["root"].head_local[2], abs=1e-4)
    dist_rest = segment_distances(placed, heads, tails)
    assert np.median(dist_rest.min(axis=1)) < 0.05 * HEIGHT
    # Bound: an Armature modifier, every vertex weighted.
    assert obj.parent is arm and any(m.type == "ARMATURE" and m.object is arm
                                     for m in obj.modifiers)
    assert all(len(v.groups) > 0 for v in obj.data.vertices)
    # Posed: each vertex keeps its distance to its nearest rest bone (it follows that bone).
    nearest = dist_rest.argmin(axis=1)
    scene.scene.frame_set(result.frames[-1])
    posed, _ = writers.mesh_arrays(obj, scene.evaluated_depsgraph_get())
    got = armature.joint_positions(scene, arm, result, frames=[result.frames[-1]])[0]
    assert np.abs(got - result.positions[-1]).max() < 1e-4
    world = np.array(arm.matrix_world)
    ph = np.array([world[:3, :3] @ arm.pose.bones[n].head + world[:3, 3] for n in names])
    pt = np.array([world[:3, :3] @ arm.pose.bones[n].tail + world[:3, 3] for n in names])
    dist_posed = segment_distances(posed, ph, pt)[np.arange(len(posed)), nearest]
    change = np.abs(dist_posed - dist_rest[np.arange(len(posed)), nearest])
    assert np.median(change) < 0.01 * HEIGHT
    assert np.abs(posed - placed).max() > 0.2 * HEIGHT          # it did move with the rig


def test_bind_character_refuses_what_it_cannot_bind(scene):
    armature, writers = _ops("armature"), _ops("writers")
    result = rigid_clip_result(frames=3)
    arm = armature.build_armature(scene, result, name="Rig")
    flat = writers.mesh_from_arrays("Flat", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    obj = bpy.data.objects.new("Flat", flat)
    scene.collection.objects.link(obj)
    errors = import_module(f"{batch.package().__name__}.core.errors")
    with pytest.raises(errors.InputError, match="Flat: the mesh is flat"):
        writers.bind_character(scene, obj, arm)
    assert obj.parent is None and not obj.modifiers

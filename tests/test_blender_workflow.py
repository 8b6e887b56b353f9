"""Import -> bind -> export in Blender, and operators leave other objects untouched."""

import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from core.output import bvh_export  # noqa: E402
from test_blender_armature import HEIGHT, walking_result  # noqa: E402


def _mod(name):
    from importlib import import_module
    return import_module(f"{batch.package().__name__}.{name}")


@pytest.fixture
def ctx():
    pkg = batch.package()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    pkg.register()
    cube = bpy.data.objects.new("Bystander", bpy.data.meshes.new("BystanderMesh"))
    bpy.context.scene.collection.objects.link(cube)
    cube.location = (5.0, -3.0, 0.25)
    cube.data.vertices.add(1)
    yield bpy.context
    assert "Bystander" in bpy.data.objects
    by = bpy.data.objects["Bystander"]
    assert tuple(by.location) == pytest.approx((5.0, -3.0, 0.25))
    assert by.parent is None and len(by.modifiers) == 0 and len(by.vertex_groups) == 0
    assert by.animation_data is None
    pkg.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _body_mesh(result):
    """Capsules around every bone of the rest pose, fused into one mesh."""
    pose = bvh_export.solve_pose(result)
    parts = []
    for b in range(pose.n_bones):
        h, t = pose.rest_head[b], pose.rest_tail[b]
        length = np.linalg.norm(t - h)
        cap = trimesh.creation.capsule(height=length, radius=0.03, count=[8, 8])
        cap.apply_translation([0, 0, length / 2])
        align = trimesh.geometry.align_vectors([0, 0, 1], (t - h) / length)
        cap.apply_transform(align)
        cap.apply_translation(h)
        parts.append(cap)
    return trimesh.util.concatenate(parts)


def assert_mesh_follows_capture(ctx, obj, capture, frames, height):
    """On every frame the evaluated mesh of ``obj`` is within 0.02 ``height`` (mean symmetric
    surface distance) of the capture's mesh of that frame."""
    from scipy.spatial import cKDTree
    writers = _mod("operators.writers")
    for i, frame in enumerate(frames):
        ctx.scene.frame_set(frame)
        deformed, _ = writers.mesh_arrays(obj, ctx.evaluated_depsgraph_get())
        target = capture.load(i).vertices
        dist = 0.5 * (cKDTree(target).query(deformed)[0].mean()
                      + cKDTree(deformed).query(target)[0].mean())
        assert dist < 0.02 * height, (frame, dist / height)


def test_import_sequence_plays_back(ctx, tmp_path):
    for i, frame in enumerate((3, 4, 5, 6)):
        mesh = trimesh.creation.icosphere(subdivisions=1 + (i % 2), radius=0.5)
        mesh.apply_translation([0.2 * i, 0, 1.0])
        mesh.export(tmp_path / f"body_{frame:03d}.obj")
    status = bpy.ops.reebrig.import_sequence(directory=str(tmp_path))
    assert status == {"FINISHED"}
    col = ctx.scene.reebrig.collection
    assert col is not None and len(col.objects) == 4
    assert (ctx.scene.frame_start, ctx.scene.frame_end) == (3, 6)
    for frame in (3, 4, 5, 6):
        ctx.scene.frame_set(frame)
        visible = [o for o in col.objects if not o.hide_viewport]
        assert [o["reebrig_frame"] for o in visible] == [frame]
        assert visible[0].matrix_world.translation.length == pytest.approx(0.0)
        verts = np.array([v.co for v in visible[0].data.vertices])
        assert verts[:, 0].mean() == pytest.approx(0.2 * (frame - 3), abs=1e-3)
    # A missing folder is reported, naming it, and changes nothing.
    n = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="nowhere"):
        bpy.ops.reebrig.import_sequence(directory=str(tmp_path / "nowhere"))
    assert len(bpy.data.objects) == n


def test_long_sequences_stream_through_geometry_nodes(ctx, tmp_path):
    sequence = _mod("operators.sequence")
    for i, frame in enumerate((1, 2, 4)):  # frame 3 is missing: it shows frame 2
        mesh = trimesh.creation.icosphere(subdivisions=1 + (i % 2), radius=0.5)
        mesh.apply_translation([0.2 * i, 0.1, 1.0])
        mesh.export(tmp_path / f"f{frame}.ply")
    col = sequence.import_sequence(ctx, str(tmp_path), up="Y", scale=2.0, stream=True)
    assert len(col.objects) == 1
    obj = col.objects[0]
    writers = _mod("operators.writers")
    expect = {1: (0.0, 42), 2: (0.4, 162), 3: (0.4, 162), 4: (0.8, 42)}
    for frame, (x, n) in expect.items():
        ctx.scene.frame_set(frame)
        verts, _ = writers.mesh_arrays(obj, ctx.evaluated_depsgraph_get())
        assert len(verts) == n
        # Y-up converted to Z-up: (x, y, z) -> (x, -z, y), then scaled.
        assert verts.mean(axis=0) == pytest.approx((x, -2.0, 0.2), abs=1e-3)
    capture = sequence.capture_from_scene(ctx, col)
    assert list(capture.frames) == [1, 2, 4]


def test_bind_deforms_the_mesh_with_the_armature(ctx):
    writers = _mod("operators.writers")
    armature = _mod("operators.armature")
    result = walking_result(n_frames=20, seed=4)
    arm = armature.build_armature(ctx, result, name="Rig")
    writers.store_result(arm, result)
    body = _body_mesh(result)
    mesh_obj = bpy.data.objects.new("Body", writers.mesh_from_arrays("Body", body.vertices,
                                                                     body.faces))
    ctx.scene.collection.objects.link(mesh_obj)
    for o in ctx.view_layer.objects.selected:
        o.select_set(False)
    mesh_obj.select_set(True)
    arm.select_set(True)
    ctx.view_layer.objects.active = arm
    assert bpy.ops.reebrig.bind(method="REEBRIG") == {"FINISHED"}
    assert mesh_obj.parent == arm
    assert any(m.type == "ARMATURE" and m.object == arm for m in mesh_obj.modifiers)
    names, _, _ = writers.bone_segments(arm)
    assert sorted(g.name for g in mesh_obj.vertex_groups) == sorted(names)
    pose = bvh_export.solve_pose(result)
    # Vertices near the middle of a bone follow that bone rigidly.
    from core.output import skinning
    d = skinning.segment_distances(body.vertices, pose.rest_head, pose.rest_tail)
    owner = d.argmin(axis=1)
    for f in (5, 13):
        ctx.scene.frame_set(result.frames[f])
        got, _ = writers.mesh_arrays(mesh_obj, ctx.evaluated_depsgraph_get())
        expected = pose.head[f, owner] + np.einsum(
            "vij,vj->vi", pose.rotation[f, owner], body.vertices - pose.rest_head[owner])
        err = np.linalg.norm(got - expected, axis=1)
        assert np.median(err) < 0.005 * HEIGHT
        assert np.mean(err) < 0.02 * HEIGHT


def test_fbx_export_with_preset_reimports(ctx, tmp_path):
    writers = _mod("operators.writers")
    armature = _mod("operators.armature")
    result = walking_result(n_frames=12, seed=6)
    arm = armature.build_armature(ctx, result, name="Rig")
    writers.store_result(arm, result)
    ctx.view_layer.objects.active = arm
    path = tmp_path / "rig.fbx"
    assert bpy.ops.reebrig.export_fbx(filepath=str(path), naming="unreal") == {"FINISHED"}
    assert path.stat().st_size > 1000
    assert "thigh.L" in arm.data.bones  # names restored after the export
    before = set(bpy.data.objects)
    # Blender's FBX importer shifts keys by one frame unless anim_offset is 0 (the file holds
    # absolute times, frame / fps, as other tools read them).
    bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0.0)
    imported = [o for o in set(bpy.data.objects) - before if o.type == "ARMATURE"]
    assert len(imported) == 1
    bones = imported[0].data.bones
    assert "thigh_l" in bones and "pelvis" in bones and "thigh.L" not in bones
    # Baked keys put every bone's head (every non-tip joint) back on every frame.
    pose = bvh_export.solve_pose(result)
    imported[0]["reebrig_bone_names"] = bvh_export.preset_names(pose.bone_names, "unreal")
    got = armature.joint_positions(ctx, imported[0], result)
    heads = [int(j) for j in pose.head_joint]
    assert np.abs(got[:, heads] - result.positions[:, heads]).max() < 0.005 * HEIGHT
    from bpy_extras import anim_utils
    bag = anim_utils.animdata_get_channelbag_for_assigned_slot(imported[0].animation_data)
    assert {len(c.keyframe_points) for c in bag.fcurves} == {result.n_frames}
    # Leaf bones carry the chain ends (head top, hand and toe tips) and only those.
    ends = sorted(b.name for b in bones if not b.children)
    assert ends and all(name.endswith("_end") for name in ends)
    assert "head_end" in ends and not any(b.name.startswith(("thigh", "calf")) and
                                          b.name.endswith("_end") for b in bones)
    # BVH through the operator too.
    ctx.view_layer.objects.active = arm
    bvh = tmp_path / "rig.bvh"
    assert bpy.ops.reebrig.export_bvh(filepath=str(bvh), naming="mixamo") == {"FINISHED"}
    assert "ROOT mixamorig:Hips" in bvh.read_text()
    # The structure overlay marks the intervals.
    ctx.scene.reebrig.armature = arm
    assert bpy.ops.reebrig.show_structure() == {"FINISHED"}
    assert [m.name for m in ctx.scene.timeline_markers] == ["ReebRig coherent 10-21"]


def test_bound_capture_mesh_follows_a_synthetic_walk(ctx, tmp_path):
    """Rig the ground-truth skeleton of a synthetic walk, bind the rest-frame capture mesh with
    ReebRig weights: on every frame the deformed mesh is within 0.02 H (mean symmetric surface
    distance) of that frame's capture."""
    from core.output import evaluate
    from core.synthetic import captures as synthetic
    from core.capture.meshes import open_capture
    from core.formats.result import KinematicResult
    writers = _mod("operators.writers")
    armature = _mod("operators.armature")
    summary = synthetic.write_capture(tmp_path / "walk", synthetic.walk(frames=10), jobs=1)
    truth = evaluate.read_ground_truth(tmp_path / "walk" / "ground_truth.json")
    result = KinematicResult(truth.frames, list(truth.joint_names), truth.parent_indices(),
                             truth.positions)
    arm = armature.build_armature(ctx, result, name="Walker")
    capture = open_capture(tmp_path / "walk" / "meshes", vertex_budget=None)
    rest = capture.load(0)
    body = bpy.data.objects.new("Body", writers.mesh_from_arrays("Body", rest.vertices,
                                                                 rest.faces))
    ctx.scene.collection.objects.link(body)
    assert writers.bind_mesh(ctx, body, arm) == "REEBRIG"
    assert_mesh_follows_capture(ctx, body, capture, result.frames, summary.height)


def test_automatic_weights_or_fallback(ctx):
    writers = _mod("operators.writers")
    armature = _mod("operators.armature")
    result = walking_result(n_frames=4, seed=2)
    arm = armature.build_armature(ctx, result, name="Rig")
    body = _body_mesh(result)
    mesh_obj = bpy.data.objects.new("Body", writers.mesh_from_arrays("Body", body.vertices,
                                                                     body.faces))
    ctx.scene.collection.objects.link(mesh_obj)
    used = writers.bind_mesh(ctx, mesh_obj, arm, method="AUTO")
    assert used in ("AUTO", "REEBRIG (bone heat failed)")
    names = writers.bone_segments(arm)[0]
    assert writers._weighted_vertices(mesh_obj, names).all()
    assert sum(m.type == "ARMATURE" for m in mesh_obj.modifiers) == 1
    assert mesh_obj.parent == arm


def test_render_preview_writes_png_and_cleans_up(ctx, tmp_path):
    writers = _mod("operators.writers")
    armature = _mod("operators.armature")
    result = walking_result(n_frames=6, seed=2)
    arm = armature.build_armature(ctx, result, name="Rig")
    body = _body_mesh(result)
    mesh_obj = bpy.data.objects.new("Body", writers.mesh_from_arrays("Body", body.vertices,
                                                                     body.faces))
    ctx.scene.collection.objects.link(mesh_obj)
    writers.bind_mesh(ctx, mesh_obj, arm)
    before = sorted(o.name for o in bpy.data.objects)
    out = tmp_path / "preview.png"
    writers.render_preview(str(out), {"armature": arm, "mesh": mesh_obj}, frame=12,
                           size=(96, 96))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(o.name for o in bpy.data.objects) == before
    from PIL import Image
    pixels = np.asarray(Image.open(out).convert("RGB"), dtype=float)
    assert pixels.shape == (96, 96, 3)
    orange = (pixels[..., 0] > pixels[..., 2] + 25)  # bone sticks show through the mesh
    assert orange.sum() > 10


def test_alembic_file_through_blenders_importer(ctx, tmp_path):
    sequence = _mod("operators.sequence")
    writers = _mod("operators.writers")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    src = bpy.data.objects.new("Ball", writers.mesh_from_arrays("Ball", sphere.vertices,
                                                                sphere.faces))
    ctx.scene.collection.objects.link(src)
    src.location = (0.0, 0.0, 1.0)
    src.keyframe_insert("location", frame=1)
    src.location = (1.0, 0.0, 1.0)
    src.keyframe_insert("location", frame=5)
    ctx.scene.frame_start, ctx.scene.frame_end = 1, 5
    for o in ctx.view_layer.objects.selected:
        o.select_set(False)
    src.select_set(True)
    path = tmp_path / "ball.abc"
    assert bpy.ops.wm.alembic_export(filepath=str(path), selected=True, start=1, end=5,
                                     as_background_job=False) == {"FINISHED"}
    bpy.data.objects.remove(src)
    assert bpy.ops.reebrig.import_sequence(filepath=str(path)) == {"FINISHED"}
    col = ctx.scene.reebrig.collection
    meshes = [o for o in col.all_objects if o.type == "MESH"]
    assert len(meshes) == 1
    capture = sequence.capture_from_scene(ctx, col)
    assert list(capture.frames) == [1, 2, 3, 4, 5]
    first, last = capture.load(0), capture.load(4)
    assert last.vertices.mean(axis=0)[0] - first.vertices.mean(axis=0)[0] == pytest.approx(
        1.0, abs=1e-3)


def test_demo_capture_operator_writes_and_imports(ctx, tmp_path):
    status = bpy.ops.reebrig.demo_capture(directory=str(tmp_path / "demo"), frames=6)
    assert status == {"FINISHED"}
    assert (tmp_path / "demo" / "ground_truth.json").exists()
    s = ctx.scene.reebrig
    assert s.collection is not None and len(s.collection.objects) == 6
    assert s.source == str(tmp_path / "demo" / "meshes")

"""Blender camera <-> OpenCV K, R, t: a world point projected by Blender's camera
(world_to_camera_view) lands on the same pixel as through the exported K, R, t."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from core.capture.cameras import look_at, ring_rig  # noqa: E402


def _mod(name):
    from importlib import import_module
    return import_module(f"{batch.package().__name__}.{name}")


@pytest.fixture
def scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def _points(rng, centre, n=50, spread=0.6):
    return np.asarray(centre) + rng.uniform(-spread, spread, (n, 3))


@pytest.mark.parametrize("setup", [
    dict(res=(320, 320), pct=100, lens=50.0, fit="AUTO", shift=(0.0, 0.0), aspect=(1, 1)),
    dict(res=(640, 360), pct=50, lens=35.0, fit="AUTO", shift=(0.1, -0.05), aspect=(1, 1)),
    dict(res=(300, 500), pct=100, lens=28.0, fit="AUTO", shift=(-0.07, 0.12), aspect=(1, 1)),
    dict(res=(400, 300), pct=100, lens=60.0, fit="VERTICAL", shift=(0.02, 0.03), aspect=(1, 1)),
    dict(res=(400, 300), pct=100, lens=42.0, fit="HORIZONTAL", shift=(0.0, 0.1), aspect=(1, 1.5)),
    dict(res=(360, 400), pct=100, lens=42.0, fit="AUTO", shift=(0.05, 0.0), aspect=(2, 1)),
])
def test_blender_camera_projects_like_exported_K_R_t(scene, setup):
    cams = _mod("operators.blender_cameras")
    rng = np.random.default_rng(hash(str(setup)) % 2 ** 32)
    r = scene.render
    r.resolution_x, r.resolution_y = setup["res"]
    r.resolution_percentage = setup["pct"]
    r.pixel_aspect_x, r.pixel_aspect_y = setup["aspect"]
    data = bpy.data.cameras.new("Cam")
    data.lens, data.sensor_fit = setup["lens"], setup["fit"]
    data.sensor_width, data.sensor_height = 36.0, 24.0
    data.shift_x, data.shift_y = setup["shift"]
    obj = bpy.data.objects.new("Cam", data)
    scene.collection.objects.link(obj)
    obj.location = rng.uniform(-4, 4, 3)
    obj.rotation_euler = rng.uniform(-np.pi, np.pi, 3)
    obj.scale = (1.0, 2.0, 0.5)  # object scale must not matter
    bpy.context.view_layer.update()
    cam = cams.opencv_from_blender(obj, scene)
    w, h = cams.render_size(scene)
    assert (cam.width, cam.height) == (w, h)
    np.testing.assert_allclose(cam.center, obj.matrix_world.translation, atol=1e-5)
    forward = -np.array(obj.matrix_world.to_3x3().normalized().col[2])
    ahead = cam.center + 5.0 * forward
    X = _points(rng, ahead, spread=1.5)
    uv = cam.project(X)
    ref = np.array([cams.blender_pixel(scene, obj, p) for p in X])
    np.testing.assert_allclose(uv, ref, atol=1e-3)
    # The frame's corners are the image's corners.
    from mathutils import Matrix
    loc, rot, _ = obj.matrix_world.decompose()
    unscaled = Matrix.LocRotScale(loc, rot, None)
    corners = [unscaled @ v for v in data.view_frame(scene=scene)]
    uvc = cam.project(np.array(corners))
    assert np.allclose(np.sort(uvc[:, 0]), [0, 0, w, w], atol=1e-3)
    assert np.allclose(np.sort(uvc[:, 1]), [0, 0, h, h], atol=1e-3)


def test_opencv_camera_round_trips_through_blender(scene):
    cams = _mod("operators.blender_cameras")
    rng = np.random.default_rng(7)
    rig = ring_rig(5, width=320, height=240)
    rig.append(look_at("down", (0.3, 0.2, 6.0), (0, 0, 0.9), focal_px=400, width=320,
                       height=240))
    for c in rig:
        obj = cams.blender_from_opencv(c, scene)
        bpy.context.view_layer.update()
        back = cams.opencv_from_blender(obj, scene)
        np.testing.assert_allclose(back.K, c.K, atol=1e-6)
        np.testing.assert_allclose(back.R, c.R, atol=1e-6)
        np.testing.assert_allclose(back.t, c.t, atol=1e-5)
        X = _points(rng, (0, 0, 0.9))
        ref = np.array([cams.blender_pixel(scene, obj, p) for p in X])
        np.testing.assert_allclose(c.project(X), ref, atol=1e-3)
    assert sorted(o.name for o in cams.scene_cameras(scene)) == sorted(c.name for c in rig)


def test_principal_point_and_pixel_aspect_round_trip(scene):
    from core.capture.cameras import Camera
    cams = _mod("operators.blender_cameras")
    c0 = look_at("c", (0, -4, 1), (0, 0, 1), focal_px=300, width=200, height=150)
    K = c0.K.copy()
    K[0, 2], K[1, 2], K[1, 1] = 90.0, 80.0, 250.0
    c = Camera("odd", K, c0.R, c0.t, 200, 150)
    obj = cams.blender_from_opencv(c, scene)
    bpy.context.view_layer.update()
    back = cams.opencv_from_blender(obj, scene)
    np.testing.assert_allclose(back.K, K, atol=1e-6)
    X = _points(np.random.default_rng(2), (0, 0, 1))
    ref = np.array([cams.blender_pixel(scene, obj, p) for p in X])
    np.testing.assert_allclose(c.project(X), ref, atol=1e-3)


def test_orthographic_and_skew_are_refused(scene):
    from core.capture.cameras import Camera
    cams = _mod("operators.blender_cameras")
    ReebRigError = _mod("core.errors").ReebRigError  # the package's own class
    data = bpy.data.cameras.new("Ortho")
    data.type = "ORTHO"
    obj = bpy.data.objects.new("Ortho", data)
    scene.collection.objects.link(obj)
    with pytest.raises(ReebRigError, match="perspective"):
        cams.opencv_from_blender(obj, scene)
    K = np.array([[300.0, 5.0, 160], [0, 300, 160], [0, 0, 1]])
    with pytest.raises(ReebRigError, match="skew"):
        cams.blender_from_opencv(Camera("s", K, np.eye(3), [0, 0, 5], 320, 320), scene)


def _animated_sphere_scene(scene, rig):
    cams = _mod("operators.blender_cameras")
    for c in rig:
        cams.blender_from_opencv(c, scene)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, radius=0.45,
                                         location=(-0.2, 0.0, 0.9))
    sphere = bpy.context.active_object
    sphere.keyframe_insert("location", frame=1)
    sphere.location = (0.2, 0.1, 1.0)
    sphere.keyframe_insert("location", frame=3)
    scene.frame_start, scene.frame_end = 1, 3
    # Something that must not appear in "selected only" renders.
    bpy.ops.mesh.primitive_cube_add(size=0.3, location=(0.0, 0.0, 0.1))
    cube = bpy.context.active_object
    cube.select_set(False)
    sphere.select_set(True)
    return sphere, cube


def test_render_silhouettes_writes_the_capture_contract(scene, tmp_path):
    from core.capture.cameras import read_cameras_json
    from core.capture.silhouette import read_silhouette, render_silhouette
    render = _mod("operators.render_silhouettes")
    rig = ring_rig(6, width=160, height=160)
    sphere, cube = _animated_sphere_scene(scene, rig)
    scene.render.engine = "CYCLES"
    info = render.render_silhouettes(bpy.context, tmp_path, selected_only=True)
    assert scene.render.engine == "CYCLES" and not cube.hide_render  # settings restored
    assert info["frames"] == [1, 2, 3] and len(info["cameras"]) == 6
    back = read_cameras_json(tmp_path / "cameras.json")
    by_name = {c.name: c for c in rig}
    for c in back:
        ref = by_name[c.name]
        np.testing.assert_allclose(c.K, ref.K, atol=1e-6)
        np.testing.assert_allclose(c.R, ref.R, atol=1e-6)
        np.testing.assert_allclose(c.t, ref.t, atol=1e-5)
    assert np.all(back.volume[0] < [-0.65, -0.45, 0.45])
    assert np.all(back.volume[1] > [0.65, 0.55, 1.45])
    # Each PNG is the silhouette of the evaluated sphere through the exported camera.
    for f in (1, 3):
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = sphere.evaluated_get(dg)
        M = np.array(ev.matrix_world)
        mesh = ev.to_mesh()
        mesh.calc_loop_triangles()
        V = np.array([tuple(v.co) for v in mesh.vertices]) @ M[:3, :3].T + M[:3, 3]
        F = np.array([tuple(t.vertices) for t in mesh.loop_triangles])
        ev.to_mesh_clear()
        for c in back:
            got = read_silhouette(tmp_path / c.name / f"{f:04d}.png", shape=(160, 160))
            ref = render_silhouette(c, V, F)
            iou = (got & ref).sum() / (got | ref).sum()
            assert iou > 0.97, (c.name, f, iou)


def test_import_multiview_builds_the_hull_sequence(scene, tmp_path):
    render = _mod("operators.render_silhouettes")
    imp = _mod("operators.import_multiview")
    rig = ring_rig(6, width=160, height=160)
    _animated_sphere_scene(scene, rig)
    render.render_silhouettes(bpy.context, tmp_path, selected_only=True)
    for use_scene in (False, True):
        col = imp.import_multiview(bpy.context, tmp_path, resolution=64,
                                   use_scene_cameras=use_scene)
        objs = sorted(col.objects, key=lambda o: o["reebrig_frame"])
        assert [o["reebrig_frame"] for o in objs] == [1, 2, 3]
        for o, centre in zip(objs, [(-0.2, 0, 0.9), (0.0, 0.05, 0.95), (0.2, 0.1, 1.0)]):
            V = np.array([tuple(v.co) for v in o.data.vertices])
            np.testing.assert_allclose(V.mean(axis=0), centre, atol=0.03)
            assert 0.42 < np.linalg.norm(V - V.mean(0), axis=1).mean() < 0.52
        scene.frame_set(2)
        bpy.context.view_layer.update()
        visible = [o["reebrig_frame"] for o in objs if not o.hide_get() and not o.hide_viewport]
        assert visible == [2]
    # A broken capture leaves nothing behind.
    (tmp_path / rig[0].name / "0002.png").write_bytes(b"broken")
    before = (len(bpy.data.objects), len(bpy.data.collections))
    with pytest.raises(_mod("core.errors").ReebRigError, match="cannot read image"):
        imp.import_multiview(bpy.context, tmp_path, resolution=32)
    assert (len(bpy.data.objects), len(bpy.data.collections)) == before


def test_operators_render_then_import(scene, tmp_path):
    pkg = batch.package()
    pkg.register()
    try:
        rig = ring_rig(4, width=96, height=96)
        _animated_sphere_scene(scene, rig)
        out = tmp_path / "mv"
        assert bpy.ops.reebrig.render_silhouettes(directory=str(out), use_scene_range=False,
                                                  frame_start=2, frame_end=3,
                                                  selected_only=True) == {"FINISHED"}
        assert sorted(p.name for p in (out / rig[0].name).iterdir()) == ["0002.png", "0003.png"]
        assert scene.reebrig.kind == "multiview" and scene.reebrig.source == str(out)
        assert bpy.ops.reebrig.import_multiview(directory=str(out), resolution=48) == {"FINISHED"}
        col = scene.reebrig.collection
        assert col is not None and scene.reebrig.kind == "meshes"
        assert sorted(o["reebrig_frame"] for o in col.objects) == [2, 3]
        assert (scene.frame_start, scene.frame_end) == (2, 3)
        # An error is reported as one line (bpy.ops turns the report into a RuntimeError in
        # background mode) and changes nothing.
        n = len(bpy.data.objects)
        with pytest.raises(RuntimeError, match="cameras.json: no such file"):
            bpy.ops.reebrig.import_multiview(directory=str(tmp_path))
        assert len(bpy.data.objects) == n
    finally:
        pkg.unregister()

"""Blender camera <-> OpenCV K, R, t: a world point projected by Blender's camera
(world_to_camera_view) lands on the same pixel as through the exported K, R, t."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from core.cameras import look_at, ring_rig  # noqa: E402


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
    from core.cameras import Camera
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
    from core.cameras import Camera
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

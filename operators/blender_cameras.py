"""Blender cameras <-> OpenCV cameras (``core.capture.cameras.Camera``: K, R, t; DESIGN.md).

Blender's camera looks down its local -Z with +Y up in the image; OpenCV's looks down +Z with
+Y down, so ``R_cv = diag(1, -1, -1) R_world->blender`` and ``t_cv = -R_cv C``. The intrinsics
follow Blender's sensor model: the sensor (``sensor_fit`` AUTO/HORIZONTAL/VERTICAL) spans the
render width or height (pixel aspect included), ``lens`` is the focal length in mm, ``shift``
moves the principal point by a fraction of the larger (fitted) image side. Blender's normalised
view coordinates (``bpy_extras.object_utils.world_to_camera_view``: (0, 0) at the bottom-left
corner of the frame) map to OpenCV pixels by ``u = x * width``, ``v = (1 - y) * height``, so
the top-left pixel's centre is (0.5, 0.5) in both.
"""

from __future__ import annotations


import bpy
import numpy as np
from mathutils import Matrix

from ..core.capture.cameras import Camera
from ..core.errors import InputError

_FLIP = np.diag([1.0, -1.0, -1.0])


def render_size(scene) -> tuple[int, int]:
    """The scene's output size in pixels (resolution times percentage)."""
    r = scene.render
    pct = r.resolution_percentage / 100.0
    return int(round(r.resolution_x * pct)), int(round(r.resolution_y * pct))


def _fit(cam_data, width, height, aspect_x, aspect_y):
    fit = cam_data.sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if width * aspect_x >= height * aspect_y else "VERTICAL"
        sensor = cam_data.sensor_width
    else:
        sensor = cam_data.sensor_width if fit == "HORIZONTAL" else cam_data.sensor_height
    return fit, sensor


def opencv_from_blender(obj, scene=None) -> Camera:
    """The OpenCV camera of a Blender camera object, at the scene's render size.

    Parameters
    ----------
    obj : bpy.types.Object
        A camera object (perspective; object scale is ignored).
    scene : bpy.types.Scene, optional
        Supplies the resolution and pixel aspect (default: the current scene).

    Returns
    -------
    core.capture.cameras.Camera
        Named after the object.
    """
    scene = scene or bpy.context.scene
    if obj is None or obj.type != "CAMERA":
        raise InputError(f"{getattr(obj, 'name', obj)}: not a camera object")
    cam = obj.data
    if cam.type != "PERSP":
        raise InputError(f"{obj.name}: only perspective cameras are supported "
                         f"(this one is {cam.type.lower()})")
    width, height = render_size(scene)
    ax, ay = scene.render.pixel_aspect_x, scene.render.pixel_aspect_y
    fit, sensor = _fit(cam, width, height, ax, ay)
    par = ay / ax  # pixel aspect ratio
    view = width if fit == "HORIZONTAL" else par * height
    px_per_mm = view / sensor
    fx = cam.lens * px_per_mm
    fy = fx / par
    cx = width / 2.0 - cam.shift_x * view
    cy = height / 2.0 + cam.shift_y * view / par
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    loc, rot, _ = obj.matrix_world.decompose()
    R_b2w = np.array(rot.to_matrix())
    R = _FLIP @ R_b2w.T
    t = -R @ np.array(loc)
    return Camera(obj.name, K, R, t, width, height)


def scene_cameras(scene=None, selected_only: bool = False) -> list:
    """The scene's camera objects, sorted by name (the order of ``cameras.json``)."""
    scene = scene or bpy.context.scene
    objs = [o for o in scene.objects if o.type == "CAMERA"
            and (not selected_only or o.select_get())]
    return sorted(objs, key=lambda o: o.name)


def blender_from_opencv(camera: Camera, scene=None, collection=None, obj=None,
                        set_resolution: bool = True):
    """A Blender camera object reproducing an OpenCV camera.

    The scene's resolution is set to the camera's size when ``set_resolution`` (Blender has
    one resolution per scene: an InputError when it differs and is not to be set). Uses a
    horizontal sensor fit of 36 mm; ``fx != fy`` becomes a pixel aspect; skew is refused.

    Returns
    -------
    bpy.types.Object
        ``obj`` updated, or a new camera object linked to ``collection`` (default: the scene's).
    """
    scene = scene or bpy.context.scene
    K = np.asarray(camera.K, dtype=float)
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
        raise InputError(f"camera {camera.name!r}: K has skew or a last row other than "
                         "(0, 0, 1); Blender cameras cannot reproduce it")
    r = scene.render
    if set_resolution:
        r.resolution_x, r.resolution_y, r.resolution_percentage = camera.width, camera.height, 100
    elif render_size(scene) != (camera.width, camera.height):
        raise InputError(f"camera {camera.name!r}: {camera.width}x{camera.height} differs from "
                         f"the scene's render size {render_size(scene)}")
    fx, fy = K[0, 0], K[1, 1]
    par = fx / fy
    if par >= 1:
        r.pixel_aspect_x, r.pixel_aspect_y = 1.0, par
    else:
        r.pixel_aspect_x, r.pixel_aspect_y = 1.0 / par, 1.0
    if obj is None:
        data = bpy.data.cameras.new(camera.name)
        obj = bpy.data.objects.new(camera.name, data)
        (collection or scene.collection).objects.link(obj)
    data = obj.data
    data.type = "PERSP"
    data.sensor_fit = "HORIZONTAL"
    data.sensor_width = 36.0
    width = camera.width
    data.lens = fx * data.sensor_width / width
    data.shift_x = (width / 2.0 - K[0, 2]) / width
    data.shift_y = (K[1, 2] - camera.height / 2.0) * par / width
    R_w2b = _FLIP @ np.asarray(camera.R)
    M = np.eye(4)
    M[:3, :3] = R_w2b.T
    M[:3, 3] = camera.center
    obj.matrix_world = Matrix(M.tolist())
    # Far enough clipping for the whole capture.
    data.clip_start = min(data.clip_start, 0.05)
    data.clip_end = max(data.clip_end, 10.0 * float(np.linalg.norm(camera.center)) + 100.0)
    return obj


def blender_pixel(scene, obj, point) -> tuple[float, float]:
    """Pixel (u, v) of a world point through Blender's own camera model
    (``world_to_camera_view``), in the OpenCV image convention."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    co = world_to_camera_view(scene, obj, Vector(point))
    width, height = render_size(scene)
    return co.x * width, (1.0 - co.y) * height


CLASSES = ()

"""Workbench stills for the quality report (``core.output.report`` draws everything else).

``report_renders`` renders, in a temporary scene that is removed afterwards (the user's scenes
are not changed), the rest-frame mesh with the extracted skeleton from the front and the side
(with each joint's pixel position, so the report names the joints), and for chosen frames the
captured mesh with the ground-truth skeleton and with the result side by side. ``write_report``
is what ``batch.py --report`` and the sidebar's Report button call.
"""

from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

from ..core.output import report as report_core
from .writers import mesh_from_arrays

# A body seen from the front or the side in portrait; the report shows two side by side.
SIZE = (480, 640)
MESH_COLOUR = (0.75, 0.78, 0.82, 1.0)
RESULT_COLOUR = (0.94, 0.44, 0.06, 1.0)     # report.RESULT_COLOUR
TRUTH_COLOUR = (0.13, 0.63, 0.31, 1.0)      # report.TRUTH_COLOUR
BACKGROUND = (0.93, 0.93, 0.93)


def stick_arrays(joints, parents):
    """Vertices and triangles of one slim octahedron per parent-to-joint segment."""
    joints = np.asarray(joints, dtype=float)
    verts, faces = [], []
    for j, p in enumerate(parents):
        if p < 0:
            continue
        head, tail = joints[p], joints[j]
        axis = tail - head
        length = float(np.linalg.norm(axis))
        if length < 1e-9:
            continue
        y = axis / length
        helper = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(y, helper)
        x /= np.linalg.norm(x)
        z = np.cross(x, y)
        r = 0.1 * length
        mid = head + 0.2 * axis
        base = len(verts)
        verts += [head, mid + r * x, mid + r * z, mid - r * x, mid - r * z, tail]
        for k in range(4):
            a, b = base + 1 + k, base + 1 + (k + 1) % 4
            faces += [(base, b, a), (a, b, base + 5)]
    return np.array(verts).reshape(-1, 3), np.array(faces, dtype=np.int64).reshape(-1, 3)


def _view_direction(facing, view: str) -> np.ndarray:
    """Unit vector from the body towards the camera: its front, or its right side."""
    right, _ = report_core._view_axes(facing)[view]
    # the projection's right axis is the body's left (front view) or front (side view); the
    # camera sits on the axis perpendicular to it and to up
    return np.cross(right, np.array([0.0, 0.0, 1.0]))


def render_still(vertices, faces, joints, parents, direction, colour, size=SIZE):
    """One orthographic Workbench still of a mesh (x-ray) and a skeleton.

    Returns
    -------
    png : bytes
    joints_px : (J, 2) array
        Pixel position (x right, y down) of each joint in the image.
    """
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    scene = bpy.data.scenes.new("ReebRigReportRender")
    world = bpy.data.worlds.new("ReebRigReportWorld")
    world.color = BACKGROUND
    scene.world = world
    made = []
    fd, path = tempfile.mkstemp(prefix="reebrig-report-", suffix=".png")
    os.close(fd)
    try:
        def add(name, verts, tris, rgba):
            obj = bpy.data.objects.new(name, mesh_from_arrays(name, verts, tris))
            obj.color = rgba
            scene.collection.objects.link(obj)
            made.append(obj)

        add("ReebRigReportMesh", vertices, faces, MESH_COLOUR)
        sticks = stick_arrays(joints, parents)
        if len(sticks[1]):
            add("ReebRigReportBones", *sticks, colour)
        points = np.vstack([np.asarray(vertices, float), np.asarray(joints, float)])
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre = 0.5 * (lo + hi)
        direction = np.asarray(direction, float) / np.linalg.norm(direction)
        up = np.array([0.0, 0.0, 1.0])
        across = np.cross(up, direction)
        relative = points - centre
        width = float(np.ptp(relative @ across)) * size[1] / size[0]
        height = float(np.ptp(relative @ up))
        extent = float(np.linalg.norm(hi - lo)) + 1e-3
        cam_data = bpy.data.cameras.new("ReebRigReportCamera")
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = 1.08 * max(width, height, 1e-3)
        cam_data.clip_end = 10.0 * extent
        cam = bpy.data.objects.new("ReebRigReportCamera", cam_data)
        rotation = Vector(-direction).to_track_quat("-Z", "Y")
        cam.location = Vector(centre + 3.0 * extent * direction)
        cam.rotation_euler = rotation.to_euler()
        # set now: the temporary scene is not the context's, so no depsgraph update sets it
        cam.matrix_world = Matrix.Translation(cam.location) @ rotation.to_matrix().to_4x4()
        scene.collection.objects.link(cam)
        made.append(cam)
        scene.camera = cam
        scene.render.engine = "BLENDER_WORKBENCH"
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "OBJECT"
        shading.show_xray = False
        scene.render.resolution_x, scene.render.resolution_y = size
        scene.render.resolution_percentage = 100
        scene.render.film_transparent = False
        scene.render.image_settings.file_format = "PNG"
        bpy.ops.render.render(scene=scene.name)
        bpy.data.images["Render Result"].save_render(path, scene=scene)
        with open(path, "rb") as handle:
            png = handle.read()
        px = []
        for p in np.asarray(joints, float):
            x, y, _ = world_to_camera_view(scene, cam, Vector(p))
            px.append((x * size[0], (1.0 - y) * size[1]))
        return png, np.array(px)
    finally:
        for obj in made:
            data = obj.data
            bpy.data.objects.remove(obj)
            if isinstance(data, bpy.types.Mesh):
                bpy.data.meshes.remove(data)
            elif isinstance(data, bpy.types.Camera):
                bpy.data.cameras.remove(data)
        bpy.data.scenes.remove(scene)
        bpy.data.worlds.remove(world)
        if os.path.exists(path):
            os.unlink(path)


def report_renders(result, rest_mesh, truth=None, capture=None) -> dict:
    """The report's Workbench stills (see :func:`core.output.report.write_report`).

    Parameters
    ----------
    result : KinematicResult
    rest_mesh : (vertices, faces) or an object with ``vertices`` and ``faces``
        The rest-frame mesh.
    truth : GroundTruth, optional
    capture : capture object, optional
        Gives the mesh of each worst frame (``load``); without it the worst frames are drawn
        by the report as skeletons alone.
    """
    vertices, faces = _arrays(rest_mesh)
    facing = result.extras.get("facing")
    rest = result.rest_positions()
    renders = {"rest": []}
    for view in ("front", "side"):
        png, px = render_still(vertices, faces, rest, result.parents,
                               _view_direction(facing, view), RESULT_COLOUR)
        renders["rest"].append({"view": view, "png": png, "joints_px": px})
    if truth is not None and capture is not None:
        renders["worst"] = {}
        front = _view_direction(facing, "front")
        for frame in report_core.worst_frames(result, truth):
            mesh_v, mesh_f = _arrays(capture.load(list(capture.frames).index(frame)))
            truth_png, truth_px = render_still(mesh_v, mesh_f, truth.positions[truth.frames.index(frame)],
                                        truth.parent_indices(), front, TRUTH_COLOUR)
            result_png, result_px = render_still(mesh_v, mesh_f,
                                         result.positions[result.frame_index(frame)],
                                         result.parents, front, RESULT_COLOUR)
            renders["worst"][frame] = {"truth_png": truth_png, "truth_px": truth_px,
                                       "result_png": result_png, "result_px": result_px}
    return renders


def _arrays(mesh):
    if isinstance(mesh, tuple):
        return np.asarray(mesh[0], float), np.asarray(mesh[1], np.int64)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


def write_report(path, result, rest_mesh=None, truth=None, capture=None) -> dict:
    """The quality report with Workbench stills (skeleton-only views without a rest mesh)."""
    renders = report_renders(result, rest_mesh, truth, capture) if rest_mesh is not None \
        else None
    return report_core.write_report(path, result, truth, renders)

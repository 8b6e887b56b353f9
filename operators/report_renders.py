"""Workbench stills for the quality report (``core.output.report`` draws everything else).

``report_renders`` renders, in a temporary scene that is removed afterwards (the user's scenes
are not changed), the rest-frame mesh from the front and the side, and each worst frame's
captured mesh twice (for the truth and for the result), each still with the pixel positions of
the skeleton's joints, so the report draws the skeleton over it and names the joints. ``write_report``
is what ``batch.py --report`` and the sidebar's Report button call.
"""

from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

from ..core.output import report as report_core
from .writers import mesh_from_arrays, remove_objects, workbench_still

# A body seen from the front or the side in portrait; the report shows two side by side.
SIZE = (480, 640)
MESH_COLOUR = (0.75, 0.78, 0.82, 1.0)
BACKGROUND = (0.93, 0.93, 0.93)


def _view_direction(facing, view: str) -> np.ndarray:
    """Unit vector from the body towards the camera: its front, or its right side."""
    right, _ = report_core._view_axes(facing)[view]
    # the projection's right axis is the body's left (front view) or front (side view); the
    # camera sits on the axis perpendicular to it and to up
    return np.cross(right, np.array([0.0, 0.0, 1.0]))


def render_still(vertices, faces, joints, direction, size=SIZE):
    """One orthographic Workbench still of a mesh framing it and the joints.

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
        # the report draws the skeleton over the still from the joints' pixel positions
        obj = bpy.data.objects.new("ReebRigReportMesh",
                                   mesh_from_arrays("ReebRigReportMesh", vertices, faces))
        obj.color = MESH_COLOUR
        scene.collection.objects.link(obj)
        made.append(obj)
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
        workbench_still(scene, cam, size)
        scene.render.resolution_percentage = 100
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
        remove_objects(made)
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
        png, px = render_still(vertices, faces, rest, _view_direction(facing, view))
        renders["rest"].append({"view": view, "png": png, "joints_px": px})
    if truth is not None and capture is not None:
        renders["worst"] = {}
        front = _view_direction(facing, "front")
        for frame in report_core.worst_frames(result, truth):
            mesh_v, mesh_f = _arrays(capture.load(list(capture.frames).index(frame)))
            truth_png, truth_px = render_still(
                mesh_v, mesh_f, truth.positions[truth.frames.index(frame)], front)
            result_png, result_px = render_still(
                mesh_v, mesh_f, result.positions[result.frame_index(frame)], front)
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

"""Operator: Render Silhouettes -- the scene's animated meshes seen by every scene camera,
written in the multi-view capture contract of DESIGN.md (``cameras.json`` + one PNG folder per
camera), so a CG character can be run through the multi-view pipeline (paper step 1).

Rendering uses Workbench (it runs headless): flat white on a transparent film, anti-aliasing
off, so a pixel's alpha is 255 when the surface covers its centre and 0 otherwise, the
silhouette rule of ``core.capture.silhouette``. Every render setting touched is restored afterwards.
"""

from __future__ import annotations

import re
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, IntProperty, StringProperty

from ..core.errors import InputError, ReebRigError


def _folder_names(objs) -> list[str]:
    """Camera names usable as folder names (others' characters -> "_"), unique."""
    names, seen = [], set()
    for o in objs:
        base = re.sub(r"[^A-Za-z0-9._-]", "_", o.name).strip(".") or "camera"
        name, k = base, 1
        while name in seen:
            k += 1
            name = f"{base}_{k}"
        seen.add(name)
        names.append(name)
    return names


def _matrices(objs):
    return np.array([np.array(o.matrix_world) for o in objs])


class _Settings:
    """Saves render settings on entry and restores them on exit."""

    PATHS = ("render.engine", "render.filepath", "render.film_transparent",
             "render.use_compositing", "render.use_sequencer", "render.use_file_extension",
             "render.image_settings.file_format", "render.image_settings.color_mode",
             "render.image_settings.color_depth", "render.image_settings.compression",
             "display.render_aa", "display.shading.light", "display.shading.color_type",
             "display.shading.single_color", "display.shading.show_shadows",
             "display.shading.show_cavity", "display.shading.show_object_outline",
             "display.shading.show_xray", "display.shading.show_specular_highlight",
             "view_settings.view_transform", "view_settings.look", "camera", "frame_current")

    def __init__(self, scene):
        self.scene = scene
        self.saved = {}

    def _owner(self, path):
        owner = self.scene
        *parts, attr = path.split(".")
        for p in parts:
            owner = getattr(owner, p)
        return owner, attr

    def __enter__(self):
        for path in self.PATHS:
            owner, attr = self._owner(path)
            if hasattr(owner, attr):
                value = getattr(owner, attr)
                self.saved[path] = tuple(value) if path.endswith("single_color") else value
        return self

    def __exit__(self, *exc):
        for path, value in self.saved.items():
            owner, attr = self._owner(path)
            try:
                if path == "frame_current":
                    self.scene.frame_set(value)
                else:
                    setattr(owner, attr, value)
            except (TypeError, ValueError, AttributeError):
                pass
        return False


def _configure(scene):
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.film_transparent = True
    r.use_compositing = False
    r.use_sequencer = False
    r.use_file_extension = True
    s = r.image_settings
    s.file_format = "PNG"
    s.color_mode = "RGBA"
    s.color_depth = "8"
    s.compression = 15
    scene.display.render_aa = "OFF"
    sh = scene.display.shading
    sh.light = "FLAT"
    sh.color_type = "SINGLE"
    sh.single_color = (1.0, 1.0, 1.0)
    for flag in ("show_shadows", "show_cavity", "show_object_outline", "show_xray",
                 "show_specular_highlight"):
        if hasattr(sh, flag):
            setattr(sh, flag, False)
    try:
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
    except TypeError:
        pass


def _rendered_meshes(scene, selected_only):
    objs = [o for o in scene.objects if o.type in {"MESH", "CURVE", "SURFACE", "META", "FONT"}
            and (not selected_only or o.select_get())]
    if not objs:
        raise InputError("Render Silhouettes: no mesh to render"
                         + (" (nothing selected)" if selected_only else ""))
    return objs


def _bounds(context, objs):
    depsgraph = context.evaluated_depsgraph_get()
    pts = [np.zeros((0, 3))]
    for o in objs:
        if o.hide_render:  # e.g. keyed visibility of a mesh sequence
            continue
        ev = o.evaluated_get(depsgraph)
        M = np.array(ev.matrix_world)
        box = np.array([tuple(c) for c in ev.bound_box])
        pts.append(box @ M[:3, :3].T + M[:3, 3])
    pts = np.concatenate(pts)
    if not len(pts):
        return np.full(3, np.inf), np.full(3, -np.inf)
    return pts.min(axis=0), pts.max(axis=0)


def render_silhouettes(context, directory, frames=None, selected_only: bool = False,
                       progress=None) -> dict:
    """Render every scene camera's silhouette of the scene's meshes, frame by frame.

    Parameters
    ----------
    context : bpy.types.Context
    directory : str or Path
        Output capture directory (created); ``cameras.json`` and ``<camera>/<frame>.png``.
    frames : (first, last), optional
        Inclusive frame range (default: the scene's).
    selected_only : bool
        Render only the selected objects (the others are hidden from the render meanwhile;
        objects whose render visibility is keyed follow their keys).
    progress : callable, optional
        ``progress(done, total)`` after each image.

    Returns
    -------
    dict
        ``cameras`` (names), ``frames`` (numbers), ``directory`` and ``volume`` ((2, 3)).
    """
    from ..core.capture.cameras import Camera, write_cameras_json
    from .blender_cameras import opencv_from_blender, scene_cameras

    scene = context.scene
    out = Path(bpy.path.abspath(str(directory)))
    cam_objs = scene_cameras(scene)
    if len(cam_objs) < 2:
        raise InputError(f"Render Silhouettes: the scene has {len(cam_objs)} camera(s); a "
                         "visual hull needs at least 2")
    first, last = frames if frames is not None else (scene.frame_start, scene.frame_end)
    numbers = list(range(int(first), int(last) + 1))
    if not numbers:
        raise InputError(f"Render Silhouettes: empty frame range {first}..{last}")
    names = _folder_names(cam_objs)
    meshes = _rendered_meshes(scene, selected_only)
    hidden = []
    done, total = 0, len(numbers) * len(cam_objs)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    with _Settings(scene):
        try:
            if selected_only:
                for o in scene.objects:
                    if o.type != "CAMERA" and o not in meshes and not o.hide_render:
                        o.hide_render = True
                        hidden.append(o)
            _configure(scene)
            scene.frame_set(numbers[0])
            rig = [opencv_from_blender(o, scene) for o in cam_objs]
            rig = [Camera(n, c.K, c.R, c.t, c.width, c.height) for n, c in zip(names, rig)]
            fixed = _matrices(cam_objs)
            out.mkdir(parents=True, exist_ok=True)
            for n in names:
                (out / n).mkdir(exist_ok=True)
            for f in numbers:
                scene.frame_set(f)
                if np.abs(_matrices(cam_objs) - fixed).max() > 1e-6:
                    moved = cam_objs[int(np.argmax(np.abs(_matrices(cam_objs) - fixed)
                                                   .reshape(len(cam_objs), -1).max(axis=1)))]
                    raise InputError(f"{moved.name}: the camera moves during frames "
                                     f"{numbers[0]}..{numbers[-1]}; the multi-view capture "
                                     "needs fixed cameras")
                a, b = _bounds(context, meshes)
                lo, hi = np.minimum(lo, a), np.maximum(hi, b)
                for obj, n in zip(cam_objs, names):
                    scene.camera = obj
                    scene.render.filepath = str(out / n / f"{f:04d}.png")
                    bpy.ops.render.render(write_still=True)
                    done += 1
                    if progress:
                        progress(done, total)
        finally:
            for o in hidden:
                o.hide_render = False
    if not np.all(hi >= lo):
        raise InputError("Render Silhouettes: no mesh is visible in the rendered frames")
    margin = 0.1 * float(np.max(hi - lo)) + 1e-3
    volume = np.stack([lo - margin, hi + margin])
    write_cameras_json(out / "cameras.json", rig, volume=volume)
    return {"cameras": names, "frames": numbers, "directory": out, "volume": volume}


class REEBRIG_OT_render_silhouettes(bpy.types.Operator):
    """Render the scene's meshes from every scene camera into a multi-view capture folder
    (silhouette PNGs with alpha and cameras.json), for testing the multi-view pipeline"""

    bl_idname = "reebrig.render_silhouettes"
    bl_label = "Render Silhouettes"
    bl_options = {"REGISTER"}

    directory: StringProperty(name="Folder", subtype="DIR_PATH",
                              description="Output multi-view capture folder")
    use_scene_range: BoolProperty(name="Scene Frame Range", default=True,
                                  description="Render the scene's frame range (else First "
                                              "to Last)")
    frame_start: IntProperty(name="First", default=1, description="First frame rendered")
    frame_end: IntProperty(name="Last", default=250, description="Last frame rendered")
    selected_only: BoolProperty(name="Selected Only", default=False,
                                description="Render only the selected objects")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.directory:
            self.report({"ERROR"}, "Render Silhouettes: choose an output folder")
            return {"CANCELLED"}
        frames = None if self.use_scene_range else (self.frame_start, self.frame_end)
        wm = context.window_manager
        total = [1]

        def progress(done, n):
            if done == 1:
                total[0] = n
                wm.progress_begin(0, n)
            wm.progress_update(done)

        try:
            info = render_silhouettes(context, self.directory, frames=frames,
                                      selected_only=self.selected_only, progress=progress)
        except (ReebRigError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        settings = getattr(context.scene, "reebrig", None)
        if settings is not None:
            settings.source = str(info["directory"])
            settings.kind = "multiview"
        self.report({"INFO"}, f"{info['directory']}: {len(info['frames'])} frames from "
                              f"{len(info['cameras'])} cameras")
        return {"FINISHED"}


def menu_func(self, context):
    self.layout.operator(REEBRIG_OT_render_silhouettes.bl_idname,
                         text="ReebRig Silhouettes (Multi-View)")


CLASSES = (REEBRIG_OT_render_silhouettes,)
MENUS = (("TOPBAR_MT_render", menu_func),)

"""Operator: Import Multi-View Renders -- silhouettes + calibrated cameras -> a visual-hull mesh
sequence in the scene (paper steps 1-2), ready for Extract.

The source is a multi-view capture folder of DESIGN.md (``cameras.json`` + one image folder per
camera), or -- with *Scene Cameras* -- the scene's cameras (converted to OpenCV by
``blender_cameras``) plus one image sequence per camera in ``<folder>/<camera name>/``. Each
frame's hull is carved by ``core.capture.multiview.MultiViewCapture`` and becomes one mesh object whose
visibility is keyed to its frame (one collection, like *Import Mesh Sequence*).
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import BoolProperty, FloatProperty, IntProperty, StringProperty

from ..core.errors import InputError, ReebRigError
from .sequence import add_frame_objects

MULTIVIEW_KEY = "reebrig_multiview"
def open_multiview(context, directory, use_scene_cameras: bool = False, **options):
    """The ``MultiViewCapture`` of a folder, with cameras from ``cameras.json`` or from the
    scene (``use_scene_cameras``: images in ``<directory>/<camera name>/``)."""
    from ..core.capture.multiview import MultiViewCapture
    from .blender_cameras import opencv_from_blender, scene_cameras

    path = Path(bpy.path.abspath(str(directory)))
    if not use_scene_cameras:
        return MultiViewCapture(path, **options)
    objs = scene_cameras(context.scene)
    if len(objs) < 2:
        raise InputError(f"Scene Cameras: the scene has {len(objs)} camera(s); a visual hull "
                         "needs at least 2")
    cams = [opencv_from_blender(o, context.scene) for o in objs]
    return MultiViewCapture(path, cameras=cams, **options)


def import_multiview(context, directory, resolution: int = 128, threshold: float = 127,
                     use_scene_cameras: bool = False, frames=None, progress=None):
    """Carve every frame's visual hull and add the surfaces as a keyed mesh sequence.

    Returns
    -------
    bpy.types.Collection
        One object per frame (``reebrig_frame`` set), visible only at its frame; nothing is
        left in the scene when a frame fails.
    """
    capture = open_multiview(context, directory, use_scene_cameras, resolution=resolution,
                             threshold=threshold, frames=frames)
    numbers = list(capture.frames)
    name = Path(str(capture.path)).name or "MultiView"
    collection = bpy.data.collections.new(f"{name} hull")

    def hull_arrays(i):
        hull = capture.load(i)
        return hull.vertices, hull.faces

    add_frame_objects(collection, numbers, f"{name}_hull_", hull_arrays, progress)
    context.scene.collection.children.link(collection)
    collection[MULTIVIEW_KEY] = str(capture.path)
    context.scene.frame_start, context.scene.frame_end = numbers[0], numbers[-1]
    return collection


class REEBRIG_OT_import_multiview(bpy.types.Operator):
    """Import multi-view renders (silhouettes + cameras.json, or the scene's cameras) as a
    visual-hull mesh sequence"""

    bl_idname = "reebrig.import_multiview"
    bl_label = "Import Multi-View Renders"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(name="Folder", subtype="DIR_PATH",
                              description="Multi-view capture folder: cameras.json and one "
                                          "image folder per camera")
    use_scene_cameras: BoolProperty(name="Scene Cameras", default=False,
                                    description="Use the scene's cameras instead of "
                                                "cameras.json; images in <folder>/<camera name>")
    resolution: IntProperty(name="Resolution", default=128, min=16, soft_max=512,
                            description="Voxels along the capture volume's longest side "
                                        "(effective, carved coarse to fine)")
    threshold: FloatProperty(name="Threshold", default=127.0, min=0.0, max=255.0,
                             description="Grey level above which a pixel is foreground in "
                                         "images without alpha")
    use_frame_range: BoolProperty(name="Frame Range", default=False,
                                  description="Import only the frames from First to Last")
    frame_start: IntProperty(name="First", default=1, description="First frame imported")
    frame_end: IntProperty(name="Last", default=250, description="Last frame imported")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.directory:
            self.report({"ERROR"}, "Import Multi-View Renders: choose a folder")
            return {"CANCELLED"}
        frames = (self.frame_start, self.frame_end) if self.use_frame_range else None
        wm = context.window_manager
        started = []

        def progress(done, total):
            if not started:
                started.append(True)
                wm.progress_begin(0, total)
            wm.progress_update(done)

        try:
            collection = import_multiview(context, self.directory, self.resolution,
                                          self.threshold, self.use_scene_cameras, frames,
                                          progress)
        except (ReebRigError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        settings = getattr(context.scene, "reebrig", None)
        if settings is not None:
            # The imported hulls are a mesh sequence for Extract.
            settings.collection = collection
            settings.kind = "meshes"
        self.report({"INFO"}, f"{self.directory}: {len(collection.objects)} visual-hull frames")
        return {"FINISHED"}


def menu_func(self, context):
    self.layout.operator(REEBRIG_OT_import_multiview.bl_idname,
                         text="ReebRig Multi-View Renders")


CLASSES = (REEBRIG_OT_import_multiview,)
MENUS = (("TOPBAR_MT_file_import", menu_func),)

"""Operator: Demo Capture -- write the built-in synthetic walk (core.synthetic.captures) and import it."""

import os
import tempfile

import bpy
from bpy.props import IntProperty, StringProperty

from ..core.errors import ReebRigError


class REEBRIG_OT_demo_capture(bpy.types.Operator):
    """Generate the built-in demo capture (a synthetic walk with ground truth) and import it"""

    bl_idname = "reebrig.demo_capture"
    bl_label = "Demo Capture"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(
        name="Folder", subtype="DIR_PATH", default="",
        description="Where to write the capture (empty: a 'reebrig_demo' folder in the "
                    "system's temporary folder)")
    frames: IntProperty(name="Frames", default=60, min=6, max=600,
                        description="Number of frames of the synthetic walk")

    def execute(self, context):
        from ..core.synthetic import captures as synthetic
        from .sequence import import_sequence
        folder = bpy.path.abspath(self.directory) if self.directory else os.path.join(
            tempfile.gettempdir(), "reebrig_demo")
        try:
            summary = synthetic.demo_capture(folder, jobs=1, frames=self.frames)
            meshes = os.path.join(str(summary.out_dir), "meshes")
            collection = import_sequence(context, meshes)
        except (ReebRigError, OSError) as exc:
            self.report({"ERROR"}, f"{folder}: {exc}" if isinstance(exc, OSError) else str(exc))
            return {"CANCELLED"}
        settings = getattr(context.scene, "reebrig", None)
        if settings is not None:
            settings.collection = collection
            settings.kind = "meshes"
            settings.source = meshes
        self.report({"INFO"}, f"{summary.out_dir}: {len(summary.frames)} frames written and "
                    "imported")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_demo_capture,)

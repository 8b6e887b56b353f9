"""Operator: Quality Report -- write the active ReebRig result's HTML report and open it.

The report is written beside the saved .blend (``<armature>_report.html``), or in Blender's
temporary folder for an unsaved file, with Workbench stills of the bound rest-frame mesh; with
the Result panel's Ground Truth file it also scores the result. In background mode the file is
only written; otherwise the system's web browser opens it.
"""

import webbrowser
from pathlib import Path

import bpy
from bpy.props import StringProperty

from ..core.errors import ReebRigError


def report_path(context, arm) -> Path:
    """``<armature>_report.html`` beside the .blend, or in the temporary folder if unsaved."""
    folder = Path(bpy.path.abspath("//")) if bpy.data.filepath else Path(bpy.app.tempdir)
    return folder / f"{bpy.path.clean_name(arm.name)}_report.html"


def bound_rest_mesh(arm):
    """World vertices and triangles of a mesh bound to ``arm`` (its rest shape), or None."""
    from .writers import mesh_arrays
    for obj in bpy.data.objects:
        if obj.type == "MESH" and any(m.type == "ARMATURE" and m.object == arm
                                      for m in obj.modifiers):
            return mesh_arrays(obj)
    return None


class REEBRIG_OT_report(bpy.types.Operator):
    """Write the quality report of the ReebRig armature (HTML) and open it in the browser"""

    bl_idname = "reebrig.report"
    bl_label = "Quality Report"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="File", subtype="FILE_PATH",
                             description="Where to write the report (empty: beside the .blend)")

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "reebrig", None)
        return s is not None and s.armature is not None

    def execute(self, context):
        from ..core.formats.ground_truth import read_ground_truth
        from .report_renders import write_report
        from .writers import stored_result
        s = context.scene.reebrig
        arm = s.armature
        path = Path(bpy.path.abspath(self.filepath)) if self.filepath else report_path(context, arm)
        try:
            result = stored_result(arm)
            truth = read_ground_truth(bpy.path.abspath(s.truth)) if s.truth else None
            write_report(path, result, bound_rest_mesh(arm), truth)
        except ReebRigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except OSError as exc:
            self.report({"ERROR"}, f"{path}: cannot be written ({exc.strerror})")
            return {"CANCELLED"}
        if not bpy.app.background:
            webbrowser.open(path.resolve().as_uri())
        self.report({"INFO"}, f"Report written to {path}")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_report,)

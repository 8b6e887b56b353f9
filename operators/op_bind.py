"""Operator: Bind the selected mesh to the ReebRig armature (Armature modifier + weights)."""

import bpy
from bpy.props import EnumProperty

from ..core.errors import ReebRigError


class REEBRIG_OT_bind(bpy.types.Operator):
    """Parent the selected mesh to the active ReebRig armature with skinning weights"""

    bl_idname = "reebrig.bind"
    bl_label = "Bind Mesh"
    bl_options = {"REGISTER", "UNDO"}

    method: EnumProperty(
        name="Weights", default="REEBRIG",
        items=(("REEBRIG", "ReebRig", "Weights from the body segmentation and bone distances, "
                "smoothed across joints"),
               ("AUTO", "Automatic (Bone Heat)", "Blender's automatic weights; falls back to "
                "ReebRig weights where bone heat fails")),
        description="How the vertex weights are computed")

    @classmethod
    def poll(cls, context):
        arm = context.active_object
        return arm is not None and arm.type == "ARMATURE" and any(
            o.type == "MESH" for o in context.selected_objects)

    def execute(self, context):
        from .writers import bind_mesh
        arm = context.active_object
        meshes = [o for o in context.selected_objects if o.type == "MESH"]
        try:
            used = [bind_mesh(context, m, arm, method=self.method) for m in meshes]
        except ReebRigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{arm.name}: bound {len(meshes)} mesh(es) ({', '.join(set(used))})")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_bind,)

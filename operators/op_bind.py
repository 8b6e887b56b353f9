"""Operators: Bind the selected mesh to the ReebRig armature (Armature modifier + weights), and
Bind Character (the user's own mesh, placed on the armature's rest pose first)."""

import bpy
from bpy.props import BoolProperty, EnumProperty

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


class REEBRIG_OT_bind_character(bpy.types.Operator):
    """Bind your own character (the selected mesh, not the capture) to the active ReebRig
    armature: scaled to the armature's height, stood on its floor, then skinned"""

    bl_idname = "reebrig.bind_character"
    bl_label = "Bind Character"
    bl_options = {"REGISTER", "UNDO"}

    fit: BoolProperty(name="Fit to Armature", default=True,
                      description="Scale the character to the armature's body height and stand "
                                  "it on the armature's floor under the pelvis before binding")
    method: EnumProperty(
        name="Weights", default="AUTO",
        items=(("AUTO", "Automatic (Bone Heat)", "Blender's automatic weights; falls back to "
                "ReebRig weights where bone heat fails"),
               ("REEBRIG", "ReebRig", "Weights from the bone distances, smoothed across "
                "joints")),
        description="How the vertex weights are computed")

    @classmethod
    def poll(cls, context):
        arm = context.active_object
        return (arm is not None and arm.type == "ARMATURE" and "reebrig_height" in arm
                and any(o.type == "MESH" for o in context.selected_objects))

    def execute(self, context):
        from .writers import bind_character
        arm = context.active_object
        meshes = [o for o in context.selected_objects if o.type == "MESH"]
        done = []
        try:
            for mesh in meshes:
                done.append((mesh.name, bind_character(context, mesh, arm, fit=self.fit,
                                                       method=self.method)))
        except ReebRigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            context.view_layer.objects.active = arm
        text = "; ".join(f"{name}: {info['method']}, scale {info['scale']:.3g}, median "
                         f"{100 * info['fit']:.1f}% H from the bones" for name, info in done)
        self.report({"INFO"}, f"{arm.name}: bound {text}")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_bind, REEBRIG_OT_bind_character)

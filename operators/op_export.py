"""Operators: Export BVH (standard Y-up, from the core's skeleton) and FBX (retargeting settings)."""

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..core.errors import ReebRigError

NAMING_ITEMS = (("blender", "Blender/Rigify", "The core's names (hips, thigh.L, forearm.R)"),
                ("mixamo", "Mixamo", "mixamorig:Hips, mixamorig:LeftUpLeg, ..."),
                ("unreal", "Unreal", "pelvis, thigh_l, lowerarm_r, ..."))


def _armature(context):
    obj = context.active_object
    settings = getattr(context.scene, "reebrig", None)
    if (obj is None or obj.type != "ARMATURE") and settings is not None:
        obj = settings.armature
    return obj


def _fps(scene):
    return scene.render.fps / scene.render.fps_base


class REEBRIG_OT_export_bvh(bpy.types.Operator, ExportHelper):
    """Export the ReebRig skeleton's motion as a standard Y-up BVH"""

    bl_idname = "reebrig.export_bvh"
    bl_label = "Export BVH"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".bvh"

    filter_glob: StringProperty(default="*.bvh", options={"HIDDEN"})
    naming: EnumProperty(name="Naming", items=NAMING_ITEMS, default="blender",
                         description="Bone naming preset of the exported joints")
    scale: FloatProperty(name="Scale", default=1.0, min=1e-6, soft_max=100.0,
                         description="Multiplies every length (100 for centimetres)")

    @classmethod
    def poll(cls, context):
        return _armature(context) is not None

    def execute(self, context):
        from ..core.output.bvh_export import write_bvh
        from .writers import stored_result
        try:
            result = stored_result(_armature(context))
            write_bvh(result, self.filepath, fps=_fps(context.scene), scale=self.scale,
                      naming=self.naming)
        except (ReebRigError, OSError) as exc:
            self.report({"ERROR"}, f"{self.filepath}: {exc}" if isinstance(exc, OSError)
                        else str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{self.filepath}: written")
        return {"FINISHED"}


class REEBRIG_OT_export_fbx(bpy.types.Operator, ExportHelper):
    """Export the ReebRig armature (and its bound mesh) as FBX for retargeting"""

    bl_idname = "reebrig.export_fbx"
    bl_label = "Export FBX"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".fbx"

    filter_glob: StringProperty(default="*.fbx", options={"HIDDEN"})
    naming: EnumProperty(name="Naming", items=NAMING_ITEMS, default="blender",
                         description="Bone naming preset of the exported armature")
    scale: FloatProperty(name="Scale", default=1.0, min=1e-6, soft_max=100.0,
                         description="FBX exporter's global scale")

    @classmethod
    def poll(cls, context):
        return _armature(context) is not None

    def execute(self, context):
        from .writers import write_fbx
        arm = _armature(context)
        objects = {"armature": arm}
        for i, child in enumerate(c for c in arm.children if c.type == "MESH"):
            objects[f"mesh{i}"] = child
        try:
            write_fbx(self.filepath, objects, naming=self.naming, scale=self.scale,
                      context=context)
        except (ReebRigError, OSError, RuntimeError) as exc:
            self.report({"ERROR"}, f"{self.filepath}: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"{self.filepath}: written")
        return {"FINISHED"}


def menu_func(self, context):
    self.layout.operator(REEBRIG_OT_export_bvh.bl_idname, text="ReebRig BVH (Y-up)")
    self.layout.operator(REEBRIG_OT_export_fbx.bl_idname, text="ReebRig FBX")


CLASSES = (REEBRIG_OT_export_bvh, REEBRIG_OT_export_fbx)
MENUS = (("TOPBAR_MT_file_export", menu_func),)

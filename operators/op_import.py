"""Operator: Import Mesh Sequence (a folder of frames or an Alembic file)."""

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..core.errors import ReebRigError

UP_ITEMS = (("FILE", "File Format", "As Blender's importers read the format: OBJ and glTF "
                      "Y-up, PLY and STL Z-up"),
                     ("AUTO", "Auto", "Detected from the capture (the floor the feet return to, "
                      "the body's long axis); the report says which axis was chosen"),
                     ("Y", "Y", "The files are Y-up (converted)"),
                     ("Z", "Z", "The files are Z-up (Blender)"))


class REEBRIG_OT_import_sequence(bpy.types.Operator, ImportHelper):
    """Import a mesh sequence (one file per frame, any topology) or an Alembic file"""

    bl_idname = "reebrig.import_sequence"
    bl_label = "Import Mesh Sequence"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default="*.obj;*.ply;*.stl;*.off;*.glb;*.abc",
                                options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", description="Folder holding one mesh file "
                              "per frame (the frame number is the last run of digits)")
    up: EnumProperty(name="Up Axis", items=UP_ITEMS, default="FILE",
                     description="Up axis of the files")
    scale: FloatProperty(name="Scale", default=1.0, min=1e-6, soft_max=100.0,
                         description="Multiplies coordinates to get metres")

    def execute(self, context):
        from .sequence import import_sequence
        path = self.filepath if self.filepath.lower().endswith(".abc") else (
            self.directory or self.filepath)
        try:
            collection = import_sequence(context, path, up=self.up, scale=self.scale)
        except (ReebRigError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        settings = getattr(context.scene, "reebrig", None)
        if settings is not None:
            settings.source = path
            settings.collection = collection
        note = collection.get("reebrig_up_note")
        self.report({"INFO"}, f"{path}: imported {len(collection.all_objects)} object(s)"
                    + (f"; {note}" if note else ""))
        return {"FINISHED"}


def menu_func(self, context):
    self.layout.operator(REEBRIG_OT_import_sequence.bl_idname, text="ReebRig Mesh Sequence")


CLASSES = (REEBRIG_OT_import_sequence,)
MENUS = (("TOPBAR_MT_file_import", menu_func),)

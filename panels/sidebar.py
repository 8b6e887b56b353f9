"""The "ReebRig" tab of the 3D viewport's sidebar: Capture, Structure, Result, Export (no logic)."""

import bpy


class _ReebRigPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "ReebRig"


class REEBRIG_PT_capture(_ReebRigPanel, bpy.types.Panel):
    bl_label = "Capture"
    bl_idname = "REEBRIG_PT_capture"

    def draw(self, context):
        s = context.scene.reebrig
        layout = self.layout
        layout.use_property_split = True
        layout.prop(s, "kind")
        layout.prop(s, "source")
        layout.prop(s, "collection")
        layout.prop(s, "up")
        layout.prop(s, "scale")
        layout.prop(s, "use_frame_range")
        row = layout.row(align=True)
        row.enabled = s.use_frame_range
        row.prop(s, "frame_start")
        row.prop(s, "frame_end")
        col = layout.column(align=True)
        col.operator("reebrig.import_sequence", icon="IMPORT")
        col.operator("reebrig.demo_capture", icon="OUTLINER_OB_ARMATURE")
        # The multi-view operators are optional modules of the extension.
        if hasattr(bpy.types, "REEBRIG_OT_import_multiview"):
            col.operator("reebrig.import_multiview", icon="CAMERA_DATA")
        if hasattr(bpy.types, "REEBRIG_OT_render_silhouettes"):
            col.operator("reebrig.render_silhouettes", icon="RENDER_STILL")


class REEBRIG_PT_structure(_ReebRigPanel, bpy.types.Panel):
    bl_label = "Structure"
    bl_idname = "REEBRIG_PT_structure"

    def draw(self, context):
        s = context.scene.reebrig
        layout = self.layout
        layout.use_property_split = True
        layout.prop(s, "topology")
        layout.prop(s, "ends")
        layout.prop(s, "rest_frame")
        layout.prop(s, "jobs")
        layout.prop(s, "cache")
        layout.prop(s, "bind_mesh")
        layout.operator("reebrig.extract", icon="ARMATURE_DATA")


class REEBRIG_PT_limits(_ReebRigPanel, bpy.types.Panel):
    bl_label = "Size Guards"
    bl_idname = "REEBRIG_PT_limits"
    bl_parent_id = "REEBRIG_PT_structure"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = context.scene.reebrig
        layout = self.layout
        layout.use_property_split = True
        for name in ("max_vertices", "max_total_vertices", "max_voxels", "max_graph"):
            layout.prop(s, name)


class REEBRIG_PT_result(_ReebRigPanel, bpy.types.Panel):
    bl_label = "Result"
    bl_idname = "REEBRIG_PT_result"

    def draw(self, context):
        s = context.scene.reebrig
        layout = self.layout
        layout.prop(s, "armature")
        arm = s.armature
        if arm is None or "reebrig_frame_range" not in arm:
            layout.label(text="No result yet: press Extract")
            return
        first, last = arm["reebrig_frame_range"]
        col = layout.column(align=True)
        col.label(text=f"Frames: {first}-{last}")
        col.label(text=f"Joints: {len(arm['reebrig_joint_names'])}")
        col.label(text=f"Intervals: {arm.get('reebrig_intervals', '')}")
        incoherent = arm.get("reebrig_incoherent_frames", 0)
        if incoherent:
            col.label(text=f"{incoherent} frame(s) topologically incoherent", icon="ERROR")
        row = layout.row(align=True)
        row.operator("reebrig.bind", icon="MOD_ARMATURE")
        row.operator("reebrig.show_structure", icon="MARKER")
        layout.prop(s, "truth")
        layout.operator("reebrig.report", icon="TEXT")
        layout.operator("reebrig.rigify", icon="OUTLINER_OB_ARMATURE")


class REEBRIG_PT_export(_ReebRigPanel, bpy.types.Panel):
    bl_label = "Export"
    bl_idname = "REEBRIG_PT_export"

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.operator("reebrig.export_bvh", icon="EXPORT")
        col.operator("reebrig.export_fbx", icon="EXPORT")


CLASSES = (REEBRIG_PT_capture, REEBRIG_PT_structure, REEBRIG_PT_limits, REEBRIG_PT_result,
           REEBRIG_PT_export)

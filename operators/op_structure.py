"""Operator: Show Structure -- coherent intervals as timeline markers, joints as a keyed curve."""

import bpy

from ..core.errors import ReebRigError


class REEBRIG_OT_show_structure(bpy.types.Operator):
    """Mark the coherent and incoherent intervals on the timeline and draw the stick figure"""

    bl_idname = "reebrig.show_structure"
    bl_label = "Show Structure"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "reebrig", None)
        return s is not None and s.armature is not None

    def execute(self, context):
        from .writers import stored_result
        scene = context.scene
        try:
            result = stored_result(scene.reebrig.armature)
        except ReebRigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for marker in [m for m in scene.timeline_markers if m.name.startswith("ReebRig ")]:
            scene.timeline_markers.remove(marker)
        for interval in result.intervals:
            kind = "coherent" if interval.get("coherent") else "incoherent"
            scene.timeline_markers.new(f"ReebRig {kind} {interval['start']}-{interval['end']}",
                                       frame=int(interval["start"]))
        self.report({"INFO"}, f"{len(result.intervals)} interval(s) marked on the timeline")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_show_structure,)

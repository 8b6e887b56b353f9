"""Operator: Rigify Rig (a Rigify human rig fitted to the ReebRig armature, keyed on every frame)."""

import bpy

from ..core.errors import ReebRigError


def _armature(context):
    obj = context.active_object
    settings = getattr(context.scene, "reebrig", None)
    if (obj is None or obj.type != "ARMATURE" or "reebrig_bone_names" not in obj) \
            and settings is not None:
        obj = settings.armature
    return obj if obj is not None and "reebrig_bone_names" in obj else None


class REEBRIG_OT_rigify(bpy.types.Operator):
    """Fit Rigify's human metarig to the ReebRig armature, generate the rig and key its IK and
    FK controls on every captured frame"""

    bl_idname = "reebrig.rigify"
    bl_label = "Rigify Rig"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _armature(context) is not None

    def execute(self, context):
        from .rigify_rig import NotHuman, build_rigify
        from .writers import stored_result
        arm = _armature(context)
        try:
            result = stored_result(arm)
            _, rig = build_rigify(context, arm, result)
        except NotHuman as exc:
            self.report({"WARNING"}, f"{exc}: Rigify's human rig does not apply, the plain "
                        "armature stays as it is")
            return {"CANCELLED"}
        except ReebRigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{rig.name}: Rigify rig with IK/FK controls keyed on "
                    f"{result.n_frames} frames")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_rigify,)

"""Operator: Show Structure -- coherent intervals as timeline markers, each frame's pERG drawn.

The intervals of the result become timeline markers; the per-frame pseudo-endoskeleton Reeb
graphs kept at Extract become one edge mesh per frame with keyed visibility in a "ReebRig
Structure" collection, so scrubbing the timeline shows why a frame was (in)coherent.
"""

import bpy
import numpy as np

from ..core.errors import ReebRigError

COLLECTION = "ReebRig Structure"


def _clear(scene):
    for marker in [m for m in scene.timeline_markers if m.name.startswith("ReebRig ")]:
        scene.timeline_markers.remove(marker)
    old = bpy.data.collections.get(COLLECTION)
    if old is not None:
        for obj in list(old.objects):
            data = obj.data
            bpy.data.objects.remove(obj)
            if data is not None and data.users == 0:
                bpy.data.meshes.remove(data)
        bpy.data.collections.remove(old)


def show_structure(context, arm) -> tuple:
    """Markers and per-frame graph meshes for a ReebRig armature; returns their counts."""
    from .sequence import key_visibility
    from .writers import stored_graphs, stored_result
    scene = context.scene
    result = stored_result(arm)
    graphs = stored_graphs(arm)
    _clear(scene)
    for interval in result.intervals:
        kind = "coherent" if interval.get("coherent") else "incoherent"
        scene.timeline_markers.new(f"ReebRig {kind} {interval['start']}-{interval['end']}",
                                   frame=int(interval["start"]))
    if graphs:
        collection = bpy.data.collections.new(COLLECTION)
        scene.collection.children.link(collection)
        frames = [g["frame"] for g in graphs]
        for g in graphs:
            mesh = bpy.data.meshes.new(f"pERG {g['frame']:04d}")
            nodes = np.asarray(g["nodes"], dtype=float).reshape(-1, 3)
            edges = np.asarray(g["edges"], dtype=int).reshape(-1, 2)
            mesh.from_pydata(nodes.tolist(), edges.tolist(), [])
            obj = bpy.data.objects.new(mesh.name, mesh)
            obj.display_type = "WIRE"
            obj.show_in_front = True
            collection.objects.link(obj)
            key_visibility(obj, g["frame"], min(frames), max(frames))
    return len(result.intervals), len(graphs)


class REEBRIG_OT_show_structure(bpy.types.Operator):
    """Mark the coherent and incoherent intervals on the timeline and draw each frame's pERG"""

    bl_idname = "reebrig.show_structure"
    bl_label = "Show Structure"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "reebrig", None)
        return s is not None and s.armature is not None

    def execute(self, context):
        try:
            n_intervals, n_graphs = show_structure(context, context.scene.reebrig.armature)
        except ReebRigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{n_intervals} interval(s) marked, {n_graphs} frame graph(s) "
                    "drawn")
        return {"FINISHED"}


CLASSES = (REEBRIG_OT_show_structure,)

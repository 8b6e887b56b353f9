"""The ReebRig settings of a scene (``scene.reebrig``): every option with its tooltip."""

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from ..core.capture.limits import Limits


class ReebRigSettings(bpy.types.PropertyGroup):
    source: StringProperty(name="Source", subtype="FILE_PATH",
                           description="Mesh-sequence folder, Alembic file or multi-view "
                                       "capture folder (with cameras.json)")
    kind: EnumProperty(name="Kind", default="meshes", description="What the source holds",
                       items=(("meshes", "Mesh Sequence", "One mesh per frame, any topology"),
                              ("multiview", "Multi-View", "Silhouette images and calibrated "
                               "cameras (visual hull per frame)")))
    collection: PointerProperty(type=bpy.types.Collection, name="Sequence",
                                description="Imported sequence to analyse (instead of the "
                                            "source files)")
    use_frame_range: BoolProperty(name="Frame Range", default=False,
                                  description="Analyse only the frames from First to Last")
    frame_start: IntProperty(name="First", default=1, description="First frame analysed")
    frame_end: IntProperty(name="Last", default=250, description="Last frame analysed")
    up: EnumProperty(name="Up Axis", default="Z", description="Up axis of the source files",
                     items=(("Z", "Z", "Z-up (Blender)"), ("Y", "Y", "Y-up, converted")))
    scale: FloatProperty(name="Scale", default=1.0, min=1e-6, soft_max=100.0,
                         description="Multiplies the source's coordinates to get metres")
    topology: EnumProperty(name="Topology", default="human",
                           description="Expected pattern of end points and branches",
                           items=(("human", "Human", "The paper's human default: five end "
                                   "points (head, hands, feet)"),
                                  ("auto", "Auto", "Learn the pattern from the sequence (other "
                                   "bodies)")))
    ends: IntProperty(name="End Points", default=0, min=0, soft_max=12,
                      description="Expected number of end points (0: the topology's default)")
    rest_frame: IntProperty(name="Rest Frame", default=-1, min=-1,
                            description="Frame of the rest pose and the bound mesh (-1: chosen "
                                        "automatically)")
    jobs: IntProperty(name="Jobs", default=0, min=0, soft_max=64,
                      description="Worker processes for the per-frame stages (0: all cores)")
    cache: StringProperty(name="Cache", subtype="DIR_PATH",
                          description="Folder that keeps per-frame shape structures so re-runs "
                                      "with other sequence parameters are faster")
    # Size guards (core.capture.limits): past one, Extract stops with a message naming the size.
    max_vertices: IntProperty(name="Vertices per Frame", default=Limits.max_vertices, min=0,
                              description="Largest surface of one frame (0: no limit)")
    max_total_vertices: IntProperty(name="Frames x Vertices", default=Limits.max_total_vertices,
                                    min=0, description="Largest mesh sequence, frames times "
                                                       "vertices (0: no limit)")
    max_voxels: IntProperty(name="Hull Voxels", default=Limits.max_voxels, min=0,
                            description="Largest visual-hull grid of one frame (0: no limit)")
    max_graph: IntProperty(name="Reeb Regions", default=Limits.max_graph, min=0,
                           description="Largest Reeb graph of one frame, in regions (a body has "
                                       "100-200; 0: no limit)")
    bind_mesh: BoolProperty(name="Bind Mesh", default=True,
                            description="Bind the rest-frame mesh to the new armature")
    truth: StringProperty(name="Ground Truth", subtype="FILE_PATH",
                          description="ground_truth.json of a synthetic capture: the quality "
                                      "report then scores the result against it (optional)")
    armature: PointerProperty(type=bpy.types.Object, name="Armature",
                              description="The ReebRig armature shown in the Result panel",
                              poll=lambda self, obj: obj.type == "ARMATURE")


CLASSES = (ReebRigSettings,)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.reebrig = PointerProperty(type=ReebRigSettings)


def unregister():
    del bpy.types.Scene.reebrig
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

"""Blender side of the result: an animated armature from a KinematicResult (paper sec. 2.5).

``build_armature`` creates the armature object: a ``root`` bone lying on the floor under the
pelvis, edit bones from the rest pose (heads and tails from the result's joints, rolls from the
consistent rule or the observed twist of :func:`core.output.bvh_export.solve_pose`), the result's
hierarchy and names, and keys on every frame -- the root's location and every bone's quaternion
rotation -- written in bulk (Blender 5.0 action slot + channelbag, ``keyframe_points.foreach_set``).
``joint_positions`` reads the joints back from the posed armature (used by tests and checks).
"""

from __future__ import annotations

import bpy
import numpy as np
from bpy_extras import anim_utils

from ..core.output.bvh_export import joint_readers, solve_pose

ROOT_BONE = "root"
_LINEAR = 1  # index of 'LINEAR' in FCurve keyframe interpolation items


def _fcurve(channelbag, data_path: str, index: int, group: str, frames: np.ndarray,
            values: np.ndarray):
    curve = channelbag.fcurves.new(data_path=data_path, index=index, group_name=group)
    points = curve.keyframe_points
    points.add(len(frames))
    co = np.empty(2 * len(frames), dtype=np.float32)
    co[0::2] = frames
    co[1::2] = values
    points.foreach_set("co", co)
    points.foreach_set("interpolation", np.full(len(frames), _LINEAR, dtype=np.int32))
    curve.update()
    return curve


def _activate(context, obj) -> None:
    view_layer = context.view_layer
    for other in view_layer.objects.selected:
        other.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj


def build_armature(context, result, name: str = "ReebRig", rest_frame: int | None = None,
                   floor: float | None = None, collection=None, height: float | None = None):
    """Create the animated armature of ``result`` in the scene and return its object.

    Parameters
    ----------
    context : bpy.types.Context
    result : core.formats.result.KinematicResult
    name : str
        Name of the armature object and data.
    rest_frame : int, optional
        Frame whose pose is the edit (rest) pose; default the result's rest frame.
    floor : float, optional
        Height of the floor for the root bone; default the lowest joint of the rest pose.
    collection : bpy.types.Collection, optional
        Where to link the object (default: the scene's active collection).
    height : float, optional
        Body height, the scale of the root bone (default: the rest pose's vertical extent).

    Returns
    -------
    bpy.types.Object
        The armature, with ``reebrig_*`` custom properties summarising the result.
    """
    pose = solve_pose(result, rest_frame)
    positions = np.asarray(result.positions, dtype=float)
    rest = positions[pose.rest_index]
    if height is None:
        height = float(np.ptp(rest[:, 2])) or float(np.ptp(rest, axis=0).max()) or 1.0
    top = int(np.flatnonzero(pose.parent < 0)[0])
    if floor is None:
        floor = float(rest[:, 2].min())

    # Bones whose head a fixed-length chain cannot reach exactly are left unconnected and keyed.
    approx_loc = pose.local_locations()
    tol = 1e-5 * height
    needs_loc = np.abs(approx_loc).max(axis=(0, 2)) > tol
    connected = pose.connected & ~needs_loc

    if context.object is not None and context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    data = bpy.data.armatures.new(name)
    data.display_type = "OCTAHEDRAL"
    obj = bpy.data.objects.new(name, data)
    obj.show_in_front = True
    (collection or context.collection or context.scene.collection).objects.link(obj)
    _activate(context, obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        ebones = data.edit_bones
        root = ebones.new(ROOT_BONE)
        root_head = np.array([rest[pose.head_joint[top], 0], rest[pose.head_joint[top], 1], floor])
        root.head = root_head
        root.tail = root_head + np.array([0.0, 0.15 * height, 0.0])
        root.roll = 0.0
        created = []
        for b, bone_name in enumerate(pose.bone_names):
            eb = ebones.new(bone_name)
            eb.head = pose.rest_head[b]
            eb.tail = pose.rest_tail[b]
            eb.align_roll(pose.rest_matrix[b][:, 2])
            created.append(eb)
        for b, eb in enumerate(created):
            p = pose.parent[b]
            eb.parent = created[p] if p >= 0 else root
            eb.use_connect = bool(connected[b])
        bone_names = [eb.name for eb in created]  # Blender may shorten long names
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")

    bones = data.bones
    rest_matrix = np.array([np.array(bones[n].matrix_local)[:3, :3] for n in bone_names])
    root_matrix = np.array(bones[ROOT_BONE].matrix_local)[:3, :3]
    quats = pose.local_quaternions(rest_matrix)
    locs = pose.local_locations(rest_matrix)
    root_loc = (pose.head[:, top] - pose.rest_head[top]) @ root_matrix

    frames = np.asarray(result.frames, dtype=np.float64)
    adt = obj.animation_data_create()
    action = bpy.data.actions.new(name=f"{name}Action")
    slot = action.slots.new(obj.id_type, "Slot")
    channelbag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
    adt.action = action
    adt.action_slot = slot

    def path(bone: str, prop: str) -> str:
        return f'pose.bones["{bpy.utils.escape_identifier(bone)}"].{prop}'

    for i in range(3):
        _fcurve(channelbag, path(ROOT_BONE, "location"), i, ROOT_BONE, frames, root_loc[:, i])
    for b, bone_name in enumerate(bone_names):
        obj.pose.bones[bone_name].rotation_mode = "QUATERNION"
        for i in range(4):
            _fcurve(channelbag, path(bone_name, "rotation_quaternion"), i, bone_name, frames,
                    quats[:, b, i])
        if needs_loc[b] and not connected[b]:
            for i in range(3):
                _fcurve(channelbag, path(bone_name, "location"), i, bone_name, frames,
                        locs[:, b, i])

    coherent = result.extras.get("coherent")
    obj["reebrig_joint_names"] = list(result.joint_names)
    obj["reebrig_bone_names"] = bone_names
    obj["reebrig_frame_range"] = [int(min(result.frames)), int(max(result.frames))]
    obj["reebrig_height"] = float(height)
    obj["reebrig_intervals"] = ", ".join(
        f"{i['start']}-{i['end']}{'' if i.get('coherent', True) else ' (incoherent)'}"
        for i in result.intervals)
    obj["reebrig_incoherent_frames"] = (int(len(coherent) - np.count_nonzero(coherent))
                                        if coherent is not None else 0)
    return obj


def joint_positions(context, obj, result, frames=None, bone_names=None,
                    leaf_suffix: str | None = None) -> np.ndarray:
    """World positions (F, J, 3) of the result's joints read back from the posed armature.

    A joint at a bone's head reads that pose bone's head; a joint that only ends a bone reads
    its tail (:func:`core.output.bvh_export.joint_readers`); NaN where none does. Frames are set
    on the scene one by one (default: the result's frames). ``bone_names`` (in the order of
    ``obj["reebrig_bone_names"]``) name the bones of another armature of the same skeleton, such
    as one read back from an exported file. With ``leaf_suffix`` a joint that ends a bone is
    read at the head of the leaf bone ``<bone><suffix>`` where there is one (an FBX keeps bone
    ends only as such leaf bones).
    """
    frames = list(result.frames if frames is None else frames)
    bone_names = list(obj["reebrig_bone_names"] if bone_names is None else bone_names)
    pose = solve_pose(result)
    readers = joint_readers(pose, np.asarray(result.positions, dtype=float)[pose.rest_index])
    scene = context.scene
    keep = scene.frame_current
    out = np.full((len(frames), result.n_joints, 3), np.nan)
    try:
        for f, frame in enumerate(frames):
            scene.frame_set(int(frame))
            world = np.array(obj.matrix_world)
            for j, (b, end) in readers.items():
                pb = obj.pose.bones.get(bone_names[b])
                if pb is None:
                    continue
                leaf = (obj.pose.bones.get(bone_names[b] + leaf_suffix)
                        if leaf_suffix is not None and end == "tail" else None)
                if leaf is not None:
                    p = np.array(leaf.head)
                else:
                    p = np.array(pb.head if end == "head" else pb.tail)
                out[f, j] = world[:3, :3] @ p + world[:3, 3]
    finally:
        scene.frame_set(keep)
    return out

"""Mesh sequences in the scene: import a folder (or Alembic file) and read it back for the core.

A folder is opened with ``core.capture.open_capture`` (frame numbers from file names, any
topology per frame) and becomes one collection with one object per frame whose visibility is
keyed (constant interpolation) so the sequence plays back. An ``.abc`` goes through Blender's
Alembic importer, which streams frames with a Mesh Sequence Cache modifier.
``capture_from_scene`` turns an imported sequence back into a capture for the pipeline.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy_extras import anim_utils

from ..core.errors import InputError
from .writers import mesh_arrays, mesh_from_arrays

SOURCE_KEY = "reebrig_source"
FRAME_KEY = "reebrig_frame"
_CONSTANT = 0


def _key_visibility(obj, frame: int, first: int, last: int) -> None:
    adt = obj.animation_data_create()
    action = bpy.data.actions.new(f"{obj.name}Visibility")
    slot = action.slots.new(obj.id_type, "Slot")
    bag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
    adt.action, adt.action_slot = action, slot
    keys = [(frame, 0.0)]
    if frame > first:
        keys.insert(0, (first - 1, 1.0))
    if frame < last:
        keys.append((frame + 1, 1.0))
    co = np.array(keys, dtype=np.float32).ravel()
    for prop in ("hide_viewport", "hide_render"):
        curve = bag.fcurves.new(data_path=prop)
        curve.keyframe_points.add(len(keys))
        curve.keyframe_points.foreach_set("co", co)
        curve.keyframe_points.foreach_set("interpolation",
                                          np.full(len(keys), _CONSTANT, dtype=np.int32))
        curve.update()


def import_sequence(context, path: str, up: str = "Z", scale: float = 1.0, frames=None,
                    report=None):
    """Import a mesh-sequence folder or an Alembic file; returns the new collection."""
    source = Path(path)
    if not source.exists():
        raise InputError(f"{path}: not found")
    scene = context.scene
    if source.suffix.lower() == ".abc":
        before = set(bpy.data.objects)
        status = bpy.ops.wm.alembic_import(filepath=str(source), as_background_job=False)
        if "FINISHED" not in status:
            raise InputError(f"{path}: Blender's Alembic importer failed")
        collection = bpy.data.collections.new(source.stem)
        scene.collection.children.link(collection)
        for obj in set(bpy.data.objects) - before:
            for owner in list(obj.users_collection):
                owner.objects.unlink(obj)
            collection.objects.link(obj)
        collection[SOURCE_KEY] = str(source)
        return collection

    from ..core.capture import open_capture
    capture = open_capture(str(source), up=up, scale=scale, frames=frames, repair=False,
                           vertex_budget=None)
    numbers = list(capture.frames)
    if not numbers:
        raise InputError(f"{path}: no frames")
    collection = bpy.data.collections.new(source.name or "Capture")
    created = []
    try:
        for i, frame in enumerate(numbers):
            tm = capture.load(i)
            mesh = mesh_from_arrays(f"{source.name}_{frame:04d}", tm.vertices, tm.faces)
            obj = bpy.data.objects.new(mesh.name, mesh)
            created.append(obj)
            obj[FRAME_KEY] = int(frame)
            collection.objects.link(obj)
            _key_visibility(obj, int(frame), numbers[0], numbers[-1])
    except BaseException:
        for obj in created:
            mesh = obj.data
            bpy.data.objects.remove(obj)
            bpy.data.meshes.remove(mesh)
        bpy.data.collections.remove(collection)
        raise
    scene.collection.children.link(collection)
    collection[SOURCE_KEY] = str(source)
    collection["reebrig_up"] = up
    collection["reebrig_scale"] = float(scale)
    scene.frame_start, scene.frame_end = numbers[0], numbers[-1]
    return collection


def capture_from_scene(context, collection, frames=None):
    """A capture for the pipeline from an imported sequence.

    A folder import is re-read from its files (``open_capture``); other sequences (Alembic,
    hand-made) are evaluated frame by frame into a ``core.capture.MeshArraysCapture``.
    """
    source = collection.get(SOURCE_KEY)
    if source and Path(source).is_dir():
        from ..core.capture import open_capture
        return open_capture(source, up=collection.get("reebrig_up", "Z"),
                            scale=float(collection.get("reebrig_scale", 1.0)), frames=frames)
    from ..core.capture import MeshArraysCapture
    scene = context.scene
    meshes = [o for o in collection.all_objects if o.type == "MESH"]
    if not meshes:
        raise InputError(f"{collection.name}: the collection holds no mesh")
    per_frame = {o[FRAME_KEY]: o for o in meshes if FRAME_KEY in o}
    if per_frame:
        numbers = sorted(per_frame)
    else:
        numbers = list(range(scene.frame_start, scene.frame_end + 1))
    if frames is not None:
        numbers = [f for f in numbers if frames[0] <= f <= frames[1]]
    keep = scene.frame_current
    vertices, faces, names = [], [], []
    try:
        for frame in numbers:
            scene.frame_set(frame)
            depsgraph = context.evaluated_depsgraph_get()
            obj = per_frame.get(frame, meshes[0])
            v, f = mesh_arrays(obj, depsgraph)
            vertices.append(v)
            faces.append(f)
            names.append(f"{obj.name}@{frame}")
    finally:
        scene.frame_set(keep)
    return MeshArraysCapture(numbers, vertices, faces, names)

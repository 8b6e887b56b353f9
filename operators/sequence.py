"""Mesh sequences in the scene: import a folder (or Alembic file) and read it back for the core.

A folder is opened with ``core.capture.meshes.open_capture`` (frame numbers from file names, any
topology per frame). A short sequence becomes one collection with one object per frame whose
visibility is keyed (constant interpolation). A long one (more than ``STREAM_FRAMES`` frames of
``.ply``/``.obj``/``.stl``) is streamed instead: one object whose Geometry Nodes modifier picks
the frame's file (Index Switch on the scene frame) and reads it with Blender's Import PLY/OBJ/STL
node, so only the shown frame is in memory and the .blend stays small. An ``.abc`` goes through
Blender's Alembic importer, which streams frames with a Mesh Sequence Cache modifier.
``capture_from_scene`` turns an imported sequence back into a capture for the pipeline.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy_extras import anim_utils

from ..core.errors import InputError
from .writers import mesh_arrays, mesh_from_arrays

STREAM_FRAMES = 150
STREAM_NODES = {".ply": "GeometryNodeImportPLY", ".obj": "GeometryNodeImportOBJ",
                ".stl": "GeometryNodeImportSTL"}
SOURCE_KEY = "reebrig_source"
FRAME_KEY = "reebrig_frame"
_CONSTANT = 0


def key_visibility(obj, frame: int, first: int, last: int) -> None:
    """Show ``obj`` only at ``frame`` (constant keys on hide_viewport / hide_render)."""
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


def add_frame_objects(collection, numbers, prefix: str, arrays_of, progress=None) -> list:
    """One mesh object per frame in ``collection``, each visible only at its frame.

    ``arrays_of(i)`` gives frame ``i``'s (vertices, faces). When any frame fails, every object
    made so far and the collection are removed before the error goes on, so the scene is left
    as it was.
    """
    created = []
    try:
        for i, frame in enumerate(numbers):
            vertices, faces = arrays_of(i)
            mesh = mesh_from_arrays(f"{prefix}{frame:04d}", vertices, faces)
            obj = bpy.data.objects.new(mesh.name, mesh)
            created.append(obj)
            obj[FRAME_KEY] = int(frame)
            collection.objects.link(obj)
            key_visibility(obj, int(frame), numbers[0], numbers[-1])
            if progress:
                progress(i + 1, len(numbers))
    except BaseException:
        for obj in created:
            mesh = obj.data
            bpy.data.objects.remove(obj)
            bpy.data.meshes.remove(mesh)
        bpy.data.collections.remove(collection)
        raise
    return created


def _raw_mesh(file: str, up: str, scale: float):
    """A frame's file as it is (no repair: the viewport shows the data), Z-up metres."""
    import trimesh
    from ..core.capture.meshes import convert_up
    try:
        mesh = trimesh.load(file, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(f"{file}: cannot be read as a mesh ({exc})") from None
    if len(mesh.faces) == 0:
        raise InputError(f"{file}: the mesh is empty (no faces)")
    return convert_up(mesh.vertices, up, scale), np.asarray(mesh.faces)


def streaming_object(name: str, numbers, files, up: str = "Z", scale: float = 1.0):
    """One mesh object that reads frame ``numbers[k]`` from ``files[k]`` when it is shown.

    Geometry Nodes: Scene Time -> frame index (clamped; gaps show the previous file) -> Index
    Switch over the file paths -> Import PLY/OBJ/STL -> Transform (up axis, scale).
    """
    import math
    suffixes = {Path(f).suffix.lower() for f in files}
    if len(suffixes) != 1 or not suffixes <= set(STREAM_NODES):
        raise InputError(f"{name}: streaming needs one of {', '.join(STREAM_NODES)} files")
    first, last = int(numbers[0]), int(numbers[-1])
    by_frame, current = [], 0
    for frame in range(first, last + 1):
        while current + 1 < len(numbers) and numbers[current + 1] <= frame:
            current += 1
        by_frame.append(str(Path(files[current]).resolve()))
    tree = bpy.data.node_groups.new(f"{name} stream", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = tree.nodes, tree.links
    out = nodes.new("NodeGroupOutput")
    time = nodes.new("GeometryNodeInputSceneTime")
    offset = nodes.new("ShaderNodeMath")
    offset.operation = "SUBTRACT"
    offset.inputs[1].default_value = first
    clamp = nodes.new("ShaderNodeClamp")
    clamp.inputs["Min"].default_value = 0
    clamp.inputs["Max"].default_value = len(by_frame) - 1
    switch = nodes.new("GeometryNodeIndexSwitch")
    switch.data_type = "STRING"
    while len(switch.index_switch_items) < len(by_frame):
        switch.index_switch_items.new()
    for k, file in enumerate(by_frame):
        switch.inputs[k + 1].default_value = file
    reader = nodes.new(STREAM_NODES[suffixes.pop()])
    transform = nodes.new("GeometryNodeTransform")
    transform.inputs["Rotation"].default_value = (math.pi / 2 if up == "Y" else 0.0, 0.0, 0.0)
    transform.inputs["Scale"].default_value = (scale, scale, scale)
    links.new(time.outputs["Frame"], offset.inputs[0])
    links.new(offset.outputs[0], clamp.inputs["Value"])
    links.new(clamp.outputs[0], switch.inputs["Index"])
    links.new(switch.outputs[0], reader.inputs["Path"])
    links.new(reader.outputs[0], transform.inputs["Geometry"])
    links.new(transform.outputs["Geometry"], out.inputs[0])
    obj = bpy.data.objects.new(name, bpy.data.meshes.new(name))
    modifier = obj.modifiers.new("ReebRig Stream", "NODES")
    modifier.node_group = tree
    return obj


def import_sequence(context, path: str, up: str = "file", scale: float = 1.0, frames=None,
                    report=None, stream: bool | None = None):
    """Import a mesh-sequence folder or an Alembic file; returns the new collection.

    ``stream`` None streams long sequences of PLY/OBJ/STL (see the module docstring); True
    forces streaming, False one object per frame.
    """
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

    from ..core.capture.meshes import open_capture
    capture = open_capture(str(source), up=up, scale=scale, frames=frames)
    up = capture.up          # the axis the format's convention or detection chose
    numbers = list(capture.frames)
    if not numbers:
        raise InputError(f"{path}: no frames")
    collection = bpy.data.collections.new(source.name or "Capture")
    files = [capture.name(i) for i in range(len(numbers))]
    streamable = ({Path(f).suffix.lower() for f in files} <= set(STREAM_NODES)
                  and len({Path(f).suffix.lower() for f in files}) == 1)
    if stream is None:
        stream = streamable and len(numbers) > STREAM_FRAMES
    if stream:
        obj = streaming_object(source.name or "Capture", numbers, files, up=up, scale=scale)
        collection.objects.link(obj)
    else:
        add_frame_objects(collection, numbers, f"{source.name}_",
                          lambda i: _raw_mesh(capture.name(i), up, scale))
    scene.collection.children.link(collection)
    collection[SOURCE_KEY] = str(source)
    collection["reebrig_up"] = up
    collection["reebrig_up_note"] = capture.up_note
    collection["reebrig_scale"] = float(scale)
    scene.frame_start, scene.frame_end = numbers[0], numbers[-1]
    return collection


def folder_source(collection):
    """``(folder, up, scale)`` of a sequence imported from a mesh folder that still exists, else
    None."""
    source = collection.get(SOURCE_KEY)
    if source and Path(source).is_dir():
        return (source, collection.get("reebrig_up", "Z"),
                float(collection.get("reebrig_scale", 1.0)))
    return None


def capture_from_scene(context, collection, frames=None):
    """A capture for the pipeline from an imported sequence.

    A folder import is re-read from its files (``open_capture``); other sequences (Alembic,
    hand-made) are evaluated frame by frame into a ``core.capture.meshes.MeshArraysCapture``.
    """
    from ..core.capture.meshes import MeshArraysCapture, open_capture
    folder = folder_source(collection)
    if folder is not None:
        source, up, scale = folder
        return open_capture(source, up=up, scale=scale, frames=frames)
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

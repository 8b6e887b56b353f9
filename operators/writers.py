"""Scene adapters shared by the operators and ``batch.py``: meshes, binding, FBX, .blend.

Everything here turns core data into Blender data (or Blender data into files); no operator
logic. ``batch.py --blend/--fbx`` and the sidebar's Extract/Bind/Export call these same
functions.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import bpy
import numpy as np

from ..core.output import skinning
from ..core.output.bvh_export import compare_joints, joint_readers, preset_names, solve_pose
from ..core.errors import InputError
from ..core.formats.result import result_from_dict
from .armature import ROOT_BONE, build_armature, joint_positions

RESULT_TEXT_KEY = "reebrig_result_text"
#: Name suffix of the leaf bones Blender's FBX exporter adds (``add_leaf_bones``).
FBX_LEAF_SUFFIX = "_end"
GRAPHS_TEXT_KEY = "reebrig_graphs_text"


def mesh_from_arrays(name: str, vertices, faces):
    """A Blender mesh from (V, 3) vertices and (T, 3) triangles, filled in bulk."""
    vertices = np.asarray(vertices, dtype=np.float32)
    faces = np.asarray(faces, dtype=np.int32)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    mesh.validate()
    return mesh


def mesh_arrays(obj, depsgraph=None):
    """World-space (V, 3) vertices and (T, 3) triangles of an object's evaluated mesh."""
    if depsgraph is not None:
        obj_eval = obj.evaluated_get(depsgraph)
        mesh = obj_eval.to_mesh()
        owner = obj_eval
    else:
        mesh, owner = obj.data, None
    try:
        mesh.calc_loop_triangles()
        verts = np.empty(3 * len(mesh.vertices), dtype=np.float64)
        mesh.vertices.foreach_get("co", verts)
        tris = np.empty(3 * len(mesh.loop_triangles), dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tris)
        world = np.array((owner or obj).matrix_world)
        verts = verts.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]
        return verts, tris.reshape(-1, 3)
    finally:
        if owner is not None:
            owner.to_mesh_clear()


def store_result(obj, result) -> None:
    """Keep the result JSON with the armature (a Text datablock) for export and overlays."""
    text = bpy.data.texts.new(f"{obj.name}.reebrig.json")
    text.from_string(json.dumps(result.to_dict(), separators=(",", ":")))
    obj[RESULT_TEXT_KEY] = text.name


def structure_graphs(structures) -> list:
    """Per-frame pERG node positions and edges from the pipeline's per-frame structures.

    Accepts ``core.shape.frames.FrameStructure`` objects (``perg`` graphs with ``pos``) or dicts
    with ``frame``, ``nodes`` (N, 3) and ``edges`` (E, 2); others are skipped.
    """
    graphs = []
    for s in structures or []:
        if isinstance(s, dict) and "nodes" in s:
            graphs.append({"frame": int(s["frame"]), "nodes": np.asarray(s["nodes"]).tolist(),
                           "edges": np.asarray(s.get("edges", []), dtype=int).tolist()})
            continue
        graph = getattr(s, "perg", None)
        if graph is None:
            continue
        keys = list(graph.nodes)
        index = {k: i for i, k in enumerate(keys)}
        nodes = [np.asarray(graph.nodes[k]["pos"], dtype=float).tolist() for k in keys]
        edges = [[index[a], index[b]] for a, b in graph.edges]
        graphs.append({"frame": int(s.frame), "nodes": nodes, "edges": edges})
    return graphs


def store_graphs(obj, graphs) -> None:
    """Keep the per-frame graphs with the armature for Show Structure."""
    if not graphs:
        return
    text = bpy.data.texts.new(f"{obj.name}.reebrig-graphs.json")
    text.from_string(json.dumps(graphs, separators=(",", ":")))
    obj[GRAPHS_TEXT_KEY] = text.name


def stored_graphs(obj) -> list:
    name = obj.get(GRAPHS_TEXT_KEY) if obj is not None else None
    if not name or name not in bpy.data.texts:
        return []
    return json.loads(bpy.data.texts[name].as_string())


def stored_result(obj):
    """The KinematicResult kept with an armature by :func:`store_result`."""
    name = obj.get(RESULT_TEXT_KEY) if obj is not None else None
    if not name or name not in bpy.data.texts:
        raise InputError(f"{getattr(obj, 'name', 'selection')}: not a ReebRig armature "
                         "(run Extract first)")
    return result_from_dict(json.loads(bpy.data.texts[name].as_string()),
                            source=f"{obj.name} (stored result)")


def bone_segments(arm_obj):
    """World heads, tails (B, 3) and names of the deforming bones (the root excluded)."""
    world = np.array(arm_obj.matrix_world)
    names, heads, tails = [], [], []
    for bone in arm_obj.data.bones:
        if bone.name == ROOT_BONE or not bone.use_deform:
            continue
        names.append(bone.name)
        heads.append(world[:3, :3] @ np.array(bone.head_local) + world[:3, 3])
        tails.append(world[:3, :3] @ np.array(bone.tail_local) + world[:3, 3])
    return names, np.array(heads), np.array(tails)


def assign_weights(mesh_obj, bone_names, weights) -> None:
    """Vertex groups from a (V, B) weight matrix (grouped by quantised weight: few calls)."""
    weights = np.asarray(weights, dtype=float)
    quant = np.round(weights * 1000).astype(np.int32)
    for b, name in enumerate(bone_names):
        group = mesh_obj.vertex_groups.get(name) or mesh_obj.vertex_groups.new(name=name)
        column = quant[:, b]
        for level in np.unique(column[column > 0]):
            group.add(np.flatnonzero(column == level).tolist(), float(level) / 1000.0,
                      "REPLACE")


def bind_mesh(context, mesh_obj, arm_obj, method: str = "REEBRIG", weights=None,
              labels=None) -> str:
    """Parent ``mesh_obj`` to ``arm_obj`` with an Armature modifier and vertex groups.

    ``method`` is ``"REEBRIG"`` (core/skinning.py, or the given ``weights``, (V, B) over the
    deforming bones) or ``"AUTO"`` (Blender's bone heat; falls back to ours where it fails).
    Returns the method actually used.
    """
    names, heads, tails = bone_segments(arm_obj)
    used = method
    if method == "AUTO":
        for other in context.view_layer.objects.selected:
            other.select_set(False)
        mesh_obj.select_set(True)
        arm_obj.select_set(True)
        context.view_layer.objects.active = arm_obj
        try:
            bpy.ops.object.parent_set(type="ARMATURE_AUTO")
        except RuntimeError:
            pass
        weighted = _weighted_vertices(mesh_obj, names)
        if weighted.size and weighted.all():
            return "AUTO"
        used = "REEBRIG (bone heat failed)"
        for mod in [m for m in mesh_obj.modifiers if m.type == "ARMATURE"]:
            mesh_obj.modifiers.remove(mod)
        for group in list(mesh_obj.vertex_groups):
            if group.name in names:
                mesh_obj.vertex_groups.remove(group)
    if weights is None:
        world = np.array(mesh_obj.matrix_world)
        verts = np.empty(3 * len(mesh_obj.data.vertices))
        mesh_obj.data.vertices.foreach_get("co", verts)
        verts = verts.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]
        faces = np.array([p.vertices[:3] for p in mesh_obj.data.polygons if len(p.vertices) >= 3],
                         dtype=np.int64).reshape(-1, 3)
        weights = skinning.skin_weights(verts, faces, heads, tails, labels=labels)
    weights = np.asarray(weights)
    if weights.shape != (len(mesh_obj.data.vertices), len(names)):
        raise InputError(f"{mesh_obj.name}: weights have shape {weights.shape}, expected "
                         f"({len(mesh_obj.data.vertices)}, {len(names)})")
    assign_weights(mesh_obj, names, weights)
    world = mesh_obj.matrix_world.copy()
    mesh_obj.parent = arm_obj
    mesh_obj.matrix_parent_inverse = arm_obj.matrix_world.inverted()
    mesh_obj.matrix_world = world
    mod = mesh_obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm_obj
    mod.use_vertex_groups = True
    return used


def bind_character(context, mesh_obj, arm_obj, fit: bool = True, method: str = "AUTO") -> dict:
    """Bind the user's own character (a mesh that is not the capture) to a ReebRig armature.

    With ``fit`` the character is first placed on the armature's rest pose: scaled uniformly to
    the armature's body height (``reebrig_height``, the rest pose's vertical extent) and moved so
    its soles stand on the root bone's floor, centred under the pelvis. Then it is bound as
    :func:`bind_mesh` binds (Blender's bone heat by default, ReebRig's weights where it fails).
    The character should stand roughly in the capture's rest pose; the returned ``fit`` figure
    (median distance of the vertices to their nearest bone, in body heights) shows how well its
    limbs enclose the bones.

    Returns
    -------
    dict
        ``method`` (the weights used), ``scale`` (the uniform scale applied), ``fit``.
    """
    if mesh_obj.type != "MESH" or len(mesh_obj.data.vertices) == 0:
        raise InputError(f"{mesh_obj.name}: not a mesh with vertices")
    if "reebrig_height" not in arm_obj:
        raise InputError(f"{arm_obj.name}: not a ReebRig armature (run Extract first)")
    if mesh_obj.parent is arm_obj or any(m.type == "ARMATURE" and m.object is arm_obj
                                         for m in mesh_obj.modifiers):
        raise InputError(f"{mesh_obj.name}: already bound to {arm_obj.name}")
    scale = 1.0
    if fit:
        verts, _ = mesh_arrays(mesh_obj)
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        mesh_height = float(hi[2] - lo[2])
        if not mesh_height > 0:
            raise InputError(f"{mesh_obj.name}: the mesh is flat (no height to fit)")
        world = np.array(arm_obj.matrix_world)
        root = arm_obj.data.bones[ROOT_BONE]
        floor = world[:3, :3] @ np.array(root.head_local) + world[:3, 3]
        scale = float(arm_obj["reebrig_height"]) * float(np.linalg.norm(world[:3, 2])) / \
            mesh_height
        from mathutils import Matrix, Vector
        centre = Vector((0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]))
        move = (Matrix.Translation(Vector(floor.tolist())) @ Matrix.Scale(scale, 4)
                @ Matrix.Translation(-centre))
        mesh_obj.matrix_world = move @ mesh_obj.matrix_world
        context.view_layer.update()
    used = bind_mesh(context, mesh_obj, arm_obj, method=method)
    names, heads, tails = bone_segments(arm_obj)
    verts, _ = mesh_arrays(mesh_obj)
    fit_figure = float(np.median(skinning.segment_distances(verts, heads, tails).min(axis=1))
                       / float(arm_obj["reebrig_height"]))
    return {"method": used, "scale": scale, "fit": fit_figure}


def _weighted_vertices(mesh_obj, names) -> np.ndarray:
    index = {g.index for g in mesh_obj.vertex_groups if g.name in names}
    return np.array([any(g.group in index and g.weight > 0 for g in v.groups)
                     for v in mesh_obj.data.vertices], dtype=bool)


def set_scene_fps(scene, fps: float) -> None:
    """Scene frame rate as ``fps`` (integer rate plus base for fractional rates)."""
    rate = max(1, int(round(fps)))
    scene.render.fps = rate
    scene.render.fps_base = rate / float(fps)


def scene_from_output(output, fps: float = 30.0, context=None, name: str = "ReebRig",
                      bind: bool = True) -> dict:
    """Armature (and the bound rest mesh) of a PipelineOutput in the current scene."""
    context = context or bpy.context
    result = output.result
    scene = context.scene
    set_scene_fps(scene, fps)
    scene.frame_start, scene.frame_end = int(min(result.frames)), int(max(result.frames))
    mesh = getattr(output, "rest_mesh", None)
    floor = float(np.asarray(mesh.vertices)[:, 2].min()) if mesh is not None else None
    arm = build_armature(context, result, name=name, floor=floor)
    store_result(arm, result)
    store_graphs(arm, structure_graphs(getattr(output, "structures", None)))
    objects = {"armature": arm}
    if bind and mesh is not None:
        mesh_obj = bpy.data.objects.new(f"{name}Mesh",
                                        mesh_from_arrays(f"{name}Mesh", mesh.vertices, mesh.faces))
        (context.collection or scene.collection).objects.link(mesh_obj)
        weights = _weights_for_bones(getattr(output, "skin_weights", None),
                                     list(getattr(output, "bone_names", None) or []),
                                     bone_segments(arm)[0], len(mesh.vertices))
        bind_mesh(context, mesh_obj, arm, weights=weights)
        objects["mesh"] = mesh_obj
    return objects


def _weights_for_bones(weights, weight_names, bone_names, n_vertices):
    """The pipeline's (V, B) weights with columns reordered to ``bone_names`` (Blender lists
    bones in hierarchy order); None when they do not fit, so the binding computes its own."""
    if weights is None or not weight_names:
        return None
    weights = np.asarray(weights, dtype=float)
    if weights.shape != (n_vertices, len(weight_names)) or set(bone_names) - set(weight_names):
        return None
    column = {name: k for k, name in enumerate(weight_names)}
    out = weights[:, [column[name] for name in bone_names]]
    total = out.sum(axis=1, keepdims=True)
    if not np.all(total > 0):
        return None
    return out / total


def write_fbx(path: str, objects: dict, naming: str = "blender", fps: float | None = None,
              scale: float = 1.0, context=None, name: str | None = None) -> float:
    """FBX through Blender's exporter with retargeting settings (baked keys on every frame).

    Leaf bones (``<bone>_end``, Blender's exporter's) carry the end joints (head top, hand and
    toe tips): an FBX bone has no length, so without them the importer invents the ends.

    Bones are renamed for the preset only for the export (vertex groups and keys follow the
    rename) and renamed back afterwards. The file is written beside ``path`` under a temporary
    name, read back with Blender's FBX importer at its default options (:func:`check_fbx`) and
    renamed into place only when every joint of the stored result comes back within
    ``EXPORT_TOLERANCE`` of the body height on every frame; otherwise nothing is written and a
    :class:`~core.errors.StructureError` names the file (``name``, default ``path``), the joint
    and the frame.

    Returns
    -------
    float
        The largest joint error of the read-back file in body heights (NaN for an armature
        without a stored result, which is not checked).
    """
    context = context or bpy.context
    arm = objects["armature"]
    if fps is not None:
        set_scene_fps(context.scene, fps)
    old = [b.name for b in arm.data.bones]
    new = preset_names(old, naming)
    view_layer = context.view_layer
    selected = [o for o in view_layer.objects.selected]
    active = view_layer.objects.active
    for other in selected:
        other.select_set(False)
    for obj in objects.values():
        obj.select_set(True)
    view_layer.objects.active = arm
    scene = context.scene
    keep_range = (scene.frame_start, scene.frame_end)
    final = Path(path).resolve()
    fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=".fbx", dir=final.parent)
    os.close(fd)
    try:
        try:
            if "reebrig_frame_range" in arm:  # bake exactly the result's frames
                scene.frame_start, scene.frame_end = (int(v) for v in arm["reebrig_frame_range"])
            for bone, name in zip(list(arm.data.bones), new):
                bone.name = name
            status = bpy.ops.export_scene.fbx(
                filepath=tmp, use_selection=True, object_types={"ARMATURE", "MESH"},
                add_leaf_bones=True, bake_anim=True, bake_anim_use_all_bones=True,
                bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False,
                bake_anim_force_startend_keying=True, bake_anim_step=1.0,
                bake_anim_simplify_factor=0.0, global_scale=float(scale),
                apply_scale_options="FBX_SCALE_NONE", primary_bone_axis="Y",
                secondary_bone_axis="X", armature_nodetype="NULL",
                use_armature_deform_only=False)
            if "FINISHED" not in status:
                raise InputError(f"{path}: Blender's FBX exporter did not finish")
        finally:
            for bone, name in zip(list(arm.data.bones), old):
                bone.name = name
            scene.frame_start, scene.frame_end = keep_range
            for other in view_layer.objects.selected:
                other.select_set(False)
            for other in selected:
                other.select_set(True)
            view_layer.objects.active = active
        worst = float("nan")
        if RESULT_TEXT_KEY in arm:
            worst = check_fbx(tmp, arm, dict(zip(old, new)), scale=scale,
                              what=name or str(path), context=context)
        os.replace(tmp, final)
        return worst
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


#: ID collections an import can add to; :func:`_imported` removes what it added.
_IMPORT_IDS = ("objects", "meshes", "armatures", "actions", "materials", "images", "textures",
               "collections", "cameras", "lights", "node_groups")


def _snapshot() -> dict:
    return {key: set(getattr(bpy.data, key)) for key in _IMPORT_IDS}


def _remove_new(before: dict) -> None:
    for key in _IMPORT_IDS:
        ids = getattr(bpy.data, key)
        for block in [b for b in ids if b not in before[key]]:
            ids.remove(block)


def check_fbx(path: str, arm, renamed: dict, scale: float = 1.0, what: str | None = None,
              context=None) -> float:
    """Read an exported FBX back with Blender's FBX importer at its defaults; compare its
    joints with ``arm``'s stored result on every frame.

    Everything the import adds is removed afterwards and the scene's frame, selection and
    active object are restored, so the user's scene is unchanged.

    Parameters
    ----------
    path : str
        The FBX file.
    arm : bpy.types.Object
        The exported ReebRig armature (its stored result is the reference).
    renamed : dict
        Bone name in the scene -> name in the file (the naming preset).
    scale : float
        The exporter's global scale.

    Returns
    -------
    float
        Largest joint error in body heights.

    Raises
    ------
    StructureError
        When a joint comes back farther than the export tolerance.
    """
    context = context or bpy.context
    result = stored_result(arm)
    scene = context.scene
    view_layer = context.view_layer
    keep = (scene.frame_current, list(view_layer.objects.selected), view_layer.objects.active)
    before = _snapshot()
    try:
        status = bpy.ops.import_scene.fbx(filepath=str(path))
        if "FINISHED" not in status:
            raise InputError(f"{what or path}: Blender's FBX importer could not read it back")
        imported = [o for o in bpy.data.objects
                    if o not in before["objects"] and o.type == "ARMATURE"]
        if len(imported) != 1:
            raise InputError(f"{what or path}: the file read back holds {len(imported)} "
                             "armatures, expected 1")
        back = imported[0]
        action = back.animation_data.action if back.animation_data else None
        first = int(round(action.frame_range[0])) if action is not None else result.frames[0]
        # The importer offsets the file's keys (its default "animation offset"): the result's
        # first frame is the first key read back.
        frames = [first + f - result.frames[0] for f in result.frames]
        names = [renamed.get(n, n) for n in arm["reebrig_bone_names"]]
        got = joint_positions(context, back, result, frames=frames, bone_names=names,
                              leaf_suffix=FBX_LEAF_SUFFIX)
        got = got / float(scale)
        pose = solve_pose(result)
        readers = joint_readers(pose, np.asarray(result.positions)[pose.rest_index])
        return compare_joints(result, got, readers, what or str(path),
                              rest_index=pose.rest_index,
                              reason="the armature's keys do not give its stored result")
    finally:
        _remove_new(before)
        scene.frame_set(keep[0])
        for other in view_layer.objects.selected:
            other.select_set(False)
        for other in keep[1]:
            if other.name in view_layer.objects:
                other.select_set(True)
        view_layer.objects.active = keep[2]


def write_blend(path: str) -> None:
    """Save a copy of the current file (the caller renames it into place)."""
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True, compress=True)


def _bone_sticks(arm_obj, name: str):
    """A mesh of one slim octahedron per posed bone (armatures do not show in renders)."""
    world = np.array(arm_obj.matrix_world)
    verts, faces = [], []
    for pb in arm_obj.pose.bones:
        head = world[:3, :3] @ np.array(pb.head) + world[:3, 3]
        tail = world[:3, :3] @ np.array(pb.tail) + world[:3, 3]
        axis = tail - head
        length = np.linalg.norm(axis)
        if length < 1e-9:
            continue
        y = axis / length
        helper = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(y, helper)
        x /= np.linalg.norm(x)
        z = np.cross(x, y)
        r = 0.1 * length
        mid = head + 0.2 * axis
        base = len(verts)
        verts += [head, mid + r * x, mid + r * z, mid - r * x, mid - r * z, tail]
        for k in range(4):
            a, b = base + 1 + k, base + 1 + (k + 1) % 4
            faces += [(base, b, a), (a, b, base + 5)]
    obj = bpy.data.objects.new(name, mesh_from_arrays(name, np.array(verts), np.array(faces)))
    return obj


def remove_objects(objects) -> None:
    """Remove temporary objects and their mesh or camera data."""
    for obj in objects:
        data = obj.data
        bpy.data.objects.remove(obj)
        if isinstance(data, bpy.types.Mesh):
            bpy.data.meshes.remove(data)
        elif isinstance(data, bpy.types.Camera):
            bpy.data.cameras.remove(data)


def workbench_still(scene, camera, size, xray: float | None = None) -> None:
    """Set ``scene`` up for a Workbench PNG still through ``camera`` at ``size`` pixels: studio
    light, object colours, opaque background; ``xray`` the X-ray alpha (None: solid)."""
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "OBJECT"
    shading.show_xray = xray is not None
    if xray is not None:
        shading.xray_alpha = xray
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"


def render_preview(path: str, objects: dict, frame: int | None = None, size=(960, 960),
                   context=None) -> None:
    """A Workbench still of the armature (as bone sticks) over its bound mesh, from the front.

    Temporary objects (sticks, camera) are removed afterwards; the scene is otherwise unchanged.
    """
    context = context or bpy.context
    scene = context.scene
    arm = objects["armature"]
    keep = (scene.frame_current, scene.camera, scene.render.engine, scene.render.filepath,
            scene.render.resolution_x, scene.render.resolution_y)
    if frame is not None:
        scene.frame_set(int(frame))
    temp = []
    try:
        sticks = _bone_sticks(arm, "ReebRigPreviewBones")
        sticks.color = (1.0, 0.45, 0.05, 1.0)
        scene.collection.objects.link(sticks)
        temp.append(sticks)
        meshes = [o for o in objects.values() if o.type == "MESH"]
        for m in meshes:
            m.color = (0.75, 0.78, 0.82, 1.0)
        points = np.array([v.co for v in sticks.data.vertices])
        for m in meshes:
            v, _ = mesh_arrays(m, context.evaluated_depsgraph_get())
            points = np.vstack([points, v])
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre = 0.5 * (lo + hi)
        cam_data = bpy.data.cameras.new("ReebRigPreviewCamera")
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = 1.2 * float(max(hi[2] - lo[2], np.linalg.norm(hi[:2] - lo[:2]),
                                               1e-3))
        cam = bpy.data.objects.new("ReebRigPreviewCamera", cam_data)
        extent = float(hi[2] - lo[2])
        cam.location = (centre[0] + 2.2 * extent, centre[1] - 3.8 * extent,
                        centre[2] + 0.6 * extent)
        direction = centre - np.array(cam.location)
        from mathutils import Vector
        cam.rotation_euler = Vector(direction).to_track_quat("-Z", "Y").to_euler()
        cam_data.clip_end = 100.0 * float(hi[2] - lo[2] + 1.0)
        scene.collection.objects.link(cam)
        temp.append(cam)
        workbench_still(scene, cam, size, xray=0.4)
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
    finally:
        remove_objects(temp)
        (frame0, camera, engine, filepath, rx, ry) = keep
        scene.camera, scene.render.engine, scene.render.filepath = camera, engine, filepath
        scene.render.resolution_x, scene.render.resolution_y = rx, ry
        scene.frame_set(frame0)

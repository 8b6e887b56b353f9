"""Rigify rig of a ReebRig armature: fitted human metarig, generated rig, the motion baked on it.

``build_rigify`` takes the armature that ``build_armature`` made (its stored result gives the
joint names) and

1. writes Rigify's human metarig (``rigify/metarigs/human.py``, Rigify ships with Blender and is
   enabled here if it is not) with its bones on the armature's rest joints
   (:func:`core.output.rigify_layout.metarig_layout`); bones the result has no joints for
   (heel, pelvis, breast, palm and fingers) ride along with their parent by the similarity
   that moved it. The face is left out: a capture shows no facial motion, and the face rig
   makes generation take 15 s instead of 1 s (measured on this machine, Blender 5.0);
2. generates the rig (``bpy.ops.pose.rigify_generate``);
3. bakes the capture onto its controls on every frame of the result: a temporary copy of the
   armature gets, for every control, a bone at the control's rest placement -- a child of the
   bone the control follows (torso, spine, neck, head, clavicles, FK limbs, IK hands and feet),
   or, for the IK chain's upper control, its pole and the chain's lower bone, keyed to turn with
   the limb's captured bend plane (:func:`swing_matrices`) -- each control copies its bone's
   transforms, and Blender's visual-keying bake (``bpy_extras.anim_utils.bake_action``, action
   slots and channelbags) keys the controls; the copy and the constraints are then removed.
   Keying the IK chain's lower bone too makes Rigify's IK solver start from the captured bend:
   without it the solver (its bones stretch by 0.1) lands the knees up to 1.3% H off on a
   21-degree bend. The limbs stay in Rigify's IK/FK switch state as generated (IK); FK and IK
   both reproduce the performance.

On any failure everything the call created is removed again (:func:`rolled_back`).
"""

from __future__ import annotations

import contextlib
import io
from importlib import import_module

import bpy
import numpy as np
from bpy_extras import anim_utils

from ..core.errors import ReebRigError
from ..core.output.bvh_export import solve_pose
from ..core.output.rigify_layout import metarig_layout
from .armature import ROOT_BONE, _fcurve

#: Controls of the generated rig and the metarig bone whose source bone each follows.
TORSO_CONTROLS = {"torso": "spine", "hips": "spine", "chest": "spine.003",
                  "spine_fk": "spine", "spine_fk.001": "spine.001", "spine_fk.002": "spine.002",
                  "spine_fk.003": "spine.003", "neck": "spine.004", "head": "spine.006"}
LIMB_CONTROLS = {"thigh_fk": "thigh", "shin_fk": "shin", "foot_fk": "foot", "toe_fk": "toe",
                 "foot_ik": "foot", "toe_ik": "toe", "shoulder": "shoulder",
                 "upper_arm_fk": "upper_arm", "forearm_fk": "forearm", "hand_fk": "hand",
                 "hand_ik": "hand"}
#: IK bones that turn with their limb's bend plane: the IK chain's upper control, its pole and
#: the chain's lower bone (keyed so that Rigify's IK solver starts from the captured bend and
#: has nothing left to solve); each with the limb's root, middle and end joint, and whether it
#: lies along the upper (root -> middle) or the lower (middle -> end) link.
SWING_CONTROLS = {"thigh_ik": ("thigh", "shin", "foot", True),
                  "thigh_ik_target": ("thigh", "shin", "foot", True),
                  "MCH-shin_ik": ("thigh", "shin", "foot", False),
                  "upper_arm_ik": ("upper_arm", "forearm", "hand", True),
                  "upper_arm_ik_target": ("upper_arm", "forearm", "hand", True),
                  "MCH-forearm_ik": ("upper_arm", "forearm", "hand", False)}
#: A limb straight in the rest pose is bent by moving its middle joint this fraction of the
#: upper bone's length the way the metarig's own knee or elbow is bent: Rigify needs a bend to
#: find the limb's bend direction (``limb_rigs.compute_elbow_vector`` fails on a straight
#: chain). On a 0.43 m thigh that is 0.9 mm (0.05% H); the knee's offset turns with the thigh
#: in the rig and with the shin in the capture, so the foot may be off by up to twice that.
STRAIGHT_NUDGE = 0.002
HELPER_PREFIX = "RRT-"
CONSTRAINT_NAME = "ReebRig bake"
_DATA_KINDS = ("objects", "armatures", "meshes", "actions", "texts", "collections")


class NotHuman(ReebRigError):
    """The result has no human skeleton for Rigify's human metarig."""


@contextlib.contextmanager
def rolled_back(context):
    """Remove every object, armature, mesh, action, text and collection created inside the
    block if it raises, and restore the active object and mode."""
    before = {kind: set(getattr(bpy.data, kind)) for kind in _DATA_KINDS}
    active = context.view_layer.objects.active
    try:
        yield
    except BaseException:
        if context.object is not None and context.object.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        for kind in _DATA_KINDS:  # objects first, then the data they used
            collection = getattr(bpy.data, kind)
            for item in set(collection) - before[kind]:
                collection.remove(item)
        if active is not None and active.name in context.view_layer.objects:
            context.view_layer.objects.active = active
        raise


def enable_rigify():
    """Rigify's human metarig module, enabling the add-on (shipped with Blender) if needed."""
    import addon_utils
    import sys
    loaded = sys.modules.get("rigify")
    if loaded is not None and not hasattr(loaded, "__addon_enabled__"):
        raise ReebRigError(f"Rigify: another module named 'rigify' is loaded "
                           f"({getattr(loaded, '__file__', '?')}), not Blender's add-on")
    # Rigify prints its development checks and timings; they are not ReebRig's report
    with contextlib.redirect_stdout(io.StringIO()):
        if not addon_utils.check("rigify")[1]:
            bpy.ops.preferences.addon_enable(module="rigify")
        return import_module("rigify.metarigs.human")


def _activate(context, obj) -> None:
    for other in context.view_layer.objects.selected:
        other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj


def source_bones(arm, result) -> tuple[dict, dict]:
    """World rest positions of the result's joints on ``arm`` and each joint's bone name."""
    pose = solve_pose(result)
    bone_names = list(arm["reebrig_bone_names"])
    world = np.array(arm.matrix_world)
    rest, bone_of = {}, {}
    for b, name in enumerate(bone_names):
        bone = arm.data.bones[name]
        head = world[:3, :3] @ np.array(bone.head_local) + world[:3, 3]
        tail = world[:3, :3] @ np.array(bone.tail_local) + world[:3, 3]
        j = int(pose.head_joint[b])
        rest[result.joint_names[j]] = head
        bone_of[result.joint_names[j]] = name
        t = int(pose.tail_joint[b])
        if t >= 0:
            rest.setdefault(result.joint_names[t], tail)
    return rest, bone_of


def human_layout(arm, result):
    """The metarig layout of ``arm``'s result, or ``(None, reason)`` for a non-human result."""
    rest, _ = source_bones(arm, result)
    if len(rest) != result.n_joints:
        return None, "the armature does not hold every joint of its result"
    positions = np.array([rest[n] for n in result.joint_names])
    up = np.array(arm.matrix_world)[:3, 2]
    return metarig_layout(result.joint_names, result.parents, positions,
                          up=up / np.linalg.norm(up))


def _body_axes(layout) -> np.ndarray:
    """Columns left, back, up of the fitted body (the metarig's +X, +Y, +Z)."""
    up = np.array([0.0, 0.0, 1.0])
    left = layout["thigh.L"].head - layout["thigh.R"].head
    left = left - np.dot(left, up) * up
    left = left / np.linalg.norm(left) if np.linalg.norm(left) > 1e-9 else np.array([1.0, 0, 0])
    back = np.cross(up, left)
    return np.stack([left, back, up], axis=1)


def _frame(direction, ref, fallback) -> np.ndarray:
    """Rotation with Y along ``direction`` and Z towards ``ref`` (``fallback`` if parallel)."""
    y = direction / np.linalg.norm(direction)
    if abs(np.dot(y, ref)) > 0.99:
        ref = fallback
    x = np.cross(y, ref)
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _similarity(orig_head, orig_tail, new_head, new_tail, body):
    """Map taking the metarig bone (orig) onto its fitted place, and its rotation."""
    d0, d1 = orig_tail - orig_head, new_tail - new_head
    vertical = abs(d0[2]) / np.linalg.norm(d0) > 0.7
    # vertical bones are framed by the forward axis, the others by the up axis
    ref0, alt0 = (np.array([0, -1.0, 0]), np.array([0, 0, 1.0]))[::1 if vertical else -1]
    ref1, alt1 = (-body[:, 1], body[:, 2])[::1 if vertical else -1]
    rot = _frame(d1, ref1, alt1) @ _frame(d0, ref0, alt0).T
    scale = np.linalg.norm(d1) / np.linalg.norm(d0)
    return (lambda p: new_head + scale * rot @ (np.asarray(p) - orig_head)), rot


def _bend_straight_limbs(ebones, orig, maps) -> None:
    """Bend each limb that is straight in the rest pose a little (:data:`STRAIGHT_NUDGE`)."""
    for upper, lower in (("thigh", "shin"), ("upper_arm", "forearm")):
        for side in (".L", ".R"):
            a, b = ebones.get(upper + side), ebones.get(lower + side)
            if a is None or b is None or b.parent != a:
                continue
            ya, yb = np.array(a.vector), np.array(b.vector)
            if np.linalg.norm(np.cross(ya, yb)) >= 1e-2 * np.linalg.norm(ya) * np.linalg.norm(yb):
                continue
            # the metarig's own knee (elbow) offset from its hip-ankle line, carried over
            h0, m0, t0 = orig[a.name][0], orig[a.name][1], orig[b.name][1]
            line = (t0 - h0) / np.linalg.norm(t0 - h0)
            offset = maps[a.name][1] @ ((m0 - h0) - np.dot(m0 - h0, line) * line)
            line = (np.array(b.tail) - np.array(a.head)) / np.linalg.norm(ya + yb)
            offset -= np.dot(offset, line) * line
            if np.linalg.norm(offset) < 1e-12:
                continue
            middle = np.array(a.tail) + STRAIGHT_NUDGE * np.linalg.norm(ya) * (
                offset / np.linalg.norm(offset))
            a.tail = b.head = middle


def _roll_to_bend(ebones, orig) -> None:
    """Roll each limb's two long bones so that their X axis is the limb's rest bend axis.

    Rigify bends a limb's IK chain about the bones' X axis; with the axis on the fitted bend
    the IK reproduces the captured bend plane. The metarig's own rolls give the sign (its
    knees and elbows are slightly bent); the rest limbs are bent (:func:`_bend_straight_limbs`).
    """
    for upper, lower in (("thigh", "shin"), ("upper_arm", "forearm")):
        for side in (".L", ".R"):
            a, b = ebones.get(upper + side), ebones.get(lower + side)
            if a is None or b is None:
                continue
            ya, yb = np.array(a.vector), np.array(b.vector)
            bend = np.cross(ya, yb)
            if np.linalg.norm(bend) < 1e-5 * np.linalg.norm(ya) * np.linalg.norm(yb):
                continue
            h0, t0, z0 = orig[a.name]
            y0 = (t0 - h0) / np.linalg.norm(t0 - h0)
            bend0 = np.cross(t0 - h0, orig[b.name][1] - orig[b.name][0])
            sign = 1.0 if np.dot(np.cross(y0, z0), bend0) >= 0 else -1.0
            x = sign * bend / np.linalg.norm(bend)
            for eb in (a, b):
                eb.align_roll(np.cross(x, np.array(eb.vector)))


def write_metarig(context, layout, name: str, collection):
    """Rigify's human metarig (without the face) with its bones at ``layout``."""
    human = enable_rigify()
    data = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    _activate(context, obj)
    human.create(obj)
    body = _body_axes(layout)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        ebones = data.edit_bones
        face = ebones.get("face")
        if face is not None:
            for eb in [face, *face.children_recursive]:
                ebones.remove(eb)
        connected = {eb.name: eb.use_connect for eb in ebones}
        orig = {eb.name: (np.array(eb.head), np.array(eb.tail), np.array(eb.z_axis))
                for eb in ebones}
        for eb in ebones:
            eb.use_connect = False
        maps = {}

        def place(eb):
            h0, t0, z0 = orig[eb.name]
            if eb.name in layout:
                spot = layout[eb.name]
                maps[eb.name] = _similarity(h0, t0, spot.head, spot.tail, body)
                head, tail = spot.head, spot.tail
            else:
                fit = maps[eb.parent.name]
                maps[eb.name] = fit
                head, tail = fit[0](h0), fit[0](t0)
            eb.head, eb.tail = head, tail
            eb.align_roll(maps[eb.name][1] @ z0)
            for child in eb.children:
                place(child)

        for eb in [eb for eb in ebones if eb.parent is None]:
            place(eb)
        _bend_straight_limbs(ebones, orig, maps)
        _roll_to_bend(ebones, orig)
        for eb in ebones:
            if connected[eb.name] and eb.parent is not None and np.allclose(
                    eb.head, eb.parent.tail, atol=1e-6):
                eb.use_connect = True
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def generate_rig(context, metarig):
    """Generate the Rigify rig of ``metarig``; its generated armature object."""
    _activate(context, metarig)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            bpy.ops.pose.rigify_generate()
    except RuntimeError as exc:
        raise ReebRigError(f"{metarig.name}: Rigify could not generate the rig "
                           f"({str(exc).splitlines()[0]})") from None
    rig = metarig.data.rigify_target_rig
    if rig is None:
        raise ReebRigError(f"{metarig.name}: Rigify generated no rig")
    return rig


def control_sources(rig, layout, bone_of) -> dict:
    """Control name -> name of the source armature's bone it follows."""
    out = {}
    for control, meta in TORSO_CONTROLS.items():
        out[control] = bone_of[layout[meta].source]
    for side in (".L", ".R"):
        for control, meta in LIMB_CONTROLS.items():
            out[control + side] = bone_of[layout[meta + side].source]
    missing = [c for c in out if c not in rig.pose.bones]
    if missing:
        raise ReebRigError(f"{rig.name}: the generated rig lacks the controls "
                           f"{', '.join(missing[:4])} (another Rigify version?)")
    return out


def _bend_frames(a, b, c, rest_axis=None, upper=True) -> np.ndarray:
    """Rotations (F, 3, 3) with Y along ``a -> b`` (``b -> c`` if not ``upper``) and Z along
    the bend axis of ``a, b, c``.

    A straight limb keeps the previous frame's bend axis (the first frame: ``rest_axis``).
    """
    out = np.empty((len(a), 3, 3))
    previous = None if rest_axis is None else np.asarray(rest_axis, dtype=float)
    for f in range(len(a)):
        up_link, low_link = b[f] - a[f], c[f] - b[f]
        y = (up_link if upper else low_link) / np.linalg.norm(up_link if upper else low_link)
        n = np.cross(up_link, low_link)
        # a bend under ~0.5 degree does not show its plane
        if np.linalg.norm(n) < 1e-2 * np.linalg.norm(up_link) * np.linalg.norm(low_link):
            if previous is None:
                raise ReebRigError("limb is straight on its first frame: no bend plane")
            n = previous
        n = n - np.dot(n, y) * y
        n /= np.linalg.norm(n)
        previous = n
        out[f] = np.stack([np.cross(y, n), y, n], axis=1)
    return out


def swing_matrices(rig, result, world, rest, swings) -> dict:
    """World matrices (F, 4, 4) of the swing controls on every frame.

    Each control turns with its limb's bend plane about the limb's root joint, so the IK chain
    bends in the captured plane (Rigify bends it in the rest plane of the control).
    """
    index = {n: j for j, n in enumerate(result.joint_names)}
    positions = np.asarray(result.positions) @ world[:3, :3].T + world[:3, 3]
    rig_world = np.array(rig.matrix_world)
    out = {}
    for control, (ja, jb, jc, upper) in swings.items():
        a, b, c = (positions[:, index[j]] for j in (ja, jb, jc))
        org = rig.data.bones.get("ORG-" + ja)
        axis = None if org is None else rig_world[:3, :3] @ np.array(org.matrix_local)[:3, 0]
        rest_frame = _bend_frames(rest[ja][None], rest[jb][None], rest[jc][None], axis,
                                  upper)[0]
        frames = _bend_frames(a, b, c, rest_frame[:, 2], upper)
        rot = frames @ rest_frame.T
        pivot, rest_pivot = (a, rest[ja]) if upper else (b, rest[jb])
        move = np.tile(np.eye(4), (len(a), 1, 1))
        move[:, :3, :3] = rot
        move[:, :3, 3] = pivot - rot @ rest_pivot
        out[control] = move @ (rig_world @ np.array(rig.data.bones[control].matrix_local))
    return out


def _key_bone(channelbag, bone: str, frames, basis) -> None:
    """Location and quaternion keys of a pose bone from its (F, 4, 4) basis matrices."""
    from mathutils import Matrix
    quats, previous = [], None
    for m in basis:
        q = Matrix(m.tolist()).to_quaternion()
        if previous is not None:
            q.make_compatible(previous)
        quats.append(q)
        previous = q
    quats = np.array([tuple(q) for q in quats])
    path = f'pose.bones["{bpy.utils.escape_identifier(bone)}"]'
    for i in range(3):
        _fcurve(channelbag, path + ".location", i, bone, frames, basis[:, i, 3])
    for i in range(4):
        _fcurve(channelbag, path + ".rotation_quaternion", i, bone, frames, quats[:, i])


def bake_motion(context, rig, source, result, sources: dict, swings: dict) -> None:
    """Key ``rig``'s controls on every frame of ``result``.

    ``sources`` maps controls to the source bone each follows rigidly; ``swings`` maps the
    swing controls to their limb's three joints (:func:`swing_matrices`).
    """
    rest, _ = source_bones(source, result)
    world = np.array(source.matrix_world)
    swing = swing_matrices(rig, result, world, rest, swings)
    helper = source.copy()
    helper.data = source.data.copy()
    helper.name = helper.data.name = f"{source.name}.rigify_bake"
    action = None
    next(iter(source.users_collection), context.scene.collection).objects.link(helper)
    try:
        _activate(context, helper)
        to_helper = np.linalg.inv(np.array(helper.matrix_world)) @ np.array(rig.matrix_world)
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            ebones = helper.data.edit_bones
            for control in [*sources, *swings]:
                bone = rig.data.bones[control]
                eb = ebones.new(HELPER_PREFIX + control)
                eb.head, eb.tail = (0.0, 0.0, 0.0), (0.0, bone.length, 0.0)
                eb.matrix = (to_helper @ np.array(bone.matrix_local)).T.tolist()
                eb.length = bone.length
                eb.parent = ebones[sources[control]] if control in sources else None
                eb.use_deform = False
        finally:
            bpy.ops.object.mode_set(mode="OBJECT")
        # the swing helpers are keyed in a copy of the source's action
        action = source.animation_data.action.copy()
        adt = helper.animation_data
        adt.action = action
        adt.action_slot = action.slots[0]
        channelbag = anim_utils.action_ensure_channelbag_for_slot(action, action.slots[0])
        frames = np.asarray(result.frames, dtype=np.float64)
        helper_world_inv = np.linalg.inv(np.array(helper.matrix_world))
        for control, matrices in swing.items():
            name = HELPER_PREFIX + control
            helper.pose.bones[name].rotation_mode = "QUATERNION"
            rest_inv = np.linalg.inv(np.array(helper.data.bones[name].matrix_local))
            _key_bone(channelbag, name, frames, rest_inv @ helper_world_inv @ matrices)
        for pb in rig.pose.bones:
            pb.select = pb.name in sources or pb.name in swings
        for control in [*sources, *swings]:
            c = rig.pose.bones[control].constraints.new("COPY_TRANSFORMS")
            c.name = CONSTRAINT_NAME
            c.target = helper
            c.subtarget = HELPER_PREFIX + control
        options = anim_utils.BakeOptions(
            only_selected=True, do_pose=True, do_object=False, do_visual_keying=True,
            do_constraint_clear=False, do_parents_clear=False, do_clean=False,
            do_location=True, do_rotation=True, do_scale=False, do_bbone=False,
            do_custom_props=False)
        baked = anim_utils.bake_action(rig, action=None, frames=[int(f) for f in result.frames],
                                       bake_options=options)
        baked.name = f"{rig.name}Action"
    finally:
        for control in [*sources, *swings]:
            pb = rig.pose.bones.get(control)
            c = pb.constraints.get(CONSTRAINT_NAME) if pb is not None else None
            if c is not None:
                pb.constraints.remove(c)
        data = helper.data
        bpy.data.objects.remove(helper)
        bpy.data.armatures.remove(data)
        if action is not None:
            bpy.data.actions.remove(action)


def build_rigify(context, source, result, name: str | None = None):
    """Metarig, generated rig and baked motion for the ReebRig armature ``source``.

    Parameters
    ----------
    context : bpy.types.Context
    source : bpy.types.Object
        The armature of :func:`operators.armature.build_armature` (keyed on every frame).
    result : core.formats.result.KinematicResult
        Its result.
    name : str, optional
        Base name of the metarig and rig (default: the source's name).

    Returns
    -------
    (metarig, rig) : tuple of bpy.types.Object

    Raises
    ------
    NotHuman
        The result has no human skeleton (nothing is created).
    ReebRigError
        Rigify failed; everything created is removed again.
    """
    layout, reason = human_layout(source, result)
    if layout is None:
        raise NotHuman(f"{source.name}: {reason}")
    name = name or source.name
    collection = next(iter(source.users_collection), context.scene.collection)
    if context.object is not None and context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    with rolled_back(context):
        metarig = write_metarig(context, layout, f"{name}.metarig", collection)
        rig = generate_rig(context, metarig)
        rig.name = f"{name}.rig"
        _, bone_of = source_bones(source, result)
        bone_of = {j: b for j, b in bone_of.items() if b != ROOT_BONE}
        swings = {control + side: (*(j + side for j in spec[:3]), spec[3])
                  for control, spec in SWING_CONTROLS.items() for side in (".L", ".R")}
        bake_motion(context, rig, source, result, control_sources(rig, layout, bone_of),
                    swings)
        metarig.hide_set(True)
        rig["reebrig_source"] = source.name
        _activate(context, rig)
    return metarig, rig

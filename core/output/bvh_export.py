"""Bone rotations of the fixed-length skeleton and the standard Y-up BVH writer (paper sec. 2.5).

The paper's last step describes the motion of the integrated kinematic structure on every frame
as joint positions (sec. 2.5). Animation tools want rotations: this module turns a
:class:`~core.formats.result.KinematicResult` into one rotation per bone and frame, shared by the Blender
armature writer (``operators/armature.py``) and the BVH writer here, so the JSON, the armature
and the BVH agree.

Bones follow the result contract: joint ``j`` with children starts bone ``j``, which ends at its
first child; a leaf joint that is not its parent's first child gets a short bone of its own, so
every joint is a bone's head or tail. A bone's world rotation on a frame (rest -> frame) is

- for a joint with two or more non-collinear children (the pelvis, the chest): the rigid motion of
  the child offsets, Kabsch's least-squares rotation [Kabsch 1976] (``scipy``-free SVD, batched
  over frames), then the smallest turn that puts the bone exactly on its first child;
- for a one-child bone with ``extras["twist"]`` (a unit vector perpendicular to the bone from the
  body's geometry): the frame spanned by the bone direction and that vector;
- otherwise, minimal twist: the parent's rotation followed by the shortest arc from the carried
  rest direction to the frame's direction (no roll is invented where none is observed).

Local rotations follow Blender's pose convention (``R_basis = M_b^T D_p^T D_b M_b`` with rest
matrix ``M`` and world rotation ``D``); quaternions keep sign continuity over frames, so
interpolated keys never flip.

The BVH is written in the standard Y-up frame (``X = x, Y = z, Z = -y`` of Blender's Z-up),
``Zrotation Xrotation Yrotation`` channels, the root with positions, frame time ``1/fps``:
Blender's BVH importer with its default axes (forward -Z, up Y) puts every joint back.

Naming presets (Blender/Rigify default, Mixamo, Unreal) rename bones at export.

Every written BVH is read back first (:func:`check_bvh_text`: the file's own forward kinematics,
as a plain BVH reader or Blender's importer computes it) and compared with the result joint by
joint on every frame; a file that would move differently by more than :data:`EXPORT_TOLERANCE`
of the body height is not written (:class:`~core.errors.StructureError`, one line naming the
joint and frame). A BVH joint has one rotation for all its children and fixed offsets, so only a
rigid result (each joint moves its children's offsets rigidly, bones keep their lengths) passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, StructureError
from ..formats.result import write_text_atomic

#: Largest distance, in body heights H, between a joint read back from a written file and the
#: result's joint (issue 13: exports give back the result's joints within 0.5% H).
EXPORT_TOLERANCE = 0.005

# ---------------------------------------------------------------------------------------------
# Naming presets
# ---------------------------------------------------------------------------------------------

_MIXAMO = {
    "root": "Root", "hips": "Hips", "spine": "Spine", "spine.001": "Spine1", "chest": "Spine2",
    "neck": "Neck", "head": "Head", "head_end": "HeadTop_End",
    "thigh.L": "LeftUpLeg", "shin.L": "LeftLeg", "foot.L": "LeftFoot", "toe.L": "LeftToeBase",
    "toe.L_end": "LeftToe_End",
    "thigh.R": "RightUpLeg", "shin.R": "RightLeg", "foot.R": "RightFoot", "toe.R": "RightToeBase",
    "toe.R_end": "RightToe_End",
    "shoulder.L": "LeftShoulder", "upper_arm.L": "LeftArm", "forearm.L": "LeftForeArm",
    "hand.L": "LeftHand", "hand.L_end": "LeftHandIndex4",
    "shoulder.R": "RightShoulder", "upper_arm.R": "RightArm", "forearm.R": "RightForeArm",
    "hand.R": "RightHand", "hand.R_end": "RightHandIndex4",
}
_UNREAL = {
    "root": "root", "hips": "pelvis", "spine": "spine_01", "spine.001": "spine_02",
    "chest": "spine_03", "neck": "neck_01", "head": "head", "head_end": "head_end",
    "thigh.L": "thigh_l", "shin.L": "calf_l", "foot.L": "foot_l", "toe.L": "ball_l",
    "toe.L_end": "ball_l_end",
    "thigh.R": "thigh_r", "shin.R": "calf_r", "foot.R": "foot_r", "toe.R": "ball_r",
    "toe.R_end": "ball_r_end",
    "shoulder.L": "clavicle_l", "upper_arm.L": "upperarm_l", "forearm.L": "lowerarm_l",
    "hand.L": "hand_l", "hand.L_end": "hand_l_end",
    "shoulder.R": "clavicle_r", "upper_arm.R": "upperarm_r", "forearm.R": "lowerarm_r",
    "hand.R": "hand_r", "hand.R_end": "hand_r_end",
}
NAMING_PRESETS = {"blender": {}, "mixamo": _MIXAMO, "unreal": _UNREAL}
"""Bone renaming per preset; names not listed are kept (``blender`` is the core's own naming)."""


def preset_names(names, preset: str = "blender", prefix: str | None = None) -> list:
    """Rename bones/joints for an export preset, keeping names unique.

    Parameters
    ----------
    names : sequence of str
        The core's joint or bone names (Rigify style: ``thigh.L``, ``hand.R_end``).
    preset : {"blender", "mixamo", "unreal"}
        Target naming; ``mixamo`` also prefixes ``mixamorig:`` unless ``prefix`` says otherwise.
    prefix : str, optional
        Prepended to every name.

    Returns
    -------
    list of str
    """
    key = str(preset).lower()
    if key not in NAMING_PRESETS:
        raise InputError(f"naming preset: unknown {preset!r} (use one of "
                         f"{', '.join(NAMING_PRESETS)})")
    table = NAMING_PRESETS[key]
    if prefix is None:
        prefix = "mixamorig:" if key == "mixamo" else ""
    out, seen = [], set()
    for name in names:
        new = prefix + table.get(name, name)
        while new in seen:
            new += "_"
        seen.add(new)
        out.append(new)
    return out


# ---------------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------------

def _normalize(v: np.ndarray, fallback=(0.0, 0.0, 1.0)) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = np.where(n > 1e-12, v / np.maximum(n, 1e-12), np.asarray(fallback, dtype=float))
    return out


def shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) turning unit vectors ``a`` onto ``b`` by the smallest angle."""
    a = _normalize(np.asarray(a, dtype=float))
    b = _normalize(np.asarray(b, dtype=float))
    a, b = np.broadcast_arrays(a, b)
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    k = np.zeros(a.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2] = -v[..., 2], v[..., 1]
    k[..., 1, 0], k[..., 1, 2] = v[..., 2], -v[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -v[..., 1], v[..., 0]
    eye = np.broadcast_to(np.eye(3), k.shape)
    opposite = c < -1.0 + 1e-9
    scale = 1.0 / np.where(opposite, 1.0, 1.0 + c)
    rot = eye + k + (k @ k) * scale[..., None, None]
    if np.any(opposite):
        # Half turn about any axis perpendicular to a.
        aa = a[opposite]
        axis = np.cross(aa, np.where(np.abs(aa[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        axis = _normalize(axis)
        rot[opposite] = 2.0 * axis[:, :, None] * axis[:, None, :] - np.eye(3)
    return rot


def frame_from(y: np.ndarray, z_hint: np.ndarray, fallback_hint=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Orthonormal frames (..., 3, 3), columns (x, y, z), y along ``y``, z toward ``z_hint``."""
    y = _normalize(y, (0.0, 1.0, 0.0))
    z_hint = np.broadcast_to(np.asarray(z_hint, dtype=float), y.shape)
    z = z_hint - np.sum(z_hint * y, axis=-1, keepdims=True) * y
    bad = np.linalg.norm(z, axis=-1) < 1e-6
    if np.any(bad):
        alt = np.broadcast_to(np.asarray(fallback_hint, dtype=float), y.shape)[bad]
        alt_z = alt - np.sum(alt * y[bad], axis=-1, keepdims=True) * y[bad]
        still = np.linalg.norm(alt_z, axis=-1) < 1e-6
        alt_z[still] = np.cross(y[bad][still], [1.0, 0.0, 0.0])
        z = z.copy()
        z[bad] = alt_z
    z = _normalize(z)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def rest_roll_hint(direction: np.ndarray) -> np.ndarray:
    """The consistent roll reference of a bone: its Z axis toward the body's front (-Y), or up
    (+Z) for bones that point forward or back."""
    d = _normalize(np.asarray(direction, dtype=float), (0.0, 1.0, 0.0))
    hint = np.tile([0.0, -1.0, 0.0], d.shape[:-1] + (1,))
    along_y = np.abs(d[..., 1]) > 0.9
    hint[along_y] = [0.0, 0.0, 1.0]
    return hint


def kabsch(rest: np.ndarray, current: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Least-squares rotations (F, 3, 3) with ``R @ rest[k] ~ current[f, k]`` (Kabsch 1976)."""
    h = np.einsum("k,ki,fkj->fij", weights, rest, current)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    d[d == 0] = 1.0
    fix = np.ones(h.shape[:1] + (3,))
    fix[:, 2] = d
    return np.swapaxes(vt, 1, 2) @ (fix[:, :, None] * np.swapaxes(u, 1, 2))


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (w, x, y, z) of rotation matrices (..., 3, 3)."""
    m = np.asarray(m, dtype=float)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack([
        np.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                  m[..., 1, 0] - m[..., 0, 1]], -1),
        np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                  m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                  1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                  m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], axis=-2)
    diag = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 (frames) so consecutive quaternions have a positive dot product."""
    q = np.array(q, dtype=float, copy=True)
    for f in range(1, q.shape[0]):
        flip = np.sum(q[f] * q[f - 1], axis=-1) < 0
        q[f][flip] *= -1.0
    return q


@dataclass
class SkeletonPose:
    """Bones of a result's skeleton with their rest frames and per-frame world rotations.

    Attributes
    ----------
    bone_names : list of str
    head_joint, tail_joint : (B,) int
        Joints at each bone's head and tail; ``tail_joint`` is -1 for the short bone of a leaf
        joint that is not its parent's first child.
    parent : (B,) int
        Parent bone, -1 for the top bone (the skeleton's root joint).
    connected : (B,) bool
        The bone's head is its parent's tail.
    rest_head, rest_tail : (B, 3)
    rest_matrix : (B, 3, 3)
        Columns (x, y, z) of each bone at rest; y along the bone, z its roll reference.
    rotation : (F, B, 3, 3)
        World rotation of each bone from rest to each frame (``D`` above).
    head : (F, B, 3)
        Each bone's head on each frame (the result's joint positions).
    rest_index : int
        Frame index of the rest pose.
    """

    bone_names: list
    head_joint: np.ndarray
    tail_joint: np.ndarray
    parent: np.ndarray
    connected: np.ndarray
    rest_head: np.ndarray
    rest_tail: np.ndarray
    rest_matrix: np.ndarray
    rotation: np.ndarray
    head: np.ndarray
    rest_index: int

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    def local_rotations(self, rest_matrix: np.ndarray | None = None) -> np.ndarray:
        """Blender pose-bone rotations (F, B, 3, 3) relative to the parent, in bone space.

        ``rest_matrix`` may be the armature's actual ``bone.matrix_local`` rotations, so
        Blender's roll round-off does not leak into the pose.
        """
        m = self.rest_matrix if rest_matrix is None else np.asarray(rest_matrix, dtype=float)
        d = self.rotation
        parent_d = np.where((self.parent >= 0)[None, :, None, None],
                            d[:, np.maximum(self.parent, 0)], np.eye(3))
        mt = np.swapaxes(m, -1, -2)
        return mt[None] @ np.swapaxes(parent_d, -1, -2) @ d @ m[None]

    def local_quaternions(self, rest_matrix: np.ndarray | None = None) -> np.ndarray:
        """(F, B, 4) quaternions (w, x, y, z) of :meth:`local_rotations`, sign-continuous."""
        return continuous_quaternions(matrix_to_quaternion(self.local_rotations(rest_matrix)))

    def local_locations(self, rest_matrix: np.ndarray | None = None) -> np.ndarray:
        """(F, B, 3) pose locations that put each bone's head on its joint exactly.

        Zero for connected bones of a fixed-length skeleton; the top bone's is relative to a
        parent that carries the root translation ``head[:, top] - rest_head[top]``.
        """
        m = self.rest_matrix if rest_matrix is None else np.asarray(rest_matrix, dtype=float)
        n_frames = self.head.shape[0]
        loc = np.zeros((n_frames, self.n_bones, 3))
        for b in range(self.n_bones):
            p = self.parent[b]
            if p < 0:
                continue
            target = self.head[:, b] - self.head[:, p]
            rest_offset = self.rest_head[b] - self.rest_head[p]
            in_parent = np.einsum("fji,fj->fi", self.rotation[:, p], target) - rest_offset
            loc[:, b] = in_parent @ m[b]
        return loc

    def tails(self) -> np.ndarray:
        """(F, B, 3) posed tails: head plus the rotated rest bone vector."""
        vec = self.rest_tail - self.rest_head
        return self.head + np.einsum("fbij,bj->fbi", self.rotation, vec)


def solve_pose(result, rest_frame: int | None = None) -> SkeletonPose:
    """Bones and per-frame world rotations of a result's skeleton (see the module docstring).

    Parameters
    ----------
    result : KinematicResult
    rest_frame : int, optional
        Frame number of the rest pose; default ``extras["rest_frame"]`` or the first frame.

    Returns
    -------
    SkeletonPose
    """
    pos = np.asarray(result.positions, dtype=float)
    n_frames, n_joints, _ = pos.shape
    parents = list(result.parents)
    names = list(result.joint_names)
    if rest_frame is None:
        rest_frame = result.extras.get("rest_frame", result.frames[0])
    try:
        rest_index = result.frames.index(int(rest_frame))
    except ValueError:
        raise InputError(f"rest frame: {rest_frame} is not one of the result's frames") from None
    rest = pos[rest_index]
    children = [[c for c in range(n_joints) if parents[c] == j] for j in range(n_joints)]
    extent = float(np.ptp(rest, axis=0).max()) if n_joints > 1 else 1.0
    extent = extent if extent > 1e-9 else 1.0
    twist = result.extras.get("twist")
    if twist is not None:
        twist = np.asarray(twist, dtype=float)
        if twist.shape != pos.shape:
            twist = None

    # Bones: one per joint with children, plus a short bone per leaf joint that no bone ends at.
    bone_of_joint = {}
    bone_names, head_joint, tail_joint, parent = [], [], [], []
    for j in range(n_joints):
        is_first_child = parents[j] >= 0 and children[parents[j]][0] == j
        if not children[j] and is_first_child:
            continue
        if not children[j] and parents[j] < 0:
            continue
        bone_of_joint[j] = len(bone_names)
        bone_names.append(names[j])
        head_joint.append(j)
        tail_joint.append(children[j][0] if children[j] else -1)
        # The parent bone is the bone of the nearest ancestor joint that has one.
        a = parents[j]
        while a >= 0 and a not in bone_of_joint:
            a = parents[a]
        parent.append(bone_of_joint[a] if a >= 0 else -1)
    if not bone_names:
        raise InputError("result: the skeleton has no bones (one joint only)")
    head_joint = np.array(head_joint)
    tail_joint = np.array(tail_joint)
    parent = np.array(parent)
    n_bones = len(bone_names)

    rest_head = rest[head_joint]
    rest_tail = np.empty((n_bones, 3))
    min_len = 1e-3 * extent
    for b in range(n_bones):
        j, t = head_joint[b], tail_joint[b]
        if t >= 0 and np.linalg.norm(rest[t] - rest[j]) > min_len:
            rest_tail[b] = rest[t]
        else:
            p = parents[j]
            d = rest[j] - rest[p] if p >= 0 else np.array([0.0, 0.0, 1.0])
            rest_tail[b] = rest[j] + _normalize(d) * max(0.05 * extent, 3 * min_len)
    connected = np.array([parent[b] >= 0 and tail_joint[parent[b]] == head_joint[b]
                          for b in range(n_bones)])

    rest_dir = _normalize(rest_tail - rest_head)
    if twist is not None:
        hint = twist[rest_index, head_joint]
        hint = np.where(np.linalg.norm(hint, axis=-1, keepdims=True) > 1e-6, hint,
                        rest_roll_hint(rest_dir))
    else:
        hint = rest_roll_hint(rest_dir)
    rest_matrix = frame_from(rest_dir, hint, fallback_hint=(0.0, 0.0, 1.0))

    rotation = np.zeros((n_frames, n_bones, 3, 3))
    for b in range(n_bones):
        j, t = head_joint[b], tail_joint[b]
        p = parent[b]
        parent_rot = rotation[:, p] if p >= 0 else np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        if t < 0:
            rotation[:, b] = parent_rot
            continue
        kids = children[j]
        cur_dir = _normalize(pos[:, t] - pos[:, j], rest_dir[b])
        offsets_rest = rest[kids] - rest[j]
        spread = np.linalg.svd(offsets_rest / extent, compute_uv=False) if len(kids) >= 2 else [0]
        if len(kids) >= 2 and len(spread) >= 2 and spread[1] > 1e-3:
            weights = np.ones(len(kids))
            weights[0] = 4.0
            rot = kabsch(offsets_rest, pos[:, kids] - pos[:, j][:, None], weights)
            carried = rot @ rest_dir[b]
            rot = shortest_arc(carried, cur_dir) @ rot
        elif twist is not None and np.all(np.linalg.norm(twist[:, j], axis=-1) > 1e-6):
            cur_frame = frame_from(cur_dir, twist[:, j])
            rest_frame_b = frame_from(rest_dir[b], twist[rest_index, j])
            rot = cur_frame @ rest_frame_b.T
        else:
            carried = parent_rot @ rest_dir[b]
            rot = shortest_arc(carried, cur_dir) @ parent_rot
        rotation[:, b] = rot
    return SkeletonPose(bone_names=bone_names, head_joint=head_joint, tail_joint=tail_joint,
                        parent=parent, connected=connected, rest_head=rest_head,
                        rest_tail=rest_tail, rest_matrix=rest_matrix, rotation=rotation,
                        head=pos[:, head_joint], rest_index=rest_index)


# ---------------------------------------------------------------------------------------------
# BVH
# ---------------------------------------------------------------------------------------------

# Blender Z-up (x, y, z) -> BVH Y-up (X, Y, Z) = (x, z, -y): the inverse of the importer's
# default axis conversion (forward -Z, up Y).
_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _euler_zxy(m: np.ndarray) -> np.ndarray:
    """Angles (..., 3) in degrees, order (z, x, y), with ``m = Rz(a) @ Rx(b) @ Ry(c)``."""
    sx = np.clip(m[..., 2, 1], -1.0, 1.0)
    x = np.arcsin(sx)
    z = np.arctan2(-m[..., 0, 1], m[..., 1, 1])
    y = np.arctan2(-m[..., 2, 0], m[..., 2, 2])
    return np.degrees(np.stack([z, x, y], axis=-1))


def bvh_text(result, fps: float = 30.0, scale: float = 1.0, naming: str = "blender",
             rest_frame: int | None = None) -> str:
    """The BVH file of a result's fixed-length skeleton (standard Y-up), as a string.

    Parameters
    ----------
    result : KinematicResult
    fps : float
        Frames per second; the file's frame time is ``1 / fps``.
    scale : float
        Multiplies every length (e.g. 100 for centimetres).
    naming : {"blender", "mixamo", "unreal"}
        Joint naming preset.
    rest_frame : int, optional
        Frame whose pose gives the offsets (default: the result's rest frame).

    Returns
    -------
    str
    """
    if not fps > 0:
        raise InputError(f"--fps: must be positive, got {fps}")
    pose = solve_pose(result, rest_frame)
    n_frames = pose.head.shape[0]
    bones = pose.bone_names
    names = preset_names(bones, naming)
    kids = [[c for c in range(pose.n_bones) if pose.parent[c] == b] for b in range(pose.n_bones)]
    to_y = _TO_Y_UP
    # World rotations in Y-up, then local to the parent's.
    world = to_y[None, None] @ pose.rotation @ to_y.T[None, None]
    parent_world = np.where((pose.parent >= 0)[None, :, None, None],
                            world[:, np.maximum(pose.parent, 0)], np.eye(3))
    local = np.swapaxes(parent_world, -1, -2) @ world
    angles = _euler_zxy(local)
    angles = np.degrees(np.unwrap(np.radians(angles), axis=0))
    rest_head = pose.rest_head @ to_y.T * scale
    rest_tail = pose.rest_tail @ to_y.T * scale
    top = int(np.flatnonzero(pose.parent < 0)[0])
    root_pos = pose.head[:, top] @ to_y.T * scale

    lines = ["HIERARCHY"]

    def write(b: int, depth: int) -> None:
        pad = "\t" * depth
        if pose.parent[b] < 0:
            lines.append(f"{pad}ROOT {names[b]}")
            offset = rest_head[b]
            channels = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
        else:
            lines.append(f"{pad}JOINT {names[b]}")
            offset = rest_head[b] - rest_head[pose.parent[b]]
            channels = "CHANNELS 3 Zrotation Xrotation Yrotation"
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}")
        lines.append(f"{pad}\t{channels}")
        for c in kids[b]:
            write(c, depth + 1)
        if not any(pose.connected[c] for c in kids[b]):
            tip = rest_tail[b] - rest_head[b]
            lines.append(f"{pad}\tEnd Site")
            lines.append(f"{pad}\t{{")
            lines.append(f"{pad}\t\tOFFSET {tip[0]:.6f} {tip[1]:.6f} {tip[2]:.6f}")
            lines.append(f"{pad}\t}}")
        lines.append(f"{pad}}}")

    order = []

    def visit(b: int) -> None:
        order.append(b)
        for c in kids[b]:
            visit(c)

    write(top, 0)
    visit(top)
    lines.append("MOTION")
    lines.append(f"Frames: {n_frames}")
    lines.append(f"Frame Time: {1.0 / fps:.8f}")
    columns = []
    for b in order:
        if b == top:
            columns.append(root_pos)
        columns.append(angles[:, b])
    # rounded as written, without negative zeros: a channel at rest (about 0) reads "0.000000"
    # whichever side of zero round-off left it, so one result gives one file
    data = np.round(np.concatenate(columns, axis=1), 6) + 0.0
    lines.extend(" ".join(f"{v:.6f}" for v in row) for row in data)
    return "\n".join(lines) + "\n"


def body_height(result, rest_index: int | None = None) -> float:
    """The normaliser H of export checks: the rest pose's vertical extent (Z up), else its
    largest extent (the same height ``operators/armature.py`` gives the root bone)."""
    pos = np.asarray(result.positions, dtype=float)
    if rest_index is None:
        rest_index = result.frames.index(int(result.extras.get("rest_frame", result.frames[0])))
    rest = pos[rest_index]
    return float(np.ptp(rest[:, 2])) or float(np.ptp(rest, axis=0).max()) or 1.0


def joint_readers(pose: SkeletonPose, rest: np.ndarray) -> dict:
    """Where each result joint is read on the written skeleton: ``{joint: (bone, "head"|"tail")}``.

    A joint at a bone's head reads that head; a joint that only ends a bone reads its tail, when
    the bone's rest tail is that joint (not the stand-in tail of a zero-length bone).
    """
    reader = {int(j): (b, "head") for b, j in enumerate(pose.head_joint)}
    for b, t in enumerate(pose.tail_joint):
        t = int(t)
        if t >= 0 and t not in reader and np.allclose(pose.rest_tail[b], rest[t], atol=1e-12):
            reader[t] = (b, "tail")
    return reader


#: Why a BVH cannot follow a result (the message of :func:`check_bvh_text`).
BVH_LIMIT = ("a BVH joint has one rotation for all its children and fixed offsets, so it cannot "
             "follow children that move independently or bones that change length")


def compare_joints(result, got: np.ndarray, readers: dict, what: str,
                   tolerance: float = EXPORT_TOLERANCE, rest_index: int | None = None,
                   reason: str = BVH_LIMIT) -> float:
    """Check read-back joints against the result; returns the largest error in body heights.

    Parameters
    ----------
    result : KinematicResult
    got : (F, J, 3) float array
        Joints read back (NaN where not read).
    readers : dict
        The joints that are read (keys of :func:`joint_readers`).
    what : str
        The file, named in the error.
    tolerance : float
        Largest error allowed, in body heights.
    rest_index : int, optional
        Frame index of the rest pose (the body height's).
    reason : str
        Why the file can differ, for the message.

    Raises
    ------
    StructureError
        ``"<what>: ... would put <joint> x% H away from the result in frame f ...; not written"``.
    """
    height = body_height(result, rest_index)
    joints = sorted(readers)
    err = np.linalg.norm(got[:, joints] - np.asarray(result.positions)[:, joints], axis=2)
    err = np.where(np.isfinite(err), err, np.inf) / height
    worst = float(err.max()) if err.size else 0.0
    if worst > tolerance:
        f, k = np.unravel_index(int(np.argmax(err)), err.shape)
        raise StructureError(
            f"{what}: the file would put joint {result.joint_names[joints[k]]} "
            f"{100 * worst:.2f}% H away from the result in frame {result.frames[f]} (limit "
            f"{100 * tolerance:.1f}% H; {reason}); not written")
    return worst


def bvh_joint_positions(text: str, pose: SkeletonPose, scale: float = 1.0) -> dict:
    """Bone heads and End-Site tails (Z-up, result units) of a BVH written by :func:`bvh_text`.

    Forward kinematics of the file itself (:func:`core.synthetic.bvh.forward_kinematics`, the
    semantics of every BVH reader). Returns ``{(bone, "head"|"tail"): (F, 3)}``.
    """
    from ..synthetic.bvh import forward_kinematics, parse_bvh
    bvh = parse_bvh(text, source="written BVH")
    pos, _ = forward_kinematics(bvh)
    pos = pos @ _TO_Y_UP / scale          # Y-up file -> Z-up (inverse of x_y = T x_z)
    kids = [[c for c in range(pose.n_bones) if pose.parent[c] == b] for b in range(pose.n_bones)]
    order = []

    def visit(b: int) -> None:
        order.append(b)
        for c in kids[b]:
            visit(c)

    visit(int(np.flatnonzero(pose.parent < 0)[0]))
    out, k = {}, 0
    for j in range(len(bvh.names)):
        if bvh.is_end[j]:
            bone = order[list(np.flatnonzero(~bvh.is_end)).index(bvh.parents[j])]
            out[(bone, "tail")] = pos[:, j]
        else:
            out[(order[k], "head")] = pos[:, j]
            k += 1
    return out


def check_bvh_text(text: str, result, scale: float = 1.0, rest_frame: int | None = None,
                   what: str = "BVH", tolerance: float = EXPORT_TOLERANCE) -> float:
    """Read a BVH written by :func:`bvh_text` back and compare it with the result on every frame.

    Returns the largest joint error in body heights; raises :class:`StructureError` (see
    :func:`compare_joints`) above ``tolerance``.
    """
    pose = solve_pose(result, rest_frame)
    rest = np.asarray(result.positions, dtype=float)[pose.rest_index]
    readers = joint_readers(pose, rest)
    read = bvh_joint_positions(text, pose, scale)
    got = np.full(np.shape(result.positions), np.nan)
    for j, key in readers.items():
        if key in read:
            got[:, j] = read[key]
    return compare_joints(result, got, readers, what, tolerance, pose.rest_index)


def write_bvh(result, path, fps: float = 30.0, scale: float = 1.0, naming: str = "blender",
              rest_frame: int | None = None, name: str | None = None) -> float:
    """Write :func:`bvh_text` to ``path`` atomically (temporary file renamed into place), after
    :func:`check_bvh_text` has read it back; nothing is written when the check fails.

    ``name`` is the file named in the error (default ``path``; the batch command writes to a
    temporary path and names the user's).

    Returns
    -------
    float
        The largest joint error of the read-back file, in body heights.
    """
    text = bvh_text(result, fps=fps, scale=scale, naming=naming, rest_frame=rest_frame)
    worst = check_bvh_text(text, result, scale=scale, rest_frame=rest_frame, what=name or str(path))
    write_text_atomic(text, path)
    return worst

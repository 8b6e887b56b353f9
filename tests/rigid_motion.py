"""Rigid results for the export tests: the canonical skeleton moved by a CMU clip's rotations.

Every joint of :data:`core.synthetic.body.JOINTS` (clavicles ``shoulder.L/R`` between chest and
upper arms, as the fit's skeleton has them) moves its children's rest offsets by one rotation,
the world rotation of the clip joint it maps to (:func:`core.synthetic.bvh.map_limbs`), turned
into Z-up. So each result is exactly representable by BVH (one rotation per joint, fixed
offsets), and taking every ``stride``-th clip frame makes the motion as fast as wanted.
"""

import numpy as np

from core.formats.result import KinematicResult
from core.synthetic import body
from core.synthetic.bvh import forward_kinematics, map_limbs, read_bvh
from pathlib import Path

DATA = Path(__file__).parent / "data"
HEIGHT = 1.75
_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])   # Y-up -> Z-up


def rigid_clip_result(clip="cmu_131_03.bvh", start=0, frames=40, stride=12, spin=0.0,
                      first_frame=1):
    """A rigid KinematicResult driven by a clip.

    Parameters
    ----------
    clip : str
        File in tests/data.
    start, frames, stride : int
        Clip rows ``start, start + stride, ...`` (120 fps clips: stride 12 is a 10 fps sampling,
        limbs turn tens of degrees between frames).
    spin : float
        Extra turn of the whole body about Z per frame (radians), for faster motion still.
    """
    bvh = read_bvh(DATA / clip)
    limb = map_limbs(bvh)
    rows = np.arange(start, start + stride * frames, stride)
    pos_y, rot_y = forward_kinematics(bvh, rows)
    rot = _Z_UP[None, None] @ rot_y @ _Z_UP.T[None, None]
    root = (pos_y @ _Z_UP.T)[:, limb.index["hips"]]
    # the clip's units to metres: its rest pose's hips-to-head-top height against ours
    rest_y = pos_y[0] @ _Z_UP.T
    clip_span = abs(rest_y[limb.index["head_end"], 2] - rest_y[limb.index["hips"], 2])
    rest_all = body.rest_pose(HEIGHT)
    scale = (rest_all[body.J["head_end"], 2] - rest_all[body.J["hips"], 2]) / clip_span
    canon_parents = [-1 if p is None else body.JOINTS.index(p) for p in body.FK_PARENTS]
    # parents before children (the result contract): depth-first order of the canonical tree
    order, todo = [], [canon_parents.index(-1)]
    while todo:
        j = todo.pop(0)
        order.append(j)
        todo = [c for c in range(len(canon_parents)) if canon_parents[c] == j] + todo
    names = [body.JOINTS[j] for j in order]
    rest = rest_all[order]
    parents = [-1 if canon_parents[j] < 0 else order.index(canon_parents[j]) for j in order]
    n = len(rows)
    out = np.zeros((n, len(names), 3))
    world = np.zeros((n, len(names), 3, 3))
    spins = np.array([_rz(spin * f) for f in range(n)])
    for j in range(len(names)):
        bvh_joint = limb.index.get(names[j], limb.index["hips"])
        world[:, j] = spins @ rot[:, bvh_joint]
        p = parents[j]
        if p < 0:
            out[:, j] = rest[j] + (root - root[0]) * scale
        else:
            out[:, j] = out[:, p] + np.einsum("fij,j->fi", world[:, p], rest[j] - rest[p])
    return KinematicResult(frames=list(range(first_frame, first_frame + n)), joint_names=names,
                           parents=parents, positions=out,
                           intervals=[{"start": first_frame, "end": first_frame + n - 1,
                                       "coherent": True}],
                           extras={"rest_frame": first_frame})


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def loosen(result, joint="thigh.L", amount=0.05, frame=None):
    """A copy of ``result`` whose ``joint`` subtree slides by ``amount`` (m) along X in one frame
    (every frame if None): its parent no longer moves its children rigidly."""
    pos = np.array(result.positions, copy=True)
    j = result.joint_names.index(joint)
    sub = [j]
    for k in range(len(result.parents)):
        a = k
        while a >= 0 and a != j:
            a = result.parents[a]
        if a == j and k != j:
            sub.append(k)
    rows = slice(None) if frame is None else result.frames.index(frame)
    pos[rows, sub, 0] += amount
    return KinematicResult(frames=list(result.frames), joint_names=list(result.joint_names),
                           parents=list(result.parents), positions=pos,
                           intervals=list(result.intervals), extras=dict(result.extras))

"""BVH motion files: reader, forward kinematics, and a limb mapper onto ReebRig's human skeleton.

Synthetic captures (paper sec. 3, the experiment's CG sequences) are posed by motion-capture
clips. This module reads a Biovision hierarchy (``HIERARCHY`` + ``MOTION``; any channel order
per joint, position channels on any joint, ``End Site`` leaves), runs forward kinematics over
all frames at once, converts BVH's Y-up to ReebRig's Z-up metres (DESIGN.md, "Space, units,
time": ``(x, y, z)_Yup -> (x, -z, y)``, a +90 degree turn about X, so a subject facing +Z faces
-Y and its left stays +X), and maps the standard limbs onto the 22 scored joints of
:data:`core.synthetic.body.SCORED` by name patterns plus structure, so both the 3ds Max naming of the
CMU conversion (``LeftHip/LeftKnee/LeftAnkle``, ``LeftShoulder`` = upper arm) and the common
naming (``LeftUpLeg/LeftLeg/LeftFoot``, ``LeftShoulder`` = clavicle, optional ``mixamorig:``
prefixes) work.

Forward kinematics: a joint's local rotation is the product of its channel rotations in the
order they are listed (``Zrotation Yrotation Xrotation`` gives ``Rz @ Ry @ Rx``); its local
translation is its OFFSET, replaced by its position channels where it has them (Blender's
importer does the same); ``world_rot = parent_rot @ local_rot`` and
``position = parent_position + parent_rot @ translation``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class BVH:
    """A parsed BVH file.

    Attributes
    ----------
    names : list of str
        Joint names in file order; an ``End Site`` is named ``<parent>_end`` (``is_end`` True).
    parents : (J,) int array
        Parent index of each joint, -1 for the root.
    offsets : (J, 3) float array
        OFFSET of each joint in its parent's frame (file units, Y up).
    channels : list of list of str
        Channel names per joint, as written (``Xposition``, ``Zrotation``, ...).
    channel_index : list of list of int
        Column of each channel in ``motion``.
    is_end : (J,) bool array
    motion : (F, C) float array
        One row per frame.
    frame_time : float
        Seconds per frame.
    source : str
        File name shown in messages.
    """

    names: list
    parents: np.ndarray
    offsets: np.ndarray
    channels: list
    channel_index: list
    is_end: np.ndarray
    motion: np.ndarray
    frame_time: float
    source: str = "<bvh>"
    children: list = field(default_factory=list)

    def __post_init__(self):
        if not self.children:
            self.children = [[] for _ in self.names]
            for j, p in enumerate(self.parents):
                if p >= 0:
                    self.children[p].append(j)

    @property
    def frame_count(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        return self.names.index(name)


def read_bvh(path) -> BVH:
    """Read a BVH file.

    Raises
    ------
    InputError
        ``"<file>: <problem>"`` for a missing, unreadable or malformed file.
    """
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the BVH file ({exc.strerror or exc})") from None
    return parse_bvh(text, source=str(path))


def parse_bvh(text: str, source: str = "<bvh>") -> BVH:
    """Parse BVH text (see :func:`read_bvh`); ``source`` names the file in error messages."""
    tokens = text.split()
    pos = 0

    def fail(problem):
        raise InputError(f"{source}: {problem}")

    def take(what):
        nonlocal pos
        if pos >= len(tokens):
            fail(f"unexpected end of file (expected {what})")
        pos += 1
        return tokens[pos - 1]

    def number(what):
        tok = take(what)
        try:
            return float(tok)
        except ValueError:
            fail(f"expected a number for {what}, found {tok!r}")

    if not tokens or tokens[0].upper() != "HIERARCHY":
        fail("not a BVH file (it does not start with HIERARCHY)")
    pos = 1
    names, parents, offsets, channels, channel_index, is_end = [], [], [], [], [], []
    ncols = 0

    def joint(kind, name, parent, depth):
        nonlocal ncols
        if depth > 500:
            fail("the hierarchy is nested too deeply")
        if take("{") != "{":
            fail(f"expected '{{' after joint {name!r}")
        j = len(names)
        names.append(name)
        parents.append(parent)
        is_end.append(kind == "end")
        offsets.append((0.0, 0.0, 0.0))
        channels.append([])
        channel_index.append([])
        while True:
            tok = take(f"'}}' closing joint {name!r}")
            up = tok.upper()
            if up == "OFFSET":
                offsets[j] = tuple(number(f"the OFFSET of {name!r}") for _ in range(3))
            elif up == "CHANNELS":
                if kind == "end":
                    fail(f"End Site below {names[parent]!r} has CHANNELS")
                n_tok = take(f"the channel count of {name!r}")
                if not n_tok.isdigit():
                    fail(f"bad channel count {n_tok!r} for joint {name!r}")
                for _ in range(int(n_tok)):
                    ch = take(f"a channel name of {name!r}")
                    m = re.fullmatch(r"([XYZ])(position|rotation)", ch, flags=re.IGNORECASE)
                    if not m:
                        fail(f"unknown channel {ch!r} on joint {name!r}")
                    channels[j].append(m.group(1).upper() + m.group(2).lower())
                    channel_index[j].append(ncols)
                    ncols += 1
            elif up == "JOINT":
                if kind == "end":
                    fail("an End Site cannot have child joints")
                joint("joint", take("a joint name"), j, depth + 1)
            elif up == "END":
                site = take("Site")
                if site.upper() != "SITE":
                    fail(f"expected 'End Site', found 'End {site}'")
                joint("end", f"{name}_end", j, depth + 1)
            elif tok == "}":
                return
            else:
                fail(f"unexpected {tok!r} in joint {name!r}")

    tok = take("ROOT")
    if tok.upper() != "ROOT":
        fail(f"expected ROOT after HIERARCHY, found {tok!r}")
    joint("joint", take("the root joint's name"), -1, 0)
    tok = take("MOTION")
    if tok.upper() == "ROOT":
        fail("more than one ROOT joint (only one skeleton per file is supported)")
    if tok.upper() != "MOTION":
        fail(f"expected MOTION after the hierarchy, found {tok!r}")
    if take("Frames:").rstrip(":").upper() != "FRAMES":
        fail("expected 'Frames:' after MOTION")
    nf_tok = take("the frame count")
    if nf_tok == ":":
        nf_tok = take("the frame count")
    if not nf_tok.isdigit():
        fail(f"bad frame count {nf_tok!r}")
    n_frames = int(nf_tok)
    if take("Frame").upper() != "FRAME" or take("Time:").rstrip(":").upper() != "TIME":
        fail("expected 'Frame Time:' after the frame count")
    frame_time = number("the frame time")
    if not frame_time > 0:
        fail(f"frame time must be positive, found {frame_time}")
    values = tokens[pos:]
    if len(values) < n_frames * ncols:
        have = len(values) // ncols if ncols else 0
        fail(f"MOTION holds {len(values)} values, fewer than {n_frames} frames x {ncols} channels "
             f"(about {have} complete frames)")
    if len(values) > n_frames * ncols:
        fail(f"MOTION holds {len(values)} values, more than {n_frames} frames x {ncols} channels")
    try:
        motion = np.array(values, dtype=float).reshape(n_frames, ncols)
    except ValueError:
        bad = next(v for v in values if not _is_float(v))
        fail(f"non-numeric value {bad!r} in MOTION")
    if not np.all(np.isfinite(motion)):
        fail("MOTION holds non-finite values")
    return BVH(names=names, parents=np.array(parents, dtype=int),
               offsets=np.array(offsets, dtype=float), channels=channels,
               channel_index=channel_index, is_end=np.array(is_end, dtype=bool),
               motion=motion, frame_time=float(frame_time), source=source)


def _is_float(v) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def axis_rotations(axis: int, degrees: np.ndarray) -> np.ndarray:
    """Rotation matrices (F, 3, 3) about one coordinate axis (0=X, 1=Y, 2=Z), right-handed."""
    a = np.radians(np.asarray(degrees, dtype=float))
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def forward_kinematics(bvh: BVH, frames=None):
    """World positions and rotations of every joint over the given frames (file units, Y up).

    Parameters
    ----------
    bvh : BVH
    frames : index array or slice, optional
        Rows of ``bvh.motion`` (default all).

    Returns
    -------
    positions : (F, J, 3) float array
    rotations : (F, J, 3, 3) float array
        World rotation of each joint (identity for End Sites' own frame, unused).
    """
    motion = bvh.motion if frames is None else bvh.motion[frames]
    motion = np.atleast_2d(motion)
    F, J = motion.shape[0], len(bvh.names)
    pos = np.zeros((F, J, 3))
    rot = np.zeros((F, J, 3, 3))
    eye = np.broadcast_to(np.eye(3), (F, 3, 3))
    for j in range(J):  # parents precede children in file order
        local_t = np.broadcast_to(bvh.offsets[j], (F, 3)).copy()
        local_r = eye
        for ch, col in zip(bvh.channels[j], bvh.channel_index[j]):
            ax = _AXES[ch[0].lower()]
            if ch.endswith("position"):
                local_t[:, ax] = motion[:, col]
            else:
                local_r = np.einsum("fij,fjk->fik", local_r, axis_rotations(ax, motion[:, col]))
        p = bvh.parents[j]
        if p < 0:
            pos[:, j] = local_t
            rot[:, j] = local_r
        else:
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], local_t)
            rot[:, j] = np.einsum("fij,fjk->fik", rot[:, p], local_r)
    return pos, rot


def rest_positions(bvh: BVH) -> np.ndarray:
    """Joint positions (J, 3) of the hierarchy's rest pose (OFFSETs only, file units, Y up)."""
    pos = np.zeros((len(bvh.names), 3))
    for j, p in enumerate(bvh.parents):
        pos[j] = bvh.offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos


def y_up_to_z_up(points) -> np.ndarray:
    """BVH Y-up to ReebRig Z-up: ``(x, y, z) -> (x, -z, y)`` on the last axis."""
    p = np.asarray(points, dtype=float)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


# --------------------------------------------------------------------------------------------
# Limb mapping
# --------------------------------------------------------------------------------------------

def _base(name: str) -> str:
    """Name without namespace prefixes (``mixamorig:LeftArm`` -> ``LeftArm``)."""
    return re.split(r"[:|]", name)[-1]


_LIMB_WORDS = ("hip", "upleg", "upperleg", "thigh", "leg", "knee", "shin", "calf", "ankle", "foot",
               "toe", "collar", "clavicle", "shoulder", "arm", "uparm", "upperarm", "forearm",
               "lowerarm", "elbow", "wrist", "hand", "finger", "thumb", "index", "middle", "ring",
               "pinky")


def side_of(name: str):
    """'L', 'R' or None from a joint name (Left/Right words, L/R prefixes, .L/_R suffixes)."""
    n = _base(name)
    low = n.lower()
    if "left" in low:
        return "L"
    if "right" in low:
        return "R"
    for side in ("L", "R"):
        s = side.lower()
        if re.match(rf"^{s}[_.\- ]", low) or re.search(rf"[_.\- ]{s}$", low):
            return side
        if re.match(rf"^{side}[A-Z]", n):
            return side
        if low.startswith(s) and any(low[1:].startswith(w) for w in _LIMB_WORDS):
            return side
    return None


def _is_knee(low):
    return ("knee" in low or "shin" in low or "calf" in low or "lowerleg" in low
            or (low.endswith("leg") and not re.search(r"(up|upper)leg$", low)))


def _is_elbow(low):
    return "elbow" in low or "forearm" in low or "lowerarm" in low


@dataclass
class LimbMap:
    """Where each canonical joint of :data:`core.synthetic.body.JOINTS` comes from in a BVH skeleton.

    ``index[name]`` is a BVH joint index; ``extend`` lists synthesised points
    ``name -> (from_joint_index, to_joint_index, factor)`` meaning
    ``to + factor * (to - from)``.
    """

    index: dict
    extend: dict
    source: str

    def positions(self, bvh_positions: np.ndarray) -> np.ndarray:
        """Canonical joint positions (..., len(JOINTS), 3) from BVH joint positions (..., J, 3)."""
        from .body import JOINTS
        out = np.zeros(bvh_positions.shape[:-2] + (len(JOINTS), 3))
        for k, name in enumerate(JOINTS):
            if name in self.index:
                out[..., k, :] = bvh_positions[..., self.index[name], :]
            else:
                a, b, f = self.extend[name]
                pa, pb = bvh_positions[..., a, :], bvh_positions[..., b, :]
                out[..., k, :] = pb + f * (pb - pa)
        return out


def map_limbs(bvh: BVH) -> LimbMap:
    """Map a BVH skeleton onto the canonical human joints by name patterns plus structure.

    Elbows and knees are found by name (``Elbow/ForeArm/LowerArm``, ``Knee/Leg/Shin``) and
    side; the shoulder/hip is the nearest ancestor at a distinct position, the wrist/ankle
    the next distinct joint below, the toe (ball of the foot) the next distinct joint below
    the ankle, the hand tip the farthest End Site below the wrist. The head is the first joint
    named ``Head``, its top its farthest End Site; the neck is the nearest ancestor of the head
    named like ``Neck`` (else the nearest distinct one), the chest the nearest distinct
    ancestor of the neck, the hips the joint where both legs and the spine meet, and the mid
    spine the distinct joint between hips and chest nearest half-way. The clavicle start
    (``shoulder.L/R``) is the nearest distinct ancestor of the upper arm. Joints that coincide
    (zero offsets: ``LHipJoint``, ``lowerneck``, ``LeftCollar`` ...) are skipped.

    Raises
    ------
    InputError
        ``"<file>: cannot map <limb> ..."`` when a limb cannot be found.
    """
    rest = rest_positions(bvh)
    scale = max(float(np.ptp(rest, axis=0).max()), 1e-9)
    eps = 1e-4 * scale
    names = bvh.names
    lows = [_base(n).lower() for n in names]
    src = bvh.source

    def fail(limb, why):
        raise InputError(f"{src}: cannot map the {limb} ({why})")

    def ancestors(j):
        out = []
        p = bvh.parents[j]
        while p >= 0:
            out.append(p)
            p = bvh.parents[p]
        return out

    def distinct(a, b):
        return np.linalg.norm(rest[a] - rest[b]) > eps

    def nearest_distinct_ancestor(j):
        for a in ancestors(j):
            if distinct(a, j):
                return a
        return None

    def subtree(j):
        out, todo = [], list(bvh.children[j])
        while todo:
            c = todo.pop()
            out.append(c)
            todo.extend(bvh.children[c])
        return out

    def next_distinct_descendant(j, prefer=()):
        """The first joint below ``j`` at a distinct position, along the main chain."""
        frontier = list(bvh.children[j])
        while frontier:
            hits = [c for c in frontier if distinct(c, j)]
            if hits:
                def key(c):
                    named = any(w in lows[c] for w in prefer)
                    return (not named, bvh.is_end[c], -len(subtree(c)))
                return min(hits, key=key)
            frontier = [g for c in frontier for g in bvh.children[c]]
        return None

    def farthest_end(j):
        ends = [c for c in subtree(j) if not bvh.children[c]]
        if not ends:
            return None
        return max(ends, key=lambda c: np.linalg.norm(rest[c] - rest[j]))

    index, extend = {}, {}
    side_name = {"L": "left", "R": "right"}
    for side in ("L", "R"):
        sname = side_name[side]
        # legs
        knees = [j for j in range(len(names)) if not bvh.is_end[j] and _is_knee(lows[j])
                 and side_of(names[j]) == side]
        if not knees:
            fail(f"{sname} knee", f"no joint named like Knee/Leg/Shin on the {sname} side")
        knee = min(knees, key=lambda j: len(ancestors(j)))
        hip = nearest_distinct_ancestor(knee)
        if hip is None:
            fail(f"{sname} hip", f"no joint above {names[knee]!r}")
        ankle = next_distinct_descendant(knee, prefer=("ankle", "foot"))
        if ankle is None or bvh.is_end[ankle]:
            fail(f"{sname} ankle", f"no joint below {names[knee]!r}")
        toe = next_distinct_descendant(ankle, prefer=("toe", "ball"))
        if toe is None:
            fail(f"{sname} toe", f"nothing below the ankle {names[ankle]!r}")
        index[f"thigh.{side}"], index[f"shin.{side}"] = hip, knee
        index[f"foot.{side}"], index[f"toe.{side}"] = ankle, toe
        tip = farthest_end(toe) if not bvh.is_end[toe] else None
        if tip is None:
            extend[f"toe.{side}_end"] = (ankle, toe, 0.4)
        else:
            index[f"toe.{side}_end"] = tip
        # arms
        elbows = [j for j in range(len(names)) if not bvh.is_end[j] and _is_elbow(lows[j])
                  and side_of(names[j]) == side]
        if not elbows:
            fail(f"{sname} elbow",
                 f"no joint named like Elbow/ForeArm/LowerArm on the {sname} side")
        elbow = min(elbows, key=lambda j: len(ancestors(j)))
        shoulder = nearest_distinct_ancestor(elbow)
        if shoulder is None:
            fail(f"{sname} shoulder", f"no joint above {names[elbow]!r}")
        wrist = next_distinct_descendant(elbow, prefer=("wrist", "hand"))
        if wrist is None or bvh.is_end[wrist]:
            fail(f"{sname} wrist", f"no joint below {names[elbow]!r}")
        hand_tip = farthest_end(wrist)
        if hand_tip is None or not distinct(hand_tip, wrist):
            fail(f"{sname} hand", f"nothing below the wrist {names[wrist]!r}")
        clav = nearest_distinct_ancestor(shoulder)
        if clav is None:
            fail(f"{sname} clavicle", f"no joint above {names[shoulder]!r}")
        index[f"upper_arm.{side}"], index[f"forearm.{side}"] = shoulder, elbow
        index[f"hand.{side}"], index[f"hand.{side}_end"] = wrist, hand_tip
        index[f"shoulder.{side}"] = clav
    # head and spine
    heads = [j for j in range(len(names)) if not bvh.is_end[j] and "head" in lows[j]
             and "end" not in lows[j] and "top" not in lows[j]]
    if not heads:
        fail("head", "no joint named like Head")
    head = min(heads, key=lambda j: len(ancestors(j)))
    head_end = farthest_end(head)
    if head_end is None or not distinct(head_end, head):
        fail("head top", f"nothing below {names[head]!r}")
    necks = [a for a in ancestors(head) if "neck" in lows[a] and distinct(a, head)]
    neck = necks[0] if necks else nearest_distinct_ancestor(head)
    if neck is None:
        fail("neck", f"no joint above {names[head]!r}")
    chest = nearest_distinct_ancestor(neck)
    if chest is None:
        fail("chest", f"no joint below the neck {names[neck]!r}")
    # hips: where both legs and the spine meet
    chains = [set(ancestors(index["thigh.L"]) + [index["thigh.L"]]),
              set(ancestors(index["thigh.R"]) + [index["thigh.R"]]),
              set(ancestors(chest) + [chest])]
    common = chains[0] & chains[1] & chains[2]
    if not common:
        fail("hips", "the legs and the spine share no joint")
    hips = max(common, key=lambda j: len(ancestors(j)))
    # keep the topmost of coinciding joints (the root, not a zero-offset helper below it)
    while bvh.parents[hips] >= 0 and not distinct(hips, bvh.parents[hips]):
        hips = bvh.parents[hips]
    between = []
    for a in ancestors(chest):
        if a == hips or hips not in ancestors(a):
            break
        between.append(a)
    between = [a for a in between if distinct(a, hips) and distinct(a, chest)]
    if not between:
        fail("mid spine", f"no distinct joint between {names[hips]!r} and {names[chest]!r}")
    mid = 0.5 * (rest[hips] + rest[chest])
    spine = min(between, key=lambda a: np.linalg.norm(rest[a] - mid))
    index.update(hips=hips, spine=spine, chest=chest, neck=neck, head=head, head_end=head_end)
    for side in ("L", "R"):
        if index[f"shoulder.{side}"] in ancestors(chest) or index[f"shoulder.{side}"] == hips:
            index[f"shoulder.{side}"] = chest
    return LimbMap(index=index, extend=extend, source=src)

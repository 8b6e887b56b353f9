"""The limbs' roots and the arms' length from the body's shape (after paper sec. 2.4).

A limb's pERG branch meets the trunk inside the body (the legs at the crotch, the arms where the
shoulders join the neck), away from the hip or shoulder joint, and the trunk hardly moves
relative to a limb's first segment, so neither motion (sec. 2.3) nor the branch point places
these joints. The shape does:

- **Shoulder**: the shoulder joint lies on the arm's way to the trunk at the clavicle's length
  from the neck's base (Winter's proportions 0.121 H; the CMU skeletons 0.117 H). Walking the
  model's node path from the hand's tip towards the head, the shoulder is where that path
  first enters the sphere of that radius around the neck joint (found on the shape by
  :mod:`core.human.axial`), frame by frame. Where the path does not reach it, the shoulder goes on
  the upper arm's axis (elbow -> a node well inside the upper arm) at the clavicle's length
  from the neck, else at the template's length from the elbow.
- **Hip**: on the thigh's axis (knee -> a node well inside the thigh) at the template's length
  relative to the shin.
- **Pelvis**: the tree's root is where the legs' branches meet the trunk, at the crotch; the
  ``hips`` joint goes halfway from there to the point between the hip joints raised towards
  the neck (:func:`place_pelvis`).
- **Arm length**: the same path gives, frame by frame, the arc from the hand's tip to the
  shoulder. Arms of one body are equally long and a neck joint off the midline lengthens one
  arm's measure by what it shortens the other's, so each frame's measure is the mean of the
  two arms; a bent arm's node path cuts the elbow's corner, so the body's arm is a high
  percentile of these means over every frame of every interval. The naming
  (:func:`core.human.naming.name_joints`) warps the arm template to it, so arms shorter than
  Winter's (mocap skeletons end the hand at the knuckles) are named in their own proportions.
"""

from __future__ import annotations

import numpy as np

from .axial import arc_lengths

__all__ = ["LIMB_ROOTS", "LIMB_WAY_UP", "CLAVICLE", "sphere_entry", "ray_sphere",
           "shoulder_entries", "place_limb_roots", "place_pelvis", "arm_length",
           "add_clavicles", "sided", "stature", "shoulders_from_surface", "untangle_arms",
           "elbows_from_arms", "legs_follow_shoulders"]

#: Winter's arm segments, in body heights.
WINTER_ARM = {"upper_arm": 0.186, "forearm": 0.146, "hand": 0.108}

#: Limb roots placed on their limb's axis: (root, middle, distal chain) -> length of the root
#: segment over the distal chain's length (Winter: thigh 0.245 H / shin 0.246 H; upper arm
#: 0.186 H / (forearm 0.146 H + hand 0.108 H)).
LIMB_ROOTS = {("thigh", "shin", ("foot",)): 0.245 / 0.246,
              ("upper_arm", "forearm", ("hand", "hand_end")):
                  WINTER_ARM["upper_arm"] / (WINTER_ARM["forearm"] + WINTER_ARM["hand"])}


def sided(stem: str, side: str) -> str:
    """A joint's name on one side: ``forearm`` -> ``forearm.L``, a tip ``hand_end`` ->
    ``hand.L_end``."""
    return f"{stem[:-4]}{side}_end" if stem.endswith("_end") else f"{stem}{side}"

#: Where each limb root's guide path leads from the joint below it: the legs up to the hips,
#: the arms up to the head top (past the shoulder and the neck).
LIMB_WAY_UP = {"thigh": "hips", "upper_arm": "head_end"}

#: Distance from the neck's base to the shoulder joint, in body heights (Winter's proportions
#: in :mod:`core.synthetic.body`: 0.121 H; the CMU skeletons: 0.117 H).
CLAVICLE = 0.12

#: Where the clavicle starts on the chest (the sternoclavicular joint), as a share of the way
#: from the neck's base to the shoulder joint: beside the jugular notch, 0.02 H off the midline
#: of a 0.12 H half shoulder width (Winter's proportions, :mod:`core.synthetic.body`).
CLAVICLE_ROOT = 0.02 / 0.12
#: Confidence of a clavicle root's target relative to the joints it is drawn from: the chest's
#: rigid part, not this estimate, decides where it sits.
CLAVICLE_WEIGHT = 0.5

#: Percentile of the measured tip-to-shoulder arcs taken as the body's arm length.
ARM_PERCENTILE = 90
#: Fewest measured frames for an arm length.
ARM_MIN_FRAMES = 5


def sphere_entry(lines: np.ndarray, centres: np.ndarray, radius: float):
    """Where polylines first enter a sphere from outside, walking from their first point.

    ``lines`` (F, P, 3), ``centres`` (F, 3). Returns the arc length along each line to the
    entry (F,) and the entry point (F, 3), NaN where a line never enters from outside (a line
    that starts inside counts only once it has left).
    """
    lines = np.asarray(lines, float)
    n = len(lines)
    d = np.linalg.norm(lines - centres[:, None], axis=2)
    enter = (d[:, :-1] > radius) & (d[:, 1:] <= radius)
    has = enter.any(axis=1)
    f = np.arange(n)
    i = np.argmax(enter, axis=1)
    w = (d[f, i] - radius) / np.maximum(d[f, i] - d[f, i + 1], 1e-12)
    arc = arc_lengths(lines)
    s = arc[f, i] + w * (arc[f, i + 1] - arc[f, i])
    points = lines[f, i] + w[:, None] * (lines[f, i + 1] - lines[f, i])
    s[~has] = np.nan
    points[~has] = np.nan
    return s, points


def ray_sphere(origin, direction, centre, radius):
    """Per frame, the distance along unit rays (F, 3) from ``origin`` to where they first
    enter the sphere (``centre`` (F, 3), ``radius``); NaN where a ray misses it."""
    rel = origin - centre
    b = np.sum(direction * rel, axis=1)
    disc = b ** 2 - (np.sum(rel * rel, axis=1) - radius ** 2)
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0.0)), np.nan)


def shoulder_line(named, joints: np.ndarray, nodes: np.ndarray, path, side: str):
    """The polylines (F, P, 3) from the hand's tip along the node ``path`` towards the head."""
    tip = joints[:, named.names.index(f"hand{side}_end")]
    return np.concatenate([tip[:, None], nodes[:, path]], axis=1)


def shoulder_entries(named, joints: np.ndarray, nodes: np.ndarray, paths: dict) -> dict:
    """Per arm side and frame, the arc from the hand's tip to the shoulder and the shoulder's
    position (NaN where the arm's path does not reach the clavicle's sphere around the neck)."""
    radius = CLAVICLE * named.height
    neck = joints[:, named.names.index("neck")]
    return {side: sphere_entry(shoulder_line(named, joints, nodes, path, side), neck, radius)
            for side, path in paths.items()}


def place_limb_roots(named, joints: np.ndarray, nodes: np.ndarray, guides: dict,
                     shoulder_paths: dict | None = None) -> None:
    """Put each hip (``thigh``) and shoulder (``upper_arm``) joint in place (module docstring).

    ``guides``: (root, middle, distal, side) -> a model node well inside the root segment;
    ``shoulder_paths``: side -> model node path from the hand's tip towards the head.
    """
    names = named.names
    shoulder_paths = shoulder_paths or {}
    entries = None
    for (root, middle, distal, side), guide in guides.items():
        top, mid = names.index(root + side), names.index(middle + side)
        chain = [mid] + [names.index(sided(n, side)) for n in distal]
        direction = nodes[:, guide] - joints[:, mid]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        below = sum(np.linalg.norm(joints[:, b] - joints[:, a], axis=1)
                    for a, b in zip(chain, chain[1:]))
        length = LIMB_ROOTS[(root, middle, distal)] * np.median(below)
        joints[:, top] = joints[:, mid] + length * direction
        if root != "upper_arm" or "neck" not in names:
            continue
        # the shoulder joint keeps its distance to the neck's base (the clavicle's length)
        reach = ray_sphere(joints[:, mid], direction, joints[:, names.index("neck")],
                           CLAVICLE * named.height)
        ok = np.isfinite(reach) & (reach > 0.4 * length) & (reach < 2.0 * length)
        joints[ok, top] = joints[ok, mid] + reach[ok, None] * direction[ok]
        if side in shoulder_paths:
            if entries is None:
                entries = shoulder_entries(named, joints, nodes, shoulder_paths)
            entry = entries[side][1]
            up_arm = np.linalg.norm(entry - joints[:, mid], axis=1)
            ok = np.isfinite(up_arm) & (up_arm > 0.4 * length)
            joints[ok, top] = entry[ok]


#: The pelvis joint (``hips``) on the trunk above the hip joints: this fraction of the way from
#: their midpoint to the neck's base (Winter's body: 0.04 H of 0.30 H, 0.13; the CMU skeletons'
#: root: 0.065 H of 0.28 H, 0.23).
PELVIS_RISE = 0.18


def place_pelvis(named, joints: np.ndarray) -> None:
    """Move ``hips`` halfway to the point between the hip joints raised towards the neck
    (``PELVIS_RISE``).

    The legs' branches meet the trunk at the crotch, below the pelvis, so the tree's root sits
    low; the hip joints (on the thighs' axes) and the neck's base (from the shape) say where
    the pelvis is, with errors of their own (a thigh placed from a short shin sits low), so the
    two estimates are averaged. The spine joints keep their places relative to the neck: each
    moves with the hips by its fraction of the way down from the neck.
    """
    names = named.names
    if not all(n in names for n in ("hips", "neck", "thigh.L", "thigh.R")):
        return
    hips, neck = names.index("hips"), names.index("neck")
    base = 0.5 * (joints[:, names.index("thigh.L")] + joints[:, names.index("thigh.R")])
    new = 0.5 * (joints[:, hips] + base + PELVIS_RISE * (joints[:, neck] - base))
    shift = new - joints[:, hips]
    old_span = np.linalg.norm(joints[:, neck] - joints[:, hips], axis=1)
    for k, name in enumerate(names):
        if name.startswith("spine"):
            up = np.linalg.norm(joints[:, neck] - joints[:, k], axis=1)
            w = np.clip(up / np.maximum(old_span, 1e-12), 0.0, 1.0)
            joints[:, k] += w[:, None] * shift
    joints[:, hips] = new


def arm_length(models):
    """The body's arm (hand tip -> shoulder, metres along the arm) over every interval's frames,
    or None where too few frames show it (module docstring).

    Per frame the two arms' measures are averaged: a neck joint found off the body's midline
    moves the clavicles' sphere towards one shoulder, lengthening that arm's measure by what it
    shortens the other's.
    """
    both, single = [], []
    for model in models:
        if not model.shoulder_paths:
            continue
        joints = model.named_joints(model.tracks)
        arcs = [s for s, _ in shoulder_entries(model.named, joints, model.tracks,
                                               model.shoulder_paths).values()]
        single.extend(s[np.isfinite(s)] for s in arcs)
        if len(arcs) == 2:
            mean = 0.5 * (arcs[0] + arcs[1])
            both.append(mean[np.isfinite(mean)])
    for pool in (both, single):
        values = np.concatenate(pool) if pool else np.zeros(0)
        if len(values) >= ARM_MIN_FRAMES:
            return float(np.percentile(values, ARM_PERCENTILE))
    return None


def add_clavicles(names, parents, targets, weights):
    """The integrated human skeleton with a clavicle (``shoulder.L``, ``shoulder.R``) between
    the chest and each shoulder joint (``upper_arm``).

    The chest carries the neck's base and both clavicles as one rigid part
    (:func:`core.kinematics.motion.rigid_groups`); the shoulder joints then hang from the
    clavicles, which can shrug. Each clavicle's root is observed where the neck and its shoulder
    are, ``CLAVICLE_ROOT`` of the way from the neck's base to the shoulder.

    Parameters
    ----------
    names : list of str
    parents : (J,) int array
    targets : (F, J, 3) array
    weights : (F, J) array

    Returns
    -------
    names, parents, targets, weights with the clavicle joints added (unchanged where the
    skeleton has no neck or its shoulders do not hang from the neck's parent).
    """
    names = list(names)
    parents = np.asarray(parents, dtype=int)
    if "neck" not in names:
        return names, parents, targets, weights
    neck = names.index("neck")
    added = []
    for side in (".L", ".R"):
        arm = f"upper_arm{side}"
        if arm not in names or f"shoulder{side}" in names:
            continue
        k = names.index(arm)
        if parents[k] != parents[neck]:
            continue
        added.append((side, k))
    if not added:
        return names, parents, targets, weights
    targets = np.concatenate([targets, np.zeros((len(targets), len(added), 3))], axis=1)
    weights = np.concatenate([weights, np.zeros((len(weights), len(added)))], axis=1)
    parents = list(parents)
    for side, k in added:
        j = len(names)
        names.append(f"shoulder{side}")
        parents.append(parents[k])
        parents[k] = j
        targets[:, j] = targets[:, neck] + CLAVICLE_ROOT * (targets[:, k] - targets[:, neck])
        weights[:, j] = CLAVICLE_WEIGHT * np.minimum(weights[:, neck], weights[:, k])
    return _parents_first(names, np.asarray(parents), targets, weights)


def _parents_first(names, parents, targets, weights):
    """The same skeleton with every parent listed before its children (the result's order)."""
    order, seen = [], set()

    def visit(j):
        order.append(j)
        seen.add(j)
        for c in np.flatnonzero(parents == j):
            visit(int(c))

    visit(int(np.flatnonzero(parents < 0)[0]))
    new = {j: i for i, j in enumerate(order)}
    new_parents = np.array([-1 if parents[j] < 0 else new[int(parents[j])] for j in order])
    return ([names[j] for j in order], new_parents, targets[:, order], weights[:, order])


#: Upper-arm radius, in body heights: the middle of the adult range 0.026-0.036 H
#: (:data:`core.synthetic.body.RANGES`). The joint lies this far inside the shoulder's outer
#: surface and below its top; the range's half width (0.005 H) bounds the error this adds.
UPPER_ARM_RANGE = (0.026, 0.036)
UPPER_ARM_RADIUS = 0.5 * sum(UPPER_ARM_RANGE)
#: Half the distance between the shoulder joints, in body heights: 0.105-0.13 H (adult
#: shoulder width 0.21-0.26 H between the joints, :data:`core.synthetic.body.RANGES`).
SHOULDER_HALF_WIDTH = (0.105, 0.13)
#: Levels along the trunk, relative to the neck joint's target, searched for the shoulder's
#: top (body heights): where an arm lies against the trunk the neck's target sits up to about
#: 0.1 H off its place, and the shoulder joint lies 0.01-0.03 H below the neck's base (Winter:
#: 0.818 H and 0.830 H) and the chin 0.06 H above it.
SHOULDER_LEVELS = (0.12, -0.15)
#: Least radius of a neck, in body heights (adult neck girth about 0.2 H: radius 0.03 H; a
#: slice narrower than this at the waist is not across the neck).
NECK_RADIUS = 0.02
#: Widest a slice across the neck may be, from the trunk's axis to its surface, in body heights:
#: the adult neck's radius (0.03 H) doubled for a slice cut obliquely by a leaning trunk or off
#: the neck's centre by a turned head.
NECK_WIDEST = 0.06
#: The neck's waist (the narrowest slice above the shoulders) is looked for above this level.
NECK_WAIST_BELOW = -0.02
#: Farthest the shoulder's top lies below a slice across the neck, in body heights (the neck's
#: whole length, Winter 0.05 H, with the shoulder's slope).
NECK_TO_SHOULDER = 0.08
#: Farthest a measured shoulder lies from its median place in the chest's frame, in body
#: heights: a full shrug lifts it about 0.04 H (the clavicle's 0.12 H turned by 20 degrees).
SHRUG = 0.05
#: Steepest lean of the trunk (hips -> neck targets) from the vertical, in degrees, at which the
#: shoulders are measured across it. Bent further over (picking something up), the targets'
#: trunk axis was measured 20-40 degrees off the true one on the corpus, and a slice across a
#: wrong axis cuts the shoulder obliquely; those frames keep their targets.
UPRIGHT = 20.0
#: Where the shoulders' line is measured: the upper chest, with the upper arms, is widest
#: across (0.10 H below the neck's base, between the shoulders and the armpits).
CHEST_LEVEL = -0.10
#: Radius about the trunk's axis of the upper chest's own section, whose long axis is the
#: shoulders' line, in body heights: the shoulder joints' typical distance from the axis (the
#: middle of ``SHOULDER_HALF_WIDTH``); the arms lie outside it.
TRUNK_SECTION = 0.5 * sum(SHOULDER_HALF_WIDTH)
#: Ray directions around the shoulders' line searched for the shoulder's outer surface
#: (degrees): the chest slice's long axis wanders from the line between the shoulder joints by
#: the arms' swing in it.
SHOULDER_FAN = np.radians(np.arange(-15.0, 15.1, 5.0))


def _long_axis(points, axis):
    """The unit long axis of a body slice (its first principal direction across ``axis``)."""
    rel = points - points.mean(axis=0)
    rel = rel - np.outer(rel @ axis, axis)
    _, vecs = np.linalg.eigh(rel.T @ rel)
    v = vecs[:, -1]
    return v - (v @ axis) * axis


def _left_votes(targets, weights, names):
    """Per frame, the body's left-minus-right displacement summed over the legs' paired joints
    that are observed (F, 3). The legs, not the arms: an arm against the trunk may be drawn to
    the other side of it, a leg's branch is its own down to the crotch."""
    out = np.zeros(targets.shape[::2])
    for stem in ("thigh", "shin", "foot"):
        if f"{stem}.L" in names and f"{stem}.R" in names:
            a, b = names.index(f"{stem}.L"), names.index(f"{stem}.R")
            w = np.minimum(weights[:, a], weights[:, b])[:, None]
            out += np.nan_to_num(w * (targets[:, a] - targets[:, b]))
    return out


def _exits(occupancy, centres, axis, lateral, reach):
    """Per level (``centres`` (L, 3) on the trunk), the farthest first exit from the body over
    the fan of rays around ``lateral`` across ``axis``, and its direction (L, 3)."""
    other = np.cross(axis, lateral)
    dirs = np.cos(SHOULDER_FAN)[:, None] * lateral + np.sin(SHOULDER_FAN)[:, None] * other
    step = 0.5 * occupancy.pitch
    radii = np.arange(0.0, reach + 2 * step, step)
    pts = centres[:, None, None, :] + dirs[None, :, None, :] * radii[None, None, :, None]
    inside = occupancy.contains(pts.reshape(-1, 3)).reshape(len(centres), len(dirs),
                                                           len(radii))
    outside = ~inside
    first = np.where(outside.any(axis=2), radii[np.argmax(outside, axis=2)], np.inf)
    first[~inside[:, :, 0]] = np.nan                 # a ray that starts outside the body
    best = np.argmax(np.nan_to_num(first, nan=-1.0, posinf=np.inf), axis=1)
    rows = np.arange(len(centres))
    return first[rows, best], dirs[best]


def _shoulder_top(exit_, levels, lo, height):
    """Index of the level at the shoulder's top, or None: down from the neck's waist (the
    narrowest slice above the neck's target) to the first slice as wide as a shoulder, within
    ``NECK_TO_SHOULDER``; else, where the slices above are cut obliquely (a leaning trunk, the
    head off the axis) and show no waist, the first slice from the top as wide as a shoulder
    with a slice as narrow as a neck (``NECK_RADIUS`` to ``NECK_WIDEST``) within
    ``NECK_TO_SHOULDER`` above it."""
    upper = np.flatnonzero(levels >= NECK_WAIST_BELOW * height)
    waist = int(upper[np.argmin(np.nan_to_num(exit_[upper], nan=np.inf))])
    wide = waist + np.flatnonzero(exit_[waist:] >= lo)
    if len(wide) and wide[0] != waist and exit_[waist] >= NECK_RADIUS * height \
            and levels[waist] - levels[wide[0]] <= NECK_TO_SHOULDER * height:
        return int(wide[0])
    wide = np.flatnonzero(exit_ >= lo)
    if len(wide) == 0:
        return None                              # no shoulder
    above = np.flatnonzero((levels > levels[wide[0]])
                           & (levels <= levels[wide[0]] + NECK_TO_SHOULDER * height))
    neck = exit_[above]
    neck = neck[np.isfinite(neck)]
    if len(neck) == 0 or not NECK_RADIUS * height <= neck.min() <= NECK_WIDEST * height:
        return None                              # an arm raised above it, or no neck above it
    return int(wide[0])


def shoulder_on_surface(occupancy, centre, axis, lateral, height, points=None):
    """One shoulder joint from the body's surface, or None (module docstring of
    :func:`shoulders_from_surface`). ``centre`` is the trunk's centre at the neck target's
    level, ``lateral`` the unit direction towards this shoulder across ``axis``; ``points``
    the occupancy's :meth:`~core.shape.perg.Occupancy.inside_points` where already made."""
    lo = (SHOULDER_HALF_WIDTH[0] + UPPER_ARM_RANGE[0]) * height - occupancy.pitch
    hi = (SHOULDER_HALF_WIDTH[1] + UPPER_ARM_RANGE[1]) * height + occupancy.pitch
    levels = np.arange(SHOULDER_LEVELS[0] * height, SHOULDER_LEVELS[1] * height,
                       -occupancy.pitch)
    exit_, _ = _exits(occupancy, centre + np.outer(levels, axis), axis, lateral, hi)
    top = _shoulder_top(exit_, levels, lo, height)
    if top is None:
        return None
    level = levels[top] - UPPER_ARM_RADIUS * height
    at = centre + level * axis
    distance, direction = _exits(occupancy, at[None], axis, lateral, hi)
    if not lo <= distance[0] <= hi:
        return None                              # an arm raised along the shoulders' line
    joint = at + (distance[0] - UPPER_ARM_RADIUS * height) * direction[0]
    # Across the shoulders' line the joint is the middle of the shoulder's own section at its
    # level: the section's long axis turns with arms swung in opposite directions (a run).
    other = np.cross(axis, lateral)
    pts = (occupancy.inside_points() if points is None else points) - at
    cap = pts[(np.abs(pts @ axis) <= occupancy.pitch)
              & (pts @ lateral >= SHOULDER_HALF_WIDTH[0] * height)
              & (np.abs(pts @ other - (joint - at) @ other) <= SHOULDER_HALF_WIDTH[0] * height)]
    if len(cap):
        joint = joint + (float(np.mean(cap @ other)) - (joint - at) @ other) * other
    return joint


#: Percentile over frames of the head top's height above the body's lowest point taken as the
#: stature: the frames where the body stands straightest (bent legs only lower it).
STATURE_PERCENTILE = 90


def stature(names, targets, weights, occupancies, up=(0.0, 0.0, 1.0)):
    """The body's height H measured on the capture: per frame the head top's target above the
    body's lowest voxel along ``up``, at ``STATURE_PERCENTILE`` over the frames (None where the
    head top is never observed)."""
    if "head_end" not in names or occupancies is None:
        return None
    up = np.asarray(up, dtype=float)
    top = names.index("head_end")
    values = []
    for f, occupancy in enumerate(occupancies):
        if occupancy is None or weights[f, top] <= 0:
            continue
        inside = occupancy.inside_points()
        if len(inside):
            values.append(float(targets[f, top] @ up) - float(np.min(inside @ up)))
        occupancy.release()
    return float(np.percentile(values, STATURE_PERCENTILE)) if values else None


def shoulders_from_surface(names, targets, weights, occupancies, height, up=(0.0, 0.0, 1.0)):
    """Shoulder joint targets (``upper_arm.L/.R``) from each frame's surface.

    Where an arm lies against the trunk the pERG has no branch for its upper part, and its
    shoulder is drawn into the chest. The shoulder's surface is still there. Per frame, across
    the trunk (hips -> neck targets): the body's slice through the upper chest
    (``CHEST_LEVEL``) is longest from shoulder to shoulder, which gives the shoulders' line
    and the trunk's centre. Going down the trunk from above the neck's target, rays from the
    centre along that line (a narrow fan, on the side the legs call left or right) first
    leave the body beyond the neck's width, within the anatomical shoulder range, at the top
    of the shoulder; the joint is ``UPPER_ARM_RADIUS`` below that top and that far inside the
    shoulder's outer surface at its own level. A side whose surface leaves the anatomical
    range (an arm raised along the shoulders' line, a slice already that wide above the neck)
    takes the median of the measured places in the chest's frame (the shoulder girdle moves
    with the chest but for a shrug), and so does a measure farther than ``SHRUG`` from it.
    Frames whose trunk leans more than ``UPRIGHT`` from ``up`` keep their targets.

    Returns a copy of ``targets`` with the measured shoulders, and the number of frames
    changed per side.
    """
    needed = ("hips", "neck", "upper_arm.L", "upper_arm.R")
    if not all(n in names for n in needed) or occupancies is None:
        return targets, {}
    targets = np.array(targets, dtype=float)
    hips, neck = names.index("hips"), names.index("neck")
    axis = targets[:, neck] - targets[:, hips]
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    upright = axis @ np.asarray(up, dtype=float) >= np.cos(np.radians(UPRIGHT))
    lines = {}
    for f, occupancy in enumerate(occupancies):
        if occupancy is None or weights[f, neck] <= 0 or weights[f, hips] <= 0 \
                or not upright[f]:
            continue
        pts = occupancy.inside_points()
        level = (pts - targets[f, neck]) @ axis[f] - CHEST_LEVEL * height
        chest = pts[np.abs(level) <= occupancy.pitch]
        if len(chest) >= 10:
            centre = chest.mean(axis=0)
            # the trunk's own section, without the arms beside it: the arms swung in opposite
            # directions (a run) turn the whole slice's long axis off the shoulders' line
            rel = chest - centre
            rel = rel - np.outer(rel @ axis[f], axis[f])
            trunk = chest[np.linalg.norm(rel, axis=1) <= TRUNK_SECTION * height]
            if len(trunk) >= 10:
                chest = trunk
                centre = chest.mean(axis=0)
            centre = centre - ((centre - targets[f, neck]) @ axis[f]) * axis[f]
            lines[f] = (centre, _long_axis(chest, axis[f]))
        else:
            occupancy.release()
    # The long axis has no sign: keep it continuous from frame to frame (the shoulders turn
    # little between frames), then point the whole run to the side the legs call left.
    votes = _left_votes(targets, weights, names)
    previous, score = None, 0.0
    for f in sorted(lines):
        centre, lateral = lines[f]
        if previous is not None and lateral @ previous < 0:
            lateral = -lateral
        lines[f] = (centre, lateral)
        previous = lateral
        score += float(votes[f] @ lateral)
    flip = -1.0 if score < 0 else 1.0
    measured = {".L": {}, ".R": {}}
    for f, (centre, lateral) in lines.items():
        basis = _chest_basis(axis[f], flip * lateral)
        points = occupancies[f].inside_points()
        for side, sign in ((".L", 1.0), (".R", -1.0)):
            if weights[f, names.index(f"upper_arm{side}")] <= 0:
                continue
            joint = shoulder_on_surface(occupancies[f], centre, axis[f], sign * basis[0],
                                        height, points=points)
            if joint is not None:
                measured[side][f] = basis @ (joint - centre)
        occupancies[f].release()
    # Where a frame's surface does not show the shoulder, it sits where the others put it in
    # the chest's own frame: the shoulder girdle moves with the chest but for a shrug.
    changed = {".L": 0, ".R": 0}
    for side, found in measured.items():
        typical = np.median(np.array(list(found.values())), axis=0) \
            if len(found) >= ARM_MIN_FRAMES else None
        if typical is not None:
            found = {f: v for f, v in found.items()
                     if np.linalg.norm(v - typical) <= SHRUG * height}
        j = names.index(f"upper_arm{side}")
        for f, (centre, lateral) in lines.items():
            local = found.get(f, typical)
            if weights[f, j] <= 0 or local is None:
                continue
            targets[f, j] = centre + _chest_basis(axis[f], flip * lateral).T @ local
            changed[side] += 1
    return targets, changed


def _chest_basis(axis, left):
    """Rows: the body's left, forward-or-back and up (its trunk axis) directions."""
    return np.array([left, np.cross(axis, left), axis])


#: Deepest an elbow joint lies below the body's surface, in body heights: the elbow's own
#: radius (forearm 0.020-0.030 H at the elbow, :data:`core.synthetic.body.RANGES`) with the
#: upper arm's range on top (0.036 H at most): a target deeper than this is in the trunk.
ELBOW_DEPTH = 0.045


def elbows_from_arms(names, targets, weights, occupancies, height):
    """Elbow targets (``forearm.L/.R``) where the graph drew them into the trunk.

    With the shoulder (``upper_arm``) and the wrist (``hand``) in place, the elbow lies on the
    circle where the upper arm's and the forearm's spheres meet; of that circle the point
    farthest from the trunk's axis (hips -> neck) is the elbow's (it points away from the body
    as the arm bends). The two lengths are the medians over the frames whose elbow target lies
    no deeper than ``ELBOW_DEPTH`` (else Winter's 0.186 : 0.146 of the longest shoulder-wrist
    span). Elbow targets deeper than that are replaced.

    Returns a copy of ``targets`` and the number of frames changed per side.
    """
    needed = ("hips", "neck")
    if not all(n in names for n in needed) or occupancies is None:
        return targets, {}
    targets = np.array(targets, dtype=float)
    hips, neck = names.index("hips"), names.index("neck")
    changed = {}
    sides = []
    for side in (".L", ".R"):
        keys = [f"upper_arm{side}", f"forearm{side}", f"hand{side}"]
        if not all(k in names for k in keys):
            continue
        s, e, w = (names.index(k) for k in keys)
        seen = np.flatnonzero((weights[:, s] > 0) & (weights[:, e] > 0) & (weights[:, w] > 0))
        sides.append((side, s, e, w, seen))
    # Both elbows' depths with one distance field a frame (a side changes only its own
    # elbow's targets, so the other side's depths are the same before and after).
    depths = {side: np.full(len(targets), np.nan) for side, *_ in sides}
    for f, of_side in _frames_of_sides(sides):
        if occupancies[f] is not None:
            for side, _, e, _, _ in of_side:
                depths[side][f] = -float(occupancies[f].signed_distance(targets[f, e][None])[0])
            occupancies[f].release()
    for side, s, e, w, seen in sides:
        depth = depths[side]
        good = seen[np.nan_to_num(depth[seen], nan=np.inf) <= ELBOW_DEPTH * height]
        upper, lower = _arm_lengths(targets, good, seen, s, e, w)
        if upper is None:
            continue
        bad = seen[np.nan_to_num(depth[seen], nan=-np.inf) > ELBOW_DEPTH * height]
        for f in bad:
            targets[f, e] = _elbow_on_circle(targets[f, s], targets[f, w], upper, lower,
                                             targets[f, hips], targets[f, neck])
        changed[side] = int(len(bad))
    return targets, changed


def _elbow_on_circle(shoulder, wrist, upper, lower, hips, neck):
    """The point at ``upper`` from the shoulder and ``lower`` from the wrist farthest from the
    trunk's axis line (hips -> neck); on the line between them where the arm cannot reach."""
    v = wrist - shoulder
    d = float(np.linalg.norm(v))
    if d < 1e-9:
        return shoulder.copy()
    u = v / d
    if d >= upper + lower:
        return shoulder + upper * u
    x = (d * d + upper * upper - lower * lower) / (2.0 * d)
    r = np.sqrt(max(upper * upper - x * x, 0.0))
    centre = shoulder + x * u
    axis = neck - hips
    axis /= max(np.linalg.norm(axis), 1e-12)
    # away from the trunk's axis, across the arm
    out = centre - hips
    out = out - (out @ axis) * axis
    out = out - (out @ u) * u
    n = np.linalg.norm(out)
    if n < 1e-9:
        return centre
    return centre + r * out / n


#: Ray directions around the shoulder's side searched for a hanging arm's outer surface
#: (degrees): an arm against the trunk hangs at its side, swung forward or back by up to this.
ARM_FAN = np.radians(np.arange(-30.0, 30.1, 7.5))


def arms_from_surface(names, targets, weights, occupancies, height):
    """Elbow and wrist targets (``forearm``, ``hand``) of arms hanging against the trunk.

    Where an arm lies against the trunk the pERG has no branch for it, and the graph's elbow
    and wrist targets are drawn into the trunk; the arm's outer surface is still there. Going
    down the trunk from the (measured) shoulder, at each level the body's outermost surface on
    the shoulder's side (rays across the trunk's axis, ``ARM_FAN`` about the shoulder's
    direction) is the arm's; the arm's axis is ``UPPER_ARM_RADIUS`` inside it. The elbow is
    where that axis is the upper arm's length from the shoulder, the wrist the forearm's length
    further down (lengths as in :func:`elbows_from_arms`). Only frames whose elbow or wrist
    target lies deeper than ``ELBOW_DEPTH``, or nearer the trunk's axis than the measured one
    by more than the arm's width, are changed, and only where the axis stays at the shoulder's
    side (its axis no nearer the trunk's axis than the shoulder less an arm's radius) down to the
    wrist.
    The hand's tip keeps its target: the pERG often still has the hand's end below the hips.

    Returns a copy of ``targets`` and the number of frames changed per side.
    """
    if not all(n in names for n in ("hips", "neck")) or occupancies is None:
        return targets, {}
    targets = np.array(targets, dtype=float)
    hips, neck = names.index("hips"), names.index("neck")
    radius = UPPER_ARM_RADIUS * height
    changed = {}
    sides = []
    for side in (".L", ".R"):
        keys = [sided(stem, side) for stem in ("upper_arm",) + _DISTAL_ARM]
        if not all(k in names for k in keys):
            continue
        s, e, w, tip = (names.index(k) for k in keys)
        seen = np.flatnonzero((weights[:, s] > 0) & (weights[:, e] > 0) & (weights[:, w] > 0)
                              & (weights[:, hips] > 0) & (weights[:, neck] > 0))
        sides.append((side, s, e, w, seen))
    # Each pass takes both arms with one distance field a frame: a side changes only its own
    # elbow and wrist targets, which the other side does not read.
    deep = {side: {} for side, *_ in sides}
    for f, of_side in _frames_of_sides(sides):
        if occupancies[f] is not None:
            for side, _, e, w, _ in of_side:
                deep[side][f] = -occupancies[f].signed_distance(targets[f, [e, w]])
            occupancies[f].release()
    fitted = []
    for side, s, e, w, seen in sides:
        good = [f for f, d in deep[side].items() if np.all(d <= ELBOW_DEPTH * height)]
        upper, lower = _arm_lengths(targets, good, seen, s, e, w)
        if upper is not None:
            fitted.append((side, s, e, w, np.array(sorted(deep[side]), dtype=int), upper,
                           lower))
            changed[side] = 0
    for f, of_side in _frames_of_sides(fitted):
        for side, s, e, w, _, upper, lower in of_side:
            d = deep[side][f]
            found = _hanging_arm(occupancies[f], targets[f, s], targets[f, hips],
                                 targets[f, neck], upper, lower, radius)
            if found is None:
                continue
            # drawn in: deeper than an elbow can lie, or nearer the trunk's axis than the arm
            # the surface shows at the shoulder's side by more than the arm's width
            axis = targets[f, neck] - targets[f, hips]
            axis /= max(np.linalg.norm(axis), 1e-12)
            off = lambda p: np.linalg.norm(np.cross(p - targets[f, hips], axis))
            medial = any(off(targets[f, k]) < off(p) - 2.0 * radius
                         for k, p in zip((e, w), found))
            if np.all(d <= ELBOW_DEPTH * height) and not medial:
                continue
            targets[f, e], targets[f, w] = found
            changed[side] += 1
        occupancies[f].release()
    return targets, changed


def _frames_of_sides(sides):
    """``(frame, sides that take it)`` in ascending frame order, over the sides' frame lists
    (each side's fifth entry, ascending)."""
    frames = sorted({int(f) for side in sides for f in side[4]})
    members = [set(int(f) for f in side[4]) for side in sides]
    for f in frames:
        yield f, [side for side, m in zip(sides, members) if f in m]


def _arm_lengths(targets, good, seen, s, e, w):
    """Upper arm and forearm lengths: medians over ``good`` frames, else Winter's shares of the
    longest shoulder-wrist span over ``seen``."""
    if len(good) >= ARM_MIN_FRAMES:
        return (float(np.median(np.linalg.norm(targets[good, e] - targets[good, s], axis=1))),
                float(np.median(np.linalg.norm(targets[good, w] - targets[good, e], axis=1))))
    span = np.linalg.norm(targets[seen, w] - targets[seen, s], axis=1)
    if len(span) == 0:
        return None, None
    longest = float(np.percentile(span, ARM_PERCENTILE))
    reach = WINTER_ARM["upper_arm"] + WINTER_ARM["forearm"]
    return longest * WINTER_ARM["upper_arm"] / reach, longest * WINTER_ARM["forearm"] / reach


def _hanging_arm(occupancy, shoulder, hips, neck, upper, lower, radius):
    """(elbow, wrist) on the axis of an arm hanging against the trunk, or None
    (:func:`arms_from_surface`)."""
    axis = neck - hips
    axis /= max(np.linalg.norm(axis), 1e-12)
    base = hips + ((shoulder - hips) @ axis) * axis          # the trunk's axis at the shoulder
    out = shoulder - base
    width = float(np.linalg.norm(out))
    if width < 1e-9:
        return None
    out /= width
    other = np.cross(axis, out)
    dirs = np.cos(ARM_FAN)[:, None] * out + np.sin(ARM_FAN)[:, None] * other
    step = 0.5 * occupancy.pitch
    reach = width + 3.0 * radius
    radii = np.arange(0.0, reach + step, step)
    levels = np.arange(step, upper + lower + 2.0 * radius, step)
    centres = base - levels[:, None] * axis
    pts = centres[:, None, None, :] + dirs[None, :, None, :] * radii[None, None, :, None]
    inside = occupancy.contains(pts.reshape(-1, 3)).reshape(len(levels), len(dirs), len(radii))
    # the outermost inside point along each ray, the farthest over the fan
    last = np.where(inside.any(axis=2), radii[len(radii) - 1 - np.argmax(inside[:, :, ::-1],
                                                                           axis=2)], -np.inf)
    best = np.argmax(last, axis=1)
    rows = np.arange(len(levels))
    reach_at = last[rows, best]
    ok = reach_at >= width        # the axis (reach - radius) no nearer than width - radius
    stop = int(np.argmin(ok)) if not ok.all() else len(ok)
    if stop == 0:
        return None
    arm = centres[:stop] + (reach_at[:stop] - radius)[:, None] * dirs[best[:stop]]
    arm = np.vstack([shoulder, arm])
    elbow = _at_distance(arm, shoulder, upper)
    if elbow is None:
        return None
    k, point = elbow
    wrist = _at_distance(np.vstack([point, arm[k:]]), point, lower)
    if wrist is None:
        return None
    return point, wrist[1]


def _at_distance(polyline, origin, distance):
    """The first point along ``polyline`` (P, 3) at ``distance`` from ``origin`` (linear between
    its points), with the index of the point after it; None if it never gets that far."""
    d = np.linalg.norm(polyline - origin, axis=1)
    beyond = np.flatnonzero(d >= distance)
    if len(beyond) == 0 or beyond[0] == 0:
        return None
    k = int(beyond[0])
    a, b = d[k - 1], d[k]
    t = (distance - a) / (b - a) if b > a else 1.0
    return k, polyline[k - 1] + t * (polyline[k] - polyline[k - 1])


#: The arm joints below the shoulder, which follow it from side to side.
_DISTAL_ARM = ("forearm", "hand", "hand_end")


#: The legs' joints that swap sides together (``legs_follow_shoulders``).
_LEG = ("thigh", "shin", "foot", "toe", "toe_end")


def legs_follow_shoulders(names, targets, weights, runs, measured):
    """Swap the legs' sides in each run of frames whose hip joints lie the other way round
    from the shoulders measured on the surface.

    An interval names its legs from its own short stretch of motion, and a stride that parts
    the knees forward and back can name them the wrong way round while its arms come out
    right. The shoulders measured on the surface (:func:`shoulders_from_surface`) have one
    left and right for the whole sequence, and a spine does not twist by a right angle, so
    the hip joints' left-to-right line points the way the shoulders' does. A run (the frames
    one interval's model placed, ``runs``: lists of frame indices) whose frames with both
    shoulders ``measured`` (bool per frame) mostly disagree has its leg joints' targets and
    weights swapped, left for right.

    Returns copies of ``targets`` and ``weights`` and the number of runs swapped.
    """
    keys = ["upper_arm.L", "upper_arm.R", "thigh.L", "thigh.R"]
    if not all(k in names for k in keys):
        return targets, weights, 0
    targets, weights = np.array(targets, dtype=float), np.array(weights, dtype=float)
    sl, sr, hl, hr = (names.index(k) for k in keys)
    agree = np.einsum("fi,fi->f", targets[:, hl] - targets[:, hr],
                      targets[:, sl] - targets[:, sr])
    seen = np.asarray(measured, bool) & np.all(weights[:, [sl, sr, hl, hr]] > 0, axis=1) \
        & np.isfinite(agree)
    pairs = [(names.index(sided(stem, ".L")), names.index(sided(stem, ".R"))) for stem in _LEG
             if sided(stem, ".L") in names and sided(stem, ".R") in names]
    swapped = 0
    for run in runs:
        run = np.asarray(run, int)
        votes = agree[run][seen[run]]
        if len(votes) == 0 or np.sum(votes < 0) <= np.sum(votes > 0):
            continue
        for l, r in pairs:
            targets[run, l], targets[run, r] = targets[run, r].copy(), targets[run, l].copy()
            weights[run, l], weights[run, r] = weights[run, r].copy(), weights[run, l].copy()
        swapped += 1
    return targets, weights, swapped


def untangle_arms(names, targets, weights):
    """Per frame, give each shoulder the arm nearest it: swap the two arms' lower joints
    (``forearm``, ``hand``, ``hand_end``) where the sum of the shoulder-to-elbow and
    shoulder-to-wrist distances is shorter crossed. The shoulders' sides come from the legs
    (:func:`shoulders_from_surface`); an arm's own branch can have been named from shoulders
    drawn into the chest, on either side of it.

    Returns a copy of ``targets`` and ``weights`` and the number of frames swapped.
    """
    keys = [sided(stem, side) for stem in ("upper_arm",) + _DISTAL_ARM for side in (".L", ".R")]
    if not all(k in names for k in keys):
        return targets, weights, 0
    targets, weights = np.array(targets, dtype=float), np.array(weights, dtype=float)
    sl, sr = names.index("upper_arm.L"), names.index("upper_arm.R")
    pairs = [(names.index(sided(stem, ".L")), names.index(sided(stem, ".R")))
             for stem in _DISTAL_ARM]
    near = [pairs[0], pairs[1]]                    # elbow and wrist decide

    def cost(a, b):
        return sum(np.linalg.norm(targets[:, l] - targets[:, a], axis=1)
                   + np.linalg.norm(targets[:, r] - targets[:, b], axis=1) for l, r in near)

    swap = np.nan_to_num(cost(sr, sl), nan=np.inf) < np.nan_to_num(cost(sl, sr), nan=np.inf)
    for l, r in pairs:
        targets[swap, l], targets[swap, r] = targets[swap, r].copy(), targets[swap, l].copy()
        weights[swap, l], weights[swap, r] = weights[swap, r].copy(), weights[swap, l].copy()
    return targets, weights, int(np.count_nonzero(swap))

"""Names for retargeting and human template completion of a kinematic tree (after sec. 2.4-2.5).

The paper's integrated kinematic structure (sec. 2.4) is an unnamed tree of joints; the motion
of sec. 2.5 moves it over the whole sequence. An animator retargets through names, so this module
labels the tree:

- **Human** (five ends; short twigs such as thumbs are set aside first): the two ends lowest
  over the motion are the feet; of the three others the head is the one with the clearly
  shortest branch from where the three meet (else the one that rides highest and keeps its
  distance to the pelvis best); the two left are the hands. ``hips`` (the root) is where the
  paths between the feet and the head meet; the axial path ``hips -> head top`` carries the
  spine chain (``spine``, ``spine.001``, ...), ``neck``, ``head`` and ``head_end``; legs are
  ``thigh, shin, foot, toe`` + ``toe_end``, arms ``(shoulder), upper_arm, forearm, hand`` +
  ``hand_end``, with ``.L`` on the body's left.
- **Left and right** come from the facing direction, estimated from the motion: the feet point
  forward (the last leg segment's horizontal direction), else the knees bend forward and the
  elbows backward, else the direction of travel of the pelvis, else Blender's convention
  (facing -Y); a caller may pass the facing instead (:func:`core.kinematics.integrate.settle_naming` gives
  an interval without an anatomical cue its neighbour's). The lateral axis
  comes from the two hip joints (and the arms' from the shoulders) frame by frame, so a body
  that turns around keeps its labels.
- **Template completion**: each branch's joints are aligned to a human template by their path
  distance from the branch's tip (the extremity, the best-located point), in units of the body
  height estimated from the axial and leg paths, by a monotone dynamic-programming alignment
  (match cost the distance difference, fixed costs for extra and missing joints, a window
  around each template joint). Template joints that motion could not find (e.g. a wrist that
  never bends) are inserted along the branch at the template's distance from the next found
  joint towards the tip (squeezed in when the found segment is shorter), so a human always has
  the 22 scored joints of DESIGN.md. The arm's template is warped (:func:`template_warp`)
  through what this body shows: the elbow where the motion shows it (the hinge nearest the
  hand that bends through a wide range, :func:`elbow_of`), else the sequence's elbow, and the
  shoulder at the arm's length measured on the shape (:mod:`core.human.limbs`), so a short or long
  arm is named in its own proportions rather than the table's. An arm joint that hardly bends
  near the hand is weak evidence: it takes a role only near the template's place. Segment
  proportions follow Winter's anthropometric table, as in ``core.synthetic.body``: thigh 0.245 H, shin
  0.246 H, upper arm 0.186 H, forearm 0.146 H, hand 0.108 H, head 0.12 H, neck 0.05 H. Found
  joints are never moved or dropped; those the template has no place for keep numbered names
  (``forearm.L.001``). An arm whose trunk junction lies far from the chest (a graph split near
  the pelvis) hangs from the chest joint instead.
- **Auto** (other bodies): the root is the junction nearest to all ends, the junctions' subtree
  is the spine chain, every branch is a ``limb_N`` chain (``limb_N``, ``limb_N.001``, ...,
  ``limb_N_end``); limbs that mirror each other across the sagittal plane share ``N`` with
  ``.L``/``.R``.

Joints are named after the bone that starts at them; a leaf tip is ``<branch bone>_end``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .axial import segment_at
from ..errors import InputError

__all__ = ["NamedSkeleton", "name_joints", "complete_branch", "align_to_template",
           "estimate_facing", "TEMPLATES"]

#: Human branch templates: (name, distance from the branch tip in body heights, missing cost,
#: optional) from the tip inwards; the last entry is the attachment on the trunk (not named here).
TEMPLATES = {
    "head": [("head", 0.12, 0.05, False), ("neck", 0.17, 0.05, False),
             ("spine.001", 0.26, 0.05, False), ("spine", 0.35, 0.05, False),
             ("hips", 0.43, 0.0, False)],
    "leg": [("toe", 0.037, 0.05, False), ("foot", 0.115, 0.05, False),
            ("shin", 0.361, 0.05, False), ("thigh", 0.606, 0.05, False),
            ("hips", 0.674, 0.0, False)],
    "arm": [("hand", 0.108, 0.05, False), ("forearm", 0.254, 0.05, False),
            ("upper_arm", 0.44, 0.05, False), ("shoulder", 0.54, 0.0, True),
            ("chest", 0.6226, 0.0, False)],
}
#: Tip names of the branches.
TIPS = {"head": "head_end", "leg": "toe_end", "arm": "hand_end"}
#: Path lengths hips -> head top and hips -> toe tip, in body heights.
_AXIAL_H, _LEG_H = 0.43, 0.674
_EXTRA_COST = 0.08
#: Range of a limb's scale relative to the body height that an anchored joint may set.
_ANCHOR_SCALE = (0.6, 1.4)
#: Least bend range (degrees, 5th to 95th percentile over the motion) of an elbow.
_ELBOW_BEND = 25.0
#: Bend range (degrees) below which a found arm joint is weak evidence of an articulation.
_STILL_BEND = 10.0
#: Fraction of the farthest template joint's distance from the tip within which joints are
#: taken for hinges (:func:`complete_branch`).
_HINGE_ZONE = 0.85
#: Distances from the hand's tip (in body heights) within which an elbow is looked for.
_ELBOW_WINDOW = (0.14, 0.30)
#: The same as shares of the arm's length from the tip to the shoulder (Winter's elbow: 0.58;
#: the CMU skeletons': 0.51); a folded arm's path cuts the elbow's corner, shortening both.
_ELBOW_SHARE = (0.35, 0.68)
#: Shares of the leg's path (its attachment on the trunk to the toe's tip) within which a knee
#: is looked for: Winter's knee lies 0.361 H from the toe's tip, 0.54 of the way from the tip
#: to the hips (0.674 H) and 0.58 of it to a crotch 0.05 H lower; the ankle (0.17) and the hip
#: joint (0.90) lie well outside.
_KNEE_SHARE = (0.40, 0.72)


@dataclass
class NamedSkeleton:
    """A named, re-rooted joint tree, possibly with inserted template joints.

    Output joint ``k`` lies at ``(1 - t[k]) * X[u[k]] + t[k] * X[v[k]]`` of the input joints
    ``X``; found joints have ``u == v == source`` and ``t == 0``.

    Attributes
    ----------
    names : list of str
    parents : (K,) int array
        Parent of each output joint, -1 for the root; parents come before their children.
    source : (K,) int array
        Input joint of each output joint, -1 for an inserted one.
    u, v : (K,) int arrays
    t : (K,) float array
    mode : str
        ``"human"`` or ``"auto"`` (human falls back to auto when the tree has not five ends).
    facing : (3,) array
        Mean forward direction of the body (horizontal, unit).
    left : (3,) array
        The body's left, ``cross(up, facing)``.
    up : (3,) array
    branches : dict
        Branch name (``"axial"``, ``"leg.L"``, ``"arm.R"``, ``"limb_0.L"``, ...) -> output joint
        indices from the attachment outwards (attachment excluded, tip included).
    height : float
        Body height estimated from the tree (human) or the rest pose's extent (auto).
    facing_cue : str
        What decided the facing: ``"feet"``, ``"travel"``, ``"given"`` or ``"default"``.
    elbows : dict
        Side -> the elbow's distance from the hand's tip along the arm (metres) where this
        motion shows the elbow (:func:`elbow_of`).
    """

    names: list
    parents: np.ndarray
    source: np.ndarray
    u: np.ndarray
    v: np.ndarray
    t: np.ndarray
    mode: str
    facing: np.ndarray
    left: np.ndarray
    up: np.ndarray
    branches: dict = field(default_factory=dict)
    height: float = 0.0
    facing_cue: str = "default"
    elbows: dict = field(default_factory=dict)

    @property
    def inserted(self) -> np.ndarray:
        """Bool mask of the joints inserted by template completion."""
        return self.source < 0

    def positions(self, X) -> np.ndarray:
        """Output joint positions from input ones: (..., J, 3) -> (..., K, 3)."""
        X = np.asarray(X, dtype=float)
        t = self.t[:, None]
        return (1.0 - t) * X[..., self.u, :] + t * X[..., self.v, :]

    def weights(self, W) -> np.ndarray:
        """Output confidences from input ones (an inserted joint: the smaller of its two)."""
        W = np.asarray(W, dtype=float)
        return np.minimum(W[..., self.u], W[..., self.v])

    def index(self, name: str) -> int:
        return self.names.index(name)


# ---------------------------------------------------------------------------------------------
# tree helpers


def _adjacency(parents):
    adj = [[] for _ in range(len(parents))]
    for j, p in enumerate(parents):
        if p >= 0:
            adj[j].append(int(p))
            adj[int(p)].append(j)
    return adj


def _bfs(adj, src):
    prev = {src: -1}
    q = deque([src])
    while q:
        a = q.popleft()
        for b in adj[a]:
            if b not in prev:
                prev[b] = a
                q.append(b)
    return prev


def _path(adj, a, b):
    prev = _bfs(adj, a)
    out = [b]
    while out[-1] != a:
        out.append(prev[out[-1]])
    return out[::-1]


def _arc(X, path, links=None):
    """Cumulative arc lengths (len(path),) along a path of joint indices.

    ``links`` optionally maps a tree edge ``(min(a, b), max(a, b))`` to its length along the
    body (the pERG path between the two joints), which a bent limb's straight line cuts short.
    """
    if len(path) < 2:
        return np.zeros(len(path))
    seg = np.linalg.norm(np.diff(X[path], axis=0), axis=-1)
    if links:
        seg = np.array([max(d, links.get((min(a, b), max(a, b)), 0.0))
                        for d, a, b in zip(seg, path[:-1], path[1:])])
    return np.concatenate([[0.0], np.cumsum(seg)])


def _horizontal(v, up):
    return v - np.sum(v * up, -1, keepdims=True) * up


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


# ---------------------------------------------------------------------------------------------
# template alignment and completion


def _window(d):
    """Largest deviation (in H) at which a found joint may take a template joint at distance d
    from the tip: a joint a few centimetres from a hand's tip is no wrist."""
    return max(0.6 * d, 0.06)


def align_to_template(dists, template, extra_cost=_EXTRA_COST):
    """Monotone alignment of a branch's interior joints to its template joints.

    Parameters
    ----------
    dists : (n,) array
        Path distance of each interior joint (attachment and tip excluded) from the tip, in body
        heights, ordered from the attachment towards the tip (decreasing).
    template : list of (name, distance, missing_cost, optional)
        Interior template joints in the same order (attachment side first).
    extra_cost : float or (n,) array
        Cost of leaving a found joint unmatched (per joint, or one for all). A found joint may
        take a template joint only within ``max(0.6 d, 0.06)`` of its distance ``d`` from the
        tip.

    Returns
    -------
    match : list of int
        For each found joint, the template index it takes, or -1 (an extra joint).
    """
    n, m = len(dists), len(template)
    extra_cost = np.broadcast_to(np.asarray(extra_cost, float), (n,))
    D = np.full((n + 1, m + 1), np.inf)
    back = np.zeros((n + 1, m + 1), dtype=int)
    D[0, 0] = 0.0
    for i in range(n + 1):
        for k in range(m + 1):
            if i == 0 and k == 0:
                continue
            best, arg = np.inf, 0
            if i > 0 and k > 0:
                dev = abs(dists[i - 1] - template[k - 1][1])
                c = D[i - 1, k - 1] + dev
                if dev <= _window(template[k - 1][1]) and c < best:
                    best, arg = c, 1
            if i > 0:
                c = D[i - 1, k] + extra_cost[i - 1]
                if c < best:
                    best, arg = c, 2
            if k > 0:
                c = D[i, k - 1] + template[k - 1][2]
                if c < best:
                    best, arg = c, 3
            D[i, k], back[i, k] = best, arg
    match = [-1] * n
    i, k = n, m
    while i > 0 or k > 0:
        a = back[i, k]
        if a == 1:
            match[i - 1] = k - 1
            i, k = i - 1, k - 1
        elif a == 2:
            i -= 1
        else:
            k -= 1
    return match


def template_warp(template, anchors, height):
    """The map from template distances (body heights from the tip) to this body's, through
    the ``anchors`` (template name -> metres from the tip): piecewise linear, each anchor's
    scale clipped to ``_ANCHOR_SCALE``, beyond the last anchor at its scale. An anchor that
    would leave the segment below it less than half its template length (at the scale below)
    is dropped; the one nearer the tip is kept (the elbow, found by motion, before a measured
    shoulder)."""
    knots_t, knots_b = [0.0], [0.0]
    for name, d, *_ in sorted(template, key=lambda entry: entry[1]):
        if name not in anchors or d <= 0:
            continue
        b = d * float(np.clip(anchors[name] / height / d, *_ANCHOR_SCALE))
        scale_below = knots_b[-1] / knots_t[-1] if len(knots_t) > 1 else 1.0
        if b - knots_b[-1] >= 0.5 * (d - knots_t[-1]) * scale_below:
            knots_t.append(d)
            knots_b.append(b)
    scale = knots_b[-1] / knots_t[-1] if len(knots_t) > 1 else 1.0

    def warp(d):
        if d <= knots_t[-1]:
            return float(np.interp(d, knots_t, knots_b))
        return knots_b[-1] + (d - knots_t[-1]) * scale
    return warp


def complete_branch(X, chain, kind, height, side="", links=None, anchors=None, bends=None,
                    weak_bend=None):
    """Name one branch and insert the template joints that motion did not find.

    Parameters
    ----------
    X : (J, 3) array
        Rest positions of the input joints.
    chain : list of int
        Input joints from the attachment on the trunk (first) to the tip (last).
    kind : str
        ``"head"`` (the axial path hips -> head top), ``"leg"`` or ``"arm"``.
    height : float
        Body height H (template distances are fractions of it).
    side : str
        ``".L"``, ``".R"`` or ``""``, appended to the names.
    links : dict, optional
        Lengths along the body of the tree's edges (see :func:`name_joints`).
    anchors : dict, optional
        Template name -> this body's distance of that joint from the tip (metres along the
        branch), where the motion (the elbow, :func:`elbow_of`) or the shape (the shoulder,
        :mod:`core.human.limbs`) settled it: the template is warped piecewise linearly through these
        distances, so the other joints are placed in this body's proportions of them.
    bends : (len(chain) - 2,) array, optional
        Bend range of each interior joint over the motion (:func:`bend_ranges`). A joint that
        hardly bends (below ``_STILL_BEND`` degrees) nearer the tip than the hinges' zone
        (``_HINGE_ZONE`` of the farthest template joint's distance: elbow and wrist, whose
        flexion is a bend, not the shoulder, whose swing need not be) is weak evidence of an
        articulation: it takes a template role only near the template's place (its cost of
        staying unmatched is nil), otherwise it keeps a numbered name and the template's joint
        is inserted.
    weak_bend : float, optional
        Hinge-zone joints bending less than this (degrees) take no role at all: where the
        sequence knows this arm's elbow (``anchors``) and this motion shows no elbow, a cut the
        clustering made in a still forearm says nothing the anchors do not.

    Returns
    -------
    list of (name, u, v, t)
        Output joints from the attachment's first child to the tip: found joints as
        ``(name, j, j, 0.0)``, inserted ones between input joints ``u`` (attachment side) and
        ``v`` at fraction ``t``.
    """
    if kind not in TEMPLATES:
        raise InputError(f"kind: unknown branch kind {kind!r}")
    tpl = TEMPLATES[kind][:-1][::-1]               # interior, attachment side first
    attach_d = TEMPLATES[kind][-1][1]
    chain = list(chain)
    arc = _arc(X, chain, links)
    total = arc[-1]
    if anchors:
        # this limb's proportions; a found joint above the upper arm is the shoulder (the
        # clavicle's start barely moves on its own)
        warp = template_warp(TEMPLATES[kind], anchors, height)
        tpl = [(name, warp(d), cost, optional) for name, d, cost, optional in tpl
               if not optional]
        attach_d = warp(attach_d)
    from_tip = (total - arc) / height              # distance from the tip in H
    interior = list(range(1, len(chain) - 1))
    extra = np.full(len(interior), _EXTRA_COST)
    weak = np.zeros(len(interior), bool)
    if bends is not None:
        # hinges (elbow, wrist) show in the bend; a ball joint's swing (the shoulder) need not
        hinge = from_tip[interior] < _HINGE_ZONE * max(d for name, d, *_ in tpl)
        bends = np.asarray(bends, float)
        extra[(bends < _STILL_BEND) & hinge] = 0.0
        if weak_bend is not None:
            weak = (bends < weak_bend) & hinge
    match = np.full(len(interior), -1)
    strong = np.nonzero(~weak)[0]
    match[strong] = align_to_template(from_tip[interior][strong], tpl, extra[strong])
    # fixed points: (chain position, template distance)
    fixed = [(0, attach_d)] + [(i, tpl[mk][1]) for i, mk in zip(interior, match) if mk >= 0] \
        + [(len(chain) - 1, 0.0)]
    matched = {mk for mk in match if mk >= 0}
    entries = []      # (sort key = distance from tip in metres, name, u, v, t, found)
    for i, mk in zip(interior, match):
        entries.append([total - arc[i], tpl[mk][0] if mk >= 0 else None, chain[i], chain[i], 0.0])
    # missing template joints, grouped by their bracketing fixed points
    groups = {}
    for k, (name, d_t, _, optional) in enumerate(tpl):
        if k in matched or optional:
            continue
        # a on the attachment side (template distance > d_t), b on the tip side
        a = max((an for an in fixed if an[1] > d_t), key=lambda an: an[0])
        b = min((an for an in fixed if an[1] < d_t and an[0] > a[0]), key=lambda an: an[0])
        groups.setdefault((a, b), []).append((name, d_t))
    for (a, b), missing in groups.items():
        ia, ib = a[0], b[0]
        span = arc[ib] - arc[ia]
        # the template's distance from the found joint on the tip side (tip-anchored, in this
        # body's height); squeezed in proportionally when the attachment side is nearer
        deltas = np.array([(d_t - b[1]) * height for _, d_t in missing])   # from b towards a
        limit = (0.9 if ia == 0 else 0.8) * span
        if deltas.max() > limit:
            deltas *= limit / deltas.max()
        for (name, _), delta in zip(missing, deltas):
            pos = arc[ib] - delta                                         # arc position on chain
            e, tt = segment_at(arc, pos)
            entries.append([total - pos, name, chain[e], chain[e + 1], tt])
    entries.sort(key=lambda en: -en[0])
    out = []
    prev_name, count = None, 0
    used = {en[1] for en in entries if en[1] is not None}
    for _, name, u, v, tt in entries:
        if name is None:
            if prev_name is None:
                # extra joints before the first template joint (near the trunk)
                prev_name = {"arm": "shoulder", "leg": "pelvis", "head": "spine"}[kind]
                count = 0 if prev_name not in used else 1
            else:
                count += 1
            name = prev_name + side if count == 0 else f"{prev_name}{side}.{count:03d}"
        else:
            prev_name, count = name, 0
            name = name + side
        out.append((name, u, v, tt))
    out.append((TIPS[kind] if not side else TIPS[kind].split("_")[0] + side + "_end",
                chain[-1], chain[-1], 0.0))
    if kind == "head":
        out = _rename_axial(out)
    return out


def bend_ranges(P, chain) -> np.ndarray:
    """Bend range (degrees) of each interior joint of a chain over the motion: the angle
    between the segment into the joint and the segment out of it, 5th to 95th percentile."""
    chain = list(chain)
    out = np.zeros(max(len(chain) - 2, 0))
    for i in range(1, len(chain) - 1):
        a = P[:, chain[i]] - P[:, chain[i - 1]]
        b = P[:, chain[i + 1]] - P[:, chain[i]]
        cos = np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1)
                                             * np.linalg.norm(b, axis=-1), 1e-12)
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        out[i - 1] = np.percentile(angle, 95) - np.percentile(angle, 5)
    return out


def elbow_of(P, X, chain, height, links=None, arm_length=None):
    """Chain position of the arm's elbow, or None: the joint that bends the most.

    Of the arm's joints found by motion, the elbow bends through the widest range
    (:func:`bend_ranges`). Only joints at an elbow's distance from the hand's tip compete
    (``_ELBOW_WINDOW``: the wrist is nearer, the shoulder farther, in Winter's proportions and
    in the CMU skeletons' alike; ``_ELBOW_SHARE`` of the arm's length where the body's arm is
    measured, ``arm_length`` in metres from the tip to the shoulder), and the bend must span at
    least ``_ELBOW_BEND`` degrees: an arm that hardly bends settles nothing.
    """
    chain = list(chain)
    if len(P) < 3 or len(chain) < 3:
        return None
    arc = _arc(X, chain, links)
    window = _ELBOW_WINDOW if not arm_length else \
        tuple(share * arm_length / height for share in _ELBOW_SHARE)
    return _most_bent(P, chain, (arc[-1] - arc) / height, window)


def _most_bent(P, chain, place, window):
    """Of a chain's interior joints whose ``place`` (one value per chain position) lies in
    ``window``, the one that bends through the widest range (:func:`bend_ranges`); None when
    none does or the widest spans less than ``_ELBOW_BEND`` degrees."""
    bends = bend_ranges(P, chain)
    spreads = {i: bends[i - 1] for i in range(1, len(chain) - 1)
               if window[0] <= place[i] <= window[1]}
    if not spreads or max(spreads.values()) < _ELBOW_BEND:
        return None
    return max(spreads, key=spreads.get)


def knee_of(P, X, chain):
    """Chain position of the leg's knee, or None: of the leg's joints found by motion within
    ``_KNEE_SHARE`` of its path from the toe's tip, the one that bends through the widest range
    (:func:`bend_ranges`), at least ``_ELBOW_BEND`` degrees (a leg that hardly bends settles
    nothing). A full thigh that deforms as it swings can give the clustering a cut of its own;
    the template's distances alone would then name that cut the knee."""
    chain = list(chain)
    if len(P) < 3 or len(chain) < 3:
        return None
    arc = _arc(X, chain)
    return _most_bent(P, chain, (arc[-1] - arc) / max(arc[-1], 1e-12), _KNEE_SHARE)


def _rename_axial(out):
    """The axial chain: everything before the neck is the spine chain, numbered in order."""
    names = [o[0] for o in out]
    neck = names.index("neck") if "neck" in names else len(out) - 1
    res = []
    for i, (name, u, v, t) in enumerate(out):
        if i < neck:
            name = "spine" if i == 0 else f"spine.{i:03d}"
        res.append((name, u, v, t))
    return res


# ---------------------------------------------------------------------------------------------
# facing


def _bend(P, chain, up):
    """Horizontal offset (F, 3) of a chain's most bent interior joint from its end-to-end line."""
    a, b = P[:, chain[0]], P[:, chain[-1]]
    u = _unit(b - a)
    inner = P[:, chain[1:-1]] - a[:, None]
    dev = inner - np.sum(inner * u[:, None], -1, keepdims=True) * u[:, None]
    k = int(np.argmax(np.linalg.norm(dev, axis=-1).mean(0)))
    return _horizontal(dev[:, k], up)


def estimate_facing(P, up, lateral_a, lateral_b, feet=(), root=None, length=1.0, knees=(),
                    elbows=()):
    """Per-frame forward directions and the cue that decided their sign.

    Parameters
    ----------
    P : (F, J, 3) array
        Joint positions over the motion.
    up : (3,) array
    lateral_a, lateral_b : list of int
        Joints of the two sides (e.g. the two legs); ``a`` is on the left iff the returned
        ``a_is_left`` is True.
    feet : list of (int, int)
        (joint before the tip, tip) per leg: their horizontal direction points forward (used
        only where that segment lies rather flat, i.e. is a foot).
    root : int, optional
        Joint whose travel decides when neither feet nor knees do.
    knees, elbows : lists of joint chains
        Leg chains (hip to tip) whose bend points forward and arm chains (shoulder to tip) whose
        bend points backward: they decide when the feet do not.
    length : float
        Body scale (for the strength thresholds).

    Returns
    -------
    forward : (F, 3) array
        Unit horizontal forward direction per frame.
    a_is_left : bool
    cue : str
        ``"feet"``, ``"knees"``, ``"travel"`` or ``"default"``.
    """
    up = _unit(np.asarray(up, dtype=float))
    lat = _horizontal(P[:, lateral_a].mean(1) - P[:, lateral_b].mean(1), up)
    n = _unit(np.cross(lat, up))                              # forward iff a is left
    F = len(P)
    sign, cue = 0.0, "default"
    # a foot is the last segment only when it lies rather flat (not a shin ending at the ankle)
    feet = [(prev, tip) for prev, tip in feet
            if np.mean(np.linalg.norm(_horizontal(P[:, tip] - P[:, prev], up), axis=-1)
                       / np.maximum(np.linalg.norm(P[:, tip] - P[:, prev], axis=-1), 1e-12)) > 0.5]
    if feet:
        fv = sum(_horizontal(P[:, tip] - P[:, prev], up) for prev, tip in feet)
        mag = np.linalg.norm(fv, axis=-1)
        e = float(np.sum(fv * n))
        if mag.mean() > 0.05 * length and abs(e) > 0.3 * mag.sum():
            sign, cue = np.sign(e), "feet"
    if sign == 0:
        bv = np.zeros((F, 3))
        for ch in knees:
            if len(ch) >= 3:
                bv += _bend(P, ch, up)
        for ch in elbows:
            if len(ch) >= 3:
                bv -= _bend(P, ch, up)
        mag = np.linalg.norm(bv, axis=-1)
        e = float(np.sum(bv * n))
        if mag.mean() > 0.03 * length and abs(e) > 0.3 * mag.sum():
            sign, cue = np.sign(e), "knees"
    if sign == 0 and root is not None and F > 1:
        vel = _horizontal(np.gradient(P[:, root], axis=0), up)
        mag = np.linalg.norm(vel, axis=-1)
        e = float(np.sum(vel * n))
        if mag.sum() > 0.1 * length and abs(e) > 0.3 * mag.sum():
            sign, cue = np.sign(e), "travel"
    if sign == 0:
        # Blender's convention: the body faces -Y
        default = _unit(_horizontal(np.array([0.0, -1.0, 0.0]), up))
        if np.linalg.norm(default) < 0.5:
            default = _unit(_horizontal(np.array([1.0, 0.0, 0.0]), up))
        e = float(np.sum(n @ default))
        sign = np.sign(e) if e != 0 else 1.0
    return sign * n, bool(sign > 0), cue


# ---------------------------------------------------------------------------------------------
# labelling


def _leaves(adj):
    return [j for j, a in enumerate(adj) if len(a) == 1]


def _classify_human(adj, X, P, up, ends):
    """(head, [foot, foot], [hand, hand]) by geometry over the motion."""
    h = np.einsum("fja,a->fj", P, up).mean(0)
    order = sorted(ends, key=lambda e: h[e])
    feet = order[:2]
    rest = order[2:]
    scores = {}
    for c in rest:
        hips = _median(adj, feet[0], feet[1], c)
        dist = np.linalg.norm(P[:, c] - P[:, hips], axis=-1)
        rel = (P[:, c] - P[:, hips]) @ up
        scores[c] = rel.mean() - 2.0 * dist.std()
    # the head's branch (from where the three upper branches meet) is much shorter than an arm
    m = _median(adj, *rest)
    blen = {c: _arc(X, _path(adj, m, c))[-1] for c in rest}
    by_len = sorted(rest, key=lambda c: blen[c])
    # ... but only if it rises from there: where the arms lie against a fuller trunk the
    # graph splits them off near the pelvis, and a hanging hand is then the short branch.
    # The neck flexes at most about 60 degrees from the trunk's axis in upright motion,
    # so the head's branch points at least 30 degrees above the horizontal on average.
    rise = _elevation(P[:, by_len[0]] - P[:, m], up)
    if blen[by_len[0]] < 0.75 * blen[by_len[1]] and rise > 0.5:
        head = by_len[0]
    else:
        head = max(rest, key=lambda c: scores[c])
    hands = [c for c in rest if c != head]
    return head, feet, hands


def _elevation(v, up) -> float:
    """Mean over frames of the sine of the angle between ``v`` (F, 3) and the horizontal."""
    norm = np.linalg.norm(v, axis=-1)
    ok = norm > 0
    if not ok.any():
        return 0.0
    return float(np.mean((v[ok] @ up) / norm[ok]))


def _median(adj, a, b, c):
    pab, pac, pbc = set(_path(adj, a, b)), set(_path(adj, a, c)), set(_path(adj, b, c))
    common = pab & pac & pbc
    return next(iter(common))


def name_joints(parents, rest, positions=None, mode="human", roles=None, up=(0.0, 0.0, 1.0),
                facing=None, links=None, arm=None) -> NamedSkeleton:
    """Label a joint tree for retargeting, completing a human one from the template.

    Parameters
    ----------
    parents : (J,) ints
        Joint tree (any root, -1 for it).
    rest : (J, 3) array
        Rest pose (template distances and insertion fractions are measured on it).
    positions : (F, J, 3) array, optional
        The motion (facing, foot/head classification); default the rest pose alone.
    mode : str
        ``"human"`` or ``"auto"``.
    roles : dict, optional
        End joint -> ``"head"``, ``"arm"`` or ``"leg"`` (overrides the geometric classification).
    up : 3-vector
        The up axis (Z).
    facing : 3-vector, optional
        Force the forward direction instead of estimating it.
    links : dict, optional
        ``(min(a, b), max(a, b)) -> length`` of tree edges measured along the body (the pERG
        path between the joints); template distances are then measured along the limb, not on
        the straight line that a bent arm or a foot's corner cuts short. Default: straight.
    arm : dict, optional
        The body's arm measured over the whole sequence: arm template name -> metres from the
        hand's tip along the arm (``upper_arm``: the shoulder, from the shape,
        :func:`core.human.limbs.arm_length`; ``forearm``: the elbow, from the intervals whose motion
        shows it). The arms' templates are warped to it, so a short or long arm is named in
        its own proportions; an elbow this motion shows (:func:`elbow_of`) overrides
        ``forearm``.
    Returns
    -------
    NamedSkeleton

    Raises
    ------
    InputError
        Shapes that do not match, or a mode other than human/auto.
    """
    parents = np.asarray(parents, dtype=int)
    X = np.asarray(rest, dtype=float)
    J = len(parents)
    if X.shape != (J, 3):
        raise InputError(f"rest: expected shape ({J}, 3), got {X.shape}")
    P = X[None] if positions is None else np.asarray(positions, dtype=float)
    if P.ndim != 3 or P.shape[1:] != (J, 3):
        raise InputError(f"positions: expected shape (frames, {J}, 3), got {P.shape}")
    if mode not in ("human", "auto"):
        raise InputError(f"topology: expected 'human' or 'auto', got {mode!r}")
    if np.sum(parents < 0) != 1:
        raise InputError("parents: expected exactly one root (-1)")
    up = _unit(np.asarray(up, dtype=float))
    adj = _adjacency(parents)
    ends = _leaves(adj)
    if J < 2:
        raise InputError("parents: a tree needs at least two joints")
    if mode == "human":
        human = _human_roles(adj, X, P, up, ends, roles)
        if human is not None:
            return _name_human(adj, X, P, up, human, facing, links, arm)
    return _name_auto(adj, X, P, up, ends, facing)


def _human_roles(adj, X, P, up, ends, roles):
    if roles:
        heads = [e for e, r in roles.items() if r == "head"]
        legs = [e for e, r in roles.items() if r == "leg"]
        arms = [e for e, r in roles.items() if r == "arm"]
        if len(heads) != 1 or len(legs) != 2 or len(arms) != 2:
            raise InputError("ends: human roles need one head, two arms and two legs")
        return heads[0], legs, arms
    if len(ends) < 5:
        return None
    if len(ends) > 5:
        ends = _main_ends(adj, X, ends, 5)
        if len(ends) != 5:
            return None
    return _classify_human(adj, X, P, up, ends)


def _name_human(adj, X, P, up, roles, facing, links=None, arm=None):
    head, feet, hands = roles
    hips = _median(adj, feet[0], feet[1], head)
    axial = _path(adj, hips, head)
    axial_set = set(axial)
    legs = [_path(adj, hips, f) for f in feet]
    arm_paths = []
    for hnd in hands:
        full = _path(adj, hnd, hips)
        k = next(i for i, n in enumerate(full) if n in axial_set)
        arm_paths.append(full[:k + 1][::-1])         # attachment first
    # nodes both arms share before the trunk: attach the arms at their fork
    shared = set(arm_paths[0][1:]) & set(arm_paths[1][1:])
    arms = []
    for p in arm_paths:
        k = max([i for i, n in enumerate(p) if n in shared], default=0)
        arms.append(p[k:])
    axial_arc = _arc(X, axial)[-1]
    leg_arc = np.mean([_arc(X, lg)[-1] for lg in legs])
    H = (axial_arc + leg_arc) / (_AXIAL_H + _LEG_H)
    if H <= 0:
        raise InputError("rest: the skeleton has no extent")
    # sides
    # the lateral axis from the hip joints (the legs' first joints) when there are any: a
    # stride parts the knees and feet forward and back, not sideways
    lat = [lg[1:2] if len(lg) > 2 else lg[1:] for lg in legs]
    if facing is not None:
        fwd = np.repeat(_unit(_horizontal(np.asarray(facing, float), up))[None], len(P), 0)
        n = _unit(np.cross(_horizontal(P[:, lat[0]].mean(1) - P[:, lat[1]].mean(1), up), up))
        a_left, cue = bool(np.sum(fwd * n) > 0), "given"
    else:
        fwd, a_left, cue = estimate_facing(P, up, lat[0], lat[1],
                                           feet=[(lg[-2], lg[-1]) for lg in legs], root=hips,
                                           length=leg_arc,
                                           knees=[lg[1:] if len(lg) > 3 else lg for lg in legs],
                                           elbows=[a[1:] if len(a) > 3 else a for a in arms])
    if not a_left:
        legs = legs[::-1]
    left_f = np.cross(up, fwd)
    base = [a[1:3] for a in arms]
    lat = P[:, base[0]].mean(1) - P[:, base[1]].mean(1)
    if np.sum(lat * left_f) < 0:
        arms = arms[::-1]
    # build the output
    groups = [("axial", "head", axial, ""), ("leg.L", "leg", legs[0], ".L"),
              ("leg.R", "leg", legs[1], ".R"), ("arm.L", "arm", arms[0], ".L"),
              ("arm.R", "arm", arms[1], ".R")]
    out_names, out_u, out_v, out_t, out_par = ["hips"], [hips], [hips], [0.0], [-1]
    at = {hips: 0}                    # input joint -> output index (found joints)
    branches = {}
    elbows = {}
    # nodes outside every branch (shared arm nodes before the fork): after the axial chain
    pending_other = sorted(shared)
    for gname, kind, chain, side in groups:
        if gname.startswith("arm") and pending_other:
            pending_other = _add_other(adj, pending_other, at, out_names, out_u, out_v, out_t,
                                       out_par)
        # a bent arm's straight line cuts its length short; trunk and legs keep their lines
        limb_links = links if kind == "arm" else None
        anchors, bends, weak_bend = {}, None, None
        if kind == "arm":
            anchors = dict(arm or {})
            elbow = elbow_of(P, X, chain, H, limb_links, anchors.get("upper_arm"))
            if elbow is not None:
                arc = _arc(X, chain, limb_links)
                anchors["forearm"] = elbows[side] = float(arc[-1] - arc[elbow])
            elif "forearm" in anchors:
                weak_bend = _ELBOW_BEND         # the sequence's elbow, not this motion's
            if len(P) >= 3:
                bends = bend_ranges(P, chain)
        elif kind == "leg":
            knee = knee_of(P, X, chain)           # along the leg's own line, as below
            if knee is not None:
                arc = _arc(X, chain)
                anchors["shin"] = float(arc[-1] - arc[knee])
        entries = complete_branch(X, chain, kind, H, side, limb_links, anchors, bends,
                                  weak_bend)
        parent = at[chain[0]]
        if kind == "arm" and chain[0] in axial_set:
            parent = _shoulder_attachment(parent, branches["axial"], out_u, out_v, out_t, X,
                                          head, H)
        idx = []
        for name, u, v, t in entries:
            out_names.append(name)
            out_u.append(u)
            out_v.append(v)
            out_t.append(t)
            out_par.append(parent)
            parent = len(out_names) - 1
            if u == v:
                at[u] = parent
            idx.append(parent)
        branches[gname] = idx
    # side branches pruned from the five main ones (e.g. a thumb): named after their joint
    rest_nodes = [n for n in range(len(adj)) if n not in at]
    for n in _side_order(adj, rest_nodes, at):
        p = next(m for m in adj[n] if m in at)
        base = out_names[at[p]].replace("_end", "") + ".extra"
        leaf = len(adj[n]) == 1
        k = sum(1 for nm in out_names if nm.startswith(base))
        name = base + ("" if k == 0 else f".{k:03d}")
        out_names.append(name + "_end" if leaf else name)
        out_u.append(n)
        out_v.append(n)
        out_t.append(0.0)
        out_par.append(at[p])
        at[n] = len(out_names) - 1
    named = _finish(out_names, out_par, out_u, out_v, out_t, "human", fwd, up, branches, H, cue)
    named.elbows = elbows
    return named


def _add_other(adj, nodes, at, names, us, vs, ts, pars, base="junction"):
    """Place the nodes that touch placed ones (repeatedly); returns those left over."""
    nodes = list(nodes)
    k = sum(1 for n in names if n == base or n.startswith(base + "."))
    placed = True
    while nodes and placed:
        placed = False
        for n in list(nodes):
            known = [m for m in adj[n] if m in at]
            if known:
                names.append(base if k == 0 else f"{base}.{k:03d}")
                us.append(n)
                vs.append(n)
                ts.append(0.0)
                pars.append(at[known[0]])
                at[n] = len(names) - 1
                nodes.remove(n)
                k += 1
                placed = True
    return nodes


#: Path distance of the arms' attachment (the chest) from the head top, in body heights.
_CHEST_FROM_TOP = 0.26


def _shoulder_attachment(parent, axial, us, vs, ts, X, head, H, tolerance=0.1):
    """Where an arm hangs on the trunk: its found junction, unless that lies far from the chest.

    A trunk junction far below the chest (e.g. a Reeb-graph split near the pelvis) would give a
    clavicle half a metre long; the arm is then attached to the axial joint (found or inserted)
    nearest the template's chest, ``0.26 H`` below the head top along the trunk.
    """
    top = X[head]
    pos = {k: (1 - ts[k]) * X[us[k]] + ts[k] * X[vs[k]] for k in [parent] + list(axial)}
    chain = [k for k in axial if k in pos]
    # distance from the head top along the axial output chain (tip last)
    d = {}
    acc = 0.0
    prev = top
    for k in reversed(chain):
        acc += float(np.linalg.norm(pos[k] - prev))
        d[k] = acc
        prev = pos[k]
    if parent not in d:
        acc += float(np.linalg.norm(pos[parent] - prev))
        d[parent] = acc
    if abs(d[parent] / H - _CHEST_FROM_TOP) <= tolerance:
        return parent
    return min(d, key=lambda k: abs(d[k] / H - _CHEST_FROM_TOP))


def _side_order(adj, nodes, at):
    """Nodes in an order where each touches an earlier one or a placed one."""
    nodes, seen, out = list(nodes), set(at), []
    while nodes:
        n = next((n for n in nodes if any(m in seen for m in adj[n])), None)
        if n is None:
            raise InputError("parents: the joints do not form one tree")
        nodes.remove(n)
        seen.add(n)
        out.append(n)
    return out


def _main_ends(adj, X, ends, keep):
    """Prune the shortest leaf branches (leaf to its junction) until ``keep`` ends remain.

    Only short twigs (e.g. a thumb) are pruned; the ends left may be more than ``keep``.
    """
    adj = [list(a) for a in adj]
    alive = set(range(len(adj)))
    # only twigs count: shorter than a quarter of the longest end-to-end path's half
    far = max(_arc(X, _path(adj, ends[0], e))[-1] for e in ends)
    short = 0.125 * far
    ends = list(ends)
    while len(ends) > keep:
        best = None
        for e in ends:
            p = [e]
            while len(adj[p[-1]]) <= 2 and len(p) < len(adj) and \
                    (len(p) == 1 or len(adj[p[-1]]) == 2):
                nxt = [m for m in adj[p[-1]] if m in alive and (len(p) < 2 or m != p[-2])]
                if not nxt:
                    break
                p.append(nxt[0])
            length = _arc(X, p)[-1]
            if best is None or length < best[0]:
                best = (length, e, p)
        length, e, p = best
        if length > short:
            break
        for n in p[:-1]:
            alive.discard(n)
            for m in adj[n]:
                if n in adj[m]:
                    adj[m].remove(n)
            adj[n] = []
        ends = [x for x in ends if x != e]
        ends += [x for x in range(len(adj)) if x in alive and len(adj[x]) == 1 and x not in ends]
    return ends


def _finish(names, pars, us, vs, ts, mode, fwd, up, branches, H, cue):
    facing = _unit(_horizontal(np.asarray(fwd, float).mean(0), up))
    if np.linalg.norm(facing) < 0.5:
        facing = _unit(_horizontal(np.asarray(fwd, float)[0], up))
    u = np.asarray(us, dtype=int)
    v = np.asarray(vs, dtype=int)
    return NamedSkeleton(names=list(names), parents=np.asarray(pars, dtype=int),
                         source=np.where(u == v, u, -1), u=u, v=v,
                         t=np.asarray(ts, dtype=float), mode=mode, facing=facing,
                         left=np.cross(up, facing), up=up, branches=branches, height=float(H),
                         facing_cue=cue)


def _name_auto(adj, X, P, up, ends, facing):
    J = len(adj)
    junctions = [j for j in range(J) if len(adj[j]) >= 3]
    seg_len = {}
    for a in range(J):
        for b in adj[a]:
            seg_len[(a, b)] = float(np.linalg.norm(X[a] - X[b]))

    def geo(src):
        dist = {src: 0.0}
        q = deque([src])
        while q:
            a = q.popleft()
            for b in adj[a]:
                if b not in dist:
                    dist[b] = dist[a] + seg_len[(a, b)]
                    q.append(b)
        return dist

    cands = junctions if junctions else list(range(J))
    root = min(cands, key=lambda c: (sum(geo(c)[e] for e in ends), c))
    # core: the subtree spanning the root and every junction
    core = {root}
    for j in junctions:
        core.update(_path(adj, root, j))
    prev = _bfs(adj, root)
    order = sorted(core, key=lambda n: (_depth(prev, n), n))
    extent = float(np.ptp(X, axis=0).max()) or 1.0
    # facing from travel, else -Y
    if facing is not None:
        fwd = np.repeat(_unit(_horizontal(np.asarray(facing, float), up))[None], len(P), 0)
        cue = "given"
    else:
        vel = _horizontal(P[-1, root] - P[0, root], up) if len(P) > 1 else np.zeros(3)
        if np.linalg.norm(vel) > 0.1 * extent:
            fwd, cue = np.repeat(_unit(vel)[None], len(P), 0), "travel"
        else:
            d = _unit(_horizontal(np.array([0.0, -1.0, 0.0]), up))
            fwd, cue = np.repeat(d[None], len(P), 0), "default"
    f0 = _unit(_horizontal(fwd.mean(0), up))
    left = np.cross(up, f0)
    # limbs: from their attachment on the core to each end
    limbs = []
    for e in ends:
        if e in core:
            continue
        p = [e]
        while p[-1] not in core:
            p.append(prev[p[-1]])
        limbs.append(p[::-1])
    means = [X[lb[1:]].mean(0) - X[root] for lb in limbs]
    lat = [float(m @ left) for m in means]
    size = [max(_arc(X, lb)[-1], 1e-9) for lb in limbs]
    # mirror pairs across the sagittal plane
    pairs, used = [], set()
    cand = []
    for i in range(len(limbs)):
        for k in range(len(limbs)):
            if i != k and lat[i] > 0.1 * size[i] and lat[k] < -0.1 * size[k]:
                mirrored = means[k] - 2 * (means[k] @ left) * left
                cost = np.linalg.norm(means[i] - mirrored) / max(size[i], size[k])
                if cost < 0.5:
                    cand.append((cost, i, k))
    for cost, i, k in sorted(cand):
        if i not in used and k not in used:
            pairs.append((i, k))
            used.update((i, k))
    units = [(i, k) for i, k in pairs] + [(i, None) for i in range(len(limbs)) if i not in used]

    def key(unit):
        m = means[unit[0]] if unit[1] is None else 0.5 * (means[unit[0]] + means[unit[1]])
        return (-float(m @ f0), -float(m @ up))
    units.sort(key=key)
    names, us, vs, ts, pars = ["root"], [root], [root], [0.0], [-1]
    at = {root: 0}
    for n, c in enumerate(order[1:]):
        names.append("spine" if n == 0 else f"spine.{n:03d}")
        us.append(c)
        vs.append(c)
        ts.append(0.0)
        pars.append(at[prev[c]])
        at[c] = len(names) - 1
    branches = {"axial": [at[c] for c in order[1:]]}
    for N, unit in enumerate(units):
        for li, side in ((unit[0], ".L" if unit[1] is not None else ""),
                         (unit[1], ".R")):
            if li is None:
                continue
            chain = limbs[li]
            idx = []
            parent = at[chain[0]]
            for m, j in enumerate(chain[1:]):
                last = m == len(chain) - 2
                name = f"limb_{N}{side}_end" if last else \
                    (f"limb_{N}{side}" if m == 0 else f"limb_{N}{side}.{m:03d}")
                names.append(name)
                us.append(j)
                vs.append(j)
                ts.append(0.0)
                pars.append(parent)
                parent = len(names) - 1
                at[j] = parent
                idx.append(parent)
            branches[f"limb_{N}{side}"] = idx
    return _finish(names, pars, us, vs, ts, "auto", fwd, up, branches, extent, cue)


def _depth(prev, n):
    d = 0
    while prev[n] != -1:
        n = prev[n]
        d += 1
    return d

"""Where the bones of Rigify's human metarig go on a ReebRig result (pure numpy, no bpy).

Rigify's human metarig (``rigify/metarigs/human.py``) has a torso chain of four bones
(``spine`` .. ``spine.003``: pelvis to the base of the neck), a neck of two (``spine.004``,
``spine.005``), the head (``spine.006``), and per side ``shoulder``, ``upper_arm``, ``forearm``,
``hand``, ``thigh``, ``shin``, ``foot``, ``toe`` (plus the heel, pelvis, breast and finger bones,
which ride along with their parents). A human result (:func:`core.kinematics.integrate.human_template_names`)
names its joints after the same bones, so each metarig bone is placed between two rest joints
and follows one *source* joint's bone (the bone of the ReebRig armature that starts at it):

- the torso path ``hips -> ... -> neck`` (one to four links) is cut into the four torso bones,
  the longest links split first; the neck link is halved; ``head -> head_end`` is the head;
- the legs and arms run joint to joint; a leaf ``toe`` or ``hand`` (no ``_end`` tip) gets a bone
  continuing its parent's direction, in the human template's proportions
  (:data:`core.human.naming.TEMPLATES`: toe 0.037 H after a 0.078 H foot, hand 0.108 H after a
  0.146 H forearm), and follows the parent's bone;
- the clavicle starts at the ``shoulder`` joint when the result has one, else a fifth of the way
  from the arm's trunk joint to the upper arm, and then follows that trunk joint's bone.

:func:`metarig_layout` returns ``None`` and the reason when the result is not such a human
(e.g. ``--topology auto``), so the caller can fall back to the plain armature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..human.naming import TEMPLATES

TORSO_BONES = ("spine", "spine.001", "spine.002", "spine.003")
NECK_BONES = ("spine.004", "spine.005")
HEAD_BONE = "spine.006"
SIDES = (".L", ".R")
#: Joints a human result must have (per side for the limbs).
REQUIRED = ("hips", "neck", "head", "head_end")
REQUIRED_SIDED = ("thigh", "shin", "foot", "toe", "upper_arm", "forearm", "hand")


def _template_ratio(kind: str, tip: str, parent: str) -> float:
    """Length of the tip bone over its parent's, from the template's distances to the tip."""
    d = {name: dist for name, dist, *_ in TEMPLATES[kind]}
    return d[tip] / (d[parent] - d[tip])


#: A leaf toe continues the foot by this fraction of the foot's length (template proportions).
TOE_RATIO = _template_ratio("leg", "toe", "foot")
#: A leaf hand continues the forearm by this fraction of the forearm's length.
HAND_RATIO = _template_ratio("arm", "hand", "forearm")
#: Where the clavicle starts without a shoulder joint: this fraction of the way from the arm's
#: trunk joint (on the midline) to the upper arm, as the metarig's clavicle starts near the
#: sternum (human.py: shoulder.L head at x = 0.018 m of a 0.20 m half shoulder width).
CLAVICLE_START = 0.2


@dataclass
class BoneSpot:
    """Rest head and tail of one metarig bone and the joint whose bone it follows."""

    head: np.ndarray
    tail: np.ndarray
    source: str


def _path_to(parents, names, start: int, ancestor: int):
    path = [start]
    while path[-1] != ancestor:
        p = parents[path[-1]]
        if p < 0:
            return None
        path.append(p)
    return [names[j] for j in reversed(path)]


def _split(lengths, parts: int) -> list:
    """How many equal pieces each link is cut into so that there are ``parts`` in all, the
    longest pieces cut first."""
    k = [1] * len(lengths)
    while sum(k) < parts:
        piece = np.array([length / n for length, n in zip(lengths, k)])
        # links of equal length (to float32 rounding) split the lower one first, so that the
        # rest pose read back from Blender gives the same cuts
        i = int(np.flatnonzero(piece >= piece.max() * (1 - 1e-5))[0])
        k[i] += 1
    return k


def metarig_layout(names, parents, rest, up=(0.0, 0.0, 1.0)):
    """Rest placement of the human metarig's bones on a result's joints.

    Parameters
    ----------
    names : list of str
        The result's joint names.
    parents : list of int
        Parent index of each joint (-1 for the root).
    rest : (J, 3) array
        Rest positions of the joints (world, metres).
    up : (3,) array
        The world's up direction (Z in ReebRig's results).

    Returns
    -------
    layout : dict or None
        Metarig bone name -> :class:`BoneSpot`; ``None`` when the result is not a human.
    reason : str
        Why the result is not a human ("" when it is).
    """
    index = {n: j for j, n in enumerate(names)}
    rest = np.asarray(rest, dtype=float)
    up = np.asarray(up, dtype=float)
    missing = [n for n in REQUIRED if n not in index]
    missing += [s + side for s in REQUIRED_SIDED for side in SIDES if s + side not in index]
    if missing:
        return None, (f"no human joint names ({', '.join(missing[:4])}"
                      f"{', ...' if len(missing) > 4 else ''} missing)")

    def at(name):
        return rest[index[name]]

    def child_of(name, child):
        return parents[index[child]] == index[name]

    layout = {}
    torso = _path_to(parents, names, index["neck"], index["hips"])
    if torso is None or not 2 <= len(torso) <= len(TORSO_BONES) + 1:
        return None, ("the path hips -> neck has "
                      f"{'no' if torso is None else len(torso) - 1} link(s); Rigify's torso "
                      f"takes 1 to {len(TORSO_BONES)}")
    links = list(zip(torso[:-1], torso[1:]))
    pieces = _split([np.linalg.norm(at(b) - at(a)) for a, b in links], len(TORSO_BONES))
    bone_names = iter(TORSO_BONES)
    for (a, b), k in zip(links, pieces):
        for i in range(k):
            layout[next(bone_names)] = BoneSpot(at(a) + (at(b) - at(a)) * i / k,
                                                at(a) + (at(b) - at(a)) * (i + 1) / k, a)
    for name, child in (("neck", "head"), ("head", "head_end")):
        if not child_of(name, child):
            return None, f"{child!r} does not hang from {name!r}"
    mid = 0.5 * (at("neck") + at("head"))
    layout[NECK_BONES[0]] = BoneSpot(at("neck"), mid, "neck")
    layout[NECK_BONES[1]] = BoneSpot(mid, at("head"), "neck")
    layout[HEAD_BONE] = BoneSpot(at("head"), at("head_end"), "head")

    for side in SIDES:
        leg = [s + side for s in ("thigh", "shin", "foot", "toe")]
        arm = [s + side for s in ("upper_arm", "forearm", "hand")]
        for chain in (leg, arm):
            for a, b in zip(chain[:-1], chain[1:]):
                if not child_of(a, b):
                    return None, f"{b!r} does not hang from {a!r}"
            for a, b in zip(chain[:-1], chain[1:]):
                layout[a] = BoneSpot(at(a), at(b), a)
        for tip, parent, ratio, horizontal in ((leg[-1], leg[-2], TOE_RATIO, True),
                                               (arm[-1], arm[-2], HAND_RATIO, False)):
            end = tip + "_end"
            if end in index and child_of(tip, end):
                layout[tip] = BoneSpot(at(tip), at(end), tip)
                continue
            direction = at(tip) - at(parent)
            if horizontal:  # toes lie on the floor: the foot's heading, flat
                flat = direction - np.dot(direction, up) * up
                if np.linalg.norm(flat) > 0.3 * np.linalg.norm(direction):
                    direction = flat * np.linalg.norm(direction) / np.linalg.norm(flat)
            layout[tip] = BoneSpot(at(tip), at(tip) + ratio * direction, parent)
        trunk = names[parents[index[arm[0]]]]
        shoulder = "shoulder" + side
        if trunk == shoulder:
            layout[shoulder] = BoneSpot(at(shoulder), at(arm[0]), shoulder)
        else:
            start = at(trunk) + CLAVICLE_START * (at(arm[0]) - at(trunk))
            layout[shoulder] = BoneSpot(start, at(arm[0]), trunk)
    return layout, ""

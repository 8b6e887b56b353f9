"""The ankles from the heel's surface, and the hip joints with them (issue 12).

The motion seldom shows the ankle: in a walk or a run the foot turns little against its shin,
so the clustering (paper sec. 2.3) often finds no joint there, and the naming
(:mod:`core.human.naming`) inserts one at the template's distance from the toe's tip. That
is where Winter's foot has its ankle, not where this body's has: on the corpus the ankle
targets sat 0.014-0.051 H too high. The heel shows it. The calcaneus is rigid with the
ankle's talus, so in the foot's own frame the heel's lowest surface lies the ankle's height
below the joint (``ANKLE_HEIGHT``), whichever way the foot is turned and whether it stands on
the floor or not.

Per frame and leg (:func:`ankles_from_heels`):

- the foot's axis ``e1`` runs from the ankle's target to the toe joint's (the ball of the
  foot); ``e2`` is the shin's direction (knee -> ankle) made normal to ``e1``. A foot standing
  flat has its axis sloping down to the ball by the arch's angle (``ARCH``), so the floor's
  downward normal in the foot's own frame is ``g = sin(ARCH) e1 + cos(ARCH) e2``;
- the heel is the body's inside voxels in a box about the ankle: ``HEEL_BACK`` behind it to
  ``HEEL_FRONT`` ahead along ``e1``, ``HEEL_HALF_WIDTH`` either side, below the ankle along
  ``g`` down to ``HEEL_DEPTH``, nearer this ankle's target than the other foot's;
- its deepest voxels along ``g`` (the ``SOLE_PERCENTILE``-th percentile, half a voxel added)
  are the sole, and the ankle moves along its shin's line until it is ``ANKLE_HEIGHT`` above
  it. The frame is measured again from there (``HEEL_PASSES``): the foot's axis and the box
  follow the ankle.

The hip joint was placed on the thigh's axis at the template's ratio to the shin
(:data:`core.human.limbs.LIMB_ROOTS`), so a shin that the move lengthens lengthens its thigh by
that ratio: the median change over the measured frames moves each hip joint along its thigh,
and the pelvis joint follows by its share (:func:`core.human.limbs.place_pelvis` puts it
halfway between the crotch and a point ``PELVIS_RISE`` above the hip joints).
"""

from __future__ import annotations

import numpy as np

from .axial import _unit
from .limbs import LIMB_ROOTS, PELVIS_RISE

__all__ = ["ANKLE_HEIGHT", "ankles_from_heels", "heel_depth"]

#: The ankle joint over the sole, in body heights (Winter, Biomechanics and Motor Control of
#: Human Movement, fig. 4.1: the lateral malleolus at 0.039 H).
ANKLE_HEIGHT = 0.039
#: The arch's angle: the slope of the foot's axis (ankle -> ball of the foot) on a foot standing
#: flat, from Winter's foot as :mod:`core.synthetic.body` builds it (the ankle 0.039 H and the
#: ball 0.018 H over the floor, the ball 0.075 H ahead): 15.6 degrees.
ARCH = np.arctan2(0.039 - 0.018, 0.075)
#: The heel's box about the ankle, in body heights: the calcaneus reaches about a third of the
#: foot's length (Winter's foot 0.152 H) behind the ankle; ahead of it the sole under the
#: talus; either side half the foot's breadth (0.055 H, Drillis and Contini) with a margin.
HEEL_BACK, HEEL_FRONT, HEEL_HALF_WIDTH = 0.05, 0.02, 0.035
#: Deepest a sole is looked for below the ankle's target: twice the ankle's height over the
#: sole plus the largest error of the ankle targets measured on the corpus (0.05 H).
HEEL_DEPTH = 0.12
#: The sole is this percentile of the heel voxels' depth (a few stray voxels do not move it).
SOLE_PERCENTILE = 98.0
#: Measures per frame: the second, from the moved ankle, turns the foot's axis and the box
#: with it; a third moved no ankle target by more than 0.002 H on the corpus.
HEEL_PASSES = 2
#: Least cosine between the shin and the floor's normal in the foot's frame for the ankle to
#: move along the shin (a foot pointed in line with its shin, as in a dancer's point, 60
#: degrees past standing, is not measured).
MIN_SLOPE = 0.5
#: Fewest voxels a heel box must hold to be measured (fewer: the foot is not in the box).
HEEL_MIN_VOXELS = 5

_LEG_JOINTS = ("thigh", "shin", "foot", "toe")


def heel_depth(points, ankle, toe, knee, other, height, pitch):
    """How far below ``ankle`` the heel's sole lies along the floor's normal in the foot's
    frame, and that (downward) normal; (None, None) where the heel box holds too few of
    ``points`` (module docstring).

    ``other`` is the other foot's ankle: voxels nearer it belong to that foot.
    """
    e1 = _unit(toe - ankle)
    shin = _unit(ankle - knee)
    e2 = shin - (shin @ e1) * e1
    if np.linalg.norm(e2) < 1e-6:
        return None, None
    e2 = _unit(e2)
    down = np.sin(ARCH) * e1 + np.cos(ARCH) * e2
    forward = np.cos(ARCH) * e1 - np.sin(ARCH) * e2
    rel = points - ankle
    along, depth, across = rel @ forward, rel @ down, rel @ np.cross(e1, e2)
    box = ((along > -HEEL_BACK * height) & (along < HEEL_FRONT * height)
           & (np.abs(across) < HEEL_HALF_WIDTH * height)
           & (depth > 0.0) & (depth < HEEL_DEPTH * height))
    if other is not None:
        box &= np.linalg.norm(rel, axis=1) < np.linalg.norm(points - other, axis=1)
    if np.count_nonzero(box) < HEEL_MIN_VOXELS:
        return None, None
    return float(np.percentile(depth[box], SOLE_PERCENTILE)) + 0.5 * pitch, down


def ankles_from_heels(names, targets, weights, occupancies, height):
    """Ankle (``foot.L/.R``) targets at the ankle's height over each frame's heel, the hip
    joints (``thigh``) and the pelvis (``hips``) moved with the shins' change (module
    docstring).

    Parameters
    ----------
    names : list of str
    targets : (F, J, 3) array
    weights : (F, J) array
        Frames where a leg's knee, ankle or toe joint has no weight are not measured.
    occupancies : list of :class:`core.shape.perg.Occupancy` or None, one per frame
    height : float
        Body height H.

    Returns
    -------
    targets : (F, J, 3) array
        A copy, moved.
    measured : dict
        Side -> number of frames whose ankle was measured.
    """
    targets = np.array(targets, dtype=float)
    if occupancies is None:
        return targets, {}
    original = targets.copy()
    sides = [s for s in (".L", ".R") if all(j + s in names for j in _LEG_JOINTS)]
    reach = (HEEL_DEPTH + HEEL_BACK) * height
    measured, thigh_shifts = {}, []
    for side in sides:
        th, kn, an, to = (names.index(j + side) for j in _LEG_JOINTS)
        twin = "foot" + (".R" if side == ".L" else ".L")
        other = names.index(twin) if twin in names else None
        seen = np.flatnonzero((weights[:, kn] > 0) & (weights[:, an] > 0) & (weights[:, to] > 0))
        done = []
        for f in seen:
            occupancy = occupancies[f]
            if occupancy is None:
                continue
            ankle = original[f, an]
            points = occupancy.inside_points_near(ankle, reach)
            moved = False
            for _ in range(HEEL_PASSES):
                depth, normal = heel_depth(points, ankle, original[f, to], original[f, kn],
                                           None if other is None else original[f, other],
                                           height, occupancy.pitch)
                if depth is None:
                    break
                shin = _unit(ankle - original[f, kn])
                slope = float(shin @ normal)
                if slope < MIN_SLOPE:
                    break
                ankle = ankle + (depth - ANKLE_HEIGHT * height) / slope * shin
                moved = True
            occupancy.release()
            if moved:
                targets[f, an] = ankle
                done.append(f)
        measured[side] = len(done)
        if not done:
            continue
        shin_change = np.median(
            np.linalg.norm(targets[done, an] - original[done, kn], axis=1)
            - np.linalg.norm(original[done, an] - original[done, kn], axis=1))
        axis = original[:, th] - original[:, kn]
        axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
        shift = LIMB_ROOTS[("thigh", "shin", ("foot",))] * shin_change * axis
        targets[:, th] = original[:, th] + shift
        thigh_shifts.append(shift)
    if len(thigh_shifts) == 2 and "hips" in names:
        # place_pelvis's hips: half of (hip joints' midpoint raised PELVIS_RISE to the neck)
        targets[:, names.index("hips")] += 0.5 * (1.0 - PELVIS_RISE) * 0.5 * (
            thigh_shifts[0] + thigh_shifts[1])
    return targets, measured

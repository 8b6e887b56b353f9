"""The bind: the rest mesh's skinning weights and the bones' roll fitted to the captured frames.

:mod:`core.output.refine` holds the pieces; this module runs them in order (issue 13, "a bind
that holds"). Measured on samba (``bench/bench_bind.py``), the error of the rest-frame weights
came from two places: vertices bound to the wrong bone where body parts touch in the rest frame
(a hand fused to the hip drags part of the skirt), and the roll of the limbs about their own
axes, which the joints alone do not observe. So:

1. **Segmentation by motion** (:func:`segment_by_motion`): every rest vertex, carried rigidly
   by each bone on the fitted frames, lands some distance from each frame's captured surface
   (:func:`core.output.refine.carried_distances`); it starts on the bone that keeps it closest
   on average (the paper's rigid parts, sec. 2.4, read off the surface rather than the graph),
   the labels then diffused a few mesh-Laplacian steps so the skin blends across joints.
2. **Skinning decomposition without correspondence**
   (:func:`core.output.refine.refine_weights`): closest surface points with agreeing normals,
   per-vertex non-negative least squares over the candidate bones, alternated with the roll of
   every one-child bone about its own axis (:func:`core.output.refine.fit_bone_motions`
   "twist", the Dem Bones bone update restricted to the one rotation that moves no joint).
3. **Roll on every frame** (:func:`fit_frame_twist`): with the final weights, each frame's
   roll fitted to that frame's captured surface (a few closest-point rounds).
4. :func:`core.output.refine.relax_stretch` on every frame with those motions: no face of the
   bound mesh is pulled into a long triangle.
5. The rolls go into the result as ``extras["twist"]`` (:func:`twist_extras`), the roll
   reference :func:`core.output.bvh_export.solve_pose` reads, so the keyed armature, the BVH,
   the FBX and the bind carry one motion. The joints' positions are not touched.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import refine, skinning
from .bvh_export import frame_from

#: Bones tried per vertex by the segmentation (its nearest by rest distance to the bone
#: segment). Samba: 6 -> mean chamfer 1.35% H, 10 -> 1.29%, all 19 -> 1.24% (before the roll).
SEGMENT_BONES = 19

#: Mesh-Laplacian steps that blend the segmentation's labels across the joints (samba: 1 step
#: 1.36% H, 4 steps 1.35%; 4 keeps the start smooth for the least squares).
SEGMENT_STEPS = 4

#: Closest-point rounds of the roll on each frame (each round: targets, then the roll of every
#: one-child bone); 3 rounds measured on samba settle the angle to well under a degree.
TWIST_ROUNDS = 3


def segment_by_motion(vertices, faces, rotation, translation, clouds, trees, height: float,
                      bone_distance, bones: int = SEGMENT_BONES, max_distance: float = 0.05,
                      steps: int = SEGMENT_STEPS) -> np.ndarray:
    """Starting weights (V, B): each vertex on the bone that carries it closest to the
    captured surfaces, blended across the joints.

    Parameters
    ----------
    vertices : (V, 3) float array
    faces : (T, 3) int array
    rotation, translation : (F, B, 3, 3), (F, B, 3) float arrays
        Bone motions of the fitted frames.
    clouds, trees : sequences of length F
        Surface samples (:func:`core.output.refine._surface_samples`) and their ``cKDTree``.
    height : float
        Body height H.
    bone_distance : (V, B) float array
        Rest distance of each vertex to each bone (the candidates are the nearest ``bones``).
    bones : int
        Candidate bones per vertex.
    max_distance : float
        Distances are capped at this, in H (as the refinement's closest points).
    steps : int
        Laplacian smoothing steps of the one-hot labels.

    Returns
    -------
    (V, B) float array, rows summing to 1
    """
    n_v, n_b = bone_distance.shape
    cand = np.argsort(bone_distance, axis=1)[:, :min(int(bones), n_b)]
    normals = refine._vertex_normals(vertices, faces)
    dist = refine.carried_distances(vertices, normals, rotation, translation, cand, clouds, trees,
                                    max_distance * height)
    best = cand[np.arange(n_v), dist.mean(axis=0).argmin(axis=1)]
    weights = np.zeros((n_v, n_b))
    weights[np.arange(n_v), best] = 1.0
    return refine.smooth_weights(weights, faces, steps=steps)


def bone_axes(pose, rotation) -> np.ndarray:
    """Unit directions (F, B, 3) of the bones on each frame (the rest direction carried)."""
    rest_dir = pose.rest_tail - pose.rest_head
    rest_dir = rest_dir / np.linalg.norm(rest_dir, axis=1, keepdims=True)
    return np.einsum("fbij,bj->fbi", rotation, rest_dir)


def fit_frame_twist(vertices, faces, weights, rotation, translation, heads, axes, surface,
                    bones, height: float, rounds: int = TWIST_ROUNDS,
                    max_distance: float = 0.05, samples: int = 30000, seed: int = 0):
    """One frame's bone motions with the roll of ``bones`` fitted to its captured surface.

    Parameters
    ----------
    vertices, faces, weights : the rest mesh and its (V, B) weights
    rotation, translation : (B, 3, 3), (B, 3) float arrays
        The frame's motions from the result.
    heads, axes : (B, 3) float arrays
        The frame's bone heads and unit directions.
    surface : trimesh.Trimesh
        The frame's captured surface.
    bones : (K,) int array
        The bones that may roll (:func:`core.output.refine.twist_bones`).
    height, rounds, max_distance, samples, seed
        Body height H; closest-point rounds; farthest accepted point in H; surface samples.

    Returns
    -------
    rotation, translation : the refitted (B, 3, 3), (B, 3) arrays
    """
    cloud = refine._surface_samples(surface, samples, seed=seed)
    tree = cKDTree(cloud[0])
    for _ in range(int(rounds)):
        posed = refine.skin(vertices, weights, rotation, translation)
        targets = refine.surface_targets(posed, faces, cloud, tree, max_distance * height)
        rotation, translation = refine.fit_bone_motions(
            vertices, weights, rotation, translation, targets, mode="twist", heads=heads,
            axes=axes, bones=bones)
    return rotation, translation


def twist_extras(result, pose, rotation, bones) -> np.ndarray:
    """``extras["twist"]`` (F, J, 3) that makes :func:`core.output.bvh_export.solve_pose`
    return ``rotation`` for ``bones`` (and what it returned before for the others).

    A one-child bone's world rotation there is ``frame_from(d_f, t_f) @ frame_from(d_r, t_r).T``
    with direction ``d`` and roll reference ``t`` on frame ``f`` and the rest frame ``r``; with
    ``t_f = rotation[f] @ z`` (``z`` the rest frame's roll axis of the bone) and the rest
    frame's rotation the identity, that is ``rotation[f]`` exactly.
    """
    n_f, n_j = len(result.frames), len(result.joint_names)
    old = result.extras.get("twist")
    twist = (np.array(old, dtype=float, copy=True) if old is not None
             and np.shape(old) == (n_f, n_j, 3) else np.zeros((n_f, n_j, 3)))
    rest_z = pose.rest_matrix[:, :, 2]
    for b in bones:
        twist[:, pose.head_joint[b]] = np.einsum("fij,j->fi", rotation[:, b], rest_z[b])
    return twist


def with_twist(rotation, translation, heads, axes, angles, bones):
    """Motions (F, B, ...) turned by ``angles`` (F, K) about each bone's axis through its head."""
    from scipy.spatial.transform import Rotation
    rotation = np.array(rotation, copy=True)
    translation = np.array(translation, copy=True)
    for k, b in enumerate(bones):
        turn = Rotation.from_rotvec(axes[:, b] * angles[:, k, None]).as_matrix()
        rotation[:, b] = turn @ rotation[:, b]
        translation[:, b] = np.einsum("fij,fj->fi", turn, translation[:, b] - heads[:, b]) \
            + heads[:, b]
    return rotation, translation


def twist_angles(rotation, reference, axes, bones) -> np.ndarray:
    """Angles (F, K) of ``rotation @ reference.T`` about ``axes`` for ``bones``."""
    delta = np.einsum("fbij,fbkj->fbik", rotation[:, bones], reference[:, bones])
    vee = 0.5 * np.stack([delta[..., 2, 1] - delta[..., 1, 2], delta[..., 0, 2] - delta[..., 2, 0],
                          delta[..., 1, 0] - delta[..., 0, 1]], axis=-1)
    cos = 0.5 * (np.trace(delta, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(np.einsum("fki,fki->fk", vee, axes[:, bones]), cos)


def fit_bind(result, rest_mesh, load, fit_frames, height: float, iterations: int = 6,
             candidates: int = 10, twist: bool = True, roll_every: int = 1):
    """The bind of a result's rest mesh, as a generator of progress.

    Yields ``(done, total, message)`` and returns ``(weights, twist, rotation, translation)``:
    the (V, B) weights (bones in :func:`core.output.bvh_export.solve_pose` order), the result's
    new ``extras["twist"]`` (None when ``twist`` is off) and the (F, B, ...) bone motions of every
    result frame that the armature with that twist carries.

    Parameters
    ----------
    result : KinematicResult
    rest_mesh : trimesh.Trimesh
        The rest frame's captured surface.
    load : callable
        ``load(frame_number)`` -> that frame's captured surface, or None where there is none.
    fit_frames : sequence of int
        Frame numbers the weights are fitted to (evenly spread).
    height : float
        Body height H.
    iterations, candidates : int
        Of :func:`core.output.refine.refine_weights` (samba: 3 -> 6 rounds 1.13 -> 1.08% H,
        6 -> 10 candidates 1.13 -> 1.11% H).
    twist : bool
        Fit the bones' roll (and return it for the result).
    roll_every : int
        Fit the roll on every this many frames, the angles interpolated between.
    """
    pose, rotation, translation = refine.bone_motions(result)
    vertices = np.asarray(rest_mesh.vertices, dtype=float)
    faces = np.asarray(rest_mesh.faces, dtype=np.int64)
    n_frames = len(result.frames)
    weights = skinning.skin_weights(vertices, faces, pose.rest_head, pose.rest_tail)
    bone_distance = skinning.segment_distances(vertices, pose.rest_head, pose.rest_tail)
    heads = pose.head
    axes = bone_axes(pose, rotation)
    bones = refine.twist_bones(result.parents, pose) if twist else np.zeros(0, dtype=int)
    total = len(fit_frames) + n_frames + 2
    surfaces, rows = [], []
    for k, frame in enumerate(fit_frames):
        surface = load(frame)
        if surface is not None:
            surfaces.append(surface)
            rows.append(result.frames.index(frame))
        yield k + 1, total, f"captured surface of frame {frame}"
    if surfaces:
        clouds = [refine._surface_samples(s, 30000, seed=f) for f, s in enumerate(surfaces)]
        trees = [cKDTree(c[0]) for c in clouds]
        weights = segment_by_motion(vertices, faces, rotation[rows], translation[rows], clouds,
                                    trees, height, bone_distance)
        yield len(fit_frames) + 1, total, "segmented the rest mesh by the bones' motion"
        weights = refine.refine_weights(
            vertices, faces, weights, rotation[rows], translation[rows], surfaces, height,
            iterations=iterations, candidates=candidates, bone_distance=bone_distance,
            twist=(bones, heads[rows], axes[rows]) if len(bones) else None)
    yield len(fit_frames) + 2, total, f"weights fitted to {len(surfaces)} captured frames"
    rot_out, trans_out = rotation.copy(), translation.copy()
    if len(bones) and surfaces:
        seen = np.zeros(n_frames, dtype=bool)
        seen[pose.rest_index] = True              # the rest frame's rotations are the identity
        for f, frame in enumerate(result.frames):
            step = max(int(roll_every), 1)
            skip = f == pose.rest_index or (f % step != step // 2 and f != n_frames - 1)
            surface = None if skip else load(frame)
            if surface is not None:
                rot_out[f], trans_out[f] = fit_frame_twist(
                    vertices, faces, weights, rotation[f], translation[f], heads[f], axes[f],
                    surface, bones, height, seed=f)
                seen[f] = True
            yield len(fit_frames) + 3 + f, total, f"roll of the bones on frame {frame}"
        # Frames without a captured surface take their neighbours' roll (angles interpolated).
        known = np.flatnonzero(seen)
        angles = np.unwrap(twist_angles(rot_out[known], rotation[known], axes[known], bones),
                           axis=0)
        angles = np.stack([np.interp(np.arange(n_frames), known, angles[:, k])
                           for k in range(len(bones))], axis=1)
        rot_out, trans_out = with_twist(rotation, translation, heads, axes, angles, bones)
    weights = refine.relax_stretch(vertices, faces, weights, rot_out, trans_out)
    new_twist = twist_extras(result, pose, rot_out, bones) if len(bones) and surfaces else None
    return weights, new_twist, rot_out, trans_out

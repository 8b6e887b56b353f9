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
   per-vertex non-negative least squares over the candidate bones on the point-to-plane metric
   (:data:`TANGENTIAL`), alternated with the roll of every one-child bone about its own axis
   (:func:`core.output.refine.fit_twists`, the Dem Bones bone update restricted to the one
   rotation that moves no joint).
3. :func:`core.output.refine.relax_stretch` on the fitted frames: the weights' tears evened out
   before the roll is fitted to them (relaxing after the roll left the roll fitted to weights
   the bind no longer has; with point-to-point targets, ``bench/bench_bind.py`` on crane's
   result file: 1.30 -> 1.21% H mean chamfer).
4. **Roll on every frame** (:func:`fit_frames_twist`): with those weights, the roll of
   every :data:`ROLL_EVERY`-th frame fitted to that frame's captured surface (a few
   closest-point rounds), the angles interpolated between.
5. **Rest shape** (:func:`core.output.refine.fit_rest_shape`): with those weights and every
   frame's roll, each rest vertex moved along its normal to where the skinning carries it
   nearest the fitted frames' surfaces, held toward its captured position (:data:`REST_PRIOR`):
   the rest frame is one sample of how the skin sits on the bones, and every posed frame
   inherits where it differs from the others.
6. :func:`core.output.refine.relax_stretch` on every frame with those motions: no face of the
   bound mesh is pulled into a long triangle against its rest shape (:data:`TEAR`,
   :data:`TEAR_RINGS`).
7. The rolls go into the result as ``extras["twist"]`` (:func:`twist_extras`), the roll
   reference :func:`core.output.bvh_export.solve_pose` reads, so the keyed armature, the BVH,
   the FBX and the bind carry one motion. The joints' positions are not touched.

Cost (issue 14): every step works on all its frames at once -- posing by one matrix product
(:func:`core.output.refine.pose_frames`), the roll update of a bone for all frames in one set
of array operations (:func:`core.output.refine.fit_twists`), the per-vertex least squares from
batched normal equations (:func:`core.output.refine.nnls_normal`) -- and the roll is fitted on
an even subset of the vertices (:data:`ROLL_VERTICES`); what is left is mostly the closest-point
queries (``cKDTree``, on ``workers`` threads) and loading the captured frames.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..generators import relay
from ..workers import share_out
from . import refine, skinning
from .bvh_export import frame_from

#: Bones tried per vertex by the segmentation (its nearest by rest distance to the bone
#: segment). Samba: 6 -> mean chamfer 1.35% H, 10 -> 1.29%, all 19 -> 1.24% (before the roll).
SEGMENT_BONES = 19

#: Mesh-Laplacian steps that blend the segmentation's labels across the joints (samba: 1 step
#: 1.36% H, 4 steps 1.35%; 4 keeps the start smooth for the least squares).
SEGMENT_STEPS = 4

#: The segmentation uses every this many of the fitted frames (crane: every third frame
#: 1.33% H mean chamfer, every frame 1.28% H; kept at every frame, screened below instead).
SEGMENT_EVERY = 1

#: The segmentation measures all its candidate bones on every SEGMENT_SCREEN-th frame and the
#: SEGMENT_KEEP best of those on the others (samba: the same bone as the full search for 99.7%
#: of the vertices, 12 s instead of 23 s at load 7).
SEGMENT_SCREEN = 3
SEGMENT_KEEP = 4

#: Closest-point rounds of the roll on each frame (each round: targets, then the roll of every
#: one-child bone); 3 rounds measured on samba settle the angle to well under a degree.
TWIST_ROUNDS = 3

#: Frames whose roll is fitted together (one set of array operations; 16 frames of samba's
#: 10k vertices hold about 100 MB of intermediate arrays).
ROLL_CHUNK = 16

#: Vertices the per-frame roll is fitted on (an even subset of those the rolling bones move;
#: the roll is a handful of angles a frame, each a weighted mean over a bone's vertices).
ROLL_VERTICES = 4000

#: Area-uniform samples per captured surface, added to its vertices, for the closest points
#: (crane: 30000 -> 10000 samples 1.27 -> 1.28% H mean chamfer; the vertices alone are ~10k).
SURFACE_SAMPLES = 10000

#: Weight of a closest point's offset along the captured surface against its offset across it
#: in the weight fit (0: point-to-plane, Chen & Medioni's ICP metric; 1: point-to-point). The
#: nearest sample to a misplaced vertex says how far it is off the surface, not where along it
#: the vertex belongs (no correspondence), so the normal part counts most; pure point-to-plane
#: is blind where two bones carry a vertex apart only along the surface (a joint's crease),
#: which the part kept along the surface still sees. Measured, not fitted to one capture
#: (``bench/bench_bind.py``, with the relaxation before the roll): crane 1.21% H mean chamfer at
#: 1, 0.1 and 0 (faces > 3x: 33, 22, 20); horse gallop 0.84 / 0.85 / 0.87 / 0.90% H at
#: 1 / 0.3 / 0.1 / 0; samba 1.09% H at 0 (a variant harness rolling on the scored frames:
#: point-to-point 1.12, 0.3 -> 1.07, 0.1 -> 1.06, 0 -> 1.05). 0.3 gives up little on either.
TANGENTIAL = 0.3

#: The stretch that counts as a tear (issue 13: no face beyond 3x its rest edge length). The
#: last relaxation, on every frame after the roll, acts on these edges only, harmonically, the
#: region grown one ring a round where it stays torn (``relax_stretch(grow_after=1)``, up to its
#: ``max_rings``). Variant harness, the roll refitted on the scored frames, faces beyond 3x on
#: any of the 175 frames: samba 65 -> 14 at the same mean chamfer (1.051% H), crane 79 -> 14 at
#: +0.013% H, against the averaging relaxation (limit 2x) run again. Blending until none is
#: left (32 rings) costs samba 0.37% H: what remains joins parts that move apart (samba's own
#: captured surface stretches 179 faces beyond 3x against its rest frame, up to 6.0x; crane's 7,
#: up to 3.6x).
TEAR = 3.0

#: The roll is fitted on every ROLL_EVERY-th frame, interpolated between (crane: every frame or
#: every third, 1.33% H mean chamfer both; samba every third 1.10% H, every second 1.16% H,
#: with the other settings of that run; a third of the frames loaded).
ROLL_EVERY = 3


#: Closest-point rounds of the rest shape's fit (:func:`core.output.refine.fit_rest_shape`),
#: on the fitted frames with every frame's roll (scored as ``bench/bench_bind.py`` on the
#: result files of ``main`` d8ca27e, weights smoothed WEIGHT_SMOOTH steps, clamp of 8 rings:
#: samba 1.047 -> 1.003% H mean chamfer, crane 1.125 -> 1.074% H; fitted before the roll
#: instead, so that the roll sees it: samba 1.018, crane 1.098; with 3 smoothing steps, along
#: the normal samba 1.014, crane 1.072, the vertex free to move along the surface too 1.016,
#: 1.082 and an edge of the rest shape 2.6x its captured length, against 1.9x). 0 leaves the
#: captured rest frame.
REST_ROUNDS = 4

#: Pull of a rest vertex toward its captured position, per frame it has a target, against one
#: frame's miss across the surface (a first form of the fit, run after the whole bind with the
#: step free in 3D and no clamp after it, samba / crane: 0.5 -> 1.020 / 1.076% H mean chamfer,
#: 12 / 8 faces beyond 3x on the worst scored frame; 0.2 -> 1.016 / 1.067% H, 76 / 38 faces;
#: the bind as it is, 16 clamp rings: 0.5 -> 1.033 / 1.118% H, 10 / 0 faces beyond 3x on any
#: frame, rest edges up to 1.4 / 1.9x their captured length; 0.25 -> 1.025 / 1.122% H, 12 / 2
#: faces, 1.7 / 2.3x).
REST_PRIOR = 0.5

#: Laplacian steps smoothing the weights after each of the fit's rounds
#: (:func:`core.output.refine.refine_weights`' ``smooth_steps``). Samba / crane mean chamfer:
#: 1 step 1.087 / -, 3 steps 1.061 / 1.129, 6 steps 1.047 / 1.125% H (fewer steps fit the 24
#: frames closer and the others worse).
WEIGHT_SMOOTH = 6

#: Rings the tear clamp may widen a torn region by (:func:`core.output.refine.relax_stretch`'s
#: ``max_rings``): the trade between tears and chamfer. With the rest shape fitted, faces beyond
#: 3x of the bound rest shape on any of the 175 frames / mean chamfer: 8 rings samba 23 /
#: 1.003% H, crane 26 / 1.074% H; 12 rings samba 21 / 1.017, crane 8 / 1.096; 16 rings samba
#: 10 / 1.033-1.04 (the skirt's hem against the right shin, which the captured surface itself
#: stretches beyond 3x), crane 0 / 1.118-1.13 (the bind before the rest shape, 8 rings: samba
#: 23 / 1.061, crane 10 / 1.129). Kept at 16: no tear on crane at its previous chamfer.
TEAR_RINGS = 16


def segment_by_motion(vertices, faces, rotation, translation, clouds, trees, height: float,
                      bone_distance, bones: int = SEGMENT_BONES, max_distance: float = 0.05,
                      steps: int = SEGMENT_STEPS, workers: int = 1,
                      screen: int = SEGMENT_SCREEN, keep: int = SEGMENT_KEEP) -> np.ndarray:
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
    workers : int
        Threads of the closest-point queries.
    screen, keep : int
        All candidates are measured on every ``screen``-th frame, then each vertex's ``keep``
        best of them on the rest (``screen`` 1: all candidates on all frames).

    Returns
    -------
    (V, B) float array, rows summing to 1
    """
    n_v, n_b = bone_distance.shape
    cand = np.argsort(bone_distance, axis=1)[:, :min(int(bones), n_b)]
    normals = refine._vertex_normals(vertices, faces)
    limit = max_distance * height
    n_f = len(clouds)
    # Every bone on every ``screen``-th frame first; only each vertex's ``keep`` best of those
    # on the other frames (samba: the full search's choice is among them for all but a few
    # vertices, at half the queries).
    first = np.arange(0, n_f, max(int(screen), 1))
    others = np.setdiff1d(np.arange(n_f), first)
    dist = refine.carried_distances(vertices, normals, rotation[first], translation[first], cand,
                                    [clouds[f] for f in first], [trees[f] for f in first],
                                    limit, workers=workers).sum(axis=0)
    if others.size and keep < cand.shape[1]:
        order = np.argsort(dist, axis=1, kind="stable")[:, :int(keep)]
        cand = np.take_along_axis(cand, order, axis=1)
        dist = np.take_along_axis(dist, order, axis=1)
    if others.size:
        dist = dist + refine.carried_distances(
            vertices, normals, rotation[others], translation[others], cand,
            [clouds[f] for f in others], [trees[f] for f in others], limit,
            workers=workers).sum(axis=0)
    best = cand[np.arange(n_v), dist.argmin(axis=1)]
    weights = np.zeros((n_v, n_b))
    weights[np.arange(n_v), best] = 1.0
    return refine.smooth_weights(weights, faces, steps=steps)


def bone_axes(pose, rotation) -> np.ndarray:
    """Unit directions (F, B, 3) of the bones on each frame (the rest direction carried)."""
    rest_dir = pose.rest_tail - pose.rest_head
    rest_dir = rest_dir / np.linalg.norm(rest_dir, axis=1, keepdims=True)
    return np.einsum("fbij,bj->fbi", rotation, rest_dir)


def fit_frames_twist(vertices, faces, weights, rotation, translation, heads, axes, clouds,
                     trees, bones, height: float, rounds: int = TWIST_ROUNDS,
                     max_distance: float = 0.05, max_vertices: int | None = ROLL_VERTICES,
                     workers: int = 1):
    """Frames' bone motions with the roll of ``bones`` fitted to their captured surfaces, all
    the given frames at once (each round: every frame's closest points, then
    :func:`core.output.refine.fit_twists`).

    Parameters
    ----------
    vertices, faces, weights : the rest mesh and its (V, B) weights
    rotation, translation : (F, B, 3, 3), (F, B, 3) float arrays
        The frames' motions from the result.
    heads, axes : (F, B, 3) float arrays
        The frames' bone heads and unit directions.
    clouds, trees : sequences of length F
        Each frame's surface samples (:func:`core.output.refine._surface_samples`) and their
        ``cKDTree``.
    bones : (K,) int array
        The bones that may roll (:func:`core.output.refine.twist_bones`).
    height, rounds, max_distance
        Body height H; closest-point rounds; farthest accepted point in H.
    max_vertices : int, optional
        Fit on an even subset of at most this many of the vertices the rolling bones move
        (None: all).
    workers : int
        Threads of the closest-point queries.

    Returns
    -------
    rotation, translation : the refitted (F, B, 3, 3), (F, B, 3) arrays
    """
    limit = max_distance * height
    # Only vertices a rolling bone moves by at least fit_twists' min_weight enter its fit; of
    # those, an even subset of at most ``max_vertices`` (the angles are means over them).
    sub = np.flatnonzero(weights[:, bones].max(axis=1) >= 0.05) if len(bones) else \
        np.zeros(0, dtype=int)
    if max_vertices and len(sub) > max_vertices:
        sub = sub[np.linspace(0, len(sub) - 1, int(max_vertices)).round().astype(int)]
    if sub.size == 0:
        return rotation, translation
    for _ in range(int(rounds)):
        posed = refine.pose_frames(vertices, weights, rotation, translation)
        normals = refine._vertex_normals(posed, faces)[:, sub]
        posed = posed[:, sub]
        targets = np.stack([refine.surface_targets(posed[f], None, clouds[f], trees[f], limit,
                                                   normals=normals[f], workers=workers)
                            for f in range(len(clouds))])
        rotation, translation = refine.fit_twists(vertices[sub], weights[sub], rotation,
                                                  translation, targets, heads, axes, bones,
                                                  posed=posed)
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


def _roll_chunk(vertices, faces, weights, rows, rotation, translation, heads, axes, frames,
                seeds, bones, height, samples, load, workers, cached=None):
    """The roll of one chunk of frames (:func:`fit_frames_twist`), loading their surfaces.

    ``rows`` are the frames' positions in the result, ``rotation`` ... ``axes`` theirs,
    ``frames`` their frame numbers and ``seeds`` their surface samples' seeds; ``cached`` maps a
    row to its (cloud, tree) already at hand. Returns ``(kept, rotation, translation)`` of the
    rows that have a captured surface."""
    at, kept, c_clouds, c_trees = [], [], [], []
    for k, (row, frame, seed) in enumerate(zip(rows, frames, seeds)):
        if cached is not None and row in cached:
            cloud, tree = cached[row]
        else:
            surface = load(frame)
            cloud = None if surface is None else refine._surface_samples(surface, samples,
                                                                         seed=seed)
            tree = None if cloud is None else cKDTree(cloud[0])
        if cloud is not None:
            at.append(k)
            kept.append(row)
            c_clouds.append(cloud)
            c_trees.append(tree)
    if not kept:
        return [], None, None
    rot, trans = fit_frames_twist(vertices, faces, weights, rotation[at], translation[at],
                                  heads[at], axes[at], c_clouds, c_trees, bones, height,
                                  workers=workers)
    return kept, rot, trans


def fit_bind(result, rest_mesh, load, fit_frames, height: float, iterations: int = 6,
             candidates: int = 10, twist: bool = True, roll_every: int = ROLL_EVERY,
             samples: int = SURFACE_SAMPLES, workers: int = 1,
             segment_every: int = SEGMENT_EVERY, tangential: float = TANGENTIAL,
             rest_rounds: int = REST_ROUNDS, rest_prior: float = REST_PRIOR,
             smooth_steps: int = WEIGHT_SMOOTH, tear_rings: int = TEAR_RINGS,
             executor=None):
    """The bind of a result's rest mesh, as a generator of progress.

    Yields ``(done, total, message)`` and returns
    ``(weights, twist, rotation, translation, rest_vertices)``: the (V, B) weights (bones in
    :func:`core.output.bvh_export.solve_pose` order), the result's new ``extras["twist"]``
    (None when ``twist`` is off), the (F, B, ...) bone motions of every result frame that the
    armature with that twist carries, and the (V, 3) rest shape the weights bind (the rest
    mesh's vertices moved by :func:`core.output.refine.fit_rest_shape`; the captured ones when
    no frame was fitted or ``rest_rounds`` is 0).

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
    samples : int
        Area-uniform samples per captured surface added to its vertices for the closest points.
    workers : int
        Threads of the closest-point queries (the batch command's ``--jobs``; -1 all cores).
    segment_every : int
        The segmentation uses every this many of the fitted frames.
    tangential : float
        :data:`TANGENTIAL`, for the weights and the rest shape.
    rest_rounds, rest_prior : int, float
        :data:`REST_ROUNDS` and :data:`REST_PRIOR`.
    smooth_steps : int
        :data:`WEIGHT_SMOOTH`.
    tear_rings : int
        :data:`TEAR_RINGS`.
    executor : core.workers.Executor, optional
        Workers for the roll's chunks of frames (each task loads its own frames, so ``load``
        must then pickle: :class:`core.pipeline.FrameLoader`).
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
    step = max(int(roll_every), 1)
    roll_rows = [f for f in range(n_frames) if f != pose.rest_index
                 and (f % step == step // 2 or f == n_frames - 1)] if len(bones) else []
    # Progress: each surface loaded (fitted frames, then the roll's), the segmentation, each
    # weight round, the stretch relaxation, the rest shape, the clamp.
    total = len(fit_frames) + len(roll_rows) + 4 + int(iterations)
    done = 0
    surfaces, rows, clouds = [], [], []
    for frame in fit_frames:
        surface = load(frame)
        if surface is not None:
            surfaces.append(surface)
            rows.append(result.frames.index(frame))
            clouds.append(refine._surface_samples(surface, samples, seed=len(clouds)))
        done += 1
        yield done, total, f"captured surface of frame {frame}"
    trees = [cKDTree(c[0]) for c in clouds]
    if surfaces:
        seg = slice(None, None, max(int(segment_every), 1))
        seg_rows = rows[seg]
        weights = segment_by_motion(vertices, faces, rotation[seg_rows], translation[seg_rows],
                                    clouds[seg], trees[seg], height, bone_distance,
                                    workers=workers)
        done += 1
        yield done, total, "segmented the rest mesh by the bones' motion"
        fitting = refine.iter_refine_weights(
            vertices, faces, weights, rotation[rows], translation[rows], surfaces, height,
            iterations=iterations, candidates=candidates, bone_distance=bone_distance,
            twist=(bones, heads[rows], axes[rows]) if len(bones) else None,
            clouds=clouds, trees=trees, workers=workers, tangential=float(tangential),
            smooth_steps=int(smooth_steps),
            return_motions=True)
        start = done
        weights, fit_rot, fit_trans = yield from relay(fitting, lambda round_, rounds: (
            start + round_, total,
            f"weights fitted to {len(surfaces)} captured frames, round {round_} of {rounds}"))
        # Tears first, on the fitted frames with the roll the rounds fitted there, so that the
        # roll below is fitted to the weights the bind keeps (samba: relaxing after the roll
        # left 1.17% H mean chamfer, before it 1.12% H; crane 1.31 -> 1.18% H).
        weights = refine.relax_stretch(vertices, faces, weights, fit_rot, fit_trans)
        done = start + int(iterations) + 1
        yield done, total, "stretched faces relaxed on the fitted frames"
    done = len(fit_frames) + 2 + int(iterations)
    rot_out, trans_out = rotation.copy(), translation.copy()
    if len(bones) and surfaces:
        seen = np.zeros(n_frames, dtype=bool)
        seen[pose.rest_index] = True              # the rest frame's rotations are the identity
        seeds = {r: k for k, r in enumerate(rows)}   # the fitted frames' samples' seeds
        cached = {r: (c, t) for r, c, t in zip(rows, clouds, trees)}
        chunks = [roll_rows[s:s + ROLL_CHUNK] for s in range(0, len(roll_rows), ROLL_CHUNK)]

        def task(chunk):
            return (vertices, faces, weights, chunk, rotation[chunk], translation[chunk],
                    heads[chunk], axes[chunk], [result.frames[f] for f in chunk],
                    [seeds.get(f, f) for f in chunk], bones, height, samples, load, workers)

        # The roll a chunk of frames at a time (one set of array operations per chunk); the
        # chunks are independent: with an executor they are shared out between its workers
        # (each loads its own frames) and this process (core.workers.share_out).
        rolled = share_out(executor, _roll_chunk, len(chunks), lambda c: task(chunks[c]),
                           here=lambda c: _roll_chunk(*task(chunks[c]), cached=cached))
        for chunk, (kept, rot_c, trans_c) in zip(chunks, rolled):
            if kept:
                rot_out[kept], trans_out[kept] = rot_c, trans_c
                seen[kept] = True
            for f in chunk:
                done += 1
                yield done, total, f"roll of the bones on frame {result.frames[f]}"
        # Frames without a captured surface take their neighbours' roll (angles interpolated).
        known = np.flatnonzero(seen)
        angles = np.unwrap(twist_angles(rot_out[known], rotation[known], axes[known], bones),
                           axis=0)
        angles = np.stack([np.interp(np.arange(n_frames), known, angles[:, k])
                           for k in range(len(bones))], axis=1)
        rot_out, trans_out = with_twist(rotation, translation, heads, axes, angles, bones)
    if surfaces and rest_rounds > 0:
        # The rest shape, with the weights and every frame's roll; the clamp below measures
        # the tears against it (the rest edge lengths of the mesh that is bound).
        vertices = refine.fit_rest_shape(vertices, faces, weights, rot_out[rows],
                                         trans_out[rows], clouds, trees, height,
                                         rounds=int(rest_rounds), prior=float(rest_prior),
                                         tangential=float(tangential), workers=workers)
        yield total - 1, total, f"rest shape fitted to {len(surfaces)} captured frames"
    if not surfaces:
        weights = refine.relax_stretch(vertices, faces, weights, rot_out, trans_out)
    # The clamp on every frame: only edges torn by the issue's own measure, each such region
    # blended harmonically and widened a ring every round it stays torn (the averaging before
    # the roll left few of them; this one costs almost no chamfer where it acts).
    weights = refine.relax_stretch(vertices, faces, weights, rot_out, trans_out, limit=TEAR,
                                   harmonic=True, grow_after=1, max_rings=int(tear_rings))
    yield total, total, "stretched faces relaxed on every frame"
    new_twist = twist_extras(result, pose, rot_out, bones) if len(bones) and surfaces else None
    return weights, new_twist, rot_out, trans_out, vertices

"""Skinning weights refined against the captured frames, and the checks of a bind.

Weights from the rest frame alone (:mod:`core.output.skinning`) do not know how the surface
moves: a skirt between the legs, a loose sleeve. The captured frames do. Skinning decomposition
(Dem Bones: Le & Deng, "Smooth Skinning Decomposition with Rigid Bones", 2012) fits each
vertex's weights to the frames by non-negative least squares given vertex correspondence; a
capture whose topology changes per frame has none, so here each frame's target for a vertex is
the nearest point of that frame's captured surface to the vertex as the current weights pose it
(the iterative-closest-point form of the same fit):

1. pose the rest mesh on every sampled frame by linear blend skinning with the result's bone
   motions (:func:`bone_motions`, the rotations the armature and the BVH carry);
2. for each vertex and frame, the nearest captured surface point whose normal agrees (a vertex
   on the skirt's inside is not pulled onto the leg's outside), farther than ``max_distance``
   rejected;
3. per vertex, non-negative least squares over its ``candidates`` most influential bones,
   with a soft sum-to-one row and a pull toward the previous weights (``prior``), so a vertex
   seen on few frames keeps what it had;
4. a few steps of mesh-Laplacian smoothing, so neighbouring vertices follow the same bones;
5. :func:`relax_stretch`: where faces still stretch on the fitted frames, the weights are
   evened out until they bend instead (loose garments follow the nearby limbs without tearing).

The same closest points refit bone motions (:func:`fit_bone_motions`: skinning decomposition's
bone update, free, about the head, or the roll about the bone's axis only, which moves no
joint); :func:`carried_distances` measures how far each bone carries each vertex from the
captured surfaces (the segmentation of :mod:`core.output.bind`), and :func:`backward_targets`
adds the captured surface's pull on its nearest vertices (tried; samba 1.35 -> 1.34% H, not
used by the bind; again with point-to-plane weights: samba 1.061 -> 1.056, crane 1.129 ->
1.123% H). :func:`fit_rest_shape` fits the rest positions the weights bind to the frames (the
same closest points, the weights and motions held).

:func:`stretched_faces` finds faces whose edges grow beyond a factor of their rest length and
:func:`chamfer` measures a posed mesh against a captured surface; ``bench/bench_bind.py`` prints
both per capture.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from ..errors import InputError
from ..generators import drain
from .bvh_export import solve_pose
from .skinning import vertex_adjacency


#: Length (in H) that one unit of weight is worth in the soft rows of the fit: 2% H, the size of
#: the chamfer the bind is asked to reach (1-2% H), so the prior and the sum-to-one rows weigh
#: about as much as a frame's misfit of that size.
REG_LENGTH = 0.02


def bone_motions(result, rest_frame: int | None = None):
    """Per-frame rigid motions of the result's bones (the armature's deform bones).

    Returns
    -------
    pose : core.output.bvh_export.SkeletonPose
    rotation : (F, B, 3, 3) float array
    translation : (F, B, 3) float array
        A rest point ``x`` carried by bone ``b`` is at ``rotation[f, b] @ x + translation[f, b]``.
    """
    pose = solve_pose(result, rest_frame)
    rotation = pose.rotation
    translation = pose.head - np.einsum("fbij,bj->fbi", rotation, pose.rest_head)
    return pose, rotation, translation


def skin(vertices: np.ndarray, weights: np.ndarray, rotation: np.ndarray,
         translation: np.ndarray) -> np.ndarray:
    """Linear blend skinning of rest ``vertices`` (V, 3) on one frame: (V, 3).

    ``rotation`` (B, 3, 3) and ``translation`` (B, 3) are that frame's bone motions; this is
    what Blender's Armature modifier computes (without preserve volume).
    """
    moved = np.tensordot(vertices, rotation, axes=([1], [2])) + translation[None]   # (V, B, 3)
    return np.einsum("vb,vbi->vi", weights, moved, optimize=True)


def stretched_faces(faces: np.ndarray, rest: np.ndarray, posed: np.ndarray,
                    limit: float = 3.0, min_length: float | None = None):
    """Faces with an edge longer than ``limit`` times its rest length.

    Parameters
    ----------
    faces : (T, 3) int array
    rest, posed : (V, 3) float arrays
    limit : float
        The stretch that counts as a tear (issue 13: 3x).
    min_length : float, optional
        Rest lengths below this count as this long (default half the median rest edge): the
        sliver edges marching cubes leaves, a few percent of a normal edge, would otherwise
        read as torn when they merely grow to a normal edge's length.

    Returns
    -------
    mask : (T,) bool array
    ratio : (T,) float array
        Each face's largest posed / rest edge-length ratio.
    """
    faces = np.asarray(faces, dtype=np.int64)
    pairs = ((0, 1), (1, 2), (2, 0))
    r0 = np.stack([np.linalg.norm(rest[faces[:, a]] - rest[faces[:, b]], axis=1)
                   for a, b in pairs], axis=1)
    r1 = np.stack([np.linalg.norm(posed[faces[:, a]] - posed[faces[:, b]], axis=1)
                   for a, b in pairs], axis=1)
    if min_length is None:
        min_length = 0.5 * float(np.median(r0)) if r0.size else 0.0
    ratio = (r1 / np.maximum(r0, max(min_length, 1e-12))).max(axis=1)
    return ratio > limit, ratio


def chamfer(mesh_a, mesh_b, samples: int = 20000, seed: int = 0) -> float:
    """Mean symmetric chamfer distance between two trimesh surfaces (area-uniform samples):
    ``(mean d(a -> b) + mean d(b -> a)) / 2``, nearest neighbours among the other's samples."""
    import trimesh
    rng = np.random.default_rng(seed)
    pa = trimesh.sample.sample_surface(mesh_a, samples, seed=int(rng.integers(1 << 31)))[0]
    pb = trimesh.sample.sample_surface(mesh_b, samples, seed=int(rng.integers(1 << 31)))[0]
    da = cKDTree(pb).query(pa)[0]
    db = cKDTree(pa).query(pb)[0]
    return 0.5 * (float(da.mean()) + float(db.mean()))


def _surface_samples(mesh, count: int, seed: int):
    """Points and normals of a captured surface: its vertices plus area-uniform samples."""
    import trimesh
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    vertices = np.asarray(mesh.vertices, dtype=float)
    points = np.vstack([vertices, pts])
    normals = np.vstack([_vertex_normals(vertices, mesh.faces),
                         np.asarray(mesh.face_normals)[face]])
    return points, normals


def _vertex_normals(vertices, faces):
    """Unit vertex normals (area-weighted face normals summed) of one mesh (V, 3) or of the
    same mesh posed on several frames (F, V, 3).

    Only their signs against other normals are used (which side of a surface a point is on),
    so the area weighting (trimesh weights by angle) does not matter; done with one sparse
    product over all frames instead of a trimesh per frame (samba: 9 s of the bind's 128 s).
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    v0, v1, v2 = (vertices[..., faces[:, i], :] for i in range(3))
    face_n = np.cross(v1 - v0, v2 - v0)                          # (..., T, 3), length 2 area
    n_v, n_t = vertices.shape[-2], len(faces)
    incidence = sparse.csr_matrix((np.ones(3 * n_t), (faces.T.ravel(), np.tile(np.arange(n_t), 3))),
                                  shape=(n_v, n_t))
    if vertices.ndim == 2:
        normals = incidence @ face_n
    else:
        n_f = vertices.shape[0]
        normals = (incidence @ face_n.transpose(1, 0, 2).reshape(n_t, 3 * n_f))
        normals = normals.reshape(n_v, n_f, 3).transpose(1, 0, 2)
    length = np.linalg.norm(normals, axis=-1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def pose_frames(vertices, weights, rotation, translation) -> np.ndarray:
    """Linear blend skinning of rest ``vertices`` (V, 3) on every given frame: (F, V, 3).

    ``rotation`` (F, B, 3, 3) and ``translation`` (F, B, 3); one matrix product
    ``[w x, w] (V, 4B) @ motion (4B, 3F)`` for all frames.
    """
    vertices = np.asarray(vertices, dtype=float)
    n_f, n_b = rotation.shape[:2]
    n_v = len(vertices)
    motion = np.concatenate([np.swapaxes(rotation, 2, 3), translation[:, :, None, :]], axis=2)
    motion = motion.transpose(1, 2, 0, 3).reshape(4 * n_b, n_f * 3)
    homo = np.concatenate([vertices, np.ones((n_v, 1))], axis=1)
    lift = (np.asarray(weights, dtype=float)[:, :, None] * homo[:, None, :]).reshape(n_v, 4 * n_b)
    return (lift @ motion).reshape(n_v, n_f, 3).transpose(1, 0, 2)


def surface_targets(posed, faces, cloud, tree, limit: float, neighbours: int = 8,
                    normals=None, workers: int = 1, return_normals: bool = False):
    """Each posed vertex's nearest captured surface point whose normal agrees with its own.

    Parameters
    ----------
    posed : (V, 3) float array
        The mesh as the current weights and bone motions pose it.
    faces : (T, 3) int array
    cloud : tuple of (N, 3) float arrays
        Points and normals of the captured surface (:func:`_surface_samples`).
    tree : scipy.spatial.cKDTree
        Of the cloud's points.
    limit : float
        Farthest accepted point (same units as the points).
    neighbours : int
        Nearest points examined for an agreeing normal.
    normals : (V, 3) float array, optional
        The posed mesh's vertex normals (computed when not given).
    workers : int
        Threads of the ``cKDTree`` queries (-1: all cores).

    Returns
    -------
    (V, 3) float array
        NaN rows where no point within ``limit`` agrees.
    """
    if normals is None:
        normals = _vertex_normals(posed, faces)
    points, snormals = cloud
    dist, idx = _nearest_agreeing(tree, snormals, posed, normals, limit, neighbours, workers)
    targets = np.full((len(posed), 3), np.nan)
    found = np.isfinite(dist)
    targets[found] = points[idx[found]]
    if return_normals:
        target_normals = np.full((len(posed), 3), np.nan)
        target_normals[found] = snormals[idx[found]]
        return targets, target_normals
    return targets


def _nearest_agreeing(tree, snormals, points, normals, limit, neighbours, workers):
    """Per point, the distance to and index of the nearest cloud point within ``limit`` whose
    normal agrees with the point's (inf and -1 where none among the ``neighbours`` nearest).

    The nearest point first; only where its normal disagrees, the next ``neighbours`` (the same
    answer as querying all of them, a third of the time on samba)."""
    dist, idx = tree.query(points, distance_upper_bound=limit, workers=workers)
    ok = np.isfinite(dist)
    ok[ok] = np.einsum("nc,nc->n", snormals[idx[ok]], normals[ok]) > 0.0
    best = np.where(ok, dist, np.inf)
    best_idx = np.where(ok, idx, -1)
    again = np.flatnonzero(~ok & np.isfinite(dist))
    if again.size and neighbours > 1:
        d_k, i_k = tree.query(points[again], k=neighbours, distance_upper_bound=limit,
                              workers=workers)
        good = np.isfinite(d_k)
        i_k = np.where(good, i_k, 0)
        good &= np.einsum("nkc,nc->nk", snormals[i_k], normals[again]) > 0.0
        first = np.argmax(good, axis=1)           # the neighbours come nearest first
        rows = np.arange(again.size)
        has = good[rows, first]
        best[again[has]] = d_k[rows, first][has]
        best_idx[again[has]] = i_k[rows, first][has]
    return best, best_idx


def _procrustes(source, target, weight, centre=None, axis=None):
    """Weighted rigid fit ``R @ source + t ~ target``: free (Kabsch), about a fixed ``centre``
    (rotation only), or about ``axis`` through ``centre`` (one angle). Returns (R, t)."""
    w = weight / weight.sum()
    if centre is None:
        cs, ct = w @ source, w @ target
    else:
        cs = ct = np.asarray(centre, dtype=float)
    a, b = source - cs, target - ct
    if axis is not None:
        a = a - np.outer(a @ axis, axis)
        b = b - np.outer(b @ axis, axis)
        sin = float(np.sum(w * (np.cross(a, b) @ axis)))
        cos = float(np.sum(w * np.sum(a * b, axis=1)))
        theta = np.arctan2(sin, cos)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)
    else:
        h = (a * w[:, None]).T @ b
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
        rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot, ct - rot @ cs


def fit_bone_motions(vertices, weights, rotation, translation, targets, mode: str = "rigid",
                     heads=None, axes=None, bones=None, min_weight: float = 0.05,
                     sweeps: int = 1):
    """One frame's bone motions refitted to surface targets (skinning decomposition's bone
    update, Le & Deng 2012 sec. 3.2): bone by bone, the others held, the weighted Procrustes
    fit of ``w_vb (R x_v + t)`` to what the other bones leave of each vertex's target.

    Parameters
    ----------
    vertices : (V, 3) float array
        The rest mesh.
    weights : (V, B) float array
    rotation, translation : (B, 3, 3), (B, 3) float arrays
        The frame's starting bone motions.
    targets : (V, 3) float array
        :func:`surface_targets` (NaN rows are ignored).
    mode : {"rigid", "pivot", "twist"}
        "rigid": free rotation and translation; "pivot": rotation about the bone's head
        (``heads``); "twist": rotation about the bone's axis ``axes`` through its head only,
        which keeps every joint where it is.
    heads, axes : (B, 3) float arrays
        The frame's bone heads and unit bone directions (for "pivot" and "twist").
    bones : iterable of int, optional
        The bones refitted (default all).
    min_weight : float
        Vertices a bone moves less than this share are left out of its fit.
    sweeps : int
        Passes over the bones.

    Returns
    -------
    rotation, translation : refitted copies
    """
    rotation = np.array(rotation, dtype=float, copy=True)
    translation = np.array(translation, dtype=float, copy=True)
    valid = np.isfinite(targets[:, 0])
    bones = range(weights.shape[1]) if bones is None else list(bones)
    carried = np.tensordot(vertices, rotation, axes=([1], [2])) + translation[None]  # (V, B, 3)
    blended = np.einsum("vb,vbi->vi", weights, carried, optimize=True)
    for _ in range(int(sweeps)):
        for b in bones:
            rows = np.flatnonzero(valid & (weights[:, b] >= min_weight))
            if rows.size < 3:
                continue
            wb = weights[rows, b]
            own = carried[rows, b]
            # What the other bones leave of each target, per unit of this bone's weight.
            goal = (targets[rows] - blended[rows] + wb[:, None] * own) / wb[:, None]
            if mode == "rigid":
                rot, t = _procrustes(vertices[rows], goal, wb ** 2)
            else:
                # About the head: fit the carried points themselves, then compose.
                rot_d, t_d = _procrustes(own, goal, wb ** 2, centre=heads[b],
                                         axis=axes[b] if mode == "twist" else None)
                rot, t = rot_d @ rotation[b], rot_d @ translation[b] + t_d
            rotation[b], translation[b] = rot, t
            moves = np.flatnonzero(weights[:, b] > 0)
            moved = vertices[moves] @ rot.T + t
            blended[moves] += weights[moves, b, None] * (moved - carried[moves, b])
            carried[moves, b] = moved
    return rotation, translation


def fit_twists(vertices, weights, rotation, translation, targets, heads, axes, bones,
               min_weight: float = 0.05, posed=None):
    """The roll of ``bones`` about their own axes refitted to surface targets on many frames
    at once: :func:`fit_bone_motions` ``mode="twist"`` (one sweep) with each bone's update
    done for all frames in one set of array operations (the frames are independent).

    Parameters
    ----------
    vertices : (V, 3) float array
    weights : (V, B) float array
    rotation, translation : (F, B, 3, 3), (F, B, 3) float arrays
    targets : (F, V, 3) float array
        :func:`surface_targets` of each frame (NaN rows ignored).
    heads, axes : (F, B, 3) float arrays
        Bone heads and unit directions on each frame.
    bones : sequence of int
    min_weight : float
        As :func:`fit_bone_motions`; a bone with fewer than 3 such vertices with a target on a
        frame keeps its motion there.
    posed : (F, V, 3) float array, optional
        The frames' skinning with these motions (:func:`pose_frames`; computed when not given).

    Returns
    -------
    rotation, translation : refitted copies
    """
    from scipy.spatial.transform import Rotation
    rotation = np.array(rotation, dtype=float, copy=True)
    translation = np.array(translation, dtype=float, copy=True)
    valid = np.isfinite(targets[..., 0])                                   # (F, V)
    goal_all = np.where(valid[..., None], targets, 0.0)
    blended = (pose_frames(vertices, weights, rotation, translation) if posed is None
               else np.array(posed, dtype=float, copy=True))
    for b in bones:
        moves = np.flatnonzero(weights[:, b] > 0)
        if moves.size == 0:
            continue
        w_m = weights[moves, b]
        own = (np.matmul(vertices[moves][None], np.swapaxes(rotation[:, b], 1, 2))
               + translation[:, b, None, :])                               # (F, M, 3)
        fit = np.flatnonzero(w_m >= min_weight)
        rows, w_r = moves[fit], w_m[fit]
        use = valid[:, rows]                                               # (F, R)
        # What the other bones leave of each target, per unit of this bone's weight.
        goal = (goal_all[:, rows] - blended[:, rows]) / w_r[None, :, None] + own[:, fit]
        head, axis = heads[:, b, None, :], axes[:, b, None, :]
        a, c = own[:, fit] - head, goal - head
        # The angle about the axis: the parts across the axis only (its components drop out
        # of the triple product and are taken off the dot product).
        along_a, along_c = np.sum(a * axis, axis=-1), np.sum(c * axis, axis=-1)
        triple = np.sum(axis * np.stack([a[..., 1] * c[..., 2] - a[..., 2] * c[..., 1],
                                         a[..., 2] * c[..., 0] - a[..., 0] * c[..., 2],
                                         a[..., 0] * c[..., 1] - a[..., 1] * c[..., 0]], -1), -1)
        w2 = use * (w_r ** 2)[None]
        sin = np.sum(w2 * triple, axis=1)
        cos = np.sum(w2 * (np.sum(a * c, axis=-1) - along_a * along_c), axis=1)
        theta = np.where(use.sum(axis=1) >= 3, np.arctan2(sin, cos), 0.0)
        turn = Rotation.from_rotvec(axes[:, b] * theta[:, None]).as_matrix()   # (F, 3, 3)
        rotation[:, b] = turn @ rotation[:, b]
        translation[:, b] = (np.einsum("fij,fj->fi", turn, translation[:, b] - heads[:, b])
                             + heads[:, b])
        moved = np.matmul(own - head, np.swapaxes(turn, 1, 2)) + head
        blended[:, moves] += w_m[None, :, None] * (moved - own)
    return rotation, translation


def smooth_weights(weights: np.ndarray, faces: np.ndarray, steps: int = 3,
                   rate: float = 0.5) -> np.ndarray:
    """Mesh-Laplacian diffusion of weights (rows renormalised)."""
    adj = vertex_adjacency(len(weights), faces)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    mean_op = sparse.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1), 0.0)) @ adj
    has = (degree > 0)[:, None]
    for _ in range(int(steps)):
        weights = np.where(has, (1 - rate) * weights + rate * (mean_op @ weights), weights)
    total = weights.sum(axis=1, keepdims=True)
    return weights / np.where(total > 0, total, 1.0)


def _harmonic_fill(adj, degree, weights, region) -> np.ndarray:
    """Weights with the ``region``'s rows replaced by the harmonic interpolation of the rest:
    ``(D - A)_RR W_R = A_RB W_B`` (graph Laplacian; a region part with no outside neighbour
    keeps its mean weights, by a small pull toward them)."""
    from scipy.sparse.linalg import splu
    inside = np.flatnonzero(region)
    if inside.size == 0:
        return weights
    outside = np.flatnonzero(~region)
    a_rr = adj[inside][:, inside]
    a_rb = adj[inside][:, outside]
    lap = sparse.diags(degree[inside] + 1e-6) - a_rr
    rhs = a_rb @ weights[outside] + 1e-6 * weights[inside]
    out = np.array(weights, copy=True)
    out[inside] = splu(lap.tocsc()).solve(np.asarray(rhs))
    return np.clip(out, 0.0, None)


def relax_stretch(vertices, faces, weights, rotation, translation, limit: float = 2.0,
                  rounds: int = 30, steps: int = 4, rings: int = 1, grow_after: int = 0,
                  max_rings: int = 8, harmonic: bool = False) -> np.ndarray:
    """Even out the weights where faces stretch: vertices of edges longer than ``limit`` times
    their rest length on any of the given frames take their neighbours' mean weights (a few
    Laplacian steps restricted to them and their ``rings``-ring), round after round; every
    frame's skinning is one matrix product per round, so all of a result's frames can be given.

    Neighbouring vertices that follow different bones pull a face long (a skirt between the
    legs); following a blend of them it bends instead. ``limit`` is below the tear criterion
    (3x) so the rounds stop with a margin (samba: 2.5 and 12 rounds leave 778 faces beyond 3x,
    2.0 and 30 rounds 128; the rest join parts that touch in the rest frame, a hand fused to
    the hip). With the bind's weights on all 175 samba frames: ``rings`` 1 leaves 20 faces
    beyond 3x at mean chamfer 1.25% H, 6 leaves 4 at 1.33% H.

    ``grow_after`` > 0 widens the region only where it is needed: a vertex flagged in that many
    rounds has its region grown by one more ring (and so on every ``grow_after`` rounds, up to
    ``max_rings``), so two parts that part far (a hand leaving the hip it touched at rest) get
    a blend zone as wide as their separation asks while every other seam keeps ``rings``.
    ``harmonic`` replaces the averaging steps by their limit: the region's weights become the
    harmonic interpolation of the weights around it (one sparse solve), so a wide zone blends
    evenly at once instead of by slow diffusion (an averaging step moves weight one ring).
    """
    weights = np.array(weights, dtype=float, copy=True)
    faces = np.asarray(faces, dtype=np.int64)
    adj = vertex_adjacency(len(weights), faces)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    mean_op = sparse.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1), 0.0)) @ adj
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]],
                                              faces[:, [2, 0]]]), axis=1), axis=0)
    rest_len = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    # As stretched_faces: sliver edges count as half the median edge long.
    rest_len = np.maximum(rest_len, max(0.5 * float(np.median(rest_len)), 1e-12))
    # Every frame's skinning as one product: posed[f] = [w x, w] (V, 4B) @ motion[f] (4B, 3).
    n_f, n_b = len(rotation), weights.shape[1]
    motion = np.concatenate([np.swapaxes(rotation, 2, 3), translation[:, :, None, :]], axis=2)
    motion = motion.transpose(1, 2, 0, 3).reshape(4 * n_b, n_f * 3)
    homo = np.concatenate([vertices, np.ones((len(vertices), 1))], axis=1)
    long = np.zeros(len(edges), dtype=bool)
    check = np.arange(len(edges))                       # edges whose length may have changed
    stuck = np.zeros(len(weights), dtype=int)           # rounds each vertex has been flagged
    for _ in range(int(rounds)):
        ends = np.unique(edges[check])
        at = np.full(len(weights), -1)
        at[ends] = np.arange(len(ends))
        lift = (weights[ends, :, None] * homo[ends, None, :]).reshape(len(ends), 4 * n_b)
        pair = at[edges[check]]
        long[check] = False
        for start in range(0, n_f, 32):                 # 32 frames at a time bound the memory
            cols = slice(3 * start, 3 * min(start + 32, n_f))
            posed = (lift @ motion[:, cols]).reshape(len(ends), -1, 3)
            length = np.linalg.norm(posed[pair[:, 0]] - posed[pair[:, 1]], axis=2)  # (E', F')
            long[check] |= (length > limit * rest_len[check, None]).any(axis=1)
        if not long.any():
            break
        flagged = np.zeros(len(weights), dtype=bool)
        flagged[edges[long].ravel()] = True
        stuck += flagged
        extra = (np.minimum(stuck // int(grow_after), max(int(max_rings) - int(rings), 0))
                 if grow_after > 0 else np.zeros(len(weights), dtype=int))
        # The region: every vertex within its flagged neighbours' reach (rings + extra) of
        # them, spread ring by ring as "level" (reach left + 1, 0 outside).
        level = np.where(flagged, int(rings) + extra + 1, 0).astype(float)
        for _ in range(int(rings) + int(extra[flagged].max(initial=0))):
            level = np.maximum(level, adj.multiply(level[None, :]).max(axis=1).toarray().ravel()
                               - 1.0)
        region = level >= 1.0
        if harmonic:
            weights = _harmonic_fill(adj, degree, weights, region)
        else:
            for _ in range(int(steps)):
                averaged = mean_op @ weights
                weights[region] = averaged[region]
        # Only edges with an end whose weights changed change length.
        check = np.flatnonzero(region[edges[:, 0]] | region[edges[:, 1]])
    total = weights.sum(axis=1, keepdims=True)
    return weights / np.where(total > 0, total, 1.0)


def backward_targets(posed, faces, cloud, limit: float, forward=None):
    """Targets that also cover the captured surface: every captured point pulls its nearest
    posed vertex (normals agreeing, within ``limit``); a vertex's pull is the mean of its points,
    averaged with its own nearest point ``forward`` where it has both.

    The forward targets alone (:func:`surface_targets`) leave captured surface that no vertex
    is nearest to -- a skirt swung away from the legs that carry it -- without any pull; the
    symmetric chamfer counts both directions, so the fit does too.

    Returns
    -------
    (V, 3) float array (NaN rows where neither direction gives a target)
    """
    points, snormals = cloud
    n_v = len(posed)
    normals = _vertex_normals(posed, faces)
    dist, idx = cKDTree(posed).query(points, distance_upper_bound=limit)
    ok = np.isfinite(dist)
    ok[ok] = np.einsum("nc,nc->n", snormals[ok], normals[idx[ok]]) > 0.0
    count = np.bincount(idx[ok], minlength=n_v).astype(float)
    total = np.stack([np.bincount(idx[ok], points[ok, c], minlength=n_v) for c in range(3)], 1)
    back = np.full((n_v, 3), np.nan)
    has = count > 0
    back[has] = total[has] / count[has, None]
    if forward is None:
        return back
    both = has & np.isfinite(forward[:, 0])
    out = np.where(np.isfinite(forward[:, :1]), forward, back)
    out[both] = 0.5 * (forward[both] + back[both])
    return out


def carried_distances(vertices, normals, rotation, translation, bones, clouds, trees,
                      limit: float, neighbours: int = 8, workers: int = 1):
    """How far each vertex, carried rigidly by each of its candidate bones, lands from each
    captured frame's surface (the nearest point with an agreeing normal).

    Parameters
    ----------
    vertices, normals : (V, 3) float arrays
        The rest mesh and its vertex normals.
    rotation, translation : (F, B, 3, 3), (F, B, 3) float arrays
    bones : (V, K) int array
        Each vertex's candidate bones.
    clouds, trees : sequences of length F
        :func:`_surface_samples` of each frame and a ``cKDTree`` of its points.
    limit : float
        Distances are capped here (no agreeing point within it counts as ``limit``).
    neighbours, workers : int
        Nearest points examined for an agreeing normal; threads of the queries.

    Returns
    -------
    (F, V, K) float array
    """
    n_v, k = bones.shape
    out = np.full((len(clouds), n_v, k), float(limit))
    flat = bones.ravel()
    rep = np.repeat(np.arange(n_v), k)
    for f, (cloud, tree) in enumerate(zip(clouds, trees)):
        pos = np.einsum("nij,nj->ni", rotation[f][flat], vertices[rep]) + translation[f][flat]
        nrm = np.einsum("nij,nj->ni", rotation[f][flat], normals[rep])
        best, _ = _nearest_agreeing(tree, cloud[1], pos, nrm, limit, neighbours, workers)
        out[f] = np.minimum(best, limit).reshape(n_v, k)
    return out


def nnls_normal(gram, rhs) -> np.ndarray:
    """Many small non-negative least-squares problems given by their normal equations:
    ``argmin_{x >= 0} |A x - b|^2`` with ``gram = A^T A`` (N, K, K) and ``rhs = A^T b`` (N, K).

    With ``gram = L L^T`` (batched Cholesky) the problem is ``|L^T x - L^{-1} rhs|^2`` up to a
    constant: a K x K :func:`scipy.optimize.nnls` per problem instead of one over all of A's
    rows (samba's weight fit: 75 rows a vertex; building them was most of its time).

    Parameters
    ----------
    gram : (N, K, K) float array
        Symmetric positive definite (the bind's prior rows make it so).
    rhs : (N, K) float array

    Returns
    -------
    (N, K) float array
    """
    from scipy.optimize import nnls
    gram = np.asarray(gram, dtype=float)
    rhs = np.asarray(rhs, dtype=float)
    # Where the unconstrained minimum is already non-negative it is the answer (the problem is
    # strictly convex); the others go through nnls.
    out = np.linalg.solve(gram, rhs[..., None])[..., 0]
    rest = np.flatnonzero((out < 0).any(axis=1))
    if rest.size:
        chol = np.linalg.cholesky(gram[rest])
        upper = np.swapaxes(chol, 1, 2)
        y = np.linalg.solve(chol, rhs[rest][..., None])[..., 0]
        out[rest] = np.array([nnls(upper[n], y[n])[0] for n in range(len(y))]).reshape(y.shape)
    return out


def twist_bones(parents, pose) -> np.ndarray:
    """Bones whose roll about their own axis the result can carry per frame (``extras['twist']``
    of their head joint): bones whose head joint has one child. A branching bone's rotation
    (pelvis, chest) follows its children and a leaf's short bone its parent's
    (:func:`core.output.bvh_export.solve_pose`).

    Parameters
    ----------
    parents : sequence of int
        The result's joint parents.
    pose : core.output.bvh_export.SkeletonPose
    """
    parents = np.asarray(parents, dtype=int)
    return np.array([b for b in range(pose.n_bones) if pose.tail_joint[b] >= 0
                     and np.count_nonzero(parents == pose.head_joint[b]) == 1], dtype=int)


def _fit_weights(vertices, weights, cand, rotation, translation, targets, length: float,
                 sum_weight: float, prior: float, target_normals=None,
                 tangential: float = 1.0) -> np.ndarray:
    """One round of the per-vertex weight fit of :func:`refine_weights`, all vertices at once.

    For vertex ``v`` with candidate bones ``cand[v]`` (K) and the frames where it has a target
    (F_v of them): non-negative least squares of the vertex carried by each candidate on those
    frames against its targets, plus a sum-to-one row (``sum_weight``) and a pull toward the
    old weights (``prior``), both in length units (``length`` per unit of weight per frame).
    Built as normal equations over the frames and solved by :func:`nnls_normal`; rows are then
    normalised (a vertex without targets keeps its weights).
    """
    n_v, k = cand.shape
    seen = np.isfinite(targets[..., 0])                                   # (F, V)
    count = seen.sum(axis=0)
    carried = np.empty((len(rotation), n_v, 3, k))
    for f in range(len(rotation)):
        every = np.tensordot(vertices, rotation[f], axes=([1], [2])) + translation[f][None]
        carried[f] = np.take_along_axis(every, cand[:, :, None], axis=1).transpose(0, 2, 1)
    carried *= seen[:, :, None, None]
    target = np.where(seen[..., None], targets, 0.0)
    if target_normals is not None and tangential < 1.0:
        # Point-to-plane: the miss along the target's normal counts fully, the slide along the
        # surface by ``tangential`` (residual n n^T d + tangential (I - n n^T) d; with the
        # metric's square root P = n n^T + tangential (I - n n^T), rows P A and P t).
        nrm = np.where(seen[..., None], np.nan_to_num(target_normals), 0.0)     # (F, V, 3)
        nn = nrm[..., :, None] * nrm[..., None, :]
        root = nn + tangential * (np.eye(3) - nn)
        carried = np.matmul(root, carried)
        target = np.einsum("fvij,fvj->fvi", root, target)
    a = carried.transpose(1, 0, 2, 3).reshape(n_v, -1, k)                 # (V, 3F, K)
    gram = np.matmul(np.swapaxes(a, 1, 2), a)
    rhs = np.einsum("vrk,vr->vk", a, target.transpose(1, 0, 2).reshape(n_v, -1))
    w0 = np.take_along_axis(weights, cand, axis=1)
    scale2 = (length ** 2) * count                                        # (scale)^2 per vertex
    gram += (sum_weight ** 2 * scale2)[:, None, None] * np.ones((k, k))
    gram += (prior ** 2 * scale2)[:, None, None] * np.eye(k)
    rhs += (sum_weight ** 2 * scale2)[:, None] + (prior ** 2 * scale2)[:, None] * w0
    has = count > 0
    sol = np.array(w0, copy=True)
    sol[has] = nnls_normal(gram[has], rhs[has])
    total = sol.sum(axis=1, keepdims=True)
    sol = np.where(total > 1e-9, sol / np.where(total > 1e-9, total, 1.0), w0)
    new = np.zeros_like(weights)
    np.put_along_axis(new, cand, sol, axis=1)
    return new


def refine_weights(vertices, faces, weights, rotation, translation, surfaces, height: float,
                   iterations: int = 3, candidates: int = 6, max_distance: float = 0.05,
                   prior: float = 0.05, sum_weight: float = 3.0, smooth_steps: int = 3,
                   samples: int = 30000, bone_distance=None, progress=None,
                   bidirectional: bool = False, twist=None, return_motions: bool = False,
                   clouds=None, trees=None, workers: int = 1, tangential: float = 1.0):
    """Weights (V, B) fitted to captured surfaces without vertex correspondence.

    Parameters
    ----------
    vertices : (V, 3) float array
        The rest mesh (the rest frame's captured surface).
    faces : (T, 3) int array
    weights : (V, B) float array
        Starting weights (rows sum to 1), e.g. :func:`core.output.skinning.skin_weights`.
    rotation, translation : (F, B, 3, 3), (F, B, 3) float arrays
        Bone motions of the ``F`` frames of ``surfaces`` (:func:`bone_motions`, those rows).
    surfaces : sequence of trimesh.Trimesh
        The captured surface of each of those frames.
    height : float
        Body height H; ``max_distance`` is in its units.
    iterations : int
        Rounds of closest points + least squares (3, 6 candidates and prior 0.05 measured best
        on samba among those tried: mean chamfer 1.62% H against 1.77% H with 2, 4 and 0.3).
    candidates : int
        Bones a vertex may depend on (its most influential ones by the starting weights and
        its nearest by distance).
    max_distance : float
        Farthest accepted closest point, in H (5% H: farther means the surface there is another
        part of the body or missing).
    prior : float
        Weight of the pull toward the previous weights (see :data:`REG_LENGTH`).
    sum_weight : float
        Weight of the sum-to-one row (see :data:`REG_LENGTH`).
    smooth_steps : int
        Laplacian smoothing steps after each round.
    samples : int
        Surface samples per frame added to its vertices for the closest-point search.
    bone_distance : (V, B) float array, optional
        Rest distance of each vertex to each bone: candidates beyond a vertex's weighted bones
        are its nearest ones.
    progress : callable, optional
        Called as ``progress(done, total)`` after each round.
    bidirectional : bool
        Targets from both directions (:func:`backward_targets`).
    twist : tuple (bones, heads, axes), optional
        Refit, before each round's weights, the roll of these bones about their axes through
        their heads on every frame (:func:`fit_bone_motions` "twist": no joint moves); ``heads``
        and ``axes`` are (F, B, 3). The frames' rotations are then returned too.
    return_motions : bool
        Return ``(weights, rotation, translation)``.
    clouds, trees : sequences, optional
        The surfaces' samples (:func:`_surface_samples`) and their ``cKDTree``, when already
        made (else made here with ``samples``).
    workers : int
        Threads of the closest-point queries.
    tangential : float
        Weight of each closest point's offset along the captured surface (its normal's plane)
        against its offset across it: 1 point-to-point, 0 point-to-plane (the bind's default,
        :data:`core.output.bind.TANGENTIAL`).

    Returns
    -------
    (V, B) float array, or the tuple with the refitted (F, B, 3, 3) and (F, B, 3) motions
    """
    steps = iter_refine_weights(vertices, faces, weights, rotation, translation, surfaces,
                                height, iterations, candidates, max_distance, prior, sum_weight,
                                smooth_steps, samples, bone_distance, bidirectional, twist,
                                return_motions, clouds, trees, workers, tangential)
    return drain(steps, None if progress is None else lambda item: progress(*item))


def iter_refine_weights(vertices, faces, weights, rotation, translation, surfaces,
                        height: float, iterations: int = 3, candidates: int = 6,
                        max_distance: float = 0.05, prior: float = 0.05, sum_weight: float = 3.0,
                        smooth_steps: int = 3, samples: int = 30000, bone_distance=None,
                        bidirectional: bool = False, twist=None, return_motions: bool = False,
                        clouds=None, trees=None, workers: int = 1, tangential: float = 1.0):
    """:func:`refine_weights` as a generator: yields ``(round, rounds)`` after each round and
    returns what :func:`refine_weights` returns."""
    vertices = np.asarray(vertices, dtype=float)
    weights = np.asarray(weights, dtype=float)
    rotation = np.array(rotation, dtype=float, copy=True)
    translation = np.array(translation, dtype=float, copy=True)
    n_v, n_b = weights.shape
    n_f = len(surfaces)
    if rotation.shape[:2] != (n_f, n_b) or len(vertices) != n_v:
        raise InputError(f"refine: {n_f} surfaces, {n_b} bones and {n_v} vertices do not match "
                         f"motions {rotation.shape[:2]}")
    k = min(int(candidates), n_b)
    if clouds is None:
        clouds = [_surface_samples(s, samples, seed=f) for f, s in enumerate(surfaces)]
    if trees is None:
        trees = [cKDTree(p) for p, _ in clouds]
    limit = max_distance * height
    for it in range(int(iterations)):
        key = weights if bone_distance is None else weights - 1e-6 * bone_distance / height
        cand = np.argsort(-key, axis=1)[:, :k]
        targets = np.full((n_f, n_v, 3), np.nan)
        target_normals = np.full((n_f, n_v, 3), np.nan)
        posed = pose_frames(vertices, weights, rotation, translation)
        normals = _vertex_normals(posed, faces)
        for f in range(n_f):
            found, target_normals[f] = surface_targets(
                posed[f], faces, clouds[f], trees[f], limit, normals=normals[f],
                workers=workers, return_normals=True)
            if bidirectional:
                found = backward_targets(posed[f], faces, clouds[f], limit, found)
            targets[f] = found
        if twist is not None:
            bones, heads, axes = twist
            rotation, translation = fit_twists(vertices, weights, rotation, translation,
                                               targets, heads, axes, bones, posed=posed)
        yield it + 1, int(iterations)
        weights = _fit_weights(vertices, weights, cand, rotation, translation, targets,
                               REG_LENGTH * height, sum_weight, prior,
                               target_normals=target_normals, tangential=tangential)
        weights = smooth_weights(weights, faces, steps=smooth_steps)
    if return_motions:
        return weights, rotation, translation
    return weights


def fit_rest_shape(vertices, faces, weights, rotation, translation, clouds, trees,
                   height: float, rounds: int = 3, prior: float = 0.5, smooth_steps: int = 3,
                   max_distance: float = 0.05, tangential: float = 1.0, anchor=None,
                   workers: int = 1, along_normal: bool = True) -> np.ndarray:
    """Rest positions (V, 3) of the bound mesh fitted to the captured frames: each vertex
    moved in the rest frame so that the skinning carries it nearer the frames' surfaces.

    The rest frame's captured surface is one sample of how the skin sits on the bones: where it
    sits otherwise than on the other frames (a joint estimated a little off on that frame,
    cloth lying differently), every frame the bind poses inherits the difference. With the
    weights and the bone motions held, a posed vertex is affine in its rest position,
    ``p_f = A_f x + c_f`` with ``A_f = sum_b w_b R_fb``, so each round (closest points with
    agreeing normals on every frame, as :func:`refine_weights`) is one small least-squares
    problem per vertex over the frames: the misses measured as the weight fit measures them
    (across the target's surface fully, along it by ``tangential``), a pull of ``prior`` per
    frame with a target toward the ``anchor`` (the captured rest position), the step taken along
    the rest normal only (``along_normal``: the closest points say how far the surface is, not
    where along it a vertex belongs, and a step along the surface skews the rest faces), then
    the steps smoothed ``smooth_steps`` Laplacian steps so neighbours move together (so a step
    leans where the normals turn).

    Parameters
    ----------
    vertices : (V, 3) float array
        The rest mesh (the start; also the anchor unless ``anchor`` is given).
    faces : (T, 3) int array
    weights : (V, B) float array
    rotation, translation : (F, B, 3, 3), (F, B, 3) float arrays
        The bone motions of the frames of ``clouds``.
    clouds, trees : sequences of length F
        :func:`_surface_samples` of each frame and a ``cKDTree`` of its points.
    height : float
        Body height H (``max_distance`` is in H, as :func:`refine_weights`).
    rounds, prior, smooth_steps, max_distance, tangential, along_normal
        As above (``prior`` > 0).
    anchor : (V, 3) float array, optional
    workers : int
        Threads of the closest-point queries.

    Returns
    -------
    (V, 3) float array
    """
    if not prior > 0:
        raise InputError(f"rest shape: the pull toward the captured rest frame must be > 0, "
                         f"not {prior}")
    rest = np.array(vertices, dtype=float, copy=True)
    anchor = rest.copy() if anchor is None else np.asarray(anchor, dtype=float)
    weights = np.asarray(weights, dtype=float)
    n_v = len(rest)
    blend = np.einsum("vb,fbij->fvij", weights, rotation)                 # A_f (F, V, 3, 3)
    adj = vertex_adjacency(n_v, faces)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    mean_op = sparse.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1), 0.0)) @ adj
    limit = max_distance * height
    eye = np.eye(3)
    rest_normals = _vertex_normals(anchor, faces)
    for _ in range(int(rounds)):
        posed = pose_frames(rest, weights, rotation, translation)
        normals = _vertex_normals(posed, faces)
        lhs = np.zeros((n_v, 3, 3))
        rhs = np.zeros((n_v, 3))
        count = np.zeros(n_v)
        for f in range(len(clouds)):
            target, t_normal = surface_targets(posed[f], faces, clouds[f], trees[f], limit,
                                               normals=normals[f], workers=workers,
                                               return_normals=True)
            seen = np.isfinite(target[:, 0])
            nrm = np.where(seen[:, None], np.nan_to_num(t_normal), 0.0)
            nn = nrm[:, :, None] * nrm[:, None, :]
            metric = nn + tangential ** 2 * (eye - nn)                  # P^T P of the fit
            a_m = np.matmul(np.swapaxes(blend[f], 1, 2), metric) * seen[:, None, None]
            lhs += np.matmul(a_m, blend[f])
            rhs += np.einsum("vij,vj->vi", a_m, np.where(seen[:, None], target - posed[f], 0.0))
            count += seen
        lhs += (prior * np.maximum(count, 1.0))[:, None, None] * eye
        rhs += (prior * count)[:, None] * (anchor - rest)
        if along_normal:
            # The same problem restricted to x + s n: one unknown s per vertex.
            step = rest_normals * (np.einsum("vi,vi->v", rest_normals, rhs)
                                   / np.einsum("vi,vij,vj->v", rest_normals, lhs,
                                               rest_normals))[:, None]
        else:
            step = np.linalg.solve(lhs, rhs[..., None])[..., 0]
        # The steps smoothed as vectors (smoothing the lengths along each vertex's own normal
        # skews the rest faces where the normals turn: samba's largest edge of the rest shape
        # 2.1x its captured length against 1.4x, crane 2.4x against 1.9x, and more tears).
        for _ in range(int(smooth_steps)):
            step = np.where((degree > 0)[:, None], 0.5 * step + 0.5 * (mean_op @ step), step)
        rest += step
    return rest

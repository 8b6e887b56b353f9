"""Per-vertex skinning weights of the bound mesh (the paper's segmentation carried to the skin).

The paper segments the body into rigid parts (sec. 2.3-2.4); a bound mesh needs each vertex's
share of every bone. ``skin_weights`` starts from the region labels the pipeline assigns (each
vertex's pERG region mapped to a bone) or, without labels, from the distance of each vertex to
every bone segment, then smooths the weights across the joints with a few steps of explicit
mesh-Laplacian diffusion (``scipy.sparse`` adjacency of the mesh's edges), so the skin bends
instead of tearing. Rows sum to 1; tiny influences are pruned.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from ..errors import InputError


def segment_distances(points: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """Distances (V, B) from each point to each segment ``heads[b] -> tails[b]``."""
    points = np.asarray(points, dtype=float)
    heads = np.asarray(heads, dtype=float)
    axis = np.asarray(tails, dtype=float) - heads
    length2 = np.maximum(np.sum(axis * axis, axis=1), 1e-18)
    rel = points[:, None, :] - heads[None, :, :]
    t = np.clip(np.einsum("vbk,bk->vb", rel, axis) / length2, 0.0, 1.0)
    nearest = heads[None] + t[..., None] * axis[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2)


def vertex_adjacency(n_vertices: int, faces: np.ndarray) -> sparse.csr_matrix:
    """Symmetric 0/1 adjacency (V, V) of the mesh's edges."""
    faces = np.asarray(faces, dtype=np.int64)
    if faces.size == 0:
        return sparse.csr_matrix((n_vertices, n_vertices))
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    data = np.ones(len(edges))
    adj = sparse.coo_matrix((data, (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    adj = ((adj + adj.T) > 0).astype(float)
    return adj.tocsr()


def skin_weights(vertices, faces, heads, tails, labels=None, smooth_steps: int = 4,
                 smooth_rate: float = 0.5, sharpness: float = 8.0,
                 prune: float = 0.01) -> np.ndarray:
    """Skinning weights (V, B), each row summing to 1.

    Parameters
    ----------
    vertices : (V, 3) array
    faces : (T, 3) int array
    heads, tails : (B, 3) arrays
        Bone segments in the mesh's coordinates.
    labels : (V,) int array, optional
        Bone index of each vertex's body region (from the pipeline's segmentation); negative
        for unlabelled vertices, which fall back to the distance rule.
    smooth_steps : int
        Steps of Laplacian diffusion ``w <- (1 - a) w + a * mean(neighbours' w)``.
    smooth_rate : float
        The diffusion rate ``a`` in (0, 1].
    sharpness : float
        Falloff of the distance rule: ``exp(-sharpness * (d - d_min) / d_scale)``, with
        ``d_scale`` the mean distance of the vertices to their nearest bone.
    prune : float
        Influences below this share are dropped (then rows are renormalised).

    Returns
    -------
    (V, B) float array
    """
    vertices = np.asarray(vertices, dtype=float)
    heads = np.asarray(heads, dtype=float)
    tails = np.asarray(tails, dtype=float)
    n_vertices, n_bones = len(vertices), len(heads)
    if n_bones == 0:
        raise InputError("skinning: the armature has no bones")
    if n_vertices == 0:
        raise InputError("skinning: the mesh has no vertices")
    dist = segment_distances(vertices, heads, tails)
    nearest = dist.min(axis=1, keepdims=True)
    scale = max(float(nearest.mean()), 1e-6)
    weights = np.exp(-sharpness * (dist - nearest) / scale)
    if labels is not None:
        labels = np.asarray(labels, dtype=int)
        if labels.shape != (n_vertices,):
            raise InputError(f"skinning: {labels.shape[0]} labels for {n_vertices} vertices")
        known = (labels >= 0) & (labels < n_bones)
        weights[known] = 0.0
        weights[np.flatnonzero(known), labels[known]] = 1.0
    weights /= weights.sum(axis=1, keepdims=True)

    adj = vertex_adjacency(n_vertices, faces)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    has_nb = degree > 0
    mean_op = sparse.diags(np.where(has_nb, 1.0 / np.maximum(degree, 1), 0.0)) @ adj
    for _ in range(int(smooth_steps)):
        averaged = mean_op @ weights
        weights = np.where(has_nb[:, None], (1 - smooth_rate) * weights + smooth_rate * averaged,
                           weights)
    if prune > 0:
        weights[weights < prune * weights.max(axis=1, keepdims=True)] = 0.0
    weights /= weights.sum(axis=1, keepdims=True)
    return weights

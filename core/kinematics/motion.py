"""Motion of one fixed skeleton over every frame (paper step 7, section 2.5, and beyond it).

Section 2.5 of Mukasa et al. matches the integrated kinematic structure to the pERGs of every
frame, topologically incoherent ones included, "shifting each node in the structure while
maintaining the connectivity of its nodes" (by the deformation of section 2.3.1, Eq. 2-4).
The paper keeps connectivity but lets distances drift; an animator needs one skeleton with one
fixed length per bone, so that the result JSON, the armature and an exported BVH agree.
This module turns per-frame joint observations (the structure's nodes fitted to each frame's
pERG, with a confidence per joint, 0 where a joint could not be observed) into such a skeleton:

1. **Bone lengths**: the weighted median over confident frames of each bone's observed length
   (robust to mis-fitted frames), measured on zero-phase smoothed targets (noise makes observed
   lengths too long); mirrored bones (left and right) pool their observations into one length.
2. **Gap filling**: observations that jump away from both temporal neighbours for one frame
   (second-difference spikes, e.g. a mis-deformed incoherent frame) are set aside; a bone
   direction not observed in a frame is slerped in time between its nearest observed frames
   (held at the ends); a missing root is interpolated linearly.
3. **Per-frame fit**: the root position and unit bone directions minimise
   ``sum_j w_j |FK_j - t_j|^2 + lambda sum_b L_b^2 |d_b - g_b|^2 + w_in sum_s max(0, sd(q_s))^2``
   where ``FK`` is the forward kinematics, ``g`` the gap-filled directions (a weak prior that only
   decides what the observations leave free) and ``q_s`` sample points along every bone that must
   stay inside the body (``sd`` its signed distance, negative inside; the paper blames its own
   errors on edges leaving the mesh, sec. 3.2). Levenberg-Marquardt on the tangent spaces of the
   directions, vectorised over frames, with Cauchy re-weighting of outlying observations (scale:
   the frame's median residual). The body term enters in the last solve only, a few frames at a
   time, so each frame's distance field is built once and released.
4. **Zero-phase smoothing**: the fitted joint paths are split by a Savitzky-Golay filter
   (symmetric, so no lag) into a smooth part and a residual; the residual is soft-thresholded at
   ``smoothing`` times the local noise level estimated from third differences (a white-noise
   estimator that stays near zero on clean motion). Clean data keeps its residual and is left
   practically untouched; noisy data loses the noise. Less trusted frames (lower weights) get a
   proportionally higher threshold. The skeleton is then refitted to the smoothed paths (and to
   the body).
5. **Output**: positions that are exactly the forward kinematics of that skeleton, and per-bone
   world rotations relative to the rest pose as sign-continuous quaternions ``(w, x, y, z)``.

Joint ``j`` (not the root) ends the segment from ``parents[j]`` to ``j``; ``lengths[j]`` is that
segment's length and ``directions[:, j]`` its unit direction. The bone *named* after joint ``j``
(DESIGN.md: "bone of joint j = j -> its first child") starts at ``j``; ``rotations[:, j]`` is the
rotation of that bone (for leaf tips, of the bone ending there).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
from scipy.ndimage import median_filter
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..workers import share_out

__all__ = ["MotionFit", "fit_motion", "forward_kinematics", "bone_lengths", "fill_directions",
           "rigid_groups", "rigid_directions",
           "smooth_zero_phase", "bone_rotations", "local_rotations", "topological_order",
           "temporal_outliers"]

_EPS = 1e-12


@dataclass
class MotionFit:
    """One skeleton fitted to every frame.

    Attributes
    ----------
    lengths : (J,) array
        Length of the segment ``parents[j] -> j`` (0 for the root); constant over frames.
    positions : (F, J, 3) array
        Forward kinematics of ``root``, ``directions`` and ``lengths`` (exactly).
    rotations : (F, J, 4) array
        World rotation of the bone starting at each joint relative to the rest pose, unit
        quaternions ``(w, x, y, z)`` (Blender's order), identity at ``rest_frame``, no sign flips
        between consecutive frames. Leaf tips carry the rotation of the bone ending there.
    rest_positions : (J, 3) array
        The fitted pose at ``rest_frame``.
    residuals : (F,) array
        Weighted RMS distance of the fitted joints to the observed targets (NaN where a frame has
        no observation).
    root : (F, 3) array
        Root position per frame.
    directions : (F, J, 3) array
        Unit direction of segment ``parents[j] -> j`` (the root's entry is ``(0, 0, 1)``).
    joint_residuals : (F, J) array
        Distance of each fitted joint to its target, NaN where the weight is 0.
    filled : (F, J) bool array
        Joints whose target had weight 0 (placed from the fit, the prior and their neighbours).
    rest_frame : int
        Index (0-based, into the frame axis) of the rest pose.
    noise : (J,) array
        Median estimated white-noise level (standard deviation per coordinate) of each joint's
        fitted path before smoothing (the fit itself already removes part of the targets' noise).
    outside : (F,) array
        Largest signed distance outside the body of the bone sample points after the fit (0 when
        every sample is inside; NaN when no ``inside`` test was given).
    rejected : (F, J) bool array
        Observations set aside as temporal spikes (also counted in ``filled``).
    """

    lengths: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray
    rest_positions: np.ndarray
    residuals: np.ndarray
    root: np.ndarray
    directions: np.ndarray
    joint_residuals: np.ndarray
    filled: np.ndarray
    rest_frame: int
    noise: np.ndarray
    outside: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rejected: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))


# ---------------------------------------------------------------------------------------------
# tree helpers


def topological_order(parents) -> np.ndarray:
    """Joint indices with every parent before its children (breadth first from the root).

    Parameters
    ----------
    parents : (J,) int sequence
        Parent index of each joint, -1 for the root (exactly one).

    Returns
    -------
    (J,) int array

    Raises
    ------
    InputError
        No root, several roots, a parent out of range or a cycle.
    """
    parents = np.asarray(parents, dtype=int)
    n = len(parents)
    roots = np.flatnonzero(parents < 0)
    if len(roots) != 1:
        raise InputError(f"parents: expected exactly one root (-1), found {len(roots)}")
    if np.any(parents >= n):
        raise InputError("parents: parent index out of range")
    children = [[] for _ in range(n)]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    order = [int(roots[0])]
    k = 0
    while k < len(order):
        order.extend(children[order[k]])
        k += 1
    if len(order) != n:
        raise InputError("parents: the joints do not form one tree (a cycle or a detached part)")
    return np.asarray(order)


def _children(parents) -> list:
    ch = [[] for _ in range(len(parents))]
    for j, p in enumerate(parents):
        if p >= 0:
            ch[int(p)].append(j)
    return ch


def _ancestor_matrix(parents, order) -> np.ndarray:
    """A[i, k] = 1 when segment k (parents[k] -> k) lies on the path root -> i."""
    n = len(parents)
    A = np.zeros((n, n))
    for j in order:
        p = parents[j]
        if p >= 0:
            A[j] = A[p]
            A[j, j] = 1.0
    return A


def _normalize(v, axis=-1):
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, _EPS)


def _tangent_basis(d):
    """Two unit vectors spanning the plane perpendicular to each unit vector: (..., 3, 2)."""
    a = np.zeros_like(d)
    use_y = np.abs(d[..., 0]) > 0.9
    a[..., 0] = ~use_y
    a[..., 1] = use_y
    b1 = _normalize(np.cross(d, a))
    b2 = np.cross(d, b1)
    return np.stack([b1, b2], axis=-1)


def _cross_matrix(v):
    """``[v]x`` (..., 3, 3), with ``[v]x w = v x w``."""
    m = np.zeros(v.shape[:-1] + (3, 3))
    m[..., 0, 1], m[..., 0, 2] = -v[..., 2], v[..., 1]
    m[..., 1, 0], m[..., 1, 2] = v[..., 2], -v[..., 0]
    m[..., 2, 0], m[..., 2, 1] = -v[..., 1], v[..., 0]
    return m


def rigid_groups(parents) -> list:
    """The rigid parts of a skeleton: every joint with several children, with those children.

    In the paper's sense a rigid part is what the velocity clustering groups (Eq. 5-6): where
    the structure branches, the segments that leave the branching joint belong to one body (the
    pelvis carries the lower spine and both hip joints; the chest carries the neck and the
    clavicles), so they turn together and keep every pairwise distance. That is also a BVH
    joint's semantics: one rotation for all its children.

    Returns
    -------
    list of (joint, tuple of child joints)
    """
    return [(j, tuple(kids)) for j, kids in enumerate(_children(np.asarray(parents, int)))
            if len(kids) >= 2]


def _kabsch(a, b, w):
    """Rotations (F, 3, 3) minimising ``sum_i w_i |R a_i - b_i|^2`` for a (K, 3) or (F, K, 3),
    b (F, K, 3), w (F, K)."""
    a = np.broadcast_to(a, b.shape)
    H = np.einsum("fk,fki,fkj->fij", w, a, b)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    sign = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    sign[sign == 0] = 1.0
    D = np.zeros((len(b), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = sign
    return V @ D @ np.swapaxes(U, 1, 2)


def rigid_directions(groups, directions, lengths, weights, rest_frame=None):
    """Directions in which every rigid part keeps one shape over all frames.

    Each part's shape (its children's offsets from the branching joint) is the weighted
    Procrustes mean of the frames where all its segments are observed (``weights`` > 0); every
    frame then takes the rotation of that shape that best matches its directions (Kabsch,
    weighted), so the children's directions are that rotation of the shape.

    Parameters
    ----------
    groups : list of (joint, children)  (:func:`rigid_groups`)
    directions : (F, J, 3) array
        Unit segment directions (gap-filled: every frame has one).
    lengths : (J,) array
    weights : (F, J) array
        Trust of each segment's direction per frame (0: filled, not observed).
    rest_frame : int, optional
        The frame the shape's first estimate comes from (default the best observed frame).

    Returns
    -------
    directions : (F, J, 3) array
    shapes : dict joint -> (K, 3) array of the children's offsets in the rest frame's axes
    """
    d = np.array(directions, dtype=float)
    L = np.asarray(lengths, dtype=float)
    shapes = {}
    for p, kids in groups:
        kids = list(kids)
        V = L[kids][None, :, None] * d[:, kids]                    # (F,K,3)
        w = np.asarray(weights, dtype=float)[:, kids]
        full = np.all(w > 0, axis=1)
        wf = np.where(full, w.min(axis=1), 0.0)
        if not np.any(wf > 0):
            wf = np.ones(len(d))
        ref = int(rest_frame) if rest_frame is not None and wf[int(rest_frame)] > 0 else             int(np.argmax(wf))
        shape = V[ref].copy()
        for _ in range(3):
            R = _kabsch(shape, V, np.ones_like(w))
            back = np.einsum("fji,fkj->fki", R, V)                 # R^T v: into the shape's axes
            mean = np.einsum("f,fki->ki", wf, back) / wf.sum()
            shape = L[kids][:, None] * _normalize(mean)
        # every frame: the best rotation of the shape, the observed segments counting most
        R = _kabsch(shape, V, np.maximum(w, 1e-3))
        d[:, kids] = _normalize(np.einsum("fij,kj->fki", R, shape))
        shapes[p] = shape
    return d, shapes


# ---------------------------------------------------------------------------------------------
# forward kinematics, lengths, gap filling


def forward_kinematics(parents, root, directions, lengths) -> np.ndarray:
    """Joint positions of a skeleton from its root path, bone directions and lengths.

    Parameters
    ----------
    parents : (J,) int sequence
        Parent index per joint, -1 for the root.
    root : (F, 3) or (3,) array
        Root position per frame.
    directions : (F, J, 3) or (J, 3) array
        Direction of segment ``parents[j] -> j`` (normalised here; the root's entry is ignored).
    lengths : (J,) array
        Segment lengths (the root's entry is ignored).

    Returns
    -------
    (F, J, 3) or (J, 3) array
        ``p[root] = root``, ``p[j] = p[parents[j]] + lengths[j] * unit(directions[j])``.
    """
    parents = np.asarray(parents, dtype=int)
    single = np.ndim(directions) == 2
    d = np.atleast_3d(np.asarray(directions, dtype=float)) if not single else \
        np.asarray(directions, dtype=float)[None]
    r = np.asarray(root, dtype=float).reshape(-1, 3)
    if r.shape[0] == 1 and d.shape[0] > 1:
        r = np.repeat(r, d.shape[0], axis=0)
    L = np.asarray(lengths, dtype=float)
    order = topological_order(parents)
    d = _normalize(d)
    p = np.empty_like(d)
    for j in order:
        pj = parents[j]
        p[:, j] = r if pj < 0 else p[:, pj] + L[j] * d[:, j]
    return p[0] if single else p


def _weighted_median(values, weights):
    """Weighted median along axis 0 of (F, K) arrays; NaN where a column has no weight."""
    idx = np.argsort(values, axis=0)
    v = np.take_along_axis(values, idx, axis=0)
    w = np.take_along_axis(weights, idx, axis=0)
    c = np.cumsum(w, axis=0)
    tot = c[-1]
    k = np.argmax(c >= 0.5 * tot[None], axis=0)
    out = v[k, np.arange(v.shape[1])]
    return np.where(tot > 0, out, np.nan)


def bone_lengths(parents, targets, weights, mirror=()) -> np.ndarray:
    """Robust segment lengths: weighted median of the observed lengths over confident frames.

    A segment's weight in a frame is the smaller of its two end joints' weights. (Noise on the
    ends makes observed lengths too long, ``E|v + n|^2 = |v|^2 + 3 s_a^2 + 3 s_b^2``:
    :func:`fit_motion` passes zero-phase smoothed targets.)

    Parameters
    ----------
    parents : (J,) ints
    targets : (F, J, 3) array
    weights : (F, J) array, >= 0
    mirror : sequence of (j, k)
        Joints whose segments mirror each other (a body's left and right limbs): both take
        the weighted median of the two segments' observations together.

    Returns
    -------
    (J,) array
        0 for the root.

    Raises
    ------
    InputError
        A segment is never observed with both ends.
    """
    parents = np.asarray(parents, dtype=int)
    J = len(parents)
    L = np.zeros(J)
    nr = np.flatnonzero(parents >= 0)
    seg = np.linalg.norm(targets[:, nr] - targets[:, parents[nr]], axis=-1)
    w = np.minimum(weights[:, nr], weights[:, parents[nr]])
    seg = np.where(np.isfinite(seg), seg, 0.0)
    med = _weighted_median(seg, w)
    bad = ~np.isfinite(med)
    if np.any(bad):
        raise InputError(f"weights: joint {int(nr[np.flatnonzero(bad)[0]])} is never observed "
                         "together with its parent")
    L[nr] = med
    column = {j: c for c, j in enumerate(nr)}
    for a, b in mirror:
        if a in column and b in column:
            ca, cb = column[a], column[b]
            both = _weighted_median(np.concatenate([seg[:, ca], seg[:, cb]])[:, None],
                                    np.concatenate([w[:, ca], w[:, cb]])[:, None])[0]
            if np.isfinite(both):
                L[a] = L[b] = both
    return L


def _slerp(a, b, t):
    """Spherical interpolation between unit vectors a, b (..., 3) at t (...)."""
    dot = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
    om = np.arccos(dot)
    so = np.sin(om)
    t = np.asarray(t, dtype=float)
    small = so < 1e-6
    s0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * om) / np.where(small, 1.0, so))
    s1 = np.where(small, t, np.sin(t * om) / np.where(small, 1.0, so))
    out = s0[..., None] * a + s1[..., None] * b
    # antiparallel ends: go through a perpendicular direction
    anti = small & (dot < 0)
    if np.any(anti):
        perp = _tangent_basis(a[anti])[..., 0]
        ang = np.pi * t[anti] if np.ndim(t) else np.pi * t
        out[anti] = np.cos(ang)[..., None] * a[anti] + np.sin(ang)[..., None] * perp
    return _normalize(out)


def fill_directions(directions, known) -> np.ndarray:
    """Fill unobserved unit directions by slerp between the nearest observed frames.

    Parameters
    ----------
    directions : (F, K, 3) array
        Unit vectors (entries where ``known`` is False are ignored).
    known : (F, K) bool array

    Returns
    -------
    (F, K, 3) array
        Observed entries unchanged; gaps slerped, ends held. Columns never observed are
        returned as given.
    """
    d = np.array(directions, dtype=float)
    F = d.shape[0]
    t = np.arange(F)
    for k in range(d.shape[1]):
        kn = np.flatnonzero(known[:, k])
        if len(kn) == 0 or len(kn) == F:
            continue
        miss = np.flatnonzero(~known[:, k])
        pos = np.searchsorted(kn, miss)
        lo = kn[np.clip(pos - 1, 0, len(kn) - 1)]
        hi = kn[np.clip(pos, 0, len(kn) - 1)]
        lo = np.where(pos == 0, hi, lo)
        hi = np.where(pos == len(kn), lo, hi)
        span = np.maximum(hi - lo, 1)
        frac = np.where(hi == lo, 0.0, (t[miss] - lo) / span)
        d[miss, k] = _slerp(d[lo, k], d[hi, k], frac)
    return d


def _fill_linear(x, known):
    """(F, 3) path with gaps linearly interpolated (ends held)."""
    x = np.array(x, dtype=float)
    kn = np.flatnonzero(known)
    if len(kn) == 0 or len(kn) == len(x):
        return x
    t = np.arange(len(x))
    for c in range(3):
        x[:, c] = np.interp(t, kn, x[kn, c])
    return x


# ---------------------------------------------------------------------------------------------
# zero-phase smoothing


def temporal_outliers(targets, weights, threshold=4.0, window=15, floor=0.0):
    """Observations that jump away from both temporal neighbours for one frame (spikes).

    The second difference ``x[t-1] - 2 x[t] + x[t+1]`` of a one-frame spike of size ``s`` is
    ``2 s`` at the spike and ``s`` beside it, while steady motion keeps it at its acceleration.
    An observation is a spike when its second difference is the largest of its three, exceeds
    ``threshold`` times the joint's local typical one (1.4826 times the running median over
    ``window`` frames) and ``floor``, and points against both neighbours' displacement.

    Parameters
    ----------
    targets : (F, J, 3) array
    weights : (F, J) array
        Only observations with weight > 0 whose neighbours are observed are judged.
    threshold : float
    window : int
        Frames of the running median.
    floor : float
        Smallest second difference (world units) that can be a spike.

    Returns
    -------
    (F, J) bool array
    """
    T = np.asarray(targets, dtype=float)
    ok = np.asarray(weights) > 0
    F, J = ok.shape
    out = np.zeros((F, J), bool)
    if F < 5:
        return out
    Tz = np.where(ok[..., None], T, 0.0)
    d2 = Tz[:-2] - 2.0 * Tz[1:-1] + Tz[2:]                       # (F-2, J, 3) at frames 1..F-2
    valid = ok[:-2] & ok[1:-1] & ok[2:]
    mag = np.where(valid, np.linalg.norm(d2, axis=-1), 0.0)
    typ = 1.4826 * median_filter(np.where(valid, mag, 0.0), size=(max(3, window | 1), 1),
                                 mode="nearest")
    left = np.concatenate([np.zeros((1, J)), mag[:-1]])
    right = np.concatenate([mag[1:], np.zeros((1, J))])
    # a spike moves away from the line of its neighbours: both neighbour steps point inwards
    a = Tz[1:-1] - Tz[:-2]
    b = Tz[2:] - Tz[1:-1]
    against = np.sum(a * b, axis=-1) < 0
    spike = valid & (mag >= left) & (mag >= right) & (mag > threshold * typ) & (mag > floor) \
        & against
    out[1:-1] = spike
    return out


def _noise_level(x, window):
    """Local white-noise standard deviation (per coordinate) of (F, K, 3) signals, (F, K).

    Third differences of white noise of deviation s have deviation sqrt(20) s per coordinate;
    the norm of a 3-vector of such has median about 1.538 * sqrt(20) s. Smooth motion has small
    third differences, so the estimate stays low on clean data.
    """
    F = x.shape[0]
    if F < 4:
        return np.zeros(x.shape[:2])
    d3 = np.linalg.norm(np.diff(x, n=3, axis=0), axis=-1)  # (F-3, K)
    d3 = np.concatenate([d3[:1], d3[:1], d3, d3[-1:]], axis=0)
    win = max(3, min(window, F) | 1)
    med = median_filter(d3, size=(win, 1), mode="nearest")
    # fast real motion raises third differences locally: never above the sequence's median
    med = np.minimum(med, np.median(d3, axis=0, keepdims=True))
    return med / (1.538 * np.sqrt(20.0))


def smooth_zero_phase(x, smoothing=2.0, window=7, polyorder=2, noise_window=31,
                      confidence=None):
    """Zero-phase denoising of (F, K, 3) signals that leaves clean data (nearly) untouched.

    The Savitzky-Golay filter (symmetric, hence no lag) splits the signal into a smooth part and
    a residual; the residual is soft-thresholded (by its 3-vector norm) at ``smoothing`` times
    the local noise level, so residual beyond the noise (real fast motion) is kept.

    Parameters
    ----------
    x : (F, K, 3) array
    smoothing : float
        Threshold in multiples of the estimated noise deviation; 0 disables smoothing,
        ``np.inf`` gives the plain Savitzky-Golay filter.
    window : int
        Savitzky-Golay window in frames (odd; reduced for short sequences).
    polyorder : int
        Savitzky-Golay polynomial order.
    noise_window : int
        Frames over which the local noise level is estimated (running median).
    confidence : (F, K) array, optional
        Relative confidence (0..1) of each sample: the threshold is divided by it (down to a
        quarter), so less trusted frames are smoothed harder.

    Returns
    -------
    smoothed : (F, K, 3) array
    noise : (F, K) array
        The estimated noise deviation.
    """
    x = np.asarray(x, dtype=float)
    F = x.shape[0]
    noise = _noise_level(x, noise_window)
    if not smoothing or smoothing <= 0:
        return x.copy(), noise
    win = min(int(window) | 1, F if F % 2 else F - 1)
    if win <= polyorder + 1:
        return x.copy(), noise
    s = savgol_filter(x, win, polyorder, axis=0, mode="interp")
    if np.isinf(smoothing):
        return s, noise
    e = x - s
    en = np.linalg.norm(e, axis=-1)
    tau = smoothing * noise if confidence is None else \
        smoothing * noise / np.clip(np.asarray(confidence, dtype=float), 0.25, 1.0)
    gain = np.clip(1.0 - tau / np.maximum(en, _EPS), 0.0, 1.0)
    return s + gain[..., None] * e, noise


# ---------------------------------------------------------------------------------------------
# inside test


def _as_sdf(fn):
    """Return f(points (N,3)) -> (N,) float, negative inside, and whether it is boolean."""
    if fn is None:
        return None
    if hasattr(fn, "signed_distance"):
        return fn.signed_distance
    if hasattr(fn, "contains") and not callable(fn):
        return fn.contains
    if not callable(fn):
        raise InputError("inside: expected a callable or an object with signed_distance()")
    return fn


_PROBES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_DIRS26 = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                    if (a, b, c) != (0, 0, 0)], float)
_DIRS26 /= np.linalg.norm(_DIRS26, axis=1, keepdims=True)
_RADII = np.array([1.0, 2.0, 4.0, 8.0])


def _inside_eval(fn, pts, h):
    """Signed distance (positive outside) and outward unit normal at points.

    A float result is taken as a signed distance (negative inside) and differentiated by central
    differences of step h. A boolean result is a containment test: an outside point probes 26
    directions at radii h, 2h, 4h, 8h; its distance is the smallest radius reaching inside and
    its outward normal points away from the inside probes at that radius (points inside get
    ``-h``; points with no inside probe are left alone).
    """
    n = len(pts)
    first = np.asarray(fn(pts[:1])) if n else np.zeros(0)
    if first.dtype == bool:
        c = ~np.asarray(fn(pts), dtype=bool)
        sd = np.full(n, -h)
        normal = np.zeros((n, 3))
        out = np.flatnonzero(c)
        if len(out):
            offs = (h * _RADII[:, None, None] * _DIRS26[None]).reshape(-1, 3)     # (4*26, 3)
            probe = pts[out][:, None, :] + offs[None]
            ins = np.asarray(fn(probe.reshape(-1, 3)), dtype=bool).reshape(len(out), 4, 26)
            anyr = ins.any(-1)                                                   # (n_out, 4)
            has = anyr.any(-1)
            k = np.argmax(anyr, axis=-1)
            sel = ins[np.arange(len(out)), k]                                    # (n_out, 26)
            g = -(sel[..., None] * _DIRS26[None]).sum(1)
            gn = np.linalg.norm(g, axis=-1, keepdims=True)
            nrm = np.where(gn > _EPS, g / np.maximum(gn, _EPS), 0.0)
            sd[out] = np.where(has, h * _RADII[k], 0.0)
            normal[out] = np.where(has[:, None], nrm, 0.0)
        return sd, normal
    probe = (pts[:, None, :] + h * _PROBES[None]).reshape(-1, 3)
    val = np.asarray(fn(np.concatenate([pts, probe], axis=0)), dtype=float)
    sd = val[:n]
    pv = val[n:].reshape(n, 6)
    g = np.stack([pv[:, 0] - pv[:, 1], pv[:, 2] - pv[:, 3], pv[:, 4] - pv[:, 5]], -1) / (2 * h)
    gn = np.linalg.norm(g, axis=-1, keepdims=True)
    normal = np.where(gn > _EPS, g / np.maximum(gn, _EPS), 0.0)
    return sd, normal


# ---------------------------------------------------------------------------------------------
# the body's surface around the bones


#: Surface samples per frame for the surface term (boundary voxels, evenly thinned).
SURFACE_SAMPLES = 1500


def surface_samples(occupancy, count: int = SURFACE_SAMPLES):
    """Points on the body's surface: the centres of the occupancy's boundary voxels, thinned
    evenly to at most ``count`` (deterministic). None when the object has no grid."""
    from scipy.ndimage import binary_erosion
    packed = getattr(occupancy, "_grid", 1) is None
    grid = getattr(occupancy, "grid", None)
    if grid is None:
        return None
    boundary = grid & ~binary_erosion(grid)
    if packed:
        occupancy._grid = None          # a long sequence keeps its grids packed
    idx = np.argwhere(boundary)
    if len(idx) > count:
        idx = idx[np.linspace(0, len(idx) - 1, count).astype(int)]
    return np.asarray(occupancy.origin) + occupancy.pitch * idx


def _nearest_bone_samples(points, samples, radii):
    """For each surface point the bone sample whose body surface it lies on (least distance
    beyond that sample's radius), and the distance to it."""
    dist = np.linalg.norm(points[:, None, :] - samples[None], axis=-1)      # (n, Ns)
    k = np.argmin(dist - radii[None], axis=1)
    return k, dist[np.arange(len(points)), k]


def body_radii(samples, points, iterations: int = 2):
    """The body's radius around each bone sample point (Ns, 3), measured on surface points
    (n, 3) of the same frame: the median distance of the points that lie on its part of the
    surface. Samples no point belongs to take the median radius."""
    radii = np.zeros(len(samples))
    for _ in range(iterations):
        k, dist = _nearest_bone_samples(points, samples, radii)
        found = np.zeros(len(samples), bool)
        for i in np.unique(k):
            radii[i] = float(np.median(dist[k == i]))
            found[i] = True
        fill = float(np.median(radii[found])) if np.any(found) else 0.0
        radii[~found] = fill
    return radii


def surface_targets(samples, radii, points, weight):
    """Targets (Ns, 3) and weights (Ns,) that draw each bone sample to the middle of its part of
    the body's surface: every surface point is given to the bone sample whose surface it lies
    on, projected inwards by that sample's radius; a sample's target is the mean projection of
    its points, its weight ``weight`` times its share of the points (relative to an even share).
    Points farther than twice the radius from every sample's surface (loose cloth, a touching
    limb's seam) are left out."""
    Ns = len(samples)
    Y = samples.copy()
    Wt = np.zeros(Ns)
    if points is None or len(points) == 0:
        return Y, Wt
    k, dist = _nearest_bone_samples(points, samples, radii)
    keep = np.abs(dist - radii[k]) < 2.0 * radii[k]
    k, dist, pts = k[keep], dist[keep], points[keep]
    if len(k) == 0:
        return Y, Wt
    u = (pts - samples[k]) / np.maximum(dist, _EPS)[:, None]
    projected = pts - radii[k][:, None] * u
    count = np.bincount(k, minlength=Ns).astype(float)
    total = np.zeros((Ns, 3))
    np.add.at(total, k, projected)
    has = count > 0
    Y[has] = total[has] / count[has, None]
    Wt = weight * np.minimum(count / (len(k) / Ns), 2.0)
    return Y, Wt


# ---------------------------------------------------------------------------------------------
# the per-frame solver


def _batched_spd_solve(A, b):
    """Solve A x = b for a stack of small SPD matrices (F, n, n), (F, n) by Cholesky.

    The triangular solves run column by column in numpy over the whole stack: for thousands of
    50x50 systems this beats ``np.linalg.solve`` (one threaded LAPACK call per matrix).
    """
    F, n, _ = A.shape
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        scale = np.maximum(np.abs(np.diagonal(A, axis1=1, axis2=2)).max(1), 1e-300)
        return np.linalg.solve(A + 1e-10 * scale[:, None, None] * np.eye(n), b[..., None])[..., 0]
    y = np.zeros((F, n))
    for k in range(n):
        y[:, k] = (b[:, k] - np.einsum("fi,fi->f", L[:, k, :k], y[:, :k])) / L[:, k, k]
    x = np.zeros((F, n))
    for k in range(n - 1, -1, -1):
        x[:, k] = (y[:, k] - np.einsum("fi,fi->f", L[:, k + 1:, k], x[:, k + 1:])) / L[:, k, k]
    return x


class _Problem:
    """Vectorised Levenberg-Marquardt over all frames at once (see module docstring, step 3).

    Unknowns per frame: the root position and, for every segment ``parents[k] -> k``, either its
    own unit direction (two tangent parameters) or, when its parent has several children, the
    rotation that the parent's rigid part shares with its siblings (three parameters for the
    whole part, :func:`rigid_groups`): a rigid part's children keep their relative placement.
    """

    def __init__(self, parents, lengths, samples, inside, inside_weight, inside_step, margin,
                 groups=()):
        self.parents = np.asarray(parents, dtype=int)
        self.order = topological_order(self.parents)
        self.L = np.asarray(lengths, dtype=float)
        J = len(self.parents)
        self.J = J
        self.A = _ancestor_matrix(self.parents, self.order)
        nr = np.flatnonzero(self.parents >= 0)
        self.groups = [(int(p), tuple(int(k) for k in kids)) for p, kids in groups]
        in_group = {k for _, kids in self.groups for k in kids}
        self.free = [int(k) for k in nr if k not in in_group]
        self.free_offset = 3 + 2 * np.arange(len(self.free))
        self.group_offset = 3 + 2 * len(self.free) + 3 * np.arange(len(self.groups))
        self.n_u = 3 + 2 * len(self.free) + 3 * len(self.groups)
        nr = nr[self.L[nr] > 0]
        s = np.asarray(samples, dtype=float)
        self.inside = inside
        if inside is not None and len(s) and len(nr):
            rows = []
            for k in nr:
                for sv in s:
                    row = self.A[self.parents[k]].copy()
                    row[k] += sv
                    rows.append(row)
            self.C = np.asarray(rows)
        else:
            self.C = np.zeros((0, J))
        self.w_in = float(inside_weight)
        self.h = float(inside_step)
        self.margin = float(margin)
        self.surface = None          # per frame: (n, 3) surface samples, or None
        self.radii = None            # (Ns,) body radius around each bone sample
        self.w_surface = 0.0

    def points(self, r, d, P):
        return r[:, None, :] + np.einsum("nm,fma->fna", P, self.L[None, :, None] * d,
                                         optimize=True)

    def inside_terms(self, r, d, frames=None):
        """Targets and weights of the bone sample points: projections of outside samples."""
        F = r.shape[0]
        frames = np.arange(F) if frames is None else frames
        Ns = self.C.shape[0]
        Y = np.zeros((F, Ns, 3))
        W = np.zeros((F, Ns))
        pen = np.zeros(F)
        worst = np.zeros(F)
        if Ns == 0:
            return Y, W, pen, worst
        q = self.points(r, d, self.C)
        for i, f in enumerate(frames):
            fn = self.inside[f]
            if fn is None:
                Y[i] = q[i]
                continue
            sd, nrm = _inside_eval(fn, q[i], self.h)
            viol = sd + self.margin
            out = viol > 0
            Y[i] = q[i] - np.where(out, viol, 0.0)[:, None] * nrm
            W[i] = np.where(out, self.w_in, 0.0)
            pen[i] = self.w_in * np.sum(np.where(out, viol, 0.0) ** 2)
            worst[i] = max(0.0, float(sd.max()))
            if self.w_surface > 0 and self.surface is not None and self.surface[f] is not None:
                Ys, Ws = surface_targets(q[i], self.radii, self.surface[f], self.w_surface)
                pen[i] += float(np.sum(Ws * np.sum((q[i] - Ys) ** 2, -1)))
                total = W[i] + Ws
                Y[i] = np.where(total[:, None] > 0, (W[i][:, None] * Y[i] + Ws[:, None] * Ys)
                                / np.maximum(total, _EPS)[:, None], q[i])
                W[i] = total
        return Y, W, pen, worst

    def cost(self, r, d, T, Wt, G, lam, r0, lam_r):
        res = self.points(r, d, self.A) - T
        c = np.sum(Wt * np.sum(res ** 2, -1), 1)
        c += np.sum(lam * (self.L[None] ** 2) * np.sum((d - G) ** 2, -1), 1)
        c += lam_r * np.sum((r - r0) ** 2, -1)
        return c

    def _direction_jacobian(self, d):
        """``M`` (F, J, 3, n_u - 3): the change of each segment's direction per parameter, and
        the tangent bases of the free segments (F, n_free, 3, 2)."""
        F, J = d.shape[:2]
        M = np.zeros((F, J, 3, self.n_u - 3))
        B = _tangent_basis(d[:, self.free]) if self.free else np.zeros((F, 0, 3, 2))
        for i, (k, o) in enumerate(zip(self.free, self.free_offset - 3)):
            M[:, k, :, o:o + 2] = B[:, i]
        for (_, kids), o in zip(self.groups, self.group_offset - 3):
            # a rotation w of the part turns each child's direction by w x d = -[d]x w
            M[:, list(kids), :, o:o + 3] = -_cross_matrix(d[:, list(kids)])
        return M, B

    def _normal_equations(self, r, d, Y, W, G, lam, r0, lam_r, P):
        """Gauss-Newton system (H, g) of the frames given, and the free tangent bases."""
        F, J = d.shape[:2]
        L = self.L
        n_u = self.n_u
        M, B = self._direction_jacobian(d)
        Gm = L[None, :, None, None] * M                   # (F,J,3,n_p)
        res = self.points(r, d, P) - Y                    # (F,N,3)
        N = P.shape[0]
        Jac = np.empty((F, N, 3, n_u))
        Jac[..., :3] = np.eye(3)
        Jac[..., 3:] = np.einsum("nk,fkap->fnap", P, Gm, optimize=True)
        Jac = Jac.reshape(F, 3 * N, n_u)
        Wr = np.repeat(W, 3, axis=1)[..., None]           # (F,3N,1)
        JW = np.swapaxes(Jac * Wr, 1, 2)                  # (F,n_u,3N)
        H = JW @ Jac
        g = (JW @ res.reshape(F, 3 * N, 1))[..., 0]
        H[:, :3, :3] += lam_r[:, None, None] * np.eye(3)
        g[:, :3] += lam_r[:, None] * (r - r0)
        GmT = Gm.transpose(0, 3, 1, 2).reshape(F, n_u - 3, 3 * J)
        lamr = np.repeat(lam, 3, axis=1)[:, None, :]      # (F,1,3J)
        H[:, 3:, 3:] += (GmT * lamr) @ np.swapaxes(GmT, 1, 2)
        prior = (L[None, :, None] * (d - G)).reshape(F, 3 * J, 1)
        g[:, 3:] += ((GmT * lamr) @ prior)[..., 0]
        return H, g, B, W.sum(1)

    def _step_directions(self, d, B, step):
        """Directions after a parameter step: free segments along their tangent plane, each
        rigid part's children turned by the part's rotation."""
        d = d.copy()
        if self.free:
            s = np.stack([step[:, o:o + 2] for o in self.free_offset - 3], axis=1)
            d[:, self.free] = _normalize(d[:, self.free] + np.einsum("fkij,fkj->fki", B, s))
        for (_, kids), o in zip(self.groups, self.group_offset - 3):
            turn = Rotation.from_rotvec(step[:, o:o + 3])
            for k in kids:
                d[:, k] = _normalize(turn.apply(d[:, k]))
        return d

    def solve(self, r, d, T, Wt, G, lam, r0, lam_r, iterations=8, tol=1e-4):
        """Minimise the step-3 objective from (r, d); returns (r, d).

        Levenberg-Marquardt per frame (a step is kept only where it lowers that frame's cost),
        iterating only the frames that have not converged.
        """
        r, d = r.copy(), d.copy()
        F, J = Wt.shape
        L = self.L
        mu = np.full(F, 1e-3)
        use_inside = self.C.shape[0] > 0
        Ns = self.C.shape[0]
        if use_inside:
            Ys, Ws, pen, _ = self.inside_terms(r, d)
        else:
            Ys, Ws, pen = np.zeros((F, 0, 3)), np.zeros((F, 0)), np.zeros(F)
        cur = self.cost(r, d, T, Wt, G, lam, r0, lam_r) + pen
        P = np.concatenate([self.A, self.C], axis=0) if Ns else self.A
        n_u = self.n_u
        eye = np.eye(n_u)
        scale = max(float(np.median(L[L > 0])) if np.any(L > 0) else 1.0, 1e-9)
        active = np.ones(F, bool)
        it = 0
        for it in range(1, iterations + 1):
            a = np.flatnonzero(active)
            if len(a) == 0:
                break
            Y = np.concatenate([T[a], Ys[a]], axis=1) if Ns else T[a]
            W = np.concatenate([Wt[a], Ws[a]], axis=1) if Ns else Wt[a]
            H, g, B, Wsum = self._normal_equations(r[a], d[a], Y, W, G[a], lam[a], r0[a],
                                                   lam_r[a], P)
            diag = np.diagonal(H, axis1=1, axis2=2)
            damp = mu[a, None] * (diag + 1e-9 * scale ** 2 * (1 + Wsum[:, None]))
            step = -_batched_spd_solve(H + damp[:, :, None] * eye[None], g)
            r_new = r[a] + step[:, :3]
            d_new = self._step_directions(d[a], B, step[:, 3:])
            if use_inside:
                Ys_n, Ws_n, pen_n, _ = self.inside_terms(r_new, d_new, a)
            else:
                pen_n = np.zeros(len(a))
            new = self.cost(r_new, d_new, T[a], Wt[a], G[a], lam[a], r0[a], lam_r[a]) + pen_n
            ok = new <= cur[a]
            acc = a[ok]
            r[acc] = r_new[ok]
            d[acc] = d_new[ok]
            if use_inside:
                Ys[acc] = Ys_n[ok]
                Ws[acc] = Ws_n[ok]
            improvement = np.where(ok, cur[a] - new, 0.0)
            cur[acc] = new[ok]
            mu[a] = np.where(ok, np.maximum(mu[a] * 0.3, 1e-7), mu[a] * 10.0)
            done = (ok & (improvement <= tol * (1e-12 + cur[a]))) | (mu[a] > 1e8)
            active[a[done]] = False
        self.last_iterations = it
        return r, d


def _solve_chunk(prob, r, d, T, W, G, lam, r0, lam_r, iterations):
    """:meth:`_Problem.solve` of one chunk of frames (``prob.inside`` and ``prob.surface``
    hold that chunk's entries); returns (r, d, worst outside distance per frame). Distance
    fields built here are released afterwards; fields built before are kept."""
    owners = [getattr(fn, "__self__", None) for fn in prob.inside]
    fresh = [o is not None and hasattr(o, "release") and getattr(o, "_sdf", 1) is None
             for o in owners]
    r, d = prob.solve(r, d, T, W, G, lam, r0, lam_r, iterations)
    worst = prob.inside_terms(r, d)[3]
    for o, fr in zip(owners, fresh):
        if fr:
            o.release()
    return r, d, worst


#: Frames per chunk of the fit to the body: the distance fields of a chunk's frames are held at
#: once (about 1 MB each on samba), and the chunks share out among the workers.
BODY_CHUNK = 48


def _solve_in_chunks(prob, r, d, T, W, G, lam, r0, lam_r, iterations, chunk=None,
                     executor=None):
    """Solve with the body test a few frames at a time, releasing their distance fields.

    Returns (r, d, worst outside distance per frame). Distance fields that an ``inside`` object
    (e.g. ``core.shape.perg.Occupancy``) builds here are released after their chunk, so memory stays
    bounded on long sequences; fields the caller had built before are kept. The chunks are
    independent (every frame is its own problem): with an ``executor``
    (``core.workers.Executor``) they are shared out between its workers and this process
    (:func:`core.workers.share_out`), each task carrying only its own frames' bodies. The
    same chunks either way, so the same answer (to round-off where BLAS runs with another
    number of threads in the workers).
    """
    import copy

    F = len(r)
    chunk = int(chunk or BODY_CHUNK)
    r, d = r.copy(), d.copy()
    worst = np.zeros(F)
    inside, surface = prob.inside, prob.surface
    chunks = [np.arange(s, min(F, s + chunk)) for s in range(0, F, chunk)]

    def part(idx):
        sub = copy.copy(prob)
        sub.inside = [inside[f] for f in idx]
        sub.surface = [surface[f] for f in idx] if surface is not None else None
        return (sub, r[idx], d[idx], T[idx], W[idx], G[idx], lam[idx], r0[idx], lam_r[idx],
                iterations)

    for idx, out in zip(chunks, share_out(executor, _solve_chunk, len(chunks),
                                          lambda c: part(chunks[c]))):
        r[idx], d[idx], worst[idx] = out
    return r, d, worst


# ---------------------------------------------------------------------------------------------
# rotations


def _swing(a, b):
    """Shortest-arc rotations taking unit vectors a to b (F, 3) -> Rotation."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.clip(np.sum(a * b, -1), -1.0, 1.0)
    ang = np.arctan2(s, c)
    perp = _tangent_basis(a)[..., 0]
    axis = np.where((s > 1e-9)[:, None], axis / np.maximum(s, _EPS)[:, None], perp)
    return Rotation.from_rotvec(axis * ang[:, None])


def _continuous(q):
    """Flip quaternion signs (F, 4) so consecutive ones have a non-negative dot product."""
    q = q.copy()
    if len(q) > 1:
        s = np.sign(np.sum(q[1:] * q[:-1], -1))
        s[s == 0] = 1
        q[1:] *= np.cumprod(s)[:, None]
    return q


def bone_rotations(parents, positions, rest_positions, rest_frame=0, twist=None) -> np.ndarray:
    """World rotations of every bone relative to the rest pose, sign-continuous quaternions.

    Every rotation takes the bone's rest direction (towards its first child) exactly to the
    current one. The roll about the bone comes from the other children when some lie off the
    bone's axis (least squares); otherwise the bone turns by the shortest arc from its rest
    direction carried along by the parent bone (the twist follows the parent; a root with one
    child is transported from frame to frame). With ``twist`` (unit vectors perpendicular to
    each bone) the roll is taken from it.

    Parameters
    ----------
    parents : (J,) ints
    positions : (F, J, 3) array
    rest_positions : (J, 3) array
    rest_frame : int
        The frame where the rotations are the identity (used for transport and twist).
    twist : (F, J, 3) array, optional

    Returns
    -------
    (F, J, 4) array
        Quaternions ``(w, x, y, z)``.
    """
    parents = np.asarray(parents, dtype=int)
    P = np.asarray(positions, dtype=float)
    R0 = np.asarray(rest_positions, dtype=float)
    F, J = P.shape[:2]
    order = topological_order(parents)
    ch = _children(parents)
    rots = [None] * J
    for j in order:
        kids = [c for c in ch[j] if np.linalg.norm(R0[c] - R0[j]) > _EPS]
        pj = parents[j]
        if not kids:
            rots[j] = rots[pj] if pj >= 0 else Rotation.identity(F)
            continue
        src = R0[kids] - R0[j]
        dst = P[:, kids] - P[:, j:j + 1]
        if twist is not None:
            tw = np.asarray(twist, dtype=float)[:, j]
            a0 = _normalize(src[0])
            t0 = _normalize(tw[rest_frame] - np.dot(tw[rest_frame], a0) * a0)
            a = _normalize(dst[:, 0])
            t = _normalize(tw - np.sum(tw * a, -1, keepdims=True) * a)
            ok = np.linalg.norm(np.cross(a0, t0)) > 1e-6
            if ok:
                M0 = np.stack([a0, t0, np.cross(a0, t0)], -1)
                M = np.stack([a, t, np.cross(a, t)], -1)
                rots[j] = Rotation.from_matrix(M @ M0.T)
                continue
        su = src / np.linalg.norm(src, axis=1, keepdims=True)
        a0 = _normalize(src[0])
        a = _normalize(dst[:, 0])
        side = np.linalg.norm(np.cross(su[1:], a0), axis=-1) > 1e-3 if len(kids) > 1 else []
        if np.any(side):
            # exact along the first child, roll from the other children (least squares)
            R1 = _swing(np.repeat(a0[None], F, 0), a)
            others = np.flatnonzero(side) + 1
            u = np.stack([R1.apply(src[k]) for k in others], 1)          # (F,K,3)
            v = dst[:, others]
            u = u - np.sum(u * a[:, None], -1, keepdims=True) * a[:, None]
            v = v - np.sum(v * a[:, None], -1, keepdims=True) * a[:, None]
            sn = np.einsum("fka,fa->f", np.cross(u, v), a)
            cs = np.einsum("fka,fka->f", u, v)
            theta = np.arctan2(sn, cs)
            rots[j] = Rotation.from_rotvec(a * theta[:, None]) * R1
            continue
        if pj >= 0:
            ref = rots[pj]
            rots[j] = _swing(ref.apply(a0), a) * ref
        else:
            # root with one child: parallel transport from the rest frame outwards
            out = [None] * F
            out[rest_frame] = _swing(a0[None], a[rest_frame:rest_frame + 1])
            for f in list(range(rest_frame + 1, F)) + list(range(rest_frame - 1, -1, -1)):
                prev = out[f - 1] if f > rest_frame else out[f + 1]
                pa = prev.apply(a0)
                out[f] = _swing(pa, a[f:f + 1]) * prev
            rots[j] = Rotation.concatenate(out)
    q = np.stack([r.as_quat(scalar_first=True) for r in rots], axis=1)   # (F,J,4)
    for j in range(J):
        qj = _continuous(q[:, j])
        if qj[rest_frame, 0] < 0:
            qj = -qj
        q[:, j] = qj
    return q


def local_rotations(parents, rotations, bone_matrices=None) -> np.ndarray:
    """Parent-relative rotations from the world rotations of :func:`bone_rotations`.

    ``q_local[j] = q[parent(j)]^-1 * q[j]`` (the root keeps its own), sign-continuous. With
    ``bone_matrices`` (J, 3, 3), each bone's rest orientation in world axes (Blender's
    ``bone.matrix_local`` rotation part), the result is expressed in the bone's own axes,
    ``B^-1 q_local B``, which is what a pose bone's ``rotation_quaternion`` holds.

    Parameters
    ----------
    parents : (J,) ints
    rotations : (F, J, 4) array
        World rotations relative to the rest pose, ``(w, x, y, z)``.
    bone_matrices : (J, 3, 3) array, optional

    Returns
    -------
    (F, J, 4) array
        Quaternions ``(w, x, y, z)``.
    """
    parents = np.asarray(parents, dtype=int)
    q = np.asarray(rotations, dtype=float)
    J = q.shape[1]
    out = np.empty_like(q)
    for j in range(J):
        Rj = Rotation.from_quat(q[:, j], scalar_first=True)
        p = parents[j]
        loc = Rj if p < 0 else Rotation.from_quat(q[:, p], scalar_first=True).inv() * Rj
        if bone_matrices is not None:
            B = Rotation.from_matrix(np.asarray(bone_matrices, dtype=float)[j])
            loc = B.inv() * loc * B
        qj = _continuous(loc.as_quat(scalar_first=True))
        out[:, j] = qj
    return out


# ---------------------------------------------------------------------------------------------
# the whole fit


def fit_motion(parents, targets, weights=None, inside: Optional[Sequence[Callable]] = None,
               rest_frame: Optional[int] = None, smoothing: float = 2.0, window: int = 7,
               polyorder: int = 2, prior: float = 1e-2, robust: Optional[float] = 3.0,
               iterations: int = 8, samples=(0.25, 0.5, 0.75, 1.0), inside_weight: float = 4.0,
               inside_step: Optional[float] = None, margin: float = 0.0,
               twist=None, despike: Optional[float] = 4.0, mirror=(),
               rigid: bool = True, surface_weight: float = 0.0, executor=None) -> MotionFit:
    """Fit one skeleton with fixed bone lengths to every frame (module docstring, steps 1-5).

    Parameters
    ----------
    parents : (J,) ints
        Joint tree, -1 for the (single) root.
    targets : (F, J, 3) array
        Observed joint positions per frame (NaN allowed where the weight is 0).
    weights : (F, J) array, optional
        Confidence per frame and joint, >= 0; 0 marks a joint not observed in that frame
        (incoherent or contact frames). Default: all 1.
    inside : sequence of F callables (or None entries), or one callable, optional
        Per-frame body test: a signed distance ``f(points (N,3)) -> (N,)`` (negative inside),
        an object with ``signed_distance`` (e.g. ``core.shape.frames.Occupancy``) or a containment test
        returning booleans. Bone sample points that fall outside are pulled back in.
    rest_frame : int, optional
        Index (0-based) of the rest pose; default the frame with the highest total confidence.
    smoothing : float
        Zero-phase smoothing strength: the residual threshold in multiples of the estimated local
        noise (see :func:`smooth_zero_phase`); 0 disables it.
    window, polyorder : int
        Savitzky-Golay window (frames) and order of the smoothing.
    prior : float
        Weight of the gap-filled directions relative to the mean confidence; decides only what
        the observations leave free (e.g. a missing elbow between an observed shoulder and wrist).
    robust : float or None
        Cauchy re-weighting scale in multiples of the frame's median residual (None: plain least
        squares).
    iterations : int
        Levenberg-Marquardt iterations per solve.
    samples : sequence of float
        Fractions along each bone where the inside test is applied (1.0: the joint it ends at).
    inside_weight : float
        Weight of an outside sample relative to a joint of confidence 1.
    inside_step : float, optional
        Probe step of the inside test; default 5% of the median bone length.
    margin : float
        Samples are pulled to ``margin`` inside the surface.
    twist : (F, J, 3) array, optional
        Roll reference per bone for the rotations (``KinematicResult.extras['twist']``).
    despike : float or None
        Observations that jump away from both neighbours for one frame (second difference above
        this many times the joint's typical one and 20% of the median bone length, see
        :func:`temporal_outliers`) are treated as missing; None keeps them all.
    mirror : sequence of (j, k)
        Joints whose bones mirror each other (left and right): one length for both
        (:func:`bone_lengths`).
    rigid : bool
        Every joint with several children moves them as one rigid part (:func:`rigid_groups`):
        its children keep their offsets from it in every frame. False lets each segment turn
        on its own.
    surface_weight : float
        Weight (relative to a joint of confidence 1) of the body's surface around the bones
        (:func:`surface_targets`): with ``inside`` occupancies, every bone sample is drawn to
        the middle of the surface around it, at the radius measured around it in the rest
        frame (:func:`body_radii`), so a limb that touches the body stays where its surface is.
        0 disables it.
    executor : core.workers.Executor, optional
        Workers for the fit to the body (its chunks of frames are independent:
        :func:`_solve_in_chunks`).

    Returns
    -------
    MotionFit

    Raises
    ------
    InputError
        Shapes that do not match, negative weights, a tree that is not one tree, or a bone
        never observed with both its ends.
    """
    parents = np.asarray(parents, dtype=int)
    J = len(parents)
    T = np.asarray(targets, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (J, 3):
        raise InputError(f"targets: expected shape (frames, {J}, 3), got {T.shape}")
    F = T.shape[0]
    if F == 0:
        raise InputError("targets: no frames")
    W = np.ones((F, J)) if weights is None else np.array(weights, dtype=float)
    if W.shape != (F, J):
        raise InputError(f"weights: expected shape ({F}, {J}), got {W.shape}")
    if np.any(W < 0) or not np.all(np.isfinite(W)):
        raise InputError("weights: must be finite and >= 0")
    finite = np.all(np.isfinite(T), axis=-1)
    W = np.where(finite, W, 0.0)
    T = np.where(finite[..., None], T, 0.0)
    if inside is not None and (callable(inside) or hasattr(inside, "signed_distance")):
        inside = [inside] * F
    if inside is not None:
        inside = [_as_sdf(fn) for fn in inside]
        if len(inside) != F:
            raise InputError(f"inside: expected {F} entries, got {len(inside)}")
    order = topological_order(parents)
    root_j = int(order[0])
    nr = np.flatnonzero(parents >= 0)
    if rest_frame is None:
        rest_frame = int(np.argmax(W.sum(1)))
    rest_frame = int(rest_frame)
    if not 0 <= rest_frame < F:
        raise InputError(f"rest_frame: {rest_frame} is not in 0..{F - 1}")

    # 0. observations that spike away from their neighbours for one frame are not trusted
    #    (they are filled like missing ones)
    spikes = np.zeros((F, J), bool)
    if despike and F >= 5:
        pos_l = np.asarray([np.nanmedian(np.linalg.norm(
            T[W[:, j] * W[:, p] > 0, j] - T[W[:, j] * W[:, p] > 0, p], axis=-1))
            if np.any(W[:, j] * W[:, p] > 0) else np.nan for j, p in zip(nr, parents[nr])])
        scale = float(np.nanmedian(pos_l)) if np.any(np.isfinite(pos_l)) else 0.0
        spikes = temporal_outliers(T, W, despike, 15, 0.2 * scale)
        W = np.where(spikes, 0.0, W)

    # 1. lengths
    # lengths from zero-phase smoothed observations: noise biases observed lengths upwards
    # (E|v + n|^2 = |v|^2 + 3 s_a^2 + 3 s_b^2), smoothing shrinks that bias
    if smoothing and F > polyorder + 2:
        Tf = np.stack([_fill_linear(T[:, j], W[:, j] > 0) for j in range(J)], axis=1)
        Ts, _ = smooth_zero_phase(Tf, smoothing, window, polyorder)
    else:
        Ts = T
    L = bone_lengths(parents, Ts, W, mirror)
    wmean = float(W[W > 0].mean()) if np.any(W > 0) else 1.0

    # 2. gap filling of directions and root
    seg = np.zeros((F, J, 3))
    seg[:, nr] = T[:, nr] - T[:, parents[nr]]
    known = np.zeros((F, J), bool)
    known[:, nr] = (np.minimum(W[:, nr], W[:, parents[nr]]) > 0) & \
        (np.linalg.norm(seg[:, nr], axis=-1) > _EPS)
    dirs0 = np.zeros((F, J, 3))
    dirs0[..., 2] = 1.0
    dirs0[known] = _normalize(seg[known])
    dirs0 = fill_directions(dirs0, known)
    groups = rigid_groups(parents) if rigid else []
    if groups:
        trust = np.where(known, np.minimum(W, np.where(parents >= 0, W[:, parents], 0.0)), 0.0)
        dirs0, _ = rigid_directions(groups, dirs0, L, trust, rest_frame)
    root_known = W[:, root_j] > 0
    seen = np.any(W > 0, axis=1)
    if not np.any(seen):
        raise InputError("weights: no joint is observed in any frame")
    if np.any(root_known):
        root0 = _fill_linear(T[:, root_j], root_known)
    else:
        # the root that best places the observed joints along the filled directions
        fk0 = forward_kinematics(parents, np.zeros((F, 3)), dirs0, L)
        ws = np.maximum(W.sum(1, keepdims=True), _EPS)
        root0 = _fill_linear(np.sum(W[..., None] * (T - fk0), axis=1) / ws, seen)

    # 3. per-frame fit (without the body: its distance fields are costly, they come last)
    if inside_step is None:
        pos_l = L[L > 0]
        inside_step = 0.05 * (float(np.median(pos_l)) if len(pos_l) else 1.0)
    free = _Problem(parents, L, samples, None, 0.0, inside_step, margin, groups)
    lam = np.full((F, J), prior * wmean)
    lam[:, root_j] = 0.0
    lam_r = np.where(root_known, 0.0, prior * wmean)
    # an unobserved root still needs a weak anchor when nothing else pins it
    lam_r = np.where(np.any(W > 0, axis=1), lam_r, 1.0)
    Wfit = W.copy()
    prior_d = dirs0
    r, d = free.solve(root0.copy(), dirs0.copy(), T, Wfit, dirs0, lam, root0, lam_r, iterations)
    if robust:
        for _ in range(2):
            p = forward_kinematics(parents, r, d, L)
            e = np.linalg.norm(p - T, axis=-1)
            conf = W > 0
            if not np.any(conf):
                break
            # scale per frame (noise may differ between frames: only a frame's outliers count)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)     # frames with no observation
                med = np.nanmedian(np.where(conf, e, np.nan), axis=1)
            c = robust * np.maximum(np.nan_to_num(med), 1e-3 * max(L.max(), _EPS))
            Wfit = W / (1.0 + (e / c[:, None]) ** 2)
            # outliers must not steer the prior either: refill their directions from neighbours
            trust = np.zeros((F, J), bool)
            good = Wfit > 0.1 * W
            trust[:, nr] = known[:, nr] & good[:, nr] & good[:, parents[nr]]
            prior_d = fill_directions(np.where(trust[..., None], dirs0, d), trust)
            r, d = free.solve(r, d, T, Wfit, prior_d, lam, root0, lam_r, iterations)

    # 4. zero-phase smoothing of the fitted joint paths, then a refit to the smoothed paths
    #    (and to the body: bones pulled inside; joints that were not observed follow it freely)
    final_T, final_W, final_r0, final_lr = None, None, root0, lam_r
    if smoothing:
        p_raw = forward_kinematics(parents, r, d, L)
        wmax = float(W.max()) if np.any(W > 0) else 1.0
        p_s, noise = smooth_zero_phase(p_raw, smoothing, window, polyorder,
                                       confidence=np.where(W > 0, W / wmax, 1.0))
        noise_j = np.median(noise, axis=0)
        if not np.allclose(p_s, p_raw, rtol=0.0, atol=1e-12):
            final_T = p_s
            final_W = np.where(W > 0, wmean, prior * wmean)
            final_r0, final_lr = r.copy(), np.zeros(F)
    else:
        noise_j = np.median(_noise_level(forward_kinematics(parents, r, d, L), 31), axis=0)
    if inside is not None:
        if final_T is None:
            final_T, final_W = T, Wfit
        body = _Problem(parents, L, samples, inside, inside_weight * wmean, inside_step, margin,
                        groups)
        if surface_weight > 0 and body.C.shape[0]:
            owners = [getattr(fn, "__self__", None) for fn in inside]
            body.surface = [surface_samples(o) if o is not None else None for o in owners]
            if body.surface[rest_frame] is not None:
                q_rest = body.points(r[rest_frame:rest_frame + 1], d[rest_frame:rest_frame + 1],
                                     body.C)[0]
                body.radii = body_radii(q_rest, body.surface[rest_frame])
                body.w_surface = float(surface_weight) * wmean
        r, d, worst = _solve_in_chunks(body, r, d, final_T, final_W, prior_d, lam, final_r0,
                                       final_lr, iterations, executor=executor)
    else:
        worst = np.full(F, np.nan)
        if final_T is not None:
            r, d = free.solve(r, d, final_T, final_W, d, lam, final_r0, final_lr, iterations)
    d[:, root_j] = (0.0, 0.0, 1.0)

    # 5. outputs
    pos = forward_kinematics(parents, r, d, L)
    rest = pos[rest_frame].copy()
    rots = bone_rotations(parents, pos, rest, rest_frame, twist)
    err = np.linalg.norm(pos - T, axis=-1)
    jres = np.where(W > 0, err, np.nan)
    wsum = W.sum(1)
    res = np.where(wsum > 0, np.sqrt(np.sum(W * err ** 2, 1) / np.maximum(wsum, _EPS)), np.nan)
    return MotionFit(lengths=L, positions=pos, rotations=rots, rest_positions=rest,
                     residuals=res, root=r, directions=d, joint_residuals=jres,
                     filled=W <= 0, rest_frame=rest_frame, noise=noise_j, outside=worst,
                     rejected=spikes)


def bend_twist(parents, positions, min_bend: float = 15.0) -> np.ndarray:
    """Roll reference of every bone from the body's geometry, (F, J, 3) unit vectors.

    A round limb's roll about its own axis is not observable from a medial graph, but the next
    joint's bend is: the bone ``j -> c`` lies in one plane with its child bone ``c -> g``, and the
    child's component perpendicular to the bone (the knee bending back, the elbow forward) fixes
    the bone's roll. Where the next joint is straighter than ``min_bend`` degrees, the reference
    is carried from the nearest frame where it is observed, re-projected perpendicular to the
    bone (so it never flips); joints whose bend is never seen, and branching joints (pelvis,
    chest), take the direction across their first two side children (hips: thigh.L - thigh.R)
    turned a quarter about the bone; otherwise zero (minimal twist downstream).

    Parameters
    ----------
    parents : (J,) ints
    positions : (F, J, 3) array
        Forward kinematics of the fitted skeleton.
    min_bend : float
        Smallest bend, in degrees, at which the child bone's plane is trusted.

    Returns
    -------
    (F, J, 3) array
        ``twist[f, j]``: a unit vector perpendicular to bone ``j -> first child`` (zeros for
        leaf tips and where nothing is observed).
    """
    parents = np.asarray(parents, dtype=int)
    P = np.asarray(positions, dtype=float)
    n_frames, n_joints, _ = P.shape
    kids = _children(parents)
    out = np.zeros_like(P)
    sin_min = np.sin(np.radians(min_bend))
    for j in range(n_joints):
        if not kids[j]:
            continue
        c = kids[j][0]
        axis = _normalize(P[:, c] - P[:, j])
        ref = np.zeros((n_frames, 3))
        known = np.zeros(n_frames, bool)
        if len(kids[j]) >= 3 or (len(kids[j]) == 2 and not kids[c]):
            across = P[:, kids[j][1]] - P[:, kids[j][-1]]
            across -= np.sum(across * axis, axis=1, keepdims=True) * axis
            ok = np.linalg.norm(across, axis=1) > 1e-6
            ref[ok] = np.cross(axis[ok], _normalize(across[ok]))
            known = ok
        elif kids[c]:
            nxt = P[:, kids[c][0]] - P[:, c]
            perp = nxt - np.sum(nxt * axis, axis=1, keepdims=True) * axis
            ratio = np.linalg.norm(perp, axis=1) / np.maximum(np.linalg.norm(nxt, axis=1), 1e-12)
            known = ratio > sin_min
            ref[known] = _normalize(perp[known])
        if not known.any():
            continue
        seen = np.nonzero(known)[0]
        # nearest observed frame for every frame, then perpendicular to this frame's bone
        pos = np.clip(np.searchsorted(seen, np.arange(n_frames)), 1, max(len(seen) - 1, 1))
        left, right = seen[pos - 1], seen[np.minimum(pos, len(seen) - 1)]
        nearest = np.where(np.abs(np.arange(n_frames) - left) <= np.abs(right - np.arange(n_frames)),
                           left, right)
        carried = ref[nearest]
        carried -= np.sum(carried * axis, axis=1, keepdims=True) * axis
        good = np.linalg.norm(carried, axis=1) > 1e-6
        out[good, j] = _normalize(carried[good])
    return out

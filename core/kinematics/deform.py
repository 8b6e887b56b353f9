"""Graph deformation: fit the initial model to other frames' pERGs (paper sec. 2.3.1, Eq. 2-4).

The initial model (a pERG whose node count and connectivity are kept) is moved onto a target
pERG by a Newtonian system of its nodes, integrated by backward Euler:

* **External force** (Eq. 2-3, after Burr 1981): two one-way nearest-neighbour sets, model ->
  target (drift ``f_a``, one per model node) and target -> model (drift ``f_b``, one per target
  node, attached to its nearest model node). Both sets differ, which lets the node counts
  differ. Each drift is spread to every model node with weights ``exp(-d / sigma)`` and
  normalised (Eq. 2); ``sigma`` shrinks geometrically over the iterations, coarse to fine, as in
  Burr's method.
* **Internal force** (Eq. 4): springs from every node to every node within two hops, read with
  rest lengths ``l_j`` taken from the initial model, ``k (|q_vj - q_v| - l_j)`` along the unit
  vector, plus the damping term ``-k' dq_v/dt``.
* **Backward Euler**: the springs are linearised about the current directions (``k (q_vj - q_v)
  - k l_j u_j`` with ``u_j`` fixed within a step), which makes the system matrix
  ``(m/h^2 + c/h) I + k L`` constant (``L`` the spring graph's Laplacian): it is factorised once
  with ``scipy.sparse.linalg.splu`` and each step is one sparse solve. Iterations stop when the
  largest update falls below ``tol`` (relative to the model's median edge length) once sigma has
  reached its final value.
* **Inside the body**: the paper's sec. 3.2 blames edges that leave the mesh for its errors, so
  after every step nodes and edge midpoints found outside the body (an optional signed distance
  or containment callable) are projected back inside.
* **Ends** (optional, with the targets' edges): the model's end nodes are pulled, one to one,
  to the target's end nodes. Both graphs of a coherent interval have the same ends; anchoring
  them keeps chains from sliding along themselves, which would read as non-rigid motion in
  the clustering.
* **Order** (the paper's "updating initial model based on correlation of pERG"):
  :func:`deform_interval` deforms next the not-yet-deformed frame most similar to any deformed
  one, starting from that most similar deformed frame, and returns per-frame positions of the
  model's nodes, i.e. the node correspondence over the interval. The MRG similarity is
  pose-invariant, so :func:`pose_similarity` (chamfer distance of the node sets) is offered to
  multiply it with: the order then follows small pose changes, as the paper intends.

References
----------
Mukasa et al., "Finding Kinematic Structure in Time Series Volume Data", sec. 2.3.1, Eq. 2-4.
D. J. Burr, "A Dynamic Model for Image Registration", CGIP 15:102-112, 1981.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.sparse.csgraph import dijkstra

from ..errors import InputError

__all__ = ["DeformParams", "spring_pairs", "external_force", "project_inside", "deform_graph",
           "pose_similarity",
           "deformation_order", "deform_interval"]


@dataclass(frozen=True)
class DeformParams:
    """Parameters of the graph deformation (all lengths relative to the model's median edge).

    Attributes
    ----------
    hops : int
        Springs connect every node to every node within this many hops (Eq. 4: two).
    stiffness : float
        Spring constant ``k_j`` of the one-hop springs.
    far_stiffness : float
        Factor per extra hop: a spring over ``h`` hops has ``k_j = stiffness *
        far_stiffness ** (h - 1)`` (1: the paper's equal constants; below 1 lets the model bend
        at joints more easily).
    external_gain : float
        Scale of the external force (Eq. 2) relative to the springs (explicit in the step, so
        keep it below about ``mass + damping``).
    damping : float
        Damping constant ``k'`` of Eq. 4.
    mass : float
        Node mass of the Newtonian system.
    dt : float
        Backward-Euler time step.
    sigma_start : float
        Initial sigma of Eq. 3, as a fraction of the model's bounding-box diagonal.
    sigma_end : float
        Final sigma, in median edge lengths.
    sigma_decay : float
        Factor applied to sigma after every step (coarse to fine).
    max_iter : int
        Upper bound on the number of steps.
    tol : float
        Stop when the largest node update is below ``tol`` median edge lengths (after sigma has
        reached ``sigma_end``).
    densify : int
        With ``target_edges``, points inserted along every target edge before the nearest
        neighbours are taken: the model then fits the target's centre curve rather than snapping
        to its node sampling (which shifts along the limbs from frame to frame with ``mu``).
    end_gain : float
        Pull of the model's end nodes to the target's end nodes (only with ``target_edges``).
    end_reach : float
        With ``target_edges``, an end pair farther apart than this many median edge lengths is
        not pulled (a frame whose hand touches the body has no end for that hand: the matching
        would pull it to another end). With a finite reach and ``start_pos``, a model end left
        without a target end is held at its start (the previous frame's place) with
        ``end_gain``.
    anchor_branches : bool
        Also pull the model's branch nodes (degree >= 3) to the target's, one to one.
    project_below : float
        Projection into the body starts once sigma is below this many ``sigma_end`` (coarse
        steps may cross the outside; projecting them would trap nodes on the wrong limb).
    project_every : int
        Project every this many steps (and after the last one).
    inside_margin : float
        Nodes are kept this many median edge lengths inside the body (when a signed distance is
        given).
    """

    hops: int = 2
    stiffness: float = 2.0
    far_stiffness: float = 1.0
    external_gain: float = 0.8
    damping: float = 1.0
    mass: float = 0.2
    dt: float = 1.0
    sigma_start: float = 0.25
    sigma_end: float = 1.0
    sigma_decay: float = 0.85
    max_iter: int = 150
    tol: float = 1e-2
    inside_margin: float = 0.0
    end_gain: float = 0.5
    end_reach: float = float("inf")
    densify: int = 3
    anchor_branches: bool = False
    project_below: float = 3.0
    project_every: int = 4


def _check_positions(a, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise InputError(f"{name}: expected a non-empty (N, 3) array, got shape {a.shape}")
    if n is not None and len(a) != n:
        raise InputError(f"{name}: expected {n} rows, got {len(a)}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: positions must be finite")
    return a


def spring_pairs(n: int, edges, hops: int = 2, return_hops: bool = False):
    """Node pairs joined by a spring: every pair within ``hops`` hops of the model graph.

    Parameters
    ----------
    n : int
        Number of nodes.
    edges : (E, 2) int array
        Model edges.
    hops : int
        Largest hop distance of a spring (Eq. 4 uses two).

    return_hops : bool
        Also return each pair's hop distance.

    Returns
    -------
    (P, 2) int array
        Pairs ``i < j`` (and their (P,) hop counts with ``return_hops``).
    """
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    if len(edges) == 0:
        return (np.zeros((0, 2), int), np.zeros(0, int)) if return_hops else np.zeros((0, 2), int)
    a = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(float)
    hop = dijkstra(a, unweighted=True, limit=hops + 0.5)
    i, j = np.nonzero(np.triu(np.isfinite(hop) & (hop > 0), k=1))
    pairs = np.stack([i, j], axis=1).astype(int)
    return (pairs, hop[i, j].astype(int)) if return_hops else pairs


def _distances(points: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(P, A) Euclidean distances; the coordinates' squares summed in order x, y, z (as
    ``((p - a) ** 2).sum(-1)`` does), without a reduction over a length-3 axis."""
    # One coordinate at a time (contiguous (P, A) arrays): the same differences, squares and
    # sums as on the (P, A, 3) array.
    total = None
    for c in range(3):
        diff = points[:, c, None] - anchors[None, :, c]
        sq = diff * diff
        total = sq if total is None else total + sq
    return np.sqrt(total)


def _spread(points: np.ndarray, anchors: np.ndarray, drifts: np.ndarray, sigma: float,
            d: np.ndarray | None = None) -> np.ndarray:
    """Eq. 2 term: drift vectors at ``anchors`` averaged at ``points`` with weights exp(-d/sigma)
    (``d``: their distances, when already known)."""
    if d is None:
        d = _distances(points, anchors)
    w = np.exp(-(d - d.min(axis=1, keepdims=True)) / sigma)  # shift: no underflow at small sigma
    return (w @ drifts) / w.sum(axis=1, keepdims=True)


def _spread_columns(d: np.ndarray, cols: np.ndarray, drifts: np.ndarray,
                    sigma: float) -> np.ndarray:
    """``_spread`` with distances ``d[:, cols]`` (anchors repeated by ``cols``): the weights of
    each distinct column computed once and repeated (the same matrix, so the same sums)."""
    uniq, inverse = np.unique(cols, return_inverse=True)
    du = d[:, uniq]
    wu = np.exp(-(du - du.min(axis=1, keepdims=True)) / sigma)
    w = wu[:, inverse]
    return (w @ drifts) / w.sum(axis=1, keepdims=True)


def external_force(model: np.ndarray, target: np.ndarray, sigma: float,
                   target_tree: cKDTree | None = None) -> np.ndarray:
    """External force of Eq. 2-3 at every model node.

    Parameters
    ----------
    model : (N, 3) array
        Current model node positions.
    target : (M, 3) array
        Target pERG node positions.
    sigma : float
        Width of the exponential weights of Eq. 3.
    target_tree : cKDTree, optional
        Prebuilt tree of ``target``.

    Returns
    -------
    (N, 3) array
        ``sum alpha f_a / sum alpha + sum beta f_b / sum beta`` evaluated at the model nodes.

    Notes
    -----
    The target -> model drifts ``f_b`` all sit on model nodes, so they are summed per node
    first, and both terms' weights are the one (N, N) matrix ``exp(-d / sigma)`` of the model
    nodes' distances: both spreads and their normalisers are one matrix product, instead of
    an (N, M) matrix of weights for the second term. ``_spread`` shifts each row's distances
    by its smallest so that no row's weights all underflow; that shift cancels in the
    normalised sums, and it is only needed where distances span more than ``_EXP_FLOOR``
    sigmas (:func:`_external_force_shifted`). The same sums up to round-off (1e-15 relative).
    """
    model = np.asarray(model, dtype=float)
    target = np.asarray(target, dtype=float)
    n = len(model)
    tree = target_tree if target_tree is not None else cKDTree(target)
    _, nn_t = tree.query(model)                           # model -> target pairs (m_a, m_b)
    _, nn_m = cKDTree(model).query(target)                # target -> model pairs (n_a, n_b)
    f_a = target[nn_t] - model
    # Both terms' anchors are model nodes: one node-to-node distance matrix serves both
    # (cdist's distances are _distances' to the bit).
    d = cdist(model, model)
    scaled = d / sigma
    if scaled.max() >= _EXP_FLOOR:
        return _external_force_shifted(model, target, sigma, d, f_a, nn_m)
    w = np.exp(-scaled)
    # One product for both terms: per node its f_a and 1 (Eq. 2's normaliser of the first
    # term); the sum over the target points nearest it of f_b = target - model[node] and
    # their count (the second term's). Nodes nearest no target point weigh nothing in it.
    count = np.bincount(nn_m, minlength=n)
    sums = np.bincount((3 * nn_m[:, None] + np.arange(3)).ravel(), weights=target.ravel(),
                       minlength=3 * n).reshape(n, 3)
    terms = np.empty((n, 8))
    terms[:, :3] = f_a
    terms[:, 3] = 1.0
    terms[:, 4:7] = sums - count[:, None] * model
    terms[:, 7] = count
    spread = w @ terms
    return spread[:, :3] / spread[:, 3:4] + spread[:, 4:7] / spread[:, 7:8]


#: Largest distance / sigma whose weight exp(-x) is still a normal double (exp(-708) is the
#: smallest): below it no weight vanishes, so each term's normaliser needs no shift.
_EXP_FLOOR = 700.0


def _external_force_shifted(model, target, sigma, d, f_a, nn_m):
    """:func:`external_force`'s two spreads with each row's weights shifted by its nearest
    anchor (``_spread``'s guard against underflow), for graphs whose distances span more than
    ``_EXP_FLOOR`` sigmas."""
    n = len(model)
    count = np.bincount(nn_m, minlength=n)
    uniq = np.nonzero(count)[0]
    grouped = np.empty((len(uniq), 4))
    sums = np.bincount((3 * nn_m[:, None] + np.arange(3)).ravel(), weights=target.ravel(),
                       minlength=3 * n).reshape(n, 3)
    grouped[:, :3] = sums[uniq] - count[uniq, None] * model[uniq]
    grouped[:, 3] = count[uniq]
    du = d[:, uniq]
    wu = np.exp(-(du - du.min(axis=1, keepdims=True)) / sigma)
    spread_b = wu @ grouped
    return _spread(model, model, f_a, sigma, d) + spread_b[:, :3] / spread_b[:, 3:]


def _as_inside(inside):
    """Normalise ``inside`` to (kind, fn): 'sd' for signed distance, 'in' for containment."""
    if inside is None:
        return None
    if hasattr(inside, "sampled_distance"):          # an Occupancy: its faster sampling
        return "sd", inside.sampled_distance
    if hasattr(inside, "signed_distance"):
        return "sd", inside.signed_distance
    if hasattr(inside, "contains"):
        return "in", inside.contains
    if callable(inside):
        return "auto", inside
    raise InputError("inside: expected a callable, or an object with signed_distance()/contains()")


def _outside(kind, fn, pts, margin):
    val = np.asarray(fn(pts))
    if kind == "auto":
        kind = "in" if val.dtype == bool else "sd"
    if kind == "in":
        return kind, ~val.astype(bool), None
    val = val.astype(float)
    return kind, val > -margin, val


def _project_points(kind, fn, pts, anchors, margin, eps):
    """Move the outside ones of ``pts`` inside; returns new points."""
    kind, out, val = _outside(kind, fn, pts, margin)
    if not out.any():
        return pts
    pts = pts.copy()
    idx = np.nonzero(out)[0]
    if kind == "sd":
        offsets = np.concatenate([np.eye(3), -np.eye(3)]) * eps
        s = val[idx]                 # the signed distance where the points are now
        for _ in range(2):  # Newton steps along the numerical gradient of the signed distance
            p = pts[idx]
            k = len(p)
            sh = np.asarray(fn((p[None] + offsets[:, None]).reshape(-1, 3)), float).reshape(6, k)
            g = ((sh[:3] - sh[3:]) / (2 * eps)).T
            gn = np.linalg.norm(g, axis=1, keepdims=True)
            ok = gn[:, 0] > 1e-9
            step = (s + margin)[:, None] * g / np.maximum(gn, 1e-9)
            p[ok] -= step[ok]
            pts[idx] = p
            s = np.asarray(fn(pts[idx]), float)
            still = s > -margin
            idx, s = idx[still], s[still]
            if len(idx) == 0:
                return pts
    # containment only (or gradient failed): bisect towards the nearest anchor (inside points)
    _, nn = cKDTree(anchors).query(pts[idx])
    lo = anchors[nn].copy()          # inside end
    hi = pts[idx].copy()             # outside end
    for _ in range(7):
        mid = 0.5 * (lo + hi)
        _, o, _ = _outside(kind, fn, mid, margin)
        lo[~o] = mid[~o]
        hi[o] = mid[o]
    pts[idx] = lo
    return pts


def project_inside(pos: np.ndarray, edges: np.ndarray, inside, anchors: np.ndarray,
                   margin: float = 0.0, eps: float = 0.01, rounds: int = 2) -> np.ndarray:
    """Project nodes and edge midpoints that lie outside the body back inside.

    Parameters
    ----------
    pos : (N, 3) array
        Node positions.
    edges : (E, 2) int array
        Graph edges; an outside midpoint moves both of its end nodes by its correction.
    inside : callable or object
        ``signed_distance(points) -> (n,)`` (negative inside) or ``contains(points) -> bool``;
        a plain callable returning either. Objects with such methods (``Occupancy``) work too.
    anchors : (M, 3) array
        Points known to be inside (the target pERG's nodes), used when only containment is known.
    margin : float
        Required depth inside the body (signed distance only).
    eps : float
        Finite-difference step for the signed distance's gradient.
    rounds : int
        Node/midpoint projection rounds.

    Returns
    -------
    (N, 3) array
    """
    norm = _as_inside(inside)
    if norm is None:
        return pos
    kind, fn = norm
    pos = _project_points(kind, fn, pos, anchors, margin, eps)
    edges = np.asarray(edges, int).reshape(-1, 2)
    for _ in range(rounds):
        if len(edges) == 0:
            break
        mid = 0.5 * (pos[edges[:, 0]] + pos[edges[:, 1]])
        new = _project_points(kind, fn, mid, anchors, margin, eps)
        delta = new - mid
        moved = np.abs(delta).sum(1) > 0
        if not moved.any():
            break
        acc = np.zeros_like(pos)
        cnt = np.zeros(len(pos))
        for c in (0, 1):
            np.add.at(acc, edges[moved, c], delta[moved])
            np.add.at(cnt, edges[moved, c], 1)
        hit = cnt > 0
        pos = pos.copy()
        pos[hit] += acc[hit] / cnt[hit, None]
        pos = _project_points(kind, fn, pos, anchors, margin, eps)
    return pos


def deform_graph(model_pos, model_edges, target_pos, inside=None,
                 params: DeformParams = DeformParams(), start_pos=None,
                 return_info: bool = False, target_edges=None):
    """Deform a model graph onto a target pERG, keeping its nodes and connectivity (Eq. 2-4).

    Parameters
    ----------
    model_pos : (N, 3) array
        The initial model's node positions: they define the springs' rest lengths.
    model_edges : (E, 2) int array
        The model's edges.
    target_pos : (M, 3) array
        The target pERG's node positions (``M`` may differ from ``N``).
    inside : callable or object, optional
        Body of the target frame: ``signed_distance(points)`` (negative inside) or
        ``contains(points)``; nodes and edge midpoints are kept inside it.
    params : DeformParams
        Force constants, sigma schedule and stopping rule.
    start_pos : (N, 3) array, optional
        Starting positions (another frame's deformed model); defaults to ``model_pos``.
    return_info : bool
        Also return a dict with ``iterations`` and ``last_update``.
    target_edges : (E', 2) int array, optional
        The target pERG's edges. When given, the model's end nodes (degree 1) are also pulled to
        the nearest end node of the target (``params.end_gain``): in a coherent interval both
        graphs have the same ends, and anchoring them stops the chains sliding along themselves.
        Ends are matched one to one (``scipy.optimize.linear_sum_assignment``) at every step.

    Returns
    -------
    (N, 3) array
        Deformed node positions (node ``i`` corresponds to model node ``i``).

    References
    ----------
    Mukasa et al., sec. 2.3.1, Eq. 2-4; Burr (1981).
    """
    rest = _check_positions(model_pos, "model_pos")
    n = len(rest)
    target = _check_positions(target_pos, "target_pos")
    x = rest.copy() if start_pos is None else _check_positions(start_pos, "start_pos", n).copy()
    start = x.copy()
    edges = np.asarray(model_edges, dtype=int).reshape(-1, 2)
    if len(edges) and (edges.min() < 0 or edges.max() >= n):
        raise InputError("model_edges: node index out of range")
    p = params
    elen = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1) if len(edges) else np.zeros(0)
    scale = float(np.median(elen)) if len(elen) and np.median(elen) > 0 else \
        float(np.linalg.norm(np.ptp(rest, axis=0))) / max(n, 1) or 1.0

    pairs, hop = spring_pairs(n, edges, p.hops, return_hops=True)
    rest_len = np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1)
    i, j = pairs[:, 0], pairs[:, 1]
    w = p.stiffness * p.far_stiffness ** (hop - 1.0)   # k_j per spring
    kl = w * rest_len
    # b_i = sum_j k l_ij u_ij as one sparse product (F_int = -L x - b)
    incidence = sp.csr_matrix((np.concatenate([kl, -kl]),
                               (np.concatenate([i, j]), np.tile(np.arange(len(pairs)), 2))),
                              shape=(n, len(pairs)))
    lap = sp.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n)).tocsr()
    lap = lap - sp.diags(np.asarray(lap.sum(axis=1)).ravel())
    h = p.dt
    a_coef = p.mass / h ** 2 + p.damping / h
    solver = splu((a_coef * sp.identity(n) + lap).tocsc())

    diag = float(np.linalg.norm(np.ptp(np.vstack([rest, target]), axis=0)))
    sigma = max(p.sigma_start * diag, p.sigma_end * scale)
    sigma_end = p.sigma_end * scale
    m_ends = t_ends = None
    cloud = target
    te = None if target_edges is None else np.asarray(target_edges, int).reshape(-1, 2)
    if te is not None and p.densify > 0:
        if len(te) and (te.min() < 0 or te.max() >= len(target)):
            raise InputError("target_edges: node index out of range")
        ts = np.arange(1, p.densify + 1) / (p.densify + 1)
        extra = target[te[:, 0], None] + ts[None, :, None] * (target[te[:, 1]] - target[te[:, 0]])[:, None]
        cloud = np.vstack([target, extra.reshape(-1, 3)])
    tree = cKDTree(cloud)
    if te is not None and p.end_gain > 0 and len(edges):
        tdeg = np.bincount(te.ravel(), minlength=len(target))
        mdeg = np.bincount(edges.ravel(), minlength=n)
        anchors = [(np.nonzero(mdeg == 1)[0], target[tdeg == 1])]
        if p.anchor_branches:
            anchors.append((np.nonzero(mdeg >= 3)[0], target[tdeg >= 3]))
        anchors = [(m, t) for m, t in anchors if len(m) and len(t)]
        if anchors:
            m_ends, t_ends = [a[0] for a in anchors], [a[1] for a in anchors]
    v = np.zeros_like(x)
    norm_inside = inside
    it = 0
    upd = np.inf
    for it in range(1, p.max_iter + 1):
        f_ext = p.external_gain * external_force(x, cloud, sigma, tree)
        if m_ends is not None:          # one-to-one end matching (feet close together)
            for m_a, t_a in zip(m_ends, t_ends):
                diff = x[m_a][:, None] - t_a[None]
                cost = np.sqrt((diff * diff).sum(axis=2))    # np.linalg.norm's own sums
                rows, cols = linear_sum_assignment(cost)
                near = cost[rows, cols] <= p.end_reach * scale
                rows, cols = rows[near], cols[near]
                f_ext[m_a[rows]] += p.end_gain * (t_a[cols] - x[m_a[rows]])
                if start_pos is not None and np.isfinite(p.end_reach):
                    # an end the frame does not show stays where the previous frame had it
                    unseen = np.setdiff1d(np.arange(len(m_a)), rows)
                    f_ext[m_a[unseen]] += p.end_gain * (start[m_a[unseen]] - x[m_a[unseen]])
        d = x[j] - x[i]
        u = d / np.maximum(np.sqrt((d * d).sum(axis=1, keepdims=True)), 1e-12)
        b = incidence @ u
        rhs = (p.mass / h ** 2) * (x + h * v) + (p.damping / h) * x + f_ext - b
        x_new = solver.solve(rhs)
        fine = sigma <= p.project_below * sigma_end * 1.0001
        if norm_inside is not None and fine and it % p.project_every == 0:
            x_new = project_inside(x_new, edges, norm_inside, target, p.inside_margin * scale,
                                   eps=0.5 * scale)
        v = (x_new - x) / h
        upd = float(np.abs(x_new - x).max())
        x = x_new
        if sigma <= sigma_end * 1.0001 and upd < p.tol * scale:
            break
        sigma = max(sigma * p.sigma_decay, sigma_end)
    if norm_inside is not None:
        x = project_inside(x, edges, norm_inside, target, p.inside_margin * scale, eps=0.5 * scale)
    if return_info:
        return x, {"iterations": it, "last_update": upd}
    return x


def deformation_order(similarity, start: int) -> list[tuple[int, int]]:
    """Order of deformation over an interval (paper's initial-model update).

    The next target is the not-yet-deformed frame most similar to any deformed frame; it is
    deformed from that most similar deformed frame.

    Parameters
    ----------
    similarity : (F, F) array
        Pairwise similarities of the interval's frames (higher is more similar).
    start : int
        Index of the initial model's frame.

    Returns
    -------
    list of (target, source)
        ``F - 1`` pairs in deformation order.
    """
    s = np.asarray(similarity, dtype=float)
    f = len(s)
    if s.shape != (f, f):
        raise InputError(f"similarity: expected a square matrix, got shape {s.shape}")
    if not 0 <= start < f:
        raise InputError(f"start: frame index {start} outside 0..{f - 1}")
    done = np.zeros(f, bool)
    done[start] = True
    order = []
    best = s[start].copy()             # best similarity of each frame to the deformed set
    src = np.full(f, start)
    for _ in range(f - 1):
        cand = np.where(done, -np.inf, best)
        t = int(np.argmax(cand))
        order.append((t, int(src[t])))
        done[t] = True
        better = s[t] > best
        best[better] = s[t][better]
        src[better] = t
    return order


#: Smallest branch of the deformation order (frames) worth a task of its own in a worker
#: process: a task carries its frames' bodies (about 0.3 MB each) and a worker takes about
#: 0.1 s per frame (samba), so fewer frames save less than the hand-over costs.
MIN_TASK_FRAMES = 8


def _branch_tasks(order, start: int, min_frames: int) -> list:
    """Independent branches of the deformation order, for worker processes.

    The order is a tree (each frame is deformed from one frame deformed before it), so a
    branch (a frame and everything deformed from it, directly or not) needs nothing from the
    rest of the interval but its source frame's result. Along the heaviest path from
    ``start`` (the branches with the most frames, which stay in this process), every other
    branch of at least ``min_frames`` frames is a task.

    Returns
    -------
    list of (source, pairs)
        The frame whose result the branch starts from, and the branch's (target, source)
        pairs in the order's own order.
    """
    children = {}
    for t, src in order:
        children.setdefault(src, []).append(t)
    size = {}
    for t, _ in reversed(order):                     # children come after their parents
        size[t] = 1 + sum(size[c] for c in children.get(t, ()))
    roots = {}
    node = start
    while children.get(node):
        kids = sorted(children[node], key=lambda c: -size[c])
        for c in kids[1:]:
            if size[c] >= min_frames:
                roots[c] = node
        node = kids[0]
    if not roots:
        return []
    branch_of = {}
    for t, src in order:
        if t in roots:
            branch_of[t] = t
        elif src in branch_of:
            branch_of[t] = branch_of[src]
    tasks = {r: [] for r in roots}
    for t, src in order:
        if t in branch_of:
            tasks[branch_of[t]].append((t, src))
    return [(roots[r], pairs) for r, pairs in tasks.items()]


def _deform_branch(rest, model_edges, pairs, start_pos, targets, inside, params, target_edges):
    """Deform one branch of the order in this process (:func:`deform_interval`'s loop over
    ``pairs``, from ``start_pos``, the result of the branch's source frame); frame -> nodes."""
    out = {pairs[0][1]: start_pos}
    for t, s in pairs:
        body = inside.get(t)
        out[t] = deform_graph(rest, model_edges, targets[t], body, params, start_pos=out[s],
                              target_edges=target_edges.get(t))
        if hasattr(body, "release"):
            body.release()
    del out[pairs[0][1]]
    return out


def deform_interval(model_pos, model_edges, targets: Sequence, similarity, start: int,
                    inside: Sequence | None = None, params: DeformParams = DeformParams(),
                    progress: Callable[[int, int], None] | None = None,
                    target_edges: Sequence | None = None, executor=None) -> np.ndarray:
    """Deform the initial model to every frame of a coherent interval (sec. 2.3.1).

    Parameters
    ----------
    model_pos : (N, 3) array
        Initial model (the pERG of frame ``start``); its distances are the rest lengths.
    model_edges : (E, 2) int array
        Initial model's edges.
    targets : sequence of (M_f, 3) arrays
        Every frame's pERG node positions (``targets[start]`` is not used).
    similarity : (F, F) array
        Pairwise similarity of the frames (``core.kinematics.similarity.similarity_matrix``).
    start : int
        Index of the initial model's frame in ``targets``.
    inside : sequence of callables/objects or None, optional
        Per-frame body (``signed_distance``/``contains``), see :func:`deform_graph`.
    params : DeformParams
    progress : callable(done, total), optional
        Called after each frame.
    target_edges : sequence of (E_f, 2) int arrays, optional
        Every frame's pERG edges (anchors the ends, see :func:`deform_graph`).
    executor : core.workers.Executor, optional
        Worker processes for the order's independent branches (:func:`_branch_tasks`); the
        heaviest path stays in this process. Every frame is deformed from the same source
        frame as without one, so the result is the same.

    Returns
    -------
    (F, N, 3) array
        Node positions per frame: node correspondence over the interval.
    """
    rest = _check_positions(model_pos, "model_pos")
    f = len(targets)
    order = deformation_order(similarity, start)
    if len(np.asarray(similarity)) != f:
        raise InputError("similarity: size does not match the number of target frames")
    out = np.empty((f, len(rest), 3))
    out[start] = rest
    tasks = _branch_tasks(order, start, MIN_TASK_FRAMES) if executor is not None else []
    waiting = {}                                     # source frame -> tasks starting there
    for task in tasks:
        waiting.setdefault(task[0], []).append(task[1])
    elsewhere = {t for _, pairs in tasks for t, _ in pairs}
    futures = []
    done = 0

    def submit(source):
        for pairs in waiting.pop(source, ()):
            frames = [t for t, _ in pairs]
            args = (rest, model_edges, pairs, out[source].copy(),
                    {t: targets[t] for t in frames},
                    {t: inside[t] for t in frames} if inside is not None else {},
                    params,
                    {t: target_edges[t] for t in frames} if target_edges is not None else {})
            try:
                futures.append((args, executor.submit(_deform_branch, *args)))
            except executor.lost:
                futures.append((args, None))

    try:
        submit(start)
        for t, s in order:
            if t in elsewhere:
                continue
            body = inside[t] if inside is not None else None
            te = target_edges[t] if target_edges is not None else None
            out[t] = deform_graph(rest, model_edges, targets[t], body, params,
                                  start_pos=out[s], target_edges=te)
            if hasattr(body, "release"):
                body.release()  # memory flat in the interval's length (Occupancy: field rebuilt)
            submit(t)
            done += 1
            if progress is not None:
                progress(done, f - 1)
        for args, future in futures:
            try:
                branch = future.result() if future is not None else None
            except executor.lost:
                branch = None
            if branch is None:               # the pool failed: the branch runs here
                branch = _deform_branch(*args)
            for t, nodes in branch.items():
                out[t] = nodes
                done += 1
                if progress is not None:
                    progress(done, f - 1)
    finally:
        if futures:
            executor.cancel([fu for _, fu in futures if fu is not None])
    return out


def pose_similarity(targets: Sequence, scale: float | None = None) -> np.ndarray:
    """Geometric similarity of frames: ``exp(-chamfer / scale)`` of their pERG node sets.

    The paper deforms from the most similar already-deformed frame "to avoid the need to
    correlate a node to a very distant position"; the MRG similarity of
    :mod:`core.kinematics.similarity` is pose-invariant by design (geodesic ``mu``), so multiplying it by
    this pose term makes the deformation order follow small pose changes.

    Parameters
    ----------
    targets : sequence of (M_f, 3) arrays
        Every frame's pERG node positions.
    scale : float, optional
        Chamfer distance giving similarity 1/e; defaults to the median chamfer distance.

    Returns
    -------
    (F, F) symmetric array in (0, 1], ones on the diagonal.
    """
    pts = [_check_positions(t, f"targets[{i}]") for i, t in enumerate(targets)]
    f = len(pts)
    # One query per frame of every frame's nodes (F tree queries instead of F^2 small ones);
    # near[b][a] is the mean distance of frame a's nodes to frame b's.
    stacked = np.vstack(pts)
    bounds = np.cumsum([0] + [len(p) for p in pts])
    near = np.empty((f, f))
    for b in range(f):
        dist = cKDTree(pts[b]).query(stacked, workers=-1)[0]
        near[b] = np.add.reduceat(dist, bounds[:-1]) / np.diff(bounds)
    ch = 0.5 * (near + near.T)
    np.fill_diagonal(ch, 0.0)
    if scale is None:
        off = ch[np.triu_indices(f, 1)]
        scale = float(np.median(off)) if len(off) else 1.0
    return np.exp(-ch / max(scale, 1e-12))

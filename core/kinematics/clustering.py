"""Rigid segments and joints from node motion: the piecewise kinematic structure (paper step 5,
sec. 2.3, Eq. 5-6).

After :mod:`core.kinematics.deform` the initial model's nodes correspond over a coherent interval, so each
node has a trajectory. This module

1. takes the node velocities over the interval and the cross-correlation ``r(i, j)`` of
   neighbouring nodes (Eq. 5, mean-removed velocity 3-vectors, Eq. 6 means, dot products
   normalised by the two norms);
2. groups the nodes into rigid segments. Every model edge is ranked by the rigidity of the
   nodes around it (the RMS residual of their best per-frame rigid transform, i.e. how constant
   their distances stay) and by ``1 - r``. Real rigid segments keep their node distances
   constant; adjacent-node velocity correlation alone cannot tell them from a joint (velocities
   are continuous across a joint, so neighbours correlate highly everywhere). The default is
   top-down: a segment is cut at the edge, among the least rigid ones, that best separates two
   rigid motions, as long as one part is not explained by the union's motion (misfit above a
   tolerance, or many times the parts' own misfits on clean tracks); adjacent segments
   whose union is rigid are merged back; repeated. The paper's bottom-up merging of correlated
   neighbours (Kruskal-style, with the same rigidity test per merge) is ``method="merge"``.
   Each boundary is then slid along its chain to where the two rigid fits are best;
3. places a joint where two segments meet and refines its position as the point that moves
   rigidly with both segments over the interval (least-squares functional joint centre,
   O'Brien et al. 2000 / SCoRE, Ehrig et al. 2006), kept near the pERG path between the
   segments (a hinge leaves the centre free along its axis; a weak prior and a clamp hold it
   on the path);
4. builds the tree of joints: a root joint on the trunk, articulations, and the ends (the
   model's degree-1 nodes), and labels every joint with the branch (trunk -> end path) it is on.

References
----------
Mukasa et al., "Finding Kinematic Structure in Time Series Volume Data", sec. 2.3, Eq. 5-6.
J. F. O'Brien, R. E. Bodenheimer, G. J. Brostow, J. K. Hodgins, "Automatic Joint Parameter
Estimation from Magnetic Motion Capture Data", Graphics Interface 2000.
R. M. Ehrig, W. R. Taylor, G. N. Duda, M. O. Heller, "A survey of formal methods for determining
the centre of rotation of ball joints", J. Biomech. 39, 2006 (SCoRE).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.ndimage import gaussian_filter1d
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree

from ..errors import InputError, StructureError

__all__ = ["ClusterParams", "PiecewiseStructure", "node_velocities", "velocity_correlation",
           "rigid_fit", "segment_nodes", "functional_joint", "piecewise_structure"]


@dataclass(frozen=True)
class ClusterParams:
    """Thresholds of the clustering (lengths in the input's units, metres by default).

    Attributes
    ----------
    method : str
        ``"split"``: top-down, a segment is cut where two rigid motions meet while one
        part is not explained by the union's motion. ``"merge"``: the paper's bottom-up merging
        of correlated neighbours, Kruskal-style, with the same rigidity test per merge (it can
        creep across joints that move little: nodes join one by one).
    split_candidates : int
        Edges tried per split: the least rigid windows first.
    split_rounds : int
        Rounds of splitting followed by merging adjacent segments whose union is rigid (a
        first cut may fall between two joints; the merge pass undoes it).
    merge_factor : float
        ``"split"``: adjacent segments are merged back only when their union explains both
        within this fraction of the tolerances.
    relative_tol : float
        A cut is also significant when a part's misfit under the union exceeds ``min_tol`` and
        this many times the parts' own rigid misfits (clean data, joints that move little);
        0 disables it.
    min_tol : float
        Floor of the relative test.
    relative_min_nodes : int
        Smallest part the relative test applies to.
    rigid_tol : float
        Largest RMS residual, over each of the two parts of a merge (or a split), of the best
        per-frame rigid transform of their union.
    noise_factor : float
        The tolerances are raised to at least this many times the lower-quartile rigid-fit
        residual of the edges' windows (the capture and deformation noise); 0 keeps them fixed.
    node_tol : float
        Largest RMS residual (over the frames) of any single node of a merged segment.
    min_correlation : float
        ``"merge"``: neighbours whose velocity correlation ``r(i, j)`` (Eq. 5) is below this are
        never merged.
    smooth : float
        Gaussian smoothing (in frames) of the node trajectories before anything else: the
        velocities of Eq. 5 (differences amplify capture noise), the rigid fits and the joint
        trajectories; 0 for none.
    window_hops : int
        Half-width, in hops, of the node window whose rigidity ranks an edge (edges with the
        least rigid windows are tried first as cuts, last as merges); also how far a boundary
        may slide when it is refined.
    min_segment_nodes : int
        Segments with fewer nodes are absorbed by their most rigid neighbour.
    min_segment_length : float
        Segments whose extent is shorter are absorbed likewise.
    joint_prior : float
        Weight of the prior "the joint is at the boundary of the two segments on the pERG path"
        relative to the functional (motion) term, per frame.
    joint_max_offset : float
        Largest distance of a refined joint from the pERG path near the boundary.
    reference : int
        Frame whose node positions are the segments' rest shapes (the initial model's frame).
    """

    method: str = "split"
    split_candidates: int = 40
    split_rounds: int = 3
    merge_factor: float = 1.0
    relative_tol: float = 3.0
    min_tol: float = 0.006
    relative_min_nodes: int = 5
    rigid_tol: float = 0.012
    noise_factor: float = 2.0
    node_tol: float = 0.03
    min_correlation: float = 0.2
    smooth: float = 1.0
    window_hops: int = 3
    min_segment_nodes: int = 3
    min_segment_length: float = 0.05
    joint_prior: float = 0.01
    joint_max_offset: float = 0.03
    reference: int = 0


@dataclass
class PiecewiseStructure:
    """Piecewise kinematic structure of one coherent interval (paper step 5).

    A tree of joints, parents before children. Joint 0 is the ``"root"``: a point of the trunk
    segment (the model node nearest the graph's centre) moving with it. ``"joint"`` entries are
    articulations where two rigid segments meet; ``"end"`` entries are the model's end nodes
    (degree 1: head, hands, feet for a human), each attached to the segment containing it.
    Segment ``s`` hangs from joint ``segment_joint[s]``; the bone of an articulation or end joint
    runs from its parent joint to it.

    The trajectories are smoothed in time (``ClusterParams.smooth``) before anything is fitted.
    An articulation's position in a frame is the mean of its rest position carried by the
    best rigid transforms (rest -> frame) of its two segments; an end's or the root's is carried
    by its own segment. So every bone keeps its length up to the segments' own residuals.

    Attributes
    ----------
    positions : (F, J, 3) array
        Per-frame joint positions over the interval (frame order of the input).
    rest : (J, 3) array
        Joint positions in the reference frame.
    parents : (J,) int array
        Parent joint, -1 for the root.
    kind : list of str
        ``"root"``, ``"joint"`` or ``"end"`` per joint.
    branch : (J,) int array
        Index into ``ends`` of the branch (the model path from the trunk to that end) the joint is
        on; -1 for joints on the trunk (between branch points, or the root).
    node : (J,) int array
        Model node of each joint (articulation: node on the child side of the segment boundary).
    joint_segments : (J, 2) int array
        (parent-side segment, child-side segment); -1 where there is none (root: (-1, s),
        ends: (s, -1)).
    ends : (B,) int array
        Model end nodes, one per branch.
    branch_nodes : list of int arrays
        Model nodes of each branch, from the node next to the trunk to the end node.
    attach : (B,) int array
        Trunk node each branch hangs from (a branch point; the centre node for a plain chain).
    segments : list of int arrays
        Model nodes of each rigid segment.
    node_segment : (N,) int array
        Segment of each model node.
    segment_joint : (S,) int array
        Proximal joint of each segment.
    segment_residual : (S,) array
        RMS residual of each segment's rigid motion.
    edges : (E, 2) int array
        Model tree edges used.
    correlation : (E,) array
        Eq. 5 velocity correlation of each edge's two nodes.
    reference : int
        Reference frame index.
    extras : dict
        ``rigid_tol``: the rigidity tolerance used (after the noise adaptation).
    """

    positions: np.ndarray
    rest: np.ndarray
    parents: np.ndarray
    kind: list
    branch: np.ndarray
    node: np.ndarray
    joint_segments: np.ndarray
    ends: np.ndarray
    branch_nodes: list
    attach: np.ndarray
    segments: list
    node_segment: np.ndarray
    segment_joint: np.ndarray
    segment_residual: np.ndarray
    edges: np.ndarray
    correlation: np.ndarray
    reference: int = 0
    extras: dict = field(default_factory=dict)

    @property
    def n_articulations(self) -> int:
        """Number of articulations (joints between two segments)."""
        return sum(k == "joint" for k in self.kind)

    def branch_joints(self, b: int) -> list[int]:
        """Joints on branch ``b``, trunk side first, ending with the end joint."""
        e = [j for j in range(len(self.kind)) if self.kind[j] == "end" and self.branch[j] == b]
        if not e:
            return []
        chain = []
        j = e[0]
        while j >= 0 and (self.branch[j] == b):
            chain.append(j)
            j = int(self.parents[j])
        return chain[::-1]


# --------------------------------------------------------------------------------------------
# Eq. 5-6


def node_velocities(positions, dt: float = 1.0) -> np.ndarray:
    """Velocities of corresponded nodes, forward differences.

    Parameters
    ----------
    positions : (F, N, 3) array
    dt : float
        Frame interval.

    Returns
    -------
    (F - 1, N, 3) array
    """
    x = np.asarray(positions, float)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 2:
        raise InputError(f"positions: expected (F>=2, N, 3) node trajectories, got {x.shape}")
    return np.diff(x, axis=0) / dt


def velocity_correlation(velocities, pairs) -> np.ndarray:
    """Cross-correlation ``r(i, j)`` of node velocities over the interval (Eq. 5-6).

    Parameters
    ----------
    velocities : (T, N, 3) array
    pairs : (P, 2) int array

    Returns
    -------
    (P,) array in [-1, 1]; 0 where a node does not move.
    """
    v = np.asarray(velocities, float)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    dv = v - v.mean(axis=0, keepdims=True)                      # Eq. 6
    num = np.einsum("tpk,tpk->p", dv[:, pairs[:, 0]], dv[:, pairs[:, 1]])
    nrm = np.sqrt((dv ** 2).sum(axis=(0, 2)))
    den = nrm[pairs[:, 0]] * nrm[pairs[:, 1]]
    return np.where(den > 1e-15, num / np.maximum(den, 1e-300), 0.0)


# --------------------------------------------------------------------------------------------
# rigid motion


def rigid_fit(ref, pos):
    """Best rigid transforms (Kabsch) taking ``ref`` to each frame of ``pos``.

    Parameters
    ----------
    ref : (n, 3) array
    pos : (F, n, 3) array

    Returns
    -------
    R : (F, 3, 3) array
    t : (F, 3) array
        ``pos[f] ~ ref @ R[f].T + t[f]``.
    residual : (F, n) array
        Distance of each node from its rigidly moved reference position.
    """
    ref = np.asarray(ref, float)
    pos = np.asarray(pos, float)
    c0 = ref.mean(axis=0)
    c = pos.mean(axis=1)
    h = np.einsum("ni,fnj->fij", ref - c0, pos - c[:, None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("fji,fkj->fik", vt, u)))
    d[d == 0] = 1.0
    vt = vt.copy()
    vt[:, 2, :] *= d[:, None]
    r = np.einsum("fji,fkj->fik", vt, u)          # V D U^T
    t = c - np.einsum("fij,j->fi", r, c0)
    fit = np.einsum("fij,nj->fni", r, ref) + t[:, None, :]
    return r, t, np.linalg.norm(fit - pos, axis=2)


def _rms(res):
    return float(np.sqrt((res ** 2).mean()))


def _tree_edges(n, edges, rest):
    """Edges of a spanning forest of the model graph (shortest rest lengths), as (E,2)."""
    edges = np.asarray(edges, int).reshape(-1, 2)
    if len(edges) == 0:
        return edges
    w = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1) + 1e-9
    m = sp.coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    m = m.maximum(m.T)
    t = minimum_spanning_tree(m).tocoo()
    out = np.stack([np.minimum(t.row, t.col), np.maximum(t.row, t.col)], axis=1)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def segment_nodes(positions, edges, params: ClusterParams = ClusterParams(), return_info=False):
    """Cluster corresponded nodes into rigid segments (Eq. 5 correlation + rigidity).

    Parameters
    ----------
    positions : (F, N, 3) array
        Node trajectories over the interval.
    edges : (E, 2) int array
        Model edges (neighbours); a spanning tree of them is used.
    params : ClusterParams
    return_info : bool
        Also return a dict with ``edges`` (the spanning tree used), ``correlation`` (Eq. 5 per
        edge), ``cost`` (edge ranking) and ``rigid_tol`` (after the noise adaptation).

    Returns
    -------
    (N,) int array
        Segment label of each node, 0..S-1.
    """
    x = np.asarray(positions, float)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 2:
        raise InputError(f"positions: expected (F>=2, N, 3) node trajectories, got {x.shape}")
    f, n, _ = x.shape
    p = params
    if p.method not in ("split", "merge"):
        raise InputError(f"clustering method: expected 'split' or 'merge', got {p.method!r}")
    ref = x[min(max(p.reference, 0), f - 1)]
    tedges = _tree_edges(n, edges, ref)
    if p.smooth > 0:
        x = gaussian_filter1d(x, p.smooth, axis=0, mode="nearest")
        ref = x[min(max(p.reference, 0), f - 1)]
    r = velocity_correlation(node_velocities(x), tedges) if len(tedges) else np.zeros(0)
    if len(tedges) == 0:
        labels = np.arange(n)
        return (labels, {"edges": tedges, "correlation": r, "cost": r}) if return_info else labels
    adj = sp.coo_matrix((np.ones(len(tedges)), (tedges[:, 0], tedges[:, 1])), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    hop = dijkstra(adj, unweighted=True, limit=p.window_hops + 0.5)
    near = np.isfinite(hop)
    cost = np.empty(len(tedges))
    for e, (i, j) in enumerate(tedges):          # rigidity of the window around each edge
        win = np.nonzero(near[i] | near[j])[0]
        cost[e] = _rms(rigid_fit(ref[win], x[:, win])[2])
    if p.noise_factor > 0:                       # tolerances never below the noise's own level
        noise = float(np.percentile(cost, 25))
        tol = max(p.rigid_tol, p.noise_factor * noise)
        if tol > p.rigid_tol:
            p = replace(p, rigid_tol=tol, node_tol=p.node_tol * tol / p.rigid_tol)
    cost = cost / p.rigid_tol + (1.0 - r)

    parent = np.arange(n)
    members = {i: [i] for i in range(n)}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def rigid_ok(part_a, part_b):
        # both parts must be explained by the union's motion (a big segment must not dilute the
        # misfit of a small one), and every node too
        nodes = part_a + part_b
        res = rigid_fit(ref[nodes], x[:, nodes])[2]
        k = len(part_a)
        return (_rms(res[:, :k]) <= p.rigid_tol and _rms(res[:, k:]) <= p.rigid_tol
                and np.sqrt((res ** 2).mean(0)).max() <= p.node_tol)

    info = {"edges": tedges, "correlation": r, "cost": cost, "rigid_tol": p.rigid_tol}
    if p.method == "split":
        labels = _split(ref, x, tedges, cost, p)
        _, labels = np.unique(_absorb_small(labels, ref, x, tedges, p), return_inverse=True)
        return (labels, info) if return_info else labels

    order = np.argsort(cost, kind="stable")
    merged = True
    while merged:                      # passes until no merge: a refused merge may pass later
        merged = False
        for e in order:
            i, j = tedges[e]
            if r[e] < p.min_correlation:
                continue
            a, b = find(i), find(j)
            if a == b:
                continue
            cand = members[a] + members[b]
            if len(cand) <= 2 or rigid_ok(members[a], members[b]):
                parent[b] = a
                members[a] = cand
                del members[b]
                merged = True

    labels = np.array([find(i) for i in range(n)])
    labels = _absorb_small(labels, ref, x, tedges, p)
    _, labels = np.unique(labels, return_inverse=True)
    return (labels, info) if return_info else labels


def _sse(ref, x, nodes):
    return float((rigid_fit(ref[nodes], x[:, nodes])[2] ** 2).sum())


def _subset_sses(ref, x, nodes, subsets):
    """:func:`_sse` of many subsets of ``nodes`` at once (the split's candidate parts).

    The best rigid fit's squared residuals sum to ``E - 2 (s1 + s2 + d s3)`` per frame, ``E``
    the subset's spread about its centroids (reference and frame), ``s`` the singular values of
    their cross-covariance and ``d`` the sign of its determinant (Kabsch); each subset's sums
    are its nodes' sums, so all subsets' covariances come from a few matrix products and one
    batch of singular values. Equal to the fits' residuals up to round-off (1e-12 relative on
    samba): the sums only rank the candidate cuts.
    """
    member = np.zeros((len(subsets), len(nodes)))
    where = {v: k for k, v in enumerate(nodes)}
    for k, sub in enumerate(subsets):
        member[k, [where[v] for v in sub]] = 1.0
    count = member.sum(axis=1)                               # (S,)
    q = ref[nodes]                                           # (n, 3)
    pts = x[:, nodes]                                        # (F, n, 3)
    sum_q = member @ q                                       # (S, 3)
    sum_p = np.matmul(member[None], pts)                     # (F, S, 3)
    cross = np.matmul(member[None], (pts[:, :, None, :] * q[None, :, :, None])
                      .reshape(len(pts), len(nodes), 9)).reshape(len(pts), len(subsets), 3, 3)
    c0 = sum_q / count[:, None]
    c = sum_p / count[None, :, None]
    h = cross - count[None, :, None, None] * c0[None, :, :, None] * c[:, :, None, :]
    spread = (member @ (q * q).sum(1) - count * (c0 * c0).sum(1))[None] \
        + np.matmul(member[None], (pts * pts).sum(2)[..., None])[..., 0] \
        - count[None] * (c * c).sum(2)
    sv = np.linalg.svd(h, compute_uv=False)                  # (F, S, 3), descending
    d = np.where(np.linalg.det(h) < 0, -1.0, 1.0)
    fitted = sv[..., 0] + sv[..., 1] + d * sv[..., 2]
    return np.maximum(spread - 2.0 * fitted, 0.0).sum(axis=0)


def _split(ref, x, tedges, cost, p):
    """Top-down: split segments at the model edge that best separates two rigid motions.

    A segment is cut at the edge (among the ``split_candidates`` least rigid windows) that
    minimises the two parts' summed squared rigid-fit residuals; the cut is kept when one part
    is not explained by the union's rigid motion (its RMS residual there exceeds ``rigid_tol``,
    or a node's exceeds ``node_tol``) and both parts are large enough. Whole parts are tested,
    so no node-by-node creep across a joint can hide its motion.
    """
    n = len(ref)
    adj = sp.coo_matrix((np.ones(len(tedges)), (tedges[:, 0], tedges[:, 1])), shape=(n, n))
    _, labels = connected_components(adj, directed=False)
    for _ in range(p.split_rounds):
        before = labels.copy()
        labels = _split_pass(ref, x, tedges, cost, p, labels)
        labels = _merge_pass(ref, x, tedges, p, labels)
        if np.array_equal(np.unique(before, return_inverse=True)[1],
                          np.unique(labels, return_inverse=True)[1]):
            break
    return labels


def _relative_cut(ref, x, a, b, worst, p):
    """Whether the union's misfit ``worst`` is many times the parts' own rigid misfits.

    On clean trajectories a joint that moves little (an elbow swinging 20 degrees in a walk)
    leaves the union a misfit well below ``rigid_tol`` but far above what each part's own rigid
    motion leaves: above ``min_tol`` and ``relative_tol`` times the worse own fit, it is a cut.
    Parts with fewer than ``relative_min_nodes`` nodes are not tested so (a rigid fit of a few
    nodes absorbs their noise, which would inflate the ratio).
    """
    if p.relative_tol <= 0 or worst <= p.min_tol or min(len(a), len(b)) < p.relative_min_nodes:
        return False
    own = max(_rms(rigid_fit(ref[a], x[:, a])[2]), _rms(rigid_fit(ref[b], x[:, b])[2]))
    return worst > p.relative_tol * own


def _explained(ref, x, a, b, p):
    """Whether one rigid motion explains both parts ``a`` and ``b``.

    Returns the largest RMS residual of a part under the union's fit, and the verdict: both
    parts within ``rigid_tol`` of the union's fit, every node within ``node_tol``, and the
    smaller part carried by the larger part's own motion within ``rigid_tol`` too (a small part
    cannot bend the union's fit towards itself that way).
    """
    nodes = np.r_[a, b]
    res = rigid_fit(ref[nodes], x[:, nodes])[2]
    worst = max(_rms(res[:, :len(a)]), _rms(res[:, len(a):]))
    ok = worst <= p.rigid_tol and np.sqrt((res ** 2).mean(0)).max() <= p.node_tol
    # the merge pass's hysteresis on the relative test (its tolerances are already scaled)
    ok = ok and not _relative_cut(ref, x, a, b, worst / p.merge_factor, p)
    if ok:
        small, big = (a, b) if len(a) <= len(b) else (b, a)
        r, t, _ = rigid_fit(ref[big], x[:, big])
        moved = np.einsum("fij,nj->fni", r, ref[small]) + t[:, None, :]
        ok = _rms(np.linalg.norm(moved - x[:, small], axis=2)) <= p.rigid_tol
    return worst, ok


def _merge_pass(ref, x, tedges, p, labels):
    """Merge adjacent whole segments whose union explains both (most rigid union first).

    The test uses ``merge_factor * rigid_tol``: a cut the split found significant is only undone
    when the union is clearly rigid (hysteresis; at the margin decisions would flip-flop).
    """
    labels = labels.copy()
    p = replace(p, rigid_tol=p.rigid_tol * p.merge_factor, node_tol=p.node_tol * p.merge_factor)
    while True:
        ls = labels[tedges]
        pairs = {tuple(sorted(q)) for q in ls[ls[:, 0] != ls[:, 1]].tolist()}
        best = None
        for a, b in pairs:
            worst, ok = _explained(ref, x, np.nonzero(labels == a)[0], np.nonzero(labels == b)[0], p)
            if ok and (best is None or worst < best[0]):
                best = (worst, a, b)
        if best is None:
            return labels
        labels[labels == best[2]] = best[1]


def _split_pass(ref, x, tedges, cost, p, labels):
    labels = labels.copy()
    queue = list(np.unique(labels))
    next_label = int(labels.max()) + 1
    while queue:
        s = queue.pop()
        nodes = np.nonzero(labels == s)[0]
        if len(nodes) < 2 * p.min_segment_nodes:
            continue
        inner = np.nonzero((labels[tedges[:, 0]] == s) & (labels[tedges[:, 1]] == s))[0]
        if len(inner) == 0:
            continue
        cand = inner[np.argsort(-cost[inner], kind="stable")[:p.split_candidates]]
        local = {v: k for k, v in enumerate(nodes)}
        le = np.array([(local[a], local[b]) for a, b in tedges[inner]])
        options = []
        for e in cand:
            keep = inner != e
            m = len(nodes)
            sub = sp.coo_matrix((np.ones(int(keep.sum())), (le[keep, 0], le[keep, 1])), shape=(m, m))
            _, part = connected_components(sub, directed=False)
            side = part == part[local[tedges[e, 1]]]
            a, b = nodes[~side], nodes[side]
            if min(len(a), len(b)) < p.min_segment_nodes:
                continue
            if min(np.linalg.norm(np.ptp(ref[a], axis=0)),
                   np.linalg.norm(np.ptp(ref[b], axis=0))) < p.min_segment_length:
                continue
            options.append((a, b))
        if not options:
            continue
        sse = _subset_sses(ref, x, nodes, [part for ab in options for part in ab])
        options = [(sse[2 * k] + sse[2 * k + 1], a, b) for k, (a, b) in enumerate(options)]
        res = rigid_fit(ref[nodes], x[:, nodes])[2]
        pos_of = {v: k for k, v in enumerate(nodes)}
        for _, a, b in sorted(options, key=lambda o: o[0]):
            ra = res[:, [pos_of[v] for v in a]]
            rb = res[:, [pos_of[v] for v in b]]
            node_rms = np.sqrt((res ** 2).mean(0)).max()
            worst = max(_rms(ra), _rms(rb))
            if worst > p.rigid_tol or node_rms > p.node_tol or _relative_cut(ref, x, a, b, worst, p):
                labels[b] = next_label
                queue += [s, next_label]
                next_label += 1
                break
    return labels


def _absorb_small(labels, ref, x, tedges, p):
    """Merge segments that are too small into the neighbour giving the most rigid union."""
    labels = labels.copy()
    while True:
        segs = {s: np.nonzero(labels == s)[0] for s in np.unique(labels)}
        if len(segs) <= 1:
            return labels
        small = []
        for s, nodes in segs.items():
            ext = np.linalg.norm(np.ptp(ref[nodes], axis=0)) if len(nodes) > 1 else 0.0
            if len(nodes) < p.min_segment_nodes or ext < p.min_segment_length:
                small.append((len(nodes), ext, s))
        if not small:
            return labels
        _, _, s = min(small)
        ls = labels[tedges]
        nb = set(ls[ls[:, 0] == s, 1]) | set(ls[ls[:, 1] == s, 0])
        nb.discard(s)
        if not nb:
            return labels
        best = min(nb, key=lambda q: _rms(rigid_fit(ref[np.r_[segs[s], segs[q]]],
                                                    x[:, np.r_[segs[s], segs[q]]])[2]))
        labels[labels == s] = best


# --------------------------------------------------------------------------------------------
# joints


def _nearest_on_polyline(pt, poly):
    """Nearest point to ``pt`` on the segments of ``poly`` (k, 3)."""
    if len(poly) == 1:
        return poly[0]
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((pt - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
    q = a + t[:, None] * ab
    return q[np.argmin(np.linalg.norm(q - pt, axis=1))]


def functional_joint(rp, tp, rc, tc, prior, weight: float = 0.01, path=None,
                     max_offset: float | None = None):
    """Point moving rigidly with two segments: least-squares functional joint centre (SCoRE).

    Minimises ``sum_f |R_p[f] a + t_p[f] - (R_c[f] b + t_c[f])|^2 + w F (|a - c0|^2 +
    |b - c0|^2)`` over the rest-frame points ``a`` (parent segment) and ``b`` (child segment);
    the prior ``c0`` fixes what the motion leaves free (a hinge's axis direction).

    Parameters
    ----------
    rp, tp : (F, 3, 3), (F, 3) arrays
        Parent segment's rigid transforms (rest -> frame).
    rc, tc : (F, 3, 3), (F, 3) arrays
        Child segment's transforms.
    prior : (3,) array
        Initial guess in rest coordinates (boundary of the segments on the pERG path).
    weight : float
        Prior weight per frame.
    path : (k, 3) array, optional
        Polyline (rest coordinates) the joint must stay near.
    max_offset : float, optional
        Largest distance from ``path``.

    Returns
    -------
    centre : (3,) array
        Joint in rest coordinates.
    per_frame : (F, 3) array
        Joint per frame (mean of its positions carried by the two segments).
    """
    f = len(rp)
    m = np.zeros((6, 6))
    m[:3, :3] = f * np.eye(3)
    m[3:, 3:] = f * np.eye(3)
    cross = np.einsum("fji,fjk->ik", rp, rc)          # sum R_p^T R_c
    m[:3, 3:] = -cross
    m[3:, :3] = -cross.T
    y = tc - tp
    rhs = np.concatenate([np.einsum("fji,fj->i", rp, y), -np.einsum("fji,fj->i", rc, y)])
    lam = weight * f
    m += lam * np.eye(6)
    rhs += lam * np.concatenate([prior, prior])
    z = np.linalg.solve(m, rhs)
    c = 0.5 * (z[:3] + z[3:])
    if path is not None and max_offset is not None:
        q = _nearest_on_polyline(c, np.asarray(path, float))
        d = np.linalg.norm(c - q)
        if d > max_offset:
            c = q + (c - q) * (max_offset / d)
    per = 0.5 * (np.einsum("fij,j->fi", rp, c) + tp + np.einsum("fij,j->fi", rc, c) + tc)
    return c, per


def _branches(n, tedges, rest):
    """Ends, branch node paths, attachment nodes and the centre node of the model tree."""
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(map(tuple, tedges))
    for u, v in g.edges:
        g.edges[u, v]["w"] = float(np.linalg.norm(rest[u] - rest[v]))
    comp = max(nx.connected_components(g), key=len)
    sub = g.subgraph(comp)
    dist = dict(nx.all_pairs_dijkstra_path_length(sub, weight="w")) if len(comp) <= 3000 else None
    ends = sorted(v for v in comp if sub.degree(v) == 1)
    if dist is not None and ends:
        centre = min(comp, key=lambda v: max(dist[v][e] for e in ends))
    else:
        centre = next(iter(comp))
    trunk_deg = {v for v in comp if sub.degree(v) >= 3} or {centre}
    branch_nodes, attach = [], []
    for e in ends:
        path = [e]
        prev, cur = None, e
        while cur not in trunk_deg:
            nxt = [w for w in sub.neighbors(cur) if w != prev]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            path.append(cur)
        attach.append(path[-1])
        branch_nodes.append(np.array(path[:-1][::-1], int))
    return g, sub, centre, np.array(ends, int), branch_nodes, np.array(attach, int)


def piecewise_structure(positions, edges, params: ClusterParams = ClusterParams()) -> PiecewiseStructure:
    """Piecewise kinematic structure of one coherent interval (paper step 5, Eq. 5-6).

    Parameters
    ----------
    positions : (F, N, 3) array
        Corresponded node trajectories (``core.kinematics.deform.deform_interval``).
    edges : (E, 2) int array
        Model edges.
    params : ClusterParams

    Returns
    -------
    PiecewiseStructure

    Raises
    ------
    StructureError
        When the model graph has no edges.
    """
    x = np.asarray(positions, float)
    if x.ndim == 3 and len(x) >= 2 and params.smooth > 0:
        x = gaussian_filter1d(x, params.smooth, axis=0, mode="nearest")
        params = replace(params, smooth=0.0)
    labels, info = segment_nodes(x, edges, params, return_info=True)
    tedges, corr = info["edges"], info["correlation"]
    f, n, _ = x.shape
    if len(tedges) == 0:
        raise StructureError("kinematic structure: the model graph has no edges")
    ref_i = min(max(params.reference, 0), f - 1)
    rest = x[ref_i]
    g, sub, centre, ends, branch_nodes, attach = _branches(n, tedges, rest)
    labels = _refine_boundaries(labels, sub, centre, rest, x, params)
    if params.method == "split":       # refined boundaries may expose a cut the first passes hid
        tuned = replace(params, rigid_tol=info["rigid_tol"],
                        node_tol=params.node_tol * info["rigid_tol"] / params.rigid_tol)
        again = _split_pass(rest, x, tedges, info["cost"], tuned, labels)
        if again.max() > labels.max():
            labels = _refine_boundaries(np.unique(again, return_inverse=True)[1], sub, centre,
                                        rest, x, params)
    n_seg = int(labels.max()) + 1
    segments = [np.nonzero(labels == s)[0] for s in range(n_seg)]
    cores = _core_nodes(segments, labels, tedges, params, rest)
    fits = [rigid_fit(rest[c], x[:, c]) for c in cores]
    seg_res = np.array([_rms(fi[2]) for fi in fits])
    branch_of = np.full(n, -1)
    for b, nodes in enumerate(branch_nodes):
        branch_of[nodes] = b

    # segment tree by BFS from the centre node's segment over the model tree
    root_seg = labels[centre]
    order = list(nx.bfs_edges(sub, centre))
    rest_j = [rest[centre]]
    per_j = [np.einsum("fij,j->fi", fits[root_seg][0], rest[centre]) + fits[root_seg][1]]
    parents, kind, branch, node, jseg = [-1], ["root"], [-1], [centre], [(-1, root_seg)]
    seg_joint = np.full(n_seg, -1)
    seg_joint[root_seg] = 0
    seen_seg = {root_seg}
    for u, v in order:                     # u is nearer the centre than v
        su, sv = labels[u], labels[v]
        if su == sv or sv in seen_seg:
            continue
        seen_seg.add(sv)
        prior = _axis_prior(0.5 * (rest[u] + rest[v]), rest[cores[sv]])
        path = rest[_path_through(sub, labels, u, v, params.window_hops)]
        c, per = functional_joint(fits[su][0], fits[su][1], fits[sv][0], fits[sv][1], prior,
                                  params.joint_prior, path, params.joint_max_offset)
        seg_joint[sv] = len(parents)
        parents.append(int(seg_joint[su]))
        kind.append("joint")
        branch.append(int(branch_of[v]))
        node.append(int(v))
        jseg.append((int(su), int(sv)))
        rest_j.append(c)
        per_j.append(per)
    for b, e in enumerate(ends):
        s = labels[e]
        parents.append(int(seg_joint[s]))
        kind.append("end")
        branch.append(b)
        node.append(int(e))
        jseg.append((int(s), -1))
        rest_j.append(rest[e])
        per_j.append(np.einsum("fij,j->fi", fits[s][0], rest[e]) + fits[s][1])
    # the BFS already lists parents before children; ends come last
    return PiecewiseStructure(
        positions=np.stack(per_j, axis=1), rest=np.array(rest_j), parents=np.array(parents, int),
        kind=kind, branch=np.array(branch, int), node=np.array(node, int),
        joint_segments=np.array(jseg, int), ends=ends, branch_nodes=branch_nodes, attach=attach,
        segments=segments, node_segment=labels, segment_joint=seg_joint,
        segment_residual=seg_res, edges=tedges, correlation=corr, reference=ref_i,
        extras={"rigid_tol": info["rigid_tol"]})


def _axis_prior(p0, child):
    """Boundary point moved onto the child segment's axis line when the child is elongated.

    A hinge leaves the joint free along its axis; a limb's joint lies where that axis meets the
    limb's own centre line, so the prior is taken there rather than at the segment boundary
    (which may sit anywhere along the hinge axis, e.g. on a pelvis piece lying along it).
    """
    if len(child) < 3:
        return p0
    c = child.mean(axis=0)
    _, sv, vt = np.linalg.svd(child - c, full_matrices=False)
    if sv[0] < 3.0 * max(sv[1], 1e-12):
        return p0
    d = vt[0]
    return c + np.dot(p0 - c, d) * d


def _core_nodes(segments, labels, tedges, p, rest):
    """Nodes of each segment away from its boundary (at least ``min_segment_nodes`` kept).

    Boundary nodes may belong to the neighbour; leaving them out of the rigid transforms keeps
    one misassigned node from bending a segment's motion (and the joint fitted from it). They
    stay in when the rest would be much more line-like than the whole segment (a line's roll
    about itself is free, which would spoil the relative rotation of a joint).
    """
    def flatness(points):
        """Second over first singular value of centred points (0 for a line)."""
        sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
        return sv[1] / max(sv[0], 1e-12)

    border = np.zeros(len(labels), bool)
    cut = labels[tedges[:, 0]] != labels[tedges[:, 1]]
    border[tedges[cut].ravel()] = True
    out = []
    for seg in segments:
        core = seg[~border[seg]]
        ok = len(core) >= max(3, p.min_segment_nodes)
        if ok and len(seg) > len(core):
            # a line-like core leaves the roll about itself free; keep the border nodes then
            ok = flatness(rest[core]) >= 0.5 * flatness(rest[seg])
        out.append(core if ok else seg)
    return out


def _refine_boundaries(labels, sub, centre, rest, x, p):
    """Slide each segment boundary along its chain to the place that best splits the motions.

    For a child segment C hanging from P at the tree edge (u, v), the boundary is moved up to
    ``window_hops`` nodes either way along the chain, and the position with the smallest
    ``SSE(P') + SSE(C')`` of the two rigid fits is kept; near-ties (within ``1 + tie``) go to
    the parent (nodes on a hinge's axis fit both). This undoes a boundary that a merge or a
    split placed a few nodes off.
    """
    labels = labels.copy()
    tie = 0.02
    for u, v in nx.bfs_edges(sub, centre):
        su, sv = labels[u], labels[v]
        if su == sv:
            continue
        # chain nodes: proximal side (from u towards the centre), distal (from v away)
        prox = _chain_from(sub, labels, u, v, p.window_hops)
        dist = _chain_from(sub, labels, v, u, p.window_hops)
        par = set(np.nonzero(labels == su)[0].tolist())
        chi = set(np.nonzero(labels == sv)[0].tolist())
        options = []
        for k in range(-len(prox), len(dist) + 1):
            if k < 0:
                move = set(prox[:-k])
                pp, cc = par - move, chi | move
            else:
                move = set(dist[:k])
                pp, cc = par | move, chi - move
            if len(pp) < p.min_segment_nodes or len(cc) < p.min_segment_nodes:
                continue
            pp, cc = np.fromiter(pp, int), np.fromiter(cc, int)
            options.append((_sse(rest, x, pp) + _sse(rest, x, cc), k, pp, cc))
        if not options:
            continue
        best = min(o[0] for o in options)
        ok = [o for o in options if o[0] <= best * (1 + tie)]
        _, k, pp, cc = max(ok, key=lambda o: o[1])
        labels[pp] = su
        labels[cc] = sv
    _, labels = np.unique(labels, return_inverse=True)
    return labels


def _chain_from(sub, labels, start, prev, hops):
    """Up to ``hops`` chain nodes (degree 2) of ``start``'s segment, walking from ``start``
    away from its neighbour ``prev``."""
    chain, a, label = [], start, labels[start]
    while len(chain) < hops and labels[a] == label:
        nxt = [w for w in sub.neighbors(a) if w != prev]
        if sub.degree(a) != 2 or not nxt:
            break
        chain.append(a)
        prev, a = a, nxt[0]
    return chain


def _path_through(sub, labels, u, v, hops):
    """Tree path through the boundary edge (u, v): up to ``hops`` nodes into either segment."""
    cut = sub.copy()
    cut.remove_edge(u, v)

    def far(start, label):
        reach = nx.single_source_shortest_path(cut, start, cutoff=hops)
        reach = {w: pth for w, pth in reach.items() if all(labels[q] == label for q in pth)}
        return max(reach.values(), key=len)
    return far(u, labels[u])[::-1] + far(v, labels[v])

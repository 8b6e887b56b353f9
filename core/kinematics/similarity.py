"""Similarity of multiresolution Reeb graphs and the choice of the initial model (paper sec. 2.3).

The initial model of a coherent interval is the frame whose pERG has the highest sum of
similarities to all the interval's pERGs. The similarity follows the multiresolution Reeb graph
(MRG) matching of Hilaga et al. (2001) with node attributes in the manner of the augmented MRG of
Tung and Schmitt (2005):

* **Multiresolution description** (:func:`describe`): the normalised function ``mu`` (Eq. 1,
  the pERG nodes' ``mu`` range) is cut into ``2^r`` intervals at resolution ``r``; the nodes of
  one interval that are connected in the pERG form one MRG node. A node of resolution ``r + 1``
  lies inside exactly one node of resolution ``r`` (its parent), which gives the hierarchy.
  Every MRG node carries three attributes, each normalised to sum to one per resolution: its
  share of the surface area, its share of the ``mu`` range (Hilaga's ``len``), and its
  thickness (area-weighted mean radius, Tung and Schmitt's volume-like attribute).
* **Matching** (:func:`similarity`): coarse to fine; at each resolution, nodes may only be
  matched when they lie in the same ``mu`` interval and their parents are matched to each other
  (topology consistency); pairs are taken greedily by ``sim(m, n) = sum_k w_k min(a_k(m),
  a_k(n))``. The similarity is the mean over resolutions of the matched ``sim`` sums, in [0, 1]
  (1 for identical descriptions).

The MRG here is built from the pERG's own nodes (pos, area, mu, radius, edges) so that it only
depends on the per-frame structure's graph; any object with a ``perg`` attribute (the shape
stage's ``FrameStructure``) is accepted as well as a bare networkx graph.

References
----------
Mukasa et al., "Finding Kinematic Structure in Time Series Volume Data", sec. 2.3.
M. Hilaga, Y. Shinagawa, T. Kohmura, T. L. Kunii, "Topology Matching for Fully Automatic
Similarity Estimation of 3D Shapes", SIGGRAPH 2001.
T. Tung, F. Schmitt, "The augmented multiresolution Reeb graph approach for content-based
retrieval of 3D shapes", IJSM 11(1), 2005.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import InputError

__all__ = ["MRGLevel", "MRGDescriptor", "describe", "similarity", "similarity_matrix",
           "initial_model_frame"]

#: default attribute weights (area, mu length, thickness)
WEIGHTS = (0.4, 0.3, 0.3)


@dataclass(frozen=True)
class MRGLevel:
    """One resolution of a multiresolution Reeb graph.

    Attributes
    ----------
    bin : (k,) int array
        ``mu`` interval of each MRG node (0 .. 2^r - 1).
    parent : (k,) int array
        Index of the containing node at the previous resolution (-1 at resolution 0).
    attrs : (k, 3) array
        Area share, ``mu``-length share and thickness share, each summing to one.
    """

    bin: np.ndarray
    parent: np.ndarray
    attrs: np.ndarray


@dataclass(frozen=True)
class MRGDescriptor:
    """Multiresolution Reeb graph of one frame: ``levels[r]`` is resolution ``r``."""

    levels: tuple


def _graph_of(obj) -> nx.Graph:
    if isinstance(obj, nx.Graph):
        return obj
    g = getattr(obj, "perg", None)
    if isinstance(g, nx.Graph):
        return g
    raise InputError(f"similarity: expected a pERG graph or a frame structure, got {type(obj).__name__}")


def describe(graph, levels: int = 5) -> MRGDescriptor:
    """Multiresolution Reeb graph description of a pERG (Hilaga et al. 2001, sec. 4).

    Parameters
    ----------
    graph : networkx.Graph or object with ``perg``
        Nodes with ``mu`` (lo, hi), ``area`` and ``radius`` attributes.
    levels : int
        Number of resolutions (``r = 0 .. levels - 1``, ``2^r`` intervals).

    Returns
    -------
    MRGDescriptor
    """
    g = _graph_of(graph)
    keys = list(g.nodes)
    n = len(keys)
    if n == 0:
        raise InputError("similarity: the pERG has no nodes")
    index = {k: i for i, k in enumerate(keys)}
    try:
        mu = np.array([np.ravel(g.nodes[k]["mu"]).astype(float) for k in keys])
        area = np.array([float(g.nodes[k].get("area", 1.0)) for k in keys])
        radius = np.array([float(g.nodes[k].get("radius", 1.0)) for k in keys])
    except KeyError as exc:
        raise InputError(f"similarity: pERG node attribute {exc} missing") from None
    if mu.ndim == 1 or mu.shape[1] == 1:
        mu = np.stack([mu.ravel(), mu.ravel()], axis=1)
    lo, hi = mu.min(), mu.max()
    span = hi - lo if hi > lo else 1.0
    mu = (mu - lo) / span
    mid = mu.mean(axis=1)
    e = np.array([(index[u], index[v]) for u, v in g.edges], dtype=int).reshape(-1, 2)
    area = np.maximum(area, 0)
    if area.sum() <= 0:
        area = np.ones(n)
    area = area / area.sum()
    out = []
    prev_label = np.zeros(n, int)
    for r in range(levels):
        nb = 2 ** r
        b = np.minimum((mid * nb).astype(int), nb - 1)
        keep = b[e[:, 0]] == b[e[:, 1]] if len(e) else np.zeros(0, bool)
        adj = sp.coo_matrix((np.ones(int(keep.sum())), (e[keep, 0], e[keep, 1])), shape=(n, n))
        k, lab = connected_components(adj, directed=False)
        comp_bin = np.zeros(k, int)
        comp_bin[lab] = b
        parent = np.full(k, -1)
        if r > 0:
            parent[lab] = prev_label
        a = np.bincount(lab, weights=area, minlength=k)
        lo_c = np.full(k, np.inf)
        hi_c = np.full(k, -np.inf)
        np.minimum.at(lo_c, lab, mu[:, 0])
        np.maximum.at(hi_c, lab, mu[:, 1])
        blo, bhi = comp_bin / nb, (comp_bin + 1) / nb
        length = np.clip(np.minimum(hi_c, bhi) - np.maximum(lo_c, blo), 0, None) + 1e-6
        thick = np.bincount(lab, weights=area * radius, minlength=k)
        attrs = np.stack([a, length, thick], axis=1)
        attrs = attrs / np.maximum(attrs.sum(axis=0, keepdims=True), 1e-300)
        out.append(MRGLevel(bin=comp_bin, parent=parent, attrs=attrs))
        prev_label = lab
    return MRGDescriptor(levels=tuple(out))


def _as_descriptor(obj, levels):
    return obj if isinstance(obj, MRGDescriptor) else describe(obj, levels)


def similarity(a, b, levels: int = 5, weights: Sequence[float] = WEIGHTS) -> float:
    """Similarity of two multiresolution Reeb graphs, coarse-to-fine topology-consistent matching.

    Parameters
    ----------
    a, b : MRGDescriptor, networkx.Graph or object with ``perg``
        The two frames.
    levels : int
        Resolutions used when a description has to be built.
    weights : 3 floats
        Weights of area, ``mu`` length and thickness in a node pair's similarity (sum 1).

    Returns
    -------
    float in [0, 1]
        1 for identical descriptions.

    References
    ----------
    Hilaga et al. 2001, sec. 4.3-4.4; Tung and Schmitt 2005.
    """
    da, db = _as_descriptor(a, levels), _as_descriptor(b, levels)
    w = np.asarray(weights, float)
    w = w / w.sum()
    nlev = min(len(da.levels), len(db.levels))
    if nlev == 0:
        return 0.0
    total = 0.0
    match_prev = None
    for r in range(nlev):
        la, lb = da.levels[r], db.levels[r]
        sim = np.minimum(la.attrs[:, None, :], lb.attrs[None, :, :]) @ w
        ok = la.bin[:, None] == lb.bin[None, :]
        if match_prev is not None:
            mp = match_prev[la.parent]                       # parent's partner in b (-1 if none)
            ok &= (mp[:, None] == lb.parent[None, :]) & (mp[:, None] >= 0)
        sim = np.where(ok, sim, -1.0)
        match = np.full(len(la.bin), -1)
        flat = np.argsort(-sim, axis=None)
        used_b = np.zeros(len(lb.bin), bool)
        level_sum = 0.0
        ncols = sim.shape[1]
        for f in flat:
            i, j = divmod(int(f), ncols)
            s = sim[i, j]
            if s < 0:
                break
            if match[i] >= 0 or used_b[j]:
                continue
            match[i] = j
            used_b[j] = True
            level_sum += s
        total += level_sum
        match_prev = match
    return float(np.clip(total / nlev, 0.0, 1.0))


def similarity_matrix(structures: Sequence, levels: int = 5, weights: Sequence[float] = WEIGHTS,
                      max_pairs: int | None = None, seed: int = 0) -> np.ndarray:
    """Pairwise similarities of an interval's frames (descriptions built once per frame).

    Parameters
    ----------
    structures : sequence
        pERG graphs, frame structures or MRG descriptors.
    levels, weights
        See :func:`similarity`.
    max_pairs : int, optional
        When the interval has more pairs than this, each frame is compared with its temporal
        neighbours and a random subset of the others (``seed``); pairs not compared are NaN.
    seed : int

    Returns
    -------
    (F, F) symmetric array, ones on the diagonal.
    """
    desc = [_as_descriptor(s, levels) for s in structures]
    f = len(desc)
    s = np.full((f, f), np.nan)
    np.fill_diagonal(s, 1.0)
    iu, ju = np.triu_indices(f, k=1)
    if max_pairs is not None and len(iu) > max_pairs:
        rng = np.random.default_rng(seed)
        near = (ju - iu) <= 2
        far = np.nonzero(~near)[0]
        keep = np.r_[np.nonzero(near)[0], rng.choice(far, size=max(0, min(len(far), max_pairs - int(near.sum()))),
                                                     replace=False)]
        iu, ju = iu[keep], ju[keep]
    for i, j in zip(iu, ju):
        s[i, j] = s[j, i] = similarity(desc[i], desc[j], levels, weights)
    return s


def initial_model_frame(structures_of_interval: Sequence, similarity: np.ndarray | None = None,
                        **kwargs) -> int:
    """Index of the initial model: the frame with the highest sum of similarities to the others.

    Parameters
    ----------
    structures_of_interval : sequence
        The coherent interval's pERGs / frame structures / descriptors.
    similarity : (F, F) array, optional
        Precomputed :func:`similarity_matrix` (NaN entries are skipped: the mean over the
        compared pairs is used).
    **kwargs
        Passed to :func:`similarity_matrix`.

    Returns
    -------
    int
        Index into ``structures_of_interval``.
    """
    s = similarity_matrix(structures_of_interval, **kwargs) if similarity is None else \
        np.asarray(similarity, float)
    f = len(s)
    if f == 0:
        raise InputError("initial model: the interval has no frames")
    off = s.copy()
    np.fill_diagonal(off, np.nan)
    with np.errstate(invalid="ignore"):
        score = np.nanmean(off, axis=1) if f > 1 else np.zeros(1)
    score = np.nan_to_num(score, nan=-np.inf)
    return int(np.argmax(score))

"""Integral geodesic function mu (paper section 2.1, Eq. 1), computed as Hilaga et al. do.

Eq. 1 sums the geodesic distance g(v, p) from a vertex v to every point p of the surface S.
Weighting every p by its share of the surface area makes mu independent of tessellation:

    mu(v) = sum_p a_p g(v, p) / sum_p a_p.

Hilaga et al. (SIGGRAPH 2001) approximate the sum with a few well-spread *base vertices* b:
each vertex's area goes to its geodesically nearest base vertex (a Voronoi cell of area A_b) and

    mu(v) ~= sum_b A_b g(v, b) / sum_b A_b,

so only len(bases) single-source shortest-path runs are needed instead of one per vertex.
The base vertices are chosen by geodesic farthest-point sampling, whose shortest-path runs are
exactly the ones the sum needs. Distances are shortest paths on the mesh edge graph
(``scipy.sparse.csgraph.dijkstra``). The result is normalised to [0, 1] (min -> 0, max -> 1).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = ["base_count", "edge_graph", "vertex_areas", "farthest_point_bases", "integral_geodesic",
           "integral_geodesic_reference", "normalise"]


def edge_graph(mesh: trimesh.Trimesh) -> csr_matrix:
    """Symmetric sparse matrix of edge lengths of the mesh (the graph of the shortest paths)."""
    edges = mesh.edges_unique
    length = np.asarray(mesh.edges_unique_length, dtype=float)
    # Coincident vertices would give zero-weight edges, which csgraph treats as absent.
    length = np.maximum(length, 1e-12)
    n = len(mesh.vertices)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return csr_matrix((np.concatenate([length, length]), (rows, cols)), shape=(n, n))


def vertex_areas(mesh: trimesh.Trimesh) -> np.ndarray:
    """Area of each vertex: one third of the area of every face around it (sums to the mesh area)."""
    area = np.repeat(np.asarray(mesh.area_faces, dtype=float) / 3.0, 3)
    return np.bincount(np.asarray(mesh.faces).ravel(), weights=area, minlength=len(mesh.vertices))


def farthest_point_bases(graph: csr_matrix, start: int, count: int):
    """Geodesic farthest-point sampling of ``count`` base vertices.

    Parameters
    ----------
    graph : csr_matrix
        Edge-length graph (see :func:`edge_graph`).
    start : int
        First base vertex.
    count : int
        Number of base vertices (at most the number of vertices).

    Returns
    -------
    bases : (B,) int array
    dist : (B, N) float array
        Geodesic distance from each base vertex to every vertex.
    """
    n = graph.shape[0]
    count = int(min(count, n))
    bases = np.empty(count, dtype=np.int64)
    dist = np.empty((count, n), dtype=float)
    nearest = np.full(n, np.inf)
    b = int(start)
    for i in range(count):
        bases[i] = b
        d = dijkstra(graph, directed=True, indices=b)
        dist[i] = d
        np.minimum(nearest, d, out=nearest)
        # Unreachable vertices (other components) are never chosen: treat inf as -1.
        finite = np.where(np.isfinite(nearest), nearest, -1.0)
        b = int(np.argmax(finite))
    return bases, dist


def normalise(mu: np.ndarray) -> np.ndarray:
    """Scale to [0, 1]: (mu - min) / (max - min); a constant function becomes 0."""
    mu = np.asarray(mu, dtype=float)
    lo, hi = float(mu.min()), float(mu.max())
    if hi - lo <= 0:
        return np.zeros_like(mu)
    return (mu - lo) / (hi - lo)


def _start_vertex(mesh: trimesh.Trimesh, areas: np.ndarray) -> int:
    """Deterministic first base: the vertex farthest from the area-weighted centroid."""
    verts = np.asarray(mesh.vertices, dtype=float)
    centre = (verts * areas[:, None]).sum(0) / max(areas.sum(), 1e-300)
    return int(np.argmax(((verts - centre) ** 2).sum(1)))


def base_count(n_vertices: int, n_base: int | None = None) -> int:
    """Number of base vertices: ``n_base`` if given, else 300000 // N clipped to [32, 128].

    The cost is n_base shortest-path runs over N vertices; small meshes get more bases (the
    approximation error shrinks with the Voronoi cell size) for the same time as large ones."""
    if n_base is not None:
        return int(n_base)
    return int(np.clip(300_000 // max(int(n_vertices), 1), 32, 128))


def integral_geodesic(mesh: trimesh.Trimesh, n_base: int | None = None, normalised: bool = True,
                      return_bases: bool = False):
    """Area-weighted integral geodesic function (Eq. 1) from base vertices, Hilaga et al.'s way.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        One connected surface.
    n_base : int, optional
        Number of base vertices (geodesic farthest-point sampling from a deterministic start);
        default :func:`base_count` of the vertex count (32 from about 9.4k vertices up).
    normalised : bool
        Return mu scaled to [0, 1] (the Reeb graph's function); otherwise the area-weighted mean
        geodesic distance in mesh units.
    return_bases : bool
        Also return the base vertex indices.

    Returns
    -------
    mu : (N,) float array
    bases : (B,) int array, only with ``return_bases``
    """
    areas = vertex_areas(mesh)
    graph = edge_graph(mesh)
    bases, dist = farthest_point_bases(graph, _start_vertex(mesh, areas),
                                       base_count(len(mesh.vertices), n_base))
    # Voronoi cells of the base vertices: each vertex's area goes to its nearest base vertex.
    cell = np.argmin(dist, axis=0)
    cell_area = np.bincount(cell, weights=areas, minlength=len(bases))
    dist = np.where(np.isfinite(dist), dist, 0.0)
    mu = cell_area @ dist / max(cell_area.sum(), 1e-300)
    if normalised:
        mu = normalise(mu)
    return (mu, bases) if return_bases else mu


def integral_geodesic_reference(mesh: trimesh.Trimesh, vertices=None, normalised: bool = True,
                                chunk: int = 256) -> np.ndarray:
    """The exact area-weighted sum of Eq. 1 with every vertex as a source (slow reference).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    vertices : int array or None
        Evaluate only at these vertices (a sampled reference); all vertices when None.
    normalised : bool
        Normalise to [0, 1] over the evaluated vertices.
    chunk : int
        Sources per shortest-path call (bounds memory to chunk * N floats).
    """
    areas = vertex_areas(mesh)
    graph = edge_graph(mesh)
    idx = np.arange(len(mesh.vertices)) if vertices is None else np.asarray(vertices, dtype=int)
    mu = np.empty(len(idx))
    for s in range(0, len(idx), chunk):
        d = dijkstra(graph, directed=True, indices=idx[s:s + chunk])
        d = np.where(np.isfinite(d), d, 0.0)
        mu[s:s + chunk] = d @ areas / areas.sum()
    return normalise(mu) if normalised else mu

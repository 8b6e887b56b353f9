"""Surface meshes from volumes (paper step 2: marching cubes of the visual hull).

``mesh_from_field`` runs scikit-image's marching cubes (Lorensen & Cline; the paper cites
Kenmochi et al.'s connectivity-preserving variant [13]) on a sampled scalar field or an
occupancy grid and keeps the largest connected component, so the result is one closed surface.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage import measure

from ..errors import InputError


def mesh_from_field(field: np.ndarray, origin, pitch: float, level: float = 0.0,
                    inside_is_low: bool = True, source: str = "volume") -> trimesh.Trimesh:
    """Marching cubes of a scalar field sampled on a regular grid, largest component kept.

    Parameters
    ----------
    field : (nx, ny, nz) array
        Samples at ``origin + pitch * (i, j, k)``. For a signed distance ``inside_is_low``
        (negative inside); for an occupancy grid pass ``level=0.5, inside_is_low=False``.
    origin : 3-vector
        World position of sample ``(0, 0, 0)``.
    pitch : float
        Grid spacing in world units.
    level : float
        Iso-value of the surface.
    source : str
        Named in the error message when the field holds no surface.

    Returns
    -------
    trimesh.Trimesh
        Watertight surface with outward normals, in world coordinates.
    """
    field = np.asarray(field, dtype=np.float32)
    if inside_is_low:
        field = -field
        level = -level
    # A one-sample margin closes surfaces that touch the grid's border.
    padded = np.pad(field, 1, mode="constant", constant_values=min(field.min(), level) - 1.0)
    if not (padded.max() > level):
        raise InputError(f"{source}: the volume is empty (nothing inside)")
    verts, faces, _, _ = measure.marching_cubes(padded, level=level, spacing=(pitch,) * 3,
                                                allow_degenerate=False)
    verts = verts + np.asarray(origin, dtype=float) - pitch
    # scikit-image orients faces by the gradient; with "inside high" they face inward.
    mesh = trimesh.Trimesh(vertices=verts, faces=faces[:, ::-1], process=True)
    return largest_component(mesh)


def largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected component with the most faces (the body, not floating specks)."""
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    return max(parts, key=lambda m: len(m.faces))


def face_components(mesh: trimesh.Trimesh) -> int:
    """Number of edge-connected face components (the parts ``mesh.split`` would make), counted
    without building them: splitting builds a submesh per part, most of a clean frame's cost."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(mesh.faces)
    adj = np.asarray(mesh.face_adjacency)
    g = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(n, n))
    return int(connected_components(g, directed=False)[0])


#: A separate piece counts (is named in messages) when its area is at least this share of the
#: largest piece's; smaller ones are specks of a scan or of carving.
PIECE_SHARE = 0.05


def count_pieces(areas) -> int:
    """Pieces whose area (or face count) is at least PIECE_SHARE of the largest's."""
    areas = np.asarray(areas, dtype=float)
    return int((areas >= PIECE_SHARE * areas.max()).sum()) if len(areas) else 0


def _basic_cleanup(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate and duplicate faces and unused vertices."""
    mesh = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, dtype=float),
                           faces=np.asarray(mesh.faces), process=True)
    if len(mesh.faces):
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.update_faces(mesh.unique_faces())
        mesh.remove_unreferenced_vertices()
    return mesh


def _closed_as_given(mesh: trimesh.Trimesh) -> tuple | None:
    """``(mesh, volume)``: the mesh oriented outward and its volume when it already is one
    clean closed surface, else None.

    What :func:`clean_mesh` would return for such a mesh before its vertex budget (the same
    vertices and faces in the same order; faces reversed when the volume is negative), with one
    sort of the directed edges instead of trimesh's cleanup, component split, watertight test
    and mass properties (each of which sorts or hashes the edges again: most of a frame's
    load). "Clean" is exactly what ``_basic_cleanup`` leaves unchanged: every vertex used, no
    two vertices equal at trimesh's merge precision, no face degenerate by trimesh's test or
    repeated; "closed": every edge in exactly two faces in opposite directions (trimesh's
    watertight and winding-consistent), the faces one edge-connected piece. Anything else
    returns None and takes the general path.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n, nf = len(verts), len(faces)
    if nf < 4 or faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= n:
        return None
    if np.bincount(faces.ravel(), minlength=n).min() == 0:
        return None
    digits = trimesh.util.decimal_to_digits(trimesh.tol.merge)
    grid = (verts * 10 ** digits).round().astype(np.int64)
    if len(np.unique(trimesh.grouping.hashable_rows(grid))) != n:
        return None
    if len(np.unique(trimesh.grouping.hashable_rows(np.sort(faces, axis=1)))) != nf:
        return None
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.sqrt((cross ** 2).sum(1))
    if not trimesh.triangles.nondegenerate(tri, areas=area, height=trimesh.tol.merge).all():
        return None
    # Directed edges (a, b), (b, c), (c, a) as one key per undirected edge and a direction bit.
    u = faces.ravel()
    v = faces[:, [1, 2, 0]].ravel()
    key = (np.minimum(u, v) * n + np.maximum(u, v)) * 2 + (u > v)
    order = np.argsort(key, kind="stable")
    k = key[order]
    first, second = k[0::2], k[1::2]
    if (len(k) % 2 or np.any(first >> 1 != second >> 1) or np.any(first & 1) or
            not np.all(second & 1) or np.any(np.diff(first >> 1) == 0)):
        return None
    pair = order.reshape(-1, 2) // 3
    graph = coo_matrix((np.ones(len(pair)), (pair[:, 0], pair[:, 1])), shape=(nf, nf))
    if connected_components(graph, directed=False)[0] != 1:
        return None
    # Signed volume (divergence theorem); a volume near zero is left to the general path,
    # which rejects it or repairs it with trimesh's own mass properties.
    volume = float(np.einsum("ij,ij->", tri[:, 0], cross)) / 6.0
    extent = float(np.ptp(verts, axis=0).max())
    if not abs(volume) > 1e-9 * extent ** 3:
        return None
    if volume < 0:
        faces = np.ascontiguousarray(faces[:, ::-1])
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False), abs(volume)


def _is_closed(mesh: trimesh.Trimesh) -> bool:
    return bool(len(mesh.faces) >= 4 and mesh.is_watertight and mesh.is_winding_consistent)


def _orient_outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def fill_small_holes(mesh: trimesh.Trimesh, max_edges: int = 64) -> trimesh.Trimesh:
    """Close every hole with at most ``max_edges`` boundary edges by a fan around its centroid.

    Each boundary edge (u, v), oriented as in its face, gets the face (v, u, centre), so the
    patch's winding agrees with the surface around it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    idx = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    if len(idx) == 0:
        return mesh
    edges = np.asarray(mesh.edges)[idx]
    n = len(mesh.vertices)
    g = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    loop = comp[edges[:, 0]]
    loops, inverse, size = np.unique(loop, return_inverse=True, return_counts=True)
    small = size[inverse] <= max_edges
    if not small.any():
        return mesh
    verts = np.asarray(mesh.vertices, dtype=float)
    sel_loops = np.flatnonzero(size <= max_edges)
    centre_index = np.full(len(loops), -1)
    centre_index[sel_loops] = n + np.arange(len(sel_loops))
    centres = np.zeros((len(sel_loops), 3))
    cnt = np.zeros(len(sel_loops))
    pos = np.searchsorted(sel_loops, inverse[small])
    np.add.at(centres, pos, verts[edges[small, 0]])
    np.add.at(cnt, pos, 1)
    centres /= cnt[:, None]
    e = edges[small]
    new_faces = np.stack([e[:, 1], e[:, 0], centre_index[inverse[small]]], 1)
    return trimesh.Trimesh(vertices=np.vstack([verts, centres]),
                           faces=np.vstack([np.asarray(mesh.faces), new_faces]), process=True)


def voxel_remesh(mesh: trimesh.Trimesh, pitch: float | None = None, closing: int = 1,
                 source: str = "mesh") -> trimesh.Trimesh:
    """Closed surface of a possibly open or broken mesh: voxelise its surface, close small gaps
    (``closing`` binary closings), fill the interior, marching cubes, largest component.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    pitch : float, optional
        Voxel size (default 1/120 of the largest extent).
    closing : int
        Iterations of binary closing before the fill (bridges holes up to about 2*closing voxels).
    """
    from scipy import ndimage

    extent = float(np.max(mesh.extents)) if len(mesh.vertices) else 0.0
    if extent <= 0:
        raise InputError(f"{source}: the mesh is degenerate (no extent)")
    pitch = pitch or extent / 120.0
    # Surface samples denser than the voxels mark the shell.
    count = int(min(2_000_000, max(10_000, 8 * mesh.area / pitch ** 2)))
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    points = np.vstack([points, mesh.vertices])
    pad = closing + 2
    lo = points.min(0) - pad * pitch
    idx = np.floor((points - lo) / pitch).astype(int)
    shape = idx.max(0) + pad + 1
    shell = np.zeros(shape, dtype=bool)
    shell[tuple(idx.T)] = True
    if closing:
        shell = ndimage.binary_closing(shell, structure=np.ones((3, 3, 3)), iterations=closing)
    solid = ndimage.binary_fill_holes(shell)
    if solid.sum() <= shell.sum():
        # Nothing enclosed: the mesh is a sheet or its holes are too large.
        raise InputError(f"{source}: the mesh does not enclose a volume (holes too large to close)")
    # A slightly smoothed indicator gives a manifold marching-cubes surface.
    field = ndimage.gaussian_filter(solid.astype(np.float32), sigma=0.7)
    out = mesh_from_field(field, lo + 0.5 * pitch, pitch, level=0.5, inside_is_low=False,
                          source=source)
    if not _is_closed(out):
        raise InputError(f"{source}: the mesh could not be repaired into a closed surface")
    return out


def decimate(mesh: trimesh.Trimesh, vertex_budget: int) -> trimesh.Trimesh:
    """Quadric decimation (trimesh / fast-simplification) to at most ``vertex_budget`` vertices."""
    if vertex_budget is None or len(mesh.vertices) <= vertex_budget:
        return mesh
    out = mesh
    for _ in range(4):
        # A closed surface has about twice as many faces as vertices.
        target = int(2 * vertex_budget * (0.97 if out is mesh else 0.9))
        out = out.simplify_quadric_decimation(face_count=max(target, 8))
        out = _basic_cleanup(out)
        if len(out.vertices) <= vertex_budget:
            break
    return out


def _repaired(mesh: trimesh.Trimesh, repair: bool, vertex_budget: int | None, source: str,
              max_hole: int) -> trimesh.Trimesh:
    """:func:`clean_mesh`'s general path before the vertex budget: cleaned, largest piece
    kept (``metadata["pieces"]`` counts them), closed and oriented outward."""
    out = _basic_cleanup(mesh)
    if len(out.faces) == 0:
        raise InputError(f"{source}: the mesh has only degenerate faces")
    parts = out.split(only_watertight=False) if face_components(out) > 1 else [out]
    pieces = 1
    if len(parts) > 1:
        if not repair:
            raise InputError(f"{source}: the mesh has {len(parts)} separate parts")
        pieces = count_pieces([m.area for m in parts])
        out = max(parts, key=lambda m: m.area)
    if not _is_closed(out):
        if not repair:
            raise InputError(f"{source}: the mesh is not closed (open or non-manifold edges)")
        fixed = out.copy()
        trimesh.repair.fix_winding(fixed)
        fixed = _basic_cleanup(fill_small_holes(fixed, max_hole))
        if not _is_closed(fixed):
            extent = float(np.max(out.extents))
            budget = vertex_budget or 20000
            pitch = max(extent / 200.0, float(np.sqrt(out.area / budget)))
            fixed = voxel_remesh(out, pitch=pitch, closing=2, source=source)
        out = fixed
    with np.errstate(invalid="ignore", divide="ignore"):  # a flat surface has no volume
        out = _orient_outward(out)
    out.metadata["pieces"] = pieces
    return out


def clean_mesh(mesh: trimesh.Trimesh, repair: bool = True, vertex_budget: int | None = 20000,
               source: str = "mesh", max_hole: int = 64) -> trimesh.Trimesh:
    """A frame's mesh as one closed, outward-oriented surface within the vertex budget.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    repair : bool
        Repair open, multi-component or degenerate meshes (largest component; holes of up to
        ``max_hole`` boundary edges closed; a voxel remesh when that fails). When False such
        meshes are rejected.
    vertex_budget : int or None
        Decimate (quadric) to at most this many vertices.
    source : str
        File named in error messages.

    Raises
    ------
    InputError
        Empty meshes, and meshes that cannot be (or, with ``repair=False``, are not) closed.
    """
    if mesh is None or len(getattr(mesh, "faces", [])) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{source}: the mesh is empty (no faces)")
    if not np.all(np.isfinite(np.asarray(mesh.vertices))):
        raise InputError(f"{source}: the mesh has non-finite vertex coordinates")
    pieces, volume = 1, None
    given = _closed_as_given(mesh)
    if given is not None:
        out, volume = given
    else:
        out = _repaired(mesh, repair, vertex_budget, source, max_hole)
        pieces = out.metadata.pop("pieces")
    if vertex_budget is not None and len(out.vertices) > vertex_budget:
        dec = decimate(out, vertex_budget)
        if not _is_closed(dec) or len(dec.split(only_watertight=False)) > 1:
            dec = largest_component(dec)
            if not _is_closed(dec):
                extent = float(np.max(out.extents))
                # Voxel size giving roughly the budget (surface vertices ~ area / pitch^2).
                pitch = max(np.sqrt(out.area / (0.8 * vertex_budget)), extent / 400)
                dec = decimate(voxel_remesh(out, pitch=pitch, source=source), vertex_budget)
        out = _orient_outward(dec)
        volume = None
    if volume is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            volume = abs(out.volume)
    if not volume > 0:
        raise InputError(f"{source}: the mesh encloses no volume")
    out.metadata["pieces"] = pieces  # the largest was kept; named when no structure is found
    return out

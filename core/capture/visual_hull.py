"""Visual hull by voxel carving (paper step 1: "acquire time series visual hull [2] from
multi-viewpoint video"; Laurentini, "How far 3D shapes can be understood from 2D silhouettes").

The visual hull is the largest shape whose silhouettes agree with the input: the intersection
of the silhouette cones of all calibrated cameras. On a voxel grid, a voxel is kept when its
centre projects (``core.capture.cameras``, OpenCV convention) into a foreground pixel of every view;
a centre projecting outside an image counts as background.

Carving is coarse to fine (an octree without the tree): cells of ``2^L`` voxels are first
classified conservatively by the pixel rectangle bounding the projection of the box of their
voxel centres, using a summed-area table of each silhouette -- *empty* if the rectangle holds no
foreground pixel in some view, *full* if it is all foreground in every view, otherwise
*boundary*. Only boundary cells are split into 8 children and re-classified; at the finest
level voxel centres are tested exactly. The result equals carving every voxel of the fine
grid, while the work grows with the hull's surface area rather than the grid's volume, so an
effective 256^3 grid costs little more than 64^3. Step 2 (marching cubes) then gives the
surface (:func:`hull_mesh`, ``core.capture.surface.mesh_from_field``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)


@dataclass
class VoxelHull:
    """Occupancy of a carved hull: voxel ``(i, j, k)`` has its centre at
    ``origin + pitch * (i, j, k)`` and is inside when ``grid[i, j, k]``.

    The grid is cropped to the occupied voxels; ``volume`` is the carved region (2, 3).
    """

    origin: np.ndarray
    pitch: float
    grid: np.ndarray
    volume: np.ndarray | None = None

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min/max of the occupied voxels' cubes."""
        idx = np.argwhere(self.grid)
        if len(idx) == 0:
            return np.stack([self.origin, self.origin])
        return np.stack([self.origin + self.pitch * (idx.min(0) - 0.5),
                         self.origin + self.pitch * (idx.max(0) + 0.5)])

    @property
    def count(self) -> int:
        """Number of occupied voxels."""
        return int(self.grid.sum())

    def contains(self, points) -> np.ndarray:
        """Whether each point (N, 3) lies in an occupied voxel's cube."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = np.floor((p - self.origin) / self.pitch + 0.5).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < self.grid.shape), axis=1)
        out = np.zeros(len(p), dtype=bool)
        out[ok] = self.grid[tuple(idx[ok].T)]
        return out


def _projection(camera):
    return camera.K @ np.hstack([camera.R, camera.t[:, None]])


def _summed_area(mask):
    sat = np.zeros((mask.shape[0] + 1, mask.shape[1] + 1), dtype=np.int32)
    np.cumsum(np.cumsum(mask, axis=0, dtype=np.int32), axis=1, out=sat[1:, 1:])
    return sat


def cone_volume(cameras, masks=None, margin: float = 0.0) -> np.ndarray:
    """Bounding box of the intersection of the cameras' view cones (or of the cones of the
    silhouettes' bounding rectangles when ``masks`` are given), by linear programming.

    Returns
    -------
    (2, 3) array
        Min and max corners, grown by ``margin`` (world units).

    Raises
    ------
    InputError
        When the cones do not bound a finite volume (e.g. all cameras look the same way), or
        have no common point.
    """
    from scipy.optimize import linprog

    rows, rhs = [], []
    for k, cam in enumerate(cameras):
        P = _projection(cam)
        if masks is not None:
            m = np.asarray(masks[k], dtype=bool)
            ii, jj = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
            if len(ii) == 0:
                raise InputError(f"camera {cam.name!r}: empty silhouette")
            u0, u1, v0, v1 = jj[0], jj[-1] + 1.0, ii[0], ii[-1] + 1.0
        else:
            u0, u1, v0, v1 = 0.0, float(cam.width), 0.0, float(cam.height)
        # u0 <= p0/p2 <= u1, v0 <= p1/p2 <= v1, p2 > 0, with p = P [X; 1].
        for a, b in ((P[2] * u0 - P[0], None), (P[0] - P[2] * u1, None),
                     (P[2] * v0 - P[1], None), (P[1] - P[2] * v1, None), (-P[2], 1e-6)):
            rows.append(a[:3])
            rhs.append(-a[3] - (b or 0.0))
    A, b = np.array(rows), np.array(rhs)
    box = np.zeros((2, 3))
    for axis in range(3):
        for side, sign in ((0, 1.0), (1, -1.0)):
            c = np.zeros(3)
            c[axis] = sign
            res = linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * 3, method="highs")
            if res.status == 3:
                raise InputError("cameras: their view cones do not bound a finite volume; "
                                 "give \"volume\" in cameras.json")
            if res.status != 0:
                raise InputError("cameras: their view cones (or silhouette cones) have no "
                                 "common point")
            box[side, axis] = res.x[axis]
    return box + np.array([[-margin], [margin]])


def grid_for_volume(volume, resolution: int, pitch: float | None = None):
    """The fine voxel grid of a volume: ``(origin, pitch, dims)`` with ``resolution`` voxels
    along the volume's longest side (or the given ``pitch``) and voxel centres at
    ``origin + pitch * index``."""
    volume = np.asarray(volume, dtype=float).reshape(2, 3)
    extent = volume[1] - volume[0]
    if np.any(extent <= 0):
        raise InputError("volume: max must exceed min on every axis")
    if pitch is None:
        pitch = float(extent.max()) / int(resolution)
    elif not pitch > 0:
        raise InputError(f"pitch: must be positive, got {pitch!r}")
    pitch = float(pitch)
    dims = np.maximum(1, np.ceil(extent / pitch - 1e-9)).astype(np.int64)
    return volume[0] + 0.5 * pitch, pitch, dims


def carve(cameras, masks, volume=None, resolution: int = 128, coarse: int = 16,
          region=None, pitch: float | None = None) -> VoxelHull:
    """Carve the visual hull of silhouettes on a voxel grid, coarse to fine.

    Parameters
    ----------
    cameras : sequence of core.capture.cameras.Camera
    masks : sequence of (height, width) bool arrays
        One silhouette per camera, in camera order.
    volume : (2, 3) array-like, optional
        The capture volume (min, max) that defines the grid; default: the intersection of the
        view cones (:func:`cone_volume`).
    resolution : int
        Voxels along the volume's longest side (the effective fine resolution).
    coarse : int
        Cells along the longest side at the first (coarsest) level; each level halves the cell
        size until it is one voxel.
    pitch : float, optional
        Voxel size in world units, instead of ``resolution`` (which it then overrides).
    region : (2, 3) array-like, optional
        Carve only this part of the grid (e.g. the bounding box of the silhouette cones, which
        every frame's hull lies in); the grid's origin and pitch still come from ``volume``.

    Returns
    -------
    VoxelHull
        Cropped to the occupied voxels; an all-False (1, 1, 1) grid when nothing survives.
    """
    if len(cameras) != len(masks):
        raise ValueError("carve: one mask per camera")
    if volume is None:
        volume = cone_volume(cameras)
    volume = np.asarray(volume, dtype=float).reshape(2, 3)
    origin, pitch, dims = grid_for_volume(volume, resolution, pitch)
    resolution = int(dims.max())
    start_idx = np.zeros(3, dtype=np.int64)
    stop_idx = dims.copy()
    if region is not None:
        region = np.asarray(region, dtype=float).reshape(2, 3)
        start_idx = np.clip(np.floor((region[0] - origin) / pitch), 0, dims).astype(np.int64)
        stop_idx = np.clip(np.ceil((region[1] - origin) / pitch) + 1, 0, dims).astype(np.int64)
    levels = max(0, math.ceil(math.log2(max(1.0, resolution / max(1, coarse)))))
    size = 1 << levels

    views = _Views(cameras, masks)

    # Level-0 cells covering [start_idx, stop_idx).
    c0, c1 = start_idx // size, -(-stop_idx // size)
    if np.any(c1 <= c0):
        cells = np.zeros((0, 3), dtype=np.int64)
    else:
        axes = [np.arange(a, b) for a, b in zip(c0, c1)]
        cells = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    interior = []  # (cell size, cell indices)
    while size > 1 and len(cells):
        lo = np.maximum(cells * size, start_idx)
        hi = np.minimum(cells * size + size, stop_idx) - 1
        keep = np.all(hi >= lo, axis=1)
        cells, lo, hi = cells[keep], lo[keep], hi[keep]
        empty, full = views.classify_boxes(origin + pitch * lo, origin + pitch * hi)
        interior.append((size, cells[full]))
        boundary = cells[~full & ~empty]
        size //= 2
        cells = (boundary[:, None, :] * 2 + _CORNERS.astype(np.int64)[None]).reshape(-1, 3)
        if size == 1:
            cells = cells[np.all((cells >= start_idx) & (cells < stop_idx), axis=1)]
    # Finest level: exact test of voxel centres.
    if len(cells):
        cells = cells[views.centres_inside(origin + pitch * cells)]
    interior.append((1, cells))
    return _assemble(interior, origin, pitch, volume, start_idx, stop_idx)


class _Views:
    """All silhouettes at once: stacked projection matrices, and the masks and their
    summed-area tables flattened into one array each (cameras may differ in size)."""

    def __init__(self, cameras, masks):
        self.P = np.stack([_projection(c) for c in cameras])           # (C, 3, 4)
        self.w = np.array([c.width for c in cameras], dtype=np.int64)
        self.h = np.array([c.height for c in cameras], dtype=np.int64)
        flat_m, flat_s = [], []
        for cam, m in zip(cameras, masks):
            m = np.asarray(m, dtype=bool)
            if m.shape != (cam.height, cam.width):
                raise InputError(f"camera {cam.name!r}: silhouette is {m.shape[1]}x{m.shape[0]}, "
                                 f"the camera's image is {cam.width}x{cam.height}")
            flat_m.append(m.reshape(-1))
            flat_s.append(_summed_area(m).reshape(-1))
        self.mask = np.concatenate(flat_m)
        self.sat = np.concatenate(flat_s)
        self.moff = np.concatenate([[0], np.cumsum(self.w * self.h)[:-1]])[:, None]
        self.soff = np.concatenate([[0], np.cumsum((self.w + 1) * (self.h + 1))[:-1]])[:, None]

    def _project(self, X):
        """Pixel coordinates (C, N) u, v and the in-front flag of points X (N, 3)."""
        C = len(self.P)
        p = (self.P[:, :, :3].reshape(3 * C, 3) @ X.T).reshape(C, 3, -1)
        p += self.P[:, :, 3, None]
        z = p[:, 2]
        front = z > 1e-9
        z[~front] = 1.0
        return p[:, 0] / z, p[:, 1] / z, front

    def classify_boxes(self, lo, hi, chunk=40000):
        """(empty, full) per axis-aligned box [lo, hi] (M, 3): empty when its projection's
        bounding pixel rectangle holds no foreground pixel in some view, full when it is all
        foreground (and inside the image) in every view."""
        empty = np.zeros(len(lo), dtype=bool)
        full = np.zeros(len(lo), dtype=bool)
        for a in range(0, len(lo), chunk):
            e, f = self._classify(lo[a:a + chunk], hi[a:a + chunk])
            empty[a:a + chunk], full[a:a + chunk] = e, f
        return empty, full

    def _classify(self, lo, hi):
        # The box's pixel rectangle, bounded without projecting its 8 corners: with the box
        # centre c (projected to u_c, depth z_c) and half-size h, every point X of the box has
        # u - u_c = ((P0 - u_c P2) . (X - c)) / (P2 . X + P23), whose numerator lies within
        # +-sum_j |P0j - u_c P2j| h_j and whose denominator is at least z_c - sum_j |P2j| h_j.
        c = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo)
        C = len(self.P)
        A = self.P[:, :, :3]                                            # (C, 3, 3)
        p = (A.reshape(3 * C, 3) @ c.T).reshape(C, 3, -1) + self.P[:, :, 3, None]
        zc = p[:, 2]
        zmin = zc - np.abs(A[:, 2]) @ half.T                            # (C, M)
        front = zmin > 1e-9
        zc = np.where(front, zc, 1.0)
        zmin = np.where(front, zmin, 1.0)
        uc, vc = p[:, 0] / zc, p[:, 1] / zc
        du = np.zeros_like(uc)
        dv = np.zeros_like(vc)
        for j in range(3):
            du += np.abs(A[:, 0, j, None] - uc * A[:, 2, j, None]) * half[:, j]
            dv += np.abs(A[:, 1, j, None] - vc * A[:, 2, j, None]) * half[:, j]
        du /= zmin
        dv /= zmin
        w, h = self.w[:, None], self.h[:, None]
        j0, j1 = np.floor(uc - du), np.floor(uc + du)
        i0, i1 = np.floor(vc - dv), np.floor(vc + dv)
        outside = front & ((j1 < 0) | (i1 < 0) | (j0 >= w) | (i0 >= h))
        within = front & (j0 >= 0) & (i0 >= 0) & (j1 < w) & (i1 < h)
        a0 = np.clip(j0, 0, w - 1).astype(np.int64)
        a1 = np.clip(j1, 0, w - 1).astype(np.int64) + 1
        b0 = np.clip(i0, 0, h - 1).astype(np.int64)
        b1 = np.clip(i1, 0, h - 1).astype(np.int64) + 1
        row1, row0 = self.soff + b1 * (w + 1), self.soff + b0 * (w + 1)
        sat = self.sat
        count = sat[row1 + a1] - sat[row0 + a1] - sat[row1 + a0] + sat[row0 + a0]
        full = (within & (count == (a1 - a0) * (b1 - b0))).all(axis=0)
        empty = (outside | (front & (count == 0))).any(axis=0)
        return empty, full

    def centres_inside(self, X, chunk=100000):
        """Whether each point (N, 3) projects into a foreground pixel of every view."""
        out = np.zeros(len(X), dtype=bool)
        for a in range(0, len(X), chunk):
            u, v, ok = self._project(X[a:a + chunk])
            ok &= (u >= 0) & (u < self.w[:, None]) & (v >= 0) & (v < self.h[:, None])
            j = np.where(ok, u, 0).astype(np.int64)
            i = np.where(ok, v, 0).astype(np.int64)
            out[a:a + chunk] = (ok & self.mask[self.moff + i * self.w[:, None] + j]).all(axis=0)
        return out


def _assemble(interior, origin, pitch, volume, start_idx, stop_idx) -> VoxelHull:
    """Fine occupancy grid, cropped to the occupied voxels, from cells of several sizes
    (coarse cells clipped to the carved index range ``[start_idx, stop_idx)``)."""
    parts = [(s, c) for s, c in interior if len(c)]
    if not parts:
        return VoxelHull(origin=np.asarray(origin, float), pitch=pitch,
                         grid=np.zeros((1, 1, 1), dtype=bool), volume=volume)
    lo = np.min([c.min(axis=0) * s for s, c in parts], axis=0)
    hi = np.max([(c.max(axis=0) + 1) * s for s, c in parts], axis=0)  # exclusive
    lo, hi = np.maximum(lo, start_idx), np.minimum(hi, stop_idx)
    shape = tuple(hi - lo)
    grid = np.zeros(shape, dtype=bool)
    for s, c in parts:
        if s == 1:
            grid[tuple((c - lo).T)] = True
            continue
        base = lo // s
        level = np.zeros(tuple(-(-hi // s) - base), dtype=bool)
        level[tuple((c - base).T)] = True
        up = level.repeat(s, 0).repeat(s, 1).repeat(s, 2)
        off = lo - base * s
        grid |= up[off[0]:off[0] + shape[0], off[1]:off[1] + shape[1], off[2]:off[2] + shape[2]]
    # Crop to the occupied voxels (coarse cells' bounding boxes may hold empty margins).
    idx = np.argwhere(grid)
    a, b = idx.min(axis=0), idx.max(axis=0) + 1
    grid = grid[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
    return VoxelHull(origin=np.asarray(origin, float) + pitch * (lo + a), pitch=pitch,
                     grid=np.ascontiguousarray(grid), volume=volume)


#: Marching-cubes level of a 6-connected hull surface (``hull_mesh(connectivity=6)``): any
#: level in (0.5, 1) of a 0/1 grid separates the voxels that share only an edge or a corner
#: (the bilinear saddle of such a face and the trilinear centre of such a cube lie at or below
#: 0.5), so the surface has the topology of the grid's 6-connected voxels; 1e-3 above 0.5
#: moves the surface by a thousandth of a voxel from the 0.5 level.
SIX_CONNECTED_LEVEL = 0.5 + 1e-3


def hull_mesh(hull: VoxelHull, source: str = "visual hull", smooth: float = 0.0,
              connectivity: int | None = None):
    """The hull's surface (paper step 2): marching cubes at level 0.5 of the occupancy grid,
    largest connected component kept.

    Same result as ``core.capture.surface.mesh_from_field(grid, origin, pitch, level=0.5,
    inside_is_low=False)`` (watertight, outward normals, world coordinates), with the component
    search done by ``scipy.sparse.csgraph`` on the vertex graph, which is several times faster
    than ``trimesh.Trimesh.split`` at these sizes.

    ``smooth`` > 0 blurs the occupancy with a Gaussian of that many voxels (standard deviation)
    before marching cubes. On the raw 0/1 grid the saddle of every ambiguous cube face lies
    exactly at the 0.5 level, so diagonal contacts are joined or split arbitrarily and the
    surface gets small spurious handles; 0.4 voxel removes them without changing the volume,
    larger values also smooth the staircase but thin the limbs.

    ``connectivity=6`` instead meshes the raw grid at :data:`SIX_CONNECTED_LEVEL`: the surface
    then bounds the 6-connected voxels and has exactly their topology (the blur decides the
    ties case by case, so its surface may join voxels that share only an edge); use it for a
    grid whose handles :func:`core.capture.hull_topology.cut_handles` has cut. ``smooth`` is
    then ignored.
    """
    import trimesh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from skimage import measure

    if connectivity not in (None, 6):
        raise ValueError(f"hull_mesh: connectivity must be None or 6, got {connectivity!r}")
    if connectivity == 6:
        smooth = 0.0
    level = SIX_CONNECTED_LEVEL if connectivity == 6 else 0.5
    pad = 1 + int(math.ceil(3 * smooth)) if smooth > 0 else 1
    grid = np.pad(np.asarray(hull.grid, dtype=np.float32), pad)
    if smooth > 0:
        from scipy.ndimage import gaussian_filter
        grid = gaussian_filter(grid, sigma=float(smooth), mode="constant", truncate=3.0)
    if not (grid > 0.5).any():
        raise InputError(f"{source}: the visual hull is empty (the silhouettes share no "
                         "volume; check the cameras)")
    verts, faces, _, _ = measure.marching_cubes(grid, level=level, spacing=(hull.pitch,) * 3,
                                                allow_degenerate=False)
    verts = verts + (np.asarray(hull.origin, dtype=float) - pad * hull.pitch)
    faces = faces[:, ::-1].astype(np.int64)  # scikit-image faces point inward for "inside high"
    n = len(verts)
    e = np.concatenate([faces[:, :2], faces[:, 1:]])
    ncomp, label = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])),
                                                   shape=(n, n)), directed=False)
    pieces = 1
    if ncomp > 1:
        from .surface import count_pieces
        sizes = np.bincount(label[faces[:, 0]], minlength=ncomp)
        pieces = count_pieces(sizes[sizes > 0])
        big = np.argmax(sizes)
        faces = faces[label[faces[:, 0]] == big]
        used = np.unique(faces)
        remap = np.full(n, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        verts, faces = verts[used], remap[faces]
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    mesh.metadata["pieces"] = pieces
    return mesh


def decimate_hull(mesh, vertex_budget: int):
    """Quadric decimation of a closed hull surface to at most ``vertex_budget`` vertices
    (fast-simplification), kept only when it stays one closed, consistently wound surface of
    the same genus (an edge collapse across a thin neck may pinch it into a handle).

    Less aggressive collapse schedules are tried when one opens the surface; when none keeps
    it closed the surface is returned undecimated (accuracy before the budget).
    """
    import fast_simplification
    import trimesh

    if len(mesh.vertices) <= vertex_budget:
        return mesh
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.faces, dtype=np.int32)
    reduction = 1.0 - 0.98 * vertex_budget / len(v)
    for agg in (7, 5, 3):
        dv, df = fast_simplification.simplify(v, f, target_reduction=reduction, agg=agg)
        out = trimesh.Trimesh(vertices=dv.astype(float), faces=df, process=False)
        if (len(out.vertices) <= vertex_budget and out.is_watertight
                and out.is_winding_consistent and out.volume > 0
                and out.euler_number == mesh.euler_number
                and len(trimesh.graph.connected_components(
                    out.face_adjacency, nodes=np.arange(len(out.faces)))) == 1):
            return out
    return mesh


def visual_hull(cameras, masks, volume=None, resolution: int = 128, coarse: int = 16,
                region=None, source: str = "visual hull"):
    """Carve and mesh in one call: ``hull_mesh(carve(...))``; returns a trimesh.Trimesh."""
    hull = carve(cameras, masks, volume, resolution=resolution, coarse=coarse, region=region)
    return hull_mesh(hull, source=source)

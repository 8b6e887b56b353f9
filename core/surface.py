"""Surface meshes from volumes (paper step 2: marching cubes of the visual hull).

``mesh_from_field`` runs scikit-image's marching cubes (Lorensen & Cline; the paper cites
Kenmochi et al.'s connectivity-preserving variant [13]) on a sampled scalar field or an
occupancy grid and keeps the largest connected component, so the result is one closed surface.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage import measure

from .errors import InputError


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

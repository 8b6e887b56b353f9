"""Surfaces: marching cubes of volumes, cleaning, hole repair, voxel remesh, decimation."""

import numpy as np
import pytest
import trimesh

from core.errors import InputError
from core.capture import surface
from core.capture.surface import (clean_mesh, decimate, fill_small_holes, largest_component,
                          mesh_from_field, voxel_remesh)


def _ball_field(pitch=0.02, r=0.3):
    ax = np.arange(-0.5, 0.5, pitch)
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    return np.sqrt(x ** 2 + y ** 2 + z ** 2) - r, (ax[0],) * 3


def test_mesh_from_signed_distance_and_occupancy():
    f, origin = _ball_field()
    m = mesh_from_field(f, origin, 0.02)
    assert m.is_watertight and m.volume == pytest.approx(4 / 3 * np.pi * 0.3 ** 3, rel=0.02)
    occ = (f < 0).astype(np.uint8)
    m2 = mesh_from_field(occ, origin, 0.02, level=0.5, inside_is_low=False)
    assert m2.is_watertight and m2.volume > 0
    with pytest.raises(InputError, match="cube: the volume is empty"):
        mesh_from_field(np.ones((4, 4, 4)), (0, 0, 0), 1.0, source="cube")


def test_largest_component_keeps_the_body():
    two = trimesh.util.concatenate([trimesh.creation.icosphere(3),
                                    trimesh.creation.icosphere(1, radius=0.1).apply_translation([3, 0, 0])])
    assert len(largest_component(two).vertices) == len(trimesh.creation.icosphere(3).vertices)


def test_fill_small_holes_closes_with_consistent_winding():
    s = trimesh.creation.icosphere(4)
    holed = s.copy()
    holed.update_faces(np.flatnonzero(~np.any(np.isin(holed.faces, [3, 500]), axis=1)))
    assert not holed.is_watertight
    fixed = fill_small_holes(holed)
    assert fixed.is_watertight and fixed.is_winding_consistent
    assert fixed.volume == pytest.approx(s.volume, rel=0.01)
    big = s.copy()
    big.update_faces(np.flatnonzero(big.triangles_center[:, 2] < 0.7))
    assert not fill_small_holes(big, max_edges=8).is_watertight


def test_clean_repairs_and_rejects():
    s = trimesh.creation.icosphere(4)
    holed = s.copy()
    holed.update_faces(np.flatnonzero(~np.any(holed.faces == 11, axis=1)))
    flipped = s.copy()
    flipped.invert()
    out = clean_mesh(flipped, vertex_budget=None)
    assert out.volume > 0
    out = clean_mesh(holed, vertex_budget=None)
    assert out.is_watertight and out.volume == pytest.approx(s.volume, rel=0.01)
    with pytest.raises(InputError, match="f.obj: the mesh is not closed"):
        clean_mesh(holed, repair=False, source="f.obj")
    with pytest.raises(InputError, match="e.ply: the mesh is empty"):
        clean_mesh(trimesh.Trimesh(), source="e.ply")
    # Degenerate faces and duplicated vertices are dropped.
    v = np.vstack([s.vertices, s.vertices[:1]])
    f = np.vstack([s.faces, [[0, 0, 1]], [[len(s.vertices), 1, 2]]])
    out = clean_mesh(trimesh.Trimesh(v, f, process=False), vertex_budget=None)
    assert out.is_watertight


def test_voxel_remesh_fallback_for_broken_mesh():
    # Two holes that share a vertex (a pinch): fans cannot close it, the remesh does.
    s = trimesh.creation.icosphere(4)
    faces = np.flatnonzero(~np.any(np.isin(s.faces, [0]), axis=1))
    holed = s.copy()
    holed.update_faces(faces)
    # Add a non-manifold fin: an extra triangle sharing one edge.
    fin_v = np.vstack([holed.vertices, [[0.0, 0.0, 1.6]]])
    e = holed.faces[10]
    fin_f = np.vstack([holed.faces, [[e[0], e[1], len(holed.vertices)]]])
    broken = trimesh.Trimesh(fin_v, fin_f, process=False)
    out = clean_mesh(broken, vertex_budget=20000)
    assert out.is_watertight and out.volume == pytest.approx(s.volume, rel=0.08)
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    with pytest.raises(InputError, match="sheet"):
        voxel_remesh(sheet, source="sheet")


def test_decimation_keeps_closed_shape():
    s = trimesh.creation.icosphere(6)
    d = decimate(s, 3000)
    assert len(d.vertices) <= 3000 and d.is_watertight
    assert d.volume == pytest.approx(s.volume, rel=0.02)
    out = clean_mesh(s, vertex_budget=5000)
    assert len(out.vertices) <= 5000 and out.is_watertight


def _general_path(mesh):
    return surface._repaired(mesh, True, 20000, "mesh", 64)


@pytest.mark.parametrize("inverted", [False, True])
def test_closed_mesh_short_cut_is_the_general_path(inverted):
    """A clean closed surface skips trimesh's cleanup and split: the same vertices and faces, in
    the same order, as the general path gives (faces turned outward when they face in)."""
    mesh = trimesh.creation.capsule(height=0.5, radius=0.1, count=[24, 24])
    if inverted:
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)
    given = surface._closed_as_given(mesh)
    assert given is not None
    general = _general_path(mesh)
    np.testing.assert_array_equal(given[0].vertices, general.vertices)
    np.testing.assert_array_equal(given[0].faces, general.faces)
    assert given[1] == pytest.approx(general.volume, rel=1e-12)
    assert general.volume > 0
    out = surface.clean_mesh(mesh)
    np.testing.assert_array_equal(out.faces, general.faces)
    assert out.metadata["pieces"] == 1


def test_closed_mesh_short_cut_leaves_the_rest_to_the_general_path():
    """Open, two-piece, duplicated-vertex, repeated-face and badly wound meshes are not taken."""
    ball = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(ball.vertices), np.asarray(ball.faces)
    cases = {
        "open": trimesh.Trimesh(v, f[1:], process=False),
        "two pieces": trimesh.Trimesh(np.vstack([v, v + 3.0]), np.vstack([f, f + len(v)]),
                                      process=False),
        # vertex 0 repeated (the faces use the copy): the cleanup would merge it
        "duplicate vertex": trimesh.Trimesh(np.vstack([v, v[:1]]),
                                            np.where(f == 0, np.where(np.arange(len(f))[:, None]
                                                                      % 2 == 0, 0, len(v)), f),
                                            process=False),
        "repeated face": trimesh.Trimesh(v, np.vstack([f, f[:1]]), process=False),
        "one face flipped": trimesh.Trimesh(v, np.vstack([f[:1, ::-1], f[1:]]), process=False),
        "unused vertex": trimesh.Trimesh(np.vstack([v, [[5.0, 5, 5]]]), f, process=False),
    }
    for name, mesh in cases.items():
        assert surface._closed_as_given(mesh) is None, name
    # and the general path still gives one closed outward surface for each
    for name, mesh in cases.items():
        out = surface.clean_mesh(mesh)
        assert out.is_watertight and out.volume > 0, name

"""Handles of a visual hull cut where they are thinnest (core.capture.hull_topology): the
simple-point test, grids with known handles, a genus-0 grid left alone, and a multi-view
capture whose phantom web makes a handle."""

import numpy as np
import pytest
import trimesh

from core.capture.cameras import ring_rig, ring_volume, write_cameras_json
from core.capture.hull_topology import _OFFSETS, cut_handles, tunnels, is_simple
from core.capture.multiview import MultiViewCapture
from core.capture.silhouette import render_silhouette, write_silhouette_png
from core.capture.visual_hull import VoxelHull, hull_mesh
from core.errors import InputError


def _config(*offsets):
    return sum(1 << _OFFSETS.index(o) for o in offsets)


def _genus(mesh):
    return (2 - mesh.euler_number) // 2


def test_simple_points():
    # A voxel touching the object by one face extends it; alone it would be a new component.
    assert is_simple(_config((1, 0, 0)))
    assert not is_simple(0)
    # Joining two parts that meet nowhere else closes a loop (or joins components).
    assert not is_simple(_config((1, 0, 0), (-1, 0, 0)))
    # An edge neighbour alone is not 6-connected to the centre: a new component.
    assert not is_simple(_config((1, 1, 0)))
    # ... but it is for a 26-connected object.
    assert is_simple(_config((1, 1, 0)), connectivity=26)
    # Filling the last voxel of a solid block closes no tunnel but fills a cavity.
    assert not is_simple((1 << 26) - 1)
    # The corner of an L is simple: both arms of the L are already connected through it.
    assert is_simple(_config((1, 0, 0), (0, 1, 0), (1, 1, 0)))


def _ring_with_thin_side(thin=1):
    """A square ring (genus 1) of 5 x 5 voxel bars, one side thinned to ``thin`` x ``thin``."""
    g = np.zeros((30, 30, 9), bool)
    g[2:28, 2:7, 2:7] = True
    g[2:28, 23:28, 2:7] = True
    g[2:7, 2:28, 2:7] = True
    g[23:28, 2:28, 2:7] = True
    g[23:28, 10:20, 2:7] = False
    g[25:25 + thin, 10:20, 4:4 + thin] = True
    return g


@pytest.mark.parametrize("thin", [1, 2])
def test_a_ring_is_cut_at_its_thin_side(thin):
    g = _ring_with_thin_side(thin)
    assert tunnels(g) == 1
    out, info = cut_handles(g)
    assert tunnels(out) == 0 and info.genus == 1
    left = g & ~out
    # One membrane across the thin bar (its cross-section), nothing of the thick sides.
    assert info.cuts == 1 and 1 <= info.removed <= thin * thin
    idx = np.argwhere(left)
    assert np.all((idx[:, 0] >= 25) & (idx[:, 0] < 25 + thin))
    assert np.all((idx[:, 1] >= 10) & (idx[:, 1] < 20))
    assert abs(int(out.sum()) - int(g.sum())) <= 0.01 * g.sum()
    # Its 6-connected surface is one closed sphere-like piece.
    mesh = hull_mesh(VoxelHull(origin=np.zeros(3), pitch=1.0, grid=out), connectivity=6)
    assert mesh.is_watertight and _genus(mesh) == 0 and mesh.metadata["pieces"] == 1


def test_several_handles_and_a_genus_zero_grid():
    # Two rings side by side, joined: genus 2.
    a = _ring_with_thin_side(1)
    g = np.concatenate([a, a[::-1]], axis=0)
    assert tunnels(g) == 2
    out, info = cut_handles(g)
    assert tunnels(out) == 0 and info.genus == 2 and info.cuts == 2
    # A grid that is already a ball comes back as it is (the same array, nothing removed).
    ball = np.linalg.norm(np.indices((21, 21, 21)) - 10, axis=0) <= 8
    same, info = cut_handles(ball)
    assert same is ball and info.removed == 0 and info.genus == 0
    # Separate pieces are kept, each a ball.
    two = np.zeros((30, 30, 9), bool)
    two[1:6, 1:6, 1:6] = True
    two[10:15, 10:15, 1:6] = True
    out, info = cut_handles(two)
    assert out is two and info.removed == 0


def test_cavity_is_opened_not_kept():
    g = np.zeros((12, 12, 12), bool)
    g[1:11, 1:11, 1:11] = True
    g[5:7, 5:7, 5:7] = False
    out, info = cut_handles(g)
    # The enclosed void is joined to the outside through one removed voxel path, so the
    # solid is a ball again; the shell keeps all but a few voxels.
    assert tunnels(out) == 0 and 0 < info.removed <= 8


def test_six_connected_surface_separates_edge_contacts():
    g = np.zeros((6, 6, 4), bool)
    g[1:3, 1:3, 1:3] = True
    g[3:5, 3:5, 1:3] = True        # shares only an edge with the first block
    hull = VoxelHull(origin=np.zeros(3), pitch=1.0, grid=g)
    assert hull_mesh(hull, connectivity=6).metadata["pieces"] == 2
    with pytest.raises(ValueError, match="connectivity"):
        hull_mesh(hull, connectivity=26)


def _arch_capture(root, size=128):
    """An arch (two legs joined at the top, genus 0) seen by four level cameras, none of which
    looks along the diagonal the legs lie on: at the feet, where the legs pass close, the cones
    leave a web across the gap, which closes a handle with the open gap above it."""
    cams = ring_rig(4, width=size, height=size, elevations=(0.0,))
    write_cameras_json(root / "cameras.json", cams, volume=ring_volume())
    r = 0.1
    u = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    near, far = r + 0.03, r + 0.3       # half the distance between the legs' axes
    parts = []
    for s in (-1, 1):
        pts = [s * near * u + (0, 0, 0.2), s * near * u + (0, 0, 0.6),
               s * far * u + (0, 0, 0.9), s * far * u + (0, 0, 1.45)]
        for a, b in zip(pts[:-1], pts[1:]):
            parts.append(trimesh.creation.cylinder(radius=r, segment=(a, b), sections=48))
            parts.append(trimesh.creation.icosphere(3, radius=r).apply_translation(b))
    top = trimesh.creation.box((2 * far + 2 * r, 2 * r, 0.2))
    top.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 4, (0, 0, 1)))
    top.apply_translation((0, 0, 1.45))
    parts.append(top)
    body = trimesh.util.concatenate(parts)
    for cam in cams:
        (root / cam.name).mkdir()
        write_silhouette_png(root / cam.name / "0001.png",
                             render_silhouette(cam, body.vertices, body.faces))


def test_multiview_phantom_web_is_cut(tmp_path):
    _arch_capture(tmp_path)
    keep = MultiViewCapture(tmp_path, resolution=96, handles="keep")
    cut = MultiViewCapture(tmp_path, resolution=96)
    assert keep.fingerprint(0) != cut.fingerprint(0)
    raw_grid = keep.carve(0).grid
    assert tunnels(raw_grid) >= 1
    before = keep.load(0)
    assert _genus(before) >= 1
    after = cut.load(0)
    assert after.is_watertight and _genus(after) == 0
    info = after.metadata["handles"]
    assert info.genus == tunnels(raw_grid) and info.removed > 0
    # Only a membrane goes: the volume stays within 2 % of the uncut hull's.
    assert abs(after.volume - before.volume) < 0.02 * before.volume
    with pytest.raises(InputError, match="handles"):
        MultiViewCapture(tmp_path, handles="mend")


def test_empty_silhouette_still_stops(tmp_path):
    _arch_capture(tmp_path, size=64)
    from PIL import Image
    Image.fromarray(np.zeros((64, 64), np.uint8)).save(tmp_path / "cam02" / "0001.png")
    cap = MultiViewCapture(tmp_path, resolution=48)
    with pytest.raises(InputError, match="empty silhouette"):
        cap.load(0)

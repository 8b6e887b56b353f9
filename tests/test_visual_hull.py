"""Visual hull: coarse-to-fine carving equals brute force, the sphere's hull lies between the
sphere and the analytic cone intersection, re-projected hull silhouettes match the input."""

import functools

import numpy as np
import pytest
import trimesh

from core.capture.cameras import look_at, ring_rig, ring_volume
from core.errors import InputError
from core.capture.silhouette import render_silhouette
from core.capture.surface import mesh_from_field
from core.capture.visual_hull import (carve, cone_volume, decimate_hull, grid_for_volume, hull_mesh,
                              visual_hull)


def _sphere(r=0.5, c=(0.0, 0.0, 0.9)):
    s = trimesh.creation.icosphere(5, radius=r)
    s.apply_translation(c)
    return s


def _masks(cams, mesh):
    return [render_silhouette(c, mesh.vertices, mesh.faces) for c in cams]


@functools.lru_cache(maxsize=1)
def _capsule_body():
    """A T-pose-like union of capsules (torso, head, arms, legs): non-convex, with gaps.
    (Cached: callers must not modify it.)"""
    segs = np.array([
        [[0, 0, 0.95], [0, 0, 1.45]], [[0, 0, 1.6], [0, 0, 1.7]],            # torso, head
        [[-0.2, 0, 1.4], [-0.75, 0, 1.35]], [[0.2, 0, 1.4], [0.75, 0, 1.35]],  # arms
        [[-0.12, 0, 0.9], [-0.2, 0.05, 0.1]], [[0.12, 0, 0.9], [0.2, -0.05, 0.1]],  # legs
    ])
    radii = np.array([0.16, 0.11, 0.05, 0.05, 0.07, 0.07])
    pitch = 0.01
    lo, hi = np.array([-0.9, -0.3, -0.02]), np.array([0.9, 0.3, 1.85])
    axes = [np.arange(a, b + pitch, pitch) for a, b in zip(lo, hi)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    d = np.full(X.shape[:3], np.inf)
    for (a, b), r in zip(segs, radii):
        ab = b - a
        t = np.clip(((X - a) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.linalg.norm(X - (a + t[..., None] * ab), axis=-1) - r)
    return mesh_from_field(d, lo, pitch, level=0.0, inside_is_low=True)


def _brute_force(cams, masks, volume, resolution):
    origin, pitch, dims = grid_for_volume(volume, resolution)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), -1).reshape(-1, 3)
    X = origin + pitch * idx
    keep = np.ones(len(X), dtype=bool)
    for cam, m in zip(cams, masks):
        i, j, ok = cam.pixel_of(X)
        keep &= ok & m[i, j]
    grid = np.zeros(tuple(dims), dtype=bool)
    grid[tuple(idx[keep].T)] = True
    return origin, pitch, grid


def _as_full_grid(hull, origin, dims):
    grid = np.zeros(tuple(dims), dtype=bool)
    off = np.round((hull.origin - origin) / hull.pitch).astype(int)
    np.testing.assert_allclose(hull.origin, origin + off * hull.pitch, atol=1e-9)
    s = hull.grid.shape
    grid[off[0]:off[0] + s[0], off[1]:off[1] + s[1], off[2]:off[2] + s[2]] = hull.grid
    return grid


@pytest.mark.parametrize("coarse", [4, 8, 64])
def test_coarse_to_fine_equals_carving_every_voxel(coarse):
    cams = ring_rig(6, width=120, height=100)
    body = _capsule_body()
    masks = _masks(cams, body)
    volume = ring_volume()
    origin, pitch, ref = _brute_force(cams, masks, volume, 56)
    hull = carve(cams, masks, volume, resolution=56, coarse=coarse)
    assert hull.pitch == pytest.approx(pitch)
    got = _as_full_grid(hull, origin, ref.shape)
    assert ref.sum() > 1000
    np.testing.assert_array_equal(got, ref)


def test_hull_of_a_sphere_lies_between_sphere_and_cone_intersection():
    r, c = 0.5, np.array([0.0, 0.0, 0.9])
    cams = ring_rig(8)
    masks = _masks(cams, _sphere(r, c))
    hull = carve(cams, masks, ring_volume(), resolution=128)
    pitch = hull.pitch
    f = cams[0].K[0, 0]
    # Contains the sphere: points deeper than a voxel and a pixel inside it are occupied.
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    depth_tol = np.sqrt(3) / 2 * pitch + 4.5 / f * 1.0
    inside = c + d * (r - depth_tol) * rng.random((4000, 1)) ** (1 / 3)
    shell = c + d * (r - depth_tol)
    assert hull.contains(inside).all() and hull.contains(shell).all()
    # Within the analytic bound: every surface vertex lies in every camera's cone tangent to
    # the sphere (half-angle asin(r / D)), up to half a voxel and a pixel.
    mesh = hull_mesh(hull)
    assert mesh.is_watertight
    excess = []
    for cam in cams:
        to_c = c - cam.center
        D = np.linalg.norm(to_c)
        ray = mesh.vertices - cam.center
        dist = np.linalg.norm(ray, axis=1)
        ang = np.arccos(np.clip(ray @ to_c / (dist * D), -1, 1))
        excess.append(ang - np.arcsin(r / D) - (pitch / dist + 1.0 / f))
    assert np.max(excess) <= 0
    # Volume: a little more than the sphere's (8 cones leave little between them).
    v_sphere = 4 / 3 * np.pi * r ** 3
    assert v_sphere * 0.99 < mesh.volume < v_sphere * 1.12
    # The hull hugs the sphere around the ring's plane (where 8 cones touch it).
    eq = np.abs(mesh.vertices[:, 2] - c[2]) < 0.05
    radial = np.linalg.norm(mesh.vertices[eq] - c, axis=1)
    assert radial.max() < r * 1.09 and radial.min() > r - pitch


def test_reprojected_hull_matches_input_silhouettes_at_256():
    cams = ring_rig(15)
    body = _capsule_body()
    masks = _masks(cams, body)
    mesh = visual_hull(cams, masks, ring_volume(), resolution=256)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    ious = []
    for cam, m in zip(cams, masks):
        back = render_silhouette(cam, mesh.vertices, mesh.faces)
        ious.append((back & m).sum() / (back | m).sum())
    assert min(ious) >= 0.97, ious
    # So does the surface the multi-view capture hands on: smoothed, decimated to 20000
    # vertices (and the unsmoothed surface decimated).
    hull = carve(cams, masks, ring_volume(), resolution=256)
    for smooth in (0.7, 0.0):
        surface = decimate_hull(hull_mesh(hull, smooth=smooth), 20000)
        assert len(surface.vertices) <= 20000 and surface.is_watertight
        for cam, m in zip(cams, masks):
            back = render_silhouette(cam, surface.vertices, surface.faces)
            assert (back & m).sum() / (back | m).sum() >= 0.97
    # The hull contains the body's volume (up to the voxel discretisation) and is not much
    # larger than it: 15 views carve most concavities.
    assert body.volume * 0.97 < mesh.volume < body.volume * 1.1


def test_region_and_coarse_levels_do_not_change_the_result():
    cams = ring_rig(8, width=160, height=160)
    masks = _masks(cams, _capsule_body())
    volume = ring_volume()
    a = carve(cams, masks, volume, resolution=96, coarse=6)
    b = carve(cams, masks, volume, resolution=96, coarse=24, region=cone_volume(cams, masks))
    np.testing.assert_allclose(a.origin, b.origin)
    np.testing.assert_array_equal(a.grid, b.grid)
    # A pitch instead of a resolution: the same grid when they agree.
    c = carve(cams, masks, volume, pitch=2.1 / 96)
    assert c.pitch == pytest.approx(a.pitch)
    np.testing.assert_array_equal(a.grid, c.grid)
    with pytest.raises(InputError, match="pitch"):
        carve(cams, masks, volume, pitch=0.0)


def test_cone_volume():
    cams = ring_rig(8)
    box = cone_volume(cams)
    vol = ring_volume()
    assert np.all(box[0] <= vol[0]) and np.all(box[1] >= vol[1])
    # The silhouette cones bound the body tightly (the outline may pass up to a pixel, about
    # 1.3 cm at this distance, beyond the last foreground pixel centre).
    s = _sphere(0.4, (0.2, -0.1, 1.0))
    tight = cone_volume(cams, _masks(cams, s))
    assert np.all(tight[0] < s.bounds[0] + 0.015) and np.all(tight[1] > s.bounds[1] - 0.015)
    assert np.all(tight[1] - tight[0] < 1.3 * (s.bounds[1] - s.bounds[0]))
    # Two cameras looking the same way do not bound a volume.
    same = [look_at("a", (0, -5, 1), (0, 0, 1)), look_at("b", (1, -5, 1), (1, 0, 1))]
    with pytest.raises(InputError, match="do not bound"):
        cone_volume(same)


def test_empty_hull_and_mismatched_masks():
    cams = ring_rig(4, width=64, height=64)
    masks = [np.zeros((64, 64), bool) for _ in cams]
    masks[0][30:34, 30:34] = True
    hull = carve(cams, masks, ring_volume(), resolution=32)
    assert hull.count == 0
    with pytest.raises(InputError, match="visual hull is empty"):
        hull_mesh(hull)
    with pytest.raises(InputError, match="silhouette is 10x64"):
        carve(cams, [np.zeros((64, 10), bool)] * 4, ring_volume(), resolution=16)


def test_smoothed_surface_removes_the_staircase():
    r, c = 0.5, np.array([0.0, 0.0, 0.9])
    cams = ring_rig(8)
    hull = carve(cams, _masks(cams, _sphere(r, c)), ring_volume(), resolution=64)
    exact, smooth = hull_mesh(hull), hull_mesh(hull, smooth=0.7)
    assert smooth.is_watertight and smooth.volume > 0

    def normal_error(m):
        radial = m.triangles_center - c
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        return np.degrees(np.arccos(np.clip((m.face_normals * radial).sum(1), -1, 1))).mean()

    assert normal_error(smooth) < 0.6 * normal_error(exact)
    assert abs(smooth.volume - exact.volume) < 0.03 * exact.volume
    np.testing.assert_allclose(smooth.vertices.mean(0), exact.vertices.mean(0), atol=hull.pitch / 4)


@pytest.mark.parametrize("resolution", [128, 256])
def test_light_smoothing_gives_the_body_its_genus(resolution):
    """The capsule body is a sphere topologically (genus 0); a 0.4-voxel blur removes the
    handles that the 0.5-level ties of marching cubes on a 0/1 grid create, and keeps the
    volume."""
    cams = ring_rig(15)
    body = _capsule_body()
    hull = carve(cams, _masks(cams, body), ring_volume(), resolution=resolution)
    raw, smooth = hull_mesh(hull), hull_mesh(hull, smooth=0.4)
    assert smooth.is_watertight
    assert 1 - smooth.euler_number // 2 == 0
    assert abs(smooth.volume - raw.volume) < 0.005 * raw.volume

"""Silhouettes: the exact rasteriser against brute force and analytic areas; PNG reading rules."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from core.capture.cameras import Camera, look_at, ring_rig
from core.errors import InputError
from core.capture.silhouette import (rasterise_triangles, read_silhouette, render_silhouette,
                             write_silhouette_png)


def _brute_force(tri, height, width):
    """Every pixel centre tested against every triangle (both orientations, edges inside)."""
    v, u = np.mgrid[0:height, 0:width] + 0.5
    out = np.zeros((height, width), dtype=bool)
    for a, b, c in tri:
        def edge(p, q):
            return (q[0] - p[0]) * (v - p[1]) - (q[1] - p[1]) * (u - p[0])
        e = np.stack([edge(a, b), edge(b, c), edge(c, a)])
        if (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) == 0:
            continue
        out |= np.all(e >= 0, axis=0) | np.all(e <= 0, axis=0)
    return out


def test_rasteriser_matches_brute_force_for_all_triangle_sizes():
    rng = np.random.default_rng(1)
    h, w = 90, 130
    # Small, medium and huge triangles (the huge ones exceed every candidate-grid tier and
    # reach outside the image), both orientations.
    tri = np.concatenate([
        rng.uniform(0, 130, (300, 1, 2)) + rng.normal(0, 1.5, (300, 3, 2)),
        rng.uniform(0, 130, (60, 1, 2)) + rng.normal(0, 12, (60, 3, 2)),
        rng.uniform(-100, 230, (6, 3, 2)),
    ])
    got = rasterise_triangles(tri, np.zeros((h, w), dtype=bool))
    np.testing.assert_array_equal(got, _brute_force(tri, h, w))


def test_pixel_centre_rule_on_an_axis_aligned_square():
    # Square [2, 5] x [1, 3] in pixel coordinates: centres 2.5, 3.5, 4.5 by 1.5, 2.5 are inside
    # (columns 2-4, rows 1-2); an edge through centres (u = 2.5) counts as inside.
    sq = np.array([[[2, 1], [5, 1], [5, 3]], [[2, 1], [5, 3], [2, 3]]], dtype=float)
    m = rasterise_triangles(sq, np.zeros((6, 8), dtype=bool))
    assert m.sum() == 6 and m[1:3, 2:5].all()
    # Shifted by half a pixel both vertical edges pass through centres: 4 columns.
    m = rasterise_triangles(sq + [0.5, 0.0], np.zeros((6, 8), dtype=bool))
    assert m.sum() == 8 and m[1:3, 2:6].all()
    m = rasterise_triangles(sq + [0.4, 0.0], np.zeros((6, 8), dtype=bool))
    assert m.sum() == 6 and m[1:3, 2:5].all()


def test_sphere_silhouette_area_and_projected_vertices():
    cam = look_at("c", (0, -4, 0.9), (0, 0, 0.9), focal_px=300, width=320, height=320)
    r = 0.5
    sphere = trimesh.creation.icosphere(5, radius=r)
    sphere.apply_translation((0, 0, 0.9))
    mask = render_silhouette(cam, sphere.vertices, sphere.faces)
    # A sphere centred on the optical axis at distance D projects to a disc of radius
    # f r / sqrt(D^2 - r^2).
    rho = 300 * r / np.sqrt(16 - r * r)
    assert mask.sum() == pytest.approx(np.pi * rho ** 2, rel=0.01)
    ys, xs = np.nonzero(mask)
    assert np.hypot(xs + 0.5 - 160, ys + 0.5 - 160).max() <= rho + 0.1
    # Projected vertices on the limb fall inside the mask (or one pixel from it: a vertex on
    # the outline lies on a pixel border at worst).
    uv = cam.project(sphere.vertices)
    inner = uv[np.hypot(uv[:, 0] - 160, uv[:, 1] - 160) < rho - 1.0]
    j, i = np.floor(inner).astype(int).T
    assert mask[i, j].all()


def test_cube_silhouette_is_the_projected_square():
    # The silhouette of a convex body is the convex hull of its projected corners: the mask
    # must be exactly the pixel centres inside that hull.
    cam = look_at("c", (0.3, -5, 0.2), (0.5, 0.5, 0.5), focal_px=400, width=200, height=180)
    box = trimesh.creation.box(extents=(1, 1, 1))
    box.apply_translation((0.5, 0.5, 0.5))
    mask = render_silhouette(cam, box.vertices, box.faces)
    from scipy.spatial import Delaunay
    hull = Delaunay(cam.project(box.vertices))
    v, u = np.mgrid[0:180, 0:200] + 0.5
    ref = hull.find_simplex(np.c_[u.ravel(), v.ravel()]) >= 0
    diff = mask.ravel() != ref
    assert mask.sum() > 500
    # Only pixel centres within rounding of the outline may differ.
    assert diff.sum() <= 2


def test_every_ring_camera_sees_a_centred_body():
    cams = ring_rig(15)
    body = trimesh.creation.capsule(height=1.4, radius=0.2)
    body.apply_translation((0, 0, 0.9))
    for cam in cams:
        m = render_silhouette(cam, body.vertices, body.faces)
        assert m.any() and not m[0].any() and not m[-1].any()
        assert not m[:, 0].any() and not m[:, -1].any()


def test_render_rejects_points_behind_the_camera():
    cam = Camera("c", [[100, 0, 50], [0, 100, 50], [0, 0, 1]], np.eye(3), [0, 0, 0], 100, 100)
    with pytest.raises(InputError, match="behind the camera"):
        render_silhouette(cam, [[0, 0, 1], [1, 0, 1], [0, 1, -1]], [[0, 1, 2]])


def test_png_round_trip_and_reading_rules(tmp_path):
    rng = np.random.default_rng(0)
    mask = rng.random((40, 60)) > 0.6
    p = tmp_path / "0001.png"
    write_silhouette_png(p, mask)
    with Image.open(p) as img:
        assert img.mode in ("LA", "RGBA") and img.size == (60, 40)
    np.testing.assert_array_equal(read_silhouette(p), mask)
    np.testing.assert_array_equal(read_silhouette(p, shape=(40, 60)), mask)
    with pytest.raises(InputError, match="60x40, its camera's is 30x20"):
        read_silhouette(p, shape=(20, 30))

    # Alpha wins over colour: a bright but transparent pixel is background.
    rgba = np.zeros((10, 10, 4), np.uint8)
    rgba[..., :3] = 255
    rgba[2:5, 3:7, 3] = 200
    rgba[6, 6, 3] = 127  # not above 127
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    m = read_silhouette(tmp_path / "a.png")
    assert m.sum() == 12 and m[2:5, 3:7].all()

    # Without alpha: grey level above the threshold (a parameter).
    grey = np.zeros((10, 10), np.uint8)
    grey[1, 1], grey[2, 2], grey[3, 3] = 100, 128, 250
    Image.fromarray(grey, "L").save(tmp_path / "g.png")
    assert read_silhouette(tmp_path / "g.png").sum() == 2
    assert read_silhouette(tmp_path / "g.png", threshold=50).sum() == 3
    rgb = np.zeros((10, 10, 3), np.uint8)
    rgb[4, 4] = (255, 255, 255)
    rgb[5, 5] = (0, 0, 255)  # blue: luma 29, background at 127
    Image.fromarray(rgb, "RGB").save(tmp_path / "c.jpg", quality=100)
    m = read_silhouette(tmp_path / "c.jpg")
    assert m[4, 4] and not m[5, 5]


def test_background_difference(tmp_path):
    rng = np.random.default_rng(3)
    bg = rng.integers(0, 200, (30, 40, 3), dtype=np.uint8)
    img = bg.copy()
    img[10:20, 5:15] = np.clip(img[10:20, 5:15].astype(int) + 80, 0, 255).astype(np.uint8)
    img[0, 0] = np.clip(img[0, 0].astype(int) + 10, 0, 255)  # noise below the threshold
    Image.fromarray(bg).save(tmp_path / "bg.png")
    Image.fromarray(img).save(tmp_path / "f.png")
    m = read_silhouette(tmp_path / "f.png", background=tmp_path / "bg.png")
    assert m.sum() == 100 and m[10:20, 5:15].all()
    Image.fromarray(bg[:20]).save(tmp_path / "small.png")
    with pytest.raises(InputError, match="background"):
        read_silhouette(tmp_path / "f.png", background=tmp_path / "small.png")


def test_unreadable_image(tmp_path):
    p = tmp_path / "0001.png"
    p.write_bytes(b"not a png at all")
    with pytest.raises(InputError) as err:
        read_silhouette(p)
    assert str(p) in str(err.value) and "cannot read image" in str(err.value)
    with pytest.raises(InputError, match="no such file"):
        read_silhouette(tmp_path / "missing.png")

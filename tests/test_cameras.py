"""Cameras: the OpenCV convention of DESIGN.md, the ring rig, cameras.json validation."""

import itertools
import json
import pickle

import numpy as np
import pytest

from core.capture import cameras as cm
from core.errors import InputError


def _simple_camera():
    # Camera at the world origin looking along +Z (R = I, t = 0), f = 100, principal point
    # at the centre of a 200 x 100 image.
    K = [[100.0, 0, 100.0], [0, 100.0, 50.0], [0, 0, 1]]
    return cm.Camera("c", K, np.eye(3), np.zeros(3), 200, 100)


def test_known_point_lands_on_known_pixel():
    cam = _simple_camera()
    uv = cam.project([[0.0, 0.0, 2.0], [0.2, -0.1, 2.0], [1.0, 0.5, 1.0]])
    np.testing.assert_allclose(uv, [[100, 50], [110, 45], [200, 100]])
    # Pixel row i, column j has its centre at (j + 0.5, i + 0.5).
    i, j, ok = cam.pixel_of([[0.2, -0.1, 2.0], [(3.5 - 100) / 100, (7.5 - 50) / 100, 1.0],
                             [-5.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert list(ok) == [True, True, False, False]
    assert (i[0], j[0]) == (45, 110)
    assert (i[1], j[1]) == (7, 3)


def test_translation_and_rotation_convention():
    # x = R X + t: a camera 5 m in front of the origin on -Y, looking at it, Z up.
    cam = cm.look_at("front", eye=(0, -5, 1), target=(0, 0, 1), focal_px=200, width=400,
                     height=300)
    np.testing.assert_allclose(cam.center, [0, -5, 1], atol=1e-12)
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(cam.R) == pytest.approx(1.0)
    np.testing.assert_allclose(cam.depth([[0, 0, 1], [0, 2, 1]]), [5, 7])
    # The target is at the principal point; +X is to the right (u grows); +Z is up (v falls).
    uv = cam.project([[0, 0, 1], [1, 0, 1], [0, 0, 2]])
    np.testing.assert_allclose(uv[0], [200, 150], atol=1e-9)
    np.testing.assert_allclose(uv[1], [200 + 200 * 1 / 5, 150], atol=1e-9)
    np.testing.assert_allclose(uv[2], [200, 150 - 200 * 1 / 5], atol=1e-9)
    # The projection matrix agrees with project().
    X = np.array([[0.3, 0.4, 1.7]])
    p = cam.P @ np.append(X[0], 1.0)
    np.testing.assert_allclose(p[:2] / p[2], cam.project(X)[0])


def test_look_at_fov_and_vertical_view():
    cam = cm.look_at("c", (0, 0, 0), (1, 0, 0), fov=90.0, width=320, height=240)
    assert cam.K[0, 0] == pytest.approx(160.0)
    # Looking along +X with Z up, the right is -Y: a point 45 degrees to the right lands on
    # the right image border.
    uv = cam.project([[1.0, -1.0, 0.0]])
    np.testing.assert_allclose(uv[0], [320.0, 120.0])
    top = cm.look_at("top", (0, 0, 5), (0, 0, 0))  # looking straight down: up is replaced
    assert np.all(np.isfinite(top.R))
    np.testing.assert_allclose(top.project([[0, 0, 0]])[0], [160, 160])


def test_ring_rig_sees_the_capture_volume():
    cams = cm.ring_rig()
    assert len(cams) == 15
    assert len({c.name for c in cams}) == 15
    volume = cm.ring_volume()
    np.testing.assert_allclose(volume[1] - volume[0], [2.0, 2.0, 2.1])
    corners = np.array(list(itertools.product(*volume.T)))
    for cam in cams:
        assert np.linalg.norm(cam.center - [0, 0, 0.9]) == pytest.approx(4.0)
        assert np.all(cam.depth(corners) > 0)
        uv = cam.project(corners)
        assert uv.min() >= 0 and uv[:, 0].max() <= cam.width and uv[:, 1].max() <= cam.height
        # and the volume fills the view: some corner comes close to the border
        margin = min(uv.min(), cam.width - uv[:, 0].max(), cam.height - uv[:, 1].max())
        assert margin < 0.2 * cam.width
        np.testing.assert_allclose(cam.project([[0, 0, 0.9]])[0], [160, 160], atol=1e-9)
    # Cameras circle the body: azimuths spread over the full turn.
    az = np.sort([np.arctan2(c.center[1], c.center[0]) for c in cams])
    assert np.diff(az).max() < 2 * np.pi / 15 + 1e-9
    assert cams[0].center[1] < -3.0  # cam00 in front of a body facing -Y


def test_cameras_json_round_trip(tmp_path):
    cams = cm.ring_rig(4, width=64, height=48)
    path = tmp_path / "cameras.json"
    cm.write_cameras_json(path, cams, volume=cm.ring_volume())
    doc = json.loads(path.read_text())
    assert doc["convention"] == "opencv" and len(doc["cameras"]) == 4
    back = cm.read_cameras_json(path)
    assert [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back):
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.R, b.R)
        np.testing.assert_allclose(a.t, b.t)
        assert (a.width, a.height) == (b.width, b.height) == (64, 48)
    np.testing.assert_allclose(back.volume, cm.ring_volume())
    assert pickle.loads(pickle.dumps(back)).volume is not None
    # without a volume
    cm.write_cameras_json(path, cams)
    assert cm.read_cameras_json(path).volume is None


def _write(path, cams_doc, **extra):
    path.write_text(json.dumps({"convention": "opencv", "cameras": cams_doc, **extra}))
    return path


def _entry(name="a", **over):
    e = cm.ring_rig(2)[0].to_dict()
    e["name"] = name
    e.update(over)
    return e


@pytest.mark.parametrize("mutate, message", [
    (lambda e: e.pop("K"), "camera 'b': missing K"),
    (lambda e: e.pop("R"), "camera 'b': missing R"),
    (lambda e: e.pop("t"), "camera 'b': missing t"),
    (lambda e: e.update(K=[[0, 0, 0], [0, 0, 0], [0, 0, 1]]), "camera 'b': K is singular"),
    (lambda e: e.update(K=[[1, 0], [0, 1]]), "camera 'b': K has shape (2, 2)"),
    (lambda e: e.update(t=[1, 2]), "camera 'b': t has shape (2,)"),
    (lambda e: e.update(R=np.diag([1, 1, 2]).tolist()), "camera 'b': R is not a rotation"),
    (lambda e: e.update(width=0), "camera 'b': width must be a positive integer"),
    (lambda e: e.update(K="x"), "camera 'b': K is not a numeric array"),
])
def test_cameras_json_errors_name_file_and_camera(tmp_path, mutate, message):
    bad = _entry("b")
    mutate(bad)
    path = _write(tmp_path / "cameras.json", [_entry("a"), bad])
    with pytest.raises(InputError) as err:
        cm.read_cameras_json(path)
    text = str(err.value)
    assert str(path) in text and message in text and "\n" not in text
    assert err.value.exit_status == 2


def test_cameras_json_file_level_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        cm.read_cameras_json(tmp_path / "cameras.json")
    p = tmp_path / "cameras.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="cannot parse JSON"):
        cm.read_cameras_json(p)
    _write(p, [_entry("a")])
    with pytest.raises(InputError, match="1 camera.*at least 2"):
        cm.read_cameras_json(p)
    _write(p, [_entry("a"), _entry("a")])
    with pytest.raises(InputError, match="duplicate camera name"):
        cm.read_cameras_json(p)
    _write(p, [_entry("a"), _entry("b")], volume={"min": [0, 0, 0], "max": [1, -1, 1]})
    with pytest.raises(InputError, match="volume max must exceed min"):
        cm.read_cameras_json(p)
    p.write_text(json.dumps({"convention": "opengl", "cameras": [_entry("a"), _entry("b")]}))
    with pytest.raises(InputError, match="convention"):
        cm.read_cameras_json(p)

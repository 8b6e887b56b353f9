"""Mesh-sequence captures: frame numbering, errors, axes, arrays, pickling, cleaning."""

import pickle

import numpy as np
import pytest
import trimesh

from core.capture.meshes import MeshArraysCapture, frame_number, open_capture, parse_frames
from core.errors import InputError


def _box(i=0):
    return trimesh.creation.box(extents=[0.2, 0.4, 1.0 + 0.1 * i])


def _write(d, names):
    d.mkdir(exist_ok=True)
    for i, n in enumerate(names):
        _box(i).export(d / n)
    return d


def test_frame_numbers_from_last_digit_run():
    assert frame_number("take2_frame0012.obj") == 12
    assert frame_number("a7b.ply") == 7
    assert frame_number("mesh.obj") is None


def test_directory_order_and_selection(tmp_path):
    d = _write(tmp_path / "seq", ["s1_f10.ply", "s1_f2.obj", "s1_f3.stl"])
    (d / "notes.txt").write_text("not a mesh")
    cap = open_capture(d, up="Z")          # formats of different conventions: say the axis
    assert cap.frames == [2, 3, 10]
    assert cap.name(0).endswith("s1_f2.obj")
    assert open_capture(d, up="Z", frames="3:10").frames == [3, 10]
    assert open_capture(d, up="Z", frames=(None, 3)).frames == [2, 3]
    assert open_capture(d, up="Z", frames=[10]).frames == [10]
    m = cap.load(2)
    assert m.is_watertight and m.volume > 0


def test_duplicate_frame_is_error(tmp_path):
    d = _write(tmp_path / "dup", ["a_0001.ply", "b_001.obj"])
    with pytest.raises(InputError, match="frame 1 also given by"):
        open_capture(d)


@pytest.mark.parametrize("content,problem", [(b"", "empty"), (b"ply\ngarbage\x00\x01", "cannot read")])
def test_corrupt_or_empty_file_names_it(tmp_path, content, problem):
    d = _write(tmp_path / "bad", ["f_0001.ply"])
    (d / "f_0002.ply").write_bytes(content)
    cap = open_capture(d)
    cap.load(0)
    with pytest.raises(InputError) as e:
        cap.load(1)
    msg = str(e.value)
    assert "f_0002.ply" in msg and "\n" not in msg and e.value.exit_status == 2
    assert problem in msg or "no triangles" in msg


def test_missing_paths_and_options(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_capture(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no mesh files"):
        open_capture(tmp_path / "empty")
    d = _write(tmp_path / "ok", ["x1.ply"])
    with pytest.raises(InputError, match="--up"):
        open_capture(d, up="X")
    with pytest.raises(InputError, match="--frames"):
        open_capture(d, frames="5:9")
    with pytest.raises(InputError, match="--frames"):
        parse_frames("a-b")


def test_y_up_and_scale(tmp_path):
    d = tmp_path / "y"
    d.mkdir()
    # Tall along +Y in the file (a Y-up exporter's standing body).
    trimesh.creation.box(extents=[0.2, 1.7, 0.3]).apply_translation([0, 0.85, 0.1]).export(d / "f1.ply")
    m = open_capture(d, up="Y", scale=100.0).load(0)
    ext = m.extents
    assert ext[2] == pytest.approx(170.0) and ext[1] == pytest.approx(30.0)
    assert m.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)
    assert m.bounds[:, 1].mean() == pytest.approx(-10.0)  # +Z in the file is -Y in Z-up


def test_fingerprint_follows_content_and_options(tmp_path):
    d = _write(tmp_path / "fp", ["f1.ply", "f2.ply"])
    cap = open_capture(d)
    a, b = cap.fingerprint(0), cap.fingerprint(1)
    assert a != b and a == open_capture(d).fingerprint(0)
    assert open_capture(d, scale=2.0).fingerprint(0) != a
    _box(5).export(d / "f1.ply")
    assert open_capture(d).fingerprint(0) != a


def test_pickles_as_paths(tmp_path):
    d = _write(tmp_path / "pk", ["f1.ply", "f2.ply"])
    cap = open_capture(d, up="Y")
    data = pickle.dumps(cap)
    assert len(data) < 2000
    back = pickle.loads(data)
    assert back.frames == cap.frames and np.allclose(back.load(1).vertices, cap.load(1).vertices)


def test_arrays_capture():
    boxes = [_box(i) for i in range(3)]
    cap = MeshArraysCapture([5, 3, 4], [b.vertices for b in boxes], [b.faces for b in boxes],
                            names=["five", "three", "four"])
    assert cap.frames == [3, 4, 5] and cap.name(0) == "three"
    assert cap.load(0).extents[2] == pytest.approx(1.1)
    assert cap.fingerprint(0) != cap.fingerprint(1)
    assert pickle.loads(pickle.dumps(cap)).fingerprint(2) == cap.fingerprint(2)
    with pytest.raises(InputError, match="duplicate"):
        MeshArraysCapture([1, 1], [boxes[0].vertices] * 2, [boxes[0].faces] * 2)
    bad = MeshArraysCapture([1], [boxes[0].vertices], [boxes[0].faces + 100], names=["broken"])
    with pytest.raises(InputError, match="broken: face indices"):
        bad.load(0)


def test_repair_or_reject_and_budget(tmp_path):
    d = tmp_path / "rep"
    d.mkdir()
    sphere = trimesh.creation.icosphere(5)
    speck = trimesh.creation.icosphere(1, radius=0.05).apply_translation([3, 0, 0])
    holed = sphere.copy()
    holed.update_faces(np.flatnonzero(~np.any(holed.faces == 7, axis=1)))
    trimesh.util.concatenate([holed, speck]).export(d / "f1.ply")
    cap = open_capture(d, vertex_budget=2000)
    m = cap.load(0)
    assert m.is_watertight and len(m.vertices) <= 2000
    assert m.volume == pytest.approx(sphere.volume, rel=0.03)
    with pytest.raises(InputError, match="f1.ply: the mesh has 2 separate parts"):
        open_capture(d, repair=False).load(0)

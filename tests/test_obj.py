"""Plain OBJ reader (core.capture.obj): exact numbers, and None for what it does not read."""

import numpy as np
import pytest
import trimesh

from core.capture import obj
from core.capture.meshes import open_capture
from core.capture.surface import _basic_cleanup, face_components


def _write(path, text):
    path.write_bytes(text.encode())
    return str(path)


def test_numbers_parse_exactly_as_float():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.normal(0, 1, 500), rng.normal(0, 1e3, 100),
                             [0.0, -0.0, 1.0, -2.5, 123456789012345.0]])
    tokens = [f"{v:.6f}" for v in values] + [f"{v:.9g}" for v in values] + [repr(v) for v in values]
    tokens += ["1e-05", "-3.5E+02", "0.12345678901234567", "7", "-0", ".5", "5."]
    got = obj.parse_numbers(np.frombuffer(" ".join(tokens).encode(), dtype=np.uint8))
    want = np.array([float(t) for t in tokens])
    assert np.array_equal(got, want)
    assert np.array_equal(np.signbit(got), np.signbit(want))


def test_many_long_decimals_take_numpys_parser():
    tokens = [repr(v) for v in np.random.default_rng(1).normal(size=300)]
    got = obj.parse_numbers(np.frombuffer(" ".join(tokens).encode(), dtype=np.uint8))
    assert np.array_equal(got, [float(t) for t in tokens])


@pytest.mark.parametrize("bad", ["1.2.3", "abc", "--1", "1-2", "1e"])
def test_non_numbers_give_none(bad):
    assert obj.parse_numbers(np.frombuffer(f"1 {bad} 2".encode(), dtype=np.uint8)) is None


def test_reads_what_trimesh_reads(tmp_path):
    mesh = trimesh.creation.icosphere(2)
    path = str(tmp_path / "ball_0001.obj")
    mesh.export(path)
    v, f = obj.read_obj(path)
    ref = trimesh.load(path, force="mesh", process=False)
    assert np.array_equal(v, ref.vertices) and np.array_equal(f, ref.faces)


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\n",            # a polygon
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",                  # relative indices
    "v 0 0 0 1\nv 1 0 0 1\nv 0 1 0 1\nf 1 2 3\n",                 # w coordinates
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",                      # index out of range
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\nf 1 2 3\n",                # a line statement
    "# nothing\n",
])
def test_other_files_give_none(tmp_path, text):
    assert obj.read_obj(_write(tmp_path / "m.obj", text)) is None


def test_corners_with_slashes_and_ignored_statements(tmp_path):
    text = ("# exported\nmtllib m.mtl\no thing\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
            "vt 0 0\nvn 0 0 1\ns off\nusemtl skin\n"
            "f 1/1/1 2/1/1 3/1/1\nf 1//1 3//1 4//1\nf 1/1 4/1 2/1\nf 2 4 3\n")
    v, f = obj.read_obj(_write(tmp_path / "m.obj", text))
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]


def test_capture_reads_plain_and_falls_back(tmp_path):
    box = trimesh.creation.box()
    lines = "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in box.vertices)
    plain = lines + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in box.faces)
    # the same box with negative (relative) indices: read by trimesh
    n = len(box.vertices)
    relative = lines + "".join(f"f {a - n} {b - n} {c - n}\n" for a, b, c in box.faces)
    _write(tmp_path / "box_0001.obj", plain)
    _write(tmp_path / "box_0002.obj", relative)
    cap = open_capture(tmp_path)
    a, b = cap.load(0), cap.load(1)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert a.is_watertight


def test_face_components_counts_the_parts():
    two = trimesh.util.concatenate([trimesh.creation.box(),
                                    trimesh.creation.box().apply_translation([3, 0, 0])])
    one = _basic_cleanup(trimesh.creation.icosphere(2))
    assert face_components(_basic_cleanup(two)) == len(_basic_cleanup(two).split(
        only_watertight=False)) == 2
    assert face_components(one) == 1

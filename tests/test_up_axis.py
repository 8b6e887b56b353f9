"""Up axis of mesh captures: the format's convention by default, and detection (``--up auto``)."""

import numpy as np
import pytest
import trimesh

from core.capture.meshes import detect_up, open_capture, resolve_up
from core.errors import InputError
from core.synthetic import body
from core.synthetic.captures import walk

BONES = [(j, p) for j, p in enumerate(body.FK_PARENTS) if p is not None]


def _points(pose, radius=0.04, per_bone=60, seed=0):
    """A crude surface: points on tubes round every bone of a pose (Z-up metres)."""
    rng = np.random.default_rng(seed)
    out = []
    for j, parent in BONES:
        a, b = pose[body.J[parent]], pose[j]
        t = rng.uniform(0, 1, per_bone)[:, None]
        ring = rng.normal(size=(per_bone, 3))
        ring /= np.linalg.norm(ring, axis=1, keepdims=True)
        out.append(a + t * (b - a) + radius * ring)
    pts = np.concatenate(out)
    pts[:, 2] -= pts[:, 2].min() if pose is None else 0.0
    return pts


def _walk_frames(n=10):
    motion = walk(frames=40)
    return [_points(p, seed=k) for k, p in enumerate(motion.positions[::40 // n])]


def _rotate(frames, matrix):
    return [f @ np.asarray(matrix, dtype=float).T for f in frames]


# Z-up metres -> file axes of a Y-up exporter: (x, y, z) -> (x, z, -y) (inverse of convert_up).
TO_Y_UP = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
# A standing body turned so that its up is the file's +X (neither Y nor Z converts it).
TO_X_UP = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]


def test_walk_is_detected_z_up_and_y_up():
    frames = _walk_frames()
    axis, note = detect_up(frames)
    assert axis == "Z" and note.startswith("up axis Z (auto")
    axis, note = detect_up(_rotate(frames, TO_Y_UP))
    assert axis == "Y" and "long axis" not in note


# Lying on the back along X: the body's up becomes +X (head toward +X), its front faces +Z.
ON_BACK = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
# Lying on the right side along X, legs walking in the air.
ON_SIDE = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]


def _on_floor(frames):
    return [f - [0.0, 0.0, f[:, 2].min()] for f in frames]


def test_body_lying_on_its_back_along_x_is_found_by_its_floor_and_said_so():
    """The whole back touches the floor: Z (or Y in a Y-up file), and the note says the body's
    long axis is X."""
    rest = body.rest_pose(1.75)
    frames = _on_floor(_rotate([_points(rest, seed=k) for k in range(6)], ON_BACK))
    axis, note = detect_up(frames)
    assert axis == "Z"
    assert "long axis is X" in note and "lies along X" in note
    axis, note = detect_up(_rotate(frames, TO_Y_UP))
    assert axis == "Y" and "long axis is X" in note


def test_body_lying_on_its_side_and_moving_is_refused_not_guessed():
    """Walking legs of a body lying along X make X as floor-like as Z: auto says it cannot tell."""
    frames = _on_floor(_rotate(_walk_frames(), ON_SIDE))
    with pytest.raises(InputError, match="long axis is X"):
        detect_up(frames, source="side.obj")


def test_body_standing_along_x_is_refused_not_guessed():
    with pytest.raises(InputError, match=r"--up auto: .*give --up Y or --up Z"):
        detect_up(_rotate(_walk_frames(), TO_X_UP), source="lying.obj")


def test_static_capture_without_evidence_is_refused():
    ball = trimesh.creation.icosphere(subdivisions=3).vertices
    with pytest.raises(InputError, match="cannot tell the up axis"):
        detect_up([ball] * 4)


def _write(folder, suffix, vertices_list):
    folder.mkdir()
    for k, v in enumerate(vertices_list):
        hull = trimesh.Trimesh(vertices=v).convex_hull
        hull.export(folder / f"f{k + 1}{suffix}")
    return folder


def test_default_follows_the_format_and_auto_reads_the_files(tmp_path):
    frames = _walk_frames(6)
    y_files = _write(tmp_path / "obj", ".obj", _rotate(frames, TO_Y_UP))
    z_files = _write(tmp_path / "ply", ".ply", frames)
    obj, ply = open_capture(y_files), open_capture(z_files)
    assert obj.up == "Y" and "OBJ files are Y-up" in obj.up_note
    assert ply.up == "Z" and "PLY files are Z-up" in ply.up_note
    # Converted, the OBJ body stands on z = 0 with its head up.
    mesh = obj.load(0)
    assert mesh.extents[2] > 2 * max(mesh.extents[:2])
    assert open_capture(y_files, up="auto").up == "Y"
    assert open_capture(z_files, up="AUTO").up == "Z"
    assert open_capture(y_files, up="z").up_note == "up axis Z (given)"
    (z_files / "f9.obj").write_bytes((y_files / "f1.obj").read_bytes())
    with pytest.raises(InputError, match="different up axes"):
        resolve_up(sorted(str(p) for p in z_files.iterdir()), "file")
    with pytest.raises(InputError, match="--up"):
        open_capture(y_files, up="X")


def test_pipeline_logs_the_chosen_axis_first(tmp_path):
    from core.pipeline import PipelineOptions, iter_pipeline
    folder = _write(tmp_path / "obj", ".obj", _rotate(_walk_frames(6), TO_Y_UP))
    first = next(iter_pipeline(PipelineOptions(source=str(folder), up="auto", jobs=1)))
    assert first.message.startswith("up axis Y (auto")
    first = next(iter_pipeline(PipelineOptions(source=str(folder), jobs=1)))
    assert first.message == "up axis Y: OBJ files are Y-up (as Blender's importer reads them)"

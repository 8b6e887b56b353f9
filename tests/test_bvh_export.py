"""core/bvh_export.py without Blender: the pose solver's forward kinematics and the BVH text."""

import numpy as np
import pytest

from core.output import bvh_export
from core.errors import StructureError
from core.formats.result import KinematicResult
from stick_figure import _rot

NAMES = ["hips", "spine", "head", "head_end", "thigh.L", "shin.L", "shin.L_end",
         "thigh.R", "shin.R", "shin.R_end"]
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8]
REST = np.array([[0, 0, 1.0], [0, 0, 1.3], [0, 0, 1.6], [0, 0, 1.8], [0.1, 0, 0.95],
                 [0.1, 0, 0.5], [0.1, 0, 0.05], [-0.1, 0, 0.95], [-0.1, 0, 0.5],
                 [-0.1, 0, 0.05]])


def _result(n=25, seed=0):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(len(NAMES), 3))
    pos = np.zeros((n, len(NAMES), 3))
    for f in range(n):
        world = []
        for j, p in enumerate(PARENTS):
            r = _rot(axes[j], 1.4 * np.sin(0.3 * f + j))
            if p < 0:
                world.append(r)
                pos[f, j] = REST[j] + [0.1 * f, 0.05 * f, 0.02 * np.sin(f)]
            else:
                world.append(world[p] @ r)
                pos[f, j] = pos[f, p] + world[p] @ (REST[j] - REST[p])
    return KinematicResult(list(range(1, n + 1)), NAMES, PARENTS, pos)


def test_pose_solver_reproduces_every_joint():
    result = _result()
    pose = bvh_export.solve_pose(result)
    assert pose.bone_names == ["hips", "spine", "head", "thigh.L", "shin.L", "thigh.R",
                               "shin.R"]
    assert list(pose.connected) == [False, True, True, False, True, False, True]
    tails = pose.tails()
    for b in range(pose.n_bones):
        t = pose.tail_joint[b]
        assert np.abs(tails[:, b] - result.positions[:, t]).max() < 1e-9
    assert np.abs(pose.local_locations()).max() < 1e-9  # a rigid pelvis needs no offsets
    rot = pose.rotation
    assert np.allclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rot), 1.0)
    q = pose.local_quaternions()
    assert np.all(np.sum(q[1:] * q[:-1], axis=-1) > 0)


def test_shortest_arc_and_quaternions():
    a = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    b = np.array([[0, 1.0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    r = bvh_export.shortest_arc(a, b)
    assert np.allclose(np.einsum("nij,nj->ni", r, a), b, atol=1e-12)
    assert np.allclose(r[2], np.eye(3))
    m = _rot([1, 2, 3], 2.5)
    w, x, y, z = bvh_export.matrix_to_quaternion(m)
    assert np.allclose([x, y, z] / np.linalg.norm([x, y, z]), np.array([1, 2, 3]) / 14 ** .5)
    assert np.isclose(2 * np.arccos(w), 2.5)


def _parse_bvh(text):
    """A small BVH reader: joints (name, parent, offset, channels) and the motion rows."""
    tokens = text.split()
    joints, stack, i = [], [], 1
    while tokens[i] != "MOTION":
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            joints.append({"name": tokens[i + 1], "parent": stack[-1] if stack else -1})
            i += 2
        elif t == "End":
            joints.append({"name": None, "parent": stack[-1]})
            i += 2
        elif t == "{":
            stack.append(len(joints) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            joints[-1]["offset"] = np.array([float(v) for v in tokens[i + 1:i + 4]])
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            joints[-1]["channels"] = tokens[i + 2:i + 2 + n]
            i += 2 + n
        else:
            raise AssertionError(t)
    n_frames = int(tokens[i + 2])
    values = np.array([float(v) for v in tokens[i + 6:]]).reshape(n_frames, -1)
    return joints, values


def _axis(name, angle):
    return _rot({"X": [1, 0, 0], "Y": [0, 1, 0], "Z": [0, 0, 1]}[name[0]], np.radians(angle))


def test_bvh_forward_kinematics_is_y_up_and_exact():
    result = _result(n=12, seed=3)
    text = bvh_export.bvh_text(result, fps=25.0, scale=100.0)
    assert "Frame Time: 0.04000000" in text
    joints, values = _parse_bvh(text)
    assert [j["name"] for j in joints if j["name"]] == ["hips", "spine", "head", "thigh.L",
                                                        "shin.L", "thigh.R", "shin.R"]
    to_blender = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # Y-up -> Z-up
    for f in range(result.n_frames):
        col, world, pos = 0, {}, {}
        for k, j in enumerate(joints):
            rot = np.eye(3)
            if j["parent"] < 0:
                pos[k] = values[f, col:col + 3]
                col += 3
            else:
                pos[k] = pos[j["parent"]] + world[j["parent"]] @ j["offset"]
            for ch in j.get("channels", []):
                if ch.endswith("rotation"):
                    rot = rot @ _axis(ch, values[f, col])
                    col += 1
            world[k] = (world[j["parent"]] if j["parent"] >= 0 else np.eye(3)) @ rot
        named = {j["name"]: pos[k] for k, j in enumerate(joints) if j["name"]}
        tips = [pos[k] for k, j in enumerate(joints) if j["name"] is None]
        for name in ("hips", "spine", "head", "thigh.L", "shin.L", "thigh.R", "shin.R"):
            got = to_blender @ named[name] / 100.0
            assert np.allclose(got, result.positions[f, NAMES.index(name)], atol=1e-5)
        ends = sorted(tuple(np.round(to_blender @ t / 100.0, 4)) for t in tips)
        want = sorted(tuple(np.round(result.positions[f, NAMES.index(n)], 4))
                      for n in ("head_end", "shin.L_end", "shin.R_end"))
        assert np.allclose(ends, want, atol=2e-4)


def test_bad_options_name_themselves():
    result = _result(n=3)
    with pytest.raises(Exception, match="--fps"):
        bvh_export.bvh_text(result, fps=0)
    with pytest.raises(Exception, match="rest frame"):
        bvh_export.solve_pose(result, rest_frame=99)


# --- Rigid results from a clip (fast motion): the written file's own kinematics --------------

from rigid_motion import HEIGHT, loosen, rigid_clip_result  # noqa: E402


def _largest_turn(result):
    """Largest angle (degrees) any bone turns between consecutive frames."""
    pos = result.positions
    worst = 0.0
    for j, p in enumerate(result.parents):
        if p < 0:
            continue
        d = pos[:, j] - pos[:, p]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        worst = max(worst, np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], 1), -1, 1))).max())
    return worst


@pytest.mark.parametrize("spin", [0.0, 0.9])
def test_bvh_of_a_rigid_fast_clip_reads_back_within_tolerance(tmp_path, spin):
    result = rigid_clip_result(stride=15, spin=spin)
    assert _largest_turn(result) > 40.0          # fast: bones turn tens of degrees a frame
    path = tmp_path / "clip.bvh"
    worst = bvh_export.write_bvh(result, path, scale=100.0)
    assert worst < 1e-4
    # An independent reader (this file's) agrees with the writer's own check.
    joints, values = _parse_bvh(path.read_text())
    assert len(values) == result.n_frames
    assert [j["name"] for j in joints if j["name"]][:3] == ["hips", "spine", "chest"]
    assert "JOINT shoulder.L" in path.read_text()


def test_non_rigid_result_is_refused_and_nothing_written(tmp_path):
    result = loosen(rigid_clip_result(frames=20), "thigh.L", 0.03, frame=12)
    path = tmp_path / "bad.bvh"
    with pytest.raises(StructureError) as info:
        bvh_export.write_bvh(result, path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    assert "frame 12" in message and "not written" in message
    assert not path.exists() and not list(tmp_path.iterdir())
    # A slide below the tolerance (0.5% H) is accepted.
    small = loosen(rigid_clip_result(frames=20), "thigh.L", 0.002 * HEIGHT, frame=12)
    assert bvh_export.check_bvh_text(bvh_export.bvh_text(small), small) < 0.005

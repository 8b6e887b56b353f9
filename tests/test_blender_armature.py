"""The armature writer (operators/armature.py) and the pose solver it shares with the BVH writer."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402  (loads the repository as the ``reebrig`` package)
from core.formats.result import KinematicResult  # noqa: E402

NAMES = ["hips", "spine", "chest", "neck", "head", "head_end",
         "thigh.L", "shin.L", "foot.L", "toe.L", "thigh.R", "shin.R", "foot.R", "toe.R",
         "upper_arm.L", "forearm.L", "hand.L", "hand.L_end",
         "upper_arm.R", "forearm.R", "hand.R", "hand.R_end"]
PARENTS = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 0, 10, 11, 12, 2, 14, 15, 16, 2, 18, 19, 20]
REST = np.array([
    [0, 0, 1.0], [0, 0.01, 1.12], [0, 0.0, 1.32], [0, 0, 1.5], [0, 0, 1.58], [0, 0, 1.75],
    [0.1, 0, 0.95], [0.1, -0.01, 0.52], [0.1, 0.02, 0.08], [0.1, -0.13, 0.02],
    [-0.1, 0, 0.95], [-0.1, -0.01, 0.52], [-0.1, 0.02, 0.08], [-0.1, -0.13, 0.02],
    [0.2, 0, 1.45], [0.47, 0, 1.44], [0.72, 0, 1.44], [0.9, 0, 1.44],
    [-0.2, 0, 1.45], [-0.47, 0, 1.44], [-0.72, 0, 1.44], [-0.9, 0, 1.44]])
HEIGHT = 1.75


def _rotvec_to_matrix(v):
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def walking_result(n_frames=48, seed=0, big=False):
    """Forward kinematics of a rigid 22-joint skeleton with smooth random joint rotations."""
    rng = np.random.default_rng(seed)
    amp = rng.normal(size=(len(NAMES), 3)) * (1.2 if big else 0.5)
    phase = rng.uniform(0, 2 * np.pi, size=len(NAMES))
    t = np.linspace(0, 2 * np.pi, n_frames)
    pos = np.zeros((n_frames, len(NAMES), 3))
    for f in range(n_frames):
        world = []
        for j, p in enumerate(PARENTS):
            r = _rotvec_to_matrix(amp[j] * (np.sin(t[f] + phase[j]) - np.sin(phase[j])))
            if p < 0:
                world.append(r)
                pos[f, j] = REST[j] + [0.3 * np.sin(t[f]), 0.8 * t[f], 0.04 * np.cos(2 * t[f])]
            else:
                world.append(world[p] @ r)
                pos[f, j] = pos[f, p] + world[p] @ (REST[j] - REST[p])
    return KinematicResult(frames=list(range(10, 10 + n_frames)), joint_names=NAMES,
                           parents=PARENTS, positions=pos,
                           intervals=[{"start": 10, "end": 9 + n_frames, "coherent": True}])


@pytest.fixture
def clean_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy.context
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _armature_module():
    from importlib import import_module
    return import_module(batch.package().__name__ + ".operators.armature")


def test_armature_joints_match_result_on_every_frame(clean_scene):
    armature = _armature_module()
    result = walking_result()
    obj = armature.build_armature(clean_scene, result, name="Walker")
    got = armature.joint_positions(clean_scene, obj, result)
    err = np.linalg.norm(got - result.positions, axis=2)
    assert np.isfinite(err).all()
    assert err.max() < 0.005 * HEIGHT, err.max()
    # Hierarchy and names come from the result; a root bone lies on the floor under the pelvis.
    bones = obj.data.bones
    assert bones["hips"].parent.name == "root"
    assert bones["shin.L"].parent.name == "thigh.L" and bones["shin.L"].use_connect
    assert bones["upper_arm.R"].parent.name == "chest"
    root = bones["root"]
    rest = result.rest_positions()
    assert abs(root.head_local[2] - rest[:, 2].min()) < 1e-6
    assert np.allclose(root.head_local[:2], rest[0, :2], atol=1e-6)
    assert abs(root.tail_local[2] - root.head_local[2]) < 1e-6


def test_keys_are_bulk_quaternions_without_flips(clean_scene):
    armature = _armature_module()
    result = walking_result(n_frames=40, seed=3, big=True)
    obj = armature.build_armature(clean_scene, result, name="Flips")
    from bpy_extras import anim_utils
    bag = anim_utils.animdata_get_channelbag_for_assigned_slot(obj.animation_data)
    quats = {}
    for curve in bag.fcurves:
        assert len(curve.keyframe_points) == result.n_frames
        if curve.data_path.endswith("rotation_quaternion"):
            co = np.empty(2 * result.n_frames)
            curve.keyframe_points.foreach_get("co", co)
            assert np.array_equal(co[0::2], np.asarray(result.frames, dtype=float))
            quats.setdefault(curve.data_path, [None] * 4)[curve.array_index] = co[1::2]
    assert len(quats) == len(obj.data.bones) - 1  # every bone but the root
    for path, comps in quats.items():
        q = np.stack(comps, axis=1)
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-4)
        dots = np.sum(q[1:] * q[:-1], axis=1)
        assert dots.min() > 0.0, path  # consecutive keys on the same hemisphere: no flip
    locs = [c.data_path for c in bag.fcurves if c.data_path.endswith("location")]
    assert locs == ['pose.bones["root"].location'] * 3
    # Large rotations still land every joint.
    got = armature.joint_positions(clean_scene, obj, result)
    assert np.abs(got - result.positions).max() < 0.005 * HEIGHT


def test_consistent_rolls_and_twist(clean_scene):
    armature = _armature_module()
    result = walking_result(n_frames=12, seed=1)
    obj = armature.build_armature(clean_scene, result, name="Rolls")
    bones = obj.data.bones
    # Mirror bones get mirror rolls: their Z axes point forward (-Y) on both sides.
    for side in ("L", "R"):
        z = np.array(bones[f"shin.{side}"].matrix_local)[:3, 2]
        assert z[1] < -0.9, (side, z)
    # With observed twist, each bone's Z axis follows it on every frame.
    pose_mod = __import__("core.output.bvh_export", fromlist=["solve_pose"])
    pose = pose_mod.solve_pose(result)
    twist = np.zeros_like(result.positions)
    twist[:] = [0.0, -1.0, 0.0]
    frames_rot = pose.rotation  # world rotations of the no-twist solution
    for b, j in enumerate(pose.head_joint):
        twist[:, j] = frames_rot[:, b] @ pose.rest_matrix[b][:, 2] @ np.array(
            [[1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    spin = 0.7
    j = NAMES.index("forearm.L")
    b = list(pose.head_joint).index(j)
    axis = pose.rotation[:, b] @ pose.rest_matrix[b][:, 1]
    t0 = twist[:, j]
    twist[:, j] = (t0 * np.cos(spin) + np.cross(axis, t0) * np.sin(spin))
    result.extras["twist"] = twist
    obj2 = armature.build_armature(clean_scene, result, name="Twisted")
    clean_scene.scene.frame_set(result.frames[5])
    pb = obj2.pose.bones["forearm.L"]
    z_axis = np.array(pb.matrix)[:3, 2]
    assert np.dot(z_axis, twist[5, j]) > 0.99
    got = armature.joint_positions(clean_scene, obj2, result)
    assert np.abs(got - result.positions).max() < 0.005 * HEIGHT

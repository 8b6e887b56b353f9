"""Synthetic captures: body meshes, contact flags, motions, ground_truth.json (core.synthetic.captures)."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from core.synthetic import body as B
from core.synthetic import captures as S
from core.errors import InputError
from core.formats.ground_truth import read_ground_truth

S_BVH = Path(__file__).parent / "data" / "cmu_131_01.bvh"


@pytest.fixture(scope="module")
def meshes():
    out = {}
    for name, height in (("rest", 1.75), ("tpose", 1.75), ("small", 1.2)):
        pose = B.t_pose(height) if name == "tpose" else B.rest_pose(height)
        b = B.Body(height)
        out[name] = (b, pose, b.mesh(pose))
    return out


@pytest.mark.parametrize("name", ["rest", "tpose", "small"])
def test_mesh_watertight_at_requested_height(meshes, name):
    b, pose, m = meshes[name]
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert len(m.split(only_watertight=False)) == 1
    lo, hi = m.bounds
    assert hi[2] - lo[2] == pytest.approx(b.height, abs=b.voxel)
    assert lo[2] == pytest.approx(0.0, abs=b.voxel)
    assert 8_000 <= len(m.vertices) <= 30_000
    # volume of a slim human (about 55 l at 1.75 m), scaling with H^3
    assert 0.007 < m.volume / b.height ** 3 < 0.016


def test_extremities_are_surface_tips(meshes):
    b, pose, m = meshes["tpose"]
    ext = b.extremities(pose)
    assert set(ext) == {"head", "hand.L", "hand.R", "foot.L", "foot.R"}
    tree = cKDTree(m.vertices)
    for k, p in ext.items():
        assert tree.query(p)[0] < b.voxel, k  # on the mesh surface
        assert abs(b.sdf(p[None], pose)[0]) < 1e-6, k  # on the model's surface
    assert ext["head"][2] == pytest.approx(m.bounds[1, 2], abs=b.voxel)
    assert ext["hand.L"][0] == pytest.approx(m.bounds[1, 0], abs=b.voxel)
    assert ext["hand.R"][0] == pytest.approx(m.bounds[0, 0], abs=b.voxel)


def test_arms_leave_a_gap_to_the_torso(meshes):
    """Hanging slightly abducted, the arms stay >= 2 voxels from the torso (SDF >= 1 voxel
    half-way between them) at every height from the waist to the armpit."""
    b, pose, _ = meshes["rest"]
    H = b.height
    for z in np.linspace(0.60, 0.74, 8) * H:
        for side in (1.0, -1.0):
            x = side * np.linspace(0.0, 0.2 * H, 400)
            pts = np.c_[x, np.zeros_like(x), np.full_like(x, z)]
            d = b.sdf(pts, pose)
            assert d.min() < 0 and d.max() >= 0.95 * b.voxel, z


def test_contact_false_in_rest_and_t_pose(meshes):
    for name in ("rest", "tpose", "small"):
        b, pose, _ = meshes[name]
        assert not b.contact(pose), (name, b.contact_pairs(pose))


def _hand_on_hip_pose(height=1.75):
    pose = B.rest_pose(height)
    J = B.J
    for side, sx in (("L", 1.0), ("R", -1.0)):
        target = np.array([sx * 0.100, 0.0, 0.63]) * height
        l1 = np.linalg.norm(pose[J[f"forearm.{side}"]] - pose[J[f"upper_arm.{side}"]])
        l2 = np.linalg.norm(pose[J[f"hand.{side}"]] - pose[J[f"forearm.{side}"]])
        l3 = np.linalg.norm(pose[J[f"hand.{side}_end"]] - pose[J[f"hand.{side}"]])
        elbow, wrist = S.two_bone_ik(pose[J[f"upper_arm.{side}"]], target, l1, l2,
                                     [sx, 0.5, 0.0])
        pose[J[f"forearm.{side}"]], pose[J[f"hand.{side}"]] = elbow[0], wrist[0]
        pose[J[f"hand.{side}_end"]] = wrist[0] + l3 * np.array([sx * 0.05, 0, -1]) / 1.00125
    return pose


def test_contact_true_with_hands_on_hips():
    b = B.Body(1.75)
    pose = _hand_on_hip_pose()
    pairs = b.contact_pairs(pose)
    assert b.contact(pose)
    assert any("hand.L" in p for p in pairs) and any("hand.R" in p for p in pairs)
    # the same arm pulled 5 cm away from the hip is not in contact
    away = pose.copy()
    for s, sx in (("L", 1.0), ("R", -1.0)):
        for j in (f"forearm.{s}", f"hand.{s}", f"hand.{s}_end"):
            away[B.J[j]] += [sx * 0.05, 0.0, 0.0]
    assert not b.contact(away), b.contact_pairs(away)


def test_two_bone_ik_reaches_and_keeps_lengths():
    rng = np.random.default_rng(1)
    S0 = rng.normal(size=(50, 3))
    T = S0 + rng.normal(size=(50, 3)) * 0.2
    elbow, wrist = S.two_bone_ik(S0, T, 0.3, 0.25, rng.normal(size=(50, 3)))
    np.testing.assert_allclose(np.linalg.norm(elbow - S0, axis=1), 0.3, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(wrist - elbow, axis=1), 0.25, rtol=1e-9)
    reach = (np.linalg.norm(T - S0, axis=1) > 0.051) & (np.linalg.norm(T - S0, axis=1) < 0.549)
    np.testing.assert_allclose(wrist[reach], T[reach], atol=1e-9)


@pytest.mark.parametrize("make", [S.walk, S.arm_swing, S.self_contact])
def test_procedural_motions_keep_bone_lengths(make):
    m = make(frames=24, fps=24.0, height=1.6)
    assert m.positions.shape == (24, len(B.JOINTS), 3) and m.fps == 24.0
    for j, p in enumerate(B.FK_PARENTS):
        if p is None:
            continue
        L = np.linalg.norm(m.positions[:, j] - m.positions[:, B.J[p]], axis=1)
        assert np.ptp(L) < 1e-9 * 1.6, B.JOINTS[j]
    soles = B.sole_heights(m.positions, 1.6)
    np.testing.assert_allclose(soles, 0.0, atol=1e-6)  # standing on the floor
    assert m.positions[:, B.J["head_end"], 2].max() <= 1.6 + 1e-6


def test_walk_moves_forward_without_contact():
    m = S.walk()
    assert len(m) == 60 and m.fps == 30.0
    hips = m.positions[:, B.J["hips"]]
    assert hips[-1, 1] - hips[0, 1] < -1.5  # walks towards -Y, the way it faces
    np.testing.assert_allclose(hips[:, :2].mean(axis=0), 0.0, atol=1e-9)
    b = B.Body(m.height)
    flags = [b.contact(p) for p in m.positions]
    assert sum(flags) <= 2
    # the feet alternate: each foot is sometimes lifted well off the floor
    for s in ("L", "R"):
        assert m.positions[:, B.J[f"foot.{s}"], 2].max() > 0.1


def test_arm_swing_reaches_about_90_degrees():
    m = S.arm_swing()
    up = m.positions[:, B.J["forearm.L"]] - m.positions[:, B.J["upper_arm.L"]]
    angle = np.degrees(np.arccos(-up[:, 2] / np.linalg.norm(up, axis=1)))
    assert 80 <= angle.max() <= 100
    b = B.Body(m.height)
    assert not any(b.contact(p) for p in m.positions[::3])


def test_self_contact_has_contact_frames():
    m = S.self_contact()
    b = B.Body(m.height)
    flags = np.array([b.contact(p) for p in m.positions])
    assert not flags[0] and not flags[-1]
    n = len(m)
    # both holds: hands on the hips (about 18-32 %) and on the head (52-66 %)
    assert flags[int(0.20 * n):int(0.30 * n)].all()
    assert flags[int(0.54 * n):int(0.64 * n)].all()
    pairs = {p for q in m.positions[int(0.55 * n):int(0.62 * n)] for p in b.contact_pairs(q)}
    assert ("hand.L", "head") in pairs and ("hand.R", "head") in pairs


def test_write_capture_and_round_trip(tmp_path):
    m = S.walk(frames=3)
    seen = []
    summary = S.write_capture(tmp_path / "cap", m, progress=lambda d, t: seen.append((d, t)))
    assert seen[-1] == (3, 3) and summary.watertight and summary.frames == [1, 2, 3]
    files = sorted(p.name for p in (tmp_path / "cap" / "meshes").iterdir())
    assert files == ["frame_0001.ply", "frame_0002.ply", "frame_0003.ply"]
    mesh = trimesh.load(tmp_path / "cap" / "meshes" / "frame_0002.ply", process=False)
    assert mesh.is_watertight and len(mesh.vertices) == summary.vertices[1]
    gt = read_ground_truth(tmp_path / "cap" / "ground_truth.json")
    assert gt.joint_names == B.SCORED and gt.parents == B.SCORED_PARENTS
    assert gt.frames == [1, 2, 3] and gt.height == 1.75
    np.testing.assert_allclose(gt.positions, m.positions[:, :22], atol=2e-6)
    body = B.Body(1.75)
    assert gt.contact.tolist() == [body.contact(p) for p in m.positions]
    assert gt.contact_pairs == [[tuple(q) for q in body.contact_pairs(p)] for p in m.positions]
    raw = json.loads((tmp_path / "cap" / "ground_truth.json").read_text())
    assert [f["mesh_euler"] for f in raw["frames"]] == [2, 2, 2]
    np.testing.assert_allclose(gt.extremities["hand.L"], m.positions[:, B.J["hand.L_end"]],
                               atol=2e-6)
    p = gt.parameters
    assert p["height"] == 1.75 and p["voxel"] == pytest.approx(1.75 / 128)
    assert p["fps"] == 30.0 and p["stride"] == 1 and p["cameras"] == 0
    assert p["image_size"] == 320 and p["motion"] == "walk" and p["frame_count"] == 3
    # the mesh matches the ground-truth joints: joints inside or on the body
    d = body.sdf(gt.positions[1], m.positions[1])
    assert np.all(d < 0.5 * body.voxel)


def test_two_workers_write_the_same_capture(tmp_path):
    m = S.self_contact(frames=4)
    a = S.write_capture(tmp_path / "a", m, voxel=0.02, jobs=1)
    b = S.write_capture(tmp_path / "b", m, voxel=0.02, jobs=2)
    assert a.vertices == b.vertices and a.contact_frames == b.contact_frames
    ga = json.loads((tmp_path / "a" / "ground_truth.json").read_text())
    gb = json.loads((tmp_path / "b" / "ground_truth.json").read_text())
    assert ga["frames"] == gb["frames"] and ga["parameters"]["voxel"] == 0.02
    assert any(f["contact_pairs"] for f in ga["frames"]) == bool(a.contact_frames)


def test_multiview_silhouettes(tmp_path):
    pytest.importorskip("core.capture.silhouette")
    from core.capture.cameras import read_cameras_json
    from core.capture.silhouette import read_silhouette
    m = S.walk(frames=2)
    S.write_capture(tmp_path / "mv", m, voxel=0.03, cameras=3, image_size=96)
    mv = tmp_path / "mv" / "multiview"
    cams = read_cameras_json(mv / "cameras.json")
    assert [c.name for c in cams] == ["cam00", "cam01", "cam02"]
    gt = read_ground_truth(tmp_path / "mv" / "ground_truth.json")
    assert gt.parameters["cameras"] == 3 and gt.parameters["image_size"] == 96
    for c in cams:
        mask = read_silhouette(mv / c.name / "0002.png")
        assert mask.shape == (96, 96) and 0.005 < mask.mean() < 0.5
        # joints inside the body project onto foreground pixels
        for j in ("hips", "chest", "head"):
            u, v = c.project(gt.positions[1, B.SCORED.index(j)][None])[0]
            assert mask[int(v), int(u)], (c.name, j)


def test_bvh_capture_records_stride(tmp_path):
    m = S.bvh_motion(S_BVH, height=1.7, stride=8, start=100, count=2)
    assert m.fps == 15.0 and len(m) == 2
    S.write_capture(tmp_path / "b", m, voxel=0.025)
    gt = read_ground_truth(tmp_path / "b" / "ground_truth.json")
    assert gt.parameters["stride"] == 8 and gt.parameters["fps"] == 15.0
    assert gt.parameters["source"].endswith("cmu_131_01.bvh") and gt.height == 1.7
    with pytest.raises(InputError, match="start frame 5000"):
        S.bvh_motion(S_BVH, start=5000)


def _good_doc():
    return {"format": "reebrig-ground-truth", "version": 1, "height": 1.75, "up": "Z",
            "joints": [{"name": "hips", "parent": None}, {"name": "spine", "parent": "hips"}],
            "frames": [{"frame": 1, "positions": [[0, 0, 1], [0, 0, 1.2]], "contact": False,
                        "extremities": {k: [0, 0, 0] for k in B.EXTREMITIES}}]}


@pytest.mark.parametrize("edit, problem", [
    (lambda d: d.update(format="other"), "format is 'other'"),
    (lambda d: d.update(version=2), "unsupported version 2"),
    (lambda d: d.update(height=-1), "height must be a positive number"),
    (lambda d: d["joints"][1].update(parent="chest"), "parent 'chest' is not an earlier joint"),
    (lambda d: d["frames"][0].update(positions=[[0, 0, 1]]), "frames[0].positions has shape"),
    (lambda d: d["frames"][0].update(contact="no"), "frames[0].contact must be true or false"),
    (lambda d: d["frames"][0]["extremities"].pop("hand.L"), "has no 'hand.L'"),
    (lambda d: d["frames"].append(dict(d["frames"][0])), "frames[1].frame 1 does not increase"),
    (lambda d: d.update(frames=[]), "frames must be a non-empty list"),
    (lambda d: d["frames"][0].update(contact_pairs=[["hand.L"]]), "contact_pairs must be"),
])
def test_read_ground_truth_validation(tmp_path, edit, problem):
    path = tmp_path / "gt.json"
    doc = _good_doc()
    path.write_text(json.dumps(doc))
    gt = read_ground_truth(path)  # the good one reads
    assert gt.positions.shape == (1, 2, 3) and gt.parent_indices() == [-1, 0]
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        read_ground_truth(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and problem in msg and "\n" not in msg


def test_read_ground_truth_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such ground-truth file"):
        read_ground_truth(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="bad.json: not valid JSON"):
        read_ground_truth(tmp_path / "bad.json")


def test_parameter_errors():
    with pytest.raises(InputError, match="frames"):
        S.walk(frames=0)
    with pytest.raises(InputError, match="height"):
        B.Body(-1.0)
    with pytest.raises(InputError, match="cameras"):
        S.write_capture("/nonexistent/x", S.walk(frames=1), cameras=1)


def test_command_line(tmp_path, capsys):
    assert S.main([str(tmp_path / "c"), "--motion", "arm_swing", "--frames", "2",
                   "--voxel", "0.03", "--height", "1.6"]) == 0
    assert "2 frames (H 1.600 m" in capsys.readouterr().out
    gt = read_ground_truth(tmp_path / "c" / "ground_truth.json")
    assert gt.parameters["motion"] == "arm_swing" and gt.height == 1.6
    assert S.main([str(tmp_path / "d"), "--bvh", str(tmp_path / "none.bvh")]) == 2
    err = capsys.readouterr().err
    assert "none.bvh: cannot read" in err and err.count("\n") == 1


def test_contact_flag_agrees_with_mesh_genus():
    """A hand touching the body closes a handle in the surface (genus > 0, Euler number
    < 2); without contact the surface is a sphere (Euler number 2)."""
    m = S.self_contact(frames=30)
    b = B.Body(m.height)
    for i in (0, 7, 10, 17, 24):
        pose = m.positions[i]
        mesh = b.mesh(pose)
        assert mesh.is_watertight
        if b.contact(pose):
            assert mesh.euler_number <= -2, i  # both hands
        else:
            assert mesh.euler_number == 2, i
    assert b.contact(m.positions[7]) and b.contact(m.positions[17])
    assert not b.contact(m.positions[0]) and not b.contact(m.positions[24])

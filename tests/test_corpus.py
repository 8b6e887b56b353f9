"""Body shapes, motions fitted to them, the sized camera ring and the corpus split
(core.synthetic.body, core.synthetic.captures, core.synthetic.corpus)."""

from dataclasses import replace

import numpy as np
import pytest

from core.errors import InputError
from core.synthetic import body as B
from core.synthetic import captures as S
from core.synthetic import corpus as C

SHAPES = list(B.PRESETS.values()) + [B.BodyShape.random(s) for s in (1, 7, 11, 23)]


def _seg(segments, name):
    return next(s for s in segments if s.name == name)


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: s.name)
def test_shape_radii_and_proportions_in_documented_ranges(shape):
    assert shape.out_of_range() == []
    segs = B.segments_for(shape)
    # the radii the body is made of are the shape's
    assert _seg(segs, "upper_arm.L").ra == pytest.approx(shape.upper_arm)
    assert _seg(segs, "thigh.R").ra == pytest.approx(shape.thigh)
    for lo, hi, _ in (B.RANGES["upper_arm"],):
        assert lo <= _seg(segs, "upper_arm.L").ra <= hi
    pelvis, thorax = _seg(segs, "pelvis"), _seg(segs, "thorax")
    assert 2 * (pelvis.ra + pelvis.wa) == pytest.approx(shape.hip_breadth)
    assert 2 * pelvis.ra == pytest.approx(shape.hip_depth)
    assert 2 * (thorax.ra + thorax.wa) == pytest.approx(shape.chest_breadth)
    assert 2 * pelvis.rb == pytest.approx(shape.waist_depth)
    # the limb's other radii follow in proportion and taper towards the tip
    arm = [_seg(segs, f"{n}.L") for n in ("upper_arm", "forearm", "hand")]
    assert arm[0].ra > arm[0].rb >= arm[1].ra > arm[1].rb > arm[2].rb
    # fitted to the procedural arm swing (standing), the skeleton has the shape's spacing,
    # its height H, and arms and legs in the shape's proportion to the canonical ones
    base = S.arm_swing(frames=3)
    m = S.fit_to_body(base, shape)
    p, q = m.positions[0], base.positions[0]
    H = m.height
    width = np.linalg.norm(p[B.J["upper_arm.L"]] - p[B.J["upper_arm.R"]]) / H
    hips = np.linalg.norm(p[B.J["thigh.L"]] - p[B.J["thigh.R"]]) / H
    assert width == pytest.approx(shape.shoulder_width, abs=1e-9)
    assert hips == pytest.approx(shape.hip_width, abs=1e-9)
    assert B.standing_height(p, H, segs) == pytest.approx(H, rel=1e-3)

    def length(x, chain):
        return sum(np.linalg.norm(x[B.J[b]] - x[B.J[a]]) for a, b in zip(chain, chain[1:]))
    arm_chain = ["upper_arm.L", "forearm.L", "hand.L", "hand.L_end"]
    leg_chain = ["thigh.L", "shin.L", "foot.L"]
    ratio = length(p, leg_chain) / length(q, leg_chain)
    assert length(p, arm_chain) / length(q, arm_chain) == pytest.approx(
        shape.arm_scale * ratio / shape.leg_scale, rel=1e-9)
    assert shape.leg_scale > 1 if ratio > 1 + 1e-9 else True
    assert 0.90 < ratio < 1.06


def test_canonical_shape_is_the_canonical_body_bit_for_bit():
    assert B.segments_for(B.CANONICAL) is B.SEGMENTS
    walk = S.walk(frames=5)
    fitted = S.fit_to_body(walk, B.CANONICAL)
    assert np.array_equal(fitted.positions, walk.positions)
    pose = walk.positions[2]
    a, b = B.Body(1.75).mesh(pose), B.Body(1.75, shape=B.CANONICAL).mesh(pose)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_random_shapes_are_seeded_and_differ():
    a, b, c = B.BodyShape.random(5), B.BodyShape.random(5), B.BodyShape.random(6)
    assert a == b and a != c
    assert B.body_shape("random5") == a
    # hip joints far enough apart that the standing thighs part (see BodyShape.random)
    for s in range(40):
        d = B.BodyShape.random(s)
        assert d.out_of_range() == [] and d.hip_width >= 2 * d.thigh + 0.012 - 1e-12
    with pytest.raises(InputError, match="unknown body shape 'fat'"):
        B.body_shape("fat")


def test_fuller_body_has_more_contact_frames():
    walk = S.walk(frames=30)
    counts = {}
    for name in ("slim", "average", "heavy"):
        shape = B.PRESETS[name]
        m = S.fit_to_body(walk, shape)
        body = B.Body(m.height, shape=shape)
        counts[name] = sum(body.contact(p) for p in m.positions)
    assert counts["slim"] < counts["heavy"]
    assert counts["slim"] <= counts["average"] <= counts["heavy"]
    # the heavy arms hanging at the trunk are the contacts
    shape = B.PRESETS["heavy"]
    pairs = B.Body(1.75, shape=shape).contact_pairs(S.fit_to_body(walk, shape).positions[0])
    assert any("upper_arm" in p[0] + p[1] for p in pairs)


def test_contact_uses_the_radii_of_the_body():
    """The same pose and trunk: the average body's arms hang clear of its trunk; with the
    fullest adult upper arms (0.036 H) the same arms touch it."""
    average = B.PRESETS["average"]
    pose = S.fit_to_body(S.arm_swing(frames=3), average).positions[0]
    assert not B.Body(1.75, shape=average).contact(pose)
    full = B.Body(1.75, shape=replace(average, name="full arms", upper_arm=0.036))
    assert _seg(full.segments, "upper_arm.L").ra == 0.036
    pairs = full.contact_pairs(pose)
    assert pairs and all("upper_arm" in p[0] + p[1] for p in pairs)
    assert {p for p in pairs if "upper_arm.L" in p} and {p for p in pairs if "upper_arm.R" in p}


def test_skirt_mesh_is_watertight_and_keeps_the_joints():
    skirt = B.PRESETS["skirt"]
    bare = replace(skirt, name="bare", skirt=None)
    walk = S.walk(frames=12)
    m_skirt, m_bare = S.fit_to_body(walk, skirt), S.fit_to_body(walk, bare)
    assert np.array_equal(m_skirt.positions, m_bare.positions)
    b_skirt, b_bare = B.Body(1.75, shape=skirt), B.Body(1.75, shape=bare)
    for i in (0, 5, 11):
        pose = m_skirt.positions[i]
        assert b_skirt.extremities(pose).keys() == b_bare.extremities(pose).keys()
        mesh = b_skirt.mesh(pose)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert len(mesh.split(only_watertight=False)) == 1
        assert mesh.volume > 1.2 * b_bare.mesh(pose).volume
        # the skirt hides the thighs: a point between the thighs, outside the bare body, is
        # inside the skirted one
        mid = 0.5 * (pose[B.J["thigh.L"]] + pose[B.J["shin.R"]])
        mid = np.array([0.0, mid[1], pose[B.J["hips"], 2] - 0.12 * 1.75])
        assert b_bare.sdf(mid[None], pose)[0] > 0 > b_skirt.sdf(mid[None], pose)[0]
        # the legs inside the skirt are not a self-contact
        assert not any("skirt" in p and ("thigh" in p[0] + p[1]) for p in
                       b_skirt.contact_pairs(pose))


def test_capped_cone_distance():
    a, b = np.zeros(3), np.array([0.0, 0.0, -1.0])
    pts = np.array([[0, 0, 0.5], [0.2, 0, 0], [1.0, 0, -1.0], [0, 0, -0.5], [0, 0, -1.2]])
    d = B.capped_cone_sdf(pts, a, b, 0.2, 0.5)
    np.testing.assert_allclose(d[[0, 1, 2, 4]], [0.5, 0.0, 0.5, 0.2], atol=1e-12)
    assert d[3] < 0


@pytest.mark.parametrize("shape", ["skirt", "heavy"])
def test_camera_ring_keeps_every_silhouette_off_the_border(shape):
    """A walk travelling 2.4 m, with the widest bodies: no silhouette of any frame (every
    third rendered) reaches an image border; the same cameras sized to the first frame's
    joints alone (the old rule's motion box) lose the body at the border."""
    from core.capture.cameras import ring_rig
    from core.capture.silhouette import render_silhouette
    m = S.fit_to_body(S.walk(frames=60), B.PRESETS[shape])
    body = B.Body(m.height, voxel=0.025, shape=m.shape)
    size = C.image_size(m)
    cams, volume = S.motion_ring(m, body, 15, size)
    assert size >= C.MIN_IMAGE and len(cams) == 15
    meshes = [body.mesh(p) for p in m.positions[::3]] + [body.mesh(m.positions[-1])]
    for mesh in meshes:
        assert np.all(mesh.bounds[0] >= volume[0]) and np.all(mesh.bounds[1] <= volume[1])
        for cam in cams:
            assert not S.touches_border(render_silhouette(cam, mesh.vertices, mesh.faces))
    first = m.positions[:1].reshape(-1, 3)
    tight = np.stack([first.min(0) - 0.12 * m.height, first.max(0) + 0.12 * m.height])
    small = ring_rig(15, center=tight.mean(0), radius=cams[0].depth(volume.mean(0))[0],
                     width=size, height=size, volume=tight)
    assert any(S.touches_border(render_silhouette(c, meshes[-1].vertices, meshes[-1].faces))
               for c in small)


def test_write_capture_records_body_and_border(tmp_path):
    m = S.fit_to_body(S.walk(frames=2), B.PRESETS["skirt"])
    summary = S.write_capture(tmp_path / "c", m, voxel=0.03, cameras=3, image_size=96)
    assert summary.border_frames == [] and summary.watertight
    from core.formats.ground_truth import read_ground_truth
    gt = read_ground_truth(tmp_path / "c" / "ground_truth.json")
    assert B.BodyShape.from_dict(gt.parameters["body"]) == B.PRESETS["skirt"]
    np.testing.assert_allclose(gt.positions, m.positions[:, :22], atol=2e-6)


def test_corpus_split():
    names = [c.name for c in C.CASES]
    assert len(names) == len(set(names)) >= 24
    tuning, heldout = C.half("tuning"), C.half("heldout")
    assert set(tuning).isdisjoint(heldout) and set(tuning) | set(heldout) == set(C.CASES)
    assert sorted(C.half("all"), key=str) == sorted(C.CASES, key=str)
    bodies = {h: {c.body for c in C.half(h)} for h in ("tuning", "heldout")}
    motions = {h: {c.motion for c in C.half(h)} for h in ("tuning", "heldout")}
    for a, b in (("tuning", "heldout"), ("heldout", "tuning")):
        assert bodies[a] - bodies[b] and motions[a] - motions[b]
    assert bodies["heldout"] - bodies["tuning"] == set(C.HELDOUT_BODIES)
    assert motions["heldout"] - motions["tuning"] == set(C.HELDOUT_MOTIONS)
    # every held-out case is a pair the tuning half never shows, and each kind is there
    pairs = {(c.body, c.motion) for c in tuning}
    assert all((c.body, c.motion) not in pairs for c in heldout)
    kinds = {(c.body in C.HELDOUT_BODIES, c.motion in C.HELDOUT_MOTIONS) for c in heldout}
    assert kinds == {(True, False), (False, True), (True, True)}
    # every motion and body of the corpus is used, every body is a known shape
    assert {c.motion for c in C.CASES} == set(C.MOTIONS)
    for c in C.CASES:
        assert B.body_shape(c.body).out_of_range() == []


@pytest.mark.parametrize("motion", sorted(C.MOTIONS))
def test_corpus_motions_hold_motion_at_30_fps(motion):
    m = C.base_motion(motion)
    assert m.fps == 30.0
    # the run's clip holds 43 frames at 30 fps; every other case its 60
    assert len(m) == (43 if motion == "cmu_16_56" else C.FRAMES)
    speed = np.linalg.norm(np.diff(m.positions, axis=0), axis=2).mean() * m.fps
    assert speed > 0.3  # metres per second, mean over joints: the window moves
    if motion == "cmu_18_14":  # the window includes the seated part (hips low)
        hips = m.positions[:, B.J["hips"], 2]
        assert hips[-10:].max() < 0.8 * hips[:5].min()


def test_command_line_body(tmp_path, capsys):
    assert S.main([str(tmp_path / "c"), "--motion", "walk", "--frames", "2", "--voxel", "0.03",
                   "--body", "heavy"]) == 0
    from core.formats.ground_truth import read_ground_truth
    gt = read_ground_truth(tmp_path / "c" / "ground_truth.json")
    assert B.BodyShape.from_dict(gt.parameters["body"]) == B.PRESETS["heavy"]
    capsys.readouterr()
    assert S.main([str(tmp_path / "d"), "--body", "fat"]) == 2
    err = capsys.readouterr().err
    assert "unknown body shape 'fat'" in err and err.count("\n") == 1

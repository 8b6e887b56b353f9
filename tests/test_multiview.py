"""Multi-view capture reader: the DESIGN.md directory contract, lazy frames, one-line errors."""

import json
import pickle
import shutil

import numpy as np
import pytest
import trimesh
from PIL import Image

from core.capture.cameras import ring_rig, ring_volume, write_cameras_json
from core.errors import InputError
from core.capture.multiview import MultiViewCapture, frame_number
from core.capture.silhouette import render_silhouette, write_silhouette_png


def _write_capture(root, n_cams=6, frames=(1, 2, 3), size=96, volume=True):
    """Spheres moving along +X, rendered by a small ring rig into the capture contract."""
    cams = ring_rig(n_cams, width=size, height=size)
    write_cameras_json(root / "cameras.json", cams, volume=ring_volume() if volume else None)
    for f in frames:
        s = trimesh.creation.icosphere(3, radius=0.35)
        s.apply_translation((0.1 * f - 0.2, 0.0, 0.9))
        for cam in cams:
            (root / cam.name).mkdir(exist_ok=True)
            write_silhouette_png(root / cam.name / f"{f:04d}.png",
                                 render_silhouette(cam, s.vertices, s.faces))
    return cams


def test_frame_number():
    assert frame_number("0012.png") == 12
    assert frame_number("cam03_take2_0007.png") == 7
    assert frame_number("background.png") is None


def test_reads_frames_lazily_and_carves_each(tmp_path):
    cams = _write_capture(tmp_path)
    cap = MultiViewCapture(tmp_path, resolution=64)
    assert cap.frames == [1, 2, 3] and len(cap) == 3
    assert [c.name for c in cap.cameras] == [c.name for c in cams]
    np.testing.assert_allclose(cap.volume, ring_volume())
    for i, f in enumerate(cap.frames):
        mesh = cap.load(i)
        assert mesh.is_watertight
        centre = mesh.vertices.mean(axis=0)
        np.testing.assert_allclose(centre, [0.1 * f - 0.2, 0.0, 0.9], atol=0.02)
        assert 0.33 < np.linalg.norm(mesh.vertices - centre, axis=1).mean() < 0.42
        assert str(tmp_path) in cap.name(i) and str(f) in cap.name(i)
    # Fingerprints differ per frame and with parameters; stable otherwise.
    assert len({cap.fingerprint(i) for i in range(3)}) == 3
    assert cap.fingerprint(0) == MultiViewCapture(tmp_path, resolution=64).fingerprint(0)
    assert cap.fingerprint(0) != MultiViewCapture(tmp_path, resolution=96).fingerprint(0)
    fine = MultiViewCapture(tmp_path, pitch=0.02)
    assert fine.carve(0).pitch == pytest.approx(0.02)
    assert fine.fingerprint(0) != cap.fingerprint(0)
    # Picklable for a process pool, and the copy works.
    copy = pickle.loads(pickle.dumps(cap))
    assert len(pickle.dumps(cap)) < 20000
    assert copy.fingerprint(1) == cap.fingerprint(1)
    np.testing.assert_allclose(copy.load(1).vertices.mean(axis=0), [0.0, 0.0, 0.9], atol=0.02)


def test_frame_selection_up_scale_and_cone_volume(tmp_path):
    _write_capture(tmp_path, volume=False)
    cap = MultiViewCapture(tmp_path, frames=(2, 3), resolution=64)
    assert cap.frames == [2, 3]
    assert MultiViewCapture(tmp_path, frames="1:2").frames == [1, 2]
    assert MultiViewCapture(tmp_path, frames={1, 3}).frames == [1, 3]
    assert MultiViewCapture(tmp_path, frames=[1, 3]).frames == [1, 3]  # a list is a set
    assert MultiViewCapture(tmp_path, frames=(2, None)).frames == [2, 3]
    # Without a volume in cameras.json: the intersection of the view cones, which holds the
    # ring rig's capture volume.
    vol = ring_volume()
    assert np.all(cap.volume[0] <= vol[0] + 1e-6) and np.all(cap.volume[1] >= vol[1] - 1e-6)
    base = MultiViewCapture(tmp_path, frames=(3, 3), resolution=64, volume=vol).load(0)
    y_up = MultiViewCapture(tmp_path, frames=(3, 3), resolution=64, volume=vol, up="Y",
                            scale=2.0).load(0)
    v = base.vertices
    np.testing.assert_allclose(y_up.vertices, 2.0 * np.column_stack([v[:, 0], -v[:, 2], v[:, 1]]))
    assert y_up.volume > 0
    with pytest.raises(InputError, match="--frames"):
        MultiViewCapture(tmp_path, frames=(10, 20))


def test_non_tight_carving_gives_the_same_surface(tmp_path):
    _write_capture(tmp_path, frames=(1,))
    a = MultiViewCapture(tmp_path, resolution=64).load(0)
    b = MultiViewCapture(tmp_path, resolution=64, tight=True).load(0)
    np.testing.assert_allclose(np.sort(a.vertices, axis=0), np.sort(b.vertices, axis=0))


def test_grey_images_and_background_difference(tmp_path):
    cams = _write_capture(tmp_path, n_cams=4, frames=(5,))
    ref = MultiViewCapture(tmp_path, resolution=48).load(0)
    # Re-save every silhouette as an RGB photo of a white body on a noisy grey background.
    rng = np.random.default_rng(0)
    bgdir = tmp_path / "bg"
    bgdir.mkdir()
    for cam in cams:
        p = tmp_path / cam.name / "0005.png"
        with Image.open(p) as img:
            mask = np.asarray(img)[..., -1] > 127
        bg = rng.integers(40, 90, (cam.height, cam.width, 3), dtype=np.uint8)
        photo = bg.copy()
        photo[mask] = (230, 220, 210)
        Image.fromarray(bg).save(bgdir / f"{cam.name}.png")
        p.unlink()
        Image.fromarray(photo).save(tmp_path / cam.name / "img_0005.png")
    grey = MultiViewCapture(tmp_path, resolution=48).load(0)
    np.testing.assert_allclose(grey.vertices.mean(0), ref.vertices.mean(0), atol=1e-9)
    diff = MultiViewCapture(tmp_path, resolution=48, backgrounds=bgdir).load(0)
    assert abs(diff.volume - ref.volume) < 1e-9
    cap = MultiViewCapture(tmp_path, resolution=48,
                           backgrounds={c.name: bgdir / f"{c.name}.png" for c in cams})
    assert abs(cap.load(0).volume - ref.volume) < 1e-9
    (bgdir / f"{cams[2].name}.png").unlink()
    with pytest.raises(InputError, match=f"no background image for camera '{cams[2].name}'"):
        MultiViewCapture(tmp_path, backgrounds=bgdir)


def _one_line(err, *parts):
    text = str(err.value)
    assert "\n" not in text and err.value.exit_status == 2
    for p in parts:
        assert str(p) in text, (p, text)


def test_directory_errors(tmp_path):
    with pytest.raises(InputError) as err:
        MultiViewCapture(tmp_path / "nowhere")
    _one_line(err, "nowhere", "no such directory")
    with pytest.raises(InputError) as err:
        MultiViewCapture(tmp_path)
    _one_line(err, "cameras.json", "no such file")

    cams = _write_capture(tmp_path, n_cams=3, frames=(1, 2))
    shutil.rmtree(tmp_path / cams[1].name)
    with pytest.raises(InputError) as err:
        MultiViewCapture(tmp_path)
    _one_line(err, cams[1].name, "camera folder missing")


def test_missing_frame_names_camera_and_frame(tmp_path):
    cams = _write_capture(tmp_path, n_cams=3, frames=(1, 2, 3))
    (tmp_path / cams[2].name / "0002.png").unlink()
    with pytest.raises(InputError) as err:
        MultiViewCapture(tmp_path)
    _one_line(err, cams[2].name, "frame 2 missing")
    # Selecting frames without the gap works.
    assert MultiViewCapture(tmp_path, frames=(3, 3)).frames == [3]
    # Two images with one frame number.
    shutil.copy(tmp_path / cams[0].name / "0001.png", tmp_path / cams[0].name / "x_1.png")
    with pytest.raises(InputError, match="frame 1 twice"):
        MultiViewCapture(tmp_path, frames=(1, 1))


def test_image_errors_at_load(tmp_path):
    cams = _write_capture(tmp_path, n_cams=3, frames=(1, 2, 3), size=64)
    cap = MultiViewCapture(tmp_path, resolution=32)
    # wrong size
    bad = tmp_path / cams[1].name / "0001.png"
    write_silhouette_png(bad, np.ones((50, 64), bool))
    with pytest.raises(InputError) as err:
        cap.load(0)
    _one_line(err, bad, "image is 64x50", f"camera '{cams[1].name}' is 64x64")
    # unreadable
    bad = tmp_path / cams[0].name / "0002.png"
    bad.write_bytes(b"garbage")
    with pytest.raises(InputError) as err:
        cap.load(1)
    _one_line(err, bad, "cannot read image")
    # empty silhouette
    bad = tmp_path / cams[2].name / "0003.png"
    write_silhouette_png(bad, np.zeros((64, 64), bool))
    with pytest.raises(InputError) as err:
        cap.load(2)
    _one_line(err, bad, "empty silhouette", "frame 3")


def test_silhouettes_that_share_no_volume(tmp_path):
    cams = _write_capture(tmp_path, n_cams=3, frames=(1,), size=64)
    m = np.zeros((64, 64), bool)
    m[0:3, 0:3] = True  # a corner blob that the other views do not see
    write_silhouette_png(tmp_path / cams[0].name / "0001.png", m)
    with pytest.raises(InputError) as err:
        MultiViewCapture(tmp_path, resolution=32).load(0)
    _one_line(err, "frame 1", "visual hull is empty")


def test_fewer_than_two_cameras(tmp_path):
    cams = _write_capture(tmp_path, n_cams=2, frames=(1,))
    doc = json.loads((tmp_path / "cameras.json").read_text())
    doc["cameras"] = doc["cameras"][:1]
    (tmp_path / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        MultiViewCapture(tmp_path)
    _one_line(err, "cameras.json", "at least 2")
    # explicit cameras (e.g. a Blender scene's) and folders
    cap = MultiViewCapture(tmp_path, cameras=cams,
                           folders={c.name: tmp_path / c.name for c in cams}, resolution=32)
    assert cap.frames == [1] and cap.load(0).is_watertight
    with pytest.raises(InputError, match="at least 2"):
        MultiViewCapture(tmp_path, cameras=cams[:1])


def test_vertex_budget(tmp_path):
    _write_capture(tmp_path, frames=(1,), size=160)
    full = MultiViewCapture(tmp_path, resolution=128, vertex_budget=None).load(0)
    small = MultiViewCapture(tmp_path, resolution=128, vertex_budget=5000).load(0)
    assert len(full.vertices) > 8000 and len(small.vertices) <= 5000
    assert small.is_watertight
    assert abs(small.volume - full.volume) < 0.002 * full.volume


@pytest.mark.slow
def test_end_to_end_multiview_matches_mesh_input(tmp_path):
    """Issue 5: from 15-view synthetic silhouettes (320 x 320), the whole pipeline gives
    E_dist within 0.01 of the mesh-input result on the same capture and R_detection within
    0.05 (a 12-frame walk keeps the test short)."""
    from core.synthetic import captures as synthetic
    from core.output.evaluate import read_ground_truth, score_sequence
    from core.pipeline import PipelineOptions, run_pipeline

    synthetic.write_capture(tmp_path, synthetic.walk(frames=12), cameras=15, image_size=320)
    truth = read_ground_truth(tmp_path / "ground_truth.json")
    scores = {}
    for kind, source in (("meshes", tmp_path / "meshes"), ("multiview", tmp_path / "multiview")):
        out = run_pipeline(PipelineOptions(source=str(source), kind=kind, jobs=1))
        scores[kind] = score_sequence(out.result, truth).mean("all")
    mesh, mv = scores["meshes"], scores["multiview"]
    assert mv["frames"] == mesh["frames"] == 12
    assert mesh["r_detection"] > 0.6  # the comparison means something
    assert abs(mv["e_dist"] - mesh["e_dist"]) <= 0.01, scores
    assert abs(mv["r_detection"] - mesh["r_detection"]) <= 0.05, scores


def test_opening_of_fine_hulls(tmp_path):
    _write_capture(tmp_path, frames=(1,), size=96)
    auto = MultiViewCapture(tmp_path, resolution=128)
    raw = MultiViewCapture(tmp_path, resolution=128, opening=0)
    fp = auto.pixel_footprint()
    cam = auto.cameras[0]
    np.testing.assert_allclose(fp, np.linalg.norm(cam.center - auto.volume.mean(0))
                               / cam.K[0, 0], rtol=0.05)
    a, r = auto.carve(0), raw.carve(0)
    assert a.pitch < fp and auto.opening_iterations(a.pitch) == 1
    assert auto.opening_iterations(2 * fp) == 0
    # The opening only removes voxels, few of them on a sphere.
    ra = np.argwhere(r.grid) * r.pitch + r.origin
    assert np.all(r.contains(np.argwhere(a.grid) * a.pitch + a.origin))
    assert 0.97 * len(ra) < a.count < len(ra)
    assert auto.fingerprint(0) != raw.fingerprint(0)

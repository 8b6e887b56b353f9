"""A corpus of small, generated bad inputs (issue 15), shared by the batch and Blender tests.

Each :class:`Case` builds its input in a fresh folder and says how a run must end: the exit
status of the batch contract (2 bad input or usage, 3 no structure) and texts the one-line
message must contain (the file, the option or the problem). ``ui=False`` marks the cases that
only exist on the command line (option syntax). Every input is tiny, so the corpus runs in
seconds: a mesh frame is an icosphere of 162 vertices, a multi-view capture 3 cameras of 48 x 48
pixels and 2 frames (``multiview_base``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np


@dataclass
class Built:
    """What a case built: the source (``kind``: "meshes" or "multiview"), extra batch arguments,
    and the texts the message must contain (paths relative to the case folder are made
    absolute). ``argv`` replaces the whole command line (usage cases)."""

    kind: str = "meshes"
    source: str = ""
    extra: list = field(default_factory=list)
    expect: list = field(default_factory=list)
    argv: list | None = None


@dataclass
class Case:
    name: str
    status: int
    build: Callable
    ui: bool = True


# -- builders ---------------------------------------------------------------------------------

def ball(path, centre=(0.0, 0.0, 1.0), radius=0.4, subdivisions=2):
    import trimesh
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    mesh.export(path)
    return mesh


def balls(folder: Path, n=3, name="ball_{:02d}.ply"):
    folder.mkdir(parents=True, exist_ok=True)
    for f in range(1, n + 1):
        ball(folder / name.format(f), centre=(0.05 * f, 0.0, 1.0))
    return folder


def write_obj(path, vertices, faces):
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    Path(path).write_text("\n".join(lines) + "\n")


def tetra():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def multiview_base(folder: Path) -> Path:
    """A valid 2-frame, 3-camera multi-view capture of the synthetic walk (48 x 48 pixels)."""
    import batch
    synthetic = batch.core_module("synthetic.captures")
    synthetic.write_capture(folder, synthetic.walk(frames=2), cameras=3, image_size=48)
    return folder / "multiview"


def _mv(tmp: Path, base: Path) -> Path:
    out = tmp / "mv"
    shutil.copytree(base, out)
    return out


def _images(mv: Path):
    return sorted(mv.glob("cam*/*.png"))


def _save(path, array):
    from PIL import Image
    Image.fromarray(np.asarray(array, dtype=np.uint8)).save(path)


# -- the cases --------------------------------------------------------------------------------

def _usage(argv, *expect):
    return lambda tmp, base: Built(argv=list(argv), expect=list(expect))


def _missing_meshes(tmp, base):
    return Built(source=str(tmp / "nowhere"), expect=["--meshes", "nowhere"])


def _missing_multiview(tmp, base):
    return Built(kind="multiview", source=str(tmp / "nowhere"), expect=["--multiview", "nowhere"])


def _empty_folder(tmp, base):
    (tmp / "empty").mkdir()
    return Built(source=str(tmp / "empty"), expect=[str(tmp / "empty"), "no mesh files"])


def _no_mesh_files(tmp, base):
    d = tmp / "notes"
    d.mkdir()
    (d / "readme_0001.txt").write_text("not a mesh")
    (d / "frame_0001.png").write_bytes(b"\x89PNG")
    return Built(source=str(d), expect=[str(d), "no mesh files"])


# A bad file is frame 0, before two good frames (the run stops at it); the truncated file is
# the last frame, after a good one (the run stops in the middle of the sequence).

def _empty_file(tmp, base):
    # an OBJ sequence (a folder mixing OBJ and PLY, which have other up axes, is refused first)
    d = balls(tmp / "seq", 2, name="ball_{:02d}.obj")
    (d / "ball_00.obj").write_bytes(b"")
    return Built(source=str(d), expect=["ball_00.obj", "empty"])


def _garbage_obj(tmp, base):
    d = balls(tmp / "seq", 2, name="ball_{:02d}.obj")
    (d / "ball_00.obj").write_text("this is not\na wavefront file {{}}\n")
    return Built(source=str(d), expect=["ball_00.obj"])


def _binary_ply(tmp, base):
    d = balls(tmp / "seq", 2)
    (d / "ball_00.ply").write_bytes(np.random.default_rng(3).bytes(4096))
    return Built(source=str(d), expect=["ball_00.ply"])


def _truncated_ply(tmp, base):
    d = balls(tmp / "seq", 2)
    data = (d / "ball_02.ply").read_bytes()
    (d / "ball_02.ply").write_bytes(data[:len(data) // 3])
    return Built(source=str(d), expect=["ball_02.ply"])


def _nonfinite(value):
    def build(tmp, base):
        d = tmp / "seq"
        d.mkdir()
        v, f = tetra()
        v[1, 0] = value
        write_obj(d / "shape_0001.obj", v, f)
        return Built(source=str(d), expect=["shape_0001.obj", "non-finite"])
    return build


def _bad_index(tmp, base):
    d = tmp / "seq"
    d.mkdir()
    (d / "shape_0001.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    return Built(source=str(d), expect=["shape_0001.obj"])


def _degenerate(tmp, base):
    d = tmp / "seq"
    d.mkdir()
    write_obj(d / "flat_0001.obj", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    return Built(source=str(d), expect=["flat_0001.obj"])


def _sheet(tmp, base):
    import trimesh
    d = tmp / "seq"
    d.mkdir()
    grid = trimesh.Trimesh(*_grid_sheet(), process=False)
    grid.export(d / "sheet_0001.ply")
    return Built(source=str(d), expect=["sheet_0001.ply", "volume"])


def _grid_sheet(n=12):
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(n * n)])
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + 1, a + n], [a + 1, a + n + 1, a + n]]
    return v, np.array(f)


def _duplicate_frames(tmp, base):
    d = balls(tmp / "seq", 2)
    shutil.copy(d / "ball_01.ply", d / "ball_1.ply")
    return Built(source=str(d), expect=["frame 1"])


def _no_frame_numbers(tmp, base):
    d = tmp / "seq"
    d.mkdir()
    ball(d / "left.ply")
    ball(d / "right.ply")
    return Built(source=str(d), expect=["no frame number"])


def _frames_outside(tmp, base):
    d = balls(tmp / "seq", 3)
    return Built(source=str(d), extra=["--frames", "50:60"], expect=["--frames"])


def _max_vertices(tmp, base):
    d = balls(tmp / "seq", 3)
    return Built(source=str(d), extra=["--max-vertices", "100"],
                 expect=["ball_01.ply", "162 vertices", "--max-vertices"])


def _max_total(tmp, base):
    d = balls(tmp / "seq", 3)
    return Built(source=str(d), extra=["--max-total-vertices", "400"],
                 expect=[str(d), "486", "--max-total-vertices"])


def _max_graph(tmp, base):
    d = balls(tmp / "seq", 3)
    return Built(source=str(d), extra=["--max-graph", "20"],
                 expect=["ball_01.ply", "Reeb graph", "--max-graph"])


def _noisy_sphere(tmp, base):
    """A finely and irregularly tessellated sphere: its flat integral geodesic makes a Reeb
    graph of 780 regions (the 655k-vertex sphere of issue 15 made 10,283)."""
    import trimesh
    d = tmp / "seq"
    d.mkdir()
    p = np.random.default_rng(0).normal(size=(1000, 3))
    trimesh.convex.convex_hull(p / np.linalg.norm(p, axis=1)[:, None]).export(d / "sph_0001.ply")
    return Built(source=str(d), extra=["--max-graph", "500"],
                 expect=["sph_0001.ply", "sphere or a box", "--max-graph"])


def _cache_is_file(tmp, base):
    d = balls(tmp / "seq", 2)
    (tmp / "cachefile").write_text("x")
    return Built(source=str(d), extra=["--cache", str(tmp / "cachefile")], expect=["--cache"])


def _one_frame(tmp, base):
    d = balls(tmp / "seq", 1)
    return Built(source=str(d), expect=["in 1 frame:", "frame 1:", "is this a body?"])


def _moving_spheres(tmp, base):
    d = balls(tmp / "seq", 2)
    return Built(source=str(d), expect=["in 2 frames", "end points", "is this a body?"])


def boxes(folder: Path, n=3):
    """A box turning about the vertical (98 vertices per frame)."""
    import trimesh
    folder.mkdir(parents=True, exist_ok=True)
    for f in range(1, n + 1):
        box = trimesh.creation.box(extents=(0.4, 0.6, 1.0)).subdivide().subdivide()
        box.apply_transform(trimesh.transformations.rotation_matrix(0.2 * f, [0, 0, 1]))
        box.export(folder / f"box_{f:02d}.ply")
    return folder


def _two_blobs(tmp, base):
    import trimesh
    d = tmp / "seq"
    d.mkdir()
    for f in range(1, 3):
        a = trimesh.creation.box(extents=(0.4, 0.6, 1.0)).subdivide().subdivide()
        b = a.copy()
        b.apply_translation([1.0 + 0.05 * f, 0, 0])
        trimesh.util.concatenate([a, b]).export(d / f"blob_{f:02d}.ply")
    return Built(source=str(d), expect=["frames 1-2: the surface is in 2 separate pieces"])


def _turning_box(tmp, base):
    d = boxes(tmp / "seq", 3)
    return Built(source=str(d), expect=["frames 1-3: 8 end points", "is this a body?"])


def _noise_blob(tmp, base):
    import trimesh
    d = tmp / "seq"
    d.mkdir()
    rng = np.random.default_rng(5)
    trimesh.convex.convex_hull(rng.normal(size=(60, 3))).export(d / "noise_01.ply")
    return Built(source=str(d), expect=["frame 1: 2 end points, no branch point",
                                        "is this a body?"])


def _auto_boxes(tmp, base):
    d = boxes(tmp / "seq", 2)
    return Built(source=str(d), extra=["--topology", "auto"],
                 expect=["frames 1-2: 8 end points", "--topology auto expects"])


def _ends_given(tmp, base):
    d = boxes(tmp / "seq", 1)
    return Built(source=str(d), extra=["--ends", "4"], expect=["--ends 4 asks for 4 end points"])


# multi-view

def _mv_no_cameras(tmp, base):
    mv = _mv(tmp, base)
    (mv / "cameras.json").unlink()
    return Built(kind="multiview", source=str(mv), expect=["cameras.json"])


def _mv_bad_json(tmp, base):
    mv = _mv(tmp, base)
    (mv / "cameras.json").write_text("{ not json")
    return Built(kind="multiview", source=str(mv), expect=["cameras.json"])


def _mv_edit(edit, *expect):
    def build(tmp, base):
        mv = _mv(tmp, base)
        doc = json.loads((mv / "cameras.json").read_text())
        edit(doc)
        (mv / "cameras.json").write_text(json.dumps(doc))
        return Built(kind="multiview", source=str(mv), expect=list(expect))
    return build


def _one_camera(doc):
    doc["cameras"] = doc["cameras"][:1]


def _no_K(doc):
    del doc["cameras"][1]["K"]


def _singular_R(doc):
    doc["cameras"][0]["R"] = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]


def _bad_volume(doc):
    doc["volume"] = {"min": [1, 1, 1], "max": [0, 0, 0]}


def _huge_volume(doc):
    doc["volume"] = {"min": [-1000, -1000, -1000], "max": [1000, 1000, 1000]}


def _mv_missing_folder(tmp, base):
    mv = _mv(tmp, base)
    shutil.rmtree(mv / "cam01")
    return Built(kind="multiview", source=str(mv), expect=["cam01"])


def _mv_missing_frame(tmp, base):
    mv = _mv(tmp, base)
    (mv / "cam02" / "0002.png").unlink()
    return Built(kind="multiview", source=str(mv), expect=["cam02", "frame 2"])


def _mv_wrong_size(tmp, base):
    mv = _mv(tmp, base)
    _save(mv / "cam01" / "0001.png", np.zeros((20, 30)))
    return Built(kind="multiview", source=str(mv), expect=["cam01", "0001.png", "30x20"])


def _mv_corrupt_image(tmp, base):
    mv = _mv(tmp, base)
    (mv / "cam00" / "0002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    return Built(kind="multiview", source=str(mv), expect=["cam00", "0002.png"])


def _mv_empty_silhouette(tmp, base):
    mv = _mv(tmp, base)
    _save(mv / "cam02" / "0001.png", np.zeros((48, 48)))
    return Built(kind="multiview", source=str(mv), expect=["cam02", "0001.png", "empty"])


def _mv_white(tmp, base):
    mv = _mv(tmp, base)
    for p in _images(mv):
        _save(p, np.full((48, 48), 255))
    return Built(kind="multiview", source=str(mv),
                 expect=["0001.png", "covers 100% of the image", "background removed"])


def _mv_nearly_white(tmp, base):
    """Silhouettes of 92 % of every image (under the full-image guard): the hull is the whole
    capture volume."""
    mv = _mv(tmp, base)
    for p in _images(mv):
        img = np.full((48, 48), 255)
        img[:2] = 0
        img[:, :2] = 0
        _save(p, img)
    return Built(kind="multiview", source=str(mv),
                 expect=[str(mv), "frame 1", "fills", "capture volume"])


def _mv_max_voxels(tmp, base):
    mv = _mv(tmp, base)
    return Built(kind="multiview", source=str(mv), extra=["--max-voxels", "1000"],
                 expect=["cameras.json", "voxels", "--max-voxels"])


def _mv_disjoint(tmp, base):
    """Each camera sees the body in another place: the silhouettes share no volume."""
    mv = _mv(tmp, base)
    for k, p in enumerate(_images(mv)):
        img = np.zeros((48, 48))
        img[2:6, 2 + 14 * (k // 2 % 3):6 + 14 * (k // 2 % 3)] = 255 if k % 2 == 0 else 0
        img[40:46, 40:46] = 255 if k // 2 == 1 else 0
        img[20:24, 2:6] = 255 if k // 2 == 0 else 0
        _save(p, img)
    return Built(kind="multiview", source=str(mv), expect=[str(mv), "visual hull"])


CASES = [
    # usage (batch only)
    Case("no-source", 2, _usage(["--json", "x.json"], "--meshes"), ui=False),
    Case("frames-reversed", 2, _usage(["--meshes", ".", "--frames", "9:3"], "--frames"),
         ui=False),
    Case("frames-text", 2, _usage(["--meshes", ".", "--frames", "a:b"], "--frames"), ui=False),
    Case("fps-zero", 2, _usage(["--meshes", ".", "--fps", "0"], "--fps"), ui=False),
    Case("scale-negative", 2, _usage(["--meshes", ".", "--scale", "-1"], "--scale"), ui=False),
    Case("ends-zero", 2, _usage(["--meshes", ".", "--ends", "0"], "--ends"), ui=False),
    Case("jobs-zero", 2, _usage(["--meshes", ".", "--jobs", "0"], "--jobs"), ui=False),
    Case("max-graph-negative", 2, _usage(["--meshes", ".", "--max-graph", "-1"], "--max-graph"),
         ui=False),
    Case("unknown-option", 2, _usage(["--meshes", ".", "--bogus"], "--bogus"), ui=False),
    Case("bad-topology", 2, _usage(["--meshes", ".", "--topology", "tree"], "--topology"),
         ui=False),
    Case("json-folder-missing", 2,
         _usage(["--meshes", ".", "--json", "/nonexistent/dir/r.json"], "--json"), ui=False),
    # mesh sequences: bad files (exit 2)
    Case("meshes-missing", 2, _missing_meshes),
    Case("multiview-missing", 2, _missing_multiview),
    Case("meshes-empty-folder", 2, _empty_folder),
    Case("meshes-no-mesh-files", 2, _no_mesh_files),
    Case("mesh-empty-file", 2, _empty_file),
    Case("mesh-garbage-obj", 2, _garbage_obj),
    Case("mesh-binary-ply", 2, _binary_ply),
    Case("mesh-truncated-ply", 2, _truncated_ply),
    Case("mesh-nan", 2, _nonfinite(float("nan"))),
    Case("mesh-inf", 2, _nonfinite(float("inf"))),
    Case("mesh-bad-face-index", 2, _bad_index),
    Case("mesh-degenerate", 2, _degenerate),
    Case("mesh-open-sheet", 2, _sheet),
    Case("meshes-duplicate-frame", 2, _duplicate_frames),
    Case("meshes-no-frame-numbers", 2, _no_frame_numbers),
    Case("meshes-frames-outside", 2, _frames_outside),
    Case("guard-max-vertices", 2, _max_vertices),
    Case("guard-max-total-vertices", 2, _max_total),
    Case("guard-max-graph", 2, _max_graph),
    Case("guard-noisy-sphere", 2, _noisy_sphere),
    Case("cache-is-a-file", 2, _cache_is_file),
    # mesh sequences with no structure (exit 3)
    Case("one-frame", 3, _one_frame),
    Case("moving-spheres", 3, _moving_spheres),
    Case("two-blobs", 3, _two_blobs),
    Case("turning-box", 3, _turning_box),
    Case("noise-blobs", 3, _noise_blob),
    Case("auto-topology-boxes", 3, _auto_boxes),
    Case("ends-given-box", 3, _ends_given),
    # multi-view captures (exit 2)
    Case("mv-no-cameras-json", 2, _mv_no_cameras),
    Case("mv-cameras-not-json", 2, _mv_bad_json),
    Case("mv-one-camera", 2, _mv_edit(_one_camera, "cameras.json", "camera")),
    Case("mv-camera-without-K", 2, _mv_edit(_no_K, "cameras.json", "K")),
    Case("mv-singular-rotation", 2, _mv_edit(_singular_R, "cameras.json", "R")),
    Case("mv-inverted-volume", 2, _mv_edit(_bad_volume, "volume")),
    Case("mv-huge-volume", 2, _mv_edit(_huge_volume, "frame 1", "visual hull is empty")),
    Case("mv-camera-folder-missing", 2, _mv_missing_folder),
    Case("mv-frame-missing", 2, _mv_missing_frame),
    Case("mv-image-wrong-size", 2, _mv_wrong_size),
    Case("mv-image-corrupt", 2, _mv_corrupt_image),
    Case("mv-empty-silhouette", 2, _mv_empty_silhouette),
    Case("mv-white-silhouettes", 2, _mv_white),
    Case("mv-hull-fills-volume", 2, _mv_nearly_white),
    Case("mv-guard-max-voxels", 2, _mv_max_voxels),
    Case("mv-silhouettes-disjoint", 2, _mv_disjoint),
]


def build(case: Case, tmp: Path, base: Path):
    """Build ``case`` under ``tmp``; returns (Built, the batch argv, the output folder)."""
    built = case.build(tmp, base)
    out = tmp / "out"
    out.mkdir()
    if built.argv is not None:
        return built, list(built.argv), out
    argv = [f"--{built.kind}", built.source, *built.extra, "--json", str(out / "r.json"),
            "--bvh", str(out / "r.bvh"), "--jobs", "1"]
    return built, argv, out


def apply_to_scene(settings, built: Built) -> None:
    """The case's source and options as the scene's ReebRig settings (the Extract operator)."""
    settings.source, settings.kind, settings.jobs = built.source, built.kind, 1
    extra = list(built.extra)
    options = dict(zip(extra[::2], extra[1::2]))
    for option, value in options.items():
        if option == "--frames":
            first, last = value.split(":")
            settings.use_frame_range = True
            settings.frame_start, settings.frame_end = int(first), int(last)
        elif option == "--topology":
            settings.topology = value
        elif option == "--cache":
            settings.cache = value
        elif option in ("--ends", "--max-vertices", "--max-total-vertices", "--max-voxels",
                        "--max-graph"):
            setattr(settings, option[2:].replace("-", "_"), int(value))
        else:
            raise ValueError(f"no scene setting for {option}")


__all__ = ["CASES", "Case", "Built", "build", "apply_to_scene", "multiview_base"]

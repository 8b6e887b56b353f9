"""The bad-input corpus (tests/bad_inputs.py) through the Extract operator, headless.

Each case ends with an error report naming the file or option (in background mode a report of
an operator that returns ``{'CANCELLED'}`` reaches Python as a RuntimeError), and the scene is
unchanged: objects, collections, actions, meshes, armatures, cameras, images, texts, the frame
range and the ReebRig result. Undo is off in background mode (``bpy.ops.ed.undo`` cannot run),
so the undo history itself cannot be inspected here: what is checked is that the operator
ended cancelled, for which Blender pushes no undo step, and that it changed no data.
"""

import multiprocessing
import time
from importlib import import_module
from types import SimpleNamespace

import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from bad_inputs import CASES, apply_to_scene, balls, build, multiview_base  # noqa: E402

UI_CASES = [c for c in CASES if c.ui]
KINDS = ("objects", "collections", "actions", "meshes", "armatures", "cameras", "images",
         "texts", "materials")


@pytest.fixture(scope="module")
def registered():
    pkg = batch.package()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    pkg.register()
    yield pkg
    pkg.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.fixture(scope="module")
def mv_base(tmp_path_factory):
    return multiview_base(tmp_path_factory.mktemp("mv_base_ui"))


def scene_state():
    scene = bpy.context.scene
    data = {kind: sorted(x.name for x in getattr(bpy.data, kind)) for kind in KINDS}
    data["scene"] = (scene.name, scene.frame_start, scene.frame_end, scene.frame_current,
                     scene.render.fps, scene.render.fps_base,
                     sorted(c.name for c in scene.collection.children),
                     scene.reebrig.armature)
    return data


@pytest.fixture
def scene(registered):
    """A scene with something of the user's in it (a cube in a collection, keyed)."""
    s = bpy.context.scene
    for name in ("source", "cache"):
        setattr(s.reebrig, name, "")
    s.reebrig.use_frame_range, s.reebrig.topology, s.reebrig.ends = False, "human", 0
    for name in ("max_vertices", "max_total_vertices", "max_voxels", "max_graph"):
        s.reebrig.property_unset(name)
    if "User" not in bpy.data.collections:
        col = bpy.data.collections.new("User")
        s.collection.children.link(col)
        mesh = bpy.data.meshes.new("UserCube")
        mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
        obj = bpy.data.objects.new("UserCube", mesh)
        col.objects.link(obj)
        obj.keyframe_insert("location", frame=1)
    s.frame_start, s.frame_end = 1, 40
    return s


@pytest.mark.parametrize("case", UI_CASES, ids=[c.name for c in UI_CASES])
def test_extract_reports_bad_input_and_changes_nothing(case, scene, tmp_path, mv_base):
    built, _, out = build(case, tmp_path, mv_base)
    apply_to_scene(scene.reebrig, built)
    before = scene_state()
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.reebrig.extract()
    assert time.perf_counter() - t0 < 30.0
    message = str(err.value)
    assert message.startswith("Error: ") and "\n" not in message.strip()
    assert "Traceback" not in message and "internal error" not in message
    op_extract = import_module(batch.package().__name__ + ".operators.op_extract")
    for expected in built.expect:
        if expected in ("--meshes", "--multiview"):
            continue  # the sidebar has one Source; the message names the path
        expected = op_extract.ui_message(expected)
        assert expected in message, message
    assert "--" not in message.replace(str(tmp_path), ""), "batch option names in the UI"
    assert scene_state() == before
    assert list(out.iterdir()) == []


def test_corpus_through_the_operator_is_most_of_it():
    assert len(UI_CASES) >= 40


def test_escape_on_a_real_run_stops_workers_and_changes_nothing(scene, tmp_path):
    """Esc in the middle of the per-frame stage (2 worker processes): the modal operator closes
    the pipeline, the workers are stopped, nothing of the run stays in the scene."""
    from test_blender_extract import _modal_harness
    pipeline = import_module(batch.package().__name__ + ".core.pipeline")
    op_extract = import_module(batch.package().__name__ + ".operators.op_extract")
    balls(tmp_path / "seq", 6)
    scene.reebrig.source, scene.reebrig.kind, scene.reebrig.jobs = str(tmp_path / "seq"), \
        "meshes", 2
    generator = pipeline.iter_pipeline(op_extract.pipeline_options(bpy.context))
    cls, op, fctx, reports = _modal_harness(generator)
    before = scene_state()
    # the first step only names the up axis; the next one waits for the first analysed frame
    for _ in range(2):
        assert cls.modal(op, fctx, SimpleNamespace(type="TIMER")) == {"RUNNING_MODAL"}
    assert multiprocessing.active_children(), "the per-frame stage runs in worker processes"
    assert cls.modal(op, fctx, SimpleNamespace(type="ESC")) == {"CANCELLED"}
    assert generator.gi_frame is None
    deadline = time.monotonic() + 10
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert multiprocessing.active_children() == []
    assert scene_state() == before and "cancelled" in reports[-1][1]

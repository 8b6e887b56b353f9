"""Extract Kinematic Structure: execute() drains the pipeline; errors leave the scene unchanged.

The end-to-end run on a synthetic capture is at the bottom; it runs once the whole pipeline
(core.kinematics.integrate) exists.
"""

from importlib import import_module

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402
from test_blender_armature import HEIGHT, walking_result  # noqa: E402
from test_blender_workflow import _body_mesh, assert_mesh_follows_capture  # noqa: E402


@pytest.fixture
def ctx():
    pkg = batch.package()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    pkg.register()
    yield bpy.context
    pkg.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _snapshot():
    return (sorted(o.name for o in bpy.data.objects), sorted(a.name for a in bpy.data.armatures),
            sorted(m.name for m in bpy.data.meshes), sorted(t.name for t in bpy.data.texts))


@pytest.fixture
def fake(monkeypatch, tmp_path):
    pkg = batch.package()
    pipeline = import_module(pkg.__name__ + ".core.pipeline")
    result_mod = import_module(pkg.__name__ + ".core.formats.result")
    errors = import_module(pkg.__name__ + ".core.errors")
    base = walking_result(n_frames=16, seed=9)
    result = result_mod.KinematicResult(base.frames, base.joint_names, base.parents,
                                        base.positions, base.intervals,
                                        extras={"coherent": [True] * 12 + [False] * 4})
    state = {"raise": None, "seen": []}

    def iter_pipeline(options):
        state["seen"].append(options)
        for k in range(3):
            yield pipeline.Progress("shape", k + 1, 3, f"frame {k}", 0.2 * (k + 1))
        if state["raise"]:
            raise state["raise"]
        import trimesh
        body = _body_mesh(base)
        graphs = [{"frame": f, "nodes": base.positions[i, :3], "edges": [[0, 1], [1, 2]]}
                  for i, f in enumerate(base.frames)]
        from core.output import skinning
        bones = result.bones()
        rest = result.rest_positions()
        weights = skinning.skin_weights(body.vertices, body.faces, rest[[a for a, _ in bones]],
                                        rest[[b for _, b in bones]])
        state["weights"] = (weights, [result.joint_names[a] for a, _ in bones])
        return pipeline.PipelineOutput(result=result, rest_mesh=trimesh.Trimesh(
            body.vertices, body.faces, process=False), structures=graphs,
            skin_weights=weights, bone_names=state["weights"][1])

    def run_pipeline(options, on_progress=None):
        gen = iter_pipeline(options)
        while True:
            try:
                p = next(gen)
            except StopIteration as stop:
                return stop.value
            if on_progress:
                on_progress(p)

    monkeypatch.setattr(pipeline, "iter_pipeline", iter_pipeline)
    monkeypatch.setattr(pipeline, "run_pipeline", run_pipeline)
    (tmp_path / "cap").mkdir()
    return result, state, errors, str(tmp_path / "cap")


def test_extract_creates_bound_animated_armature(ctx, fake):
    result, state, _, source = fake
    s = ctx.scene.reebrig
    s.source, s.topology, s.ends, s.use_frame_range = source, "auto", 6, True
    s.frame_start, s.frame_end = 10, 25
    assert bpy.ops.reebrig.extract() == {"FINISHED"}
    opts = state["seen"][-1]
    assert opts.source == source and opts.topology == "auto" and opts.ends == 6
    assert opts.frames == (10, 25) and opts.rest_frame is None
    arm = s.armature
    assert arm is not None and arm.type == "ARMATURE"
    assert arm["reebrig_incoherent_frames"] == 4
    meshes = [c for c in arm.children if c.type == "MESH"]
    assert len(meshes) == 1 and meshes[0].modifiers[0].object == arm
    # The pipeline's weights land in the vertex groups of the same-named bones.
    weights, names = state["weights"]
    mesh = meshes[0]
    groups = {g.index: g.name for g in mesh.vertex_groups}
    got_w = np.zeros_like(weights)
    for v in mesh.data.vertices:
        for g in v.groups:
            got_w[v.index, names.index(groups[g.group])] = g.weight
    assert np.abs(got_w - weights).max() < 2e-3
    armature = import_module(batch.package().__name__ + ".operators.armature")
    got = armature.joint_positions(ctx, arm, result)
    assert np.abs(got - result.positions).max() < 0.005 * HEIGHT
    assert (ctx.scene.frame_start, ctx.scene.frame_end) == (10, 25)
    # Show Structure: interval markers and one keyed pERG mesh per frame.
    assert bpy.ops.reebrig.show_structure() == {"FINISHED"}
    assert [m.name for m in ctx.scene.timeline_markers] == ["ReebRig coherent 10-25"]
    graphs = bpy.data.collections["ReebRig Structure"].objects
    assert len(graphs) == 16
    ctx.scene.frame_set(13)
    shown = [o for o in graphs if not o.hide_viewport]
    assert [o.name for o in shown] == ["pERG 0013"] and len(shown[0].data.edges) == 2
    assert bpy.ops.reebrig.show_structure() == {"FINISHED"}  # re-run replaces, not duplicates
    assert len(bpy.data.collections["ReebRig Structure"].objects) == 16


def test_report_button_writes_the_report_with_workbench_stills(ctx, fake, tmp_path):
    result, _, _, source = fake
    s = ctx.scene.reebrig
    s.source = source
    assert bpy.ops.reebrig.extract() == {"FINISHED"}
    scene_name = ctx.scene.name

    def state():
        return (_snapshot(), sorted(sc.name for sc in bpy.data.scenes),
                sorted(c.name for c in bpy.data.cameras), sorted(w.name for w in bpy.data.worlds),
                ctx.scene.frame_current, ctx.scene.render.engine)

    before = state()
    path = tmp_path / "report.html"
    assert bpy.ops.reebrig.report(filepath=str(path)) == {"FINISHED"}
    assert state() == before and ctx.scene.name == scene_name  # nothing of the scene changed
    page = path.read_text()
    report = import_module(batch.package().__name__ + ".core.output.report")
    for section in report.SECTIONS:
        assert (f'<section id="{section}">' in page) == (section != "truth")
    assert "Without Blender" not in page  # the bound rest mesh was rendered
    assert page.count("data:image/png;base64,") >= 2
    s.truth = str(tmp_path / "missing.json")
    with pytest.raises(RuntimeError, match="missing.json"):
        bpy.ops.reebrig.report(filepath=str(tmp_path / "other.html"))
    assert not (tmp_path / "other.html").exists()


@pytest.mark.parametrize("kind", ["structure", "input"])
def test_extract_error_leaves_scene_unchanged(ctx, fake, kind):
    _, state, errors, source = fake
    ctx.scene.reebrig.source = source
    state["raise"] = (errors.StructureError("cap: no coherent interval (3 frames with 4 ends)")
                      if kind == "structure" else errors.InputError("cap/f2.ply: corrupt mesh"))
    before = _snapshot()
    with pytest.raises(RuntimeError, match="no coherent interval|corrupt mesh"):
        bpy.ops.reebrig.extract()
    assert _snapshot() == before
    assert ctx.scene.reebrig.armature is None


def test_failure_while_building_the_rig_removes_everything(ctx, fake, monkeypatch):
    _, _, errors, source = fake
    ctx.scene.reebrig.source = source
    writers = import_module(batch.package().__name__ + ".operators.writers")

    def broken(*args, **kwargs):
        raise errors.InputError("Body: weights have shape (3, 2), expected (5, 2)")

    monkeypatch.setattr(writers, "bind_mesh", broken)
    before = _snapshot() + (sorted(a.name for a in bpy.data.actions),)
    with pytest.raises(RuntimeError, match="weights have shape"):
        bpy.ops.reebrig.extract()
    assert _snapshot() + (sorted(a.name for a in bpy.data.actions),) == before
    assert ctx.scene.reebrig.armature is None


def test_extract_without_source_names_the_option(ctx):
    before = _snapshot()
    with pytest.raises(RuntimeError, match="Source"):
        bpy.ops.reebrig.extract()
    assert _snapshot() == before


@pytest.mark.slow
def test_import_extract_bind_export_on_a_synthetic_walk(ctx, tmp_path):
    """The whole user path: import the folder, Extract (bound mesh), export BVH and FBX."""
    pkg = batch.package()
    synthetic = import_module(pkg.__name__ + ".core.synthetic.captures")
    evaluate = import_module(pkg.__name__ + ".core.output.evaluate")
    capture_mod = import_module(pkg.__name__ + ".core.capture.meshes")
    summary = synthetic.write_capture(tmp_path / "walk", synthetic.walk(frames=16))
    height = summary.height
    assert bpy.ops.reebrig.import_sequence(directory=str(tmp_path / "walk" / "meshes")) == {
        "FINISHED"}
    s = ctx.scene.reebrig
    assert s.collection is not None
    assert bpy.ops.reebrig.extract() == {"FINISHED"}
    arm = s.armature
    writers = import_module(pkg.__name__ + ".operators.writers")
    result = writers.stored_result(arm)
    armature = import_module(pkg.__name__ + ".operators.armature")
    got = armature.joint_positions(ctx, arm, result)
    assert np.abs(got - result.positions).max() < 0.005 * height
    truth = evaluate.read_ground_truth(tmp_path / "walk" / "ground_truth.json")
    score = evaluate.score_sequence(result, truth)
    assert score.mean("all")["e_dist"] < 0.1
    # The bound rest mesh follows the capture on every frame.
    mesh = [c for c in arm.children if c.type == "MESH"][0]
    capture = capture_mod.open_capture(tmp_path / "walk" / "meshes", vertex_budget=None)
    assert_mesh_follows_capture(ctx, mesh, capture, result.frames, height)
    ctx.view_layer.objects.active = arm
    bvh, fbx = tmp_path / "walk.bvh", tmp_path / "walk.fbx"
    assert bpy.ops.reebrig.export_bvh(filepath=str(bvh)) == {"FINISHED"}
    assert bpy.ops.reebrig.export_fbx(filepath=str(fbx), naming="mixamo") == {"FINISHED"}
    assert bvh.read_text().startswith("HIERARCHY") and fbx.stat().st_size > 10000


class _FakeWindowManager:
    def __init__(self):
        self.progress, self.ended, self.timers_removed = [], 0, []

    def progress_update(self, value):
        self.progress.append(value)

    def progress_end(self):
        self.ended += 1

    def event_timer_remove(self, timer):
        self.timers_removed.append(timer)


class _FakeWorkspace:
    def __init__(self):
        self.status = []

    def status_text_set(self, text):
        self.status.append(text)


def _modal_harness(generator):
    """The modal operator's methods driven with stand-ins for the window (there is none in
    background mode, where Blender never calls modal())."""
    from types import SimpleNamespace
    op_mod = import_module(batch.package().__name__ + ".operators.op_extract")
    cls = op_mod.REEBRIG_OT_extract
    real = bpy.context
    ctx = SimpleNamespace(window_manager=_FakeWindowManager(), workspace=_FakeWorkspace(),
                          scene=real.scene, view_layer=real.view_layer,
                          collection=real.collection, object=real.object)
    reports = []
    op = SimpleNamespace(_timer="timer", _generator=generator,
                         report=lambda kind, text: reports.append((set(kind), text)))
    op._finish = lambda context: cls._finish(op, context)
    return cls, op, ctx, reports


def test_modal_steps_show_progress_and_finish(ctx, fake):
    from types import SimpleNamespace
    pipeline = import_module(batch.package().__name__ + ".core.pipeline")
    result, state, _, source = fake
    cls, op, fctx, reports = _modal_harness(pipeline.iter_pipeline(None))
    timer = SimpleNamespace(type="TIMER")
    steps = [cls.modal(op, fctx, timer) for _ in range(4)]
    assert steps == [{"RUNNING_MODAL"}] * 3 + [{"FINISHED"}]
    assert fctx.window_manager.progress == [200, 400, 600]
    assert "shape: frame 0" in fctx.workspace.status[0] and "Esc" in fctx.workspace.status[0]
    assert fctx.workspace.status[-1] is None and fctx.window_manager.ended == 1
    assert fctx.window_manager.timers_removed == ["timer"]
    assert ctx.scene.reebrig.armature is not None
    assert reports[-1][0] == {"INFO"} and f"{result.n_joints} joints" in reports[-1][1]
    assert cls.modal(op, fctx, SimpleNamespace(type="MOUSEMOVE")) == {"PASS_THROUGH"}


def test_modal_escape_cancels_and_leaves_scene_unchanged(ctx, fake):
    from types import SimpleNamespace
    pipeline = import_module(batch.package().__name__ + ".core.pipeline")
    generator = pipeline.iter_pipeline(None)
    cls, op, fctx, reports = _modal_harness(generator)
    before = _snapshot()
    assert cls.modal(op, fctx, SimpleNamespace(type="TIMER")) == {"RUNNING_MODAL"}
    assert cls.modal(op, fctx, SimpleNamespace(type="ESC")) == {"CANCELLED"}
    assert _snapshot() == before and ctx.scene.reebrig.armature is None
    assert generator.gi_frame is None  # the pipeline generator was closed
    assert reports and "cancelled" in reports[-1][1]
    assert fctx.window_manager.ended == 1 and fctx.workspace.status[-1] is None


def test_modal_error_reports_and_changes_nothing(ctx, fake):
    from types import SimpleNamespace
    pipeline = import_module(batch.package().__name__ + ".core.pipeline")
    _, state, errors, _ = fake
    state["raise"] = errors.StructureError("cap: no coherent interval")
    cls, op, fctx, reports = _modal_harness(pipeline.iter_pipeline(None))
    before = _snapshot()
    results = [cls.modal(op, fctx, SimpleNamespace(type="TIMER")) for _ in range(4)]
    assert results[-1] == {"CANCELLED"}
    assert reports[-1] == ({"ERROR"}, "cap: no coherent interval")
    assert _snapshot() == before

"""Registering the extension in Blender (bpy module): twice, cleanly, with its operators."""

import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402

OPERATORS = ("import_sequence", "demo_capture", "extract", "bind", "export_bvh", "export_fbx", "show_structure",
             "rigify")


def test_register_unregister_twice():
    pkg = batch.package()
    for _ in range(2):
        pkg.register()
        try:
            for op in OPERATORS:
                assert hasattr(bpy.ops.reebrig, op)
                assert getattr(bpy.ops.reebrig, op).get_rna_type().description
            assert "REEBRIG_PT_capture" in dir(bpy.types)
            assert bpy.context.scene.reebrig.topology == "human"
            tip = bpy.types.Scene.bl_rna.properties["reebrig"].fixed_type.properties["ends"]
            assert tip.description
        finally:
            pkg.unregister()
        assert not hasattr(bpy.types.Scene, "reebrig")
        assert "REEBRIG_PT_capture" not in dir(bpy.types)


def test_core_and_package_import_without_bpy(tmp_path):
    import subprocess
    import sys
    code = ("import sys, builtins\n"
            "real = builtins.__import__\n"
            "def guard(name, *a, **k):\n"
            "    if name.split('.')[0] in ('bpy', 'bpy_extras', 'mathutils'):\n"
            "        raise ImportError('bpy imported at module level: ' + name)\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = guard\n"
            "import batch\n"
            "pkg = batch.package()\n"
            "import importlib\n"
            "for m in ('core.formats.result', 'core.output.bvh_export', 'core.output.skinning', 'core.pipeline'):\n"
            "    importlib.import_module(pkg.__name__ + '.' + m)\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=batch.ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_panels_draw_without_errors():
    """Each sidebar panel's draw() runs on a scene with and without a result."""
    pkg = batch.package()
    pkg.register()
    try:
        from importlib import import_module
        sidebar = import_module(pkg.__name__ + ".panels.sidebar")

        class Layout:
            """Records what a panel draws (bpy's UILayout exists only in a window)."""

            def __init__(self, log):
                self.log = log
                self.use_property_split = False
                self.enabled = True

            def prop(self, data, name, **kw):
                assert name in data.bl_rna.properties, name
                self.log.append(("prop", name))

            def operator(self, idname, **kw):
                module, op = idname.split(".")
                assert hasattr(getattr(bpy.ops, module), op), idname
                self.log.append(("operator", idname))

            def label(self, text="", **kw):
                self.log.append(("label", text))

            def row(self, **kw):
                return self

            def column(self, **kw):
                return self

        def draw(panel_cls):
            log = []
            panel = type("P", (), {"layout": Layout(log)})()
            panel_cls.draw(panel, bpy.context)
            return log

        logs = {cls.__name__: draw(cls) for cls in sidebar.CLASSES}
        assert ("operator", "reebrig.extract") in logs["REEBRIG_PT_structure"]
        assert ("label", "No result yet: press Extract") in logs["REEBRIG_PT_result"]
        arm = bpy.data.objects.new("A", bpy.data.armatures.new("A"))
        bpy.context.scene.collection.objects.link(arm)
        arm["reebrig_frame_range"] = [1, 40]
        arm["reebrig_joint_names"] = ["hips", "spine"]
        arm["reebrig_intervals"] = "1-30, 31-40 (incoherent)"
        arm["reebrig_incoherent_frames"] = 10
        bpy.context.scene.reebrig.armature = arm
        log = draw(sidebar.REEBRIG_PT_result)
        assert ("label", "10 frame(s) topologically incoherent") in log
        assert ("label", "Joints: 2") in log
        assert ("prop", "truth") in log and ("operator", "reebrig.report") in log
        bpy.data.objects.remove(arm)
    finally:
        pkg.unregister()

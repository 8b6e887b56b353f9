"""Registering the extension in Blender (bpy module): twice, cleanly, with its operators."""

import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

import batch  # noqa: E402

OPERATORS = ("import_sequence", "extract", "bind", "export_bvh", "export_fbx", "show_structure")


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
            "for m in ('core.result', 'core.bvh_export', 'core.skinning', 'core.pipeline'):\n"
            "    importlib.import_module(pkg.__name__ + '.' + m)\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=batch.ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"

"""The extension package: Blender's validator, the linux-x64 zip build, installing that zip.

The wheels are downloaded once into ``build/wheels`` (a cache) by scripts/build_extension.py.
Installing runs in a child process with its own Blender user folder, so the developer's
Blender configuration is never touched.
"""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import build_extension  # noqa: E402


def _blender_ext():
    try:
        return build_extension.find_blender_ext()
    except SystemExit:
        pytest.skip("Blender's blender_ext.py is not available (no bpy package)")


def test_manifest_passes_blenders_validator():
    out = subprocess.run([sys.executable, str(_blender_ext()), "validate", str(ROOT)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Success" in out.stdout or out.stdout.strip() == "" or "success" in out.stdout.lower()


def test_pinned_wheels_never_include_numpy():
    reqs = build_extension.pinned(build_extension.PACKAGES + ["numpy", "bpy"])
    names = {r.split("==")[0].lower() for r in reqs}
    assert "numpy" not in names and "bpy" not in names
    assert {"networkx", "scipy", "trimesh", "scikit-image"} <= names
    assert "scipy==1.17.1" in reqs


@pytest.fixture(scope="module")
def linux_zip(tmp_path_factory):
    _blender_ext()
    out_dir = tmp_path_factory.mktemp("dist")
    try:
        zips = build_extension.build(["linux-x64"], out_dir, quiet=True)
    except subprocess.CalledProcessError as exc:
        pytest.fail(f"build failed: {exc}")
    assert len(zips) == 1
    return zips[0]


def test_linux_zip_has_code_and_wheels_but_no_numpy(linux_zip):
    assert linux_zip.name == "reebrig-0.1.0-linux_x64.zip"
    with zipfile.ZipFile(linux_zip) as zf:
        names = zf.namelist()
        manifest = zf.read("blender_manifest.toml").decode()
    assert "__init__.py" in names and "core/pipeline.py" in names
    assert "operators/armature.py" in names and "panels/sidebar.py" in names
    wheels = [n for n in names if n.startswith("wheels/")]
    assert any(w.startswith("wheels/scipy-") and "manylinux" in w for w in wheels)
    assert any(w.startswith("wheels/networkx-") for w in wheels)
    assert any(w.startswith("wheels/trimesh-") for w in wheels)
    assert any(w.startswith("wheels/scikit_image-") for w in wheels)
    # the quality report's matplotlib with its dependencies (numpy excepted)
    for name in ("matplotlib", "contourpy", "cycler", "fonttools", "kiwisolver", "pyparsing",
                 "python_dateutil", "tzdata", "pillow", "packaging"):
        assert any(w.startswith(f"wheels/{name}-") for w in wheels), name
    assert any(w.startswith("wheels/matplotlib-") and "manylinux" in w for w in wheels)
    assert not any("numpy" in w for w in wheels)
    assert not any("playwright" in w for w in wheels)
    assert not any("win_amd64" in w or "macosx" in w for w in wheels)
    assert not any(n.startswith(("tests/", ".venv/", "build/")) for n in names)
    assert 'platforms = [\n  "linux-x64",\n]' in manifest


INSTALL_SCRIPT = r"""
import json, sys
import bpy
zip_path = sys.argv[1]
status = bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True)
out = {"status": sorted(status)}
out["addons"] = sorted(a.module for a in bpy.context.preferences.addons)
out["operators"] = sorted(n for n in dir(bpy.ops.reebrig))
out["panel"] = "REEBRIG_PT_capture" in dir(bpy.types)
import importlib
pkg = importlib.import_module("bl_ext.user_default.reebrig")
out["file"] = pkg.__file__
out["scipy"] = importlib.import_module("scipy").__version__
print("RESULT " + json.dumps(out))
"""


def test_installed_zip_registers_the_addon(linux_zip, tmp_path):
    pytest.importorskip("bpy")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    out = subprocess.run([sys.executable, "-c", INSTALL_SCRIPT, str(linux_zip)], env=env,
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    assert out.returncode == 0 and lines, out.stdout[-2000:] + out.stderr[-2000:]
    info = json.loads(lines[-1][len("RESULT "):])
    assert info["status"] == ["FINISHED"]
    assert "bl_ext.user_default.reebrig" in info["addons"]
    for op in ("import_sequence", "extract", "bind", "export_bvh", "export_fbx"):
        assert op in info["operators"]
    assert info["panel"]
    assert str(tmp_path / "user") in info["file"]


EXTRACT_SCRIPT = r"""
import json, sys
import bpy
zip_path, work = sys.argv[1], sys.argv[2]
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                         enable_on_install=True)
import importlib
root = "bl_ext.user_default.reebrig"
synthetic = importlib.import_module(root + ".core.synthetic.captures")
frames = importlib.import_module(root + ".core.shape.frames")
summary = synthetic.write_capture(work + "/walk", synthetic.walk(frames=14))

# count the frames the worker processes analysed (the pool falls back to one process when a
# worker cannot unpickle what it is sent)
made, finished = [], []
real_pool = frames.process_pool
def counting_pool(*args, **kwargs):
    executor = real_pool(*args, **kwargs)
    made.append(executor._max_workers)
    submit = executor.submit
    def counted(*a, **k):
        future = submit(*a, **k)
        future.add_done_callback(lambda f: finished.append(f.exception() is None))
        return future
    executor.submit = counted
    return executor
frames.process_pool = counting_pool

settings = bpy.context.scene.reebrig
settings.source = work + "/walk/meshes"
settings.jobs = 2
status = bpy.ops.reebrig.extract()
arm = settings.armature
out = {"status": sorted(status), "armature": arm.name if arm else None,
       "bones": len(arm.data.bones) if arm else 0,
       "module": type(settings).__module__, "pools": made, "worker_frames": finished,
       "dummy_core": sys.modules["core"].__file__ if "core" in sys.modules else None,
       "sys_path_has_extension": any("reebrig" in p for p in sys.path)}
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow
def test_installed_extension_runs_extract_in_two_workers(linux_zip, tmp_path):
    """The installed zip's Extract runs its per-frame stage in two worker processes, which
    import the extension under Blender's name, while another add-on's top-level ``core``
    package is importable (and never touched)."""
    pytest.importorskip("bpy")
    dummy = tmp_path / "other_addon" / "core"
    dummy.mkdir(parents=True)
    (dummy / "__init__.py").write_text("raise ImportError('the other top-level core was "
                                       "imported')\n")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"),
               PYTHONPATH=str(dummy.parent))
    out = subprocess.run([sys.executable, "-c", EXTRACT_SCRIPT, str(linux_zip), str(tmp_path)],
                         env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    assert out.returncode == 0 and lines, out.stdout[-2000:] + out.stderr[-2000:]
    info = json.loads(lines[-1][len("RESULT "):])
    assert info["status"] == ["FINISHED"]
    assert info["armature"] and info["bones"] >= 10
    assert info["module"].startswith("bl_ext.user_default.reebrig")
    assert info["pools"] == [2]
    assert len(info["worker_frames"]) == 14 and all(info["worker_frames"]), info
    assert info["dummy_core"] is None
    assert not info["sys_path_has_extension"]
    assert "ImportError" not in out.stderr and "ModuleNotFoundError" not in out.stderr, \
        out.stderr[-2000:]

"""batch.py: argv of both invocation forms, exit statuses, one-line errors, no partial files."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import batch

ROOT = Path(batch.__file__).resolve().parent


def _run(*args, argv0=("batch.py",), timeout=120):
    code = ("import sys, runpy; sys.argv = %r; runpy.run_path('batch.py', run_name='__main__')"
            % (list(argv0) + list(args)))
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_script_argv_both_forms():
    assert batch.script_argv(["batch.py", "--meshes", "d", "--fps", "24"]) == [
        "--meshes", "d", "--fps", "24"]
    blender = ["blender", "-b", "--python-exit-code", "1", "--python", "batch.py", "--",
               "--meshes", "d", "--json", "o.json"]
    assert batch.script_argv(blender) == ["--meshes", "d", "--json", "o.json"]
    args = batch.build_parser().parse_args(batch.script_argv(blender))
    assert args.meshes == "d" and args.json == "o.json" and args.fps == 30.0
    assert args.progress == "text" and args.topology == "human"


@pytest.mark.parametrize("argv0", [("batch.py",),
                                   ("blender", "-b", "--python-exit-code", "1", "--python",
                                    "batch.py", "--")])
def test_usage_errors_exit_2_with_one_line(argv0, tmp_path):
    out = _run("--meshes", str(tmp_path / "missing"), argv0=argv0)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--meshes" in lines[0] and "missing" in lines[0]
    out = _run("--json", "x.json", argv0=argv0)  # no source
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    out = _run("--meshes", str(tmp_path), "--frames", "9:3", argv0=argv0)
    assert out.returncode == 2 and "--frames" in out.stderr
    out = _run("--meshes", str(tmp_path), "--json", str(tmp_path / "no" / "r.json"),
               argv0=argv0)
    assert out.returncode == 2 and "--json" in out.stderr


@pytest.fixture
def fake_pipeline(monkeypatch):
    """The package's pipeline replaced by one returning a real result (no shape stages)."""
    pytest.importorskip("bpy")
    from test_blender_armature import walking_result
    pkg = batch.package()
    pipeline = batch.core_module("pipeline")
    result_mod = batch.core_module("formats.result")
    base = walking_result(n_frames=15, seed=8)
    result = result_mod.KinematicResult(base.frames, base.joint_names, base.parents,
                                        base.positions, base.intervals)
    state = {"raise": None, "progress": []}

    def run_pipeline(options, on_progress=None):
        if on_progress:
            on_progress(pipeline.Progress("shape", 1, 2, "shape structure of frame 1", 0.3))
            on_progress(pipeline.Progress("motion", 1, 1, "fitted", 0.9))
        if state["raise"]:
            raise state["raise"]
        return pipeline.PipelineOutput(result=result)

    monkeypatch.setattr(pipeline, "run_pipeline", run_pipeline)
    return pkg, result, state


def test_success_writes_all_outputs(fake_pipeline, tmp_path, capsys):
    pkg, result, _ = fake_pipeline
    outs = {k: tmp_path / f"out.{k}" for k in ("json", "bvh", "fbx", "blend")}
    argv = ["batch.py", "--meshes", str(tmp_path), "--progress", "json", "--fps", "24"]
    for k, p in outs.items():
        argv += [f"--{k}", str(p)]
    assert batch.main(argv) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert [json.loads(line)["stage"] for line in err] == ["shape", "motion"]
    for p in outs.values():
        assert p.exists() and p.stat().st_size > 0
    data = json.loads(outs["json"].read_text())
    assert data["format"] == "reebrig-kinematics"
    assert np.allclose(data["positions"], result.positions, atol=1e-5)
    assert "Frame Time: 0.04166667" in outs["bvh"].read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in outs.values())


def test_structure_error_exits_3_without_files(fake_pipeline, tmp_path, capsys):
    pkg, _, state = fake_pipeline
    errors = batch.core_module("errors")
    state["raise"] = errors.StructureError("capture: no coherent interval (40 frames with 4 "
                                           "ends, 20 with 5)")
    out = tmp_path / "r.json"
    assert batch.main(["batch.py", "--meshes", str(tmp_path), "--json", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("batch.py: capture: no coherent interval")
    assert list(tmp_path.iterdir()) == []


def test_failure_while_writing_leaves_no_partial_file(fake_pipeline, tmp_path, monkeypatch,
                                                      capsys):
    pkg, _, _ = fake_pipeline
    bvh_export = batch.core_module("output.bvh_export")

    def broken(result, path, **kw):
        Path(path).write_text("HIERARCHY\nROOT half")
        raise RuntimeError("disk full")

    monkeypatch.setattr(bvh_export, "write_bvh", broken)
    argv = ["batch.py", "--meshes", str(tmp_path), "--json", str(tmp_path / "r.json"),
            "--bvh", str(tmp_path / "r.bvh")]
    assert batch.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "batch.py: internal error: RuntimeError: disk full"
    assert list(tmp_path.iterdir()) == []


def test_real_capture_without_structure_exits_3(tmp_path):
    """Spheres have no limbs: no coherent interval, exit 3, the counts named, no output."""
    import trimesh
    caps = tmp_path / "balls"
    caps.mkdir()
    for f in range(1, 7):
        ball = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
        ball.apply_translation([0.05 * f, 0, 1])
        ball.export(caps / f"ball_{f:02d}.ply")
    out = tmp_path / "out"
    out.mkdir()
    done = _run("--meshes", str(caps), "--json", str(out / "r.json"), "--bvh",
                str(out / "r.bvh"), "--jobs", "2", "--progress", "json", timeout=300)
    assert done.returncode == 3, done.stderr[-2000:]
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("batch.py: ") and "coherent" in last and "frames" in last
    assert "Traceback" not in done.stderr
    progress = [json.loads(line) for line in done.stderr.strip().splitlines()[:-1]]
    assert progress and all(0.0 <= p["fraction"] <= 1.0 for p in progress)
    assert list(out.iterdir()) == []


def test_bvh_that_would_move_differently_exits_3_without_files(monkeypatch, tmp_path, capsys):
    """A result whose hips move the thighs independently of the spine (non-rigid): the BVH
    writer refuses with one line naming the file, joint and frame; nothing is written."""
    from rigid_motion import loosen, rigid_clip_result
    pipeline = batch.core_module("pipeline")
    result_mod = batch.core_module("formats.result")
    base = loosen(rigid_clip_result(frames=12), "thigh.L", 0.04, frame=6)
    result = result_mod.KinematicResult(base.frames, base.joint_names, base.parents,
                                        base.positions, base.intervals, extras=base.extras)
    monkeypatch.setattr(pipeline, "run_pipeline",
                        lambda options, on_progress=None: pipeline.PipelineOutput(result=result))
    outs = [tmp_path / "r.json", tmp_path / "r.bvh"]
    argv = ["batch.py", "--meshes", str(tmp_path), "--json", str(outs[0]), "--bvh", str(outs[1])]
    assert batch.main(argv) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "r.bvh" in err[0] and "frame 6" in err[0] and "not written" in err[0]
    assert not list(tmp_path.iterdir())


def test_cluster_and_takes_options_in_the_blender_form(tmp_path):
    blender = ["blender", "-b", "--python-exit-code", "1", "--python", "batch.py", "--",
               "--takes", "day1.txt", "--out", "results", "--scheduler", "tcp://10.0.0.5:8786",
               "--formats", "json,bvh", "--cache", "/shared/cache"]
    args = batch.build_parser().parse_args(batch.script_argv(blender))
    assert (args.takes, args.out, args.scheduler) == ("day1.txt", "results",
                                                      "tcp://10.0.0.5:8786")
    assert args.formats == "json,bvh" and args.cache == "/shared/cache"
    assert args.meshes is None and args.json is None
    args = batch.build_parser().parse_args(["--meshes", "d"])
    assert args.scheduler is None and args.takes is None  # the local run is the default


@pytest.mark.parametrize("extra, option", [
    (["--json", "x.json"], "--json"),            # outputs of many takes go to --out
    ([], "--takes"),                              # no --out
    (["--out", "o", "--formats", "json,obj"], "--formats"),
    (["--out", "o", "--scheduler", "10.0.0.5:8786"], "--scheduler"),
    (["--out", "o", "--frames", "1:5"], "--frames"),
    (["--out", "o", "--truth", "takes.txt"], "--truth"),   # one truth cannot fit every take
    (["--out", "o", "--rigify"], "--rigify"),              # needs blend in --formats
])
def test_takes_usage_errors_exit_2_with_one_line(tmp_path, extra, option):
    listing = tmp_path / "takes.txt"
    listing.write_text("a\n")
    out = subprocess.run([sys.executable, str(ROOT / "batch.py"), "--takes", str(listing),
                          *extra], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and option in lines[0], out.stderr


def test_takes_lists_and_folders(tmp_path):
    for name in ("walk", "run"):
        (tmp_path / "day" / name).mkdir(parents=True)
    (tmp_path / "day" / "run" / "cameras.json").write_text("{}")
    (tmp_path / "day" / "notes.txt").write_text("")
    assert batch.read_takes(str(tmp_path / "day")) == [
        ("run", str(tmp_path / "day" / "run"), "multiview"),
        ("walk", str(tmp_path / "day" / "walk"), "meshes")]
    listing = tmp_path / "day" / "list.txt"
    listing.write_text("# takes\nwalk\n\n  run  \n")
    assert [t[0] for t in batch.read_takes(str(listing))] == ["walk", "run"]
    listing.write_text("walk\nother/walk\n")
    with pytest.raises(batch.UsageError, match="two takes named 'walk'"):
        batch.read_takes(str(listing))


def test_the_local_path_never_imports_dask():
    code = ("import sys, batch; batch.core_module('pipeline'); batch.core_module('shape.frames');"
            "batch.core_module('kinematics.integrate'); batch.core_module('workers');"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr

"""Headless ReebRig: the DESIGN.md batch contract.

::

    python batch.py (--meshes DIR|FILE.abc | --multiview DIR | --demo) [--json OUT.json]
                    [--blend OUT.blend] [--bvh OUT.bvh] [--fbx OUT.fbx] [--frames FIRST:LAST]
                    [--topology human|auto] [--ends N] [--up Z|Y] [--scale S] [--fps F]
                    [--jobs N] [--cache DIR] [--progress text|json] [--naming PRESET]
                    [--report OUT.html [--truth ground_truth.json]]
                    [--rigify]
    blender -b --python-exit-code 1 --python batch.py -- <the same arguments>

Exit status: 0 success; 2 bad input or usage (one line naming the file or option); 3 the data
cannot give a structure; 1 an internal error. Outputs are written to temporary files and renamed
into place only when the whole run succeeded, so a failure leaves no partial file. ``--blend``,
``--bvh`` and ``--fbx`` are written by the same functions as the sidebar's operators.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import sys
import tempfile
import threading
import traceback
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PACKAGE = "reebrig"


def package():
    """The extension as a package (``reebrig``), so ``operators`` can import ``..core``.

    Inside an installed extension the package is already loaded under its own name; from a
    source tree the folder holding this file is loaded as ``reebrig``.
    """
    if __package__:
        return sys.modules[__package__]
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    spec = importlib.util.spec_from_file_location(
        PACKAGE, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = module
    spec.loader.exec_module(module)
    return module


def script_argv(argv: list[str]) -> list[str]:
    """The script's own arguments from ``sys.argv`` in either invocation form.

    ``blender -b --python-exit-code 1 --python batch.py -- ARGS`` passes Blender's whole
    command line; the script's arguments are those after the first ``--``. ``python batch.py
    ARGS`` passes ``[batch.py, ARGS...]``.
    """
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def core_module(name: str):
    """A module of the extension's ``core`` (``core_module("output.evaluate")``).

    The pipeline imports itself relatively inside the package, never as a top-level ``core``,
    and its worker processes register the package under the same name (``core.workers``).
    """
    from importlib import import_module
    return import_module(f"{package().__name__}.core.{name}")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2
        raise UsageError(message)


class UsageError(Exception):
    pass


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into the same clean path as Ctrl-C (temporary files removed)."""


_HELD = {"depth": 0, "pending": None}


def _on_signal(signum, frame):
    exc = Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    if _HELD["depth"]:
        _HELD["pending"] = exc  # raised when the held block ends
        return
    raise exc


@contextmanager
def sigterm_as_interrupt():
    """While the block runs, SIGTERM raises :class:`Terminated` and Ctrl-C KeyboardInterrupt in
    the main thread (Python runs signal handlers there), both deferred inside
    :func:`signals_held`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextmanager
def signals_held():
    """Ctrl-C and SIGTERM wait while the block runs (the outputs are renamed all or none); the
    signal's exception is raised when it ends."""
    _HELD["depth"] += 1
    try:
        yield
    finally:
        _HELD["depth"] -= 1
        if not _HELD["depth"] and _HELD["pending"] is not None:
            exc, _HELD["pending"] = _HELD["pending"], None
            raise exc


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="batch.py", description="ReebRig headless: capture -> kinematic "
                     "structure -> JSON/BVH/FBX/.blend.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--meshes", metavar="DIR|FILE.abc", help="mesh sequence folder or Alembic file")
    source.add_argument("--multiview", metavar="DIR", help="multi-view capture folder")
    source.add_argument("--demo", action="store_true",
                        help="generate the built-in demo capture into demo_output/ and run on it")
    parser.add_argument("--json", metavar="OUT.json", help="write the result JSON")
    parser.add_argument("--blend", metavar="OUT.blend", help="write a .blend with the rig")
    parser.add_argument("--bvh", metavar="OUT.bvh", help="write a Y-up BVH")
    parser.add_argument("--fbx", metavar="OUT.fbx", help="write an FBX")
    parser.add_argument("--render", metavar="OUT.png",
                        help="write a Workbench still of the armature over the bound mesh")
    parser.add_argument("--report", metavar="OUT.html",
                        help="write the quality report (one self-contained HTML page)")
    parser.add_argument("--truth", metavar="ground_truth.json",
                        help="score against this ground truth (printed; in --report)")
    parser.add_argument("--frames", metavar="FIRST:LAST", help="frame range (inclusive)")
    parser.add_argument("--topology", choices=("human", "auto"), default="human")
    parser.add_argument("--ends", type=int, help="expected number of end points")
    parser.add_argument("--up", choices=("Z", "Y"), default="Z")
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--jobs", type=int)
    parser.add_argument("--cache", metavar="DIR")
    parser.add_argument("--rest-frame", type=int)
    parser.add_argument("--progress", choices=("text", "json"), default="text")
    parser.add_argument("--naming", choices=("blender", "mixamo", "unreal"), default="blender",
                        help="bone naming preset of the BVH/FBX")
    parser.add_argument("--rigify", action="store_true",
                        help="--blend: add a Rigify rig (IK/FK controls) keyed on every frame; "
                        "a non-human result keeps the plain armature, with a note")
    parser.add_argument("--output-dir", metavar="DIR", help="--demo: where to write (default demo_output/)")
    guards = parser.add_argument_group(
        "size guards", "a larger input stops with exit status 2 naming the size; 0: no guard")
    guards.add_argument("--max-vertices", type=int, metavar="N",
                        help="vertices of one frame's surface (default 1,000,000)")
    guards.add_argument("--max-total-vertices", type=int, metavar="N",
                        help="frames x vertices of a mesh sequence (default 20,000,000)")
    guards.add_argument("--max-voxels", type=int, metavar="N",
                        help="voxels of a frame's visual-hull grid (default 64,000,000)")
    guards.add_argument("--max-graph", type=int, metavar="N",
                        help="regions of a frame's finest Reeb graph (default 1,000)")
    return parser


def parse_frames(text: str | None):
    if text is None:
        return None
    try:
        first, last = (int(v) for v in text.split(":"))
    except ValueError:
        raise UsageError(f"--frames: expected FIRST:LAST integers, got {text!r}") from None
    if last < first:
        raise UsageError(f"--frames: LAST ({last}) is before FIRST ({first})")
    return (first, last)


def check_args(args) -> None:
    if not args.fps > 0:
        raise UsageError(f"--fps: must be positive, got {args.fps}")
    if not args.scale > 0:
        raise UsageError(f"--scale: must be positive, got {args.scale}")
    if args.ends is not None and args.ends < 1:
        raise UsageError(f"--ends: must be at least 1, got {args.ends}")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: must be at least 1, got {args.jobs}")
    for option in ("max_vertices", "max_total_vertices", "max_voxels", "max_graph"):
        value = getattr(args, option)
        if value is not None and value < 0:
            raise UsageError(f"--{option.replace('_', '-')}: must be 0 (no guard) or more, "
                             f"got {value}")
    for option in ("json", "blend", "bvh", "fbx", "render", "report"):
        value = getattr(args, option)
        if value is not None:
            folder = Path(value).resolve().parent
            if not folder.is_dir():
                raise UsageError(f"--{option}: folder {folder} does not exist")
    if args.truth is not None and not Path(args.truth).is_file():
        raise UsageError(f"--truth: {args.truth} not found")
    if args.rigify and not args.blend:
        raise UsageError("--rigify: needs --blend (the Rigify rig is written into the .blend)")
    source = args.meshes or args.multiview
    if source is not None and not Path(source).exists():
        option = "--meshes" if args.meshes else "--multiview"
        raise UsageError(f"{option}: {source} not found")


class Reporter:
    """Progress lines on stderr: human text or one JSON object per line."""

    def __init__(self, mode: str, stream=None):
        self.mode = mode
        self.stream = stream if stream is not None else sys.stderr
        self._last = None

    def __call__(self, progress) -> None:
        if self.mode == "json":
            self.stream.write(json.dumps({
                "stage": progress.stage, "done": progress.done, "total": progress.total,
                "message": progress.message, "fraction": round(float(progress.fraction), 4)}) + "\n")
        else:
            key = (progress.stage, progress.done)
            if key == self._last:
                return
            self._last = key
            self.stream.write(f"[{100 * progress.fraction:5.1f}%] {progress.stage}: "
                              f"{progress.message}\n")
        self.stream.flush()


class Outputs:
    """Temporary files beside the requested outputs, renamed into place by :meth:`commit`."""

    def __init__(self):
        self.pending: list[tuple[str, str]] = []
        self.committed = False

    def temp(self, final: str) -> str:
        final_path = Path(final).resolve()
        fd, tmp = tempfile.mkstemp(prefix=f".{final_path.stem}.", suffix=final_path.suffix,
                                   dir=final_path.parent)
        os.close(fd)
        os.unlink(tmp)
        self.pending.append((tmp, str(final_path)))
        return tmp

    def commit(self) -> None:
        umask = os.umask(0)
        os.umask(umask)
        with signals_held():
            for tmp, final in self.pending:
                os.chmod(tmp, 0o666 & ~umask)  # temporary files are private; results are not
                os.replace(tmp, final)
            self.pending.clear()
            self.committed = True

    def discard(self) -> None:
        with signals_held():  # a second Ctrl-C must not leave a temporary file behind
            for tmp, _ in self.pending:
                for path in (tmp, tmp + "1"):
                    if os.path.exists(path):
                        os.unlink(path)
            self.pending.clear()


def demo_source(output_dir: Path, out=None, jobs=None):
    """Generate the built-in demo capture (``core.synthetic.captures.demo_capture``) into ``output_dir``.

    Returns the mesh folder and the ground-truth file.
    """
    synthetic = core_module("synthetic.captures")
    output_dir.mkdir(parents=True, exist_ok=True)
    summary = synthetic.demo_capture(output_dir / "capture", jobs=jobs or 1)
    print(f"demo capture: {summary}", file=out, flush=True)
    capture_dir = Path(summary.out_dir)
    return capture_dir / "meshes", capture_dir / "ground_truth.json"


def run(args, out=None, err=None) -> int:
    """Run the parsed batch arguments; returns the exit status."""
    out = out or sys.stdout
    err = err or sys.stderr
    pkg = package()
    from importlib import import_module
    user_errors = core_module("errors").ReebRigError
    outputs = Outputs()
    try:
        if args.demo:
            Path(args.output_dir or ROOT / "demo_output").mkdir(parents=True, exist_ok=True)
        check_args(args)
        frames = parse_frames(args.frames)
        ground_truth = Path(args.truth) if args.truth else None
        source, kind = args.meshes or args.multiview, "multiview" if args.multiview else "meshes"
        if args.demo:
            out_dir = Path(args.output_dir or ROOT / "demo_output").resolve()
            mesh_dir, gt = demo_source(out_dir, out, jobs=args.jobs)
            source, kind = str(mesh_dir), "meshes"
            if ground_truth is None and gt.exists():
                ground_truth = gt
            for option, name in (("json", "result.json"), ("bvh", "result.bvh")):
                if getattr(args, option) is None:
                    setattr(args, option, str(out_dir / name))
        pipeline = core_module("pipeline")
        if kind == "meshes" and str(source).lower().endswith(".abc"):
            source = alembic_capture(pkg, source, frames)
        options = pipeline.PipelineOptions(
            source=source, kind=kind, frames=frames, topology=args.topology, ends=args.ends,
            up=args.up, scale=args.scale, fps=args.fps, jobs=args.jobs, cache=args.cache,
            rest_frame=args.rest_frame, max_vertices=args.max_vertices,
            max_total_vertices=args.max_total_vertices, max_voxels=args.max_voxels,
            max_graph=args.max_graph)
        # read before the run, so a bad file fails at once
        truth = None if ground_truth is None else \
            core_module("output.evaluate").read_ground_truth(ground_truth)
        output = pipeline.run_pipeline(options, on_progress=Reporter(args.progress, err))
        write_outputs(pkg, output, args, outputs, truth=truth, out=out)
        outputs.commit()
        result = output.result
        print(f"{len(result.frames)} frames, {result.n_joints} joints, "
              f"{sum(1 for i in result.intervals if i.get('coherent'))} coherent interval(s)",
              file=out)
        if truth is not None:
            evaluate = core_module("output.evaluate")
            print(evaluate.score_sequence(result, truth).report(), file=out)
        return 0
    except UsageError as exc:
        outputs.discard()
        print(f"batch.py: {exc}", file=err)
        return 2
    except user_errors as exc:
        outputs.discard()
        print(f"batch.py: {exc}", file=err)
        return exc.exit_status
    except KeyboardInterrupt as exc:
        outputs.discard()
        how = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
        print(f"batch.py: {how}" + ("" if outputs.committed else ": no output written"),
              file=err)
        return 1
    except Exception as exc:  # internal error: one line, details only with REEBRIG_DEBUG
        outputs.discard()
        if os.environ.get("REEBRIG_DEBUG"):
            traceback.print_exc(file=err)
        print(f"batch.py: internal error: {type(exc).__name__}: {exc}", file=err)
        return 1


def alembic_capture(pkg, path: str, frames):
    """An Alembic file read through Blender's importer into an in-memory capture."""
    from importlib import import_module
    try:
        import bpy
    except ImportError:
        raise UsageError(f"--meshes: {path}: reading Alembic needs Blender (the bpy module)") \
            from None
    sequence = import_module(f"{pkg.__name__}.operators.sequence")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    collection = sequence.import_sequence(bpy.context, path)
    return sequence.capture_from_scene(bpy.context, collection, frames=frames)


def write_outputs(pkg, output, args, outputs: Outputs, truth=None, out=None) -> None:
    """Write every requested output to temporary files (committed by the caller)."""
    from importlib import import_module
    result = output.result
    if args.json:
        core_module("formats.result").write_result(result, outputs.temp(args.json))
    if args.bvh:
        core_module("output.bvh_export").write_bvh(
            result, outputs.temp(args.bvh), fps=args.fps, naming=args.naming)
    if args.blend or args.fbx or args.render:
        import bpy
        writers = import_module(f"{pkg.__name__}.operators.writers")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene_objects = writers.scene_from_output(output, fps=args.fps)
        if args.fbx:
            writers.write_fbx(outputs.temp(args.fbx), scene_objects, naming=args.naming,
                              fps=args.fps)
        if args.rigify:
            add_rigify(pkg, scene_objects["armature"], result, out)
        if args.blend:
            writers.write_blend(outputs.temp(args.blend))
        if args.render:
            frames = result.frames
            writers.render_preview(outputs.temp(args.render), scene_objects,
                                   frame=frames[len(frames) // 2])
    if args.report:
        write_report(pkg, output, outputs.temp(args.report), truth)


def write_report(pkg, output, path: str, truth=None) -> None:
    """The quality report: with Workbench stills where Blender (bpy) is there, else without."""
    from importlib import import_module
    try:
        import bpy  # noqa: F401
    except ImportError:
        core_module("output.report").write_report(path, output.result, truth)
        return
    renders = import_module(f"{pkg.__name__}.operators.report_renders")
    renders.write_report(path, output.result, output.rest_mesh, truth, output.capture)


def add_rigify(pkg, armature, result, out=None) -> None:
    """The Rigify rig of ``--rigify``; a non-human result keeps the plain armature (one note)."""
    import bpy
    from importlib import import_module
    rigify_rig = import_module(f"{pkg.__name__}.operators.rigify_rig")
    try:
        _, rig = rigify_rig.build_rigify(bpy.context, armature, result)
    except rigify_rig.NotHuman as exc:
        print(f"rigify: {exc}: the .blend has the plain armature only", file=out)
        return
    print(f"rigify: {rig.name} keyed on {result.n_frames} frames", file=out)


def main(argv: list[str] | None = None, out=None, err=None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    argv = script_argv(sys.argv if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(f"batch.py: {exc}", file=err)
        return 2
    with sigterm_as_interrupt():
        return run(args, out=out, err=err)


if __name__ == "__main__":
    sys.exit(main())

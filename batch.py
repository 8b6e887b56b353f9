"""Headless ReebRig: the DESIGN.md batch contract.

::

    python batch.py (--meshes DIR|FILE.abc | --multiview DIR | --demo) [--json OUT.json]
                    [--blend OUT.blend] [--bvh OUT.bvh] [--fbx OUT.fbx] [--frames FIRST:LAST]
                    [--topology human|auto] [--ends N] [--up Y|Z|auto] [--scale S] [--fps F]
                    [--jobs N] [--cache DIR] [--progress text|json] [--naming PRESET]
                    [--report OUT.html [--truth ground_truth.json]]
                    [--rigify] [--scheduler tcp://HOST:PORT]
    python batch.py --takes LIST.txt|DIR --out DIR
                    [--formats json,bvh,fbx,blend,render,report] [the options above but the
                    outputs, --frames and --truth]
    blender -b --python-exit-code 1 --python batch.py -- <the same arguments>

Exit status: 0 success; 2 bad input or usage (one line naming the file or option); 3 the data
cannot give a structure; 1 an internal error. ``--scheduler`` runs the per-frame and
per-interval work on a ``dask.distributed`` cluster (``core.cluster``; Dask is imported only
then). ``--takes`` runs many captures in one call: one per line of LIST.txt (paths relative to
the list's folder; blank lines and ``#`` comments skipped) or every sub-folder (and ``.abc``
file) of DIR, each written to ``OUT/<take>.<format>``; each take prints one line (``take NAME:
ok ...`` or ``take NAME: exit S: message``), a summary line closes, and the exit status is 0
when every take succeeded, else the first failed take's. Outputs are written to temporary files and renamed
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


#: What ``--formats`` may name: the single-capture output options.
TAKE_FORMATS = ("json", "bvh", "fbx", "blend", "render", "report")
_SUFFIX = {"json": ".json", "bvh": ".bvh", "fbx": ".fbx", "blend": ".blend", "render": ".png",
           "report": ".html"}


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


def _up_choice(text: str) -> str:
    key = text.strip().lower()
    if key in ("y", "z"):
        return key.upper()
    if key in ("auto", "file"):
        return key
    raise argparse.ArgumentTypeError(f"expected Y, Z or auto, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="batch.py", description="ReebRig headless: capture -> kinematic "
                     "structure -> JSON/BVH/FBX/.blend.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--meshes", metavar="DIR|FILE.abc", help="mesh sequence folder or Alembic file")
    source.add_argument("--multiview", metavar="DIR", help="multi-view capture folder")
    source.add_argument("--demo", action="store_true",
                        help="generate the built-in demo capture into demo_output/ and run on it")
    source.add_argument("--takes", metavar="LIST.txt|DIR",
                        help="many captures: a list file (one path a line) or a folder of them")
    parser.add_argument("--out", metavar="DIR", help="--takes: folder of the results")
    parser.add_argument("--formats", default="json",
                        help="--takes: outputs of each take, comma-separated from "
                             f"{','.join(TAKE_FORMATS)} (default json)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="run on the dask.distributed cluster of this scheduler")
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
    parser.add_argument("--up", type=_up_choice, default="file", metavar="Y|Z|auto",
                        help="up axis of the files (default: the format's convention, OBJ and "
                             "glTF Y-up, PLY and STL Z-up; auto: detected, and logged)")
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
    if args.takes is not None:
        given = [f"--{o}" for o in TAKE_FORMATS if getattr(args, o) is not None]
        if given:
            raise UsageError(f"{given[0]}: with --takes, outputs go to --out (see --formats)")
        if args.out is None:
            raise UsageError("--takes: needs --out DIR")
        for option in ("frames", "truth"):
            if getattr(args, option) is not None:
                raise UsageError(f"--{option}: not with --takes (one for every take)")
        formats = [f.strip() for f in args.formats.split(",") if f.strip()]
        wrong = [f for f in formats if f not in TAKE_FORMATS]
        if wrong or not formats:
            raise UsageError(f"--formats: {','.join(wrong) or 'nothing'} is not one of "
                             f"{','.join(TAKE_FORMATS)}")
        args.formats = formats
        if args.rigify and "blend" not in formats:
            raise UsageError("--rigify: needs blend in --formats (the Rigify rig is written "
                             "into the .blend)")
    else:
        if args.out is not None:
            raise UsageError("--out: only with --takes")
        if args.rigify and not args.blend:
            raise UsageError("--rigify: needs --blend (the Rigify rig is written into the "
                             ".blend)")
    if args.scheduler is not None and "://" not in args.scheduler:
        raise UsageError(f"--scheduler: expected tcp://HOST:PORT, got {args.scheduler!r}")
    source = args.meshes or args.multiview or args.takes
    if source is not None and not Path(source).exists():
        option = "--meshes" if args.meshes else "--multiview" if args.multiview else "--takes"
        raise UsageError(f"{option}: {source} not found")


class Reporter:
    """Progress lines on stderr: human text or one JSON object per line."""

    def __init__(self, mode: str, stream=None, take: str | None = None):
        self.mode = mode
        self.stream = stream if stream is not None else sys.stderr
        self.take = take
        self._last = None

    def __call__(self, progress) -> None:
        if self.mode == "json":
            item = {"stage": progress.stage, "done": progress.done, "total": progress.total,
                    "message": progress.message, "fraction": round(float(progress.fraction), 4)}
            if self.take is not None:
                item = {"take": self.take, **item}
            self.stream.write(json.dumps(item) + "\n")
        else:
            key = (progress.stage, progress.done)
            if key == self._last:
                return
            self._last = key
            take = "" if self.take is None else f"take {self.take}: "
            self.stream.write(f"[{100 * progress.fraction:5.1f}%] {take}{progress.stage}: "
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
    executor = None
    try:
        try:
            if args.demo:
                Path(args.output_dir or ROOT / "demo_output").mkdir(parents=True, exist_ok=True)
            check_args(args)
            takes = read_takes(args.takes) if args.takes is not None else None
            executor = cluster_executor(args.scheduler)
        except UsageError as exc:
            print(f"batch.py: {exc}", file=err)
            return 2
        if takes is not None:
            return run_takes(args, takes, executor, out, err)
        status, message = run_one(args, executor, out, err)
        if message:
            print(f"batch.py: {message}", file=err)
        return status
    except KeyboardInterrupt as exc:
        how = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
        committed = getattr(exc, "outputs_committed", False)
        print(f"batch.py: {how}" + ("" if committed else ": no output written"), file=err)
        return 1
    finally:
        if executor is not None:
            executor.client.close()


def cluster_executor(address: str | None):
    """The ``core.cluster.DaskExecutor`` of ``--scheduler`` (None without it)."""
    if address is None:
        return None
    try:
        cluster = core_module("cluster")
    except ImportError as exc:
        raise UsageError(f"--scheduler: needs dask.distributed ({exc}); install "
                         "requirements.txt") from None
    try:
        return cluster.connect(address)
    except (OSError, ValueError) as exc:
        raise UsageError(f"--scheduler: cannot reach {address} ({exc})") from None


def read_takes(path: str) -> list[tuple[str, str, str]]:
    """(name, source, kind) of every take of ``--takes``: the lines of a list file (relative
    to its folder) or the sub-folders and ``.abc`` files of a folder, in name order."""
    where = Path(path)
    if where.is_dir():
        entries = sorted(p for p in where.iterdir()
                         if not p.name.startswith(".")
                         and (p.is_dir() or p.suffix.lower() == ".abc"))
    else:
        try:
            lines = where.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise UsageError(f"--takes: cannot read {path} ({exc})") from None
        entries = [where.parent / line.strip() for line in lines
                   if line.strip() and not line.lstrip().startswith("#")]
    if not entries:
        raise UsageError(f"--takes: {path} names no capture")
    takes, seen = [], {}
    for entry in entries:
        name = entry.stem if entry.suffix.lower() == ".abc" else entry.name
        if name in seen:
            raise UsageError(f"--takes: two takes named {name!r} ({seen[name]}, {entry})")
        seen[name] = entry
        kind = "multiview" if (entry / "cameras.json").is_file() else "meshes"
        takes.append((name, str(entry), kind))
    return takes


def run_takes(args, takes, executor, out, err) -> int:
    """Every take in turn, each its own result and its own line; the exit status is 0 when
    all succeeded, else the first failed take's."""
    import copy

    out_dir = Path(args.out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"batch.py: --out: cannot create {out_dir} ({exc.strerror or exc})", file=err)
        return 2
    failed, ran = [], 0
    try:
        for name, source, kind in takes:
            take = copy.copy(args)
            take.takes, take.meshes, take.multiview = None, None, None
            setattr(take, kind, source)
            for fmt in args.formats:
                setattr(take, fmt, str(out_dir / f"{name}{_SUFFIX[fmt]}"))
            status, message = run_one(take, executor, out, err, name=name)
            ran += 1
            if status:
                failed.append((name, status))
                print(f"take {name}: exit {status}: {message}", file=out, flush=True)
    except KeyboardInterrupt:
        print(f"take {takes[ran][0]}: interrupted; takes: {ran - len(failed)} of "
              f"{len(takes)} succeeded before", file=out, flush=True)
        return 1
    summary = f"takes: {ran - len(failed)} of {len(takes)} succeeded"
    if failed:
        summary += "; failed: " + ", ".join(f"{n} (exit {s})" for n, s in failed)
    print(summary, file=out, flush=True)
    return failed[0][1] if failed else 0


def run_one(args, executor, out, err, name: str | None = None) -> tuple[int, str]:
    """One capture: (exit status, one-line message of a failure or ""); an interrupt is
    raised on after its outputs are discarded. ``name``: a take's (its success line goes to
    ``out`` as ``take NAME: ok: ...``)."""
    pkg = package()
    user_errors = core_module("errors").ReebRigError
    outputs = Outputs()
    try:
        frames = parse_frames(args.frames)
        ground_truth = Path(args.truth) if args.truth else None
        source, kind = args.meshes or args.multiview, "multiview" if args.multiview else "meshes"
        if args.demo:
            out_dir = Path(args.output_dir or ROOT / "demo_output").resolve()
            mesh_dir, gt = demo_source(out_dir, out, jobs=args.jobs)
            source, kind = str(mesh_dir), "meshes"
            if ground_truth is None and gt.exists():
                ground_truth = gt
            for option, file_name in (("json", "result.json"), ("bvh", "result.bvh")):
                if getattr(args, option) is None:
                    setattr(args, option, str(out_dir / file_name))
        if name is not None and not Path(source).exists():
            raise UsageError(f"{source}: not found")
        pipeline = core_module("pipeline")
        if kind == "meshes" and str(source).lower().endswith(".abc"):
            source = alembic_capture(pkg, source, frames)
        options = pipeline.PipelineOptions(
            source=source, kind=kind, frames=frames, topology=args.topology, ends=args.ends,
            up=args.up, scale=args.scale, fps=args.fps, jobs=args.jobs, cache=args.cache,
            rest_frame=args.rest_frame, max_vertices=args.max_vertices,
            max_total_vertices=args.max_total_vertices, max_voxels=args.max_voxels,
            max_graph=args.max_graph, executor=executor)
        # read before the run, so a bad file fails at once
        truth = None if ground_truth is None else \
            core_module("output.evaluate").read_ground_truth(ground_truth)
        output = pipeline.run_pipeline(options,
                                       on_progress=Reporter(args.progress, err, take=name))
        write_outputs(pkg, output, args, outputs, truth=truth, out=out)
        outputs.commit()
        result = output.result
        summary = (f"{len(result.frames)} frames, {result.n_joints} joints, "
                   f"{sum(1 for i in result.intervals if i.get('coherent'))} coherent "
                   "interval(s)")
        print(summary if name is None else f"take {name}: ok: {summary}", file=out, flush=True)
        if truth is not None:
            evaluate = core_module("output.evaluate")
            print(evaluate.score_sequence(result, truth).report(), file=out)
        return 0, ""
    except UsageError as exc:
        outputs.discard()
        return 2, str(exc)
    except user_errors as exc:
        outputs.discard()
        return exc.exit_status, str(exc)
    except KeyboardInterrupt as exc:
        outputs.discard()
        exc.outputs_committed = outputs.committed
        raise
    except Exception as exc:  # internal error: one line, details only with REEBRIG_DEBUG
        outputs.discard()
        if os.environ.get("REEBRIG_DEBUG"):
            traceback.print_exc(file=err)
        return 1, f"internal error: {type(exc).__name__}: {exc}"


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
            result, outputs.temp(args.bvh), fps=args.fps, naming=args.naming, name=args.bvh)
    if args.blend or args.fbx or args.render:
        import bpy
        writers = import_module(f"{pkg.__name__}.operators.writers")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene_objects = writers.scene_from_output(output, fps=args.fps)
        if args.fbx:
            writers.write_fbx(outputs.temp(args.fbx), scene_objects, naming=args.naming,
                              fps=args.fps, name=args.fbx)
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

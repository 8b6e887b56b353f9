"""The whole method, stage by stage, as a generator of progress (paper sec. 2, steps 1-7).

``iter_pipeline(options)`` yields :class:`Progress` items (stage, frame counts, a message and the
overall fraction) and returns a :class:`PipelineOutput`; the Blender operator steps it on a timer
so the interface redraws and Esc cancels, the batch command and ``execute()`` drain it with
``run_pipeline``. The pipeline calls the stages; no stage imports it:

1-2. capture -> watertight surface per frame (:mod:`core.capture`),
3.   integral geodesic, multiresolution Reeb graph and pERG per frame
     (:mod:`core.shape.frames`; worker processes),
4.   topologically coherent intervals (:mod:`core.shape.topology`),
5-7. per interval the initial model, graph deformation and correlation clustering, their
     integration, and the integrated structure fitted to every frame and named for
     retargeting (:mod:`core.kinematics.integrate`, with :mod:`core.human`),
     then the bind (:mod:`core.output.bind`): skinning weights of the rest frame fitted to
     the captured frames, and the bones' roll fitted on every third frame (interpolated
     between) into the result's ``extras["twist"]`` (the joints' positions are not changed).
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Generator

import numpy as np

from .errors import InputError
from .generators import drain, relay
from .formats.result import KinematicResult

# Relative weight of each stage in the overall progress fraction.
STAGE_WEIGHTS = {"shape": 0.66, "intervals": 0.02, "structure": 0.18, "motion": 0.08,
                 "skinning": 0.06}   # skinning: loading and fitting the captured frames


@dataclass
class PipelineOptions:
    """Everything a run needs; the batch command's options map onto these one to one."""

    source: object                      # a path, or a capture object (frames/name/load)
    kind: str = "meshes"                # "meshes" | "multiview"
    frames: tuple | None = None         # (first, last) frame numbers, inclusive
    topology: str = "human"             # "human" | "auto"
    ends: int | None = None             # expected end-point count (overrides the mode's)
    up: str = "file"                    # "file" (the format's convention) | "Y" | "Z" | "auto"
    scale: float = 1.0
    fps: float = 30.0
    jobs: int | None = None
    cache: str | None = None
    rest_frame: int | None = None
    # Size guards (core.capture.limits; None: the default, 0: no guard).
    max_vertices: int | None = None
    max_total_vertices: int | None = None
    max_voxels: int | None = None
    max_graph: int | None = None
    extra: dict = field(default_factory=dict)
    executor: object = None             # core.workers.Executor of the per-frame and
                                        # per-interval work (default: local processes)

    def limits(self):
        """The size guards of these options (:class:`core.capture.limits.Limits`)."""
        from .capture.limits import Limits
        return Limits.from_options(max_vertices=self.max_vertices,
                                   max_total_vertices=self.max_total_vertices,
                                   max_voxels=self.max_voxels, max_graph=self.max_graph)


@dataclass
class Progress:
    stage: str
    done: int
    total: int
    message: str
    fraction: float


@dataclass
class PipelineOutput:
    result: KinematicResult
    rest_mesh: object = None            # trimesh.Trimesh bound (the bind's rest shape)
    skin_weights: np.ndarray | None = None
    bone_names: list = field(default_factory=list)
    structures: list = field(default_factory=list)   # per-frame summaries (for Show Structure)
    capture: object = None              # the capture object the run read (frames, load)


class _Fraction:
    """Turns (stage, done, total) into the overall fraction using STAGE_WEIGHTS."""

    def __init__(self):
        self.finished = 0.0
        self.timings = {}               # wall-clock seconds per stage, in order
        self._since = time.perf_counter()

    def __call__(self, stage: str, done: int, total: int) -> float:
        return min(1.0, self.finished + STAGE_WEIGHTS[stage] * (done / max(total, 1)))

    def close(self, stage: str) -> None:
        self.finished += STAGE_WEIGHTS[stage]
        now = time.perf_counter()
        self.timings[stage] = now - self._since
        self._since = now


def _one_worker():
    """A local spawn pool of one worker as an executor, or None where none can be made."""
    from .workers import local_executor
    return local_executor(1) if (os.cpu_count() or 1) >= 2 else None


class FrameLoader:
    """``load(frame_number)`` of a capture: the frame's cleaned surface, or None where the
    capture has no such frame. Pickles with its capture, so workers load frames themselves."""

    def __init__(self, capture):
        self.capture = capture
        self._index = {int(f): i for i, f in enumerate(capture.frames)}

    def __call__(self, frame):
        i = self._index.get(int(frame))
        return None if i is None else self.capture.load(i)


def open_source(options: PipelineOptions):
    """The capture object for the options: a given object, a mesh folder or a multi-view folder,
    with the frames x vertices guard checked (``check_size``) before any frame is analysed."""
    limits = options.limits()
    if hasattr(options.source, "load") and hasattr(options.source, "frames"):
        capture = options.source
        if hasattr(capture, "limits"):
            capture.limits = limits
    elif options.kind == "meshes":
        from .capture.meshes import open_capture
        capture = open_capture(options.source, up=options.up, scale=options.scale,
                               frames=options.frames, limits=limits)
    elif options.kind == "multiview":
        from .capture.multiview import MultiViewCapture
        capture = MultiViewCapture(options.source, frames=options.frames, limits=limits,
                                   **options.extra.get("multiview", {}))
    else:
        raise InputError(f"--kind: unknown source kind {options.kind!r} (meshes or multiview)")
    if hasattr(capture, "check_size"):
        capture.check_size()
    return capture


def iter_pipeline(options: PipelineOptions) -> Generator[Progress, None, PipelineOutput]:
    """Run every stage, yielding progress; the generator's return value is the output."""
    from .kinematics import integrate
    from .output import bind
    from .output.bvh_export import solve_pose
    from .shape import frames as frames_stage
    from .shape import topology

    fraction = _Fraction()
    capture = open_source(options)
    params = frames_stage.ShapeParams(**{"max_graph": options.limits().max_graph,
                                         **options.extra.get("shape", {})})
    structures = []
    note = getattr(capture, "up_note", None)
    if note and options.kind == "meshes":
        yield Progress("shape", 0, len(capture.frames), note, fraction("shape", 0, 1))
    for _, done, total, structure in frames_stage.analyse_sequence(
            capture, params, jobs=options.jobs, cache=options.cache,
            executor=options.executor):
        structures.append(structure)
        yield Progress("shape", done, total, f"shape structure of frame {structure.frame}",
                       fraction("shape", done, total))
    fraction.close("shape")

    frame_numbers = [s.frame for s in structures]
    coherent = topology.classify(structures, mode=options.topology, ends=options.ends)
    min_length = int(options.extra.get("min_interval", 5))
    intervals = topology.coherent_intervals(frame_numbers, coherent, min_length,
                                           topologies=structures, mode=options.topology,
                                           ends=options.ends)
    yield Progress("intervals", 1, 1,
                   f"{sum(coherent)} of {len(coherent)} frames topologically coherent, "
                   f"{sum(1 for i in intervals if i.coherent)} coherent intervals",
                   fraction("intervals", 1, 1))
    fraction.close("intervals")

    result, rest_index = yield from integrate.kinematic_structure(
        structures, coherent, intervals, options, params,
        lambda stage, done, total, message: Progress(stage, done, total, message,
                                                     fraction(stage, done, total)),
        fraction.close)

    rest_mesh = capture.load(rest_index)
    fit = _refine_frames(result, capture, int(options.extra.get("refine_frames", REFINE_FRAMES)))
    # The bind's roll chunks go to workers that load their own frames: only for a capture
    # opened here from files (a given capture object may not pickle, or may hold every frame
    # in memory), on the given executor or one local worker beside this process (its spawn
    # starts with the first chunk; one worker: the two processes fill two cores, and each
    # worker holds its own copy of the libraries, about 200 MB).
    own_capture = not (hasattr(options.source, "load") and hasattr(options.source, "frames"))
    roll_pool = None
    if own_capture and options.executor is None and (options.jobs is None or options.jobs <= 0
                                                     or options.jobs >= 2):
        roll_pool = _one_worker()
    try:
        weights, twist, _, _, bound = yield from relay(
            bind.fit_bind(result, rest_mesh, FrameLoader(capture), fit, refine_height(rest_mesh),
                          twist=bool(options.extra.get("refine_twist", True)),
                          workers=int(options.jobs) if options.jobs and options.jobs > 0 else -1,
                          executor=(options.executor if own_capture else None) or roll_pool),
            lambda done, total, message: Progress("skinning", done, total, message,
                                                  fraction("skinning", done, total)))
    finally:
        if roll_pool is not None:
            roll_pool.close()
    if twist is not None:
        # The bones' fitted roll: the armature, BVH and FBX carry the motion the bind fits.
        result.extras["twist"] = twist
    # The mesh that is bound: the rest frame's captured surface in the rest shape the bind fits.
    import trimesh
    rest_mesh = trimesh.Trimesh(bound, rest_mesh.faces, process=False)
    pose = solve_pose(result)
    yield Progress("skinning", 1, 1, f"skinning weights fitted to {len(fit)} captured frames",
                   fraction("skinning", 1, 1))
    fraction.close("skinning")
    result.extras.update(run_extras(capture, structures, fraction.timings))
    return PipelineOutput(result=result, rest_mesh=rest_mesh, skin_weights=weights,
                          bone_names=list(pose.bone_names), structures=structures,
                          capture=capture)


#: Captured frames the bind's weights are fitted to (evenly spread; the roll is then fitted on
#: every third frame, :data:`core.output.bind.ROLL_EVERY`). Samba: 24 -> 48 frames changes the mean chamfer by 0.01% H (1.13 -> 1.14).
REFINE_FRAMES = 24


def _refine_frames(result, capture, count: int) -> list:
    """Frame numbers (in both the result and the capture) the bind is fitted to."""
    frames = [f for f in result.frames if f in set(capture.frames)]
    if count <= 0 or len(frames) < 2:
        return []
    pick = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    return [frames[i] for i in pick]


def refine_height(mesh) -> float:
    """Body height H of a rest mesh for the refinement's distances (its vertical extent)."""
    return float(np.ptp(np.asarray(mesh.vertices)[:, 2])) or 1.0


def run_extras(capture, structures, timings) -> dict:
    """What the run knows besides the structure, for the result's extras (the quality report).

    ``topology``: per frame the pERG's end and branch-point counts, branch degrees, cycles,
    loops (cycles or surface genus) and signature; ``timings``: wall-clock seconds per stage
    (while the interface steps the pipeline this includes its idle time between steps) and the
    per-frame shape stages summed over frames (worker seconds); ``input``: the capture's name,
    frame count and a SHA-1 over the frames' content fingerprints.
    """
    digest = hashlib.sha1()
    for i in range(len(capture.frames)):
        digest.update(str(capture.fingerprint(i)).encode())
    shape_stages = {}
    for s in structures:
        for key, seconds in (s.timings or {}).items():
            shape_stages[key] = shape_stages.get(key, 0.0) + float(seconds)
    topology = [{"frame": int(s.frame), "ends": len(s.topology.ends),
                 "branches": sorted((int(k) for k in s.topology.branches.values()), reverse=True),
                 "cycles": int(s.topology.cycles), "loops": int(s.topology.loops),
                 "signature": s.topology.signature} for s in structures]
    return {"topology": topology,
            "timings": {"stages": dict(timings), "shape_per_frame_total": shape_stages},
            "input": {"source": str(getattr(capture, "path", "") or "in-memory capture"),
                      "frames": len(capture.frames), "fingerprint": digest.hexdigest()}}


def run_pipeline(options: PipelineOptions,
                 on_progress: Callable[[Progress], None] | None = None) -> PipelineOutput:
    """Drain ``iter_pipeline``, passing each progress item to ``on_progress``."""
    return drain(iter_pipeline(options), on_progress)

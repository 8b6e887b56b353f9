"""Per-frame shape structure (paper section 2.1, steps 2-3; inputs of section 2.2).

``analyse_mesh`` turns one closed surface into a :class:`FrameStructure`: the integral geodesic
function (Eq. 1, :mod:`core.shape.geodesic`), the multiresolution Reeb graph (:mod:`core.shape.reeb`), the
occupancy grid and the pseudo-endoskeleton Reeb graph (:mod:`core.shape.perg`) and its topology
(:mod:`core.shape.topology`). ``analyse_sequence`` does it for every frame of a capture: frames are
independent, so they run in a process pool (spawn start method, as Blender needs; a
single-process fallback), results come back in frame order, only the structures are kept (never
the meshes), and each can be cached on disk under a key of the frame's content and the
parameters.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import socket
import tempfile
import time
from dataclasses import MISSING, asdict, dataclass, field, fields, replace

import networkx as nx
import numpy as np
import trimesh

from ..capture.surface import decimate
from ..errors import InputError
from ..workers import Executor, LocalExecutor, process_pool, stop_pool, whole_writes
from .geodesic import integral_geodesic
from .perg import Occupancy, build_perg, occupancy_from_mesh
from .reeb import MultiResolutionSummary, build_mrg
from .topology import Topology, topology_of

_log = logging.getLogger(__name__)

__all__ = ["ShapeParams", "FrameStructure", "analyse_mesh", "analyse_sequence", "cache_key",
           "SHAPE_VERSION"]

#: Bumped whenever the per-frame results change; part of the cache key.
SHAPE_VERSION = "shape-4"


@dataclass(frozen=True)
class ShapeParams:
    """Every parameter of the per-frame stages (part of the cache key).

    Attributes
    ----------
    vertex_budget : int
        Frames above this many vertices are decimated first.
    n_base : int or None
        Base vertices of the integral geodesic (Hilaga et al.); None: by mesh size
        (:func:`core.shape.geodesic.base_count`, 32 for frames of 9.4k vertices and more).
    resolution : int
        Finest Reeb-graph resolution R (2**R intervals of mu).
    base_level : int
        Resolution the pERG cut starts from.
    prune_area, prune_mu : float
        Tip branches under this area share, or spanning less than this range of mu, are pruned.
    prune_minima : bool
        Branches descending to a minimum of mu (torso patches) are pruned too.
    voxels : int
        Occupancy grid cells along the body's largest extent.
    refine_limbs : bool
        Take limbs to the finest resolution in the pERG.
    max_graph : int or None
        Size guard of the Reeb graph (regions at the finest resolution;
        :class:`core.capture.limits.Limits`). Not part of the cache key: it changes no result.
    """

    vertex_budget: int = 20000
    n_base: int | None = None
    resolution: int = 5
    base_level: int = 3
    prune_area: float = 0.002
    prune_mu: float = 0.08
    prune_minima: bool = True
    voxels: int = 128
    refine_limbs: bool = True
    max_graph: int | None = 1000

    def key(self) -> str:
        """Stable text of the parameters and the code version."""
        items = ";".join(f"{k}={v!r}" for k, v in sorted(asdict(self).items())
                         if k != "max_graph")
        return f"{SHAPE_VERSION};{items}"


@dataclass
class FrameStructure:
    """The shape structure of one frame.

    Attributes
    ----------
    frame : int
    source : str
        File (or name) of the frame.
    perg : nx.Graph
        Pseudo-endoskeleton Reeb graph; node attributes ``pos``, ``area``, ``mu``, ``level``,
        ``radius``, ``parent`` (and ``via`` on waypoints routed inside); edge attribute ``loops``.
    topology : Topology
    occupancy : Occupancy
    area : float
        Surface area.
    bounds : (2, 3) array
        Bounding box of the surface.
    n_vertices : int
        Vertices of the analysed surface.
    timings : dict
        Seconds per stage (wall clock).
    cpu_timings : dict
        CPU seconds of the analysing process per stage (on a shared machine the wall seconds
        also count the time spent waiting for a core).
    pieces : int
        Separate pieces of the frame's surface before the largest was kept (named when no
        structure is found).
    mrg : MultiResolutionSummary or None
        Every level's Reeb graph with node attributes, only with ``analyse_mesh(...,
        keep_mrg=True)``: no later stage reads it, so the structures a sequence keeps go
        without it.
    """

    frame: int
    source: str
    perg: nx.Graph
    topology: Topology
    occupancy: Occupancy
    area: float
    bounds: np.ndarray
    n_vertices: int = 0
    timings: dict = field(default_factory=dict)
    cpu_timings: dict = field(default_factory=dict)
    pieces: int = 1
    mrg: MultiResolutionSummary | None = None

    def __setstate__(self, state):
        # a cache entry written before a field with a default was added gets that default
        for f in fields(self):
            if f.name not in state:
                if f.default_factory is not MISSING:
                    state[f.name] = f.default_factory()
                elif f.default is not MISSING:
                    state[f.name] = f.default
        self.__dict__.update(state)


class _Clock:
    """Wall and CPU seconds between laps, by stage."""

    def __init__(self):
        self.wall, self.cpu = {}, {}
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def lap(self, stage: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.wall[stage] = wall - self._wall
        self.cpu[stage] = cpu - self._cpu
        self._wall, self._cpu = wall, cpu


def analyse_mesh(mesh: trimesh.Trimesh, params: ShapeParams | None = None, frame: int = 0,
                 source: str = "mesh", keep_regions: bool = False, keep_mrg: bool = False):
    """Shape structure of one closed surface.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed surface (as ``capture.load`` returns), Z-up metres.
    params : ShapeParams
    frame : int
    source : str
        Named in messages.
    keep_regions : bool
        Also return the pERG node of every vertex of ``mesh``.
    keep_mrg : bool
        Keep the multiresolution Reeb graph's summary in ``FrameStructure.mrg``.

    Returns
    -------
    FrameStructure, or (FrameStructure, labels) with ``keep_regions``, where ``labels[v]`` is an
    index into ``list(structure.perg.nodes)`` (-1 for none).
    """
    params = params or ShapeParams()
    clock = _Clock()
    if len(mesh.vertices) < 4 or len(mesh.faces) < 4:
        raise InputError(f"{source}: the mesh is empty or degenerate")
    work = mesh
    if params.vertex_budget and len(mesh.vertices) > params.vertex_budget:
        work = decimate(mesh, params.vertex_budget)
    clock.lap("decimate")
    mu = integral_geodesic(work, n_base=params.n_base)
    clock.lap("geodesic")
    mrg = build_mrg(work, mu, resolution=params.resolution, prune_area=params.prune_area,
                    prune_mu=params.prune_mu, prune_minima=params.prune_minima,
                    max_regions=params.max_graph, source=source)
    clock.lap("reeb")
    pitch = float(np.max(work.extents)) / params.voxels
    occ = occupancy_from_mesh(work, pitch)
    clock.lap("occupancy")
    perg, labels, _ = build_perg(mrg, occ, base_level=params.base_level,
                                 refine_limbs=params.refine_limbs)
    genus = max(0, (2 - int(work.euler_number)) // 2)
    top = topology_of(perg, genus=genus)
    clock.lap("perg")
    occ.release()
    fs = FrameStructure(frame=int(frame), source=str(source), perg=perg,
                        topology=top, occupancy=occ, area=float(work.area),
                        bounds=np.asarray(work.bounds, dtype=float), n_vertices=len(work.vertices),
                        timings=clock.wall, cpu_timings=clock.cpu,
                        pieces=int(mesh.metadata.get("pieces", 1)),
                        mrg=mrg.summary() if keep_mrg else None)
    if not keep_regions:
        return fs
    # ``nodes`` is list(perg.nodes): labels already index the graph's node order.
    if work is not mesh:
        from scipy.spatial import cKDTree

        _, near = cKDTree(np.asarray(work.vertices)).query(np.asarray(mesh.vertices))
        labels = labels[near]
    return fs, labels


def cache_key(capture, i: int, params: ShapeParams) -> str:
    """Cache file stem of frame index ``i``: digest of its content fingerprint and the params."""
    h = hashlib.sha256()
    h.update(str(capture.fingerprint(i)).encode())
    h.update(params.key().encode())
    return h.hexdigest()[:40]


#: Temporary cache files older than this (seconds) are left by a killed writer (a frame's entry
#: is written in well under a second) and are removed when a run opens the cache.
STALE_TEMP = 3600.0


def _cache_path(cache, key, suffix=".pkl"):
    return os.path.join(cache, key + suffix)


def _cache_read(cache, key):
    if cache is None or key is None:
        return None
    try:
        with open(_cache_path(cache, key), "rb") as fh:
            fs = pickle.load(fh)
    except Exception:  # unreadable, truncated or from other code: computed again
        return None
    return fs if isinstance(fs, FrameStructure) else None


def _cache_write(cache, key, fs):
    """Write an entry through a temporary file, synced, then renamed: a reader sees a whole
    entry or none, whatever interrupts the writer."""
    if cache is None or key is None:
        return
    os.makedirs(cache, exist_ok=True)
    with whole_writes():           # a worker stopped meanwhile stops after the rename
        fd, tmp = tempfile.mkstemp(dir=cache, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump(fs, fh, protocol=pickle.HIGHEST_PROTOCOL)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, _cache_path(cache, key))
        except BaseException as exc:
            if os.path.exists(tmp):
                os.unlink(tmp)
            if not isinstance(exc, OSError):
                raise


def _clean_stale(cache, now=None):
    """Remove temporary files of killed writers (older than STALE_TEMP) from the cache."""
    now = time.time() if now is None else now
    try:
        entries = list(os.scandir(cache))
    except OSError:
        return
    for entry in entries:
        if entry.name.endswith(".tmp"):
            try:
                if now - entry.stat().st_mtime > STALE_TEMP:
                    os.unlink(entry.path)
            except OSError:
                pass


#: A lock older than this is taken over: no frame of a capture takes an hour to analyse
#: (the 20k-vertex budget analyses in seconds, ``bench/bench_shape.py``), so its owner died
#: on a machine whose processes this one cannot see.
LOCK_STALE_SECONDS = 3600.0
#: How often a worker waiting for another one's frame looks for the result.
LOCK_POLL_SECONDS = 0.2


def _lock_owner_gone(path) -> bool:
    """True when the lock at ``path`` is stale: its process on this host is gone, or it is
    older than :data:`LOCK_STALE_SECONDS`; False while it may still be in use (or vanished)."""
    try:
        with open(path, encoding="utf-8") as fh:
            host, pid = fh.read().split()[:2]
        age = time.time() - os.stat(path).st_mtime
    except (OSError, ValueError):
        return False  # released meanwhile, or being written
    if age > LOCK_STALE_SECONDS:
        return True
    if host == socket.gethostname():
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return True
        except (PermissionError, ValueError, OSError):
            return False
    return False


def _claim(cache, key):
    """Wait until this process may analyse ``key``: returns the lock path it now holds, or the
    cached structure another process wrote meanwhile."""
    lock = _cache_path(cache, key, ".lock")
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            fs = _cache_read(cache, key)
            if fs is not None:
                return fs
            if _lock_owner_gone(lock):
                _log.warning("%s: stale lock, taking it over", lock)
                try:
                    os.unlink(lock)
                except FileNotFoundError:
                    pass
                continue
            time.sleep(LOCK_POLL_SECONDS)
            continue
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(f"{socket.gethostname()} {os.getpid()}\n")
        # Written between our read and our lock: nothing left to do.
        fs = _cache_read(cache, key)
        if fs is not None:
            os.unlink(lock)
            return fs
        return lock


_WORKER = {}


def _init_worker(capture, params):
    # One core per worker: keep numerical libraries from oversubscribing the machine.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    _WORKER["capture"] = capture
    _WORKER["params"] = params


def _analyse_index(i, capture=None, params=None, cache=None, key=None):
    """Frame ``i`` analysed, or read from the cache. With a cache, one process at a time
    analyses a key (a lock file beside it) and writes it; the others wait and read it."""
    capture = capture if capture is not None else _WORKER["capture"]
    params = params if params is not None else _WORKER["params"]
    lock = None
    if cache is not None and key is not None:
        claimed = _claim(cache, key)
        if not isinstance(claimed, str):
            return claimed
        lock = claimed
    try:
        clock = _Clock()
        mesh = capture.load(i)
        clock.lap("load")
        fs = analyse_mesh(mesh, params, frame=capture.frames[i], source=capture.name(i))
        fs.timings = {**clock.wall, **fs.timings}
        fs.cpu_timings = {**clock.cpu, **fs.cpu_timings}
        _cache_write(cache, key, fs)
        return fs
    finally:
        if lock is not None:
            try:
                os.unlink(lock)
            except FileNotFoundError:
                pass


def _resolve_jobs(jobs, n):
    if jobs is None or jobs <= 0:
        jobs = os.cpu_count() or 1
    return max(1, min(int(jobs), n))


def analyse_sequence(capture, params: ShapeParams | None = None, jobs: int | None = None,
                     cache: str | None = None, executor: Executor | None = None):
    """Shape structures of every frame of a capture, in frame order.

    Parameters
    ----------
    capture : capture object (``frames``, ``name``, ``fingerprint``, ``load``)
    params : ShapeParams
    jobs : int, optional
        Worker processes (default: all cores; 1 runs in this process). Unused with
        ``executor``.
    cache : str, optional
        Directory of cached per-frame structures; with ``executor`` a path its workers see
        too (they write it).
    executor : core.workers.Executor, optional
        Where frames run (e.g. ``core.cluster.DaskExecutor``); the caller keeps it open.
        Default: a local spawn pool of ``jobs`` processes.

    Yields
    ------
    ("frame", done, total, FrameStructure)
    """
    params = params or ShapeParams()
    n = len(capture.frames)
    if n == 0:
        return
    keys = [None] * n
    if cache is not None:
        try:
            os.makedirs(cache, exist_ok=True)
        except OSError as e:
            raise InputError(f"--cache: cannot create {cache} ({e.strerror or e})") from None
        _clean_stale(cache)
        keys = [cache_key(capture, i, params) for i in range(n)]
    cached = [_cache_read(cache, k) for k in keys]
    todo = [i for i in range(n) if cached[i] is None]
    done = 0

    own = executor is None
    if own and len(todo) > 1:
        jobs = _resolve_jobs(jobs, len(todo))
        if jobs > 1:
            try:
                executor = LocalExecutor(process_pool(jobs, _init_worker, (capture, params)))
            except (OSError, ValueError, ImportError, NotImplementedError) as exc:
                _log.warning("no worker processes (%s): the per-frame stage runs in one "
                             "process", exc)

    def submit(j):
        if executor.ships_state:
            return executor.submit(_analyse_index, j, capture, params, cache, keys[j],
                                   key=None if keys[j] is None else f"reebrig-frame-{keys[j]}")
        return executor.submit(_analyse_index, j, None, None, cache, keys[j])

    futures = {}
    pending = list(todo)
    try:
        for i in range(n):
            fs = cached[i]
            if fs is None and executor is not None:
                window = 2 * max(1, executor.slots)
                while pending and len(futures) < window:
                    j = pending[0]
                    try:
                        futures[j] = submit(j)
                    except executor.lost:
                        if not own:
                            raise
                        executor.close()
                        executor, own = None, False
                        break
                    pending.pop(0)
            if fs is None and i in futures:
                try:
                    fs = futures.pop(i).result()
                except executor.lost:
                    if not own:
                        raise
                    # The pool could not run (e.g. no usable interpreter): finish here.
                    _log.warning("the worker processes failed: the per-frame stage goes on "
                                 "in one process")
                    executor.close()
                    executor, own = None, False
                    futures.clear()
                    fs = None
            if fs is None:
                if i in pending:
                    pending.remove(i)
                fs = _analyse_index(i, capture, params, cache, keys[i])
            # The key is the content: the same surface may stand at another frame number (a
            # motion that returns to its first pose) or in another capture. A copy, since a
            # cluster hands back one object for one key.
            fs = replace(fs, frame=int(capture.frames[i]), source=capture.name(i))
            done += 1
            yield ("frame", done, n, fs)
    finally:
        if executor is not None:
            executor.cancel(list(futures.values()))
            if own:
                executor.close()

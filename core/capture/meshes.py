"""Mesh-sequence captures, read lazily frame by frame (paper steps 1-2: the input surfaces).

A capture is a directory of trimesh-loadable files (``.obj .ply .stl .off .glb``), one per frame;
the frame number is the last run of digits in the file name (DESIGN.md, "Mesh sequence"). Every
capture object has the protocol the per-frame stages use, shared with
``core.capture.multiview.MultiViewCapture``:

* ``frames`` - frame numbers in order; ``name(i)`` - the file shown in messages;
* ``fingerprint(i)`` - a digest of the file's content and the reading options (cache key);
* ``load(i)`` - the frame as one closed ``trimesh.Trimesh``, Z-up metres (plain OBJ files through
  :func:`core.capture.obj.read_obj`, everything else through trimesh), cleaned by
  :func:`core.capture.surface.clean_mesh` (repaired or rejected, decimated to the vertex budget).

Up axis (DESIGN.md, "Space, units, time"): by default each format's convention as Blender's own
importers read it at their defaults (:data:`FORMAT_UP`: OBJ and glTF Y-up, PLY and STL Z-up);
``up="auto"`` detects it from the capture (:func:`detect_up`); ``up_note`` of a capture says
which axis was chosen and why (the pipeline logs it).

Objects hold only paths, options or arrays, so they pickle cheaply into a spawn process pool.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from .limits import Limits, check_total_vertices, check_vertices, header_vertex_count
from .obj import read_obj
from .surface import clean_mesh

__all__ = ["MESH_SUFFIXES", "FORMAT_UP", "frame_number", "parse_frames", "select_frames",
           "MeshDirectoryCapture", "MeshArraysCapture", "open_capture", "convert_up",
           "format_up", "detect_up"]

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
#: Up axis of each format as Blender's importers read it at their defaults (OBJ: forward -Z,
#: up Y; glTF: Y-up by the format's specification; PLY and STL: forward Y, up Z). OFF has no
#: Blender importer and no convention: Z, Blender's own. Alembic is read by Blender's importer,
#: which converts its Y-up to Z-up itself, so ReebRig sees it Z-up.
FORMAT_UP = {".obj": "Y", ".gltf": "Y", ".glb": "Y", ".ply": "Z", ".stl": "Z", ".off": "Z",
             ".abc": "Z"}
#: Accepted ``up`` values: an axis, ``"file"`` (the format's convention) or ``"auto"``.
UP_CHOICES = ("Y", "Z", "FILE", "AUTO")
_DIGITS = re.compile(r"(\d+)")


def frame_number(name: str) -> int | None:
    """The last run of digits in a file name (without its suffix), or None."""
    runs = _DIGITS.findall(Path(name).stem)
    return int(runs[-1]) if runs else None


def parse_frames(frames):
    """Frame selection: None (all), ``"A:B"`` or a 2-tuple (inclusive range), or an iterable."""
    if frames is None:
        return None
    if isinstance(frames, str):
        m = re.fullmatch(r"\s*(-?\d*)\s*:\s*(-?\d*)\s*", frames)
        if not m:
            raise InputError(f"--frames: expected FIRST:LAST, got {frames!r}")
        lo = int(m.group(1)) if m.group(1) else None
        hi = int(m.group(2)) if m.group(2) else None
        return (lo, hi)
    if isinstance(frames, tuple) and len(frames) == 2:
        return (None if frames[0] is None else int(frames[0]),
                None if frames[1] is None else int(frames[1]))
    return set(int(f) for f in frames)


def select_frames(frames, selection):
    """The frame numbers of ``frames`` that a :func:`parse_frames` selection keeps, in order."""
    if selection is None:
        return list(frames)
    if isinstance(selection, tuple):
        lo, hi = selection
        return [f for f in frames if (lo is None or f >= lo) and (hi is None or f <= hi)]
    return [f for f in frames if f in selection]


def convert_up(vertices: np.ndarray, up: str = "Z", scale: float = 1.0) -> np.ndarray:
    """Vertices in ReebRig's Z-up metres: Y-up (x, y, z) becomes (x, -z, y); then scaled."""
    v = np.asarray(vertices, dtype=float)
    up = str(up).upper()
    if up == "Y":
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
    elif up != "Z":
        raise InputError(f"--up: expected Z or Y, got {up!r}")
    return v * float(scale)


def _up_key(up) -> str:
    key = "FILE" if up is None else str(up).upper()
    if key not in UP_CHOICES:
        raise InputError(f"--up: expected Y, Z or auto, got {up!r}")
    return key


def format_up(files) -> tuple:
    """``(axis, note)``: the up axis of the files' format (:data:`FORMAT_UP`)."""
    suffixes = sorted({Path(f).suffix.lower() for f in files})
    axes = {FORMAT_UP.get(sfx, "Z") for sfx in suffixes}
    if len(axes) > 1:
        raise InputError(f"{Path(files[0]).parent}: files of formats with different up axes "
                         f"({', '.join(suffixes)}); give --up Y or --up Z")
    axis = axes.pop()
    kinds = "/".join(sfx.lstrip(".").upper() for sfx in suffixes)
    return axis, f"up axis {axis}: {kinds} files are {axis}-up (as Blender's importer reads them)"


#: Frames :func:`detect_up` looks at (evenly spread over the capture).
DETECT_FRAMES = 12
#: Slab above a frame's lowest point that counts as its contact with the floor, and the distance
#: within which a frame's lowest point is "on the floor", as fractions of the capture's size:
#: 2% and 1% of H are a sole's thickness and the scatter of the floor level over the frames of
#: the five real captures (samba, crane, pdance, horse and elephant gallops).
CONTACT_SLAB = 0.02
FLOOR_TOLERANCE = 0.01
#: Weights of the evidence and the smallest lead of the winner over the other axis. On the five
#: real captures the right axis leads by 0.10 (horse) to 0.6 (pdance); lying or ambiguous
#: bodies lead by less and are refused rather than guessed.
FLOOR_WEIGHT, LONG_WEIGHT, DETECT_MARGIN = 0.5, 0.25, 0.05


def up_evidence(frames_vertices) -> dict:
    """Gravity evidence for each signed axis of raw (file-axes) vertex arrays.

    Returns ``{"+X": (spread, floor, long), ...}``: ``spread`` the median over frames of the
    horizontal size of the contact slab (feet or hooves apart, a lying back: large; a head top,
    a rear end: small), ``floor`` the fraction of frames whose lowest point lies on the lowest
    level of all frames (the floor the feet return to), ``long`` the first (rest) frame's size
    along the axis over its largest size (a standing body's long axis is its up axis).
    """
    vs = [np.asarray(v, dtype=float) for v in frames_vertices]
    size = max(float(np.ptp(v, axis=0).max()) for v in vs) or 1.0
    rest = np.ptp(vs[0], axis=0)
    out = {}
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for sign in (1.0, -1.0):
            lows, spreads = [], []
            for v in vs:
                h = sign * v[:, axis]
                low = h.min()
                lows.append(low)
                slab = v[h <= low + CONTACT_SLAB * size][:, others]
                spreads.append(float(np.ptp(slab, axis=0).max()) / size if len(slab) > 1 else 0.0)
            lows = np.array(lows)
            floor = float(np.mean(lows - lows.min() <= FLOOR_TOLERANCE * size))
            key = ("+" if sign > 0 else "-") + "XYZ"[axis]
            out[key] = (float(np.median(spreads)), floor, float(rest[axis] / rest.max()))
    return out


def detect_up(frames_vertices, source: str = "capture") -> tuple:
    """``(axis, note)``: the up axis (Y or Z) of a capture, from gravity (see :func:`up_evidence`).

    Y and Z (up, positive) are the conventions ReebRig converts; each is scored
    ``spread + FLOOR_WEIGHT * floor + LONG_WEIGHT * long`` and the higher wins when it leads by
    ``DETECT_MARGIN``. A body lying along X on a Y or Z floor is found by its floor (the whole
    side touches it) and the note says it lies along X; where neither axis leads (a static
    capture without floor contact), or where the body's long axis is X and X is as floor-like
    as the winner (a body standing along X), auto does not guess.

    Raises
    ------
    InputError
        ``"--up auto: <source>: cannot tell ...; give --up Y or --up Z"``.
    """
    evidence = up_evidence(frames_vertices)

    def score(key):
        spread, floor, long = evidence[key]
        return spread + FLOOR_WEIGHT * floor + LONG_WEIGHT * long

    scores = {key: score(key) for key in evidence}
    y, z = scores["+Y"], scores["+Z"]
    axis, lead = ("Y", y - z) if y >= z else ("Z", z - y)
    if lead < DETECT_MARGIN:
        raise InputError(f"--up auto: {source}: cannot tell the up axis (score Y {y:.2f}, Z "
                         f"{z:.2f}; the floor evidence does not decide); give --up Y or --up Z")
    long_axis = "XYZ"[int(np.argmax([evidence[f"+{a}"][2] for a in "XYZ"]))]
    x = max(scores["+X"], scores["-X"])
    if long_axis == "X" and x > scores["+" + axis] - DETECT_MARGIN:
        # Standing along X (a convention neither Y nor Z converts) looks like this; lying along
        # X on a Y or Z floor does not (the whole side touches the floor: a large spread).
        raise InputError(f"--up auto: {source}: cannot tell the up axis (the body's long axis "
                         f"is X and X is as floor-like as {axis}: score X {x:.2f}, Y {y:.2f}, "
                         f"Z {z:.2f}); give --up Y or --up Z")
    spread, floor, _ = evidence["+" + axis]
    note = (f"up axis {axis} (auto: contact spread {spread:.2f}, on the floor in "
            f"{100 * floor:.0f}% of the frames; score Y {y:.2f}, Z {z:.2f})")
    if long_axis != axis:
        note += f"; the body's long axis is {long_axis}: it lies along {long_axis} or is a " \
                "quadruped"
    return axis, note


def _load_mesh(file, need: str = "faces") -> trimesh.Trimesh:
    """A file read by trimesh as one mesh, unprocessed; a one-line InputError naming the file
    when it cannot be read or holds no ``need`` (``faces`` or ``vertices``)."""
    try:
        mesh = trimesh.load(file, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{file}: cannot read the mesh ({msg})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(getattr(mesh, need)) == 0:
        raise InputError(f"{file}: the file holds no triangles")
    return mesh


def _raw_vertices(file: str) -> np.ndarray:
    return np.asarray(_load_mesh(file, need="vertices").vertices)


def resolve_up(files, up) -> tuple:
    """``(axis, note)`` for the ``up`` option over mesh files: given, the format's, or detected."""
    key = _up_key(up)
    if key in ("Y", "Z"):
        return key, f"up axis {key} (given)"
    if key == "FILE":
        return format_up(files)
    pick = np.unique(np.linspace(0, len(files) - 1, min(DETECT_FRAMES, len(files)))
                     .round().astype(int))
    source = str(Path(files[0]).parent) if len(files) > 1 else str(files[0])
    return detect_up([_raw_vertices(files[i]) for i in pick], source)


class _CaptureBase:
    """Shared loading options: axis conversion, scale, repair and vertex budget."""

    def __init__(self, up="Z", scale=1.0, repair=True, vertex_budget=20000, limits=None):
        self.limits = limits if limits is not None else Limits()
        up = str(up).upper()
        if up not in ("Z", "Y"):
            raise InputError(f"--up: expected Z or Y, got {up!r}")
        scale = float(scale)
        if not np.isfinite(scale) or scale <= 0:
            raise InputError(f"--scale: expected a positive number, got {scale!r}")
        self.up, self.scale = up, scale
        self.up_note = f"up axis {up} (given)"
        self.repair = bool(repair)
        self.vertex_budget = vertex_budget

    def __len__(self):
        return len(self.frames)

    def _options(self) -> str:
        return f"up={self.up};scale={self.scale!r};repair={self.repair};budget={self.vertex_budget}"

    def _finish(self, vertices, faces, name):
        check_vertices(len(vertices), len(faces), self.limits, name)
        v = convert_up(vertices, self.up, self.scale)
        mesh = trimesh.Trimesh(vertices=v, faces=np.asarray(faces, dtype=np.int64), process=False)
        return clean_mesh(mesh, repair=self.repair, vertex_budget=self.vertex_budget, source=name)


class MeshDirectoryCapture(_CaptureBase):
    """A directory of mesh files, one per frame.

    Parameters
    ----------
    path : str or Path
        Directory of mesh files (or a single mesh file: a one-frame capture).
    up : {"file", "Y", "Z", "auto"}
        Up axis of the files: the format's convention (:data:`FORMAT_UP`), given, or detected
        (:func:`detect_up`); ``up`` and ``up_note`` say which was chosen.
    scale : float
        Multiplier to metres.
    frames : see :func:`parse_frames`
    repair : bool
        Repair broken frames (default) instead of rejecting them.
    vertex_budget : int or None
        Decimate frames above this many vertices.
    limits : core.capture.limits.Limits, optional
        Size guards (default: :class:`~core.capture.limits.Limits`).
    """

    def __init__(self, path, up="file", scale=1.0, frames=None, repair=True,
                 vertex_budget=20000, limits=None):
        _up_key(up)
        super().__init__("Z", scale, repair, vertex_budget, limits)
        path = Path(path)
        if not path.exists():
            raise InputError(f"{path}: no such file or directory")
        if path.is_file():
            files = [path]
        else:
            files = sorted(p for p in path.iterdir()
                           if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        if not files:
            raise InputError(f"{path}: no mesh files ({', '.join(MESH_SUFFIXES)})")
        by_frame = {}
        for n, f in enumerate(files):
            k = frame_number(f.name)
            if k is None:
                if len(files) > 1:
                    raise InputError(f"{f}: no frame number in the file name")
                k = 0
            if k in by_frame:
                raise InputError(f"{f}: frame {k} also given by {by_frame[k].name}")
            by_frame[k] = f
        order = sorted(by_frame)
        chosen = select_frames(order, parse_frames(frames))
        if not chosen:
            raise InputError(f"--frames: no frames of {path} in {frames!r}")
        self.path = str(path)
        self.frames = chosen
        self.files = [str(by_frame[k]) for k in chosen]
        self.up, self.up_note = resolve_up(self.files, up)

    def check_size(self) -> None:
        """The frames x vertices guard, from the headers of the first, middle and last files."""
        n = len(self.files)
        sample = sorted({0, n // 2, n - 1})
        check_total_vertices([(self.files[i], header_vertex_count(self.files[i]))
                              for i in sample], n, self.limits, self.path)

    def name(self, i: int) -> str:
        """The file of frame index ``i``."""
        return self.files[i]

    def fingerprint(self, i: int) -> str:
        """SHA-1 of the file's bytes and the reading options."""
        h = hashlib.sha1()
        try:
            with open(self.files[i], "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError as e:
            raise InputError(f"{self.files[i]}: cannot read ({e.strerror or e})") from None
        h.update(self._options().encode())
        return h.hexdigest()

    def load(self, i: int) -> trimesh.Trimesh:
        """Frame index ``i`` as a cleaned closed mesh in Z-up metres."""
        f = self.files[i]
        if not os.path.exists(f):
            raise InputError(f"{f}: file not found")
        if os.path.getsize(f) == 0:
            raise InputError(f"{f}: the file is empty")
        counted = header_vertex_count(f)
        if counted is not None:
            check_vertices(counted, 0, self.limits, f)
        plain = None
        if f.lower().endswith(".obj"):
            try:
                plain = read_obj(f)
            except OSError as e:
                raise InputError(f"{f}: cannot read ({e.strerror or e})") from None
        if plain is not None:
            return self._finish(plain[0], plain[1], f)
        mesh = _load_mesh(f)
        return self._finish(mesh.vertices, mesh.faces, f)


class MeshArraysCapture(_CaptureBase):
    """An in-memory mesh sequence (the Blender side's evaluated meshes).

    Parameters
    ----------
    frames : sequence of int
    vertices_list, faces_list : sequences of (V, 3) float and (F, 3) int arrays
    names : sequence of str, optional
        Shown in messages (default ``frame <n>``).
    up, scale, repair, vertex_budget, limits : as for :class:`MeshDirectoryCapture`.
    """

    def __init__(self, frames, vertices_list, faces_list, names=None, up="Z", scale=1.0,
                 repair=True, vertex_budget=20000, limits=None):
        super().__init__(up, scale, repair, vertex_budget, limits)
        frames = [int(f) for f in frames]
        if not (len(frames) == len(vertices_list) == len(faces_list)):
            raise InputError("mesh arrays: frames, vertices and faces differ in length")
        if len(set(frames)) != len(frames):
            raise InputError("mesh arrays: duplicate frame numbers")
        order = np.argsort(frames, kind="stable")
        self.frames = [frames[i] for i in order]
        self.vertices = [np.ascontiguousarray(vertices_list[i], dtype=np.float64) for i in order]
        self.faces = [np.ascontiguousarray(faces_list[i], dtype=np.int64) for i in order]
        names = list(names) if names is not None else [f"frame {f}" for f in frames]
        self.names = [names[i] for i in order]

    def check_size(self) -> None:
        """The frames x vertices guard over the arrays."""
        check_total_vertices([(nm, len(v)) for nm, v in zip(self.names, self.vertices)],
                             len(self.frames), self.limits, "mesh arrays")

    def name(self, i: int) -> str:
        return self.names[i]

    def fingerprint(self, i: int) -> str:
        h = hashlib.sha1()
        h.update(self.vertices[i].tobytes())
        h.update(self.faces[i].tobytes())
        h.update(self._options().encode())
        return h.hexdigest()

    def load(self, i: int) -> trimesh.Trimesh:
        v, f = self.vertices[i], self.faces[i]
        if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or f.shape[1:] != (3,):
            raise InputError(f"{self.names[i]}: expected (V, 3) vertices and (F, 3) triangles")
        if len(f) == 0:
            raise InputError(f"{self.names[i]}: the mesh is empty (no faces)")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"{self.names[i]}: face indices out of range")
        return self._finish(v, f, self.names[i])


def open_capture(path, up="file", scale=1.0, frames=None, repair=True, vertex_budget=20000,
                 limits=None):
    """Open a mesh-sequence capture (a directory of mesh files, or one mesh file).

    Parameters
    ----------
    path : str or Path
    up : {"file", "Y", "Z", "auto"}
        See :class:`MeshDirectoryCapture`.
    scale : float
    frames : None, "FIRST:LAST", (first, last) or an iterable of frame numbers
    repair : bool
    vertex_budget : int or None
    limits : core.capture.limits.Limits, optional

    Returns
    -------
    MeshDirectoryCapture
    """
    return MeshDirectoryCapture(path, up=up, scale=scale, frames=frames, repair=repair,
                                vertex_budget=vertex_budget, limits=limits)

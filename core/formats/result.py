"""The kinematic result and its JSON contract (DESIGN.md, "Result JSON").

A :class:`KinematicResult` is one skeleton with one fixed length per bone and its joint positions
on every input frame. Joint ``j`` is named after the bone that starts at it; that bone ends at the
first child of ``j`` in joint order; ``<bone>_end`` joints are the tips of leaf bones.

``write_result`` writes atomically (a temporary file renamed into place), so a failed run never
leaves a half-written file. ``read_result`` validates and names what is wrong in a malformed file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError

FORMAT = "reebrig-kinematics"
#: Extras that belong to one run, not to the result: wall-clock seconds differ from run to run,
#: and the same capture must give a byte-identical file (the quality report shows them).
RUN_ONLY = frozenset({"timings"})
VERSION = 1


@dataclass
class KinematicResult:
    """Joint trajectories of one fixed-length skeleton.

    Attributes
    ----------
    frames : list of int
        Input frame numbers, one entry per input frame.
    joint_names : list of str
        Unique joint names (``hips``, ``spine``, ..., ``hand.L_end``).
    parents : list of int
        Index of each joint's parent, -1 for the root; parents come before children.
    positions : (F, J, 3) float array
        ``positions[f, j]`` is joint ``j`` at ``frames[f]``, in world coordinates (Z up, metres).
    intervals : list of dict
        ``{"start": int, "end": int, "coherent": bool}`` runs of frames (paper sec. 2.2).
    parameters : dict
        The parameters the result was computed with.
    extras : dict
        Optional fields: ``rest_frame`` (int), ``coherent`` (list of bool per frame),
        ``twist`` ((F, J, 3) unit vectors perpendicular to each bone: its roll), ``residuals``.
    """

    frames: list
    joint_names: list
    parents: list
    positions: np.ndarray
    intervals: list = field(default_factory=list)
    parameters: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)
    reebrig_version: str = __version__

    def __post_init__(self):
        self.frames = [int(f) for f in self.frames]
        self.joint_names = [str(n) for n in self.joint_names]
        self.parents = [int(p) for p in self.parents]
        self.positions = np.asarray(self.positions, dtype=float)
        problem = _structure_problem(self.frames, self.joint_names, self.parents, self.positions)
        if problem:
            raise ValueError(problem)

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def joint_index(self, name: str) -> int:
        return self.joint_names.index(name)

    def children(self, j: int) -> list:
        return [c for c, p in enumerate(self.parents) if p == j]

    def bones(self) -> list:
        """(head joint, tail joint) of every bone: each joint with a child, to its first child."""
        return [(j, kids[0]) for j in range(self.n_joints) if (kids := self.children(j))]

    def bone_lengths(self) -> np.ndarray:
        """Length of each joint's link to its parent over frames, (F, J); 0 for the root."""
        lengths = np.zeros(self.positions.shape[:2])
        for j, p in enumerate(self.parents):
            if p >= 0:
                lengths[:, j] = np.linalg.norm(self.positions[:, j] - self.positions[:, p], axis=1)
        return lengths

    def frame_index(self, frame: int) -> int:
        return self.frames.index(int(frame))

    def rest_positions(self) -> np.ndarray:
        rest = self.extras.get("rest_frame", self.frames[0])
        return self.positions[self.frame_index(rest)]

    def to_dict(self) -> dict:
        data = {
            "format": FORMAT,
            "version": VERSION,
            "frames": self.frames,
            "joints": [{"name": n, "parent": (self.joint_names[p] if p >= 0 else None)}
                       for n, p in zip(self.joint_names, self.parents)],
            "positions": np.round(self.positions, 6).tolist(),
            "intervals": [dict(i) for i in self.intervals],
            "parameters": jsonable(self.parameters),
            "reebrig_version": self.reebrig_version,
        }
        for key, value in self.extras.items():
            if key not in RUN_ONLY:
                data[key] = jsonable(value)
        return data


def _structure_problem(frames, names, parents, positions) -> str | None:
    if len(names) == 0:
        return "no joints"
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        return f"joint name {dup!r} appears twice"
    if len(parents) != len(names):
        return f"{len(parents)} parents for {len(names)} joints"
    roots = [j for j, p in enumerate(parents) if p < 0]
    if len(roots) != 1:
        return f"the skeleton needs exactly one root joint, found {len(roots)}"
    for j, p in enumerate(parents):
        if p >= j:
            return f"joint {names[j]!r} comes before its parent (parents must come first)"
    if len(set(frames)) != len(frames):
        return "a frame number appears twice"
    if positions.shape != (len(frames), len(names), 3):
        return (f"positions have shape {positions.shape}, expected "
                f"({len(frames)}, {len(names)}, 3) for frames x joints x xyz")
    if not np.all(np.isfinite(positions)):
        return "positions contain NaN or infinite values"
    return None


def jsonable(value):
    """``value`` with numpy arrays and scalars turned into plain JSON types (floats rounded to
    micrometres; non-finite floats become null)."""
    if isinstance(value, np.ndarray):
        return np.round(value, 6).tolist() if value.dtype.kind == "f" else value.tolist()
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_text_atomic(text: str, path) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, then rename it,
    so a failed run never leaves a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(data: dict, path) -> None:
    """Write ``data`` as JSON to ``path`` atomically (see :func:`write_text_atomic`)."""
    write_text_atomic(json.dumps(data, separators=(",", ":")), path)


def write_result(result: KinematicResult, path) -> None:
    """Write the result JSON contract atomically."""
    write_json_atomic(result.to_dict(), path)


def load_json(path, what: str) -> dict:
    """Read a JSON object, with a one-line InputError naming the file on any problem."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {what} not found")
    try:
        with open(path) as handle:
            data = json.load(handle)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object at the top level")
    return data


def result_from_dict(data: dict, source: str = "result") -> KinematicResult:
    """Validate a result dictionary (the JSON contract) and build the result."""

    def fail(problem: str):
        raise InputError(f"{source}: {problem}")

    if data.get("format") != FORMAT:
        fail(f"'format' is {data.get('format')!r}, expected {FORMAT!r}")
    if data.get("version") != VERSION:
        fail(f"unsupported 'version' {data.get('version')!r} (this reader knows {VERSION})")
    for key in ("frames", "joints", "positions"):
        if key not in data:
            fail(f"missing '{key}'")
    frames, joints = data["frames"], data["joints"]
    if not isinstance(frames, list) or not all(isinstance(f, int) for f in frames):
        fail("'frames' must be a list of integers")
    if not isinstance(joints, list) or not all(
            isinstance(j, dict) and isinstance(j.get("name"), str) for j in joints):
        fail("'joints' must be a list of objects with a 'name'")
    names = [j["name"] for j in joints]
    index = {n: i for i, n in enumerate(names)}
    parents = []
    for j in joints:
        parent = j.get("parent")
        if parent is not None and parent not in index:
            fail(f"joint {j['name']!r} has unknown parent {parent!r}")
        parents.append(-1 if parent is None else index[parent])
    try:
        positions = np.asarray(data["positions"], dtype=float)
    except (TypeError, ValueError):
        fail("'positions' must be frames x joints x 3 numbers")
    intervals = data.get("intervals", [])
    for interval in intervals:
        if not (isinstance(interval, dict) and {"start", "end", "coherent"} <= set(interval)):
            fail("every interval needs 'start', 'end' and 'coherent'")
    known = {"format", "version", "frames", "joints", "positions", "intervals", "parameters",
             "reebrig_version"}
    extras = {k: v for k, v in data.items() if k not in known}
    if "twist" in extras:
        extras["twist"] = np.asarray(extras["twist"], dtype=float)
    try:
        return KinematicResult(frames=frames, joint_names=names, parents=parents,
                               positions=positions, intervals=intervals,
                               parameters=data.get("parameters", {}) or {}, extras=extras,
                               reebrig_version=str(data.get("reebrig_version", "")))
    except ValueError as exc:
        fail(str(exc))


def read_result(path) -> KinematicResult:
    """Read and validate a result JSON file; InputError names the file and the problem."""
    return result_from_dict(load_json(path, "result file"), source=str(path))

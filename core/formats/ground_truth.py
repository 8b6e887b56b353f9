"""The ground-truth contract: ``ground_truth.json`` beside a synthetic capture (DESIGN.md).

Written by the synthetic captures (:mod:`core.synthetic.captures`), read by the scoring
(:mod:`core.output.evaluate`, the paper's Eq. 7-9) and the benchmarks: per frame the true joint
positions, whether two body segments touch, and the surface tips of head, hands and feet.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

FORMAT = "reebrig-ground-truth"
VERSION = 1
#: The surface tips every frame records (``extremities``).
EXTREMITIES = ("head", "hand.L", "hand.R", "foot.L", "foot.R")

@dataclass
class GroundTruth:
    """A parsed ``ground_truth.json``.

    Attributes
    ----------
    height : float
    joint_names : list of str
    parents : list of (str or None)
    frames : list of int
    positions : (F, J, 3) float array
    contact : (F,) bool array
    extremities : dict name -> (F, 3) float array
    parameters : dict
    source : str
    contact_pairs : list of list of (str, str)
        Per frame, the body-segment pairs in contact (empty when the file has none).
    """

    height: float
    joint_names: list
    parents: list
    frames: list
    positions: np.ndarray
    contact: np.ndarray
    extremities: dict
    parameters: dict
    source: str
    contact_pairs: list = field(default_factory=list)

    def parent_indices(self) -> list:
        return [-1 if p is None else self.joint_names.index(p) for p in self.parents]


def read_ground_truth(path) -> GroundTruth:
    """Read and validate a ``ground_truth.json`` (DESIGN.md contract).

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    path = Path(path)

    def fail(problem):
        raise InputError(f"{path}: {problem}")

    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        fail("no such ground-truth file")
    except OSError as exc:
        fail(f"cannot read ({exc.strerror or exc})")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        fail(f"not valid JSON ({exc})")
    if not isinstance(doc, dict):
        fail("not a ground-truth file (the top level is not an object)")
    if doc.get("format") != FORMAT:
        fail(f"format is {doc.get('format')!r}, expected {FORMAT!r}")
    if doc.get("version") != VERSION:
        fail(f"unsupported version {doc.get('version')!r} (this reader knows {VERSION})")
    height = doc.get("height")
    if isinstance(height, bool) or not isinstance(height, (int, float)) or not height > 0:
        fail(f"height must be a positive number, found {height!r}")
    if doc.get("up", "Z") != "Z":
        fail(f"up must be 'Z', found {doc.get('up')!r}")
    joints = doc.get("joints")
    if not isinstance(joints, list) or not joints:
        fail("joints must be a non-empty list")
    names, parents = [], []
    for i, j in enumerate(joints):
        if not isinstance(j, dict) or not isinstance(j.get("name"), str) or not j["name"]:
            fail(f"joints[{i}] must be an object with a name")
        if j["name"] in names:
            fail(f"joints[{i}]: duplicate joint name {j['name']!r}")
        p = j.get("parent")
        if p is not None and p not in names:
            fail(f"joints[{i}] ({j['name']}): parent {p!r} is not an earlier joint")
        names.append(j["name"])
        parents.append(p)
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        fail("frames must be a non-empty list")
    numbers, positions, contact, pairs = [], [], [], []
    ext = {k: [] for k in EXTREMITIES}
    for i, fr in enumerate(frames):
        where = f"frames[{i}]"
        if not isinstance(fr, dict):
            fail(f"{where} is not an object")
        n = fr.get("frame")
        if isinstance(n, bool) or not isinstance(n, int):
            fail(f"{where}.frame must be an integer, found {n!r}")
        if numbers and n <= numbers[-1]:
            fail(f"{where}.frame {n} does not increase (previous {numbers[-1]})")
        numbers.append(n)
        p = _array(fr.get("positions"), (len(names), 3), f"{where}.positions", fail)
        positions.append(p)
        c = fr.get("contact")
        if not isinstance(c, bool):
            fail(f"{where}.contact must be true or false, found {c!r}")
        contact.append(c)
        cp = fr.get("contact_pairs", [])
        if not isinstance(cp, list) or not all(
                isinstance(q, list) and len(q) == 2 and all(isinstance(x, str) for x in q)
                for q in cp):
            fail(f"{where}.contact_pairs must be a list of [segment, segment] pairs")
        pairs.append([tuple(q) for q in cp])
        e = fr.get("extremities")
        if not isinstance(e, dict):
            fail(f"{where}.extremities must be an object")
        for k in EXTREMITIES:
            if k not in e:
                fail(f"{where}.extremities has no {k!r}")
            ext[k].append(_array(e[k], (3,), f"{where}.extremities.{k}", fail))
    params = doc.get("parameters", {})
    if not isinstance(params, dict):
        fail("parameters must be an object")
    return GroundTruth(height=float(height), joint_names=names, parents=parents, frames=numbers,
                       positions=np.array(positions), contact=np.array(contact, dtype=bool),
                       extremities={k: np.array(v) for k, v in ext.items()},
                       parameters=params, source=str(path), contact_pairs=pairs)


def _array(value, shape, where, fail):
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        fail(f"{where} must hold numbers")
    if a.shape != shape:
        fail(f"{where} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        fail(f"{where} holds non-finite values")
    return a



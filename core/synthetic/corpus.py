"""The development corpus of issue 12: bodies x motions, split into a tuning and a held-out half.

Each case is one body shape (:data:`core.synthetic.body.PRESETS` or a seeded random draw)
posed by one motion (a CMU clip in ``tests/data/`` or a procedural motion of
:mod:`core.synthetic.captures`), 60 frames at 30 fps, written from meshes and from 15 views
whose ring is sized to the whole motion (:func:`core.synthetic.captures.motion_ring`).

The split is written here, not drawn: the held-out half holds four bodies and four motions
the tuning half never shows, so every held-out case is a body x motion pair the tuning half
lacks, and it has three kinds of case (four each): an unseen body on a tuning motion, a
tuning body on an unseen motion, and an unseen body on an unseen motion. The tuning half in
turn keeps one body (long_limbed) and two motions (cmu_131_03, self_contact) to itself. The
held-out figures then say how far constants tuned on the other half carry over, and to what
(body or motion).

It lives in ``core.synthetic`` rather than ``bench/`` because the tests check its split and
its camera rings and the benchmark runs it; both import it from the package, and it is
data plus a few helpers over :mod:`core.synthetic.captures` (no pipeline code).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from . import captures
from .body import Body, body_shape

#: Folder of the BVH clips (copies of ``shared/data/bvh``; see its SOURCES.md).
DATA = Path(__file__).resolve().parents[2] / "tests" / "data"
#: Frames per case (30 fps: every 4th frame of the 120 fps clips).
FRAMES = 60
#: Body height H of every case (metres).
HEIGHT = 1.75
#: Views of the multi-view input (the paper's experiment).
CAMERAS = 15
#: Smallest image size, and the least image height of the body H in pixels at the ring's
#: centre: 160 px per H is 1.25 pixels per mesh voxel (H / 128), so a silhouette resolves
#: what the mesh input does; a long run's ring needs larger images than a standing body's.
MIN_IMAGE = 320
PIXELS_PER_H = 160.0

#: Motions: BVH clips (0-based first BVH frame ``start``, chosen where the clip moves; frame 0
#: of the cgspeed files is their T-pose) and the procedural motions.
MOTIONS = {
    # subject 131 (3ds Max conversion; motion speed and hip range picked from a scan of
    # 60-frame windows): crouch and walk, walk, hop
    "cmu_131_01": dict(file="cmu_131_01.bvh", start=281, about="crouch, then walk on"),
    "cmu_131_02": dict(file="cmu_131_02.bvh", start=481, about="walk"),
    "cmu_131_03": dict(file="cmu_131_03.bvh", start=641, about="hops"),
    # cgspeed conversion (SOURCES.md): other subjects
    "cmu_02_01": dict(file="cmu_02_01.bvh", start=81, about="walk (subject 2)"),
    "cmu_06_08": dict(file="cmu_06_08.bvh", start=81, about="sideways basketball dribble"),
    # 170 frames at 120 fps: the whole clip after the T-pose is 43 frames at 30 fps
    "cmu_16_56": dict(file="cmu_16_56.bvh", start=1, about="run/jog (43 frames: the whole clip)"),
    "cmu_18_14": dict(file="cmu_18_14.bvh", start=41,
                      about="end of a run, sitting down, seated (hand on the thigh)"),
    "walk": dict(procedural="walk", about="procedural walk"),
    "arm_swing": dict(procedural="arm_swing", about="procedural large arm swings"),
    "self_contact": dict(procedural="self_contact",
                         about="procedural hands on the hips, then on the head"),
}

#: Bodies only the held-out half shows, and motions only it shows.
HELDOUT_BODIES = ("athletic", "short_limbed", "skirt", "random7")
HELDOUT_MOTIONS = ("cmu_131_02", "cmu_06_08", "cmu_18_14", "arm_swing")

_TUNING = [
    ("cmu_131_01", "slim"), ("cmu_131_01", "heavy"),
    ("cmu_131_03", "average"), ("cmu_131_03", "long_limbed"),
    ("cmu_02_01", "heavy"), ("cmu_02_01", "long_limbed"),
    ("cmu_16_56", "average"), ("cmu_16_56", "slim"),
    ("walk", "average"), ("walk", "heavy"),
    ("self_contact", "slim"), ("self_contact", "long_limbed"),
]
_HELDOUT = [
    # unseen body, tuning motion
    ("cmu_02_01", "athletic"), ("cmu_16_56", "short_limbed"), ("walk", "skirt"),
    ("cmu_131_01", "random7"),
    # tuning body, unseen motion
    ("cmu_06_08", "heavy"), ("cmu_18_14", "slim"), ("arm_swing", "average"),
    ("cmu_131_02", "average"),
    # unseen body, unseen motion
    ("cmu_18_14", "skirt"), ("cmu_06_08", "athletic"), ("arm_swing", "random7"),
    ("cmu_131_02", "short_limbed"),
]


@dataclass(frozen=True)
class Case:
    """One corpus case: a motion on a body, in the ``tuning`` or ``heldout`` half."""

    motion: str
    body: str
    half: str

    @property
    def name(self) -> str:
        return f"{self.motion}-{self.body}"


#: Every corpus case, tuning half first.
CASES = ([Case(m, b, "tuning") for m, b in _TUNING]
         + [Case(m, b, "heldout") for m, b in _HELDOUT])
BY_NAME = {c.name: c for c in CASES}

#: The benchmark's cases before the corpus: the canonical body, 90 frames from BVH frame 120.
LEGACY = ["cmu_131_01", "cmu_131_02", "cmu_131_03", "walk", "arm_swing", "self_contact"]
LEGACY_FRAMES = 90


def half(name: str) -> list:
    """The cases of ``tuning`` or ``heldout`` (``all`` for both)."""
    if name == "all":
        return list(CASES)
    return [c for c in CASES if c.half == name]


def base_motion(motion: str, frames: int = FRAMES, start: int | None = None,
                height: float = HEIGHT) -> captures.Motion:
    """A corpus motion on the canonical skeleton (before :func:`captures.fit_to_body`)."""
    spec = MOTIONS.get(motion)
    if spec is None:
        raise InputError(f"corpus: unknown motion {motion!r} (one of {', '.join(MOTIONS)})")
    if "procedural" in spec:
        return captures.PROCEDURAL[spec["procedural"]](frames=frames, fps=30.0, height=height)
    return captures.bvh_motion(DATA / spec["file"], height=height, stride=4,
                               start=spec["start"] if start is None else start, count=frames)


def case_motion(case: Case, frames: int = FRAMES) -> captures.Motion:
    """The case's motion fitted to its body."""
    return captures.fit_to_body(base_motion(case.motion, frames), body_shape(case.body))


def legacy_motion(motion: str, frames: int = LEGACY_FRAMES) -> captures.Motion:
    """A legacy case: the canonical body, BVH clips from frame 120 (the old benchmark)."""
    if motion not in LEGACY:
        raise InputError(f"corpus: unknown legacy case {motion!r}")
    return base_motion(motion, frames, start=120 if motion.startswith("cmu_") else None)


def image_size(motion: captures.Motion, cameras: int = CAMERAS) -> int:
    """Image size (pixels, a multiple of 32) of the motion's ring: at least
    :data:`MIN_IMAGE` and enough for :data:`PIXELS_PER_H` at the ring's centre."""
    body = Body(motion.height, shape=motion.shape)
    cams, volume = captures.motion_ring(motion, body, cameras, MIN_IMAGE)
    centre = volume.mean(axis=0)
    px = min(c.K[0, 0] * motion.height / c.depth(centre)[0] for c in cams)
    return max(MIN_IMAGE, 32 * math.ceil(MIN_IMAGE * PIXELS_PER_H / px / 32))


def write_case(motion: captures.Motion, out_dir, cameras: int = CAMERAS, jobs: int = 1,
               progress=None) -> captures.CaptureSummary:
    """Write a case's capture: meshes, ground truth, and ``cameras`` views (0: meshes only)."""
    size = image_size(motion, cameras) if cameras else MIN_IMAGE
    return captures.write_capture(out_dir, motion, cameras=cameras, image_size=size, jobs=jobs,
                                  progress=progress)

"""The canonical human body of ReebRig's synthetic captures: skeleton, geometry, contact.

The paper's experiment (sec. 3) scores extracted structures against the joints of a CG human
(R_detection and E_dist, Eq. 7-9, normalised by the body height H). This module defines that
human: the 22 scored joints of DESIGN.md ("Ground-truth file") plus helper points (the
clavicle starts ``shoulder.L/R`` at the top of the chest and the toe tips ``toe.L_end/R_end``),
standing proportions from H after Winter's anthropometric ratios (segment lengths and joint
heights as fractions of H: knee 0.285 H, ankle 0.039 H, thigh 0.245 H, shin 0.246 H, upper arm
0.186 H, forearm 0.146 H, hand 0.108 H, shoulder height 0.818 H, foot length 0.152 H), and the
body's surface as the zero set of a signed-distance field: a smooth union (polynomial smooth
minimum) of tapered capsules (round cones) per segment, surfaced by marching cubes
(:func:`core.capture.surface.mesh_from_field`, paper step 2).

Torso segments (pelvis, abdomen, thorax) are pairs of round cones side by side along the
body's left-right axis, so the trunk is wider than deep. The head's top surface lies at
``head_end``, the hands' tip surfaces at ``hand.L/R_end`` and the toes' at ``toe.L/R_end``, so
those joints are also the extremities (surface tips) of the ground truth.

Body shapes (:class:`BodyShape`): the canonical body above is slimmer than adults (upper arm
0.025 H, thigh 0.045 H at the root). A :class:`BodyShape` changes the limb and trunk radii, the
shoulder and hip joint spacing, the arm and leg lengths, and can add a loose skirt
(:class:`Skirt`); :data:`PRESETS` names deterministic ones and :meth:`BodyShape.random` draws one
from :data:`RANGES`. Radii live in :func:`segments_for`; joint spacing and lengths change the
skeleton, so a motion is fitted to a shape by :func:`core.synthetic.captures.fit_to_body`.
The default shape is the canonical body, bit for bit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.spatial.distance import cdist

from ..errors import InputError

#: The 22 scored joints, in the order of DESIGN.md / TEAM_NOTES.
SCORED = ["hips", "spine", "chest", "neck", "head", "head_end",
          "thigh.L", "shin.L", "foot.L", "toe.L", "thigh.R", "shin.R", "foot.R", "toe.R",
          "upper_arm.L", "forearm.L", "hand.L", "hand.L_end",
          "upper_arm.R", "forearm.R", "hand.R", "hand.R_end"]
#: Parent of each scored joint (None for the root).
SCORED_PARENTS = [None, "hips", "spine", "chest", "neck", "head",
                  "hips", "thigh.L", "shin.L", "foot.L", "hips", "thigh.R", "shin.R", "foot.R",
                  "chest", "upper_arm.L", "forearm.L", "hand.L",
                  "chest", "upper_arm.R", "forearm.R", "hand.R"]
#: Helper points that shape the body but are not scored.
HELPERS = ["shoulder.L", "shoulder.R", "toe.L_end", "toe.R_end"]
#: Every canonical point: scored joints first, then helpers.
JOINTS = SCORED + HELPERS
#: Parents for forward kinematics of the canonical skeleton (clavicle between chest and arm).
FK_PARENTS = [None if p is None else p for p in SCORED_PARENTS] + ["chest", "chest", "toe.L",
                                                                   "toe.R"]
FK_PARENTS[JOINTS.index("upper_arm.L")] = "shoulder.L"
FK_PARENTS[JOINTS.index("upper_arm.R")] = "shoulder.R"
J = {name: i for i, name in enumerate(JOINTS)}
#: Extremities of the ground truth -> the canonical point at that surface tip.
EXTREMITIES = {"head": "head_end", "hand.L": "hand.L_end", "hand.R": "hand.R_end",
               "foot.L": "toe.L_end", "foot.R": "toe.R_end"}

#: Ankle height over the sole as a fraction of H (Winter).
ANKLE_HEIGHT = 0.039

# Standing rest pose as fractions of H: Z up, facing -Y, the body's left at +X.
_REST = {
    "hips": (0.0, 0.0, 0.57), "spine": (0.0, 0.0, 0.65), "chest": (0.0, 0.0, 0.74),
    "neck": (0.0, 0.0, 0.83), "head": (0.0, 0.0, 0.88), "head_end": (0.0, 0.0, 1.0),
    "thigh.L": (0.055, 0.0, 0.53), "shin.L": (0.055, 0.0, 0.285),
    "foot.L": (0.055, 0.0, ANKLE_HEIGHT), "toe.L": (0.055, -0.075, 0.018),
    "toe.L_end": (0.055, -0.112, 0.012),
    "shoulder.L": (0.02, 0.0, 0.82), "upper_arm.L": (0.12, 0.0, 0.815),
}
_ARM = (0.186, 0.146, 0.108)  # upper arm, forearm, hand
_HEEL = np.array([0.0, 0.02, 0.018])  # heel sphere centre relative to the floor below the ankle


@dataclass(frozen=True)
class Segment:
    """One body segment: a round cone from point ``a`` to point ``b``.

    ``kind``: ``"limb"`` (round cone between the points), ``"torso"`` (two round cones side by
    side, ``w`` the half-spacing at each end), ``"tip"`` (the surface at ``b``: the cone's end
    sphere is pulled in by its radius), ``"head"`` (from 15 % of the way up to the top sphere,
    whose surface is at ``b``). Radii and spacings are fractions of H.
    """

    name: str
    a: str
    b: str
    ra: float
    rb: float
    kind: str = "limb"
    wa: float = 0.0
    wb: float = 0.0


SEGMENTS = [
    Segment("pelvis", "hips", "spine", 0.060, 0.052, "torso", 0.035, 0.030),
    Segment("abdomen", "spine", "chest", 0.052, 0.055, "torso", 0.030, 0.025),
    Segment("thorax", "chest", "neck", 0.055, 0.040, "torso", 0.025, 0.015),
    Segment("neck", "neck", "head", 0.030, 0.028),
    Segment("head", "head", "head_end", 0.040, 0.050, "head"),
]
for _s in ("L", "R"):
    SEGMENTS += [
        Segment(f"hip_bone.{_s}", "hips", f"thigh.{_s}", 0.045, 0.045),
        Segment(f"thigh.{_s}", f"thigh.{_s}", f"shin.{_s}", 0.045, 0.030),
        Segment(f"shin.{_s}", f"shin.{_s}", f"foot.{_s}", 0.030, 0.020),
        Segment(f"heel.{_s}", f"foot.{_s}", f"heel.{_s}", 0.020, 0.018),
        Segment(f"foot.{_s}", f"foot.{_s}", f"toe.{_s}", 0.020, 0.018),
        Segment(f"toe.{_s}", f"toe.{_s}", f"toe.{_s}_end", 0.018, 0.012, "tip"),
        Segment(f"clavicle.{_s}", f"shoulder.{_s}", f"upper_arm.{_s}", 0.022, 0.025),
        Segment(f"upper_arm.{_s}", f"upper_arm.{_s}", f"forearm.{_s}", 0.025, 0.020),
        Segment(f"forearm.{_s}", f"forearm.{_s}", f"hand.{_s}", 0.020, 0.015),
        Segment(f"hand.{_s}", f"hand.{_s}", f"hand.{_s}_end", 0.017, 0.013, "tip"),
    ]
#: Segment pairs that touch by construction although they share no joint.
ATTACHED = {frozenset(p) for s in ("L", "R") for p in
            ((f"clavicle.{s}", "thorax"), (f"clavicle.{s}", "neck"))}
#: Extra edges of the skeleton tree used for path lengths (the clavicle start on the chest).
TREE_EXTRA = [("shoulder.L", "chest"), ("shoulder.L", "neck"),
              ("shoulder.R", "chest"), ("shoulder.R", "neck")]


# --------------------------------------------------------------------------------------------
# Body shapes
# --------------------------------------------------------------------------------------------

#: Documented range (fractions of H, or factors) of every :class:`BodyShape` field, with its
#: source. Radii are at the segment's root; breadths and depths are full sizes.
RANGES = {
    # issue 12's adult ranges (upper-arm and thigh girths of adults, slim to heavy)
    "upper_arm": (0.026, 0.036, "issue 12: adult upper-arm radius 0.026-0.036 H"),
    "thigh": (0.045, 0.065, "issue 12: adult thigh radius 0.045-0.065 H"),
    # Drillis & Contini's segment table as printed in Winter (Biomechanics and Motor Control
    # of Human Movement, fig. 4.1): hip width 0.191 H, chest width 0.174 H, shoulder width
    # 0.259 H (outer, the acromion-to-acromion span of the joints about 0.23 H); ranges
    # about +-3 standard deviations of adult breadth/height ratios (CV 6-8 %), heavier bodies
    # widened at the waist, where girth varies most.
    "hip_breadth": (0.17, 0.24, "Winter/Drillis-Contini hip width 0.191 H, +-3 SD"),
    "hip_depth": (0.11, 0.16, "adult buttock depth 0.12-0.15 H (ratio ~0.65 of hip width)"),
    "waist_breadth": (0.15, 0.22, "adult waist breadth, slim to heavy"),
    "waist_depth": (0.10, 0.17, "adult waist depth, slim to heavy (abdomen)"),
    "chest_breadth": (0.155, 0.21, "Winter/Drillis-Contini chest width 0.174 H, +-3 SD"),
    "chest_depth": (0.11, 0.16, "adult chest depth 0.12-0.14 H, +-3 SD"),
    "shoulder_width": (0.21, 0.26, "between the shoulder joints; Winter 0.259 H outer width"),
    "hip_width": (0.10, 0.135, "between the hip joint centres, 17-23 cm in adults"),
    # CMU subjects' arms measure about 0.34 H shoulder to hand tip (short hand end sites),
    # Winter's 0.44 H; arm/height and leg/height ratios vary by about 3 % (1 SD) in adults
    "arm_scale": (0.92, 1.08, "arm length / the motion's, +-2.5 SD of arm/height (CV ~3 %)"),
    "leg_scale": (0.94, 1.06, "leg length / the motion's, +-2 SD of leg/height (CV ~3 %)"),
}
#: Ranges of the skirt's fields (fractions of H).
SKIRT_RANGES = {
    "length": (0.20, 0.36, "waist (mid-spine joint) to hem: a mini skirt to knee length"),
    "hem_radius": (0.13, 0.20, "hem radius: a straight to a flared skirt"),
}


@dataclass(frozen=True)
class Skirt:
    """A loose skirt: a capped cone hanging from the waist along the pelvis, not the legs.

    ``length`` from the mid-spine joint along the pelvis axis (spine -> hips) to the hem,
    ``hem_radius`` at the hem; its top radius covers the waist. Fractions of H.
    """

    length: float = 0.30
    hem_radius: float = 0.16


@dataclass(frozen=True)
class BodyShape:
    """The shape of a synthetic body, in fractions of its height H (see :data:`RANGES`).

    Attributes
    ----------
    name : str
    upper_arm, thigh : float
        Root radius of the upper arm and the thigh. The rest of the limb follows in
        proportion: the clavicle, upper arm, forearm (and the thigh, hip and shin) radii scale
        by ``upper_arm / 0.025`` (``thigh / 0.045``), the canonical body's; the hand, ankle and
        foot radii by the square root of that factor (hands and feet vary less with girth).
    hip_breadth, hip_depth, waist_breadth, waist_depth, chest_breadth, chest_depth : float
        Full breadth (left-right) and depth (front-back) of the trunk at the hips, waist
        (mid-spine joint) and chest joints.
    shoulder_width, hip_width : float or None
        Distance between the two shoulder (upper-arm) joints and the two hip joints; None
        keeps the motion's own.
    arm_scale, leg_scale : float
        Arm (shoulder to hand tip) and leg (hip to ankle) lengths relative to the motion's
        skeleton; the fitted body is scaled back to height H.
    skirt : Skirt or None
    """

    name: str = "canonical"
    upper_arm: float = 0.025
    thigh: float = 0.045
    hip_breadth: float = 0.19
    hip_depth: float = 0.12
    waist_breadth: float = 0.164
    waist_depth: float = 0.104
    chest_breadth: float = 0.16
    chest_depth: float = 0.11
    shoulder_width: float | None = None
    hip_width: float | None = None
    arm_scale: float = 1.0
    leg_scale: float = 1.0
    skirt: Skirt | None = None

    @property
    def canonical_geometry(self) -> bool:
        """True when the radii are the canonical body's (its segments are :data:`SEGMENTS`)."""
        return replace(self, name="canonical", shoulder_width=None, hip_width=None,
                       arm_scale=1.0, leg_scale=1.0, skirt=None) == CANONICAL

    @property
    def canonical_skeleton(self) -> bool:
        """True when fitting a motion to this shape leaves its joints unchanged."""
        return (self.shoulder_width is None and self.hip_width is None
                and self.arm_scale == 1.0 and self.leg_scale == 1.0)

    def to_dict(self) -> dict:
        """The shape as plain JSON values (recorded in ``ground_truth.json``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, doc: dict) -> "BodyShape":
        doc = dict(doc)
        if doc.get("skirt") is not None:
            doc["skirt"] = Skirt(**doc["skirt"])
        return cls(**doc)

    def out_of_range(self) -> list:
        """Names of the fields outside :data:`RANGES` (``skirt.*`` for the skirt's)."""
        bad = []
        for key, (lo, hi, _) in RANGES.items():
            v = getattr(self, key)
            if v is not None and not lo - 1e-12 <= v <= hi + 1e-12:
                bad.append(key)
        if self.skirt is not None:
            for key, (lo, hi, _) in SKIRT_RANGES.items():
                if not lo - 1e-12 <= getattr(self.skirt, key) <= hi + 1e-12:
                    bad.append(f"skirt.{key}")
        return bad

    @classmethod
    def random(cls, seed: int, skirt: bool | None = None, name: str | None = None):
        """A shape drawn from :data:`RANGES` with ``numpy.random.default_rng(seed)``.

        One "fullness" in [0, 1] drives every girth (limb radii, trunk depths and breadths
        are correlated in people), each with its own +-0.15 jitter; joint spacing and
        lengths are drawn independently. The hip joints are kept at least two thigh radii
        plus 0.012 H apart, so the standing thighs part below the crotch (1.5 voxels of the
        default grid; fused thighs would close a loop in every frame's surface); so the thigh
        is drawn at most (0.135 - 0.012) / 2 = 0.0615 H, the widest hips' limit. ``skirt``:
        True, False or None (drawn with probability 0.3).
        """
        rng = np.random.default_rng(int(seed))
        full = rng.uniform()

        def girth(key):
            lo, hi, _ = RANGES[key]
            return float(lo + (hi - lo) * np.clip(full + rng.uniform(-0.15, 0.15), 0, 1))

        def uniform(key, ranges=RANGES):
            lo, hi, _ = ranges[key]
            return float(rng.uniform(lo, hi))

        vals = {k: girth(k) for k in ("upper_arm", "thigh", "hip_breadth", "hip_depth",
                                      "waist_breadth", "waist_depth", "chest_breadth",
                                      "chest_depth")}
        for k in ("waist", "hip", "chest"):  # a trunk section is at least as broad as deep
            vals[f"{k}_breadth"] = max(vals[f"{k}_breadth"], vals[f"{k}_depth"])
        for k in ("shoulder_width", "hip_width", "arm_scale", "leg_scale"):
            vals[k] = uniform(k)
        widest = RANGES["hip_width"][1]
        vals["thigh"] = min(vals["thigh"], 0.5 * (widest - 0.012))
        vals["hip_width"] = float(min(max(vals["hip_width"], 2 * vals["thigh"] + 0.012),
                                      widest))
        draw_skirt = rng.uniform() < 0.3
        if skirt is None:
            skirt = draw_skirt
        sk = Skirt(uniform("length", SKIRT_RANGES), uniform("hem_radius", SKIRT_RANGES))
        return cls(name=name or f"random{int(seed)}", skirt=sk if skirt else None, **vals)


#: The canonical body (today's default): the segments below, the motion's own skeleton.
CANONICAL = BodyShape()

#: Named, deterministic body shapes, slim to heavy (all inside :data:`RANGES`).
PRESETS = {
    "slim": BodyShape("slim", upper_arm=0.027, thigh=0.047, hip_breadth=0.18, hip_depth=0.115,
                      waist_breadth=0.155, waist_depth=0.102, chest_breadth=0.16,
                      chest_depth=0.115, shoulder_width=0.225, hip_width=0.11),
    "average": BodyShape("average", upper_arm=0.030, thigh=0.053, hip_breadth=0.195,
                         hip_depth=0.13, waist_breadth=0.17, waist_depth=0.12,
                         chest_breadth=0.175, chest_depth=0.13, shoulder_width=0.235,
                         hip_width=0.115),
    "athletic": BodyShape("athletic", upper_arm=0.033, thigh=0.056, hip_breadth=0.19,
                          hip_depth=0.125, waist_breadth=0.165, waist_depth=0.115,
                          chest_breadth=0.195, chest_depth=0.14, shoulder_width=0.255,
                          hip_width=0.125),
    "heavy": BodyShape("heavy", upper_arm=0.035, thigh=0.060, hip_breadth=0.225,
                       hip_depth=0.15, waist_breadth=0.21, waist_depth=0.16,
                       chest_breadth=0.20, chest_depth=0.155, shoulder_width=0.245,
                       hip_width=0.135),
    "long_limbed": BodyShape("long_limbed", upper_arm=0.028, thigh=0.050, hip_breadth=0.185,
                             hip_depth=0.12, waist_breadth=0.16, waist_depth=0.11,
                             chest_breadth=0.165, chest_depth=0.12, shoulder_width=0.235,
                             hip_width=0.11, arm_scale=1.07, leg_scale=1.05),
    "short_limbed": BodyShape("short_limbed", upper_arm=0.031, thigh=0.055, hip_breadth=0.2,
                              hip_depth=0.13, waist_breadth=0.175, waist_depth=0.125,
                              chest_breadth=0.18, chest_depth=0.13, shoulder_width=0.23,
                              hip_width=0.125, arm_scale=0.93, leg_scale=0.95),
    "skirt": BodyShape("skirt", upper_arm=0.028, thigh=0.052, hip_breadth=0.205,
                       hip_depth=0.13, waist_breadth=0.16, waist_depth=0.11,
                       chest_breadth=0.165, chest_depth=0.12, shoulder_width=0.22,
                       hip_width=0.12, skirt=Skirt(length=0.30, hem_radius=0.16)),
}


def body_shape(name: str) -> BodyShape:
    """A preset by name, ``canonical``, or ``random<seed>`` (:meth:`BodyShape.random`)."""
    if name == "canonical":
        return CANONICAL
    if name in PRESETS:
        return PRESETS[name]
    if name.startswith("random") and name[6:].isdigit():
        return BodyShape.random(int(name[6:]))
    raise InputError(f"body: unknown body shape {name!r} (one of canonical, "
                     f"{', '.join(PRESETS)}, random<seed>)")


def _trunk(depth: float, breadth: float, what: str):
    """Radius and half-spacing of a torso segment end of the given full depth and breadth."""
    if not 0 < depth <= breadth:
        raise InputError(f"body shape: {what} depth {depth} must be positive and at most "
                         f"its breadth {breadth}")
    return depth / 2.0, breadth / 2.0 - depth / 2.0


def segments_for(shape: BodyShape | None = None) -> list:
    """The segments (radii in fractions of H) of a body shape; :data:`SEGMENTS` for the
    canonical one (the same objects, so the canonical body is unchanged bit for bit)."""
    if shape is None or shape.canonical_geometry:
        return SEGMENTS
    if not shape.upper_arm > 0 or not shape.thigh > 0:
        raise InputError("body shape: limb radii must be positive")
    ka = shape.upper_arm / 0.025
    kl = shape.thigh / 0.045
    ha, hl = np.sqrt(ka), np.sqrt(kl)
    hip = _trunk(shape.hip_depth, shape.hip_breadth, "hip")
    waist = _trunk(shape.waist_depth, shape.waist_breadth, "waist")
    chest = _trunk(shape.chest_depth, shape.chest_breadth, "chest")
    neck = (0.040 * shape.chest_depth / 0.11, 0.015 * shape.chest_breadth / 0.16)
    trunk = {"pelvis": (hip, waist), "abdomen": (waist, chest), "thorax": (chest, neck)}
    limb = {"hip_bone": (kl, kl), "thigh": (kl, kl), "shin": (kl, hl), "heel": (hl, hl),
            "foot": (hl, hl), "toe": (hl, hl), "clavicle": (ka, ka), "upper_arm": (ka, ka),
            "forearm": (ka, ka), "hand": (ha, ha)}
    out = []
    for seg in SEGMENTS:
        base = seg.name.split(".")[0]
        if base in trunk:
            (ra, wa), (rb, wb) = trunk[base]
            out.append(replace(seg, ra=ra, rb=rb, wa=wa, wb=wb))
        elif base in limb:
            fa, fb = limb[base]
            out.append(replace(seg, ra=seg.ra * fa, rb=seg.rb * fb))
        else:
            out.append(seg)
    return out


def capped_cone_sdf(p: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    """Signed distance (N,) from points (N, 3) to a capped cone (flat discs of radius ra at
    a and rb at b); exact (Inigo Quilez's formula), negative inside."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ba = b - a
    baba = float(ba @ ba)
    pa = p - a
    papa = np.einsum("ni,ni->n", pa, pa)
    paba = (pa @ ba) / baba
    x = np.sqrt(np.maximum(papa - paba * paba * baba, 0.0))
    rba = rb - ra
    cax = np.maximum(0.0, x - np.where(paba < 0.5, ra, rb))
    cay = np.abs(paba - 0.5) - 0.5
    k = rba * rba + baba
    f = np.clip((rba * (x - ra) + paba * baba) / k, 0.0, 1.0)
    cbx = x - ra - f * rba
    cby = paba - f
    s = np.where((cbx < 0.0) & (cay < 0.0), -1.0, 1.0)
    return s * np.sqrt(np.minimum(cax * cax + cay * cay * baba, cbx * cbx + cby * cby * baba))


#: Segments a skirt hangs over by construction: their contact with it is not self-contact.
SKIRT_ATTACHED = ("pelvis", "abdomen", "hip_bone", "thigh", "shin")



def rest_pose(height: float = 1.75, abduction: float = 8.0) -> np.ndarray:
    """The standing rest pose (len(JOINTS), 3): arms hanging ``abduction`` degrees out.

    Soles on z = 0, head top at z = ``height``, facing -Y, centred on the Z axis.
    """
    pts = np.zeros((len(JOINTS), 3))
    for name, p in _REST.items():
        pts[J[name]] = p
        if name.endswith(".L"):
            q = np.array(p) * (-1, 1, 1)
            pts[J[name[:-2] + ".R"]] = q
        elif name.endswith(".L_end"):
            pts[J[name.replace(".L_end", ".R_end")]] = np.array(p) * (-1, 1, 1)
    a = np.radians(abduction)
    for s, sign in (("L", 1.0), ("R", -1.0)):
        d = np.array([sign * np.sin(a), 0.0, -np.cos(a)])
        pts[J[f"forearm.{s}"]] = pts[J[f"upper_arm.{s}"]] + _ARM[0] * d
        pts[J[f"hand.{s}"]] = pts[J[f"forearm.{s}"]] + _ARM[1] * d
        pts[J[f"hand.{s}_end"]] = pts[J[f"hand.{s}"]] + _ARM[2] * d
    return pts * height


def t_pose(height: float = 1.75) -> np.ndarray:
    """The rest pose with the arms horizontal (abduction 90 degrees)."""
    return rest_pose(height, abduction=90.0)


def _unit(v, fallback=(1.0, 0.0, 0.0)):
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else np.asarray(fallback, dtype=float)


def _unit_rows(v, fallback):
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    fb = np.broadcast_to(np.asarray(fallback, dtype=float), v.shape)
    return np.where(n > 1e-12, v / np.maximum(n, 1e-12), fb)


def _foot_frame(ankle, ball, knee):
    """Foot axis e1 (ankle -> ball) and sole-ward normal e2 (in the plane of the shin)."""
    e1 = _unit_rows(ball - ankle, (0.0, -1.0, 0.0))
    s = _unit_rows(ankle - knee, (0.0, 0.0, -1.0))
    e2 = s - np.sum(s * e1, axis=-1, keepdims=True) * e1
    e2 = _unit_rows(e2, (0.0, 0.0, -1.0))
    return e1, e2


def _heel_coefficients():
    """Heel centre = ankle + alpha e1 + beta e2 in the foot frame (fractions of H)."""
    p = rest_pose(1.0)
    ankle, ball, knee = p[J["foot.L"]], p[J["toe.L"]], p[J["shin.L"]]
    e1, e2 = _foot_frame(ankle, ball, knee)
    heel = np.array([ankle[0], _HEEL[1], _HEEL[2]])
    d = heel - ankle
    return float(d @ e1), float(d @ e2)


_HEEL_AB = _heel_coefficients()


def heel_points(pose: np.ndarray, height: float) -> dict:
    """Heel-sphere centres ``{"heel.L": (..., 3), "heel.R": (..., 3)}`` of poses (..., J, 3)."""
    pose = np.asarray(pose, dtype=float)
    out = {}
    for s in ("L", "R"):
        e1, e2 = _foot_frame(pose[..., J[f"foot.{s}"], :], pose[..., J[f"toe.{s}"], :],
                             pose[..., J[f"shin.{s}"], :])
        out[f"heel.{s}"] = pose[..., J[f"foot.{s}"], :] + height * (_HEEL_AB[0] * e1
                                                                     + _HEEL_AB[1] * e2)
    return out


def sole_heights(poses: np.ndarray, height: float, segments=None) -> np.ndarray:
    """Lowest sole point (heel, ball and toe-tip spheres) of each pose (..., J, 3) -> (...).

    ``segments`` gives the foot radii (default the canonical :data:`SEGMENTS`; a
    :class:`BodyShape`'s are :func:`segments_for`).
    """
    poses = np.asarray(poses, dtype=float)
    r = {s.name.split(".")[0]: (s.ra * height, s.rb * height)
         for s in (SEGMENTS if segments is None else segments)}
    heels = heel_points(poses, height)
    lows = []
    for s in ("L", "R"):
        lows.append(heels[f"heel.{s}"][..., 2] - r["heel"][1])
        lows.append(poses[..., J[f"toe.{s}"], 2] - r["toe"][0])
        tip = poses[..., J[f"toe.{s}_end"], :]
        u = _unit_rows(tip - poses[..., J[f"toe.{s}"], :], (0.0, -1.0, 0.0))
        lows.append((tip - r["toe"][1] * u)[..., 2] - r["toe"][1])
        lows.append(poses[..., J[f"foot.{s}"], 2] - r["foot"][0])
    return np.min(np.stack(lows, axis=-1), axis=-1)


def round_cone_sdf(p: np.ndarray, a, b, r1: float, r2: float) -> np.ndarray:
    """Signed distance (N,) from points (N, 3) to a round cone (spheres r1 at a, r2 at b, hulled).

    Exact distance (Inigo Quilez's formula); negative inside.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    if l2 < 1e-18 or a2 <= 1e-18:  # one sphere swallows the other
        c, r = (a, r1) if r1 >= r2 else (b, r2)
        return np.linalg.norm(p - c, axis=-1) - r
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    pp = np.einsum("ni,ni->n", pa, pa)
    x2 = np.maximum(l2 * (l2 * pp - y * y), 0.0)  # |pa l2 - y ba|^2
    y2 = y * y * l2
    z2 = z * z * l2
    k = np.sign(rr) * rr * rr * x2
    near_b = np.sign(z) * a2 * z2 > k
    near_a = ~near_b & (np.sign(y) * a2 * y2 < k)
    d = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - r1
    d[near_b] = np.sqrt(x2[near_b] + z2[near_b]) * il2 - r2
    d[near_a] = np.sqrt(x2[near_a] + y2[near_a]) * il2 - r1
    return d


def smooth_min(d1, d2, k: float):
    """Polynomial smooth minimum (blend radius ``k``): equals min(d1, d2) where |d1-d2| >= k."""
    if k <= 0:
        return np.minimum(d1, d2)
    h = np.clip(k - np.abs(d1 - d2), 0.0, None) / k
    return np.minimum(d1, d2) - h * h * k * 0.25


@dataclass
class Primitive:
    """A round cone in world units, with the skeleton segment it belongs to."""

    segment: int
    a: np.ndarray
    b: np.ndarray
    ra: float
    rb: float
    kind: str = "round"  # "round" (round cone) or "capped" (the skirt's flat-ended cone)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points (N, 3) to this primitive."""
        f = capped_cone_sdf if self.kind == "capped" else round_cone_sdf
        return f(points, self.a, self.b, self.ra, self.rb)


class Body:
    """A body of height H (the canonical one by default): geometry, mesh, contact, extremities.

    Parameters
    ----------
    height : float
        Standing height H in metres; radii scale with it.
    shape : BodyShape, optional
        Radii and garment (default :data:`CANONICAL`). Its joint spacing and lengths are the
        posed skeleton's business (:func:`core.synthetic.captures.fit_to_body`).
    voxel : float, optional
        Grid pitch of the signed-distance field (default H / 128).
    blend : float, optional
        Smooth-union radius (default one voxel: joints look organic, and surfaces merge in
        the marching-cubes mesh only where they come closer than about one voxel, the
        contact distance of the ground truth; limbs 1-2 voxels apart stay apart).
    """

    def __init__(self, height: float = 1.75, voxel: float | None = None,
                 blend: float | None = None, shape: BodyShape | None = None):
        self.shape = CANONICAL if shape is None else shape
        self.segments = segments_for(self.shape)
        if not height > 0:
            raise InputError(f"height: must be positive, got {height}")
        self.height = float(height)
        self.voxel = float(voxel) if voxel else self.height / 128.0
        if not self.voxel > 0:
            raise InputError(f"voxel: must be positive, got {voxel}")
        self.blend = self.voxel if blend is None else float(blend)

    # -- geometry ---------------------------------------------------------------------------
    def points(self, pose: np.ndarray) -> dict:
        """Named points of a pose: the canonical joints plus the heels."""
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (len(JOINTS), 3):
            raise InputError(f"pose: expected ({len(JOINTS)}, 3) joint positions, got {pose.shape}")
        pts = {name: pose[i] for i, name in enumerate(JOINTS)}
        pts.update(heel_points(pose, self.height))
        return pts

    def primitives(self, pose: np.ndarray) -> list:
        """The round cones (world units) of a pose, each tagged with its segment index; a
        skirt is a last ``"capped"`` primitive with segment index -1."""
        H = self.height
        pts = self.points(pose)
        lat_pelvis = _unit(pts["thigh.L"] - pts["thigh.R"])
        lat_chest = _unit(pts["upper_arm.L"] - pts["upper_arm.R"])
        lateral = {"pelvis": lat_pelvis, "thorax": lat_chest,
                   "abdomen": _unit(lat_pelvis + lat_chest, lat_chest)}
        out = []
        for i, seg in enumerate(self.segments):
            a, b = pts[seg.a], pts[seg.b]
            ra, rb = seg.ra * H, seg.rb * H
            u = _unit(b - a, (0.0, 0.0, 1.0))
            if seg.kind == "torso":
                lat = lateral[seg.name] - (lateral[seg.name] @ u) * u
                lat = _unit(lat, np.cross(u, (0.0, 1.0, 0.0)))
                for sign in (1.0, -1.0):
                    out.append(Primitive(i, a + sign * seg.wa * H * lat,
                                         b + sign * seg.wb * H * lat, ra, rb))
                continue
            if seg.kind == "tip":
                b = b - rb * u
            elif seg.kind == "head":
                top = b - rb * u
                a = a + 0.15 * (b - a)
                if (top - a) @ u <= 0:
                    a = top
                b = top
            out.append(Primitive(i, a, b, ra, rb))
        if self.shape.skirt is not None:
            out.append(self._skirt(pts))
        return out

    def _skirt(self, pts: dict) -> Primitive:
        """The skirt: from the mid-spine joint down the pelvis axis (spine -> hips), its top
        covering the waist's breadth, its hem ``hem_radius`` wide; rigid with the pelvis."""
        H = self.height
        sk = self.shape.skirt
        seg = {s.name: s for s in self.segments}["pelvis"]
        top = (seg.rb + seg.wb) * H + self.voxel
        axis = _unit(pts["hips"] - pts["spine"], (0.0, 0.0, -1.0))
        a = pts["spine"]
        return Primitive(-1, a, a + sk.length * H * axis, top, max(sk.hem_radius * H, top),
                         "capped")

    def sdf(self, points: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of the body's smooth union at points (N, 3); negative inside."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        d = np.full(len(points), np.inf)
        for pr in self.primitives(pose):
            d = smooth_min(d, pr.sdf(points), self.blend)
        return d

    def field(self, pose: np.ndarray):
        """The signed-distance field on a grid around the pose's bounding box.

        Each round cone is evaluated only inside its own box grown by the blend radius plus
        a voxel; elsewhere the field holds that margin (a positive "far" value). Every grid
        edge that crosses the surface has both ends within a voxel of it, so inside the box
        of each cone that shapes it there, and the zero set is exact.

        Returns
        -------
        field : (nx, ny, nz) float32 array
        origin : (3,) array
        """
        v = self.voxel
        prims = self.primitives(pose)
        margin = self.blend + 1.05 * v
        lo = np.min([np.minimum(p.a, p.b) - max(p.ra, p.rb) for p in prims], axis=0) - margin
        hi = np.max([np.maximum(p.a, p.b) + max(p.ra, p.rb) for p in prims], axis=0) + margin
        origin = np.floor(lo / v) * v
        shape = np.ceil((hi - origin) / v).astype(int) + 1
        field = np.full(tuple(shape), margin, dtype=np.float64)
        for p in prims:
            r = max(p.ra, p.rb) + margin
            i0 = np.clip(np.floor((np.minimum(p.a, p.b) - r - origin) / v).astype(int), 0, shape)
            i1 = np.clip(np.ceil((np.maximum(p.a, p.b) + r - origin) / v).astype(int) + 1, 0, shape)
            axes = [origin[k] + v * np.arange(i0[k], i1[k]) for k in range(3)]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
            d = p.sdf(grid.reshape(-1, 3)).reshape(grid.shape[:3])
            sl = tuple(slice(i0[k], i1[k]) for k in range(3))
            field[sl] = smooth_min(field[sl], d, self.blend)
        return field.astype(np.float32), origin

    def mesh(self, pose: np.ndarray, source: str = "synthetic body"):
        """Watertight surface (trimesh) of the body in a pose, by marching cubes."""
        from ..capture.surface import mesh_from_field
        field, origin = self.field(pose)
        return mesh_from_field(field, origin, self.voxel, source=source)

    # -- ground truth -----------------------------------------------------------------------
    def extremities(self, pose: np.ndarray) -> dict:
        """Surface tips ``{"head", "hand.L", "hand.R", "foot.L", "foot.R"} -> (3,)``."""
        pose = np.asarray(pose, dtype=float)
        return {k: pose[J[v]].copy() for k, v in EXTREMITIES.items()}

    def contact_pairs(self, pose: np.ndarray) -> list:
        """Names of segment pairs in contact (see :meth:`contact`), sorted."""
        pts = self.points(pose)
        segments = self.segments
        prims = self.primitives(pose)
        skirts = [pr for pr in prims if pr.kind == "capped"]
        prims = [pr for pr in prims if pr.kind != "capped"]
        v = self.voxel
        # samples along every primitive's axis, spaced half a voxel
        P, R, S, T = [], [], [], []
        for pr in prims:
            seg = segments[pr.segment]
            n = max(2, int(np.ceil(np.linalg.norm(pr.b - pr.a) / (0.5 * v))) + 1)
            s = np.linspace(0.0, 1.0, n)
            p = pr.a + s[:, None] * (pr.b - pr.a)
            ja, jb = pts[seg.a], pts[seg.b]
            L2 = max(float((jb - ja) @ (jb - ja)), 1e-18)
            T.append(np.clip((p - ja) @ (jb - ja) / L2, 0.0, 1.0))
            P.append(p)
            R.append(pr.ra + s * (pr.rb - pr.ra))
            S.append(np.full(n, pr.segment))
        P, R, S, T = map(np.concatenate, (P, R, S, T))
        pairs = set()
        for sk in skirts:  # a limb reaching the skirt's outside (not the legs inside it)
            free = ~np.isin([segments[i].name.split(".")[0] for i in S], SKIRT_ATTACHED)
            touch = free & (sk.sdf(P) - R < v)
            pairs |= {tuple(sorted((segments[i].name, "skirt"))) for i in np.unique(S[touch])}
        nseg = len(segments)
        adjacent = np.eye(nseg, dtype=bool)
        for i, si in enumerate(segments):
            for k, sk in enumerate(segments):
                if {si.a, si.b} & {sk.a, sk.b} or frozenset((si.name, sk.name)) in ATTACHED:
                    adjacent[i, k] = True
        # candidate pairs: surfaces closer than one voxel, segments not adjacent
        gap = cdist(P, P) - R[:, None] - R[None, :]
        gap[adjacent[S][:, S]] = np.inf
        ii, kk = np.nonzero(np.triu(gap < v, 1))
        if len(ii) == 0:
            return sorted(pairs)
        # path length along the skeleton tree between the two samples
        nodes = sorted({n for s in segments for n in (s.a, s.b)})
        nid = {n: i for i, n in enumerate(nodes)}
        edges = [(s.a, s.b) for s in segments] + TREE_EXTRA
        rows = [nid[a] for a, b in edges]
        cols = [nid[b] for a, b in edges]
        w = [max(np.linalg.norm(pts[a] - pts[b]), 1e-9) for a, b in edges]
        D = shortest_path(csr_matrix((w, (rows, cols)), shape=(len(nodes),) * 2), directed=False)
        seg_len = np.array([np.linalg.norm(pts[s.b] - pts[s.a]) for s in segments])
        ea = np.array([nid[s.a] for s in segments])
        eb = np.array([nid[s.b] for s in segments])

        def ends(idx):
            sg = S[idx]
            return ((ea[sg], T[idx] * seg_len[sg]), (eb[sg], (1.0 - T[idx]) * seg_len[sg]))

        path = np.full(len(ii), np.inf)
        for na, da in ends(ii):
            for nb, db in ends(kk):
                path = np.minimum(path, da + D[na, nb] + db)
        hit = path > 2.0 * (R[ii] + R[kk])
        pairs |= {tuple(sorted((segments[S[i]].name, segments[S[k]].name)))
                  for i, k in zip(ii[hit], kk[hit])}
        return sorted(pairs)

    def contact(self, pose: np.ndarray) -> bool:
        """True when two non-adjacent body segments come closer than one voxel.

        Rule (DESIGN.md, "Ground-truth file"): points are sampled every half voxel along
        each segment's axis, each with the segment's interpolated radius. Two samples on
        segments that share no joint (and are not attached by construction, as the clavicle
        on the thorax) are in contact when the gap between their spheres,
        ``|pa - pb| - ra - rb``, is below one voxel AND their path length along the skeleton
        tree exceeds ``2 (ra + rb)``. The second condition ignores surfaces that touch only
        because their segments meet nearby (an upper arm and the thorax at the shoulder, a
        thigh and the pelvis at the hip) but keeps a hand on the hip, a hand on the head, or
        an arm pressed to the side. The radii are the body's own (its :class:`BodyShape`), so
        fuller limbs touch more often. A skirt is in contact with a segment (other than the
        trunk and legs it hangs over, :data:`SKIRT_ATTACHED`) whose sample spheres come
        within one voxel of its surface.
        """
        return bool(self.contact_pairs(pose))


def standing_height(pose: np.ndarray, height: float, segments=None) -> float:
    """Top of the head minus the lowest sole point of a pose (radii from ``height``)."""
    pose = np.asarray(pose, dtype=float)
    return float(pose[J["head_end"], 2] - sole_heights(pose, height, segments))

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
"""

from __future__ import annotations

from dataclasses import dataclass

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


def sole_heights(poses: np.ndarray, height: float) -> np.ndarray:
    """Lowest sole point (heel, ball and toe-tip spheres) of each pose (..., J, 3) -> (...)."""
    poses = np.asarray(poses, dtype=float)
    r = {s.name.split(".")[0]: (s.ra * height, s.rb * height) for s in SEGMENTS}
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


class Body:
    """The canonical body of height H: geometry, mesh, contact and extremities of a pose.

    Parameters
    ----------
    height : float
        Standing height H in metres; radii scale with it.
    voxel : float, optional
        Grid pitch of the signed-distance field (default H / 128).
    blend : float, optional
        Smooth-union radius (default one voxel: joints look organic, and surfaces merge in
        the marching-cubes mesh only where they come closer than about one voxel, the
        contact distance of the ground truth; limbs 1-2 voxels apart stay apart).
    """

    def __init__(self, height: float = 1.75, voxel: float | None = None,
                 blend: float | None = None):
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
        """The round cones (world units) of a pose, each tagged with its segment index."""
        H = self.height
        pts = self.points(pose)
        lat_pelvis = _unit(pts["thigh.L"] - pts["thigh.R"])
        lat_chest = _unit(pts["upper_arm.L"] - pts["upper_arm.R"])
        lateral = {"pelvis": lat_pelvis, "thorax": lat_chest,
                   "abdomen": _unit(lat_pelvis + lat_chest, lat_chest)}
        out = []
        for i, seg in enumerate(SEGMENTS):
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
        return out

    def sdf(self, points: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of the body's smooth union at points (N, 3); negative inside."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        d = np.full(len(points), np.inf)
        for pr in self.primitives(pose):
            d = smooth_min(d, round_cone_sdf(points, pr.a, pr.b, pr.ra, pr.rb), self.blend)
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
            d = round_cone_sdf(grid.reshape(-1, 3), p.a, p.b, p.ra, p.rb).reshape(grid.shape[:3])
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
        prims = self.primitives(pose)
        v = self.voxel
        # samples along every primitive's axis, spaced half a voxel
        P, R, S, T = [], [], [], []
        for pr in prims:
            seg = SEGMENTS[pr.segment]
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
        nseg = len(SEGMENTS)
        adjacent = np.eye(nseg, dtype=bool)
        for i, si in enumerate(SEGMENTS):
            for k, sk in enumerate(SEGMENTS):
                if {si.a, si.b} & {sk.a, sk.b} or frozenset((si.name, sk.name)) in ATTACHED:
                    adjacent[i, k] = True
        # candidate pairs: surfaces closer than one voxel, segments not adjacent
        gap = cdist(P, P) - R[:, None] - R[None, :]
        gap[adjacent[S][:, S]] = np.inf
        ii, kk = np.nonzero(np.triu(gap < v, 1))
        if len(ii) == 0:
            return []
        # path length along the skeleton tree between the two samples
        nodes = sorted({n for s in SEGMENTS for n in (s.a, s.b)})
        nid = {n: i for i, n in enumerate(nodes)}
        edges = [(s.a, s.b) for s in SEGMENTS] + TREE_EXTRA
        rows = [nid[a] for a, b in edges]
        cols = [nid[b] for a, b in edges]
        w = [max(np.linalg.norm(pts[a] - pts[b]), 1e-9) for a, b in edges]
        D = shortest_path(csr_matrix((w, (rows, cols)), shape=(len(nodes),) * 2), directed=False)
        seg_len = np.array([np.linalg.norm(pts[s.b] - pts[s.a]) for s in SEGMENTS])
        ea = np.array([nid[s.a] for s in SEGMENTS])
        eb = np.array([nid[s.b] for s in SEGMENTS])

        def ends(idx):
            sg = S[idx]
            return ((ea[sg], T[idx] * seg_len[sg]), (eb[sg], (1.0 - T[idx]) * seg_len[sg]))

        path = np.full(len(ii), np.inf)
        for na, da in ends(ii):
            for nb, db in ends(kk):
                path = np.minimum(path, da + D[na, nb] + db)
        hit = path > 2.0 * (R[ii] + R[kk])
        pairs = {tuple(sorted((SEGMENTS[S[i]].name, SEGMENTS[S[k]].name)))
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
        an arm pressed to the side.
        """
        return bool(self.contact_pairs(pose))


def standing_height(pose: np.ndarray, height: float) -> float:
    """Top of the head minus the lowest sole point of a pose (radii from ``height``)."""
    pose = np.asarray(pose, dtype=float)
    return float(pose[J["head_end"], 2] - sole_heights(pose, height))

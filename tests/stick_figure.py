"""Stick-figure pERG-like graphs shared by the kinematics tests (deform, similarity, clustering).

A human-like tree of joints with radii, posed by joint angles; nodes sampled along the bones
with noise and a different count per frame, like the pERGs of the shape stage.
"""

import networkx as nx
import numpy as np

# joint: (rest position, parent, radius of the bone ending at this joint)
STICK = {
    "hips": ((0.0, 0.0, 1.00), None, 0.12),
    "chest": ((0.0, 0.0, 1.38), "hips", 0.12),
    "neck": ((0.0, 0.0, 1.50), "chest", 0.05),
    "head": ((0.0, 0.0, 1.75), "neck", 0.09),
    "shoulder.L": ((0.18, 0.0, 1.44), "chest", 0.05),
    "elbow.L": ((0.46, 0.0, 1.44), "shoulder.L", 0.04),
    "wrist.L": ((0.72, 0.0, 1.44), "elbow.L", 0.035),
    "hand.L": ((0.88, 0.0, 1.44), "wrist.L", 0.03),
    "shoulder.R": ((-0.18, 0.0, 1.44), "chest", 0.05),
    "elbow.R": ((-0.46, 0.0, 1.44), "shoulder.R", 0.04),
    "wrist.R": ((-0.72, 0.0, 1.44), "elbow.R", 0.035),
    "hand.R": ((-0.88, 0.0, 1.44), "wrist.R", 0.03),
    "hip.L": ((0.10, 0.0, 0.95), "hips", 0.07),
    "knee.L": ((0.10, 0.0, 0.52), "hip.L", 0.06),
    "ankle.L": ((0.10, 0.0, 0.08), "knee.L", 0.05),
    "hip.R": ((-0.10, 0.0, 0.95), "hips", 0.07),
    "knee.R": ((-0.10, 0.0, 0.52), "hip.R", 0.06),
    "ankle.R": ((-0.10, 0.0, 0.08), "knee.R", 0.05),
}
NAMES = list(STICK)


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * k + (1 - c) * k @ k


def pose_joints(angles=None, yaw=0.0, shift=(0.0, 0.0, 0.0), limb_scale=1.0):
    """World joint positions; ``angles[name] = (axis, angle)`` rotates the bones below ``name``.

    ``limb_scale`` scales the arm and leg bones (shoulder/hip onwards)."""
    angles = angles or {}
    world, rot = {}, {}
    root_r = _rot((0, 0, 1), yaw)
    for name in NAMES:
        rest, parent, _ = STICK[name]
        if parent is None:
            world[name] = root_r @ np.array(rest) + np.asarray(shift, float)
            rot[name] = root_r
            continue
        off = np.array(rest) - np.array(STICK[parent][0])
        if parent.split(".")[0] in ("shoulder", "elbow", "wrist", "hip", "knee"):
            off = off * limb_scale
        world[name] = world[parent] + rot[parent] @ off
        r = rot[parent]
        if name in angles:
            ax, ang = angles[name]
            r = r @ _rot(ax, ang)
        rot[name] = r
    return world


def stick_graph(joints, spacing=0.04, noise=0.0, rng=None, jitter=True, names=None):
    """pERG-like graph: nodes every ~``spacing`` along the bones with pos/area/mu/level/radius.

    Returns (graph, bone label per node, fraction along the bone per node).
    """
    rng = np.random.default_rng(rng)
    names = names or NAMES
    g = nx.Graph()
    last = {}
    labels, fracs = [], []
    nid = 0
    for name in names:
        rest, parent, radius = STICK[name]
        if parent is None:
            g.add_node(nid, pos=np.array(joints[name]), radius=0.12)
            labels.append(name)
            fracs.append(1.0)
            last[name] = nid
            nid += 1
            continue
        a, b = np.asarray(joints[parent]), np.asarray(joints[name])
        length = np.linalg.norm(b - a)
        count = max(1, int(round(length / spacing)))
        ts = (np.arange(1, count + 1) - (rng.uniform(0.0, 0.8) if jitter else 0.0)) / count
        ts = np.clip(ts, 0.02, 1.0)
        prev = last[parent]
        for t in ts:
            g.add_node(nid, pos=a + t * (b - a) + rng.normal(0, noise, 3), radius=radius)
            g.add_edge(prev, nid)
            labels.append(name)
            fracs.append(t)
            prev = nid
            nid += 1
        last[name] = prev
    pos = np.array([g.nodes[i]["pos"] for i in g])
    for u, v in g.edges:
        g.edges[u, v]["length"] = float(np.linalg.norm(pos[u] - pos[v]))
    dist = dict(nx.all_pairs_dijkstra_path_length(g, weight="length"))
    mu = np.array([sum(dist[i].values()) for i in g])
    mu = (mu - mu.min()) / (mu.max() - mu.min())
    rad = np.array([g.nodes[i]["radius"] for i in g])
    area = rad * spacing
    area /= area.sum()
    for i in g:
        g.nodes[i].update(area=float(area[i]), mu=(float(mu[i]) - 0.01, float(mu[i]) + 0.01),
                          level=4, parent=None)
    return g, np.array(labels), np.array(fracs)


def graph_arrays(g):
    pos = np.array([g.nodes[i]["pos"] for i in sorted(g)])
    edges = np.array(sorted(g.edges), dtype=int)
    return pos, edges


def body_sdf(joints, scale=1.0):
    """Signed distance of the union of bone capsules (negative inside)."""
    segs = [(np.asarray(joints[STICK[n][1]]), np.asarray(joints[n]), STICK[n][2] * scale)
            for n in NAMES if STICK[n][1] is not None]
    a = np.array([s[0] for s in segs])
    b = np.array([s[1] for s in segs])
    r = np.array([s[2] for s in segs])

    def sdf(p):
        p = np.atleast_2d(p)
        ab = b - a
        t = np.clip(((p[:, None, :] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
        q = a + t[..., None] * ab
        return (np.linalg.norm(p[:, None, :] - q, axis=-1) - r).min(axis=1)

    return sdf


def bone_points(labels, fracs, joints):
    """Positions, in the pose ``joints``, of the bone points that nodes were sampled at."""
    out = []
    for lab, f in zip(labels, fracs):
        parent = STICK[lab][1]
        if parent is None:
            out.append(np.asarray(joints[lab], float))
        else:
            a, b = np.asarray(joints[parent], float), np.asarray(joints[lab], float)
            out.append(a + f * (b - a))
    return np.array(out)


X_AXIS, Y_AXIS, Z_AXIS = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def motion_angles(phase):
    """A walk-like motion: elbows, knees, shoulders, hips and neck bend by known angles."""
    s, c = np.sin(phase), np.cos(phase)
    return {"elbow.L": (Y_AXIS, -0.5 - 0.5 * s), "elbow.R": (Y_AXIS, 0.5 + 0.5 * c),
            "shoulder.L": (Y_AXIS, 0.3 * c), "shoulder.R": (Y_AXIS, 0.4 * s),
            "knee.L": (X_AXIS, 0.4 + 0.4 * s), "knee.R": (X_AXIS, 0.4 - 0.4 * s),
            "hip.L": (X_AXIS, -0.4 * s), "hip.R": (X_AXIS, 0.4 * s), "neck": (Y_AXIS, 0.3 * np.sin(2 * phase))}


def motion_sequence(frames, cycles=1.0):
    """Joint positions per frame of :func:`motion_angles` with a drifting, turning body."""
    t = np.linspace(0, 2 * np.pi * cycles, frames)
    return [pose_joints(motion_angles(tk), yaw=0.3 * np.sin(tk / 2),
                        shift=(0.05 * tk, 0.0, 0.02 * np.sin(2 * tk))) for tk in t]

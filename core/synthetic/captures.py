"""Articulated synthetic captures with ground truth (the paper's CG experiment, sec. 3).

The paper evaluates its structures on sequences of a CG human whose joints are known, with
R_detection and E_dist (Eq. 7-9) normalised by the body height H. This module poses the
canonical body of :mod:`core.synthetic.body` by a motion (a BVH clip through :mod:`core.synthetic.bvh`, or a
built-in procedural walk, large arm swing, or self-contact motion in which the hands touch the
hips and then the head: the frames where the Reeb graph's topology breaks, sec. 2.2), and
writes for every frame a watertight mesh (signed-distance union of tapered limbs, marching
cubes), the ground truth in the ``ground_truth.json`` contract of DESIGN.md (the 22 scored
joints, the contact flag, the extremities), and optionally silhouettes from N calibrated
cameras in the multi-view contract.

Layout written by :func:`write_capture`::

    out_dir/meshes/frame_0001.ply ...
    out_dir/ground_truth.json
    out_dir/multiview/cameras.json, out_dir/multiview/cam00/0001.png ...   (cameras > 0)
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .body import (ANKLE_HEIGHT, FK_PARENTS, J, JOINTS, SCORED, SCORED_PARENTS, EXTREMITIES,
                   Body, rest_pose, sole_heights)
from ..errors import InputError
from ..formats.ground_truth import FORMAT, VERSION
from ..formats.result import jsonable



@dataclass
class Motion:
    """Positions of the canonical joints (:data:`core.synthetic.body.JOINTS`) over frames.

    Attributes
    ----------
    name : str
        ``walk``, ``arm_swing``, ``self_contact`` or ``bvh``.
    positions : (F, len(JOINTS), 3) float array
        Z-up metres, soles on z = 0 in the standing frames.
    fps : float
    height : float
        Standing height H the body was made for.
    source : str
        Where the motion came from (``procedural:walk``, a BVH path).
    parameters : dict
        The motion's own parameters (recorded in ``ground_truth.json``).
    frames : list of int
        Frame numbers (1, 2, ...).
    """

    name: str
    positions: np.ndarray
    fps: float
    height: float
    source: str
    parameters: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)

    def __post_init__(self):
        self.positions = np.asarray(self.positions, dtype=float)
        if not self.frames:
            self.frames = list(range(1, len(self.positions) + 1))

    def __len__(self):
        return len(self.positions)


# --------------------------------------------------------------------------------------------
# Kinematics helpers
# --------------------------------------------------------------------------------------------

def _rot(axis: str, degrees) -> np.ndarray:
    from .bvh import axis_rotations
    return axis_rotations("xyz".index(axis), np.asarray(degrees, dtype=float))


def _fk_order():
    depth = {}

    def d(name):
        if name not in depth:
            p = FK_PARENTS[J[name]]
            depth[name] = 0 if p is None else d(p) + 1
        return depth[name]
    return sorted(JOINTS, key=d)


_ORDER = _fk_order()


def pose_fk(rest: np.ndarray, local: dict, root) -> np.ndarray:
    """Forward kinematics of the canonical skeleton.

    Parameters
    ----------
    rest : (len(JOINTS), 3) array
        Rest positions.
    local : dict name -> (F, 3, 3)
        Local rotation of the bones that start at each joint (identity when absent), in the
        parent's frame: ``world_j = world_parent @ local_j``; a child sits at
        ``pos_j + world_j @ (rest_child - rest_j)``.
    root : (F, 3) array
        Position of ``hips``.

    Returns
    -------
    (F, len(JOINTS), 3) array
    """
    root = np.atleast_2d(np.asarray(root, dtype=float))
    F = len(root)
    pos = np.zeros((F, len(JOINTS), 3))
    world = {}
    eye = np.broadcast_to(np.eye(3), (F, 3, 3))
    for name in _ORDER:
        j = J[name]
        p = FK_PARENTS[j]
        if p is None:
            pos[:, j] = root
            world[name] = local.get(name, eye)
            continue
        pos[:, j] = pos[:, J[p]] + np.einsum("fij,j->fi", world[p], rest[j] - rest[J[p]])
        world[name] = np.einsum("fij,fjk->fik", world[p], local.get(name, eye))
    return pos


def _ground(positions: np.ndarray, height: float) -> np.ndarray:
    """Shift each frame vertically so its lowest sole point is on z = 0."""
    out = positions.copy()
    out[..., 2] -= sole_heights(positions, height)[..., None]
    return out


def _centre(positions: np.ndarray) -> np.ndarray:
    """Put the mean root XY of the clip at the origin."""
    out = positions.copy()
    out[..., :2] -= positions[:, J["hips"], :2].mean(axis=0)
    return out


def _check_count(frames, fps, height):
    if int(frames) != frames or frames < 1:
        raise InputError(f"frames: must be a positive integer, got {frames}")
    if not fps > 0:
        raise InputError(f"fps: must be positive, got {fps}")
    if not height > 0:
        raise InputError(f"height: must be positive, got {height}")


# --------------------------------------------------------------------------------------------
# Procedural motions
# --------------------------------------------------------------------------------------------

def walk(frames: int = 60, fps: float = 30.0, height: float = 1.75, speed: float | None = None,
         cycle: float = 1.1) -> Motion:
    """A procedural walk along -Y (the direction the body faces).

    Parameters
    ----------
    frames, fps, height
        Length, rate and body height H.
    speed : float, optional
        Metres per second (default 0.69 H per second, 1.2 m/s for 1.75 m); 0 walks in place.
    cycle : float
        Seconds per gait cycle (two steps).
    """
    _check_count(frames, fps, height)
    speed = 0.69 * height if speed is None else float(speed)
    t = np.arange(frames) / fps
    phase = 2 * np.pi * t / cycle
    rest = rest_pose(height, abduction=7.0)
    local = {}
    for side, off in (("L", 0.0), ("R", np.pi)):
        ph = phase + off
        hip = 24.0 * np.sin(ph) + 4.0
        swing = np.clip(np.cos(ph + 0.05 * np.pi), 0, None)  # > 0 while the leg swings
        knee = 5.0 + 58.0 * swing ** 2 + 10.0 * np.clip(np.cos(ph - 0.65 * np.pi), 0, None) ** 4
        # stance: the foot stays flat (the ankle cancels the shin's pitch); swing: toes up
        dorsi = (knee - hip) * (1.0 - swing) + 10.0 * swing
        local[f"thigh.{side}"] = _rot("x", -hip)
        local[f"shin.{side}"] = _rot("x", knee)
        local[f"foot.{side}"] = _rot("x", -dorsi)
        local[f"upper_arm.{side}"] = _rot("x", 18.0 * np.sin(ph))
        local[f"forearm.{side}"] = _rot("x", -(18.0 - 10.0 * np.sin(ph)))
    local["hips"] = _rot("z", 5.0 * np.sin(phase))
    local["spine"] = _rot("z", -3.0 * np.sin(phase))
    local["chest"] = _rot("z", -3.0 * np.sin(phase))
    root = np.tile(rest[J["hips"]], (frames, 1))
    root[:, 1] -= speed * t
    root[:, 0] += 0.012 * height * np.sin(phase)
    pos = _centre(_ground(pose_fk(rest, local, root), height))
    return Motion("walk", pos, fps, height, "procedural:walk",
                  dict(frames=frames, fps=fps, height=height, speed=speed, cycle=cycle))


def arm_swing(frames: int = 90, fps: float = 30.0, height: float = 1.75,
              amplitude: float = 90.0) -> Motion:
    """Large arm swings: first forward/back in opposition, then both arms up to the side.

    The first half swings the arms in the sagittal plane (forward up to ``amplitude``
    degrees, back to half of it); the second half raises both arms sideways to ``amplitude``
    degrees from the body and lowers them. The legs stand.
    """
    _check_count(frames, fps, height)
    rest0 = 8.0
    rest = rest_pose(height, abduction=rest0)
    u = np.arange(frames) / max(frames - 1, 1)
    first = u < 0.5
    s = np.sin(2 * np.pi * np.clip(u / 0.5, 0, 1))
    flex_l = np.where(first, np.where(s > 0, amplitude * s, 0.5 * amplitude * s), 0.0)
    flex_r = np.where(first, np.where(-s > 0, -amplitude * s, -0.5 * amplitude * s), 0.0)
    abd = np.where(first, 0.0,
                   (amplitude - rest0) * np.sin(np.pi * np.clip((u - 0.5) / 0.5, 0, 1)) ** 2)
    local = {}
    for side, flex, sign in (("L", flex_l, -1.0), ("R", flex_r, 1.0)):
        local[f"upper_arm.{side}"] = np.einsum("fij,fjk->fik", _rot("y", sign * abd),
                                               _rot("x", -flex))
        local[f"forearm.{side}"] = _rot("x", np.full(frames, -10.0))
    local["spine"] = _rot("z", 6.0 * (flex_l - flex_r) / (1.5 * amplitude))
    root = np.tile(rest[J["hips"]], (frames, 1))
    pos = _centre(_ground(pose_fk(rest, local, root), height))
    return Motion("arm_swing", pos, fps, height, "procedural:arm_swing",
                  dict(frames=frames, fps=fps, height=height, amplitude=amplitude))


def two_bone_ik(shoulder, target, l1: float, l2: float, pole):
    """Analytic two-bone IK: elbow and reached wrist (F, 3) for a target and a pole direction.

    The wrist lands on ``target`` when it is within reach (``|l1 - l2| < d < l1 + l2``),
    otherwise on the nearest reachable point of the line to it; the elbow bends towards
    ``pole``.
    """
    shoulder, target, pole = (np.atleast_2d(np.asarray(x, dtype=float))
                              for x in (shoulder, target, pole))
    d_vec = target - shoulder
    d = np.linalg.norm(d_vec, axis=1)
    u = d_vec / np.maximum(d, 1e-12)[:, None]
    d = np.clip(d, abs(l1 - l2) * 1.0001 + 1e-9, (l1 + l2) * 0.9999)
    n = pole - np.sum(pole * u, axis=1, keepdims=True) * u
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cos_a = np.clip((l1 ** 2 + d ** 2 - l2 ** 2) / (2 * l1 * d), -1.0, 1.0)
    elbow = shoulder + l1 * (cos_a[:, None] * u + np.sqrt(1 - cos_a ** 2)[:, None] * n)
    wrist = shoulder + d[:, None] * u
    return elbow, wrist


def _keyframes(u, times, values):
    """Smooth-step interpolation of key values (K, ...) at key times (K,) for u (F,)."""
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    k = np.clip(np.searchsorted(times, u, side="right") - 1, 0, len(times) - 2)
    span = np.maximum(times[k + 1] - times[k], 1e-12)
    s = np.clip((u - times[k]) / span, 0.0, 1.0)
    s = s * s * (3 - 2 * s)
    shape = (-1,) + (1,) * (values.ndim - 1)
    return values[k] * (1 - s).reshape(shape) + values[k + 1] * s.reshape(shape)


def self_contact(frames: int = 90, fps: float = 30.0, height: float = 1.75) -> Motion:
    """Hands go to the hips, stay, go up to touch the head, stay, and come back down.

    The wrists follow smoothly interpolated targets and the arms are solved by analytic
    two-bone IK (:func:`two_bone_ik`); the bone lengths stay those of the rest pose. The
    frames where the hands touch the body are contact frames of the ground truth.
    """
    _check_count(frames, fps, height)
    H = height
    rest = rest_pose(H, abduction=8.0)
    u = np.arange(frames) / max(frames - 1, 1)
    times = [0.0, 0.05, 0.17, 0.31, 0.37, 0.44, 0.52, 0.66, 0.74, 0.81, 0.93, 1.0]
    pos = np.repeat(rest[None], frames, axis=0)
    for side, sx in (("L", 1.0), ("R", -1.0)):
        S = rest[J[f"upper_arm.{side}"]]
        W0 = rest[J[f"hand.{side}"]]
        h0 = (rest[J[f"hand.{side}_end"]] - W0) / np.linalg.norm(rest[J[f"hand.{side}_end"]] - W0)
        m = np.array([sx, 1.0, 1.0])
        w_hip = np.array([0.100, 0.0, 0.63]) * H * m
        h_hip = np.array([0.05, 0.0, -1.0]) * m
        w_side = np.array([0.30, -0.10, 0.62]) * H * m
        h_side = np.array([0.6, -0.2, -0.6]) * m
        w_up = np.array([0.28, -0.10, 0.98]) * H * m
        h_up = np.array([0.3, -0.2, 1.0]) * m
        # on the upper side of the head: the hand's axis tangent to the head sphere 60 deg
        # from its top, a little inside the sum of the radii
        c_head = rest[J["head_end"]] - 0.05 * H * np.array([0, 0, 1.0])
        n_head = np.array([np.sin(np.radians(60)), 0.0, np.cos(np.radians(60))])
        t_head = np.array([-n_head[2], 0.0, n_head[0]])
        w_head = (c_head + H * (0.061 * n_head - 0.054 * t_head)) * m
        h_head = t_head * m
        p_rest = np.array([0.3, 1.0, 0.0]) * m
        p_hip = np.array([1.0, 0.5, 0.0]) * m
        p_side = np.array([0.5, 0.5, -1.0]) * m
        p_up = np.array([0.6, 0.2, -1.0]) * m
        p_head = np.array([1.0, -0.15, 0.3]) * m
        keys_w = [W0, W0, w_hip, w_hip, w_side, w_up, w_head, w_head, w_up, w_side, W0, W0]
        keys_h = [h0, h0, h_hip, h_hip, h_side, h_up, h_head, h_head, h_up, h_side, h0, h0]
        keys_p = [p_rest, p_rest, p_hip, p_hip, p_side, p_up, p_head, p_head, p_up, p_side,
                  p_rest, p_rest]
        target = _keyframes(u, times, keys_w)
        hand = _keyframes(u, times, keys_h)
        hand /= np.linalg.norm(hand, axis=1, keepdims=True)
        pole = _keyframes(u, times, keys_p)
        l1 = np.linalg.norm(rest[J[f"forearm.{side}"]] - S)
        l2 = np.linalg.norm(rest[J[f"hand.{side}"]] - rest[J[f"forearm.{side}"]])
        l3 = np.linalg.norm(rest[J[f"hand.{side}_end"]] - W0)
        # keep the elbow's inner angle >= 40 degrees: push targets closer than that reach
        # radially away from the shoulder
        d_min = math.sqrt(l1 * l1 + l2 * l2 - 2 * l1 * l2 * math.cos(math.radians(40.0)))
        rel = target - S
        dist = np.linalg.norm(rel, axis=1, keepdims=True)
        target = S + rel * np.maximum(dist, d_min) / np.maximum(dist, 1e-12)
        elbow, wrist = two_bone_ik(np.tile(S, (frames, 1)), target, l1, l2, pole)
        pos[:, J[f"forearm.{side}"]] = elbow
        pos[:, J[f"hand.{side}"]] = wrist
        pos[:, J[f"hand.{side}_end"]] = wrist + l3 * hand
    pos = _centre(pos)
    return Motion("self_contact", pos, fps, height, "procedural:self_contact",
                  dict(frames=frames, fps=fps, height=height))


PROCEDURAL = {"walk": walk, "arm_swing": arm_swing, "self_contact": self_contact}


# --------------------------------------------------------------------------------------------
# BVH motions
# --------------------------------------------------------------------------------------------

def bvh_scale(bvh, limb_map, height: float) -> float:
    """Scale from BVH units to metres that makes the skeleton's standing height ``height``.

    The standing pose is the BVH rest pose with each leg straightened vertically below its
    hip joint (thigh and shin lengths kept, the foot's rest offsets from the ankle kept); its
    height is the head top minus the lowest sole point of the body model (heel, ball and toe
    spheres, whose radii scale with ``height``). The scale is the fixed point of
    ``s <- s * height / standing_height(s)``.
    """
    from .body import standing_height
    from .bvh import rest_positions, y_up_to_z_up
    rest = limb_map.positions(y_up_to_z_up(rest_positions(bvh)))
    for s in ("L", "R"):
        hip, knee, ankle = (J[f"{n}.{s}"] for n in ("thigh", "shin", "foot"))
        l1 = np.linalg.norm(rest[knee] - rest[hip])
        l2 = np.linalg.norm(rest[ankle] - rest[knee])
        new_ankle = rest[hip] - (0.0, 0.0, l1 + l2)
        for k in (J[f"toe.{s}"], J[f"toe.{s}_end"]):
            rest[k] += new_ankle - rest[ankle]
        rest[knee] = rest[hip] - (0.0, 0.0, l1)
        rest[ankle] = new_ankle
    units = rest[J["head_end"], 2] - min(rest[J["foot.L"], 2], rest[J["foot.R"], 2])
    if not units > 0:
        raise InputError(f"{bvh.source}: the rest pose has no height (head below the feet)")
    scale = (1.0 - ANKLE_HEIGHT) * height / units
    for _ in range(20):
        h = standing_height(rest * scale, height)
        scale *= height / h
        if abs(h - height) < 1e-9 * height:
            break
    return float(scale)


def bvh_motion(path, height: float = 1.75, stride: int = 4, start: int | None = None,
               count: int | None = None) -> Motion:
    """A BVH clip mapped onto the canonical skeleton (Z-up metres, floor at z = 0).

    Parameters
    ----------
    path : str or Path
        BVH file (any channel order; see :mod:`core.synthetic.bvh`).
    height : float
        Standing height H of the subject in its rest pose after scaling.
    stride : int
        Take every ``stride``-th BVH frame (default 4: 30 fps from 120 fps).
    start : int, optional
        First BVH frame, 0-based (default 0).
    count : int, optional
        Number of output frames (default: to the end of the clip).

    The floor is the 2nd percentile over the whole clip of each frame's lowest sole point
    (heel, ball and toe spheres of the body model), so a few outlier frames do not lift or
    sink it; the clip's mean root XY (over the selected frames) is put at the origin.
    """
    from .bvh import forward_kinematics, map_limbs, read_bvh, y_up_to_z_up
    if not height > 0:
        raise InputError(f"height: must be positive, got {height}")
    if int(stride) != stride or stride < 1:
        raise InputError(f"stride: must be a positive integer, got {stride}")
    bvh = read_bvh(path)
    lm = map_limbs(bvh)
    start = 0 if start is None else int(start)
    if not 0 <= start < bvh.frame_count:
        raise InputError(f"{path}: start frame {start} is outside the clip's "
                         f"{bvh.frame_count} frames")
    sel = np.arange(start, bvh.frame_count, int(stride))
    if count is not None:
        if count < 1:
            raise InputError(f"count: must be positive, got {count}")
        sel = sel[:int(count)]
    scale = bvh_scale(bvh, lm, height)
    fk, _ = forward_kinematics(bvh)
    allpos = lm.positions(y_up_to_z_up(fk)) * scale
    floor = float(np.percentile(sole_heights(allpos, height), 2.0))
    pos = allpos[sel]
    pos[..., 2] -= floor
    pos = _centre(pos)
    fps = bvh.fps / stride
    if abs(fps - round(fps)) < 1e-3 * fps:  # 1/.0083333 s -> 30, not 30.00012
        fps = float(round(fps))
    return Motion("bvh", pos, fps, height, str(path),
                  dict(height=height, stride=int(stride), start=start, frames=len(sel),
                       source_fps=round(bvh.fps, 6), scale=scale,
                       mapping={k: bvh.names[v] for k, v in lm.index.items()}))


# --------------------------------------------------------------------------------------------
# Capture generation
# --------------------------------------------------------------------------------------------

@dataclass
class CaptureSummary:
    """What :func:`write_capture` wrote."""

    out_dir: Path
    frames: list
    vertices: list
    contact_frames: list
    voxel: float
    height: float
    cameras: int
    seconds: float
    watertight: bool

    def __str__(self):
        v = np.asarray(self.vertices)
        return (f"{self.out_dir}: {len(self.frames)} frames (H {self.height:.3f} m, voxel "
                f"{self.voxel * 1000:.1f} mm), {int(v.min())}-{int(v.max())} vertices per mesh"
                f"{', all watertight' if self.watertight else ', NOT all watertight'}, "
                f"{len(self.contact_frames)} contact frames, {self.cameras} cameras, "
                f"{self.seconds:.1f} s")


def _frame_job(job):
    """Worker: mesh (and silhouettes) of one frame; returns its counts and contact flag."""
    body = Body(job["height"], job["voxel"], job["blend"])
    pose = job["pose"]
    mesh = body.mesh(pose, source=f"frame {job['frame']}")
    mesh.export(job["mesh_path"])
    if job["cameras"]:
        from ..capture.silhouette import render_silhouette, write_silhouette_png
        for cam in job["cameras"]:
            mask = render_silhouette(cam, mesh.vertices, mesh.faces)
            write_silhouette_png(Path(job["mv_dir"]) / cam.name / f"{job['frame']:04d}.png", mask)
    pairs = body.contact_pairs(pose)
    return dict(frame=job["frame"], vertices=len(mesh.vertices), faces=len(mesh.faces),
                watertight=bool(mesh.is_watertight), contact=bool(pairs),
                pairs=[list(p) for p in pairs], euler=int(mesh.euler_number))


def _pool(jobs):
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)


def _clear(out: Path):
    for p in (out / "meshes").glob("frame_*.ply"):
        p.unlink()
    mv = out / "multiview"
    if mv.is_dir():
        for d in mv.glob("cam*"):
            if d.is_dir():
                for p in d.glob("*.png"):
                    p.unlink()


def write_capture(out_dir, motion: Motion, voxel: float | None = None, cameras: int = 0,
                  image_size: int = 320, jobs: int = 1, progress=None) -> CaptureSummary:
    """Write a synthetic capture of a motion: meshes, ground truth, optional silhouettes.

    Parameters
    ----------
    out_dir : str or Path
        Created if missing; earlier ``meshes/frame_*.ply`` and ``multiview/cam*/*.png`` in it
        are replaced.
    motion : Motion
    voxel : float, optional
        Grid pitch of the body's distance field (default H / 128). Also the contact distance.
    cameras : int
        Number of ring cameras (:func:`core.capture.cameras.ring_rig`) for ``multiview/``; 0 for none.
    image_size : int
        Silhouette width and height in pixels.
    jobs : int
        Worker processes (1: in this process).
    progress : callable, optional
        ``progress(done, total)`` after each frame.

    Besides the contract's fields, each ground-truth frame records ``contact_pairs`` (the
    segment pairs in contact, e.g. ``["hand.L", "pelvis"]``) and ``mesh_euler`` (the Euler
    number of its mesh: 2 for a sphere-like surface, lower once a touch closes a handle).

    Returns
    -------
    CaptureSummary
    """
    t0 = time.perf_counter()
    H = float(motion.height)
    body = Body(H, voxel)
    if cameras and (int(cameras) != cameras or cameras < 2):
        raise InputError(f"cameras: need 0 or at least 2 cameras, got {cameras}")
    if int(image_size) != image_size or image_size < 16:
        raise InputError(f"image_size: must be an integer of at least 16, got {image_size}")
    if int(jobs) != jobs or jobs < 1:
        raise InputError(f"jobs: must be a positive integer, got {jobs}")
    out = Path(out_dir)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    _clear(out)
    cams = []
    mv = out / "multiview"
    if cameras:
        from ..capture.cameras import ring_rig, write_cameras_json
        pos = motion.positions
        lo = pos.reshape(-1, 3).min(axis=0) - 0.12 * H
        hi = pos.reshape(-1, 3).max(axis=0) + 0.12 * H
        lo[2], hi[2] = min(lo[2], -0.02 * H), max(hi[2], 1.04 * H)
        volume = np.stack([lo, hi])
        centre = volume.mean(axis=0)
        radius = max(4.0 * H / 1.75, 1.6 * float(np.linalg.norm(hi - lo)))
        cams = ring_rig(n=int(cameras), center=centre, radius=radius, width=int(image_size),
                        height=int(image_size), volume=volume)
        mv.mkdir(exist_ok=True)
        for c in cams:
            (mv / c.name).mkdir(exist_ok=True)
        write_cameras_json(mv / "cameras.json", cams, volume=volume)
    job_list = [dict(height=H, voxel=body.voxel, blend=body.blend, pose=motion.positions[i],
                     frame=int(f), mesh_path=str(out / "meshes" / f"frame_{int(f):04d}.ply"),
                     cameras=cams, mv_dir=str(mv)) for i, f in enumerate(motion.frames)]
    results = []
    total = len(job_list)
    if jobs == 1 or total == 1:
        for job in job_list:
            results.append(_frame_job(job))
            if progress:
                progress(len(results), total)
    else:
        with _pool(int(jobs)) as pool:
            for r in pool.map(_frame_job, job_list, chunksize=1):
                results.append(r)
                if progress:
                    progress(len(results), total)
    frames_doc = []
    for i, (f, r) in enumerate(zip(motion.frames, results)):
        pose = motion.positions[i]
        ext = body.extremities(pose)
        frames_doc.append({"frame": int(f),
                           "positions": np.round(pose[:len(SCORED)], 6).tolist(),
                           "contact": bool(r["contact"]),
                           "contact_pairs": r["pairs"], "mesh_euler": r["euler"],
                           "extremities": {k: np.round(v, 6).tolist() for k, v in ext.items()}})
    params = {"height": H, "voxel": body.voxel, "blend": body.blend, "fps": motion.fps,
              "stride": motion.parameters.get("stride", 1), "cameras": int(cameras),
              "image_size": int(image_size), "motion": motion.name, "source": motion.source,
              "frame_count": total, "motion_parameters": jsonable(motion.parameters)}
    doc = {"format": FORMAT, "version": VERSION, "height": H, "up": "Z", "units": "m",
           "joints": [{"name": n, "parent": p} for n, p in zip(SCORED, SCORED_PARENTS)],
           "parameters": params, "frames": frames_doc}
    path = out / "ground_truth.json"
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    return CaptureSummary(out_dir=out, frames=list(motion.frames),
                          vertices=[r["vertices"] for r in results],
                          contact_frames=[r["frame"] for r in results if r["contact"]],
                          voxel=body.voxel, height=H, cameras=int(cameras),
                          seconds=time.perf_counter() - t0,
                          watertight=all(r["watertight"] for r in results))


def demo_capture(out_dir, cameras: int = 0, jobs: int = 1, progress=None,
                 frames: int = 60) -> CaptureSummary:
    """The built-in demo: the procedural walk (60 frames) at default settings."""
    return write_capture(out_dir, walk(frames=frames), cameras=cameras, jobs=jobs,
                         progress=progress)


def motion_result(motion: Motion):
    """The motion's whole canonical skeleton (clavicles and toe tips included) as a result.

    The joints are ordered parents first, as the result contract asks; this is the skeleton a
    perfect extraction would give (used to check the rig writers on real proportions).
    """
    from ..formats.result import KinematicResult
    order, placed = [], set()
    while len(order) < len(JOINTS):
        for j, parent in enumerate(FK_PARENTS):
            if j not in placed and (parent is None or J[parent] in placed):
                order.append(j)
                placed.add(j)
    new = {j: k for k, j in enumerate(order)}
    parents = [-1 if FK_PARENTS[j] is None else new[J[FK_PARENTS[j]]] for j in order]
    return KinematicResult(frames=list(motion.frames), joint_names=[JOINTS[j] for j in order],
                           parents=parents, positions=motion.positions[:, order],
                           intervals=[{"start": motion.frames[0], "end": motion.frames[-1],
                                       "coherent": True}])


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    """``python -m core.synthetic OUT_DIR [options]``: write a synthetic capture.

    Exit status 0, or 2 with a one-line message for bad input (DESIGN.md, "Batch command").
    """
    import argparse
    import sys
    ap = argparse.ArgumentParser(prog="python -m core.synthetic",
                                 description="Write a synthetic capture with ground truth.")
    ap.add_argument("out_dir")
    ap.add_argument("--motion", choices=sorted(PROCEDURAL), default="walk")
    ap.add_argument("--bvh", help="pose the body by this BVH clip instead")
    ap.add_argument("--frames", type=int, help="frame count (procedural default: the "
                    "motion's; BVH default: to the end of the clip)")
    ap.add_argument("--fps", type=float, default=30.0, help="procedural motions only")
    ap.add_argument("--height", type=float, default=1.75)
    ap.add_argument("--stride", type=int, default=4, help="BVH frames per output frame")
    ap.add_argument("--start", type=int, default=None, help="first BVH frame (0-based)")
    ap.add_argument("--voxel", type=float, default=None)
    ap.add_argument("--cameras", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=320)
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args(argv)
    try:
        if args.bvh:
            motion = bvh_motion(args.bvh, height=args.height, stride=args.stride,
                                start=args.start, count=args.frames)
        else:
            kw = dict(fps=args.fps, height=args.height)
            if args.frames is not None:
                kw["frames"] = args.frames
            motion = PROCEDURAL[args.motion](**kw)
        summary = write_capture(args.out_dir, motion, voxel=args.voxel, cameras=args.cameras,
                                image_size=args.image_size, jobs=args.jobs)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

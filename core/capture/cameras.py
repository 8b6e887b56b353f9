"""Calibrated pinhole cameras of a multi-view capture (paper step 1, the input of the visual hull).

The paper (Sec. 3, "Experiments") acquires its time-series visual hull from 15 virtual cameras
circling a CG body. This module is the camera model of that set-up in the OpenCV convention of
DESIGN.md ("Multi-view capture directory"):

- a world point ``X`` maps to camera coordinates ``x = R X + t``;
- its pixel is ``(u, v) = (K x)[:2] / (K x)[2]``, ``u`` to the right, ``v`` down;
- pixel row ``i``, column ``j`` has its centre at ``(j + 0.5, i + 0.5)``, i.e. it covers
  ``j <= u < j + 1``, ``i <= v < i + 1``.

It also reads and writes ``cameras.json`` (with validation that names the file and camera) and
builds the ring rig of the paper's experiment (:func:`ring_rig`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

#: Half extents (metres) of the capture volume every camera of :func:`ring_rig` sees:
#: 2 m x 2 m x 2.1 m around the rig's centre.
RING_VOLUME_HALF = (1.0, 1.0, 1.05)


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera (OpenCV convention, see the module docstring).

    Parameters
    ----------
    name : str
        Camera name; also the name of its image folder in a capture directory.
    K : (3, 3) array
        Intrinsics (non-singular).
    R : (3, 3) array
        World-to-camera rotation.
    t : (3,) array
        World-to-camera translation: ``x = R X + t``.
    width, height : int
        Image size in pixels.
    """

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        object.__setattr__(self, "K", np.array(self.K, dtype=float).reshape(3, 3))
        object.__setattr__(self, "R", np.array(self.R, dtype=float).reshape(3, 3))
        object.__setattr__(self, "t", np.array(self.t, dtype=float).reshape(3))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for a in (self.K, self.R, self.t):
            a.flags.writeable = False

    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """The (3, 4) projection matrix ``K [R | t]``."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction (the camera's +z axis) in world coordinates."""
        return self.R[2].copy()

    def to_camera(self, X) -> np.ndarray:
        """Camera coordinates ``R X + t`` of world points ``X`` (N, 3) -> (N, 3)."""
        X = np.asarray(X, dtype=float).reshape(-1, 3)
        return X @ self.R.T + self.t

    def depth(self, X) -> np.ndarray:
        """Depth (camera z) of world points ``X`` (N, 3) -> (N,); positive in front."""
        X = np.asarray(X, dtype=float).reshape(-1, 3)
        return X @ self.R[2] + self.t[2]

    def project(self, X) -> np.ndarray:
        """Pixel coordinates ``(u, v)`` of world points ``X`` (N, 3) -> (N, 2).

        Points at or behind the camera plane give non-finite or mirrored values; check
        :meth:`depth` first where that can happen.
        """
        x = self.to_camera(X) @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return x[:, :2] / x[:, 2:3]

    def pixel_of(self, X):
        """Pixel row ``i`` and column ``j`` holding the projection of ``X`` and whether it is
        in the image and in front of the camera: ``(i, j, valid)``, each (N,)."""
        X = np.asarray(X, dtype=float).reshape(-1, 3)
        uv = self.project(X)
        with np.errstate(invalid="ignore"):
            valid = ((self.depth(X) > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < self.width)
                     & (uv[:, 1] >= 0) & (uv[:, 1] < self.height))
        ij = np.zeros((len(X), 2), dtype=np.int64)
        ij[valid] = np.floor(uv[valid, ::-1]).astype(np.int64)
        return ij[:, 0], ij[:, 1], valid

    def to_dict(self) -> dict:
        """The camera as a ``cameras.json`` entry."""
        return {"name": self.name, "K": self.K.tolist(), "R": self.R.tolist(),
                "t": self.t.tolist(), "width": self.width, "height": self.height}

    def __repr__(self) -> str:
        c = self.center
        return (f"Camera({self.name!r}, {self.width}x{self.height}, "
                f"f={self.K[0, 0]:.1f}, center=({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}))")


class CameraRig(list):
    """A list of :class:`Camera` with the capture ``volume`` ((2, 3) min/max or None) of
    ``cameras.json``; returned by :func:`read_cameras_json`."""

    def __init__(self, cameras=(), volume=None):
        super().__init__(cameras)
        self.volume = None if volume is None else np.asarray(volume, dtype=float).reshape(2, 3)


def look_at(name: str, eye, target, up=(0.0, 0.0, 1.0), focal_px: float | None = None,
            fov: float | None = None, width: int = 320, height: int = 320) -> Camera:
    """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

    Parameters
    ----------
    name : str
    eye, target, up : 3-vectors
        World positions and the world direction that appears up (towards -v) in the image.
        When the view is parallel to ``up`` another axis is used.
    focal_px : float, optional
        Focal length in pixels (``fx = fy``).
    fov : float, optional
        Horizontal field of view in degrees (used when ``focal_px`` is not given; default 50).
    width, height : int
        Image size; the principal point is the image centre ``(width / 2, height / 2)``.
    """
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    n = np.linalg.norm(z)
    if n == 0:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    up = np.asarray(up, dtype=float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9 * max(np.linalg.norm(up), 1.0):
        for alt in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)):
            x = np.cross(z, alt)
            if np.linalg.norm(x) > 1e-6:
                break
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down in the image
    R = np.stack([x, y, z])
    if focal_px is None:
        fov = 50.0 if fov is None else float(fov)
        focal_px = 0.5 * width / math.tan(math.radians(fov) / 2)
    K = np.array([[focal_px, 0.0, width / 2.0], [0.0, focal_px, height / 2.0], [0.0, 0.0, 1.0]])
    return Camera(name, K, R, -R @ eye, width, height)


def ring_volume(center=(0.0, 0.0, 0.9)) -> np.ndarray:
    """The (2, 3) min/max corners of the 2 m x 2 m x 2.1 m volume :func:`ring_rig` sees."""
    c = np.asarray(center, dtype=float)
    h = np.asarray(RING_VOLUME_HALF)
    return np.stack([c - h, c + h])


def ring_rig(n: int = 15, center=(0.0, 0.0, 0.9), radius: float = 4.0, width: int = 320,
             height: int = 320, elevations=(0.0, 15.0, 30.0), volume=None, margin: float = 0.97,
             prefix: str = "cam") -> list[Camera]:
    """``n`` cameras on a ring around ``center``, all seeing the whole capture volume.

    The paper's experiment shoots its CG scene with 15 virtual cameras circling the body.
    Camera ``k`` sits at azimuth ``360 k / n`` degrees (starting on -Y, in front of a body
    facing -Y) and elevation ``elevations[k % len(elevations)]`` degrees, at distance
    ``radius`` from ``center``, looking at ``center`` with Z up. One focal length serves every
    camera: the largest for which the corners of ``volume`` (default :func:`ring_volume`, 2 m x
    2 m x 2.1 m) project inside every image, within ``margin`` of its half-size.

    Returns
    -------
    list of Camera
        Named ``cam00``, ``cam01``, ...
    """
    if n < 2:
        raise ValueError("ring_rig: need at least 2 cameras")
    center = np.asarray(center, dtype=float)
    volume = ring_volume(center) if volume is None else np.asarray(volume, float).reshape(2, 3)
    elevations = np.atleast_1d(np.asarray(elevations, dtype=float))
    corners = np.array([[volume[i, 0], volume[j, 1], volume[k, 2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    placed = []
    for k in range(n):
        az = 2 * math.pi * k / n - math.pi / 2
        el = math.radians(elevations[k % len(elevations)])
        eye = center + radius * np.array([math.cos(el) * math.cos(az),
                                          math.cos(el) * math.sin(az), math.sin(el)])
        placed.append(look_at(f"{prefix}{k:02d}", eye, center, focal_px=1.0,
                              width=width, height=height))
    focal = np.inf
    for cam in placed:
        x = cam.to_camera(corners)
        if np.any(x[:, 2] <= 0):
            raise ValueError("ring_rig: the radius puts cameras inside the capture volume")
        tx, ty = np.abs(x[:, 0] / x[:, 2]).max(), np.abs(x[:, 1] / x[:, 2]).max()
        focal = min(focal, margin * width / 2 / tx, margin * height / 2 / ty)
    return [look_at(c.name, c.center, center, focal_px=focal, width=width, height=height)
            for c in placed]


def write_cameras_json(path, cameras, volume=None) -> None:
    """Write ``cameras.json`` (DESIGN.md contract) atomically.

    Parameters
    ----------
    path : str or Path
    cameras : sequence of Camera
    volume : (2, 3) array-like, optional
        Min and max corners of the capture volume, written as ``{"min": ..., "max": ...}``.
        Defaults to ``cameras.volume`` when ``cameras`` is a :class:`CameraRig`.
    """
    if volume is None:
        volume = getattr(cameras, "volume", None)
    doc = {"convention": "opencv", "cameras": [c.to_dict() for c in cameras]}
    if volume is not None:
        v = np.asarray(volume, dtype=float).reshape(2, 3)
        doc["volume"] = {"min": v[0].tolist(), "max": v[1].tolist()}
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def _matrix(value, shape, where, key):
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {key} is not a numeric array") from None
    if a.shape != shape:
        raise InputError(f"{where}: {key} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {key} has non-finite values")
    return a


def read_cameras_json(path) -> CameraRig:
    """Read and validate ``cameras.json``.

    Returns
    -------
    CameraRig
        The cameras in file order (a list) with ``.volume`` ((2, 3) or None).

    Raises
    ------
    InputError
        One line naming the file (and camera) for: a missing or unparsable file, a convention
        other than ``opencv``, a camera without K, R or t, wrong shapes, a singular K, an R that
        is not a rotation, a bad image size, duplicate names, fewer than 2 cameras, or a bad
        volume.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file (a multi-view capture needs cameras.json)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: cannot parse JSON ({str(e).splitlines()[0]})") from None
    if isinstance(doc, list):
        doc = {"cameras": doc}
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), list):
        raise InputError(f"{path}: expected an object with a \"cameras\" list")
    convention = str(doc.get("convention", "opencv")).lower()
    if convention != "opencv":
        raise InputError(f"{path}: convention {doc.get('convention')!r} is not supported "
                         "(only \"opencv\")")
    cams, names = [], set()
    for k, entry in enumerate(doc["cameras"]):
        if not isinstance(entry, dict):
            raise InputError(f"{path}: camera #{k} is not an object")
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise InputError(f"{path}: camera #{k} has no name")
        where = f"{path}: camera {name!r}"
        if name in names:
            raise InputError(f"{where}: duplicate camera name")
        names.add(name)
        for key in ("K", "R", "t", "width", "height"):
            if key not in entry:
                raise InputError(f"{where}: missing {key}")
        K = _matrix(entry["K"], (3, 3), where, "K")
        R = _matrix(entry["R"], (3, 3), where, "R")
        t = _matrix(entry["t"], (3,), where, "t")
        scale = max(abs(K[0, 0]), abs(K[1, 1]), 1.0)
        if abs(np.linalg.det(K / scale)) < 1e-9 or K[0, 0] == 0 or K[1, 1] == 0:
            raise InputError(f"{where}: K is singular")
        if (np.abs(R @ R.T - np.eye(3)).max() > 1e-4) or np.linalg.det(R) < 0:
            raise InputError(f"{where}: R is not a rotation (orthonormal, det +1)")
        size = []
        for key in ("width", "height"):
            v = entry[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < 1:
                raise InputError(f"{where}: {key} must be a positive integer, got {v!r}")
            size.append(int(v))
        cams.append(Camera(name, K, R, t, *size))
    if len(cams) < 2:
        raise InputError(f"{path}: {len(cams)} camera(s); a visual hull needs at least 2")
    volume = doc.get("volume")
    if volume is not None:
        if not isinstance(volume, dict) or "min" not in volume or "max" not in volume:
            raise InputError(f"{path}: volume must be {{\"min\": [x,y,z], \"max\": [x,y,z]}}")
        lo = _matrix(volume["min"], (3,), f"{path}: volume", "min")
        hi = _matrix(volume["max"], (3,), f"{path}: volume", "max")
        if np.any(hi <= lo):
            raise InputError(f"{path}: volume max must exceed min on every axis")
        volume = np.stack([lo, hi])
    return CameraRig(cams, volume)

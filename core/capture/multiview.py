"""Multi-view captures: calibrated silhouettes in, one visual-hull surface per frame out
(paper steps 1-2: "acquire time series visual hull [2] from multi-viewpoint video", then
marching cubes).

A capture directory follows DESIGN.md ("Multi-view capture directory")::

    cameras.json              OpenCV cameras (core.capture.cameras), optional "volume"
    cam00/0001.png ...        one folder per camera, named as in cameras.json
    cam01/0001.png ...        frame number = last run of digits of the image name

:class:`MultiViewCapture` has the capture protocol of ``core.capture.meshes`` (``frames``,
``name(i)``, ``fingerprint(i)``, ``load(i)`` with ``i`` the index into ``frames``). It checks the
directory when opened (cameras, folders, that every camera has every frame) and reads images
lazily, one frame at a time, when ``load`` carves that frame. It holds only paths, cameras and
parameters, so it pickles cheaply into a (spawn) process pool.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .cameras import read_cameras_json
from .limits import Limits, check_voxels
# frame_number: the last run of digits of a file name (DESIGN.md)
from .meshes import frame_number, parse_frames, select_frames
from ..errors import InputError
from .silhouette import load_image, silhouette_from_array
from .hull_topology import cut_handles
from .visual_hull import carve, cone_volume, decimate_hull, grid_for_volume, hull_mesh

#: A silhouette covering this share of its image is the whole frame, not a body: a visual hull
#: needs the body inside every view, and a body seen whole leaves background around it (the
#: synthetic and Blender-rendered captures cover 2-15 %).
FULL_SILHOUETTE = 0.99
#: A hull filling this share of the capture volume is the volume itself, not a body (a body
#: fills a few per cent of its capture volume; 3 % in the synthetic captures).
FULL_HULL = 0.5

#: Image files a camera folder may hold (anything Pillow reads without plug-ins).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".tga")

def _list_frames(folder: Path) -> dict[int, Path]:
    """Frame number -> image path of a camera folder; an InputError for a duplicated number."""
    found: dict[int, Path] = {}
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        if not entry.is_file() or not entry.name.lower().endswith(IMAGE_EXTENSIONS):
            continue
        n = frame_number(entry.name)
        if n is None:
            continue  # e.g. a background plate kept beside the frames
        if n in found:
            raise InputError(f"{folder}: frame {n} twice ({found[n].name} and {entry.name})")
        found[n] = Path(entry.path)
    return found


class MultiViewCapture:
    """A multi-view silhouette capture read lazily frame by frame.

    Parameters
    ----------
    path : str or Path
        The capture directory (or its ``cameras.json``).
    threshold : float
        Grey-level threshold for images without alpha (alpha > 127 otherwise).
    backgrounds : str, Path or mapping, optional
        Per-camera background images for background difference: a directory holding one image
        per camera named after it (``cam00.png``), or a mapping camera name -> image path.
    background_threshold : float
        Colour difference (0-255) above which a pixel differs from its background.
    resolution : int
        Effective voxels along the capture volume's longest side.
    coarse : int
        Cells along that side at the first level of the coarse-to-fine carving.
    volume : (2, 3) array-like, optional
        Capture volume (min, max); default ``cameras.json``'s ``volume``, else the intersection
        of the cameras' view cones.
    frames : optional
        ``(first, last)`` tuple or ``"FIRST:LAST"`` (inclusive), or an iterable of frame
        numbers (as ``core.capture.meshes.open_capture``).
    up : "Z" or "Y"
        The cameras' world up axis; Y-up worlds are turned to ReebRig's Z-up.
    scale : float
        Multiplies the output coordinates (to metres).
    tight : bool
        Carve only the bounding box of each frame's silhouette cones (same result; the
        linear programs cost about as much as they save with 15 views, so off by default).
    cameras : sequence of Camera, optional
        Use these cameras instead of ``cameras.json`` (e.g. a Blender scene's).
    folders : mapping, optional
        Camera name -> image folder, instead of ``path / name``.
    vertex_budget : int or None
        Surfaces with more vertices are decimated to it (as mesh captures are; see
        ``core.capture.visual_hull.decimate_hull``); None keeps the marching-cubes surface.
    pitch : float, optional
        Voxel size (world units) instead of ``resolution``: the same detail whatever the
        volume's size (e.g. a long walk).
    opening : int, optional
        Iterations of a binary opening (6-connected) of the carved occupancy: removes webs
        thinner than the silhouettes can resolve, which make handles in fine hulls. Default:
        1 when the voxel is smaller than the pixel footprint at the volume's centre (about
        256^3 at 320 x 320 pixels), else 0.
    smooth : float
        Gaussian blur (standard deviation in voxels) of the occupancy before marching cubes.
        On the raw 0/1 grid every ambiguous face of marching cubes sits exactly at the 0.5
        level, and the arbitrary choices there make small spurious handles (genus 3-20 on a
        walking body), which the topology stage counts as loops; the default 0.4 removes them
        (genus 0) and keeps the volume (within 0.1 %). Larger values also smooth the voxel
        staircase but thin the limbs (0.7: volume -3 % at 128^3). 0: the raw surface. Used
        only with ``handles="keep"``.
    handles : {"cut", "keep"}
        ``"cut"`` (default): every handle of the carved hull is cut where it is thinnest
        (``core.capture.hull_topology.cut_handles``) and the surface is the 6-connected one
        of the repaired grid (``hull_mesh(connectivity=6)``), so it is a sphere
        topologically. On the corpus's 15-view walk (walk-average, no contact of the body)
        most frames had one to three handles: at H / 128 voxels phantom volume (webs the
        cones leave between limbs that pass close; the hull less its voxels outside the body
        had none), at the default 128 voxels along the 3.6 m walk also parts closer than a
        voxel (the body itself voxelised at that pitch had one or two). A real contact (a
        hand on the hip) is cut too, at the thinnest part of its loop. ``"keep"``: the carved
        grid as it is, blurred by ``smooth``.
    """

    def __init__(self, path, threshold: float = 127, backgrounds=None,
                 background_threshold: float = 30, resolution: int = 128, coarse: int = 16,
                 volume=None, frames=None, up: str = "Z", scale: float = 1.0,
                 tight: bool = False, cameras=None, folders=None,
                 vertex_budget: int | None = 20000, smooth: float = 0.4,
                 pitch: float | None = None, opening: int | None = None, limits=None,
                 handles: str = "cut"):
        self.limits = limits if limits is not None else Limits()
        path = Path(path)
        if path.name == "cameras.json" and path.is_file():
            path = path.parent
        if not path.is_dir() and cameras is None:
            raise InputError(f"{path}: no such directory (a multi-view capture is a directory "
                             "with cameras.json and one image folder per camera)")
        self.path = path
        if cameras is None:
            rig = read_cameras_json(path / "cameras.json")
            cameras, json_volume = list(rig), rig.volume
        else:
            cameras, json_volume = list(cameras), getattr(cameras, "volume", None)
            if len(cameras) < 2:
                raise InputError(f"{path}: {len(cameras)} camera(s); a visual hull needs at "
                                 "least 2")
        self.cameras = cameras
        self.threshold = float(threshold)
        self.background_threshold = float(background_threshold)
        self.resolution = int(resolution)
        self.coarse = int(coarse)
        self.tight = bool(tight)
        self.vertex_budget = None if vertex_budget is None else int(vertex_budget)
        self.smooth = float(smooth)
        if handles not in ("cut", "keep"):
            raise InputError(f"handles: \"cut\" or \"keep\", got {handles!r}")
        self.handles = handles
        self.pitch = None if pitch is None else float(pitch)
        self.opening = None if opening is None else int(opening)
        if self.pitch is not None and not self.pitch > 0:
            raise InputError(f"pitch: must be positive, got {pitch!r}")
        up = str(up).upper()
        if up not in ("Z", "Y"):
            raise InputError(f"--up: expected Z or Y, got {up!r}")
        self.up, self.scale = up, float(scale)
        if not self.scale > 0:
            raise InputError(f"--scale: must be positive, got {scale!r}")

        folders = dict(folders or {})
        self.folders = {c.name: Path(folders.get(c.name, path / c.name)) for c in cameras}
        listing = {}
        for cam in cameras:
            folder = self.folders[cam.name]
            if not folder.is_dir():
                raise InputError(f"{folder}: camera folder missing (camera {cam.name!r} of "
                                 f"{path / 'cameras.json'})")
            listing[cam.name] = _list_frames(folder)
        every = sorted(set().union(*(set(v) for v in listing.values())))
        if not every:
            raise InputError(f"{path}: no images with frame numbers in the camera folders")
        selected = select_frames(every, parse_frames(frames))
        if not selected:
            raise InputError(f"--frames: no frame of {path} in {frames!r} "
                             f"(it has {every[0]}..{every[-1]})")
        for cam in cameras:
            have = listing[cam.name]
            for n in selected:
                if n not in have:
                    other = next(c.name for c in cameras if n in listing[c.name])
                    raise InputError(f"{self.folders[cam.name]}: frame {n} missing "
                                     f"(camera {cam.name!r}; {other!r} has it)")
        self.frames = selected
        self._images = {cam.name: [listing[cam.name][n] for n in selected] for cam in cameras}

        self.backgrounds = self._background_paths(backgrounds)
        self._background_cache = {}

        if volume is None:
            volume = json_volume
        if volume is None:
            volume = cone_volume(cameras)
        self.volume = np.asarray(volume, dtype=float).reshape(2, 3)
        self.grid_dims = grid_for_volume(self.volume, self.resolution, self.pitch)[2]
        check_voxels(self.grid_dims, self.limits, str(path / "cameras.json"))
        self._cameras_digest = hashlib.sha1(json.dumps(
            [c.to_dict() for c in cameras], sort_keys=True).encode()).hexdigest()

    # -- construction helpers -------------------------------------------------------------
    def _background_paths(self, backgrounds):
        if backgrounds is None:
            return None
        if isinstance(backgrounds, (str, os.PathLike)):
            folder = Path(backgrounds)
            if not folder.is_dir():
                raise InputError(f"{folder}: background folder missing")
            found = {}
            for entry in sorted(os.scandir(folder), key=lambda e: e.name):
                stem, ext = os.path.splitext(entry.name)
                if entry.is_file() and ext.lower() in IMAGE_EXTENSIONS:
                    found.setdefault(stem, Path(entry.path))
            out = {}
            for cam in self.cameras:
                if cam.name not in found:
                    raise InputError(f"{folder}: no background image for camera {cam.name!r} "
                                     f"(expected {cam.name}.png or similar)")
                out[cam.name] = found[cam.name]
            return out
        out = {}
        for cam in self.cameras:
            if cam.name not in backgrounds:
                raise InputError(f"backgrounds: no background image for camera {cam.name!r}")
            p = Path(backgrounds[cam.name])
            if not p.is_file():
                raise InputError(f"{p}: no such file (background of camera {cam.name!r})")
            out[cam.name] = p
        return out

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_background_cache"] = {}
        return state

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return (f"MultiViewCapture({str(self.path)!r}, {len(self.cameras)} cameras, "
                f"{len(self.frames)} frames, resolution={self.resolution})")

    # -- the capture protocol -------------------------------------------------------------
    def name(self, i: int) -> str:
        """How frame index ``i`` is named in messages: the directory and the frame number."""
        return f"{self.path} frame {self.frames[i]}"

    def image_paths(self, i: int) -> list[Path]:
        """The images of frame index ``i``, in camera order."""
        return [self._images[c.name][i] for c in self.cameras]

    def fingerprint(self, i: int) -> str:
        """Cache key part of frame ``i``: its images (path, size, mtime), the cameras, the
        volume and every parameter that changes the surface."""
        h = hashlib.sha1()
        h.update(self._cameras_digest.encode())
        h.update(repr((self.threshold, self.background_threshold, self.resolution,
                       self.coarse, self.volume.round(9).tolist(), self.up, self.scale,
                       self.vertex_budget, self.smooth, self.pitch, self.opening,
                       self.handles, "hull-v2")).encode())
        paths = self.image_paths(i)
        if self.backgrounds:
            paths = paths + [self.backgrounds[c.name] for c in self.cameras]
        for p in paths:
            try:
                st = p.stat()
                h.update(f"{p}|{st.st_size}|{st.st_mtime_ns}".encode())
            except OSError:
                h.update(f"{p}|missing".encode())
        return h.hexdigest()

    def masks(self, i: int) -> list[np.ndarray]:
        """The silhouettes of frame index ``i`` (camera order), validated: the image exists,
        is readable, has its camera's size and some foreground."""
        out = []
        for cam, p in zip(self.cameras, self.image_paths(i)):
            arr, has_alpha = load_image(p)
            if arr.shape[:2] != (cam.height, cam.width):
                raise InputError(f"{p}: image is {arr.shape[1]}x{arr.shape[0]}, camera "
                                 f"{cam.name!r} is {cam.width}x{cam.height}")
            m = silhouette_from_array(arr, has_alpha, self.threshold, self._background(cam),
                                      self.background_threshold, source=str(p))
            if not m.any():
                raise InputError(f"{p}: empty silhouette (no foreground pixel; camera "
                                 f"{cam.name!r}, frame {self.frames[i]})")
            cover = float(m.mean())
            if cover >= FULL_SILHOUETTE:
                raise InputError(f"{p}: the silhouette covers {100 * cover:.0f}% of the image: "
                                 f"is the background removed? (camera {cam.name!r}, frame "
                                 f"{self.frames[i]})")
            out.append(m)
        return out

    def _background(self, cam):
        if not self.backgrounds:
            return None
        if cam.name not in self._background_cache:
            self._background_cache[cam.name] = load_image(self.backgrounds[cam.name])[0]
        return self._background_cache[cam.name]

    def carve(self, i: int, masks=None):
        """The visual hull of frame index ``i`` as a ``core.capture.visual_hull.VoxelHull`` in the
        cameras' world coordinates."""
        masks = self.masks(i) if masks is None else masks
        region = None
        if self.tight:
            try:
                region = cone_volume(self.cameras, masks, margin=0.0)
            except InputError:
                region = None  # let carving report the empty hull
        hull = carve(self.cameras, masks, self.volume, resolution=self.resolution,
                     coarse=self.coarse, region=region, pitch=self.pitch)
        fill = hull.count / float(np.prod(self.grid_dims))
        if fill >= FULL_HULL:
            raise InputError(f"{self.name(i)}: the visual hull fills {100 * fill:.0f}% of the "
                             "capture volume: are the backgrounds removed from the silhouettes?")
        iterations = self.opening_iterations(hull.pitch)
        if iterations and hull.grid.any():
            from scipy import ndimage
            pad = iterations + 1
            opened = ndimage.binary_opening(np.pad(hull.grid, pad), iterations=iterations)
            hull.grid = np.ascontiguousarray(opened[pad:-pad, pad:-pad, pad:-pad])
        return hull

    def pixel_footprint(self) -> float:
        """Mean size (world units) of a pixel at the capture volume's centre over the views."""
        centre = self.volume.mean(axis=0)
        return float(np.mean([c.depth(centre)[0] / np.sqrt(c.K[0, 0] * c.K[1, 1])
                              for c in self.cameras]))

    def opening_iterations(self, pitch: float) -> int:
        """The ``opening`` option, or its automatic value for voxels of size ``pitch``."""
        if self.opening is not None:
            return self.opening
        return 1 if pitch < self.pixel_footprint() else 0

    def load(self, i: int):
        """The visual-hull surface of frame index ``i``: a watertight ``trimesh.Trimesh``,
        Z-up, scaled by ``scale``, within the vertex budget. With ``handles="cut"`` its
        ``metadata["handles"]`` is the ``core.capture.hull_topology.HandleCut`` of the frame."""
        hull = self.carve(i)
        cut = None
        if self.handles == "cut":
            hull.grid, cut = cut_handles(hull.grid)
            mesh = hull_mesh(hull, source=self.name(i), connectivity=6)
        else:
            mesh = hull_mesh(hull, source=self.name(i), smooth=self.smooth)
        pieces = mesh.metadata.get("pieces", 1)
        if self.vertex_budget is not None:
            mesh = decimate_hull(mesh, self.vertex_budget)
        mesh.metadata["pieces"] = pieces
        if cut is not None:
            mesh.metadata["handles"] = cut
        if self.up == "Y":
            v = mesh.vertices
            mesh.vertices = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])
        if self.scale != 1.0:
            mesh.vertices = mesh.vertices * self.scale
        return mesh

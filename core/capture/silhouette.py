"""Silhouettes: the images the visual hull is carved from (paper step 1).

The paper's experiment renders a CG body from 15 virtual cameras and carves its visual hull
(Laurentini [2]) from the silhouettes. This module rasterises a triangle mesh's silhouette
exactly in the pixel convention of DESIGN.md (pixel row ``i``, column ``j`` is foreground when
its centre ``(j + 0.5, i + 0.5)`` lies inside, or on the edge of, some projected triangle) and
reads and writes silhouette images (foreground: alpha > 127 where the image has alpha,
otherwise grey level > threshold, or a difference against a background image).

The rasteriser is vectorised over triangles: triangles are grouped by the size of their
pixel bounding box and each group is tested on a fixed-size candidate grid (T, s, s) with the
three edge functions; only the rare triangles larger than the biggest group are looped over.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError

#: Candidate-grid sizes (pixels) of the vectorised rasteriser's triangle groups.
_TIERS = (2, 4, 8, 16, 32, 64)
#: Candidate pixels evaluated per batch (bounds the temporary arrays).
_BATCH = 1 << 21


def render_silhouette(camera, vertices, faces) -> np.ndarray:
    """The silhouette of a triangle mesh seen by ``camera``.

    Parameters
    ----------
    camera : core.capture.cameras.Camera
    vertices : (V, 3) array
        World coordinates; every vertex used by a face must lie in front of the camera.
    faces : (F, 3) int array

    Returns
    -------
    (height, width) bool array
        True where the pixel centre lies inside (or on an edge of) a projected triangle.
    """
    vertices = np.asarray(vertices, dtype=float).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    mask = np.zeros((camera.height, camera.width), dtype=bool)
    if len(faces) == 0:
        return mask
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    if np.any(camera.depth(vertices[used]) <= 1e-9):
        raise InputError(f"camera {camera.name!r}: the mesh reaches behind the camera; "
                         "move the camera or the mesh")
    uv = camera.project(vertices)
    rasterise_triangles(uv[faces], mask)
    return mask


def rasterise_triangles(tri: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Set ``mask`` True at every pixel whose centre lies in one of the 2-D triangles ``tri``.

    Parameters
    ----------
    tri : (T, 3, 2) array
        Triangle corners in pixel coordinates ``(u, v)``.
    mask : (height, width) bool array
        Updated in place and returned.
    """
    height, width = mask.shape
    tri = np.asarray(tri, dtype=float)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    # Columns j whose centre j + 0.5 lies in [umin, umax]; likewise rows.
    lo = np.ceil(np.minimum(np.minimum(a, b), c) - 0.5)
    hi = np.floor(np.maximum(np.maximum(a, b), c) - 0.5)
    np.maximum(lo, 0, out=lo)
    np.minimum(hi, [width - 1, height - 1], out=hi)
    keep = (area2 != 0) & (hi[:, 0] >= lo[:, 0]) & (hi[:, 1] >= lo[:, 1]) & np.isfinite(area2)
    if not np.any(keep):
        return mask
    tri, area2, lo, hi = tri[keep], area2[keep], lo[keep].astype(np.int64), hi[keep].astype(np.int64)
    # Orient every triangle counter-clockwise in (u, v) so "inside" is all edge functions >= 0.
    flip = area2 < 0
    tri[flip] = tri[flip][:, ::-1]
    size = (hi - lo + 1).max(axis=1)
    flat = mask.reshape(-1)
    done = np.zeros(len(tri), dtype=bool)
    for s in _TIERS:
        sel = np.flatnonzero(~done & (size <= s))
        done[sel] = True
        step = max(1, _BATCH // (s * s))
        for start in range(0, len(sel), step):
            idx = sel[start:start + step]
            _fill(tri[idx], lo[idx], hi[idx], s, s, width, flat)
    for k in np.flatnonzero(~done):  # rare big triangles: their own bounding-box grid
        sw, sh = hi[k] - lo[k] + 1
        _fill(tri[k:k + 1], lo[k:k + 1], hi[k:k + 1], sw, sh, width, flat)
    return mask


def _fill(tri, lo, hi, sw, sh, width, flat):
    """Test a (T, sh, sw) grid of candidate pixel centres per triangle; set the inside ones."""
    jj = lo[:, 0, None, None] + np.arange(sw)[None, None, :]
    ii = lo[:, 1, None, None] + np.arange(sh)[None, :, None]
    px = jj + 0.5
    py = ii + 0.5
    inside = (jj <= hi[:, 0, None, None]) & (ii <= hi[:, 1, None, None])
    for e in range(3):
        p, q = tri[:, e], tri[:, (e + 1) % 3]
        ex = (q[:, 0] - p[:, 0])[:, None, None]
        ey = (q[:, 1] - p[:, 1])[:, None, None]
        inside &= ex * (py - p[:, 1, None, None]) - ey * (px - p[:, 0, None, None]) >= 0
    hit = np.broadcast_to(ii * width, inside.shape)[inside] + np.broadcast_to(jj, inside.shape)[inside]
    flat[hit] = True


def write_silhouette_png(path, mask) -> None:
    """Write a silhouette as a grey + alpha PNG: foreground white and opaque, background black
    and transparent, so both reading rules of DESIGN.md (alpha, grey) agree."""
    from PIL import Image

    mask = np.asarray(mask, dtype=bool)
    v = np.where(mask, 255, 0).astype(np.uint8)
    img = Image.fromarray(np.stack([v, v], axis=-1), mode="LA")
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.png")
    img.save(tmp, format="PNG", compress_level=1)
    os.replace(tmp, path)


def load_image(path):
    """Open an image with Pillow and return ``(array, has_alpha)``: an (H, W, C) uint8/float
    array with the alpha channel last when ``has_alpha``. One-line InputError when unreadable."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode == "P":
                img = img.convert("RGBA" if "transparency" in img.info else "RGB")
            elif mode in ("PA", "La"):
                img = img.convert("LA")
            elif mode == "RGBa":
                img = img.convert("RGBA")
            elif mode in ("I", "I;16", "I;16B", "I;16L", "F"):
                arr = np.asarray(img, dtype=np.float64)
                peak = 65535.0 if mode.startswith("I") and arr.max() > 255 else 255.0
                return (arr * (255.0 / peak))[..., None], False
            elif mode not in ("L", "LA", "RGB", "RGBA", "1"):
                img = img.convert("RGBA" if "A" in mode else "RGB")
            arr = np.asarray(img)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise InputError(f"{path}: cannot read image ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.ndim == 2:
        arr = arr[..., None]
    has_alpha = arr.shape[-1] in (2, 4)
    return arr, has_alpha


def silhouette_from_array(arr, has_alpha, threshold=127, background=None,
                          background_threshold=30, source="image") -> np.ndarray:
    """Foreground of an image array (see :func:`read_silhouette`)."""
    if background is not None:
        bg = np.asarray(background, dtype=np.float64)
        if bg.ndim == 2:
            bg = bg[..., None]
        colour = arr[..., :-1] if has_alpha else arr
        if bg.shape[-1] in (2, 4):
            bg = bg[..., :-1]
        if bg.shape[:2] != colour.shape[:2]:
            raise InputError(f"{source}: size {colour.shape[1]}x{colour.shape[0]} differs from "
                             f"its background's {bg.shape[1]}x{bg.shape[0]}")
        if bg.shape[-1] != colour.shape[-1]:  # grey vs colour: compare grey levels
            colour = colour.mean(axis=-1, keepdims=True)
            bg = bg.mean(axis=-1, keepdims=True)
        diff = np.abs(colour.astype(np.float64) - bg).max(axis=-1)
        return diff > background_threshold
    if has_alpha:
        return arr[..., -1] > 127
    if arr.shape[-1] == 1:
        grey = arr[..., 0]
    else:  # ITU-R 601 luma, as Pillow's convert("L")
        grey = arr[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return grey > threshold


def read_silhouette(path, threshold: float = 127, background=None,
                    background_threshold: float = 30, shape=None) -> np.ndarray:
    """Read a silhouette image as a (height, width) bool mask.

    Parameters
    ----------
    path : str or Path
        Any image Pillow reads (PNG, JPEG, TIFF, BMP, ...).
    threshold : float
        Without alpha: foreground where the grey level exceeds it (0-255 scale).
    background : array-like or path, optional
        A background image of the same size: foreground where some colour channel differs from
        it by more than ``background_threshold`` (alpha is then ignored).
    background_threshold : float
    shape : (height, width), optional
        Expected size; an InputError names the file when the image differs.

    Returns
    -------
    (height, width) bool array
        With alpha: alpha > 127; else grey > ``threshold``; or the background difference.
    """
    arr, has_alpha = load_image(path)
    if shape is not None and tuple(arr.shape[:2]) != tuple(shape):
        raise InputError(f"{path}: image is {arr.shape[1]}x{arr.shape[0]}, its camera's is "
                         f"{shape[1]}x{shape[0]}")
    if background is not None and isinstance(background, (str, os.PathLike)):
        background = load_image(background)[0]
    return silhouette_from_array(arr, has_alpha, threshold, background, background_threshold,
                                 source=str(path))

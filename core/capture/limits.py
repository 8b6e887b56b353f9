"""Size guards: every stage's work bounded, decided from the input before the work starts.

A capture far larger than any body capture (a 655k-vertex scan per frame, a visual hull of a
billion voxels) or a shape whose Reeb graph falls apart into thousands of regions (a sphere or a
box, whose integral geodesic is flat, so its normalised mu is discretisation noise) would keep
the pipeline busy for hours. Each guard stops the run with an :class:`~core.errors.InputError`
(exit status 2) naming the file, the size and the option that raises the limit.

The defaults (:class:`Limits`) are measured on the real captures of /work/realdata and the
synthetic captures, and leave a wide margin over them:

=====================  ===========  =================================================  =========
guard                  default      largest real capture                                option
=====================  ===========  =================================================  =========
vertices per frame     1,000,000    42,321 (elephant-gallop)                            --max-vertices
frames x vertices      20,000,000   2.0M (elephant: 48 x 42k; samba: 175 x 10k = 1.7M)  --max-total-vertices
hull voxels per frame  64,000,000   0.5M (128-voxel grid of a synthetic walk)           --max-voxels
Reeb regions (finest)  1,000        174 (elephant-gallop), a body 110-175               --max-graph
=====================  ===========  =================================================  =========

The Reeb-graph guard is the one a sphere meets: at 1,000 regions the pruning of small branches
takes about 10 s per frame on this machine (0.3-0.6 s for a body's 110-175 regions), while a
decimated sphere of 19k vertices gives 10k regions, whose pruning runs for hours.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from ..errors import InputError

__all__ = ["Limits", "header_vertex_count", "check_vertices", "check_total_vertices",
           "check_voxels", "OPTIONS"]

#: The batch option of each guard (named in the messages).
OPTIONS = {"max_vertices": "--max-vertices", "max_total_vertices": "--max-total-vertices",
           "max_voxels": "--max-voxels", "max_graph": "--max-graph"}


@dataclass(frozen=True)
class Limits:
    """The size guards (None or 0: no guard). See the module docstring for the defaults."""

    max_vertices: int | None = 1_000_000
    max_total_vertices: int | None = 20_000_000
    max_voxels: int | None = 64_000_000
    max_graph: int | None = 1_000

    @classmethod
    def from_options(cls, **values) -> "Limits":
        """Limits with the given values, the defaults for the ``None`` ones; negative -> error."""
        out = {}
        for name, value in values.items():
            if value is None:
                continue
            if int(value) != value or value < 0:
                raise InputError(f"{OPTIONS[name]}: expected a non-negative integer, got {value!r}")
            out[name] = int(value) or None
        return cls(**out)


_PLY_VERTEX = re.compile(rb"^element\s+vertex\s+(\d+)\s*$", re.M)


def header_vertex_count(path) -> int | None:
    """Vertices of a mesh file, read from its header (PLY, OFF, binary STL) or by counting
    ``v`` lines (OBJ), without parsing the mesh; None when the format gives no cheap count."""
    path = str(path)
    suffix = os.path.splitext(path)[1].lower()
    try:
        with open(path, "rb") as fh:
            if suffix == ".ply":
                head = fh.read(4096)
                end = head.find(b"end_header")
                m = _PLY_VERTEX.search(head[:end if end >= 0 else len(head)])
                return int(m.group(1)) if m else None
            if suffix == ".off":
                for line in fh:
                    line = line.split(b"#")[0].strip()
                    if not line or line.upper() in (b"OFF", b"COFF", b"NOFF"):
                        continue
                    if line.upper().startswith(b"OFF"):
                        line = line[3:].strip()
                    return int(line.split()[0])
                return None
            if suffix == ".stl":
                head = fh.read(84)
                size = os.fstat(fh.fileno()).st_size
                if len(head) == 84 and not head.lstrip().startswith(b"solid"):
                    faces = int.from_bytes(head[80:84], "little")
                    if 84 + 50 * faces == size:
                        return faces // 2  # a closed surface: about half as many vertices
                return None
            if suffix == ".obj":
                count, tail = 0, b"\n"
                for block in iter(lambda: fh.read(1 << 22), b""):
                    data = tail + block
                    count += data.count(b"\nv ") + data.count(b"\nv\t")
                    tail = data[-1:]
                return count
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_vertices(n_vertices: int, n_faces: int, limits: Limits | None, source: str) -> None:
    """InputError when one frame's surface exceeds ``max_vertices`` (faces: twice that)."""
    limit = limits.max_vertices if limits else None
    if not limit:
        return
    if n_vertices > limit:
        raise InputError(f"{source}: {n_vertices:,} vertices, over the limit of {limit:,} "
                         f"per frame (raise it with --max-vertices)")
    if n_faces > 2 * limit:
        raise InputError(f"{source}: {n_faces:,} faces, over the limit of {2 * limit:,} per "
                         f"frame (twice --max-vertices; raise it with --max-vertices)")


def check_total_vertices(counts, n_frames: int, limits: Limits | None, source: str) -> None:
    """InputError when ``n_frames`` times the largest sampled frame (``counts``: vertex counts of
    a few frames, ``(name, count)``; None counts skipped) exceeds ``max_total_vertices``; the
    largest sampled frame is checked against ``max_vertices`` first."""
    if not limits:
        return
    known = [(name, n) for name, n in counts if n is not None]
    if not known:
        return
    name, largest = max(known, key=lambda kv: kv[1])
    if limits.max_vertices and largest > limits.max_vertices:
        raise InputError(f"{name}: {largest:,} vertices, over the limit of "
                         f"{limits.max_vertices:,} per frame (raise it with --max-vertices)")
    limit = limits.max_total_vertices
    if limit and n_frames * largest > limit:
        raise InputError(f"{source}: {n_frames} frames of up to {largest:,} vertices "
                         f"({n_frames * largest:,} in all, e.g. {name}), over the limit of "
                         f"{limit:,} (choose fewer with --frames, or raise it with "
                         f"--max-total-vertices)")


def check_voxels(dims, limits: Limits | None, source: str) -> None:
    """InputError when a visual hull's voxel grid (``dims``) exceeds ``max_voxels``."""
    limit = limits.max_voxels if limits else None
    total = 1
    for d in dims:
        total *= int(d)
    if limit and total > limit:
        shape = " x ".join(str(int(d)) for d in dims)
        raise InputError(f"{source}: the visual hull's grid is {shape} = {total:,} voxels, over "
                         f"the limit of {limit:,} (lower the resolution, or raise it with "
                         f"--max-voxels)")


def check_graph(n_regions: int, resolution: int, limits_or_limit, source: str) -> None:
    """InputError when the finest Reeb graph has more than ``max_graph`` regions."""
    limit = (limits_or_limit.max_graph if isinstance(limits_or_limit, Limits)
             else limits_or_limit)
    if limit and n_regions > limit:
        raise InputError(f"{source}: the Reeb graph has {n_regions:,} regions at resolution "
                         f"{resolution}, over the limit of {limit:,} (a body has 100-200): the "
                         f"shape has no clear extremities (a sphere or a box?); raise the limit "
                         f"with --max-graph")

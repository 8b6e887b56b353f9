"""Speed of the synthetic-capture generator (core.synthetic.captures) at the default resolution.

Prints frames per second of :func:`core.synthetic.captures.write_capture` on one and two worker
processes, the time of each per-frame stage (distance field, marching cubes, contact flag, PLY
export), and the meshes' vertex counts.

    .venv/bin/python bench/bench_synthetic.py [--frames 40] [--motion walk] [--cameras 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.synthetic import body as B  # noqa: E402
from core.synthetic import captures as S  # noqa: E402
from core.capture.surface import mesh_from_field  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--motion", choices=sorted(S.PROCEDURAL) + ["bvh"], default="walk")
    ap.add_argument("--cameras", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=320)
    args = ap.parse_args(argv)
    if args.motion == "bvh":
        clip = Path(__file__).resolve().parents[1] / "tests" / "data" / "cmu_131_01.bvh"
        motion = S.bvh_motion(clip, count=args.frames)
    else:
        motion = S.PROCEDURAL[args.motion](frames=args.frames)
    body = B.Body(motion.height)
    print(f"motion {motion.name}: {len(motion)} frames, H {motion.height} m, voxel "
          f"{body.voxel * 1000:.2f} mm, blend {body.blend * 1000:.2f} mm, "
          f"cameras {args.cameras} ({args.image_size} px)")

    # per-stage timings on a few frames, in this process
    stages = {"field": [], "marching cubes": [], "contact": [], "ply export": []}
    with tempfile.TemporaryDirectory() as tmp:
        for pose in motion.positions[:: max(1, len(motion) // 8)]:
            t = time.perf_counter()
            field, origin = body.field(pose)
            stages["field"].append(time.perf_counter() - t)
            t = time.perf_counter()
            mesh = mesh_from_field(field, origin, body.voxel)
            stages["marching cubes"].append(time.perf_counter() - t)
            t = time.perf_counter()
            body.contact(pose)
            stages["contact"].append(time.perf_counter() - t)
            t = time.perf_counter()
            mesh.export(Path(tmp) / "f.ply")
            stages["ply export"].append(time.perf_counter() - t)
        print(f"grid of the last frame: {field.shape}, {field.size / 1e6:.2f} M samples")
        for k, v in stages.items():
            print(f"  {k:15s} {1000 * np.mean(v):7.1f} ms/frame")

        for jobs in (1, 2):
            out = Path(tmp) / f"jobs{jobs}"
            t = time.perf_counter()
            summary = S.write_capture(out, motion, cameras=args.cameras,
                                      image_size=args.image_size, jobs=jobs)
            dt = time.perf_counter() - t
            v = np.asarray(summary.vertices)
            print(f"jobs={jobs}: {len(motion) / dt:6.2f} frames/s ({dt:.1f} s), vertices "
                  f"min {v.min()} mean {v.mean():.0f} max {v.max()}, watertight "
                  f"{summary.watertight}, contact frames {len(summary.contact_frames)}")


if __name__ == "__main__":
    main()

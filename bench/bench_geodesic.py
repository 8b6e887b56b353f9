"""Speed and accuracy of the integral geodesic function (Eq. 1) against the all-sources reference.

Body meshes of 5k/10k/20k/50k vertices (the synthetic body, decimated). For each: the time of
``integral_geodesic`` (Hilaga et al.'s base vertices; best of 3, one core), the time of the
reference (every vertex a source; times are CPU seconds of this process, so other load on
the machine inflates them little; measured on a sample of sources and scaled to all of them above
5k vertices) and the max abs error of the normalised function against the reference (full below
or at 5k vertices, on a sample of vertices above).

    .venv/bin/python bench/bench_geodesic.py [--sizes 5000,10000,20000,50000] [--sample 400]
"""

import argparse
import os
import sys
import time

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from core.shape import geodesic
from core.synthetic import captures as synthetic  # noqa: E402
from core.synthetic.body import Body  # noqa: E402
from core.capture.surface import decimate  # noqa: E402


def body_mesh(n, pose, height):
    # Vertex count grows as 1 / voxel^2: pick a voxel giving a bit more than n, then decimate.
    voxel = height / 128 * np.sqrt(12300 / (1.15 * n))
    mesh = Body(height, voxel=voxel).mesh(pose)
    return decimate(mesh, n)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5000,10000,20000,50000")
    ap.add_argument("--sample", type=int, default=400, help="reference sources above 5k vertices")
    ap.add_argument("--n-base", type=int, default=None, help="default: by mesh size")
    args = ap.parse_args()
    motion = synthetic.walk(frames=10)
    pose = motion.positions[3]
    print(f"integral geodesic, base vertices {args.n_base or 'by size (base_count)'}; "
          "reference = all vertices as sources; CPU seconds")
    print(f"{'vertices':>9} {'fast s':>8} {'ref s':>9} {'speed-up':>9} {'max err':>8}  reference")
    for n in [int(s) for s in args.sizes.split(",")]:
        mesh = body_mesh(n, pose, motion.height)
        nv = len(mesh.vertices)
        best = np.inf
        for _ in range(3):
            t = time.process_time()
            mu = geodesic.integral_geodesic(mesh, n_base=args.n_base)
            best = min(best, time.process_time() - t)
        if nv <= 5000:
            t = time.process_time()
            ref = geodesic.integral_geodesic_reference(mesh)
            tref = time.process_time() - t
            err = np.abs(mu - ref).max()
            how = "full"
        else:
            rng = np.random.default_rng(0)
            idx = np.unique(np.r_[rng.choice(nv, args.sample, replace=False),
                                  np.argmin(mu), np.argmax(mu)])
            t = time.process_time()
            raw = geodesic.integral_geodesic_reference(mesh, vertices=idx, normalised=False)
            tref = (time.process_time() - t) * nv / len(idx)
            # Normalise the sampled reference by its values at our min and max vertices.
            lo = raw[np.searchsorted(idx, np.argmin(mu))]
            hi = raw[np.searchsorted(idx, np.argmax(mu))]
            err = np.abs(mu[idx] - (raw - lo) / (hi - lo)).max()
            how = f"{len(idx)} sampled sources, time scaled to {nv}"
        how += f"; {geodesic.base_count(nv, args.n_base)} bases"
        print(f"{nv:>9} {best:>8.3f} {tref:>9.1f} {tref / best:>8.0f}x {err:>8.4f}  {how}",
              flush=True)


if __name__ == "__main__":
    main()

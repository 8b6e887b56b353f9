"""Per-frame shape structure: stage times, memory over a long sequence, coherence and end points.

Sections (all by default):

* ``--stages``: per-stage CPU seconds of ``analyse_mesh`` (decimation, integral geodesic, Reeb
  graph, occupancy, pERG) on synthetic walk frames of about 10k and 20k vertices;
* ``--memory``: peak resident memory while streaming a 300-frame synthetic walk (low-resolution
  body, voxel H/64, about 3k vertices, meshes made on demand by the capture) through
  ``analyse_sequence``, and the resident memory after 50/150/300 frames;
* ``--accuracy``: coherent fraction (human class) and end-point errors (nearest pERG end to each
  true extremity, in units of H) on the procedural motions and the shared BVH clips.

    .venv/bin/python bench/bench_shape.py [--stages] [--memory] [--accuracy] [--jobs N]
"""

import argparse
import os
import resource
import sys
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from core.synthetic import captures as synthetic
from core.shape import topology  # noqa: E402
from core.synthetic.body import Body  # noqa: E402
from core.shape.frames import ShapeParams, analyse_mesh, analyse_sequence  # noqa: E402
from core.capture.surface import decimate  # noqa: E402


class MotionCapture:
    """A capture whose frames are meshed from a synthetic motion on demand (nothing on disk)."""

    def __init__(self, motion, voxel=None):
        self.motion = motion
        self.voxel = voxel
        self.frames = list(motion.frames)

    def name(self, i):
        return f"{self.motion.name} frame {self.frames[i]}"

    def fingerprint(self, i):
        return f"{self.motion.name}:{self.voxel}:{self.motion.positions[i].tobytes().hex()[:64]}"

    def load(self, i):
        return Body(self.motion.height, voxel=self.voxel).mesh(self.motion.positions[i])


def rss_mb():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def stages(params):
    motion = synthetic.walk(frames=12)
    print("per-stage CPU seconds of analyse_mesh (synthetic walk, mean of 3 frames)")
    names = ["decimate", "geodesic", "reeb", "occupancy", "perg"]
    print(f"{'vertices':>9} " + " ".join(f"{n:>9}" for n in names) + f" {'total':>7}  topology")
    for target in (10000, 20000):
        voxel = motion.height / 128 * np.sqrt(12300 / (1.1 * target))
        rows, tops = [], []
        for f in (2, 6, 10):
            mesh = decimate(Body(motion.height, voxel=voxel).mesh(motion.positions[f]), target)
            # CPU time per stage: analyse_mesh reports wall time; measure CPU around each call.
            c0 = time.process_time()
            w0 = time.perf_counter()
            fs = analyse_mesh(mesh, params, frame=f)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            scale = cpu / max(wall, 1e-9)
            rows.append([fs.timings[n] * scale for n in names])
            tops.append(fs.topology.signature)
        r = np.mean(rows, axis=0)
        print(f"{len(mesh.vertices):>9} " + " ".join(f"{x:>9.3f}" for x in r)
              + f" {r.sum():>7.3f}  {', '.join(sorted(set(tops)))}", flush=True)


def memory(params, jobs):
    frames = 300
    motion = synthetic.walk(frames=frames)
    cap = MotionCapture(motion, voxel=motion.height / 64)
    print(f"memory: {frames}-frame walk, voxel H/64 (low resolution), jobs={jobs}, "
          f"structures kept in a list")
    kept = []
    t0 = time.perf_counter()
    base = rss_mb()
    marks = {}
    nverts = []
    for _, done, total, fs in analyse_sequence(cap, params, jobs=jobs):
        kept.append(fs)
        nverts.append(fs.n_vertices)
        if done in (50, 150, 300):
            marks[done] = rss_mb()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    import pickle
    size = np.mean([len(pickle.dumps(s)) for s in kept[::30]]) / 1024
    print(f"  {np.mean(nverts):.0f} vertices per frame, {time.perf_counter() - t0:.1f} s, "
          f"RSS at start {base:.0f} MB, " + ", ".join(f"after {k}: {v:.0f} MB" for k, v in marks.items()))
    print(f"  peak RSS of this process {peak:.0f} MB; one structure pickles to {size:.0f} kB")


def accuracy(params, jobs, stride):
    clips = [("walk", synthetic.walk(frames=60)),
             ("arm_swing", synthetic.arm_swing(frames=90)),
             ("self_contact", synthetic.self_contact(frames=90))]
    for p in sorted((ROOT / "tests" / "data").glob("*.bvh")):
        clips.append((p.name, synthetic.bvh_motion(p, stride=stride)))
    print("coherence (human class) and end-point error / H (nearest pERG end to each extremity)")
    print(f"{'motion':>16} {'frames':>6} {'coherent':>8} {'contact':>7} {'err mean':>8} "
          f"{'err max':>8} {'coh. max':>8}  s/frame  topologies")
    for name, motion in clips:
        cap = MotionCapture(motion)
        body = Body(motion.height)
        t0 = time.perf_counter()
        st = [fs for *_, fs in analyse_sequence(cap, params, jobs=jobs)]
        dt = (time.perf_counter() - t0) / len(st)
        flags = topology.classify(st)
        errs, coh_errs = [], []
        contact = 0
        for i, fs in enumerate(st):
            pose = motion.positions[i]
            contact += body.contact(pose)
            P = np.array([fs.perg.nodes[n]["pos"] for n in fs.topology.ends]).reshape(-1, 3)
            ext = body.extremities(pose)
            e = [np.linalg.norm(P - x, axis=1).min() / motion.height if len(P) else np.inf
                 for x in ext.values()]
            errs += e
            if flags[i]:
                coh_errs += e
        counts = {}
        for fs in st:
            counts[fs.topology.signature] = counts.get(fs.topology.signature, 0) + 1
        top = ", ".join(f"{k}:{v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])[:4])
        print(f"{name:>16} {len(st):>6} {np.mean(flags):>8.2f} {contact:>7} "
              f"{np.mean(errs):>8.3f} {np.max(errs):>8.3f} "
              f"{(np.max(coh_errs) if coh_errs else float('nan')):>8.3f}  {dt:>6.2f}  {top}",
              flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stages", action="store_true")
    ap.add_argument("--memory", action="store_true")
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--stride", type=int, default=4, help="BVH frame stride")
    args = ap.parse_args()
    every = not (args.stages or args.memory or args.accuracy)
    params = ShapeParams()
    print(f"ShapeParams: {params}")
    if args.stages or every:
        stages(params)
    if args.memory or every:
        memory(params, args.jobs)
    if args.accuracy or every:
        accuracy(params, args.jobs, args.stride)


if __name__ == "__main__":
    main()

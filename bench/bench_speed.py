"""Speed and memory of the whole pipeline on real and synthetic captures (issue: five frames a second).

For each case the pipeline runs in a child process (as ``batch.py`` runs it: the per-frame stage
in a spawn pool of ``--jobs`` workers) while this process samples the resident memory of the
child and all its workers every 0.1 s. Printed per case: frames, median vertices per frame,
seconds and frames per second end to end and per stage (shape = load + integral geodesic +
Reeb graph + occupancy + pERG on all workers; structure = similarity, deformation, clustering,
integration; motion = frames outside the coherent intervals and the skeleton fit; skinning),
the structure stage's CPU seconds in the main process (its workers, which take the
deformation order's independent branches and the pose similarity, not counted: on a busy
machine CPU seconds say more than wall seconds), the peak resident memory summed over all
processes, the CPU seconds of the whole run (main process and workers), and the per-frame stage
medians (wall and CPU seconds on one worker) with the per-frame time over the vertex count.

Cases (real captures are not in the repository: give their folder with ``--real``):
samba, crane, pdance, horse-gallop (Vlasic et al.; Y up) and elephant-gallop (Sumner and Popovic;
Y up, ``--topology auto``), ``samba-long`` (samba played back and forth to ``--long`` frames,
through symbolic links, for memory against sequence length) and ``multiview`` (a 15-view synthetic
capture of the procedural walk, 320 x 320 silhouettes, visual hull included).

Dem Bones (py-dem-bones, 16 bones, given the vertex correspondence ReebRig does without) runs
on samba in the same run when ``--dembones-python`` (default ``build/bench-venv/bin/python``,
an environment of this benchmark's own, never the product's requirements) has it installed:

    python3 -m venv build/bench-venv && build/bench-venv/bin/pip install py-dem-bones numpy

    .venv/bin/python bench/bench_speed.py --real /work/realdata [--cases samba,crane,...]
        [--jobs 2] [--long 1050] [--out build/bench_speed]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

REAL = {"samba": "Y", "crane": "Y", "pdance": "Y", "horse-gallop": "Y", "elephant-gallop": "Y"}
TOPOLOGY = {"elephant-gallop": "auto"}
CASES = ["samba", "crane", "pdance", "horse-gallop", "elephant-gallop", "multiview", "samba-long"]
STAGES = ("shape", "intervals", "structure", "motion", "skinning")
FRAME_STAGES = ("load", "decimate", "geodesic", "reeb", "occupancy", "perg")
#: Goals of the issue: frames per second end to end, per-frame seconds on one core.
TARGETS = {"fps": 5.0, "load": 0.03, "geodesic": 0.04, "reeb+perg": 0.08, "structure_s": 10.0,
           "peak_mb_1000": 1500.0}


# ------------------------------------------------------------------ child: one pipeline run
def run_child(spec: dict) -> dict:
    """Run the pipeline once in this process; stage seconds and per-frame timings."""
    from core import pipeline
    import numpy as np

    options = pipeline.PipelineOptions(source=spec["source"], kind=spec["kind"],
                                       topology=spec["topology"], up=spec["up"],
                                       jobs=spec["jobs"])
    start, start_cpu = time.perf_counter(), time.process_time()
    last, last_cpu, order = {}, {}, []
    generator = pipeline.iter_pipeline(options)
    while True:
        try:
            progress = next(generator)
        except StopIteration as stop:
            output = stop.value
            break
        if progress.stage not in last:
            order.append(progress.stage)
        last[progress.stage] = time.perf_counter()
        last_cpu[progress.stage] = time.process_time()
    end, end_cpu = time.perf_counter(), time.process_time()
    import resource
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    # A stage runs from the previous stage's last report to its own last report.
    stage_s, stage_cpu, before, before_cpu = {}, {}, start, start_cpu
    for stage in order:
        stage_s[stage] = last[stage] - before
        stage_cpu[stage] = last_cpu[stage] - before_cpu
        before, before_cpu = last[stage], last_cpu[stage]
    structures = output.structures
    per_frame = {k: float(np.median([s.timings.get(k, 0.0) for s in structures]))
                 for k in FRAME_STAGES}
    per_frame_cpu = {k: float(np.median([getattr(s, "cpu_timings", {}).get(k, 0.0)
                                         for s in structures])) for k in FRAME_STAGES}
    verts = [s.n_vertices for s in structures]
    return {"frames": len(structures), "seconds": end - start, "stages": stage_s,
            "stages_cpu": stage_cpu, "cpu": end_cpu - start_cpu,
            "workers_cpu": children.ru_utime + children.ru_stime,
            "per_frame": per_frame, "per_frame_cpu": per_frame_cpu,
            "vertices": float(np.median(verts)),
            "joints": len(output.result.joint_names),
            "frame_total": float(np.median([sum(s.timings.values()) for s in structures])),
            "frame_total_cpu": float(np.median([sum(getattr(s, "cpu_timings", {}).values())
                                                for s in structures]))}


# ------------------------------------------------------------------ parent: memory sampling
def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and all its descendants (from /proc)."""
    parent = {}
    rss = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{entry}/statm") as fh:
                rss[int(entry)] = int(fh.read().split()[1]) * page
        except (OSError, IndexError, ValueError):
            continue
        parent[int(entry)] = int(fields[1])
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo.extend(c for c, pp in parent.items() if pp == p)
    return total


def run_measured(spec: dict) -> dict:
    """Run one case in a child process; its result plus the peak summed resident memory."""
    proc = subprocess.Popen([sys.executable, __file__, "--child", json.dumps(spec)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, _tree_rss(proc.pid))
        time.sleep(0.1)
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{spec['name']}: the run failed:\n{err[-2000:]}")
    result = json.loads(out.strip().splitlines()[-1])
    result["peak_mb"] = peak / 2 ** 20
    return result


# ------------------------------------------------------------------ cases
def long_capture(samba: Path, out: Path, frames: int) -> Path:
    """samba played back and forth to ``frames`` frames, as symbolic links."""
    files = sorted(p for p in samba.iterdir() if p.suffix.lower() == ".obj")
    cycle = files + files[-2:0:-1]
    folder = out / f"samba-long-{frames}"
    if folder.exists() and len(list(folder.iterdir())) == frames:
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.iterdir():
        old.unlink()
    for i in range(frames):
        (folder / f"mesh_{i:05d}.obj").symlink_to(cycle[i % len(cycle)].resolve())
    return folder


def multiview_capture(out: Path, frames: int) -> Path:
    """A 15-view capture of the procedural walk (written once, reused)."""
    from core.synthetic import captures as synthetic

    folder = out / f"multiview-{frames}"
    if not (folder / "ground_truth.json").exists():
        synthetic.write_capture(folder, synthetic.walk(frames=frames, fps=30.0, height=1.75),
                                cameras=15, jobs=2)
    return folder / "multiview"


def dembones(python: str, samba: Path, bones: int = 16) -> dict | None:
    """Dem Bones on samba in its own environment: whole-process and solve seconds."""
    script = f"""
import sys, time, json
t0 = time.perf_counter()
import numpy as np
import py_dem_bones as pdb
sys.path.insert(0, {str(ROOT)!r})
from core.capture.obj import read_obj
import glob
files = sorted(glob.glob({str(samba)!r} + "/*.obj"))
meshes = [read_obj(f) for f in files]
rest = meshes[0][0]
poses = np.stack([m[0] for m in meshes])
db = pdb.DemBonesWrapper()
db.set_mesh_sequence(rest, poses, bone_count={bones}, faces=meshes[0][1].tolist())
t1 = time.perf_counter()
db.compute()
t2 = time.perf_counter()
print(json.dumps({{"solve": t2 - t1, "process": t2 - t0}}))
"""
    try:
        start = time.perf_counter()
        res = subprocess.run([python, "-c", script], capture_output=True, text=True,
                             timeout=1800)
        wall = time.perf_counter() - start
    except (OSError, subprocess.TimeoutExpired):
        return None
    if res.returncode != 0:
        print(f"Dem Bones failed: {res.stderr.strip().splitlines()[-1:]}")
        return None
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["wall"] = wall
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--real", help="folder holding samba/, crane/, ... (Y-up OBJ frames)")
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--long", type=int, default=1050, help="frames of samba-long")
    parser.add_argument("--multiview-frames", type=int, default=30)
    parser.add_argument("--out", default=str(ROOT / "build" / "bench_speed"))
    parser.add_argument("--dembones-python", default=str(ROOT / "build" / "bench-venv" / "bin"
                                                          / "python"))
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(run_child(json.loads(args.child))))
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    real = Path(args.real) if args.real else None
    cases = [c for c in args.cases.split(",") if c]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start; "
          f"--jobs {args.jobs}")
    print(f"targets: >= {TARGETS['fps']} frames/s; per frame on one core load <= "
          f"{TARGETS['load']} s, geodesic <= {TARGETS['geodesic']} s, Reeb + pERG <= "
          f"{TARGETS['reeb+perg']} s; structure <= {TARGETS['structure_s']} s on samba; "
          f"peak memory <= {TARGETS['peak_mb_1000']:.0f} MB at 1000 frames")
    print(f"{'case':<17}{'frames':>7}{'verts':>7}{'total s':>9}{'fps':>6}{'shape s':>9}"
          f"{'fps':>6}{'struct s':>9}{'cpu s':>7}{'motion s':>9}{'peak MB':>9}{'joints':>7}")
    rows = []
    for case in cases:
        if case == "multiview":
            source, kind, up = str(multiview_capture(out, args.multiview_frames)), "multiview", "Z"
        elif case == "samba-long":
            if real is None:
                continue
            source, kind, up = str(long_capture(real / "samba", out, args.long)), "meshes", "Y"
        else:
            if real is None or not (real / case).is_dir():
                print(f"{case:<17}skipped (no {case}/ under --real)")
                continue
            source, kind, up = str(real / case), "meshes", REAL.get(case, "Z")
        spec = {"name": case, "source": source, "kind": kind, "up": up, "jobs": args.jobs,
                "topology": TOPOLOGY.get(case, "human")}
        r = run_measured(spec)
        st = r["stages"]
        print(f"{case:<17}{r['frames']:>7}{r['vertices']:>7.0f}{r['seconds']:>9.1f}"
              f"{r['frames'] / r['seconds']:>6.2f}{st.get('shape', 0):>9.1f}"
              f"{r['frames'] / max(st.get('shape', 1e-9), 1e-9):>6.2f}"
              f"{st.get('structure', 0) + st.get('intervals', 0):>9.1f}"
              f"{r['stages_cpu'].get('structure', 0) + r['stages_cpu'].get('intervals', 0):>7.1f}"
              f"{st.get('motion', 0):>9.1f}{r['peak_mb']:>9.0f}{r['joints']:>7}", flush=True)
        rows.append((case, r))
    if rows:
        print("\nCPU seconds of the whole run: main process, worker processes (pool workers "
              "that ended), sum")
        for case, r in rows:
            print(f"{case:<17}{r['cpu']:>9.1f}{r['workers_cpu']:>9.1f}"
                  f"{r['cpu'] + r['workers_cpu']:>9.1f}")
        for label, key, total in (("wall", "per_frame", "frame_total"),
                                  ("CPU", "per_frame_cpu", "frame_total_cpu")):
            print(f"\nper frame, median {label} seconds on one worker:")
            print(f"{'case':<17}{'verts':>7}" + "".join(f"{k:>10}" for k in FRAME_STAGES)
                  + f"{'total':>9}{'s/10k v':>9}")
            for case, r in rows:
                pf = r[key]
                print(f"{case:<17}{r['vertices']:>7.0f}"
                      + "".join(f"{pf[k]:>10.4f}" for k in FRAME_STAGES)
                      + f"{r[total]:>9.3f}{1e4 * r[total] / r['vertices']:>9.3f}")
    if real is not None and "samba" in cases and os.path.exists(args.dembones_python):
        db = dembones(args.dembones_python, real / "samba")
        samba = dict(rows).get("samba")
        if db is not None:
            line = (f"\nDem Bones (16 bones, given correspondence) on samba: solve {db['solve']:.1f} s, "
                    f"whole process {db['wall']:.1f} s")
            if samba is not None:
                line += f"; ReebRig whole run {samba['seconds']:.1f} s"
            print(line)
    elif "samba" in cases:
        print(f"\nDem Bones: not run ({args.dembones_python} not found)")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

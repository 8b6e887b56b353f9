"""End-to-end accuracy and speed of the kinematic structure (issue: paper steps 5-7).

Fixed settings: H = 1.75 m, Z up, 30 fps (every 4th frame of the 120 fps clips), the
generator's default voxel size, the first 90 frames after the first second of each clip.
Cases: each shared BVH clip, the procedural walk and arm swing, and the procedural self-contact
motion. For each case it prints R_detection, E_dist, chamfer and the joint count over all frames,
the coherent frames and the contact frames, and the pipeline's frames per second.

    .venv/bin/python bench/bench_kinematics.py [--frames 90] [--cases walk,cmu_131_01] [--out DIR]
                                               [--reports DIR]

Captures are kept under ``--out`` (default ``build/bench_kinematics``) and reused. With
``--reuse-shape`` the per-frame shape structures are cached there too, so a re-run only repeats
the sequence-level stages (its frames per second then leave out the shape stage). With
``--reports DIR`` each case's quality report (``batch.py --report``'s page, with truth) is
written to ``DIR/<case>.html`` and ``DIR/index.html`` links them with their figures.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CASES = ["cmu_131_01", "cmu_131_02", "cmu_131_03", "walk", "arm_swing", "self_contact"]
TARGETS = {"r_detection": 0.90, "e_dist": 0.030, "chamfer": 0.035, "joints": 24,
           "contact_e_dist": 0.045}


def motion_for(case: str, frames: int):
    from core.synthetic import captures as synthetic
    if case.startswith("cmu_"):
        return synthetic.bvh_motion(ROOT / "tests" / "data" / f"{case}.bvh", height=1.75,
                                    stride=4, start=120, count=frames)
    return {"walk": synthetic.walk, "arm_swing": synthetic.arm_swing,
            "self_contact": synthetic.self_contact}[case](frames=frames, fps=30.0, height=1.75)


def run_case(case: str, frames: int, out: Path, jobs: int, reuse_shape: bool) -> dict:
    from core.output import evaluate
    from core import pipeline
    from core.synthetic import captures as synthetic
    capture_dir = out / case
    gt_path = capture_dir / "ground_truth.json"
    if not gt_path.exists() or len(evaluate.read_ground_truth(gt_path).frames) != frames:
        synthetic.write_capture(capture_dir, motion_for(case, frames), jobs=jobs or 2)
    truth = evaluate.read_ground_truth(gt_path)
    options = pipeline.PipelineOptions(source=str(capture_dir / "meshes"), jobs=jobs,
                                       cache=str(out / "cache") if reuse_shape else None)
    start = time.perf_counter()
    output = pipeline.run_pipeline(options)
    seconds = time.perf_counter() - start
    score = evaluate.score_sequence(output.result, truth)
    return {"score": score, "seconds": seconds, "fps": frames / seconds, "output": output,
            "truth": truth}


def write_case_report(output, truth, path: Path) -> None:
    """A case's quality report, with Workbench stills when Blender (bpy) is there."""
    try:
        import bpy  # noqa: F401
    except ImportError:
        from core.output import report
        report.write_report(path, output.result, truth)
        return
    import importlib
    import batch
    renders = importlib.import_module(f"{batch.package().__name__}.operators.report_renders")
    renders.write_report(path, output.result, output.rest_mesh, truth, output.capture)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--out", default=str(ROOT / "build" / "bench_kinematics"))
    parser.add_argument("--jobs", type=int, default=None)
    parser.add_argument("--reports", metavar="DIR",
                        help="write each case's quality report and an index.html there")
    parser.add_argument("--reuse-shape", action="store_true",
                        help="cache per-frame shape structures between runs")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"targets: R >= {TARGETS['r_detection']}, E <= {TARGETS['e_dist']}, chamfer <= "
          f"{TARGETS['chamfer']}, joints <= {TARGETS['joints']}, contact E <= "
          f"{TARGETS['contact_e_dist']}")
    header = (f"{'case':<14}{'subset':<10}{'n':>4}{'R':>7}{'E_dist':>8}{'chamfer':>9}"
              f"{'joints':>8}{'fps':>7}")
    print(header)
    index = []
    for case in args.cases.split(","):
        res = run_case(case, args.frames, out, args.jobs, args.reuse_shape)
        if args.reports:
            path = Path(args.reports) / f"{case}.html"
            write_case_report(res["output"], res["truth"], path)
            m = res["score"].mean()
            index.append({"name": case, "report": path, "r_detection": m["r_detection"],
                          "e_dist": m["e_dist"], "joints": m["joints"], "frames": m["frames"],
                          "seconds": res["seconds"]})
            from core.output import report
            report.write_index(Path(args.reports) / "index.html", index)
        for subset in ("all", "coherent", "contact"):
            m = res["score"].mean(subset)
            fps = f"{res['fps']:7.2f}" if subset == "all" else ""
            if m["frames"] == 0:
                print(f"{case:<14}{subset:<10}{0:>4}{'-':>7}{'-':>8}{'-':>9}{'-':>8}{fps}")
                continue
            print(f"{case:<14}{subset:<10}{m['frames']:>4}{m['r_detection']:>7.3f}"
                  f"{m['e_dist']:>8.4f}{m['chamfer']:>9.4f}{m['joints']:>8.1f}{fps}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

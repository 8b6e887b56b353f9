"""End-to-end accuracy and speed of the kinematic structure on the development corpus (issue 12).

Cases are the corpus of :mod:`core.synthetic.corpus` (bodies x motions, 60 frames at 30 fps,
H = 1.75 m, split into a ``tuning`` and a ``heldout`` half) or the six ``legacy`` cases of the
benchmark before it (the canonical body, 90 frames from BVH frame 120, meshes). For each case
and input (meshes, or the visual hull of 15 views whose ring keeps the whole motion in view)
it prints R_detection, E_dist, chamfer and the joint count (means over all frames), E_dist
over the contact frames and their count, and the pipeline's frames per second; then, per half
and input, the worst case and the mean against the targets, and the per-case E_dist
difference multi-view minus mesh. Every figure also goes to ``OUT/summary.json`` (merged
with earlier runs, keyed by case and input).

    .venv/bin/python bench/bench_kinematics.py [--cases tuning|heldout|all|legacy|NAME,...]
        [--input meshes|multiview|both] [--frames 60] [--jobs 2] [--out DIR] [--reuse-shape]
        [--write-views] [--hull-pitch default|voxel] [--reports DIR]

Captures are generated once under ``OUT/captures`` and reused while their frame count, body,
motion and ground-truth joints match; with ``--reuse-shape`` the per-frame shape structures
are cached in ``OUT/cache`` too, so a re-run only repeats the sequence-level stages (its
frames per second then leave out the shape stage). With ``--reports DIR`` each case's quality report
(``batch.py --report``'s page, with truth) is written to ``DIR/<case>-<input>.html`` and
``DIR/index.html`` links them with their figures. Multi-view input carves at the pipeline's default
resolution (128 voxels along the capture volume's longest side), or with ``--hull-pitch
voxel`` at the mesh's voxel (H / 128) whatever the volume.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core.synthetic import corpus  # noqa: E402

#: Issue 12's targets, on the worst case of each half.
TARGETS = {"r_detection": 0.90, "e_dist_meshes": 0.030, "e_dist_multiview": 0.035,
           "contact_e_dist": 0.045, "joints": 26, "multiview_minus_meshes": 0.005}


def select(spec: str, frames: int | None):
    """(group, name, motion factory) for the ``--cases`` argument."""
    out = []
    for item in spec.split(","):
        item = item.strip()
        if item in ("tuning", "heldout", "all"):
            for c in corpus.half(item):
                out.append((c.half, c.name, lambda c=c: corpus.case_motion(c, frames or
                                                                           corpus.FRAMES)))
        elif item == "legacy":
            for m in corpus.LEGACY:
                out.append(("legacy", f"legacy-{m}", lambda m=m: corpus.legacy_motion(
                    m, frames or corpus.LEGACY_FRAMES)))
        elif item.startswith("legacy-") and item[7:] in corpus.LEGACY:
            m = item[7:]
            out.append(("legacy", item, lambda m=m: corpus.legacy_motion(
                m, frames or corpus.LEGACY_FRAMES)))
        elif item in corpus.BY_NAME:
            c = corpus.BY_NAME[item]
            out.append((c.half, c.name, lambda c=c: corpus.case_motion(c, frames or
                                                                       corpus.FRAMES)))
        else:
            raise SystemExit(f"error: --cases: unknown case {item!r} (tuning, heldout, all, "
                             f"legacy, or one of {', '.join(corpus.BY_NAME)})")
    seen, unique = set(), []
    for row in out:
        if row[1] not in seen:
            seen.add(row[1])
            unique.append(row)
    return unique


def ensure_capture(name: str, make_motion, out: Path, cameras: int, jobs: int):
    """The case's capture directory, written unless an up-to-date one is there."""
    from core.formats.ground_truth import read_ground_truth
    from core.formats.result import jsonable
    capture = out / "captures" / name
    gt_path = capture / "ground_truth.json"
    motion = make_motion()
    if gt_path.exists():
        gt = read_ground_truth(gt_path)
        p = gt.parameters
        same = (p.get("frame_count") == len(motion)
                and gt.positions.shape == motion.positions[:, :gt.positions.shape[1]].shape
                and np.abs(gt.positions - motion.positions[:, :gt.positions.shape[1]]).max()
                < 1e-5 * motion.height
                and p.get("body") == motion.shape.to_dict()
                and p.get("motion_parameters", {}).get("start")
                == jsonable(motion.parameters).get("start")
                # the clip's file, wherever the checkout that wrote the capture lies
                and Path(str(p.get("source"))).name == Path(str(motion.source)).name)
        if same and p.get("cameras", 0) >= cameras:
            return capture
    t = time.perf_counter()

    def progress(done, total):
        if done == total or done % 10 == 0:
            print(f"  [{name}] capture {done}/{total} frames ({time.perf_counter() - t:.0f} s)",
                  file=sys.stderr, flush=True)
    summary = corpus.write_case(motion, capture, cameras=cameras, jobs=jobs, progress=progress)
    print(f"  {summary}", file=sys.stderr, flush=True)
    if summary.border_frames:
        print(f"  WARNING {name}: silhouettes touch the image border in frames "
              f"{summary.border_frames}", file=sys.stderr, flush=True)
    return capture


def run_case(capture: Path, kind: str, jobs, reuse_shape: bool, out: Path,
             hull_pitch: str = "default", reports: str | None = None) -> dict:
    """Run the pipeline on one capture and score it."""
    from scipy.spatial import cKDTree
    from core import pipeline
    from core.formats.ground_truth import read_ground_truth
    from core.output import evaluate
    truth = read_ground_truth(capture / "ground_truth.json")
    extra = {}
    if kind == "multiview" and hull_pitch == "voxel":
        extra["multiview"] = {"pitch": float(truth.parameters["voxel"])}
    options = pipeline.PipelineOptions(source=str(capture / kind), kind=kind, jobs=jobs,
                                       cache=str(out / "cache") if reuse_shape else None,
                                       extra=extra)
    start = time.perf_counter()
    output = pipeline.run_pipeline(options)
    result = output.result
    seconds = time.perf_counter() - start
    score = evaluate.score_sequence(result, truth)
    if reports:
        write_case_report(output, truth, Path(reports) / f"{capture.name}-{kind}.html")
    allm, contact = score.mean("all"), score.mean("contact")
    per_joint = np.zeros(len(truth.joint_names))
    for gi, frame in enumerate(truth.frames):
        d, _ = cKDTree(result.positions[result.frame_index(frame)]).query(truth.positions[gi])
        per_joint += d / truth.height
    per_joint /= len(truth.frames)
    worst = np.argsort(per_joint)[::-1][:4]
    raw = json.loads((capture / "ground_truth.json").read_text())["frames"]
    border = [f["frame"] for f in raw if f.get("silhouette_border")]
    return {"border_frames": border if kind == "multiview" else [],
            "frames": allm["frames"], "r_detection": allm["r_detection"],
            "e_dist": allm["e_dist"], "chamfer": allm["chamfer"], "joints": allm["joints"],
            "joints_max": int(max(s.n_joints for s in score.per_frame)),
            "contact_frames": contact["frames"], "contact_e_dist": contact.get("e_dist"),
            "coherent_frames": int(score.coherent.sum()), "seconds": seconds,
            "fps": len(truth.frames) / seconds,
            "worst_joints": {truth.joint_names[i]: round(float(per_joint[i]), 4) for i in worst},
            "per_joint_e_dist": {n: round(float(v), 5)
                                 for n, v in zip(truth.joint_names, per_joint)}}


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


def _fmt(v, spec, width):
    return f"{'-':>{width}}" if v is None else f"{v:>{width}{spec}}"


def row_text(group, name, kind, r) -> str:
    if "error" in r:
        return f"{name:<28}{group:<8}{kind:<10} ERROR {r['error']}"
    return (f"{name:<28}{group:<8}{kind:<10}{r['frames']:>4}{r['r_detection']:>7.3f}"
            f"{r['e_dist']:>8.4f}{r['chamfer']:>9.4f}{r['joints']:>7.1f}"
            f"{_fmt(r['contact_e_dist'], '.4f', 9)}{r['contact_frames']:>5}{r['fps']:>7.2f}"
            f"   {', '.join(f'{k} {v:.3f}' for k, v in list(r['worst_joints'].items())[:3])}")


HEADER = (f"{'case':<28}{'half':<8}{'input':<10}{'n':>4}{'R':>7}{'E_dist':>8}{'chamfer':>9}"
          f"{'joints':>7}{'E_cont':>9}{'n_c':>5}{'fps':>7}   worst joints (mean distance, H)")


def aggregate(rows: list) -> dict:
    """Worst case and mean of a list of result rows (errors count as failures)."""
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return {"cases": len(rows), "errors": len(rows)}
    contact = [r["contact_e_dist"] for r in ok if r["contact_e_dist"] is not None]
    agg = {"cases": len(rows), "errors": len(rows) - len(ok)}
    agg["worst"] = {"r_detection": min(r["r_detection"] for r in ok),
                    "e_dist": max(r["e_dist"] for r in ok),
                    "chamfer": max(r["chamfer"] for r in ok),
                    "joints": max(r["joints_max"] for r in ok),
                    "contact_e_dist": max(contact) if contact else None}
    agg["worst_case"] = {"r_detection": min(ok, key=lambda r: r["r_detection"])["case"],
                         "e_dist": max(ok, key=lambda r: r["e_dist"])["case"]}
    agg["mean"] = {"r_detection": float(np.mean([r["r_detection"] for r in ok])),
                   "e_dist": float(np.mean([r["e_dist"] for r in ok])),
                   "chamfer": float(np.mean([r["chamfer"] for r in ok])),
                   "joints": float(np.mean([r["joints"] for r in ok])),
                   "contact_e_dist": float(np.mean(contact)) if contact else None}
    return agg


def print_aggregate(group, kind, agg):
    e_target = TARGETS[f"e_dist_{kind}"]
    if "worst" not in agg:
        print(f"{group:<8}{kind:<10} all {agg['cases']} cases failed")
        return
    w, m = agg["worst"], agg["mean"]

    def mark(ok):
        return "ok" if ok else "MISS"
    ce = w["contact_e_dist"]
    print(f"{group:<8}{kind:<10} worst: R {w['r_detection']:.3f} "
          f"[{mark(w['r_detection'] >= TARGETS['r_detection'])}]  E {w['e_dist']:.4f} "
          f"[{mark(w['e_dist'] <= e_target)}]  contact E "
          f"{'-' if ce is None else f'{ce:.4f}'} "
          f"[{mark(ce is None or ce <= TARGETS['contact_e_dist'])}]  joints {w['joints']} "
          f"[{mark(w['joints'] <= TARGETS['joints'])}]  chamfer {w['chamfer']:.4f}"
          f"  (R: {agg['worst_case']['r_detection']}, E: {agg['worst_case']['e_dist']})"
          + (f"  {agg['errors']} FAILED" if agg["errors"] else ""))
    mce = m["contact_e_dist"]
    print(f"{'':<8}{'':<10} mean:  R {m['r_detection']:.3f}       E {m['e_dist']:.4f}       "
          f"contact E {'-' if mce is None else f'{mce:.4f}'}       joints {m['joints']:.1f}"
          f"     chamfer {m['chamfer']:.4f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="all",
                        help="tuning, heldout, all, legacy, or comma-separated case names")
    parser.add_argument("--input", choices=("meshes", "multiview", "both"), default="meshes")
    parser.add_argument("--frames", type=int, default=None,
                        help=f"frames per case (default {corpus.FRAMES}; legacy "
                             f"{corpus.LEGACY_FRAMES})")
    parser.add_argument("--out", default=str(ROOT / "build" / "bench_kinematics"))
    parser.add_argument("--jobs", type=int, default=None,
                        help="worker processes (capture generation and the shape stage)")
    parser.add_argument("--reuse-shape", action="store_true",
                        help="cache per-frame shape structures between runs")
    parser.add_argument("--hull-pitch", choices=("default", "voxel"), default="default",
                        help="multi-view voxel: the pipeline's default resolution, or the "
                             "mesh's voxel H / 128")
    parser.add_argument("--reports", metavar="DIR",
                        help="write each case's quality report and an index.html there")
    parser.add_argument("--write-views", action="store_true",
                        help="write the 15 views with the captures even for --input meshes "
                             "(a later multi-view run reuses them)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kinds = ["meshes", "multiview"] if args.input == "both" else [args.input]
    cases = select(args.cases, args.frames)
    cameras = corpus.CAMERAS if "multiview" in kinds or args.write_views else 0
    print(f"targets (worst case): R >= {TARGETS['r_detection']}, E_dist <= "
          f"{TARGETS['e_dist_meshes']} H from meshes, <= {TARGETS['e_dist_multiview']} H from "
          f"15 views, contact E_dist <= {TARGETS['contact_e_dist']} H, joints <= "
          f"{TARGETS['joints']}, multi-view within {TARGETS['multiview_minus_meshes']} H of "
          f"meshes")
    print(f"{len(cases)} cases x {len(kinds)} inputs, captures in {out / 'captures'}")
    print(HEADER, flush=True)
    summary_path = out / "summary.json"
    summary = {}
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text()).get("cases", {})
        except (OSError, json.JSONDecodeError):
            summary = {}
    rows = []
    aggregates = {}
    index = []

    def write_summary():
        doc = {"targets": TARGETS, "cases": summary, "last_run": {
            "argv": sys.argv[1:] if argv is None else list(argv), "aggregates": aggregates,
            "rows": [f"{r['case']}/{r['input']}" for r in rows]}}
        tmp = summary_path.with_name(summary_path.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, summary_path)

    for group, name, make_motion in cases:
        capture = ensure_capture(name, make_motion, out, cameras, args.jobs or 2)
        for kind in kinds:
            try:
                r = run_case(capture, kind, args.jobs, args.reuse_shape, out, args.hull_pitch,
                             args.reports)
            except Exception as exc:  # a failing case is a figure of the benchmark, not a stop
                first = str(exc).splitlines()[0] if str(exc) else ""
                r = {"error": f"{type(exc).__name__}: {first}"}
            r.update(case=name, half=group, input=kind)
            if args.reports and "error" not in r:
                from core.output import report
                index.append({"name": f"{name}-{kind}",
                              "report": Path(args.reports) / f"{name}-{kind}.html",
                              "r_detection": r["r_detection"], "e_dist": r["e_dist"],
                              "joints": r["joints"], "frames": r["frames"],
                              "seconds": r["seconds"]})
                report.write_index(Path(args.reports) / "index.html", index)
            if kind == "multiview":
                r["hull_pitch"] = args.hull_pitch
            rows.append(r)
            summary[f"{name}/{kind}"] = r
            print(row_text(group, name, kind, r), flush=True)
            if r.get("border_frames"):
                print(f"  WARNING {name}: silhouettes touch the image border in frames "
                      f"{r['border_frames']}", flush=True)
            write_summary()  # after every case, so an interrupted run keeps its figures
    print()
    for group in ("tuning", "heldout", "legacy"):
        for kind in kinds:
            sel = [r for r in rows if r["half"] == group and r["input"] == kind]
            if sel:
                aggregates[f"{group}/{kind}"] = agg = aggregate(sel)
                print_aggregate(group, kind, agg)
    if len(kinds) == 2:
        print(f"\nE_dist multi-view minus meshes (target |diff| <= "
              f"{TARGETS['multiview_minus_meshes']} H):")
        for group in ("tuning", "heldout", "legacy"):
            diffs = []
            for name in [n for g, n, _ in cases if g == group]:
                a = next(r for r in rows if r["case"] == name and r["input"] == "meshes")
                b = next(r for r in rows if r["case"] == name and r["input"] == "multiview")
                if "error" in a or "error" in b:
                    continue
                d = b["e_dist"] - a["e_dist"]
                diffs.append(d)
                summary[f"{name}/multiview"]["multiview_minus_meshes"] = d
                print(f"  {name:<28}{group:<8}{d:+.4f}")
            if diffs:
                worst = max(diffs, key=abs)
                aggregates[f"{group}/multiview_minus_meshes"] = {"worst": worst,
                                                                 "mean": float(np.mean(diffs))}
                print(f"  {group:<8} worst {worst:+.4f} "
                      f"[{'ok' if abs(worst) <= TARGETS['multiview_minus_meshes'] else 'MISS'}]"
                      f"  mean {np.mean(diffs):+.4f}")
    write_summary()
    print(f"\nsummary: {summary_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

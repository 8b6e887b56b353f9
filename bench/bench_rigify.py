"""How closely the Rigify rig (Rigify Rig, ``batch.py --rigify``) reproduces a result, and its cost.

For each case the extracted armature is built (``operators.armature.build_armature``), then the
Rigify rig (``operators.rigify_rig.build_rigify``); the deform bones' ends (``DEF-*``) are read
back on every frame with the limbs in IK (as generated) and in FK, and compared with the
result's joints. Prints, per case, the worst and mean distance in % of the body height H, and the
seconds the rig took (fit + generate + bake).

Cases: the synthetic motions' whole canonical skeletons (clavicles and toe tips included, real
proportions: ``core.synthetic.captures.motion_result``) -- the procedural walk, arm swing and
self-contact, and the CMU clips of tests/data (every 4th frame of the 120 fps clip) -- and any
result JSON given with ``--result``.

    .venv/bin/python bench/bench_rigify.py [--frames 60] [--cases walk,cmu_131_01]
                                           [--result OUT.json ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from importlib import import_module
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CASES = ["walk", "arm_swing", "self_contact", "cmu_131_01", "cmu_131_02", "cmu_131_03"]
TARGET = 0.01  # issue 13: deform bones within 1% H on every frame


def case_result(case: str, frames: int):
    from core.synthetic import captures as synthetic
    if case.startswith("cmu_"):
        motion = synthetic.bvh_motion(ROOT / "tests" / "data" / f"{case}.bvh", height=1.75,
                                      stride=4, start=120, count=frames)
    else:
        motion = {"walk": synthetic.walk, "arm_swing": synthetic.arm_swing,
                  "self_contact": synthetic.self_contact}[case](frames=frames, fps=30.0,
                                                                height=1.75)
    return synthetic.motion_result(motion), 1.75


def deform_points(layout, result, rest) -> dict:
    """Joint -> (deform bone, tail?) of the generated rig: every joint that a fitted metarig
    bone starts at (or, for the tips, ends at)."""
    ends = {}
    for tail in (False, True):
        for bone, spot in layout.items():
            point = spot.tail if tail else spot.head
            for joint, position in rest.items():
                if np.linalg.norm(position - point) < 1e-9:
                    ends.setdefault(joint, ("DEF-" + bone, tail))
    return ends


def measure(context, rig, result, ends, height) -> np.ndarray:
    rig.update_tag()
    err = np.empty((result.n_frames, len(ends)))
    world = np.array(rig.matrix_world)
    for f, frame in enumerate(result.frames):
        context.scene.frame_set(frame)
        for k, (joint, (bone, tail)) in enumerate(ends.items()):
            pb = rig.pose.bones[bone]
            p = world[:3, :3] @ np.array(pb.tail if tail else pb.head) + world[:3, 3]
            err[f, k] = np.linalg.norm(p - result.positions[f, result.joint_index(joint)])
    return err / height


def run(name, result, height, pkg) -> dict:
    import bpy
    armature = import_module(pkg.__name__ + ".operators.armature")
    writers = import_module(pkg.__name__ + ".operators.writers")
    rigify_rig = import_module(pkg.__name__ + ".operators.rigify_rig")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    context = bpy.context
    source = armature.build_armature(context, result, name="Bench")
    writers.store_result(source, result)
    start = time.perf_counter()
    _, rig = rigify_rig.build_rigify(context, source, result)
    seconds = time.perf_counter() - start
    layout, _ = rigify_rig.human_layout(source, result)
    ends = deform_points(layout, result, rigify_rig.source_bones(source, result)[0])
    switches = [rig.pose.bones[f"{limb}_parent{side}"] for limb in ("thigh", "upper_arm")
                for side in (".L", ".R")]
    err_ik = measure(context, rig, result, ends, height)
    for pb in switches:
        pb["IK_FK"] = 1.0
    err_fk = measure(context, rig, result, ends, height)
    return {"case": name, "frames": result.n_frames, "joints": len(ends),
            "ik_max": err_ik.max(), "ik_mean": err_ik.mean(), "fk_max": err_fk.max(),
            "fk_mean": err_fk.mean(), "seconds": seconds}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--result", nargs="*", default=[], help="result JSON files")
    args = parser.parse_args(argv)
    import batch
    pkg = batch.package()
    read_result = import_module(pkg.__name__ + ".core.formats.result").read_result
    rows = []
    for case in [c for c in args.cases.split(",") if c]:
        result, height = case_result(case, args.frames)
        rows.append(run(case, result, height, pkg))
    for path in args.result:
        result = read_result(path)
        rest = result.rest_positions()
        rows.append(run(Path(path).name, result, float(np.ptp(rest[:, 2])), pkg))
    print(f"{'case':<16}{'frames':>7}{'joints':>7}{'IK max %H':>11}{'IK mean':>9}"
          f"{'FK max %H':>11}{'FK mean':>9}{'rig s':>8}")
    for r in rows:
        print(f"{r['case']:<16}{r['frames']:>7}{r['joints']:>7}{100 * r['ik_max']:>11.4f}"
              f"{100 * r['ik_mean']:>9.4f}{100 * r['fk_max']:>11.4f}{100 * r['fk_mean']:>9.4f}"
              f"{r['seconds']:>8.2f}")
    worst = max(max(r["ik_max"], r["fk_max"]) for r in rows) if rows else 0.0
    print(f"worst {100 * worst:.4f}% H (target {100 * TARGET:.0f}% H): "
          f"{'met' if worst <= TARGET else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

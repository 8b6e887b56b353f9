"""Export benchmark: BVH and FBX read back against the result on every frame (issue 13).

For each result JSON given (``batch.py --json``), and for rigid fast clips made from the CMU
clips in tests/data (``tests/rigid_motion.py``), the BVH is written and read back by Blender's
BVH importer at its default options, the FBX through ``operators.writers.write_fbx`` (which
reads it back with Blender's FBX importer at its defaults). Printed: the largest joint error
over all frames in % of H, or the writer's refusal.

    .venv/bin/python bench/bench_exports.py [RESULT.json ...]
"""

from __future__ import annotations

import sys
import tempfile
from importlib import import_module
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import batch  # noqa: E402


def _bvh_in_blender(bpy, bvh_export, result, path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path))
    obj = bpy.context.view_layer.objects.active
    pose = bvh_export.solve_pose(result)
    readers = bvh_export.joint_readers(pose, result.positions[pose.rest_index])
    got = np.full(result.positions.shape, np.nan)
    for f in range(result.n_frames):
        bpy.context.scene.frame_set(1 + f)
        world = np.array(obj.matrix_world)
        for j, (b, end) in readers.items():
            pb = obj.pose.bones[pose.bone_names[b]]
            p = np.array(pb.head if end == "head" else pb.tail)
            got[f, j] = world[:3, :3] @ p + world[:3, 3]
    joints = sorted(readers)
    err = np.linalg.norm(got[:, joints] - result.positions[:, joints], axis=2)
    return float(err.max()) / bvh_export.body_height(result)


def bench(name, result, bpy, pkg):
    bvh_export = import_module(f"{pkg}.core.output.bvh_export")
    errors = import_module(f"{pkg}.core.errors")
    armature = import_module(f"{pkg}.operators.armature")
    writers = import_module(f"{pkg}.operators.writers")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "out.bvh"
        try:
            bvh_export.write_bvh(result, path)
            bvh = f"BVH {100 * _bvh_in_blender(bpy, bvh_export, result, path):.4f}% H"
        except errors.ReebRigError as exc:
            bvh = f"BVH refused: {exc}"
        bpy.ops.wm.read_factory_settings(use_empty=True)
        arm = armature.build_armature(bpy.context, result, name="Bench")
        writers.store_result(arm, result)
        try:
            worst = writers.write_fbx(str(Path(tmp) / "out.fbx"), {"armature": arm})
            fbx = f"FBX {100 * worst:.4f}% H"
        except errors.ReebRigError as exc:
            fbx = f"FBX refused: {exc}"
    print(f"{name:34s} {result.n_frames:4d} frames  {bvh}  |  {fbx}", flush=True)


def main(argv=None) -> int:
    import bpy
    from rigid_motion import rigid_clip_result
    pkg = batch.package().__name__
    result_mod = import_module(f"{pkg}.core.formats.result")
    cases = [(f"{clip} stride {stride} spin {spin}", rigid_clip_result(clip, frames=60,
                                                                        stride=stride, spin=spin))
             for clip in ("cmu_131_01.bvh", "cmu_131_02.bvh", "cmu_131_03.bvh")
             for stride, spin in ((4, 0.0), (15, 0.9))]
    for path in (argv if argv is not None else sys.argv[1:]):
        cases.append((Path(path).name, result_mod.read_result(path)))
    for name, result in cases:
        bench(name, result, bpy, pkg)
    return 0


if __name__ == "__main__":
    sys.exit(main())

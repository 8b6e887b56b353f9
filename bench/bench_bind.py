"""Bind benchmark: the bound mesh against the captured surface on real captures (issue 13).

For each capture (a folder of ``REALDATA``) and its result JSON (``batch.py --json``, found as
``RESULTS/<name>.json``), the rest frame's captured mesh is bound to the result's bones and
posed on every ``--every``-th frame by linear blend skinning (what the Armature modifier does),
first with the rest-frame weights (:func:`core.output.skinning.skin_weights`, as Extract binds
today) and then with the weights refined against the captured frames
(:func:`core.output.refine.refine_weights`, then :func:`core.output.refine.relax_stretch`, as
the pipeline binds). Printed per capture, in % of the body height H (the
rest mesh's vertical extent): the mean and worst-frame symmetric chamfer to the captured surface
(``--samples`` points a side) and the largest face stretch (posed / rest edge length) with the
number of faces stretched beyond 3x.

    .venv/bin/python batch.py --meshes /work/realdata/samba --json RESULTS/samba.json
    .venv/bin/python bench/bench_bind.py /work/realdata --results RESULTS
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.capture.meshes import open_capture  # noqa: E402
from core.formats.result import read_result  # noqa: E402
from core.output import refine, skinning  # noqa: E402

CAPTURES = ("samba", "crane", "pdance", "horse-gallop")


def evaluate(capture, rest, weights, rot, trans, result, frames, samples):
    """Chamfers (in H) and face stretch of the posed rest mesh on the given result frames."""
    height = float(np.ptp(rest.vertices[:, 2]))
    chamfers, worst_ratio, stretched = [], 0.0, 0
    for frame in frames:
        f = result.frames.index(frame)
        posed = refine.skin(np.asarray(rest.vertices), weights, rot[f], trans[f])
        mesh = trimesh.Trimesh(posed, rest.faces, process=False)
        target = capture.load(capture.frames.index(frame))
        chamfers.append(refine.chamfer(mesh, target, samples=samples) / height)
        mask, ratio = refine.stretched_faces(rest.faces, np.asarray(rest.vertices), posed)
        worst_ratio = max(worst_ratio, float(ratio.max()))
        stretched = max(stretched, int(mask.sum()))
    return np.array(chamfers), worst_ratio, stretched


def bench(name, folder, result_path, every, fit_frames, samples):
    t0 = time.time()
    result = read_result(result_path)
    capture = open_capture(folder)
    pose, rot, trans = refine.bone_motions(result)
    rest_frame = result.frames[pose.rest_index]
    rest = capture.load(capture.frames.index(rest_frame))
    height = float(np.ptp(rest.vertices[:, 2]))
    verts = np.asarray(rest.vertices)
    weights = skinning.skin_weights(verts, rest.faces, pose.rest_head, pose.rest_tail)
    frames = [f for f in result.frames[::every] if f in capture.frames]
    before = evaluate(capture, rest, weights, rot, trans, result, frames, samples)
    step = max(1, len(result.frames) // fit_frames)
    fit = [f for f in result.frames[::step] if f in capture.frames]
    surfaces = [capture.load(capture.frames.index(f)) for f in fit]
    idx = [result.frames.index(f) for f in fit]
    t1 = time.time()
    refined = refine.refine_weights(
        verts, rest.faces, weights, rot[idx], trans[idx], surfaces, height,
        bone_distance=skinning.segment_distances(verts, pose.rest_head, pose.rest_tail))
    refined = refine.relax_stretch(verts, rest.faces, refined, rot[idx], trans[idx])
    t_fit = time.time() - t1
    after = evaluate(capture, rest, refined, rot, trans, result, frames, samples)
    for label, (ch, ratio, count) in (("rest-frame weights", before), ("refined", after)):
        print(f"{name:14s} {label:18s} chamfer mean {100 * ch.mean():5.2f}% H  worst "
              f"{100 * ch.max():5.2f}% H (frame {frames[int(ch.argmax())]})  max stretch "
              f"{ratio:5.2f}x  faces > 3x: {count}")
    print(f"{name:14s} H {height:.3f}, {len(verts)} vertices, {len(frames)} frames scored, "
          f"{len(fit)} fitted; refinement {t_fit:.0f} s, total {time.time() - t0:.0f} s",
          flush=True)
    return before, after


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("realdata", help="folder holding the capture folders")
    parser.add_argument("--results", required=True, help="folder of <capture>.json results")
    parser.add_argument("--names", nargs="*", default=list(CAPTURES))
    parser.add_argument("--every", type=int, default=8, help="score every N-th frame")
    parser.add_argument("--fit-frames", type=int, default=24, help="frames the refinement fits")
    parser.add_argument("--samples", type=int, default=20000, help="chamfer samples a side")
    args = parser.parse_args(argv)
    for name in args.names:
        path = Path(args.results) / f"{name}.json"
        if not path.exists():
            print(f"{name:14s} skipped: no {path}")
            continue
        bench(name, Path(args.realdata) / name, path, args.every, args.fit_frames, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())

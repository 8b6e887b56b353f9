"""Bind benchmark: the bound mesh against the captured surface on real captures (issue 13).

For each capture (a folder of ``REALDATA``) and its result JSON (``batch.py --json``, found as
``RESULTS/<name>.json``), the rest frame's captured mesh is bound to the result's bones and
posed on every ``--every``-th frame by linear blend skinning (what the Armature modifier does),
first with the rest-frame weights (:func:`core.output.skinning.skin_weights`) and the result's
motions, then as the pipeline binds (:func:`core.output.bind.fit_bind`: weights fitted to the
captured frames, the bones' roll fitted on every frame and carried into the result's
``extras["twist"]``), scored with the motions the armature keyed from that result carries. A
result written by a ``batch.py`` that already binds this way carries a fitted roll; the fit
then starts from it. Printed per capture, in % of the body height H (the
rest mesh's vertical extent): the mean and worst-frame symmetric chamfer to the captured surface
(``--samples`` points a side) and the largest face stretch (posed / rest edge length) with the
number of faces stretched beyond 3x (against the bind's rest shape, and against the captured
rest frame).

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
from core import pipeline  # noqa: E402
from core.output import bind, refine, skinning  # noqa: E402

CAPTURES = ("samba", "crane", "pdance", "horse-gallop")


def evaluate(capture, rest, weights, rot, trans, result, frames, samples, bound=None):
    """Chamfers (in H) and face stretch of the posed rest mesh on the given result frames.

    ``bound`` (V, 3): the bind's rest shape (default the captured rest frame); faces are
    counted stretched against it and, separately, against the captured rest frame."""
    height = float(np.ptp(rest.vertices[:, 2]))
    bound = np.asarray(rest.vertices) if bound is None else bound
    chamfers, worst_ratio, stretched, stretched_captured = [], 0.0, 0, 0
    for frame in frames:
        f = result.frames.index(frame)
        posed = refine.skin(bound, weights, rot[f], trans[f])
        mesh = trimesh.Trimesh(posed, rest.faces, process=False)
        target = capture.load(capture.frames.index(frame))
        chamfers.append(refine.chamfer(mesh, target, samples=samples) / height)
        mask, ratio = refine.stretched_faces(rest.faces, bound, posed)
        worst_ratio = max(worst_ratio, float(ratio.max()))
        stretched = max(stretched, int(mask.sum()))
        mask = refine.stretched_faces(rest.faces, np.asarray(rest.vertices), posed)[0]
        stretched_captured = max(stretched_captured, int(mask.sum()))
    return np.array(chamfers), worst_ratio, stretched, stretched_captured


def bench(name, folder, result_path, every, fit_frames, samples, twist=True, roll_every=1,
          jobs=1, options=None):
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
    t1 = time.time()
    available = set(capture.frames)
    steps = bind.fit_bind(result, rest,
                          lambda f: capture.load(capture.frames.index(f)) if f in available
                          else None,
                          pipeline._refine_frames(result, capture, fit_frames), height,
                          twist=twist, roll_every=roll_every, workers=jobs,
                          **(options or {}))
    while True:
        try:
            next(steps)
        except StopIteration as stop:
            refined, new_twist, _, _, bound = stop.value
            break
    t_fit = time.time() - t1
    if new_twist is not None:
        result.extras["twist"] = new_twist
    # Scored with the motions the exported armature carries (the result with the fitted roll).
    _, rot, trans = refine.bone_motions(result)
    after = evaluate(capture, rest, refined, rot, trans, result, frames, samples, bound)
    for label, (ch, ratio, count, count_captured) in (("rest-frame weights", before),
                                                      ("bind", after)):
        print(f"{name:14s} {label:18s} chamfer mean {100 * ch.mean():5.2f}% H  worst "
              f"{100 * ch.max():5.2f}% H (frame {frames[int(ch.argmax())]})  max stretch "
              f"{ratio:5.2f}x  faces > 3x: {count} (against the captured rest frame: "
              f"{count_captured})")
    print(f"{name:14s} H {height:.3f}, {len(verts)} vertices, {len(frames)} frames scored, "
          f"{min(fit_frames, len(result.frames))} fitted, roll on every {roll_every} of "
          f"{len(result.frames)} frames: "
          f"bind {t_fit:.0f} s, total {time.time() - t0:.0f} s", flush=True)
    return before, after


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("realdata", help="folder holding the capture folders")
    parser.add_argument("--results", required=True, help="folder of <capture>.json results")
    parser.add_argument("--names", nargs="*", default=list(CAPTURES))
    parser.add_argument("--every", type=int, default=8, help="score every N-th frame")
    parser.add_argument("--fit-frames", type=int, default=24, help="frames the refinement fits")
    parser.add_argument("--samples", type=int, default=20000, help="chamfer samples a side")
    parser.add_argument("--roll-every", type=int, default=bind.ROLL_EVERY,
                        help="fit the roll on every N-th frame (interpolated between)")
    parser.add_argument("--jobs", type=int, default=2,
                        help="threads of the bind's closest-point queries (batch.py's --jobs)")
    parser.add_argument("--no-twist", action="store_true",
                        help="keep the result's bone roll (fit the weights only)")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                        help="another keyword of core.output.bind.fit_bind (a number)")
    args = parser.parse_args(argv)
    options = {k: float(v) if "." in v else int(v)
               for k, v in (o.split("=", 1) for o in args.option)}
    for name in args.names:
        path = Path(args.results) / f"{name}.json"
        if not path.exists():
            print(f"{name:14s} skipped: no {path}")
            continue
        bench(name, Path(args.realdata) / name, path, args.every, args.fit_frames, args.samples,
              twist=not args.no_twist, roll_every=args.roll_every, jobs=args.jobs,
              options=options)
    return 0


if __name__ == "__main__":
    sys.exit(main())

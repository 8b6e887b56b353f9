"""Benchmark: multi-view silhouettes -> visual hull -> surface (paper steps 1-2).

15 cameras at 320 x 320 (``core.capture.cameras.ring_rig``, as in the paper's experiment) around a
moving synthetic body. The silhouettes are rendered into the DESIGN.md capture contract in a
temporary directory; then for each effective resolution the script times, per frame, the
reading of the 15 PNGs, the coarse-to-fine carving and the surface (marching cubes, largest
component, 0.4-voxel blur and decimation to the vertex budget as ``MultiViewCapture.load``
does), and reports the hull's accuracy: the symmetric chamfer distance between the hull surface
and the true surface, over the body height H (also for the raw, unblurred surface), and the
surfaces' genus.
With ``--end-to-end`` it also runs the whole pipeline on the multi-view capture and on the
same capture's meshes and prints R_detection / E_dist of both (Eq. 7-9).

The body comes from ``core.synthetic.captures`` when that module offers a walk, else from a union of
capsules swinging its limbs (``--capsules`` forces it).

    .venv/bin/python bench/bench_visual_hull.py [--frames 8] [--resolutions 128 256]
                                                [--end-to-end]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core.capture.cameras import ring_rig, ring_volume, write_cameras_json  # noqa: E402
from core.capture.multiview import MultiViewCapture  # noqa: E402
from core.capture.silhouette import render_silhouette, write_silhouette_png  # noqa: E402
from core.capture.surface import mesh_from_field  # noqa: E402
from core.capture.visual_hull import carve, cone_volume, decimate_hull, hull_mesh  # noqa: E402


def capsule_walk(n_frames: int, height: float = 1.75, pitch: float = 0.006):
    """A walking union of capsules: (meshes, H). Limbs swing with the phase of the frame."""
    H = height
    meshes = []
    for f in range(n_frames):
        ph = 2 * np.pi * f / max(n_frames, 1)
        sw = 0.45 * np.sin(ph)
        hip_l, hip_r = np.array([0.09, 0, 0.53]) * H, np.array([-0.09, 0, 0.53]) * H
        sh_l, sh_r = np.array([0.2, 0, 0.81]) * H, np.array([-0.2, 0, 0.81]) * H
        leg = 0.49 * H
        arm = 0.33 * H

        def limb(root, length, angle, bend=0.0):
            knee = root + 0.5 * length * np.array([0, -np.sin(angle), -np.cos(angle)])
            a2 = angle + bend
            return [(root, knee), (knee, knee + 0.5 * length * np.array([0, -np.sin(a2), -np.cos(a2)]))]

        segs = [((0, 0, 0.55 * H), (0, 0, 0.78 * H)), ((0, 0, 0.87 * H), (0, 0, 0.93 * H)),
                ((0.17 * H, 0, 0.8 * H), (-0.17 * H, 0, 0.8 * H))]
        radii = [0.1 * H, 0.06 * H, 0.045 * H]
        for segs_l, r in ((limb(hip_l, leg, sw, 0.3 * max(0, -sw)), 0.045 * H),
                          (limb(hip_r, leg, -sw, 0.3 * max(0, sw)), 0.045 * H),
                          (limb(sh_l, arm, -0.6 * sw, -0.3), 0.028 * H),
                          (limb(sh_r, arm, 0.6 * sw, -0.3), 0.028 * H)):
            segs += segs_l
            radii += [r, 0.85 * r]
        segs = np.array(segs, dtype=float)
        radii = np.array(radii)

        def sdf(X, segs=segs, radii=radii):
            d = np.full(X.shape[:-1], np.inf)
            for (a, b), r in zip(segs, radii):
                ab = b - a
                t = np.clip(((X - a) @ ab) / (ab @ ab), 0, 1)
                d = np.minimum(d, np.linalg.norm(X - (a + t[..., None] * ab), axis=-1) - r)
            return d

        lo = segs.reshape(-1, 3).min(0) - radii.max() - 2 * pitch
        hi = segs.reshape(-1, 3).max(0) + radii.max() + 2 * pitch
        axes = [np.arange(a, b, pitch) for a, b in zip(lo, hi)]
        X = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        mesh = mesh_from_field(sdf(X), lo, pitch, level=0.0, inside_is_low=True)
        mesh.apply_translation((0, 0, -mesh.bounds[0, 2] + 0.0))
        meshes.append(mesh)
    return meshes, H, "capsule walk"


def synthetic_capture(root: Path, n_frames: int):
    """core.synthetic.captures's procedural walk written with 15 ring cameras at 320 x 320:
    (capture dir, true meshes, H, label), or None when core.synthetic.captures is missing."""
    try:
        from core.synthetic import captures as synthetic
    except ImportError:
        return None
    import trimesh

    motion = synthetic.walk(frames=n_frames)
    summary = synthetic.write_capture(root, motion, cameras=15, image_size=320, jobs=1)
    meshes = [trimesh.load(root / "meshes" / f"frame_{int(f):04d}.ply", process=False)
              for f in summary.frames]
    return (root / "multiview", meshes, float(summary.height),
            f"core.synthetic.captures.walk({n_frames}), written by write_capture in "
            f"{summary.seconds / n_frames:.2f} s/frame")


def capsule_capture(root: Path, n_frames: int):
    """The capsule walk rendered by 15 ring cameras at 320 x 320 into ``root``."""
    meshes, H, label = capsule_walk(n_frames)
    cams = ring_rig(15, width=320, height=320)
    write_cameras_json(root / "cameras.json", cams, volume=ring_volume())
    t0 = time.perf_counter()
    for f, mesh in enumerate(meshes, start=1):
        for cam in cams:
            (root / cam.name).mkdir(exist_ok=True)
            write_silhouette_png(root / cam.name / f"{f:04d}.png",
                                 render_silhouette(cam, mesh.vertices, mesh.faces))
    dt = (time.perf_counter() - t0) / len(meshes)
    label += (f"; render + write 15 silhouettes {dt:.3f} s/frame "
              f"({np.mean([len(m.faces) for m in meshes]):.0f} faces)")
    return root, meshes, H, label


def chamfer(hull, truth, n=30000, seed=0):
    """Symmetric chamfer distance (mean of both directions' mean nearest distances)."""
    from scipy.spatial import cKDTree
    import trimesh

    a = trimesh.sample.sample_surface(hull, n, seed=seed)[0]
    b = trimesh.sample.sample_surface(truth, n, seed=seed + 1)[0]
    d_ab = cKDTree(b).query(a)[0].mean()
    d_ba = cKDTree(a).query(b)[0].mean()
    return 0.5 * (d_ab + d_ba), d_ab, d_ba


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--resolutions", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--capsules", action="store_true", help="use the capsule body")
    ap.add_argument("--repeat", type=int, default=2, help="timing passes (best kept)")
    ap.add_argument("--end-to-end", action="store_true",
                    help="also run the pipeline on multi-view and mesh input and score both")
    ap.add_argument("--jobs", type=int, default=1, help="pipeline workers for --end-to-end")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        made = None if args.capsules else synthetic_capture(Path(tmp), args.frames)
        root, meshes, H, label = made if made else capsule_capture(Path(tmp), args.frames)
        print(f"body: {label}; {len(meshes)} frames, H = {H:.2f} m; 15 cameras at 320x320")
        cams = MultiViewCapture(root).cameras

        for res in args.resolutions:
            cap = MultiViewCapture(root, resolution=res)
            best = None
            cpu0 = time.process_time()
            for _ in range(args.repeat):
                t_read = t_carve = t_surf = 0.0
                hulls = []
                for i in range(len(cap.frames)):
                    a = time.perf_counter()
                    masks = cap.masks(i)
                    b = time.perf_counter()
                    hull = cap.carve(i, masks)
                    c = time.perf_counter()
                    surf = hull_mesh(hull, smooth=cap.smooth)
                    if cap.vertex_budget:
                        surf = decimate_hull(surf, cap.vertex_budget)
                    d = time.perf_counter()
                    t_read += b - a
                    t_carve += c - b
                    t_surf += d - c
                    hulls.append((hull, surf))
                n = len(cap.frames)
                times = (t_read / n, t_carve / n, t_surf / n)
                if best is None or sum(times) < sum(best):
                    best = times
            cpu = (time.process_time() - cpu0) / (args.repeat * len(cap.frames))
            r, cv, s = best
            ch = [chamfer(surf, m) for (_, surf), m in zip(hulls, meshes)]
            ch0 = [chamfer(hull_mesh(h), m)[0] for (h, _), m in zip(hulls, meshes)]
            genus = [1 - sf.euler_number // 2 for _, sf in hulls]
            vols = [surf.volume / m.volume for (_, surf), m in zip(hulls, meshes)]
            print(f"{res}^3 effective (pitch {hulls[0][0].pitch * 1000:.1f} mm): "
                  f"{r + cv + s:.3f} s/frame = read {r:.3f} + carve {cv:.3f} + surface {s:.3f} "
                  f"(CPU {cpu:.3f} s/frame); "
                  f"chamfer/H {np.mean([c[0] for c in ch]) / H:.4f} "
                  f"(hull->true {np.mean([c[1] for c in ch]) / H:.4f}, "
                  f"true->hull {np.mean([c[2] for c in ch]) / H:.4f}; unsmoothed "
                  f"{np.mean(ch0) / H:.4f}); "
                  f"volume hull/true {np.mean(vols):.3f}; "
                  f"{np.mean([len(sf.faces) for _, sf in hulls]):.0f} faces; genus "
                  f"{min(genus)}-{max(genus)}")
        # With the per-frame silhouette-cone region (tight=True) instead of the whole volume.
        cap = MultiViewCapture(root, resolution=args.resolutions[0])
        masks = [cap.masks(i) for i in range(len(cap.frames))]
        res = args.resolutions[0]
        a = time.perf_counter()
        for m in masks:
            carve(cams, m, cap.volume, resolution=res, region=cone_volume(cams, m))
        b = time.perf_counter()
        for m in masks:
            cone_volume(cams, m)
        c = time.perf_counter()
        print(f"{res}^3 carving restricted to the silhouette cones (tight=True): "
              f"{(b - a) / len(masks):.3f} s/frame, of which the cones' LP "
              f"{(c - b) / len(masks):.3f} s/frame")
        if args.end_to_end and (root.parent / "ground_truth.json").is_file():
            end_to_end(root, args.resolutions, args.jobs)


def end_to_end(mv_dir: Path, resolutions, jobs):
    """Whole pipeline on the multi-view capture (each resolution) and on its meshes."""
    from core.errors import ReebRigError
    from core.output.evaluate import read_ground_truth, score_sequence
    from core.pipeline import PipelineOptions, run_pipeline

    truth = read_ground_truth(mv_dir.parent / "ground_truth.json")
    runs = [("meshes", mv_dir.parent / "meshes", {})]
    runs += [(f"multiview {r}^3", mv_dir, {"multiview": {"resolution": r}}) for r in resolutions]
    for label, source, extra in runs:
        kind = "meshes" if label == "meshes" else "multiview"
        t0 = time.perf_counter()
        try:
            out = run_pipeline(PipelineOptions(source=str(source), kind=kind, jobs=jobs,
                                               extra=extra))
        except ReebRigError as exc:
            print(f"end to end, {label:<15}: exit {exc.exit_status}: {exc}")
            continue
        m = score_sequence(out.result, truth).mean("all")
        print(f"end to end, {label:<15}: R_detection {m['r_detection']:.3f}, E_dist "
              f"{m['e_dist']:.4f}, joint chamfer {m['chamfer']:.4f}, {m['joints']:.0f} joints "
              f"({time.perf_counter() - t0:.1f} s for {m['frames']} frames)")

if __name__ == "__main__":
    main()

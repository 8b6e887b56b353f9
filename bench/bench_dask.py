"""Per-frame shape stage on a Dask cluster: frames per second for 1, 2 and 4 workers.

A ``distributed.LocalCluster`` of N single-threaded worker processes on this machine runs
``analyse_sequence`` over a synthetic walk (no cache, so every frame is analysed); the local
spawn pool (``--jobs``) of the same sizes is timed too, for comparison. Both include sending
each frame's structure back to the client. More workers than cores only share the cores: the
figures say what the cluster path costs or gains on one machine, not what many machines give.
The workers run with ReebRig's worker configuration (``scripts/dask/reebrig.yaml``, as the
README starts them); ``--dask-defaults`` times Dask's own defaults instead.

    .venv/bin/python bench/bench_dask.py [--frames 24] [--workers 1 2 4] [--dask-defaults]
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core import cluster  # noqa: E402
from core.capture.meshes import open_capture  # noqa: E402
from core.shape.frames import ShapeParams, analyse_sequence  # noqa: E402
from core.synthetic import captures as synthetic  # noqa: E402


def frames_per_second(capture, **kw) -> float:
    t0 = time.perf_counter()
    n = sum(1 for _ in analyse_sequence(capture, ShapeParams(), **kw))
    return n / (time.perf_counter() - t0)


def main() -> None:
    import dask
    from distributed import Client, LocalCluster

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--dask-defaults", action="store_true",
                        help="workers with Dask's default configuration")
    args = parser.parse_args()
    if not args.dask_defaults:
        dask.config.update(dask.config.config, dask.config.collect(
            paths=[str(ROOT / "scripts" / "dask")], env={}), priority="new")
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, load average {load:.1f} at the start; "
          f"walk of {args.frames} frames; workers with "
          f"{'Dask defaults' if args.dask_defaults else 'scripts/dask/reebrig.yaml'}; "
          "local pool of 1 = in this process")
    with tempfile.TemporaryDirectory() as tmp:
        synthetic.write_capture(tmp, synthetic.walk(frames=args.frames), jobs=1)
        capture = open_capture(os.path.join(tmp, "meshes"))
        print(f"{'workers':>8} {'dask frames/s':>14} {'local pool frames/s':>20}")
        for n in args.workers:
            with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                              dashboard_address=":0") as lc, Client(lc) as client:
                client.wait_for_workers(n)
                dask_fps = frames_per_second(capture, executor=cluster.attach(client))
            local_fps = frames_per_second(capture, jobs=n)
            print(f"{n:>8} {dask_fps:>14.2f} {local_fps:>20.2f}", flush=True)
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()

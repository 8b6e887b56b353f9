"""The per-frame and per-interval work on a dask.distributed LocalCluster (two worker processes):
results equal the local run's byte for byte (the result JSON less its run's timings), a dead worker's frames are re-run, the shared cache
analyses each frame once, and ``batch.py --takes --scheduler`` reports a bad take per take."""

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

import batch  # noqa: E402
from core import cluster, errors, pipeline  # noqa: E402
from core.capture.meshes import open_capture  # noqa: E402
from core.formats.result import write_result  # noqa: E402
from core.kinematics import integrate  # noqa: E402
from core.shape import frames as frames_stage  # noqa: E402
from core.synthetic import captures as synthetic  # noqa: E402

ROOT = Path(batch.__file__).resolve().parent


class Watched:
    """A capture that logs every frame it loads (one line per load, in ``log_dir/loads``) and,
    given ``die_at``, kills the process that first loads that frame index."""

    def __init__(self, inner, log_dir, die_at=None):
        self.inner, self.frames = inner, inner.frames
        self.log_dir, self.die_at = str(log_dir), die_at

    def name(self, i):
        return self.inner.name(i)

    def fingerprint(self, i):
        return self.inner.fingerprint(i)

    def load(self, i):
        if self.die_at == i:
            try:
                os.close(os.open(os.path.join(self.log_dir, "died"), os.O_CREAT | os.O_EXCL))
            except FileExistsError:
                pass
            else:
                os._exit(1)
        with open(os.path.join(self.log_dir, "loads"), "a") as fh:
            fh.write(f"{self.name(i)}\n")
        return self.inner.load(i)

    def loads(self):
        path = os.path.join(self.log_dir, "loads")
        return open(path).read().splitlines() if os.path.exists(path) else []


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 12-frame walk and its local run: (mesh folder, result JSON bytes, structures)."""
    out = tmp_path_factory.mktemp("walk")
    synthetic.write_capture(out, synthetic.walk(frames=12), jobs=1)
    local = pipeline.run_pipeline(pipeline.PipelineOptions(
        source=str(out / "meshes"), jobs=1, cache=str(out / "cache")))
    write_result(local.result, out / "local.json")
    return out / "meshes", _measured(out / "local.json"), local.structures


def _measured(path) -> bytes:
    """The result JSON's bytes (the run's wall-clock timings stay out of the file,
    ``core.formats.result.RUN_ONLY``, so two runs compare byte for byte)."""
    data = Path(path).read_bytes()
    assert "timings" not in json.loads(data)
    return data


def _dotted(config, prefix=""):
    for key, value in config.items():
        if isinstance(value, dict):
            yield from _dotted(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


@pytest.fixture(scope="module")
def client():
    """Two single-threaded worker processes with the README's worker configuration."""
    import dask

    config = dask.config.collect(paths=[str(ROOT / "scripts" / "dask")], env={})
    with dask.config.set(dict(_dotted(config))), \
            distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                     dashboard_address=":0") as lc, \
            distributed.Client(lc) as c:
        assert c.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_") == dict.fromkeys(
            c.nthreads(), None)
        yield c


def _same_structure(a, b):
    assert (a.frame, a.source) == (b.frame, b.source)
    assert sorted(a.perg.nodes) == sorted(b.perg.nodes)
    assert all(np.array_equal(a.perg.nodes[n]["pos"], b.perg.nodes[n]["pos"]) for n in a.perg)
    assert a.topology.ends == b.topology.ends and np.array_equal(a.bounds, b.bounds)


def test_cluster_result_equals_local_byte_for_byte(walk, client, tmp_path):
    mesh_dir, local_json, _ = walk
    with distributed.get_task_stream(client) as stream:
        output = pipeline.run_pipeline(pipeline.PipelineOptions(
            source=str(mesh_dir), executor=cluster.attach(client)))
    write_result(output.result, tmp_path / "cluster.json")
    assert _measured(tmp_path / "cluster.json") == local_json
    # every frame ran as a task, on both workers
    assert len(stream.data) >= 12
    assert len({task["worker"] for task in stream.data}) == 2


SERIAL_ONE_THREAD = """
import pickle, sys
from core.kinematics import integrate
structures, runs = pickle.load(open(sys.argv[1], "rb"))
pickle.dump(list(integrate.interval_models(structures, runs)), open(sys.argv[2], "wb"))
"""


def test_intervals_on_the_cluster_equal_the_serial_run(walk, client, tmp_path):
    """Byte for byte against a serial run with one BLAS thread, as Dask workers run by default
    (the nanny sets OMP_NUM_THREADS=1); a multi-threaded BLAS sums in another order, so against
    this process's serial run only to round-off."""
    import pickle

    _, _, structures = walk
    runs = [list(range(0, 6)), list(range(6, 12))]
    with open(tmp_path / "in.pkl", "wb") as fh:
        pickle.dump((structures, runs), fh)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", SERIAL_ONE_THREAD, str(tmp_path / "in.pkl"),
                    str(tmp_path / "out.pkl")], cwd=ROOT, env=env, check=True, timeout=600)
    with open(tmp_path / "out.pkl", "rb") as fh:
        serial = pickle.load(fh)
    spread = list(integrate.interval_models(structures, runs,
                                            executor=cluster.attach(client)))
    here = list(integrate.interval_models(structures[:6], runs[:1]))
    assert len(serial) == len(spread) == 2
    for a, b in zip(serial, spread):
        assert np.array_equal(a.indices, b.indices)
        for name in ("model_pos", "model_edges", "tracks"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert np.array_equal(a.piece.positions, b.piece.positions)
        assert list(a.piece.kind) == list(b.piece.kind)
    assert np.allclose(here[0].piece.positions, spread[0].piece.positions, rtol=0, atol=1e-9)


def test_a_dead_workers_frames_are_rerun(walk, client, tmp_path):
    mesh_dir, _, structures = walk
    capture = Watched(open_capture(mesh_dir, frames=(1, 3)), tmp_path, die_at=1)
    got = [item[3] for item in frames_stage.analyse_sequence(
        capture, frames_stage.ShapeParams(), executor=cluster.attach(client))]
    assert (tmp_path / "died").exists()  # a worker did die on frame index 1
    assert [s.frame for s in got] == [1, 2, 3]
    for a, b in zip(got, structures[:3]):
        _same_structure(a, b)


def test_a_bad_frame_gives_its_input_error(walk, client, tmp_path):
    mesh_dir, _, _ = walk
    bad = tmp_path / "bad"
    shutil.copytree(mesh_dir, bad)
    (bad / "frame_0002.ply").write_text("not a mesh\n")
    with pytest.raises(errors.InputError, match="frame_0002.ply"):
        list(frames_stage.analyse_sequence(open_capture(bad, frames=(1, 3)),
                                           executor=cluster.attach(client)))


def test_the_shared_cache_analyses_each_frame_once(walk, client, tmp_path):
    """Two takes of the same content at once (as two studios' copies of one capture): each
    frame is analysed once in all, whether the cluster or the cache's lock dedupes it."""
    mesh_dir, _, structures = walk
    copy = tmp_path / "copy"
    shutil.copytree(mesh_dir, copy)
    log = tmp_path / "log"
    log.mkdir()
    cache = str(tmp_path / "cache")
    takes = [Watched(open_capture(d, frames=(1, 3)), log) for d in (mesh_dir, copy)]
    executor = cluster.attach(client)
    runs = [frames_stage.analyse_sequence(t, frames_stage.ShapeParams(), cache=cache,
                                          executor=executor) for t in takes]
    got = [[item[3] for item in pair] for pair in zip(*runs)]
    assert len(takes[0].loads()) == 3
    assert sorted(f for f in os.listdir(cache)) == sorted(
        frames_stage.cache_key(takes[0], i, frames_stage.ShapeParams()) + ".pkl"
        for i in range(3))
    for (a, b), s in zip(got, structures):
        _same_structure(a, s)
        assert b.frame == a.frame and b.source.startswith(str(copy))


def test_a_locked_key_waits_for_its_owner_and_a_stale_lock_is_taken_over(walk, tmp_path):
    mesh_dir, _, structures = walk
    params = frames_stage.ShapeParams()
    capture = Watched(open_capture(mesh_dir, frames=(1, 2)), tmp_path)
    cache = str(tmp_path / "cache")
    os.makedirs(cache)
    key = frames_stage.cache_key(capture, 0, params)
    lock = os.path.join(cache, key + ".lock")
    # held by a live process (this one): wait, then read what the owner wrote
    with open(lock, "w") as fh:
        fh.write(f"{socket.gethostname()} {os.getpid()}\n")

    def owner():
        time.sleep(0.6)
        frames_stage._cache_write(cache, key, structures[0])
        os.unlink(lock)

    thread = threading.Thread(target=owner)
    thread.start()
    fs = frames_stage._analyse_index(0, capture, params, cache, key)
    thread.join()
    assert capture.loads() == [] and fs.frame == structures[0].frame
    # left by a process of this host that is gone: taken over and analysed here
    key = frames_stage.cache_key(capture, 1, params)
    lock = os.path.join(cache, key + ".lock")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with open(lock, "w") as fh:
        fh.write(f"{socket.gethostname()} {dead.pid}\n")
    fs = frames_stage._analyse_index(1, capture, params, cache, key)
    assert len(capture.loads()) == 1 and not os.path.exists(lock)
    assert os.path.exists(os.path.join(cache, key + ".pkl"))
    _same_structure(fs, structures[1])


def test_batch_takes_on_the_cluster_with_one_bad_take(walk, client, tmp_path):
    mesh_dir, local_json, _ = walk
    bad = tmp_path / "bad"
    shutil.copytree(mesh_dir, bad)
    (bad / "frame_0003.ply").write_text("not a mesh\n")
    listing = tmp_path / "takes.txt"
    listing.write_text(f"# a capture day\n{mesh_dir}\n\nbad\n")
    out = tmp_path / "out"
    cache = tmp_path / "cache"  # the local run's: the takes' frames come from it
    shutil.copytree(mesh_dir.parent / "cache", cache)
    run = subprocess.run(
        [sys.executable, "batch.py", "--takes", str(listing), "--out", str(out), "--cache",
         str(cache), "--scheduler", client.scheduler.address, "--formats", "json,bvh"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 2, run.stderr[-2000:]
    lines = run.stdout.strip().splitlines()
    assert lines[0].startswith("take meshes: ok: 12 frames")
    assert lines[1].startswith("take bad: exit 2: ") and "frame_0003.ply" in lines[1]
    assert lines[-1] == "takes: 1 of 2 succeeded; failed: bad (exit 2)"
    assert len(lines) == 3
    assert _measured(out / "meshes.json") == local_json
    assert sorted(p.name for p in out.iterdir()) == ["meshes.bvh", "meshes.json"]
    # the bad take's good frames are the walk's: nothing new cached, no lock left behind
    assert len([p for p in cache.iterdir() if p.suffix == ".pkl"]) == 12
    assert not [p for p in cache.iterdir() if p.suffix != ".pkl"]

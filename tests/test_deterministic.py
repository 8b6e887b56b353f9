"""Deterministic output (issue 15): the same capture gives the same result JSON and a
byte-identical BVH with 1 and 2 worker processes, and again from the per-frame cache.

The JSON is byte-identical but for its ``timings`` (wall-clock seconds per stage, which the
quality report of issue 16 keeps in the result): every other key, every number included, is
compared exactly."""

import json

import pytest

import batch


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    synthetic = batch.core_module("synthetic.captures")
    out = tmp_path_factory.mktemp("walk")
    synthetic.write_capture(out, synthetic.walk(frames=7), jobs=2)
    return out / "meshes"


def _run(meshes, out, name, *extra):
    status = batch.main(["batch.py", "--meshes", str(meshes), "--json", str(out / f"{name}.json"),
                         "--bvh", str(out / f"{name}.bvh"), *extra])
    assert status == 0
    return (out / f"{name}.json").read_bytes(), (out / f"{name}.bvh").read_bytes()


def _without_timings(data: bytes) -> dict:
    doc = json.loads(data)
    assert set(doc.pop("timings", {})) <= {"stages", "shape_per_frame_total"}
    return doc


def test_json_and_bvh_are_identical_across_jobs_and_runs(walk, tmp_path, capsys):
    cache = tmp_path / "cache"
    one = _run(walk, tmp_path, "jobs1", "--jobs", "1")
    two = _run(walk, tmp_path, "jobs2", "--jobs", "2", "--cache", str(cache))
    cached = _run(walk, tmp_path, "cached", "--jobs", "2", "--cache", str(cache))
    capsys.readouterr()
    assert b'"frames"' in one[0] and one[1].startswith(b"HIERARCHY")
    assert one[1] == two[1] == cached[1]
    assert _without_timings(one[0]) == _without_timings(two[0]) == _without_timings(cached[0])
    assert len(list(cache.glob("*.pkl"))) == 7

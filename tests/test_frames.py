"""Per-frame shape structures on synthetic captures: coherence, end points, loops, determinism,
parallel runs and the cache."""

import os
import pickle
from dataclasses import replace

import networkx as nx
import numpy as np
import pytest

from core.synthetic import captures as synthetic
from core.shape import topology
from core.formats.ground_truth import read_ground_truth
from core.capture.meshes import MeshArraysCapture, open_capture
from core.shape.frames import FrameStructure, ShapeParams, analyse_mesh, analyse_sequence, cache_key


def _run(capture, **kw):
    return [item[3] for item in analyse_sequence(capture, ShapeParams(), **kw)]


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    out = tmp_path_factory.mktemp("walk")
    synthetic.write_capture(out, synthetic.walk(frames=16), jobs=1)
    capture = open_capture(out / "meshes")
    cache = str(out / "cache")
    structures = _run(capture, jobs=2, cache=cache)
    gt = read_ground_truth(out / "ground_truth.json")
    return capture, structures, gt, cache


@pytest.fixture(scope="module")
def contact(tmp_path_factory):
    out = tmp_path_factory.mktemp("contact")
    synthetic.write_capture(out, synthetic.self_contact(frames=14), jobs=1)
    capture = open_capture(out / "meshes")
    gt = read_ground_truth(out / "ground_truth.json")
    return capture, _run(capture, jobs=1), gt


def test_walk_is_coherent_with_five_ends(walk):
    capture, structures, gt, _ = walk
    assert [s.frame for s in structures] == capture.frames == gt.frames
    flags = topology.classify(structures)
    assert np.mean(flags) >= 0.95
    assert all(len(s.topology.ends) == 5 for s, ok in zip(structures, flags) if ok)
    ivs = topology.coherent_intervals(capture.frames, flags, min_length=5)
    assert ivs and ivs[0].length >= 5


def test_end_points_near_extremities(walk):
    capture, structures, gt, _ = walk
    H = gt.height
    for f, s in enumerate(structures):
        P = np.array([s.perg.nodes[n]["pos"] for n in s.topology.ends])
        for name, track in gt.extremities.items():
            assert np.linalg.norm(P - track[f], axis=1).min() < 0.05 * H, (s.frame, name)


def test_structure_fields(walk):
    s = walk[1][0]
    assert isinstance(s, FrameStructure)
    assert s.source.endswith(".ply") and s.area > 0 and s.bounds.shape == (2, 3)
    assert s.occupancy.contains(s.bounds.mean(0)[None]).shape == (1,)
    assert s.mrg is None  # the sequence's structures are summaries without the MRG
    for n, d in s.perg.nodes(data=True):
        assert s.occupancy.signed_distance(d["pos"][None])[0] < 0
        if d["parent"] is not None:
            assert d["parent"][0] == d["level"] - 1
    assert set(s.timings) >= {"load", "geodesic", "reeb", "occupancy", "perg"}


def test_a_structure_cached_before_a_field_was_added_reads_with_its_default(walk):
    # an entry pickled by a version without ``cpu_timings`` (or ``pieces``) loads, and the
    # sequence's own ``replace`` of it works
    s = walk[1][0]
    old = FrameStructure.__new__(FrameStructure)
    old.__dict__.update({k: v for k, v in s.__dict__.items() if k not in ("cpu_timings", "pieces")})
    back = pickle.loads(pickle.dumps(old))
    assert back.cpu_timings == {} and back.pieces == 1
    moved = replace(back, frame=99)
    assert moved.frame == 99 and moved.timings == s.timings


def test_contact_frames_have_loops(contact):
    from core.synthetic.body import Body

    capture, structures, gt = contact
    flags = topology.classify(structures)
    motion = synthetic.self_contact(frames=14)
    body = Body(motion.height)
    # Frames where a hand touches the hips (pelvis, hip bones) or the head: the surfaces merge.
    touching = [i for i, pose in enumerate(motion.positions)
                if any(a.startswith("hand") and b in ("pelvis", "hip_bone.L", "hip_bone.R", "head")
                       for a, b in body.contact_pairs(pose))]
    assert len(touching) >= 3 and all(gt.contact[i] for i in touching)
    for i in touching:
        assert structures[i].topology.cycles >= 1, structures[i].frame
        assert not flags[i]
    assert flags[0]  # standing before the hands move


def test_same_graph_with_any_jobs_and_runs(walk):
    capture, structures, _, _ = walk
    sub = MeshArraysCapture(capture.frames[:2],
                            [capture.load(i).vertices for i in range(2)],
                            [capture.load(i).faces for i in range(2)])
    a = _run(sub, jobs=1)
    b = _run(sub, jobs=2)
    for x, y in zip(a, b):
        assert sorted(x.perg.nodes) == sorted(y.perg.nodes)
        assert sorted(x.perg.edges) == sorted(y.perg.edges)
        for n in x.perg:
            assert np.array_equal(x.perg.nodes[n]["pos"], y.perg.nodes[n]["pos"])
    # The directory capture (pool of 2, cached) gives the same graphs as in-process runs.
    for x, y in zip(a, structures[:2]):
        assert sorted(x.perg.edges) == sorted(y.perg.edges)
        assert all(np.allclose(x.perg.nodes[n]["pos"], y.perg.nodes[n]["pos"]) for n in x.perg)


def test_cache_is_reused_and_keyed(walk):
    capture, structures, _, cache = walk
    files = [f for f in os.listdir(cache) if f.endswith(".pkl")]
    assert len(files) == len(capture.frames)
    key = cache_key(capture, 0, ShapeParams())
    assert key + ".pkl" in files
    assert cache_key(capture, 0, ShapeParams(resolution=4)) != key
    # Poison one entry: a re-run must take the cached object, not recompute it.
    with open(os.path.join(cache, key + ".pkl"), "rb") as fh:
        s = pickle.load(fh)
    s.timings = {"from-cache": 1.0}
    with open(os.path.join(cache, key + ".pkl"), "wb") as fh:
        pickle.dump(s, fh)
    again = list(analyse_sequence(capture, ShapeParams(), jobs=1, cache=cache))
    assert again[0][3].timings == {"from-cache": 1.0}
    assert again[0][3].frame == capture.frames[0] and again[0][3].source == capture.name(0)
    assert [(k, d, t) for k, d, t, _ in again] == [("frame", i + 1, len(capture.frames))
                                                  for i in range(len(capture.frames))]
    assert again[5][3].topology.signature == structures[5].topology.signature


def test_keep_regions_labels_every_vertex(walk):
    capture = walk[0]
    mesh = capture.load(2)
    s, labels = analyse_mesh(mesh, ShapeParams(), frame=capture.frames[2], keep_regions=True)
    nodes = list(s.perg.nodes)
    assert labels.shape == (len(mesh.vertices),)
    assert labels.min() >= 0 and labels.max() < len(nodes)
    # Each end node owns the vertices around its extremity.
    for e in s.topology.ends:
        assert np.any(labels == nodes.index(e))
    # Over the vertex budget: decimated for the analysis, labels still for every input vertex.
    s2, labels2 = analyse_mesh(mesh, ShapeParams(vertex_budget=4000), keep_regions=True)
    assert s2.n_vertices <= 4000 and labels2.shape == (len(mesh.vertices),)
    assert len(s2.topology.ends) == 5


def test_keep_mrg_gives_the_same_structure_with_its_reeb_graph(walk):
    capture, structures = walk[0], walk[1]
    s = analyse_mesh(capture.load(1), ShapeParams(), frame=capture.frames[1], keep_mrg=True)
    assert s.mrg.resolution == ShapeParams().resolution
    assert list(s.perg.nodes) == list(structures[1].perg.nodes)
    for n, d in s.perg.nodes(data=True):
        assert np.array_equal(d["pos"], structures[1].perg.nodes[n]["pos"])
        if d["parent"] is not None:
            assert d["parent"] in s.mrg.graph(d["level"] - 1)


def test_structures_pickle_small(walk):
    s = walk[1][0]
    data = pickle.dumps(s)
    assert len(data) < 400_000
    back = pickle.loads(data)
    assert back.topology.signature == s.topology.signature
    assert np.array_equal(back.occupancy.grid, s.occupancy.grid)


def test_pool_failure_falls_back_to_one_process(walk, monkeypatch):
    import core.shape.frames as frames_mod

    def broken(*a, **k):
        raise OSError("no processes here")

    monkeypatch.setattr(frames_mod, "process_pool", broken)
    capture, structures, _, _ = walk
    sub = MeshArraysCapture(capture.frames[:2], [capture.load(i).vertices for i in range(2)],
                            [capture.load(i).faces for i in range(2)])
    out = _run(sub, jobs=2)
    assert [s.topology.signature for s in out] == [s.topology.signature for s in structures[:2]]


def test_bad_frame_in_pool_is_one_line_input_error(tmp_path):
    import trimesh

    from core.errors import InputError

    d = tmp_path / "seq"
    d.mkdir()
    for i in (1, 2):
        trimesh.creation.capsule(height=0.5 + 0.1 * i, radius=0.1).export(d / f"f{i}.ply")
    (d / "f3.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(InputError) as e:
        _run(open_capture(d), jobs=2)
    assert "f3.ply" in str(e.value) and "\n" not in str(e.value)


def test_cached_structures_take_the_frame_number_of_their_place(walk, tmp_path):
    """The cache key is the content: a pose that comes back later must not bring its old
    frame number along (a motion that ends where it starts)."""
    capture = walk[0]
    mesh = capture.load(0)
    same = MeshArraysCapture([7, 8, 9], [mesh.vertices] * 3, [mesh.faces] * 3)
    cache = str(tmp_path / "cache")
    first = _run(same, jobs=1, cache=cache)
    again = _run(same, jobs=1, cache=cache)
    assert [s.frame for s in first] == [7, 8, 9] == [s.frame for s in again]

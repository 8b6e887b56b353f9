"""Topology of pERGs and coherent intervals (sec. 2.2)."""

import networkx as nx
import pytest

from core.shape import topology
from core.errors import StructureError


def human(kind="43"):
    g = nx.Graph()
    if kind == "43":   # chest (4): head, two arms, spine; pelvis (3): spine, two legs
        g.add_edges_from([("c", "h"), ("c", "al"), ("c", "ar"), ("c", "p"), ("p", "ll"), ("p", "lr")])
    elif kind == "333":
        g.add_edges_from([("n", "h"), ("n", "al"), ("n", "s"), ("s", "ar"), ("s", "p"),
                          ("p", "ll"), ("p", "lr")])
    elif kind == "5":
        g.add_edges_from([("c", x) for x in ("h", "al", "ar", "ll", "lr")])
    nx.add_path(g, ["h", "h1", "h2"])  # degree-2 chains do not matter
    return g


def test_topology_of_counts():
    t = topology.topology_of(human("43"))
    assert len(t.ends) == 5 and t.branch_degrees == (4, 3) and t.cycles == 0
    assert t.signature == "e5 b4.3 c0"
    g = human("43")
    g.add_edge("al", "p")  # hand touches the hip: a loop
    t = topology.topology_of(g)
    assert t.cycles == 1 and len(t.ends) == 4


def test_multi_loop_edge_is_a_cycle():
    g = nx.path_graph(4)
    g[1][2]["loops"] = 2
    t = topology.topology_of(g)
    assert t.cycles == 1 and t.branches == {1: 3, 2: 3}


def test_human_class():
    tops = [topology.topology_of(human(k)) for k in ("43", "333", "5")]
    assert topology.classify(tops) == [True, True, False]
    g = human("43")
    g.add_edge("al", "p")
    assert topology.classify([topology.topology_of(g)]) == [False]


def test_auto_mode_and_override():
    horse = nx.Graph()
    horse.add_edges_from([("a", x) for x in ("h", "t", "b")] + [("b", x) for x in ("l1", "l2", "l3", "l4")])
    loop = nx.cycle_graph(6)
    tops = [topology.topology_of(g) for g in (horse, horse, horse, human("43"), loop)]
    assert topology.expected_ends(tops, "auto") == 6
    assert topology.classify(tops, "auto") == [True, True, True, False, False]
    assert topology.classify(tops, "auto", ends=5) == [False, False, False, True, False]
    assert topology.classify(tops, "human", ends=6) == [True, True, True, False, False]


def test_intervals_min_length():
    frames = list(range(10, 22))
    flags = [1, 1, 1, 0, 1, 0, 1, 1, 1, 1, 0, 0]
    ivs = topology.coherent_intervals(frames, flags, min_length=3)
    assert [(i.start, i.end, i.length) for i in ivs] == [(10, 12, 3), (16, 19, 4)]
    allv = topology.segment(frames, flags, min_length=3)
    assert [(i.start, i.end, i.coherent) for i in allv] == [
        (10, 12, True), (13, 15, False), (16, 19, True), (20, 21, False)]
    assert sum(i.length for i in allv) == len(frames)


def test_no_interval_is_structure_error():
    tops = [topology.topology_of(human("5"))] * 3 + [topology.topology_of(nx.cycle_graph(5))]
    flags = topology.classify(tops)
    with pytest.raises(StructureError) as e:
        topology.coherent_intervals([1, 2, 3, 4], flags, min_length=2, topologies=tops)
    msg = str(e.value)
    assert e.value.exit_status == 3 and "\n" not in msg
    assert "frames 1-3: 5 end points, 1 branch point (degree 5)" in msg
    assert "frame 4: 0 end points, no branch point, 1 loop" in msg
    assert "a human needs 5 end points" in msg and "is this a body?" in msg


def test_report_names_frames_topologies_and_pieces_in_words():
    from types import SimpleNamespace
    path = topology.topology_of(nx.path_graph(4))
    star = topology.topology_of(nx.star_graph(3))
    items = [SimpleNamespace(topology=path, pieces=1)] * 12 + \
        [SimpleNamespace(topology=star, pieces=2)] * 3
    frames = list(range(1, 16))
    with pytest.raises(StructureError) as e:
        topology.coherent_intervals(frames, topology.classify(items), 5, topologies=items)
    msg = str(e.value)
    assert msg.startswith("no topologically coherent interval of at least 5 frames in 15")
    assert "frames 1-12: 2 end points, no branch point;" in msg
    assert "frames 13-15: 3 end points, 1 branch point (degree 3)" in msg
    assert "frames 13-15: the surface is in 2 separate pieces" in msg
    # Auto mode and --ends say what they expected instead of the human class.
    text = topology.topology_report(frames, items, mode="auto")
    assert "most frequent loop-free end count (2)" in text and "human" not in text
    assert "--ends 4 asks for 4 end points" in topology.topology_report(frames, items, ends=4)
    # Interleaved runs are named as ranges; beyond three topologies the rest are counted.
    tops = [topology.topology_of(nx.star_graph(k % 5 + 1)) for k in range(10)]
    text = topology.topology_report(list(range(10)), tops)
    assert "frames 0-1, 5-6: 2 end points" in text and "frames 2, 7: 3 end points" in text
    assert "1 other topology in 2 frames" in text


def test_genus_counts_as_a_loop():
    t = topology.topology_of(human("43"), genus=1)
    assert t.cycles == 0 and t.loops == 1 and t.signature == "e5 b4.3 c0 g1"
    assert topology.classify([t]) == [False]
    assert topology.classify([t], "auto", ends=5) == [False]

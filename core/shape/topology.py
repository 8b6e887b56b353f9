"""Topologically coherent intervals (paper section 2.2, step 4).

The topology of a frame's pERG is its end points (degree 1), its branch points with their degrees
(degree >= 3) and its number of independent cycles (edges - nodes + components, an edge shared by
k boundary loops counting k times); the surface's genus is kept too, since a handle inside one
region (a hand pressed flat on the hip) is a loop the graph may not show. A frame is *coherent* when its graph has no loop and matches
the expected class. The paper's human class is (i) five end points and (ii) two branch points of
degrees (4, 3) or three of degree 3 (the two counted as one class). Beyond the paper, ``auto``
mode takes the most frequent loop-free end count of the sequence as the class (a horse: 6), and
``ends=N`` overrides the end count in either mode. Coherent intervals are the maximal runs of
coherent frames of at least ``min_length`` frames; when there is none, a
:class:`~core.errors.StructureError` (exit status 3) says how many frames had which topology.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import networkx as nx

from ..errors import StructureError

__all__ = ["Topology", "Interval", "topology_of", "is_human", "classify", "coherent_intervals",
           "segment", "expected_ends", "describe", "topology_report"]


@dataclass
class Topology:
    """End points, branch points and cycles of a graph.

    Attributes
    ----------
    ends : list
        Node keys of degree 1.
    branches : dict
        Node key -> degree, for degree >= 3.
    cycles : int
        Number of independent cycles of the graph.
    signature : str
        ``"e5 b3.3.3 c0"``: end count, branch degrees (descending), cycles (and ``g<genus>``
        when the surface has more handles than the graph shows).
    genus : int
        Handles of the surface (from its Euler characteristic); a handle that lies inside one
        region does not show in the graph but is still a loop of the body.
    """

    ends: list = field(default_factory=list)
    branches: dict = field(default_factory=dict)
    cycles: int = 0
    signature: str = ""
    genus: int = 0

    @property
    def loops(self) -> int:
        """Loops of the shape: the graph's cycles, or the surface's genus if that is larger."""
        return max(self.cycles, self.genus)

    @property
    def branch_degrees(self) -> tuple:
        """Branch degrees, descending."""
        return tuple(sorted(self.branches.values(), reverse=True))


def _loops(d) -> int:
    return int(d.get("loops", 1))


def topology_of(graph: nx.Graph, genus: int = 0) -> Topology:
    """Ends, branch points (degree counting an edge's ``loops``) and cycles of a pERG.

    ``genus`` is the surface's genus (2 - Euler characteristic) / 2, when known."""
    deg = {n: sum(_loops(d) for _, _, d in graph.edges(n, data=True)) for n in graph.nodes}
    ends = sorted(n for n, k in deg.items() if k == 1)
    branches = {n: k for n, k in sorted(deg.items()) if k >= 3}
    m = sum(_loops(d) for _, _, d in graph.edges(data=True))
    cycles = m - graph.number_of_nodes() + nx.number_connected_components(graph) \
        if graph.number_of_nodes() else 0
    br = ".".join(str(k) for k in sorted(branches.values(), reverse=True)) or "-"
    sig = f"e{len(ends)} b{br} c{int(cycles)}"
    if genus > cycles:
        sig += f" g{int(genus)}"
    return Topology(ends=ends, branches=branches, cycles=int(cycles), signature=sig,
                    genus=int(genus))


def is_human(top: Topology, ends: int | None = None) -> bool:
    """The paper's human class: no loop, 5 ends (or ``ends``), branches (4, 3) or (3, 3, 3).

    With another end count (``ends``) only the end count and the absence of loops are checked."""
    n = 5 if ends is None else int(ends)
    if top.loops != 0 or len(top.ends) != n:
        return False
    deg = top.branch_degrees
    if n == 5:
        return deg in ((4, 3), (3, 3, 3))
    return True


def _top(item) -> Topology:
    return item if isinstance(item, Topology) else item.topology


def expected_ends(structures, mode: str = "human", ends: int | None = None) -> int:
    """The end count of the expected class: ``ends`` if given, 5 for human, or in ``auto`` mode
    the most frequent end count among loop-free frames (ties: the larger count)."""
    if ends is not None:
        return int(ends)
    if mode == "human":
        return 5
    if mode != "auto":
        raise ValueError(f"unknown topology mode {mode!r}")
    counts = Counter(len(t.ends) for t in map(_top, structures) if t.loops == 0)
    if not counts:
        return 0
    return max(counts.items(), key=lambda kv: (kv[1], kv[0]))[0]


def classify(structures, mode: str = "human", ends: int | None = None) -> list:
    """Coherent flag of every frame.

    Parameters
    ----------
    structures : sequence of FrameStructure or Topology
    mode : {"human", "auto"}
        Human: the paper's class. Auto: loop-free frames with the most frequent end count.
    ends : int, optional
        Expected end count (overrides the mode's).
    """
    tops = [_top(s) for s in structures]
    if mode == "human":
        return [is_human(t, ends) for t in tops]
    n = expected_ends(tops, mode, ends)
    return [t.loops == 0 and len(t.ends) == n and n > 0 for t in tops]


@dataclass(frozen=True)
class Interval:
    """A run of frames ``start..end`` (inclusive frame numbers) and whether it is coherent."""

    start: int
    end: int
    coherent: bool = True
    length: int = 0  # number of frames in the run


def segment(frames, coherent, min_length: int = 1) -> list:
    """All maximal runs, coherent or not, in frame order; coherent runs shorter than
    ``min_length`` frames count as incoherent (and merge with their incoherent neighbours)."""
    frames = list(frames)
    flags = [bool(c) for c in coherent]
    if len(frames) != len(flags):
        raise ValueError("frames and coherent flags differ in length")
    runs = []
    i = 0
    while i < len(frames):
        j = i
        while j + 1 < len(frames) and flags[j + 1] == flags[i]:
            j += 1
        runs.append([i, j, flags[i]])
        i = j + 1
    for run in runs:
        if run[2] and run[1] - run[0] + 1 < min_length:
            run[2] = False
    merged = []
    for run in runs:
        if merged and merged[-1][2] == run[2]:
            merged[-1][1] = run[1]
        else:
            merged.append(run)
    return [Interval(frames[a], frames[b], c, b - a + 1) for a, b, c in merged]


def describe(top: Topology) -> str:
    """A topology in words: ``"2 end points, no branch point"``, ``"5 end points, 2 branch
    points (degrees 4, 3), 1 loop"``."""
    top = _top(top)
    n = len(top.ends)
    words = [f"{n} end point{'s' if n != 1 else ''}"]
    deg = top.branch_degrees
    if not deg:
        words.append("no branch point")
    else:
        words.append(f"{len(deg)} branch point{'s' if len(deg) != 1 else ''} "
                     f"(degree{'s' if len(deg) != 1 else ''} {', '.join(map(str, deg))})")
    if top.loops:
        words.append(f"{top.loops} loop{'s' if top.loops != 1 else ''}")
    return ", ".join(words)


def _ranges(numbers) -> list:
    """Consecutive runs of sorted frame numbers as ``"1-12"`` / ``"15"`` texts."""
    out, start, prev = [], None, None
    for f in numbers:
        if start is not None and f == prev + 1:
            prev = f
            continue
        if start is not None:
            out.append(f"{start}-{prev}" if prev != start else f"{start}")
        start = prev = f
    if start is not None:
        out.append(f"{start}-{prev}" if prev != start else f"{start}")
    return out


def _frames_text(numbers, most: int = 3) -> str:
    runs = _ranges(numbers)
    word = "frame" if len(runs) == 1 and "-" not in runs[0] else "frames"
    text = ", ".join(runs[:most])
    if len(runs) > most:
        text += f" and {len(runs) - most} more runs"
    return f"{word} {text}"


def topology_report(frames, topologies, mode: str = "human", ends: int | None = None,
                    most: int = 3) -> str:
    """Which frames had which topology, in words, and what the expected class needs.

    ``"frames 1-12: 2 end points, no branch point; a human needs 5 end points and 2 or 3 branch
    points, no loop: is this a body?"``; at most ``most`` topologies (the most frequent) are
    named, the rest counted. Frames whose surface came in several separate pieces (the
    ``pieces`` of a FrameStructure) are named too.
    """
    frames = list(frames)
    tops = [_top(t) for t in topologies]
    by_kind: dict = {}
    for f, t in zip(frames, tops):
        by_kind.setdefault(describe(t), []).append(f)
    kinds = sorted(by_kind.items(), key=lambda kv: (-len(kv[1]), kv[1][0]))
    parts = [f"{_frames_text(fs)}: {kind}" for kind, fs in kinds[:most]]
    if len(kinds) > most:
        rest = sum(len(fs) for _, fs in kinds[most:])
        k = len(kinds) - most
        parts.append(f"{k} other topolog{'ies' if k != 1 else 'y'} in {rest} "
                     f"frame{'s' if rest != 1 else ''}")
    pieces: dict = {}
    for f, item in zip(frames, topologies):
        k = int(getattr(item, "pieces", 1) or 1)
        if k > 1:
            pieces.setdefault(k, []).append(f)
    # Separate pieces come first: they, not the topology, are what the user must fix.
    text = "; ".join([f"{_frames_text(fs)}: the surface is in {k} separate pieces (only the "
                      "largest was analysed)" for k, fs in sorted(pieces.items())] + parts)
    if ends is not None:
        text += f"; --ends {int(ends)} asks for {int(ends)} end points and no loop"
    elif mode == "human":
        text += ("; a human needs 5 end points and 2 or 3 branch points, no loop: is this a "
                 "body? (--topology auto for other shapes)")
    else:
        n = expected_ends(tops, mode, ends)
        text += (f"; --topology auto expects the most frequent loop-free end count ({n})"
                 if n else "; --topology auto found no frame without loops")
    return text


def coherent_intervals(frames, coherent, min_length: int = 1, topologies=None,
                       mode: str = "human", ends: int | None = None) -> list:
    """Maximal runs of at least ``min_length`` coherent frames.

    Parameters
    ----------
    frames : sequence of int
        Frame numbers in order.
    coherent : sequence of bool
    min_length : int
    topologies : sequence of Topology or FrameStructure, optional
        Named in the error (which frames had which topology, :func:`topology_report`).
    mode, ends : as for :func:`classify`; named in the error.

    Raises
    ------
    StructureError
        When there is no coherent interval.
    """
    out = [iv for iv in segment(frames, coherent, min_length) if iv.coherent]
    if not out:
        frames = list(frames)
        n_ok = sum(map(bool, coherent))
        head = (f"no topologically coherent interval of at least {min_length} frames in "
                f"{len(frames)} frame{'s' if len(frames) != 1 else ''}")
        if n_ok:
            head += f" ({n_ok} coherent frames, in shorter runs)"
        if topologies is not None:
            detail = topology_report(frames, topologies, mode, ends)
        else:
            detail = f"{n_ok} coherent frames in runs shorter than {min_length}"
        raise StructureError(f"{head}: {detail}")
    return out

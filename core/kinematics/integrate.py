"""From per-frame shape structures to one named skeleton moving on every frame (paper steps 5-7).

Sec. 2.3: in every topologically coherent interval the initial model (the pERG most similar to
all others, :mod:`core.kinematics.similarity`) is deformed onto every frame (:mod:`core.kinematics.deform`, Eq. 2-4, in
the paper's order), which gives the interval's nodes a correspondence over time, and the nodes are
clustered by their motion (:mod:`core.kinematics.clustering`, Eq. 5-6) into a piecewise kinematic structure.

Sec. 2.4: the piecewise structures are integrated. Each is labelled (:mod:`core.human.naming`: the
branches head/arms/legs, left and right from the body's facing, completed to the human template
where motion could not show a joint), branches are matched across intervals by those labels, and
for each branch the structure whose motion shows the most joints gives the branch's joint
placement; trunk variants (4, 3) and (3, 3, 3) meet in the same named trunk. Where motion shows
no joint the shape does: the head, neck and spine joints from the neck's waist on the axial
path (:mod:`core.human.axial`), the hips on the thigh's axis and the shoulders where the arm's path
meets the clavicles' sphere around the neck (:mod:`core.human.limbs`), the ankles over each frame's
heel (:mod:`core.human.feet`), the pelvis at the middle of the trunk's section. The arms are then named again
in the body's own proportions, settled over all intervals: the arm's length from the shape and
the elbow's place from the intervals whose motion shows it.

Sec. 2.5: the integrated structure is fitted to every frame. Frames of coherent intervals take
their joints from the interval's deformed model; frames outside (self-contact, loops, wrong end
counts) are reached by deforming the nearest interval's model on from its last fitted frame, kept
inside the body, with a lower confidence; the model's ends are pulled to the frame's ends only
where one lies near (a hand in contact has no end of its own). :mod:`core.kinematics.motion` then fits one
skeleton with one fixed length per bone to all frames and smooths it without lag, so the
result's positions are exactly that skeleton's forward kinematics.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import networkx as nx
import numpy as np

from ..errors import StructureError
from ..formats.result import KinematicResult, jsonable
from ..human import axial, feet, limbs, naming
from ..shape import topology
from ..workers import local_executor
from . import clustering, deform, motion, similarity

#: Confidence of joints in frames reached by deformation outside a coherent interval.
INCOHERENT_WEIGHT = 0.5
#: Outside the coherent intervals, the farthest (in median edge lengths) a model end is pulled
#: to one of the frame's ends (:class:`core.kinematics.deform.DeformParams` ``end_reach``).
INCOHERENT_END_REACH = 3.0
#: Weight of the body's surface around the bones in the motion fit (``fit_motion``'s
#: ``surface_weight``), relative to a joint observed in a coherent interval: each bone sample
#: drawn to the middle of its part of the surface counts as one observed joint, so a limb
#: that touches the body (its joints only deformed, at ``INCOHERENT_WEIGHT``) stays where
#: its surface is.
SURFACE_WEIGHT = 1.0


@dataclass
class IntervalModel:
    """A coherent interval's deformed model and its piecewise kinematic structure."""

    interval: object                 # topology.Interval
    indices: np.ndarray              # indices (into the sequence) of the interval's frames
    model_pos: np.ndarray            # (N, 3) initial model nodes (rest shapes of the segments)
    model_edges: np.ndarray          # (E, 2)
    tracks: np.ndarray               # (F_i, N, 3) deformed model per frame of the interval
    piece: clustering.PiecewiseStructure
    named: naming.NamedSkeleton | None = None

    def joints_from_nodes(self, nodes: np.ndarray) -> np.ndarray:
        """Joint positions (F, J, 3) of the piecewise structure for node positions (F, N, 3).

        Every joint moves rigidly with the segment on its child side (ends and the root with
        their own segment): the segment's best rigid transform from the rest nodes.
        """
        piece = self.piece
        rest_nodes = self.tracks[piece.reference]
        out = np.empty((len(nodes), len(piece.kind), 3))
        for j in range(len(piece.kind)):
            parent_side, child_side = piece.joint_segments[j]
            seg = child_side if child_side >= 0 else parent_side
            members = piece.segments[seg]
            R, t, _ = clustering.rigid_fit(rest_nodes[members], nodes[:, members])
            out[:, j] = np.einsum("fij,j->fi", R, piece.rest[j]) + t
        return out

    def node_graph(self):
        """The model's tree over its nodes, edges weighted by their rest ``length`` (built once)."""
        if self._node_graph is None:
            rest_nodes = self.tracks[self.piece.reference]
            self._node_graph = nx.Graph()
            for a, b in self.piece.edges:
                self._node_graph.add_edge(int(a), int(b), length=float(
                    np.linalg.norm(rest_nodes[a] - rest_nodes[b])))
        return self._node_graph

    def nearest_node(self, point) -> int:
        """The model node nearest ``point`` at rest."""
        rest_nodes = self.tracks[self.piece.reference]
        return int(np.argmin(np.linalg.norm(rest_nodes - point, axis=1)))

    def node_path(self, a: int, b: int):
        """The model's node path from ``a`` to ``b``; None for one node or no connection."""
        graph = self.node_graph()
        if a == b or a not in graph or b not in graph or not nx.has_path(graph, a, b):
            return None
        return nx.shortest_path(graph, a, b)

    def link_lengths(self) -> dict:
        """Length along the body (the model's node path at rest) of every link of the piecewise
        structure's tree, ``(min(j, p), max(j, p)) -> length``; at least the straight length."""
        piece = self.piece
        rest_nodes = self.tracks[piece.reference]
        graph = self.node_graph()
        links = {}
        for j, p in enumerate(piece.parents):
            if p < 0:
                continue
            a, b = int(piece.node[j]), int(piece.node[p])
            straight = float(np.linalg.norm(piece.rest[j] - piece.rest[p]))
            try:
                along = nx.shortest_path_length(graph, a, b, weight="length")
            except (nx.NetworkXNoPath, nx.NodeNotFound):
                along = 0.0
            # the joints themselves sit off their nodes (functional centres, surface tips)
            along += float(np.linalg.norm(piece.rest[j] - rest_nodes[a]))
            along += float(np.linalg.norm(piece.rest[p] - rest_nodes[b]))
            links[(min(j, int(p)), max(j, int(p)))] = max(straight, along)
        return links

    def path_insertions(self) -> dict:
        """For each joint the naming inserted between two found joints, the same fraction of
        the way along the model's node path between them: ``k -> (node_a, node_b, w)``.

        The straight line between two found joints cuts corners the body does not (a leg
        whose knee and ankle never bend: hips -> toe tip); the node path follows the limb.
        """
        piece, named = self.piece, self.named
        rest_nodes = self.tracks[piece.reference]
        out = {}
        limb_joints = {k for name, members in named.branches.items()
                       if not name.startswith("axial") for k in members}
        for k in np.nonzero(named.inserted)[0]:
            if k not in limb_joints:
                continue
            path = self.node_path(int(piece.node[named.u[k]]), int(piece.node[named.v[k]]))
            if path is None:
                continue
            arc = axial.arc_lengths(rest_nodes[path])
            e, w = axial.segment_at(arc, float(named.t[k]) * arc[-1])
            out[int(k)] = (path[e], path[e + 1], w)
        return out

    def named_joints(self, nodes: np.ndarray) -> np.ndarray:
        """Named joint positions (F, K, 3) for model node positions (F, N, 3)."""
        joints = self.named.positions(self.joints_from_nodes(nodes))
        for k, (a, b, w) in self.insertions.items():
            joints[:, k] = (1.0 - w) * nodes[:, a] + w * nodes[:, b]
        if self.named.mode == "human":
            for k, point in self.axial_fixes.items():
                joints[:, k] = axial_point(joints, self.named, point)
            if self.axial_path is not None:
                top = self.named.names.index("head_end")
                line = np.concatenate([joints[:, top][:, None], nodes[:, self.axial_path]], 1)
                for k, fraction in self.axial_places.items():
                    joints[:, k] = point_along(line, fraction)
            limbs.place_limb_roots(self.named, joints, nodes, self.root_guides,
                                   self.shoulder_paths)
            limbs.place_pelvis(self.named, joints)
        return joints

    def place_axial_by_shape(self, structures) -> None:
        """Head, neck and spine joints from the neck's waist on the axial path (:mod:`core.human.axial`).

        Sets ``axial_path`` (model nodes from the head top's node down to the hips' node) and
        ``axial_places`` (joint -> fraction of that path's length, the head top's surface point
        first); leaves them unset where the shape shows no waist.
        """
        named, piece = self.named, self.piece
        names = named.names
        self.axial_path = self.axial_places = None
        if named.mode != "human" or "hips" not in names or "head_end" not in names:
            return
        rest_nodes = self.tracks[piece.reference]
        all_joints = named.positions(piece.positions)
        top_k, hips_k = names.index("head_end"), names.index("hips")
        path = self.node_path(self.nearest_node(all_joints[piece.reference, top_k]),
                              self.nearest_node(all_joints[piece.reference, hips_k]))
        if path is None:
            return
        # the waist depends on the head top's track, the path and the height only: the arms'
        # second naming (settle_arms) reuses it
        key = (tuple(path), float(named.height), int(named.u[top_k]), int(named.v[top_k]),
               float(named.t[top_k]))
        if self._waist is None or self._waist[0] != key:
            picks = np.unique(np.linspace(0, len(self.indices) - 1,
                                          axial.SAMPLE_FRAMES).astype(int))
            lines = [np.vstack([all_joints[f, top_k], self.tracks[f][path]]) for f in picks]
            occupancies = [structures[self.indices[f]].occupancy for f in picks]
            self._waist = (key, axial.waist_arc(lines, occupancies, named.height))
        waist = self._waist[1]
        if waist is None:
            return
        total = float(axial.arc_lengths(
            np.vstack([all_joints[piece.reference, top_k], rest_nodes[path]]))[-1])
        # the template's spine joints, as fractions of the way from the hips to the neck
        hips_d, neck_d = _template_from_top("hips"), _template_from_top("neck")
        fractions = {name: (hips_d - d) / (hips_d - neck_d) for name in names
                     if name.startswith("spine") and (d := _template_from_top(name)) is not None}
        arcs = axial.axial_arcs(waist, named.height, total, fractions)
        if arcs["neck"] >= total:
            return
        self.axial_path = path
        self.axial_places = {names.index(name): float(np.clip(arc / total, 0.0, 1.0))
                             for name, arc in arcs.items() if name in names}
        for k in self.axial_places:
            self.axial_fixes.pop(k, None)

    def prepare_named(self, structures) -> None:
        """Precompute the named skeleton's placements: the node-path insertions, the limb-root
        guides and shoulder paths, and the trunk joints from the shape
        (:meth:`place_axial_by_shape`)."""
        self.insertions = self.path_insertions()
        self.root_guides = {}
        rest = self.named_joints_rest()
        rest_nodes = self.tracks[self.piece.reference]
        names = self.named.names
        self.axial_fixes = axial_fixes(self.named, rest) if self.named.mode == "human" else {}
        for (root, middle, distal), _ in limbs.LIMB_ROOTS.items():
            for side in (".L", ".R"):
                if any(n + side not in names for n in (root, middle, distal[0])):
                    continue
                mid = rest[names.index(middle + side)]
                # the limb's way up to the trunk (not to the root joint itself: a root joint
                # the clustering cut near the knee or elbow would leave no way to follow)
                towards = limbs.LIMB_WAY_UP[root]
                top = rest[names.index(towards if towards in names else root + side)]
                path = self.node_path(self.nearest_node(mid), self.nearest_node(top))
                if path is None:
                    continue
                arc = axial.arc_lengths(rest_nodes[path])
                # well inside the limb: where it meets the trunk the regions are coarse
                below = rest[names.index(distal[0] + side)]
                reach = min(0.6 * arc[-1], 0.6 * np.linalg.norm(below - mid))
                guide = path[max(1, int(np.searchsorted(arc, reach, "right")) - 1)]
                self.root_guides[(root, middle, distal, side)] = guide
        # each arm's way from the hand's tip to the head top, past the shoulder and the neck
        self.shoulder_paths = {}
        if self.named.mode == "human" and "neck" in names:
            top = self.nearest_node(rest[names.index("head_end")])
            for side in (".L", ".R"):
                if f"hand{side}_end" in names and f"upper_arm{side}" in names:
                    path = self.node_path(self.nearest_node(rest[names.index(f"hand{side}_end")]),
                                          top)
                    if path is not None:
                        self.shoulder_paths[side] = path
        self.place_axial_by_shape(structures)

    def named_joints_rest(self) -> np.ndarray:
        joints = self.named.positions(self.piece.rest[None])[0]
        rest_nodes = self.tracks[self.piece.reference]
        for k, (a, b, w) in self.insertions.items():
            joints[k] = (1.0 - w) * rest_nodes[a] + w * rest_nodes[b]
        return joints

    insertions: dict = None
    root_guides: dict = None
    shoulder_paths: dict = None
    axial_fixes: dict = None
    axial_path: list = None
    axial_places: dict = None
    _node_graph: object = None
    _waist: tuple = None


#: Tolerance, in body heights, of a found trunk joint around its template place.
AXIAL_TOLERANCE = 0.05


def axial_point(joints: np.ndarray, named, fraction: float) -> np.ndarray:
    """The point ``fraction`` of the way from ``hips`` to ``head_end``, (F, 3)."""
    hips, top = named.names.index("hips"), named.names.index("head_end")
    return joints[:, hips] + fraction * (joints[:, top] - joints[:, hips])


def _template_from_top(name):
    """A trunk joint's distance from the head top in the human template (body heights)."""
    return next((d for n, d, *_ in naming.TEMPLATES["head"] if n == name), None)


def point_along(line: np.ndarray, fraction: float) -> np.ndarray:
    """Points (F, 3) ``fraction`` of the way along polylines (F, P, 3), by arc length."""
    out = np.empty((len(line), 3))
    for f, points in enumerate(line):
        arc = axial.arc_lengths(points)
        out[f] = axial.points_at(points, arc, [fraction * arc[-1]])[0]
    return out


def axial_fixes(named, rest: np.ndarray) -> dict:
    """Trunk joints found far from their template place, and the template's fraction for each.

    The trunk barely moves on its own, so a trunk joint "found" by the clustering is mostly a
    cut near the legs' or arms' junction (a spine joint at the pelvis); where it lies more than
    ``AXIAL_TOLERANCE`` of the body height from the template's place on the hips -> head-top
    line, the template's place is taken.
    """
    names = named.names
    if "hips" not in names or "head_end" not in names:
        return {}
    span = naming.TEMPLATES["head"][-1][1]          # hips, in body heights from the head top
    height = float(np.linalg.norm(rest[names.index("head_end")] - rest[names.index("hips")])
                   / span)
    fixes = {}
    for name, from_top, *_ in naming.TEMPLATES["head"][:-1]:
        if name not in names:
            continue
        k = names.index(name)
        fraction = 1.0 - from_top / span
        if named.inserted[k]:
            continue
        if np.linalg.norm(rest[k] - axial_point(rest[None], named, fraction)[0]) > \
                AXIAL_TOLERANCE * height:
            fixes[k] = fraction
    return fixes


#: Facing cues of the body itself (its feet point forward, its knees bend forward); travel
#: and Blender's default say little about a body that turns on the spot.
ANATOMICAL_CUES = ("feet", "knees")


def settle_naming(models, mode) -> None:
    """Left and right of every interval from a cue the interval can trust.

    Each interval first names its sides from its own motion. A body may turn between
    intervals, so one facing for the whole sequence would swap the sides of the turned
    intervals; an interval whose only cue is weak (travel, the default) takes the facing of the
    nearest interval in time that the body's anatomy decided (its feet or knees), and is named
    again with it.
    """
    strong = [m for m in models if m.named.facing_cue in ANATOMICAL_CUES]
    if not strong:
        strong = [max(models, key=lambda m: len(m.indices))]
    trusted = {id(m) for m in strong}
    for model in models:
        if id(model) in trusted:
            continue
        centre = float(np.mean(model.indices))
        nearest = min(strong, key=lambda m: abs(float(np.mean(m.indices)) - centre))
        model.named = name_interval(model, mode, facing=nearest.named.facing)


def settle_arms(models, mode, structures) -> None:
    """Name every interval's arms in the body's own proportions, keeping each interval's sides:
    the arm's length from the shape (:func:`core.human.limbs.arm_length`, over all intervals) and
    the elbow's distance from the hand's tip (the median over the intervals whose motion shows
    an elbow, :func:`core.human.naming.elbow_of`)."""
    length = limbs.arm_length(models) if mode == "human" else None
    if length is None:
        return
    arm = {"upper_arm": length}
    elbows = [d for m in models for d in m.named.elbows.values()]
    if elbows:
        arm["forearm"] = float(np.median(elbows))
    for model in models:
        if model.named.mode != "human":
            continue
        model.named = name_interval(model, mode, facing=model.named.facing, arm=arm)
        model.prepare_named(structures)


def name_interval(model, mode, facing=None, arm=None):
    """Names of an interval's piecewise structure (:func:`core.human.naming.name_joints`), its
    bent limbs measured along the model's node paths."""
    piece = model.piece
    return naming.name_joints(piece.parents, piece.rest, piece.positions, mode=mode,
                              facing=facing, links=model.link_lengths(), arm=arm)


def graph_arrays(perg):
    """Node positions (N, 3) and edges (E, 2) of a pERG, nodes in sorted key order."""
    keys = sorted(perg.nodes)
    index = {k: i for i, k in enumerate(keys)}
    pos = np.array([perg.nodes[k]["pos"] for k in keys], float)
    edges = np.array([(index[a], index[b]) for a, b in perg.edges], int).reshape(-1, 2)
    return pos, edges


def interval_model(structures, indices, cluster_params=None, deform_params=None,
                   progress=None, executor=None) -> IntervalModel:
    """Paper sec. 2.3 for one coherent interval: initial model, deformation, clustering; with
    an executor the deformation's independent branches run in its workers
    (:func:`core.kinematics.deform.deform_interval`)."""
    subset = [structures[i] for i in indices]
    graphs = [graph_arrays(s.perg) for s in subset]
    targets = [g[0] for g in graphs]
    # The two similarities are independent: with an executor the pose term is computed in a
    # worker meanwhile (the worker then takes the deformation's branches too).
    pose = None
    if executor is not None:
        try:
            pose = executor.submit(deform.pose_similarity, targets)
        except executor.lost:
            pose = None
    shape_similarity = similarity.similarity_matrix(subset, max_pairs=800)
    start = similarity.initial_model_frame(subset, similarity=shape_similarity)
    try:
        pose = pose.result() if pose is not None else None
    except executor.lost:
        pose = None
    if pose is None:
        pose = deform.pose_similarity(targets)
    # The MRG similarity is pose-invariant; the pose term makes the order follow small changes.
    combined = np.nan_to_num(shape_similarity, nan=0.0) * pose
    model_pos, model_edges = graphs[start]
    tracks = deform.deform_interval(
        model_pos, model_edges, targets, combined, start,
        inside=[s.occupancy for s in subset], params=deform_params or deform.DeformParams(),
        progress=progress, target_edges=[g[1] for g in graphs], executor=executor)
    params = cluster_params or clustering.ClusterParams()
    params = clustering.ClusterParams(**{**params.__dict__, "reference": start})
    piece = clustering.piecewise_structure(tracks, model_edges, params)
    return IntervalModel(interval=None, indices=np.asarray(indices), model_pos=model_pos,
                         model_edges=model_edges, tracks=tracks, piece=piece)


def interval_models(structures, runs, cluster_params=None, deform_params=None, executor=None):
    """:func:`interval_model` of each run of frame indices, in order; the runs are independent,
    so with an executor (``core.workers.Executor``) they run at once, each task carrying only
    its own frames' structures. The models are the serial run's to the byte where BLAS runs
    with as many threads (Dask's workers run one, as its nanny sets OMP_NUM_THREADS=1), to
    round-off otherwise (3e-15 m measured against a two-thread serial run)."""
    if executor is None or len(runs) < 2:
        for indices in runs:
            yield interval_model(structures, indices, cluster_params, deform_params,
                                 executor=executor)
        return
    futures = [executor.submit(interval_model, {i: structures[i] for i in indices}, indices,
                               cluster_params, deform_params) for indices in runs]
    try:
        for future in futures:
            yield future.result()
    finally:
        executor.cancel(futures)


def _structure_pool(jobs):
    """A local spawn pool for the structure stage (the intervals, and the deformation's
    independent branches), or None for one job or where no pool can be made. Its workers start
    on the first task, so a run that gives them none pays nothing."""
    jobs = int(jobs) if jobs is not None and jobs > 0 else (os.cpu_count() or 1)
    return local_executor(jobs) if jobs >= 2 else None


def extend_ends_to_surface(model: IntervalModel, structures, reach: float = 0.3) -> None:
    """Move each end joint out along its branch's last stretch to the body's surface.

    A pERG end node is the centroid of the tip region, a few centimetres inside the extremity;
    the extremity itself (head top, hand tip, toe tip) is where the branch's axis leaves the
    body. The crossing is found on the frame's occupancy (signed distance, interpolated).
    """
    piece = model.piece
    occupancies = [structures[i].occupancy for i in model.indices]
    step = 0.5 * occupancies[0].pitch
    reach_steps = step * np.arange(1, int(reach / step) + 1)
    ends = []
    for j, kind in enumerate(piece.kind):
        if kind != "end":
            continue
        nodes = piece.branch_nodes[piece.branch[j]]
        if len(nodes) < 2:
            continue
        back = nodes[max(0, len(nodes) - 4)]
        tangent = model.tracks[:, nodes[-1]] - model.tracks[:, back]
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        ends.append((j, tangent))
    # Frame by frame, each frame's distance field released after its ends (memory flat in the
    # interval's length).
    steps = np.concatenate([[0.0], reach_steps])
    for f, occupancy in enumerate(occupancies):
        if not ends:
            occupancy.release()
            continue
        # every end's ray in one call (the same points, so the same distances, as one call
        # per end): the start, then the samples along the tangent
        rays = np.stack([piece.positions[f, j] + np.concatenate(
            [np.zeros((1, 3)), reach_steps[:, None] * tangent[f]]) for j, tangent in ends])
        sds = occupancy.signed_distance(rays.reshape(-1, 3)).reshape(len(ends), len(steps))
        for (j, tangent), sd in zip(ends, sds):
            start = piece.positions[f, j]
            outside = np.nonzero(sd[1:] > 0)[0]
            if len(outside) == 0 or sd[0] > 0:
                continue
            k = outside[0]
            s0 = reach_steps[k - 1] if k > 0 else 0.0
            d0, d1 = sd[k], sd[k + 1]
            crossing = s0 + (reach_steps[k] - s0) * (-d0) / max(d1 - d0, 1e-12)
            piece.positions[f, j] = start + crossing * tangent[f]
        occupancy.release()
    for j, _ in ends:
        piece.rest[j] = piece.positions[piece.reference, j]


def _distance_order(n_frames: int, solved: np.ndarray) -> list:
    """Unsolved frame indices ordered by their distance to the nearest solved frame, each with
    the neighbour (one step closer to the solved frames) to deform from."""
    order = []
    done = solved.copy()
    while not done.all():
        grown = done.copy()
        for i in np.nonzero(~done)[0]:
            for nb in (i - 1, i + 1):
                if 0 <= nb < n_frames and done[nb]:
                    order.append((int(i), int(nb)))
                    grown[i] = True
                    break
        done = grown
    return order


def kinematic_structure(structures, coherent, intervals, options, params, progress,
                        close_stage):
    """Steps 5-7 of the paper; a generator of progress returning the ``KinematicResult`` and
    the index of its rest frame. One pool of workers (``options.executor``, else a local
    spawn pool) serves the intervals, the deformation's branches and the motion fit's chunks
    of frames."""
    executor, own = options.executor, False
    if executor is None:
        executor = _structure_pool(options.jobs)
        own = executor is not None
    try:
        return (yield from _kinematic_structure(structures, coherent, intervals, options,
                                                params, progress, close_stage, executor))
    finally:
        if own:
            executor.close()


def _kinematic_structure(structures, coherent, intervals, options, params, progress,
                         close_stage, executor):
    """:func:`kinematic_structure` with its pool (or None)."""
    frames = [s.frame for s in structures]
    n = len(structures)
    mode = options.topology
    cluster_params = clustering.ClusterParams(**options.extra.get("clustering", {}))
    deform_params = deform.DeformParams(**options.extra.get("deform", {}))

    # --- step 5: a piecewise kinematic structure per coherent interval
    models = []
    coherent_runs = sorted((iv for iv in intervals if iv.coherent), key=lambda iv: iv.start)
    runs = [[i for i, f in enumerate(frames) if iv.start <= f <= iv.end] for iv in coherent_runs]
    for k, (iv, model) in enumerate(zip(coherent_runs, interval_models(
            structures, runs, cluster_params, deform_params, executor))):
        model.interval = iv
        extend_ends_to_surface(model, structures)
        model.named = name_interval(model, mode)
        models.append(model)
        yield progress("structure", k + 1, len(coherent_runs),
                       f"piecewise structure of frames {iv.start}-{iv.end}: "
                       f"{model.piece.n_articulations} joints from motion")
    settle_naming(models, mode)
    for model in models:
        model.prepare_named(structures)
    settle_arms(models, mode, structures)
    close_stage("structure")

    # --- step 6: integration: one named skeleton; every interval gives targets by name
    reference = max(models, key=lambda m: (int(np.sum(~m.named.inserted)), len(m.indices)))
    names, parents = skeleton_of(reference.named)
    index_of = {name: j for j, name in enumerate(names)}
    targets = np.full((n, len(names), 3), np.nan)
    weights = np.zeros((n, len(names)))
    owner = np.full(n, -1)
    last_nodes = {}

    def place(model_index, frame_indices, nodes, weight):
        model = models[model_index]
        joints = model.named_joints(nodes)
        for k2, name in enumerate(model.named.names):
            j = index_of.get(name)
            if j is not None:
                targets[frame_indices, j] = joints[:, k2]
                weights[frame_indices, j] = weight
        owner[frame_indices] = model_index

    for m, model in enumerate(models):
        place(m, model.indices, model.tracks, 1.0)
        for local, i in enumerate(model.indices):
            last_nodes[int(i)] = model.tracks[local]

    # --- step 7: frames outside the coherent intervals, by deformation from their neighbours
    order = _distance_order(n, owner >= 0)
    # an end is pulled only to a frame's end near it: a limb in contact has none of its own
    incoherent_params = replace(deform_params, end_reach=INCOHERENT_END_REACH) \
        if deform_params.end_reach == float("inf") else deform_params
    for done, (i, source) in enumerate(order, 1):
        m = int(owner[source])
        model = models[m]
        target_pos, target_edges = graph_arrays(structures[i].perg)
        nodes = deform.deform_graph(model.tracks[model.piece.reference], model.model_edges,
                                    target_pos, structures[i].occupancy, incoherent_params,
                                    start_pos=last_nodes[source], target_edges=target_edges)
        structures[i].occupancy.release()
        last_nodes[i] = nodes
        place(m, [i], nodes[None], INCOHERENT_WEIGHT)
        if done % 5 == 0 or done == len(order):
            yield progress("motion", done, len(order) + 1,
                           f"fitting frame {frames[i]} outside the coherent intervals")

    if mode == "human":
        if options.extra.get("shoulders", True):
            # the shoulders from the surface, in the capture's own stature
            occupancies = [s.occupancy for s in structures]
            height = limbs.stature(names, targets, weights, occupancies) or \
                reference.named.height
            measured, _ = limbs.shoulders_from_surface(names, targets, weights, occupancies,
                                                       height)
            sides = [index_of[n] for n in ("upper_arm.L", "upper_arm.R") if n in index_of]
            both = np.all(np.any(measured[:, sides] != targets[:, sides], axis=2), axis=1) \
                if len(sides) == 2 else np.zeros(n, bool)
            targets = measured
            # the runs of frames each interval's model placed: their legs named on their own
            runs_of = [np.flatnonzero(owner == m) for m in range(len(models))]
            runs_of = [r for run in runs_of for r in np.split(run, np.flatnonzero(
                np.diff(run) > 1) + 1) if len(r)]
            targets, weights, _ = limbs.legs_follow_shoulders(names, targets, weights, runs_of,
                                                              both)
            targets, weights, _ = limbs.untangle_arms(names, targets, weights)
            # the joints the frame's surface shows, each one switchable in ``extra``
            for flag, measure in (("arms", limbs.arms_from_surface),
                                  ("elbows", limbs.elbows_from_arms),
                                  ("ankles", feet.ankles_from_heels),
                                  ("pelvis", axial.hips_on_sections)):
                if options.extra.get(flag, True):
                    targets, _ = measure(names, targets, weights, occupancies, height)
        names, parents, targets, weights = limbs.add_clavicles(names, parents, targets, weights)
    rest_index = _rest_index(options, frames, reference)
    fit = motion.fit_motion(parents, targets, weights,
                            inside=[s.occupancy for s in structures], rest_frame=rest_index,
                            executor=executor,
                            **{"mirror": mirror_pairs(names), "surface_weight": SURFACE_WEIGHT,
                               **options.extra.get("motion", {})})
    yield progress("motion", 1, 1, "one skeleton fitted to every frame")
    close_stage("motion")

    runs = topology.segment(frames, coherent, int(options.extra.get("min_interval", 5)))
    # distance between a joint's and its parent's observed targets (the bone-length spread)
    up = np.maximum(parents, 0)
    seen = ~fit.filled & ~fit.filled[:, up] & (parents >= 0)[None]
    observed_lengths = np.where(seen, np.linalg.norm(targets - targets[:, up], axis=2), np.nan)
    result = KinematicResult(
        frames=frames, joint_names=names, parents=parents.tolist(), positions=fit.positions,
        intervals=[{"start": r.start, "end": r.end, "coherent": bool(r.coherent)} for r in runs],
        parameters=_parameters(options, params),
        extras={"rest_frame": frames[fit.rest_frame],
                "coherent": [bool(owner[i] >= 0 and weights[i].max() >= 1.0) for i in range(n)],
                "residuals": fit.residuals, "facing": reference.named.facing,
                "twist": motion.bend_twist(parents, fit.positions),
                # per frame and joint: the target's weight (1 coherent, INCOHERENT_WEIGHT
                # deformed, 0 none), and which the fit placed without a usable observation
                "observation_weights": weights, "filled": fit.filled,
                "rejected": fit.rejected,
                "observed_lengths": jsonable(np.round(observed_lengths, 6).tolist())})

    return result, fit.rest_frame


def mirror_pairs(names) -> list:
    """Joint index pairs of the body's left and right (``x.L`` / ``x.R``, ``x.L_end`` /
    ``x.R_end``): one body's mirrored bones are equally long."""
    index = {name: j for j, name in enumerate(names)}
    pairs = []
    for name, j in index.items():
        other = name.replace(".L", ".R") if ".L" in name else None
        if other is not None and other in index:
            pairs.append((j, index[other]))
    return pairs


def human_template_names() -> set:
    """The joints of the human template (DESIGN.md's naming; the 22 scored joints among them)."""
    names = {"hips", "head_end"} | {name for name, *_ in naming.TEMPLATES["head"]}
    for kind in ("leg", "arm"):
        # optional template joints (the clavicle's start) are left out: at most 24 joints
        stems = [name for name, _, _, optional in naming.TEMPLATES[kind][:-1] if not optional]
        stems += [naming.TIPS[kind][:-4]]
        for side in (".L", ".R"):
            names |= {stem + side for stem in stems[:-1]} | {stems[-1] + side + "_end"}
    return names


def skeleton_of(named) -> tuple:
    """Joint names and parents of the integrated skeleton.

    In human mode, joints the naming could not give a template role (extra cuts of a limb by
    motion, e.g. ``shin.L.001``) are left out and their children hang from the nearest kept
    ancestor: a retargeting skeleton has one knee per leg, and spurious joints would otherwise
    compete with the real ones (they lower E_dist but raise the chamfer distance).
    """
    names = list(named.names)
    parents = np.asarray(named.parents)
    if named.mode != "human":
        return names, parents
    template = human_template_names()
    keep = [j for j, name in enumerate(names) if name in template]
    new_index = {j: k for k, j in enumerate(keep)}
    new_parents = []
    for j in keep:
        p = int(parents[j])
        while p >= 0 and p not in new_index:
            p = int(parents[p])
        new_parents.append(new_index.get(p, -1))
    return [names[j] for j in keep], np.asarray(new_parents)


def _rest_index(options, frames, reference) -> int:
    if options.rest_frame is not None:
        if options.rest_frame not in frames:
            raise StructureError(f"--rest-frame: frame {options.rest_frame} is not in the "
                                 f"sequence ({frames[0]}-{frames[-1]})")
        return frames.index(options.rest_frame)
    return int(reference.indices[reference.piece.reference])


def _parameters(options, params) -> dict:
    return {"topology": options.topology, "ends": options.ends, "up": options.up,
            "scale": options.scale, "fps": options.fps, "shape": params.__dict__,
            **{k: v for k, v in options.extra.items() if k != "shape"}}

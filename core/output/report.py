"""The quality report: one self-contained HTML page about a run, to look at rather than read.

``write_report(path, result, truth=None, renders=None)`` gathers what a
:class:`~core.formats.result.KinematicResult` knows (its extras: per-frame topology, coherent
flags, observation weights, residuals, observed bone lengths, timings, input fingerprint; see
:func:`core.pipeline.run_extras` and :func:`core.kinematics.integrate.kinematic_structure`),
scores it against ground truth when given (:mod:`core.output.evaluate`), draws the plots with
matplotlib (Agg canvas, no pyplot state) and writes one HTML file with every image embedded as
a base64 PNG, atomically. Sections (``<section id=...>``): ``summary``, ``timeline``,
``skeleton``, ``confidence``, ``bones``, ``residuals``, ``truth`` (with ground truth) and
``run``. Every figure shown in a table carries its exact value in ``data-value``; the whole
data set is embedded as JSON (``<script type="application/json" id="report-data">``).

Pictures of the mesh come from Blender's Workbench (``operators/report_renders.py`` passes them
in ``renders``); without Blender the skeleton views are matplotlib projections of the skeleton
alone. :func:`write_index` writes an index page linking several reports (the benchmark's).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from .. import __version__
from ..formats.result import KinematicResult, jsonable, write_text_atomic

SECTIONS = ("summary", "timeline", "skeleton", "confidence", "bones", "residuals", "truth", "run")
#: How many of the worst-scored frames are shown with truth and result side by side.
WORST_FRAMES = 3
# Colours: result orange, truth green (the renders use the same).
RESULT_COLOUR = "#f07010"
TRUTH_COLOUR = "#20a050"
FIG_DPI = 100


# ---------------------------------------------------------------------------------------------
# data

def report_data(result: KinematicResult, truth=None) -> dict:
    """Every number the report shows, as plain JSON types.

    Parameters
    ----------
    result : KinematicResult
    truth : core.formats.ground_truth.GroundTruth, optional

    Returns
    -------
    dict
        ``frames``, ``joints``, ``parents``, ``rest_frame``, ``intervals``, ``coherent``,
        ``topology`` (per frame, or None), ``self_contact`` (per frame: the shape has a loop),
        ``confidence`` (per joint shares), ``bones`` (fitted and observed lengths),
        ``residuals``, ``run`` and, with truth, ``truth`` (sequence means, per frame, per joint,
        worst frames).
    """
    extras = result.extras
    n_f, n_j = result.n_frames, result.n_joints
    coherent = extras.get("coherent")
    if coherent is None:
        coherent = [any(i["coherent"] and i["start"] <= f <= i["end"] for i in result.intervals)
                    for f in result.frames]
    topology = extras.get("topology")
    self_contact = [bool(t["loops"] > 0) for t in topology] if topology else None
    data = {
        "frames": list(result.frames), "joints": list(result.joint_names),
        "parents": list(result.parents),
        "rest_frame": int(extras.get("rest_frame", result.frames[0])),
        "intervals": [dict(i) for i in result.intervals],
        "coherent": [bool(c) for c in coherent],
        "topology": topology, "self_contact": self_contact,
        "confidence": _confidence(extras, n_f, n_j, result.joint_names),
        "bones": _bones(result),
        "residuals": _finite_list(extras.get("residuals")),
        "run": {"reebrig_version": result.reebrig_version, "report_version": __version__,
                "parameters": jsonable(result.parameters), "input": extras.get("input"),
                "timings": extras.get("timings")},
    }
    if truth is not None:
        data["truth"] = _truth(result, truth)
    return data


def _finite_list(values):
    if values is None:
        return None
    return [None if v is None or not math.isfinite(float(v)) else float(v) for v in values]


def _confidence(extras, n_f, n_j, names) -> dict | None:
    weights = extras.get("observation_weights")
    if weights is None:
        return None
    weights = np.asarray(weights, dtype=float).reshape(n_f, n_j)
    rejected = np.asarray(extras.get("rejected", np.zeros((n_f, n_j), bool)), bool)
    if rejected.shape != (n_f, n_j):
        rejected = np.zeros((n_f, n_j), bool)
    observed = (weights > 0) & ~rejected
    return {
        "weights": weights.tolist(), "rejected": rejected.tolist(),
        "per_joint": [{"joint": names[j], "observed": float(observed[:, j].mean()),
                       "coherent": float((weights[:, j] >= 1.0).mean()),
                       "rejected": int(rejected[:, j].sum())} for j in range(n_j)],
    }


def _bones(result: KinematicResult) -> list:
    """Per bone (each joint with a parent): fitted length and the observed lengths' spread."""
    fitted = result.bone_lengths()
    observed = result.extras.get("observed_lengths")
    observed = None if observed is None else np.array(
        [[np.nan if v is None else v for v in row] for row in observed], dtype=float)
    bones = []
    for j, p in enumerate(result.parents):
        if p < 0:
            continue
        entry = {"bone": f"{result.joint_names[p]} -> {result.joint_names[j]}",
                 "joint": result.joint_names[j], "length": float(np.median(fitted[:, j])),
                 "fitted_spread": float(np.ptp(fitted[:, j]))}
        if observed is not None:
            seen = observed[:, j][np.isfinite(observed[:, j])]
            entry.update({"observed_frames": int(len(seen)),
                          "observed_median": float(np.median(seen)) if len(seen) else None,
                          "observed_iqr": float(np.subtract(*np.percentile(seen, [75, 25])))
                          if len(seen) else None,
                          "observed": seen.tolist()})
        bones.append(entry)
    return bones


def _truth(result, truth) -> dict:
    from .evaluate import score_joints, score_sequence
    score = score_sequence(result, truth)
    joints = score_joints(result, truth)
    per_frame = [{"frame": int(f), "r_detection": s.r_detection, "e_dist": s.e_dist,
                  "chamfer": s.chamfer, "contact": bool(c)}
                 for f, s, c in zip(score.frames, score.per_frame, score.contact)]
    order = sorted(range(len(per_frame)),
                   key=lambda k: (-per_frame[k]["e_dist"], per_frame[k]["r_detection"]))
    return {
        "height": float(truth.height),
        "means": {subset: score.mean(subset) for subset in ("all", "coherent", "contact")},
        "per_frame": per_frame,
        "per_joint": [{"joint": name, "detected": float(joints.detected[:, m].mean()),
                       "e_dist": float(joints.e_dist[:, m].mean())}
                      for m, name in enumerate(joints.names)],
        "worst_frames": [per_frame[k]["frame"] for k in order[:WORST_FRAMES]],
    }


def worst_frames(result: KinematicResult, truth, count: int = WORST_FRAMES) -> list:
    """The ``count`` frames with the largest E_dist (ties: lower R_detection first)."""
    return _truth(result, truth)["worst_frames"][:count]


# ---------------------------------------------------------------------------------------------
# figures

def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height), dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=FIG_DPI)
    return buffer.getvalue()


def _runs(frames, flags):
    """(start, width) spans in frame units of the runs where ``flags`` is true."""
    spans, start = [], None
    for f, flag in zip(list(frames) + [None], list(flags) + [False]):
        if flag and start is None:
            start = f
        elif not flag and start is not None:
            spans.append((start - 0.5, prev - start + 1))
            start = None
        prev = f
    return spans


def timeline_figure(data: dict, truth_contact=None) -> bytes:
    """Topology per frame (ends, branch points, cycles) above the interval and event bands."""
    frames = data["frames"]
    fig = _figure(9.0, 4.2)
    top, bands = fig.subplots(2, 1, sharex=True, height_ratios=[2.2, 1.0])
    if data["topology"]:
        t = data["topology"]
        top.step(frames, [x["ends"] for x in t], where="mid", label="end points", lw=2)
        top.step(frames, [len(x["branches"]) for x in t], where="mid", label="branch points",
                 lw=2)
        top.step(frames, [x["loops"] for x in t], where="mid", label="cycles / loops", lw=2)
        top.legend(loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=8, ncols=3,
                   frameon=False)
    else:
        top.text(0.5, 0.5, "no per-frame topology in this result", ha="center",
                 transform=top.transAxes)
    top.set_ylabel("count")
    top.axvline(data["rest_frame"], color="k", ls="--", lw=1)
    top.annotate("rest", (data["rest_frame"], 1.0), xycoords=("data", "axes fraction"),
                 ha="left", va="top", fontsize=8)
    rows = [("coherent interval", [i["coherent"] for i in data["intervals"]], None),
            ("incoherent frame", [not c for c in data["coherent"]], "#d04040"),
            ("self-contact (loop)", data["self_contact"], "#8040c0")]
    if truth_contact is not None:
        rows.append(("contact (truth)", truth_contact, TRUTH_COLOUR))
    labels = []
    for k, (label, flags, colour) in enumerate(rows):
        y = len(rows) - 1 - k
        labels.append((y, label))
        if label == "coherent interval":
            for iv in data["intervals"]:
                bands.broken_barh([(iv["start"] - 0.5, iv["end"] - iv["start"] + 1)],
                                  (y - 0.4, 0.8),
                                  color="#50a0e0" if iv["coherent"] else "#e0e0e0")
        elif flags is not None:
            bands.broken_barh(_runs(frames, flags), (y - 0.4, 0.8), color=colour)
    bands.set_yticks([y for y, _ in labels], [lab for _, lab in labels], fontsize=8)
    bands.axvline(data["rest_frame"], color="k", ls="--", lw=1)
    bands.set_xlabel("frame")
    bands.set_xlim(frames[0] - 0.5, frames[-1] + 0.5)
    return _png(fig)


def _label_joints(ax, points, names, fontsize=6):
    for (x, y), name in zip(points, names):
        side = -1 if name.endswith(".R") or ".R_" in name else 1
        ax.annotate(name, (x, y), xytext=(4 * side, 2), textcoords="offset points",
                    fontsize=fontsize, ha="left" if side > 0 else "right", color="#202020",
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "alpha": 0.6, "lw": 0})


def _draw_skeleton(ax, points, parents, colour):
    """Bones as lines between the joints' image positions, joints as dots."""
    from matplotlib.collections import LineCollection
    segments = [points[[p, j]] for j, p in enumerate(parents) if p >= 0]
    ax.add_collection(LineCollection(segments, colors=colour, linewidths=2.5, zorder=2))
    ax.scatter(points[:, 0], points[:, 1], s=10, color="#202020", zorder=3)
    if not ax.images:
        ax.autoscale_view()


def _view_axes(facing):
    """(right, up) projection axes of the front view and the side view from the facing."""
    up = np.array([0.0, 0.0, 1.0])
    facing = np.asarray(facing if facing is not None else (0.0, -1.0, 0.0), float)
    facing = facing - up * (facing @ up)
    facing = facing / (np.linalg.norm(facing) or 1.0)
    left = np.cross(up, facing)
    # seen from the front, the viewer's right is the body's left; from the body's right side
    # the viewer's right is the body's front
    return {"front": (left, up), "side": (facing, up)}


def skeleton_figure(data: dict, rest: np.ndarray, facing=None, renders=None) -> bytes:
    """The rest-frame skeleton from the front and the side, joints named.

    ``renders``: ``[{"view", "png", "joints_px"}]`` Workbench stills of the mesh and skeleton
    (joint pixel positions given); without them the skeleton is projected here.
    """
    names, parents = data["joints"], data["parents"]
    fig = _figure(10.0, 6.5)
    axes = fig.subplots(1, 2)
    views = _view_axes(facing)
    by_view = {r["view"]: r for r in (renders or [])}
    for ax, view in zip(axes, ("front", "side")):
        ax.set_title(f"{view} (rest frame {data['rest_frame']})", fontsize=10)
        ax.set_axis_off()
        if view in by_view:
            from PIL import Image
            image = np.asarray(Image.open(io.BytesIO(by_view[view]["png"])).convert("RGB"))
            ax.imshow(image)
            points = np.asarray(by_view[view]["joints_px"], float)
        else:
            right, up = views[view]
            points = np.stack([rest @ right, rest @ up], axis=1)
            ax.set_aspect("equal")
        _draw_skeleton(ax, points, parents, RESULT_COLOUR)
        _label_joints(ax, points, names)
    return _png(fig)


def confidence_figure(data: dict) -> bytes:
    """Observation weight per joint and frame (1 coherent, 0.5 deformed, 0 none), spikes marked."""
    conf = data["confidence"]
    weights = np.asarray(conf["weights"], float).T
    fig = _figure(9.0, 0.15 * len(data["joints"]) + 1.4)
    ax = fig.subplots()
    frames = data["frames"]
    image = ax.imshow(weights, aspect="auto", cmap="viridis", vmin=0, vmax=1,
                      extent=(frames[0] - 0.5, frames[-1] + 0.5, len(data["joints"]) - 0.5, -0.5),
                      interpolation="nearest")
    rejected = np.argwhere(np.asarray(conf["rejected"], bool))
    if len(rejected):
        ax.scatter(np.asarray(frames)[rejected[:, 0]], rejected[:, 1], marker="x", color="red",
                   s=16, label="rejected as a spike")
        ax.legend(loc="upper right", fontsize=7)
    ax.set_yticks(range(len(data["joints"])), data["joints"], fontsize=7)
    ax.set_xlabel("frame")
    fig.colorbar(image, ax=ax, label="observation weight")
    return _png(fig)


def bones_figure(data: dict) -> bytes:
    """Observed length of every bone over frames (box plots) against the fitted length."""
    bones = [b for b in data["bones"] if b.get("observed")]
    fig = _figure(9.0, 0.24 * max(len(bones), 1) + 1.4)
    ax = fig.subplots()
    if bones:
        ax.boxplot([b["observed"] for b in bones], orientation="horizontal",
                   tick_labels=[b["bone"] for b in bones], widths=0.6)
        ax.scatter([b["length"] for b in bones], range(1, len(bones) + 1), marker="|", s=200,
                   color=RESULT_COLOUR, zorder=3, label="fitted length")
        ax.legend(loc="lower right", fontsize=8)
        ax.tick_params(axis="y", labelsize=7)
        ax.invert_yaxis()
    ax.set_xlabel("bone length (m) observed per frame")
    return _png(fig)


def residuals_figure(data: dict) -> bytes:
    frames = data["frames"]
    fig = _figure(9.0, 2.6)
    ax = fig.subplots()
    for start, width in _runs(frames, [not c for c in data["coherent"]]):
        ax.axvspan(start, start + width, color="#f0d0d0", lw=0)
    values = [np.nan if v is None else v for v in data["residuals"]]
    ax.plot(frames, values, marker="o", ms=3, color=RESULT_COLOUR)
    ax.set_xlabel("frame (incoherent frames shaded)")
    ax.set_ylabel("fit residual (m, weighted RMS)")
    ax.set_xlim(frames[0] - 0.5, frames[-1] + 0.5)
    return _png(fig)


def truth_figure(data: dict) -> bytes:
    """R_detection and E_dist per frame, and per joint."""
    truth = data["truth"]
    fig = _figure(9.0, 6.2)
    per_frame, per_joint = fig.subplots(2, 1, height_ratios=[1, 1.3])
    frames = [p["frame"] for p in truth["per_frame"]]
    per_frame.plot(frames, [p["r_detection"] for p in truth["per_frame"]], color="#3060c0",
                   marker="o", ms=3, label="R_detection")
    per_frame.set_ylabel("R_detection", color="#3060c0")
    per_frame.set_ylim(0, 1.05)
    e_axis = per_frame.twinx()
    e_axis.plot(frames, [p["e_dist"] for p in truth["per_frame"]], color=RESULT_COLOUR,
                marker="s", ms=3, label="E_dist")
    e_axis.set_ylabel("E_dist (over H)", color=RESULT_COLOUR)
    for f in truth["worst_frames"]:
        per_frame.axvline(f, color="#c03030", lw=0.8, ls=":")
    per_frame.set_xlabel("frame (worst frames dotted)")
    joints = truth["per_joint"]
    x = np.arange(len(joints))
    per_joint.bar(x, [j["e_dist"] for j in joints], color=RESULT_COLOUR)
    per_joint.set_ylabel("mean E_dist (over H)")
    per_joint.set_xticks(x, [j["joint"] for j in joints], rotation=60, ha="right", fontsize=7)
    r_axis = per_joint.twinx()
    r_axis.plot(x, [j["detected"] for j in joints], "o", color="#3060c0")
    r_axis.set_ylim(0, 1.05)
    r_axis.set_ylabel("share of frames detected", color="#3060c0")
    return _png(fig)


def worst_figure(frame: int, truth_joints, truth_parents, result_joints, result_parents,
                 facing=None, render=None) -> bytes:
    """One frame with the truth (left) and the result (right), front view."""
    fig = _figure(8.0, 4.6)
    axes = fig.subplots(1, 2)
    right, up = _view_axes(facing)["front"]
    for ax, title, joints, parents, colour, key in (
            (axes[0], "truth", truth_joints, truth_parents, TRUTH_COLOUR, "truth_png"),
            (axes[1], "result", result_joints, result_parents, RESULT_COLOUR, "result_png")):
        ax.set_title(f"frame {frame}: {title}", fontsize=10)
        ax.set_axis_off()
        if render is not None and key in render:
            from PIL import Image
            ax.imshow(np.asarray(Image.open(io.BytesIO(render[key])).convert("RGB")))
            points = np.asarray(render[key.replace("_png", "_px")], float)
        else:
            points = np.stack([np.asarray(joints) @ right, np.asarray(joints) @ up], axis=1)
            ax.set_aspect("equal")
        _draw_skeleton(ax, points, parents, colour)
    return _png(fig)


# ---------------------------------------------------------------------------------------------
# HTML

STYLE = """
body{font-family:system-ui,sans-serif;margin:0 auto;max-width:1000px;padding:1em 2em;
color:#222;background:#fafafa}
h1{margin-bottom:0}h2{border-bottom:2px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
img{max-width:100%;height:auto;display:block;margin:.6em 0;background:#fff}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
td,th{border:1px solid #ddd;padding:.2em .6em;text-align:right}
th{background:#eee}td.name,th.name{text-align:left}
.figures{display:flex;flex-wrap:wrap;gap:1em}.note{color:#666;font-size:.9em}
.big{font-size:1.6em;font-weight:600}.cards{display:flex;gap:2em;flex-wrap:wrap}
details{margin:.6em 0}
"""


def _esc(value) -> str:
    return html.escape(str(value))


def _num(value, digits: int, key: str | None = None) -> str:
    """A table cell with the value shown to ``digits`` and exact in ``data-value``."""
    attr = f' data-key="{_esc(key)}"' if key else ""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return f'<td{attr} data-value="">-</td>'
    return f'<td{attr} data-value="{float(value)!r}">{float(value):.{digits}f}</td>'


def _img(png: bytes, alt: str) -> str:
    return (f'<img alt="{_esc(alt)}" src="data:image/png;base64,'
            f'{base64.b64encode(png).decode("ascii")}">')


def _table(header, rows, cls="") -> str:
    head = "".join(f'<th class="name">{_esc(h)}</th>' if k == 0 else f"<th>{_esc(h)}</th>"
                   for k, h in enumerate(header))
    return (f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>'
            + "".join(f"<tr>{r}</tr>" for r in rows) + "</tbody></table>")


def build_html(data: dict, images: dict, title: str = "ReebRig quality report") -> str:
    """The report page from :func:`report_data`'s data and the PNG images by section."""
    parts = [f'<section id="summary"><h1>{_esc(title)}</h1>',
             f'<p class="note">ReebRig {_esc(data["run"]["reebrig_version"])}; '
             f'input {_esc((data["run"].get("input") or {}).get("source", "-"))}</p>',
             '<div class="cards">']
    n_coherent = sum(1 for i in data["intervals"] if i["coherent"])
    cards = [("frames", len(data["frames"])), ("joints", len(data["joints"])),
             ("coherent intervals", n_coherent),
             ("incoherent frames", sum(1 for c in data["coherent"] if not c)),
             ("rest frame", data["rest_frame"])]
    if "truth" in data:
        means = data["truth"]["means"]["all"]
        cards += [("R_detection", f"{means['r_detection']:.3f}"),
                  ("E_dist", f"{means['e_dist']:.4f}")]
    for label, value in cards:
        parts.append(f'<div><div class="big" data-card="{_esc(label)}">{_esc(value)}</div>'
                     f'{_esc(label)}</div>')
    parts.append("</div></section>")

    parts.append('<section id="timeline"><h2>Timeline</h2>'
                 '<p class="note">Topology of each frame\'s pERG, the coherent intervals, the '
                 'incoherent and self-contact frames, and the rest frame (dashed).</p>')
    parts.append(_img(images["timeline"], "timeline of the frames"))
    parts.append(_table(["interval", "start", "end", "coherent"],
                        [f'<td class="name">{k + 1}</td><td>{i["start"]}</td><td>{i["end"]}</td>'
                         f'<td>{"yes" if i["coherent"] else "no"}</td>'
                         for k, i in enumerate(data["intervals"])], "intervals"))
    parts.append("</section>")

    parts.append('<section id="skeleton"><h2>Skeleton over the rest-frame mesh</h2>')
    parts.append(_img(images["skeleton"], "skeleton from the front and the side"))
    if not images.get("skeleton_rendered"):
        parts.append('<p class="note">Without Blender: the skeleton alone, projected.</p>')
    parts.append("</section>")

    parts.append('<section id="confidence"><h2>Per-joint confidence</h2>')
    if data["confidence"] is not None:
        parts.append('<p class="note">How each joint was observed on each frame: weight 1 '
                     'inside a coherent interval, less where its target came from deforming a '
                     'neighbour\'s structure, 0 where the fit placed it alone.</p>')
        parts.append(_img(images["confidence"], "observation weight per joint and frame"))
        parts.append(_table(["joint", "observed", "in coherent frames", "spikes rejected"],
                            [f'<td class="name">{_esc(c["joint"])}</td>'
                             + _num(c["observed"], 3, "observed")
                             + _num(c["coherent"], 3, "coherent") + f'<td>{c["rejected"]}</td>'
                             for c in data["confidence"]["per_joint"]], "confidence"))
    else:
        parts.append('<p class="note">This result has no observation weights.</p>')
    parts.append("</section>")

    parts.append('<section id="bones"><h2>Bone lengths</h2>'
                 '<p class="note">One fixed length per bone (fitted); the boxes are the '
                 'distances between the observed joints on each frame.</p>')
    if "bones" in images:
        parts.append(_img(images["bones"], "observed bone lengths"))
    parts.append(_table(["bone", "fitted (m)", "spread over frames (m)", "observed median (m)",
                         "observed IQR (m)"],
                        [f'<td class="name">{_esc(b["bone"])}</td>' + _num(b["length"], 4)
                         + _num(b["fitted_spread"], 6) + _num(b.get("observed_median"), 4)
                         + _num(b.get("observed_iqr"), 4) for b in data["bones"]], "bones"))
    parts.append("</section>")

    parts.append('<section id="residuals"><h2>Fit residual per frame</h2>')
    if data["residuals"] is not None:
        parts.append(_img(images["residuals"], "fit residual per frame"))
    else:
        parts.append('<p class="note">This result has no residuals.</p>')
    parts.append("</section>")

    if "truth" in data:
        truth = data["truth"]
        parts.append('<section id="truth"><h2>Against the ground truth</h2>')
        rows = []
        for subset, m in truth["means"].items():
            if m["frames"] == 0:
                rows.append(f'<td class="name">{subset}</td><td>0</td>' + "<td>-</td>" * 3)
                continue
            rows.append(f'<td class="name" data-subset="{subset}">{subset}</td>'
                        f'<td>{m["frames"]}</td>' + _num(m["r_detection"], 3, "r_detection")
                        + _num(m["e_dist"], 4, "e_dist") + _num(m["chamfer"], 4, "chamfer"))
        parts.append(_table(["frames", "n", "R_detection", "E_dist", "chamfer"], rows, "means"))
        parts.append(_img(images["truth"], "R_detection and E_dist per frame and per joint"))
        parts.append("<h3>Worst frames (truth left, result right)</h3>")
        for frame in truth["worst_frames"]:
            parts.append(_img(images[f"worst_{frame}"], f"frame {frame}: truth and result"))
        parts.append("<details><summary>Per frame</summary>")
        parts.append(_table(["frame", "R_detection", "E_dist", "chamfer", "contact"],
                            [f'<td class="name">{p["frame"]}</td>'
                             + _num(p["r_detection"], 3, "r_detection")
                             + _num(p["e_dist"], 4, "e_dist") + _num(p["chamfer"], 4, "chamfer")
                             + f'<td>{"yes" if p["contact"] else ""}</td>'
                             for p in truth["per_frame"]], "per-frame"))
        parts.append("</details><details><summary>Per joint</summary>")
        parts.append(_table(["joint", "detected (share of frames)", "mean E_dist"],
                            [f'<td class="name">{_esc(j["joint"])}</td>'
                             + _num(j["detected"], 3, "detected") + _num(j["e_dist"], 4, "e_dist")
                             for j in truth["per_joint"]], "per-joint"))
        parts.append("</details></section>")

    run = data["run"]
    parts.append('<section id="run"><h2>Run</h2>')
    info = run.get("input") or {}
    parts.append(_table(["item", "value"], [
        f'<td class="name">ReebRig version</td><td>{_esc(run["reebrig_version"])}</td>',
        f'<td class="name">input</td><td>{_esc(info.get("source", "-"))}</td>',
        f'<td class="name">input frames</td><td>{_esc(info.get("frames", "-"))}</td>',
        f'<td class="name">input fingerprint (SHA-1)</td>'
        f'<td class="fingerprint">{_esc(info.get("fingerprint", "-"))}</td>'], "run"))
    timings = run.get("timings") or {}
    if timings.get("stages"):
        parts.append("<h3>Stage timings</h3>")
        if "timings" in images:
            parts.append(_img(images["timings"], "seconds per stage"))
        parts.append(_table(["stage", "seconds"], [
            f'<td class="name">{_esc(k)}</td>' + _num(v, 2, k)
            for k, v in timings["stages"].items()], "timings"))
        if timings.get("shape_per_frame_total"):
            parts.append(_table(["shape step (summed over frames)", "seconds"], [
                f'<td class="name">{_esc(k)}</td>' + _num(v, 2, k)
                for k, v in timings["shape_per_frame_total"].items()], "shape-timings"))
    parts.append("<h3>Settings</h3><pre>"
                 + _esc(json.dumps(run["parameters"], indent=1, sort_keys=True)) + "</pre>")
    parts.append("</section>")

    embedded = json.dumps(jsonable(data), separators=(",", ":")).replace("</", "<\\/")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_esc(title)}</title><link rel=\"icon\" href=\"data:,\">"
            f"<style>{STYLE}</style></head><body>" + "\n".join(parts)
            + f'<script type="application/json" id="report-data">{embedded}</script>'
            + "</body></html>\n")


def timings_figure(data: dict) -> bytes:
    stages = data["run"]["timings"]["stages"]
    fig = _figure(6.0, 0.35 * len(stages) + 1.0)
    ax = fig.subplots()
    ax.barh(list(stages), list(stages.values()), color="#5080c0")
    ax.invert_yaxis()
    ax.set_xlabel("seconds (wall clock)")
    return _png(fig)


def report_images(data: dict, result: KinematicResult, truth=None, renders=None) -> dict:
    """Every figure of the report as PNG bytes, keyed by name."""
    renders = renders or {}
    facing = result.extras.get("facing")
    images = {"timeline": timeline_figure(
        data, None if truth is None else [bool(c) for c in truth.contact]),
        "skeleton": skeleton_figure(data, result.rest_positions(), facing,
                                    renders.get("rest")),
        "skeleton_rendered": bool(renders.get("rest"))}
    if data["confidence"] is not None:
        images["confidence"] = confidence_figure(data)
    if any(b.get("observed") for b in data["bones"]):
        images["bones"] = bones_figure(data)
    if data["residuals"] is not None:
        images["residuals"] = residuals_figure(data)
    if (data["run"].get("timings") or {}).get("stages"):
        images["timings"] = timings_figure(data)
    if truth is not None:
        images["truth"] = truth_figure(data)
        parents = truth.parent_indices()
        worst = renders.get("worst", {})
        for frame in data["truth"]["worst_frames"]:
            images[f"worst_{frame}"] = worst_figure(
                frame, truth.positions[truth.frames.index(frame)], parents,
                result.positions[result.frame_index(frame)], result.parents, facing,
                worst.get(frame))
    return images


def build_report(result: KinematicResult, truth=None, renders=None,
                 title: str | None = None) -> tuple[str, dict]:
    """The report page and its data (``report_data``)."""
    data = report_data(result, truth)
    images = report_images(data, result, truth, renders)
    source = (data["run"].get("input") or {}).get("source")
    if title is None:
        title = "ReebRig quality report"
        if source and source != "in-memory capture":
            path = Path(source)
            title += f": {path.parent.name}/{path.name}" if path.parent.name else f": {path}"
    page = build_html(data, images, title)
    return page, data


def write_report(path, result: KinematicResult, truth=None, renders=None,
                 title: str | None = None) -> dict:
    """Write the report page to ``path`` atomically; returns its data.

    Parameters
    ----------
    path : str or Path
    result : KinematicResult
    truth : GroundTruth, optional
        Adds the ``truth`` section (R_detection, E_dist per frame and joint, worst frames).
    renders : dict, optional
        Workbench stills from ``operators.report_renders.report_renders``: ``rest`` (list of
        ``{"view", "png", "joints_px"}``) and ``worst`` (frame -> ``{"truth_png",
        "result_png"}``).
    title : str, optional
    """
    page, data = build_report(result, truth, renders, title)
    write_text_atomic(page, path)
    _readable(path)
    return data


def _readable(path) -> None:
    """The permissions of a new file under the umask (the atomic write's temporary file is
    private)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def write_index(path, entries, title: str = "ReebRig reports") -> None:
    """An index page linking reports, one row per case.

    Parameters
    ----------
    path : str or Path
    entries : list of dict
        ``{"name", "report"}`` (the report's path) and optional figures ``r_detection``,
        ``e_dist``, ``joints``, ``frames``, ``seconds``.
    """
    folder = Path(path).resolve().parent
    keys = [("r_detection", "R_detection", 3), ("e_dist", "E_dist", 4), ("joints", "joints", 0),
            ("frames", "frames", 0), ("seconds", "seconds", 1)]
    rows = []
    for e in entries:
        link = Path(e["report"]).resolve()
        try:
            href = link.relative_to(folder).as_posix()
        except ValueError:
            href = link.as_uri()
        rows.append(f'<td class="name"><a href="{_esc(href)}">{_esc(e["name"])}</a></td>'
                    + "".join(_num(e.get(k), d, k) for k, _, d in keys))
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_esc(title)}</title><link rel=\"icon\" href=\"data:,\">"
            f"<style>{STYLE}</style></head><body><h1>{_esc(title)}</h1>"
            + _table(["case"] + [label for _, label, _ in keys], rows, "index")
            + "</body></html>\n")
    write_text_atomic(page, path)
    _readable(path)

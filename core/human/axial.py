"""The trunk's joints from the body's shape: the neck is the thinnest stretch of the axial branch.

The trunk hardly moves on its own, so the motion of sec. 2.3 seldom shows where the spine, the
neck and the head joints are, and a template of body-height fractions misses bodies whose head
or neck is shorter or longer than the template's. The shape does show the neck: walking the
pERG's axial path (paper sec. 2.2, the endoskeleton's trunk) down from the head top, the body's
depth (distance from the path to the surface) grows to the head's radius, shrinks to its
smallest at the neck and grows again into the shoulders. The neck joint (its base) and the head
joint (the skull's base) sit either side of that waist; the spine joints are placed at the
template's fractions between the hips and the neck's base.

The waist is measured on several frames of the interval (the median of its arc position), so an
arm touching the head in one frame does not move it.

The pelvis joint (``hips``), placed from the crotch and the hip joints
(:func:`core.human.limbs.place_pelvis`), sits where the legs' branches and the thighs' axes say,
which is in front of the pelvis's middle: the hip joints lie forward in the pelvis, the crotch
under its front. Per frame, :func:`hips_on_sections` moves it to the centre (centroid) of the
trunk's cross-section through it, normal to the trunk's axis (hips -> neck): the pelvis's
middle, measured on the body's own girth.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

#: Where, in body heights along the axial path from the head top, the neck's waist is sought.
WAIST_WINDOW = (0.06, 0.24)
#: The waist must be at most this fraction of the head's largest depth above it.
WAIST_CONTRAST = 0.85
#: Where no waist shows (a short, full neck), the sections grow from the head's straight into
#: the trunk's: the first section this much wider than the head's crown (its widest within
#: ``WAIST_WINDOW[0]`` of the top) marks the neck, as the waist would.
HEAD_EXIT = 1.1
#: Half the neck segment's length, in body heights (Winter's neck 0.05 H; mocap skeletons
#: place the neck's base lower, up to 0.062 H).
HALF_NECK = 0.028
#: Tilts (degrees) of the section planes tried around the path's direction.
SECTION_TILTS = (25.0, 50.0)
#: Half-width (body heights) of the sampled section planes: wider than a head, so a neck's
#: section is whole, and larger sections (the shoulders) are cut off, as only the least matters.
SECTION_EXTENT = 0.08
#: Frames of an interval on which the waist is measured.
SAMPLE_FRAMES = 5
#: Half-width (body heights) of the sampled section through the pelvis: half the broadest
#: adult hip breadth (0.24 H, :data:`core.synthetic.body.RANGES`) with a margin.
PELVIS_EXTENT = 0.15


def section_radius(occupancy, centre, normal, extent: float) -> float:
    """Equivalent radius ``sqrt(area / pi)`` of the body's cross-section through ``centre``.

    The plane normal to ``normal`` is sampled on a square grid of half-width ``extent`` at half
    the occupancy's pitch; the inside samples connected to the one nearest ``centre`` make the
    section (an arm beside the neck is another component and does not count).
    """
    return float(section_radii(occupancy, centre, [normal], extent)[0])


def section_radii(occupancy, centre, normals, extent: float) -> np.ndarray:
    """:func:`section_radius` through ``centre`` for each of ``normals``, (K,): the planes'
    samples in one signed-distance call and one labelling (each plane its own components),
    the same values as one call per plane."""
    spacing = 0.5 * occupancy.pitch
    _, _, _, parts = _central_sections(occupancy, centre, normals, extent)
    return np.array([0.0 if part is None else np.sqrt(np.count_nonzero(part) * spacing ** 2
                                                        / np.pi) for part in parts])


def section_centre(occupancy, centre, normal, extent: float):
    """Centroid (3,) of the body's cross-section through ``centre`` normal to ``normal`` (the
    component at ``centre``, sampled as :func:`section_radii` samples it), or None where the
    plane misses the body."""
    a, b, ((u, v),), (part,) = _central_sections(occupancy, centre, [normal], extent)
    if part is None:
        return None
    return centre + a[part].mean() * u + b[part].mean() * v


def _central_sections(occupancy, centre, normals, extent: float):
    """The body's sections through ``centre`` normal to each of ``normals``, sampled on a
    square grid of half-width ``extent`` at half the occupancy's pitch: the grid's offsets
    ``a``, ``b`` (G, G), each plane's basis ``(u, v)``, and each plane's inside samples
    4-connected to the one nearest ``centre`` (a (G, G) mask; None where the plane misses the
    body). All planes' samples in one signed-distance call and one labelling, never connected
    across planes."""
    spacing = 0.5 * occupancy.pitch
    g = np.arange(-extent, extent + 0.5 * spacing, spacing)
    a, b = np.meshgrid(g, g, indexing="ij")
    bases = [_plane_basis(normal) for normal in normals]
    points = np.stack([centre + a[..., None] * u + b[..., None] * v for u, v in bases])
    inside = occupancy.signed_distance(points.reshape(-1, 3)).reshape(points.shape[:3]) < 0
    parts = [None] * len(normals)
    if not inside.any():
        return a, b, bases, parts
    # 4-connected within each plane (ndimage.label's default in 2D), never across planes
    structure = np.zeros((3, 3, 3), bool)
    structure[1] = ndimage.generate_binary_structure(2, 1)
    labels, _ = ndimage.label(inside, structure=structure)
    r2 = a ** 2 + b ** 2
    for k in range(len(normals)):
        if inside[k].any():
            seed = np.unravel_index(np.argmin(np.where(inside[k], r2, np.inf)), a.shape)
            parts[k] = labels[k] == labels[k][seed]
    return a, b, bases, parts


def hips_on_sections(names, targets, weights, occupancies, height):
    """The pelvis joint (``hips``) at the centre of the trunk's section through its target,
    normal to hips -> neck, frame by frame (module docstring).

    Returns a copy of ``targets`` and the number of frames moved.
    """
    targets = np.array(targets, dtype=float)
    if occupancies is None or not all(n in names for n in ("hips", "neck")):
        return targets, 0
    hips, neck = names.index("hips"), names.index("neck")
    moved = 0
    for f in np.flatnonzero((weights[:, hips] > 0) & (weights[:, neck] > 0)):
        occupancy = occupancies[f]
        if occupancy is None:
            continue
        axis = targets[f, neck] - targets[f, hips]
        if np.linalg.norm(axis) < 1e-9:
            continue
        centre = section_centre(occupancy, targets[f, hips], axis, PELVIS_EXTENT * height)
        occupancy.release()
        if centre is not None:
            targets[f, hips] = centre
            moved += 1
    return targets, moved


def _unit(v):
    v = np.asarray(v, float)
    return v / max(np.linalg.norm(v), 1e-12)


def _plane_basis(normal):
    """Two unit vectors spanning the plane normal to ``normal`` (the first one also normal to
    the coordinate axis along which ``normal`` is smallest)."""
    normal = _unit(normal)
    u = np.cross(normal, np.eye(3)[int(np.argmin(np.abs(normal)))])
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def arc_lengths(points) -> np.ndarray:
    """Cumulative arc lengths (..., P) along polylines (..., P, 3), 0 at their first point."""
    points = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(points, axis=-2), axis=-1)
    return np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, axis=-1)], axis=-1)


def segment_at(arc, s):
    """Where arc distance ``s`` falls on a polyline with arc lengths ``arc`` (P,): the segment
    ``e`` (between points ``e`` and ``e + 1``) and the fraction along it (clamped to the
    polyline; 0 on a segment of no length)."""
    e = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2))
    span = arc[e + 1] - arc[e]
    return e, float(np.clip((s - arc[e]) / span, 0.0, 1.0)) if span > 0 else 0.0


def points_at(points, arc, s) -> np.ndarray:
    """Points (len(s), 3) at arc distances ``s`` along a polyline (P, 3) with arc lengths
    ``arc``; clamped to its ends."""
    return np.column_stack([np.interp(s, arc, points[:, k]) for k in range(3)])


def radius_profile(points, occupancy, height: float, step: float):
    """Arc positions (from the first point) and section radii along a polyline's first
    ``WAIST_WINDOW[1]`` body heights, sections normal to the path's direction."""
    arc = arc_lengths(points)
    s = np.arange(0.0, min(WAIST_WINDOW[1] * height, arc[-1]), step)
    at = points_at(points, arc, s)
    # the path's direction over a few centimetres: the nodes are sparse along the neck
    reach = 0.03 * height
    ahead, behind = points_at(points, arc, s + reach), points_at(points, arc, s - reach)
    radii = np.array([section_radii(occupancy, c, tilted_normals(n),
                                    SECTION_EXTENT * height).min()
                      for c, n in zip(at, ahead - behind)])
    return s, radii


def tilted_normals(normal):
    """The normal and normals tilted from it by ``SECTION_TILTS`` degrees in six directions: a
    tube's cross-section is its smallest section through the point, whichever way the path
    between sparse nodes happens to run."""
    normal = _unit(normal)
    u, v = _plane_basis(normal)
    out = [normal]
    for tilt in np.radians(SECTION_TILTS):
        for phi in np.linspace(0.0, 2 * np.pi, 6, endpoint=False):
            out.append(np.cos(tilt) * normal + np.sin(tilt) * (np.cos(phi) * u + np.sin(phi) * v))
    return out


def waist_arc(path_points, occupancies, height: float):
    """Arc distance from the head top (first point) of the axial path's thinnest stretch.

    Parameters
    ----------
    path_points : list of (P, 3) arrays
        The axial path (head top first) on each sampled frame.
    occupancies : list
        The frames' :class:`core.shape.perg.Occupancy` (``signed_distance``, ``pitch``).
    height : float
        Body height H.

    Returns
    -------
    float or None
        The median over the frames of the waist's arc position, None where no frame shows a
        waist clearly thinner than the head above it.
    """
    found, exits = [], []
    for points, occupancy in zip(path_points, occupancies):
        s, radii = radius_profile(points, occupancy, height, occupancy.pitch)
        window = s >= WAIST_WINDOW[0] * height
        if not window.any() or s[-1] < 0.9 * WAIST_WINDOW[1] * height:
            continue
        k = int(np.argmin(np.where(window, radii, np.inf)))
        head = float(radii[:k + 1].max())
        if head > 0 and radii[k] <= WAIST_CONTRAST * head:
            found.append(float(s[k]))
            continue
        # no waist: the neck is where the sections grow past the head's into the trunk's
        crown = float(radii[~window].max())
        wider = np.flatnonzero(window & (radii > HEAD_EXIT * crown))
        if crown > 0 and len(wider):
            exits.append(float(s[wider[0]]))
    if found:
        return float(np.median(found))
    if exits:
        return float(np.median(exits))
    return None


def axial_arcs(waist: float, height: float, hips_arc: float, spine_fractions) -> dict:
    """Arc positions from the head top of the head, neck and spine joints.

    ``spine_fractions`` maps a spine joint's name to its fraction of the way from the hips to
    the neck's base (the template's).
    """
    neck = waist + HALF_NECK * height
    out = {"head": max(waist - HALF_NECK * height, 0.0), "neck": neck}
    for name, fraction in spine_fractions.items():
        out[name] = hips_arc + fraction * (neck - hips_arc)
    return out

"""The mesh's own 3D feature lines, as the cubic strokes a sketch starts from.

Creases (edges whose faces meet at more than a crease angle) and the ridges and valleys of
the surface at the drawing's scale (``core.guidance.ridges``: brows, lips, eye sockets, the fold
where a leg meets the body, which a smooth or scanned mesh has instead of creases) are
view-independent lines: drawn from every view where they show, so strokes laid on them
are right from the first step. A ridge counts as a crease of the angle its normals turn
by across two ``scale`` (its width in the drawing), so the two kinds rank together, and
ridges that run along a crease (the ball fit sees a crease as a narrow ridge) are left to
the crease, and a ridge's points (edge crossings, which zig-zag across the triangles) are
smoothed along it; the curvature is fitted over half the scale (``RESOLVE``), so a feature as wide
as the scale keeps its rims. Pieces of one feature (a ridge cut where it meets a crease, a
ring found as arcs) are joined end to end where one runs on into the other (``join_lines``).
Where the faces carry groups (material slots, colours), the borders between groups are
lines too (``boundary_polylines``), ranked with a crease of ``BOUNDARY_TURN``; a border
along a crease is left to the crease, a ridge along a border to the border. Creases are
chained into polylines (going on through a junction along the edge that turns least, up
to ``THROUGH_TURN``; cut only at hairpins, ``SPLIT_TURN``), so an eye socket's
ring or a brow is one line, not a handful; lines are cut into pieces no longer than a
stroke should be, each fitted by least squares (chord-length parameters, end points
fixed) and ranked by salience (length times the mean turn of the faces), most salient
first. A path of several cubics covers a piece that many times longer: its corners
(turns over ``CORNER_TURN``, the sharpest first) are joints of the path, the spans between
them share the other cubics by arc length, one cubic fitted per part, the cubics meeting
(C0) at points of the line.
"""
from __future__ import annotations

import numpy as np
import trimesh

from scipy.spatial import cKDTree

from .curvature import principal_curvatures
from .lines import _densify
from .edge_chains import chain_edges, smooth_along
from .ridges import ridge_polylines

__all__ = ["crease_polylines", "boundary_polylines", "boundary_lines", "ridge_lines", "feature_pieces",
           "feature_polylines", "join_features", "line_pieces", "fit_strokes", "line_strokes", "RIDGE_TURN", "BOUNDARY_TURN"]
# Degrees a ridge's normals must turn across its width (two scales) to be drawn: about
# half the crease angle, since a ridge's turn is spread where a crease's is on one edge.
RIDGE_TURN = 20.0
# A crease goes on through a junction along the edge that turns least, up to this (degrees).
THROUGH_TURN = 90.0
# Lines are cut where they turn by more than this at a vertex (degrees); gentler corners are
# joints of the path fitted to them (``CORNER_TURN``).
SPLIT_TURN = 120.0
# Pieces of one feature join where both run on within this (degrees, ``join_lines``).
JOIN_TURN = 75.0
# The curvature behind the ridges is fitted over this share of the drawing's scale: a fit
# over the whole scale (a ball of two scales) flattens a feature as wide as the scale (an
# eyeball, a lip's edge, a nostril), so its rim is never found; at half the scale such a
# rim is resolved, and the threshold (a turn per two scales) still decides what is drawn.
RESOLVE = 0.5
# A feature turning by more than this (degrees) at a vertex turns at a joint of its path
# (``_fit_path``): a cubic fitted across the corner would cut it.
CORNER_TURN = 35.0
# Points a cubic is fitted to at least (``_dense``).
FIT_POINTS = 8
# A border between face groups (a material's edge) ranks with a crease of this many degrees:
# a person draws where the paint changes as surely as a sharp fold.
BOUNDARY_TURN = 60.0
# Ridge lines are smoothed along themselves by a Gaussian of this many points (taken every
# half fit): their points are edge crossings that zig-zag across the triangles.
RIDGE_SMOOTH = 2.0


def _split_at_turns(points: np.ndarray, max_turn_deg: float | None = None) -> list[np.ndarray]:
    """Pieces of a polyline cut at vertices where it turns by more than ``max_turn_deg``
    (None: ``SPLIT_TURN``)."""
    max_turn_deg = SPLIT_TURN if max_turn_deg is None else max_turn_deg
    if len(points) < 3:
        return [points]
    d = np.diff(points, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    turn = np.degrees(np.arccos(np.clip((d[:-1] * d[1:]).sum(1), -1.0, 1.0)))
    cuts = np.flatnonzero(turn > max_turn_deg) + 1
    bounds = [0, *cuts.tolist(), len(points) - 1]
    return [points[a:b + 1] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def _split_by_length(points: np.ndarray, max_length: float) -> list[np.ndarray]:
    """Pieces of a polyline of about equal arc length, each at most ``max_length``."""
    arc = np.linalg.norm(np.diff(points, axis=0), axis=1).sum()
    return _split_even(points, max(1, int(np.ceil(arc / max_length - 1e-9))))


def _split_even(points: np.ndarray, count: int) -> list[np.ndarray]:
    """``count`` pieces of a polyline of equal arc length (a piece keeps the original
    vertices inside it, with an interpolated vertex at each cut)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    cuts = np.linspace(0.0, arc[-1], count + 1)
    pieces = []
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        inner = points[(arc > lo) & (arc < hi)]
        ends = [np.array([np.interp(t, arc, points[:, k]) for k in range(3)]) for t in (lo, hi)]
        pieces.append(np.vstack([ends[0], inner, ends[1]]))
    return pieces


def crease_polylines(mesh: trimesh.Trimesh, crease_angle: float = 40.0,
                     max_turn_deg: float | None = None) -> list[tuple[np.ndarray, float]]:
    """``[(points (m, 3), mean turn in degrees), ...]``: the mesh's crease edges (faces
    meeting at more than ``crease_angle``) chained and cut at turns sharper than
    ``max_turn_deg``."""
    angles = np.degrees(mesh.face_adjacency_angles)
    sharp = angles > crease_angle
    if not sharp.any():
        return []
    edges = mesh.face_adjacency_edges[sharp]
    turn_of = {(min(a, b), max(a, b)): t for (a, b), t in zip(edges.tolist(), angles[sharp])}
    out = []
    for chain in chain_edges(edges, mesh.vertices, THROUGH_TURN):
        turns = [turn_of[(min(a, b), max(a, b))] for a, b in zip(chain[:-1], chain[1:])]
        for piece in _split_at_turns(mesh.vertices[chain], max_turn_deg):
            out.append((piece, float(np.mean(turns))))
    return out


def boundary_polylines(mesh: trimesh.Trimesh, groups: np.ndarray, smooth: float,
                       max_turn_deg: float | None = None) -> list[tuple[np.ndarray, float]]:
    """``[(points (m, 3), BOUNDARY_TURN), ...]``: the edges between faces of different
    ``groups`` (a label per face: a material slot, a colour) chained, smoothed along
    themselves over ``smooth`` (a length, 0: not smoothed; a border painted across a
    triangulated surface is a staircase of its edges) and cut at turns sharper than
    ``max_turn_deg``: a painted iris, a lip's edge, a seam between two materials, lines the
    shape alone does not have."""
    groups = np.asarray(groups)
    if groups.shape != (len(mesh.faces),):
        raise ValueError(f"groups must hold one label per face ({len(mesh.faces)}), got shape {groups.shape}")
    pairs = mesh.face_adjacency
    edges = mesh.face_adjacency_edges[groups[pairs[:, 0]] != groups[pairs[:, 1]]]
    out = []
    for chain in chain_edges(edges, mesh.vertices, THROUGH_TURN) if len(edges) else []:
        line = mesh.vertices[chain]
        if smooth > 0:
            spacing = min(0.5 * np.linalg.norm(np.diff(line, axis=0), axis=1).mean(), 0.5 * smooth)
            line = smooth_along(_densify(line, spacing), chain[0] == chain[-1], smooth / spacing)
        out += [(piece, BOUNDARY_TURN) for piece in _split_at_turns(line, max_turn_deg)]
    return out


def _fit_cubic(points: np.ndarray) -> np.ndarray:
    """(4, 3) cubic through the polyline's ends nearest its points in the least-squares
    sense at chord-length parameters (the two inner control points are free)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(seg)]) / max(seg.sum(), 1e-12)
    p0, p3 = points[0], points[-1]
    if len(points) < 3:
        return np.stack([p0, p0 + (p3 - p0) / 3.0, p0 + 2.0 * (p3 - p0) / 3.0, p3])
    b = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3], 1)
    rhs = points - np.outer(b[:, 0], p0) - np.outer(b[:, 3], p3)
    inner = np.linalg.lstsq(b[:, 1:3], rhs, rcond=None)[0]
    return np.stack([p0, inner[0], inner[1], p3])


def _corners(points: np.ndarray, most: int, min_turn_deg: float = CORNER_TURN) -> list[int]:
    """Indices of the inner vertices of a polyline where it turns by more than
    ``min_turn_deg``, the sharpest ``most`` of them, in order along it."""
    if most <= 0 or len(points) < 3:
        return []
    d = np.diff(points, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    turn = np.degrees(np.arccos(np.clip((d[:-1] * d[1:]).sum(1), -1.0, 1.0)))
    sharp = np.flatnonzero(turn > min_turn_deg)
    return sorted((sharp[np.argsort(-turn[sharp], kind="stable")][:most] + 1).tolist())


def _fit_path(points: np.ndarray, segments: int) -> np.ndarray:
    """(3 segments + 1, 3) open path of ``segments`` cubics fitted to a polyline: its
    corners (turns over ``CORNER_TURN``, the sharpest ``segments - 1``) are joints of the
    path, so a feature that turns (an eye socket's corner, a brow's V) is followed, not cut
    across; the spans between them share the other cubics by arc length (the longest
    span first), each span cut into equal parts, one ``_fit_cubic`` per part. A closed
    polyline gives a path whose ends meet."""
    cuts = _corners(points, segments - 1)
    spans = [points[a:b + 1] for a, b in zip([0, *cuts], [*cuts, len(points) - 1])]
    length = np.array([np.linalg.norm(np.diff(s, axis=0), axis=1).sum() for s in spans])
    count = np.ones(len(spans), dtype=int)
    for _ in range(segments - len(spans)):
        count[int(np.argmax(length / count))] += 1
    cubics = [_fit_cubic(_dense(part)) for span, k in zip(spans, count) for part in _split_even(span, int(k))]
    return np.concatenate([cubics[0], *(c[1:] for c in cubics[1:])])


def _dense(points: np.ndarray, per_cubic: int = FIT_POINTS) -> np.ndarray:
    """The polyline with points added along its edges, ``per_cubic`` of them at least, its
    vertices kept: a cubic fitted to a few vertices (a low-poly crease, three per cubic) is
    free between them and overshoots; fitted to the edges it follows them."""
    arc = np.linalg.norm(np.diff(points, axis=0), axis=1).sum()
    return _densify(points, arc / per_cubic) if arc > 0 and len(points) < per_cubic else points


def _resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """The polyline at about ``spacing`` steps of arc length, lightly smoothed (ridge lines
    zig-zag across the triangles they cross), its ends kept."""
    count = max(1, int(round(np.linalg.norm(np.diff(points, axis=0), axis=1).sum() / spacing)))
    even = np.vstack([piece[0] for piece in _split_even(points, count)] + [points[-1:]])
    if len(even) > 2:
        even[1:-1] = 0.25 * even[:-2] + 0.5 * even[1:-1] + 0.25 * even[2:]
    return even


def _runs_away_from(points: np.ndarray, tree: cKDTree | None, radius: float) -> list[np.ndarray]:
    """The runs of a polyline farther than ``radius`` from every point of ``tree``."""
    if tree is None:
        return [points]
    far = tree.query(points)[0] > radius
    cuts = np.flatnonzero(np.diff(far.astype(int))) + 1
    return [run for run, keep in zip(np.split(points, cuts), far[np.r_[0, cuts]]) if keep and len(run) > 1]


def ridge_lines(mesh: trimesh.Trimesh, creases: list[tuple[np.ndarray, float]], scale: float,
                ridge_turn: float = RIDGE_TURN, max_turn_deg: float | None = None) -> list[tuple[np.ndarray, float]]:
    """``[(points (m, 3), turn in degrees), ...]``: the ridges and valleys at ``scale`` (a
    length: ``core.guidance.detail.DETAIL`` x the object's diameter by default) whose normals turn by at least
    ``ridge_turn`` across two scales, away from the ``creases`` (``crease_polylines``), cut
    at turns sharper than ``max_turn_deg``. ``scale`` 0: none."""
    if scale <= 0:
        return []
    fit = RESOLVE * scale  # lengths of the fit: a ridge's width, its shortest piece, its spacing
    ridges = [(smooth_along(_resample(points, 0.5 * fit), bool(np.allclose(points[0], points[-1])), RIDGE_SMOOTH),
               float(np.degrees(k * 2 * scale))) for points, k, _kind in ridge_polylines(
        mesh, principal_curvatures(mesh, fit), np.radians(ridge_turn) / (2 * scale), 2 * fit)]
    return _away_from(ridges, creases, fit, max_turn_deg)


def _away_from(lines: list[tuple[np.ndarray, float]], taken: list[tuple[np.ndarray, float]], fit: float,
               max_turn_deg: float | None = None) -> list[tuple[np.ndarray, float]]:
    """The runs of ``lines`` (resampled every half ``fit``, lightly smoothed) farther than 1.5
    ``fit`` from the ``taken`` lines, cut at turns sharper than ``max_turn_deg``: a line that
    runs along one already drawn is left to it."""
    tree = cKDTree(np.concatenate([_resample(p, 0.5 * fit) for p, _ in taken])) if taken else None
    out = []
    for points, turn in lines:
        for run in _runs_away_from(_resample(points, 0.5 * fit), tree, 1.5 * fit):
            out += [(piece, turn) for piece in _split_at_turns(run, max_turn_deg)]
    return out


def _without_repeats(points: np.ndarray) -> np.ndarray:
    """The polyline without a vertex equal to the one before it: a repeated vertex is a
    zero-length edge, which ``_corners`` takes for a corner (a path's cubic then spans
    nothing)."""
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return points[np.r_[True, step > 1e-12 * max(1.0, float(np.abs(points).max()))]]


def _end_direction(points: np.ndarray, at_start: bool, reach: float) -> np.ndarray:
    """Unit direction in which the polyline leaves through one end (over ``reach`` of arc)."""
    run = points if at_start else points[::-1]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(run, axis=0), axis=1))])
    inner = run[min(int(np.searchsorted(arc, reach)), len(run) - 1)]
    out = run[0] - inner
    return out / max(np.linalg.norm(out), 1e-12)


def join_lines(lines: list[tuple[np.ndarray, float]], gap: float, max_turn_deg: float | None = None
               ) -> list[tuple[np.ndarray, float]]:
    """``lines`` with ends less than ``gap`` apart joined where one line runs on into the
    other (both ends' directions within ``max_turn_deg`` of the step across the gap), the
    nearest ends first: the pieces of one feature (a ridge cut where it meets a crease, an
    eye ring found as two arcs) become one line; a chain whose last end meets its first is
    closed (its first point repeated at the end). Turns are averaged by length."""
    lines = [(np.asarray(p, dtype=np.float64), float(t)) for p, t in lines if len(p) >= 2]
    if len(lines) < 1 or gap <= 0:
        return lines
    # End 2 i is line i's first point, 2 i + 1 its last; ``out`` the direction it leaves in.
    ends = np.array([p[k] for p, _ in lines for k in (0, -1)])
    out = np.array([_end_direction(p, first, gap) for p, _ in lines for first in (True, False)])
    limit = np.cos(np.radians(JOIN_TURN if max_turn_deg is None else max_turn_deg))
    pairs = sorted(((float(np.linalg.norm(ends[i] - ends[j])), i, j)
                    for i, j in cKDTree(ends).query_pairs(gap)), key=lambda item: item[0])
    link = {}
    for dist, i, j in pairs:
        if i in link or j in link or i // 2 == j // 2 and len(lines[i // 2][0]) < 3:
            continue
        across = (ends[j] - ends[i]) / dist if dist > 1e-12 else out[i]
        if min(out[i] @ across, -(out[j] @ across), -(out[i] @ out[j])) >= limit:
            link[i], link[j] = j, i
    joined, seen = [], set()
    # Walk each chain from an unlinked end (open chains), then what is left (closed ones).
    starts = [e for e in range(len(ends)) if e not in link] + list(range(len(ends)))
    for start in starts:
        if start // 2 in seen:
            continue
        parts, end = [], start
        while end // 2 not in seen:
            seen.add(end // 2)
            points, turn = lines[end // 2]
            parts.append((points if end % 2 == 0 else points[::-1], turn))
            end = link.get(end ^ 1, -1)  # the other end of this line, and what it links to
            if end < 0:
                break
        points = _without_repeats(np.vstack([p for p, _ in parts]))  # pieces that meet share their point
        if end >= 0 and end == start and len(points) > 1:  # round to the start: closed
            points = _without_repeats(np.vstack([points, points[:1]]))
        length = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p, _ in parts])
        joined.append((points, float((length * [t for _, t in parts]).sum() / max(length.sum(), 1e-12))))
    return joined


def feature_pieces(mesh: trimesh.Trimesh, crease_angle: float, scale: float, groups: np.ndarray | None = None
                   ) -> tuple[list[tuple[np.ndarray, float]], list[tuple[np.ndarray, float]]]:
    """``(creases, others)``, each ``[(points (m, 3), turn in degrees), ...]``: the creases of
    ``mesh``, and the borders between face ``groups`` (``boundary_lines``; none without
    groups) with the ridges and valleys (``ridge_lines``), in pieces as found."""
    creases = crease_polylines(mesh, crease_angle)
    borders = boundary_lines(mesh, groups, creases, scale)
    return creases, borders + ridge_lines(mesh, creases + borders, scale)


def feature_polylines(mesh: trimesh.Trimesh, crease_angle: float, scale: float, groups: np.ndarray | None = None
                      ) -> list[tuple[np.ndarray, float]]:
    """``[(points (m, 3), turn in degrees), ...]``: the ``feature_pieces`` of ``mesh``,
    pieces of one feature joined (``join_lines`` across two ``scale``)."""
    return join_features(sum(feature_pieces(mesh, crease_angle, scale, groups), []), scale)


def join_features(pieces: list[tuple[np.ndarray, float]], scale: float) -> list[tuple[np.ndarray, float]]:
    """``feature_polylines`` of the ``feature_pieces`` found at ``scale``."""
    return join_lines(pieces, 2.0 * scale)


def boundary_lines(mesh: trimesh.Trimesh, groups: np.ndarray | None, creases: list[tuple[np.ndarray, float]],
                   scale: float) -> list[tuple[np.ndarray, float]]:
    """The borders between face ``groups`` (``boundary_polylines``; none for None) smoothed
    over the ridges' fit (``RESOLVE`` x ``scale``) and away from the ``creases``, resampled
    as ridges are (``scale`` 0: as their edges run)."""
    if groups is None:
        return []
    if scale <= 0:  # no drawing scale: the borders as their edges run
        return boundary_polylines(mesh, groups, 0.0)
    return _away_from(boundary_polylines(mesh, groups, RESOLVE * scale), creases, RESOLVE * scale)


def line_pieces(lines: list[tuple[np.ndarray, float]], max_length: float, min_length: float
                ) -> list[tuple[np.ndarray, float]]:
    """``[(points, salience), ...]``: feature ``lines`` (``feature_polylines``) cut into
    pieces of at most ``max_length`` of arc (equal ones), none shorter than ``min_length``,
    most salient (length x turn) first."""
    pieces = []
    for points, turn in lines:
        for piece in _split_by_length(points, max_length):
            length = float(np.linalg.norm(np.diff(piece, axis=0), axis=1).sum())
            if length >= min_length:
                pieces.append((piece, length * turn))
    pieces.sort(key=lambda item: -item[1])
    return pieces


def fit_strokes(pieces: list[np.ndarray], segments: int) -> np.ndarray:
    """``(len(pieces), 3 segments + 1, 3)``: a path of ``segments`` cubics on each polyline."""
    if not len(pieces):
        return np.zeros((0, 3 * segments + 1, 3))
    return np.stack([_fit_path(piece, segments) for piece in pieces])


def line_strokes(lines: list[tuple[np.ndarray, float]], n: int, max_length: float, min_length: float,
                 segments: int = 1) -> np.ndarray:
    """``(k <= n, 3 segments + 1, 3)`` strokes of ``segments`` cubics along feature ``lines``
    (``feature_polylines``), most salient first: pieces of at most ``segments`` x
    ``max_length`` (arc length), none shorter than ``min_length``."""
    kept = line_pieces(lines, segments * max_length, min_length)[:max(n, 0)]
    # none: no feature, or none asked for (the feature share of a one-path sketch is 0)
    return fit_strokes([piece for piece, _ in kept], segments)

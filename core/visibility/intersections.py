"""Intersection lines, as Line Art draws them: where a result's guidance mesh cuts another
mesh of the scene.

* ``intersection_curves`` (view independent): the curves' vertices are the points where an
  edge of one mesh crosses a face of the other, both ways (embree casts each edge along
  itself, as far as its length); two of them are joined when they lie on the same pair of
  faces, one of each mesh (two triangles meet in one segment, whose ends are such
  crossings); chained at shared points into polylines, open or closed. Only the edges of
  faces inside the other mesh's box are cast.
* ``IntersectionCurves`` keeps them per instance of a ``SceneOccluder`` (the scene keeps an
  ``Instance`` while its geometry and matrix stand, ``scene.occluders``), so they are
  computed once per change; an instance whose world box misses the guidance's costs a box
  test, no BVH and no ray.
* ``visible_lines`` projects them for one camera and keeps what the camera sees, as pixel
  polylines like ``ContourExtractor.polylines``'.

Self-intersections of one mesh are not drawn.
"""
from __future__ import annotations

import numpy as np

from ..camera import NEAR, Camera
from ..guidance.raycast import MeshCaster, caster_for
from .contours.polylines import _chains, _join, _lengths, _norms
from .scene_occlusion import LazyCaster, transform_points, world_box

__all__ = ["intersection_curves", "IntersectionCurves", "visible_lines"]

# After a crossing, the next cast along an edge starts this share of the target mesh's size
# further on: embree (float32) may otherwise report the face just crossed again.
_STEP = 1e-6
_MAX_CROSSINGS = 64      # faces one edge may cross, at most
_MAX_SAMPLES = 4096      # samples per curve segment, at most (segments crossing the near plane)
_BOX_PAD = 1e-6          # boxes padded by this share of their diagonal (embree's rounding)


def _padded_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = points.min(0), points.max(0)
    pad = _BOX_PAD * max(float(np.linalg.norm(hi - lo)), 1e-300)
    return lo - pad, hi + pad


def _faces_in_box(vertices: np.ndarray, faces: np.ndarray, lo, hi) -> np.ndarray:
    """Indices of the faces whose box meets the box [lo, hi]."""
    tri = vertices[faces]
    return np.flatnonzero((tri.min(1) <= hi).all(1) & (tri.max(1) >= lo).all(1))


def _built(caster) -> MeshCaster:
    return caster.built() if isinstance(caster, LazyCaster) else caster


def _crossings(caster: MeshCaster, a: np.ndarray, b: np.ndarray):
    """Every face of ``caster`` that the segments ``a -> b (N, 3)`` cross, in its space:
    (segment, face, fraction t along the segment) arrays. A segment is cast from its start,
    then again from just past each face it meets, until none is left before its end."""
    d = b - a
    size = float(np.ptp(np.asarray(caster.mesh.bounds), axis=0).max())
    step = _STEP * size / np.maximum(_norms(d), 1e-300)
    seg, start, last = np.arange(len(a)), np.zeros(len(a)), np.full(len(a), -1)
    found = []
    for _ in range(_MAX_CROSSINGS):
        if len(seg) == 0:
            break
        face, t = caster.first_hits(a[seg] + start[:, None] * d[seg], d[seg])
        t = start + t
        on = (face >= 0) & (t <= 1.0)
        new = on & (face != last)
        found.append((seg[new], face[new], np.clip(t[new], 0.0, 1.0)))
        seg, start, last = seg[on], np.maximum(t[on], start[on]) + step[seg[on]], face[on]
    if not found:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return tuple(np.concatenate(parts) for parts in zip(*found))


def _faces_of(edges: np.ndarray, face_edges: np.ndarray, face_of: np.ndarray):
    """Per entry of ``edges`` the faces that have it, given each face edge's edge id
    (``face_edges``) and face (``face_of``): (entry, face) pairs."""
    order = np.argsort(face_edges, kind="stable")
    ids = face_edges[order]
    lo, hi = np.searchsorted(ids, edges, "left"), np.searchsorted(ids, edges, "right")
    count = hi - lo
    rows = np.repeat(np.arange(len(edges)), count)
    at = np.repeat(lo - np.cumsum(count) + count, count) + np.arange(count.sum())
    return rows, face_of[order[at]]


class _Side:
    """One mesh of a pair: its caster, its vertices in the guidance's space (``here``) and
    in the space of the other mesh's caster (``there``, where its edges are cast)."""

    def __init__(self, caster, here: np.ndarray, there: np.ndarray):
        self.caster, self.mesh = caster, caster.mesh
        self.faces = np.asarray(self.mesh.faces, dtype=np.int64)
        self.here, self.there = here, there

    def edges_in(self, lo, hi):
        """The unique edges (vertex pairs) of the faces in the box [lo, hi] (the guidance's
        space), and per face edge of those faces its row among them and its face."""
        chosen = _faces_in_box(self.here, self.faces, lo, hi)
        inverse = np.asarray(self.mesh.edges_unique_inverse).reshape(-1, 3)[chosen].ravel()
        ids, rows = np.unique(inverse, return_inverse=True)
        return np.asarray(self.mesh.edges_unique)[ids], rows, np.repeat(chosen, 3)


def intersection_curves(guidance, other, to_other) -> list[np.ndarray]:
    """The curves where mesh ``guidance`` meets mesh ``other``, in ``guidance``'s space:
    polylines ``(n, 3)``, a closed one ending where it starts.

    ``guidance``: a ``trimesh.Trimesh`` or its ``MeshCaster``; ``other``: a ``MeshCaster``
    (or a ``LazyCaster``, built only when the boxes meet) in its own space, to which
    ``to_other (4, 4)`` maps ``guidance``'s."""
    to_other = np.asarray(to_other, dtype=np.float64)
    guidance = caster_for(guidance)
    vertices = np.asarray(guidance.mesh.vertices, dtype=np.float64)
    theirs_here = transform_points(np.linalg.inv(to_other), np.asarray(other.mesh.vertices, dtype=np.float64))
    mine = _Side(guidance, vertices, transform_points(to_other, vertices))
    theirs = _Side(other, theirs_here, theirs_here)
    their_edges, their_rows, their_faces = theirs.edges_in(*_padded_box(vertices))
    if len(their_edges) == 0:
        return []
    my_edges, my_rows, my_faces = mine.edges_in(*_padded_box(theirs_here[their_edges.ravel()]))
    if len(my_edges) == 0:
        return []
    # Each side's edges against the other's faces, in that caster's space; the points in
    # the guidance's (an affine map keeps the fraction along a segment).
    points, pairs, n_points = [], [], 0
    for side, edges, rows, faces, target in ((mine, my_edges, my_rows, my_faces, theirs),
                                             (theirs, their_edges, their_rows, their_faces, mine)):
        seg, face, t = _crossings(_built(target.caster), side.there[edges[:, 0]], side.there[edges[:, 1]])
        ends = side.here[edges[seg]]
        points.append(ends[:, 0] + t[:, None] * (ends[:, 1] - ends[:, 0]))
        # The crossing lies on every face of its edge, each paired with the face it crossed.
        hit, edge_face = _faces_of(seg, rows, faces)
        pair = (edge_face, face[hit]) if side is mine else (face[hit], edge_face)
        pairs.append((n_points + hit, *pair))
        n_points += len(seg)
    node, my_face, their_face = (np.concatenate(p) for p in zip(*pairs))
    key = my_face * len(theirs.faces) + their_face
    order = np.argsort(key, kind="stable")
    key, node = key[order], node[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[first, len(key)])
    two = first[count == 2]  # a pair of faces whose crossings are not two is degenerate
    if len(two) == 0:
        return []
    links = np.stack([node[two], node[two + 1]], 1)
    points = np.concatenate(points)
    return [points[verts] for verts, _ in _chains(links)]


class IntersectionCurves:
    """The intersection curves of one guidance mesh (``guidance``, in its result's space)
    with a scene's instances, each instance's computed once for one placement of the
    guidance and kept while the scene keeps that instance."""

    def __init__(self, guidance):
        self.caster = caster_for(guidance)
        self._bounds = np.asarray(self.caster.mesh.bounds, dtype=np.float64)
        self._known: dict = {}  # (instance, to_world bytes) -> its curves

    def __call__(self, instances, to_world) -> list[np.ndarray]:
        """The curves where the guidance, placed in the world by ``to_world (4, 4)``, meets
        ``instances`` (``scene_occlusion.Instance``s), in the guidance's space."""
        to_world = np.asarray(to_world, dtype=np.float64)
        lo, hi = world_box(to_world, self._bounds)
        known, out = {}, []
        for instance in instances:
            key = (instance, to_world.tobytes())
            curves = self._known.get(key)
            if curves is None:
                other_lo, other_hi = world_box(instance.matrix, np.asarray(instance.caster.mesh.bounds))
                apart = (other_lo > hi).any() or (other_hi < lo).any()
                curves = [] if apart else intersection_curves(
                    self.caster, instance.caster, np.linalg.inv(instance.matrix) @ to_world)
            known[key] = curves
            out += curves
        self._known = known
        return out


def _resampled(curve: np.ndarray, camera: Camera, spacing_px: float) -> np.ndarray:
    """``curve (n, 3)`` with points put in so no step is longer than ``spacing_px`` on
    screen (its vertices kept)."""
    xy = camera.project(curve)[0]
    steps = np.ceil(np.nan_to_num(_norms(np.diff(xy, axis=0)) / spacing_px, nan=1.0))
    per = np.clip(steps, 1, _MAX_SAMPLES).astype(np.int64)
    seg = np.repeat(np.arange(len(per)), per)
    f = (np.arange(len(seg)) - np.repeat(np.cumsum(per) - per, per)) / per[seg]
    a, b = curve[:-1][seg], curve[1:][seg]
    return np.vstack([a + f[:, None] * (b - a), curve[-1:]])


def visible_lines(curves, camera: Camera, occluders, margin: float = 1e-4, spacing_px: float = 0.5,
                  join_px: float = 1.0, min_length_px: float = 1.0,
                  with_depth: bool = False) -> list[tuple[np.ndarray, bool]]:
    """What ``camera`` sees of ``curves`` (polylines in the camera's space) as pixel
    polylines ``[(points (n, 2), closed)]``, as ``ContourExtractor.polylines`` gives them.

    The curves are sampled every ``spacing_px`` on screen; a sample is seen when it lies
    past the near plane and none of ``occluders`` (``occluded(eye, points, margin)``; None
    left out) meets its ray more than ``margin`` x its distance before it: both meshes meet
    on the line, so the test stops a hair towards the camera. Runs of seen samples are
    joined where their ends meet within ``join_px`` (a loop cut at its start), and paths
    shorter than ``min_length_px`` dropped. ``with_depth``: points ``(n, 3)``, each one's
    depth third, as ``ContourExtractor.polylines`` gives them for Grease Pencil."""
    if not curves:
        return []
    dense = [_resampled(c, camera, spacing_px) for c in curves]
    points = np.concatenate(dense)
    xy, depth = camera.project(points)
    seen = depth > NEAR
    margins = margin * _norms(points - camera.eye)
    for occluder in occluders:
        if occluder is not None and seen.any():
            seen[seen] = ~occluder.occluded(camera.eye, points[seen], margins[seen])
    curve = np.repeat(np.arange(len(dense)), [len(d) for d in dense])
    cuts = np.flatnonzero((seen[1:] != seen[:-1]) | (curve[1:] != curve[:-1])) + 1
    drawn = np.column_stack([xy, depth]) if with_depth else xy
    pieces = [drawn[run] for run in np.split(np.arange(len(points)), cuts) if seen[run[0]] and len(run) > 1]
    paths = _join(pieces, join_px)
    return [path for path, length in zip(paths, _lengths(paths)) if length >= min_length_px]

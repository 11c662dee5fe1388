"""Visible occluding contours of a mesh for one camera, as 2D cubic Bézier paths in pixels.

The view-dependent layer beside the fixed 3D strokes: where the strokes cannot follow a
silhouette that moves with the camera, these paths are recomputed per view.

Method (one ``ContourExtractor`` per mesh, called per camera):

1. Contour generator: the mesh edges whose faces differ in facing sign seen from the eye
   (perspective: sign of n . (eye - v0)), plus boundary edges. Edge/face adjacency is
   built once; a call is a few vectorised passes over the faces.
2. Chains: contour edges joined at shared vertices into polylines, split at junctions
   (vertices of other than two contour edges); the rest are closed loops.
3. Visibility: samples along each chain (about one per ``sample_px`` on screen) are ray
   tested from the eye with embree's occlusion query. A contour sample lies where the
   surface turns away, so its ray grazes the two faces of its edge: each test point is
   nudged ``nudge_px`` across the edge on screen, away from both faces (the faces of a
   contour edge project to the same side of it), and the ray stops ``margin`` short of
   it. A visible sample is drawn where the exact ray cast would mark a contour: the pixel
   pair straddling it is cast and judged by ``silhouette_lines``' rule (a depth step of
   ``depth_tol``), so where a contour fades out into a fold, its line stops as the
   reference's does. Runs end where the verdict flips, located to a quarter of the sample spacing.
4. Projection and joining: the runs' pixel polylines are joined end to end where their
   ends meet on screen (a contour that dips behind a fold and comes out again, or a loop
   cut at its start), and fitted to cubic Béziers within ``tolerance_px`` (Schneider's
   least squares with Newton reparameterisation, split at corners and worst points).

Pixels are ``core.camera``'s (x right, y down, centres at +0.5). The mesh lives in the
space of the cameras (the guidance's normalised space).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from ...camera import NEAR, Camera
from ...guidance.base import fit_unit_sphere
from ...guidance.detail import detail_depth, detail_px, large_enough
from ...guidance.edge_chains import smooth_along
from ...guidance.lines import DEPTH_TOL, hits_from_depth, silhouette_lines
from ...guidance.raycast import MeshCaster, caster_for
from .fit import fit_paths
from .polylines import _chains, _join, _lengths, _norms, _smooth3, _unit

__all__ = ["ContourExtractor", "depth_contours"]

_SPLITS = 4             # parts of the gap where a chain's visibility flips, tried at once
_MAX_SAMPLES = 256      # samples per contour edge, at most (edges crossing the near plane)
_GRAZE_PX = 0.05       # a contour this close to a pixel centre may graze its ray
# A splat's depth contour continues over steps of this share of its threshold (hysteresis).
HYSTERESIS = 0.5
# A splat's depth contours: dashes of one line up to this share of the Detail (in pixels)
# apart are joined, and lines are smoothed along themselves over this share of it.
LINK_SHARE, SMOOTH_SHARE = 1.5, 0.4


_last_edge_faces: tuple = (None, None, None)  # inverse array, valid mask, what they gave


def _edge_faces(inverse, valid: np.ndarray, n_edges: int, faces: np.ndarray) -> tuple:
    """Per edge its face count, and the manifold, boundary and non-manifold edges with their
    faces, from trimesh's ``edges_unique_inverse`` and the faces with a side (``valid``,
    per face edge); last, the vertices ``faces`` use. A function of the topology alone: a
    mesh deforming frame by frame shares its inverse array (``scene.driver``), so the last
    answer is kept for it."""
    global _last_edge_faces
    last = _last_edge_faces
    if last[0] is inverse and np.array_equal(last[1], valid):
        return last[2]
    edge_of = np.asarray(inverse)[valid]
    face_of = np.repeat(np.arange(len(valid) // 3), 3)[valid]
    face_count = np.bincount(edge_of, minlength=n_edges)
    # Manifold edges (two faces) take one comparison; boundary and non-manifold edges
    # are a contour when their faces' facing signs are mixed (or there is one face).
    by_edge = np.argsort(edge_of, kind="stable")
    first = np.r_[0, np.cumsum(face_count)[:-1]]
    manifold = np.flatnonzero(face_count == 2)
    manifold_faces = face_of[by_edge][first[manifold][:, None] + [0, 1]]
    odd = np.flatnonzero(face_count > 2)
    other = np.isin(edge_of, odd)
    # Non-manifold edges: each one's faces, as (rank among them, face) for a bincount.
    out = (face_count, manifold, manifold_faces, np.flatnonzero(face_count == 1), odd,
           np.searchsorted(odd, edge_of[other]), face_of[other], np.unique(faces))
    _last_edge_faces = (inverse, valid, out)
    return out


class ContourExtractor:
    """The visible occluding contours of one mesh: ``ContourExtractor(mesh)(camera)``.

    ``mesh``: a ``trimesh.Trimesh`` or its ``MeshCaster`` (the occluder is the mesh itself).
    ``sample_px``: spacing of the visibility samples on screen; ``nudge_px``: how far a
    test point moves off its edge on screen; ``margin``: relative distance short of the
    point where the test ray stops; ``depth_tol``: the relative depth step across a contour
    that makes it an occluding one (``core.guidance.lines``' rule, so the layer draws what
    ``silhouette_lines`` marks; 0 draws every visible contour, as Line Art does);
    ``jump_fraction``: a depth step between the pixel pair larger than this share of the
    object's diameter also marks a contour (the legibility measure's contour pixels, so a
    steep fold seen edge-on is drawn where the measure expects a line; 0 turns it off);
    ``join_px``: run ends closer than this on screen are joined; ``min_length_px``: shorter
    paths are dropped; ``tolerance_px``: fitting error; ``corner_deg``: turns sharper than
    this (over 2 px of arc) are corners of the fit.
    """

    def __init__(self, mesh, sample_px: float = 1.5, nudge_px: float = 0.25,
                 margin: float = 1e-4, depth_tol: float = DEPTH_TOL, jump_fraction: float = 0.0,
                 join_px: float = 1.0,
                 min_length_px: float = 1.0, tolerance_px: float = 0.4, corner_deg: float = 30.0):
        for name, value in (("sample_px", sample_px), ("tolerance_px", tolerance_px)):
            if not (value > 0 and np.isfinite(value)):
                raise ValueError(f"{name} must be positive, got {value}")
        self.caster: MeshCaster = caster_for(mesh)
        self.sample_px, self.nudge_px, self.margin = float(sample_px), float(nudge_px), float(margin)
        self.depth_tol = float(depth_tol)
        m = self.caster.mesh
        self.join_px, self.min_length_px = float(join_px), float(min_length_px)
        self.tolerance_px, self.corner_deg = float(tolerance_px), float(corner_deg)
        self._faces = faces = np.asarray(m.faces, dtype=np.int64)
        self._vertices = np.asarray(m.vertices, dtype=np.float64)
        self._normals = self.caster.face_normals
        self._plane = np.einsum("ij,ij->i", self._vertices[faces[:, 0]], self._normals)
        self._edges = np.asarray(m.edges_unique, dtype=np.int64)
        # Face edge k of face f is (v_k, v_k+1), trimesh's order; its opposite corner v_k+2.
        valid = np.repeat(np.linalg.norm(self._normals, axis=1) > 0, 3)  # degenerate: no side
        inverse = m.edges_unique_inverse
        edge_of = np.asarray(inverse)[valid]
        n_edges = len(self._edges)
        (self._face_count, self._manifold, self._manifold_faces, self._boundary_edges, self._odd,
         self._odd_rank, self._odd_face, used) = _edge_faces(inverse, valid, n_edges, faces)
        # ``object_diameter(m)``, its used vertices kept with the topology
        self._jump = float(jump_fraction) * (2.0 * fit_unit_sphere(self._vertices[used])[1]) \
            if jump_fraction > 0 and len(faces) else np.inf
        opposite = self._vertices[faces[:, [2, 0, 1]].ravel()]
        # bincount adds in the same order as np.add.at, several times faster
        corner_sum = np.stack([np.bincount(edge_of, weights=c, minlength=n_edges)
                               for c in opposite[valid].T], 1)
        midpoint = self._vertices[self._edges].mean(1)
        # From the edge towards its faces' far corners: the side its faces lie on.
        self._inward = np.where(self._face_count[:, None] > 0,
                                corner_sum / np.maximum(self._face_count, 1)[:, None] - midpoint, 0.0)

    # -- 1. the contour generator -------------------------------------------------------------
    def generator(self, eye) -> np.ndarray:
        """Indices into ``mesh.edges_unique`` of the contour edges seen from ``eye``."""
        eye = np.asarray(eye, dtype=np.float64).reshape(3)
        # einsum, not @: BLAS would wake its threads for a matrix-vector product this size.
        front = (np.einsum("ij,j->i", self._normals, eye) - self._plane) > 0
        f0, f1 = self._manifold_faces.T
        parts = [self._manifold[front[f0] != front[f1]], self._boundary_edges]
        if len(self._odd):
            fronts = np.bincount(self._odd_rank, weights=front[self._odd_face], minlength=len(self._odd))
            parts.append(self._odd[(fronts > 0) & (fronts < self._face_count[self._odd])])
        return np.sort(np.concatenate(parts))

    # -- 3. visibility -----------------------------------------------------------------------
    def _visible(self, camera: Camera, a, b, inward, frac, blocker=None) -> np.ndarray:
        """Bool per point ``a + frac (b - a)`` of a contour edge: is it seen from the camera
        (past the mesh and past ``blocker``, other geometry in the same space), and would the
        exact ray cast mark a contour there (``_steps``)?"""
        eye = camera.eye
        p = a + frac[:, None] * (b - a)
        ray = p - eye
        dist = _norms(ray)
        r = ray / np.maximum(dist, 1e-300)[:, None]
        # Across the edge on screen, away from the faces: the ray then misses both of them.
        away = -_unit(_reject(_reject(inward, r), _unit(_reject(b - a, r))))
        depth = np.einsum("ij,j->i", ray, camera.forward)
        pixel = (np.maximum(depth, 0.0) / camera.focal)[:, None] * away  # one pixel, across
        test = p + self.nudge_px * pixel
        seen = ~self.caster.occluded(eye, test, margin=self.margin * dist)
        seen &= depth > NEAR
        if blocker is not None and seen.any():
            seen[seen] = ~blocker.occluded(eye, test[seen], margin=self.margin * dist[seen])
        if self.depth_tol > 0 and seen.any():
            seen[seen] = self._steps(camera, p[seen], away[seen])
        return seen

    def _steps(self, camera: Camera, p, away) -> np.ndarray:
        """Bool per contour point ``p``: does ``silhouette_lines`` mark the pixel pair that
        straddles it across the contour (along the image axis nearer to ``away``)?

        The two pixel centres' rays are cast as the exact ray cast casts them, and judged by
        its rule: a hit next to a miss, or neither hit's tangent plane predicting the other's
        depth within ``depth_tol`` while the two faces are not joined by an edge. So a drawn
        point is never more than a pixel from a marked one; where a contour fades into a
        fold, both stop together."""
        xy = camera.project(p)[0]
        flat = camera.project(p + away * 1e-3)[0] - xy  # ``away`` on screen
        axis = (np.abs(flat[:, 1]) > np.abs(flat[:, 0])).astype(np.int64)
        rows, other = np.arange(len(p)), 1 - axis
        centre = np.floor(xy) + 0.5
        # Where the contour crosses the pixel row (column) through the point's pixel centre.
        across = flat[rows, axis]
        turned = np.abs(across) > 0  # an edge without a side (degenerate faces) marks nothing
        cross = xy[rows, axis] - (centre[rows, other] - xy[rows, other]) * np.where(
            turned, flat[rows, other] / np.where(turned, across, 1.0), 0.0)
        below = np.floor(cross - 0.5) + 0.5  # the pair's centres: below and below + 1
        inner_first = across > 0
        marked = self._pair_marked(camera, centre, axis, below, inner_first) & turned
        # A contour through a pixel centre makes that ray graze: try the pair beyond it.
        offset = cross - below
        retry = np.flatnonzero(~marked & turned & (np.minimum(offset, 1.0 - offset) < _GRAZE_PX))
        if len(retry):
            shift = np.where(offset[retry] < 0.5, -1.0, 1.0)
            marked[retry] = self._pair_marked(camera, centre[retry], axis[retry],
                                              below[retry] + shift, inner_first[retry])
        return marked

    def _pair_marked(self, camera: Camera, centre, axis, below, inner_first) -> np.ndarray:
        """Bool per pixel pair (``centre`` moved along ``axis`` to ``below`` and ``below + 1``,
        the inner one first): is it a contour by ``silhouette_lines``' rule?"""
        rows = np.arange(len(centre))
        pair = np.stack([centre, centre], 1)
        pair[rows, 0, axis] = np.where(inner_first, below, below + 1.0)
        pair[rows, 1, axis] = np.where(inner_first, below + 1.0, below)
        rays = _pixel_rays(camera, pair.reshape(-1, 2))
        # One origin per ray: the caster then solves only these rays' planes, not all faces'.
        face, depth = self.caster.first_hits(np.broadcast_to(camera.eye, rays.shape), rays)
        face = np.where(depth > 0, face, -1).reshape(-1, 2)
        depth, rays = depth.reshape(-1, 2), rays.reshape(-1, 2, 3)
        hit = face >= 0
        n = self.caster.face_normals[np.maximum(face, 0)]
        # Plane of hit i meets ray j at depth d_i (n_i . r_i) / (n_i . r_j) (unit-depth rays).
        own, across = np.einsum("nik,nik->ni", n, rays), np.einsum("nik,nik->ni", n, rays[:, ::-1])
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = depth * own / across
            error = np.abs(pred - depth[:, ::-1]) / depth[:, ::-1]
        error = np.where(np.isfinite(error) & (pred > 0), error, np.inf).min(1)
        # Faces joined across an edge are one surface on screen, never a step (the rule of
        # ``MeshCaster.connected``, less its shared-vertex case, which needs every face's
        # facing: it changed 1 of 5,369 pairs over the benchmark's views, at 7 ms a view).
        corners = self._faces[np.maximum(face, 0)]
        shared = (corners[:, 0, :, None] == corners[:, 1, None, :]).sum((1, 2))
        jump = hit.all(1) & (((error > self.depth_tol) & (shared < 2))
                             | (np.abs(depth[:, 0] - depth[:, 1]) > self._jump))
        return (hit[:, 0] != hit[:, 1]) | jump

    def polylines(self, camera: Camera, blocker=None, with_depth: bool = False) -> list[tuple[np.ndarray, bool]]:
        """The visible contours as pixel polylines: ``[(points (n, 2), closed), ...]``;
        ``blocker`` (``occluded(eye, points, margin)`` in the mesh's space, e.g. the rest of
        the scene, ``core.visibility.scene_occlusion``) hides them too, cut where it starts.
        ``with_depth``: points ``(n, 3)``, the third column each point's depth on the mesh
        (a drawing placed on the surface, as Grease Pencil line art is)."""
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a core.camera.Camera, got {type(camera).__name__}")
        edge_ids = self.generator(camera.eye)
        if len(edge_ids) == 0:
            return []
        chains = _chains(self._edges[edge_ids])
        points, sizes = self._visible_runs(camera, edge_ids, chains, blocker)
        if len(sizes) == 0:
            return []
        xy, depth = camera.project(points)
        pieces = np.split(np.column_stack([xy, depth]) if with_depth else xy, np.cumsum(sizes)[:-1])
        paths = _join(pieces, self.join_px)
        return [path for path, length in zip(paths, _lengths(paths)) if length >= self.min_length_px]

    def _visible_runs(self, camera: Camera, edge_ids, chains, blocker=None) -> tuple[np.ndarray, np.ndarray]:
        """3D polylines of the visible parts of ``chains`` (lists of (vertices, slots)), one
        after the other: their points ``(n, 3)`` and each one's point count."""
        verts = np.concatenate([v for v, _ in chains])
        n_edges = np.array([len(v) - 1 for v, _ in chains])
        vert_start = np.concatenate([[0], np.cumsum(n_edges + 1)[:-1]])
        edge_start = np.concatenate([[0], np.cumsum(n_edges)[:-1]])
        # Per chain edge (concatenated over chains): end points, its faces' side, its chain.
        tail = np.concatenate([vert_start[c] + np.arange(n) for c, n in enumerate(n_edges)])
        a, b = self._vertices[verts[tail]], self._vertices[verts[tail + 1]]
        inward = self._inward[edge_ids[np.concatenate([s for _, s in chains]) // 2]]
        chain_of = np.repeat(np.arange(len(chains)), n_edges)

        def point(c, u):
            """Chain ``c``'s point at parameter ``u`` in [0, n_edges[c]] (edge i is [i, i+1])."""
            i = np.minimum(np.floor(u), n_edges[c] - 1).astype(np.int64)
            g = edge_start[c] + i
            return g, u - i

        def visible(c, u):
            g, f = point(c, u)
            return self._visible(camera, a[g], b[g], inward[g], f, blocker)

        ends_px = camera.project(np.stack([a, b], 1))[0]
        length_px = _norms(ends_px[:, 1] - ends_px[:, 0])
        per_edge = np.clip(np.ceil(np.nan_to_num(length_px / self.sample_px, nan=1.0)), 1,
                           _MAX_SAMPLES).astype(np.int64)
        s_edge = np.repeat(np.arange(len(a)), per_edge)
        s_chain = chain_of[s_edge]
        rank = np.arange(len(s_edge)) - np.repeat(np.cumsum(per_edge) - per_edge, per_edge)
        s_u = (s_edge - edge_start[s_chain]) + (rank + 0.5) / per_edge[s_edge]
        seen = visible(s_chain, s_u)
        first = np.r_[True, s_chain[1:] != s_chain[:-1]]
        last = np.r_[s_chain[1:] != s_chain[:-1], True]
        starts = np.flatnonzero(seen & (first | ~np.r_[False, seen[:-1]]))
        ends = np.flatnonzero(seen & (last | ~np.r_[seen[1:], False]))
        # Both ends of every run at once: (start, hidden sample before) and (end, after).
        k = len(starts)
        outside = np.r_[s_u[starts - 1], s_u[np.minimum(ends + 1, len(s_u) - 1)]]
        at_end = np.r_[first[starts], last[ends]]
        u_end = np.r_[np.zeros(k), n_edges[s_chain[ends]]]
        u = self._flip(visible, s_chain[np.r_[starts, ends]], s_u[np.r_[starts, ends]], outside,
                       at_end, u_end)
        # Each run: its two cut points with the chain's vertices between them, all at once.
        chain = s_chain[starts]
        g, f = point(np.r_[chain, chain], u)
        cut = a[g] + f[:, None] * (b[g] - a[g])
        after = np.floor(u[:k]).astype(np.int64) + 1  # the first chain vertex past the start
        inner = np.maximum(np.ceil(u[k:]).astype(np.int64) - after, 0)
        sizes = inner + 2
        row = np.cumsum(sizes) - sizes
        points = np.empty((int(sizes.sum()), 3))
        points[row], points[row + sizes - 1] = cut[:k], cut[k:]
        rank = np.arange(int(inner.sum())) - np.repeat(np.cumsum(inner) - inner, inner)
        points[np.repeat(row + 1, inner) + rank] = self._vertices[verts[np.repeat(vert_start[chain] + after, inner) + rank]]
        return points, sizes

    @staticmethod
    def _flip(visible, chain, u_in, u_out, at_end, u_end) -> np.ndarray:
        """Where visibility flips between a visible sample ``u_in`` and a hidden ``u_out``:
        the last of the ``_SPLITS - 1`` points between them seen before the first hidden one
        (the answer of bisection, to the same ``1 / _SPLITS`` of the gap, in one call instead
        of one per halving); a run reaching the chain's end (``at_end``) stops at ``u_end``."""
        lo, hi = u_in.astype(np.float64), np.where(at_end, u_end, u_out)
        flip = np.flatnonzero(~at_end)
        if len(flip):
            step = (hi[flip] - lo[flip]) / _SPLITS
            u = lo[flip, None] + step[:, None] * np.arange(1, _SPLITS)
            seen = visible(np.repeat(chain[flip], _SPLITS - 1), u.ravel()).reshape(len(flip), -1)
            # An end cut by another object stays on the seen side.
            lo[flip] += step * np.cumprod(seen, axis=1).sum(1)
        return np.where(at_end, u_end, lo)

    # -- 4. fitting -------------------------------------------------------------------------
    def __call__(self, camera: Camera, blocker=None) -> list[np.ndarray]:
        """The visible contours as cubic Bézier paths: a list of ``(m, 4, 2)`` pixel control
        points per path (consecutive segments share end points; a closed path ends where it
        starts); ``blocker`` as in ``polylines``."""
        return self.fit(self.polylines(camera, blocker))

    def fit(self, polylines) -> list[np.ndarray]:
        """``fit_paths`` of ``polylines`` with this extractor's tolerance and corners."""
        return fit_paths(polylines, self.tolerance_px, self.corner_deg)


def depth_contours(depth, mask, camera: Camera, depth_tol: float = DEPTH_TOL,
                   tolerance_px: float = 0.4, min_length_px: float = 3.0,
                   corner_deg: float = 30.0, hysteresis: float = HYSTERESIS,
                   detail: float = 0.0) -> list[np.ndarray]:
    """Occluding contours of a depth map (a splat's front layer) as cubic Bézier paths.

    ``depth`` (H, W) viewing-axis depth and ``mask`` (H, W) its valid pixels (e.g. alpha
    above a threshold), numpy or torch, from ``camera``. The 1-px lines of
    ``silhouette_lines(hits_from_depth(...))`` are traced into polylines through pixel
    centres (8-connected, split at junctions), smoothed (a 5-tap binomial) so the pixel
    staircase becomes a line that stays within its pixels, joined where ends meet, and
    fitted like the mesh's (``fit_paths``). Pieces shorter than ``min_length_px`` are
    noise of the splat and dropped. Hysteresis, as in Canny's edges: a line continues over
    pixels whose step only passes ``hysteresis * depth_tol`` when they join it, so a
    contour whose step hovers near the threshold is one line, not dashes. With ``detail``
    (a share of the object's size, ``core.guidance.detail``) depth and mask are smoothed at that
    scale first, dashes of one line up to ``LINK_SHARE`` of it apart are joined, lines are
    smoothed along themselves over ``SMOOTH_SHARE`` of it, and paths spanning less than it
    are dropped: a sprinkle is no contour, a rim broken by the fuzz is one line.
    Same return as ``ContourExtractor.__call__``.
    """
    depth, mask = (np.asarray(a.detach().cpu() if hasattr(a, "detach") else a) for a in (depth, mask))
    mask = mask.astype(bool)
    if detail > 0:
        depth, mask = detail_depth(depth, mask, camera, detail)
    hits = hits_from_depth(depth, mask, camera)
    lines = silhouette_lines(hits, camera.eye, depth_tol)
    if 0 < hysteresis < 1:
        weak = silhouette_lines(hits, camera.eye, hysteresis * depth_tol) | lines
        labels, _ = ndimage.label(weak, structure=np.ones((3, 3)))
        lines = np.isin(labels, np.unique(labels[lines]))
    edges = _pixel_edges(lines)
    if not len(edges):
        return []
    centres = np.argwhere(lines)[:, ::-1] + 0.5
    pieces = [_smooth3(_smooth3(centres[verts])) for verts, _ in _chains(edges)]
    least = detail_px(camera, detail)
    # At the Detail's scale a line the splat's fuzz broke into dashes is one line again,
    # and its wobble smaller than the Detail is smoothed out.
    paths = _join(pieces, 1.5, LINK_SHARE * least)
    paths = [(smooth_along(p, closed, SMOOTH_SHARE * least), closed) for p, closed in paths]
    kept = [path for path, length in zip(paths, _lengths(paths))
            if length >= min_length_px and large_enough(path[0], least)]
    return fit_paths(kept, tolerance_px, corner_deg)


def _pixel_edges(lines: np.ndarray) -> np.ndarray:
    """Pairs ``(k, 2)`` of indices (into ``np.argwhere(lines)``) of 8-neighbour line pixels,
    without the diagonal of a corner that two 4-neighbour steps already turn."""
    index = np.full(lines.shape, -1)
    index[lines] = np.arange(lines.sum())
    pad = np.pad(index, 1, constant_values=-1)
    h, w = lines.shape

    def at(dy, dx):
        return pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]

    pairs = []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        link = (index >= 0) & (at(dy, dx) >= 0)
        if dy and dx:  # a diagonal only where neither pixel of its corner is a line
            link &= (at(dy, 0) < 0) & (at(0, dx) < 0)
        pairs.append(np.stack([index[link], at(dy, dx)[link]], 1))
    return np.concatenate(pairs)


def _pixel_rays(camera: Camera, xy: np.ndarray) -> np.ndarray:
    """World rays ``(n, 3)`` through pixel positions ``xy (n, 2)``, of unit viewing depth,
    as ``camera_rays`` makes them for pixel centres."""
    f = camera.focal
    cv = np.column_stack([(xy[:, 0] - 0.5 * camera.width) / f, (xy[:, 1] - 0.5 * camera.height) / f,
                          np.ones(len(xy))])
    return np.einsum("ij,kj->ik", cv, camera.c2w[:3, :3] * np.array([1.0, -1.0, -1.0]))


def _reject(v, unit):
    """``v`` without its component along the unit vectors ``unit`` (row-wise)."""
    return v - np.einsum("ij,ij->i", v, unit)[:, None] * unit

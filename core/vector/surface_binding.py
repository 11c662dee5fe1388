"""Strokes bound to the guidance surface, so they follow it when it deforms (numpy/scipy/trimesh).

When an armature, shape keys or modifiers deform the guidance mesh, its strokes must move
with it. ``StrokeBinding.bind`` takes the control points and the *rest* mesh once; after that
``StrokeBinding.pose`` takes only the deformed vertices (same topology) and returns the
re-posed control points.

Why samples, not control points: a control point of a cubic lies off the curve (its handles
can stand far from the surface), so binding it to its nearest face says little about where
the curve goes. Instead each cubic is sampled at ``samples_per_segment`` fixed parameters;
each sample is bound to its nearest point on the rest surface (face, barycentric coordinates)
and to its offset from that point, written in the face's own frame ``(e1, e2, n)`` with
``e1 = v1 - v0``, ``e2 = v2 - v0``, ``n = cross(e1, e2) / sqrt(|cross(e1, e2)|)``. That frame
scales like the face (``n`` has the length of an edge), so a rotation, translation or uniform
scale of the mesh moves every sample by exactly that similarity, and a shear of a face carries
the in-plane part of the offset with it.

Why a least-squares refit: the posed samples are no longer exactly on one cubic, but the
strokes must stay cubic Bézier paths (same layout as ``core.vector.paths``: open
``(n_paths, 3 s + 1, 3)``, closed ``(n_paths, 3 s, 3)``). The samples are linear in the
control points, ``S = B P`` with B the Bernstein matrix of the whole path (joints shared, closed
paths cyclic); B has full column rank, so ``P = pinv(B) S`` refits them, and for the rest
vertices (samples unchanged) it returns the rest control points to rounding. The
pseudo-inverse is computed once at bind, so a pose is a few gathers and one matmul.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

__all__ = ["BindingError", "StrokeBinding"]

MIN_SAMPLES = 4     # per segment: 4 distinct parameters make a cubic's 4x4 Bernstein block invertible
MAX_SAMPLES = 1024  # per segment: far past any use; bounds what a damaged file can make us allocate
CANDIDATES = 16     # nearest face centroids tried first for each sample (grown 4x where not proven)
DEGENERATE = 1e-10  # |cross(e1, e2)| below this times the longest edge squared: a face with no plane


class BindingError(ValueError):
    """Input a binding cannot be made from, or a stored / posed one that does not fit."""


# -- validation ------------------------------------------------------------------------------

def _float_array(value, name: str, shape: tuple) -> np.ndarray:
    """``value`` as float64 of ``shape`` (None: any size there), all finite."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise BindingError(f"{name} must be a float array: {err}") from None
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise BindingError(f"{name} must have shape {want}, got {arr.shape}")
    if arr.size == 0:
        raise BindingError(f"{name} is empty")
    if not np.isfinite(arr).all():
        raise BindingError(f"{name} contains NaN or Inf")
    return arr


def _int_array(value, name: str, shape: tuple, low: int, high: int) -> np.ndarray:
    """``value`` as int64 of ``shape`` with every entry in [low, high)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind != "f" or not np.isfinite(arr).all() or np.any(arr != np.round(arr)):
            raise BindingError(f"{name} must hold integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise BindingError(f"{name} must have shape {want}, got {arr.shape}")
    if arr.size == 0:
        raise BindingError(f"{name} is empty")
    if arr.min() < low or arr.max() >= high:
        raise BindingError(f"{name} must lie in [{low}, {high}), got [{arr.min()}, {arr.max()}]")
    return arr


def _scalar_int(value, name: str, low: int, high: int) -> int:
    arr = np.asarray(value).reshape(-1)
    if arr.size != 1:
        raise BindingError(f"{name} must be one integer, got shape {np.asarray(value).shape}")
    return int(_int_array(arr, name, (1,), low, high)[0])


def _n_segments(n_ctrl: int, closed: bool, name: str = "points") -> int:
    if closed:
        if n_ctrl < 3 or n_ctrl % 3:
            raise BindingError(f"{name}: a closed path needs 3*n_segments control points, got {n_ctrl}")
        return n_ctrl // 3
    if n_ctrl < 4 or (n_ctrl - 1) % 3:
        raise BindingError(f"{name}: an open path needs 3*n_segments + 1 control points, got {n_ctrl}")
    return (n_ctrl - 1) // 3


# -- geometry --------------------------------------------------------------------------------

def _path_basis(n_segments: int, closed: bool, per_segment: int) -> np.ndarray:
    """``(K, n_ctrl)`` Bernstein matrix of a whole path at its sample parameters.

    Each segment is sampled at ``linspace(0, 1, per_segment)``; a segment's start is the
    previous one's end, so it is taken once (a closed path's last end is its first start)."""
    n_ctrl = 3 * n_segments + (0 if closed else 1)
    t = np.linspace(0.0, 1.0, per_segment)
    rows = []
    for j in range(n_segments):
        ts = t[:-1] if closed else (t if j == 0 else t[1:])
        s = 1.0 - ts
        weights = np.stack([s ** 3, 3 * s * s * ts, 3 * s * ts * ts, ts ** 3], -1)
        block = np.zeros((len(ts), n_ctrl))
        for i in range(4):
            block[:, (3 * j + i) % n_ctrl] += weights[:, i]
        rows.append(block)
    return np.concatenate(rows, 0)


def _frames(corners: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` face frames, columns ``(e1, e2, n)``, of triangles ``corners (N, 3, 3)``.

    ``n = cross / sqrt(|cross|)`` has an edge's length, so the frame scales with the face; a
    collapsed face gets n = 0 (no NaN), leaving only its in-plane part."""
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    cross = np.cross(e1, e2)
    length = np.sqrt(np.linalg.norm(cross, axis=1))
    n = cross / np.where(length > 0.0, length, 1.0)[:, None]
    return np.stack([e1, e2, n], -1)


def _usable_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of faces with a plane: a zero-area (or sliver) face has no normal and a
    singular frame, so no sample may bind to it."""
    tri = vertices[faces]
    edges = tri[:, [1, 2, 0]] - tri
    longest = (edges ** 2).sum(-1).max(1)
    cross = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return np.flatnonzero((longest > 0.0) & (cross > DEGENERATE * longest))


def _nearest_on_surface(points: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index into ``tri``, closest point) of the nearest triangle to each point, exactly.

    Candidates come from the nearest face centroids (cKDTree; trimesh's own
    ``proximity.closest_point`` needs rtree and, with it, took 5.9 s for 2,300 samples on a
    20k-face sphere here, against 0.4 s for this),
    and only those whose lower bound is under the best distance so far are measured exactly.
    Two bounds: a face whose centroid is ``c`` away and whose corners lie within ``r`` of it is
    no nearer than ``c - r``; and a triangle lies within its altitude ``h`` of its longest edge
    (both angles there are acute), so it is no nearer than the distance to that edge less ``h``,
    which stays tight for slivers. A first pass over all faces finds a good best distance; then,
    per group of faces of like ``r`` (classes of a factor 4, so a few large faces do not make
    every sample search wide), the candidate set grows 4x until its farthest centroid, less the
    group's largest ``r``, is beyond the best distance: no face left out can then be nearer."""
    centroid = tri.mean(1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=-1).max(1)
    edge_sq = ((tri[:, [1, 2, 0]] - tri) ** 2).sum(-1)                    # edge i: corner i -> i+1
    longest = edge_sq.argmax(1)
    rows = np.arange(len(tri))
    edge_a, edge_b = tri[rows, longest], tri[rows, (longest + 1) % 3]
    edge_ab = edge_b - edge_a
    edge_len_sq = edge_sq[rows, longest]
    altitude = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) \
        / np.sqrt(edge_len_sq)
    n = len(points)
    best_d = np.full(n, np.inf)
    best_f = np.zeros(n, dtype=np.int64)
    best_q = np.zeros((n, 3))

    def lower_bound(sample, face, centroid_dist):
        rel = points[sample] - edge_a[face]
        t = np.clip(np.einsum("nd,nd->n", rel, edge_ab[face]) / edge_len_sq[face], 0.0, 1.0)
        to_edge = np.linalg.norm(rel - t[:, None] * edge_ab[face], axis=1)
        return np.maximum(centroid_dist - radius[face], to_edge - altitude[face])

    def measure(sample, face):
        """Exact distances of (sample, face) pairs; keep each sample's nearest if it is better."""
        q = trimesh.triangles.closest_point(tri[face], points[sample])
        d = np.linalg.norm(q - points[sample], axis=1)
        order = np.lexsort((d, sample))
        first = order[np.unique(sample[order], return_index=True)[1]]
        better = first[d[first] < best_d[sample[first]]]
        best_d[sample[better]] = d[better]
        best_f[sample[better]] = face[better]
        best_q[sample[better]] = q[better]

    k = min(CANDIDATES, len(tri))
    _, idx = cKDTree(centroid).query(points, k=k)
    measure(np.repeat(np.arange(n), k), np.asarray(idx).reshape(-1))

    level = np.floor(np.log(radius.max() / np.maximum(radius, 1e-300)) / np.log(4.0))
    level = np.minimum(level, 8).astype(np.int64)
    for lv in np.unique(level):
        members = np.flatnonzero(level == lv)
        tree = cKDTree(centroid[members])
        reach = radius[members].max()
        pending, done, k = np.arange(n), 0, min(CANDIDATES, len(members))
        while len(pending):
            still = []
            for chunk in np.array_split(pending, max(1, len(pending) * k // 2 ** 20)):  # bounded memory
                dist, idx = tree.query(points[chunk], k=k)
                dist, idx = dist.reshape(len(chunk), k), idx.reshape(len(chunk), k)
                sample = np.repeat(chunk, k - done)
                face = members[idx[:, done:]].reshape(-1)
                keep = lower_bound(sample, face, dist[:, done:].reshape(-1)) < best_d[sample]
                if keep.any():
                    measure(sample[keep], face[keep])
                # best_d only shrinks, so a sample proven here stays proven
                still.append(chunk[dist[:, -1] - reach < best_d[chunk]])
            if k == len(members):
                break
            pending = np.concatenate(still)
            done, k = k, min(4 * k, len(members))
    return best_f, best_q


# -- the binding -----------------------------------------------------------------------------

class StrokeBinding:
    """Samples of strokes bound to faces of a rest mesh; ``pose(vertices)`` re-poses them.

    Attributes: ``rest_points (n_paths, n_ctrl, 3)``, ``closed``, ``n_vertices``, ``n_faces``,
    ``samples_per_segment``; per sample (path-major, ``K`` per path): ``face_index``,
    ``face_vertices (N, 3)``, ``barycentric (N, 3)``, ``offset (N, 3)`` (coefficients of
    ``(e1, e2, n)``). Build with ``bind`` or ``from_arrays``.

    Speed (2-core CPU, 20k-face capped cylinder with slivers of aspect 20): bind of 2,288
    samples ~0.45 s; pose of 64 one-segment paths (512 samples) ~0.2 ms
    (``tests/core/test_surface_binding.py::test_bind_and_pose_times`` prints both).
    """

    def __init__(self, rest_points, closed, n_vertices, n_faces, samples_per_segment,
                 face_index, face_vertices, barycentric, offset):
        self.rest_points = rest_points
        self.closed = bool(closed)
        self.n_vertices = int(n_vertices)
        self.n_faces = int(n_faces)
        self.samples_per_segment = int(samples_per_segment)
        self.face_index = face_index
        self.face_vertices = face_vertices
        self.barycentric = barycentric
        self.offset = offset
        n_paths, n_ctrl, _ = rest_points.shape
        basis = _path_basis(_n_segments(n_ctrl, self.closed), self.closed, self.samples_per_segment)
        self._samples_per_path = len(basis)
        if len(face_index) != n_paths * len(basis):
            raise BindingError(f"face_index must hold {n_paths * len(basis)} samples "
                               f"({n_paths} paths x {len(basis)}), got {len(face_index)}")
        # One pseudo-inverse for every path: all paths share the layout and the parameters.
        self._refit = np.linalg.pinv(basis)

    @property
    def n_paths(self) -> int:
        return self.rest_points.shape[0]

    @classmethod
    def bind(cls, points, closed: bool, vertices, faces, samples_per_segment: int = 8) -> "StrokeBinding":
        """Bind control points ``(n_paths, n_ctrl, 3)`` to the rest mesh ``vertices (V, 3)``,
        ``faces (F, 3)``."""
        points = _float_array(points, "points", (None, None, 3))
        closed = bool(closed)
        n_segments = _n_segments(points.shape[1], closed)
        if not isinstance(samples_per_segment, (int, np.integer)) or isinstance(samples_per_segment, bool) \
                or not MIN_SAMPLES <= samples_per_segment <= MAX_SAMPLES:
            raise BindingError(f"samples_per_segment must be an integer in [{MIN_SAMPLES}, {MAX_SAMPLES}] "
                               f"(a cubic has 4 control points), got {samples_per_segment!r}")
        samples_per_segment = int(samples_per_segment)
        vertices = _float_array(vertices, "vertices", (None, 3))
        faces = _int_array(faces, "faces", (None, 3), 0, len(vertices))
        usable = _usable_faces(vertices, faces)
        if len(usable) == 0:
            raise BindingError(f"the mesh has no face of non-zero area ({len(faces)} faces)")

        basis = _path_basis(n_segments, closed, samples_per_segment)
        samples = np.einsum("km,nmd->nkd", basis, points).reshape(-1, 3)
        tri = vertices[faces[usable]]
        local, nearest = _nearest_on_surface(samples, tri)
        face_index = usable[local]
        corners = tri[local]
        bary = trimesh.triangles.points_to_barycentric(corners, nearest)
        bary = np.clip(bary, 0.0, None)
        bary /= bary.sum(1, keepdims=True)
        # The offset is taken from the barycentric point itself (not trimesh's closest point), so
        # posing the rest vertices gives back each sample to rounding.
        foot = np.einsum("ni,nid->nd", bary, corners)
        offset = np.linalg.solve(_frames(corners), (samples - foot)[..., None])[..., 0]
        return cls(points.copy(), closed, len(vertices), len(faces), samples_per_segment,
                   face_index.astype(np.int64), faces[face_index].astype(np.int64), bary, offset)

    def pose(self, vertices) -> np.ndarray:
        """Control points ``(n_paths, n_ctrl, 3)`` float64 for the deformed ``vertices (V, 3)``
        of the bound mesh: each sample at its barycentric point of its deformed face plus its
        offset in that face's frame, then the control points refitted to the samples."""
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.shape != (self.n_vertices, 3):
            raise BindingError(f"the binding is for a mesh of {self.n_vertices} vertices, got vertices "
                               f"of shape {vertices.shape} (rebind to the changed mesh)")
        if not np.isfinite(vertices).all():
            raise BindingError("vertices contain NaN or Inf")
        corners = vertices[self.face_vertices]                                  # (N, 3, 3)
        posed = np.einsum("ni,nid->nd", self.barycentric, corners)
        posed += np.einsum("ndj,nj->nd", _frames(corners), self.offset)
        return self._refit @ posed.reshape(self.n_paths, self._samples_per_path, 3)

    # -- storage ------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything ``from_arrays`` needs to pose again (int64 and float64 arrays only)."""
        return {"rest_points": self.rest_points.astype(np.float64),
                "closed": np.array(int(self.closed), dtype=np.int64),
                "n_vertices": np.array(self.n_vertices, dtype=np.int64),
                "n_faces": np.array(self.n_faces, dtype=np.int64),
                "samples_per_segment": np.array(self.samples_per_segment, dtype=np.int64),
                "face_index": self.face_index.astype(np.int64),
                "face_vertices": self.face_vertices.astype(np.int64),
                "barycentric": self.barycentric.astype(np.float64),
                "offset": self.offset.astype(np.float64)}

    @classmethod
    def from_arrays(cls, arrays) -> "StrokeBinding":
        """The binding stored by ``to_arrays``, checked field by field (BindingError names it)."""
        missing = [k for k in ("rest_points", "closed", "n_vertices", "n_faces", "samples_per_segment",
                               "face_index", "face_vertices", "barycentric", "offset") if k not in arrays]
        if missing:
            raise BindingError(f"stored binding lacks {', '.join(missing)}")
        closed = bool(_scalar_int(arrays["closed"], "closed", 0, 2))
        n_vertices = _scalar_int(arrays["n_vertices"], "n_vertices", 3, 2 ** 62)
        n_faces = _scalar_int(arrays["n_faces"], "n_faces", 1, 2 ** 62)
        per_segment = _scalar_int(arrays["samples_per_segment"], "samples_per_segment",
                                  MIN_SAMPLES, MAX_SAMPLES + 1)
        rest = _float_array(arrays["rest_points"], "rest_points", (None, None, 3))
        n_segments = _n_segments(rest.shape[1], closed, "rest_points")
        n = rest.shape[0] * len(_path_basis(n_segments, closed, per_segment))
        face_index = _int_array(arrays["face_index"], "face_index", (n,), 0, n_faces)
        face_vertices = _int_array(arrays["face_vertices"], "face_vertices", (n, 3), 0, n_vertices)
        barycentric = _float_array(arrays["barycentric"], "barycentric", (n, 3))
        if np.abs(barycentric.sum(1) - 1.0).max() > 1e-6:
            raise BindingError("barycentric rows must sum to 1")
        offset = _float_array(arrays["offset"], "offset", (n, 3))
        return cls(rest, closed, n_vertices, n_faces, per_segment, face_index, face_vertices,
                   barycentric, offset)

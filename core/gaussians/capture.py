"""Captures as they come: the object's Gaussians without floaters, background or ground.

A trained capture holds more than the object: near-transparent Gaussians, floaters (blobs
in mid air the optimiser left where few views constrained it), stray Gaussians around the
surface, and often a ground or table the object stands on. ``object_mask`` keeps the
object's Gaussians (numpy only; ``core.guidance.splat`` applies it before normalising):

1. inside the optional crop box (a 4x4 matrix mapping the cube [-1, 1]^3 onto the box, as
   a Blender box object's ``matrix_world`` does);
2. opacity at least ``min_opacity``;
3. without a ground: the plane holding the most Gaussians (RANSAC) is a ground when at
   least ``GROUND_SHARE`` of them lie on it, nearly all the others on one side of it, and
   it reaches well beyond the object's footprint (a box's own face does not);
   ``object_and_ground`` also gives its plane (a result may draw it as a horizon line);
4. the main cluster: occupied voxels of ``LINK`` of the scene's robust size, joined to
   their 26 neighbours, and the components holding at least ``KEEP_SHARE`` of the largest
   one's opacity mass (an object in several parts keeps them all);
5. dense enough: the distance to the ``NEIGHBOURS``-th neighbour at most ``SPARSE`` times
   its median (statistical outlier removal).

Sizes are shares of the robust size: the span of the 2nd..98th percentiles of the means.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["object_mask", "object_and_ground", "crop_box", "in_box", "MIN_OPACITY"]

MIN_OPACITY = 0.02
LINK = 0.03
KEEP_SHARE = 0.1
NEIGHBOURS = 8
SPARSE = 6.0
GROUND_SHARE = 0.1
GROUND_TOL = 0.005    # inlier distance from the plane, of the robust size (at most)
GROUND_BEYOND = 1.3   # the plane's in-plane reach over the object's footprint
ONE_SIDE = 0.97
RANSAC_TRIES = 200
SAMPLE = 20_000       # Gaussians that hypotheses are scored on (a 1 M capture stays fast)


def crop_box(lo, hi) -> np.ndarray:
    """The 4x4 crop matrix of the axis-aligned box from corner ``lo`` to corner ``hi``."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"a crop box needs corners lo < hi (3 values each), got {lo} and {hi}")
    m = np.diag([*(0.5 * (hi - lo)), 1.0])
    m[:3, 3] = 0.5 * (lo + hi)
    return m


def in_box(points: np.ndarray, box) -> np.ndarray:
    """(N,) bool: ``points (N, 3)`` inside the box that the 4x4 matrix ``box`` maps [-1, 1]^3
    onto; ValueError for a flat box (a matrix without an inverse)."""
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (4, 4) or not np.all(np.isfinite(box)) or abs(np.linalg.det(box[:3, :3])) < 1e-12:
        raise ValueError("the crop box is flat or not a 4x4 box matrix: give it a size along all three axes")
    local = (np.c_[points, np.ones(len(points))] @ np.linalg.inv(box).T)[:, :3]
    return np.all(np.abs(local) <= 1.0, axis=1)


def _robust_size(points: np.ndarray) -> float:
    lo, hi = np.percentile(points, [2.0, 98.0], axis=0)
    return max(float(np.linalg.norm(hi - lo)), 1e-12)


def _main_cluster(points: np.ndarray, weights: np.ndarray, link: float) -> np.ndarray:
    """(N,) bool: the points of the components (26-connected voxels of ``link``) holding at
    least ``KEEP_SHARE`` of the heaviest component's weight."""
    cells = np.floor((points - points.min(0)) / link).astype(np.int64)
    span = cells.max(0) + 3
    key = ((cells[:, 0] + 1) * span[1] + cells[:, 1] + 1) * span[2] + cells[:, 2] + 1
    voxels, of_point = np.unique(key, return_inverse=True)
    rows, cols = [], []
    for dx, dy, dz in np.ndindex(3, 3, 3):
        offset = ((dx - 1) * span[1] + dy - 1) * span[2] + dz - 1
        if offset <= 0:
            continue  # each pair once, and no self pairs
        at = np.searchsorted(voxels, voxels + offset)
        hit = (at < len(voxels)) & (voxels[np.minimum(at, len(voxels) - 1)] == voxels + offset)
        rows.append(np.flatnonzero(hit)), cols.append(at[hit])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(voxels),) * 2)
    _, label = connected_components(graph, directed=False)
    mass = np.bincount(label[of_point], weights=weights)
    return (mass >= KEEP_SHARE * mass.max())[label[of_point]]


def _dense(points: np.ndarray) -> np.ndarray:
    """(N,) bool: points whose ``NEIGHBOURS``-th neighbour is within ``SPARSE`` x the median."""
    if len(points) <= NEIGHBOURS:
        return np.ones(len(points), dtype=bool)
    far = cKDTree(points).query(points, k=NEIGHBOURS + 1)[0][:, -1]
    return far <= SPARSE * np.median(far)


def _ground(points: np.ndarray, size: float, rng: np.random.Generator):
    """(N,) bool: the points on a ground plane (the module doc, step 3), and the plane
    ``(point (3,), unit normal (3,))`` with its normal towards the object; none and None
    without one."""
    sample = points[rng.choice(len(points), min(SAMPLE, len(points)), replace=False)]
    tol = GROUND_TOL * size
    best, best_count = None, 0
    for _ in range(RANSAC_TRIES):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        if np.linalg.norm(normal) < 1e-12:
            continue
        normal /= np.linalg.norm(normal)
        count = int((np.abs((sample - a) @ normal) < tol).sum())
        if count > best_count:
            best, best_count = (a, normal), count
    none = np.zeros(len(points), dtype=bool), None
    if best is None or best_count < GROUND_SHARE * len(sample):
        return none
    a, normal = best
    for _ in range(3):
        # Refit to the inliers and narrow to the ground's own thickness (3 x its median
        # spread), so an object lying on it loses no more than the sliver that touches it.
        height = (points - a) @ normal
        near = points[np.abs(height) < tol]
        a = near.mean(0)
        normal = np.linalg.svd(near - a, full_matrices=False)[2][2]
        height = (points - a) @ normal
        tol = min(tol, max(3.0 * float(np.median(np.abs(height[np.abs(height) < tol]))), 1e-4 * size))
    on = np.abs(height) < tol
    off = height[~on]
    if len(off) == 0 or max((off > 0).mean(), (off < 0).mean()) < ONE_SIDE:
        return none
    flat = points - np.outer(height, normal)
    centre = np.median(flat[~on], axis=0)
    footprint = np.percentile(np.linalg.norm(flat[~on] - centre, axis=1), 98.0)
    reach = np.percentile(np.linalg.norm(flat[on] - centre, axis=1), 98.0)
    if reach <= GROUND_BEYOND * footprint:
        return none
    return on, (a, normal if (off > 0).mean() >= 0.5 else -normal)


def object_mask(means: np.ndarray, opacities: np.ndarray, crop: np.ndarray | None = None,
                min_opacity: float = MIN_OPACITY, floaters: bool = True, ground: bool = True,
                seed: int = 0) -> np.ndarray:
    """(N,) bool: the Gaussians (``means (N, 3)``, ``opacities (N,)``) of the object (the
    module doc); ``floaters`` / ``ground`` False keep what steps 4-5 / 3 would drop. Never
    empty: when nothing passes, every Gaussian of at least ``min_opacity`` stays (or all);
    ValueError when the ``crop`` box holds none of them (or is flat)."""
    return object_and_ground(means, opacities, crop, min_opacity, floaters, ground, seed)[0]


def object_and_ground(means: np.ndarray, opacities: np.ndarray, crop: np.ndarray | None = None,
                      min_opacity: float = MIN_OPACITY, floaters: bool = True, ground: bool = True,
                      seed: int = 0) -> tuple[np.ndarray, tuple | None]:
    """``object_mask`` and the ground plane it dropped: ``(point (3,), unit normal (3,))``
    in the means' frame, the normal towards the object, or None (no ground, or ``ground``
    False)."""
    means = np.asarray(means, dtype=np.float64)
    opacities = np.asarray(opacities, dtype=np.float64)
    keep = opacities >= min_opacity
    if crop is not None:
        keep &= in_box(means, crop)
        if not keep.any():  # the user's box missed the object: say so rather than draw nothing
            lo, hi = means.min(0), means.max(0)
            raise ValueError(f"the crop box holds none of the splat's {len(means)} Gaussians of opacity >= "
                             f"{min_opacity:g} (they span {np.round(lo, 3).tolist()} to {np.round(hi, 3).tolist()})")
    if keep.sum() < 4:
        return (keep if keep.any() else np.ones(len(means), dtype=bool)), None
    rows, plane = np.flatnonzero(keep), None
    if ground:  # first: a ground joins floaters that lie on it to the object
        on, plane = _ground(means[rows], _robust_size(means[rows]), np.random.default_rng(seed))
        rows = rows[~on]
    if floaters and len(rows) >= 4:
        size = _robust_size(means[rows])
        rows = rows[_main_cluster(means[rows], opacities[rows], LINK * size)]
        rows = rows[_dense(means[rows])]
    out = np.zeros(len(means), dtype=bool)
    out[rows] = True
    return (out, plane) if out.any() else (keep, None)

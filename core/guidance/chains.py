"""1-px line drawings of one view as ordered pixel chains, lifted to 3D with the view's depth.

A guidance without a mesh (a splat) knows its lines only per view; strokes laid on them
start on the line instead of settling onto it. Each 8-connected piece of a line image
gives its longest pixel path (the piece's diameter in the pixel graph: branches and spurs
are left to the other views), and the path is lifted with the depth of its pixels, cut
where the depth jumps (a line passing behind an occluder is two lines in 3D), and moved
along its rays onto the lines other views draw of it (``settle_on_views``).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from ..camera import Camera

__all__ = ["pixel_chains", "lift_chain", "settle_on_views"]


def _longest_path(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Indices into ``rows``/``cols`` (one 8-connected piece) along its longest shortest path."""
    index = {(r, c): i for i, (r, c) in enumerate(zip(rows.tolist(), cols.tolist()))}
    a, b = [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):  # each neighbour pair once
        for i, (r, c) in enumerate(zip(rows.tolist(), cols.tolist())):
            j = index.get((r + dr, c + dc))
            if j is not None:
                a.append(i), b.append(j)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(rows),) * 2).tocsr()
    first = shortest_path(graph, directed=False, unweighted=True, indices=0)
    start = int(np.argmax(np.where(np.isfinite(first), first, -1)))
    dist, pred = shortest_path(graph, directed=False, unweighted=True, indices=start, return_predecessors=True)
    node, path = int(np.argmax(np.where(np.isfinite(dist), dist, -1))), []
    while node >= 0:
        path.append(node)
        node = int(pred[node])
    return np.array(path[::-1])


def pixel_chains(lines: np.ndarray, min_pixels: int) -> list[np.ndarray]:
    """``[(k, 2) int (row, col), ...]``: the longest path of each 8-connected piece of
    ``lines`` (H, W) bool with at least ``min_pixels`` pixels, in order along the piece."""
    labels, count = ndimage.label(lines, structure=np.ones((3, 3)))
    chains = []
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        rows, cols = np.nonzero(labels[box] == k)
        if len(rows) < min_pixels:
            continue
        path = _longest_path(rows, cols)
        if len(path) >= min_pixels:
            chains.append(np.stack([rows[path] + box[0].start, cols[path] + box[1].start], 1))
    return chains


def lift_chain(chain: np.ndarray, depth: np.ndarray, camera: Camera, jump: float,
               smooth: float = 2.0) -> list[np.ndarray]:
    """``[(m, 3), ...]``: the pixel ``chain`` (row, col) lifted to 3D at the centres of its
    pixels with ``depth`` (camera-axis), smoothed along the chain over ``smooth`` pixels
    (the pixel stairs), cut where consecutive points lie more than ``jump`` apart."""
    v, u = chain[:, 0], chain[:, 1]
    z = depth[v, u].astype(np.float64)
    k = camera.intrinsics()
    cv = np.stack([(u + 0.5 - k[0, 2]) / k[0, 0] * z, (v + 0.5 - k[1, 2]) / k[1, 1] * z, z], 1)
    to_world = np.linalg.inv(camera.view_matrix_cv())
    points = cv @ to_world[:3, :3].T + to_world[:3, 3]
    cuts = np.flatnonzero((np.linalg.norm(np.diff(points, axis=0), axis=1) > jump) | (z[1:] <= 0) | (z[:-1] <= 0)) + 1
    runs = [run for run in np.split(points, cuts) if len(run) > 1]
    return [ndimage.gaussian_filter1d(run, smooth, axis=0, mode="nearest") if smooth > 0 else run for run in runs]


def settle_on_views(points: np.ndarray, eye: np.ndarray, views, reach: float, steps: int = 41,
                    px: float = 1.5, smooth: float = 4.0) -> np.ndarray:
    """``points (m, 3)`` (one lifted chain, in order) moved along their rays from ``eye`` by
    the offset within ``reach`` that puts them on the lines of the other ``views`` (``[(camera,
    distance (H, W) px to its lines, depth, mask), ...]``) that see them.

    A splat's rendered depth is its Gaussians' blended depth: on a trained donut's icing edge
    (a colour and a height step) it lay behind the edge, and the chain lifted with it was on
    its line from the view that found it and a few pixels below it in the others. The offset is the
    one most views agree with, their votes (``px``-wide) pooled over ``smooth`` points along
    the chain; where no other view sees a point's neighbourhood, none."""
    ray = points - eye
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    offsets = np.linspace(-reach, reach, steps)
    moved = points[:, None] + offsets[None, :, None] * ray[:, None]
    votes = np.zeros((len(points), steps))
    for camera, distance, depth, mask in views:
        z, (front, on) = _at_pixels(camera, points, (depth, mask), (-np.inf, False))
        seen = on & (z <= front + reach)
        if seen.any():
            near = _at_pixels(camera, moved[seen].reshape(-1, 3), (distance,), (np.inf,))[1][0]
            votes[seen] += np.exp(-0.5 * (near / px) ** 2).reshape(-1, steps)
    votes = ndimage.gaussian_filter1d(votes, smooth, axis=0, mode="nearest")
    # A view that sees every offset alike (the finding one, one along the line) tells nothing.
    best = np.where(votes.max(1) - votes.min(1) > 0.5, offsets[np.argmax(votes, 1)], 0.0)
    return points + ndimage.gaussian_filter1d(best, smooth, mode="nearest")[:, None] * ray


def _at_pixels(camera: Camera, points: np.ndarray, images, fills) -> tuple[np.ndarray, list]:
    """(camera-axis depth of ``points (m, 3)``, per (H, W) image of ``images`` its values at
    their pixels, its ``fills`` value where a point falls outside the image or behind the camera)."""
    xy, z = camera.project(points)
    col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inside = (z > 0) & (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    values = []
    for image, fill in zip(images, fills):
        value = np.full(len(z), fill, dtype=np.asarray(image).dtype)
        value[inside] = image[row[inside], col[inside]]
        values.append(value)
    return z, values

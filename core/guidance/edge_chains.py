"""Chains of an edge graph: the polylines a set of mesh edges (or edge crossings) forms, and
their smoothing along themselves."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["chain_edges", "smooth_along"]


def chain_edges(edges: np.ndarray, points: np.ndarray | None = None, through_deg: float = 0.0
                ) -> list[np.ndarray]:
    """Vertex index sequences of the edge graph, split at vertices of degree != 2; a cycle
    comes back closed (first index repeated at the end). With the vertices' ``points``, a
    chain goes on through a vertex where three or more edges meet along the free edge that
    turns least, when it turns by at most ``through_deg`` degrees: a crease crossed by
    another (an eye ring where a fold meets it) stays one line."""
    degree = np.bincount(edges.ravel())
    neighbours: dict[int, list[int]] = {}
    for a, b in edges:
        neighbours.setdefault(int(a), []).append(int(b))
        neighbours.setdefault(int(b), []).append(int(a))
    used: set[tuple[int, int]] = set()

    def walk(start: int, nxt: int) -> list[int]:
        chain = [start]
        prev, cur = start, nxt
        while True:
            used.add((min(prev, cur), max(prev, cur)))
            chain.append(cur)
            if cur == start or degree[cur] < 2:
                return chain
            step = [v for v in neighbours[cur] if (min(cur, v), max(cur, v)) not in used]
            if degree[cur] > 2:
                step = _straightest(points, prev, cur, step, through_deg)
            if not step:
                return chain
            prev, cur = cur, step[0]

    out = []
    # Open chains from their free ends first (so a chain passes through junctions rather than
    # starting at one), then from the junctions, then what is left: cycles.
    ends = [v for v in neighbours if degree[v] == 1] + [v for v in neighbours if degree[v] > 2]
    for start in ends + list(neighbours):
        for nxt in neighbours[start]:
            if (min(start, nxt), max(start, nxt)) not in used:
                out.append(np.array(walk(start, nxt)))
    return out


def _straightest(points, prev: int, cur: int, step: list[int], through_deg: float) -> list[int]:
    """``[the vertex of step the chain turns least towards]`` if that turn is at most
    ``through_deg`` degrees (never without ``points``), else ``[]``."""
    if points is None or not step:
        return []
    heading = points[cur] - points[prev]
    ahead = points[step] - points[cur]
    cos = ahead @ heading / np.maximum(np.linalg.norm(ahead, axis=1) * np.linalg.norm(heading), 1e-300)
    best = int(np.argmax(cos))
    return [step[best]] if cos[best] >= np.cos(np.radians(through_deg)) else []


def smooth_along(points: np.ndarray, closed: bool, sigma: float) -> np.ndarray:
    """A polyline of about one point per pixel smoothed along itself by a Gaussian of
    ``sigma`` points; a closed one wraps (its closing point kept), an open one is extended
    past each end by its point reflection there, so its ends stay put (lines joined there
    still meet) and a straight line stays on itself."""
    if sigma <= 0 or len(points) < 3:
        return points
    loop = closed and np.allclose(points[0], points[-1])
    p = points[:-1] if loop else points
    if closed:
        out = ndimage.gaussian_filter1d(p, sigma, axis=0, mode="wrap")
        return np.vstack([out, out[:1]]) if loop else out
    m = min(int(4.0 * sigma) + 1, len(p) - 1)
    padded = np.vstack([2.0 * p[0] - p[m:0:-1], p, 2.0 * p[-1] - p[-2:-m - 2:-1]])
    return ndimage.gaussian_filter1d(padded, sigma, axis=0, mode="nearest")[m:m + len(p)]
